//! Resampling a map into another grid geometry (another centre, heading, size or resolution).
//!
//! Used wherever maps change frame: X-Racer's yaw-fixed maps into RoadRunner's robot-centric
//! frame, past maps into a sample's reference frame for hindsight fusion (paper Algorithm 1), the
//! previous elevation estimate moved to the current pose.
//!
//! Unknown stays unknown: a target cell whose nearest source cell is unknown (NaN) or outside
//! the source grid is NaN. Bilinear interpolation averages only the known neighbours among the
//! four, with renormalised weights, so it never invents values more than half a cell away from
//! a known one.

use crate::grid::{GridGeometry, GridMap, LayerKind};

/// How values are taken from the source grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Interpolation {
    /// The source cell that contains the target cell's centre.
    #[default]
    Nearest,
    /// Bilinear between the four surrounding source cell centres (known ones only).
    Bilinear,
}

/// The affine map from target cell indices to continuous source cell coordinates:
/// `(cs, rs) = origin + c * dc + r * dr`, where a source cell `(r, c)` spans `[c, c+1) x [r, r+1)`.
struct CellAffine {
    origin: (f64, f64),
    dc: (f64, f64),
    dr: (f64, f64),
}

impl CellAffine {
    fn new(src: &GridGeometry, dst: &GridGeometry) -> Self {
        // Target frame expressed in the source frame; both centres are given in the odometry frame.
        let rel = src.center().relative(&dst.center());
        let p00 = rel.to_parent(dst.cell_center_local(0, 0));
        let (s, c) = rel.yaw.sin_cos();
        let step = dst.resolution() / src.resolution();
        let (c0, r0) = src.local_to_cell_coords(p00);
        Self {
            origin: (c0, r0),
            dc: (c * step, s * step),
            dr: (-s * step, c * step),
        }
    }

    #[inline]
    fn at(&self, r: usize, c: usize) -> (f64, f64) {
        let (r, c) = (r as f64, c as f64);
        (
            self.origin.0 + c * self.dc.0 + r * self.dr.0,
            self.origin.1 + c * self.dc.1 + r * self.dr.1,
        )
    }
}

/// Target rows and columns per tile: walking the target in tiles keeps the source cells a tile
/// touches inside L1/L2 even when the frames are rotated (a rotated row-major walk strides across
/// source rows and misses cache on nearly every cell).
const TILE: usize = 32;

/// Marks a target cell whose nearest source cell lies outside the source grid (and, for
/// `TileTaps::base`, a cell that needs the border path).
const OUTSIDE: u32 = u32::MAX;

/// A tile's source lookups in tile row-major order, computed once and applied to every layer.
struct TileTaps {
    /// Nearest source cell of each tile cell, or OUTSIDE.
    nearest: Vec<u32>,
    /// Bilinear only: top-left neighbour index, or OUTSIDE when not all four neighbours are
    /// inside the grid (then `coords` drives the border path).
    base: Vec<u32>,
    /// Bilinear only: fractional offsets towards the next column and row.
    frac: Vec<(f32, f32)>,
    /// Bilinear only: continuous source coordinates shifted onto cell centres.
    coords: Vec<(f64, f64)>,
}

