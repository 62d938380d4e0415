//! The vehicle side of the segment upload (protocol in `edge/README.md`, "Upload"): the hub
//! pulls, the vehicle serves.
//!
//! Three queryables under `fleet/<vehicle>/spool/`: `index` (the finalised segments the hub has
//! not acknowledged, those holding a marked clip first), `segment/<id>?offset=..;length=..` (raw bytes of one segment file) and
//! `ack/<id>` (the hub's [`SegmentAck`], recorded durably before the reply). Why the hub pulls:
//! it knows what it already holds and how far a transfer got, so resuming after either side
//! restarts is one query for the next missing offset, and a duplicate is acknowledged without
//! a byte moving. Finalised segments never change, so serving them needs no coordination with
//! the spool writer; only the acknowledgement goes through the spool's own thread.

use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use prost::Message;
use rr_proto::roadrunner::v1::{SegmentAck, SegmentIndex, SegmentManifest, SpoolGap};
use zenoh::Session;
use zenoh::query::{Query, Queryable};

use crate::keys::{MAX_UPLOAD_CHUNK_BYTES, VehicleKeys, valid_id};
use crate::spool::{SegmentEntry, Spooler};
use crate::transport::TransportError;

/// What the spool holds for the hub, refreshed by the spool's thread whenever a segment is
/// finalised, acknowledged, evicted or marked.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct UploadView {
    /// Finalised, unacknowledged segments in upload order: those holding a marked clip
    /// ([`SegmentEntry::marked`]) first, then the rest; oldest first within each.
    pub pending: Vec<SegmentEntry>,
    /// Acknowledged segments still on disk.
    pub acked_on_disk: u64,
    /// Gaps not yet in a finalised manifest.
    pub open_gaps: Vec<SpoolGap>,
}

impl UploadView {
    /// The view of a spool as it is now.
    pub fn of(spool: &Spooler) -> Self {
        let mut pending: Vec<SegmentEntry> = spool.pending().cloned().collect();
        // Stable: `pending()` is oldest first, and stays so within each group. The hub fetches
        // in this order, so a disagreement's clip reaches it before the backlog does.
        pending.sort_by_key(|s| !s.marked);
        Self {
            pending,
            acked_on_disk: spool.segments().filter(|s| s.acked).count() as u64,
            open_gaps: spool.unreported_gaps(),
        }
    }

    /// The reply to an index query: the pending manifests in upload order and the ids of the
    /// marked ones.
    fn index(&self, vehicle_id: &str) -> SegmentIndex {
        SegmentIndex {
            vehicle_id: vehicle_id.to_string(),
            pending: self.pending.iter().map(|s| s.manifest.clone()).collect(),
            acked_on_disk: self.acked_on_disk,
            open_gaps: self.open_gaps.clone(),
            marked: self
                .pending
                .iter()
                .filter(|s| s.marked)
                .map(|s| s.manifest.segment_id.clone())
                .collect(),
        }
    }

    fn pending_segment(&self, id: &str) -> Option<(SegmentManifest, PathBuf)> {
        self.pending
            .iter()
            .find(|s| s.manifest.segment_id == id)
            .map(|s| (s.manifest.clone(), s.path.clone()))
    }
}

/// The view shared between the spool thread (writer) and the queryables (readers).
pub type SharedView = Arc<Mutex<UploadView>>;

/// An acknowledgement on its way to the spool thread; the spool answers through `reply`.
#[derive(Debug)]
pub struct AckRequest {
    /// The segment.
    pub segment_id: String,
    /// The hash the hub verified.
    pub sha256: String,
    /// Ok once the marker is durable; Err with the reason otherwise.
    pub reply: tokio::sync::oneshot::Sender<Result<(), String>>,
}

/// Hands an [`AckRequest`] to whoever owns the spool; false when it is gone.
pub type AckSink = Arc<dyn Fn(AckRequest) -> bool + Send + Sync>;

