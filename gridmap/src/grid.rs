//! The BEV grid map type: geometry plus named `f32` layers.

use nalgebra::Point2;

use crate::pose::PlanarPose;

/// Errors from building, accessing and converting grid maps.
#[derive(Debug, thiserror::Error)]
pub enum GridError {
    /// The grid's size, resolution or pose cannot describe a map.
    #[error("invalid grid geometry: {0}")]
    InvalidGeometry(String),
    /// A layer was requested by a name the map does not have.
    #[error("map has no layer named `{name}`; its layers are [{available}]")]
    UnknownLayer {
        /// The requested name.
        name: String,
        /// The map's layer names, comma-separated.
        available: String,
    },
    /// A layer was added under a name that is already taken.
    #[error("map already has a layer named `{0}`; remove it first or choose another name")]
    DuplicateLayer(String),
    /// A layer's data does not hold one value per cell.
    #[error("layer `{name}` has {got} values but the {rows}x{cols} grid needs {expected}")]
    LayerLength {
        /// Layer name.
        name: String,
        /// Rows of the grid.
        rows: usize,
        /// Columns of the grid.
        cols: usize,
        /// `rows * cols`.
        expected: usize,
        /// Values supplied.
        got: usize,
    },
    /// A cell index outside the grid.
    #[error("cell ({row}, {col}) is outside the {rows}x{cols} grid")]
    CellOutOfBounds {
        /// Requested row.
        row: usize,
        /// Requested column.
        col: usize,
        /// Rows of the grid.
        rows: usize,
        /// Columns of the grid.
        cols: usize,
    },
    /// A protobuf grid or map-set message that cannot be turned into a map.
    #[error("bad {message} message: {reason}")]
    BadMessage {
        /// Message type, e.g. `foxglove.Grid`.
        message: &'static str,
        /// What is wrong and, where it helps, what to do.
        reason: String,
    },
}

/// Orientation of a map's axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MapFrame {
    /// Axes parallel to the odometry frame; the centre follows the vehicle (X-Racer's output).
    YawFixed,
    /// Axes rotated with the vehicle's heading (RoadRunner's prediction frame).
    RobotCentric,
}

/// Physical meaning of a layer's values, so that a change of frame treats them correctly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum LayerKind {
    /// A frame-independent scalar (risk, reliability, counts).
    #[default]
    Scalar,
    /// A height relative to the map frame's origin `z`; resampling shifts it by the frames' dz.
    Height,
}

/// Size, resolution and placement of a grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridGeometry {
    rows: usize,
    cols: usize,
    resolution: f64,
    center: PlanarPose,
    frame: MapFrame,
}

impl GridGeometry {
    /// A grid of `rows x cols` square cells of edge `resolution` metres centred at `center`
    /// (in the odometry frame). For [`MapFrame::YawFixed`] the centre's yaw is set to 0.
    pub fn new(
        rows: usize,
        cols: usize,
        resolution: f64,
        center: PlanarPose,
        frame: MapFrame,
    ) -> Result<Self, GridError> {
        if rows == 0 || cols == 0 {
            return Err(GridError::InvalidGeometry(format!(
                "{rows}x{cols} cells: a map needs at least one row and one column"
            )));
        }
        if rows.checked_mul(cols).is_none_or(|n| n > (1 << 28)) {
            return Err(GridError::InvalidGeometry(format!(
                "{rows}x{cols} cells is too large (limit 2^28 cells per layer)"
            )));
        }
        if !(resolution.is_finite() && resolution > 0.0) {
            return Err(GridError::InvalidGeometry(format!(
                "resolution {resolution} m: it must be a finite positive cell size"
            )));
        }
        if ![center.x, center.y, center.z, center.yaw]
            .iter()
            .all(|v| v.is_finite())
        {
            return Err(GridError::InvalidGeometry(format!(
                "centre pose {center:?} has a non-finite component"
            )));
        }
        let center = match frame {
            MapFrame::YawFixed => center.yaw_fixed(),
            MapFrame::RobotCentric => center,
        };
        Ok(Self {
            rows,
            cols,
            resolution,
            center,
            frame,
        })
    }

