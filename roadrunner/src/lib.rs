//! The RoadRunner network on libtorch (paper Section III-D): the frozen EfficientNet image
//! trunk ([`efficientnet`]), the lift geometry ([`frustum`]), the BEV pooling splat
//! ([`bev_pool`]), the PointPillars LiDAR encoder ([`pointpillars`]), the residual decoders
//! ([`decoder`]) and the whole network ([`model`]). Binaries and tests of this crate find
//! libtorch through the rpath that `build.rs` embeds.

pub mod artifact;
pub mod bev_pool;
pub mod config;
pub mod decoder;
pub mod efficientnet;
pub mod frame;
pub mod frustum;
pub mod lift;
pub mod model;
pub mod pointpillars;
pub mod predictor;
pub mod synthetic;

pub use artifact::{ArtifactError, ModelManifest, TrainingRecord};
pub use bev_pool::{BevGrid, BevPoolPlan, PoolError};
pub use config::{Ablation, ConfigError, DecoderConfig, MedianTarget, ModelConfig, PillarsConfig};
pub use efficientnet::{ImageTrunk, TrunkError, TrunkFeatures, Variant, WeightsError};
pub use frame::{CameraInput, Frame, RgbImage};
pub use frustum::{CameraGeometry, FrustumConfig, FrustumError};
pub use model::{
    FrameFlags, ModelError, NetInput, NetOutput, ParameterCounts, RoadRunnerNet, StageTimes,
};
pub use predictor::{PredictError, Prediction, Predictor};
