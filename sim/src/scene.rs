//! What sensors see: rays, surface hits, materials and semantic classes, plus the analytic
//! primitives (plane, sphere, vertical cylinder, capsule) the worlds are built from.
//!
//! Everything is in the world frame (z up, metres). Sensors only talk to a [`Scene`], so they can
//! be tested against analytic scenes as well as procedural worlds.

use nalgebra::{Point3, Unit, Vector3};

/// Semantic classes of the simulator; the `u8` value is the label written to semantic images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum SemanticClass {
    /// Nothing hit (the sky).
    Sky = 0,
    /// Bare soil, gravel, sand.
    Ground = 1,
    /// Trails and dirt roads (smoother ground of another material).
    Trail = 2,
    /// Short dry grass: traversable, barely hides the ground.
    Grass = 3,
    /// Tall grass: traversable, but hides the ground from LiDAR.
    TallGrass = 4,
    /// Bushes and scrub: soft obstacles.
    Bush = 5,
    /// Rocks and boulders: hard obstacles.
    Rock = 6,
    /// Tree trunks and the lower tree up to about 2.5 m: hard obstacles.
    TreeTrunk = 7,
    /// Canopy above about 2.5 m: the vehicle can drive underneath.
    Canopy = 8,
    /// Cacti: hard obstacles.
    Cactus = 9,
    /// Fallen logs: hard obstacles.
    Log = 10,
    /// Steep rock faces and drop-off walls.
    Cliff = 11,
    /// Vehicles: the ego vehicle's body and other vehicles.
    Vehicle = 12,
    /// Airborne dust.
    Dust = 13,
}

impl SemanticClass {
    /// Every class, in label order.
    pub const ALL: [SemanticClass; 14] = [
        SemanticClass::Sky,
        SemanticClass::Ground,
        SemanticClass::Trail,
        SemanticClass::Grass,
        SemanticClass::TallGrass,
        SemanticClass::Bush,
        SemanticClass::Rock,
        SemanticClass::TreeTrunk,
        SemanticClass::Canopy,
        SemanticClass::Cactus,
        SemanticClass::Log,
        SemanticClass::Cliff,
        SemanticClass::Vehicle,
        SemanticClass::Dust,
    ];

    /// The class of a label value, if any.
    pub fn from_label(label: u8) -> Option<Self> {
        Self::ALL.get(label as usize).copied()
    }

    /// Lowercase name, e.g. `tall_grass`.
    pub fn name(self) -> &'static str {
        match self {
            SemanticClass::Sky => "sky",
            SemanticClass::Ground => "ground",
            SemanticClass::Trail => "trail",
            SemanticClass::Grass => "grass",
            SemanticClass::TallGrass => "tall_grass",
            SemanticClass::Bush => "bush",
            SemanticClass::Rock => "rock",
            SemanticClass::TreeTrunk => "tree_trunk",
            SemanticClass::Canopy => "canopy",
            SemanticClass::Cactus => "cactus",
            SemanticClass::Log => "log",
            SemanticClass::Cliff => "cliff",
            SemanticClass::Vehicle => "vehicle",
            SemanticClass::Dust => "dust",
        }
    }
}

/// Optical and LiDAR properties of a surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Semantic class of the surface.
    pub class: SemanticClass,
    /// Diffuse albedo, linear RGB in [0, 1].
    pub albedo: [f32; 3],
    /// LiDAR reflectivity in [0, 1] (drives return intensity).
    pub reflectivity: f32,
    /// Amplitude of the procedural colour texture in [0, 1] (0 = flat colour).
    pub texture: f32,
}

/// A ray: origin plus unit direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    /// Start point, world frame.
    pub origin: Point3<f64>,
    /// Unit direction, world frame.
    pub dir: Unit<Vector3<f64>>,
}

impl Ray {
    /// A ray from `origin` along `dir` (normalised here).
    pub fn new(origin: Point3<f64>, dir: Vector3<f64>) -> Self {
        Self {
            origin,
            dir: Unit::new_normalize(dir),
        }
    }

    /// The point at distance `t` along the ray.
    pub fn at(&self, t: f64) -> Point3<f64> {
        self.origin + self.dir.into_inner() * t
    }
}

/// Where a ray met a surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the ray, metres.
    pub t: f64,
    /// Hit point, world frame.
    pub point: Point3<f64>,
    /// Unit surface normal facing the ray's origin.
    pub normal: Vector3<f64>,
    /// Surface properties at the hit.
    pub material: Material,
}

