//! Small analytic scenes for the sensor tests: brute force over a handful of primitives, so the
//! expected answers can be worked out by hand.

use nalgebra::{Point3, Vector3};

use crate::scene::{Hit, Material, Plane, Ray, Scene, SemanticClass, Sphere, VerticalCylinder};

/// One primitive of a test scene.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Shape {
    Plane(Plane),
    Sphere(Sphere),
    Cylinder(VerticalCylinder),
}

/// A list of primitives with materials, a sun and a uniform sky.
#[derive(Debug, Clone)]
pub(crate) struct TestScene {
    pub(crate) shapes: Vec<(Shape, Material)>,
    pub(crate) sun: Vector3<f64>,
    pub(crate) sky: [f32; 3],
}

pub(crate) fn material(class: SemanticClass, albedo: [f32; 3], reflectivity: f32) -> Material {
    Material {
        class,
        albedo,
        reflectivity,
        texture: 0.0,
    }
}

impl TestScene {
    /// Nothing at all: every ray misses.
    pub(crate) fn empty() -> Self {
        Self {
            shapes: Vec::new(),
            sun: Vector3::new(-0.5, 0.3, 0.8).normalize(),
            sky: [0.5, 0.6, 0.8],
        }
    }

    /// A flat ground plane at z = 0.
    pub(crate) fn ground() -> Self {
        Self::empty().with_plane(
            Vector3::z(),
            0.0,
            material(SemanticClass::Ground, [0.35, 0.3, 0.25], 0.3),
        )
    }

    pub(crate) fn with_plane(mut self, normal: Vector3<f64>, offset: f64, m: Material) -> Self {
        self.shapes.push((
            Shape::Plane(Plane {
                normal: normal.normalize(),
                offset,
            }),
            m,
        ));
        self
    }

    pub(crate) fn with_sphere(mut self, center: Point3<f64>, radius: f64, m: Material) -> Self {
        self.shapes
            .push((Shape::Sphere(Sphere { center, radius }), m));
        self
    }

    pub(crate) fn with_cylinder(
        mut self,
        base: Point3<f64>,
        radius: f64,
        height: f64,
        m: Material,
    ) -> Self {
        self.shapes.push((
            Shape::Cylinder(VerticalCylinder {
                base,
                radius,
                height,
            }),
            m,
        ));
        self
    }
}

impl Scene for TestScene {
    fn cast(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        for (shape, m) in &self.shapes {
            let limit = best.map_or(t_max, |b| b.t);
            let found = match shape {
                Shape::Plane(p) => p.intersect(ray, t_min, limit),
                Shape::Sphere(s) => s.intersect(ray, t_min, limit),
                Shape::Cylinder(c) => c.intersect(ray, t_min, limit),
            };
            if let Some((t, normal)) = found {
                best = Some(Hit {
                    t,
                    point: ray.at(t),
                    normal,
                    material: *m,
                });
            }
        }
        best
    }

    fn sun_direction(&self) -> Vector3<f64> {
        self.sun
    }

    fn sky_radiance(&self, _dir: &Vector3<f64>) -> [f32; 3] {
        self.sky
    }
}
