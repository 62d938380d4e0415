//! Model distribution, the vehicle side (issue 9; protocol in `edge/README.md`, "Model
//! distribution"): fetch a registry version from the hub over Zenoh, verify it against the
//! hub's ed25519 key and the signed sha256 of every file, and install it into the inactive A/B
//! slot, switching `<slot_dir>/production` only once the model loads.
//!
//! The edge pulls: it asks `hub/models/<version>/manifest` for the signed manifest, then
//! `hub/models/<version>/file/<name>?offset=..;length=..` for 1 MiB chunks of each file. A
//! chunk is appended to `<slot_dir>/staging/<version>/<name>.part`, so a killed agent resumes
//! from the part's length; the part's content is only trusted once the whole file hashes to the
//! signed sha256 (a damaged or forged part is discarded and the error names the file).
//!
//! Slot layout under `slot_dir`:
//!
//! ```text
//! production          symlink to slots/a or slots/b (what the agent loads), replaced by rename
//! slots/a, slots/b    installed artifacts (weights.safetensors, manifest.json, version)
//! slots/state.json    the active and the previous slot with their versions (for rollback), or
//!                     the shadow candidate installed in the other slot
//! staging/<version>/  files being fetched (<name>.part) or verified (<name>)
//! ```
//!
//! Why a symlink: `rename(2)` of a new link over `production` switches the model in one step,
//! and `production` stays a path the agent opens as a directory. One fetcher per `slot_dir` at a
//! time (the agent or `rr-edge fetch-model`).

use std::fs::{self, File, OpenOptions};
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use model_registry::signing::{self, SigningError};
use model_registry::{SignedManifest, VersionId, VersionManifest};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use zenoh::Session;
use zenoh::query::ConsolidationMode;

use crate::config::ModelSection;

/// Root of the hub's model keys.
pub const MODELS_ROOT: &str = "hub/models";
/// Bytes asked for per chunk query.
pub const MODEL_CHUNK_BYTES: u64 = 1 << 20;
/// The most bytes the hub serves in one chunk.
pub const MAX_MODEL_CHUNK_BYTES: u64 = crate::keys::MAX_UPLOAD_CHUNK_BYTES;
/// The production link under the slot directory.
pub const PRODUCTION: &str = "production";
/// The directory of the A/B slots under the slot directory.
pub const SLOTS_DIR: &str = "slots";
/// The slot state file under [`SLOTS_DIR`].
pub const STATE_FILE: &str = "state.json";
/// The staging directory under the slot directory.
pub const STAGING_DIR: &str = "staging";
/// The file an installed slot names its registry version in (read by [`crate::agent::load_model`]).
pub const VERSION_FILE: &str = "version";

/// The key of a version's signed manifest.
pub fn manifest_key(version: VersionId) -> String {
    format!("{MODELS_ROOT}/{version}/manifest")
}

/// The key of one file of a version (parameters `offset` and `length` select the bytes).
pub fn file_key(version: VersionId, name: &str) -> String {
    format!("{MODELS_ROOT}/{version}/file/{name}")
}

/// Why a model was not fetched or installed. Every refusal leaves `production` as it was.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The configuration names no trusted key, so nothing can be verified.
    #[error(
        "[model] has neither trusted_key nor trusted_key_file: set trusted_key = \"<hub public key, 64 hex digits>\" (rr-registry show V --json prints it as public_key_hex)"
    )]
    NoTrustedKey,
    /// Both ways of giving the key are set.
    #[error("[model] sets both trusted_key and trusted_key_file: keep one")]
    TwoTrustedKeys,
    /// The trusted key file cannot be read.
    #[error("[model] trusted_key_file {path}: {source}")]
    TrustedKeyFile {
        /// The file.
        path: PathBuf,
        /// The error.
        source: io::Error,
    },
    /// The trusted key is not an ed25519 public key.
    #[error("trusted key {key:?} is not an ed25519 public key (64 hex digits): {problem}")]
    BadTrustedKey {
        /// The key as configured.
        key: String,
        /// What is wrong.
        problem: String,
    },
    /// The hub answered a query with an error (unknown version, no artifact, bad range).
    #[error("the hub refused {key}: {message}")]
    Refused {
        /// The query's key.
        key: String,
        /// The hub's message.
        message: String,
    },
    /// No answer after every retry.
    #[error("{key}: no answer after {attempts} attempts ({last}); is the hub reachable?")]
    Unreachable {
        /// The query's key.
        key: String,
        /// Attempts made.
        attempts: u32,
        /// The last failure.
        last: String,
    },
    /// The manifest reply is not a signed manifest at all.
    #[error("{version}: the hub's manifest reply is not a signed manifest: {problem}")]
    NotAManifest {
        /// The version asked for.
        version: VersionId,
        /// What is wrong.
        problem: String,
    },
    /// The manifest carries no signature or no signer key.
    #[error("{version}: the manifest is unsigned (no {missing}); refused, nothing installed")]
    Unsigned {
        /// The version asked for.
        version: VersionId,
        /// What is missing.
        missing: &'static str,
    },
    /// The manifest is signed by another key than the trusted one.
    #[error(
        "{version}: the manifest is signed by key {signer}, not by the trusted hub key {trusted}; refused (another hub, or a forged manifest)"
    )]
    ForeignKey {
        /// The version asked for.
        version: VersionId,
        /// The signer the manifest names.
        signer: String,
        /// The trusted key.
        trusted: String,
    },
    /// The signature is malformed or does not match the manifest.
    #[error(
        "{version}: the manifest's signature does not verify ({problem}); refused, it was altered after signing"
    )]
    Tampered {
        /// The version asked for.
        version: VersionId,
        /// What the verification said.
        problem: String,
    },
    /// The manifest verifies but is not what was asked for (another version, odd file names).
    #[error("{version}: the signed manifest is unusable: {problem}")]
    BadManifest {
        /// The version asked for.
        version: VersionId,
        /// What is wrong.
        problem: String,
    },
    /// A chunk reply has another length than asked for.
    #[error("{key}: asked {asked} bytes at offset {offset}, the hub sent {got}")]
    BadChunk {
        /// The query's key.
        key: String,
        /// The offset asked for.
        offset: u64,
        /// Bytes asked for.
        asked: u64,
        /// Bytes received.
        got: u64,
    },
    /// A fetched file does not have the signed size or sha256; the part was discarded.
    #[error(
        "{version}/{name}: fetched {actual_bytes} bytes with sha256 {actual_sha256}, the signed manifest says {expected_bytes} bytes, sha256 {expected_sha256}; discarded (damaged on the hub or in transit): fetch again, and if it repeats run `rr-registry verify` on the hub"
    )]
    FileMismatch {
        /// The version.
        version: VersionId,
        /// The file.
        name: String,
        /// Signed size.
        expected_bytes: u64,
        /// Received size.
        actual_bytes: u64,
        /// Signed sha256.
        expected_sha256: String,
        /// Received sha256.
        actual_sha256: String,
    },
    /// The verified artifact does not load on this vehicle; production is unchanged.
    #[error(
        "{version}: the verified model does not load here ({problem}); refused, production unchanged"
    )]
    Load {
        /// The version.
        version: VersionId,
        /// Why.
        problem: String,
    },
    /// A file operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The error.
        source: io::Error,
    },
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> ModelError + '_ {
    move |source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The hub's public key from `[model]`: `trusted_key`, or the first line of `trusted_key_file`.