/// Anything rays can be cast into. Implementations must be deterministic and thread-safe.
pub trait Scene: Sync {
    /// The first surface along `ray` with `t_min < t <= t_max`, if any.
    fn cast(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit>;

    /// Whether any surface lies along `ray` with `t_min < t <= t_max`; must equal
    /// `cast(..).is_some()`. Shadow rays use it: a scene can stop at the first surface found
    /// and skip shading it.
    fn occluded(&self, ray: &Ray, t_min: f64, t_max: f64) -> bool {
        self.cast(ray, t_min, t_max).is_some()
    }

    /// Unit vector pointing towards the sun (world frame).
    fn sun_direction(&self) -> Vector3<f64>;

    /// Radiance of the sky seen along `dir` (linear RGB).
    fn sky_radiance(&self, dir: &Vector3<f64>) -> [f32; 3];
}

/// Smallest `t > t_min` of a quadratic's roots within `(t_min, t_max]`.
fn first_root(a: f64, half_b: f64, c: f64, t_min: f64, t_max: f64) -> Option<f64> {
    let disc = half_b * half_b - a * c;
    if disc < 0.0 || a.abs() < 1e-300 {
        return None;
    }
    let sq = disc.sqrt();
    [(-half_b - sq) / a, (-half_b + sq) / a]
        .into_iter()
        .find(|&t| t > t_min && t <= t_max)
}

fn facing(normal: Vector3<f64>, ray: &Ray) -> Vector3<f64> {
    if normal.dot(&ray.dir) > 0.0 {
        -normal
    } else {
        normal
    }
}

/// An infinite plane `normal · p = offset`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    /// Unit normal.
    pub normal: Vector3<f64>,
    /// Signed distance of the plane from the origin along `normal`.
    pub offset: f64,
}

impl Plane {
    /// Ray parameter and facing normal of the intersection.
    pub fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<(f64, Vector3<f64>)> {
        let denom = self.normal.dot(&ray.dir);
        if denom.abs() < 1e-12 {
            return None;
        }
        let t = (self.offset - self.normal.dot(&ray.origin.coords)) / denom;
        (t > t_min && t <= t_max).then(|| (t, facing(self.normal, ray)))
    }
}

/// A sphere (rocks, bushes, canopies).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    /// Centre.
    pub center: Point3<f64>,
    /// Radius, metres.
    pub radius: f64,
}

impl Sphere {
    /// Ray parameter and outward (facing) normal of the first intersection.
    pub fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<(f64, Vector3<f64>)> {
        let oc = ray.origin - self.center;
        let half_b = oc.dot(&ray.dir);
        let c = oc.norm_squared() - self.radius * self.radius;
        let t = first_root(1.0, half_b, c, t_min, t_max)?;
        let n = (ray.at(t) - self.center) / self.radius;
        Some((t, facing(n, ray)))
    }
}

/// A vertical finite cylinder with capped ends (tree trunks, cacti).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VerticalCylinder {
    /// Centre of the bottom cap.
    pub base: Point3<f64>,
    /// Radius, metres.
    pub radius: f64,
    /// Height above `base`, metres.
    pub height: f64,
}

impl VerticalCylinder {
    /// Ray parameter and facing normal of the first intersection (side or caps).
    pub fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<(f64, Vector3<f64>)> {
        let (ox, oy) = (ray.origin.x - self.base.x, ray.origin.y - self.base.y);
        let (dx, dy) = (ray.dir.x, ray.dir.y);
        let mut best: Option<(f64, Vector3<f64>)> = None;
        let a = dx * dx + dy * dy;
        if a > 1e-18 {
            let half_b = ox * dx + oy * dy;
            let c = ox * ox + oy * oy - self.radius * self.radius;
            let disc = half_b * half_b - a * c;
            if disc >= 0.0 {
                let sq = disc.sqrt();
                for t in [(-half_b - sq) / a, (-half_b + sq) / a] {
                    if t > t_min && t <= t_max {
                        let z = ray.origin.z + t * ray.dir.z - self.base.z;
                        if (0.0..=self.height).contains(&z) {
                            let n = Vector3::new(ox + t * dx, oy + t * dy, 0.0) / self.radius;
                            best = Some((t, facing(n, ray)));
                            break;
                        }
                    }
                }
            }
        }
        for (z, n) in [(0.0, -Vector3::z()), (self.height, Vector3::z())] {
            let cap = Plane {
                normal: n,
                offset: n.dot(&(self.base.coords + Vector3::new(0.0, 0.0, z))),
            };
            if let Some((t, nn)) = cap.intersect(ray, t_min, best.map_or(t_max, |b| b.0)) {
                let p = ray.at(t);
                if (p.x - self.base.x).powi(2) + (p.y - self.base.y).powi(2)
                    <= self.radius * self.radius
                {
                    best = Some((t, nn));
                }
            }
        }
        best
    }
}

