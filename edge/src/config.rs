//! The agent's configuration file (TOML; every field is documented in `deploy/edge.toml`).
//!
//! Unknown fields are errors, so a misspelt setting is reported instead of silently ignored.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::spool::SpoolConfig;

/// Errors reading the configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file cannot be read.
    #[error("cannot read the edge configuration `{path}`: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not valid TOML for this schema.
    #[error("edge configuration `{path}`: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message, with line and column.
        message: String,
    },
    /// A value is out of range.
    #[error("edge configuration `{path}`: {field}: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The field, dotted.
        field: &'static str,
        /// What is wrong and what would be accepted.
        message: String,
    },
}

/// The whole file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EdgeConfig {
    /// Who this vehicle is.
    pub vehicle: VehicleSection,
    /// How to reach the fleet's Zenoh network.
    #[serde(default)]
    pub zenoh: ZenohSection,
    /// Where the sensor data comes from.
    #[serde(default)]
    pub sensors: SensorsSection,
    /// The spool.
    pub spool: SpoolSection,
    /// The model slots.
    pub model: ModelSection,
    /// What is published.
    #[serde(default)]
    pub publish: PublishSection,
    /// The geometric reference stack.
    #[serde(default)]
    pub xracer: XRacerSection,
    /// Shadow mode: the candidate model beside production, and the shadow reports.
    #[serde(default)]
    pub shadow: ShadowSection,
}

/// Where X-Racer's maps come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum XRacerSource {
    /// The agent runs X-Racer itself on the LiDAR scans.
    #[default]
    Internal,
    /// An X-Racer running elsewhere on the vehicle publishes `roadrunner.v1.MapSet` on the
    /// sensor topic `/xracer/map`; the agent checks, republishes and spools it.
    External,
}

/// `[xracer]`.
#[derive(Debug, Clone, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct XRacerSection {
    /// `internal` or `external`.
    #[serde(default)]
    pub source: XRacerSource,
}

/// `[vehicle]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleSection {
    /// Vehicle id: 1-64 characters of `[A-Za-z0-9_-]`; part of every key.
    pub id: String,
    /// Rollout group (e.g. `canary`).
    #[serde(default = "default_group")]
    pub group: String,
}

fn default_group() -> String {
    "default".into()
}

/// Zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// Connects to routers or peers and accepts peers.
    #[default]
    Peer,
    /// Connects to a router only.
    Client,
}

/// `[zenoh]`.
#[derive(Debug, Clone, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ZenohSection {
    /// Session mode.
    #[serde(default)]
    pub mode: ZenohMode,
    /// Endpoints to connect to, e.g. `tcp/127.0.0.1:7447`.
    #[serde(default)]
    pub connect: Vec<String>,
    /// Endpoints to listen on (peer mode).
    #[serde(default)]
    pub listen: Vec<String>,
    /// Multicast scouting (off by default: a fleet names its routers).
    #[serde(default)]
    pub multicast_scouting: bool,
    /// A full Zenoh JSON5 configuration (TLS, authentication, access control) that replaces the
    /// fields above.
    #[serde(default)]
    pub config_file: Option<PathBuf>,
}

/// Where sensor messages come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum SensorSource {
    /// Subscribed over Zenoh under `fleet/<vehicle>/sensors/**`.
    #[default]
    Zenoh,
    /// Read from the recording given by `rr-edge run --replay`.
    Replay,
}

/// `[sensors]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorsSection {
    /// Where sensor messages come from.
    #[serde(default)]
    pub source: SensorSource,
    /// Largest accepted sensor message, bytes (a bigger one is rejected and counted).
    #[serde(default = "default_max_message")]
    pub max_message_bytes: u64,
    /// Sensor topics not spooled, by prefix (e.g. the simulator's `/truth/`). The agent's own
    /// outputs (`/xracer/map`, `/roadrunner/map`, `/shadow/report`) are always spooled: they
    /// are what the hub compares and audits, so `["/"]` keeps only those.
    #[serde(default)]
    pub spool_exclude_prefixes: Vec<String>,
    /// The vehicle's cameras (`/camera/<name>/image`); empty: taken from the stream.
    #[serde(default)]
    pub cameras: Vec<String>,
    /// The vehicle's LiDARs (`/lidar/<name>/points`); empty: taken from the stream.
    #[serde(default)]
    pub lidars: Vec<String>,
}

