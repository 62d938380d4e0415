//! PNGs of one simulated instant, so a person can judge realism at a glance: the four camera
//! views, their semantic labels and a top-down view of the three LiDAR sweeps.

use std::io::BufWriter;
use std::path::{Path, PathBuf};

use nalgebra::Point3;

use crate::camera::{CameraRenderer, RenderConfig};
use crate::lidar::{LidarRig, SweepTime};
use crate::record::{Drive, EPOCH_NS, SimError, scene_with_follower};
use crate::scene::SemanticClass;
use crate::world::WorldError;

fn write_rgb(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), SimError> {
    let image_err = |reason: String| {
        SimError::World(WorldError::Image {
            path: path.display().to_string(),
            reason,
        })
    };
    let file = std::fs::File::create(path).map_err(|e| image_err(e.to_string()))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(|e| image_err(e.to_string()))?;
    w.write_image_data(rgb)
        .map_err(|e| image_err(e.to_string()))?;
    w.finish().map_err(|e| image_err(e.to_string()))
}

/// Display colour of a semantic class.
pub fn class_color(class: SemanticClass) -> [u8; 3] {
    match class {
        SemanticClass::Sky => [135, 190, 235],
        SemanticClass::Ground => [150, 110, 70],
        SemanticClass::Trail => [210, 180, 120],
        SemanticClass::Grass => [170, 200, 90],
        SemanticClass::TallGrass => [110, 160, 40],
        SemanticClass::Bush => [60, 130, 60],
        SemanticClass::Rock => [130, 130, 130],
        SemanticClass::TreeTrunk => [110, 60, 30],
        SemanticClass::Canopy => [20, 90, 30],
        SemanticClass::Cactus => [40, 180, 140],
        SemanticClass::Log => [160, 80, 40],
        SemanticClass::Cliff => [190, 90, 80],
        SemanticClass::Vehicle => [230, 40, 200],
        SemanticClass::Dust => [240, 240, 200],
    }
}

/// Renders the drive's instant `at_s` (seconds after the start) into `out_dir`: one RGB and one
/// semantic PNG per camera, a mosaic of the four views (`cameras.png`) and `lidar_top_down.png`
/// (the three sweeps starting at `at_s`, 80 m x 80 m around the vehicle, coloured by height).
pub fn write_gallery(drive: &Drive, at_s: f64, out_dir: &Path) -> Result<Vec<PathBuf>, SimError> {
    if !(at_s.is_finite() && at_s >= 0.0 && at_s <= drive.duration_s) {
        return Err(SimError::InvalidConfig(format!(
            "gallery time {at_s} s must lie within the {} s drive",
            drive.duration_s
        )));
    }
    std::fs::create_dir_all(out_dir).map_err(|e| {
        SimError::World(WorldError::Image {
            path: out_dir.display().to_string(),
            reason: e.to_string(),
        })
    })?;
    let (world, trajectory) = drive.plan()?;
    let sample = trajectory.at(at_s);
    let stamp = EPOCH_NS + (at_s * 1e9) as u64;
    let c = &drive.config;
    let render = RenderConfig {
        seed: drive.world.seed ^ 0xCA3E_8A00,
        ..c.render
    };
    let mut renderer = CameraRenderer::new(c.cameras.build(), render);
    let scene = scene_with_follower(&world, &trajectory, c.follower_lag_s, at_s);
    let frames = renderer.render(&scene, &sample.truth, 0, stamp);
    let mut written = Vec::new();
    let (w, h) = (c.cameras.width, c.cameras.height);
    let mut mosaic = vec![0u8; (w as usize * 4) * h as usize * 3];
    for (k, frame) in frames.iter().enumerate() {
        let rgb_path = out_dir.join(format!("{}.png", frame.camera));
        write_rgb(&rgb_path, frame.width, frame.height, &frame.rgb)?;
        written.push(rgb_path);
        let labels: Vec<u8> = frame
            .labels
            .iter()
            .flat_map(|&l| class_color(SemanticClass::from_label(l).unwrap_or(SemanticClass::Sky)))
            .collect();
        let sem_path = out_dir.join(format!("{}_semantic.png", frame.camera));
        write_rgb(&sem_path, frame.width, frame.height, &labels)?;
        written.push(sem_path);
        for y in 0..h as usize {
            let src = &frame.rgb[y * w as usize * 3..(y + 1) * w as usize * 3];
            let dst = (y * w as usize * 4 + k * w as usize) * 3;
            mosaic[dst..dst + src.len()].copy_from_slice(src);
        }
    }
    let mosaic_path = out_dir.join("cameras.png");
    write_rgb(&mosaic_path, w * 4, h, &mosaic)?;
    written.push(mosaic_path);

    // LiDAR top-down in the base frame: 0.1 m pixels over 80 m, height coloured, dust and body
    // returns in their own colours so the filtering work X-Racer faces is visible.
    let lidars = LidarRig::with_model(c.lidar.clone(), drive.world.seed ^ 0x11DA_8000);
    let pose_at = |t: f64| trajectory.truth_at(t);
    let scans = lidars.scan(
        &scene,
        &pose_at,
        SweepTime {
            start_s: at_s,
            stamp_ns: stamp,
            index: 0,
        },
    );
    let (n, res) = (800usize, 0.1);
    let mut img = vec![16u8; n * n * 3];
    for (lidar, scan) in lidars.lidars.iter().zip(&scans) {
        for p in &scan.points {
            let local = Point3::new(
                p.position[0] as f64,
                p.position[1] as f64,
                p.position[2] as f64,
            );
            let b = lidar.extrinsics * local;
            let (col, row) = (b.x / res + n as f64 / 2.0, n as f64 / 2.0 - b.y / res);
            if !(col >= 0.0 && row >= 0.0 && col < n as f64 && row < n as f64) {
                continue;
            }
            let color = match p.class {
                SemanticClass::Dust => [250, 250, 120],
                SemanticClass::Vehicle => [240, 60, 220],
                _ => gridmap::image::Colormap::Terrain.rgb(((b.z + 3.0) / 8.0) as f32),
            };
            let i = (row as usize * n + col as usize) * 3;
            img[i..i + 3].copy_from_slice(&color);
        }
    }
    let lidar_path = out_dir.join("lidar_top_down.png");
    write_rgb(&lidar_path, n as u32, n as u32, &img)?;
    written.push(lidar_path);
    Ok(written)
}
