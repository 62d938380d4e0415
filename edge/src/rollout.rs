//! The assignment follower (issue 9; protocol in `edge/README.md`, "Assignments"): the running
//! agent subscribes to its group's signed assignment (`hub/assignments/<group>`), asks for the
//! current one once at start, verifies each against the trusted hub key and makes what it says
//! run: the production model (switched to in a slot when it is there, fetched otherwise) and
//! the shadow candidate (installed in the other slot without moving `production`).
//!
//! It runs as its own task: downloads and model loads never block a frame. A loaded model is
//! handed to the RoadRunner thread, which swaps it in between frames. Whatever is refused or
//! fails is counted (`assignment_refused`, `model_refused`), logged and on the status, and the
//! running models stay.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::Sender;
use std::time::{Duration, Instant};

use model_registry::signing::{self, SigningError};
use model_registry::{ModelAssignment, SignedDocument, VersionId};
use serde::{Deserialize, Serialize};
use zenoh::Session;

use crate::agent::{Counters, ModelUpdate, ProductionModel};
use crate::config::EdgeConfig;
use crate::models::{self, FetchOptions, ModelError, ModelFetcher};

/// The file under the slot directory that remembers the last assignment applied (its
/// `audit_seq` is the replay protection across restarts).
pub const APPLIED_FILE: &str = "assignment.json";

/// How long the start-up query for the current assignment waits.
const INITIAL_QUERY_TIMEOUT: Duration = Duration::from_secs(5);
/// First wait before an assignment whose install failed is tried again (doubling, at most
/// [`MAX_RETRY`]); the hub puts it again every few seconds meanwhile.
const FIRST_RETRY: Duration = Duration::from_secs(5);
const MAX_RETRY: Duration = Duration::from_secs(300);

/// Why an assignment was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AssignmentRefusal {
    /// The payload is not a signed document.
    #[error("not a signed assignment ({0}); ignored")]
    Malformed(String),
    /// The envelope has no signature or no signer.
    #[error("unsigned (no {0}); ignored")]
    Unsigned(&'static str),
    /// Signed by another key than the trusted hub key.
    #[error(
        "signed by key {signer}, not by the trusted hub key {trusted}; ignored (another hub, or forged)"
    )]
    ForeignKey {
        /// The signer it names.
        signer: String,
        /// The trusted key.
        trusted: String,
    },
    /// The signature does not match the document.
    #[error("the signature does not verify ({0}): altered after signing; ignored")]
    Tampered(String),
    /// Signed by the hub, but not a valid assignment (format, key id, content).
    #[error("signed but not a valid assignment: {0}; ignored")]
    Invalid(String),
    /// The trusted key itself is unusable.
    #[error("{0}")]
    BadTrustedKey(String),
    /// For another group.
    #[error("for group `{got}`, but this vehicle is in `{ours}`; ignored")]
    OtherGroup {
        /// The assignment's group.
        got: String,
        /// The vehicle's group.
        ours: String,
    },
    /// Older than the last one applied.
    #[error(
        "audit_seq {got} is below {applied}, the last one applied: an old assignment replayed; ignored"
    )]
    Stale {
        /// The assignment's sequence number.
        got: u64,
        /// The last applied.
        applied: u64,
    },
}

impl AssignmentRefusal {
    /// A short name of the reason.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Malformed(_) => "malformed",
            Self::Unsigned(_) => "unsigned",
            Self::ForeignKey { .. } => "foreign_key",
            Self::Tampered(_) => "tampered",
            Self::Invalid(_) => "invalid",
            Self::BadTrustedKey(_) => "bad_trusted_key",
            Self::OtherGroup { .. } => "other_group",
            Self::Stale { .. } => "stale",
        }
    }
}

/// The envelope as it arrives, fields optional so a missing signature is told apart.
#[derive(Deserialize)]
struct Envelope {
    manifest_json: Option<String>,
    #[serde(default)]
    signature_hex: Option<String>,
    #[serde(default)]
    public_key_hex: Option<String>,
}

