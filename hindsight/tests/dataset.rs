//! Dataset snapshots end to end on simulated drives: rr-sim records, X-Racer maps, the builder
//! makes samples; then the numbers inside the samples are checked against the geometry.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use hindsight::dataset::snapshot::{Snapshot, Split};
use hindsight::dataset::{BuildConfig, DatasetError, DriveInput, SplitRule, build_snapshot};
use sim::record::{Drive, SimConfig};
use sim::world::{RouteKind, WorldId};

fn record(dir: &Path, world: &str, seconds: f64) -> (PathBuf, PathBuf) {
    let mut config = SimConfig::preset("cpu").unwrap();
    config.apply_override("truth.rate_hz=2").unwrap();
    let drive = Drive {
        world: world.parse::<WorldId>().unwrap(),
        route: RouteKind::Trail,
        duration_s: seconds,
        config,
    };
    let name = world.replace(':', "-");
    let sensors = dir.join(format!("{name}.mcap"));
    drive.record(&sensors, |_| {}).unwrap();
    let maps = dir.join(format!("{name}-xracer.mcap"));
    xracer::recording::run_recording(
        &sensors,
        &maps,
        xracer::XRacerConfig::cpu(),
        "cpu",
        "test-vehicle",
        |_| {},
    )
    .unwrap();
    (sensors, maps)
}

fn config() -> BuildConfig {
    let mut c = BuildConfig::preset("cpu").unwrap();
    c.shard_samples = 8;
    c
}

fn input(d: &(PathBuf, PathBuf)) -> DriveInput {
    DriveInput {
        sensors: d.0.clone(),
        maps: Some(d.1.clone()),
    }
}