/// Applies an acknowledgement to the spool: checks the hash against the manifest, then writes
/// the durable marker.
pub fn apply_ack(spool: &mut Spooler, segment_id: &str, sha256: &str) -> Result<(), String> {
    let Some(entry) = spool
        .segments()
        .find(|s| s.manifest.segment_id == segment_id)
    else {
        return Err(format!("no finalised segment `{segment_id}` in this spool"));
    };
    if entry.manifest.sha256 != sha256 {
        return Err(format!(
            "segment `{segment_id}` has sha256 {} here, the ack says {sha256}; not acknowledged",
            entry.manifest.sha256
        ));
    }
    spool.ack(segment_id).map_err(|e| e.to_string())
}

/// Counters of the upload service.
#[derive(Debug, Default)]
pub struct UploadCounters {
    /// Index queries answered.
    pub index_queries: AtomicU64,
    /// Chunks served.
    pub chunks_served: AtomicU64,
    /// Bytes served.
    pub bytes_served: AtomicU64,
    /// Acknowledgements recorded.
    pub acks: AtomicU64,
    /// Queries refused (bad range, unknown segment, hash mismatch).
    pub refused: AtomicU64,
}

/// The three queryables; they answer until dropped.
pub struct UploadService {
    _index: Queryable<()>,
    _segment: Queryable<()>,
    _ack: Queryable<()>,
    /// What was served.
    pub counters: Arc<UploadCounters>,
}

