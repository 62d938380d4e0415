//! The registry: versions, their status and signed manifests, aliases and the audit log in
//! `sled`, artifact files in the blob store.
//!
//! Every mutation is one sled transaction that also appends its audit entry, followed by a
//! `flush` before the call returns; a registration stores (and fsyncs) its blobs before that
//! transaction, so no record ever names bytes that are not durable.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::fs;
use std::io::{self, Read};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use ed25519_dalek::SigningKey;
use serde::{Deserialize, Serialize};
use sled::Transactional;
use sled::transaction::{
    ConflictableTransactionError, ConflictableTransactionResult, TransactionError,
    TransactionalTree,
};

use crate::blobs::{BlobStore, is_sha256_hex, sync_dir};
use crate::error::RegistryError;
use crate::manifest::{
    ARTIFACT_FILES, ARTIFACT_MANIFEST_FILE, ASSIGNMENT_FORMAT, ArtifactFile, GATE_REPORT_FORMAT,
    GateReportManifest, Lineage, ModelAssignment, VERSION_MANIFEST_FORMAT, VersionId,
    VersionManifest, WEIGHTS_FILE,
};
use crate::signing::{
    SignedDocument, SignedManifest, load_or_create_signing_key, public_key_hex, sign_document,
    verify_gate_report, verify_version_manifest,
};

/// The sled database directory inside a registry directory.
pub const DB_DIR: &str = "registry.sled";
/// The blob store inside a registry directory.
pub const BLOBS_DIR: &str = "blobs/sha256";
/// Temporary files inside a registry directory (emptied by [`Registry::open`]).
pub const TMP_DIR: &str = "tmp";
/// The hub's signing key file inside a registry directory (the CLI's default key).
pub const SIGNING_KEY_FILE: &str = "signing.key";
/// The `format` recorded in the database; a database with another is refused.
pub const REGISTRY_FORMAT: &str = "rr-model-registry/1";
/// The `format` of the model artifacts the registry stores (`rr-train fit --out`).
pub const ARTIFACT_FORMAT: &str = "rr-model/1";
/// The audit actor of version life-cycle steps (begin, register, fail).
pub const REGISTRY_ACTOR: &str = "registry";
/// The audit actor of gate reports.
pub const GATE_ACTOR: &str = "gate";
/// The alias of a rollout group's production model (what its vehicles publish).
pub const PRODUCTION_ALIAS: &str = "production";
/// The alias of a rollout group's candidate model (what its vehicles run in shadow mode).
pub const CANDIDATE_ALIAS: &str = "candidate";

/// Largest artifact `manifest.json` read (it is metadata; a bigger file is a mistake).
const MAX_ARTIFACT_MANIFEST_BYTES: u64 = 64 << 20;

const META_FORMAT: &[u8] = b"format";
const META_KEY_ID: &[u8] = b"key_id";
const META_LAST_VERSION: &[u8] = b"last_version";
const META_LAST_AUDIT_SEQ: &[u8] = b"last_audit_seq";

/// Where a version is in its life cycle.
///
/// `Training -> Failed | Registered`, `Registered -> Validated | Rejected`; nothing else.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum Status {
    /// Begun; no artifact yet.
    Training,
    /// Training failed; there will be no artifact.
    Failed {
        /// Why.
        reason: String,
    },
    /// Artifact stored and manifest signed; awaiting the gate.
    Registered,
    /// The gate passed it: aliases may point at it.
    Validated,
    /// The gate refused it.
    Rejected {
        /// Why.
        reason: String,
    },
}

impl Status {
    /// The status's name (`training`, `failed`, `registered`, `validated`, `rejected`).
    pub fn name(&self) -> &'static str {
        match self {
            Status::Training => "training",
            Status::Failed { .. } => "failed",
            Status::Registered => "registered",
            Status::Validated => "validated",
            Status::Rejected { .. } => "rejected",
        }
    }

    /// True for the statuses whose version has a stored artifact and a signed manifest.
    pub fn has_artifact(&self) -> bool {
        matches!(
            self,
            Status::Registered | Status::Validated | Status::Rejected { .. }
        )
    }

    /// True when the life cycle allows going from `self` to `to`.
    pub fn can_become(&self, to: &Status) -> bool {
        matches!(
            (self, to),
            (Status::Training, Status::Failed { .. } | Status::Registered)
                | (
                    Status::Registered,
                    Status::Validated | Status::Rejected { .. }
                )
        )
    }
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Everything the registry holds about one version.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VersionRecord {
    /// The version.
    pub id: VersionId,
    /// Its status.
    pub status: Status,
    /// Where it comes from.
    pub lineage: Lineage,
    /// The signed manifest, from registration on.
    pub manifest: Option<SignedManifest>,
    /// The signed gate report, once the gate decided.
    pub gate_report: Option<SignedDocument>,
    /// When it was begun, milliseconds since the Unix epoch.
    pub created_unix_ms: u64,
    /// When its status last changed, milliseconds since the Unix epoch.
    pub updated_unix_ms: u64,
}

impl VersionRecord {
    /// The contents of the stored manifest (parsed, not verified: [`Registry::verify`] checks
    /// signatures), if the version has one.
    pub fn manifest_contents(&self) -> Result<Option<VersionManifest>, RegistryError> {
        self.manifest
            .as_ref()
            .map(|m| {
                serde_json::from_str(&m.manifest_json).map_err(|e| RegistryError::CorruptRecord {
                    what: format!("{} manifest", self.id),
                    problem: e.to_string(),
                })
            })
            .transpose()
    }
}

/// What an audit entry records.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AuditAction {
    /// A version was begun (status Training).
    VersionBegun,
    /// Training failed.
    VersionFailed,
    /// The artifact was stored and the manifest signed.
    VersionRegistered,
    /// The gate validated the version.
    GateValidated,
    /// The gate rejected the version.
    GateRejected,
    /// An alias was set or moved.
    AliasMoved,
    /// An alias was removed (`from` is where it pointed, `to` is `None`).
    AliasRemoved,
}

/// One entry of the append-only audit log.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AuditEntry {
    /// Position in the log: 1, 2, 3, … with no gaps.
    pub seq: u64,
    /// When, milliseconds since the Unix epoch.
    pub unix_ms: u64,
    /// Who: the operator or service for alias moves, [`REGISTRY_ACTOR`] or [`GATE_ACTOR`]
    /// otherwise.
    pub actor: String,
    /// What happened.
    pub action: AuditAction,
    /// The version concerned.
    pub version: Option<VersionId>,
    /// The alias's group, for alias moves.
    pub group: Option<String>,
    /// The alias, for alias moves.
    pub alias: Option<String>,
    /// The alias's previous target (`None` when it is new).
    pub from: Option<VersionId>,
    /// The alias's new target.
    pub to: Option<VersionId>,
    /// Why.
    pub reason: String,
    /// True when an alias was forced onto a version that is not validated.
    #[serde(default)]
    pub forced: bool,
}

/// An alias and where it points.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AliasEntry {
    /// The vehicle group (e.g. `canary`).
    pub group: String,
    /// The alias (e.g. `production`).
    pub alias: String,
    /// The version it points at.
    pub version: VersionId,
    /// When it was last moved, milliseconds since the Unix epoch.
    pub moved_unix_ms: u64,
    /// Who moved it.
    pub actor: String,
    /// The audit entry of the move.
    pub audit_seq: u64,
}

/// The stored value of an alias.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct AliasTarget {
    version: VersionId,
    moved_unix_ms: u64,
    actor: String,
    audit_seq: u64,
}

/// One finding of [`Registry::verify`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Finding {
    /// What it is about (`v3`, `alias canary/production`, a blob path, …).
    pub subject: String,
    /// What is wrong or worth knowing.
    pub message: String,
}

impl fmt::Display for Finding {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.subject, self.message)
    }
}

/// The result of [`Registry::verify`].
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct VerifyReport {
    /// Versions read.
    pub versions: usize,
    /// Versions with an artifact whose blobs and signatures were checked.
    pub versions_with_artifact: usize,
    /// Blobs re-hashed.
    pub blobs_checked: usize,
    /// Aliases checked.
    pub aliases: usize,
    /// Audit entries read.
    pub audit_entries: usize,
    /// Errors: the registry is not intact.
    pub problems: Vec<Finding>,
    /// Harmless facts (orphan blobs left by an interrupted registration).
    pub info: Vec<Finding>,
}

impl VerifyReport {
    /// True when no problem was found.
    pub fn is_ok(&self) -> bool {
        self.problems.is_empty()
    }

    fn problem(&mut self, subject: impl Into<String>, message: impl Into<String>) {
        self.problems.push(Finding {
            subject: subject.into(),
            message: message.into(),
        });
    }
}

/// A model registry in one directory; `Send + Sync`, so threads may share it.
pub struct Registry {
    dir: PathBuf,
    db_path: PathBuf,
    db: sled::Db,
    meta: sled::Tree,
    versions: sled::Tree,
    aliases: sled::Tree,
    audit: sled::Tree,
    blobs: BlobStore,
    key: SigningKey,
    key_id: String,
}

impl fmt::Debug for Registry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Registry")
            .field("dir", &self.dir)
            .field("key_id", &self.key_id)
            .finish_non_exhaustive()
    }
}

type TxResult<T> = ConflictableTransactionResult<T, RegistryError>;

fn abort<T>(e: RegistryError) -> TxResult<T> {
    Err(ConflictableTransactionError::Abort(e))
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}

/// True for a valid group or alias name: `[a-z0-9_-]{1,64}`.
pub fn is_valid_name(name: &str) -> bool {
    (1..=64).contains(&name.len())
        && name
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
}

