//! The report's PNG plots, like the paper's Figures 8–10: hazard precision / recall / F1 and
//! traversability MSE against distance (Fig. 9), per-cell mean error maps (Fig. 8) and elevation
//! MAE on observed and unobserved cells against distance (Fig. 10's split).
//!
//! Drawn with `plotters` into an in-memory RGB buffer and encoded with `png`, so nothing depends
//! on the machine: text uses the DejaVu Sans font shipped in `hindsight/assets/fonts` (no system
//! fonts), and the same report gives the same bytes.

use std::ops::Range;
use std::sync::OnceLock;

use gridmap::image::Colormap;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

use super::{EvalError, EvalReport, Evaluation};
use crate::metrics::{CellErrorMap, DistanceBand};

/// File of the hazard-detection-against-distance plot (Fig. 9).
pub const HAZARD_PLOT: &str = "hazard_vs_distance.png";
/// File of the per-cell traversability error maps (Fig. 8a).
pub const TRAVERSABILITY_ERROR_MAP: &str = "error_map_traversability.png";
/// File of the per-cell elevation error maps (Fig. 8b).
pub const ELEVATION_ERROR_MAP: &str = "error_map_elevation.png";
/// File of the observed / unobserved elevation MAE against distance (Fig. 10's split).
pub const ELEVATION_OBSERVED_PLOT: &str = "elevation_observed_vs_distance.png";

/// Size of [`HAZARD_PLOT`], pixels (four panels side by side).
pub const HAZARD_PLOT_SIZE: (u32, u32) = (1600, 450);
/// Size of [`ELEVATION_OBSERVED_PLOT`], pixels (two panels).
pub const ELEVATION_OBSERVED_PLOT_SIZE: (u32, u32) = (1100, 450);

const MAP_PANEL_W: u32 = 420;
const COLOUR_BAR_W: u32 = 140;
const MAP_PLOT_H: u32 = 500;
const FONT: &str = "sans-serif";
const UNKNOWN_RGB: RGBColor = RGBColor(96, 96, 96);

/// Size of an error-map figure for `sources` panels plus its colour bar, pixels.
pub fn error_map_size(sources: usize) -> (u32, u32) {
    (
        sources.max(1) as u32 * MAP_PANEL_W + COLOUR_BAR_W,
        MAP_PLOT_H,
    )
}

/// Distinct line colours, one per source in report order (repeating after eight).
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

static FONT_DATA: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Registers the shipped font with plotters once per process.
fn ensure_font() -> Result<(), EvalError> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            plotters::style::register_font(FONT, FontStyle::Normal, FONT_DATA)
                .map_err(|_| "the shipped DejaVuSans.ttf is not a valid font".to_string())
        })
        .clone()
        .map_err(|reason| EvalError::Plot {
            figure: "font".into(),
            reason,
        })
}

fn plot_err<E: std::fmt::Display>(figure: &str) -> impl Fn(E) -> EvalError + '_ {
    move |e| EvalError::Plot {
        figure: figure.to_string(),
        reason: e.to_string(),
    }
}

/// Draws into a white `size` RGB canvas and encodes it as PNG.
fn render_png(
    figure: &str,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), EvalError>,
) -> Result<Vec<u8>, EvalError> {
    ensure_font()?;
    let (w, h) = size;
    let mut rgb = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err(figure))?;
        draw(&root)?;
        root.present().map_err(plot_err(figure))?;
    }
    let mut png_bytes = Vec::new();
    let mut enc = png::Encoder::new(&mut png_bytes, w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header().map_err(plot_err(figure))?;
    writer.write_image_data(&rgb).map_err(plot_err(figure))?;
    writer.finish().map_err(plot_err(figure))?;
    Ok(png_bytes)
}

/// One source's curve: `(distance, value)` per band, `None` where the band has no value.
struct Curve<'a> {
    name: &'a str,
    colour: RGBColor,
    points: Vec<(f64, Option<f64>)>,
}

/// The outer edge of the farthest band that scored any cell, metres (at least one band).
fn x_extent(report: &EvalReport) -> f64 {
    report
        .sources
        .iter()
        .flat_map(|s| &s.metrics.bands)
        .filter(|b| b.traversability.cells + b.elevation.cells > 0)
        .map(|b| b.to_m)
        .fold(report.config.metrics.bin_width_m, f64::max)
}

fn curves<'a>(
    report: &'a EvalReport,
    value: impl Fn(&DistanceBand) -> Option<f64> + Copy,
) -> Vec<Curve<'a>> {
    report
        .sources
        .iter()
        .enumerate()
        .map(|(i, s)| Curve {
            name: &s.source,
            colour: PALETTE[i % PALETTE.len()],
            points: s
                .metrics
                .bands
                .iter()
                .map(|b| (0.5 * (b.from_m + b.to_m), value(b)))
                .collect(),
        })
        .collect()
}

