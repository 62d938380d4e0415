//! The ego vehicle: a side-by-side (the paper's Polaris RZR class) that follows a route with a
//! pure-pursuit path follower, with roll and pitch from the terrain under its wheels and an
//! odometry estimate that is locally smooth but drifts slowly, as LiDAR-inertial odometry does.
//!
//! Two poses are kept per instant: the true pose in the world frame (what sensors are rendered
//! from) and the odometry pose in the `odom` frame (what the vehicle believes; maps and labels are
//! built in it, paper Section III-A "locally consistent odometry frame").

use gridmap::pose::wrap_angle;

use crate::random::SplitMix;
use nalgebra::{Isometry3, Point2, Translation3, UnitQuaternion, Vector3};

/// Geometry and limits of the vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleConfig {
    /// Distance between front and rear axles, metres.
    pub wheelbase: f64,
    /// Distance between left and right wheels, metres.
    pub track: f64,
    /// Slowest cruising speed, m/s.
    pub min_speed: f64,
    /// Fastest cruising speed, m/s.
    pub max_speed: f64,
    /// Longitudinal acceleration limit, m/s².
    pub max_accel: f64,
    /// Lateral acceleration the speed planner allows in turns, m/s².
    pub max_lateral_accel: f64,
    /// Steering angle limit, radians.
    pub max_steer: f64,
    /// Pure-pursuit look-ahead: `base + gain * speed`, metres.
    pub lookahead_base: f64,
    /// Pure-pursuit look-ahead speed gain, seconds.
    pub lookahead_gain: f64,
}

impl Default for VehicleConfig {
    fn default() -> Self {
        Self {
            wheelbase: 2.6,
            track: 1.6,
            min_speed: 3.0,
            max_speed: 15.0,
            max_accel: 2.0,
            max_lateral_accel: 3.0,
            max_steer: 32f64.to_radians(),
            lookahead_base: 4.0,
            lookahead_gain: 0.8,
        }
    }
}

/// How the odometry estimate drifts from the truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryNoise {
    /// Relative error of the travelled distance (scale error), e.g. 0.005 = 0.5 %.
    pub scale_error: f64,
    /// Constant yaw-rate bias, rad/s.
    pub yaw_rate_bias: f64,
    /// Standard deviation of the yaw-rate bias random walk, rad/s per √s.
    pub yaw_rate_walk: f64,
    /// Vertical drift rate, m per metre travelled.
    pub z_drift_per_m: f64,
    /// Seed of the random walk.
    pub seed: u64,
}

impl Default for OdometryNoise {
    fn default() -> Self {
        Self {
            scale_error: 0.004,
            yaw_rate_bias: 0.05f64.to_radians(),
            yaw_rate_walk: 0.01f64.to_radians(),
            z_drift_per_m: 0.001,
            seed: 1,
        }
    }
}

/// One instant of the drive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleSample {
    /// Simulation time, seconds since the start of the drive.
    pub t: f64,
    /// True pose of the base frame in the world frame.
    pub truth: Isometry3<f64>,
    /// Estimated pose of the base frame in the odometry frame.
    pub odom: Isometry3<f64>,
    /// Forward speed, m/s.
    pub speed: f64,
    /// Yaw rate, rad/s.
    pub yaw_rate: f64,
    /// Path length driven so far (true), metres.
    pub distance: f64,
}

/// Errors from planning a drive.
#[derive(Debug, thiserror::Error)]
pub enum VehicleError {
    /// The route has fewer than two distinct points.
    #[error("a route needs at least two distinct points, got {0}")]
    RouteTooShort(usize),
    /// A configuration value is out of range.
    #[error("invalid vehicle configuration: {0}")]
    InvalidConfig(String),
}

/// A route polyline with arc-length parametrisation.
#[derive(Debug, Clone)]
struct Path {
    points: Vec<Point2<f64>>,
    /// Cumulative arc length at each point.
    s: Vec<f64>,
}