fn check_name(what: &'static str, name: &str) -> Result<(), RegistryError> {
    if is_valid_name(name) {
        Ok(())
    } else {
        Err(RegistryError::InvalidName {
            what,
            name: name.to_string(),
        })
    }
}

fn check_non_empty(what: &'static str, value: &str) -> Result<(), RegistryError> {
    if value.trim().is_empty() {
        Err(RegistryError::EmptyField { what })
    } else {
        Ok(())
    }
}

fn alias_key(group: &str, alias: &str) -> String {
    // Names never contain '/', so the key is unambiguous.
    format!("{group}/{alias}")
}

fn decode<T: serde::de::DeserializeOwned>(what: &str, bytes: &[u8]) -> Result<T, RegistryError> {
    serde_json::from_slice(bytes).map_err(|e| RegistryError::CorruptRecord {
        what: what.to_string(),
        problem: e.to_string(),
    })
}

fn encode<T: Serialize>(what: &str, value: &T) -> Result<Vec<u8>, RegistryError> {
    serde_json::to_vec(value).map_err(|e| RegistryError::CorruptRecord {
        what: what.to_string(),
        problem: format!("cannot encode: {e}"),
    })
}

fn decode_u64(what: &str, bytes: &[u8]) -> Result<u64, RegistryError> {
    let array: [u8; 8] = bytes.try_into().map_err(|_| RegistryError::CorruptRecord {
        what: what.to_string(),
        problem: format!("{} bytes, expected an 8-byte counter", bytes.len()),
    })?;
    Ok(u64::from_be_bytes(array))
}

/// Increments the counter `key` in `meta` and returns its new value (the first is 1).
fn next_counter(meta: &TransactionalTree, key: &[u8]) -> TxResult<u64> {
    let what = String::from_utf8_lossy(key);
    let current = match meta.get(key)? {
        Some(v) => match decode_u64(&what, &v) {
            Ok(n) => n,
            Err(e) => return abort(e),
        },
        None => 0,
    };
    let next = current + 1;
    meta.insert(key, next.to_be_bytes().as_slice())?;
    Ok(next)
}

fn tx_get_record(versions: &TransactionalTree, id: VersionId) -> TxResult<VersionRecord> {
    match versions.get(id.key())? {
        Some(bytes) => decode(&id.to_string(), &bytes).or_else(abort),
        None => abort(RegistryError::NoSuchVersion(id)),
    }
}

fn tx_put_record(versions: &TransactionalTree, record: &VersionRecord) -> TxResult<()> {
    let bytes = encode(&record.id.to_string(), record).or_else(abort)?;
    versions.insert(record.id.key().as_slice(), bytes)?;
    Ok(())
}

/// Appends `entry` under the next sequence number; returns the number.
fn tx_append_audit(
    meta: &TransactionalTree,
    audit: &TransactionalTree,
    mut entry: AuditEntry,
) -> TxResult<u64> {
    let seq = next_counter(meta, META_LAST_AUDIT_SEQ)?;
    entry.seq = seq;
    let bytes = encode(&format!("audit {seq}"), &entry).or_else(abort)?;
    audit.insert(seq.to_be_bytes().as_slice(), bytes)?;
    Ok(seq)
}

fn audit_entry(actor: &str, action: AuditAction, version: VersionId, reason: String) -> AuditEntry {
    AuditEntry {
        seq: 0,
        unix_ms: now_ms(),
        actor: actor.to_string(),
        action,
        version: Some(version),
        group: None,
        alias: None,
        from: None,
        to: None,
        reason,
        forced: false,
    }
}

/// What a checked artifact directory holds.
struct CheckedArtifact {
    weights: PathBuf,
    manifest_bytes: Vec<u8>,
    weights_sha256: String,
    metrics: serde_json::Value,
}

/// Checks an artifact directory: both files present, `manifest.json` is JSON of format
/// [`ARTIFACT_FORMAT`] with a `weights_sha256`, trained on `lineage`'s snapshot. The weights'
/// hash is checked while they are copied.
fn check_artifact(
    dir: &Path,
    version: VersionId,
    lineage: &Lineage,
) -> Result<CheckedArtifact, RegistryError> {
    let problem = |path: &Path, problem: String| RegistryError::Artifact {
        path: path.to_path_buf(),
        problem,
    };
    if !dir.is_dir() {
        return Err(problem(
            dir,
            "not a directory: give the directory `rr-train fit --out` wrote".into(),
        ));
    }
    let weights = dir.join(WEIGHTS_FILE);
    let manifest_path = dir.join(ARTIFACT_MANIFEST_FILE);
    for path in [&weights, &manifest_path] {
        if !path.is_file() {
            return Err(problem(
                path,
                format!(
                    "missing: an artifact directory holds {WEIGHTS_FILE} and {ARTIFACT_MANIFEST_FILE}"
                ),
            ));
        }
    }
    let mut manifest_bytes = Vec::new();
    fs::File::open(&manifest_path)
        .and_then(|f| {
            f.take(MAX_ARTIFACT_MANIFEST_BYTES + 1)
                .read_to_end(&mut manifest_bytes)
        })
        .map_err(|source| RegistryError::Io {
            path: manifest_path.clone(),
            source,
        })?;
    if manifest_bytes.len() as u64 > MAX_ARTIFACT_MANIFEST_BYTES {
        return Err(problem(
            &manifest_path,
            format!("larger than {MAX_ARTIFACT_MANIFEST_BYTES} bytes: not a model manifest"),
        ));
    }
    let manifest: serde_json::Value = serde_json::from_slice(&manifest_bytes)
        .map_err(|e| problem(&manifest_path, format!("not JSON: {e}")))?;
    let format = manifest.get("format").and_then(|v| v.as_str());
    if format != Some(ARTIFACT_FORMAT) {
        return Err(problem(
            &manifest_path,
            format!("format {format:?}, the registry stores {ARTIFACT_FORMAT:?} artifacts"),
        ));
    }
    let weights_sha256 = match manifest.get("weights_sha256").and_then(|v| v.as_str()) {
        Some(s) if is_sha256_hex(s) => s.to_string(),
        other => {
            return Err(problem(
                &manifest_path,
                format!("weights_sha256 is {other:?}, expected 64 lowercase hex digits"),
            ));
        }
    };
    let training = manifest.get("training");
    if let Some(snapshot) = training
        .and_then(|t| t.get("dataset_snapshot"))
        .and_then(|v| v.as_str())
        && snapshot != lineage.dataset_snapshot
    {
        return Err(RegistryError::LineageMismatch {
            path: manifest_path,
            version,
            lineage: lineage.dataset_snapshot.clone(),
            artifact: snapshot.to_string(),
        });
    }
    let metrics = training
        .and_then(|t| t.get("validation"))
        .cloned()
        .unwrap_or(serde_json::Value::Null);
    Ok(CheckedArtifact {
        weights,
        manifest_bytes,
        weights_sha256,
        metrics,
    })
}