/// Upper end of a value axis: a little above the largest value, or 1 without any.
fn y_top(curves: &[Curve<'_>]) -> f64 {
    let max = curves
        .iter()
        .flat_map(|c| c.points.iter().filter_map(|p| p.1))
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max);
    if max > 0.0 { max * 1.1 } else { 1.0 }
}

/// Layout of one line panel.
struct Panel<'a> {
    title: &'a str,
    y_desc: &'a str,
    x_max: f64,
    y_range: Range<f64>,
    legend: SeriesLabelPosition,
}

/// One line panel: a curve per source, gaps where a band has no value, a legend.
fn line_panel(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    figure: &str,
    panel: Panel<'_>,
    curves: &[Curve<'_>],
) -> Result<(), EvalError> {
    let Panel {
        title,
        y_desc,
        x_max,
        y_range,
        legend,
    } = panel;
    let e = plot_err(figure);
    let mut chart = ChartBuilder::on(area)
        .caption(title, (FONT, 20))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..x_max, y_range)
        .map_err(&e)?;
    chart
        .configure_mesh()
        .x_desc("distance from the vehicle [m]")
        .y_desc(y_desc)
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 15))
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(&e)?;
    for c in curves {
        let style = c.colour.stroke_width(2);
        // An empty series carries the legend entry, so a source without values is still named.
        chart
            .draw_series(LineSeries::new(std::iter::empty::<(f64, f64)>(), style))
            .map_err(&e)?
            .label(c.name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], style));
        for segment in c
            .points
            .split(|p| p.1.is_none_or(|v| !v.is_finite()))
            .filter(|s| !s.is_empty())
        {
            let pts: Vec<(f64, f64)> = segment
                .iter()
                .filter_map(|&(x, y)| y.map(|y| (x, y)))
                .collect();
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), style))
                .map_err(&e)?;
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 2, c.colour.filled())))
                .map_err(&e)?;
        }
    }
    chart
        .configure_series_labels()
        .position(legend)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FONT, 13))
        .draw()
        .map_err(&e)?;
    Ok(())
}

/// Hazard precision, recall, F1 and traversability MSE per 1 m band, per source (Fig. 9).
pub fn hazard_vs_distance_png(report: &EvalReport) -> Result<Vec<u8>, EvalError> {
    let figure = HAZARD_PLOT;
    render_png(figure, HAZARD_PLOT_SIZE, |root| {
        let x_max = x_extent(report);
        let areas = root.split_evenly((1, 4));
        let mse = curves(report, |b| b.traversability.mse);
        let mse_top = y_top(&mse);
        let panels: [(&str, &str, Vec<Curve<'_>>); 4] = [
            (
                "Hazard precision",
                "precision",
                curves(report, |b| b.traversability.hazard_precision),
            ),
            (
                "Hazard recall",
                "recall",
                curves(report, |b| b.traversability.hazard_recall),
            ),
            (
                "Hazard F1",
                "F1",
                curves(report, |b| b.traversability.hazard_f1),
            ),
            ("Traversability MSE", "MSE", mse),
        ];
        for (k, ((title, y_desc, c), area)) in panels.iter().zip(&areas).enumerate() {
            // Scores tend to be high and errors low: legends where the lines rarely are.
            let (y_range, legend) = if k < 3 {
                (0.0..1.05, SeriesLabelPosition::LowerRight)
            } else {
                (0.0..mse_top, SeriesLabelPosition::UpperLeft)
            };
            let panel = Panel {
                title,
                y_desc,
                x_max,
                y_range,
                legend,
            };
            line_panel(area, figure, panel, c)?;
        }
        Ok(())
    })
}

/// Elevation MAE on observed and on unobserved cells per 1 m band, per source (Fig. 10's split
/// against distance).
pub fn elevation_observed_png(report: &EvalReport) -> Result<Vec<u8>, EvalError> {
    let figure = ELEVATION_OBSERVED_PLOT;
    render_png(figure, ELEVATION_OBSERVED_PLOT_SIZE, |root| {
        let x_max = x_extent(report);
        let areas = root.split_evenly((1, 2));
        let observed = curves(report, |b| b.elevation_observed.mae);
        let unobserved = curves(report, |b| b.elevation_unobserved.mae);
        // One scale for both panels, so the two can be compared at a glance.
        let top = y_top(&observed).max(y_top(&unobserved));
        for ((title, c), area) in [
            ("Elevation MAE, observed cells", &observed),
            ("Elevation MAE, unobserved cells", &unobserved),
        ]
        .iter()
        .zip(&areas)
        {
            let panel = Panel {
                title,
                y_desc: "MAE [m]",
                x_max,
                y_range: 0.0..top,
                legend: SeriesLabelPosition::UpperLeft,
            };
            line_panel(area, figure, panel, c)?;
        }
        Ok(())
    })
}

/// The colour scale of error maps: 0 to the 99th percentile of all finite cell means (so that a
/// few extreme cells do not wash the maps out); `(0, 1)` without any value.
pub fn error_scale(maps: &[Vec<f32>]) -> (f32, f32) {
    let mut values: Vec<f32> = maps
        .iter()
        .flatten()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    if values.is_empty() {
        return (0.0, 1.0);
    }
    values.sort_by(f32::total_cmp);
    // Nearest-rank percentile.
    let rank = ((0.99 * values.len() as f64).ceil() as usize).clamp(1, values.len());
    let mut hi = values[rank - 1];
    if hi <= 0.0 {
        hi = values[values.len() - 1];
    }
    if hi <= 0.0 {
        hi = 1.0;
    }
    (0.0, hi)
}

fn cell_colour(v: f32, (lo, hi): (f32, f32)) -> RGBColor {
    if !v.is_finite() {
        return UNKNOWN_RGB;
    }
    let [r, g, b] = Colormap::Terrain.rgb((v - lo) / (hi - lo));
    RGBColor(r, g, b)
}

/// What an error-map figure shows.
#[derive(Debug, Clone)]
pub struct ErrorMapFigure<'a> {
    /// Title above the panels.
    pub title: &'a str,
    /// Label of the colour bar (the error's unit).
    pub unit: &'a str,
    /// Per source, its row-major `rows x cols` cell means (NaN: never scored).
    pub maps: &'a [(&'a str, Vec<f32>)],
    /// Rows of the grid (along the map's +y, the vehicle's left).
    pub rows: usize,
    /// Columns of the grid (along the map's +x, the vehicle's front).
    pub cols: usize,
    /// Cell size, metres.
    pub resolution_m: f64,
    /// Colour scale `(lo, hi)`; values outside take the end colours.
    pub scale: (f32, f32),
}

