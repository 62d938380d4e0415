//! Grid filters: nearest-neighbour inpainting of unknown cells and the 5x5 median filter.

use crate::grid::{GridError, GridMap};

/// Fills every unknown (NaN) cell of a row-major `rows x cols` layer with the value of the
/// nearest known cell (exact Euclidean distance in cells; ties go to the lower row, then the
/// lower column). Cells farther than `max_distance_cells` from any known cell stay unknown.
/// Returns the number of cells filled. A layer with no known cell is left unchanged.
///
/// The paper compares against X-Racer "after nearest-neighbour filling" (Section IV); this is
/// that filling. It runs in O(rows x cols) with the two-pass distance transform of Felzenszwalb
/// and Huttenlocher, tracking the nearest site instead of only the distance.
pub fn inpaint_nearest(
    data: &mut [f32],
    rows: usize,
    cols: usize,
    max_distance_cells: Option<f32>,
) -> usize {
    debug_assert_eq!(data.len(), rows * cols);
    if data.len() != rows * cols || data.iter().all(|v| v.is_nan()) {
        return 0;
    }
    // Pass 1, per column: the nearest known row above or below each cell.
    const NO_ROW: i32 = i32::MIN / 4;
    let mut near_row = vec![NO_ROW; rows * cols];
    for c in 0..cols {
        let mut last = NO_ROW;
        for r in 0..rows {
            if !data[r * cols + c].is_nan() {
                last = r as i32;
            }
            near_row[r * cols + c] = last;
        }
        let mut next = NO_ROW;
        for r in (0..rows).rev() {
            if !data[r * cols + c].is_nan() {
                next = r as i32;
            }
            let i = r * cols + c;
            let prev = near_row[i];
            let ri = r as i32;
            // Prefer the lower row on ties.
            if next != NO_ROW && (prev == NO_ROW || (next - ri) < (ri - prev)) {
                near_row[i] = next;
            }
        }
    }
    // Pass 2, per row: lower envelope of parabolas (j, g(j)^2) over the columns.
    let max_d2 = max_distance_cells.map(|d| d * d);
    let mut filled = 0;
    let mut v = vec![0usize; cols];
    let mut z = vec![0f64; cols + 1];
    let mut g2 = vec![0f64; cols];
    let mut source = Vec::with_capacity(cols);
    for r in 0..rows {
        let base = r * cols;
        let mut k: isize = -1;
        for j in 0..cols {
            let nr = near_row[base + j];
            if nr == NO_ROW {
                continue;
            }
            let d = (r as i32 - nr) as f64;
            g2[j] = d * d;
            let fj = g2[j] + (j * j) as f64;
            loop {
                if k < 0 {
                    k = 0;
                    v[0] = j;
                    z[0] = f64::NEG_INFINITY;
                    z[1] = f64::INFINITY;
                    break;
                }
                let q = v[k as usize];
                let fq = g2[q] + (q * q) as f64;
                let s = (fj - fq) / (2.0 * (j as f64 - q as f64));
                if s <= z[k as usize] {
                    k -= 1;
                    continue;
                }
                k += 1;
                v[k as usize] = j;
                z[k as usize] = s;
                z[k as usize + 1] = f64::INFINITY;
                break;
            }
        }
        if k < 0 {
            continue; // No known cell in any column: nothing reachable from this row.
        }
        source.clear();
        let mut kk = 0usize;
        for i in 0..cols {
            while z[kk + 1] < i as f64 {
                kk += 1;
            }
            source.push(v[kk]);
        }
        for (i, &j) in source.iter().enumerate() {
            let idx = base + i;
            if !data[idx].is_nan() {
                continue;
            }
            let nr = near_row[base + j] as usize;
            if let Some(m) = max_d2 {
                let di = i as f64 - j as f64;
                if (g2[j] + di * di) as f32 > m {
                    continue;
                }
            }
            data[idx] = data[nr * cols + j];
            filled += 1;
        }
    }
    filled
}

/// The 5x5 median of every known cell over the known cells of its window (the paper's output
/// filter, Section III-D). Unknown cells stay unknown; near the border the window is clipped; an
/// even number of known values gives the mean of the two middle ones.
pub fn median_5x5(data: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    debug_assert_eq!(data.len(), rows * cols);
    let mut out = vec![f32::NAN; data.len()];
    let mut window = [0f32; 25];
    for r in 0..rows {
        let (r0, r1) = (r.saturating_sub(2), (r + 3).min(rows));
        for c in 0..cols {
            let centre = data[r * cols + c];
            if centre.is_nan() {
                continue;
            }
            let (c0, c1) = (c.saturating_sub(2), (c + 3).min(cols));
            let mut n = 0;
            for rr in r0..r1 {
                for &v in &data[rr * cols + c0..rr * cols + c1] {
                    if !v.is_nan() {
                        window[n] = v;
                        n += 1;
                    }
                }
            }
            let w = &mut window[..n];
            let mid = n / 2;
            let (lo, m, _) = w.select_nth_unstable_by(mid, f32::total_cmp);
            out[r * cols + c] = if n % 2 == 1 {
                *m
            } else {
                // The lower middle is the largest value left of `mid`.
                let below = lo.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                0.5 * (below + *m)
            };
        }
    }
    out
}