/// Verifies an assignment payload (a JSON `SignedDocument`) against `trusted_key_hex` and
/// checks it is for `group` and not older than `last_applied`.
pub fn check_assignment(
    payload: &[u8],
    trusted_key_hex: &str,
    group: &str,
    last_applied: Option<u64>,
) -> Result<ModelAssignment, AssignmentRefusal> {
    let env: Envelope =
        serde_json::from_slice(payload).map_err(|e| AssignmentRefusal::Malformed(e.to_string()))?;
    let manifest_json = env
        .manifest_json
        .ok_or_else(|| AssignmentRefusal::Malformed("no manifest_json".into()))?;
    let signature_hex = env.signature_hex.unwrap_or_default();
    let public_key_hex = env.public_key_hex.unwrap_or_default();
    if signature_hex.trim().is_empty() {
        return Err(AssignmentRefusal::Unsigned("signature"));
    }
    if public_key_hex.trim().is_empty() {
        return Err(AssignmentRefusal::Unsigned("signer key"));
    }
    let doc = SignedDocument {
        manifest_json,
        signature_hex,
        public_key_hex,
    };
    let a = signing::verify_assignment(&doc, trusted_key_hex).map_err(|e| match e {
        SigningError::ForeignKey { signer, trusted } => {
            AssignmentRefusal::ForeignKey { signer, trusted }
        }
        e @ (SigningError::BadSignature { .. } | SigningError::Tampered) => {
            AssignmentRefusal::Tampered(e.to_string())
        }
        e @ SigningError::BadTrustedKey { .. } => AssignmentRefusal::BadTrustedKey(e.to_string()),
        other => AssignmentRefusal::Invalid(other.to_string()),
    })?;
    if a.group != group {
        return Err(AssignmentRefusal::OtherGroup {
            got: a.group,
            ours: group.to_string(),
        });
    }
    if let Some(applied) = last_applied
        && a.audit_seq < applied
    {
        return Err(AssignmentRefusal::Stale {
            got: a.audit_seq,
            applied,
        });
    }
    Ok(a)
}

/// `<slot_dir>/assignment.json`: the last assignment applied.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AppliedAssignment {
    /// Its group.
    pub group: String,
    /// Its audit sequence number.
    pub audit_seq: u64,
    /// Its production model.
    pub production: Option<VersionId>,
    /// Its candidate.
    pub candidate: Option<VersionId>,
}

/// Reads `<slot_dir>/assignment.json`; `None` when there is none.
pub fn read_applied(slot_dir: &Path) -> Result<Option<AppliedAssignment>, ModelError> {
    let path = slot_dir.join(APPLIED_FILE);
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| ModelError::Io {
                path,
                source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(ModelError::Io { path, source }),
    }
}

/// Writes `<slot_dir>/assignment.json` durably.
pub fn write_applied(slot_dir: &Path, applied: &AppliedAssignment) -> Result<(), ModelError> {
    std::fs::create_dir_all(slot_dir).map_err(|source| ModelError::Io {
        path: slot_dir.to_path_buf(),
        source,
    })?;
    let path = slot_dir.join(APPLIED_FILE);
    let json = serde_json::to_vec_pretty(applied).map_err(|e| ModelError::Io {
        path: path.clone(),
        source: std::io::Error::other(e),
    })?;
    models::write_durably(&path, &json)
}

/// Counters of the follower.
#[derive(Debug, Default)]
pub struct FollowerCounters {
    /// Assignment payloads received (subscription and start-up query).
    pub received: AtomicU64,
    /// Assignments applied (everything they name runs).
    pub applied: AtomicU64,
    /// Assignments refused (signature, group, replay).
    pub refused: AtomicU64,
    /// Model installs or loads that failed.
    pub install_failures: AtomicU64,
}

/// A snapshot of [`FollowerCounters`], in the run report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AssignmentStats {
    /// See [`FollowerCounters::received`].
    pub received: u64,
    /// See [`FollowerCounters::applied`].
    pub applied: u64,
    /// See [`FollowerCounters::refused`].
    pub refused: u64,
    /// See [`FollowerCounters::install_failures`].
    pub install_failures: u64,
}

impl FollowerCounters {
    /// The counts now.
    pub fn snapshot(&self) -> AssignmentStats {
        AssignmentStats {
            received: self.received.load(Ordering::Relaxed),
            applied: self.applied.load(Ordering::Relaxed),
            refused: self.refused.load(Ordering::Relaxed),
            install_failures: self.install_failures.load(Ordering::Relaxed),
        }
    }
}

