//! Sensor benchmarks on an analytic scene (ground plane plus a few hundred spheres and vertical
//! cylinders behind a uniform 2-D grid): camera and LiDAR rays per second, frame render times at
//! the `cpu` and `paper` presets, and JPEG/PNG encode times. Prints a markdown table.
//!
//! `RR_BENCH_QUICK=1` runs each measurement once (a smoke run for CI).

use std::time::Instant;

use nalgebra::{Isometry3, Point3, Vector3};
use sim::camera::{CameraRenderer, CameraRig, RenderConfig, render_camera};
use sim::lidar::{LidarRig, SweepTime};
use sim::scene::{Hit, Material, Plane, Ray, Scene, SemanticClass, Sphere, VerticalCylinder};

/// Half the side of the square area holding the objects, metres.
const HALF: f64 = 100.0;
/// Grid cell side, metres.
const CELL: f64 = 5.0;
/// Objects are no taller than this, so rays above it skip the grid.
const TOP: f64 = 8.0;

#[derive(Clone, Copy)]
enum Shape {
    Sphere(Sphere),
    Cylinder(VerticalCylinder),
}

/// A plane plus objects binned by their footprint into a uniform grid, walked with a 2-D DDA.
struct BenchScene {
    ground: Plane,
    ground_material: Material,
    objects: Vec<(Shape, Material)>,
    cells: Vec<Vec<u32>>,
    n: usize,
}

fn material(class: SemanticClass, albedo: [f32; 3], reflectivity: f32) -> Material {
    Material {
        class,
        albedo,
        reflectivity,
        texture: 0.0,
    }
}

impl BenchScene {
    fn new(spheres: usize, cylinders: usize) -> Self {
        // A small LCG: the bench needs a fixed layout, not statistical quality.
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let mut next = move || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut objects = Vec::new();
        for _ in 0..spheres {
            let (x, y) = ((next() * 2.0 - 1.0) * HALF, (next() * 2.0 - 1.0) * HALF);
            let r = 0.3 + next() * 1.2;
            objects.push((
                Shape::Sphere(Sphere {
                    center: Point3::new(x, y, r * 0.6),
                    radius: r,
                }),
                material(SemanticClass::Bush, [0.12, 0.25, 0.08], 0.3),
            ));
        }
        for _ in 0..cylinders {
            let (x, y) = ((next() * 2.0 - 1.0) * HALF, (next() * 2.0 - 1.0) * HALF);
            objects.push((
                Shape::Cylinder(VerticalCylinder {
                    base: Point3::new(x, y, 0.0),
                    radius: 0.15 + next() * 0.3,
                    height: 3.0 + next() * 4.0,
                }),
                material(SemanticClass::TreeTrunk, [0.25, 0.18, 0.1], 0.4),
            ));
        }
        let n = (2.0 * HALF / CELL) as usize;
        let mut cells = vec![Vec::new(); n * n];
        for (i, (shape, _)) in objects.iter().enumerate() {
            let (cx, cy, r) = match shape {
                Shape::Sphere(s) => (s.center.x, s.center.y, s.radius),
                Shape::Cylinder(c) => (c.base.x, c.base.y, c.radius),
            };
            let lo = |v: f64| (((v - r + HALF) / CELL).floor().max(0.0) as usize).min(n - 1);
            let hi = |v: f64| (((v + r + HALF) / CELL).floor().max(0.0) as usize).min(n - 1);
            for gy in lo(cy)..=hi(cy) {
                for gx in lo(cx)..=hi(cx) {
                    cells[gy * n + gx].push(i as u32);
                }
            }
        }
        Self {
            ground: Plane {
                normal: Vector3::z(),
                offset: 0.0,
            },
            ground_material: material(SemanticClass::Ground, [0.35, 0.3, 0.22], 0.3),
            objects,
            cells,
            n,
        }
    }