/// A capsule: all points within `radius` of the segment `a`–`b` (fallen logs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capsule {
    /// One end of the axis.
    pub a: Point3<f64>,
    /// The other end of the axis.
    pub b: Point3<f64>,
    /// Radius, metres.
    pub radius: f64,
}

impl Capsule {
    /// Ray parameter and facing normal of the first intersection.
    pub fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<(f64, Vector3<f64>)> {
        let axis = self.b - self.a;
        let len2 = axis.norm_squared();
        let mut best: Option<(f64, Vector3<f64>)> = None;
        if len2 > 1e-18 {
            // Infinite cylinder around the axis, kept where the foot lies inside the segment.
            let oa = ray.origin - self.a;
            let d = ray.dir.into_inner();
            let d_perp = d - axis * (d.dot(&axis) / len2);
            let o_perp = oa - axis * (oa.dot(&axis) / len2);
            let a = d_perp.norm_squared();
            let half_b = o_perp.dot(&d_perp);
            let c = o_perp.norm_squared() - self.radius * self.radius;
            if let Some(t) = first_root(a, half_b, c, t_min, t_max) {
                let p = ray.at(t);
                let s = (p - self.a).dot(&axis) / len2;
                if (0.0..=1.0).contains(&s) {
                    let foot = self.a + axis * s;
                    best = Some((t, facing((p - foot) / self.radius, ray)));
                }
            }
        }
        for end in [self.a, self.b] {
            let cap = Sphere {
                center: end,
                radius: self.radius,
            };
            if let Some(hit) = cap.intersect(ray, t_min, best.map_or(t_max, |b| b.0)) {
                best = Some(hit);
            }
        }
        best
    }
}

/// A box with its own pose (other vehicles): half extents along the box frame's axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientedBox {
    /// Pose of the box centre in the world frame.
    pub pose: nalgebra::Isometry3<f64>,
    /// Half lengths along the box's x, y and z axes, metres.
    pub half_extents: Vector3<f64>,
}

impl OrientedBox {
    /// Ray parameter and facing normal (world frame) of the first intersection.
    pub fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<(f64, Vector3<f64>)> {
        let inv = self.pose.inverse();
        let o = inv * ray.origin;
        let d = inv.rotation * ray.dir.into_inner();
        let (mut t0, mut t1, mut axis) = (t_min, t_max, None);
        for i in 0..3 {
            let h = self.half_extents[i];
            if d[i].abs() < 1e-15 {
                if o[i].abs() > h {
                    return None;
                }
                continue;
            }
            let (a, b) = ((-h - o[i]) / d[i], (h - o[i]) / d[i]);
            let (near, far) = if a < b { (a, b) } else { (b, a) };
            if near > t0 {
                t0 = near;
                axis = Some(i);
            }
            t1 = t1.min(far);
            if t0 > t1 {
                return None;
            }
        }
        // A ray starting inside the box (no entry face after t_min) does not hit its outside.
        let i = axis?;
        let mut n = Vector3::zeros();
        n[i] = -d[i].signum();
        Some((t0, self.pose.rotation * n))
    }
}

/// A scene plus other vehicles (dynamic boxes) drawn with one material.
pub struct WithActors<'a, S: Scene + ?Sized> {
    /// The static scene.
    pub scene: &'a S,
    /// The actors' boxes at this instant.
    pub actors: Vec<OrientedBox>,
    /// Their material.
    pub material: Material,
}

