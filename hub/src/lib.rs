//! `rr-hub`, the RoadRunner Fleet hub (see `hub/README.md`). Today: the segment ingest, which
//! pulls finalised spool segments from the vehicles over Zenoh, verifies them and stores them
//! content-addressed and durably before acknowledging them.
//!
//! - [`store`]: the content-addressed segment store, staging and quarantine;
//! - [`ingest`]: the Zenoh puller, one task per online vehicle;
//! - [`manifest`]: checks of a vehicle's segment manifest;
//! - [`config`]: the hub's settings, shared by its services;
//! - [`rollout`]: the rollout controller (assignments, shadow evidence, promotion, rollback);
//! - [`ops`]: the operator queries `rr-fleet` asks (`hub/ops/...`).

pub mod catalogue;
pub mod config;
pub mod distribution;
pub mod executor;
pub mod flywheel;
mod fsutil;
pub mod gate;
pub mod ingest;
pub mod labels;
pub mod manifest;
pub mod ops;
pub mod rollout;
pub mod scheduler;
pub mod store;

pub use config::HubConfig;
pub use ingest::{Ingest, IngestConfig, IngestError, IngestStats};
pub use store::{Store, StoreError};
