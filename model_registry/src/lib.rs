//! The RoadRunner Fleet model registry (issue 8): immutable, content-addressed, signed model
//! versions with lineage, status, per-group aliases and an append-only audit log, on `sled`.
//!
//! - [`registry`]: [`Registry`], the versions, aliases and audit log of one directory;
//! - [`signing`]: the hub's key file, signing, and the verification the edge runs before it
//!   installs weights (no database);
//! - [`manifest`]: what the signed documents hold ([`VersionManifest`], [`GateReportManifest`]);
//! - [`blobs`]: the content-addressed, crash-safe file store;
//! - [`sled_open`]: opening a sled database a killed process left (registry and hub catalogue).
//!
//! The layout, life cycle, signing format and crash-safety argument are in the crate's
//! `README.md`.

pub mod blobs;
pub mod error;
pub mod manifest;
pub mod registry;
pub mod signing;
pub mod sled_open;

pub use error::RegistryError;
pub use manifest::{
    ARTIFACT_FILES, ARTIFACT_MANIFEST_FILE, ASSIGNMENT_FORMAT, ArtifactFile, GateReportManifest,
    Lineage, ModelAssignment, ParseVersionIdError, VersionId, VersionManifest, WEIGHTS_FILE,
};
pub use registry::{
    AliasEntry, AuditAction, AuditEntry, Finding, Registry, Status, VerifyReport, VersionRecord,
};
pub use signing::{SignedDocument, SignedManifest, SigningError};