    fn objects_hit(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<(f64, Vector3<f64>, usize)> {
        let (o, d) = (ray.origin, ray.dir.into_inner());
        // Clip to the slab of heights the objects occupy.
        let (mut t0, mut t1) = (t_min, t_max);
        if d.z.abs() < 1e-12 {
            if o.z > TOP || o.z < 0.0 {
                return None;
            }
        } else {
            let (a, b) = ((0.0 - o.z) / d.z, (TOP - o.z) / d.z);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        // Clip to the grid square.
        for (oc, dc) in [(o.x, d.x), (o.y, d.y)] {
            if dc.abs() < 1e-12 {
                if oc.abs() >= HALF {
                    return None;
                }
            } else {
                let (a, b) = ((-HALF - oc) / dc, (HALF - oc) / dc);
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
        }
        if t0 > t1 {
            return None;
        }
        let p = ray.at(t0);
        let n = self.n as i64;
        let cell_of = |v: f64| (((v + HALF) / CELL).floor() as i64).clamp(0, n - 1);
        let (mut gx, mut gy) = (cell_of(p.x), cell_of(p.y));
        let step = |dc: f64| if dc > 0.0 { 1 } else { -1 };
        let (sx, sy) = (step(d.x), step(d.y));
        let next_t = |g: i64, s: i64, oc: f64, dc: f64| {
            if dc.abs() < 1e-12 {
                f64::INFINITY
            } else {
                let edge = -HALF + (g + i64::from(s > 0)) as f64 * CELL;
                (edge - oc) / dc
            }
        };
        let (mut tx, mut ty) = (next_t(gx, sx, o.x, d.x), next_t(gy, sy, o.y, d.y));
        let (dtx, dty) = (CELL / d.x.abs().max(1e-12), CELL / d.y.abs().max(1e-12));
        let mut best: Option<(f64, Vector3<f64>, usize)> = None;
        loop {
            let limit = best.map_or(t_max, |b| b.0);
            for &i in &self.cells[(gy * n + gx) as usize] {
                let i = i as usize;
                let lim = best.map_or(limit, |b| b.0);
                let found = match &self.objects[i].0 {
                    Shape::Sphere(s) => s.intersect(ray, t_min, lim),
                    Shape::Cylinder(c) => c.intersect(ray, t_min, lim),
                };
                if let Some((t, nrm)) = found {
                    best = Some((t, nrm, i));
                }
            }
            let exit = tx.min(ty);
            if best.is_some_and(|b| b.0 <= exit) || exit > t1 {
                return best;
            }
            if tx < ty {
                gx += sx;
                tx += dtx;
            } else {
                gy += sy;
                ty += dty;
            }
            if gx < 0 || gy < 0 || gx >= n || gy >= n {
                return best;
            }
        }
    }
}

impl Scene for BenchScene {
    fn cast(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit> {
        let ground = self.ground.intersect(ray, t_min, t_max);
        let limit = ground.map_or(t_max, |g| g.0);
        let (t, normal, material) = match self.objects_hit(ray, t_min, limit) {
            Some((t, n, i)) => (t, n, self.objects[i].1),
            None => {
                let (t, n) = ground?;
                (t, n, self.ground_material)
            }
        };
        Some(Hit {
            t,
            point: ray.at(t),
            normal,
            material,
        })
    }

    fn sun_direction(&self) -> Vector3<f64> {
        Vector3::new(-0.4, 0.3, 0.75).normalize()
    }

    fn sky_radiance(&self, dir: &Vector3<f64>) -> [f32; 3] {
        let up = dir.z.max(0.0) as f32;
        [0.55 - 0.25 * up, 0.65 - 0.15 * up, 0.85]
    }
}

/// Median wall time of `runs` calls, seconds.
fn time<T>(runs: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut times = Vec::with_capacity(runs);
    let mut last = None;
    for _ in 0..runs.max(1) {
        let start = Instant::now();
        last = Some(std::hint::black_box(f()));
        times.push(start.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let Some(out) = last else {
        unreachable!("at least one run");
    };
    (times[times.len() / 2], out)
}

fn main() {
    let quick = std::env::var("RR_BENCH_QUICK").is_ok_and(|v| v == "1");
    let runs = if quick { 1 } else { 5 };
    let scene = BenchScene::new(300, 200);
    let pose = Isometry3::new(Vector3::new(-20.0, 3.0, 0.0), Vector3::new(0.0, 0.0, 0.3));
    let config = RenderConfig::default();
    let threads = rayon::current_num_threads();
    let mut rows: Vec<(String, String, &str, String)> = Vec::new();

    let (cpu_s, _) = time(runs, || {
        CameraRenderer::new(CameraRig::cpu(), config).render(&scene, &pose, 0, 0)
    });
    let (paper_s, frames) = time(runs, || {
        CameraRenderer::new(CameraRig::paper(), config).render(&scene, &pose, 0, 0)
    });
    let paper_rays = 4.0 * 512.0 * 384.0;
    let no_shadow = RenderConfig {
        shadows: false,
        ..config
    };
    let front = CameraRig::paper().cameras[1].clone();
    let (primary_s, _) = time(runs, || {
        render_camera(&front, &scene, &pose, &no_shadow, 0, 0, None)
    });
    rows.push((
        "camera rays/s (paper rig, shading + shadow rays)".into(),
        format!("{:.0}", paper_rays / paper_s),
        "rays/s",
        format!("primary rays per second of whole-frame time, {threads} threads"),
    ));
    rows.push((
        "camera rays/s (front camera, no shadows)".into(),
        format!("{:.0}", 512.0 * 384.0 / primary_s),
        "rays/s",
        "primary rays only, includes exposure, noise and label passes".into(),
    ));
    rows.push((
        "frame render, cpu preset (4 x 176x128)".into(),
        format!("{:.1}", cpu_s * 1e3),
        "ms",
        "all four cameras, shadows on".into(),
    ));
    rows.push((
        "frame render, paper preset (4 x 512x384)".into(),
        format!("{:.1}", paper_s * 1e3),
        "ms",
        "all four cameras, shadows on".into(),
    ));

    let frame = &frames[1];
    let (jpeg_s, jpeg) = time(runs * 4, || frame.to_jpeg(85));
    let jpeg_bytes = jpeg.map_or(0, |j| j.data.len());
    rows.push((
        "JPEG encode 512x384 q85".into(),
        format!("{:.2}", jpeg_s * 1e3),
        "ms",
        format!("{:.1} KiB per image", jpeg_bytes as f64 / 1024.0),
    ));
    let (png_s, png) = time(runs * 4, || frame.labels_png());
    let png_bytes = png.map_or(0, |p| p.data.len());
    rows.push((
        "PNG label encode 512x384".into(),
        format!("{:.2}", png_s * 1e3),
        "ms",
        format!("{:.1} KiB per image", png_bytes as f64 / 1024.0),
    ));

    let moving = |t: f64| {
        Isometry3::new(
            Vector3::new(-20.0 + 10.0 * t, 3.0, 0.0),
            Vector3::new(0.0, 0.0, 0.3),
        )
    };
    let sweep = SweepTime {
        start_s: 0.0,
        stamp_ns: 0,
        index: 0,
    };
    for (name, rig) in [("paper", LidarRig::paper(1)), ("cpu", LidarRig::cpu(1))] {
        let (s, scans) = time(runs, || rig.scan(&scene, &moving, sweep));
        let m = &rig.lidars[0].model;
        let rays = (rig.lidars.len() * m.columns() * m.elevation_deg.len()) as f64;
        let points: usize = scans.iter().map(|s| s.points.len()).sum();
        rows.push((
            format!("LiDAR rays/s ({name}, 3 x VLP-32C)"),
            format!("{:.0}", rays / s),
            "rays/s",
            format!("{rays:.0} beams, {points} returns per sweep, {threads} threads"),
        ));
        rows.push((
            format!("LiDAR sweep, {name} preset (3 LiDARs)"),
            format!("{:.1}", s * 1e3),
            "ms",
            format!("{:.2}° azimuth step, 10 Hz", m.azimuth_step_deg),
        ));
    }

    println!("| benchmark | value | unit | notes |");
    println!("|---|---|---|---|");
    for (b, v, u, n) in rows {
        println!("| {b} | {v} | {u} | {n} |");
    }
}
