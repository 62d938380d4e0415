//! Model distribution to the edges (issue 9): the hub answers an edge agent's queries for a
//! registry version's signed manifest and for byte ranges of its stored files, which the edge
//! ([`edge::models`]) verifies against the hub's key and installs.
//!
//! Two queryables (protocol in `edge/README.md`, "Model distribution"):
//!
//! - `hub/models/<version>/manifest`: the version's `SignedManifest` as stored, in JSON;
//! - `hub/models/<version>/file/<name>?offset=<u64>;length=<u64>`: exactly those bytes of the
//!   stored blob of the file `<name>` the manifest lists, shorter only at its end; `length` is 1
//!   to [`edge::models::MAX_MODEL_CHUNK_BYTES`].
//!
//! Anything else gets an error reply that says why. The hub serves the bytes it stores and does
//! not re-hash them per chunk: the edge checks every file's sha256 against the signed manifest,
//! so a damaged blob is refused there, never installed. Blobs are read with positioned reads of
//! one chunk, never whole (a `paper` model is about 100 MB).

use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use edge::models::MODELS_ROOT;
use model_registry::registry::BLOBS_DIR;
use model_registry::{Registry, VersionId};
use zenoh::Session;
use zenoh::query::{Query, Queryable};

/// What the distribution queryables answered.
#[derive(Debug, Default)]
pub struct DistributionCounters {
    /// Manifest queries answered with a manifest.
    pub manifests_served: AtomicU64,
    /// File chunks served.
    pub chunks_served: AtomicU64,
    /// File bytes served.
    pub bytes_served: AtomicU64,
    /// Queries answered with an error (unknown version, no artifact, bad range, read failure).
    pub refused: AtomicU64,
}

/// The two queryables; they answer until dropped.
pub struct ModelService {
    _manifest: Queryable<()>,
    _file: Queryable<()>,
    /// What was served.
    pub counters: Arc<DistributionCounters>,
}