/// What the follower needs from the agent.
pub(crate) struct Follower {
    pub session: Session,
    pub config: EdgeConfig,
    pub trusted_key: String,
    pub updates: Sender<ModelUpdate>,
    pub counters: Arc<Counters>,
    pub stats: Arc<FollowerCounters>,
    /// The production version the agent started with, when it names a registry version.
    pub production: Option<VersionId>,
}

/// An assignment whose install failed, and when to try it again.
struct Retry {
    what: (u64, Option<VersionId>, Option<VersionId>),
    at: Instant,
    delay: Duration,
}

impl Follower {
    /// Follows the group's assignments until the task is aborted.
    pub(crate) async fn run(mut self) {
        let group = self.config.vehicle.group.clone();
        let key = crate::keys::assignment_key(&group);
        let (tx, mut rx) = tokio::sync::mpsc::channel::<Vec<u8>>(16);
        let sub_tx = tx.clone();
        let subscriber = self
            .session
            .declare_subscriber(key.clone())
            .callback(move |s| {
                // Full: the hub puts the assignment again within seconds.
                let _ = sub_tx.try_send(s.payload().to_bytes().into_owned());
            })
            .await;
        let _subscriber = match subscriber {
            Ok(s) => s,
            Err(e) => {
                self.counters.reject(
                    "assignment_follow",
                    &format!("cannot subscribe to {key}: {e}; assignments are not followed"),
                );
                return;
            }
        };
        {
            let session = self.session.clone();
            let key = key.clone();
            tokio::spawn(async move {
                let Ok(replies) = session.get(key).timeout(INITIAL_QUERY_TIMEOUT).await else {
                    return;
                };
                while let Ok(reply) = replies.recv_async().await {
                    if let Ok(sample) = reply.result() {
                        let _ = tx.send(sample.payload().to_bytes().into_owned()).await;
                    }
                }
            });
        }
        let slot_dir = self.config.model.slot_dir.clone();
        let mut last_applied = match read_applied(&slot_dir) {
            Ok(Some(a)) if a.group == group => Some(a.audit_seq),
            Ok(_) => None,
            Err(e) => {
                tracing::warn!("rollout: {e}; the replay protection starts over");
                None
            }
        };
        let mut candidate: Option<VersionId> = None;
        let mut retry: Option<Retry> = None;
        tracing::info!(%key, "rollout: following the group's model assignments");
        while let Some(first) = rx.recv().await {
            let mut batch = vec![first];
            while let Ok(p) = rx.try_recv() {
                batch.push(p);
            }
            let mut newest: Option<ModelAssignment> = None;
            for payload in batch {
                self.stats.received.fetch_add(1, Ordering::Relaxed);
                match check_assignment(&payload, &self.trusted_key, &group, last_applied) {
                    Ok(a) => {
                        if newest.as_ref().is_none_or(|n| a.audit_seq >= n.audit_seq) {
                            newest = Some(a);
                        }
                    }
                    Err(r) => {
                        self.stats.refused.fetch_add(1, Ordering::Relaxed);
                        self.counters
                            .reject("assignment_refused", &format!("{key} ({}): {r}", r.kind()));
                    }
                }
            }
            let Some(a) = newest else { continue };
            let want_candidate = a.candidate.filter(|c| Some(*c) != a.production);
            let what = (a.audit_seq, a.production, want_candidate);
            let production_ok = a.production.is_none_or(|p| self.production == Some(p));
            let on_disk = |c: VersionId| models::find_version(&slot_dir, c).is_some();
            if production_ok && candidate == want_candidate && want_candidate.is_none_or(on_disk) {
                if last_applied.is_none_or(|l| a.audit_seq > l) {
                    self.persist(&a, &mut last_applied);
                }
                continue;
            }
            if let Some(r) = &retry
                && r.what == what
                && Instant::now() < r.at
            {
                continue;
            }
            tracing::info!(
                seq = a.audit_seq,
                production = ?a.production,
                candidate = ?want_candidate,
                "rollout: applying the group's assignment"
            );
            let mut ok = true;
            if let Some(p) = a.production
                && self.production != Some(p)
            {
                match self.install_production(p).await {
                    Ok(model) => {
                        self.production = Some(p);
                        let _ = self.updates.send(ModelUpdate::Production(Box::new(model)));
                    }
                    Err(e) => {
                        ok = false;
                        self.failed(&format!(
                            "production {p}: {e}; the running production model stays"
                        ));
                    }
                }
            }
            match want_candidate {
                Some(c) if candidate != Some(c) => match self.install_candidate(c).await {
                    Ok(model) => {
                        candidate = Some(c);
                        let _ = self
                            .updates
                            .send(ModelUpdate::Candidate(Some(Box::new(model))));
                    }
                    Err(e) => {
                        ok = false;
                        self.failed(&format!("candidate {c}: {e}; nothing runs in shadow"));
                    }
                },
                Some(c) if !on_disk(c) => {
                    // A new production took the candidate's slot: the running candidate goes
                    // on from memory, and its copy goes into the other slot, so production and
                    // candidate are what a restart finds.
                    if let Err(e) = self.fetcher().install_candidate(c, |_| {}).await {
                        ok = false;
                        self.failed(&format!("candidate {c} (reinstall): {e}"));
                    }
                }
                None if candidate.is_some() => {
                    candidate = None;
                    let _ = self.updates.send(ModelUpdate::Candidate(None));
                }
                _ => {}
            }
            if ok {
                retry = None;
                self.stats.applied.fetch_add(1, Ordering::Relaxed);
                self.persist(&a, &mut last_applied);
            } else {
                let delay = match &retry {
                    Some(r) if r.what == what => (r.delay * 2).min(MAX_RETRY),
                    _ => FIRST_RETRY,
                };
                retry = Some(Retry {
                    what,
                    at: Instant::now() + delay,
                    delay,
                });
            }
        }
    }

