//! One square tile of a world: cached height, grass and class grids with a max-height pyramid,
//! and the objects overlapping it, binned on a 4 m grid.

use nalgebra::{Point2, Point3};

use super::noise::{Rng, fast_floor, fbm, hash, smoothstep};
use super::terrain::{Terrain, segment_distance, trail_distance};
use crate::scene::{Capsule, SemanticClass, Sphere, VerticalCylinder};

/// Tile edge, metres.
pub const TILE_SIZE: f64 = 64.0;
/// Height-grid spacing, metres.
pub const CELL: f64 = 0.5;
/// Cells per tile edge.
pub(crate) const N: usize = 128;
/// Vertices per tile edge.
pub(crate) const V: usize = N + 1;
/// Cells per block edge (blocks are 4 m).
pub(crate) const BC: usize = 8;
/// Blocks per tile edge.
pub(crate) const NB: usize = N / BC;
/// Blocks per super-block edge (super-blocks are 16 m).
pub(crate) const SB: usize = 4;
/// Super-blocks per tile edge.
pub(crate) const NS: usize = NB / SB;
/// Block edge, metres.
pub(crate) const BLOCK: f64 = CELL * BC as f64;
/// Super-block edge, metres.
pub(crate) const SUPER: f64 = BLOCK * SB as f64;

/// Above this height over its base ground a tree is canopy (paper Section III-B: voxels above
/// 2.5 m labelled tree are excluded so the vehicle can drive underneath).
pub(crate) const CANOPY_CLEARANCE: f64 = 2.5;

/// Analytic shape of an object.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Shape {
    Cyl(VerticalCylinder),
    Sph(Sphere),
    Cap(Capsule),
}

/// What an object is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kind {
    Trunk,
    Canopy,
    Rock,
    Bush,
    Cactus,
    Log,
}

/// One object with its horizontal bounding box and top height.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Object {
    pub shape: Shape,
    pub kind: Kind,
    /// Ground height under the object's anchor (the trunk base for trees).
    pub ground_z: f64,
    pub albedo: [f32; 3],
    pub min: [f64; 2],
    pub max: [f64; 2],
    /// Lowest and highest point, metres.
    pub bottom: f64,
    pub top: f64,
}

impl Object {
    fn new(shape: Shape, kind: Kind, ground_z: f64, albedo: [f32; 3]) -> Self {
        let (min, max, bottom, top) = match shape {
            Shape::Cyl(c) => (
                [c.base.x - c.radius, c.base.y - c.radius],
                [c.base.x + c.radius, c.base.y + c.radius],
                c.base.z,
                c.base.z + c.height,
            ),
            Shape::Sph(s) => (
                [s.center.x - s.radius, s.center.y - s.radius],
                [s.center.x + s.radius, s.center.y + s.radius],
                s.center.z - s.radius,
                s.center.z + s.radius,
            ),
            Shape::Cap(c) => (
                [c.a.x.min(c.b.x) - c.radius, c.a.y.min(c.b.y) - c.radius],
                [c.a.x.max(c.b.x) + c.radius, c.a.y.max(c.b.y) + c.radius],
                c.a.z.min(c.b.z) - c.radius,
                c.a.z.max(c.b.z) + c.radius,
            ),
        };
        Self {
            shape,
            kind,
            ground_z,
            albedo,
            min,
            max,
            bottom,
            top,
        }
    }

    /// Semantic class of a surface point of this object at height `z`.
    pub(crate) fn class_at(&self, z: f64) -> SemanticClass {
        match self.kind {
            Kind::Trunk | Kind::Canopy => {
                if z - self.ground_z < CANOPY_CLEARANCE {
                    SemanticClass::TreeTrunk
                } else {
                    SemanticClass::Canopy
                }
            }
            Kind::Rock => SemanticClass::Rock,
            Kind::Bush => SemanticClass::Bush,
            Kind::Cactus => SemanticClass::Cactus,
            Kind::Log => SemanticClass::Log,
        }
    }

