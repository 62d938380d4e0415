//! BEV grid maps, SE(2)/SE(3) frames, resampling and MCAP recording I/O.
//!
//! Every other crate of RoadRunner Fleet exchanges maps as [`GridMap`]: named `f32` layers
//! (NaN = unknown) on a square-cell grid whose centre pose lives in the odometry frame, either
//! yaw-fixed (axes parallel to the odometry frame, as X-Racer publishes) or robot-centric (axes
//! rotated with the vehicle, as RoadRunner predicts).
//!
//! Cell `(row, col)` has its centre at local coordinates
//! `x = (col + 0.5 - cols / 2) * resolution`, `y = (row + 0.5 - rows / 2) * resolution`
//! in the map frame; row-major storage, so columns run along the map's +x and rows along +y,
//! which is also the layout of `foxglove.Grid`.

pub mod convert;
pub mod filter;
pub mod grid;
pub mod image;
pub mod pose;
pub mod recording;
pub mod resample;
pub mod risk;

pub use convert::LayerEncoding;
pub use grid::{GridError, GridGeometry, GridMap, Layer, LayerKind, MapFrame};
pub use pose::PlanarPose;
pub use resample::Interpolation;
