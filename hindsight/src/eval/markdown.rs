//! The Markdown report: the paper's Table II (traversability MSE/WMSE and hazard detection),
//! Table III (elevation MAE/WMAE) with Fig. 10's observed / unobserved split, a per-distance
//! band table, and links to the plots. Every number comes from [`EvalReport`], as in its JSON.

use std::fmt::Write as _;

use super::report::{EvalReport, SourceReport};

/// A plot to link from the report.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Figure {
    /// File name relative to the Markdown file.
    pub file: String,
    /// What it shows, with its scale.
    pub caption: String,
}

/// An optional value with `digits` decimals; "–" where undefined (no cell, no hazard).
fn num(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "–".to_string(), |v| format!("{v:.digits$}"))
}

fn source_label(s: &SourceReport) -> String {
    if s.filled_nearest {
        format!("`{}` (nearest-neighbour filled)", s.source)
    } else {
        format!("`{}`", s.source)
    }
}

impl EvalReport {
    /// The report as Markdown, linking `figures` (file names next to the Markdown file).
    pub fn to_markdown(&self, figures: &[Figure]) -> String {
        let mut md = String::new();
        // Writing into a String cannot fail; the results are ignored on purpose.
        let _ = self.write_markdown(&mut md, figures);
        md
    }

    fn write_markdown(&self, md: &mut String, figures: &[Figure]) -> std::fmt::Result {
        let c = &self.config;
        writeln!(md, "# Evaluation against `{}`\n", self.reference)?;
        writeln!(
            md,
            "{} samples given, {} scored, {} skipped because `{}` was absent.\n",
            self.samples_added,
            self.samples_scored,
            self.samples_skipped_no_reference,
            self.reference
        )?;
        writeln!(md, "Settings (paper Section IV):\n")?;
        writeln!(
            md,
            "- Hazard: traversability risk ≥ {} (fatal risk value), in prediction and target.",
            c.metrics.fatal_risk
        )?;
        writeln!(
            md,
            "- Traversability scored where the reference reliability is ≥ {} and the target is \
             known; elevation where the target is known. WMSE / WMAE weight by the reference \
             reliability and divide by the cell count (weight 1 without a reliability layer).",
            c.traversability_min_reliability
        )?;
        if !c.nearest_fill.is_empty() {
            let names: Vec<_> = c.nearest_fill.iter().map(|s| format!("`{s}`")).collect();
            writeln!(
                md,
                "- {}: unknown cells filled from the nearest known cell before scoring.",
                names.join(", ")
            )?;
        }
        writeln!(
            md,
            "- Observed cells: where the raw (unfilled) `{}` elevation is known; {} scored \
             samples had no `{}` map and count in the totals only.",
            c.observed_source, self.samples_without_observed_mask, c.observed_source
        )?;
        writeln!(
            md,
            "- Means pool all cells of all samples; \"–\" marks a mean over no cell.\n"
        )?;

        writeln!(md, "## Samples\n")?;
        writeln!(
            md,
            "| Source | Scored | Skipped: no reference | Skipped: source absent |"
        )?;
        writeln!(md, "|---|---:|---:|---:|")?;
        for s in &self.sources {
            writeln!(
                md,
                "| {} | {} | {} | {} |",
                source_label(s),
                s.samples_scored,
                s.skipped.no_reference,
                s.skipped.source_absent
            )?;
        }

        writeln!(md, "\n## Traversability (cf. paper Table II)\n")?;
        writeln!(
            md,
            "| Source | Cells | MSE ↓ | WMSE ↓ | Unknown predictions (not scored) |"
        )?;
        writeln!(md, "|---|---:|---:|---:|---:|")?;
        for s in &self.sources {
            let t = &s.metrics.traversability;
            writeln!(
                md,
                "| {} | {} | {} | {} | {} |",
                source_label(s),
                t.cells,
                num(t.mse, 4),
                num(t.wmse, 4),
                s.metrics.missing_traversability_prediction
            )?;
        }

        writeln!(
            md,
            "\n## Hazard detection (cf. paper Table II, HD columns)\n"
        )?;
        writeln!(
            md,
            "| Source | Precision ↑ | Recall ↑ | F1 ↑ | TP | FP | FN | TN |"
        )?;
        writeln!(md, "|---|---:|---:|---:|---:|---:|---:|---:|")?;
        for s in &self.sources {
            let t = &s.metrics.traversability;
            let h = &t.hazard_counts;
            writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} | {} | {} |",
                source_label(s),
                num(t.hazard_precision, 3),
                num(t.hazard_recall, 3),
                num(t.hazard_f1, 3),
                h.true_positive,
                h.false_positive,
                h.false_negative,
                h.true_negative
            )?;
        }

        writeln!(md, "\n## Elevation (cf. paper Table III and Fig. 10)\n")?;
        writeln!(
            md,
            "| Source | Cells | MAE [m] ↓ | WMAE [m] ↓ | MAE observed [m] | MAE unobserved [m] | \
             WMAE observed [m] | WMAE unobserved [m] | Cells observed / unobserved | \
             Unknown predictions (not scored) |"
        )?;
        writeln!(md, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")?;
        for s in &self.sources {
            let m = &s.metrics;
            writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} / {} | {} |",
                source_label(s),
                m.elevation.cells,
                num(m.elevation.mae, 3),
                num(m.elevation.wmae, 3),
                num(m.elevation_observed.mae, 3),
                num(m.elevation_unobserved.mae, 3),
                num(m.elevation_observed.wmae, 3),
                num(m.elevation_unobserved.wmae, 3),
                m.elevation_observed.cells,
                m.elevation_unobserved.cells,
                m.missing_elevation_prediction
            )?;
        }

        writeln!(
            md,
            "\n## By distance from the vehicle ({} m bands)\n",
            c.report_band_width_m
        )?;
        writeln!(
            md,
            "Bands pooled from the {} m bands' sums (not averages of averages).",
            c.metrics.bin_width_m
        )?;
        for s in &self.sources {
            writeln!(md, "\n### {}\n", source_label(s))?;
            writeln!(
                md,
                "| Distance [m] | Trav. cells | MSE | WMSE | HD precision | HD recall | HD F1 | \
                 Elev. cells | MAE [m] | MAE observed [m] | MAE unobserved [m] |"
            )?;
            writeln!(
                md,
                "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
            )?;
            for b in &s.bands {
                let t = &b.traversability;
                writeln!(
                    md,
                    "| {}–{} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                    b.from_m,
                    b.to_m,
                    t.cells,
                    num(t.mse, 4),
                    num(t.wmse, 4),
                    num(t.hazard_precision, 3),
                    num(t.hazard_recall, 3),
                    num(t.hazard_f1, 3),
                    b.elevation.cells,
                    num(b.elevation.mae, 3),
                    num(b.elevation_observed.mae, 3),
                    num(b.elevation_unobserved.mae, 3)
                )?;
            }
        }

        if !figures.is_empty() {
            writeln!(md, "\n## Plots\n")?;
            for f in figures {
                writeln!(md, "![{}]({})\n", f.caption, f.file)?;
                writeln!(md, "*{}*\n", f.caption)?;
            }
        }
        Ok(())
    }
}
