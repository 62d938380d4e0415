#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The training data layer on a real (small) dataset: rr-sim records a short drive at the cpu
//! preset, X-Racer maps it, the hindsight builder makes a snapshot; then frames, targets and the
//! loss are checked with numbers.

use std::path::PathBuf;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};

use hindsight::dataset::shard::{SampleData, Shard};
use hindsight::dataset::snapshot::{Snapshot, Split};
use hindsight::dataset::{BuildConfig, DriveInput, build_snapshot, normalise_elevation};
use roadrunner::config::ModelConfig;
use sim::record::{Drive, SimConfig};
use sim::world::{RouteKind, WorldId};
use tch::{Device, Kind, Tensor};
use training_jobs::data::{
    self, DataError, LoadOptions, SampleSet, TargetOptions, check_sample, frame_from_sample,
    stack_targets, targets_from_sample, weighted_mse,
};

struct Dataset {
    dir: PathBuf,
    root: PathBuf,
    id: String,
}

/// The tests below that call [`snapshot`]; the last of them to finish removes the dataset.
/// A test added without bumping this finds the dataset gone and fails loudly.
const DATASET_TESTS: usize = 6;
static FINISHED: AtomicUsize = AtomicUsize::new(0);

/// Records, maps and builds once per test binary, under cargo's CARGO_TARGET_TMPDIR (a static
/// is never dropped, so a `TempDir` would not clean up; [`Use`] does).
fn dataset() -> &'static Dataset {
    static DATASET: OnceLock<Dataset> = OnceLock::new();
    DATASET.get_or_init(|| {
        let dir = tempfile::Builder::new()
            .prefix("data-")
            .tempdir_in(env!("CARGO_TARGET_TMPDIR"))
            .unwrap()
            .keep();
        let sensors = dir.join("drive.mcap");
        let drive = Drive {
            world: "desert-canyon:11".parse::<WorldId>().unwrap(),
            route: RouteKind::Trail,
            duration_s: 4.0,
            config: SimConfig::preset("cpu").unwrap(),
        };
        drive.record(&sensors, |_| {}).unwrap();
        let maps = dir.join("drive-xracer.mcap");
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
        let input = DriveInput {
            sensors: sensors.clone(),
            maps: Some(maps.clone()),
        };
        let mut config = BuildConfig::preset("cpu").unwrap();
        config.shard_samples = 8;
        let report = build_snapshot(&root, &[input], None, &config, |_, _| {}).unwrap();
        // The snapshot is all the tests read; the recordings are most of the bytes.
        std::fs::remove_file(&sensors).unwrap();
        std::fs::remove_file(&maps).unwrap();
        Dataset {
            dir,
            root,
            id: report.id,
        }
    })
}

/// A test's hold on the dataset; dropped (also when the test panics) it counts the test as
/// finished.
struct Use(Snapshot);

impl Drop for Use {
    fn drop(&mut self) {
        if FINISHED.fetch_add(1, Ordering::SeqCst) + 1 == DATASET_TESTS {
            let _ = std::fs::remove_dir_all(&dataset().dir);
        }
    }
}

impl std::ops::Deref for Use {
    type Target = Snapshot;

    fn deref(&self) -> &Snapshot {
        &self.0
    }
}

fn snapshot() -> Use {
    let d = dataset();
    Use(Snapshot::open(&d.root, &d.id).unwrap())
}

/// The camera names the dataset records: its shards' headers.
fn camera_names(snap: &Snapshot) -> Vec<String> {
    let hash = &snap.manifest().recordings[0].shards[0].hash;
    Shard::open(snap.root(), hash)
        .unwrap()
        .header()
        .cameras
        .clone()
}

/// The cpu model on the simulator's rig. `ModelConfig::cpu()` names its cameras after
/// `roadrunner::config::CAMERAS` (`cam_left`, ...), but the simulator, and so the dataset, names
/// them `camera_left`, ... (`sim::camera::CAMERA_NAMES`).
fn cpu_config() -> ModelConfig {
    let mut c = ModelConfig::cpu();
    c.cameras = sim::camera::CAMERA_NAMES
        .iter()
        .map(|s| s.to_string())
        .collect();
    c
}

