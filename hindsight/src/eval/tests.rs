//! Tests of the evaluation report: numbers computed by hand on tiny maps.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use gridmap::{GridGeometry, GridMap, LayerKind, MapFrame, PlanarPose};

use super::*;
use crate::metrics::HazardCounts;

const NAN: f32 = f32::NAN;

// Inputs are f32, so sums carry f32 rounding: compare to 1e-6.
fn close(a: Option<f64>, b: f64) -> bool {
    a.is_some_and(|a| (a - b).abs() < 1e-6)
}

fn map(rows: usize, cols: usize, stamp_ns: u64, layers: &[(&str, Vec<f32>)]) -> GridMap {
    let g = GridGeometry::new(
        rows,
        cols,
        1.0,
        PlanarPose::new(3.0, -2.0, 0.5, 0.4),
        MapFrame::RobotCentric,
    )
    .unwrap();
    let mut m = GridMap::new(g, stamp_ns);
    for (name, data) in layers {
        let kind = if name.ends_with("/elevation") {
            LayerKind::Height
        } else {
            LayerKind::Scalar
        };
        m.add_layer_data(name, kind, data.clone()).unwrap();
    }
    m
}

fn config() -> EvalConfig {
    EvalConfig::new(
        REFERENCE_HINDSIGHT,
        vec![SOURCE_XRACER.to_string(), "model:a".to_string()],
    )
}

/// The hand-made set on a 2 x 3 grid at 1 m (cells row-major; row 0 = c0 c1 c2, row 1 = c3 c4
/// c5): sample 0 has every source, sample 1 no X-Racer, sample 2 no reference.
fn samples() -> Vec<GridMap> {
    vec![
        map(
            2,
            3,
            100,
            &[
                (
                    "hindsight/traversability",
                    vec![0.0, 0.8, 0.2, 0.9, 0.0, 0.0],
                ),
                ("hindsight/reliability", vec![1.0, 1.0, 0.6, 0.5, 0.2, 0.0]),
                ("hindsight/elevation", vec![0.0, 1.0, NAN, 2.0, 0.5, NAN]),
                ("xracer/traversability", vec![0.1, NAN, NAN, 0.7, NAN, 0.3]),
                ("xracer/elevation", vec![NAN, 1.5, 0.0, NAN, NAN, 1.0]),
                ("model:a/traversability", vec![0.2, 0.6, 0.2, 1.0, 0.5, 0.5]),
                ("model:a/elevation", vec![0.5, 1.0, 3.0, 1.0, 0.0, NAN]),
            ],
        ),
        map(
            2,
            3,
            200,
            &[
                (
                    "hindsight/traversability",
                    vec![0.9, 0.0, 0.0, 0.0, 0.0, 0.9],
                ),
                ("hindsight/reliability", vec![1.0; 6]),
                ("hindsight/elevation", vec![0.0; 6]),
                ("model:a/traversability", vec![0.8, 0.0, 0.7, 0.0, 0.0, 0.0]),
                ("model:a/elevation", vec![0.2; 6]),
            ],
        ),
        map(
            2,
            3,
            300,
            &[
                ("xracer/traversability", vec![0.0; 6]),
                ("xracer/elevation", vec![0.0; 6]),
            ],
        ),
    ]
}

fn evaluated() -> Evaluation {
    let mut e = Evaluation::new(config()).unwrap();
    let outcomes: Vec<_> = samples().iter().map(|s| e.add_sample(s).unwrap()).collect();
    assert_eq!(
        outcomes[0],
        SampleOutcome::Scored {
            absent_sources: vec![]
        }
    );
    assert_eq!(
        outcomes[1],
        SampleOutcome::Scored {
            absent_sources: vec!["xracer".to_string()]
        }
    );
    assert!(
        matches!(&outcomes[2], SampleOutcome::Skipped { reason } if reason.contains("hindsight"))
    );
    e
}

