//! Top-down PNG renderings of a world region: shaded relief coloured by truth class, canopies
//! tinted, a route drawn on top.

use std::io::BufWriter;
use std::path::Path;

use gridmap::{GridGeometry, MapFrame, PlanarPose};
use nalgebra::{Point2, Vector3};

use super::tile::Kind;
use super::{World, WorldError};
use crate::scene::{Scene, SemanticClass};

/// Largest image edge, pixels.
const MAX_PIXELS: usize = 8192;

fn srgb(v: f32) -> u8 {
    (v.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8
}

/// Writes a north-up PNG of the `size_m` x `size_m` region around `center` at `resolution`
/// metres per pixel: truth classes on shaded relief, tree canopies tinted, and `route` as a red
/// line with its start in blue.
pub fn render_top_down(
    world: &World,
    center: Point2<f64>,
    size_m: f64,
    resolution: f64,
    route: &[Point2<f64>],
    path: &Path,
) -> Result<(), WorldError> {
    if !(size_m.is_finite() && resolution.is_finite() && size_m > 0.0 && resolution > 0.0) {
        return Err(WorldError::InvalidArgument(format!(
            "top-down view of {size_m} m at {resolution} m/px: both must be positive"
        )));
    }
    let n = (size_m / resolution).round() as usize;
    if n == 0 || n > MAX_PIXELS {
        return Err(WorldError::InvalidArgument(format!(
            "top-down view of {n} x {n} pixels: it must be 1 to {MAX_PIXELS} pixels wide"
        )));
    }
    let geom = GridGeometry::new(
        n,
        n,
        resolution,
        PlanarPose::new(center.x, center.y, 0.0, 0.0),
        MapFrame::YawFixed,
    )?;
    let (elev, class) = world.sample_truth(&geom);
    let sun = world.sun_direction();
    let mut rgb = vec![0u8; n * n * 3];
    for r in 0..n {
        for c in 0..n {
            let i = r * n + c;
            let h = |rr: usize, cc: usize| elev[rr.min(n - 1) * n + cc.min(n - 1)];
            let (cl, cr) = (c.saturating_sub(1), (c + 1).min(n - 1));
            let (rd, ru) = (r.saturating_sub(1), (r + 1).min(n - 1));
            let hx = (h(r, cr) - h(r, cl)) / ((cr - cl).max(1) as f64 * resolution);
            let hy = (h(ru, c) - h(rd, c)) / ((ru - rd).max(1) as f64 * resolution);
            let normal = Vector3::new(-hx, -hy, 1.0).normalize();
            let shade = (0.45 + 0.75 * normal.dot(&sun).max(0.0)) as f32;
            let cls = SemanticClass::from_label(class[i]).unwrap_or(SemanticClass::Ground);
            let (mut col, _, _) = world.palette(cls);
            if matches!(cls, SemanticClass::TreeTrunk | SemanticClass::Log) {
                col = [0.06, 0.04, 0.03];
            }
            let p = geom.cell_center_world(r, c);
            let tile = world.tile_at(p.x, p.y);
            let under_canopy = tile.objects_near(p.x, p.y).any(|o| {
                o.kind == Kind::Canopy && o.column_class(p.x, p.y, f64::NEG_INFINITY).is_none() && {
                    let dx = p.x - 0.5 * (o.min[0] + o.max[0]);
                    let dy = p.y - 0.5 * (o.min[1] + o.max[1]);
                    let rad = 0.5 * (o.max[0] - o.min[0]);
                    dx * dx + dy * dy <= rad * rad
                }
            });
            if under_canopy {
                let leaf = world.palette(SemanticClass::Canopy).0;
                for k in 0..3 {
                    col[k] = 0.45 * col[k] + 0.55 * leaf[k];
                }
            }
            // Image row 0 is the map's top (north-up).
            let o = ((n - 1 - r) * n + c) * 3;
            for k in 0..3 {
                rgb[o + k] = srgb(col[k] * shade * 1.3);
            }
        }
    }
    let mut dot = |p: Point2<f64>, color: [u8; 3], radius: isize| {
        let Some((r, c)) = geom.world_to_cell(p) else {
            return;
        };
        for dr in -radius..=radius {
            for dc in -radius..=radius {
                let (rr, cc) = (r as isize + dr, c as isize + dc);
                if rr >= 0 && cc >= 0 && (rr as usize) < n && (cc as usize) < n {
                    let o = ((n - 1 - rr as usize) * n + cc as usize) * 3;
                    rgb[o..o + 3].copy_from_slice(&color);
                }
            }
        }
    };
    for w in route.windows(2) {
        let steps = ((w[1] - w[0]).norm() / (0.5 * resolution)).ceil().max(1.0) as usize;
        for k in 0..=steps {
            dot(
                w[0] + (w[1] - w[0]) * (k as f64 / steps as f64),
                [230, 30, 30],
                1,
            );
        }
    }
    if let Some(&s) = route.first() {
        dot(s, [30, 60, 230], 3);
    }
    let name = path.display().to_string();
    let err = |reason: String| WorldError::Image {
        path: name.clone(),
        reason,
    };
    let file = std::fs::File::create(path).map_err(|e| err(e.to_string()))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), n as u32, n as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header().map_err(|e| err(e.to_string()))?;
    writer
        .write_image_data(&rgb)
        .map_err(|e| err(e.to_string()))?;
    writer.finish().map_err(|e| err(e.to_string()))?;
    Ok(())
}