fn train_samples(snap: &Snapshot) -> Vec<SampleData> {
    snap.samples(Split::Train)
        .collect::<Result<_, _>>()
        .unwrap()
}

#[test]
fn frames_hold_the_decoded_cameras_points_and_prior() {
    let snap = snapshot();
    let names = camera_names(&snap);
    let mut sorted = names.clone();
    sorted.sort();
    let mut expected: Vec<String> = sim::camera::CAMERA_NAMES
        .iter()
        .map(|s| s.to_string())
        .collect();
    expected.sort();
    assert_eq!(sorted, expected);
    assert_eq!(data::camera_names(&snap, 0).unwrap(), Some(names.clone()));
    let err = data::camera_names(&snap, 1).unwrap_err().to_string();
    assert!(err.contains("recording 1 asked"), "{err}");

    let samples = train_samples(&snap);
    assert!(samples.len() >= 20, "{} train samples", samples.len());
    for s in [&samples[0], &samples[samples.len() / 2]] {
        let frame = frame_from_sample(s, &names).unwrap();
        assert_eq!(frame.stamp_ns, s.stamp_ns);
        assert_eq!(frame.cameras.len(), 4);
        for (i, (cam, stored)) in frame.cameras.iter().zip(&s.cameras).enumerate() {
            assert_eq!(cam.name, names[i]);
            let img = cam.image.as_ref().unwrap();
            assert_eq!((img.width, img.height), (176, 128));
            assert_eq!(img.data.len(), 176 * 128 * 3);
            // A rendered scene, not a blank: the pixel values spread.
            let (lo, hi) = img
                .data
                .iter()
                .fold((255u8, 0u8), |(lo, hi), v| (lo.min(*v), hi.max(*v)));
            assert!(hi - lo > 50, "camera {} spans {lo}..{hi}", cam.name);
            for r in 0..3 {
                for c in 0..3 {
                    assert_eq!(
                        cam.intrinsics[r][c],
                        f64::from(stored.intrinsics[r * 3 + c])
                    );
                }
            }
            for r in 0..4 {
                for c in 0..4 {
                    assert_eq!(
                        cam.camera_to_base[r][c],
                        f64::from(stored.camera_to_sample[r * 4 + c])
                    );
                }
            }
            // A pinhole K: fx > 0, cx near the image centre, bottom row 0 0 1.
            assert!(cam.intrinsics[0][0] > 10.0);
            assert!((cam.intrinsics[0][2] - 88.0).abs() < 5.0);
            assert_eq!(cam.intrinsics[2], [0.0, 0.0, 1.0]);
        }
        assert_eq!(frame.points.len(), s.points.len());
        assert_eq!(frame.points, s.points);
        let prior = frame.prior_elevation.as_ref().unwrap();
        assert_eq!(prior.len(), 128 * 128);
        // The stored prior goes in unchanged, unknown cells NaN: the network fills them.
        let layer = s.maps.layer("prior/elevation").unwrap();
        for (p, l) in prior.iter().zip(layer) {
            assert!(p.to_bits() == l.to_bits() || (p.is_nan() && l.is_nan()));
        }
    }
}

