//! Filling the gaps between LiDAR rings before the risk computation.

/// Fills unknown (NaN) cells of a row-major `rows x cols` elevation layer that lie within
/// `max_cells` (along a grid axis) of observed cells, and returns how many were filled.
///
/// Along each grid axis the nearest observed cells on both sides (within `3 x max_cells`) give a
/// linear interpolation `z = (z₋·d₊ + z₊·d₋) / (d₋ + d₊)`; the two axes are averaged with weights
/// `1 / (d₋ + d₊)`, so the shorter bridge counts more. Where no axis has observed cells on both
/// sides, the nearest observed cell along any axis is used (nearest-neighbour filling). Linear
/// bridges reproduce planes exactly, so the gaps between the rings of a sparse scan do not turn a
/// uniform slope into terraces that the step and roughness risks would read as obstacles.
pub fn fill_gaps(data: &mut [f32], rows: usize, cols: usize, max_cells: usize) -> usize {
    if data.len() != rows * cols || max_cells == 0 {
        return 0;
    }
    let src = data.to_vec();
    let mut filled = 0;
    for r in 0..rows {
        for c in 0..cols {
            if !src[r * cols + c].is_nan() {
                continue;
            }
            let probe = |dr: isize, dc: isize| -> Option<(f32, f32)> {
                for k in 1..=3 * max_cells as isize {
                    let (rr, cc) = (r as isize + dr * k, c as isize + dc * k);
                    if rr < 0 || cc < 0 || rr >= rows as isize || cc >= cols as isize {
                        return None;
                    }
                    let v = src[rr as usize * cols + cc as usize];
                    if !v.is_nan() {
                        return Some((v, k as f32));
                    }
                }
                None
            };
            let axes = [(probe(0, -1), probe(0, 1)), (probe(-1, 0), probe(1, 0))];
            let (mut sum, mut wsum) = (0.0f32, 0.0f32);
            let mut nearest: Option<(f32, f32)> = None;
            for (a, b) in axes {
                if let (Some((za, da)), Some((zb, db))) = (a, b) {
                    let span = da + db;
                    sum += (za * db + zb * da) / span / span;
                    wsum += 1.0 / span;
                }
                for (z, d) in [a, b].into_iter().flatten() {
                    if nearest.is_none_or(|(_, dn)| d < dn) {
                        nearest = Some((z, d));
                    }
                }
            }
            if nearest.is_none_or(|(_, d)| d > max_cells as f32) {
                continue;
            }
            let v = if wsum > 0.0 {
                Some(sum / wsum)
            } else {
                nearest.map(|(z, _)| z)
            };
            if let Some(v) = v {
                data[r * cols + c] = v;
                filled += 1;
            }
        }
    }
    filled
}

#[cfg(test)]
mod tests {
    use super::*;

    fn d_known(rows: usize, cols: usize) -> usize {
        (0..rows * cols)
            .filter(|i| (i / cols) % 3 == 0 || (i % cols) % 4 == 0)
            .count()
    }

    #[test]
    fn planes_are_filled_exactly_and_far_holes_stay_unknown() {
        let (rows, cols) = (9, 12);
        let plane = |r: usize, c: usize| 0.3 * c as f32 - 0.1 * r as f32 + 2.0;
        let mut d = vec![f32::NAN; rows * cols];
        // Known rows 0, 3, 6 and columns 0, 4, 8 (a ring-like lattice).
        for r in 0..rows {
            for c in 0..cols {
                if r % 3 == 0 || c % 4 == 0 {
                    d[r * cols + c] = plane(r, c);
                }
            }
        }
        let n = fill_gaps(&mut d, rows, cols, 3);
        assert_eq!(n, rows * cols - d_known(rows, cols));
        // Every cell with observed cells on both sides along an axis is exact.
        for r in 0..=6 {
            for c in 0..=8 {
                let v = d[r * cols + c];
                assert!(
                    (v - plane(r, c)).abs() < 1e-5,
                    "({r}, {c}): {v} vs {}",
                    plane(r, c)
                );
            }
        }
        let mut lone = vec![f32::NAN; 25];
        lone[0] = 1.0;
        fill_gaps(&mut lone, 5, 5, 2);
        assert_eq!(lone[2], 1.0, "one-sided: nearest");
        assert!(
            lone[3].is_nan() && lone[24].is_nan(),
            "beyond max_cells stays unknown"
        );
        // A gap of 5 between two observed cells is bridged linearly near both ends only.
        let mut row = vec![0.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN, f32::NAN, 6.0];
        fill_gaps(&mut row, 1, 7, 2);
        for (i, v) in [(1, 1.0), (2, 2.0), (4, 4.0), (5, 5.0)] {
            assert!((row[i] - v).abs() < 1e-5, "{row:?}");
        }
        assert!(row[3].is_nan());
    }
}