#[test]
fn nearest_filling_of_xracer_as_expected() {
    // The fill that `xracer` gets before scoring (gridmap's inpainting; ties: lower row, then
    // lower column): traversability known at c0, c3, c5; elevation at c1, c2, c5.
    let mut t = vec![0.1, NAN, NAN, 0.7, NAN, 0.3];
    gridmap::filter::inpaint_nearest(&mut t, 2, 3, None);
    assert_eq!(t, vec![0.1, 0.1, 0.3, 0.7, 0.7, 0.3]);
    let mut z = vec![NAN, 1.5, 0.0, NAN, NAN, 1.0];
    gridmap::filter::inpaint_nearest(&mut z, 2, 3, None);
    assert_eq!(z, vec![1.5, 1.5, 0.0, 1.5, 1.5, 1.0]);
}

#[test]
fn hand_computed_set_scores_xracer_filled_with_observed_split() {
    let r = evaluated().report();
    assert_eq!(
        (
            r.samples_added,
            r.samples_scored,
            r.samples_skipped_no_reference
        ),
        (3, 2, 1)
    );
    assert_eq!(r.samples_without_observed_mask, 1);
    let x = r.source("xracer").unwrap();
    assert!(x.filled_nearest);
    assert_eq!(x.samples_scored, 1);
    assert_eq!(
        x.skipped,
        SkipCounts {
            no_reference: 1,
            source_absent: 1
        }
    );
    let m = &x.metrics;
    // Traversability where the reference reliability ≥ 0.5: c0..c3. Filled prediction
    // [0.1, 0.1, 0.3, 0.7] against [0.0, 0.8, 0.2, 0.9]: e² = .01, .49, .01, .04.
    assert_eq!(m.traversability.cells, 4);
    assert!(close(m.traversability.mse, 0.55 / 4.0), "{m:?}");
    // Weights 1, 1, .6, .5.
    assert!(close(m.traversability.wmse, 0.526 / 4.0));
    // Hazards (≥ 0.7): predicted c3; present c1, c3.
    assert_eq!(
        m.traversability.hazard_counts,
        HazardCounts {
            true_positive: 1,
            false_positive: 0,
            false_negative: 1,
            true_negative: 2
        }
    );
    assert!(close(m.traversability.hazard_precision, 1.0));
    assert!(close(m.traversability.hazard_recall, 0.5));
    assert_eq!(m.missing_traversability_prediction, 0);
    // Elevation where the reference is known: c0, c1, c3, c4. Filled prediction 1.5 each
    // against 0, 1, 2, 0.5: |e| = 1.5, .5, .5, 1; weights 1, 1, .5, .2.
    assert_eq!(m.elevation.cells, 4);
    assert!(close(m.elevation.mae, 3.5 / 4.0));
    assert!(close(m.elevation.wmae, 2.45 / 4.0));
    // Observed = raw X-Racer elevation known: of the scored cells only c1.
    assert_eq!(
        (m.elevation_observed.cells, m.elevation_unobserved.cells),
        (1, 3)
    );
    assert!(close(m.elevation_observed.mae, 0.5));
    assert!(close(m.elevation_unobserved.mae, 1.0));
    assert_eq!(m.missing_elevation_prediction, 0);

    let a = r.source("model:a").unwrap();
    assert!(!a.filled_nearest);
    assert_eq!(a.samples_scored, 2);
    assert_eq!(a.skipped.source_absent, 0);
    let m = &a.metrics;
    // Sample 0: e² .04, .04, 0, .01 (weights 1, 1, .6, .5); sample 1: .01, 0, .49, 0, 0, .81.
    assert_eq!(m.traversability.cells, 10);
    assert!(close(m.traversability.mse, 1.40 / 10.0));
    assert!(close(m.traversability.wmse, (0.085 + 1.31) / 10.0));
    // Hazards: sample 0 TP c3, FN c1; sample 1 TP c0, FP c2, FN c5.
    let h = m.traversability.hazard_counts;
    assert_eq!(
        (
            h.true_positive,
            h.false_positive,
            h.false_negative,
            h.true_negative
        ),
        (2, 1, 2, 5)
    );
    assert!(close(m.traversability.hazard_precision, 2.0 / 3.0));
    assert!(close(m.traversability.hazard_recall, 0.5));
    assert!(close(m.traversability.hazard_f1, 4.0 / 7.0));
    // Elevation: sample 0 |e| .5, 0, 1, .5 (weights 1, 1, .5, .2); sample 1 six times .2.
    assert_eq!(m.elevation.cells, 10);
    assert!(close(m.elevation.mae, 3.2 / 10.0));
    assert!(close(m.elevation.wmae, (1.1 + 1.2) / 10.0));
    // Only sample 0 has the observed mask: c1 observed (0 error), c0, c3, c4 unobserved.
    assert!(close(m.elevation_observed.mae, 0.0));
    assert!(close(m.elevation_unobserved.mae, 2.0 / 3.0));
    assert_eq!(m.elevation_observed.cells + m.elevation_unobserved.cells, 4);
    // The 5 m band holds the whole 2 x 3 grid: it equals the totals.
    assert_eq!(a.bands.len(), 1);
    assert_eq!((a.bands[0].from_m, a.bands[0].to_m), (0.0, 5.0));
    assert_eq!(a.bands[0].traversability, m.traversability);
    // Per-cell error map: c2 scored twice (e² 0 and .49); c4 only in sample 1 (reliability .2
    // in sample 0).
    let e = evaluated();
    let (trav_map, elev_map) = e.error_maps("model:a").unwrap();
    let mean = trav_map.mean_map();
    assert!((mean[2] - 0.245).abs() < 1e-6 && trav_map.count[2] == 2);
    assert_eq!((trav_map.count[4], mean[4]), (1, 0.0));
    // c5's elevation: target unknown in sample 0, |0.2 − 0| in sample 1.
    assert_eq!(elev_map.count[5], 1);
    assert!((elev_map.mean_map()[5] - 0.2).abs() < 1e-6);
}