#[test]
fn targets_keep_the_labelled_cells_with_their_histogram_weights() {
    let snap = snapshot();
    let weights = &snap.manifest().loss_weights;
    let samples = train_samples(&snap);
    let on = TargetOptions::default();
    assert_eq!(on.elevation_scale, 0.05);
    let off = TargetOptions {
        weighting: false,
        ..TargetOptions::default()
    };
    // Every train sample's labelled cells, summed: exactly what the snapshot's histograms
    // counted (elevation over cells with a label elevation, traversability over those of them
    // with a traversability label at or above the confidence threshold).
    assert_eq!(on.traversability_min_reliability, 0.5);
    assert_eq!(snap.manifest().settings.confidence_threshold, 0.5);
    let (mut elev_cells, mut trav_cells, mut default_cells) = (0u64, 0u64, 0u64);
    for s in &samples {
        let t = targets_from_sample(s, weights, &on).unwrap();
        let e = s.maps.layer("hindsight/elevation").unwrap();
        let r = s.maps.layer("hindsight/traversability").unwrap();
        let rel = s.maps.layer("hindsight/reliability").unwrap();
        let supervised = |i: usize| r[i].is_finite() && rel[i] >= 0.5;
        assert_eq!((t.rows, t.cols), (128, 128));
        assert_eq!(
            t.elevation_cells(),
            e.iter().filter(|v| v.is_finite()).count()
        );
        assert_eq!(
            t.traversability_cells(),
            (0..r.len()).filter(|&i| supervised(i)).count()
        );
        elev_cells += t.elevation_cells() as u64;
        trav_cells += (0..r.len())
            .filter(|&i| e[i].is_finite() && supervised(i))
            .count() as u64;
        // Below the threshold the label is the fusion's default, 0 (traversable).
        for i in (0..r.len()).filter(|&i| r[i].is_finite() && !supervised(i)) {
            assert_eq!(r[i], 0.0);
            default_cells += 1;
        }
        for v in [
            &t.elevation,
            &t.traversability,
            &t.elevation_weight,
            &t.traversability_weight,
        ] {
            assert!(v.iter().all(|x| x.is_finite()));
        }
        for i in 0..e.len() {
            if !e[i].is_finite() {
                assert_eq!((t.elevation[i], t.elevation_weight[i]), (0.0, 0.0));
            } else {
                assert_eq!(t.elevation[i], e[i]);
                assert!((0.2..=5.0).contains(&t.elevation_weight[i]));
            }
            if !supervised(i) {
                assert_eq!(
                    (t.traversability[i], t.traversability_weight[i]),
                    (0.0, 0.0)
                );
            } else {
                assert_eq!(t.traversability[i], r[i]);
            }
        }
        let plain = targets_from_sample(s, weights, &off).unwrap();
        assert_eq!(plain.elevation, t.elevation);
        assert_eq!(plain.traversability, t.traversability);
        for (i, ei) in e.iter().enumerate() {
            assert_eq!(
                plain.elevation_weight[i],
                if ei.is_finite() { 1.0 } else { 0.0 }
            );
            assert_eq!(
                plain.traversability_weight[i],
                if supervised(i) { 1.0 } else { 0.0 }
            );
        }
    }
    assert!(
        default_cells > 0,
        "the drive should leave some cells unconfirmed"
    );
    assert_eq!(elev_cells, weights.elevation.counts.iter().sum::<u64>());
    assert_eq!(
        trav_cells,
        weights.traversability.counts.iter().sum::<u64>()
    );

    // A few cells by hand: bin = floor((v − min) / (max − min) · N), the end bins take the rest.
    let s = &samples[samples.len() / 2];
    let t = targets_from_sample(s, weights, &on).unwrap();
    let e = s.maps.layer("hindsight/elevation").unwrap();
    let r = s.maps.layer("hindsight/traversability").unwrap();
    let by_hand = |h: &hindsight::dataset::WeightHistogram, v: f64| -> f32 {
        let n = h.weights.len();
        let b = ((v - h.min) / (h.max - h.min) * n as f64).floor();
        h.weights[(b.max(0.0) as usize).min(n - 1)] as f32
    };
    let rel = s.maps.layer("hindsight/reliability").unwrap();
    let valid: Vec<usize> = (0..e.len())
        .filter(|&i| e[i].is_finite() && r[i].is_finite() && rel[i] >= 0.5)
        .collect();
    assert!(valid.len() > 1000, "{} labelled cells", valid.len());
    // The riskiest cell and a spread of others.
    let riskiest = *valid
        .iter()
        .max_by(|a, b| r[**a].total_cmp(&r[**b]))
        .unwrap();
    let mut cells: Vec<usize> = (0..7).map(|k| valid[k * valid.len() / 7]).collect();
    cells.push(riskiest);
    for i in cells {
        let ne = f64::from(normalise_elevation(e[i]));
        assert_eq!(
            t.elevation_weight[i],
            by_hand(&weights.elevation, ne),
            "cell {i}"
        );
        assert_eq!(
            t.traversability_weight[i],
            by_hand(&weights.traversability, f64::from(r[i])),
            "cell {i}"
        );
    }
    // The riskiest cell is rarer than the dominant bin: it weighs more.
    let h = &weights.traversability;
    let dominant = (0..h.counts.len()).max_by_key(|&b| h.counts[b]).unwrap();
    assert!(t.traversability_weight[riskiest] > h.weights[dominant] as f32);

    let bad = TargetOptions {
        elevation_scale: f64::NAN,
        ..TargetOptions::default()
    };
    let err = targets_from_sample(s, weights, &bad).unwrap_err();
    assert!(err.to_string().contains("elevation_scale"), "{err}");
}