impl Path {
    fn new(route: &[Point2<f64>]) -> Result<Self, VehicleError> {
        let mut points: Vec<Point2<f64>> = Vec::with_capacity(route.len());
        for p in route {
            if !(p.x.is_finite() && p.y.is_finite()) {
                continue;
            }
            if points.last().is_none_or(|q| (p - q).norm() > 1e-6) {
                points.push(*p);
            }
        }
        if points.len() < 2 {
            return Err(VehicleError::RouteTooShort(points.len()));
        }
        let mut s = vec![0.0];
        for w in points.windows(2) {
            let last = s.last().copied().unwrap_or(0.0);
            s.push(last + (w[1] - w[0]).norm());
        }
        Ok(Self { points, s })
    }

    fn length(&self) -> f64 {
        self.s.last().copied().unwrap_or(0.0)
    }

    /// The point at arc length `s` (clamped to the path).
    fn at(&self, s: f64) -> Point2<f64> {
        let s = s.clamp(0.0, self.length());
        let i = match self.s.binary_search_by(|v| v.total_cmp(&s)) {
            Ok(i) => i.min(self.points.len() - 2),
            Err(i) => i.saturating_sub(1).min(self.points.len() - 2),
        };
        let seg = self.s[i + 1] - self.s[i];
        let f = if seg > 0.0 {
            (s - self.s[i]) / seg
        } else {
            0.0
        };
        self.points[i] + (self.points[i + 1] - self.points[i]) * f
    }

    /// Arc length of the closest point to `p`, searching forward from `from` only, so the
    /// follower never jumps back along a path that crosses itself.
    fn project_forward(&self, p: Point2<f64>, from: f64, window: f64) -> f64 {
        let mut best = (f64::INFINITY, from);
        let start = match self.s.binary_search_by(|v| v.total_cmp(&from)) {
            Ok(i) | Err(i) => i.saturating_sub(1),
        };
        for i in start..self.points.len() - 1 {
            if self.s[i] > from + window {
                break;
            }
            let (a, b) = (self.points[i], self.points[i + 1]);
            let ab = b - a;
            let len2 = ab.norm_squared();
            let f = if len2 > 0.0 {
                ((p - a).dot(&ab) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let d = (a + ab * f - p).norm_squared();
            let s = self.s[i] + f * len2.sqrt();
            if d < best.0 && s >= from - 1e-9 {
                best = (d, s);
            }
        }
        best.1
    }

    /// Unsigned curvature estimate at arc length `s` from three points `h` apart.
    fn curvature(&self, s: f64, h: f64) -> f64 {
        let (a, b, c) = (self.at(s - h), self.at(s), self.at(s + h));
        let (ab, bc, ca) = ((b - a).norm(), (c - b).norm(), (a - c).norm());
        let cross = (b - a).perp(&(c - b)).abs();
        if ab * bc * ca < 1e-9 {
            0.0
        } else {
            2.0 * cross / (ab * bc * ca)
        }
    }
}

/// Drives a route and records true and odometry poses at a fixed rate.
pub struct VehicleSim<'g> {
    config: VehicleConfig,
    noise: OdometryNoise,
    ground: &'g dyn Fn(f64, f64) -> f64,
    path: Path,
    rng: SplitMix,
    // True planar state.
    x: f64,
    y: f64,
    yaw: f64,
    speed: f64,
    s_progress: f64,
    distance: f64,
    t: f64,
    // Odometry state (integrated with errors).
    odom_x: f64,
    odom_y: f64,
    odom_yaw: f64,
    yaw_bias: f64,
    last_yaw_rate: f64,
    finished: bool,
}

impl<'g> VehicleSim<'g> {
    /// A vehicle at the start of `route`, heading along it, on the terrain `ground(x, y)`.
    pub fn new(
        config: VehicleConfig,
        noise: OdometryNoise,
        route: &[Point2<f64>],
        ground: &'g dyn Fn(f64, f64) -> f64,
    ) -> Result<Self, VehicleError> {
        if !(config.min_speed > 0.0 && config.max_speed >= config.min_speed) {
            return Err(VehicleError::InvalidConfig(format!(
                "speeds must satisfy 0 < min_speed ({}) <= max_speed ({})",
                config.min_speed, config.max_speed
            )));
        }
        let path = Path::new(route)?;
        let (p0, p1) = (path.at(0.0), path.at(1.0));
        let yaw = (p1.y - p0.y).atan2(p1.x - p0.x);
        Ok(Self {
            config,
            noise,
            ground,
            rng: SplitMix::new(noise.seed ^ 0x0D0_E7A7_E5EE_D5EE),
            x: p0.x,
            y: p0.y,
            yaw,
            speed: config.min_speed,
            s_progress: 0.0,
            distance: 0.0,
            t: 0.0,
            odom_x: 0.0,
            odom_y: 0.0,
            odom_yaw: 0.0,
            yaw_bias: noise.yaw_rate_bias,
            last_yaw_rate: 0.0,
            finished: false,
            path,
        })
    }

