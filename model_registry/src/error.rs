//! The registry's error type.

use std::io;
use std::path::PathBuf;

use crate::manifest::VersionId;
use crate::signing::SigningError;

/// Why a registry operation failed; each message names what, where and what to do.
#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    /// A file or directory could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The error.
        source: io::Error,
    },
    /// The database failed.
    #[error("registry database {path}: {source}")]
    Database {
        /// The database directory.
        path: PathBuf,
        /// The error.
        source: sled::Error,
    },
    /// A directory is not a registry this build reads.
    #[error("{path}: {problem}")]
    Layout {
        /// The registry directory.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// A database record cannot be decoded.
    #[error(
        "registry record {what} is corrupt: {problem}; run `rr-registry verify` and restore the database from a backup"
    )]
    CorruptRecord {
        /// Which record.
        what: String,
        /// What is wrong.
        problem: String,
    },
    /// The registry was opened with another key than the one it signs with.
    #[error(
        "registry {path} signs with key {expected}, but was opened with key {actual}: use the registry's own signing key (key rotation is not supported)"
    )]
    KeyMismatch {
        /// The registry directory.
        path: PathBuf,
        /// The key id recorded when the registry was created.
        expected: String,
        /// The key id it was opened with.
        actual: String,
    },
    /// No such version.
    #[error("model version {0} does not exist: `rr-registry list` shows the versions")]
    NoSuchVersion(VersionId),
    /// The lineage names a parent that does not exist.
    #[error("parent version {0} does not exist: give an existing version or none")]
    NoSuchParent(VersionId),
    /// A status change that the life cycle does not allow.
    #[error(
        "model version {version} is {from}; it cannot become {to} (allowed: training -> failed | registered, registered -> validated | rejected)"
    )]
    BadTransition {
        /// The version.
        version: VersionId,
        /// Its status now.
        from: String,
        /// The status asked for.
        to: String,
    },
    /// An artifact directory is missing a file or has a bad manifest.
    #[error("artifact {path}: {problem}")]
    Artifact {
        /// The offending file or directory.
        path: PathBuf,
        /// What is wrong and what to do.
        problem: String,
    },
    /// An artifact's weights do not hash to what its manifest says.
    #[error(
        "artifact {path}: sha256 {actual} does not match the manifest's weights_sha256 {expected}: the artifact is damaged or its files come from different models; write it again"
    )]
    WeightsHashMismatch {
        /// The weights file.
        path: PathBuf,
        /// `weights_sha256` in the artifact manifest.
        expected: String,
        /// The file's sha256.
        actual: String,
    },
    /// The artifact was trained on another snapshot than the version's lineage names.
    #[error(
        "artifact {path}: trained on dataset snapshot {artifact}, but {version} was begun for snapshot {lineage}: register the artifact under a version begun for its snapshot"
    )]
    LineageMismatch {
        /// The artifact manifest.
        path: PathBuf,
        /// The version.
        version: VersionId,
        /// The snapshot in the lineage.
        lineage: String,
        /// The snapshot in the artifact manifest.
        artifact: String,
    },
    /// A stored blob is missing or does not hash to its name.
    #[error("blob {path}: {problem}; run `rr-registry verify` and re-register the version")]
    BadBlob {
        /// The blob file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// A group or alias name outside `[a-z0-9_-]{1,64}`.
    #[error("{what} name {name:?} is invalid: use 1 to 64 of a-z, 0-9, '_' and '-'")]
    InvalidName {
        /// `group` or `alias`.
        what: &'static str,
        /// The name given.
        name: String,
    },
    /// A required text field is empty.
    #[error("{what} must not be empty: say who does this and why")]
    EmptyField {
        /// The field (`actor`, `reason`, …).
        what: &'static str,
    },
    /// An alias may only point at a validated version unless forced.
    #[error(
        "alias {group}/{alias} may only point at a validated version; {version} is {status}: attach a passing gate report first, or force the move"
    )]
    NotValidated {
        /// The group.
        group: String,
        /// The alias.
        alias: String,
        /// The version.
        version: VersionId,
        /// Its status.
        status: String,
    },
    /// The version has no stored artifact (it is training or failed).
    #[error("model version {version} is {status} and has no artifact")]
    NoArtifact {
        /// The version.
        version: VersionId,
        /// Its status.
        status: String,
    },
    /// An export would overwrite a file.
    #[error("{path} exists: export into an empty or new directory")]
    ExportExists {
        /// The file that exists.
        path: PathBuf,
    },
    /// A key or signed document failed.
    #[error(transparent)]
    Signing(#[from] SigningError),
}