#[test]
fn targets_stack_into_batches_of_one_grid() {
    let snap = snapshot();
    let weights = &snap.manifest().loss_weights;
    let samples = train_samples(&snap);
    let a = targets_from_sample(&samples[0], weights, &TargetOptions::default()).unwrap();
    let b = targets_from_sample(&samples[1], weights, &TargetOptions::default()).unwrap();
    let batch = stack_targets(&[&a, &b], Device::Cpu).unwrap();
    for t in [
        &batch.elevation,
        &batch.traversability,
        &batch.elevation_weight,
        &batch.traversability_weight,
    ] {
        assert_eq!(t.size(), [2, 1, 128, 128]);
        assert_eq!(t.kind(), Kind::Float);
    }
    let i = a.elevation_weight.iter().position(|w| *w > 0.0).unwrap();
    let (row, col) = ((i / 128) as i64, (i % 128) as i64);
    assert_eq!(
        batch.elevation.double_value(&[0, 0, row, col]) as f32,
        a.elevation[i]
    );
    assert_eq!(
        batch.traversability_weight.double_value(&[1, 0, row, col]) as f32,
        b.traversability_weight[i]
    );
    let total = batch
        .elevation_weight
        .gt(0.0)
        .sum(Kind::Int64)
        .int64_value(&[]);
    assert_eq!(total as usize, a.elevation_cells() + b.elevation_cells());

    let mut small = a.clone();
    small.rows = 64;
    let err = stack_targets(&[&a, &small], Device::Cpu).unwrap_err();
    assert!(err.to_string().contains("target 1 is 64 x 128"), "{err}");
    assert!(stack_targets(&[], Device::Cpu).is_err());
}

#[test]
fn weighted_mse_matches_the_hand_computed_loss_and_gradient() {
    let pred = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0])
        .view([1, 1, 2, 2])
        .set_requires_grad(true);
    let target = Tensor::from_slice(&[0.0f32, 2.0, 5.0, 100.0]).view([1, 1, 2, 2]);
    let weight = Tensor::from_slice(&[1.0f32, 0.5, 2.0, 0.0]).view([1, 1, 2, 2]);
    // Three valid cells: (1·1² + 0.5·0² + 2·(−2)²) / 3 = 9 / 3 = 3.
    let loss = weighted_mse(&pred, &target, &weight).unwrap();
    assert!((loss.double_value(&[]) - 3.0).abs() < 1e-6);
    loss.backward();
    let grad = Vec::<f32>::try_from(&pred.grad().flatten(0, -1)).unwrap();
    // d/dp = 2 · w · (p − t) / n.
    let expected = [2.0 * 1.0 * 1.0 / 3.0, 0.0, 2.0 * 2.0 * -2.0 / 3.0, 0.0];
    for (g, e) in grad.iter().zip(expected) {
        assert!((g - e).abs() < 1e-6, "{grad:?} vs {expected:?}");
    }

    // A NaN prediction in an unlabelled cell changes nothing, not even the gradient.
    let pred = Tensor::from_slice(&[1.0f32, 2.0, 3.0, f32::NAN])
        .view([1, 1, 2, 2])
        .set_requires_grad(true);
    let loss = weighted_mse(&pred, &target, &weight).unwrap();
    assert!((loss.double_value(&[]) - 3.0).abs() < 1e-6);
    loss.backward();
    let grad = Vec::<f32>::try_from(&pred.grad().flatten(0, -1)).unwrap();
    assert!(grad.iter().all(|g| g.is_finite()), "{grad:?}");
    assert_eq!(grad[3], 0.0);

    // No labelled cell: 0, not a division by zero.
    let zero = Tensor::zeros([1, 1, 2, 2], (Kind::Float, Device::Cpu));
    let loss = weighted_mse(&pred, &target, &zero).unwrap();
    assert_eq!(loss.double_value(&[]), 0.0);

    let err = weighted_mse(&pred, &target.view([1, 4]), &weight).unwrap_err();
    assert!(matches!(err, DataError::Shape(_)), "{err}");
}