fn resample_layers(
    src: &GridGeometry,
    dst: &GridGeometry,
    interpolation: Interpolation,
    inputs: &[(&[f32], f32)],
    outputs: &mut [&mut [f32]],
) {
    let aff = CellAffine::new(src, dst);
    let (sc, sr) = (src.cols() as f64, src.rows() as f64);
    let (scols, srows) = (src.cols(), src.rows());
    let (rows, cols) = (dst.rows(), dst.cols());
    let bilinear = interpolation == Interpolation::Bilinear;
    let n = TILE * TILE;
    let mut taps = TileTaps {
        nearest: Vec::with_capacity(n),
        base: Vec::with_capacity(n),
        frac: Vec::with_capacity(n),
        coords: Vec::with_capacity(n),
    };
    for tr in (0..rows).step_by(TILE) {
        let tile_rows = TILE.min(rows - tr);
        for tc in (0..cols).step_by(TILE) {
            let w = TILE.min(cols - tc);
            taps.nearest.clear();
            taps.base.clear();
            taps.frac.clear();
            taps.coords.clear();
            for r in tr..tr + tile_rows {
                let (mut cs, mut rs) = aff.at(r, tc);
                for _ in 0..w {
                    let inside = cs >= 0.0 && rs >= 0.0 && cs < sc && rs < sr;
                    taps.nearest.push(if inside {
                        (rs as usize * scols + cs as usize) as u32
                    } else {
                        OUTSIDE
                    });
                    if bilinear {
                        // Cell centres sit at integer + 0.5; shift them onto integers.
                        let (u, v) = (cs - 0.5, rs - 0.5);
                        let (c0, r0) = (u.floor(), v.floor());
                        taps.frac.push(((u - c0) as f32, (v - r0) as f32));
                        let interior = inside
                            && c0 >= 0.0
                            && r0 >= 0.0
                            && (c0 as usize) + 1 < scols
                            && (r0 as usize) + 1 < srows;
                        taps.base.push(if interior {
                            (r0 as usize * scols + c0 as usize) as u32
                        } else {
                            OUTSIDE
                        });
                        taps.coords.push((u, v));
                    }
                    cs += aff.dc.0;
                    rs += aff.dc.1;
                }
            }
            for ((data, dz), out) in inputs.iter().zip(outputs.iter_mut()) {
                for k in 0..tile_rows {
                    let start = (tr + k) * cols + tc;
                    let row = &mut out[start..start + w];
                    let span = k * w..(k + 1) * w;
                    if bilinear {
                        apply_bilinear(&taps, span, data, *dz, scols, srows, row);
                    } else {
                        for (o, &j) in row.iter_mut().zip(&taps.nearest[span]) {
                            *o = if j == OUTSIDE {
                                f32::NAN
                            } else {
                                data[j as usize] + dz
                            };
                        }
                    }
                }
            }
        }
    }
}

fn apply_bilinear(
    taps: &TileTaps,
    span: std::ops::Range<usize>,
    data: &[f32],
    dz: f32,
    scols: usize,
    srows: usize,
    row: &mut [f32],
) {
    for (o, k) in row.iter_mut().zip(span) {
        let nearest = taps.nearest[k];
        if nearest == OUTSIDE {
            *o = f32::NAN;
            continue;
        }
        let (fx, fy) = taps.frac[k];
        let w = [
            (1.0 - fx) * (1.0 - fy),
            fx * (1.0 - fy),
            (1.0 - fx) * fy,
            fx * fy,
        ];
        let nearest = data[nearest as usize];
        let base = taps.base[k];
        *o = if base != OUTSIDE {
            let j = base as usize;
            let n = [data[j], data[j + 1], data[j + scols], data[j + scols + 1]];
            let sum = w[0] * n[0] + w[1] * n[1] + w[2] * n[2] + w[3] * n[3];
            // A NaN sum means some neighbour is unknown: only then take the slow path.
            if sum.is_nan() {
                known_average(&n, &w, nearest, dz)
            } else {
                sum + dz
            }
        } else {
            // Border: neighbours outside the grid count as unknown.
            let (u, v) = taps.coords[k];
            let (c0, r0) = (u.floor() as isize, v.floor() as isize);
            let mut n = [f32::NAN; 4];
            for (slot, (dr, dc)) in n.iter_mut().zip([(0, 0), (0, 1), (1, 0), (1, 1)]) {
                let (rr, cc) = (r0 + dr, c0 + dc);
                if rr >= 0 && cc >= 0 && (rr as usize) < srows && (cc as usize) < scols {
                    *slot = data[rr as usize * scols + cc as usize];
                }
            }
            known_average(&n, &w, nearest, dz)
        };
    }
}

/// Bilinear over the known neighbours only, renormalised; unknown when the nearest is unknown.
#[inline]
fn known_average(n: &[f32; 4], w: &[f32; 4], nearest: f32, dz: f32) -> f32 {
    if nearest.is_nan() {
        return f32::NAN;
    }
    let (mut acc, mut wsum) = (0.0f32, 0.0f32);
    for (v, wk) in n.iter().zip(w) {
        if !v.is_nan() {
            acc += wk * v;
            wsum += wk;
        }
    }
    // wsum > 0: the nearest neighbour is known and carries weight >= 0.25.
    acc / wsum + dz
}

impl GridMap {
    /// This map's layers resampled onto `target` (same timestamp). Height layers are shifted by
    /// the difference of the frames' origin heights so that they keep their absolute meaning.
    pub fn resample(&self, target: &GridGeometry, interpolation: Interpolation) -> GridMap {
        let mut out = GridMap::new(*target, self.timestamp_ns());
        for layer in self.layers() {
            // Names come from a map that already has them unique, so this cannot fail. Zeroed
            // pages come cheaply from the allocator and every cell is overwritten anyway.
            let added = out.add_layer(layer.name(), layer.kind(), 0.0);
            debug_assert!(added.is_ok());
        }
        self.resample_layers_into(&mut out, interpolation);
        out
    }

