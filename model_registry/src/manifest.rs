//! The signed documents' contents: version ids, lineage, the version manifest and the gate
//! report. Pure data with serde, no database, so the edge can read what it verified.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// The `format` of a [`VersionManifest`].
pub const VERSION_MANIFEST_FORMAT: &str = "rr-registry/1";
/// The `format` of a [`GateReportManifest`]; differs from the version manifest's so that one
/// signed document can never be passed off as the other.
pub const GATE_REPORT_FORMAT: &str = "rr-registry-gate/1";
/// The `format` of a [`ModelAssignment`] (distinct again, for the same reason).
pub const ASSIGNMENT_FORMAT: &str = "rr-assignment/1";
/// The weights file of a model artifact directory (as `rr-train fit --out` writes it).
pub const WEIGHTS_FILE: &str = "weights.safetensors";
/// The manifest file of a model artifact directory.
pub const ARTIFACT_MANIFEST_FILE: &str = "manifest.json";
/// The files the registry stores of an artifact, in the order of [`VersionManifest::files`].
pub const ARTIFACT_FILES: [&str; 2] = [WEIGHTS_FILE, ARTIFACT_MANIFEST_FILE];

/// A model version: a number assigned once, in order, shown as `v1`, `v2`, ….
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct VersionId(pub u64);

impl VersionId {
    /// The big-endian key of this version in the database (keys sort as numbers).
    pub fn key(self) -> [u8; 8] {
        self.0.to_be_bytes()
    }
}

impl fmt::Display for VersionId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "v{}", self.0)
    }
}

/// Why a string is not a version id.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0:?} is not a model version: write it as v7 or 7 (versions start at v1)")]
pub struct ParseVersionIdError(pub String);

impl FromStr for VersionId {
    type Err = ParseVersionIdError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let digits = s.strip_prefix('v').unwrap_or(s);
        if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
            return Err(ParseVersionIdError(s.to_string()));
        }
        match digits.parse::<u64>() {
            Ok(n) if n > 0 => Ok(VersionId(n)),
            _ => Err(ParseVersionIdError(s.to_string())),
        }
    }
}

/// Where a version comes from; fixed when the version is begun.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lineage {
    /// The dataset snapshot it is trained on (`hindsight` snapshot id).
    pub dataset_snapshot: String,
    /// The version it was fine-tuned from or replaces, if any (must exist when begun).
    pub parent: Option<VersionId>,
    /// The training job's configuration, as given (JSON; `null` when none was given).
    pub training_config: serde_json::Value,
    /// The code that trains it (crate version and git commit).
    pub code_version: String,
}

/// One stored file of an artifact.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ArtifactFile {
    /// Its name in the artifact directory ([`WEIGHTS_FILE`] or [`ARTIFACT_MANIFEST_FILE`]).
    pub name: String,
    /// SHA-256 of its bytes, lowercase hex: also the name of its blob.
    pub sha256: String,
    /// Its size in bytes.
    pub bytes: u64,
}

/// The signed, immutable description of a registered version. Serialized with serde_json in
/// exactly this field order; the signature covers the serialized bytes as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VersionManifest {
    /// [`VERSION_MANIFEST_FORMAT`].
    pub format: String,
    /// The version.
    pub version: VersionId,
    /// When it was registered, seconds since the Unix epoch.
    pub created_unix_s: u64,
    /// Where it comes from.
    pub lineage: Lineage,
    /// The stored artifact files, weights first.
    pub files: Vec<ArtifactFile>,
    /// SHA-256 of the weights file (hex): the model's content id.
    pub weights_sha256: String,
    /// The training job's validation metrics (`training.validation` of the artifact manifest),
    /// or `null` when it scored none.
    pub metrics: serde_json::Value,
    /// The signing key (hex of the ed25519 public key).
    pub key_id: String,
}

impl VersionManifest {
    /// The stored file named `name`, if the manifest lists it.
    pub fn file(&self, name: &str) -> Option<&ArtifactFile> {
        self.files.iter().find(|f| f.name == name)
    }
}

/// The signed gate decision on a version, bound to its id and weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GateReportManifest {
    /// [`GATE_REPORT_FORMAT`].
    pub format: String,
    /// The version judged.
    pub version: VersionId,
    /// The weights judged (the version manifest's `weights_sha256`).
    pub weights_sha256: String,
    /// The verdict: `true` moves the version to Validated, `false` to Rejected.
    pub validated: bool,
    /// Why, in words.
    pub reason: String,
    /// When the report was attached, seconds since the Unix epoch.
    pub created_unix_s: u64,
    /// The gate's report as given (JSON).
    pub report: serde_json::Value,
    /// The signing key (hex of the ed25519 public key).
    pub key_id: String,
}

/// What the hub tells the vehicles of one rollout group to run (issue 9), published signed on
/// `hub/assignments/<group>`: the production model, and the candidate to run in shadow mode
/// beside it. Edges verify the signature and ignore an assignment whose `audit_seq` is below
/// the last one they applied, so a replayed old assignment cannot roll a vehicle back.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelAssignment {
    /// [`ASSIGNMENT_FORMAT`].
    pub format: String,
    /// The rollout group.
    pub group: String,
    /// The model whose maps the vehicles publish; `None`: X-Racer only.
    pub production: Option<VersionId>,
    /// The model run in shadow mode beside production; `None`: no shadow.
    pub candidate: Option<VersionId>,
    /// The registry audit sequence number of the latest alias move this reflects (0: none);
    /// never decreases for a group.
    pub audit_seq: u64,
    /// When the hub signed it, milliseconds since the Unix epoch.
    pub issued_unix_ms: u64,
    /// The signing key (hex of the ed25519 public key).
    pub key_id: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn version_ids_parse_with_or_without_v_and_display_with_v() {
        assert_eq!("v7".parse::<VersionId>(), Ok(VersionId(7)));
        assert_eq!("7".parse::<VersionId>(), Ok(VersionId(7)));
        assert_eq!(VersionId(12).to_string(), "v12");
        for bad in [
            "",
            "v",
            "v0",
            "0",
            "-1",
            "v+3",
            "x7",
            "7.0",
            "99999999999999999999",
        ] {
            assert!(bad.parse::<VersionId>().is_err(), "{bad:?} parsed");
        }
    }

    #[test]
    fn version_keys_sort_as_numbers() {
        assert!(VersionId(9).key() < VersionId(10).key());
        assert!(VersionId(255).key() < VersionId(256).key());
    }
}