#[test]
fn samples_that_do_not_fit_the_model_are_refused_with_what_to_do() {
    let snap = snapshot();
    let names = camera_names(&snap);
    let samples = train_samples(&snap);
    let s = &samples[0];
    let cfg = cpu_config();
    check_sample(s, &names, &cfg).unwrap();

    // A cpu dataset against the paper model.
    let err = check_sample(s, &names, &ModelConfig::paper())
        .unwrap_err()
        .to_string();
    assert!(err.contains("128 x 128 cells of 0.4 m"), "{err}");
    assert!(err.contains("500 x 500 of 0.2 m"), "{err}");
    assert!(
        err.contains("--preset paper") && err.contains("--preset cpu"),
        "{err}"
    );

    // A rig without one of the model's cameras.
    let mut fewer = s.clone();
    let mut fewer_names = names.clone();
    fewer.cameras.remove(1);
    let gone = fewer_names.remove(1);
    let err = check_sample(&fewer, &fewer_names, &cfg)
        .unwrap_err()
        .to_string();
    assert!(err.contains(&format!("camera `{gone}`")), "{err}");
    assert!(err.contains("not in the sample"), "{err}");

    // A camera image dropped but its name kept: the sample is inconsistent.
    let mut dropped = s.clone();
    dropped.cameras.pop();
    let err = check_sample(&dropped, &names, &cfg)
        .unwrap_err()
        .to_string();
    assert!(err.contains("3 camera images but 4 camera names"), "{err}");
    assert!(frame_from_sample(&dropped, &names).is_err());

    // An extra camera the model does not take.
    let mut more = s.clone();
    let mut more_names = names.clone();
    more.cameras.push(s.cameras[0].clone());
    more_names.push("camera_top".into());
    let err = check_sample(&more, &more_names, &cfg)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("5 cameras") && err.contains("takes 4"),
        "{err}"
    );

    // Images of the wrong size.
    let mut wide = s.clone();
    wide.cameras[2].size = [512, 384];
    let err = check_sample(&wide, &names, &cfg).unwrap_err().to_string();
    assert!(err.contains(&format!("camera `{}`", names[2])), "{err}");
    assert!(
        err.contains("512 x 384") && err.contains("176 x 128"),
        "{err}"
    );
    // The JPEG itself is still 176 x 128: decoding says the sample is inconsistent.
    let err = frame_from_sample(&wide, &names).unwrap_err().to_string();
    assert!(err.contains("176 x 128 but 512 x 384 is expected"), "{err}");
}