    /// The class this object gives the column at `(x, y)` seen from above for driving (the part
    /// below the canopy clearance only), if it covers the point and rises above `ground`.
    pub(crate) fn column_class(&self, x: f64, y: f64, ground: f64) -> Option<SemanticClass> {
        match self.shape {
            Shape::Cyl(c) => {
                let d2 = (x - c.base.x).powi(2) + (y - c.base.y).powi(2);
                (d2 <= c.radius * c.radius).then(|| self.class_at(ground))
            }
            Shape::Sph(s) => {
                let d2 = (x - s.center.x).powi(2) + (y - s.center.y).powi(2);
                let r2 = s.radius * s.radius;
                if d2 > r2 {
                    return None;
                }
                let half = (r2 - d2).sqrt();
                let (bottom, top) = (s.center.z - half, s.center.z + half);
                if top < ground + 0.05 {
                    return None;
                }
                let c = self.class_at(bottom.max(ground));
                (c != SemanticClass::Canopy).then_some(c)
            }
            Shape::Cap(c) => {
                let (d, _) = segment_distance(
                    Point2::new(x, y),
                    Point2::new(c.a.x, c.a.y),
                    Point2::new(c.b.x, c.b.y),
                );
                (d <= c.radius).then_some(SemanticClass::Log)
            }
        }
    }
}

/// Drawing priority in top-down truth: hard obstacles over soft over ground.
pub(crate) fn column_priority(c: SemanticClass) -> u8 {
    match c {
        SemanticClass::TreeTrunk | SemanticClass::Cactus | SemanticClass::Log => 3,
        SemanticClass::Rock => 2,
        SemanticClass::Bush => 1,
        _ => 0,
    }
}

/// A generated tile.
#[derive(Debug)]
pub(crate) struct Tile {
    pub tx: i32,
    pub ty: i32,
    /// Ground height per vertex, row-major (`j * V + i`).
    pub h: Vec<f32>,
    /// Tall-grass height per vertex (0 = none).
    pub g: Vec<f32>,
    /// Ground class label per vertex.
    pub class: Vec<u8>,
    /// Max of ground + grass per cell (`cj * N + ci`).
    pub cell_top: Vec<f32>,
    /// Max of ground + grass per 4 m block.
    pub block_top: Vec<f32>,
    /// Max object top per 4 m block (−∞ when empty).
    pub block_obj_top: Vec<f32>,
    /// Max of everything per 16 m super-block.
    pub super_top: Vec<f32>,
    /// Max of everything in the tile.
    pub tile_top: f32,
    pub objects: Vec<Object>,
    /// CSR object lists per block: `items[start[b]..start[b + 1]]`.
    pub block_start: Vec<u32>,
    pub block_items: Vec<u32>,
}

impl Tile {
    /// Tile coordinates of the tile containing `(x, y)`.
    pub(crate) fn key_of(x: f64, y: f64) -> (i32, i32) {
        (
            fast_floor(x / TILE_SIZE) as i32,
            fast_floor(y / TILE_SIZE) as i32,
        )
    }

    /// World coordinates of the tile's corner.
    pub(crate) fn origin(&self) -> (f64, f64) {
        (self.tx as f64 * TILE_SIZE, self.ty as f64 * TILE_SIZE)
    }

    /// Approximate heap size, bytes.
    pub(crate) fn heap_bytes(&self) -> usize {
        self.h.len() * 4
            + self.g.len() * 4
            + self.class.len()
            + self.cell_top.len() * 4
            + (self.block_top.len() + self.block_obj_top.len() + self.super_top.len()) * 4
            + self.objects.len() * std::mem::size_of::<Object>()
            + (self.block_start.len() + self.block_items.len()) * 4
    }

    /// Local cell `(ci, cj)` and in-cell coordinates `(u, v)` of a point in this tile.
    #[inline]
    fn locate(&self, x: f64, y: f64) -> (usize, usize, f64, f64) {
        let (x0, y0) = self.origin();
        let fx = ((x - x0) / CELL).clamp(0.0, N as f64);
        let fy = ((y - y0) / CELL).clamp(0.0, N as f64);
        // Non-negative after the clamp, so truncation is the floor.
        let ci = (fx as usize).min(N - 1);
        let cj = (fy as usize).min(N - 1);
        (ci, cj, fx - ci as f64, fy - cj as f64)
    }

