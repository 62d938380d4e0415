//! Routes through a world for the vehicle's path follower: along the trail network, or cross
//! country around hard obstacles and fatal slopes (A* over the truth risk map).

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use gridmap::{GridGeometry, MapFrame, PlanarPose};
use nalgebra::{Point2, Vector2};

use super::noise::{hash, unit};
use super::terrain::{Edge, segment_distance};
use super::{World, WorldError};

/// How a route moves through the world.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RouteKind {
    /// Follows the centre line of the trail network, choosing at junctions deterministically.
    Trail,
    /// Heads off-trail in the given direction, meandering, around hard obstacles, drops and
    /// fatal slopes.
    CrossCountry,
}

/// Spacing of the points of a returned route, at most, metres.
const ROUTE_STEP: f64 = 2.0;
/// Length of one cross-country planning leg, metres.
const LEG: f64 = 30.0;
/// Clearance kept from hazard cells on cross-country routes (half the vehicle width plus a
/// margin), metres.
const CLEARANCE: f64 = 1.0;

/// A polyline builder that stops at a length.
struct Polyline {
    pts: Vec<Point2<f64>>,
    len: f64,
    limit: f64,
}

impl Polyline {
    fn new(start: Point2<f64>, limit: f64) -> Self {
        Self {
            pts: vec![start],
            len: 0.0,
            limit,
        }
    }

    fn done(&self) -> bool {
        self.len >= self.limit
    }

    fn last(&self) -> Point2<f64> {
        self.pts[self.pts.len() - 1]
    }

    /// Appends `p` in steps of at most [`ROUTE_STEP`], cutting at the length limit.
    fn push(&mut self, p: Point2<f64>) {
        let a = self.last();
        let d = (p - a).norm();
        if d < 1e-9 || self.done() {
            return;
        }
        let n = (d / ROUTE_STEP).ceil().max(1.0) as usize;
        for k in 1..=n {
            let q = a + (p - a) * (k as f64 / n as f64);
            let step = (q - self.last()).norm();
            if self.len + step >= self.limit {
                let w = (self.limit - self.len) / step.max(1e-12);
                let end = self.last() + (q - self.last()) * w;
                self.pts.push(end);
                self.len = self.limit;
                return;
            }
            self.pts.push(q);
            self.len += step;
        }
    }
}

impl World {
    /// The nearest point of the trail network to `p`, with the trail's heading there (along the
    /// direction closer to `heading`, radians).
    pub fn nearest_trail_point(&self, p: Point2<f64>, heading: f64) -> (Point2<f64>, f64) {
        match self.nearest_edge(p) {
            Some((e, k, s)) => {
                let (a, b) = (e.pts[k], e.pts[k + 1]);
                let q = a + (b - a) * s;
                let mut yaw = (b.y - a.y).atan2(b.x - a.x);
                if Vector2::new(yaw.cos(), yaw.sin())
                    .dot(&Vector2::new(heading.cos(), heading.sin()))
                    < 0.0
                {
                    yaw += std::f64::consts::PI;
                }
                (q, gridmap::pose::wrap_angle(yaw))
            }
            None => (p, heading),
        }
    }

    /// The trail edge, segment index and segment parameter nearest to `p`.
    fn nearest_edge(&self, p: Point2<f64>) -> Option<(Edge, usize, f64)> {
        let s = self.terrain.p.trail_spacing;
        let mut best: Option<(f64, Edge, usize, f64)> = None;
        for e in self.terrain.edges_in(p, p, s) {
            for k in 0..e.pts.len() - 1 {
                let (d, t) = segment_distance(p, e.pts[k], e.pts[k + 1]);
                if best.as_ref().is_none_or(|b| d < b.0) {
                    best = Some((d, e.clone(), k, t));
                }
            }
        }
        best.map(|(_, e, k, t)| (e, k, t))
    }

    /// A deterministic route of `length_m` metres from `start`, initially heading `heading`
    /// (radians): points at most 2 m apart, starting at `start` for cross-country routes and at
    /// the nearest trail point for trail routes.
    pub fn route(
        &self,
        kind: RouteKind,
        start: Point2<f64>,
        heading: f64,
        length_m: f64,
    ) -> Result<Vec<Point2<f64>>, WorldError> {
        if !(length_m.is_finite() && length_m > 0.0 && length_m <= 1e6) {
            return Err(WorldError::InvalidArgument(format!(
                "route length {length_m} m: it must be positive and at most 1000 km"
            )));
        }
        if !(start.x.is_finite() && start.y.is_finite() && heading.is_finite()) {
            return Err(WorldError::InvalidArgument(format!(
                "route start {start:?} / heading {heading}: they must be finite"
            )));
        }
        match kind {
            RouteKind::Trail => self.trail_route(start, heading, length_m),
            RouteKind::CrossCountry => self.cross_country_route(start, heading, length_m),
        }
    }