    /// Resamples into an existing map, reusing its buffers (no allocation in steady state):
    /// every layer of `out` that this map also has is overwritten, cells without a source
    /// become NaN; `out`'s other layers are left as they are. Returns how many layers were written.
    pub fn resample_into(&self, out: &mut GridMap, interpolation: Interpolation) -> usize {
        out.set_timestamp_ns(self.timestamp_ns());
        self.resample_layers_into(out, interpolation)
    }

    fn resample_layers_into(&self, out: &mut GridMap, interpolation: Interpolation) -> usize {
        let src = *self.geometry();
        let dst = *out.geometry();
        let dz = (src.center().z - dst.center().z) as f32;
        let mut inputs: Vec<(&[f32], f32)> = Vec::new();
        let mut outputs: Vec<&mut [f32]> = Vec::new();
        for layer in out.layers_iter_mut() {
            if let Ok(input) = self.layer_info(layer.name()) {
                let shift = if input.kind() == LayerKind::Height {
                    dz
                } else {
                    0.0
                };
                inputs.push((input.data(), shift));
                // Every cell is written below (NaN where there is no source).
                outputs.push(layer.data_mut());
            }
        }
        resample_layers(&src, &dst, interpolation, &inputs, &mut outputs);
        inputs.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::MapFrame;
    use crate::pose::PlanarPose;

    fn index_map(center: PlanarPose, frame: MapFrame) -> GridMap {
        let g = GridGeometry::new(60, 80, 0.25, center, frame).unwrap();
        let mut m = GridMap::new(g, 1);
        let rows: Vec<f32> = (0..g.len()).map(|i| (i / g.cols()) as f32).collect();
        let cols: Vec<f32> = (0..g.len()).map(|i| (i % g.cols()) as f32).collect();
        m.add_layer_data("row", LayerKind::Scalar, rows).unwrap();
        m.add_layer_data("col", LayerKind::Scalar, cols).unwrap();
        m
    }

    #[test]
    fn identity_resample_is_exact() {
        let m = index_map(PlanarPose::new(1.0, 2.0, 0.0, 0.3), MapFrame::RobotCentric);
        for interp in [Interpolation::Nearest, Interpolation::Bilinear] {
            let r = m.resample(m.geometry(), interp);
            for name in ["row", "col"] {
                let (a, b) = (m.layer(name).unwrap(), r.layer(name).unwrap());
                assert!(
                    a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4),
                    "{interp:?}"
                );
            }
        }
    }

    #[test]
    fn round_trip_keeps_known_cells_within_one_cell() {
        let a = index_map(PlanarPose::new(5.0, -4.0, 0.0, 0.0), MapFrame::YawFixed);
        let other = GridGeometry::new(
            70,
            70,
            0.25,
            PlanarPose::new(6.3, -3.1, 0.0, 0.61),
            MapFrame::RobotCentric,
        )
        .unwrap();
        for interp in [Interpolation::Nearest, Interpolation::Bilinear] {
            let back = a.resample(&other, interp).resample(a.geometry(), interp);
            let (rows, cols) = (back.layer("row").unwrap(), back.layer("col").unwrap());
            let g = a.geometry();
            let mut known = 0;
            for r in 0..g.rows() {
                for c in 0..g.cols() {
                    let i = g.index(r, c);
                    if rows[i].is_nan() {
                        assert!(cols[i].is_nan());
                        continue;
                    }
                    known += 1;
                    assert!(
                        (rows[i] - r as f32).abs() <= 1.0,
                        "{interp:?} row at ({r},{c})"
                    );
                    assert!(
                        (cols[i] - c as f32).abs() <= 1.0,
                        "{interp:?} col at ({r},{c})"
                    );
                }
            }
            // The rotated frame covers most of the source: the round trip keeps most cells.
            assert!(known > g.len() / 2, "{interp:?}: only {known} known");
            assert!(
                known < g.len(),
                "corners outside the rotated frame must be unknown"
            );
        }
    }

