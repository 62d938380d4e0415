//! SE(2)/SE(3) poses on top of `nalgebra`.
//!
//! BEV maps live in gravity-aligned frames (paper Section III-A): a vehicle's full SE(3) pose in
//! the odometry frame is reduced to position plus heading, dropping roll and pitch, before maps
//! are placed or resampled.

use nalgebra::{Isometry2, Isometry3, Point2, Translation3, UnitQuaternion, Vector2, Vector3};

/// A gravity-aligned planar pose: SE(2) in the x-y plane plus the height of the frame origin.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlanarPose {
    /// Position along the parent frame's x axis, metres.
    pub x: f64,
    /// Position along the parent frame's y axis, metres.
    pub y: f64,
    /// Height of the origin in the parent frame, metres.
    pub z: f64,
    /// Heading about +z, radians, counter-clockwise.
    pub yaw: f64,
}

impl PlanarPose {
    /// A pose at `(x, y, z)` with heading `yaw`.
    pub fn new(x: f64, y: f64, z: f64, yaw: f64) -> Self {
        Self { x, y, z, yaw }
    }

    /// The same position with heading 0, i.e. axes parallel to the parent frame (yaw-fixed maps).
    pub fn yaw_fixed(self) -> Self {
        Self { yaw: 0.0, ..self }
    }

    /// The planar part as an SE(2) isometry.
    pub fn to_isometry2(self) -> Isometry2<f64> {
        Isometry2::new(Vector2::new(self.x, self.y), self.yaw)
    }

    /// The pose as an SE(3) isometry (rotation about +z only).
    pub fn to_isometry3(self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.x, self.y, self.z),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw),
        )
    }

    /// The gravity-aligned part of a full SE(3) pose: its position and the heading of its x axis
    /// projected onto the horizontal plane (roll and pitch removed).
    pub fn gravity_aligned(pose: &Isometry3<f64>) -> Self {
        let t = pose.translation.vector;
        let x_axis = pose.rotation * Vector3::x();
        // A vehicle pitched straight up has no horizontal heading; fall back to the quaternion's yaw.
        let yaw = if x_axis.x.hypot(x_axis.y) > 1e-9 {
            x_axis.y.atan2(x_axis.x)
        } else {
            pose.rotation.euler_angles().2
        };
        Self::new(t.x, t.y, t.z, yaw)
    }

    /// Maps a point from this frame into the parent frame (x-y plane only).
    pub fn to_parent(&self, local: Point2<f64>) -> Point2<f64> {
        let (s, c) = self.yaw.sin_cos();
        Point2::new(
            self.x + c * local.x - s * local.y,
            self.y + s * local.x + c * local.y,
        )
    }

    /// Maps a point from the parent frame into this frame (x-y plane only).
    pub fn from_parent(&self, parent: Point2<f64>) -> Point2<f64> {
        let (s, c) = self.yaw.sin_cos();
        let dx = parent.x - self.x;
        let dy = parent.y - self.y;
        Point2::new(c * dx + s * dy, -s * dx + c * dy)
    }

    /// `self ∘ other`: the pose `other` (given in this frame) expressed in the parent frame.
    pub fn compose(&self, other: &PlanarPose) -> PlanarPose {
        let p = self.to_parent(Point2::new(other.x, other.y));
        PlanarPose::new(p.x, p.y, self.z + other.z, wrap_angle(self.yaw + other.yaw))
    }

    /// The inverse transform: the parent frame's origin expressed in this frame.
    pub fn inverse(&self) -> PlanarPose {
        let p = self.from_parent(Point2::new(0.0, 0.0));
        PlanarPose::new(p.x, p.y, -self.z, wrap_angle(-self.yaw))
    }

    /// The pose of `other` relative to `self` (`self⁻¹ ∘ other`), both given in the same parent.
    pub fn relative(&self, other: &PlanarPose) -> PlanarPose {
        self.inverse().compose(other)
    }
}

/// Wraps an angle into `(-π, π]`.
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut w = a.rem_euclid(two_pi);
    if w > std::f64::consts::PI {
        w -= two_pi;
    }
    w
}

/// Yaw (heading about +z) of a quaternion given as `(x, y, z, w)`, after normalising it; `None`
/// for a zero or non-finite quaternion.
pub fn yaw_from_quaternion(x: f64, y: f64, z: f64, w: f64) -> Option<f64> {
    let q = nalgebra::Quaternion::new(w, x, y, z);
    let n = q.norm();
    if !n.is_finite() || n < 1e-12 {
        return None;
    }
    let iso = Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_quaternion(q));
    Some(PlanarPose::gravity_aligned(&iso).yaw)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn compose_with_inverse_is_identity() {
        let p = PlanarPose::new(3.0, -2.0, 1.5, 0.7);
        let id = p.compose(&p.inverse());
        assert!(close(id.x, 0.0) && close(id.y, 0.0) && close(id.z, 0.0) && close(id.yaw, 0.0));
    }

    #[test]
    fn to_parent_matches_nalgebra() {
        let p = PlanarPose::new(1.0, 2.0, 0.0, 1.1);
        let local = Point2::new(0.3, -4.0);
        let a = p.to_parent(local);
        let b = p.to_isometry2() * local;
        assert!(close(a.x, b.x) && close(a.y, b.y));
        let back = p.from_parent(a);
        assert!(close(back.x, local.x) && close(back.y, local.y));
    }

    #[test]
    fn gravity_aligned_drops_roll_and_pitch() {
        let rot = UnitQuaternion::from_euler_angles(0.2, -0.15, 1.3);
        let iso = Isometry3::from_parts(Translation3::new(5.0, 6.0, 7.0), rot);
        let g = PlanarPose::gravity_aligned(&iso);
        assert!(close(g.x, 5.0) && close(g.y, 6.0) && close(g.z, 7.0));
        // The heading of the projected x axis; with small roll/pitch it stays near the euler yaw.
        assert!((g.yaw - 1.3).abs() < 0.05, "yaw {}", g.yaw);
        let flat = PlanarPose::gravity_aligned(&PlanarPose::new(0.0, 0.0, 0.0, 2.5).to_isometry3());
        assert!(close(flat.yaw, 2.5));
    }

    #[test]
    fn wrap_angle_range() {
        assert!(close(wrap_angle(3.0 * PI), PI));
        assert!(close(wrap_angle(-PI / 2.0 - 2.0 * PI), -PI / 2.0));
        assert!(close(wrap_angle(0.1), 0.1));
    }

    #[test]
    fn yaw_from_quaternion_handles_bad_input() {
        assert_eq!(yaw_from_quaternion(0.0, 0.0, 0.0, 0.0), None);
        assert_eq!(yaw_from_quaternion(f64::NAN, 0.0, 0.0, 1.0), None);
        let half = 0.4_f64;
        let yaw = yaw_from_quaternion(0.0, 0.0, half.sin(), half.cos()).unwrap();
        assert!(close(yaw, 0.8));
    }
}