impl Registry {
    /// Opens the registry in `dir` (creating it when `dir` is new or empty), signing with
    /// `signing_key`. Refuses a non-empty directory that is not a registry, a registry created
    /// with another key, and a database another process has open. Empties `tmp/`.
    pub fn open(dir: &Path, signing_key: SigningKey) -> Result<Self, RegistryError> {
        check_layout(dir)?;
        fs::create_dir_all(dir).map_err(|source| RegistryError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let db_path = dir.join(DB_DIR);
        let db_err = |source| RegistryError::Database {
            path: db_path.clone(),
            source,
        };
        let (db, _) = crate::sled_open::open_after_crash(&db_path).map_err(|e| {
            // sled reports a held lock only as this text.
            if e.to_string().contains("could not acquire lock") {
                RegistryError::Layout {
                    path: db_path.clone(),
                    problem: "is open in another process (rr-hub or rr-registry): stop it, or \
                              run this command through it"
                        .into(),
                }
            } else {
                db_err(e)
            }
        })?;
        let tree = |name: &str| db.open_tree(name).map_err(db_err);
        let meta = tree("meta")?;
        let versions = tree("versions")?;
        let aliases = tree("aliases")?;
        let audit = tree("audit")?;
        let key_id = public_key_hex(&signing_key);
        match meta.get(META_FORMAT).map_err(db_err)? {
            None => {
                meta.insert(META_FORMAT, REGISTRY_FORMAT.as_bytes())
                    .map_err(db_err)?;
                meta.insert(META_KEY_ID, key_id.as_bytes())
                    .map_err(db_err)?;
                db.flush().map_err(db_err)?;
                tracing::info!("created model registry {} (key {key_id})", dir.display());
            }
            Some(format) if format.as_ref() != REGISTRY_FORMAT.as_bytes() => {
                return Err(RegistryError::Layout {
                    path: db_path.clone(),
                    problem: format!(
                        "format {:?}, this build reads {REGISTRY_FORMAT:?}",
                        String::from_utf8_lossy(&format)
                    ),
                });
            }
            Some(_) => {
                let stored = meta.get(META_KEY_ID).map_err(db_err)?;
                let stored = stored
                    .as_ref()
                    .map(|v| String::from_utf8_lossy(v).into_owned())
                    .unwrap_or_default();
                if stored != key_id {
                    return Err(RegistryError::KeyMismatch {
                        path: dir.to_path_buf(),
                        expected: stored,
                        actual: key_id,
                    });
                }
            }
        }
        // Only now, holding sled's lock, is it safe to delete what tmp/ holds.
        let blobs = BlobStore::open(dir.join(BLOBS_DIR), dir.join(TMP_DIR))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            db_path,
            db,
            meta,
            versions,
            aliases,
            audit,
            blobs,
            key: signing_key,
            key_id,
        })
    }

    /// [`Registry::open`] with the key in `dir/signing.key`, created on first use.
    pub fn open_with_key_file(dir: &Path) -> Result<Self, RegistryError> {
        check_layout(dir)?;
        fs::create_dir_all(dir).map_err(|source| RegistryError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let key = load_or_create_signing_key(&dir.join(SIGNING_KEY_FILE))?;
        Self::open(dir, key)
    }

    /// The registry directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The registry's key id: hex of its ed25519 public key, what edges trust.
    pub fn key_id(&self) -> &str {
        &self.key_id
    }

    fn db_err(&self, source: sled::Error) -> RegistryError {
        RegistryError::Database {
            path: self.db_path.clone(),
            source,
        }
    }

    fn tx_err(&self, e: TransactionError<RegistryError>) -> RegistryError {
        match e {
            TransactionError::Abort(e) => e,
            TransactionError::Storage(e) => self.db_err(e),
        }
    }

    fn flush(&self) -> Result<(), RegistryError> {
        self.db.flush().map(|_| ()).map_err(|e| self.db_err(e))
    }

    /// Begins a version (status Training) with its lineage; `lineage.parent` must exist.
    pub fn begin(&self, lineage: Lineage) -> Result<VersionId, RegistryError> {
        check_non_empty("dataset_snapshot", &lineage.dataset_snapshot)?;
        check_non_empty("code_version", &lineage.code_version)?;
        let reason = format!(
            "dataset snapshot {}, code {}{}",
            lineage.dataset_snapshot,
            lineage.code_version,
            lineage
                .parent
                .map(|p| format!(", parent {p}"))
                .unwrap_or_default()
        );
        let id = (&self.meta, &self.versions, &self.audit)
            .transaction(|(meta, versions, audit)| {
                if let Some(parent) = lineage.parent
                    && versions.get(parent.key())?.is_none()
                {
                    return abort(RegistryError::NoSuchParent(parent));
                }
                let id = VersionId(next_counter(meta, META_LAST_VERSION)?);
                let now = now_ms();
                let record = VersionRecord {
                    id,
                    status: Status::Training,
                    lineage: lineage.clone(),
                    manifest: None,
                    gate_report: None,
                    created_unix_ms: now,
                    updated_unix_ms: now,
                };
                tx_put_record(versions, &record)?;
                tx_append_audit(
                    meta,
                    audit,
                    audit_entry(
                        REGISTRY_ACTOR,
                        AuditAction::VersionBegun,
                        id,
                        reason.clone(),
                    ),
                )?;
                Ok(id)
            })
            .map_err(|e| self.tx_err(e))?;
        self.flush()?;
        tracing::info!("began {id}: {reason}");
        Ok(id)
    }

    /// Moves `id` from its status to `to` (checked against the life cycle), storing the
    /// documents given, with its audit entry, in one transaction; then flushes.
    fn transition(
        &self,
        id: VersionId,
        to: Status,
        entry: AuditEntry,
        manifest: Option<&SignedManifest>,
        gate_report: Option<&SignedDocument>,
    ) -> Result<VersionRecord, RegistryError> {
        let record = (&self.meta, &self.versions, &self.audit)
            .transaction(|(meta, versions, audit)| {
                let mut record = tx_get_record(versions, id)?;
                if !record.status.can_become(&to) {
                    return abort(RegistryError::BadTransition {
                        version: id,
                        from: record.status.name().into(),
                        to: to.name().into(),
                    });
                }
                record.status = to.clone();
                record.updated_unix_ms = now_ms();
                if let Some(m) = manifest {
                    record.manifest = Some(m.clone());
                }
                if let Some(g) = gate_report {
                    record.gate_report = Some(g.clone());
                }
                tx_put_record(versions, &record)?;
                tx_append_audit(meta, audit, entry.clone())?;
                Ok(record)
            })
            .map_err(|e| self.tx_err(e))?;
        self.flush()?;
        Ok(record)
    }

    fn require_status(&self, record: &VersionRecord, to: &Status) -> Result<(), RegistryError> {
        if record.status.can_become(to) {
            Ok(())
        } else {
            Err(RegistryError::BadTransition {
                version: record.id,
                from: record.status.name().into(),
                to: to.name().into(),
            })
        }
    }

    /// Marks a Training version Failed.
    pub fn fail(&self, id: VersionId, reason: &str) -> Result<(), RegistryError> {
        check_non_empty("reason", reason)?;
        let entry = audit_entry(
            REGISTRY_ACTOR,
            AuditAction::VersionFailed,
            id,
            reason.to_string(),
        );
        let to = Status::Failed {
            reason: reason.to_string(),
        };
        self.transition(id, to, entry, None, None)?;
        tracing::info!("{id} failed: {reason}");
        Ok(())
    }

    /// Registers the artifact in `artifact_dir` as version `id` (which must be Training):
    /// checks the artifact, stores both files durably, signs the manifest, then records it.
    pub fn register(
        &self,
        id: VersionId,
        artifact_dir: &Path,
    ) -> Result<VersionManifest, RegistryError> {
        let record = self.get(id)?;
        self.require_status(&record, &Status::Registered)?;
        let artifact = check_artifact(artifact_dir, id, &record.lineage)?;
        let (weights_sha256, weights_bytes) = self
            .blobs
            .store_file(&artifact.weights, Some(&artifact.weights_sha256))?;
        let (manifest_sha256, manifest_bytes) = self.blobs.store_bytes(&artifact.manifest_bytes)?;
        let manifest = VersionManifest {
            format: VERSION_MANIFEST_FORMAT.into(),
            version: id,
            created_unix_s: now_ms() / 1000,
            lineage: record.lineage.clone(),
            files: vec![
                ArtifactFile {
                    name: WEIGHTS_FILE.into(),
                    sha256: weights_sha256.clone(),
                    bytes: weights_bytes,
                },
                ArtifactFile {
                    name: ARTIFACT_MANIFEST_FILE.into(),
                    sha256: manifest_sha256,
                    bytes: manifest_bytes,
                },
            ],
            weights_sha256: weights_sha256.clone(),
            metrics: artifact.metrics,
            key_id: self.key_id.clone(),
        };
        let signed = sign_document(&self.key, &manifest)?;
        let entry = audit_entry(
            REGISTRY_ACTOR,
            AuditAction::VersionRegistered,
            id,
            format!(
                "weights sha256 {weights_sha256} ({weights_bytes} bytes) from {}",
                artifact_dir.display()
            ),
        );
        self.transition(id, Status::Registered, entry, Some(&signed), None)?;
        tracing::info!("registered {id}: weights {weights_sha256}");
        Ok(manifest)
    }

    /// Attaches the gate's report to a Registered version and moves it to Validated
    /// (`validated`) or Rejected, in one transaction. The report is signed, bound to the
    /// version and its weights.
    pub fn attach_gate_report(
        &self,
        id: VersionId,
        report: serde_json::Value,
        validated: bool,
        reason: &str,
    ) -> Result<(), RegistryError> {
        check_non_empty("reason", reason)?;
        let to = if validated {
            Status::Validated
        } else {
            Status::Rejected {
                reason: reason.to_string(),
            }
        };
        let record = self.get(id)?;
        self.require_status(&record, &to)?;
        let manifest = record
            .manifest_contents()?
            .ok_or_else(|| RegistryError::CorruptRecord {
                what: id.to_string(),
                problem: "registered without a manifest".into(),
            })?;
        let doc = GateReportManifest {
            format: GATE_REPORT_FORMAT.into(),
            version: id,
            weights_sha256: manifest.weights_sha256,
            validated,
            reason: reason.to_string(),
            created_unix_s: now_ms() / 1000,
            report,
            key_id: self.key_id.clone(),
        };
        let signed = sign_document(&self.key, &doc)?;
        let action = if validated {
            AuditAction::GateValidated
        } else {
            AuditAction::GateRejected
        };
        let entry = audit_entry(GATE_ACTOR, action, id, reason.to_string());
        self.transition(id, to, entry, None, Some(&signed))?;
        tracing::info!(
            "{id} {} by the gate: {reason}",
            if validated { "validated" } else { "rejected" }
        );
        Ok(())
    }

    /// Points `group`/`alias` at `version` and records who, when and why; returns the previous
    /// target. The version must be Validated; `force` also admits Registered and Rejected
    /// versions (an operator's override, marked in the audit entry), never one without an
    /// artifact.
    pub fn set_alias(
        &self,
        group: &str,
        alias: &str,
        version: VersionId,
        actor: &str,
        reason: &str,
        force: bool,
    ) -> Result<Option<VersionId>, RegistryError> {
        check_name("group", group)?;
        check_name("alias", alias)?;
        check_non_empty("actor", actor)?;
        check_non_empty("reason", reason)?;
        let key = alias_key(group, alias);
        let previous = (&self.meta, &self.versions, &self.aliases, &self.audit)
            .transaction(|(meta, versions, aliases, audit)| {
                let record = tx_get_record(versions, version)?;
                match &record.status {
                    Status::Validated => {}
                    Status::Registered | Status::Rejected { .. } if force => {}
                    Status::Registered | Status::Rejected { .. } => {
                        return abort(RegistryError::NotValidated {
                            group: group.into(),
                            alias: alias.into(),
                            version,
                            status: record.status.name().into(),
                        });
                    }
                    Status::Training | Status::Failed { .. } => {
                        return abort(RegistryError::NoArtifact {
                            version,
                            status: record.status.name().into(),
                        });
                    }
                }
                let previous = match aliases.get(key.as_bytes())? {
                    Some(bytes) => Some(
                        decode::<AliasTarget>(&format!("alias {key}"), &bytes)
                            .or_else(abort)?
                            .version,
                    ),
                    None => None,
                };
                let unix_ms = now_ms();
                let seq = tx_append_audit(
                    meta,
                    audit,
                    AuditEntry {
                        seq: 0,
                        unix_ms,
                        actor: actor.into(),
                        action: AuditAction::AliasMoved,
                        version: Some(version),
                        group: Some(group.into()),
                        alias: Some(alias.into()),
                        from: previous,
                        to: Some(version),
                        reason: reason.into(),
                        forced: force && record.status != Status::Validated,
                    },
                )?;
                let target = AliasTarget {
                    version,
                    moved_unix_ms: unix_ms,
                    actor: actor.into(),
                    audit_seq: seq,
                };
                let bytes = encode(&format!("alias {key}"), &target).or_else(abort)?;
                aliases.insert(key.as_bytes(), bytes)?;
                Ok(previous)
            })
            .map_err(|e| self.tx_err(e))?;
        self.flush()?;
        tracing::info!(
            "alias {key}: {} -> {version} by {actor}: {reason}",
            previous.map_or_else(|| "none".into(), |p| p.to_string())
        );
        Ok(previous)
    }

    /// Removes `group`/`alias` and records who, when and why (an `alias_removed` audit entry
    /// with `from` = the old target, in the same transaction); returns the old target. An alias
    /// that is not set is left alone: `Ok(None)` and no audit entry, so a retried removal is
    /// harmless.
    pub fn remove_alias(
        &self,
        group: &str,
        alias: &str,
        actor: &str,
        reason: &str,
    ) -> Result<Option<VersionId>, RegistryError> {
        check_name("group", group)?;
        check_name("alias", alias)?;
        check_non_empty("actor", actor)?;
        check_non_empty("reason", reason)?;
        let key = alias_key(group, alias);
        let previous = (&self.meta, &self.aliases, &self.audit)
            .transaction(|(meta, aliases, audit)| {
                let Some(bytes) = aliases.get(key.as_bytes())? else {
                    return Ok(None);
                };
                let previous = decode::<AliasTarget>(&format!("alias {key}"), &bytes)
                    .or_else(abort)?
                    .version;
                tx_append_audit(
                    meta,
                    audit,
                    AuditEntry {
                        seq: 0,
                        unix_ms: now_ms(),
                        actor: actor.into(),
                        action: AuditAction::AliasRemoved,
                        version: Some(previous),
                        group: Some(group.into()),
                        alias: Some(alias.into()),
                        from: Some(previous),
                        to: None,
                        reason: reason.into(),
                        forced: false,
                    },
                )?;
                aliases.remove(key.as_bytes())?;
                Ok(Some(previous))
            })
            .map_err(|e| self.tx_err(e))?;
        if let Some(p) = previous {
            self.flush()?;
            tracing::info!("alias {key}: {p} -> removed by {actor}: {reason}");
        }
        Ok(previous)
    }

    /// The sequence number of the latest audit entry that moved or removed one of `group`'s
    /// aliases (0: none ever did). Reads the log backwards from its end.
    pub fn group_audit_seq(&self, group: &str) -> Result<u64, RegistryError> {
        check_name("group", group)?;
        for item in self.audit.iter().rev() {
            let (key, value) = item.map_err(|e| self.db_err(e))?;
            let seq = decode_u64("audit key", &key)?;
            let entry: AuditEntry = decode(&format!("audit {seq}"), &value)?;
            if matches!(
                entry.action,
                AuditAction::AliasMoved | AuditAction::AliasRemoved
            ) && entry.group.as_deref() == Some(group)
            {
                return Ok(seq);
            }
        }
        Ok(0)
    }

    /// The signed [`ModelAssignment`] of rollout group `group` as the registry holds it now:
    /// its `production` and `candidate` aliases and [`Self::group_audit_seq`], signed with the
    /// registry's key (what the hub publishes on `hub/assignments/<group>`).
    pub fn signed_assignment(
        &self,
        group: &str,
    ) -> Result<(ModelAssignment, SignedDocument), RegistryError> {
        let assignment = ModelAssignment {
            format: ASSIGNMENT_FORMAT.into(),
            group: group.to_string(),
            production: self.alias(group, PRODUCTION_ALIAS)?,
            candidate: self.alias(group, CANDIDATE_ALIAS)?,
            audit_seq: self.group_audit_seq(group)?,
            issued_unix_ms: now_ms(),
            key_id: self.key_id.clone(),
        };
        let signed = sign_document(&self.key, &assignment)?;
        Ok((assignment, signed))
    }

    /// Where `group`/`alias` points, if it is set.
    pub fn alias(&self, group: &str, alias: &str) -> Result<Option<VersionId>, RegistryError> {
        check_name("group", group)?;
        check_name("alias", alias)?;
        let key = alias_key(group, alias);
        match self
            .aliases
            .get(key.as_bytes())
            .map_err(|e| self.db_err(e))?
        {
            Some(bytes) => Ok(Some(
                decode::<AliasTarget>(&format!("alias {key}"), &bytes)?.version,
            )),
            None => Ok(None),
        }
    }

    /// Every alias, ordered by group then alias.
    pub fn aliases(&self) -> Result<Vec<AliasEntry>, RegistryError> {
        let mut out = Vec::new();
        for item in self.aliases.iter() {
            let (key, value) = item.map_err(|e| self.db_err(e))?;
            let key = String::from_utf8_lossy(&key).into_owned();
            let target: AliasTarget = decode(&format!("alias {key}"), &value)?;
            let (group, alias) =
                key.split_once('/')
                    .ok_or_else(|| RegistryError::CorruptRecord {
                        what: format!("alias {key}"),
                        problem: "key is not group/alias".into(),
                    })?;
            out.push(AliasEntry {
                group: group.into(),
                alias: alias.into(),
                version: target.version,
                moved_unix_ms: target.moved_unix_ms,
                actor: target.actor,
                audit_seq: target.audit_seq,
            });
        }
        Ok(out)
    }

    /// The audit log from sequence number `since_seq` on (inclusive; the first entry is 1), in
    /// order.
    pub fn audit(&self, since_seq: u64) -> Result<Vec<AuditEntry>, RegistryError> {
        let mut out = Vec::new();
        for item in self.audit.range(since_seq.to_be_bytes()..) {
            let (key, value) = item.map_err(|e| self.db_err(e))?;
            let seq = decode_u64("audit key", &key)?;
            out.push(decode(&format!("audit {seq}"), &value)?);
        }
        Ok(out)
    }

    /// Every version, in id order.
    pub fn list(&self) -> Result<Vec<VersionRecord>, RegistryError> {
        let mut out = Vec::new();
        for item in self.versions.iter() {
            let (key, value) = item.map_err(|e| self.db_err(e))?;
            let id = decode_u64("version key", &key)?;
            out.push(decode(&VersionId(id).to_string(), &value)?);
        }
        Ok(out)
    }

    /// The record of version `id`.
    pub fn get(&self, id: VersionId) -> Result<VersionRecord, RegistryError> {
        match self.versions.get(id.key()).map_err(|e| self.db_err(e))? {
            Some(bytes) => decode(&id.to_string(), &bytes),
            None => Err(RegistryError::NoSuchVersion(id)),
        }
    }

    /// The version's manifest, its signature checked with the registry's key.
    pub fn verified_manifest(&self, id: VersionId) -> Result<VersionManifest, RegistryError> {
        let record = self.get(id)?;
        let signed = record
            .manifest
            .as_ref()
            .ok_or_else(|| RegistryError::NoArtifact {
                version: id,
                status: record.status.name().into(),
            })?;
        let manifest = verify_version_manifest(signed, &self.key_id)?;
        if manifest.version != id {
            return Err(RegistryError::CorruptRecord {
                what: id.to_string(),
                problem: format!("its signed manifest is for {}", manifest.version),
            });
        }
        Ok(manifest)
    }

    /// The path of the version's weights blob (read-only; never write to it).
    pub fn artifact_path(&self, id: VersionId) -> Result<PathBuf, RegistryError> {
        let record = self.get(id)?;
        let manifest = record
            .manifest_contents()?
            .ok_or_else(|| RegistryError::NoArtifact {
                version: id,
                status: record.status.name().into(),
            })?;
        Ok(self.blobs.path(&manifest.weights_sha256))
    }

    /// Writes the version's `weights.safetensors` and `manifest.json` into `out_dir` (created
    /// if needed; existing files are never overwritten), each checked against the signed
    /// manifest while copied and written durably; `manifest.json` last, so a directory with
    /// both is complete.
    pub fn export(&self, id: VersionId, out_dir: &Path) -> Result<(), RegistryError> {
        let manifest = self.verified_manifest(id)?;
        fs::create_dir_all(out_dir).map_err(|source| RegistryError::Io {
            path: out_dir.to_path_buf(),
            source,
        })?;
        let mut files = Vec::new();
        for name in ARTIFACT_FILES {
            let file = manifest
                .file(name)
                .ok_or_else(|| RegistryError::CorruptRecord {
                    what: id.to_string(),
                    problem: format!("its manifest lists no {name}"),
                })?;
            let dest = out_dir.join(name);
            match fs::symlink_metadata(&dest) {
                Ok(_) => return Err(RegistryError::ExportExists { path: dest }),
                Err(e) if e.kind() == io::ErrorKind::NotFound => {}
                Err(source) => return Err(RegistryError::Io { path: dest, source }),
            }
            files.push((file, dest));
        }
        for (file, dest) in files {
            self.blobs.check(&file.sha256, file.bytes)?;
            self.blobs.copy_out(&file.sha256, &dest)?;
        }
        sync_dir(out_dir)?;
        tracing::info!("exported {id} to {}", out_dir.display());
        Ok(())
    }

    /// Checks the whole registry: every version with an artifact has its blobs (re-hashed) and
    /// valid signatures from this registry's key; lineage parents and alias targets exist; the
    /// counters and the audit log are consistent. Unreferenced blobs are reported as info.
    pub fn verify(&self) -> Result<VerifyReport, RegistryError> {
        let mut report = VerifyReport::default();
        let mut records = BTreeMap::new();
        for item in self.versions.iter() {
            let (key, value) = item.map_err(|e| self.db_err(e))?;
            report.versions += 1;
            let id = match decode_u64("version key", &key) {
                Ok(id) => VersionId(id),
                Err(e) => {
                    report.problem("versions tree", e.to_string());
                    continue;
                }
            };
            match decode::<VersionRecord>(&id.to_string(), &value) {
                Ok(r) if r.id == id => {
                    records.insert(id, r);
                }
                Ok(r) => report.problem(id.to_string(), format!("record says it is {}", r.id)),
                Err(e) => report.problem(id.to_string(), e.to_string()),
            }
        }
        let mut referenced = BTreeSet::new();
        for record in records.values() {
            self.verify_record(record, &records, &mut referenced, &mut report);
        }
        self.verify_counters(&records, &mut report)?;
        self.verify_aliases(&records, &mut report);
        self.verify_audit(&mut report)?;
        for (name, path) in self.blobs.list()? {
            match name {
                Some(name) if referenced.contains(&name) => {}
                Some(_) => report.info.push(Finding {
                    subject: path.display().to_string(),
                    message: "orphan blob (no version names it: left by an interrupted or \
                              refused registration; harmless)"
                        .into(),
                }),
                None => report.info.push(Finding {
                    subject: path.display().to_string(),
                    message: "not a blob (unexpected name); the registry ignores it".into(),
                }),
            }
        }
        Ok(report)
    }

    fn verify_record(
        &self,
        record: &VersionRecord,
        records: &BTreeMap<VersionId, VersionRecord>,
        referenced: &mut BTreeSet<String>,
        report: &mut VerifyReport,
    ) {
        let id = record.id;
        let subject = id.to_string();
        if let Some(parent) = record.lineage.parent
            && !records.contains_key(&parent)
        {
            report.problem(&subject, format!("its parent {parent} does not exist"));
        }
        if !record.status.has_artifact() {
            if record.manifest.is_some() || record.gate_report.is_some() {
                report.problem(
                    &subject,
                    format!("is {} but has a manifest or gate report", record.status),
                );
            }
            return;
        }
        report.versions_with_artifact += 1;
        let Some(signed) = &record.manifest else {
            report.problem(&subject, format!("is {} without a manifest", record.status));
            return;
        };
        let manifest = match verify_version_manifest(signed, &self.key_id) {
            Ok(m) => m,
            Err(e) => {
                report.problem(&subject, format!("manifest: {e}"));
                // Go on with the unverified contents, so the blobs and the gate report are
                // still checked and reported.
                match serde_json::from_str::<VersionManifest>(&signed.manifest_json) {
                    Ok(m) => m,
                    Err(_) => return,
                }
            }
        };
        if manifest.version != id {
            report.problem(
                &subject,
                format!("its signed manifest is for {}", manifest.version),
            );
        }
        if manifest.lineage != record.lineage {
            report.problem(&subject, "its signed lineage differs from the record's");
        }
        if manifest.file(WEIGHTS_FILE).map(|f| &f.sha256) != Some(&manifest.weights_sha256) {
            report.problem(
                &subject,
                format!("its manifest does not list {WEIGHTS_FILE} with weights_sha256"),
            );
        }
        for name in ARTIFACT_FILES {
            if manifest.file(name).is_none() {
                report.problem(&subject, format!("its manifest lists no {name}"));
            }
        }
        for file in &manifest.files {
            report.blobs_checked += 1;
            referenced.insert(file.sha256.clone());
            if let Err(e) = self.blobs.check(&file.sha256, file.bytes) {
                report.problem(&subject, format!("{}: {e}", file.name));
            }
        }
        match (&record.status, &record.gate_report) {
            (Status::Registered, None) => {}
            (Status::Registered, Some(_)) => {
                report.problem(&subject, "is registered but has a gate report");
            }
            (_, None) => report.problem(
                &subject,
                format!("is {} without a gate report", record.status),
            ),
            (status, Some(doc)) => match verify_gate_report(doc, &self.key_id) {
                Err(e) => report.problem(&subject, format!("gate report: {e}")),
                Ok(gate) => {
                    if gate.version != id || gate.weights_sha256 != manifest.weights_sha256 {
                        report.problem(
                            &subject,
                            format!(
                                "its gate report is for {} with weights {}",
                                gate.version, gate.weights_sha256
                            ),
                        );
                    }
                    if gate.validated != (*status == Status::Validated) {
                        report.problem(
                            &subject,
                            format!(
                                "is {status} but its gate report says validated = {}",
                                gate.validated
                            ),
                        );
                    }
                }
            },
        }
    }

    fn read_counter(&self, key: &[u8]) -> Result<u64, RegistryError> {
        match self.meta.get(key).map_err(|e| self.db_err(e))? {
            Some(v) => decode_u64(&String::from_utf8_lossy(key), &v),
            None => Ok(0),
        }
    }

    fn verify_counters(
        &self,
        records: &BTreeMap<VersionId, VersionRecord>,
        report: &mut VerifyReport,
    ) -> Result<(), RegistryError> {
        let last = self.read_counter(META_LAST_VERSION)?;
        if let Some((max, _)) = records.last_key_value()
            && max.0 > last
        {
            report.problem(
                "version counter",
                format!("is {last} but {max} exists: new versions would reuse ids"),
            );
        }
        Ok(())
    }

    fn verify_aliases(
        &self,
        records: &BTreeMap<VersionId, VersionRecord>,
        report: &mut VerifyReport,
    ) {
        for item in self.aliases.iter() {
            report.aliases += 1;
            let (key, value) = match item {
                Ok(kv) => kv,
                Err(e) => {
                    report.problem("aliases tree", e.to_string());
                    continue;
                }
            };
            let key = String::from_utf8_lossy(&key).into_owned();
            let subject = format!("alias {key}");
            match decode::<AliasTarget>(&subject, &value) {
                Err(e) => report.problem(&subject, e.to_string()),
                Ok(target) => match records.get(&target.version) {
                    None => report.problem(
                        &subject,
                        format!("points at {}, which does not exist", target.version),
                    ),
                    Some(r) if !r.status.has_artifact() => report.problem(
                        &subject,
                        format!("points at {}, which is {}", target.version, r.status),
                    ),
                    Some(_) => {}
                },
            }
        }
    }

    fn verify_audit(&self, report: &mut VerifyReport) -> Result<(), RegistryError> {
        let last = self.read_counter(META_LAST_AUDIT_SEQ)?;
        let mut expected = 1u64;
        for item in self.audit.iter() {
            let (key, value) = item.map_err(|e| self.db_err(e))?;
            report.audit_entries += 1;
            let seq = match decode_u64("audit key", &key) {
                Ok(seq) => seq,
                Err(e) => {
                    report.problem("audit log", e.to_string());
                    continue;
                }
            };
            let subject = format!("audit {seq}");
            match decode::<AuditEntry>(&subject, &value) {
                Ok(entry) if entry.seq != seq => {
                    report.problem(&subject, format!("entry says it is {}", entry.seq));
                }
                Ok(_) => {}
                Err(e) => report.problem(&subject, e.to_string()),
            }
            if seq != expected {
                report.problem(&subject, format!("expected entry {expected} here (gap)"));
            }
            expected = seq + 1;
        }
        if expected - 1 != last {
            report.problem(
                "audit log",
                format!("ends at {} but the counter is {last}", expected - 1),
            );
        }
        Ok(())
    }
}