    fn failed(&self, detail: &str) {
        self.stats.install_failures.fetch_add(1, Ordering::Relaxed);
        self.counters.reject("model_refused", detail);
    }

    fn persist(&self, a: &ModelAssignment, last_applied: &mut Option<u64>) {
        *last_applied = Some(a.audit_seq);
        let applied = AppliedAssignment {
            group: a.group.clone(),
            audit_seq: a.audit_seq,
            production: a.production,
            candidate: a.candidate,
        };
        if let Err(e) = write_applied(&self.config.model.slot_dir, &applied) {
            tracing::warn!("rollout: cannot record the applied assignment: {e}");
        }
    }

    fn fetcher(&self) -> ModelFetcher {
        ModelFetcher::new(
            self.session.clone(),
            &self.trusted_key,
            &self.config.model.slot_dir,
        )
        .with_options(FetchOptions {
            device: self.config.model.device.clone(),
            cameras: self.config.sensors.cameras.clone(),
            ..FetchOptions::default()
        })
    }

    /// Loads `dir` off the async threads, with the vehicle's camera check.
    async fn load(&self, dir: std::path::PathBuf) -> Result<ProductionModel, String> {
        let device = self.config.model.device.clone();
        let cameras = self.config.sensors.cameras.clone();
        tokio::task::spawn_blocking(move || crate::agent::load_checked(&dir, &device, &cameras))
            .await
            .map_err(|e| format!("the load task failed: {e}"))?
    }

    /// `version` ready to run as production: switched to in the slot that holds it (loaded
    /// first, so a model that does not load leaves `production` as it was), else fetched,
    /// verified and installed by the fetcher.
    async fn install_production(&self, version: VersionId) -> Result<ProductionModel, String> {
        let slot_dir = self.config.model.slot_dir.clone();
        if let Some(found) = models::find_version(&slot_dir, version) {
            let model = self.load(slot_dir.join(found.slot.link_target())).await?;
            tokio::task::spawn_blocking(move || models::switch_production_to(&slot_dir, version))
                .await
                .map_err(|e| format!("the switch task failed: {e}"))?
                .map_err(|e| e.to_string())?;
            tracing::info!(%version, slot = found.slot.name(), "rollout: production switched without a download");
            return Ok(model);
        }
        let installed = self
            .fetcher()
            .fetch_and_install(version, |_| {})
            .await
            .map_err(|e| e.to_string())?;
        tracing::info!(
            %version,
            slot = installed.slot.name(),
            bytes = installed.bytes_fetched,
            resumed = installed.bytes_resumed,
            "rollout: production fetched and installed"
        );
        self.load(installed.dir).await
    }