    /// Triangle-interpolated value of a vertex field (diagonal from (0,0) to (1,1) of each cell).
    #[inline]
    pub(crate) fn interp(field: &[f32], ci: usize, cj: usize, u: f64, v: f64) -> f64 {
        let k = cj * V + ci;
        let (a, b, c, d) = (
            f64::from(field[k]),
            f64::from(field[k + 1]),
            f64::from(field[k + V]),
            f64::from(field[k + V + 1]),
        );
        if u >= v {
            a + (b - a) * u + (d - b) * v
        } else {
            a + (d - c) * u + (c - a) * v
        }
    }

    /// Ground height at a point inside the tile.
    pub(crate) fn ground(&self, x: f64, y: f64) -> f64 {
        let (ci, cj, u, v) = self.locate(x, y);
        Self::interp(&self.h, ci, cj, u, v)
    }

    /// Tall-grass height at a point inside the tile.
    pub(crate) fn grass(&self, x: f64, y: f64) -> f64 {
        let (ci, cj, u, v) = self.locate(x, y);
        Self::interp(&self.g, ci, cj, u, v)
    }

    /// Ground class at the vertex nearest to a point inside the tile.
    pub(crate) fn ground_class(&self, x: f64, y: f64) -> u8 {
        let (ci, cj, u, v) = self.locate(x, y);
        let i = ci + usize::from(u >= 0.5);
        let j = cj + usize::from(v >= 0.5);
        self.class[j * V + i]
    }

    /// Objects binned in the block containing a point inside the tile.
    pub(crate) fn objects_near(&self, x: f64, y: f64) -> impl Iterator<Item = &Object> {
        let (ci, cj, _, _) = self.locate(x, y);
        self.block_objects(ci / BC, cj / BC)
    }

    /// Objects binned in block `(bi, bj)`.
    #[inline]
    pub(crate) fn block_objects(&self, bi: usize, bj: usize) -> impl Iterator<Item = &Object> {
        let b = bj * NB + bi;
        let (s, e) = (
            self.block_start[b] as usize,
            self.block_start[b + 1] as usize,
        );
        self.block_items[s..e]
            .iter()
            .map(|&k| &self.objects[k as usize])
    }