pub fn trusted_key(section: &ModelSection) -> Result<String, ModelError> {
    match (&section.trusted_key, &section.trusted_key_file) {
        (Some(_), Some(_)) => Err(ModelError::TwoTrustedKeys),
        (Some(k), None) => Ok(k.trim().to_string()),
        (None, Some(path)) => fs::read_to_string(path)
            .map(|s| s.trim().to_string())
            .map_err(|source| ModelError::TrustedKeyFile {
                path: path.clone(),
                source,
            }),
        (None, None) => Err(ModelError::NoTrustedKey),
    }
}

/// A signed manifest as it arrives, every field optional so that a missing signature is told
/// apart from a reply that is no manifest.
#[derive(Deserialize)]
struct Envelope {
    manifest_json: Option<String>,
    #[serde(default)]
    signature_hex: Option<String>,
    #[serde(default)]
    public_key_hex: Option<String>,
}

/// Parses the hub's manifest reply and verifies it against `trusted_key_hex`: an unsigned, a
/// foreign-signed and an altered manifest are distinct errors; the manifest must be for
/// `version` and name its files plainly.
pub fn verify_manifest_reply(
    version: VersionId,
    reply: &[u8],
    trusted_key_hex: &str,
) -> Result<VersionManifest, ModelError> {
    let envelope: Envelope =
        serde_json::from_slice(reply).map_err(|e| ModelError::NotAManifest {
            version,
            problem: e.to_string(),
        })?;
    let Some(manifest_json) = envelope.manifest_json else {
        return Err(ModelError::NotAManifest {
            version,
            problem: "no manifest_json".into(),
        });
    };
    let signature_hex = envelope.signature_hex.unwrap_or_default();
    let public_key_hex = envelope.public_key_hex.unwrap_or_default();
    if signature_hex.trim().is_empty() {
        return Err(ModelError::Unsigned {
            version,
            missing: "signature",
        });
    }
    if public_key_hex.trim().is_empty() {
        return Err(ModelError::Unsigned {
            version,
            missing: "signer key",
        });
    }
    let doc = SignedManifest {
        manifest_json,
        signature_hex,
        public_key_hex,
    };
    let manifest =
        signing::verify_version_manifest(&doc, trusted_key_hex).map_err(|e| match e {
            SigningError::ForeignKey { signer, trusted } => ModelError::ForeignKey {
                version,
                signer,
                trusted,
            },
            SigningError::BadTrustedKey { key, problem } => {
                ModelError::BadTrustedKey { key, problem }
            }
            e @ (SigningError::BadSignature { .. } | SigningError::Tampered) => {
                ModelError::Tampered {
                    version,
                    problem: e.to_string(),
                }
            }
            other => ModelError::BadManifest {
                version,
                problem: other.to_string(),
            },
        })?;
    if manifest.version != version {
        return Err(ModelError::BadManifest {
            version,
            problem: format!("it is the manifest of {}", manifest.version),
        });
    }
    if manifest.files.is_empty() {
        return Err(ModelError::BadManifest {
            version,
            problem: "it lists no files".into(),
        });
    }
    for f in &manifest.files {
        if !plain_file_name(&f.name) {
            return Err(ModelError::BadManifest {
                version,
                problem: format!("file name {:?} is not a plain file name", f.name),
            });
        }
    }
    Ok(manifest)
}

/// A name that is one path component and safe in a key: `[A-Za-z0-9._-]`, not starting with '.'.
fn plain_file_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 128
        && !name.starts_with('.')
        && name != VERSION_FILE
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
}

