//! The analytic terrain of a world: relief, ditches, washes, terraces, trails and grass as pure
//! functions of (seed, x, y). Tiles sample these; nothing here depends on tile order.

use nalgebra::Point2;

use super::eco::{EcoParams, Ecoregion};
use super::noise::{fbm, gradient, hash, smoothstep, unit};

/// Points per trail edge polyline (segments + 1).
pub(crate) const EDGE_POINTS: usize = 17;

/// A trail between two lattice nodes.
#[derive(Debug, Clone)]
pub(crate) struct Edge {
    /// Lattice index of the first node.
    pub a: (i64, i64),
    /// Lattice index of the second node.
    pub b: (i64, i64),
    /// Polyline from node `a` to node `b`.
    pub pts: [Point2<f64>; EDGE_POINTS],
}

/// Seeds of the independent noise fields.
mod tag {
    pub const BASE: i64 = 1;
    pub const DETAIL: i64 = 2;
    pub const MICRO: i64 = 3;
    pub const TERRACE_MASK: i64 = 4;
    pub const DITCH: i64 = 5;
    pub const DITCH_MASK: i64 = 6;
    pub const WASH: i64 = 7;
    pub const TALL_GRASS: i64 = 8;
    pub const SHORT_GRASS: i64 = 9;
    pub const GRASS_HEIGHT: i64 = 10;
    pub const NODE: i64 = 11;
    pub const LINK: i64 = 12;
    pub const WIGGLE: i64 = 13;
    pub const FORD: i64 = 14;
}

/// Threshold on an fbm value that leaves about `cover` of the area above it: fbm of 2–3 octaves
/// is close to N(0, 0.21²) (measured), and Φ⁻¹ is approximated by Tukey's lambda distribution
/// (z ≈ 4.91·(p^0.14 − (1−p)^0.14), within 0.01 for 1 % < p < 99 %).
fn cover_threshold(cover: f64) -> f64 {
    let p = (1.0 - cover).clamp(1e-4, 1.0 - 1e-4);
    0.21 * 4.91 * (p.powf(0.14) - (1.0 - p).powf(0.14))
}

/// The analytic terrain of one world.
#[derive(Debug, Clone)]
pub(crate) struct Terrain {
    pub seed: u64,
    pub p: &'static EcoParams,
    /// Cover thresholds of the masks: terrace, ditch, tall grass, short grass.
    thr: [f64; 4],
    /// Field seeds `hash(seed, [tag])` for the small tags.
    subs: [u64; 40],
}

impl Terrain {
    pub(crate) fn new(eco: Ecoregion, seed: u64) -> Self {
        let p = eco.params();
        let seed = hash(seed, &[eco as i64]);
        let mut subs = [0u64; 40];
        for (t, s) in subs.iter_mut().enumerate() {
            *s = hash(seed, &[t as i64]);
        }
        Self {
            seed,
            subs,
            p,
            thr: [
                cover_threshold(p.terrace_cover),
                cover_threshold(p.ditch_cover),
                cover_threshold(p.tall_grass_cover),
                cover_threshold(p.short_grass_cover),
            ],
        }
    }

    #[inline]
    pub(crate) fn sub(&self, t: i64) -> u64 {
        match self.subs.get(t as usize) {
            Some(&s) => s,
            None => hash(self.seed, &[t]),
        }
    }

    /// Smooth large-scale relief; roads keep it.
    pub(crate) fn base(&self, x: f64, y: f64) -> f64 {
        let wl = self.p.base_wavelength;
        self.p.base_amp * fbm(self.sub(tag::BASE), x / wl, y / wl, 3)
    }

    /// Distance (m) to the zero set of a single-octave noise of wavelength `wl`, by its gradient.
    fn zero_distance(&self, t: i64, x: f64, y: f64, wl: f64) -> f64 {
        let s = self.sub(t);
        let (u, v) = (x / wl, y / wl);
        let n = gradient(s, u, v);
        let e = 1e-3;
        let gx = (gradient(s, u + e, v) - n) / e;
        let gy = (gradient(s, u, v + e) - n) / e;
        let g = (gx * gx + gy * gy).sqrt().max(0.05) / wl;
        n.abs() / g
    }

