//! The common odometry-aligned cell lattice of one drive's X-Racer maps.
//!
//! X-Racer centres every yaw-fixed map on a voxel-column corner (`xracer::XRacer::maps`), so all
//! maps of a drive share one lattice: placing a map in it is an integer cell offset, and fusing
//! maps there needs no interpolation (paper Algorithm 1, "Transform", done exactly).

use gridmap::{GridGeometry, MapFrame, PlanarPose};

use crate::HindsightError;

/// Largest distance, in cells, of a map's corner from the lattice before it is rejected as off
/// the lattice: far below any real misplacement, far above `f64` rounding of centres.
const LATTICE_TOLERANCE_CELLS: f64 = 1e-3;

/// A rectangle of lattice cells: columns `col0 ..` along odometry x, rows `row0 ..` along y.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CellRect {
    /// First lattice column.
    pub col0: i64,
    /// First lattice row.
    pub row0: i64,
    /// Number of columns.
    pub cols: usize,
    /// Number of rows.
    pub rows: usize,
}

impl CellRect {
    /// One past the last column.
    pub fn col_end(&self) -> i64 {
        self.col0 + self.cols as i64
    }

    /// One past the last row.
    pub fn row_end(&self) -> i64 {
        self.row0 + self.rows as i64
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        self.rows * self.cols
    }

    /// Whether the rectangle holds no cell.
    pub fn is_empty(&self) -> bool {
        self.rows == 0 || self.cols == 0
    }

    /// The smallest rectangle holding both.
    pub fn union(&self, other: &CellRect) -> CellRect {
        let col0 = self.col0.min(other.col0);
        let row0 = self.row0.min(other.row0);
        CellRect {
            col0,
            row0,
            cols: (self.col_end().max(other.col_end()) - col0) as usize,
            rows: (self.row_end().max(other.row_end()) - row0) as usize,
        }
    }

    /// The common cells, if any.
    pub fn intersect(&self, other: &CellRect) -> Option<CellRect> {
        let col0 = self.col0.max(other.col0);
        let row0 = self.row0.max(other.row0);
        let col_end = self.col_end().min(other.col_end());
        let row_end = self.row_end().min(other.row_end());
        (col0 < col_end && row0 < row_end).then(|| CellRect {
            col0,
            row0,
            cols: (col_end - col0) as usize,
            rows: (row_end - row0) as usize,
        })
    }

    /// Whether every cell of `other` lies inside.
    pub fn contains(&self, other: &CellRect) -> bool {
        other.col0 >= self.col0
            && other.row0 >= self.row0
            && other.col_end() <= self.col_end()
            && other.row_end() <= self.row_end()
    }

    /// The rectangle grown by `cells` on every side.
    pub fn expanded(&self, cells: usize) -> CellRect {
        CellRect {
            col0: self.col0 - cells as i64,
            row0: self.row0 - cells as i64,
            cols: self.cols + 2 * cells,
            rows: self.rows + 2 * cells,
        }
    }
}

/// The lattice: cell `(col i, row j)` spans `x ∈ [(i + ox)·res, (i + 1 + ox)·res)` and likewise
/// in y, in the odometry frame; `(ox, oy)` is fixed by the drive's first map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lattice {
    resolution: f64,
    offset: (f64, f64),
}

impl Lattice {
    /// The lattice a yaw-fixed map lies on.
    pub fn of(geometry: &GridGeometry) -> Result<Self, HindsightError> {
        if geometry.frame() != MapFrame::YawFixed {
            return Err(HindsightError::NotYawFixed);
        }
        let res = geometry.resolution();
        let (u, v) = corner_coords(geometry, res);
        Ok(Self {
            resolution: res,
            offset: (u - u.round(), v - v.round()),
        })
    }

    /// Cell edge length, metres.
    pub fn resolution(&self) -> f64 {
        self.resolution
    }

    /// Where a map lies on this lattice; maps of another resolution, orientation or cell phase
    /// are rejected rather than resampled, so that no label is ever interpolated silently.
    pub fn place(&self, geometry: &GridGeometry) -> Result<CellRect, HindsightError> {
        if geometry.frame() != MapFrame::YawFixed {
            return Err(HindsightError::NotYawFixed);
        }
        let res = geometry.resolution();
        if (res - self.resolution).abs() > 1e-9 * self.resolution {
            return Err(HindsightError::ResolutionMismatch {
                expected_m: self.resolution,
                got_m: res,
            });
        }
        let (u, v) = corner_coords(geometry, self.resolution);
        let (u, v) = (u - self.offset.0, v - self.offset.1);
        let (du, dv) = (u - u.round(), v - v.round());
        if du.abs() > LATTICE_TOLERANCE_CELLS || dv.abs() > LATTICE_TOLERANCE_CELLS {
            return Err(HindsightError::OffLattice {
                offset_cells: (du, dv),
            });
        }
        Ok(CellRect {
            col0: u.round() as i64,
            row0: v.round() as i64,
            cols: geometry.cols(),
            rows: geometry.rows(),
        })
    }

    /// The lattice cell holding an odometry-frame point, as `(col, row)`.
    pub fn cell_of(&self, x: f64, y: f64) -> (i64, i64) {
        (
            (x / self.resolution - self.offset.0).floor() as i64,
            (y / self.resolution - self.offset.1).floor() as i64,
        )
    }