/// What a fetch is doing, for a progress display.
#[derive(Debug, Clone, PartialEq)]
pub enum Progress {
    /// The manifest verified.
    Verified {
        /// The version.
        version: VersionId,
        /// Files to fetch.
        files: usize,
        /// Their total size.
        bytes: u64,
    },
    /// A file starts (or resumes from a part left by an earlier fetch).
    FileStart {
        /// The file.
        name: String,
        /// Bytes already on disk.
        from: u64,
        /// Its size.
        bytes: u64,
    },
    /// A chunk was written.
    Chunk {
        /// The file.
        name: String,
        /// Bytes of the file on disk now.
        done: u64,
        /// Its size.
        bytes: u64,
        /// Chunks fetched by this call so far (all files).
        chunks: u64,
    },
    /// A file's size and sha256 match the signed manifest.
    FileVerified {
        /// The file.
        name: String,
    },
    /// The model loaded from the new slot; the production link is being switched.
    Loaded {
        /// The slot.
        slot: Slot,
    },
}

/// One of the two model slots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Slot {
    /// `slots/a`.
    A,
    /// `slots/b`.
    B,
}

impl Slot {
    /// The slot's directory name.
    pub fn name(self) -> &'static str {
        match self {
            Slot::A => "a",
            Slot::B => "b",
        }
    }

    /// The other slot.
    pub fn other(self) -> Slot {
        match self {
            Slot::A => Slot::B,
            Slot::B => Slot::A,
        }
    }

    /// The target of the production link for this slot, relative to the slot directory.
    pub fn link_target(self) -> PathBuf {
        Path::new(SLOTS_DIR).join(self.name())
    }
}

/// A slot and the version installed in it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SlotVersion {
    /// The slot.
    pub slot: Slot,
    /// The registry version in it.
    pub version: VersionId,
    /// Its weights' sha256.
    pub weights_sha256: String,
}

/// `slots/state.json`: what production runs and what it ran before (the rollback target).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SlotState {
    /// The slot `production` points to.
    pub active: SlotVersion,
    /// The slot it pointed to before, if any.
    pub previous: Option<SlotVersion>,
    /// The candidate installed in the other slot for shadow mode (which then holds no
    /// rollback target), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub candidate: Option<SlotVersion>,
}

/// Reads `slots/state.json`; `None` when there is none (nothing installed by a fetch yet).
pub fn read_state(slot_dir: &Path) -> Result<Option<SlotState>, ModelError> {
    let path = slot_dir.join(SLOTS_DIR).join(STATE_FILE);
    match fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| ModelError::Io {
                path,
                source: io::Error::new(io::ErrorKind::InvalidData, e),
            }),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(ModelError::Io { path, source }),
    }
}

/// The slot `<slot_dir>/production` links to, if it is a link to one.
pub fn active_slot(slot_dir: &Path) -> Option<Slot> {
    let target = fs::read_link(slot_dir.join(PRODUCTION)).ok()?;
    [Slot::A, Slot::B]
        .into_iter()
        .find(|s| target == s.link_target())
}

/// What a fetch installed.
#[derive(Debug, Clone, PartialEq)]
pub struct Installed {
    /// The version now in production.
    pub version: VersionId,
    /// The slot it is in.
    pub slot: Slot,
    /// Its directory.
    pub dir: PathBuf,
    /// Its weights' sha256 (checked against the signed manifest).
    pub weights_sha256: String,
    /// What ran before, now the rollback target.
    pub previous: Option<SlotVersion>,
    /// Bytes fetched by this call.
    pub bytes_fetched: u64,
    /// Bytes found in parts of an earlier, interrupted fetch.
    pub bytes_resumed: u64,
    /// Chunk queries answered during this call.
    pub chunks: u64,
    /// The version was already in production: nothing was fetched or switched.
    pub already_installed: bool,
}

/// How a fetch talks to the hub and checks the model.
#[derive(Debug, Clone, PartialEq)]
pub struct FetchOptions {
    /// Bytes per chunk query (1 to [`MAX_MODEL_CHUNK_BYTES`]).
    pub chunk_bytes: u64,
    /// Timeout of one query.
    pub query_timeout: Duration,
    /// Attempts per query before giving up (network failures only; an error reply is final).
    pub attempts: u32,
    /// First retry delay, doubled per attempt up to 8 times it.
    pub backoff: Duration,
    /// Device of the load check (`cpu` or `cuda`).
    pub device: String,
    /// The vehicle's cameras (`[sensors] cameras`); a model that needs another is refused.
    /// Empty: no check.
    pub cameras: Vec<String>,
}

impl Default for FetchOptions {
    fn default() -> Self {
        Self {
            chunk_bytes: MODEL_CHUNK_BYTES,
            query_timeout: Duration::from_secs(10),
            attempts: 4,
            backoff: Duration::from_millis(200),
            device: "cpu".into(),
            cameras: Vec::new(),
        }
    }
}

/// Fetches, verifies and installs model versions into one slot directory.
#[derive(Debug, Clone)]
pub struct ModelFetcher {
    session: Session,
    trusted_key_hex: String,
    slot_dir: PathBuf,
    options: FetchOptions,
}

enum Failure {
    Refused(String),
    Other(String),
}

impl ModelFetcher {
    /// A fetcher trusting `trusted_key_hex` (the hub's public key) that installs into `slot_dir`.
    pub fn new(session: Session, trusted_key_hex: &str, slot_dir: &Path) -> Self {
        Self {
            session,
            trusted_key_hex: trusted_key_hex.trim().to_string(),
            slot_dir: slot_dir.to_path_buf(),
            options: FetchOptions::default(),
        }
    }