#[test]
fn snapshots_hold_consistent_samples_share_shards_and_refuse_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let a = record(dir.path(), "desert-canyon:11", 6.0);
    let root = dir.path().join("store");

    // One drive, split per trajectory.
    let report = build_snapshot(&root, &[input(&a)], None, &config(), |_, _| {}).unwrap();
    let snap = Snapshot::open(&root, &report.id).unwrap();
    let m = snap.manifest();
    let rec = &m.recordings[0];
    assert_eq!(rec.world.as_deref(), Some("desert-canyon:11"));
    let n = rec.samples.len();
    // 10 Hz camera, the vehicle moves more than 0.2 m per frame: about one sample per frame.
    assert!(rec.candidates >= 55, "{} candidates", rec.candidates);
    assert!(
        n as u64 >= rec.candidates - 3,
        "{n} samples, skipped {:?}",
        rec.skipped
    );
    let train = (n as f64 * 0.8).round() as usize;
    assert_eq!(m.count(Split::Train), train);
    assert_eq!(m.count(Split::Val), n - train);
    assert_eq!(m.count(Split::Test), 0);
    assert_eq!(rec.shards.len(), n.div_ceil(8));
    assert_eq!(snap.verify().unwrap(), rec.shards.len());

    // Loss weights: normalised frequencies sum to 1, weights inside [0.2, 5], the dominant
    // "traversable" bin weighs least.
    for h in [&m.loss_weights.traversability, &m.loss_weights.elevation] {
        let f: f64 = h.frequency.iter().sum();
        assert!((f - 1.0).abs() < 1e-9, "{f}");
        assert!(h.weights.iter().all(|w| (0.2..=5.0).contains(w)));
    }
    let t = &m.loss_weights.traversability;
    let top = (0..t.counts.len()).max_by_key(|&i| t.counts[i]).unwrap();
    let lightest = t.weights.iter().copied().fold(f64::INFINITY, f64::min);
    assert_eq!(t.weights[top], lightest, "{t:?}");
    assert!(lightest < 1.0, "{t:?}");
    // The rarest bins weigh the most, 5.
    let rarest = (0..t.counts.len()).min_by_key(|&i| t.counts[i]).unwrap();
    assert_eq!(t.weights[rarest], 5.0, "{t:?}");

    let samples: Vec<_> = snap
        .samples(Split::Train)
        .chain(snap.samples(Split::Val))
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(samples.len(), n);
    let mut truth_samples = 0;
    let (mut hs_err, mut hs_n) = (0.0f64, 0u64);
    for (i, s) in samples.iter().enumerate() {
        assert_eq!(s.cameras.len(), 4);
        for c in &s.cameras {
            assert_eq!(&c.jpeg[..2], &[0xff, 0xd8], "a JPEG");
            // The optical frame's +z (forward) is horizontal-ish and the camera above ground.
            assert!(
                c.camera_to_sample[11] > 0.5,
                "camera height {}",
                c.camera_to_sample[11]
            );
        }
        assert!(s.points.len() > 2000, "{} points", s.points.len());
        // Motion-compensated points in the sample frame lie on the labelled ground: in the
        // sparse desert most returns within 12 m are ground hits within 0.1 m of the label
        // elevation of their cell (rocks, scrub and cacti are the rest).
        let g = *s.maps.geometry();
        let label = s.maps.layer("hindsight/elevation").unwrap();
        let (mut near, mut on) = (0, 0);
        for p in &s.points {
            let r = f64::from(p[0]).hypot(f64::from(p[1]));
            if !(3.0..12.0).contains(&r) {
                continue;
            }
            let (cc, cr) =
                g.local_to_cell_coords(nalgebra::Point2::new(f64::from(p[0]), f64::from(p[1])));
            let (row, col) = (cr.floor() as usize, cc.floor() as usize);
            let e = label[g.index(row, col)];
            if e.is_nan() {
                continue;
            }
            near += 1;
            if (p[2] - e).abs() < 0.1 {
                on += 1;
            }
        }
        assert!(
            near > 500 && on * 10 > near * 7,
            "sample {i}: {on} of {near} points on the ground"
        );
        // The prior is the previous online elevation, normalised; unknown cells are NaN.
        let prior = s.maps.layer("prior/elevation").unwrap();
        assert!(prior.iter().all(|v| v.is_nan() || (-1.0..=1.0).contains(v)));
        if i > 0 {
            let known = prior.iter().filter(|v| !v.is_nan()).count();
            assert!(known * 4 > prior.len(), "sample {i}: prior mostly empty");
        }
        if s.has_truth {
            truth_samples += 1;
            let truth = s.maps.layer("truth/elevation").unwrap();
            for (k, (h, t)) in label.iter().zip(truth).enumerate() {
                let (r, c) = (k / g.cols(), k % g.cols());
                let p = g.cell_center_local(r, c);
                if p.coords.norm() < 15.0 && !h.is_nan() && !t.is_nan() {
                    hs_err += f64::from((h - t).abs());
                    hs_n += 1;
                }
            }
        } else {
            assert!(
                s.maps
                    .layer("truth/elevation")
                    .unwrap()
                    .iter()
                    .all(|v| v.is_nan())
            );
        }
    }
    // 2 Hz truth over 6 s.
    assert!((10..=13).contains(&truth_samples), "{truth_samples}");
    let mae = hs_err / hs_n.max(1) as f64;
    assert!(
        hs_n > 10_000 && mae < 0.15,
        "label elevation MAE {mae} over {hs_n} cells"
    );

    // Deterministic: the same drive into another store gives the same snapshot id.
    let root2 = dir.path().join("store2");
    let again = build_snapshot(&root2, &[input(&a)], None, &config(), |_, _| {}).unwrap();
    assert_eq!(again.id, report.id);

    // Adding a drive: a new snapshot that shares the first drive's shards, nothing rebuilt.
    let b = record(dir.path(), "desert-canyon:12", 4.0);
    let mut world_split = config();
    world_split.split = SplitRule::World {
        test_worlds: vec!["desert-canyon:12".into()],
    };
    let grown = build_snapshot(
        &root,
        &[input(&a), input(&b)],
        None,
        &world_split,
        |_, _| {},
    )
    .unwrap();
    assert_ne!(grown.id, report.id);
    assert_eq!(grown.shared_recordings, 1);
    assert_eq!(grown.built_recordings, 1);
    let g = Snapshot::open(&root, &grown.id).unwrap();
    assert_eq!(g.manifest().recordings[0].shards, rec.shards);
    assert_eq!(g.manifest().count(Split::Train), train);
    assert_eq!(
        g.manifest().count(Split::Test),
        g.manifest().recordings[1].samples.len()
    );
    assert!(g.manifest().count(Split::Test) > 30);
    // --base: the same drives through the parent snapshot give the same content.
    let extended = build_snapshot(
        &root,
        &[input(&b)],
        Some(&report.id[..10]),
        &world_split,
        |_, _| {},
    )
    .unwrap();
    let e = Snapshot::open(&root, &extended.id).unwrap();
    assert_eq!(e.manifest().parent.as_deref(), Some(report.id.as_str()));
    assert_eq!(e.manifest().recordings, g.manifest().recordings);

    // Bad input: a drive without X-Racer maps, an unknown snapshot, a modified manifest.
    let err = build_snapshot(
        &root,
        &[DriveInput {
            sensors: a.0.clone(),
            maps: None,
        }],
        None,
        &config(),
        |_, _| {},
    )
    .unwrap_err();
    assert!(matches!(err, DatasetError::Input { .. }), "{err}");
    assert!(err.to_string().contains("rr-xracer run"), "{err}");
    let err = Snapshot::open(&root, "ffff").err().unwrap();
    assert!(matches!(err, DatasetError::UnknownSnapshot { .. }), "{err}");
    let path = root.join("snapshots").join(format!("{}.json", report.id));
    let mut perms = std::fs::metadata(&path).unwrap().permissions();
    assert!(perms.readonly(), "snapshots are written read-only");
    #[allow(clippy::permissions_set_readonly_false)]
    perms.set_readonly(false);
    std::fs::set_permissions(&path, perms).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(
        &path,
        text.replacen("desert-canyon:11", "desert-canyon:99", 1),
    )
    .unwrap();
    let err = Snapshot::open(&root, &report.id).err().unwrap();
    assert!(err.to_string().contains("modified"), "{err}");
}