    /// Medium relief plus ditches, washes and terraces; removed on roads.
    pub(crate) fn detail(&self, x: f64, y: f64, base: f64) -> f64 {
        let p = self.p;
        let wl = p.detail_wavelength;
        let mut d = p.detail_amp * fbm(self.sub(tag::DETAIL), x / wl, y / wl, 4)
            + p.micro_amp * fbm(self.sub(tag::MICRO), x / 3.0, y / 3.0, 1);
        if p.terrace_step > 0.0 {
            let m = fbm(self.sub(tag::TERRACE_MASK), x / 500.0, y / 500.0, 2);
            let thr = self.thr[0];
            let w = smoothstep(thr, thr + 0.08, m);
            if w > 0.0 {
                let h = base + d;
                let t = h / p.terrace_step;
                let fl = super::noise::fast_floor(t) as f64;
                // Flat benches with a steep riser over the top 10 % of each step: cliffs.
                let terr = p.terrace_step * (fl + smoothstep(0.9, 1.0, t - fl));
                d += w * (terr - h);
            }
        }
        if p.ditch_depth > 0.0 {
            let m = fbm(self.sub(tag::DITCH_MASK), x / 300.0, y / 300.0, 2);
            let thr = self.thr[1];
            let w = smoothstep(thr, thr + 0.05, m);
            if w > 0.0 {
                let dist = self.zero_distance(tag::DITCH, x, y, p.ditch_wavelength);
                let hw = 0.5 * p.ditch_width;
                if dist < hw {
                    d -= w * p.ditch_depth * smoothstep(hw, 0.45 * hw, dist);
                }
            }
        }
        if p.wash_depth > 0.0 {
            let dist = self.zero_distance(tag::WASH, x, y, 260.0);
            let hw = 0.5 * p.wash_width;
            if dist < hw {
                // The depth fades to nothing in places: fords where vehicles cross.
                let ford = smoothstep(
                    -0.25,
                    -0.05,
                    gradient(self.sub(tag::FORD), x / 90.0, y / 90.0),
                );
                d -= ford * p.wash_depth * smoothstep(hw, 0.75 * hw, dist);
            }
        }
        d
    }

    /// Weight of the road surface at trail distance `d`: 1 on the road, 0 beyond its shoulders.
    #[inline]
    pub(crate) fn road_weight(&self, d: f64) -> f64 {
        let hw = self.p.trail_half_width;
        1.0 - smoothstep(hw + 0.5, hw + 4.0, d)
    }

    /// Ground height at `(x, y)` given the distance to the nearest trail.
    pub(crate) fn height(&self, x: f64, y: f64, trail_d: f64) -> f64 {
        let b = self.base(x, y);
        let w = self.road_weight(trail_d);
        if w >= 1.0 {
            return b;
        }
        b + (1.0 - w) * self.detail(x, y, b)
    }

    /// Tall-grass height at `(x, y)` (0 = none).
    pub(crate) fn tall_grass(&self, x: f64, y: f64, trail_d: f64) -> f64 {
        let p = self.p;
        if p.tall_grass_cover <= 0.0 || trail_d < p.trail_half_width + 1.0 {
            return 0.0;
        }
        let n = fbm(self.sub(tag::TALL_GRASS), x / 30.0, y / 30.0, 3);
        let thr = self.thr[2];
        if n <= thr {
            return 0.0;
        }
        let (lo, hi) = p.tall_grass_height;
        let hn = 0.5 + 0.5 * fbm(self.sub(tag::GRASS_HEIGHT), x / 6.0, y / 6.0, 2);
        // Patch edges taper to nothing so grass tops stay continuous.
        (lo + (hi - lo) * hn) * smoothstep(thr, thr + 0.04, n)
    }

    /// Whether the ground at `(x, y)` is short grass rather than bare soil.
    pub(crate) fn short_grass(&self, x: f64, y: f64) -> bool {
        let n = fbm(self.sub(tag::SHORT_GRASS), x / 18.0, y / 18.0, 2);
        n > self.thr[3]
    }

    /// Bounds on the terrain height (excluding objects and grass).
    pub(crate) fn height_bounds(&self) -> (f64, f64) {
        let p = self.p;
        let up = p.base_amp + p.detail_amp + p.micro_amp + p.terrace_step;
        let down = up + p.ditch_depth + p.wash_depth;
        (-down - 0.5, up + 0.5)
    }

    /// Position of trail lattice node `(i, j)`.
    pub(crate) fn node(&self, i: i64, j: i64) -> Point2<f64> {
        let s = self.p.trail_spacing;
        let h = hash(self.sub(tag::NODE), &[i, j]);
        let jx = unit(h) - 0.5;
        let jy = unit(h.rotate_left(32)) - 0.5;
        Point2::new(
            (i as f64 + 0.5 + 0.5 * jx) * s,
            (j as f64 + 0.5 + 0.5 * jy) * s,
        )
    }

    /// Whether lattice nodes `a` and `b` (4-neighbours) are linked by a trail. East-west links
    /// always exist, so every node has degree at least two and walks never dead-end.
    pub(crate) fn linked(&self, a: (i64, i64), b: (i64, i64)) -> bool {
        let (a, b) = if a <= b { (a, b) } else { (b, a) };
        if a.1 == b.1 && b.0 == a.0 + 1 {
            return true;
        }
        if a.0 == b.0 && b.1 == a.1 + 1 {
            return unit(hash(self.sub(tag::LINK), &[a.0, a.1])) < self.p.trail_link_p;
        }
        false
    }