    /// The same fetcher with other options.
    pub fn with_options(mut self, options: FetchOptions) -> Self {
        self.options = options;
        self
    }

    async fn query_once(&self, selector: &str) -> Result<Vec<u8>, Failure> {
        let timeout = self.options.query_timeout;
        let replies = self
            .session
            .get(selector)
            .consolidation(ConsolidationMode::None)
            .timeout(timeout)
            .await
            .map_err(|e| Failure::Other(format!("zenoh: {e}")))?;
        // Zenoh ends the query itself at `timeout`; the margin guards against that not happening.
        match tokio::time::timeout(timeout + Duration::from_secs(1), replies.recv_async()).await {
            Err(_) => Err(Failure::Other("timed out".into())),
            Ok(Err(_)) => Err(Failure::Other("no queryable answered".into())),
            Ok(Ok(reply)) => match reply.result() {
                Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
                Err(err) => {
                    let text = err.payload().try_to_string().map_or_else(
                        |_| format!("{} bytes that are not UTF-8", err.payload().len()),
                        |s| s.into_owned(),
                    );
                    // Zenoh reports its own timeout as this one-word error reply.
                    if text == "Timeout" {
                        Err(Failure::Other("timed out".into()))
                    } else {
                        Err(Failure::Refused(text))
                    }
                }
            },
        }
    }

    /// A query with retries and exponential backoff for network failures.
    async fn query(&self, selector: &str) -> Result<Vec<u8>, ModelError> {
        let attempts = self.options.attempts.max(1);
        let mut delay = self.options.backoff;
        let key = selector.split('?').next().unwrap_or(selector).to_string();
        let mut last = String::new();
        for attempt in 1..=attempts {
            match self.query_once(selector).await {
                Ok(bytes) => return Ok(bytes),
                Err(Failure::Refused(message)) => return Err(ModelError::Refused { key, message }),
                Err(Failure::Other(m)) => {
                    tracing::debug!(%selector, attempt, "models: query failed: {m}");
                    last = m;
                    if attempt < attempts {
                        tokio::time::sleep(delay).await;
                        delay = (delay * 2).min(self.options.backoff * 8);
                    }
                }
            }
        }
        Err(ModelError::Unreachable {
            key,
            attempts,
            last,
        })
    }

    /// Fetches and verifies `version`'s signed manifest.
    pub async fn fetch_manifest(&self, version: VersionId) -> Result<VersionManifest, ModelError> {
        let reply = self.query(&manifest_key(version)).await?;
        verify_manifest_reply(version, &reply, &self.trusted_key_hex)
    }

    /// Fetches `version`, verifies it, installs it into the inactive slot, checks that it loads
    /// and only then points `production` at it. `progress` hears every step.
    pub async fn fetch_and_install<P: FnMut(&Progress) + Send>(
        &self,
        version: VersionId,
        progress: P,
    ) -> Result<Installed, ModelError> {
        self.fetch_into(version, Role::Production, progress).await
    }

    /// Fetches `version` and installs it as the shadow candidate: into the slot `production`
    /// does not point to (its rollback target, if any, is discarded), load-checked, with
    /// `production` left as it was. A version already in that slot is not fetched again.
    pub async fn install_candidate<P: FnMut(&Progress) + Send>(
        &self,
        version: VersionId,
        progress: P,
    ) -> Result<Installed, ModelError> {
        self.fetch_into(version, Role::Candidate, progress).await
    }

