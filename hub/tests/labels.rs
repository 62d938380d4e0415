//! The hub's incremental labels on real spool segments: a simulated drive with X-Racer's maps,
//! spooled by the edge's `Spooler` into segments, stored and catalogued as the ingest does, then
//! labelled one segment at a time and cut into a snapshot; and the catalogue rebuilt by
//! `reindex` from the stores alone.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};

use edge::spool::{SpoolConfig, Spooler};
use gridmap::recording::RecordingWriter;
use hindsight::dataset::snapshot::{Snapshot, Split};
use hindsight::dataset::{DriveInput, label_drive};
use hub::labels::{LabelConfig, Labeller};

use common::{ingest_pending, open_store_and_catalogue, spooled_drive};

const VEHICLE: &str = "car-7";

/// A drive of `seconds` with X-Racer's maps, spooled by `VEHICLE` into segments of `segment_s`
/// seconds; returns the whole drive (sensors + maps in one file, for the reference labels) and
/// the spool.
fn spooled(dir: &Path, seconds: f64, segment_s: f64) -> (PathBuf, Spooler) {
    let config = SpoolConfig {
        max_segment_duration_ns: (segment_s * 1e9) as u64,
        tags: vec![
            "ecoregion=oak_savanna".into(),
            "world=oak-savanna:21".into(),
        ],
        ..SpoolConfig::new(dir.join("spool"), VEHICLE, "d1")
    };
    let (spool, all) = spooled_drive(dir, 21, seconds, config);
    let whole = dir.join("whole.mcap");
    let mut w = RecordingWriter::create(&whole, Default::default()).unwrap();
    for m in &all {
        w.write_raw(
            &m.topic,
            &m.schema_name,
            m.log_time_ns,
            m.publish_time_ns,
            &m.data,
        )
        .unwrap();
    }
    w.finish().unwrap();
    (whole, spool)
}

#[test]
fn segments_are_labelled_one_at_a_time_into_the_whole_drives_samples() {
    let dir = tempfile::tempdir().unwrap();
    let (whole, spool) = spooled(dir.path(), 16.0, 5.0);
    let data = dir.path().join("hub");
    let (store, cat) = open_store_and_catalogue(&data);
    let segments = ingest_pending(&spool, &store, &cat, 1_000);
    assert!(segments >= 3, "{segments} segments");
    let v = &cat.vehicles().unwrap()[0];
    assert_eq!(v.segments as usize, segments);
    assert_eq!(
        v.ecoregions.iter().next().map(String::as_str),
        Some("oak_savanna")
    );
    let spooled_m: f64 = spool.pending().map(|s| s.manifest.distance_m).sum();
    assert!((v.distance_m - spooled_m).abs() < 1e-6);
    assert!(v.distance_m > 20.0, "{} m", v.distance_m);

    let datasets = data.join("datasets");
    let config = LabelConfig {
        drive_idle_s: 60.0,
        snapshot_every_km: 0.0,
        shard_samples: 16,
        ..LabelConfig::default()
    };
    let labeller = Labeller::new(
        store.clone(),
        cat.clone(),
        datasets.clone(),
        data.join("labels/work"),
        config,
    )
    .unwrap();
    // A 16 s drive never reaches a segment's end + 30 s: nothing is ready until the drive has
    // been idle for drive_idle_s.
    assert!(labeller.ready_units(1_000 + 59_000).unwrap().is_empty());
    let units = labeller.ready_units(1_000 + 60_000).unwrap();
    assert_eq!(units.len(), segments);
    assert!(units.iter().all(|u| u.truncated_future));
    // Every other segment of the drive lies within 30 s: each unit's context is the drive.
    assert!(units.iter().all(|u| u.context.len() == segments));

    let report = labeller.step(1_000 + 60_000).unwrap();
    assert_eq!(report.labelled.len(), segments);
    assert!(report.labelled.iter().all(|l| l.problem.is_none()));
    assert!(
        std::fs::read_dir(data.join("labels/work"))
            .unwrap()
            .next()
            .is_none(),
        "merged unit files are deleted after labelling"
    );
    // The per-segment samples are exactly the whole drive's, in order.
    let reference = label_drive(
        &dir.path().join("reference"),
        &DriveInput {
            sensors: whole,
            maps: None,
        },
        None,
        None,
        &LabelConfig::default().build_config().unwrap(),
        |_| {},
    )
    .unwrap();
    let mut stamps: Vec<u64> = report
        .labelled
        .iter()
        .flat_map(|l| l.entry.samples.iter().map(|s| s.stamp_ns))
        .collect();
    stamps.sort_unstable();
    let want: Vec<u64> = reference.entry.samples.iter().map(|s| s.stamp_ns).collect();
    assert!(want.len() > 80, "{} reference samples", want.len());
    assert_eq!(stamps, want);

    // A snapshot of every labelled segment was cut (snapshot_every_km = 0).
    let snap = report.snapshot.expect("a snapshot");
    assert_eq!(snap.segments, segments);
    assert_eq!(snap.parent, None);
    assert!((snap.distance_m - spooled_m).abs() < 1e-6);
    let opened = Snapshot::open(&datasets, &snap.id).unwrap();
    let total: usize = Split::ALL.iter().map(|s| opened.manifest().count(*s)).sum();
    assert_eq!(total, want.len());
    assert_eq!(
        opened.manifest().recordings[0].name,
        format!("{VEHICLE}/{}", units[0].segment.segment_id)
    );
    assert!(opened.verify().unwrap() > 0);
    // Nothing new: no second label, no second snapshot.
    let again = labeller.step(1_000 + 120_000).unwrap();
    assert!(again.labelled.is_empty() && again.snapshot.is_none());

    // The catalogue rebuilt from the stores alone holds the same records.
    let totals = cat.totals().unwrap();
    let segs_before = cat.segments().unwrap();
    let report = cat.reindex(&store, Some(&datasets)).unwrap();
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    assert_eq!(report.segments, segments);
    assert_eq!(report.snapshots, 1);
    assert_eq!(report.labels, segments);
    let after = cat.segments().unwrap();
    assert_eq!(after.len(), segs_before.len());
    for (a, b) in after.iter().zip(&segs_before) {
        assert_eq!(
            (
                &a.segment_id,
                &a.sha256,
                a.start_unix_ns,
                a.end_unix_ns,
                &a.tags
            ),
            (
                &b.segment_id,
                &b.sha256,
                b.start_unix_ns,
                b.end_unix_ns,
                &b.tags
            )
        );
        assert!((a.distance_m - b.distance_m).abs() < 1e-9);
    }
    let t = cat.totals().unwrap();
    assert_eq!(
        (
            t.vehicles,
            t.drives,
            t.segments,
            t.bytes,
            t.labelled_samples,
            t.snapshots
        ),
        (
            totals.vehicles,
            totals.drives,
            totals.segments,
            totals.bytes,
            totals.labelled_samples,
            totals.snapshots
        )
    );
    assert_eq!(cat.latest_snapshot().unwrap().unwrap().id, snap.id);
}
