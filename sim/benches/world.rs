//! World benchmarks: ray casting (camera-like, shadow and LiDAR-like bundles), tile generation,
//! truth maps and the shared risk computation, per ecoregion.
//!
//! Run with `cargo bench -p rr-sim --bench world`; prints a markdown table. `RR_BENCH_QUICK=1`
//! runs smaller bundles for a smoke run. Single-threaded, timed by the thread's on-CPU time
//! (Linux schedstat; wall-clock elsewhere): every number is one core's work even on a shared
//! machine.

use std::hint::black_box;
use std::time::Instant;

use gridmap::risk::{self, RiskConfig};
use gridmap::{GridGeometry, MapFrame, PlanarPose};
use nalgebra::{Point2, Point3, Vector3};
use sim::world::{Ecoregion, RouteKind, World, WorldId};
use sim::{Ray, Scene};

/// Pinhole rays of four 90°-wide cameras at yaw 0/90/180/270° from `eye`, pitched 10° down.
fn camera_rays(eye: Point3<f64>, w: usize, h: usize) -> Vec<Ray> {
    let f = (w as f64 / 2.0) / (45f64.to_radians()).tan();
    let pitch = -10f64.to_radians();
    let mut rays = Vec::with_capacity(4 * w * h);
    for cam in 0..4 {
        let yaw = cam as f64 * std::f64::consts::FRAC_PI_2;
        let (sy, cy) = yaw.sin_cos();
        let (sp, cp) = pitch.sin_cos();
        for v in 0..h {
            for u in 0..w {
                // Camera frame: x forward, y left, z up.
                let (x, y, z) = (
                    f,
                    w as f64 / 2.0 - u as f64 - 0.5,
                    h as f64 / 2.0 - v as f64 - 0.5,
                );
                let (x, z) = (cp * x - sp * z, sp * x + cp * z);
                let d = Vector3::new(cy * x - sy * y, sy * x + cy * y, z);
                rays.push(Ray::new(eye, d));
            }
        }
    }
    rays
}

/// A 32-beam spinning LiDAR: beams from −25° to +15°, `steps` azimuths.
fn lidar_rays(eye: Point3<f64>, steps: usize) -> Vec<Ray> {
    let mut rays = Vec::with_capacity(32 * steps);
    for a in 0..steps {
        let az = a as f64 / steps as f64 * std::f64::consts::TAU;
        for b in 0..32 {
            let el = (-25.0 + 40.0 * b as f64 / 31.0f64).to_radians();
            rays.push(Ray::new(
                eye,
                Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()),
            ));
        }
    }
    rays
}

/// On-CPU nanoseconds of this thread (Linux schedstat), so rates are per core even when other
/// processes share the machine; `None` elsewhere.
fn cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

/// Seconds of this thread's CPU time (wall-clock where unavailable) spent in `f`.
fn cpu_seconds(f: impl FnOnce()) -> f64 {
    let (c0, w0) = (cpu_ns(), Instant::now());
    f();
    match (c0, cpu_ns()) {
        (Some(a), Some(b)) => (b - a) as f64 * 1e-9,
        _ => w0.elapsed().as_secs_f64(),
    }
}

fn rays_per_s(world: &World, rays: &[Ray], t_max: f64, reps: usize) -> (f64, f64) {
    let mut hits = 0usize;
    for r in rays {
        hits += usize::from(world.cast(r, 1e-3, t_max).is_some());
    }
    let s = cpu_seconds(|| {
        for _ in 0..reps {
            for r in rays {
                black_box(world.cast(r, 1e-3, t_max));
            }
        }
    });
    (
        (rays.len() * reps) as f64 / s,
        hits as f64 / rays.len() as f64,
    )
}