    /// Length of the route, metres.
    pub fn route_length(&self) -> f64 {
        self.path.length()
    }

    /// True once the vehicle reached the end of its route.
    pub fn finished(&self) -> bool {
        self.finished
    }

    fn target_speed(&self) -> f64 {
        let c = &self.config;
        // Every turn within braking distance caps the speed now: from a turn at distance d that
        // allows v_turn, the fastest speed that can still brake in time is sqrt(v_turn² + 2·a·d).
        let horizon = self.speed * self.speed / (2.0 * c.max_accel) + 10.0;
        let mut v_turn = c.max_speed;
        let mut d = 0.0;
        while d <= horizon {
            let kappa = self.path.curvature(self.s_progress + d, 3.0);
            if kappa > 1e-6 {
                let v = (c.max_lateral_accel / kappa).sqrt();
                v_turn = v_turn.min((v * v + 2.0 * c.max_accel * d).sqrt());
            }
            d += 2.0;
        }
        // Slow down over the last metres so the drive ends at the route's end.
        let remaining = self.path.length() - self.s_progress;
        let v_stop = (2.0 * c.max_accel * remaining.max(0.0)).sqrt();
        v_turn.min(c.max_speed).min(v_stop.max(c.min_speed))
    }

    /// Advances the simulation by `dt` seconds.
    pub fn step(&mut self, dt: f64) {
        if self.finished || dt <= 0.0 {
            return;
        }
        let c = self.config;
        // Pure pursuit towards a look-ahead point on the route.
        self.s_progress = self.path.project_forward(
            Point2::new(self.x, self.y),
            self.s_progress,
            20.0 + self.speed * dt * 4.0,
        );
        let look = c.lookahead_base + c.lookahead_gain * self.speed;
        let goal = self.path.at(self.s_progress + look);
        let (dx, dy) = (goal.x - self.x, goal.y - self.y);
        let alpha = dy.atan2(dx) - self.yaw;
        let ld = dx.hypot(dy).max(1e-3);
        let steer = (2.0 * c.wheelbase * alpha.sin() / ld)
            .atan()
            .clamp(-c.max_steer, c.max_steer);
        let v_target = self.target_speed();
        let dv = (v_target - self.speed).clamp(-c.max_accel * dt, c.max_accel * dt);
        self.speed = (self.speed + dv).max(0.0);
        let yaw_rate = self.speed * steer.tan() / c.wheelbase;
        // Kinematic bicycle model, midpoint integration.
        let mid_yaw = self.yaw + 0.5 * yaw_rate * dt;
        let ds = self.speed * dt;
        self.x += ds * mid_yaw.cos();
        self.y += ds * mid_yaw.sin();
        self.yaw = wrap_angle(self.yaw + yaw_rate * dt);
        self.distance += ds;
        self.t += dt;
        self.last_yaw_rate = yaw_rate;

        // Odometry integrates the same body motion with a scale error and a wandering yaw-rate
        // bias: locally smooth, globally drifting.
        self.yaw_bias += self.noise.yaw_rate_walk * dt.sqrt() * self.rng.normal();
        let odom_rate = yaw_rate + self.yaw_bias;
        let odom_mid = self.odom_yaw + 0.5 * odom_rate * dt;
        let ods = ds * (1.0 + self.noise.scale_error);
        self.odom_x += ods * odom_mid.cos();
        self.odom_y += ods * odom_mid.sin();
        self.odom_yaw = wrap_angle(self.odom_yaw + odom_rate * dt);

        if self.path.length() - self.s_progress < 0.5 || (self.speed < 1e-3 && v_target < 1e-3) {
            self.finished = true;
        }
    }

