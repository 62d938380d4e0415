//! The small dataset the training job's tests share.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use hindsight::dataset::{BuildConfig, DriveInput, build_snapshot};
use sim::record::{Drive, SimConfig};
use sim::world::{RouteKind, WorldId};

/// A dataset store and its snapshot.
pub struct Dataset {
    /// The store.
    pub root: PathBuf,
    /// The snapshot id.
    pub id: String,
}

/// One dataset per test binary (`name` keeps binaries apart), rebuilt on every run in a fixed
/// directory (so runs never pile up copies) from a 4 s cpu-preset drive.
pub fn dataset(name: &str) -> &'static Dataset {
    static DATASET: OnceLock<Dataset> = OnceLock::new();
    DATASET.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let sensors = dir.join("drive.mcap");
        Drive {
            world: "oak-savanna:21".parse::<WorldId>().unwrap(),
            route: RouteKind::Trail,
            duration_s: 4.0,
            config: SimConfig::preset("cpu").unwrap(),
        }
        .record(&sensors, |_| {})
        .unwrap();
        let maps = dir.join("xracer.mcap");
        xracer::recording::run_recording(
            &sensors,
            &maps,
            xracer::XRacerConfig::cpu(),
            "cpu",
            "test-vehicle",
            |_| {},
        )
        .unwrap();
        let root = dir.join("store");
        let mut config = BuildConfig::preset("cpu").unwrap();
        config.shard_samples = 8;
        let input = DriveInput {
            sensors: sensors.clone(),
            maps: Some(maps.clone()),
        };
        let report = build_snapshot(&root, &[input], None, &config, |_, _| {}).unwrap();
        Dataset {
            root,
            id: report.id,
        }
    })
}