    /// A square map of side `size_m` metres (rounded to whole cells), e.g. the paper's
    /// 100 m x 100 m at 0.2 m = 500 x 500 cells.
    pub fn square(
        size_m: f64,
        resolution: f64,
        center: PlanarPose,
        frame: MapFrame,
    ) -> Result<Self, GridError> {
        if !(size_m.is_finite() && size_m > 0.0 && resolution.is_finite() && resolution > 0.0) {
            return Err(GridError::InvalidGeometry(format!(
                "square map of {size_m} m at {resolution} m: both must be finite and positive"
            )));
        }
        let n = (size_m / resolution).round() as usize;
        Self::new(n, n, resolution, center, frame)
    }

    /// Number of rows (along the map's +y).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns (along the map's +x).
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Cells per layer.
    pub fn len(&self) -> usize {
        self.rows * self.cols
    }

    /// Always false: a valid geometry has at least one cell.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Cell edge length, metres.
    pub fn resolution(&self) -> f64 {
        self.resolution
    }

    /// Pose of the grid centre in the odometry frame.
    pub fn center(&self) -> PlanarPose {
        self.center
    }

    /// Orientation convention.
    pub fn frame(&self) -> MapFrame {
        self.frame
    }

    /// The same grid moved to another centre (yaw forced to 0 for yaw-fixed maps).
    pub fn with_center(&self, center: PlanarPose) -> Result<Self, GridError> {
        Self::new(self.rows, self.cols, self.resolution, center, self.frame)
    }

    /// Centre of cell `(row, col)` in the map frame, metres.
    #[inline]
    pub fn cell_center_local(&self, row: usize, col: usize) -> Point2<f64> {
        Point2::new(
            (col as f64 + 0.5 - self.cols as f64 * 0.5) * self.resolution,
            (row as f64 + 0.5 - self.rows as f64 * 0.5) * self.resolution,
        )
    }

    /// Centre of cell `(row, col)` in the odometry frame.
    pub fn cell_center_world(&self, row: usize, col: usize) -> Point2<f64> {
        self.center.to_parent(self.cell_center_local(row, col))
    }

    /// Continuous cell coordinates `(col, row)` of a map-frame point: the centre of cell
    /// `(r, c)` maps to `(c + 0.5, r + 0.5)`.
    #[inline]
    pub fn local_to_cell_coords(&self, p: Point2<f64>) -> (f64, f64) {
        (
            p.x / self.resolution + self.cols as f64 * 0.5,
            p.y / self.resolution + self.rows as f64 * 0.5,
        )
    }

    /// The cell `(row, col)` containing an odometry-frame point, if inside the grid.
    pub fn world_to_cell(&self, p: Point2<f64>) -> Option<(usize, usize)> {
        let (c, r) = self.local_to_cell_coords(self.center.from_parent(p));
        if c >= 0.0 && r >= 0.0 && c < self.cols as f64 && r < self.rows as f64 {
            Some((r as usize, c as usize))
        } else {
            None
        }
    }

    /// Row-major index of cell `(row, col)`.
    #[inline]
    pub fn index(&self, row: usize, col: usize) -> usize {
        row * self.cols + col
    }
}

/// One named layer: a value per cell, row-major, NaN = unknown.
#[derive(Debug, Clone, PartialEq)]
pub struct Layer {
    name: String,
    kind: LayerKind,
    data: Vec<f32>,
}

impl Layer {
    /// Layer name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Physical meaning of the values.
    pub fn kind(&self) -> LayerKind {
        self.kind
    }

    /// Cell values, row-major.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Mutable cell values, row-major.
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// Number of cells with a known (non-NaN) value.
    pub fn known_count(&self) -> usize {
        self.data.iter().filter(|v| !v.is_nan()).count()
    }
}

/// A BEV grid map: geometry, timestamp and named layers.
#[derive(Debug, Clone, PartialEq)]
pub struct GridMap {
    geometry: GridGeometry,
    timestamp_ns: u64,
    layers: Vec<Layer>,
}

impl GridMap {
    /// An empty map (no layers) on `geometry` at time `timestamp_ns` (ns since the Unix epoch).
    pub fn new(geometry: GridGeometry, timestamp_ns: u64) -> Self {
        Self {
            geometry,
            timestamp_ns,
            layers: Vec::new(),
        }
    }

    /// The grid's geometry.
    pub fn geometry(&self) -> &GridGeometry {
        &self.geometry
    }

    /// Time the map describes, ns since the Unix epoch.
    pub fn timestamp_ns(&self) -> u64 {
        self.timestamp_ns
    }