    /// Lattice neighbours of a node linked to it, in a fixed order (E, N, W, S).
    pub(crate) fn links(&self, n: (i64, i64)) -> Vec<(i64, i64)> {
        [(1, 0), (0, 1), (-1, 0), (0, -1)]
            .into_iter()
            .map(|(di, dj)| (n.0 + di, n.1 + dj))
            .filter(|&m| self.linked(n, m))
            .collect()
    }

    /// The trail polyline from node `a` to node `b` (the reverse of `b` to `a`).
    pub(crate) fn edge(&self, a: (i64, i64), b: (i64, i64)) -> Edge {
        let (lo, hi, flip) = if a <= b { (a, b, false) } else { (b, a, true) };
        let (pa, pb) = (self.node(lo.0, lo.1), self.node(hi.0, hi.1));
        let dir = pb - pa;
        let perp = nalgebra::Vector2::new(-dir.y, dir.x) / dir.norm().max(1e-9);
        let s = self.p.trail_spacing;
        let h = hash(self.sub(tag::WIGGLE), &[lo.0, lo.1, hi.0, hi.1]);
        let amp = [
            (unit(h) - 0.5) * 0.24 * s,
            (unit(h.rotate_left(21)) - 0.5) * 0.10 * s,
            (unit(h.rotate_left(42)) - 0.5) * 0.05 * s,
        ];
        let mut pts = [Point2::origin(); EDGE_POINTS];
        for (k, p) in pts.iter_mut().enumerate() {
            let u = k as f64 / (EDGE_POINTS - 1) as f64;
            let pi = std::f64::consts::PI;
            let off = amp[0] * (pi * u).sin()
                + amp[1] * (2.0 * pi * u).sin()
                + amp[2] * (3.0 * pi * u).sin();
            *p = pa + dir * u + perp * off;
        }
        if flip {
            pts.reverse();
        }
        Edge { a, b, pts }
    }

    /// Every trail edge whose polyline comes within `margin` of the box.
    pub(crate) fn edges_in(&self, min: Point2<f64>, max: Point2<f64>, margin: f64) -> Vec<Edge> {
        let s = self.p.trail_spacing;
        let (i0, i1) = (
            (min.x / s).floor() as i64 - 1,
            (max.x / s).floor() as i64 + 1,
        );
        let (j0, j1) = (
            (min.y / s).floor() as i64 - 1,
            (max.y / s).floor() as i64 + 1,
        );
        let mut out = Vec::new();
        for j in j0..=j1 {
            for i in i0..=i1 {
                for nb in [(i + 1, j), (i, j + 1)] {
                    if !self.linked((i, j), nb) {
                        continue;
                    }
                    let e = self.edge((i, j), nb);
                    let hit = e.pts.iter().any(|p| {
                        p.x >= min.x - margin - s
                            && p.x <= max.x + margin + s
                            && p.y >= min.y - margin - s
                            && p.y <= max.y + margin + s
                    });
                    if hit && segments_bbox_near(&e.pts, min, max, margin) {
                        out.push(e);
                    }
                }
            }
        }
        out
    }
}

/// Whether any segment of a polyline comes within `margin` of a box (by bounding boxes).
fn segments_bbox_near(
    pts: &[Point2<f64>],
    min: Point2<f64>,
    max: Point2<f64>,
    margin: f64,
) -> bool {
    pts.windows(2).any(|w| {
        let (a, b) = (w[0], w[1]);
        a.x.min(b.x) <= max.x + margin
            && a.x.max(b.x) >= min.x - margin
            && a.y.min(b.y) <= max.y + margin
            && a.y.max(b.y) >= min.y - margin
    })
}

/// Distance from `p` to segment `a`–`b` and the segment parameter of the foot.
#[inline]
pub(crate) fn segment_distance(p: Point2<f64>, a: Point2<f64>, b: Point2<f64>) -> (f64, f64) {
    let ab = b - a;
    let l2 = ab.norm_squared();
    let s = if l2 > 0.0 {
        ((p - a).dot(&ab) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    ((p - (a + ab * s)).norm(), s)
}

/// Distance from `p` to the nearest of a set of edges (`f64::INFINITY` for none).
pub(crate) fn trail_distance(edges: &[Edge], p: Point2<f64>) -> f64 {
    let mut best = f64::INFINITY;
    for e in edges {
        for w in e.pts.windows(2) {
            best = best.min(segment_distance(p, w[0], w[1]).0);
        }
    }
    best
}