    /// The yaw-fixed grid geometry of a lattice rectangle, with its origin at height 0 so that
    /// height layers on it are odometry-frame heights.
    pub fn geometry_of(&self, rect: &CellRect) -> Result<GridGeometry, HindsightError> {
        let res = self.resolution;
        let cx = (rect.col0 as f64 + rect.cols as f64 * 0.5 + self.offset.0) * res;
        let cy = (rect.row0 as f64 + rect.rows as f64 * 0.5 + self.offset.1) * res;
        Ok(GridGeometry::new(
            rect.rows,
            rect.cols,
            res,
            PlanarPose::new(cx, cy, 0.0, 0.0),
            MapFrame::YawFixed,
        )?)
    }
}

/// Continuous lattice coordinates (in cells, before the phase offset) of a map's cell (0, 0)
/// corner.
fn corner_coords(geometry: &GridGeometry, res: f64) -> (f64, f64) {
    let c = geometry.center();
    (
        c.x / res - geometry.cols() as f64 * 0.5,
        c.y / res - geometry.rows() as f64 * 0.5,
    )
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn yaw_fixed(rows: usize, cols: usize, res: f64, x: f64, y: f64) -> GridGeometry {
        GridGeometry::new(
            rows,
            cols,
            res,
            PlanarPose::new(x, y, 0.0, 0.0),
            MapFrame::YawFixed,
        )
        .unwrap()
    }

    #[test]
    fn xracer_style_maps_share_integer_offsets() {
        let g0 = yaw_fixed(10, 10, 0.2, 0.0, 0.0);
        let lattice = Lattice::of(&g0).unwrap();
        assert_eq!(
            lattice.place(&g0).unwrap(),
            CellRect {
                col0: -5,
                row0: -5,
                cols: 10,
                rows: 10
            }
        );
        // Centre at vehicle cell (vx, vy) = (7, -3), as X-Racer places it.
        let g1 = yaw_fixed(10, 12, 0.2, 7.0 * 0.2, -3.0 * 0.2);
        let r = lattice.place(&g1).unwrap();
        assert_eq!((r.col0, r.row0, r.cols, r.rows), (1, -8, 12, 10));
        // The geometry of a placed rectangle is the map's own geometry.
        let back = lattice.geometry_of(&r).unwrap();
        assert!((back.center().x - g1.center().x).abs() < 1e-12);
        assert!((back.center().y - g1.center().y).abs() < 1e-12);
        assert_eq!(lattice.cell_of(0.01, -0.01), (0, -1));
    }

    #[test]
    fn odd_maps_define_a_half_cell_phase() {
        let g0 = yaw_fixed(5, 5, 0.5, 0.0, 0.0);
        let lattice = Lattice::of(&g0).unwrap();
        // Corner at -2.5 cells: phase 0.5, first column -3.
        assert_eq!(lattice.place(&g0).unwrap().col0, -3);
        let g1 = yaw_fixed(5, 5, 0.5, 1.0, 0.5);
        let r = lattice.place(&g1).unwrap();
        assert_eq!((r.col0, r.row0), (-1, -2));
        assert_eq!(lattice.geometry_of(&r).unwrap().center(), g1.center());
        // An even map centred on a cell corner is half a cell off this lattice.
        let g2 = yaw_fixed(4, 4, 0.5, 0.0, 0.0);
        assert!(matches!(
            lattice.place(&g2),
            Err(HindsightError::OffLattice { .. })
        ));
    }

    #[test]
    fn mismatched_maps_are_rejected() {
        let lattice = Lattice::of(&yaw_fixed(10, 10, 0.2, 0.0, 0.0)).unwrap();
        assert!(matches!(
            lattice.place(&yaw_fixed(10, 10, 0.4, 0.0, 0.0)),
            Err(HindsightError::ResolutionMismatch { .. })
        ));
        assert!(matches!(
            lattice.place(&yaw_fixed(10, 10, 0.2, 0.05, 0.0)),
            Err(HindsightError::OffLattice { .. })
        ));
        let rc = GridGeometry::new(
            10,
            10,
            0.2,
            PlanarPose::new(0.0, 0.0, 0.0, 0.3),
            MapFrame::RobotCentric,
        )
        .unwrap();
        assert!(matches!(
            lattice.place(&rc),
            Err(HindsightError::NotYawFixed)
        ));
        assert!(matches!(Lattice::of(&rc), Err(HindsightError::NotYawFixed)));
    }

    #[test]
    fn rect_algebra() {
        let a = CellRect {
            col0: 0,
            row0: 0,
            cols: 4,
            rows: 3,
        };
        let b = CellRect {
            col0: 2,
            row0: -1,
            cols: 5,
            rows: 2,
        };
        assert_eq!(
            a.union(&b),
            CellRect {
                col0: 0,
                row0: -1,
                cols: 7,
                rows: 4
            }
        );
        assert_eq!(
            a.intersect(&b),
            Some(CellRect {
                col0: 2,
                row0: 0,
                cols: 2,
                rows: 1
            })
        );
        let far = CellRect { col0: 10, ..a };
        assert_eq!(a.intersect(&far), None);
        assert!(a.expanded(1).contains(&a) && !a.contains(&a.expanded(1)));
    }
}