/// Per-cell mean error maps of several sources side by side on one colour scale, with a colour
/// bar (Fig. 8): vehicle at the centre (triangle), its front up (+x), its left to the left (+y).
pub fn error_maps_png(figure: &str, f: &ErrorMapFigure<'_>) -> Result<Vec<u8>, EvalError> {
    let ErrorMapFigure {
        title,
        unit,
        maps,
        rows,
        cols,
        resolution_m,
        scale,
    } = *f;
    if let Some((name, m)) = maps.iter().find(|(_, m)| m.len() != rows * cols) {
        return Err(EvalError::Plot {
            figure: figure.to_string(),
            reason: format!(
                "map of `{name}` has {} cells, the {rows}x{cols} grid needs {}",
                m.len(),
                rows * cols
            ),
        });
    }
    render_png(figure, error_map_size(maps.len()), |root| {
        let e = plot_err(figure);
        let body = root.titled(title, (FONT, 20)).map_err(&e)?;
        let (panels_area, bar_area) =
            body.split_horizontally(maps.len().max(1) as u32 * MAP_PANEL_W);
        let panels = panels_area.split_evenly((1, maps.len().max(1)));
        let half_fwd = cols as f64 * resolution_m * 0.5;
        let half_left = rows as f64 * resolution_m * 0.5;
        for ((name, data), panel) in maps.iter().zip(&panels) {
            let mut chart = ChartBuilder::on(panel)
                .caption(*name, (FONT, 16))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(50)
                .build_cartesian_2d(-half_left..half_left, -half_fwd..half_fwd)
                .map_err(&e)?;
            chart
                .configure_mesh()
                .disable_mesh()
                .x_desc("right [m]")
                .y_desc("forward [m]")
                .label_style((FONT, 12))
                .axis_desc_style((FONT, 14))
                .draw()
                .map_err(&e)?;
            // Fill the plotting area pixel by pixel: image left/right is the map's +y/−y (rows),
            // image up/down its +x/−x (columns); each pixel takes the cell under its centre.
            let (px_range, py_range) = chart.plotting_area().get_pixel_range();
            let (pw, ph) = (px_range.len().max(1) as f64, py_range.len().max(1) as f64);
            for py in py_range.clone() {
                let fy = (f64::from(py - py_range.start) + 0.5) / ph;
                let col = ((cols as f64 * (1.0 - fy)) as usize).min(cols.saturating_sub(1));
                for px in px_range.clone() {
                    let fx = (f64::from(px - px_range.start) + 0.5) / pw;
                    let row = ((rows as f64 * (1.0 - fx)) as usize).min(rows.saturating_sub(1));
                    let colour = cell_colour(data[row * cols + col], scale);
                    root.draw_pixel((px, py), &colour).map_err(&e)?;
                }
            }
            // The vehicle, pointing forward (up).
            let s = 0.04 * half_fwd.min(half_left);
            let tri = vec![(0.0, 1.5 * s), (-s, -s), (s, -s)];
            chart
                .draw_series(std::iter::once(Polygon::new(tri.clone(), WHITE.filled())))
                .map_err(&e)?;
            let mut outline = tri.clone();
            outline.push(tri[0]);
            chart
                .draw_series(std::iter::once(PathElement::new(outline, BLACK)))
                .map_err(&e)?;
        }
        // Colour bar: the scale from `lo` (bottom) to `hi` (top); grey means never scored.
        let (lo, hi) = scale;
        let mut bar = ChartBuilder::on(&bar_area)
            .caption(unit, (FONT, 13))
            .margin_top(10)
            .margin_bottom(50)
            .margin_left(10)
            .margin_right(45)
            .y_label_area_size(0)
            .right_y_label_area_size(60)
            .build_cartesian_2d(0.0..1.0, f64::from(lo)..f64::from(hi))
            .map_err(&e)?
            .set_secondary_coord(0.0..1.0, f64::from(lo)..f64::from(hi));
        bar.configure_secondary_axes()
            .label_style((FONT, 12))
            .y_labels(6)
            .draw()
            .map_err(&e)?;
        let (px_range, py_range) = bar.plotting_area().get_pixel_range();
        let ph = py_range.len().max(1) as f32;
        for py in py_range.clone() {
            let t = 1.0 - (((py - py_range.start) as f32) + 0.5) / ph;
            let colour = cell_colour(lo + t * (hi - lo), scale);
            for px in px_range.clone() {
                root.draw_pixel((px, py), &colour).map_err(&e)?;
            }
        }
        Ok(())
    })
}

