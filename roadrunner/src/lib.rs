//! The RoadRunner network on libtorch (paper Section III-D): the frozen EfficientNet image
//! trunk ([`efficientnet`]), the lift geometry ([`frustum`]) and the BEV pooling splat
//! ([`bev_pool`]). Binaries and tests of this crate find libtorch through the rpath that
//! `build.rs` embeds.

pub mod bev_pool;
pub mod efficientnet;
pub mod frustum;

pub use bev_pool::{BevGrid, BevPoolPlan, PoolError};
pub use efficientnet::{ImageTrunk, TrunkError, TrunkFeatures, Variant, WeightsError};
pub use frustum::{CameraGeometry, FrustumConfig, FrustumError};
