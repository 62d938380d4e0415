//! Ray casting into a world: a hierarchical 2-D DDA over tiles (64 m), super-blocks (16 m),
//! blocks (4 m) and height cells (0.5 m), skipping every level whose max height lies below the
//! ray, with the exact piecewise-linear crossing of the triangulated heightfield at the bottom.

use nalgebra::{Point3, Vector3};

use super::noise::{fast_floor, hash, unit};
use super::tile::{BC, BLOCK, CELL, N, NB, NS, Object, SB, SUPER, Shape, TILE_SIZE, Tile, V};
use super::{LocalTiles, World};
use crate::scene::{Hit, Ray, SemanticClass};

/// Longest distance a ray is followed, metres (callers passing an infinite `t_max` get this).
pub const MAX_RAY_LENGTH: f64 = 5000.0;

/// Mean number of tall-grass stems a ray meets per metre inside a grass volume.
pub(crate) const GRASS_DENSITY_PER_M: f64 = 4.0;

/// `a.min(b)` for values known not to be NaN (a bare compare; `f64::min`'s NaN handling costs
/// three extra instructions in the innermost loops).
#[inline(always)]
fn fmin(a: f64, b: f64) -> f64 {
    if a < b { a } else { b }
}

/// `a.max(b)` for values known not to be NaN.
#[inline(always)]
fn fmax(a: f64, b: f64) -> f64 {
    if a > b { a } else { b }
}

/// Visits, in ray order, the cells of a square grid of edge `s` crossed by the ray's horizontal
/// projection over `[t0, t1]`, with cell indices clamped to `lo..=hi`. `f(i, j, ta, tb)` returns
/// true to stop; returns whether it stopped.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn dda(
    o: &Point3<f64>,
    d: &Vector3<f64>,
    inv: (f64, f64),
    s: f64,
    t0: f64,
    t1: f64,
    lo: (i64, i64),
    hi: (i64, i64),
    mut f: impl FnMut(i64, i64, f64, f64) -> bool,
) -> bool {
    let (px, py) = (o.x + d.x * t0, o.y + d.y * t0);
    let mut i = fast_floor(px / s).clamp(lo.0, hi.0);
    let mut j = fast_floor(py / s).clamp(lo.1, hi.1);
    let step = |dir: f64, k: i64, org: f64, inv: f64| -> (i64, f64, f64) {
        if dir > 0.0 {
            (1, ((k + 1) as f64 * s - org) * inv, s * inv)
        } else if dir < 0.0 {
            (-1, (k as f64 * s - org) * inv, -s * inv)
        } else {
            (0, f64::INFINITY, f64::INFINITY)
        }
    };
    let (si, mut ni, dti) = step(d.x, i, o.x, inv.0);
    let (sj, mut nj, dtj) = step(d.y, j, o.y, inv.1);
    let mut ta = t0;
    loop {
        let tb = fmax(fmin(fmin(ni, nj), t1), ta);
        if f(i, j, ta, tb) {
            return true;
        }
        if tb >= t1 {
            return false;
        }
        if ni < nj {
            i += si;
            ta = ni;
            ni += dti;
            if i < lo.0 || i > hi.0 {
                return false;
            }
        } else {
            j += sj;
            ta = nj;
            nj += dtj;
            if j < lo.1 || j > hi.1 {
                return false;
            }
        }
    }
}

/// A traced surface: distance, facing normal, surface and the key of the tile it lies in.
pub(crate) type Traced = (f64, Vector3<f64>, Surface, (i32, i32));

/// What the exact test hit.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Surface {
    Ground,
    TallGrass,
    Object(usize),
}

/// Best hit so far: distance, facing normal, surface.
struct Best {
    t: f64,
    hit: Option<(Vector3<f64>, Surface)>,
    /// Bumped on every update, to tell which tile produced the final hit.
    updates: u32,
}

/// First `t` of a piecewise-linear function (knots `ts`, values `fs`, `n` knots) where it falls
/// to ≤ 0, given it starts > 0.
#[inline]
fn first_fall(ts: &[f64; 3], fs: &[f64; 3], n: usize) -> Option<(f64, usize)> {
    for k in 0..n - 1 {
        if fs[k + 1] <= 0.0 {
            let den = fs[k] - fs[k + 1];
            let w = if den > 0.0 { fs[k] / den } else { 0.0 };
            return Some((ts[k] + (ts[k + 1] - ts[k]) * w, k));
        }
    }
    None
}