#[test]
fn min_reliability_zero_scores_default_labels_and_truth_has_unit_weights() {
    // Literal reading: every known traversability label counts, also hindsight's default 0s.
    let mut cfg = config();
    cfg.traversability_min_reliability = 0.0;
    let mut e = Evaluation::new(cfg).unwrap();
    e.add_sample(&samples()[0]).unwrap();
    assert_eq!(e.report().sources[1].metrics.traversability.cells, 6);
    // `truth` as the reference has no reliability: every known cell, weight 1.
    let mut e = Evaluation::new(EvalConfig::new(SOURCE_TRUTH, vec!["model:a".into()])).unwrap();
    let s = map(
        1,
        2,
        1,
        &[
            ("truth/traversability", vec![0.5, NAN]),
            ("truth/elevation", vec![1.0, 2.0]),
            ("model:a/traversability", vec![0.1, 0.2]),
            ("model:a/elevation", vec![0.0, 0.0]),
        ],
    );
    e.add_sample(&s).unwrap();
    let m = &e.report().sources[0].metrics;
    assert_eq!(m.traversability.cells, 1);
    assert!(close(m.traversability.mse, 0.16) && m.traversability.wmse == m.traversability.mse);
    assert!(close(m.elevation.mae, 1.5) && m.elevation.wmae == m.elevation.mae);
}