fn default_max_message() -> u64 {
    64 << 20
}

impl Default for SensorsSection {
    fn default() -> Self {
        Self {
            source: SensorSource::default(),
            max_message_bytes: default_max_message(),
            spool_exclude_prefixes: Vec::new(),
            cameras: Vec::new(),
            lidars: Vec::new(),
        }
    }
}

/// `[spool]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpoolSection {
    /// The spool directory.
    pub dir: PathBuf,
    /// Most disk the spool may use, GiB.
    #[serde(default = "default_quota")]
    pub quota_gib: f64,
    /// Segment size limit (uncompressed messages), MiB.
    #[serde(default = "default_segment_mib")]
    pub segment_mib: f64,
    /// Segment duration limit, seconds of log time.
    #[serde(default = "default_segment_s")]
    pub segment_seconds: f64,
    /// The open chunk reaches the OS at least this often: what a crash can cost, seconds.
    #[serde(default = "default_flush_s")]
    pub flush_seconds: f64,
    /// Tags copied into every segment manifest (e.g. `ecoregion=oak_savanna`).
    #[serde(default)]
    pub tags: Vec<String>,
}

fn default_quota() -> f64 {
    20.0
}
fn default_segment_mib() -> f64 {
    256.0
}
fn default_segment_s() -> f64 {
    60.0
}
fn default_flush_s() -> f64 {
    1.0
}

/// `[model]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// Directory of the A/B model slots.
    pub slot_dir: PathBuf,
    /// `cpu` or `cuda`.
    #[serde(default = "default_device")]
    pub device: String,
    /// The hub's ed25519 public key (64 hex digits): only models it signed are installed.
    #[serde(default)]
    pub trusted_key: Option<String>,
    /// A file holding the hub's public key in hex, instead of `trusted_key`.
    #[serde(default)]
    pub trusted_key_file: Option<PathBuf>,
    /// Follow the hub's signed assignments for the vehicle's group (`hub/assignments/<group>`):
    /// install and switch to the assigned production model and shadow the candidate.
    #[serde(default = "yes")]
    pub follow_assignments: bool,
}

fn default_device() -> String {
    "cpu".into()
}

/// `[shadow]`: how the candidate runs beside production and how it is reported.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShadowSection {
    /// Most of the wall time the candidate's inference may take, 0 to 1 (0: never shadow).
    #[serde(default = "default_max_load")]
    pub max_load: f64,
    /// How long a candidate inference may hold back the next production frame, ms (0: never;
    /// the candidate runs only in the slack production leaves before the next frame).
    #[serde(default)]
    pub max_delay_ms: f64,
    /// A report window closes after this many metres driven ...
    #[serde(default = "default_report_m")]
    pub report_every_m: f64,
    /// ... or this many seconds of sensor time, whichever comes first.
    #[serde(default = "default_report_s")]
    pub report_every_s: f64,
    /// X-Racer cells at or above this reliability are the reference (the evaluation's
    /// threshold for hindsight labels).
    #[serde(default = "default_min_reliability")]
    pub min_reliability: f64,
    /// The newest X-Racer map is the reference of a frame only when it is at most this far
    /// from the frame's time, seconds.
    #[serde(default = "default_reference_age_s")]
    pub reference_max_age_s: f64,
    /// Width of the hazard agreement's distance bands, metres (a whole number of 1 m bands).
    #[serde(default = "default_band_m")]
    pub band_m: f64,
    /// A disagreement event when this share of the cells that either model calls a hazard
    /// differ between them ...
    #[serde(default = "default_event_share")]
    pub event_hazard_share: f64,
    /// ... among at least this many such cells ...
    #[serde(default = "default_event_cells")]
    pub event_min_hazard_cells: u64,
    /// ... or when their traversability differs by this mean squared error.
    #[serde(default = "default_event_mse")]
    pub event_traversability_mse: f64,
    /// The clip of an event spans this many seconds before and after it.
    #[serde(default = "default_clip_s")]
    pub clip_s: f64,
}

