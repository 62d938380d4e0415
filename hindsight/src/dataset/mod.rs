//! Versioned training datasets: recordings (sensor data plus X-Racer maps, as the edge spools
//! them) turned into samples (paper Section III-C and IV-A), written as content-addressed shards
//! and immutable snapshots identified by a content hash.
//!
//! - [`drive`]: reading one drive: odometry, extrinsics, sample times, the sensor data at a time.
//! - [`shard`]: the on-disk shard format (safetensors) and its reader.
//! - [`snapshot`]: manifests, splits, the content hash and the per-recording cache that lets a
//!   new snapshot share the unchanged shards of an earlier one.
//! - [`weights`]: the paper's loss-weight histograms (Section III-E).
//! - [`build`]: the builder behind `rr-dataset build`.
//!
//! The on-disk layout is documented in `hindsight/DATASET.md`.

pub mod build;
pub mod drive;
pub mod shard;
pub mod snapshot;
pub mod weights;

use std::path::{Path, PathBuf};

use gridmap::recording::RecordingError;

use crate::HindsightError;

pub use build::{
    BuildConfig, BuildReport, DriveInput, LabelledDrive, SplitRule, assemble_snapshot,
    build_snapshot, drive_content_sha256, label_drive,
};
pub use shard::{SampleData, Shard};
pub use snapshot::{Manifest, Snapshot, Split};
pub use weights::{LossWeights, WeightHistogram};

/// Version tag of the shard and manifest format; bumped on any incompatible change.
pub const FORMAT: &str = "rr-dataset/1";

/// Factor of the prior-elevation normalisation (paper Section III-D: scaled by 0.05, then
/// clipped to [-1, 1], i.e. ±20 m).
pub const ELEVATION_SCALE: f32 = 0.05;

/// The normalised elevation of paper Section III-D: `clip(0.05 · e, −1, 1)`; unknown stays NaN.
pub fn normalise_elevation(e: f32) -> f32 {
    (e * ELEVATION_SCALE).clamp(-1.0, 1.0)
}

/// Errors of dataset building and reading.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A recording could not be read.
    #[error("{path}: {source}")]
    Recording {
        /// The recording.
        path: PathBuf,
        /// What failed.
        #[source]
        source: RecordingError,
    },
    /// An input recording lacks what a dataset needs.
    #[error("{path}: {reason}")]
    Input {
        /// The recording.
        path: PathBuf,
        /// What is missing or wrong, and what to do.
        reason: String,
    },
    /// A file of the dataset store could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What failed.
        #[source]
        source: std::io::Error,
    },
    /// A shard or manifest is damaged or not in this format.
    #[error("{path}: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// No snapshot matches the id.
    #[error(
        "no snapshot `{id}` under {root} (run `rr-dataset list --root {root}` to see the snapshots)"
    )]
    UnknownSnapshot {
        /// The dataset store.
        root: PathBuf,
        /// The id or prefix asked for.
        id: String,
    },
    /// A settings value is invalid.
    #[error("invalid dataset settings: {0}")]
    Config(String),
    /// The hindsight fusion failed on valid input.
    #[error(transparent)]
    Hindsight(#[from] HindsightError),
}

impl DatasetError {
    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.into();
        move |source| DatasetError::Io { path, source }
    }

    pub(crate) fn format(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        DatasetError::Format {
            path: path.into(),
            reason: reason.into(),
        }
    }
}

/// Writes `bytes` to `path` so that a crash leaves either the old state or the whole file: a
/// temporary file beside it, fsynced, renamed over, and the directory fsynced, since the hub
/// records snapshots and labels in its catalogue only after they are on disk. `read_only`
/// marks immutable files (snapshots).
pub(crate) fn write_durably(
    path: &Path,
    bytes: &[u8],
    read_only: bool,
) -> Result<(), DatasetError> {
    use std::io::Write;
    let dir = path.parent().unwrap_or_else(|| Path::new("."));
    std::fs::create_dir_all(dir).map_err(DatasetError::io(dir))?;
    let name = path
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().to_string());
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let mut f = std::fs::File::create(&tmp).map_err(DatasetError::io(&tmp))?;
    f.write_all(bytes).map_err(DatasetError::io(&tmp))?;
    f.sync_all().map_err(DatasetError::io(&tmp))?;
    drop(f);
    if read_only {
        let mut perms = std::fs::metadata(&tmp)
            .map_err(DatasetError::io(&tmp))?
            .permissions();
        perms.set_readonly(true);
        std::fs::set_permissions(&tmp, perms).map_err(DatasetError::io(&tmp))?;
    }
    std::fs::rename(&tmp, path).map_err(DatasetError::io(path))?;
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(DatasetError::io(dir))
}

/// Lower-case hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    hex(&sha2::Sha256::digest(bytes))
}

pub(crate) fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write;
    bytes.iter().fold(String::with_capacity(64), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalisation_scales_and_clips() {
        assert_eq!(normalise_elevation(2.0), 0.1);
        assert_eq!(normalise_elevation(-40.0), -1.0);
        assert_eq!(normalise_elevation(25.0), 1.0);
        assert!(normalise_elevation(f32::NAN).is_nan());
    }

    #[test]
    fn sha256_matches_the_standard_vector() {
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }
}