/// The hub labels one spool segment at a time: the whole recording feeds the labels, only the
/// window's camera frames become samples. Two windows that split a drive must give exactly the
/// whole drive's samples, with the same labels, and assemble into one snapshot.
#[test]
fn windowed_labelling_splits_a_drive_into_the_same_samples() {
    use hindsight::dataset::{assemble_snapshot, label_drive};
    let dir = tempfile::tempdir().unwrap();
    let a = record(dir.path(), "oak-savanna:12", 6.0);
    let root = dir.path().join("store");
    let cfg = config();
    let whole = label_drive(&root, &input(&a), None, None, &cfg, |_| {}).unwrap();
    assert!(!whole.cached);
    let stamps: Vec<u64> = whole.entry.samples.iter().map(|s| s.stamp_ns).collect();
    assert!(stamps.len() > 40, "{} samples", stamps.len());
    let cut = stamps[stamps.len() / 2];
    let first = label_drive(
        &root,
        &input(&a),
        Some((0, cut)),
        Some("seg-0"),
        &cfg,
        |_| {},
    )
    .unwrap();
    let second = label_drive(
        &root,
        &input(&a),
        Some((cut, u64::MAX)),
        Some("seg-1"),
        &cfg,
        |_| {},
    )
    .unwrap();
    assert_eq!(first.entry.name, "seg-0");
    assert!(first.entry.samples.iter().all(|s| s.stamp_ns < cut));
    assert!(second.entry.samples.iter().all(|s| s.stamp_ns >= cut));
    let joined: Vec<u64> = first
        .entry
        .samples
        .iter()
        .chain(&second.entry.samples)
        .map(|s| s.stamp_ns)
        .collect();
    assert_eq!(joined, stamps);
    // Same labels: the first sample of the second window equals the whole drive's sample there.
    let read = |e: &hindsight::dataset::snapshot::RecordingEntry, i: usize| {
        let r = e.samples[i];
        hindsight::dataset::Shard::open(&root, &e.shards[r.shard].hash)
            .unwrap()
            .sample(r.index)
            .unwrap()
    };
    let k = stamps.len() / 2;
    let (x, y) = (read(&whole.entry, k), read(&second.entry, 0));
    assert_eq!(x.stamp_ns, y.stamp_ns);
    let lx = x.maps.layer("hindsight/traversability").unwrap();
    let ly = y.maps.layer("hindsight/traversability").unwrap();
    assert_eq!(lx.len(), ly.len());
    assert!(lx.iter().zip(ly).all(|(p, q)| p.to_bits() == q.to_bits()));
    // Labelling the same window again is a cache hit.
    let again = label_drive(&root, &input(&a), Some((0, cut)), None, &cfg, |_| {}).unwrap();
    assert!(again.cached);
    assert_eq!(again.new_shards, 0);
    // An empty window is refused.
    assert!(label_drive(&root, &input(&a), Some((cut, cut)), None, &cfg, |_| {}).is_err());
    let manifest = assemble_snapshot(&root, vec![first.entry, second.entry], None, &cfg).unwrap();
    let n = stamps.len();
    let total: usize = [Split::Train, Split::Val, Split::Test]
        .iter()
        .map(|s| manifest.count(*s))
        .sum();
    assert_eq!(total, n);
    let snap = Snapshot::open(&root, &manifest.id().unwrap()).unwrap();
    assert!(snap.verify().unwrap() > 0);
}
