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
///
/// The nearest observed cells are searched outwards from each unknown cell instead (first up to
/// `max_cells` in all four directions, which settles the cells far from any observation, then up
/// to the reach): at the short reach of the gap fill that reads a few cells per unknown cell,
/// where the sweeps wrote four neighbours for every cell of the layer.
pub fn fill_gaps(data: &mut [f32], rows: usize, cols: usize, max_cells: usize) -> usize {
    if data.len() != rows * cols || max_cells == 0 || cols == 0 {
        return 0;
    }
    let reach = 3 * max_cells.min(10_000);
    let near = max_cells.min(reach);
    let src = data.to_vec();
    let src = &src[..];
    data.par_chunks_mut(cols)
        .enumerate()
        .map(|(r, out)| {
            let line = &src[r * cols..(r + 1) * cols];
            let mut filled = 0;
            for (c, o) in out.iter_mut().enumerate() {
                if !line[c].is_nan() {
                    continue;
                }
                let left = |d: usize| line[c - d];
                let right = |d: usize| line[c + d];
                let down = |d: usize| src[(r - d) * cols + c];
                let up = |d: usize| src[(r + d) * cols + c];
                let lim = [c, cols - 1 - c, r, rows - 1 - r].map(|l| l.min(reach));
                let mut n = [
                    first_known(1, near.min(lim[0]), left),
                    first_known(1, near.min(lim[1]), right),
                    first_known(1, near.min(lim[2]), down),
                    first_known(1, near.min(lim[3]), up),
                ];
                if n.iter().all(|s| s.1 == 0) {
                    continue;
                }
                // Beyond `max_cells` only where the near part found nothing.
                let far = n.map(|s| s.1 == 0);
                if far[0] && near < lim[0] {
                    n[0] = first_known(near + 1, lim[0], left);
                }
                if far[1] && near < lim[1] {
                    n[1] = first_known(near + 1, lim[1], right);
                }
                if far[2] && near < lim[2] {
                    n[2] = first_known(near + 1, lim[2], down);
                }
                if far[3] && near < lim[3] {
                    n[3] = first_known(near + 1, lim[3], up);
                }
                // Left, right, then towards row 0 and away from it: the sweeps' order.
                let Some(z) = bridge([(n[0], n[1]), (n[2], n[3])], max_cells) else {
                    continue;
                };
                *o = z;
                filled += 1;
            }
            filled
        })
        .sum()
}