#[test]
fn a_corrupt_jpeg_is_an_error_not_a_panic() {
    let snap = snapshot();
    let names = camera_names(&snap);
    let s = snap.samples(Split::Train).next().unwrap().unwrap();
    let jpeg = s.cameras[0].jpeg.clone();
    let corrupt: Vec<Vec<u8>> = vec![
        Vec::new(),
        b"not a jpeg at all".to_vec(),
        jpeg[..40.min(jpeg.len())].to_vec(),
        // A valid start of image followed by noise.
        [&jpeg[..2], &[0x55u8; 300][..]].concat(),
    ];
    for (k, bytes) in corrupt.into_iter().enumerate() {
        let mut bad = s.clone();
        bad.cameras[0].jpeg = bytes;
        let err = frame_from_sample(&bad, &names).unwrap_err();
        assert!(
            matches!(err, DataError::Jpeg { .. } | DataError::Image { .. }),
            "case {k}: {err}"
        );
        let msg = err.to_string();
        assert!(
            msg.contains(&names[0]) && msg.contains(&s.stamp_ns.to_string()),
            "{msg}"
        );
    }
    // Damaged entropy-coded data (header intact) decodes to garbage or fails, never panics.
    let mut flipped = s.clone();
    let n = jpeg.len();
    for b in &mut flipped.cameras[0].jpeg[n / 2..n - 2] {
        *b ^= 0xa5;
    }
    let _ = frame_from_sample(&flipped, &names);
}

#[test]
fn sample_sets_load_a_split_and_cap_it_evenly() {
    let snap = snapshot();
    let cfg = cpu_config();
    let m = snap.manifest();
    let n = m.count(Split::Train);
    let all = SampleSet::load(&snap, Split::Train, &cfg, &LoadOptions::default()).unwrap();
    assert_eq!(all.len(), n);
    assert_eq!(all.split(), Split::Train);
    let rec = &m.recordings[0];
    for (i, s) in all.iter().enumerate() {
        assert_eq!((s.key.recording, s.key.index), (0, i));
        assert_eq!(s.key.stamp_ns, rec.samples[i].stamp_ns);
        assert_eq!(s.frame.stamp_ns, s.key.stamp_ns);
        assert_eq!(s.frame.cameras.len(), 4);
        assert_eq!((s.targets.rows, s.targets.cols), (128, 128));
    }
    // The same decoding as by hand (the prior compared bitwise: its unknown cells are NaN).
    let first = snap.samples(Split::Train).next().unwrap().unwrap();
    let names = camera_names(&snap);
    assert_same_frame(
        &all.get(0).unwrap().frame,
        &frame_from_sample(&first, &names).unwrap(),
    );
    assert!(all.get(n).is_none());

    let capped = SampleSet::load(
        &snap,
        Split::Train,
        &cfg,
        &LoadOptions {
            max_samples: Some(5),
            ..LoadOptions::default()
        },
    )
    .unwrap();
    assert_eq!(capped.len(), 5);
    let idx: Vec<usize> = capped.iter().map(|s| s.key.index).collect();
    assert_eq!(idx, (0..5).map(|i| i * n / 5).collect::<Vec<_>>());
    assert_same_frame(
        &capped.get(2).unwrap().frame,
        &all.get(2 * n / 5).unwrap().frame,
    );

    let val = SampleSet::load(&snap, Split::Val, &cfg, &LoadOptions::default()).unwrap();
    assert_eq!(val.len(), m.count(Split::Val));
    assert_eq!(val.get(0).unwrap().key.index, n);

    let err = SampleSet::load(
        &snap,
        Split::Train,
        &ModelConfig::paper(),
        &LoadOptions::default(),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        err.contains("--preset cpu") && err.contains("--preset paper"),
        "{err}"
    );
}

/// Frames equal field by field, the prior compared bitwise (its unknown cells are NaN).
fn assert_same_frame(a: &roadrunner::Frame, b: &roadrunner::Frame) {
    let bits = |f: &roadrunner::Frame| -> Option<Vec<u32>> {
        f.prior_elevation
            .as_ref()
            .map(|p| p.iter().map(|v| v.to_bits()).collect())
    };
    assert_eq!(bits(a), bits(b));
    let (mut a, mut b) = (a.clone(), b.clone());
    a.prior_elevation = None;
    b.prior_elevation = None;
    assert_eq!(a, b);
}
