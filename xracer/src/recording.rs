//! Running X-Racer over a recorded drive: sensor topics in, `/xracer/map` out.

use std::path::Path;
use std::time::Instant;

use gridmap::recording::{
    RecordedMessage, RecordingError, RecordingReader, RecordingWriter, WriterOptions,
};
use rr_proto::foxglove;
use rr_proto::roadrunner::v1 as pb;

use crate::{XRacer, XRacerConfig, XRacerError, XRacerMaps};

/// Topic of the output maps.
pub const MAP_TOPIC: &str = "/xracer/map";

/// Errors of a recording run.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Reading or writing a recording failed.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The stack could not be set up or failed on valid input.
    #[error(transparent)]
    XRacer(#[from] XRacerError),
    /// The recording has no LiDAR data.
    #[error("{0} has no /lidar/<name>/points topic: nothing to map")]
    NoLidar(String),
}

/// What a run did.
#[derive(Debug, Clone, Default)]
pub struct RunSummary {
    /// Maps produced.
    pub maps: u64,
    /// What the stack dropped, by reason.
    pub stats: crate::InputStats,
    /// Wall time of each update (the sweeps since the previous map plus the map), ms, in order.
    pub update_ms: Vec<f64>,
}

impl RunSummary {
    /// The `q`-quantile (0..=1) of the update times, ms.
    pub fn update_quantile_ms(&self, q: f64) -> f64 {
        let mut v = self.update_ms.clone();
        v.sort_by(f64::total_cmp);
        if v.is_empty() {
            return f64::NAN;
        }
        v[((v.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize]
    }
}

/// Feeds one recorded message to the stack; returns the stamp of a LiDAR sweep it integrated.
/// Rejected messages are counted by the stack and logged, never fatal.
pub fn feed(xr: &mut XRacer, m: &RecordedMessage) -> Result<Option<u64>, RecordingError> {
    let topic = &*m.topic;
    let result = if topic == "/tf_static" {
        let tf: foxglove::FrameTransform = m.decode()?;
        xr.add_static_transform(&tf)
    } else if topic == "/odom" {
        let o: pb::Odometry = m.decode()?;
        xr.add_odometry_message(&o)
    } else if topic.starts_with("/camera/") && topic.ends_with("/calibration") {
        let c: foxglove::CameraCalibration = m.decode()?;
        xr.add_camera_calibration(&c)
    } else if topic.starts_with("/camera/") && topic.ends_with("/semantic") {
        let img: foxglove::CompressedImage = m.decode()?;
        xr.add_semantic_image(&img)
    } else if topic.starts_with("/lidar/") && topic.ends_with("/points") {
        let cloud: foxglove::PointCloud = m.decode()?;
        let stamp = cloud
            .timestamp
            .as_ref()
            .and_then(rr_proto::timestamp_to_nanos);
        match xr.add_point_cloud(&cloud) {
            Ok(()) => return Ok(stamp),
            Err(e) => Err(e),
        }
    } else {
        return Ok(None);
    };
    if let Err(e) = result {
        tracing::warn!(topic, "{e}");
    }
    Ok(None)
}

/// Drives X-Racer through a recording in log-time order, producing maps at most at `rate_hz`
/// (one per LiDAR sweep time, after every LiDAR of that sweep); `on_map` receives each map and
/// `progress` the fraction of messages read.
pub fn run_over(
    input: &Path,
    config: XRacerConfig,
    rate_hz: f64,
    mut on_map: impl FnMut(&XRacerMaps) -> Result<(), RunError>,
    mut progress: impl FnMut(f64),
) -> Result<RunSummary, RunError> {
    let reader = RecordingReader::open_or_recover(input)?;
    let info = reader.info().clone();
    if !info
        .channels
        .iter()
        .any(|c| c.topic.starts_with("/lidar/") && c.topic.ends_with("/points"))
    {
        return Err(RunError::NoLidar(input.display().to_string()));
    }
    let total = info.message_count.max(1) as f64;
    let mut xr = XRacer::new(config)?;
    let period_ns = (1e9 / rate_hz.max(1e-3)) as u64;
    let mut summary = RunSummary::default();
    let mut pending: Option<u64> = None;
    let mut last_map: Option<u64> = None;
    let mut busy = 0.0f64;
    let mut emit = |xr: &mut XRacer,
                    stamp: u64,
                    busy: &mut f64,
                    summary: &mut RunSummary|
     -> Result<(), RunError> {
        let start = Instant::now();
        match xr.maps(stamp) {
            Ok(maps) => {
                *busy += start.elapsed().as_secs_f64() * 1e3;
                summary.update_ms.push(*busy);
                summary.maps += 1;
                on_map(&maps)?;
            }
            Err(e) => tracing::warn!("no map at {stamp} ns: {e}"),
        }
        *busy = 0.0;
        Ok(())
    };
    for (i, m) in reader.messages().enumerate() {
        let m = m?;
        let is_cloud = m.topic.starts_with("/lidar/");
        if is_cloud && let Some(p) = pending {
            // A cloud of a later sweep: the pending sweep is complete.
            let next = peek_stamp(&m);
            if next.is_some_and(|s| s != p) {
                if last_map.is_none_or(|l| p >= l + period_ns * 9 / 10) {
                    emit(&mut xr, p, &mut busy, &mut summary)?;
                    last_map = Some(p);
                }
                pending = None;
            }
        }
        let start = Instant::now();
        if let Some(stamp) = feed(&mut xr, &m)? {
            pending = Some(stamp);
        }
        if is_cloud {
            busy += start.elapsed().as_secs_f64() * 1e3;
        }
        if i % 256 == 0 {
            progress(i as f64 / total);
        }
    }
    if let Some(p) = pending
        && last_map.is_none_or(|l| p >= l + period_ns * 9 / 10)
    {
        emit(&mut xr, p, &mut busy, &mut summary)?;
    }
    progress(1.0);
    summary.stats = xr.stats().clone();
    Ok(summary)
}

/// The timestamp of a recorded point cloud without decoding its points.
fn peek_stamp(m: &RecordedMessage) -> Option<u64> {
    #[derive(Clone, PartialEq, prost::Message)]
    struct StampOnly {
        #[prost(message, optional, tag = "1")]
        timestamp: Option<prost_types_shim::Timestamp>,
    }
    mod prost_types_shim {
        #[derive(Clone, Copy, PartialEq, prost::Message)]
        pub struct Timestamp {
            #[prost(int64, tag = "1")]
            pub seconds: i64,
            #[prost(int32, tag = "2")]
            pub nanos: i32,
        }
    }
    let s: StampOnly = prost::Message::decode(m.data.as_slice()).ok()?;
    let t = s.timestamp?;
    let ns = i128::from(t.seconds) * 1_000_000_000 + i128::from(t.nanos);
    u64::try_from(ns).ok()
}

/// `rr-xracer run`: maps for every sweep of `input`, written to `output` under [`MAP_TOPIC`]
/// (under a temporary name, renamed when complete; nothing is left behind on error).
pub fn run_recording(
    input: &Path,
    output: &Path,
    config: XRacerConfig,
    preset: &str,
    vehicle_id: &str,
    progress: impl FnMut(f64),
) -> Result<RunSummary, RunError> {
    let mut writer = RecordingWriter::create(output, WriterOptions::default())?;
    let result = run_over(
        input,
        config,
        10.0,
        |maps| {
            let msg = maps.to_map_set(vehicle_id, "rr-xracer");
            writer.write(MAP_TOPIC, maps.map.timestamp_ns(), &msg)?;
            Ok(())
        },
        progress,
    );
    match result {
        Ok(summary) => {
            let s = &summary.stats;
            let meta = [
                ("preset", preset.to_string()),
                ("input", input.display().to_string()),
                ("version", env!("CARGO_PKG_VERSION").to_string()),
                ("maps", summary.maps.to_string()),
                ("clouds", s.clouds.to_string()),
                ("points_in", s.points_in.to_string()),
                ("invalid_points", s.invalid_points.to_string()),
                ("self_points", s.self_points.to_string()),
                ("dust_points", s.dust_points.to_string()),
                (
                    "rejected_messages",
                    (s.out_of_order + s.bad_clouds + s.other_rejections).to_string(),
                ),
            ];
            let entries: std::collections::BTreeMap<String, String> = meta
                .iter()
                .map(|(k, v)| (k.to_string(), v.clone()))
                .collect();
            writer.write_metadata("rr-xracer", &entries)?;
            writer.finish()?;
            Ok(summary)
        }
        Err(e) => {
            let _ = writer.abort();
            Err(e)
        }
    }
}