/// Refuses a non-empty directory that holds anything but a registry's own entries and has no
/// database (a mistyped `--dir` must not be filled with registry files).
fn check_layout(dir: &Path) -> Result<(), RegistryError> {
    let entries = match fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(source) => {
            return Err(RegistryError::Io {
                path: dir.to_path_buf(),
                source,
            });
        }
    };
    if dir.join(DB_DIR).exists() {
        return Ok(());
    }
    let own = ["blobs", TMP_DIR, SIGNING_KEY_FILE];
    for entry in entries {
        let entry = entry.map_err(|source| RegistryError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let name = entry.file_name();
        if !own.iter().any(|o| name == *o) {
            return Err(RegistryError::Layout {
                path: dir.to_path_buf(),
                problem: format!(
                    "is not a model registry (no {DB_DIR}) and not empty (holds {:?}): give a \
                     new or empty directory",
                    name.to_string_lossy()
                ),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::signing::SigningError;

    fn key(seed: u8) -> SigningKey {
        SigningKey::from_bytes(&[seed; 32])
    }

    fn lineage(snapshot: &str, parent: Option<VersionId>) -> Lineage {
        Lineage {
            dataset_snapshot: snapshot.into(),
            parent,
            training_config: serde_json::json!({"steps": 100, "preset": "cpu"}),
            code_version: "0.1.0 (test)".into(),
        }
    }

    /// Writes an artifact directory as `rr-train fit --out` does (manifest with the weights'
    /// hash, the snapshot and validation metrics).
    fn artifact(root: &Path, name: &str, weights: &[u8], snapshot: &str) -> PathBuf {
        let dir = root.join(name);
        fs::create_dir_all(dir.join("checkpoint")).unwrap();
        fs::write(dir.join(WEIGHTS_FILE), weights).unwrap();
        fs::write(dir.join("checkpoint/step-100.bin"), b"not stored").unwrap();
        let (sha, _) = crate::blobs::hash_file(&dir.join(WEIGHTS_FILE)).unwrap();
        let manifest = serde_json::json!({
            "format": ARTIFACT_FORMAT,
            "weights_sha256": sha,
            "weights_bytes": weights.len(),
            "code_version": "0.1.0 (test)",
            "training": {
                "dataset_snapshot": snapshot,
                "validation": {"traversability_mse": 0.031, "artifact": name},
            },
        });
        fs::write(
            dir.join(ARTIFACT_MANIFEST_FILE),
            serde_json::to_vec_pretty(&manifest).unwrap(),
        )
        .unwrap();
        dir
    }

    fn registered(reg: &Registry, root: &Path, name: &str, weights: &[u8]) -> VersionId {
        let id = reg.begin(lineage("snap-a", None)).unwrap();
        reg.register(id, &artifact(root, name, weights, "snap-a"))
            .unwrap();
        id
    }

    fn validated(reg: &Registry, root: &Path, name: &str, weights: &[u8]) -> VersionId {
        let id = registered(reg, root, name, weights);
        reg.attach_gate_report(
            id,
            serde_json::json!({"pass": true}),
            true,
            "beats production",
        )
        .unwrap();
        id
    }

    fn blob_files(reg: &Registry) -> usize {
        reg.blobs.list().unwrap().len()
    }

    fn actions(reg: &Registry) -> Vec<AuditAction> {
        reg.audit(0).unwrap().iter().map(|e| e.action).collect()
    }

    #[test]
    fn remove_alias_records_who_why_and_from_and_survives_a_reopen() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("reg");
        let reg = Registry::open(&dir, key(1)).unwrap();
        let v1 = validated(&reg, tmp.path(), "a", b"weights-a");
        let v2 = validated(&reg, tmp.path(), "b", b"weights-b");
        assert_eq!(reg.group_audit_seq("canary").unwrap(), 0);
        reg.set_alias("canary", "candidate", v1, "rollout", "start", false)
            .unwrap();
        reg.set_alias("default", "production", v2, "alice", "go", false)
            .unwrap();
        let moved_seq = reg.audit(0).unwrap().len() as u64 - 1;
        assert_eq!(reg.group_audit_seq("canary").unwrap(), moved_seq);
        assert_eq!(reg.group_audit_seq("default").unwrap(), moved_seq + 1);

        let removed = reg
            .remove_alias("canary", "candidate", "rollout", "shadow MSE 0.09 > 0.05")
            .unwrap();
        assert_eq!(removed, Some(v1));
        assert_eq!(reg.alias("canary", "candidate").unwrap(), None);
        let last = reg.audit(0).unwrap().pop().unwrap();
        assert_eq!(last.action, AuditAction::AliasRemoved);
        assert_eq!(
            (last.from, last.to, last.version),
            (Some(v1), None, Some(v1))
        );
        assert_eq!(last.actor, "rollout");
        assert_eq!(last.reason, "shadow MSE 0.09 > 0.05");
        assert_eq!(
            (last.group.as_deref(), last.alias.as_deref()),
            (Some("canary"), Some("candidate"))
        );
        assert_eq!(reg.group_audit_seq("canary").unwrap(), last.seq);
        assert_eq!(reg.group_audit_seq("default").unwrap(), moved_seq + 1);
        let log_len = reg.audit(0).unwrap().len();
        // Removing it again changes nothing and writes no entry.
        assert_eq!(
            reg.remove_alias("canary", "candidate", "rollout", "again")
                .unwrap(),
            None
        );
        assert_eq!(reg.audit(0).unwrap().len(), log_len);
        assert!(matches!(
            reg.remove_alias("Canary", "candidate", "bob", "x"),
            Err(RegistryError::InvalidName { .. })
        ));
        assert!(matches!(
            reg.remove_alias("default", "production", "", "x"),
            Err(RegistryError::EmptyField { what: "actor" })
        ));
        assert!(matches!(
            reg.remove_alias("default", "production", "bob", " "),
            Err(RegistryError::EmptyField { what: "reason" })
        ));
        assert_eq!(reg.alias("default", "production").unwrap(), Some(v2));

        // The group's signed assignment reflects its aliases and the removal's sequence number.
        let (a, doc) = reg.signed_assignment("canary").unwrap();
        assert_eq!(
            (a.production, a.candidate, a.audit_seq),
            (None, None, last.seq)
        );
        let checked = crate::signing::verify_assignment(&doc, reg.key_id()).unwrap();
        assert_eq!(checked, a);
        let (d, _) = reg.signed_assignment("default").unwrap();
        assert_eq!((d.production, d.candidate), (Some(v2), None));

        let log = reg.audit(0).unwrap();
        drop(reg);
        let reg = Registry::open(&dir, key(1)).unwrap();
        assert_eq!(reg.audit(0).unwrap(), log);
        assert_eq!(reg.alias("canary", "candidate").unwrap(), None);
        let report = reg.verify().unwrap();
        assert!(report.is_ok(), "{:?}", report.problems);
        assert_eq!(report.aliases, 1);
        // An entry written before `alias_removed` existed still reads.
        let old = r#"{"seq":1,"unix_ms":5,"actor":"a","action":"alias_moved","version":1,"group":"g","alias":"production","from":null,"to":1,"reason":"r"}"#;
        let entry: AuditEntry = serde_json::from_str(old).unwrap();
        assert_eq!(entry.action, AuditAction::AliasMoved);
        assert_eq!(
            serde_json::to_value(AuditAction::AliasRemoved).unwrap(),
            "alias_removed"
        );
    }

    #[test]
    fn registry_is_send_and_sync() {
        fn assert_send_sync<T: Send + Sync>() {}
        assert_send_sync::<Registry>();
    }

    #[test]
    fn status_transitions_follow_the_life_cycle() {
        let tmp = tempfile::tempdir().unwrap();
        let reg = Registry::open(&tmp.path().join("reg"), key(1)).unwrap();

        let v1 = reg.begin(lineage("snap-a", None)).unwrap();
        assert_eq!(v1, VersionId(1));
        assert_eq!(reg.get(v1).unwrap().status, Status::Training);
        // Training -> Validated / Rejected is refused (no artifact, no gate).
        assert!(matches!(
            reg.attach_gate_report(v1, serde_json::json!({}), true, "early"),
            Err(RegistryError::BadTransition { from, to, .. }) if from == "training" && to == "validated"
        ));
        reg.fail(v1, "diverged at step 40").unwrap();
        assert_eq!(
            reg.get(v1).unwrap().status,
            Status::Failed {
                reason: "diverged at step 40".into()
            }
        );
        // Failed is final.
        let a = artifact(tmp.path(), "a", b"weights-a", "snap-a");
        assert!(matches!(
            reg.register(v1, &a),
            Err(RegistryError::BadTransition { from, .. }) if from == "failed"
        ));
        assert!(matches!(
            reg.fail(v1, "again"),
            Err(RegistryError::BadTransition { .. })
        ));
        assert_eq!(blob_files(&reg), 0, "a refused registration stores nothing");

        let v2 = reg.begin(lineage("snap-a", Some(v1))).unwrap();
        assert_eq!(v2, VersionId(2));
        let manifest = reg.register(v2, &a).unwrap();
        assert_eq!(manifest.version, v2);
        assert_eq!(manifest.metrics["traversability_mse"], 0.031);
        assert_eq!(manifest.files.len(), 2);
        let record = reg.get(v2).unwrap();
        assert_eq!(record.status, Status::Registered);
        assert!(record.manifest.is_some() && record.gate_report.is_none());
        assert!(record.updated_unix_ms >= record.created_unix_ms);
        // Registered -> Failed and a second registration are refused.
        assert!(matches!(
            reg.fail(v2, "late"),
            Err(RegistryError::BadTransition { from, to, .. }) if from == "registered" && to == "failed"
        ));
        assert!(matches!(
            reg.register(v2, &a),
            Err(RegistryError::BadTransition { .. })
        ));
        reg.attach_gate_report(v2, serde_json::json!({"wmse": 0.02}), true, "beats v1")
            .unwrap();
        assert_eq!(reg.get(v2).unwrap().status, Status::Validated);
        // Validated is final.
        assert!(matches!(
            reg.attach_gate_report(v2, serde_json::json!({}), false, "changed my mind"),
            Err(RegistryError::BadTransition { from, .. }) if from == "validated"
        ));

        let v3 = registered(&reg, tmp.path(), "b", b"weights-b");
        reg.attach_gate_report(v3, serde_json::json!({"f1": 0.5}), false, "F1 below 0.7")
            .unwrap();
        assert_eq!(
            reg.get(v3).unwrap().status,
            Status::Rejected {
                reason: "F1 below 0.7".into()
            }
        );
        assert!(matches!(
            reg.attach_gate_report(v3, serde_json::json!({}), true, "retry"),
            Err(RegistryError::BadTransition { from, .. }) if from == "rejected"
        ));
        // Empty reasons and unknown versions are refused before anything happens.
        assert!(matches!(
            reg.fail(VersionId(99), "x"),
            Err(RegistryError::NoSuchVersion(VersionId(99)))
        ));
        assert!(matches!(
            reg.fail(v1, "  "),
            Err(RegistryError::EmptyField { what: "reason" })
        ));

        use AuditAction::*;
        assert_eq!(
            actions(&reg),
            vec![
                VersionBegun,
                VersionFailed,
                VersionBegun,
                VersionRegistered,
                GateValidated,
                VersionBegun,
                VersionRegistered,
                GateRejected
            ]
        );
        let log = reg.audit(0).unwrap();
        assert_eq!(
            log.iter().map(|e| e.seq).collect::<Vec<_>>(),
            (1..=8).collect::<Vec<_>>()
        );
        assert_eq!(log[1].version, Some(v1));
        assert_eq!(log[1].reason, "diverged at step 40");
        assert_eq!(log[4].actor, GATE_ACTOR);
        assert_eq!(reg.audit(7).unwrap().len(), 2);
        assert!(reg.verify().unwrap().is_ok());
    }

    #[test]
    fn begin_refuses_a_missing_parent() {
        let tmp = tempfile::tempdir().unwrap();
        let reg = Registry::open(&tmp.path().join("reg"), key(1)).unwrap();
        assert!(matches!(
            reg.begin(lineage("snap-a", Some(VersionId(4)))),
            Err(RegistryError::NoSuchParent(VersionId(4)))
        ));
        assert!(matches!(
            reg.begin(lineage("", None)),
            Err(RegistryError::EmptyField { .. })
        ));
        // Nothing was allocated by the refusals.
        assert_eq!(reg.begin(lineage("snap-a", None)).unwrap(), VersionId(1));
        assert_eq!(reg.audit(0).unwrap().len(), 1);
    }

    #[test]
    fn aliases_move_with_audit_entries() {
        let tmp = tempfile::tempdir().unwrap();
        let reg = Registry::open(&tmp.path().join("reg"), key(1)).unwrap();
        let v1 = validated(&reg, tmp.path(), "a", b"weights-a");
        let v2 = validated(&reg, tmp.path(), "b", b"weights-b");
        let before_log = reg.audit(0).unwrap().len();

        let t0 = now_ms();
        let prev = reg
            .set_alias("canary", "production", v1, "alice", "first rollout", false)
            .unwrap();
        assert_eq!(prev, None);
        let prev = reg
            .set_alias(
                "canary",
                "production",
                v2,
                "bob",
                "v2 beats v1 on F1",
                false,
            )
            .unwrap();
        let t1 = now_ms();
        assert_eq!(prev, Some(v1));
        reg.set_alias("fleet", "candidate", v2, "alice", "try v2 wider", false)
            .unwrap();
        assert_eq!(reg.alias("canary", "production").unwrap(), Some(v2));
        assert_eq!(reg.alias("fleet", "candidate").unwrap(), Some(v2));
        assert_eq!(reg.alias("fleet", "production").unwrap(), None);

        let log = reg.audit(0).unwrap();
        let moves: Vec<&AuditEntry> = log[before_log..].iter().collect();
        assert_eq!(moves.len(), 3);
        let first = moves[0];
        assert_eq!(first.action, AuditAction::AliasMoved);
        assert_eq!(first.actor, "alice");
        assert_eq!(first.reason, "first rollout");
        assert_eq!(first.group.as_deref(), Some("canary"));
        assert_eq!(first.alias.as_deref(), Some("production"));
        assert_eq!((first.from, first.to), (None, Some(v1)));
        let second = moves[1];
        assert_eq!(second.actor, "bob");
        assert_eq!((second.from, second.to), (Some(v1), Some(v2)));
        assert!(t0 <= first.unix_ms && first.unix_ms <= second.unix_ms && second.unix_ms <= t1);
        assert!(!second.forced);

        let all = reg.aliases().unwrap();
        assert_eq!(all.len(), 2);
        assert_eq!(
            (all[0].group.as_str(), all[0].alias.as_str(), all[0].version),
            ("canary", "production", v2)
        );
        assert_eq!(all[0].actor, "bob");
        assert_eq!(all[0].audit_seq, second.seq);
        assert_eq!(all[1].group, "fleet");
        assert!(reg.verify().unwrap().is_ok());
    }

    #[test]
    fn alias_refuses_unvalidated_versions_unless_forced() {
        let tmp = tempfile::tempdir().unwrap();
        let reg = Registry::open(&tmp.path().join("reg"), key(1)).unwrap();
        let good = validated(&reg, tmp.path(), "a", b"weights-a");
        reg.set_alias("canary", "production", good, "alice", "baseline", false)
            .unwrap();
        let pending = registered(&reg, tmp.path(), "b", b"weights-b");
        let training = reg.begin(lineage("snap-a", None)).unwrap();
        let log_len = reg.audit(0).unwrap().len();

        match reg.set_alias("canary", "production", pending, "bob", "hurry", false) {
            Err(RegistryError::NotValidated {
                version, status, ..
            }) => {
                assert_eq!(version, pending);
                assert_eq!(status, "registered");
            }
            other => panic!("expected NotValidated, got {other:?}"),
        }
        assert!(matches!(
            reg.set_alias("canary", "production", training, "bob", "hurry", true),
            Err(RegistryError::NoArtifact { .. })
        ));
        assert!(matches!(
            reg.set_alias("canary", "production", VersionId(50), "bob", "typo", true),
            Err(RegistryError::NoSuchVersion(VersionId(50)))
        ));
        for (group, alias) in [("Canary", "production"), ("canary", ""), ("a/b", "x")] {
            assert!(matches!(
                reg.set_alias(group, alias, good, "bob", "x", false),
                Err(RegistryError::InvalidName { .. })
            ));
        }
        assert!(matches!(
            reg.set_alias("canary", "production", good, "", "x", false),
            Err(RegistryError::EmptyField { what: "actor" })
        ));
        assert!(matches!(
            reg.set_alias("canary", "production", good, "bob", "", false),
            Err(RegistryError::EmptyField { what: "reason" })
        ));
        assert!(is_valid_name(&"a".repeat(64)) && !is_valid_name(&"a".repeat(65)));
        // Refusals change nothing.
        assert_eq!(reg.alias("canary", "production").unwrap(), Some(good));
        assert_eq!(reg.audit(0).unwrap().len(), log_len);

        let prev = reg
            .set_alias(
                "canary",
                "production",
                pending,
                "bob",
                "incident hotfix",
                true,
            )
            .unwrap();
        assert_eq!(prev, Some(good));
        let last = reg.audit(0).unwrap().pop().unwrap();
        assert!(last.forced);
        assert_eq!((last.from, last.to), (Some(good), Some(pending)));
    }

    #[test]
    fn identical_weights_share_one_blob() {
        let tmp = tempfile::tempdir().unwrap();
        let reg = Registry::open(&tmp.path().join("reg"), key(1)).unwrap();
        let weights = vec![7u8; 100_000];
        let v1 = registered(&reg, tmp.path(), "a", &weights);
        assert_eq!(blob_files(&reg), 2);
        // The same weights with another manifest (other metrics): one more blob, the manifest.
        let v2 = registered(&reg, tmp.path(), "b", &weights);
        assert_eq!(blob_files(&reg), 3);
        assert_eq!(
            reg.artifact_path(v1).unwrap(),
            reg.artifact_path(v2).unwrap()
        );
        // The very same artifact again: nothing new.
        let v3 = reg.begin(lineage("snap-a", None)).unwrap();
        reg.register(v3, &tmp.path().join("a")).unwrap();
        assert_eq!(blob_files(&reg), 3);
        let path = reg.artifact_path(v1).unwrap();
        assert_eq!(fs::read(&path).unwrap(), weights);
        assert!(fs::metadata(&path).unwrap().permissions().readonly());
        let m1 = reg.verified_manifest(v1).unwrap();
        let m3 = reg.verified_manifest(v3).unwrap();
        assert_eq!(m1.files, m3.files);
        assert!(path.ends_with(format!("{}/{}", &m1.weights_sha256[..2], m1.weights_sha256)));
        let report = reg.verify().unwrap();
        assert!(report.is_ok(), "{:?}", report.problems);
        assert_eq!(report.blobs_checked, 6);
        assert!(report.info.is_empty());
    }

    #[test]
    fn bad_artifacts_are_refused_naming_the_file() {
        let tmp = tempfile::tempdir().unwrap();
        let reg = Registry::open(&tmp.path().join("reg"), key(1)).unwrap();
        let id = reg.begin(lineage("snap-a", None)).unwrap();

        let no_weights = artifact(tmp.path(), "w", b"x", "snap-a");
        fs::remove_file(no_weights.join(WEIGHTS_FILE)).unwrap();
        match reg.register(id, &no_weights) {
            Err(RegistryError::Artifact { path, .. }) => {
                assert_eq!(path, no_weights.join(WEIGHTS_FILE));
            }
            other => panic!("expected Artifact, got {other:?}"),
        }
        let no_manifest = artifact(tmp.path(), "m", b"x", "snap-a");
        fs::remove_file(no_manifest.join(ARTIFACT_MANIFEST_FILE)).unwrap();
        assert!(matches!(
            reg.register(id, &no_manifest),
            Err(RegistryError::Artifact { path, .. }) if path == no_manifest.join(ARTIFACT_MANIFEST_FILE)
        ));
        let not_json = artifact(tmp.path(), "j", b"x", "snap-a");
        fs::write(not_json.join(ARTIFACT_MANIFEST_FILE), b"{\"format\": ").unwrap();
        match reg.register(id, &not_json) {
            Err(e @ RegistryError::Artifact { .. }) => {
                let msg = e.to_string();
                assert!(msg.contains("not JSON"), "{msg}");
                assert!(msg.contains(&not_json.join(ARTIFACT_MANIFEST_FILE).display().to_string()));
            }
            other => panic!("expected Artifact, got {other:?}"),
        }
        let swapped = artifact(tmp.path(), "s", b"original", "snap-a");
        fs::write(swapped.join(WEIGHTS_FILE), b"retrained").unwrap();
        match reg.register(id, &swapped) {
            Err(RegistryError::WeightsHashMismatch { path, .. }) => {
                assert_eq!(path, swapped.join(WEIGHTS_FILE));
            }
            other => panic!("expected WeightsHashMismatch, got {other:?}"),
        }
        let other_snapshot = artifact(tmp.path(), "o", b"x", "snap-b");
        assert!(matches!(
            reg.register(id, &other_snapshot),
            Err(RegistryError::LineageMismatch { lineage, artifact, .. }) if lineage == "snap-a" && artifact == "snap-b"
        ));
        assert!(matches!(
            reg.register(id, &tmp.path().join("nowhere")),
            Err(RegistryError::Artifact { .. })
        ));
        // Nothing was stored and the version is still waiting for its artifact.
        assert_eq!(blob_files(&reg), 0);
        assert_eq!(fs::read_dir(tmp.path().join("reg/tmp")).unwrap().count(), 0);
        assert_eq!(reg.get(id).unwrap().status, Status::Training);
        reg.register(id, &artifact(tmp.path(), "ok", b"x", "snap-a"))
            .unwrap();
    }

    fn make_writable(path: &Path) {
        let mut perms = fs::metadata(path).unwrap().permissions();
        #[allow(clippy::permissions_set_readonly_false)]
        perms.set_readonly(false);
        fs::set_permissions(path, perms).unwrap();
    }

    #[test]
    fn verify_detects_a_corrupted_or_missing_blob() {
        let tmp = tempfile::tempdir().unwrap();
        let reg = Registry::open(&tmp.path().join("reg"), key(1)).unwrap();
        let v1 = registered(&reg, tmp.path(), "a", &[3u8; 4096]);
        let v2 = registered(&reg, tmp.path(), "b", &[4u8; 4096]);
        let report = reg.verify().unwrap();
        assert!(report.is_ok());
        assert_eq!(
            (
                report.versions,
                report.versions_with_artifact,
                report.blobs_checked
            ),
            (2, 2, 4)
        );

        let weights = reg.artifact_path(v1).unwrap();
        make_writable(&weights);
        let mut bytes = fs::read(&weights).unwrap();
        bytes[1234] ^= 0x01;
        fs::write(&weights, &bytes).unwrap();
        let report = reg.verify().unwrap();
        assert_eq!(report.problems.len(), 1, "{:?}", report.problems);
        let problem = &report.problems[0];
        assert_eq!(problem.subject, "v1");
        assert!(problem.message.contains(&weights.display().to_string()));
        assert!(problem.message.contains("content hashes to"));
        // Exporting the damaged version is refused rather than writing bad weights.
        assert!(matches!(
            reg.export(v1, &tmp.path().join("out1")),
            Err(RegistryError::BadBlob { .. })
        ));

        let m2 = reg.verified_manifest(v2).unwrap();
        let manifest_blob = reg
            .blobs
            .path(&m2.file(ARTIFACT_MANIFEST_FILE).unwrap().sha256);
        fs::remove_file(&manifest_blob).unwrap();
        let report = reg.verify().unwrap();
        assert_eq!(report.problems.len(), 2);
        assert_eq!(report.problems[1].subject, "v2");
        assert!(report.problems[1].message.contains("missing"));
    }

    #[test]
    fn verify_detects_a_tampered_manifest_and_gate_report() {
        let tmp = tempfile::tempdir().unwrap();
        let reg = Registry::open(&tmp.path().join("reg"), key(1)).unwrap();
        let v1 = validated(&reg, tmp.path(), "a", b"weights-a");
        let mut record = reg.get(v1).unwrap();
        let signed = record.manifest.as_mut().unwrap();
        signed.manifest_json = signed.manifest_json.replace("\"snap-a\"", "\"snap-z\"");
        let gate = record.gate_report.as_mut().unwrap();
        gate.manifest_json = gate.manifest_json.replace("true", "false");
        reg.versions
            .insert(v1.key(), serde_json::to_vec(&record).unwrap())
            .unwrap();
        let report = reg.verify().unwrap();
        let messages: Vec<String> = report.problems.iter().map(|p| p.to_string()).collect();
        assert_eq!(messages.len(), 3, "{messages:?}");
        assert!(messages[0].starts_with("v1: manifest: ") && messages[0].contains("altered"));
        assert_eq!(
            messages[1],
            "v1: its signed lineage differs from the record's"
        );
        assert!(messages[2].starts_with("v1: gate report: ") && messages[2].contains("altered"));
        assert!(matches!(
            reg.verified_manifest(v1),
            Err(RegistryError::Signing(SigningError::Tampered))
        ));
    }

    #[test]
    fn reopen_after_drop_keeps_everything() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("reg");
        let (records, aliases, log) = {
            let reg = Registry::open(&dir, key(1)).unwrap();
            let v1 = validated(&reg, tmp.path(), "a", b"weights-a");
            let v2 = registered(&reg, tmp.path(), "b", b"weights-b");
            reg.fail(reg.begin(lineage("snap-a", Some(v2))).unwrap(), "oom")
                .unwrap();
            reg.set_alias("canary", "production", v1, "alice", "go", false)
                .unwrap();
            (
                reg.list().unwrap(),
                reg.aliases().unwrap(),
                reg.audit(0).unwrap(),
            )
        };
        // A leftover temporary file (a crash mid-copy) is removed on open.
        fs::write(dir.join(TMP_DIR).join("123-0.blob.tmp"), b"half").unwrap();
        // Another key is refused: the registry's signatures would no longer verify.
        assert!(matches!(
            Registry::open(&dir, key(2)),
            Err(RegistryError::KeyMismatch { .. })
        ));
        let reg = Registry::open(&dir, key(1)).unwrap();
        assert_eq!(fs::read_dir(dir.join(TMP_DIR)).unwrap().count(), 0);
        assert_eq!(reg.list().unwrap(), records);
        assert_eq!(records.len(), 3);
        assert_eq!(reg.aliases().unwrap(), aliases);
        assert_eq!(reg.audit(0).unwrap(), log);
        assert_eq!(log.len(), 8);
        let report = reg.verify().unwrap();
        assert!(report.is_ok(), "{:?}", report.problems);
        assert_eq!(report.audit_entries, 8);
        // Counters survive: the next id and sequence number follow on.
        assert_eq!(reg.begin(lineage("snap-a", None)).unwrap(), VersionId(4));
        assert_eq!(reg.audit(9).unwrap()[0].seq, 9);
        // The exported artifact is byte-identical to what was registered.
        let out = tmp.path().join("export");
        reg.export(VersionId(1), &out).unwrap();
        for name in ARTIFACT_FILES {
            assert_eq!(
                fs::read(out.join(name)).unwrap(),
                fs::read(tmp.path().join("a").join(name)).unwrap()
            );
        }
        assert!(matches!(
            reg.export(VersionId(1), &out),
            Err(RegistryError::ExportExists { .. })
        ));
        assert!(matches!(
            reg.export(VersionId(3), &tmp.path().join("x")),
            Err(RegistryError::NoArtifact { .. })
        ));
    }

    #[test]
    fn a_second_open_of_the_same_directory_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("reg");
        let _reg = Registry::open(&dir, key(1)).unwrap();
        let err = Registry::open(&dir, key(1)).unwrap_err();
        assert!(err.to_string().contains("another process"), "{err}");
    }

    #[test]
    fn a_foreign_non_empty_directory_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        fs::write(tmp.path().join("notes.txt"), b"mine").unwrap();
        assert!(matches!(
            Registry::open(tmp.path(), key(1)),
            Err(RegistryError::Layout { .. })
        ));
        assert!(!tmp.path().join(DB_DIR).exists());
        // The key file the CLI creates first is not "foreign".
        let dir = tmp.path().join("reg");
        let reg = Registry::open_with_key_file(&dir).unwrap();
        assert_eq!(reg.key_id().len(), 64);
        drop(reg);
        let again = Registry::open_with_key_file(&dir).unwrap();
        assert_eq!(fs::metadata(dir.join(SIGNING_KEY_FILE)).unwrap().len(), 32);
        assert_eq!(again.verify().unwrap().versions, 0);
    }

    #[test]
    fn concurrent_registrations_get_distinct_ids() {
        let tmp = tempfile::tempdir().unwrap();
        let reg = Arc::new(Registry::open(&tmp.path().join("reg"), key(1)).unwrap());
        let per_thread = 6;
        let threads: Vec<_> = (0..2u8)
            .map(|t| {
                let reg = Arc::clone(&reg);
                let root = tmp.path().to_path_buf();
                std::thread::spawn(move || {
                    (0..per_thread)
                        .map(|i| {
                            let weights = vec![t * 16 + i; 50_000];
                            registered(&reg, &root, &format!("t{t}-{i}"), &weights)
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        let mut ids: Vec<VersionId> = threads
            .into_iter()
            .flat_map(|h| h.join().unwrap())
            .collect();
        ids.sort();
        let expected: Vec<VersionId> = (1..=2 * u64::from(per_thread)).map(VersionId).collect();
        assert_eq!(ids, expected);
        let records = reg.list().unwrap();
        assert!(records.iter().all(|r| r.status == Status::Registered));
        let log = reg.audit(0).unwrap();
        assert_eq!(log.len(), 4 * usize::from(per_thread));
        assert_eq!(
            log.iter().map(|e| e.seq).collect::<Vec<_>>(),
            (1..=log.len() as u64).collect::<Vec<_>>()
        );
        let report = reg.verify().unwrap();
        assert!(report.is_ok(), "{:?}", report.problems);
        assert_eq!(report.blobs_checked, 4 * usize::from(per_thread));
    }

    #[test]
    fn statuses_serialize_with_their_state_name() {
        let s = serde_json::to_value(Status::Rejected {
            reason: "slow".into(),
        })
        .unwrap();
        assert_eq!(
            s,
            serde_json::json!({"state": "rejected", "reason": "slow"})
        );
        assert_eq!(
            serde_json::to_value(Status::Registered).unwrap(),
            serde_json::json!({"state": "registered"})
        );
    }
}