    /// Roll, pitch and base height from the terrain under the four wheels.
    fn attitude(&self) -> (f64, f64, f64) {
        let c = &self.config;
        let (s, co) = self.yaw.sin_cos();
        let wheel = |fx: f64, fy: f64| {
            let (wx, wy) = (self.x + co * fx - s * fy, self.y + s * fx + co * fy);
            (self.ground)(wx, wy)
        };
        let (hl, hw) = (0.5 * c.wheelbase, 0.5 * c.track);
        let (fl, fr, rl, rr) = (
            wheel(hl, hw),
            wheel(hl, -hw),
            wheel(-hl, hw),
            wheel(-hl, -hw),
        );
        let pitch = -(((fl + fr) - (rl + rr)) * 0.5 / c.wheelbase).atan();
        let roll = (((fl + rl) - (fr + rr)) * 0.5 / c.track).atan();
        let z = 0.25 * (fl + fr + rl + rr);
        (roll, pitch, z)
    }

    /// The current instant.
    pub fn sample(&self) -> VehicleSample {
        let (roll, pitch, z) = self.attitude();
        let rot = UnitQuaternion::from_euler_angles(roll, pitch, self.yaw);
        let truth = Isometry3::from_parts(Translation3::new(self.x, self.y, z), rot);
        let odom_rot = UnitQuaternion::from_euler_angles(roll, pitch, self.odom_yaw);
        let z0 = self.initial_z();
        let odom = Isometry3::from_parts(
            Translation3::new(
                self.odom_x,
                self.odom_y,
                z - z0 + self.noise.z_drift_per_m * self.distance,
            ),
            odom_rot,
        );
        VehicleSample {
            t: self.t,
            truth,
            odom,
            speed: self.speed,
            yaw_rate: self.last_yaw_rate,
            distance: self.distance,
        }
    }

    fn initial_z(&self) -> f64 {
        let p0 = self.path.at(0.0);
        (self.ground)(p0.x, p0.y)
    }

    /// Drives for `duration` seconds (or to the route's end), sampling every `dt` seconds.
    pub fn run(&mut self, duration: f64, dt: f64) -> Trajectory {
        let mut samples = vec![self.sample()];
        let steps = (duration / dt).round().max(0.0) as u64;
        for _ in 0..steps {
            if self.finished {
                break;
            }
            self.step(dt);
            samples.push(self.sample());
        }
        Trajectory { samples }
    }
}

/// A recorded drive: samples at a fixed rate with interpolation in between.
#[derive(Debug, Clone)]
pub struct Trajectory {
    samples: Vec<VehicleSample>,
}

impl Trajectory {
    /// The recorded samples in time order.
    pub fn samples(&self) -> &[VehicleSample] {
        &self.samples
    }

    /// Time of the last sample, seconds.
    pub fn duration(&self) -> f64 {
        self.samples.last().map_or(0.0, |s| s.t)
    }