#[test]
fn report_bands_pool_sums_and_equal_direct_five_metre_bands() {
    // A 24 x 24 grid at 1 m: distances up to 16.3 m, so 17 base bands and four 5 m bands.
    let n = 24;
    let f = |k: usize, m: usize| -> Vec<f32> {
        (0..n * n)
            .map(|i| ((i * k) % m) as f32 / m as f32)
            .collect()
    };
    let layers = vec![
        ("hindsight/traversability", f(7, 11)),
        (
            "hindsight/reliability",
            f(3, 4).iter().map(|v| v + 0.25).collect(),
        ),
        ("hindsight/elevation", f(5, 13)),
        (
            "xracer/traversability",
            f(11, 17)
                .iter()
                .enumerate()
                .map(|(i, &v)| if i % 5 == 0 { NAN } else { v })
                .collect(),
        ),
        (
            "xracer/elevation",
            f(13, 7)
                .iter()
                .enumerate()
                .map(|(i, &v)| if i % 3 == 0 { NAN } else { v })
                .collect(),
        ),
        ("model:a/traversability", f(2, 9)),
        ("model:a/elevation", f(9, 5)),
    ];
    let sample = map(n, n, 7, &layers);
    let mut pooled = Evaluation::new(config()).unwrap();
    let mut direct_cfg = config();
    direct_cfg.metrics.bin_width_m = 5.0;
    let mut direct = Evaluation::new(direct_cfg).unwrap();
    for e in [&mut pooled, &mut direct] {
        e.add_sample(&sample).unwrap();
        e.add_sample(&sample).unwrap();
    }
    let (p, d) = (pooled.report(), direct.report());
    for (ps, ds) in p.sources.iter().zip(&d.sources) {
        assert_eq!(ps.metrics.bands.len(), 17);
        assert_eq!(ps.bands.len(), 4);
        assert_eq!(ps.bands.len(), ds.metrics.bands.len());
        for (a, b) in ps.bands.iter().zip(&ds.metrics.bands) {
            assert_eq!((a.from_m, a.to_m), (b.from_m, b.to_m));
            for (x, y) in [
                (a.traversability.mse, b.traversability.mse),
                (a.traversability.wmse, b.traversability.wmse),
                (a.traversability.hazard_f1, b.traversability.hazard_f1),
                (a.elevation.mae, b.elevation.mae),
                (a.elevation_observed.wmae, b.elevation_observed.wmae),
                (a.elevation_unobserved.mae, b.elevation_unobserved.mae),
            ] {
                assert!(close(x, y.unwrap()), "{x:?} vs {y:?}");
            }
            assert_eq!(
                a.traversability.hazard_counts,
                b.traversability.hazard_counts
            );
            assert_eq!(a.elevation_observed.cells, b.elevation_observed.cells);
        }
        // Pooling is not averaging: the 5 m band's MSE is the cell-weighted mean of its 1 m bands.
        let first: Vec<_> = ps.metrics.bands[..5].iter().collect();
        let cells: u64 = first.iter().map(|b| b.traversability.cells).sum();
        let weighted: f64 = first
            .iter()
            .map(|b| b.traversability.mse.unwrap_or(0.0) * b.traversability.cells as f64)
            .sum();
        assert!(close(
            ps.bands[0].traversability.mse,
            weighted / cells as f64
        ));
    }
    // A report band width that is no multiple of the base width is refused up front.
    let mut bad = config();
    bad.report_band_width_m = 2.5;
    bad.metrics.bin_width_m = 1.0;
    assert!(matches!(Evaluation::new(bad), Err(EvalError::Config(_))));
}

#[test]
fn missing_reference_is_skipped_and_missing_layer_is_an_error() {
    let mut e = Evaluation::new(config()).unwrap();
    let out = e.add_sample(&samples()[2]).unwrap();
    assert!(matches!(out, SampleOutcome::Skipped { .. }));
    let r = e.report();
    assert_eq!((r.samples_added, r.samples_skipped_no_reference), (1, 1));
    assert_eq!(r.sources[0].skipped.no_reference, 1);
    assert_eq!(r.sources[0].metrics.traversability.cells, 0);

    // The reference without its traversability: an error naming the layer and the sample.
    let partial = map(
        2,
        3,
        42,
        &[
            ("hindsight/elevation", vec![0.0; 6]),
            ("xracer/traversability", vec![0.0; 6]),
            ("xracer/elevation", vec![0.0; 6]),
        ],
    );
    let err = e.add_sample(&partial).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(err, EvalError::MissingLayer { sample: 1, .. }),
        "{msg}"
    );
    assert!(
        msg.contains("hindsight/traversability") && msg.contains("sample #1"),
        "{msg}"
    );
    assert!(msg.contains("42 ns"), "{msg}");
    // A scored source with only one of its layers.
    let mut s = samples()[1].clone();
    s.add_layer_data("xracer/elevation", LayerKind::Height, vec![0.0; 6])
        .unwrap();
    let msg = e.add_sample(&s).unwrap_err().to_string();
    assert!(msg.contains("xracer/traversability"), "{msg}");
    // Another grid size, and a yaw-fixed map, are geometry errors; nothing was counted.
    let other = map(3, 3, 5, &[("hindsight/elevation", vec![0.0; 9])]);
    assert!(matches!(
        e.add_sample(&other),
        Err(EvalError::Geometry { sample: 1, .. })
    ));
    let g = GridGeometry::new(2, 3, 1.0, PlanarPose::default(), MapFrame::YawFixed).unwrap();
    let msg = e.add_sample(&GridMap::new(g, 9)).unwrap_err().to_string();
    assert!(msg.contains("robot-centric"), "{msg}");
    assert_eq!(e.report(), r);
    // Bad settings.
    assert!(Evaluation::new(EvalConfig::new("hindsight", vec!["hindsight".into()])).is_err());
    assert!(Evaluation::new(EvalConfig::new("hindsight", vec!["a".into(), "a".into()])).is_err());
    assert!(Evaluation::new(EvalConfig::new("hindsight", vec!["a/b".into()])).is_err());
}