    /// Sets the time the map describes.
    pub fn set_timestamp_ns(&mut self, t: u64) {
        self.timestamp_ns = t;
    }

    /// All layers in insertion order.
    pub fn layers(&self) -> &[Layer] {
        &self.layers
    }

    /// Mutable iteration over all layers (names and kinds stay fixed).
    pub fn layers_iter_mut(&mut self) -> impl Iterator<Item = &mut Layer> {
        self.layers.iter_mut()
    }

    /// Layer names in insertion order.
    pub fn layer_names(&self) -> impl Iterator<Item = &str> {
        self.layers.iter().map(|l| l.name.as_str())
    }

    /// Whether a layer of that name exists.
    pub fn has_layer(&self, name: &str) -> bool {
        self.layers.iter().any(|l| l.name == name)
    }

    /// Adds a layer with every cell set to `fill` and returns its values for writing.
    pub fn add_layer(
        &mut self,
        name: &str,
        kind: LayerKind,
        fill: f32,
    ) -> Result<&mut [f32], GridError> {
        let n = self.geometry.len();
        self.add_layer_data(name, kind, vec![fill; n])?;
        let last = self.layers.len() - 1;
        Ok(&mut self.layers[last].data)
    }

    /// Adds a layer from row-major values; the length must equal the cell count.
    pub fn add_layer_data(
        &mut self,
        name: &str,
        kind: LayerKind,
        data: Vec<f32>,
    ) -> Result<(), GridError> {
        if self.has_layer(name) {
            return Err(GridError::DuplicateLayer(name.to_string()));
        }
        if data.len() != self.geometry.len() {
            return Err(GridError::LayerLength {
                name: name.to_string(),
                rows: self.geometry.rows,
                cols: self.geometry.cols,
                expected: self.geometry.len(),
                got: data.len(),
            });
        }
        self.layers.push(Layer {
            name: name.to_string(),
            kind,
            data,
        });
        Ok(())
    }

    /// Removes a layer and returns it.
    pub fn remove_layer(&mut self, name: &str) -> Result<Layer, GridError> {
        let i = self.layer_index(name)?;
        Ok(self.layers.remove(i))
    }

    /// Position of a layer in [`GridMap::layers`]; resolve once, then use
    /// [`GridMap::layer_at`] in hot loops.
    pub fn layer_index(&self, name: &str) -> Result<usize, GridError> {
        self.layers
            .iter()
            .position(|l| l.name == name)
            .ok_or_else(|| GridError::UnknownLayer {
                name: name.to_string(),
                available: self.layer_names().collect::<Vec<_>>().join(", "),
            })
    }

    /// The layer at a position from [`GridMap::layer_index`].
    pub fn layer_at(&self, index: usize) -> Option<&Layer> {
        self.layers.get(index)
    }

    /// The values of a layer, row-major.
    pub fn layer(&self, name: &str) -> Result<&[f32], GridError> {
        let i = self.layer_index(name)?;
        Ok(&self.layers[i].data)
    }

    /// The layer record (name, kind, values).
    pub fn layer_info(&self, name: &str) -> Result<&Layer, GridError> {
        let i = self.layer_index(name)?;
        Ok(&self.layers[i])
    }

    /// Mutable values of a layer, row-major.
    pub fn layer_mut(&mut self, name: &str) -> Result<&mut [f32], GridError> {
        let i = self.layer_index(name)?;
        Ok(&mut self.layers[i].data)
    }

    /// Mutable access to several layers at once, in the order named (names must differ).
    pub fn layers_mut<const N: usize>(
        &mut self,
        names: [&str; N],
    ) -> Result<[&mut [f32]; N], GridError> {
        let mut idx = [0usize; N];
        for (k, name) in names.iter().enumerate() {
            idx[k] = self.layer_index(name)?;
            if idx[..k].contains(&idx[k]) {
                return Err(GridError::DuplicateLayer((*name).to_string()));
            }
        }
        let mut slots: Vec<Option<&mut [f32]>> = self
            .layers
            .iter_mut()
            .map(|l| Some(l.data.as_mut_slice()))
            .collect();
        let mut out: [Option<&mut [f32]>; N] = std::array::from_fn(|_| None);
        for (k, i) in idx.iter().enumerate() {
            out[k] = slots[*i].take();
        }
        // Every slot was filled from a distinct index above.
        Ok(out.map(|s| s.unwrap_or_default()))
    }