fn main() {
    let quick = std::env::var_os("RR_BENCH_QUICK").is_some();
    let (w, h, lidar_steps, reps) = if quick {
        (88, 64, 450, 1)
    } else {
        (176, 128, 1800, 3)
    };
    println!("| benchmark | value | unit | notes |");
    println!("|---|---|---|---|");
    for eco in Ecoregion::ALL {
        let world = World::new(WorldId::new(eco, 7));
        // Start on a trail, as the drives do.
        let (p, yaw) = world.nearest_trail_point(Point2::new(300.0, 200.0), 0.0);
        let ground = world.true_ground_height(p.x, p.y);
        let mut n = 0;
        let gen_ms = cpu_seconds(|| n = world.prefetch(p, 200.0)) * 1e3 / n as f64;
        println!(
            "| {eco} tile generation | {gen_ms:.2} | ms/tile | {n} tiles of 64 m, 0.5 m grid, objects of 9 tiles each |"
        );
        let eye = Point3::new(p.x, p.y, ground + 2.0);
        let cams = camera_rays(eye, w, h);
        let (rate, frac) = rays_per_s(&world, &cams, 200.0, reps);
        println!(
            "| {eco} cast, camera rays | {:.2} | M rays/s | 4 x {w}x{h}, 2 m high, yaw {yaw:.2}; {:.0} % hit |",
            rate / 1e6,
            frac * 100.0
        );
        let sun = world.sun_direction();
        let shadow: Vec<Ray> = cams
            .iter()
            .filter_map(|r| world.cast(r, 1e-3, 200.0))
            .map(|hit| Ray::new(hit.point + hit.normal * 1e-3, sun))
            .collect();
        let (rate, frac) = rays_per_s(&world, &shadow, 200.0, reps);
        println!(
            "| {eco} cast, shadow rays | {:.2} | M rays/s | towards the sun from camera hits; {:.0} % shadowed |",
            rate / 1e6,
            frac * 100.0
        );
        let lid = lidar_rays(Point3::new(p.x, p.y, ground + 2.2), lidar_steps);
        let (rate, frac) = rays_per_s(&world, &lid, 200.0, reps);
        println!(
            "| {eco} cast, LiDAR rays | {:.2} | M rays/s | 32 beams x {lidar_steps}, 200 m; {:.0} % return |",
            rate / 1e6,
            frac * 100.0
        );
        let geom = GridGeometry::square(
            100.0,
            0.2,
            PlanarPose::new(p.x, p.y, ground, 0.0),
            MapFrame::YawFixed,
        )
        .unwrap_or_else(|e| panic!("bench geometry: {e}"));
        world
            .truth_map(&geom)
            .unwrap_or_else(|e| panic!("truth map: {e}"));
        let start = Instant::now();
        let map = world
            .truth_map(&geom)
            .unwrap_or_else(|e| panic!("truth map: {e}"));
        let truth_ms = start.elapsed().as_secs_f64() * 1e3;
        println!(
            "| {eco} truth map 500x500 | {truth_ms:.1} | ms | 100 m at 0.2 m, elevation + class + risk |"
        );
        let elev = map
            .layer("elevation")
            .unwrap_or_else(|e| panic!("{e}"))
            .to_vec();
        let iters = if quick { 2 } else { 10 };
        // Wall clock: the risk runs on rayon's pool, where the calling thread's CPU time would
        // only count its waiting.
        let started = Instant::now();
        let risk_ms = {
            for _ in 0..iters {
                black_box(
                    risk::compute(&elev, 500, 500, 0.2, None, None, &RiskConfig::default())
                        .unwrap_or_else(|e| panic!("risk: {e}")),
                );
            }
            started.elapsed().as_secs_f64()
        } * 1e3
            / iters as f64;
        println!(
            "| {eco} gridmap::risk 500x500 | {risk_ms:.1} | ms | every risk layer + CVaR wheel risk, wall clock on all cores |"
        );
        let mut route = Vec::new();
        let route_ms = cpu_seconds(|| {
            route = world
                .route(RouteKind::CrossCountry, p, yaw, 300.0)
                .unwrap_or_else(|e| panic!("route: {e}"));
        }) * 1e3;
        println!(
            "| {eco} cross-country route 300 m | {route_ms:.0} | ms | {} points |",
            route.len()
        );
    }
}