/// One rendered plot.
pub(crate) struct Rendered {
    /// File name.
    pub file: &'static str,
    /// What it shows, for the Markdown.
    pub caption: String,
    /// The PNG.
    pub png: Vec<u8>,
}

/// Every plot of an evaluation.
pub(crate) fn render_all(
    eval: &Evaluation,
    report: &EvalReport,
) -> Result<Vec<Rendered>, EvalError> {
    let mut out = vec![
        Rendered {
            file: HAZARD_PLOT,
            caption: "Hazard-detection precision, recall and F1 and traversability MSE per 1 m \
                      distance band (cf. paper Fig. 9); gaps: no cell, no predicted or no present \
                      hazard in the band."
                .to_string(),
            png: hazard_vs_distance_png(report)?,
        },
        Rendered {
            file: ELEVATION_OBSERVED_PLOT,
            caption: "Elevation MAE per 1 m distance band on observed and on unobserved cells \
                      (cf. paper Fig. 10)."
                .to_string(),
            png: elevation_observed_png(report)?,
        },
    ];
    let first = eval
        .config()
        .sources
        .first()
        .and_then(|s| eval.error_maps(s))
        .map(|(t, _)| (t.rows, t.cols));
    let (rows, cols) = first.unwrap_or((0, 0));
    if rows * cols == 0 {
        // No sample yet: no grid to draw.
        return Ok(out);
    }
    let res = eval.resolution_m().unwrap_or(1.0);
    for (file, what, unit, traversability) in [
        (
            TRAVERSABILITY_ERROR_MAP,
            "traversability squared error",
            "MSE",
            true,
        ),
        (
            ELEVATION_ERROR_MAP,
            "elevation absolute error",
            "MAE [m]",
            false,
        ),
    ] {
        let pick = |m: (&CellErrorMap, &CellErrorMap)| {
            if traversability {
                m.0.mean_map()
            } else {
                m.1.mean_map()
            }
        };
        let maps: Vec<(&str, Vec<f32>)> = eval
            .config()
            .sources
            .iter()
            .filter_map(|s| eval.error_maps(s).map(|m| (s.as_str(), pick(m))))
            .collect();
        let scale = error_scale(&maps.iter().map(|m| m.1.clone()).collect::<Vec<_>>());
        let title = format!("Per-cell mean {what} against {}", report.reference);
        let png = error_maps_png(
            file,
            &ErrorMapFigure {
                title: &title,
                unit,
                maps: &maps,
                rows,
                cols,
                resolution_m: res,
                scale,
            },
        )?;
        let caption = format!(
            "Per-cell mean {what} over all samples (cf. paper Fig. 8); vehicle at the centre \
             (triangle), front up. Colour scale {:.4} – {:.4} ({unit}; the 99th percentile of all \
             cell means, larger values in the top colour); grey: never scored.",
            scale.0, scale.1
        );
        out.push(Rendered { file, caption, png });
    }
    Ok(out)
}