    async fn fetch_into<P: FnMut(&Progress) + Send>(
        &self,
        version: VersionId,
        role: Role,
        mut progress: P,
    ) -> Result<Installed, ModelError> {
        // The key's form is checked before anything touches the network, so a typo says so
        // (whether it is a valid curve point is checked with the signature).
        let key = &self.trusted_key_hex;
        if key.len() != 64 || !key.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(ModelError::BadTrustedKey {
                key: key.clone(),
                problem: format!("{} characters, give 64 hex digits", key.len()),
            });
        }
        let manifest = self.fetch_manifest(version).await?;
        let total: u64 = manifest.files.iter().map(|f| f.bytes).sum();
        progress(&Progress::Verified {
            version,
            files: manifest.files.len(),
            bytes: total,
        });
        if role == Role::Candidate {
            let inactive = active_slot(&self.slot_dir).map_or(Slot::B, Slot::other);
            if let Some(found) = find_version(&self.slot_dir, version)
                && found.slot == inactive
                && found.weights_sha256 == manifest.weights_sha256
            {
                return Ok(Installed {
                    version,
                    slot: inactive,
                    dir: self.slot_dir.join(inactive.link_target()),
                    weights_sha256: manifest.weights_sha256,
                    previous: None,
                    bytes_fetched: 0,
                    bytes_resumed: 0,
                    chunks: 0,
                    already_installed: true,
                });
            }
        }
        if let (Role::Production, Some(state), Some(active)) = (
            role,
            read_state(&self.slot_dir)?,
            active_slot(&self.slot_dir),
        ) && state.active.slot == active
            && state.active.version == version
            && state.active.weights_sha256 == manifest.weights_sha256
        {
            return Ok(Installed {
                version,
                slot: active,
                dir: self.slot_dir.join(active.link_target()),
                weights_sha256: manifest.weights_sha256,
                previous: state.previous,
                bytes_fetched: 0,
                bytes_resumed: 0,
                chunks: 0,
                already_installed: true,
            });
        }
        let staging = self.slot_dir.join(STAGING_DIR).join(version.to_string());
        fs::create_dir_all(&staging).map_err(io_err(&staging))?;
        let mut counts = Counts::default();
        for file in &manifest.files {
            self.fetch_file(version, file, &staging, &mut counts, &mut progress)
                .await?;
        }
        let installed = {
            let options = self.options.clone();
            let slot_dir = self.slot_dir.clone();
            let manifest = manifest.clone();
            let (tx, rx) = std::sync::mpsc::channel();
            let result = tokio::task::spawn_blocking(move || {
                install(&slot_dir, &staging, &manifest, role, &options, &mut |p| {
                    let _ = tx.send(p.clone());
                })
            })
            .await
            .map_err(|e| ModelError::Load {
                version,
                problem: format!("the install task failed: {e}"),
            })?;
            for p in rx.try_iter() {
                progress(&p);
            }
            result?
        };
        Ok(Installed {
            bytes_fetched: counts.fetched,
            bytes_resumed: counts.resumed,
            chunks: counts.chunks,
            ..installed
        })
    }

    async fn fetch_file<P: FnMut(&Progress) + Send>(
        &self,
        version: VersionId,
        file: &model_registry::ArtifactFile,
        staging: &Path,
        counts: &mut Counts,
        progress: &mut P,
    ) -> Result<(), ModelError> {
        let done = staging.join(&file.name);
        if fs::symlink_metadata(&done).is_ok() {
            // Verified by an earlier, interrupted fetch; checked again since disks fail.
            let (sha, bytes) = hash_file(&done)?;
            if sha == file.sha256 && bytes == file.bytes {
                progress(&Progress::FileVerified {
                    name: file.name.clone(),
                });
                return Ok(());
            }
            fs::remove_file(&done).map_err(io_err(&done))?;
        }
        let part = staging.join(format!("{}.part", file.name));
        let mut out = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&part)
            .map_err(io_err(&part))?;
        let mut offset = out.metadata().map_err(io_err(&part))?.len();
        if offset > file.bytes {
            // Longer than the signed file: not a prefix of it.
            out.set_len(0).map_err(io_err(&part))?;
            offset = 0;
        }
        counts.resumed += offset;
        progress(&Progress::FileStart {
            name: file.name.clone(),
            from: offset,
            bytes: file.bytes,
        });
        let chunk = self.options.chunk_bytes.clamp(1, MAX_MODEL_CHUNK_BYTES);
        let key = file_key(version, &file.name);
        while offset < file.bytes {
            let length = chunk.min(file.bytes - offset);
            let bytes = self
                .query(&format!("{key}?offset={offset};length={length}"))
                .await?;
            if bytes.len() as u64 != length {
                return Err(ModelError::BadChunk {
                    key,
                    offset,
                    asked: length,
                    got: bytes.len() as u64,
                });
            }
            out.write_all(&bytes).map_err(io_err(&part))?;
            offset += length;
            counts.fetched += length;
            counts.chunks += 1;
            progress(&Progress::Chunk {
                name: file.name.clone(),
                done: offset,
                bytes: file.bytes,
                chunks: counts.chunks,
            });
        }
        out.sync_all().map_err(io_err(&part))?;
        drop(out);
        let (sha, bytes) = hash_file(&part)?;
        if sha != file.sha256 || bytes != file.bytes {
            fs::remove_file(&part).map_err(io_err(&part))?;
            return Err(ModelError::FileMismatch {
                version,
                name: file.name.clone(),
                expected_bytes: file.bytes,
                actual_bytes: bytes,
                expected_sha256: file.sha256.clone(),
                actual_sha256: sha,
            });
        }
        fs::rename(&part, &done).map_err(io_err(&done))?;
        sync_dir(staging)?;
        progress(&Progress::FileVerified {
            name: file.name.clone(),
        });
        Ok(())
    }
}

/// What an install is for: production (switched to) or the shadow candidate (beside it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Production,
    Candidate,
}

#[derive(Default)]
struct Counts {
    fetched: u64,
    resumed: u64,
    chunks: u64,
}

/// [`ModelFetcher::fetch_and_install`] with the default options.
pub async fn fetch_and_install<P: FnMut(&Progress) + Send>(
    session: &Session,
    version: VersionId,
    trusted_key_hex: &str,
    slot_dir: &Path,
    progress: P,
) -> Result<Installed, ModelError> {
    ModelFetcher::new(session.clone(), trusted_key_hex, slot_dir)
        .fetch_and_install(version, progress)
        .await
}

fn hash_file(path: &Path) -> Result<(String, u64), ModelError> {
    let mut f = File::open(path).map_err(io_err(path))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut total = 0u64;
    loop {
        let n = f.read(&mut buf).map_err(io_err(path))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
        total += n as u64;
    }
    Ok((signing::hex(&hasher.finalize()), total))
}

fn sync_dir(dir: &Path) -> Result<(), ModelError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io_err(dir))
}

fn remove_dir_if_present(dir: &Path) -> Result<(), ModelError> {
    match fs::remove_dir_all(dir) {
        Err(e) if e.kind() != io::ErrorKind::NotFound => Err(ModelError::Io {
            path: dir.to_path_buf(),
            source: e,
        }),
        _ => Ok(()),
    }
}

/// Writes `bytes` to `path` durably: temporary file, fsync, rename, fsync of the directory.
pub(crate) fn write_durably(path: &Path, bytes: &[u8]) -> Result<(), ModelError> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let tmp = path.with_extension("tmp");
    let mut f = File::create(&tmp).map_err(io_err(&tmp))?;
    f.write_all(bytes).map_err(io_err(&tmp))?;
    f.sync_all().map_err(io_err(&tmp))?;
    drop(f);
    fs::rename(&tmp, path).map_err(io_err(path))?;
    sync_dir(dir)
}