/// Facing unit normal of the triangle with height gradient `(hx, hy)`.
#[inline]
fn tri_normal(hx: f64, hy: f64, d: &Vector3<f64>) -> Vector3<f64> {
    let n = Vector3::new(-hx, -hy, 1.0).normalize();
    if n.dot(d) > 0.0 { -n } else { n }
}

/// Height gradient (per metre) of the triangle containing in-cell `(u, v)`.
#[inline]
fn tri_gradient(field: &[f32], k: usize, u: f64, v: f64, extra: Option<&[f32]>) -> (f64, f64) {
    let at = |i: usize| f64::from(field[i]) + extra.map_or(0.0, |e| f64::from(e[i]));
    let (a, b, c, dd) = (at(k), at(k + 1), at(k + V), at(k + V + 1));
    if u >= v {
        ((b - a) / CELL, (dd - b) / CELL)
    } else {
        ((dd - c) / CELL, (c - a) / CELL)
    }
}

impl World {
    /// The exact test of one height cell over `[ta, tb]`: tall grass volume, then ground.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn cell_test(
        &self,
        tile: &Tile,
        ci: usize,
        cj: usize,
        o: &Point3<f64>,
        d: &Vector3<f64>,
        ta: f64,
        tb: f64,
        t_min: f64,
    ) -> Option<(f64, Vector3<f64>, Surface)> {
        let k = cj * V + ci;
        let xc = (i64::from(tile.tx) * N as i64 + ci as i64) as f64 * CELL;
        let yc = (i64::from(tile.ty) * N as i64 + cj as i64) as f64 * CELL;
        let uv = |t: f64| {
            (
                ((o.x + d.x * t - xc) / CELL).clamp(0.0, 1.0),
                ((o.y + d.y * t - yc) / CELL).clamp(0.0, 1.0),
            )
        };
        // Knots: entry, the diagonal crossing (where the triangle changes), exit.
        let mut ts = [ta, tb, tb];
        let mut n = 2;
        let (ua, va) = uv(ta);
        let den = (d.x - d.y) / CELL;
        if den.abs() > 1e-15 {
            let td = ta - (ua - va) / den;
            if td > ta && td < tb {
                ts = [ta, td, tb];
                n = 3;
            }
        }
        let mut fg = [0.0f64; 3];
        let mut ft = [0.0f64; 3];
        let grass = tile.g[k] > 0.0
            || tile.g[k + 1] > 0.0
            || tile.g[k + V] > 0.0
            || tile.g[k + V + 1] > 0.0;
        for m in 0..n {
            let (u, v) = uv(ts[m]);
            let z = o.z + d.z * ts[m];
            fg[m] = z - Tile::interp(&tile.h, ci, cj, u, v);
            if grass {
                ft[m] = fg[m] - Tile::interp(&tile.g, ci, cj, u, v);
            }
        }
        // Ground crossing (a ray entering already a hair below the surface counts as hitting at
        // entry: f32 corner values make neighbouring cells disagree by ~1e-6 m).
        let ground = if fg[0] > 0.0 {
            first_fall(&ts, &fg, n)
        } else if fg[0] > -1e-4 && ta > t_min {
            Some((ta, 0))
        } else {
            None
        };
        if grass {
            let entry = if ft[0] > 0.0 {
                first_fall(&ts, &ft, n)
            } else if fg[0] > 0.0 {
                Some((ta, 0))
            } else {
                None
            };
            if let Some((t_in, piece)) = entry {
                // Leaves the volume at the ground, at the cell edge or back through the top.
                let mut t_end = ground.map_or(tb, |g| g.0);
                for m in piece + 1..n {
                    if ft[m] > 0.0 && ts[m] > t_in {
                        let den = ft[m] - ft[m - 1];
                        let w = if den > 0.0 { -ft[m - 1] / den } else { 0.0 };
                        let t_out = ts[m - 1] + (ts[m] - ts[m - 1]) * w.clamp(0.0, 1.0);
                        t_end = t_end.min(t_out.max(t_in));
                        break;
                    }
                }
                let p = Point3::new(o.x + d.x * t_in, o.y + d.y * t_in, o.z + d.z * t_in);
                let q = |c: f64| (c * 1000.0).round() as i64;
                let u = unit(hash(self.terrain.seed, &[77, q(p.x), q(p.y), q(p.z)]));
                let free = -(1.0 - u).ln() / GRASS_DENSITY_PER_M;
                let t_hit = t_in + free;
                if t_hit < t_end && t_hit > t_min {
                    let (u, v) = uv(t_hit);
                    let (hx, hy) = tri_gradient(&tile.h, k, u, v, Some(&tile.g));
                    return Some((t_hit, tri_normal(hx, hy, d), Surface::TallGrass));
                }
            }
        }
        let (t, piece) = ground?;
        if t <= t_min {
            return None;
        }
        let tm = 0.5 * (ts[piece] + ts[piece + 1]);
        let (u, v) = uv(tm);
        let (hx, hy) = tri_gradient(&tile.h, k, u, v, None);
        Some((t, tri_normal(hx, hy, d), Surface::Ground))
    }

    /// Tests the objects of one block against the ray over `(t_min, best.t)`, skipping those
    /// whose height range misses the ray's heights `z_range` within the block (such an object,
    /// if hit at all, is hit inside another block it is binned in, and tested there).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn block_objects<const ANY: bool>(
        &self,
        tile: &Tile,
        bi: usize,
        bj: usize,
        ray: &Ray,
        t_min: f64,
        z_range: (f64, f64),
        best: &mut Best,
    ) {
        let b = bj * NB + bi;
        let (s, e) = (
            tile.block_start[b] as usize,
            tile.block_start[b + 1] as usize,
        );
        for &idx in &tile.block_items[s..e] {
            let o: &Object = &tile.objects[idx as usize];
            if z_range.1 < o.bottom || z_range.0 > o.top {
                continue;
            }
            let hit = match o.shape {
                Shape::Cyl(c) => c.intersect(ray, t_min, best.t),
                Shape::Sph(sp) => sp.intersect(ray, t_min, best.t),
                Shape::Cap(c) => c.intersect(ray, t_min, best.t),
            };
            if let Some((t, n)) = hit
                && t < best.t
            {
                best.t = t;
                best.hit = Some((n, Surface::Object(idx as usize)));
                best.updates += 1;
                if ANY {
                    return;
                }
            }
        }
    }

    /// The first surface along the ray within `(t_min, t_max]`, with the tile it lies in.
    pub(crate) fn trace(
        &self,
        local: &mut LocalTiles,
        ray: &Ray,
        t_min: f64,
        t_max: f64,
    ) -> Option<Traced> {
        self.trace_impl::<false>(local, ray, t_min, t_max)
    }

    /// Whether any surface lies along the ray within `(t_min, t_max]`: exactly
    /// `trace(..).is_some()`, stopping at the first surface found instead of the nearest.
    pub(crate) fn trace_any(
        &self,
        local: &mut LocalTiles,
        ray: &Ray,
        t_min: f64,
        t_max: f64,
    ) -> bool {
        self.trace_impl::<true>(local, ray, t_min, t_max).is_some()
    }

    /// The traversal behind [`Self::trace`] and [`Self::trace_any`]. With `ANY` it runs exactly
    /// as the closest-hit search until that search would first record a hit, and stops there:
    /// a closest-hit search never loses a hit once it has one, so both agree on hit or miss.
    #[inline(always)]
    fn trace_impl<const ANY: bool>(
        &self,
        local: &mut LocalTiles,
        ray: &Ray,
        t_min: f64,
        t_max: f64,
    ) -> Option<Traced> {
        let o = ray.origin;
        let d = ray.dir.into_inner();
        let (zlo, zhi) = self.z_bounds;
        let mut t0 = t_min;
        let mut t1 = t_max.min(MAX_RAY_LENGTH);
        if d.z.abs() > 1e-12 {
            let (a, b) = ((zhi - o.z) / d.z, (zlo - o.z) / d.z);
            let (enter, exit) = if d.z > 0.0 { (b, a) } else { (a, b) };
            t0 = t0.max(enter);
            t1 = t1.min(exit);
        } else if o.z > zhi || o.z < zlo {
            return None;
        }
        if t1.partial_cmp(&t0) != Some(std::cmp::Ordering::Greater) || !t0.is_finite() {
            return None;
        }
        let inv = (1.0 / d.x, 1.0 / d.y);
        // The ray's height is monotonic in t and every caller passes a <= b, so the lower end
        // is known up front (the same product as the min of both ends, bit for bit).
        let down = d.z < 0.0;
        let zmin = |a: f64, b: f64| o.z + d.z * if down { b } else { a };
        let zmax = |a: f64, b: f64| o.z + d.z * if down { a } else { b };
        let mut best = Best {
            t: t1,
            hit: None,
            updates: 0,
        };
        let mut best_tile: Option<(i32, i32)> = None;
        let big = (i64::MIN / 4, i64::MIN / 4);
        let huge = (i64::MAX / 4, i64::MAX / 4);
        dda(
            &o,
            &d,
            inv,
            TILE_SIZE,
            t0,
            t1,
            big,
            huge,
            |ti, tj, ta, tb| {
                if ta >= best.t {
                    return true;
                }
                let key = (ti as i32, tj as i32);
                let tile = local.get(self, key);
                if zmin(ta, tb) > f64::from(tile.tile_top) {
                    return false;
                }
                let (si0, sj0) = (ti * NS as i64, tj * NS as i64);
                let updates_before = best.updates;
                let stop = dda(
                    &o,
                    &d,
                    inv,
                    SUPER,
                    ta,
                    tb,
                    (si0, sj0),
                    (si0 + NS as i64 - 1, sj0 + NS as i64 - 1),
                    |si, sj, sa, sb| {
                        if sa >= best.t {
                            return true;
                        }
                        let ls = (sj - sj0) as usize * NS + (si - si0) as usize;
                        if zmin(sa, sb) > f64::from(tile.super_top[ls]) {
                            return false;
                        }
                        let (bi0, bj0) = (si * SB as i64, sj * SB as i64);
                        dda(
                            &o,
                            &d,
                            inv,
                            BLOCK,
                            sa,
                            sb,
                            (bi0, bj0),
                            (bi0 + SB as i64 - 1, bj0 + SB as i64 - 1),
                            |bi, bj, ba, bb| {
                                if ba >= best.t {
                                    return true;
                                }
                                let (lbi, lbj) = (
                                    (bi - ti * NB as i64) as usize,
                                    (bj - tj * NB as i64) as usize,
                                );
                                let lb = lbj * NB + lbi;
                                let zm = zmin(ba, bb);
                                if zm <= f64::from(tile.block_obj_top[lb]) {
                                    let zr = (zm, zmax(ba, bb));
                                    self.block_objects::<ANY>(
                                        tile, lbi, lbj, ray, t_min, zr, &mut best,
                                    );
                                    if ANY && best.hit.is_some() {
                                        return true;
                                    }
                                }
                                if zm <= f64::from(tile.block_top[lb]) {
                                    let (ci0, cj0) = (bi * BC as i64, bj * BC as i64);
                                    let (tci, tcj) = (ti * N as i64, tj * N as i64);
                                    dda(
                                        &o,
                                        &d,
                                        inv,
                                        CELL,
                                        ba,
                                        fmin(bb, best.t),
                                        (ci0, cj0),
                                        (ci0 + BC as i64 - 1, cj0 + BC as i64 - 1),
                                        |ci, cj, ca, cb| {
                                            if ca >= best.t {
                                                return true;
                                            }
                                            let (lci, lcj) =
                                                ((ci - tci) as usize, (cj - tcj) as usize);
                                            if zmin(ca, cb)
                                                > f64::from(tile.cell_top[lcj * N + lci])
                                            {
                                                return false;
                                            }
                                            let hit = self.cell_test(
                                                tile,
                                                lci,
                                                lcj,
                                                &o,
                                                &d,
                                                ca,
                                                fmin(cb, best.t),
                                                t_min,
                                            );
                                            if let Some((t, n, s)) = hit
                                                && t <= best.t
                                            {
                                                best.t = t;
                                                best.hit = Some((n, s));
                                                best.updates += 1;
                                                return true;
                                            }
                                            false
                                        },
                                    );
                                }
                                best.hit.is_some() && best.t <= bb
                            },
                        )
                    },
                );
                if best.updates != updates_before {
                    best_tile = Some(key);
                }
                stop
            },
        );
        let (n, s) = best.hit?;
        let tile = best_tile?;
        Some((best.t, n, s, tile))
    }

    /// Turns a traced surface into a [`Hit`] with its textured material.
    pub(crate) fn shade(
        &self,
        ray: &Ray,
        t: f64,
        normal: Vector3<f64>,
        surface: Surface,
        tile: &Tile,
    ) -> Hit {
        let point = ray.at(t);
        let material = match surface {
            Surface::Ground => {
                let class = SemanticClass::from_label(tile.ground_class(point.x, point.y))
                    .unwrap_or(SemanticClass::Ground);
                self.ground_material(class, &point)
            }
            Surface::TallGrass => self.ground_material(SemanticClass::TallGrass, &point),
            Surface::Object(i) => self.object_material(&tile.objects[i], &point),
        };
        Hit {
            t,
            point,
            normal,
            material,
        }
    }
}