impl std::fmt::Debug for UploadService {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UploadService")
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

fn zerr(action: impl Into<String>) -> impl FnOnce(zenoh::Error) -> TransportError {
    let action = action.into();
    move |e| TransportError::Zenoh {
        action,
        message: e.to_string(),
    }
}

fn last_chunk(key: &str) -> &str {
    key.rsplit('/').next().unwrap_or("")
}

/// Offset and length of a chunk query, checked against the file's size (a spool segment, or a
/// model file the hub serves the same way).
pub fn chunk_range(
    offset: Option<&str>,
    length: Option<&str>,
    size: u64,
) -> Result<(u64, u64), String> {
    let parse = |name: &str, v: Option<&str>| -> Result<u64, String> {
        v.ok_or_else(|| format!("parameter `{name}` missing (offset=<bytes>;length=<bytes>)"))?
            .parse::<u64>()
            .map_err(|_| format!("parameter `{name}` is not a byte count"))
    };
    let offset = parse("offset", offset)?;
    let length = parse("length", length)?;
    if length == 0 || length > MAX_UPLOAD_CHUNK_BYTES {
        return Err(format!(
            "length {length} must be 1 to {MAX_UPLOAD_CHUNK_BYTES} bytes"
        ));
    }
    if offset > size {
        return Err(format!(
            "offset {offset} is past the end of the file ({size} bytes)"
        ));
    }
    Ok((offset, length.min(size - offset)))
}

fn read_chunk(path: &Path, offset: u64, length: u64) -> std::io::Result<Vec<u8>> {
    let mut f = std::fs::File::open(path)?;
    f.seek(SeekFrom::Start(offset))?;
    let mut buf = Vec::with_capacity(length as usize);
    f.take(length).read_to_end(&mut buf)?;
    Ok(buf)
}

async fn refuse(query: &Query, counters: &UploadCounters, message: String) {
    counters.refused.fetch_add(1, Ordering::Relaxed);
    tracing::warn!(key = %query.key_expr(), "upload: refused: {message}");
    if let Err(e) = query.reply_err(message).await {
        tracing::debug!("upload: error reply failed: {e}");
    }
}

async fn serve_chunk(query: Query, view: SharedView, counters: Arc<UploadCounters>) {
    let id = last_chunk(query.key_expr().as_str()).to_string();
    let found = view.lock().ok().and_then(|v| v.pending_segment(&id));
    let Some((manifest, path)) = found else {
        return refuse(
            &query,
            &counters,
            format!("segment `{id}` is not pending here (unknown or already acknowledged)"),
        )
        .await;
    };
    let params = query.parameters();
    let (offset, length) = match chunk_range(
        params.get("offset"),
        params.get("length"),
        manifest.size_bytes,
    ) {
        Ok(r) => r,
        Err(e) => return refuse(&query, &counters, format!("segment `{id}`: {e}")).await,
    };
    let read = tokio::task::spawn_blocking(move || read_chunk(&path, offset, length)).await;
    let bytes = match read {
        Ok(Ok(b)) => b,
        Ok(Err(e)) => {
            return refuse(
                &query,
                &counters,
                format!("segment `{id}`: read failed: {e}"),
            )
            .await;
        }
        Err(_) => return refuse(&query, &counters, "the read task died".into()).await,
    };
    let n = bytes.len() as u64;
    match query.reply(query.key_expr().clone(), bytes).await {
        Ok(()) => {
            counters.chunks_served.fetch_add(1, Ordering::Relaxed);
            counters.bytes_served.fetch_add(n, Ordering::Relaxed);
        }
        Err(e) => tracing::debug!("upload: chunk reply failed: {e}"),
    }
}

async fn serve_ack(query: Query, ack: AckSink, counters: Arc<UploadCounters>) {
    let id = last_chunk(query.key_expr().as_str()).to_string();
    let msg = query
        .payload()
        .map(|p| SegmentAck::decode(p.to_bytes().as_ref()));
    let msg = match msg {
        Some(Ok(m)) => m,
        Some(Err(e)) => {
            return refuse(
                &query,
                &counters,
                format!("ack for `{id}`: not a SegmentAck: {e}"),
            )
            .await;
        }
        None => {
            return refuse(
                &query,
                &counters,
                format!("ack for `{id}` carries no SegmentAck"),
            )
            .await;
        }
    };
    if msg.segment_id != id || !valid_id(&id) {
        return refuse(
            &query,
            &counters,
            format!(
                "ack on key `{id}` names segment `{}`; they must agree",
                msg.segment_id
            ),
        )
        .await;
    }
    let (tx, rx) = tokio::sync::oneshot::channel();
    let sent = ack(AckRequest {
        segment_id: id.clone(),
        sha256: msg.sha256.clone(),
        reply: tx,
    });
    let outcome = if sent {
        rx.await
            .unwrap_or_else(|_| Err("the spool stopped before recording the ack".into()))
    } else {
        Err("the spool is closed".into())
    };
    match outcome {
        Ok(()) => {
            counters.acks.fetch_add(1, Ordering::Relaxed);
            tracing::info!(
                segment = %id,
                hub = %msg.hub_id,
                duplicate = msg.duplicate,
                "upload: segment acknowledged by the hub"
            );
            if let Err(e) = query
                .reply(query.key_expr().clone(), Vec::<u8>::new())
                .await
            {
                tracing::debug!("upload: ack reply failed: {e}");
            }
        }
        Err(e) => refuse(&query, &counters, e).await,
    }
}

impl UploadService {
    /// Declares the queryables of `keys` on `session`.
    pub async fn start(
        session: &Session,
        keys: &VehicleKeys,
        vehicle_id: &str,
        view: SharedView,
        ack: AckSink,
    ) -> Result<Self, TransportError> {
        let counters = Arc::new(UploadCounters::default());
        let handle = tokio::runtime::Handle::current();

        let index = {
            let (view, counters, vehicle) =
                (view.clone(), counters.clone(), vehicle_id.to_string());
            let handle = handle.clone();
            session
                .declare_queryable(keys.spool_index())
                .callback(move |query| {
                    let index = view
                        .lock()
                        .map(|v| v.index(&vehicle))
                        .unwrap_or_default()
                        .encode_to_vec();
                    counters.index_queries.fetch_add(1, Ordering::Relaxed);
                    handle.spawn(async move {
                        if let Err(e) = query.reply(query.key_expr().clone(), index).await {
                            tracing::debug!("upload: index reply failed: {e}");
                        }
                    });
                })
                .await
                .map_err(zerr("declare the spool index queryable"))?
        };
        let segment = {
            let (view, counters) = (view.clone(), counters.clone());
            let handle = handle.clone();
            session
                .declare_queryable(keys.spool_segment("*"))
                .callback(move |query| {
                    handle.spawn(serve_chunk(query, view.clone(), counters.clone()));
                })
                .await
                .map_err(zerr("declare the spool segment queryable"))?
        };
        let ack_q = {
            let counters = counters.clone();
            session
                .declare_queryable(keys.spool_ack("*"))
                .callback(move |query| {
                    handle.spawn(serve_ack(query, ack.clone(), counters.clone()));
                })
                .await
                .map_err(zerr("declare the spool ack queryable"))?
        };
        Ok(Self {
            _index: index,
            _segment: segment,
            _ack: ack_q,
            counters,
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn chunk_ranges_are_checked_and_clipped_at_the_end() {
        assert_eq!(chunk_range(Some("0"), Some("100"), 1000), Ok((0, 100)));
        assert_eq!(chunk_range(Some("950"), Some("100"), 1000), Ok((950, 50)));
        assert_eq!(chunk_range(Some("1000"), Some("100"), 1000), Ok((1000, 0)));
        for (o, l, what) in [
            (Some("1001"), Some("1"), "past the end"),
            (Some("0"), Some("0"), "must be 1 to"),
            (Some("0"), Some("99999999999"), "must be 1 to"),
            (None, Some("1"), "`offset` missing"),
            (Some("x"), Some("1"), "not a byte count"),
        ] {
            let e = chunk_range(o, l, 1000).unwrap_err();
            assert!(e.contains(what), "{e}");
        }
    }

    const MS: u64 = 1_000_000;
    const T0: u64 = 1_700_000_000_000_000_000;

    fn ids(view: &UploadView) -> Vec<String> {
        view.pending
            .iter()
            .map(|s| s.manifest.segment_id.clone())
            .collect()
    }

    #[test]
    fn marked_segments_are_offered_first_and_named_in_the_index() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = crate::spool::SpoolConfig {
            max_segment_duration_ns: 1_000 * MS,
            ..crate::spool::SpoolConfig::new(dir.path(), "veh-1", "d1")
        };
        let (mut spool, _) = Spooler::open(cfg.clone()).unwrap();
        // A (0-1 s), B (1-2 s), C (2-3 s): a message every 250 ms, segments of 1 s.
        for k in 0..12u64 {
            let odom = rr_proto::roadrunner::v1::Odometry {
                distance_travelled_m: k as f64,
                ..Default::default()
            };
            spool.write("/odom", T0 + k * 250 * MS, &odom).unwrap();
        }
        spool.finalise_open().unwrap();
        let view = UploadView::of(&spool);
        let [a, b, c] = <[String; 3]>::try_from(ids(&view)).unwrap();
        assert!(view.index("veh-1").marked.is_empty());

        spool
            .mark_clip(T0 + 1_200 * MS, T0 + 1_400 * MS, "hazard cells differ")
            .unwrap();
        let view = UploadView::of(&spool);
        assert_eq!(ids(&view), [b.clone(), a.clone(), c.clone()]);
        let index = view.index("veh-1");
        assert_eq!(index.marked, std::slice::from_ref(&b));
        let order: Vec<&str> = index
            .pending
            .iter()
            .map(|m| m.segment_id.as_str())
            .collect();
        assert_eq!(order, [b.as_str(), a.as_str(), c.as_str()]);
        // The same after a restart.
        drop(spool);
        let (mut spool, _) = Spooler::open(cfg).unwrap();
        let view = UploadView::of(&spool);
        assert_eq!(ids(&view), [b.clone(), a.clone(), c.clone()]);
        assert_eq!(view.index("veh-1").marked, std::slice::from_ref(&b));
        // Oldest first among the marked: C marked too goes after B, before A.
        spool
            .mark_clip(T0 + 2_500 * MS, T0 + 2_600 * MS, "traversability MSE")
            .unwrap();
        assert_eq!(
            ids(&UploadView::of(&spool)),
            [b.clone(), c.clone(), a.clone()]
        );
        // Acknowledged, B leaves the index and its mark with it.
        let sha = spool
            .segments()
            .find(|s| s.manifest.segment_id == b)
            .unwrap()
            .manifest
            .sha256
            .clone();
        apply_ack(&mut spool, &b, &sha).unwrap();
        let view = UploadView::of(&spool);
        assert_eq!(ids(&view), [c.clone(), a]);
        assert_eq!(view.index("veh-1").marked, [c]);
        assert_eq!(view.acked_on_disk, 1);
    }

    #[test]
    fn chunks_read_the_right_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f");
        let data: Vec<u8> = (0..=255u8).cycle().take(5000).collect();
        std::fs::write(&p, &data).unwrap();
        assert_eq!(read_chunk(&p, 1000, 300).unwrap(), data[1000..1300]);
        assert_eq!(read_chunk(&p, 4900, 300).unwrap(), data[4900..]);
    }
}
