//! `rr-hub`, the RoadRunner Fleet hub. Today: the content-addressed segment store that the
//! segment ingest (pulling finalised spool segments from the vehicles over Zenoh) writes into.
//!
//! - [`store`]: the content-addressed segment store, staging and quarantine;
//! - [`manifest`]: checks of a vehicle's segment manifest.

mod fsutil;
pub mod manifest;
pub mod store;

pub use store::{Store, StoreError};