fn default_max_load() -> f64 {
    0.5
}
fn default_report_m() -> f64 {
    10.0
}
fn default_report_s() -> f64 {
    10.0
}
fn default_min_reliability() -> f64 {
    0.5
}
fn default_reference_age_s() -> f64 {
    0.5
}
fn default_band_m() -> f64 {
    5.0
}
fn default_event_share() -> f64 {
    0.5
}
fn default_event_cells() -> u64 {
    20
}
fn default_event_mse() -> f64 {
    0.05
}
fn default_clip_s() -> f64 {
    5.0
}

impl Default for ShadowSection {
    fn default() -> Self {
        Self {
            max_load: default_max_load(),
            max_delay_ms: 0.0,
            report_every_m: default_report_m(),
            report_every_s: default_report_s(),
            min_reliability: default_min_reliability(),
            reference_max_age_s: default_reference_age_s(),
            band_m: default_band_m(),
            event_hazard_share: default_event_share(),
            event_min_hazard_cells: default_event_cells(),
            event_traversability_mse: default_event_mse(),
            clip_s: default_clip_s(),
        }
    }
}

/// `[publish]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PublishSection {
    /// Maps in the compact encoding (`roadrunner.v1.MapSet`, traversability as u8, elevation
    /// as centimetres in i16) under `.../map`.
    #[serde(default = "yes")]
    pub compact: bool,
    /// Maps as `foxglove.Grid` (float32 layers, for Foxglove) under `.../grid`.
    #[serde(default = "yes")]
    pub foxglove: bool,
    /// Status messages per second.
    #[serde(default = "default_status_hz")]
    pub status_hz: f64,
}

impl Default for PublishSection {
    fn default() -> Self {
        Self {
            compact: true,
            foxglove: true,
            status_hz: default_status_hz(),
        }
    }
}

fn yes() -> bool {
    true
}
fn default_status_hz() -> f64 {
    1.0
}