    fn trail_route(
        &self,
        start: Point2<f64>,
        heading: f64,
        length_m: f64,
    ) -> Result<Vec<Point2<f64>>, WorldError> {
        let (e, k, s) = self
            .nearest_edge(start)
            .ok_or_else(|| WorldError::Route("no trail near the start".into()))?;
        let (a, b) = (e.pts[k], e.pts[k + 1]);
        let q = a + (b - a) * s;
        let forward = (b - a).dot(&Vector2::new(heading.cos(), heading.sin())) >= 0.0;
        let mut line = Polyline::new(q, length_m);
        // Finish the current edge towards the chosen end node.
        let (mut from, mut to) = if forward { (e.a, e.b) } else { (e.b, e.a) };
        if forward {
            for p in &e.pts[k + 1..] {
                line.push(*p);
            }
        } else {
            for p in e.pts[..=k].iter().rev() {
                line.push(*p);
            }
        }
        let mut step = 0i64;
        while !line.done() {
            let n = line.pts.len();
            let dir = if n >= 2 {
                (line.pts[n - 1] - line.pts[n - 2]).normalize()
            } else {
                Vector2::new(heading.cos(), heading.sin())
            };
            let mut options: Vec<Edge> = self
                .terrain
                .links(to)
                .into_iter()
                .filter(|&m| m != from)
                .map(|m| self.terrain.edge(to, m))
                .collect();
            if options.is_empty() {
                options.push(self.terrain.edge(to, from));
            }
            let h = hash(self.terrain.seed, &[31, to.0, to.1, step]);
            // Mostly the straightest continuation, sometimes a turn.
            let pick = if unit(h) < 0.6 {
                let mut best = 0;
                let mut best_dot = f64::NEG_INFINITY;
                for (i, o) in options.iter().enumerate() {
                    let dd = (o.pts[2] - o.pts[0]).normalize().dot(&dir);
                    if dd > best_dot {
                        best_dot = dd;
                        best = i;
                    }
                }
                best
            } else {
                (h >> 40) as usize % options.len()
            };
            let next = &options[pick];
            for p in &next.pts[1..] {
                line.push(*p);
            }
            from = to;
            to = next.b;
            step += 1;
        }
        Ok(line.pts)
    }