/// [`fill_gaps`] restricted to the unknown cells marked in `target` (all when `None`); the
/// others stay unknown and rows without a target cost only a scan.
fn fill_gaps_where(
    data: &mut [f32],
    rows: usize,
    cols: usize,
    max_cells: usize,
    target: Option<&[bool]>,
) -> usize {
    if data.len() != rows * cols
        || max_cells == 0
        || cols == 0
        || target.is_some_and(|t| t.len() != rows * cols)
    {
        return 0;
    }
    let reach = 3 * max_cells.min(10_000);
    // Nearest observed cell before/after each cell of a line, as (value, distance); distance 0
    // means none within reach.
    let none = (f32::NAN, 0u16);
    // Vertical neighbours: bands of columns in parallel, each swept down and up the rows with a
    // per-column state, so every access runs along a row (a transposed copy read the layer with
    // a stride of a whole row and cost more than the fill itself).
    const BAND: usize = 64;
    let mut down = vec![none; rows * cols];
    let mut up = vec![none; rows * cols];
    {
        let src: &[f32] = data;
        let bands: Vec<(usize, usize)> = (0..cols)
            .step_by(BAND)
            .map(|c0| (c0, (c0 + BAND).min(cols)))
            .collect();
        let down_bands = split_bands(&mut down, rows, cols, &bands);
        let up_bands = split_bands(&mut up, rows, cols, &bands);
        down_bands
            .into_par_iter()
            .zip(up_bands)
            .zip(bands.par_iter())
            .for_each(|((mut lo, mut hi), &(c0, c1))| {
                let w = c1 - c0;
                let mut last: Vec<Option<(f32, usize)>> = vec![None; w];
                for r in 0..rows {
                    let line = &src[r * cols + c0..r * cols + c1];
                    let out = &mut lo[r];
                    for ((slot, l), &v) in out.iter_mut().zip(last.iter_mut()).zip(line) {
                        *slot = match *l {
                            Some((z, j)) if r - j <= reach => (z, (r - j) as u16),
                            _ => none,
                        };
                        if !v.is_nan() {
                            *l = Some((v, r));
                        }
                    }
                }
                last.iter_mut().for_each(|l| *l = None);
                for r in (0..rows).rev() {
                    let line = &src[r * cols + c0..r * cols + c1];
                    let out = &mut hi[r];
                    for ((slot, l), &v) in out.iter_mut().zip(last.iter_mut()).zip(line) {
                        *slot = match *l {
                            Some((z, j)) if j - r <= reach => (z, (j - r) as u16),
                            _ => none,
                        };
                        if !v.is_nan() {
                            *l = Some((v, r));
                        }
                    }
                }
            });
    }
    // Horizontal neighbours per row on the fly, then the fill, rows in parallel.
    data.par_chunks_mut(cols)
        .enumerate()
        .map_init(
            || (vec![none; cols], vec![none; cols]),
            |(left, right), (r, out)| {
                let wanted = target.map(|t| &t[r * cols..(r + 1) * cols]);
                if wanted.is_some_and(|w| !w.iter().any(|&b| b)) {
                    return 0;
                }
                sweep(out, left, right, reach);
                let mut filled = 0;
                for (c, o) in out.iter_mut().enumerate() {
                    if !o.is_nan() || wanted.is_some_and(|w| !w[c]) {
                        continue;
                    }
                    let k = r * cols + c;
                    let Some(z) = bridge([(left[c], right[c]), (down[k], up[k])], max_cells) else {
                        continue;
                    };
                    *o = z;
                    filled += 1;
                }
                filled
            },
        )
        .sum()
}

/// The first observed value `at(d)` for `d` in `from ..= to`, as (value, distance); distance 0
/// = none.
#[inline(always)]
fn first_known(from: usize, to: usize, at: impl Fn(usize) -> f32) -> (f32, u16) {
    for d in from..=to {
        let v = at(d);
        if !v.is_nan() {
            return (v, d as u16);
        }
    }
    (f32::NAN, 0)
}

