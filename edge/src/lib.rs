//! `rr-edge`, the agent on every vehicle (see `edge/README.md`): it runs X-Racer and the
//! RoadRunner production model on the vehicle's sensor data, publishes the maps over Zenoh and
//! spools what the hub needs into crash-safe MCAP segments.

pub mod agent;
pub mod config;
pub mod frames;
pub mod keys;
pub mod models;
pub mod rollout;
pub mod shadow;
pub mod spool;
pub mod transport;
pub mod upload;