/// Moves the verified files from `staging` into the inactive slot, checks that the model loads
/// there, then (for production) switches `production` to it, and records the state.
/// Synchronous (file work and the model load).
fn install(
    slot_dir: &Path,
    staging: &Path,
    manifest: &VersionManifest,
    role: Role,
    options: &FetchOptions,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Installed, ModelError> {
    let version = manifest.version;
    let slots = slot_dir.join(SLOTS_DIR);
    fs::create_dir_all(&slots).map_err(io_err(&slots))?;
    let production = slot_dir.join(PRODUCTION);
    let previous_state = read_state(slot_dir)?;
    let mut active = active_slot(slot_dir);
    if active.is_none() {
        if let Ok(meta) = fs::symlink_metadata(&production) {
            if meta.is_dir() {
                // A model installed by hand as a plain directory: it becomes slot a, so the
                // switch below is a rename of a link and it stays the rollback target.
                let a = slots.join(Slot::A.name());
                remove_dir_if_present(&a)?;
                fs::rename(&production, &a).map_err(io_err(&a))?;
                switch_production(slot_dir, Slot::A)?;
                active = Some(Slot::A);
            } else {
                return Err(ModelError::Io {
                    path: production,
                    source: io::Error::other(
                        "is neither a model directory nor a link to slots/a or slots/b: move it away",
                    ),
                });
            }
        }
    }
    // Without a production a candidate takes slot b, so a later production fetch (slot a)
    // keeps it.
    let target = match (active, role) {
        (Some(a), _) => a.other(),
        (None, Role::Production) => Slot::A,
        (None, Role::Candidate) => Slot::B,
    };
    let tmp = slots.join(format!(".tmp-{}", target.name()));
    remove_dir_if_present(&tmp)?;
    fs::create_dir(&tmp).map_err(io_err(&tmp))?;
    for file in &manifest.files {
        let from = staging.join(&file.name);
        let to = tmp.join(&file.name);
        fs::rename(&from, &to).map_err(io_err(&to))?;
    }
    {
        let path = tmp.join(VERSION_FILE);
        let mut f = File::create(&path).map_err(io_err(&path))?;
        f.write_all(format!("{version}\n").as_bytes())
            .map_err(io_err(&path))?;
        f.sync_all().map_err(io_err(&path))?;
    }
    sync_dir(&tmp)?;
    if let Err(problem) = load_check(&tmp, options) {
        remove_dir_if_present(&tmp)?;
        remove_dir_if_present(staging)?;
        tracing::warn!(%version, "models: refused: does not load: {problem}");
        return Err(ModelError::Load { version, problem });
    }
    progress(&Progress::Loaded { slot: target });
    let dest = slots.join(target.name());
    let old = slots.join(format!(".old-{}", target.name()));
    remove_dir_if_present(&old)?;
    if fs::symlink_metadata(&dest).is_ok() {
        fs::rename(&dest, &old).map_err(io_err(&old))?;
    }
    fs::rename(&tmp, &dest).map_err(io_err(&dest))?;
    sync_dir(&slots)?;
    remove_dir_if_present(&old)?;
    let installed = SlotVersion {
        slot: target,
        version,
        weights_sha256: manifest.weights_sha256.clone(),
    };
    if role == Role::Candidate {
        // Production stays; the state says the other slot now holds the candidate (and no
        // rollback target). Without a production there is no state to record it in: the
        // slot's own version and manifest files describe it.
        let state = active.and_then(|slot| {
            previous_state
                .filter(|s| s.active.slot == slot)
                .map(|s| s.active)
                .or_else(|| slot_version_on_disk(&slots, slot))
        });
        if let Some(active) = state {
            write_state(
                slot_dir,
                &SlotState {
                    active,
                    previous: None,
                    candidate: Some(installed.clone()),
                },
            )?;
        }
        remove_dir_if_present(staging)?;
        tracing::info!(%version, slot = target.name(), "models: installed the shadow candidate");
        return Ok(Installed {
            version,
            slot: target,
            dir: dest,
            weights_sha256: manifest.weights_sha256.clone(),
            previous: None,
            bytes_fetched: 0,
            bytes_resumed: 0,
            chunks: 0,
            already_installed: false,
        });
    }
    switch_production(slot_dir, target)?;
    let previous = active.and_then(|slot| {
        previous_state
            .filter(|s| s.active.slot == slot)
            .map(|s| s.active)
            .or_else(|| slot_version_on_disk(&slots, slot))
    });
    write_state(
        slot_dir,
        &SlotState {
            active: installed,
            previous: previous.clone(),
            candidate: None,
        },
    )?;
    remove_dir_if_present(staging)?;
    tracing::info!(%version, slot = target.name(), "models: installed and switched production");
    Ok(Installed {
        version,
        slot: target,
        dir: dest,
        weights_sha256: manifest.weights_sha256.clone(),
        previous,
        bytes_fetched: 0,
        bytes_resumed: 0,
        chunks: 0,
        already_installed: false,
    })
}

/// Writes `slots/state.json` durably.
fn write_state(slot_dir: &Path, state: &SlotState) -> Result<(), ModelError> {
    let path = slot_dir.join(SLOTS_DIR).join(STATE_FILE);
    let json = serde_json::to_vec_pretty(state).map_err(|e| ModelError::Io {
        path: path.clone(),
        source: io::Error::other(e),
    })?;
    write_durably(&path, &json)
}

/// The slot holding `version`, from the slots' own `version` and `manifest.json` files (the
/// files are what the agent would load, whatever the state file says).
pub fn find_version(slot_dir: &Path, version: VersionId) -> Option<SlotVersion> {
    let slots = slot_dir.join(SLOTS_DIR);
    [Slot::A, Slot::B]
        .into_iter()
        .filter_map(|s| slot_version_on_disk(&slots, s))
        .find(|s| s.version == version)
}

/// Points `production` at the slot that already holds `version` (a rollback to the previous
/// slot, or the promotion of the shadow candidate): no download, one `rename(2)` of the link,
/// then the state records the slot `production` left as the rollback target. The caller loads
/// the slot first (the agent does, and a slot only ever holds a verified model that passed a
/// load check when it was installed). Returns the new state.
pub fn switch_production_to(slot_dir: &Path, version: VersionId) -> Result<SlotState, ModelError> {
    let Some(target) = find_version(slot_dir, version) else {
        return Err(ModelError::Io {
            path: slot_dir.join(SLOTS_DIR),
            source: io::Error::new(
                io::ErrorKind::NotFound,
                format!("neither slot holds {version}: fetch it"),
            ),
        });
    };
    let slots = slot_dir.join(SLOTS_DIR);
    let active = active_slot(slot_dir);
    if active == Some(target.slot) {
        let state = read_state(slot_dir)?.filter(|s| s.active == target);
        return match state {
            Some(s) => Ok(s),
            None => {
                let s = SlotState {
                    previous: slot_version_on_disk(&slots, target.slot.other()),
                    active: target,
                    candidate: None,
                };
                write_state(slot_dir, &s)?;
                Ok(s)
            }
        };
    }
    if let Ok(meta) = fs::symlink_metadata(slot_dir.join(PRODUCTION))
        && !meta.file_type().is_symlink()
    {
        return Err(ModelError::Io {
            path: slot_dir.join(PRODUCTION),
            source: io::Error::other(
                "is not a link to slots/a or slots/b (installed by hand?): fetch the version instead",
            ),
        });
    }
    let previous = active.and_then(|slot| {
        read_state(slot_dir)
            .ok()
            .flatten()
            .filter(|s| s.active.slot == slot)
            .map(|s| s.active)
            .or_else(|| slot_version_on_disk(&slots, slot))
    });
    switch_production(slot_dir, target.slot)?;
    let state = SlotState {
        active: target,
        previous,
        candidate: None,
    };
    write_state(slot_dir, &state)?;
    tracing::info!(%version, slot = state.active.slot.name(), "models: production switched to a slot already installed");
    Ok(state)
}

/// The version and weights hash a slot holds, from its `version` and `manifest.json` files
/// (for a slot the state file does not describe, e.g. one installed by hand).
fn slot_version_on_disk(slots: &Path, slot: Slot) -> Option<SlotVersion> {
    let dir = slots.join(slot.name());
    let version = fs::read_to_string(dir.join(VERSION_FILE))
        .ok()?
        .trim()
        .parse::<VersionId>()
        .ok()?;
    let manifest: serde_json::Value =
        serde_json::from_slice(&fs::read(dir.join(model_registry::ARTIFACT_MANIFEST_FILE)).ok()?)
            .ok()?;
    Some(SlotVersion {
        slot,
        version,
        weights_sha256: manifest.get("weights_sha256")?.as_str()?.to_string(),
    })
}

/// Points `<slot_dir>/production` at `slot` in one step: a new link renamed over the old one.
fn switch_production(slot_dir: &Path, slot: Slot) -> Result<(), ModelError> {
    let link = slot_dir.join(".production.tmp");
    match fs::remove_file(&link) {
        Err(e) if e.kind() != io::ErrorKind::NotFound => return Err(io_err(&link)(e)),
        _ => {}
    }
    std::os::unix::fs::symlink(slot.link_target(), &link).map_err(io_err(&link))?;
    let production = slot_dir.join(PRODUCTION);
    fs::rename(&link, &production).map_err(io_err(&production))?;
    sync_dir(slot_dir)
}

/// Loads the model in `dir` as the agent would, and checks its cameras against the vehicle's.
fn load_check(dir: &Path, options: &FetchOptions) -> Result<(), String> {
    let model = crate::agent::load_model(dir, &options.device)?;
    let missing: Vec<&String> = model
        .predictor
        .manifest()
        .config
        .cameras
        .iter()
        .filter(|c| !options.cameras.is_empty() && !options.cameras.contains(c))
        .collect();
    if missing.is_empty() {
        Ok(())
    } else {
        Err(format!(
            "the model needs camera(s) {missing:?}, which this vehicle's sensors.cameras ({:?}) does not have",
            options.cameras
        ))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use ed25519_dalek::SigningKey;
    use model_registry::{ArtifactFile, Lineage};

    fn manifest(version: u64, key: &SigningKey, name: &str) -> VersionManifest {
        VersionManifest {
            format: model_registry::manifest::VERSION_MANIFEST_FORMAT.into(),
            version: VersionId(version),
            created_unix_s: 1,
            lineage: Lineage {
                dataset_snapshot: "s".into(),
                parent: None,
                training_config: serde_json::Value::Null,
                code_version: "c".into(),
            },
            files: vec![ArtifactFile {
                name: name.into(),
                sha256: "00".repeat(32),
                bytes: 3,
            }],
            weights_sha256: "00".repeat(32),
            metrics: serde_json::Value::Null,
            key_id: signing::public_key_hex(key),
        }
    }

    fn signed(m: &VersionManifest, key: &SigningKey) -> SignedManifest {
        signing::sign_document(key, m).unwrap()
    }

    #[test]
    fn the_manifest_reply_is_refused_unless_signed_by_the_trusted_key_for_the_version() {
        let hub = SigningKey::from_bytes(&[7; 32]);
        let other = SigningKey::from_bytes(&[8; 32]);
        let trusted = signing::public_key_hex(&hub);
        let good = signed(&manifest(3, &hub, "weights.safetensors"), &hub);
        let bytes = serde_json::to_vec(&good).unwrap();
        let m = verify_manifest_reply(VersionId(3), &bytes, &trusted).unwrap();
        assert_eq!(m.version, VersionId(3));
        assert_eq!(m.files[0].bytes, 3);

        let mut unsigned = good.clone();
        unsigned.signature_hex.clear();
        let e = verify_manifest_reply(
            VersionId(3),
            &serde_json::to_vec(&unsigned).unwrap(),
            &trusted,
        );
        assert!(
            matches!(
                e,
                Err(ModelError::Unsigned {
                    missing: "signature",
                    ..
                })
            ),
            "{e:?}"
        );
        let bare = serde_json::json!({ "manifest_json": good.manifest_json });
        let e = verify_manifest_reply(VersionId(3), &serde_json::to_vec(&bare).unwrap(), &trusted);
        assert!(matches!(e, Err(ModelError::Unsigned { .. })), "{e:?}");

        let foreign = signed(&manifest(3, &other, "weights.safetensors"), &other);
        let e = verify_manifest_reply(
            VersionId(3),
            &serde_json::to_vec(&foreign).unwrap(),
            &trusted,
        );
        assert!(matches!(e, Err(ModelError::ForeignKey { .. })), "{e:?}");

        let mut tampered = good.clone();
        tampered.manifest_json = tampered.manifest_json.replace("\"bytes\":3", "\"bytes\":4");
        let e = verify_manifest_reply(
            VersionId(3),
            &serde_json::to_vec(&tampered).unwrap(),
            &trusted,
        );
        assert!(matches!(e, Err(ModelError::Tampered { .. })), "{e:?}");

        let e = verify_manifest_reply(VersionId(4), &bytes, &trusted);
        assert!(matches!(e, Err(ModelError::BadManifest { .. })), "{e:?}");
        let sneaky = signed(&manifest(3, &hub, "../production"), &hub);
        let e = verify_manifest_reply(
            VersionId(3),
            &serde_json::to_vec(&sneaky).unwrap(),
            &trusted,
        );
        assert!(matches!(e, Err(ModelError::BadManifest { .. })), "{e:?}");
        let e = verify_manifest_reply(VersionId(3), b"not json", &trusted);
        assert!(matches!(e, Err(ModelError::NotAManifest { .. })), "{e:?}");
        let e = verify_manifest_reply(VersionId(3), &bytes, "abc");
        assert!(matches!(e, Err(ModelError::BadTrustedKey { .. })), "{e:?}");
    }

    #[test]
    fn the_trusted_key_comes_from_the_config_or_its_file_and_its_absence_is_an_error() {
        let tmp = tempfile::tempdir().unwrap();
        let mut section = ModelSection {
            slot_dir: tmp.path().into(),
            device: "cpu".into(),
            trusted_key: None,
            trusted_key_file: None,
            follow_assignments: true,
        };
        assert!(matches!(
            trusted_key(&section),
            Err(ModelError::NoTrustedKey)
        ));
        assert!(
            trusted_key(&section)
                .unwrap_err()
                .to_string()
                .contains("trusted_key")
        );
        section.trusted_key = Some(" ab12 ".into());
        assert_eq!(trusted_key(&section).unwrap(), "ab12");
        let file = tmp.path().join("hub.pub");
        fs::write(&file, "cd34\n").unwrap();
        section.trusted_key_file = Some(file.clone());
        assert!(matches!(
            trusted_key(&section),
            Err(ModelError::TwoTrustedKeys)
        ));
        section.trusted_key = None;
        assert_eq!(trusted_key(&section).unwrap(), "cd34");
        section.trusted_key_file = Some(tmp.path().join("missing"));
        assert!(matches!(
            trusted_key(&section),
            Err(ModelError::TrustedKeyFile { .. })
        ));
    }

    #[test]
    fn production_switches_by_renaming_a_link_and_stays_a_directory_path() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        fs::create_dir_all(dir.join("slots/a")).unwrap();
        fs::create_dir_all(dir.join("slots/b")).unwrap();
        fs::write(dir.join("slots/a/version"), "v1").unwrap();
        fs::write(dir.join("slots/b/version"), "v2").unwrap();
        assert_eq!(active_slot(dir), None);
        switch_production(dir, Slot::A).unwrap();
        assert_eq!(active_slot(dir), Some(Slot::A));
        assert_eq!(
            fs::read_to_string(dir.join("production/version")).unwrap(),
            "v1"
        );
        switch_production(dir, Slot::B).unwrap();
        assert_eq!(active_slot(dir), Some(Slot::B));
        assert_eq!(
            fs::read_to_string(dir.join("production/version")).unwrap(),
            "v2"
        );
        assert!(dir.join("production").is_dir());
        assert!(!dir.join(".production.tmp").exists());
    }

    #[test]
    fn file_names_must_be_plain() {
        assert!(plain_file_name("weights.safetensors"));
        assert!(plain_file_name("manifest.json"));
        for bad in ["", "..", ".hidden", "a/b", "version", "x*", "a?b"] {
            assert!(!plain_file_name(bad), "{bad}");
        }
    }
}
