//! Filling the gaps between LiDAR rings before the risk computation.

use rayon::prelude::*;

/// Fills unknown (NaN) cells of a row-major `rows x cols` elevation layer that lie within
/// `max_cells` (along a grid axis) of observed cells, and returns how many were filled.
///
/// Along each grid axis the nearest observed cells on both sides (within `3 x max_cells`) give a
/// linear interpolation `z = (z₋·d₊ + z₊·d₋) / (d₋ + d₊)`; the two axes are averaged with weights
/// `1 / (d₋ + d₊)`, so the shorter bridge counts more. Where no axis has observed cells on both
/// sides, the nearest observed cell along any axis is used (nearest-neighbour filling). Linear
/// bridges reproduce planes exactly, so the gaps between the rings of a sparse scan do not turn a
/// uniform slope into terraces that the step and roughness risks would read as obstacles.
///
/// Cost: O(rows x cols): the nearest observed cell in each of the four directions comes from one
/// sweep per direction, not from a search per cell.
pub fn fill_gaps(data: &mut [f32], rows: usize, cols: usize, max_cells: usize) -> usize {
    if data.len() != rows * cols || max_cells == 0 {
        return 0;
    }
    let reach = 3 * max_cells.min(10_000);
    let src = data.to_vec();
    // Nearest observed cell before/after each cell of a line, as (value, distance); distance 0
    // means none within reach.
    let none = (f32::NAN, 0u16);
    let sweep = |line: &[f32], lo: &mut [(f32, u16)], hi: &mut [(f32, u16)]| {
        let mut last: Option<(f32, usize)> = None;
        for (i, (slot, &v)) in lo.iter_mut().zip(line).enumerate() {
            *slot = match last {
                Some((z, j)) if i - j <= reach => (z, (i - j) as u16),
                _ => none,
            };
            if !v.is_nan() {
                last = Some((v, i));
            }
        }
        last = None;
        for (i, (slot, &v)) in hi.iter_mut().zip(line).enumerate().rev() {
            *slot = match last {
                Some((z, j)) if j - i <= reach => (z, (j - i) as u16),
                _ => none,
            };
            if !v.is_nan() {
                last = Some((v, i));
            }
        }
    };
    // Rows in parallel; columns as rows of the transposed layer.
    let mut left = vec![none; rows * cols];
    let mut right = vec![none; rows * cols];
    left.par_chunks_mut(cols)
        .zip(right.par_chunks_mut(cols))
        .zip(src.par_chunks(cols))
        .for_each(|((lo, hi), line)| sweep(line, lo, hi));
    let mut transposed = vec![f32::NAN; rows * cols];
    transposed
        .par_chunks_mut(rows)
        .enumerate()
        .for_each(|(c, line)| {
            for (r, v) in line.iter_mut().enumerate() {
                *v = src[r * cols + c];
            }
        });
    let mut down = vec![none; rows * cols];
    let mut up = vec![none; rows * cols];
    down.par_chunks_mut(rows)
        .zip(up.par_chunks_mut(rows))
        .zip(transposed.par_chunks(rows))
        .for_each(|((lo, hi), line)| sweep(line, lo, hi));
    data.par_chunks_mut(cols)
        .enumerate()
        .map(|(r, out)| {
            let mut filled = 0;
            for (c, o) in out.iter_mut().enumerate() {
                let k = r * cols + c;
                if !src[k].is_nan() {
                    continue;
                }
                let kt = c * rows + r;
                let (mut sum, mut wsum) = (0.0f32, 0.0f32);
                let mut nearest: Option<(f32, u16)> = None;
                for (a, b) in [(left[k], right[k]), (down[kt], up[kt])] {
                    if a.1 > 0 && b.1 > 0 {
                        let (da, db) = (f32::from(a.1), f32::from(b.1));
                        let span = da + db;
                        sum += (a.0 * db + b.0 * da) / span / span;
                        wsum += 1.0 / span;
                    }
                    for s in [a, b] {
                        if s.1 > 0 && nearest.is_none_or(|n| s.1 < n.1) {
                            nearest = Some(s);
                        }
                    }
                }
                let Some(n) = nearest else { continue };
                if usize::from(n.1) > max_cells {
                    continue;
                }
                *o = if wsum > 0.0 { sum / wsum } else { n.0 };
                filled += 1;
            }
            filled
        })
        .sum()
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