impl GridMap {
    /// Nearest-neighbour inpainting of one layer (see [`inpaint_nearest`]); returns cells filled.
    pub fn inpaint_nearest(
        &mut self,
        layer: &str,
        max_distance_m: Option<f64>,
    ) -> Result<usize, GridError> {
        let (rows, cols, res) = {
            let g = self.geometry();
            (g.rows(), g.cols(), g.resolution())
        };
        let data = self.layer_mut(layer)?;
        Ok(inpaint_nearest(
            data,
            rows,
            cols,
            max_distance_m.map(|d| (d / res) as f32),
        ))
    }

    /// Replaces one layer with its 5x5 median (see [`median_5x5`]).
    pub fn median_filter_5x5(&mut self, layer: &str) -> Result<(), GridError> {
        let (rows, cols) = (self.geometry().rows(), self.geometry().cols());
        let data = self.layer_mut(layer)?;
        let filtered = median_5x5(data, rows, cols);
        data.copy_from_slice(&filtered);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn brute_nearest(data: &[f32], rows: usize, cols: usize, r: usize, c: usize) -> (f64, f32) {
        let mut best = (f64::INFINITY, f32::NAN);
        for rr in 0..rows {
            for cc in 0..cols {
                let v = data[rr * cols + cc];
                if v.is_nan() {
                    continue;
                }
                let d = (rr as f64 - r as f64).powi(2) + (cc as f64 - c as f64).powi(2);
                if d < best.0 {
                    best = (d, v);
                }
            }
        }
        best
    }

    #[test]
    fn inpainting_fills_from_nearest_known_cell() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for trial in 0..20 {
            let (rows, cols) = (rng.random_range(1..30), rng.random_range(1..30));
            let density = [0.02, 0.1, 0.5][trial % 3];
            let orig: Vec<f32> = (0..rows * cols)
                .map(|i| {
                    if rng.random::<f64>() < density {
                        i as f32
                    } else {
                        f32::NAN
                    }
                })
                .collect();
            let mut data = orig.clone();
            let filled = inpaint_nearest(&mut data, rows, cols, None);
            let unknown = orig.iter().filter(|v| v.is_nan()).count();
            if unknown == rows * cols {
                assert_eq!(filled, 0);
                continue;
            }
            assert_eq!(filled, unknown);
            for r in 0..rows {
                for c in 0..cols {
                    let i = r * cols + c;
                    if !orig[i].is_nan() {
                        assert_eq!(data[i], orig[i]);
                        continue;
                    }
                    // The filled value must come from a known cell at the minimum distance.
                    let (best_d, _) = brute_nearest(&orig, rows, cols, r, c);
                    let src = data[i] as usize;
                    let (sr, sc) = (src / cols, src % cols);
                    let d = (sr as f64 - r as f64).powi(2) + (sc as f64 - c as f64).powi(2);
                    assert!(!orig[src].is_nan());
                    assert_eq!(d, best_d, "trial {trial} cell ({r},{c})");
                }
            }
        }
    }

    #[test]
    fn inpainting_respects_max_distance() {
        let (rows, cols) = (1, 10);
        let mut data = vec![f32::NAN; 10];
        data[0] = 5.0;
        let filled = inpaint_nearest(&mut data, rows, cols, Some(3.0));
        assert_eq!(filled, 3);
        assert_eq!(&data[..4], &[5.0; 4]);
        assert!(data[4..].iter().all(|v| v.is_nan()));
        let mut none = vec![f32::NAN; 9];
        assert_eq!(inpaint_nearest(&mut none, 3, 3, None), 0);
    }

    #[test]
    fn median_removes_salt_noise_and_keeps_unknown() {
        let (rows, cols) = (9, 9);
        let mut data = vec![1.0f32; rows * cols];
        data[4 * cols + 4] = 100.0; // An isolated spike.
        data[0] = f32::NAN;
        let out = median_5x5(&data, rows, cols);
        assert_eq!(out[4 * cols + 4], 1.0);
        assert!(out[0].is_nan());
        assert!(out[1..].iter().all(|&v| v == 1.0));
    }

    #[test]
    fn median_of_known_values_in_window() {
        // 1 x 5 row: the window of the centre holds all five values.
        let data = [5.0, 1.0, 4.0, 2.0, 3.0];
        let out = median_5x5(&data, 1, 5);
        assert_eq!(out[2], 3.0);
        // At the left edge the window is [5, 1, 4]: median 4.
        assert_eq!(out[0], 4.0);
        // [5, 1, 4, 2]: mean of the two middle values 2 and 4.
        assert_eq!(out[1], 3.0);
        let with_nan = [f32::NAN, 1.0, 9.0, f32::NAN, 3.0];
        let out = median_5x5(&with_nan, 1, 5);
        assert_eq!(out[2], 3.0);
        assert!(out[3].is_nan());
    }
}