impl EdgeConfig {
    /// Reads and checks the file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses and checks `text`; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let config: Self = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        config.check(path)?;
        Ok(config)
    }

    fn check(&self, path: &Path) -> Result<(), ConfigError> {
        let invalid = |field: &'static str, message: String| ConfigError::Invalid {
            path: path.to_path_buf(),
            field,
            message,
        };
        if !crate::keys::valid_id(&self.vehicle.id) {
            return Err(invalid(
                "vehicle.id",
                format!(
                    "`{}` must be 1-64 characters of [A-Za-z0-9_-] (it is part of every key)",
                    self.vehicle.id
                ),
            ));
        }
        if !crate::keys::valid_id(&self.vehicle.group) {
            return Err(invalid(
                "vehicle.group",
                format!(
                    "`{}` must be 1-64 characters of [A-Za-z0-9_-]",
                    self.vehicle.group
                ),
            ));
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        for (field, v) in [
            ("spool.quota_gib", self.spool.quota_gib),
            ("spool.segment_mib", self.spool.segment_mib),
            ("spool.segment_seconds", self.spool.segment_seconds),
            ("spool.flush_seconds", self.spool.flush_seconds),
            ("publish.status_hz", self.publish.status_hz),
        ] {
            if !positive(v) {
                return Err(invalid(field, format!("{v} must be a number above 0")));
            }
        }
        if self.spool.quota_gib * 1024.0 < self.spool.segment_mib {
            return Err(invalid(
                "spool.quota_gib",
                format!(
                    "{} GiB cannot hold one {} MiB segment",
                    self.spool.quota_gib, self.spool.segment_mib
                ),
            ));
        }
        for (field, names) in [
            ("sensors.cameras", &self.sensors.cameras),
            ("sensors.lidars", &self.sensors.lidars),
        ] {
            if let Some(bad) = names.iter().find(|n| !crate::keys::valid_id(n)) {
                return Err(invalid(
                    field,
                    format!("`{bad}` must be 1-64 characters of [A-Za-z0-9_-]"),
                ));
            }
        }
        if !matches!(self.model.device.as_str(), "cpu" | "cuda") {
            return Err(invalid(
                "model.device",
                format!("`{}`: use `cpu` or `cuda`", self.model.device),
            ));
        }
        let sh = &self.shadow;
        if !(sh.max_load.is_finite() && (0.0..=1.0).contains(&sh.max_load)) {
            return Err(invalid(
                "shadow.max_load",
                format!(
                    "{} must be between 0 (never shadow) and 1 (a share of the wall time)",
                    sh.max_load
                ),
            ));
        }
        if !(sh.max_delay_ms.is_finite() && (0.0..=10_000.0).contains(&sh.max_delay_ms)) {
            return Err(invalid(
                "shadow.max_delay_ms",
                format!(
                    "{} must be between 0 (never delay production) and 10000 ms",
                    sh.max_delay_ms
                ),
            ));
        }
        for (field, v) in [
            ("shadow.report_every_m", sh.report_every_m),
            ("shadow.report_every_s", sh.report_every_s),
            ("shadow.reference_max_age_s", sh.reference_max_age_s),
            ("shadow.band_m", sh.band_m),
            (
                "shadow.event_traversability_mse",
                sh.event_traversability_mse,
            ),
        ] {
            if !positive(v) {
                return Err(invalid(field, format!("{v} must be a number above 0")));
            }
        }
        if (sh.band_m - sh.band_m.round()).abs() > 1e-9 {
            return Err(invalid(
                "shadow.band_m",
                format!(
                    "{} is not a whole number of the metrics' 1 m bands: use e.g. {}",
                    sh.band_m,
                    sh.band_m.round().max(1.0)
                ),
            ));
        }
        for (field, v) in [
            ("shadow.min_reliability", sh.min_reliability),
            ("shadow.event_hazard_share", sh.event_hazard_share),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(invalid(field, format!("{v} must be between 0 and 1")));
            }
        }
        if !(sh.clip_s.is_finite() && sh.clip_s >= 0.0) {
            return Err(invalid(
                "shadow.clip_s",
                format!("{} must be a number of seconds, 0 or more", sh.clip_s),
            ));
        }
        if self.sensors.max_message_bytes == 0 {
            return Err(invalid(
                "sensors.max_message_bytes",
                "must be above 0".into(),
            ));
        }
        for e in self.zenoh.connect.iter().chain(&self.zenoh.listen) {
            if !e.contains('/') {
                return Err(invalid(
                    "zenoh.connect / zenoh.listen",
                    format!("`{e}` is not a Zenoh endpoint (like `tcp/127.0.0.1:7447`)"),
                ));
            }
        }
        Ok(())
    }

    /// The spool settings for a drive.
    pub fn spool_config(&self, drive_id: &str) -> SpoolConfig {
        let s = &self.spool;
        SpoolConfig {
            max_segment_bytes: (s.segment_mib * 1_048_576.0) as u64,
            max_segment_duration_ns: (s.segment_seconds * 1e9) as u64,
            quota_bytes: (s.quota_gib * 1_073_741_824.0) as u64,
            flush_interval_ns: (s.flush_seconds * 1e9) as u64,
            tags: s.tags.clone(),
            ..SpoolConfig::new(&s.dir, &self.vehicle.id, drive_id)
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
[vehicle]
id = "veh-1"
[spool]
dir = "/tmp/spool"
[model]
slot_dir = "/tmp/models"
"#;

    #[test]
    fn the_deployed_example_parses_and_defaults_fill_the_rest() {
        let deployed = include_str!("../../deploy/edge.toml");
        let c = EdgeConfig::parse(deployed, Path::new("deploy/edge.toml")).unwrap();
        assert_eq!(c.vehicle.id, "veh-1");
        let m = EdgeConfig::parse(MINIMAL, Path::new("m.toml")).unwrap();
        // The deployed file lists every field at its default.
        assert_eq!(c.shadow, ShadowSection::default());
        assert_eq!(c.shadow, m.shadow);
        assert!(c.model.follow_assignments && m.model.follow_assignments);
        let s = &m.shadow;
        assert_eq!(
            (s.max_load, s.report_every_m, s.report_every_s, s.band_m),
            (0.5, 10.0, 10.0, 5.0)
        );
        assert_eq!(
            (s.min_reliability, s.reference_max_age_s, s.clip_s),
            (0.5, 0.5, 5.0)
        );
        assert_eq!(
            (
                s.event_hazard_share,
                s.event_min_hazard_cells,
                s.event_traversability_mse
            ),
            (0.5, 20, 0.05)
        );
        assert_eq!(m.vehicle.group, "default");
        assert_eq!(m.zenoh.mode, ZenohMode::Peer);
        assert_eq!(m.sensors.source, SensorSource::Zenoh);
        assert!(m.publish.compact && m.publish.foxglove);
        assert_eq!(m.xracer.source, XRacerSource::Internal);
        assert!(m.sensors.cameras.is_empty() && m.sensors.lidars.is_empty());
        let bad_layout = MINIMAL.replace(
            "[model]",
            "[sensors]\ncameras = [\"camera/front\"]\n[model]",
        );
        let err = EdgeConfig::parse(&bad_layout, Path::new("m.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("sensors.cameras") && err.contains("camera/front"),
            "{err}"
        );
        let ext = format!("{MINIMAL}[xracer]\nsource = \"external\"\n");
        let e = EdgeConfig::parse(&ext, Path::new("m.toml")).unwrap();
        assert_eq!(e.xracer.source, XRacerSource::External);
        let bad = format!("{MINIMAL}[xracer]\nsource = \"outside\"\n");
        let err = EdgeConfig::parse(&bad, Path::new("m.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("outside"), "{err}");
        let spool = m.spool_config("d1");
        assert_eq!(spool.quota_bytes, 20 << 30);
        assert_eq!(spool.max_segment_bytes, 256 << 20);
        assert_eq!(spool.flush_interval_ns, 1_000_000_000);
    }

    #[test]
    fn mistakes_are_named_with_their_place() {
        let typo = MINIMAL.replace("slot_dir", "slot_dri");
        let e = EdgeConfig::parse(&typo, Path::new("e.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("e.toml") && e.contains("slot_dri"), "{e}");
        let bad_id = MINIMAL.replace("veh-1", "veh/1");
        let e = EdgeConfig::parse(&bad_id, Path::new("e.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("vehicle.id") && e.contains("veh/1"), "{e}");
        let small = MINIMAL.replace(
            "dir = \"/tmp/spool\"",
            "dir = \"/tmp/spool\"\nquota_gib = 0.1",
        );
        let e = EdgeConfig::parse(&small, Path::new("e.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("spool.quota_gib"), "{e}");
        let endpoint = format!("{MINIMAL}[zenoh]\nconnect = [\"localhost\"]\n");
        let e = EdgeConfig::parse(&endpoint, Path::new("e.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a Zenoh endpoint"), "{e}");
        for (bad, field) in [
            ("max_load = 1.5", "shadow.max_load"),
            ("max_delay_ms = -5", "shadow.max_delay_ms"),
            ("report_every_s = 0", "shadow.report_every_s"),
            ("band_m = 2.5", "shadow.band_m"),
            ("min_reliability = -0.1", "shadow.min_reliability"),
            ("clip_s = -1", "shadow.clip_s"),
        ] {
            let text = format!("{MINIMAL}[shadow]\n{bad}\n");
            let e = EdgeConfig::parse(&text, Path::new("e.toml"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(field), "{bad}: {e}");
        }
        let off = MINIMAL.replace(
            "slot_dir = \"/tmp/models\"",
            "slot_dir = \"/tmp/models\"\nfollow_assignments = false",
        );
        assert!(
            !EdgeConfig::parse(&off, Path::new("e.toml"))
                .unwrap()
                .model
                .follow_assignments
        );
        let e = EdgeConfig::load(Path::new("/nonexistent/edge.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/edge.toml"), "{e}");
    }
}