    fn cross_country_route(
        &self,
        start: Point2<f64>,
        heading: f64,
        length_m: f64,
    ) -> Result<Vec<Point2<f64>>, WorldError> {
        let mut line = Polyline::new(start, length_m);
        let phase = unit(hash(self.terrain.seed, &[32])) * std::f64::consts::TAU;
        let max_legs = (length_m / (0.5 * LEG)).ceil() as usize + 8;
        let mut leg = 0usize;
        while !line.done() {
            if leg > max_legs {
                return Err(WorldError::Route(format!(
                    "cross-country route stuck after {:.0} m",
                    line.len
                )));
            }
            let pos = line.last();
            let mut planned = None;
            // Meander around the heading; if the way ahead is closed, swing further aside.
            let wander = 0.45 * (0.7 * leg as f64 + phase).sin();
            // Then shorter legs, to feel along a wash or cliff band for a way through.
            'legs: for dist in [LEG, 0.5 * LEG] {
                for swing in [0.0, 0.5, -0.5, 1.0, -1.0, 1.6, -1.6, 2.2, -2.2, 3.1] {
                    let yaw = heading + wander + swing;
                    let target = pos + Vector2::new(yaw.cos(), yaw.sin()) * dist;
                    if let Some(path) = self.plan_leg(pos, target)? {
                        planned = Some(path);
                        break 'legs;
                    }
                }
            }
            let path = planned.ok_or_else(|| {
                WorldError::Route(format!(
                    "boxed in by hazards at ({:.1}, {:.1})",
                    pos.x, pos.y
                ))
            })?;
            for p in path.into_iter().skip(1) {
                line.push(p);
            }
            leg += 1;
        }
        Ok(line.pts)
    }

    /// A* from `from` to (near) `to` on the truth risk map around both, avoiding hazard cells
    /// grown by [`CLEARANCE`]; `None` when no free goal or path exists.
    fn plan_leg(
        &self,
        from: Point2<f64>,
        to: Point2<f64>,
    ) -> Result<Option<Vec<Point2<f64>>>, WorldError> {
        let res = 0.5;
        let mid = Point2::new(0.5 * (from.x + to.x), 0.5 * (from.y + to.y));
        let geom = GridGeometry::square(
            LEG + 26.0,
            res,
            PlanarPose::new(mid.x, mid.y, 0.0, 0.0),
            MapFrame::YawFixed,
        )?;
        let map = self.truth_map(&geom)?;
        let risk = map.layer("risk")?;
        let hazard = map.layer("hazard")?;
        let (rows, cols) = (geom.rows(), geom.cols());
        let rad = (CLEARANCE / res).ceil() as isize;
        let mut blocked = vec![false; rows * cols];
        for r in 0..rows {
            for c in 0..cols {
                if hazard[r * cols + c] < 0.5 && risk[r * cols + c].is_finite() {
                    continue;
                }
                for dr in -rad..=rad {
                    for dc in -rad..=rad {
                        if dr * dr + dc * dc > rad * rad {
                            continue;
                        }
                        let (rr, cc) = (r as isize + dr, c as isize + dc);
                        if rr >= 0 && cc >= 0 && (rr as usize) < rows && (cc as usize) < cols {
                            blocked[rr as usize * cols + cc as usize] = true;
                        }
                    }
                }
            }
        }
        let (Some((sr, sc)), Some((tr, tc))) = (geom.world_to_cell(from), geom.world_to_cell(to))
        else {
            return Ok(None);
        };
        // The free cell nearest the target, within 6 m.
        let mut goal = None;
        let search = (6.0 / res) as isize;
        'outer: for ring in 0..=search {
            for dr in -ring..=ring {
                for dc in -ring..=ring {
                    if dr.abs().max(dc.abs()) != ring {
                        continue;
                    }
                    let (rr, cc) = (tr as isize + dr, tc as isize + dc);
                    if rr >= 0 && cc >= 0 && (rr as usize) < rows && (cc as usize) < cols {
                        let i = rr as usize * cols + cc as usize;
                        if !blocked[i] {
                            goal = Some(i);
                            break 'outer;
                        }
                    }
                }
            }
        }
        let Some(goal) = goal else { return Ok(None) };
        let start = sr * cols + sc;
        let (gr, gc) = ((goal / cols) as f64, (goal % cols) as f64);
        let heur = |i: usize| ((i / cols) as f64 - gr).hypot((i % cols) as f64 - gc);
        let mut g = vec![f64::INFINITY; rows * cols];
        let mut parent = vec![usize::MAX; rows * cols];
        let mut open = BinaryHeap::new();
        g[start] = 0.0;
        open.push(Reverse((heur(start).to_bits(), start)));
        let mut found = false;
        while let Some(Reverse((_, i))) = open.pop() {
            if i == goal {
                found = true;
                break;
            }
            let (r, c) = ((i / cols) as isize, (i % cols) as isize);
            for (dr, dc) in [
                (-1, -1),
                (-1, 0),
                (-1, 1),
                (0, -1),
                (0, 1),
                (1, -1),
                (1, 0),
                (1, 1),
            ] {
                let (rr, cc) = (r + dr, c + dc);
                if rr < 0 || cc < 0 || rr as usize >= rows || cc as usize >= cols {
                    continue;
                }
                let j = rr as usize * cols + cc as usize;
                if blocked[j] && j != goal {
                    continue;
                }
                let step = if dr != 0 && dc != 0 {
                    std::f64::consts::SQRT_2
                } else {
                    1.0
                };
                let rk = f64::from(risk[j]).clamp(0.0, 1.0);
                let ng = g[i] + step * (1.0 + 4.0 * rk);
                if ng < g[j] {
                    g[j] = ng;
                    parent[j] = i;
                    open.push(Reverse(((ng + heur(j)).to_bits(), j)));
                }
            }
        }
        if !found {
            return Ok(None);
        }
        let mut cells = vec![goal];
        while let Some(&last) = cells.last() {
            if last == start {
                break;
            }
            cells.push(parent[last]);
        }
        cells.reverse();
        let mut pts: Vec<Point2<f64>> = cells
            .iter()
            .map(|&i| geom.cell_center_world(i / cols, i % cols))
            .collect();
        pts[0] = from;
        // Two passes of a 3-point average take the 45° stair steps out of the cell path.
        for _ in 0..2 {
            let prev = pts.clone();
            for k in 1..pts.len().saturating_sub(1) {
                pts[k] =
                    Point2::from((prev[k - 1].coords + prev[k].coords + prev[k + 1].coords) / 3.0);
            }
        }
        Ok(Some(pts))
    }
}