impl<S: Scene + ?Sized> Scene for WithActors<'_, S> {
    fn cast(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit> {
        let mut best = self.scene.cast(ray, t_min, t_max);
        for actor in &self.actors {
            let limit = best.map_or(t_max, |h| h.t);
            if let Some((t, normal)) = actor.intersect(ray, t_min, limit) {
                best = Some(Hit {
                    t,
                    point: ray.at(t),
                    normal,
                    material: self.material,
                });
            }
        }
        best
    }

    fn occluded(&self, ray: &Ray, t_min: f64, t_max: f64) -> bool {
        self.scene.occluded(ray, t_min, t_max)
            || self
                .actors
                .iter()
                .any(|a| a.intersect(ray, t_min, t_max).is_some())
    }

    fn sun_direction(&self) -> Vector3<f64> {
        self.scene.sun_direction()
    }

    fn sky_radiance(&self, dir: &Vector3<f64>) -> [f32; 3] {
        self.scene.sky_radiance(dir)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn ray_against_plane() {
        let ground = Plane {
            normal: Vector3::z(),
            offset: 0.0,
        };
        // From 2 m up, 30 degrees below the horizon: hits at 2 / sin(30°) = 4 m.
        let a = 30f64.to_radians();
        let ray = Ray::new(
            Point3::new(0.0, 0.0, 2.0),
            Vector3::new(a.cos(), 0.0, -a.sin()),
        );
        let (t, n) = ground.intersect(&ray, 0.0, 100.0).unwrap();
        assert!(close(t, 4.0) && close(n.z, 1.0));
        assert!(ground.intersect(&ray, 0.0, 3.9).is_none());
        let up = Ray::new(Point3::new(0.0, 0.0, 2.0), Vector3::z());
        assert!(ground.intersect(&up, 0.0, 100.0).is_none());
    }

    #[test]
    fn ray_against_sphere() {
        let s = Sphere {
            center: Point3::new(10.0, 0.0, 0.0),
            radius: 2.0,
        };
        let ray = Ray::new(Point3::origin(), Vector3::x());
        let (t, n) = s.intersect(&ray, 0.0, 100.0).unwrap();
        assert!(close(t, 8.0) && close(n.x, -1.0));
        // Grazing at distance exactly r from the centre line; missing just outside.
        let graze = Ray::new(Point3::new(0.0, 2.0 - 1e-9, 0.0), Vector3::x());
        assert!(s.intersect(&graze, 0.0, 100.0).is_some());
        let miss = Ray::new(Point3::new(0.0, 2.01, 0.0), Vector3::x());
        assert!(s.intersect(&miss, 0.0, 100.0).is_none());
        // From inside, the exit is found.
        let inside = Ray::new(Point3::new(10.0, 0.0, 0.0), Vector3::y());
        assert!(close(s.intersect(&inside, 0.0, 100.0).unwrap().0, 2.0));
    }

    #[test]
    fn ray_against_vertical_cylinder() {
        let trunk = VerticalCylinder {
            base: Point3::new(5.0, 0.0, 0.0),
            radius: 0.5,
            height: 3.0,
        };
        let ray = Ray::new(Point3::new(0.0, 0.0, 1.0), Vector3::x());
        let (t, n) = trunk.intersect(&ray, 0.0, 100.0).unwrap();
        assert!(close(t, 4.5) && close(n.x, -1.0));
        // Over the top: misses the side, and a ray from above hits the top cap.
        let over = Ray::new(Point3::new(0.0, 0.0, 3.5), Vector3::x());
        assert!(trunk.intersect(&over, 0.0, 100.0).is_none());
        let down = Ray::new(Point3::new(5.1, 0.0, 10.0), -Vector3::z());
        let (t, n) = trunk.intersect(&down, 0.0, 100.0).unwrap();
        assert!(close(t, 7.0) && close(n.z, 1.0));
    }

    #[test]
    fn ray_against_capsule() {
        let log = Capsule {
            a: Point3::new(4.0, -3.0, 0.3),
            b: Point3::new(4.0, 3.0, 0.3),
            radius: 0.3,
        };
        let ray = Ray::new(Point3::new(0.0, 0.0, 0.3), Vector3::x());
        let (t, n) = log.intersect(&ray, 0.0, 100.0).unwrap();
        assert!(close(t, 3.7) && close(n.x, -1.0));
        // Beyond the end of the axis the spherical cap still counts.
        let end = Ray::new(Point3::new(0.0, 3.1, 0.3), Vector3::x());
        let (t, _) = log.intersect(&end, 0.0, 100.0).unwrap();
        assert!(t > 3.7 && t < 4.0);
        let miss = Ray::new(Point3::new(0.0, 3.5, 0.3), Vector3::x());
        assert!(log.intersect(&miss, 0.0, 100.0).is_none());
    }

    #[test]
    fn ray_against_oriented_box() {
        let b = OrientedBox {
            pose: nalgebra::Isometry3::new(
                Vector3::new(10.0, 0.0, 1.0),
                Vector3::z() * std::f64::consts::FRAC_PI_2,
            ),
            // 4 m long along its own x, which the 90° yaw turns onto the world's y.
            half_extents: Vector3::new(2.0, 0.8, 1.0),
        };
        let ray = Ray::new(Point3::new(0.0, 0.0, 1.0), Vector3::x());
        let (t, n) = b.intersect(&ray, 0.0, 100.0).unwrap();
        assert!(close(t, 9.2) && (n.x + 1.0).abs() < 1e-9, "{t} {n:?}");
        let along = Ray::new(Point3::new(10.0, -10.0, 1.0), Vector3::y());
        assert!(close(b.intersect(&along, 0.0, 100.0).unwrap().0, 8.0));
        let above = Ray::new(Point3::new(0.0, 0.0, 2.5), Vector3::x());
        assert!(b.intersect(&above, 0.0, 100.0).is_none());
    }

    #[test]
    fn labels_round_trip() {
        for c in SemanticClass::ALL {
            assert_eq!(SemanticClass::from_label(c as u8), Some(c));
        }
        assert_eq!(SemanticClass::from_label(200), None);
    }
}