impl std::fmt::Debug for ModelService {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelService")
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

/// Why the model service could not start.
#[derive(Debug, thiserror::Error)]
pub enum DistributionError {
    /// Zenoh refused to declare a queryable.
    #[error("zenoh: cannot declare the queryable {key}: {message}")]
    Declare {
        /// The key expression.
        key: String,
        /// Zenoh's message.
        message: String,
    },
}

/// Declares `hub/models/*/manifest` and `hub/models/*/file/*` on `session`, answered from
/// `registry`. Must be called inside a Tokio runtime (the answers run on it).
pub async fn serve_models(
    session: &Session,
    registry: Arc<Registry>,
) -> Result<ModelService, DistributionError> {
    let counters = Arc::new(DistributionCounters::default());
    let handle = tokio::runtime::Handle::current();
    let declare_err = |key: &str| {
        let key = key.to_string();
        move |e: zenoh::Error| DistributionError::Declare {
            key,
            message: e.to_string(),
        }
    };

    let manifest_key = format!("{MODELS_ROOT}/*/manifest");
    let manifest = {
        let (registry, counters, handle) = (registry.clone(), counters.clone(), handle.clone());
        session
            .declare_queryable(&manifest_key)
            .callback(move |query| {
                let (registry, counters) = (registry.clone(), counters.clone());
                handle.spawn(serve_manifest(query, registry, counters));
            })
            .await
            .map_err(declare_err(&manifest_key))?
    };
    let file_key = format!("{MODELS_ROOT}/*/file/*");
    let file = {
        let (registry, counters) = (registry, counters.clone());
        session
            .declare_queryable(&file_key)
            .callback(move |query| {
                let (registry, counters) = (registry.clone(), counters.clone());
                handle.spawn(serve_chunk(query, registry, counters));
            })
            .await
            .map_err(declare_err(&file_key))?
    };
    tracing::info!("serving model versions under {MODELS_ROOT}/");
    Ok(ModelService {
        _manifest: manifest,
        _file: file,
        counters,
    })
}

/// The version named by the chunk after `hub/models/` in `key`.
fn version_of(key: &str) -> Result<VersionId, String> {
    let rest = key
        .strip_prefix(MODELS_ROOT)
        .and_then(|r| r.strip_prefix('/'))
        .unwrap_or(key);
    let chunk = rest.split('/').next().unwrap_or_default();
    chunk.parse::<VersionId>().map_err(|e| e.to_string())
}

async fn refuse(query: &Query, counters: &DistributionCounters, message: String) {
    counters.refused.fetch_add(1, Ordering::Relaxed);
    tracing::warn!(key = %query.key_expr(), "models: refused: {message}");
    if let Err(e) = query.reply_err(message).await {
        tracing::debug!("models: error reply failed: {e}");
    }
}

async fn serve_manifest(
    query: Query,
    registry: Arc<Registry>,
    counters: Arc<DistributionCounters>,
) {
    let key = query.key_expr().as_str().to_string();
    let answer = tokio::task::spawn_blocking(move || -> Result<Vec<u8>, String> {
        let version = version_of(&key)?;
        let record = registry.get(version).map_err(|e| e.to_string())?;
        let signed = record.manifest.ok_or_else(|| {
            format!(
                "model version {version} is {} and has no artifact to distribute",
                record.status.name()
            )
        })?;
        serde_json::to_vec(&signed).map_err(|e| format!("cannot encode the manifest: {e}"))
    })
    .await
    .unwrap_or_else(|e| Err(format!("the manifest task failed: {e}")));
    match answer {
        Ok(bytes) => match query.reply(query.key_expr().clone(), bytes).await {
            Ok(()) => {
                counters.manifests_served.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => tracing::debug!("models: manifest reply failed: {e}"),
        },
        Err(message) => refuse(&query, &counters, message).await,
    }
}

/// Offset and length of a chunk query: the segment upload's check (length 1 to
/// [`edge::models::MAX_MODEL_CHUNK_BYTES`], the same limit, offset at most the file's size, the length cut at
/// its end).
pub use edge::upload::chunk_range;

/// Where the blob `sha256` of `registry` lives (the registry's documented layout).
fn blob_path(registry: &Registry, sha256: &str) -> Result<PathBuf, String> {
    if !model_registry::blobs::is_sha256_hex(sha256) {
        return Err(format!(
            "the manifest names blob {sha256:?}, which is not a sha256; run `rr-registry verify`"
        ));
    }
    Ok(registry
        .dir()
        .join(BLOBS_DIR)
        .join(&sha256[..2])
        .join(sha256))
}

fn read_chunk(
    registry: &Registry,
    key: &str,
    offset: Option<&str>,
    length: Option<&str>,
) -> Result<Vec<u8>, String> {
    let version = version_of(key)?;
    let name = key.rsplit('/').next().unwrap_or_default();
    let record = registry.get(version).map_err(|e| e.to_string())?;
    let manifest = record
        .manifest_contents()
        .map_err(|e| e.to_string())?
        .ok_or_else(|| {
            format!(
                "model version {version} is {} and has no artifact to distribute",
                record.status.name()
            )
        })?;
    let file = manifest.file(name).ok_or_else(|| {
        let names: Vec<&str> = manifest.files.iter().map(|f| f.name.as_str()).collect();
        format!("model version {version} has no file {name:?}; its files are {names:?}")
    })?;
    let (offset, length) =
        chunk_range(offset, length, file.bytes).map_err(|e| format!("{version}/{name}: {e}"))?;
    let path = blob_path(registry, &file.sha256)?;
    let blob = File::open(&path).map_err(|e| {
        format!(
            "{version}/{name}: cannot open its blob {}: {e}",
            path.display()
        )
    })?;
    let mut buf = vec![0u8; usize::try_from(length).map_err(|e| e.to_string())?];
    blob.read_exact_at(&mut buf, offset).map_err(|e| {
        format!(
            "{version}/{name}: cannot read {length} bytes at {offset} of its blob {}: {e}",
            path.display()
        )
    })?;
    Ok(buf)
}

async fn serve_chunk(query: Query, registry: Arc<Registry>, counters: Arc<DistributionCounters>) {
    let key = query.key_expr().as_str().to_string();
    let params = query.parameters();
    let offset = params.get("offset").map(str::to_string);
    let length = params.get("length").map(str::to_string);
    let answer = tokio::task::spawn_blocking(move || {
        read_chunk(&registry, &key, offset.as_deref(), length.as_deref())
    })
    .await
    .unwrap_or_else(|e| Err(format!("the read task failed: {e}")));
    match answer {
        Ok(bytes) => {
            let n = bytes.len() as u64;
            match query.reply(query.key_expr().clone(), bytes).await {
                Ok(()) => {
                    counters.chunks_served.fetch_add(1, Ordering::Relaxed);
                    counters.bytes_served.fetch_add(n, Ordering::Relaxed);
                }
                Err(e) => tracing::debug!("models: chunk reply failed: {e}"),
            }
        }
        Err(message) => refuse(&query, &counters, message).await,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use edge::models::MAX_MODEL_CHUNK_BYTES;

    #[test]
    fn a_chunk_range_is_cut_at_the_end_and_bad_ranges_are_refused() {
        assert_eq!(
            chunk_range(Some("0"), Some("1048576"), 3_000_000),
            Ok((0, 1_048_576))
        );
        assert_eq!(
            chunk_range(Some("2097152"), Some("1048576"), 3_000_000),
            Ok((2_097_152, 902_848))
        );
        assert_eq!(
            chunk_range(Some("3000000"), Some("10"), 3_000_000),
            Ok((3_000_000, 0))
        );
        assert!(
            chunk_range(Some("3000001"), Some("10"), 3_000_000)
                .unwrap_err()
                .contains("past the end")
        );
        assert!(
            chunk_range(Some("0"), Some("0"), 10)
                .unwrap_err()
                .contains("must be 1 to")
        );
        assert!(
            chunk_range(
                Some("0"),
                Some(&(MAX_MODEL_CHUNK_BYTES + 1).to_string()),
                10
            )
            .unwrap_err()
            .contains("must be 1 to")
        );
        assert!(
            chunk_range(None, Some("10"), 10)
                .unwrap_err()
                .contains("`offset` missing")
        );
        assert!(
            chunk_range(Some("x"), Some("10"), 10)
                .unwrap_err()
                .contains("not a byte count")
        );
    }

    #[test]
    fn the_version_comes_from_the_key() {
        assert_eq!(version_of("hub/models/v7/manifest"), Ok(VersionId(7)));
        assert_eq!(
            version_of("hub/models/12/file/weights.safetensors"),
            Ok(VersionId(12))
        );
        assert!(version_of("hub/models/vx/manifest").is_err());
        assert!(version_of("hub/models/v0/manifest").is_err());
    }
}