    /// `version` ready to run as the candidate: in the slot `production` does not point to.
    async fn install_candidate(&self, version: VersionId) -> Result<ProductionModel, String> {
        let installed = self
            .fetcher()
            .install_candidate(version, |_| {})
            .await
            .map_err(|e| e.to_string())?;
        tracing::info!(
            %version,
            slot = installed.slot.name(),
            bytes = installed.bytes_fetched,
            resumed = installed.bytes_resumed,
            "rollout: candidate installed"
        );
        self.load(installed.dir).await
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use ed25519_dalek::SigningKey;

    fn assignment(key: &SigningKey, group: &str, seq: u64) -> ModelAssignment {
        ModelAssignment {
            format: model_registry::ASSIGNMENT_FORMAT.into(),
            group: group.into(),
            production: Some(VersionId(3)),
            candidate: Some(VersionId(4)),
            audit_seq: seq,
            issued_unix_ms: 1,
            key_id: signing::public_key_hex(key),
        }
    }

    fn payload(doc: &SignedDocument) -> Vec<u8> {
        serde_json::to_vec(doc).unwrap()
    }

    #[test]
    fn assignments_are_refused_unless_signed_by_the_hub_for_this_group_and_not_older() {
        let hub = SigningKey::from_bytes(&[7; 32]);
        let rogue = SigningKey::from_bytes(&[9; 32]);
        let trusted = signing::public_key_hex(&hub);
        let good = signing::sign_document(&hub, &assignment(&hub, "canary", 12)).unwrap();
        let a = check_assignment(&payload(&good), &trusted, "canary", Some(12)).unwrap();
        assert_eq!(
            (a.audit_seq, a.production, a.candidate),
            (12, Some(VersionId(3)), Some(VersionId(4)))
        );
        let kind = |p: &[u8], group: &str, last: Option<u64>| {
            check_assignment(p, &trusted, group, last)
                .unwrap_err()
                .kind()
        };
        assert_eq!(kind(&payload(&good), "canary", Some(13)), "stale");
        assert_eq!(kind(&payload(&good), "default", None), "other_group");
        let foreign = signing::sign_document(&rogue, &assignment(&rogue, "canary", 99)).unwrap();
        assert_eq!(kind(&payload(&foreign), "canary", None), "foreign_key");
        // The hub's key named, the rogue's signature: the signature does not verify.
        let mut forged = foreign.clone();
        forged.public_key_hex = trusted.clone();
        assert_eq!(kind(&payload(&forged), "canary", None), "tampered");
        let mut tampered = good.clone();
        tampered.manifest_json = tampered
            .manifest_json
            .replace("\"audit_seq\":12", "\"audit_seq\":13");
        assert_eq!(kind(&payload(&tampered), "canary", None), "tampered");
        let mut unsigned = good.clone();
        unsigned.signature_hex.clear();
        assert_eq!(kind(&payload(&unsigned), "canary", None), "unsigned");
        assert_eq!(kind(b"{\"x\":1}", "canary", None), "malformed");
        assert_eq!(kind(b"not json", "canary", None), "malformed");
        // A version manifest is signed by the hub but is not an assignment.
        let mut other = assignment(&hub, "canary", 1);
        other.format = "rr-version/1".into();
        let doc = signing::sign_document(&hub, &other).unwrap();
        assert_eq!(kind(&payload(&doc), "canary", None), "invalid");
        let e = check_assignment(&payload(&good), "abc", "canary", None).unwrap_err();
        assert_eq!(e.kind(), "bad_trusted_key");
    }

    #[test]
    fn the_applied_assignment_survives_a_restart() {
        let tmp = tempfile::tempdir().unwrap();
        assert_eq!(read_applied(tmp.path()).unwrap(), None);
        let a = AppliedAssignment {
            group: "canary".into(),
            audit_seq: 41,
            production: Some(VersionId(2)),
            candidate: None,
        };
        write_applied(&tmp.path().join("models"), &a).unwrap();
        assert_eq!(read_applied(&tmp.path().join("models")).unwrap(), Some(a));
        std::fs::write(tmp.path().join("models").join(APPLIED_FILE), b"{").unwrap();
        assert!(read_applied(&tmp.path().join("models")).is_err());
    }
}