    /// Generates tile `(tx, ty)` of a terrain.
    pub(crate) fn generate(t: &Terrain, tx: i32, ty: i32) -> Tile {
        let p = t.p;
        let (x0, y0) = (tx as f64 * TILE_SIZE, ty as f64 * TILE_SIZE);
        // Vertices with a one-vertex apron, so slopes at the border match the neighbour's.
        const A: usize = V + 2;
        let margin = p.trail_half_width + 6.0;
        let edges = t.edges_in(
            Point2::new(x0 - CELL, y0 - CELL),
            Point2::new(x0 + TILE_SIZE + CELL, y0 + TILE_SIZE + CELL),
            margin,
        );
        let mut dist = vec![f64::INFINITY; A * A];
        let gx = |i: usize| (i64::from(tx) * N as i64 + i as i64 - 1) as f64 * CELL;
        let gy = |j: usize| (i64::from(ty) * N as i64 + j as i64 - 1) as f64 * CELL;
        for e in &edges {
            for w in e.pts.windows(2) {
                let (a, b) = (w[0], w[1]);
                let lo_x = ((a.x.min(b.x) - margin - (x0 - CELL)) / CELL)
                    .floor()
                    .max(0.0);
                let hi_x = ((a.x.max(b.x) + margin - (x0 - CELL)) / CELL).ceil();
                let lo_y = ((a.y.min(b.y) - margin - (y0 - CELL)) / CELL)
                    .floor()
                    .max(0.0);
                let hi_y = ((a.y.max(b.y) + margin - (y0 - CELL)) / CELL).ceil();
                if hi_x < 0.0 || hi_y < 0.0 || lo_x >= A as f64 || lo_y >= A as f64 {
                    continue;
                }
                let (i0, i1) = (lo_x as usize, (hi_x as usize).min(A - 1));
                let (j0, j1) = (lo_y as usize, (hi_y as usize).min(A - 1));
                for j in j0..=j1 {
                    for i in i0..=i1 {
                        let d = segment_distance(Point2::new(gx(i), gy(j)), a, b).0;
                        let slot = &mut dist[j * A + i];
                        if d < *slot {
                            *slot = d;
                        }
                    }
                }
            }
        }
        let mut ha = vec![0f32; A * A];
        for j in 0..A {
            for i in 0..A {
                ha[j * A + i] = t.height(gx(i), gy(j), dist[j * A + i]) as f32;
            }
        }
        let mut h = vec![0f32; V * V];
        let mut g = vec![0f32; V * V];
        let mut class = vec![0u8; V * V];
        let cliff_tan = 40f64.to_radians().tan();
        for j in 0..V {
            for i in 0..V {
                let (ai, aj) = (i + 1, j + 1);
                let k = j * V + i;
                let d = dist[aj * A + ai];
                let (x, y) = (gx(ai), gy(aj));
                h[k] = ha[aj * A + ai];
                g[k] = t.tall_grass(x, y, d) as f32;
                let sx = f64::from(ha[aj * A + ai + 1] - ha[aj * A + ai - 1]) / (2.0 * CELL);
                let sy = f64::from(ha[(aj + 1) * A + ai] - ha[(aj - 1) * A + ai]) / (2.0 * CELL);
                class[k] = if d < p.trail_half_width {
                    SemanticClass::Trail as u8
                } else if sx * sx + sy * sy > cliff_tan * cliff_tan {
                    SemanticClass::Cliff as u8
                } else if g[k] > 0.0 || t.short_grass(x, y) {
                    SemanticClass::Grass as u8
                } else {
                    SemanticClass::Ground as u8
                };
            }
        }

        // Objects of this tile and of the neighbours that reach into it.
        let mut objects = Vec::new();
        for dy in -1..=1 {
            for dx in -1..=1 {
                for o in generate_objects(t, tx + dx, ty + dy) {
                    if o.max[0] >= x0
                        && o.min[0] <= x0 + TILE_SIZE
                        && o.max[1] >= y0
                        && o.min[1] <= y0 + TILE_SIZE
                    {
                        objects.push(o);
                    }
                }
            }
        }
        let mut lists: Vec<Vec<u32>> = vec![Vec::new(); NB * NB];
        let mut block_obj_top = vec![f32::NEG_INFINITY; NB * NB];
        for (k, o) in objects.iter().enumerate() {
            let bi0 = (((o.min[0] - x0) / BLOCK).floor().max(0.0) as usize).min(NB - 1);
            let bi1 = (((o.max[0] - x0) / BLOCK).floor().max(0.0) as usize).min(NB - 1);
            let bj0 = (((o.min[1] - y0) / BLOCK).floor().max(0.0) as usize).min(NB - 1);
            let bj1 = (((o.max[1] - y0) / BLOCK).floor().max(0.0) as usize).min(NB - 1);
            for bj in bj0..=bj1 {
                for bi in bi0..=bi1 {
                    lists[bj * NB + bi].push(k as u32);
                    let top = &mut block_obj_top[bj * NB + bi];
                    *top = top.max(o.top as f32 + 1e-3);
                }
            }
        }
        let mut block_start = Vec::with_capacity(NB * NB + 1);
        let mut block_items = Vec::new();
        block_start.push(0u32);
        for l in &lists {
            block_items.extend_from_slice(l);
            block_start.push(block_items.len() as u32);
        }
        let mut cell_top = vec![0f32; N * N];
        for cj in 0..N {
            for ci in 0..N {
                let k = cj * V + ci;
                let top = (h[k] + g[k])
                    .max(h[k + 1] + g[k + 1])
                    .max(h[k + V] + g[k + V])
                    .max(h[k + V + 1] + g[k + V + 1]);
                // Headroom for f32 → f64 rounding in the exact test.
                cell_top[cj * N + ci] = top + 1e-3;
            }
        }
        let mut block_top = vec![f32::NEG_INFINITY; NB * NB];
        for bj in 0..NB {
            for bi in 0..NB {
                let mut m = f32::NEG_INFINITY;
                for j in bj * BC..=(bj + 1) * BC {
                    for i in bi * BC..=(bi + 1) * BC {
                        m = m.max(h[j * V + i] + g[j * V + i]);
                    }
                }
                // Headroom for f32 → f64 rounding in the exact test.
                block_top[bj * NB + bi] = m + 1e-3;
            }
        }
        let mut super_top = vec![f32::NEG_INFINITY; NS * NS];
        for bj in 0..NB {
            for bi in 0..NB {
                let s = &mut super_top[(bj / SB) * NS + bi / SB];
                *s = s
                    .max(block_top[bj * NB + bi])
                    .max(block_obj_top[bj * NB + bi]);
            }
        }
        let tile_top = super_top.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        Tile {
            tx,
            ty,
            h,
            g,
            class,
            cell_top,
            block_top,
            block_obj_top,
            super_top,
            tile_top,
            objects,
            block_start,
            block_items,
        }
    }
}

