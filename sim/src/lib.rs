//! The off-road world simulator: procedural seeded worlds, a vehicle, four cameras, three
//! LiDARs and privileged ground truth.
//!
//! No public off-road dataset is usable for this project, so every test, benchmark and demo runs
//! on worlds from this crate. The simulator knows the true terrain, so X-Racer, the hindsight
//! labels and RoadRunner can each be measured against the truth.
//!
//! Modules: [`scene`] (rays, hits, materials, analytic primitives), [`world`] (procedural
//! ecoregions, tiles, truth), [`camera`] and [`lidar`] (sensor models), [`vehicle`] (motion,
//! path following, odometry).

pub mod camera;
pub mod gallery;
pub mod lidar;
mod random;
pub mod record;
pub mod scene;
pub mod vehicle;
pub mod world;

pub use camera::{Camera, CameraFrame, CameraIntrinsics, CameraRenderer, CameraRig, RenderConfig};
pub use lidar::{Lidar, LidarModel, LidarPoint, LidarRig, LidarScan, SweepTime};
pub use scene::{Hit, Material, Ray, Scene, SemanticClass};
pub use world::{Ecoregion, RouteKind, World, WorldError, WorldId};