    fn bracket(&self, t: f64) -> (&VehicleSample, &VehicleSample, f64) {
        let n = self.samples.len();
        let first = &self.samples[0];
        if n == 1 || t <= first.t {
            return (first, first, 0.0);
        }
        let i = self.samples.partition_point(|s| s.t <= t);
        if i >= n {
            let last = &self.samples[n - 1];
            return (last, last, 0.0);
        }
        let (a, b) = (&self.samples[i - 1], &self.samples[i]);
        let f = if b.t > a.t {
            (t - a.t) / (b.t - a.t)
        } else {
            0.0
        };
        (a, b, f)
    }

    /// True pose at time `t` (interpolated; clamped to the drive).
    pub fn truth_at(&self, t: f64) -> Isometry3<f64> {
        let (a, b, f) = self.bracket(t);
        a.truth.lerp_slerp(&b.truth, f)
    }

    /// Odometry pose at time `t` (interpolated; clamped to the drive).
    pub fn odom_at(&self, t: f64) -> Isometry3<f64> {
        let (a, b, f) = self.bracket(t);
        a.odom.lerp_slerp(&b.odom, f)
    }

    /// The sample nearest in time to `t`, with interpolated poses and distance.
    pub fn at(&self, t: f64) -> VehicleSample {
        let (a, b, f) = self.bracket(t);
        VehicleSample {
            t,
            truth: a.truth.lerp_slerp(&b.truth, f),
            odom: a.odom.lerp_slerp(&b.odom, f),
            speed: a.speed + (b.speed - a.speed) * f,
            yaw_rate: a.yaw_rate + (b.yaw_rate - a.yaw_rate) * f,
            distance: a.distance + (b.distance - a.distance) * f,
        }
    }
}

/// Forward velocity vector of a sample in its body frame (for odometry messages).
pub fn body_velocity(sample: &VehicleSample) -> Vector3<f64> {
    Vector3::new(sample.speed, 0.0, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(_: f64, _: f64) -> f64 {
        0.0
    }

    fn straight(len: f64) -> Vec<Point2<f64>> {
        (0..=(len as usize))
            .map(|i| Point2::new(i as f64, 0.0))
            .collect()
    }

    #[test]
    fn follows_a_straight_route_and_respects_speed_limits() {
        let route = straight(300.0);
        let mut sim = VehicleSim::new(
            VehicleConfig::default(),
            OdometryNoise::default(),
            &route,
            &flat,
        )
        .unwrap();
        let traj = sim.run(60.0, 0.01);
        let max_speed = traj.samples().iter().map(|s| s.speed).fold(0.0, f64::max);
        assert!(max_speed <= 15.0 + 1e-9 && max_speed > 12.0, "{max_speed}");
        let worst_offset = traj
            .samples()
            .iter()
            .map(|s| s.truth.translation.y.abs())
            .fold(0.0, f64::max);
        assert!(worst_offset < 0.05, "lateral error {worst_offset}");
        assert!(
            sim.finished(),
            "did not reach the end of a 300 m route in 60 s"
        );
        let last = traj.samples().last().unwrap();
        assert!((last.distance - 300.0).abs() < 2.0, "{}", last.distance);
    }

    #[test]
    fn slows_down_for_a_tight_turn() {
        // A straight, then a 10 m radius quarter circle.
        let mut route = straight(100.0);
        for k in 1..=30 {
            let a = k as f64 / 30.0 * std::f64::consts::FRAC_PI_2;
            route.push(Point2::new(100.0 + 10.0 * a.sin(), 10.0 - 10.0 * a.cos()));
        }
        route.extend((1..60).map(|i| Point2::new(110.0, 10.0 + i as f64)));
        let mut sim = VehicleSim::new(
            VehicleConfig::default(),
            OdometryNoise::default(),
            &route,
            &flat,
        )
        .unwrap();
        let traj = sim.run(60.0, 0.01);
        // In the turn, speed stays near sqrt(a_lat * r) = sqrt(3 * 10) = 5.5 m/s.
        let in_turn: Vec<f64> = traj
            .samples()
            .iter()
            .filter(|s| s.truth.translation.x > 103.0 && s.truth.translation.y < 8.0)
            .map(|s| s.speed)
            .collect();
        assert!(!in_turn.is_empty());
        let vmax = in_turn.iter().copied().fold(0.0, f64::max);
        assert!(vmax < 7.0, "{vmax} m/s in a 10 m radius turn");
        let end = traj.samples().last().unwrap().truth.translation;
        assert!((end.x - 110.0).abs() < 1.0, "{end:?}");
    }

    #[test]
    fn roll_and_pitch_follow_the_terrain() {
        // A 10 % uphill along +x, and a cross slope of 5 % along +y.
        let slope = |x: f64, y: f64| 0.1 * x + 0.05 * y;
        let route = straight(100.0);
        let sim = VehicleSim::new(
            VehicleConfig::default(),
            OdometryNoise::default(),
            &route,
            &slope,
        )
        .unwrap();
        let (roll, pitch, yaw) = sim.sample().truth.rotation.euler_angles();
        // Nose up is negative pitch about +y in a z-up, x-forward frame.
        assert!((pitch + 0.1f64.atan()).abs() < 1e-6, "{pitch}");
        assert!((roll - 0.05f64.atan()).abs() < 1e-6, "{roll}");
        assert!(yaw.abs() < 1e-9);
    }

    #[test]
    fn odometry_drifts_slowly_but_is_locally_consistent() {
        let route = straight(600.0);
        let noise = OdometryNoise {
            seed: 9,
            ..OdometryNoise::default()
        };
        let mut sim = VehicleSim::new(VehicleConfig::default(), noise, &route, &flat).unwrap();
        let traj = sim.run(80.0, 0.01);
        let (a, b) = (
            traj.samples().first().unwrap(),
            traj.samples().last().unwrap(),
        );
        // Global drift: the odometry's end point differs from the truth by a small fraction of the
        // distance driven, but not zero.
        let truth_d = (b.truth.translation.vector - a.truth.translation.vector).norm();
        let odom_d = (b.odom.translation.vector - a.odom.translation.vector).norm();
        let drift = (truth_d - odom_d).abs() / truth_d;
        assert!(drift > 1e-4 && drift < 0.02, "drift {drift}");
        // Local consistency: over 1 s the relative motion agrees to within a few centimetres.
        for w in traj.samples().windows(101).step_by(500) {
            let (p, q) = (&w[0], &w[100]);
            let rel_truth = p.truth.inverse() * q.truth;
            let rel_odom = p.odom.inverse() * q.odom;
            let err = (rel_truth.translation.vector - rel_odom.translation.vector).norm();
            assert!(err < 0.1, "1 s relative error {err}");
        }
        // Same seed, same drive, bit for bit.
        let mut again = VehicleSim::new(VehicleConfig::default(), noise, &route, &flat).unwrap();
        let traj2 = again.run(80.0, 0.01);
        assert_eq!(traj.samples().last(), traj2.samples().last());
    }

    #[test]
    fn interpolates_between_samples_and_rejects_bad_routes() {
        let route = straight(50.0);
        let mut sim = VehicleSim::new(
            VehicleConfig::default(),
            OdometryNoise::default(),
            &route,
            &flat,
        )
        .unwrap();
        let traj = sim.run(2.0, 0.1);
        let (a, b) = (traj.samples()[5], traj.samples()[6]);
        let mid = traj.truth_at(0.5 * (a.t + b.t)).translation.x;
        let expect = 0.5 * (a.truth.translation.x + b.truth.translation.x);
        assert!((mid - expect).abs() < 1e-9);
        assert!(matches!(
            VehicleSim::new(
                VehicleConfig::default(),
                OdometryNoise::default(),
                &[Point2::new(0.0, 0.0)],
                &flat
            ),
            Err(VehicleError::RouteTooShort(1))
        ));
    }
}