/// A count with mean `lambda`: its integer part plus one more with the fractional probability.
fn count(rng: &mut Rng, lambda: f64) -> usize {
    let base = lambda.floor();
    base as usize + usize::from(rng.f64() < lambda - base)
}

fn tint(rgb: [f32; 3], rng: &mut Rng) -> [f32; 3] {
    let k = rng.range(0.8, 1.2) as f32;
    let w = rng.range(-0.04, 0.04) as f32;
    [
        (rgb[0] * k + w).clamp(0.0, 1.0),
        (rgb[1] * k).clamp(0.0, 1.0),
        (rgb[2] * k - w).clamp(0.0, 1.0),
    ]
}

/// The objects whose anchor lies in tile `(tx, ty)`: a pure function of the terrain and the tile.
pub(crate) fn generate_objects(t: &Terrain, tx: i32, ty: i32) -> Vec<Object> {
    let p = t.p;
    let (x0, y0) = (tx as f64 * TILE_SIZE, ty as f64 * TILE_SIZE);
    let area_ha = TILE_SIZE * TILE_SIZE / 1e4;
    let edges = t.edges_in(
        Point2::new(x0, y0),
        Point2::new(x0 + TILE_SIZE, y0 + TILE_SIZE),
        p.trail_half_width + 12.0,
    );
    let clear = |x: f64, y: f64, r: f64| -> Option<f64> {
        let d = trail_distance(&edges, Point2::new(x, y));
        (d > p.trail_half_width + 1.0 + r).then_some(d)
    };
    let clump_seed = t.sub(20);
    let clump = |x: f64, y: f64| smoothstep(-0.15, 0.25, fbm(clump_seed, x / 90.0, y / 90.0, 2));
    let mut out = Vec::new();
    let k = |kind: i64| Rng::new(hash(t.seed, &[100, i64::from(tx), i64::from(ty), kind]));

    // Trees: trunk plus one (oak) or two stacked (pine) canopy spheres.
    let mut rng = k(1);
    let accept_mean = 1.0 - 0.5 * p.tree_clumping;
    for _ in 0..count(&mut rng, p.trees_per_ha * area_ha / accept_mean) {
        let (x, y) = (x0 + rng.f64() * TILE_SIZE, y0 + rng.f64() * TILE_SIZE);
        let keep = rng.f64() < 1.0 - p.tree_clumping + p.tree_clumping * clump(x, y);
        let r = rng.range(p.trunk_radius.0, p.trunk_radius.1);
        let cb = rng.range(p.canopy_base.0, p.canopy_base.1);
        let cr = rng.range(p.canopy_radius.0, p.canopy_radius.1);
        if !keep {
            continue;
        }
        let Some(d) = clear(x, y, r.max(0.5 * cr)) else {
            continue;
        };
        let gz = t.height(x, y, d);
        let total = cb + cr * if p.conical { 2.6 } else { 1.9 };
        let trunk = VerticalCylinder {
            base: Point3::new(x, y, gz - 0.5),
            radius: r,
            height: total + 0.5,
        };
        out.push(Object::new(
            Shape::Cyl(trunk),
            Kind::Trunk,
            gz,
            tint(p.trunk_rgb, &mut rng),
        ));
        let leaf = tint(p.canopy_rgb, &mut rng);
        let c1 = Sphere {
            center: Point3::new(x, y, gz + cb + cr),
            radius: cr,
        };
        out.push(Object::new(Shape::Sph(c1), Kind::Canopy, gz, leaf));
        if p.conical {
            let c2 = Sphere {
                center: Point3::new(x, y, gz + cb + 2.1 * cr),
                radius: 0.6 * cr,
            };
            out.push(Object::new(Shape::Sph(c2), Kind::Canopy, gz, leaf));
        }
    }

    // Rocks: partly buried spheres, clustered away from the tree clumps.
    let mut rng = k(2);
    for _ in 0..count(&mut rng, p.rocks_per_ha * area_ha) {
        let (x, y) = (x0 + rng.f64() * TILE_SIZE, y0 + rng.f64() * TILE_SIZE);
        // Small rocks are common, boulders rare.
        let r = p.rock_radius.0 + (p.rock_radius.1 - p.rock_radius.0) * rng.f64().powi(2);
        let sink = rng.range(0.0, 0.4) * r;
        let Some(d) = clear(x, y, r) else { continue };
        let gz = t.height(x, y, d);
        let s = Sphere {
            center: Point3::new(x, y, gz - sink),
            radius: r,
        };
        out.push(Object::new(
            Shape::Sph(s),
            Kind::Rock,
            gz,
            tint(p.rock_rgb, &mut rng),
        ));
    }

    // Bushes: soft obstacles, denser near tree clumps.
    let mut rng = k(3);
    for _ in 0..count(&mut rng, p.bushes_per_ha * area_ha / 0.75) {
        let (x, y) = (x0 + rng.f64() * TILE_SIZE, y0 + rng.f64() * TILE_SIZE);
        let keep = rng.f64() < 0.5 + 0.5 * clump(x, y);
        let r = rng.range(p.bush_radius.0, p.bush_radius.1);
        if !keep {
            continue;
        }
        let Some(d) = clear(x, y, r) else { continue };
        let gz = t.height(x, y, d);
        let s = Sphere {
            center: Point3::new(x, y, gz + 0.35 * r),
            radius: r,
        };
        out.push(Object::new(
            Shape::Sph(s),
            Kind::Bush,
            gz,
            tint(p.bush_rgb, &mut rng),
        ));
    }

    // Cacti: hard vertical columns.
    let mut rng = k(4);
    for _ in 0..count(&mut rng, p.cacti_per_ha * area_ha) {
        let (x, y) = (x0 + rng.f64() * TILE_SIZE, y0 + rng.f64() * TILE_SIZE);
        let r = rng.range(0.15, 0.3);
        let hgt = rng.range(p.cactus_height.0, p.cactus_height.1);
        let Some(d) = clear(x, y, r) else { continue };
        let gz = t.height(x, y, d);
        let c = VerticalCylinder {
            base: Point3::new(x, y, gz - 0.3),
            radius: r,
            height: hgt + 0.3,
        };
        let rgb = tint([0.16, 0.26, 0.12], &mut rng);
        out.push(Object::new(Shape::Cyl(c), Kind::Cactus, gz, rgb));
    }

    // Fallen logs: capsules resting on the ground at both ends.
    let mut rng = k(5);
    for _ in 0..count(&mut rng, p.logs_per_ha * area_ha) {
        let (x, y) = (x0 + rng.f64() * TILE_SIZE, y0 + rng.f64() * TILE_SIZE);
        let len = rng.range(p.log_length.0, p.log_length.1);
        let yaw = rng.range(0.0, std::f64::consts::TAU);
        let r = rng.range(0.15, 0.35);
        let (hx, hy) = (0.5 * len * yaw.cos(), 0.5 * len * yaw.sin());
        let ends = [(x - hx, y - hy), (x + hx, y + hy), (x, y)];
        let mut ok = Vec::with_capacity(3);
        for (ex, ey) in ends {
            match clear(ex, ey, r) {
                Some(d) => ok.push(t.height(ex, ey, d)),
                None => break,
            }
        }
        if ok.len() < 3 {
            continue;
        }
        let c = Capsule {
            a: Point3::new(x - hx, y - hy, ok[0] + 0.8 * r),
            b: Point3::new(x + hx, y + hy, ok[1] + 0.8 * r),
            radius: r,
        };
        let rgb = tint(p.trunk_rgb, &mut rng);
        out.push(Object::new(Shape::Cap(c), Kind::Log, ok[2], rgb));
    }
    out
}