#[test]
fn json_round_trips_and_holds_what_the_markdown_shows() {
    let r = evaluated().report();
    let json = r.to_json().unwrap();
    let back = EvalReport::from_json(&json).unwrap();
    assert_eq!(back, r);
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["reference"], "hindsight");
    assert_eq!(v["sources"][1]["source"], "model:a");
    let mse = v["sources"][1]["metrics"]["traversability"]["mse"].as_f64();
    assert!(close(mse, 0.14));
    assert_eq!(v["sources"][1]["bands"][0]["to_m"], 5.0);
    // The Markdown prints the same values.
    let md = r.to_markdown(&[]);
    assert!(
        md.contains("| `model:a` | 10 | 0.1400 | 0.1395 | 0 |"),
        "{md}"
    );
    assert!(
        md.contains(
            "| `xracer` (nearest-neighbour filled) | 1.000 | 0.500 | 0.667 | 1 | 0 | 1 | 2 |"
        ),
        "{md}"
    );
    assert!(md.contains("| 0–5 | 10 | 0.1400 |"), "{md}");
    // Undefined means are "–" in Markdown and null in JSON.
    let empty = Evaluation::new(config()).unwrap().report();
    assert!(
        empty
            .to_markdown(&[])
            .contains("| `xracer` (nearest-neighbour filled) | 0 | – | – | 0 |")
    );
    let v: serde_json::Value = serde_json::from_str(&empty.to_json().unwrap()).unwrap();
    assert!(v["sources"][0]["metrics"]["traversability"]["mse"].is_null());
}

fn png_size(bytes: &[u8]) -> (u32, u32) {
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    // Something was drawn: not a blank white canvas.
    assert!(buf.iter().any(|&b| b != 255));
    (info.width, info.height)
}

#[test]
fn plots_are_valid_deterministic_pngs_of_the_expected_size() {
    let e = evaluated();
    let dir = tempfile::tempdir().unwrap();
    let written = e.write_report(dir.path()).unwrap();
    assert_eq!(written.plots.len(), 4);
    let md = std::fs::read_to_string(&written.markdown).unwrap();
    for p in &written.plots {
        let name = p.file_name().unwrap().to_str().unwrap();
        assert!(md.contains(&format!("]({name})")), "{name} not linked");
        let bytes = std::fs::read(p).unwrap();
        let expected = match name {
            plot::HAZARD_PLOT => plot::HAZARD_PLOT_SIZE,
            plot::ELEVATION_OBSERVED_PLOT => plot::ELEVATION_OBSERVED_PLOT_SIZE,
            _ => plot::error_map_size(2),
        };
        assert_eq!(png_size(&bytes), expected, "{name}");
    }
    let json = std::fs::read_to_string(&written.json).unwrap();
    assert_eq!(EvalReport::from_json(&json).unwrap(), e.report());
    // Same input, same bytes.
    let again = tempfile::tempdir().unwrap();
    let second = e.write_report(again.path()).unwrap();
    for (a, b) in written.plots.iter().zip(&second.plots) {
        assert_eq!(std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
    }
    // The error-map scale: 0 to the 99th percentile; grey (unknown) cells stay out of it.
    assert_eq!(plot::error_scale(&[vec![NAN, 1.0, 2.0]]), (0.0, 2.0));
    assert_eq!(plot::error_scale(&[vec![NAN]]), (0.0, 1.0));
    let many: Vec<f32> = (1..=200).map(|i| i as f32).collect();
    assert_eq!(plot::error_scale(&[many]), (0.0, 198.0));
}