    #[test]
    fn unknown_stays_unknown() {
        let g = GridGeometry::new(40, 40, 0.5, PlanarPose::default(), MapFrame::YawFixed).unwrap();
        let mut m = GridMap::new(g, 0);
        let data = m.add_layer("v", LayerKind::Scalar, 1.0).unwrap();
        // A 10x10 unknown block in the middle.
        for r in 15..25 {
            for c in 15..25 {
                data[r * 40 + c] = f32::NAN;
            }
        }
        let shifted = g
            .with_center(PlanarPose::new(0.5 * 3.0, 0.0, 0.0, 0.0))
            .unwrap();
        for interp in [Interpolation::Nearest, Interpolation::Bilinear] {
            let out = m.resample(&shifted, interp);
            let v = out.layer("v").unwrap();
            for r in 0..40 {
                for c in 0..40 {
                    let sc = c + 3; // Target column c sits on source column c + 3.
                    let expect_nan = sc >= 40 || ((15..25).contains(&r) && (15..25).contains(&sc));
                    assert_eq!(v[r * 40 + c].is_nan(), expect_nan, "{interp:?} ({r},{c})");
                    if !expect_nan {
                        assert_eq!(v[r * 40 + c], 1.0);
                    }
                }
            }
        }
    }

    #[test]
    fn resample_into_reuses_and_matches() {
        let a = index_map(PlanarPose::new(5.0, -4.0, 0.0, 0.0), MapFrame::YawFixed);
        let g = GridGeometry::new(
            50,
            50,
            0.3,
            PlanarPose::new(6.0, -3.0, 0.0, 1.0),
            MapFrame::RobotCentric,
        )
        .unwrap();
        let fresh = a.resample(&g, Interpolation::Bilinear);
        let mut reused = GridMap::new(g, 0);
        reused.add_layer("col", LayerKind::Scalar, 123.0).unwrap();
        reused.add_layer("extra", LayerKind::Scalar, 7.0).unwrap();
        assert_eq!(a.resample_into(&mut reused, Interpolation::Bilinear), 1);
        let (x, y) = (fresh.layer("col").unwrap(), reused.layer("col").unwrap());
        assert!(x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()));
        assert!(reused.layer("extra").unwrap().iter().all(|&v| v == 7.0));
        assert_eq!(reused.timestamp_ns(), a.timestamp_ns());
    }

    #[test]
    fn bilinear_interpolates_between_centres() {
        let g = GridGeometry::new(1, 4, 1.0, PlanarPose::default(), MapFrame::YawFixed).unwrap();
        let mut m = GridMap::new(g, 0);
        m.add_layer_data("v", LayerKind::Scalar, vec![0.0, 10.0, 20.0, 30.0])
            .unwrap();
        // Shift by a quarter cell: values move a quarter of the way to the next centre.
        let t = g.with_center(PlanarPose::new(0.25, 0.0, 0.0, 0.0)).unwrap();
        let v = m.resample(&t, Interpolation::Bilinear);
        let v = v.layer("v").unwrap();
        assert!((v[0] - 2.5).abs() < 1e-5 && (v[1] - 12.5).abs() < 1e-5);
        assert!((v[2] - 22.5).abs() < 1e-5, "{v:?}");
        // The last cell's right neighbour is outside: renormalised to the known one.
        assert!((v[3] - 30.0).abs() < 1e-5, "{v:?}");
    }

    #[test]
    fn height_layers_follow_frame_height() {
        let g = GridGeometry::new(
            8,
            8,
            0.5,
            PlanarPose::new(0.0, 0.0, 2.0, 0.0),
            MapFrame::YawFixed,
        )
        .unwrap();
        let mut m = GridMap::new(g, 0);
        m.add_layer("elevation", LayerKind::Height, 1.0).unwrap();
        m.add_layer("risk", LayerKind::Scalar, 0.3).unwrap();
        let t = g.with_center(PlanarPose::new(0.0, 0.0, 0.5, 0.0)).unwrap();
        let out = m.resample(&t, Interpolation::Nearest);
        assert!(out.layer("elevation").unwrap().iter().all(|&v| v == 2.5));
        assert!(out.layer("risk").unwrap().iter().all(|&v| v == 0.3));
    }

    #[test]
    fn resolution_change_maps_extent() {
        // 0.2 m source, 0.4 m target covering the same area: every target cell is known.
        let src =
            GridGeometry::new(100, 100, 0.2, PlanarPose::default(), MapFrame::YawFixed).unwrap();
        let dst =
            GridGeometry::new(50, 50, 0.4, PlanarPose::default(), MapFrame::YawFixed).unwrap();
        let mut m = GridMap::new(src, 0);
        let cols: Vec<f32> = (0..src.len()).map(|i| (i % 100) as f32).collect();
        m.add_layer_data("col", LayerKind::Scalar, cols).unwrap();
        let out = m.resample(&dst, Interpolation::Nearest);
        let v = out.layer("col").unwrap();
        assert!(v.iter().all(|x| !x.is_nan()));
        // Target column c centre at source coordinate 2c + 1 exactly: floor picks column 2c + 1.
        assert_eq!(v[0], 1.0);
        assert_eq!(v[49], 99.0);
    }
}