/// The fill value of an unknown cell from its nearest observed cells (value, distance; distance
/// 0 = none) before and after it along each axis: the weighted linear bridges where an axis has
/// both, else the nearest observed value; `None` when nothing lies within `max_cells`.
#[inline]
fn bridge(axes: [((f32, u16), (f32, u16)); 2], max_cells: usize) -> Option<f32> {
    let (mut sum, mut wsum) = (0.0f32, 0.0f32);
    let mut nearest: Option<(f32, u16)> = None;
    for (a, b) in axes {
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
    let n = nearest?;
    if usize::from(n.1) > max_cells {
        return None;
    }
    Some(if wsum > 0.0 { sum / wsum } else { n.0 })
}

/// Parameters of [`ground_under_vegetation`].
#[derive(Debug, Clone, Copy)]
pub struct VegetationGround {
    /// A cell is vegetation when its vegetation share reaches this.
    pub share: f32,
    /// Bridges from vegetation-free surfaces reach this many cells into vegetation.
    pub bridge_cells: usize,
    /// Beyond them the ground lies this far below the vegetation surface, metres.
    pub depth_m: f32,
    /// Half-width of the box mean that smooths the estimate over vegetation, cells (0: none).
    pub smooth_cells: usize,
}

/// Moves the elevation of vegetation cells (the lowest return, which tall grass keeps near its
/// top) down to an estimate of the ground beneath, and returns how many cells it changed.
///
/// Geometric heuristic first: vegetation cells are treated as unknown and bridged linearly from
/// the vegetation-free surfaces around them ([`fill_gaps`], up to `bridge_cells`), which follows
/// the terrain across a patch from its edges; the estimate never lies above the observed
/// surface. Cells deeper inside a patch than the bridges reach take the surface minus
/// `depth_m`, a prior for how far below its lowest returns grass hides the ground.
pub fn ground_under_vegetation(
    elevation: &mut [f32],
    vegetation: &[f32],
    rows: usize,
    cols: usize,
    p: &VegetationGround,
) -> usize {
    if elevation.len() != rows * cols || vegetation.len() != rows * cols {
        return 0;
    }
    let is_veg = |z: f32, v: f32| !z.is_nan() && v >= p.share;
    let veg: Vec<bool> = elevation
        .par_iter()
        .zip(vegetation.par_iter())
        .map(|(&z, &v)| is_veg(z, v))
        .collect();
    let changed = veg.par_iter().filter(|&&b| b).count();
    if changed == 0 {
        return 0;
    }
    let mut ground: Vec<f32> = elevation
        .par_iter()
        .zip(veg.par_iter())
        .map(|(&z, &b)| if b { f32::NAN } else { z })
        .collect();
    // Only vegetation cells need a bridge; unknown cells are left to the gap fill.
    fill_gaps_where(&mut ground, rows, cols, p.bridge_cells, Some(&veg));
    let estimate = |z: f32, v: f32, g: f32| {
        if !is_veg(z, v) {
            z
        } else if g.is_nan() {
            z - p.depth_m
        } else {
            g.min(z)
        }
    };
    if p.smooth_cells == 0 {
        elevation
            .par_iter_mut()
            .zip(vegetation.par_iter())
            .zip(ground.par_iter())
            .for_each(|((z, &v), &g)| *z = estimate(*z, v, g));
        return changed;
    }
    // Grass returns scatter over its whole height and the labels that pick vegetation cells are
    // noisy, so the raw estimate is rough; the box mean trades that roughness (false hazards in
    // grass) against hazards hidden in it (see the crate README for the measured trade-off).
    let only_veg: Vec<f32> = elevation
        .par_iter()
        .zip(vegetation.par_iter())
        .zip(ground.par_iter())
        .map(|((&z, &v), &g)| {
            if is_veg(z, v) {
                estimate(z, v, g)
            } else {
                f32::NAN
            }
        })
        .collect();
    let smooth = box_mean(&only_veg, rows, cols, p.smooth_cells);
    elevation
        .par_iter_mut()
        .zip(vegetation.par_iter())
        .zip(smooth.par_iter())
        .for_each(|((z, &v), &m)| {
            if is_veg(*z, v) {
                *z = m;
            }
        });
    changed
}

/// Mean of the known (non-NaN) cells in the `(2r+1)²` window around every cell, NaN where the
/// window has none; separable running sums, O(rows x cols) for any `r`.
pub fn box_mean(data: &[f32], rows: usize, cols: usize, r: usize) -> Vec<f32> {
    if r == 0 || data.len() != rows * cols {
        return data.to_vec();
    }
    // Horizontal pass: per row, window sums and counts.
    let mut hsum = vec![0.0f64; rows * cols];
    let mut hcnt = vec![0u32; rows * cols];
    hsum.par_chunks_mut(cols)
        .zip(hcnt.par_chunks_mut(cols))
        .zip(data.par_chunks(cols))
        .for_each(|((sum, cnt), line)| {
            let (mut s, mut n) = (0.0f64, 0u32);
            let val = |i: usize| -> (f64, u32) {
                let v = line[i];
                if v.is_nan() {
                    (0.0, 0)
                } else {
                    (f64::from(v), 1)
                }
            };
            for i in 0..r.min(cols) {
                let (a, b) = val(i);
                s += a;
                n += b;
            }
            for c in 0..cols {
                if c + r < cols {
                    let (a, b) = val(c + r);
                    s += a;
                    n += b;
                }
                if c > r {
                    let (a, b) = val(c - r - 1);
                    s -= a;
                    n -= b;
                }
                sum[c] = s;
                cnt[c] = n;
            }
        });
    // Vertical pass over the row sums, rows in parallel (each output row sums 2r+1 rows).
    let mut out = vec![f32::NAN; rows * cols];
    out.par_chunks_mut(cols).enumerate().for_each(|(row, o)| {
        let (lo, hi) = (row.saturating_sub(r), (row + r).min(rows - 1));
        let mut s = vec![0.0f64; cols];
        let mut n = vec![0u32; cols];
        for rr in lo..=hi {
            for c in 0..cols {
                s[c] += hsum[rr * cols + c];
                n[c] += hcnt[rr * cols + c];
            }
        }
        for c in 0..cols {
            if n[c] > 0 {
                o[c] = (s[c] / f64::from(n[c])) as f32;
            }
        }
    });
    out
}

/// Nearest observed cell before (`lo`) and after (`hi`) each cell of `line` within `reach`.
fn sweep(line: &[f32], lo: &mut [(f32, u16)], hi: &mut [(f32, u16)], reach: usize) {
    let none = (f32::NAN, 0u16);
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
}

/// Splits a row-major `rows x cols` buffer into one list of row slices per column band, so
/// bands can be written in parallel.
fn split_bands<'a, T>(
    buf: &'a mut [T],
    rows: usize,
    cols: usize,
    bands: &[(usize, usize)],
) -> Vec<Vec<&'a mut [T]>> {
    let mut out: Vec<Vec<&'a mut [T]>> = bands.iter().map(|_| Vec::with_capacity(rows)).collect();
    for row in buf.chunks_mut(cols) {
        let mut rest = row;
        for (b, &(c0, c1)) in bands.iter().enumerate() {
            let (head, tail) = rest.split_at_mut(c1 - c0);
            debug_assert_eq!(c0 + head.len(), c1);
            out[b].push(head);
            rest = tail;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The previous sweeps (a transposed copy and four stored sweeps; the per-cell rule is
    /// shared): the rewrite must agree with it bit for bit.
    fn fill_gaps_reference(data: &mut [f32], rows: usize, cols: usize, max_cells: usize) -> usize {
        if data.len() != rows * cols || max_cells == 0 {
            return 0;
        }
        let reach = 3 * max_cells.min(10_000);
        let src = data.to_vec();
        // Nearest observed cell before/after each cell of a line, as (value, distance); distance 0
        // means none within reach.
        let none = (f32::NAN, 0u16);
        // The line sweep itself is shared; the layout around it (transposed copy, four stored
        // sweeps) is what the rewrite changed.
        let sweep = |line: &[f32], lo: &mut [(f32, u16)], hi: &mut [(f32, u16)]| {
            super::sweep(line, lo, hi, reach)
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
                    let Some(z) = bridge([(left[k], right[k]), (down[kt], up[kt])], max_cells)
                    else {
                        continue;
                    };
                    *o = z;
                    filled += 1;
                }
                filled
            })
            .sum()
    }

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

    #[test]
    fn ground_under_vegetation_bridges_from_the_edges_and_falls_back_to_the_depth() {
        // A 0.1-per-cell slope with a 0.8 m grass patch over columns 3..=14 of every row.
        let (rows, cols) = (3, 18);
        let ground = |c: usize| 0.1 * c as f32;
        let mut elev = vec![0.0f32; rows * cols];
        let mut veg = vec![0.0f32; rows * cols];
        for r in 0..rows {
            for c in 0..cols {
                let k = r * cols + c;
                elev[k] = ground(c);
                if (3..=14).contains(&c) {
                    elev[k] += 0.8;
                    veg[k] = 0.9;
                }
            }
        }
        elev[cols + 1] = f32::NAN; // unknown cells stay unknown
        let p = VegetationGround {
            share: 0.5,
            bridge_cells: 4,
            depth_m: 0.5,
            smooth_cells: 0,
        };
        let changed = ground_under_vegetation(&mut elev, &veg, rows, cols, &p);
        assert_eq!(changed, rows * 12);
        assert!(elev[cols + 1].is_nan());
        for r in 0..rows {
            for c in 0..cols {
                if (r, c) == (1, 1) {
                    continue;
                }
                let z = elev[r * cols + c];
                let want = if (7..=10).contains(&c) {
                    // Beyond the 4-cell bridges from both edges: the depth prior.
                    ground(c) + 0.8 - 0.5
                } else {
                    ground(c)
                };
                assert!((z - want).abs() < 1e-5, "({r}, {c}): {z} vs {want}");
            }
        }
        // Nothing to do without vegetation.
        let mut flat = vec![1.0f32; 9];
        assert_eq!(ground_under_vegetation(&mut flat, &[0.2; 9], 3, 3, &p), 0);
        assert_eq!(flat, vec![1.0; 9]);
    }

    #[test]
    fn box_mean_averages_known_cells() {
        let nan = f32::NAN;
        let d = vec![1.0, 2.0, nan, 4.0, nan, 6.0, nan, nan, nan];
        let m = box_mean(&d, 3, 3, 1);
        assert!((m[0] - (1.0 + 2.0 + 4.0) / 3.0).abs() < 1e-6);
        assert!((m[4] - (1.0 + 2.0 + 4.0 + 6.0) / 4.0).abs() < 1e-6);
        assert!((m[8] - 6.0).abs() < 1e-6);
        let all_nan = box_mean(&[nan; 4], 2, 2, 3);
        assert!(all_nan.iter().all(|v| v.is_nan()));
        // A window wider than the grid averages everything known.
        let w = box_mean(&d, 3, 3, 10);
        assert!(w.iter().all(|&v| (v - 13.0 / 4.0).abs() < 1e-6));
    }

    #[test]
    fn matches_the_reference_bit_for_bit() {
        let mut rng = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng
        };
        for &(rows, cols, max_cells, keep) in &[
            (1, 1, 1, 2),
            (7, 130, 3, 5),
            (200, 67, 5, 9),
            (97, 301, 10, 25),
            (64, 64, 2, 2),
        ] {
            let d: Vec<f32> = (0..rows * cols)
                .map(|_| {
                    let v = next();
                    if v % keep == 0 {
                        (v >> 40) as f32 * 1e-4
                    } else {
                        f32::NAN
                    }
                })
                .collect();
            let (mut a, mut b, mut s) = (d.clone(), d.clone(), d.clone());
            let na = fill_gaps(&mut a, rows, cols, max_cells);
            let nb = fill_gaps_reference(&mut b, rows, cols, max_cells);
            // The sweeps the vegetation bridge uses, on every cell.
            let ns = fill_gaps_where(&mut s, rows, cols, max_cells, None);
            assert_eq!(na, nb, "{rows}x{cols}");
            assert_eq!(ns, nb, "{rows}x{cols}");
            for (i, ((x, y), z)) in a.iter().zip(&b).zip(&s).enumerate() {
                assert!(
                    x.to_bits() == y.to_bits() && z.to_bits() == y.to_bits(),
                    "{rows}x{cols} cell {i}: {x} / {z} vs {y}"
                );
            }
            // Restricted to a target mask: the same values there, nothing elsewhere.
            let mask: Vec<bool> = (0..rows * cols).map(|_| next() % 3 == 0).collect();
            let mut m = d.clone();
            fill_gaps_where(&mut m, rows, cols, max_cells, Some(&mask));
            for i in 0..rows * cols {
                let want = if mask[i] { a[i] } else { d[i] };
                assert!(m[i].to_bits() == want.to_bits(), "masked cell {i}");
            }
        }
    }
}