    /// Value of a layer at cell `(row, col)`.
    pub fn get(&self, name: &str, row: usize, col: usize) -> Result<f32, GridError> {
        let g = &self.geometry;
        if row >= g.rows || col >= g.cols {
            return Err(GridError::CellOutOfBounds {
                row,
                col,
                rows: g.rows,
                cols: g.cols,
            });
        }
        Ok(self.layer(name)?[g.index(row, col)])
    }

    /// Value of a layer at the cell containing an odometry-frame point (`None` outside the grid).
    pub fn value_at_world(&self, name: &str, p: Point2<f64>) -> Result<Option<f32>, GridError> {
        let data = self.layer(name)?;
        Ok(self
            .geometry
            .world_to_cell(p)
            .map(|(r, c)| data[self.geometry.index(r, c)]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geom(frame: MapFrame, yaw: f64) -> GridGeometry {
        GridGeometry::new(4, 6, 0.5, PlanarPose::new(10.0, -3.0, 1.0, yaw), frame).unwrap()
    }

    #[test]
    fn geometry_rejects_bad_sizes() {
        let c = PlanarPose::default();
        assert!(GridGeometry::new(0, 5, 0.2, c, MapFrame::YawFixed).is_err());
        assert!(GridGeometry::new(5, 5, 0.0, c, MapFrame::YawFixed).is_err());
        assert!(GridGeometry::new(5, 5, f64::NAN, c, MapFrame::YawFixed).is_err());
        let bad = PlanarPose::new(f64::INFINITY, 0.0, 0.0, 0.0);
        assert!(GridGeometry::new(5, 5, 0.2, bad, MapFrame::YawFixed).is_err());
        let paper = GridGeometry::square(100.0, 0.2, c, MapFrame::RobotCentric).unwrap();
        assert_eq!((paper.rows(), paper.cols()), (500, 500));
    }

    #[test]
    fn yaw_fixed_forces_zero_yaw() {
        assert_eq!(geom(MapFrame::YawFixed, 1.0).center().yaw, 0.0);
        assert_eq!(geom(MapFrame::RobotCentric, 1.0).center().yaw, 1.0);
    }

    #[test]
    fn cell_world_round_trip() {
        let g = geom(MapFrame::RobotCentric, 0.9);
        for r in 0..g.rows() {
            for c in 0..g.cols() {
                assert_eq!(g.world_to_cell(g.cell_center_world(r, c)), Some((r, c)));
            }
        }
        // Columns run along the map's +x: moving one cell along +x from the centre.
        let g0 = geom(MapFrame::YawFixed, 0.0);
        let p = g0.cell_center_world(0, 0);
        assert!((p.x - (10.0 - 1.25)).abs() < 1e-12 && (p.y - (-3.0 - 0.75)).abs() < 1e-12);
        assert_eq!(g0.world_to_cell(Point2::new(100.0, 0.0)), None);
    }

    #[test]
    fn layer_access_and_errors() {
        let mut m = GridMap::new(geom(MapFrame::YawFixed, 0.0), 5);
        m.add_layer("elevation", LayerKind::Height, f32::NAN)
            .unwrap()[3] = 2.0;
        m.add_layer("traversability", LayerKind::Scalar, 0.0)
            .unwrap();
        assert_eq!(m.get("elevation", 0, 3).unwrap(), 2.0);
        let err = m.layer("nope").unwrap_err().to_string();
        assert!(
            err.contains("nope") && err.contains("elevation, traversability"),
            "{err}"
        );
        assert!(matches!(
            m.add_layer("elevation", LayerKind::Height, 0.0),
            Err(GridError::DuplicateLayer(_))
        ));
        assert!(matches!(
            m.add_layer_data("x", LayerKind::Scalar, vec![0.0; 3]),
            Err(GridError::LayerLength {
                expected: 24,
                got: 3,
                ..
            })
        ));
        assert!(matches!(
            m.get("elevation", 4, 0),
            Err(GridError::CellOutOfBounds { .. })
        ));
        let [e, t] = m.layers_mut(["elevation", "traversability"]).unwrap();
        e[0] = 1.0;
        t[0] = 0.5;
        assert_eq!(m.get("traversability", 0, 0).unwrap(), 0.5);
        assert!(m.layers_mut(["elevation", "elevation"]).is_err());
        assert_eq!(m.layer_info("elevation").unwrap().known_count(), 2);
    }
}
