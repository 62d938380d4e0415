//! Partial fusion results on the lattice and the cell kernels of Algorithm 1's `Fusion`.
//!
//! A [`FusedPatch`] holds the fusion of a time-ordered run of maps over a lattice rectangle:
//! elevation = minimum (`+inf` = none yet), reliability = maximum (0 = none), traversability =
//! the latest measurement whose reliability passed the confidence threshold (NaN = none yet).
//! All three rules are associative, so fusing patches of consecutive runs in time order gives
//! bit for bit what fusing their maps one by one gives: min and max keep the earliest of equal
//! values (`if new < acc`), and the later run's traversability wins wherever it has one.
//!
//! With the transient-obstacle filter on, a patch also holds a per-cell summary of the order of
//! its reliable free and obstacle measurements ([`TRANSIENT_OBSTACLE`], [`TRANSIENT_FREE_BEFORE`],
//! [`TRANSIENT_FREE_AFTER`]) and the latest reliable free traversability; see
//! [`fold_patch_transient_row`] for why that summary is associative too.

use rayon::prelude::*;

use crate::lattice::CellRect;

/// Lattice rows per parallel task while accumulating: a strip of the accumulator (three layers
/// of ~700 cells x 8 rows ≈ 70 KB) stays in L2 while every piece streams through it once.
const STRIP_ROWS: usize = 8;

/// Which measurements count, from the configuration (paper Section III-C).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct FusionRules {
    /// A traversability value counts where the same map's reliability is at least this.
    pub traversability_min_reliability: f32,
    /// An elevation value counts where the reliability is at least this (`None`: every known
    /// elevation counts, as in the paper).
    pub elevation_min_reliability: Option<f32>,
    /// The transient-obstacle filter's classes (`None`: filter off, no summary kept).
    pub transient: Option<TransientRules>,
}

/// How the transient-obstacle filter classifies a reliable traversability measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct TransientRules {
    /// Free: traversability below this.
    pub free_max: f32,
    /// Obstacle: traversability at least this (the fatal risk value).
    pub obstacle_min: f32,
}

/// Summary bit: the run holds a reliable obstacle measurement.
pub(crate) const TRANSIENT_OBSTACLE: u8 = 1;
/// Summary bit: a reliable free measurement before the run's first obstacle (any free one when
/// the run holds no obstacle).
pub(crate) const TRANSIENT_FREE_BEFORE: u8 = 2;
/// Summary bit: a reliable free measurement after the run's first obstacle.
pub(crate) const TRANSIENT_FREE_AFTER: u8 = 4;

/// One input map's three layers placed on the lattice.
#[derive(Debug, Clone, Copy)]
pub(crate) struct MapView<'a> {
    pub rect: CellRect,
    pub elevation: &'a [f32],
    pub reliability: &'a [f32],
    pub traversability: &'a [f32],
    /// Height of the map frame's origin: elevations become odometry heights.
    pub dz: f32,
    /// When the map was made.
    pub stamp_ns: u64,
}

/// Something to fuse into an accumulator: a raw map or an earlier partial result.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Piece<'a> {
    Map(MapView<'a>, FusionRules),
    Patch(&'a FusedPatch),
}

impl Piece<'_> {
    fn rect(&self) -> CellRect {
        match self {
            Piece::Map(m, _) => m.rect,
            Piece::Patch(p) => p.rect,
        }
    }
}

/// The fusion of a run of maps over a lattice rectangle.
#[derive(Debug, Clone)]
pub(crate) struct FusedPatch {
    pub rect: CellRect,
    pub elevation: Vec<f32>,
    pub reliability: Vec<f32>,
    pub traversability: Vec<f32>,
    /// Transient-filter summary bits per cell (empty when the filter is off).
    pub transient: Vec<u8>,
    /// Latest reliable free traversability per cell, NaN = none (empty when the filter is off).
    pub latest_free: Vec<f32>,
    /// Whether this patch keeps the transient-filter layers.
    pub keeps_transient: bool,
    /// Cells any fused piece touched (the rest still holds the defaults).
    pub data_rect: Option<CellRect>,
    /// Stamps of the first and last fused map.
    pub first_ns: u64,
    pub last_ns: u64,
    /// Maps fused.
    pub maps: usize,
}

impl Default for FusedPatch {
    fn default() -> Self {
        Self::empty(CellRect {
            col0: 0,
            row0: 0,
            cols: 0,
            rows: 0,
        })
    }
}

impl FusedPatch {
    /// A patch holding the defaults everywhere, without the transient-filter layers.
    pub fn empty(rect: CellRect) -> Self {
        Self::empty_with(rect, false)
    }

    /// A patch holding the defaults everywhere; `transient`: with the transient-filter layers
    /// (allocated only then, so the filter costs nothing when off).
    pub fn empty_with(rect: CellRect, transient: bool) -> Self {
        let n = rect.len();
        let m = if transient { n } else { 0 };
        Self {
            rect,
            elevation: vec![f32::INFINITY; n],
            reliability: vec![0.0; n],
            traversability: vec![f32::NAN; n],
            transient: vec![0; m],
            latest_free: vec![f32::NAN; m],
            keeps_transient: transient,
            data_rect: None,
            first_ns: u64::MAX,
            last_ns: 0,
            maps: 0,
        }
    }

    /// Every cell of `rect` back to the defaults, reusing the buffers.
    pub fn reset(&mut self, rect: CellRect) {
        let n = rect.len();
        for (v, fill) in [
            (&mut self.elevation, f32::INFINITY),
            (&mut self.reliability, 0.0),
            (&mut self.traversability, f32::NAN),
        ] {
            v.clear();
            v.resize(n, fill);
        }
        let m = if self.keeps_transient { n } else { 0 };
        self.transient.clear();
        self.transient.resize(m, 0);
        self.latest_free.clear();
        self.latest_free.resize(m, f32::NAN);
        self.rect = rect;
        self.data_rect = None;
        self.first_ns = u64::MAX;
        self.last_ns = 0;
        self.maps = 0;
    }

    /// Heap bytes held.
    pub fn bytes(&self) -> usize {
        (self.elevation.capacity()
            + self.reliability.capacity()
            + self.traversability.capacity()
            + self.latest_free.capacity())
            * std::mem::size_of::<f32>()
            + self.transient.capacity()
    }

    /// Grows the rectangle (keeping the data) so that it covers `rect`, with `margin` spare
    /// cells on every side so that a vehicle driving on does not reallocate at every map.
    pub fn ensure_covers(&mut self, rect: &CellRect, margin: usize) {
        if self.rect.contains(rect) {
            return;
        }
        let grown = self.rect.union(&rect.expanded(margin));
        self.reshape(grown);
    }

    /// Shrinks the rectangle to the cells that hold data, releasing the rest.
    pub fn crop_to_data(&mut self) {
        let target = self.data_rect.unwrap_or(CellRect {
            col0: self.rect.col0,
            row0: self.rect.row0,
            cols: 0,
            rows: 0,
        });
        if target != self.rect {
            self.reshape(target);
        }
    }

    /// Moves the data onto another rectangle; cells outside the old one get the defaults.
    fn reshape(&mut self, target: CellRect) {
        let mut out = FusedPatch::empty_with(target, self.keeps_transient);
        if let Some(common) = self.rect.intersect(&target) {
            for row in common.row0..common.row_end() {
                let src = self.offset(row, common.col0);
                let dst = out.offset(row, common.col0);
                let w = common.cols;
                out.elevation[dst..dst + w].copy_from_slice(&self.elevation[src..src + w]);
                out.reliability[dst..dst + w].copy_from_slice(&self.reliability[src..src + w]);
                out.traversability[dst..dst + w]
                    .copy_from_slice(&self.traversability[src..src + w]);
                if self.keeps_transient {
                    out.transient[dst..dst + w].copy_from_slice(&self.transient[src..src + w]);
                    out.latest_free[dst..dst + w].copy_from_slice(&self.latest_free[src..src + w]);
                }
            }
        }
        out.data_rect = self.data_rect.and_then(|d| d.intersect(&target));
        out.first_ns = self.first_ns;
        out.last_ns = self.last_ns;
        out.maps = self.maps;
        *self = out;
    }

    /// Index of lattice cell `(row, col)` inside the patch (which must hold it).
    #[inline]
    fn offset(&self, row: i64, col: i64) -> usize {
        (row - self.rect.row0) as usize * self.rect.cols + (col - self.rect.col0) as usize
    }

    /// Fuses `pieces`, given in increasing time, into this patch over the cells it covers.
    pub fn accumulate(&mut self, pieces: &[Piece<'_>]) {
        let rect = self.rect;
        if rect.is_empty() {
            return;
        }
        let chunk = rect.cols * STRIP_ROWS;
        // One strip of the accumulator: every piece folded into it in time order.
        let strip_body = |strip: usize,
                          elev: &mut [f32],
                          rel: &mut [f32],
                          trav: &mut [f32],
                          mut tf: Option<(&mut [u8], &mut [f32])>| {
            let strip_rect = CellRect {
                col0: rect.col0,
                row0: rect.row0 + (strip * STRIP_ROWS) as i64,
                cols: rect.cols,
                rows: elev.len() / rect.cols,
            };
            for piece in pieces {
                let prect = piece.rect();
                let Some(common) = strip_rect.intersect(&prect) else {
                    continue;
                };
                let w = common.cols;
                for row in common.row0..common.row_end() {
                    let a = (row - strip_rect.row0) as usize * rect.cols
                        + (common.col0 - rect.col0) as usize;
                    let b = (row - prect.row0) as usize * prect.cols
                        + (common.col0 - prect.col0) as usize;
                    let acc = (&mut elev[a..a + w], &mut rel[a..a + w], &mut trav[a..a + w]);
                    match piece {
                        Piece::Map(m, rules) => {
                            let src = (
                                &m.elevation[b..b + w],
                                &m.reliability[b..b + w],
                                &m.traversability[b..b + w],
                            );
                            fold_map_row(acc, src, m.dz, rules);
                            if let (Some((flags, free)), Some(tr)) = (tf.as_mut(), rules.transient)
                            {
                                fold_map_transient_row(
                                    (&mut flags[a..a + w], &mut free[a..a + w]),
                                    (src.1, src.2),
                                    rules.traversability_min_reliability,
                                    &tr,
                                );
                            }
                        }
                        Piece::Patch(p) => {
                            fold_patch_row(
                                acc,
                                (
                                    &p.elevation[b..b + w],
                                    &p.reliability[b..b + w],
                                    &p.traversability[b..b + w],
                                ),
                            );
                            // Patches of one fusion all keep the layers or none does.
                            if let Some((flags, free)) = tf.as_mut()
                                && p.keeps_transient
                            {
                                fold_patch_transient_row(
                                    (&mut flags[a..a + w], &mut free[a..a + w]),
                                    (&p.transient[b..b + w], &p.latest_free[b..b + w]),
                                );
                            }
                        }
                    }
                }
            }
        };
        let base = self
            .elevation
            .par_chunks_mut(chunk)
            .zip(self.reliability.par_chunks_mut(chunk))
            .zip(self.traversability.par_chunks_mut(chunk))
            .enumerate();
        if self.keeps_transient {
            base.zip(self.transient.par_chunks_mut(chunk))
                .zip(self.latest_free.par_chunks_mut(chunk))
                .for_each(|(((strip, ((elev, rel), trav)), flags), free)| {
                    strip_body(strip, elev, rel, trav, Some((flags, free)))
                });
        } else {
            base.for_each(|(strip, ((elev, rel), trav))| strip_body(strip, elev, rel, trav, None));
        }
        for piece in pieces {
            let touched = match piece {
                Piece::Map(m, _) => Some(m.rect),
                Piece::Patch(p) => p.data_rect,
            };
            if let Some(common) = touched.and_then(|t| t.intersect(&rect)) {
                self.data_rect = Some(self.data_rect.map_or(common, |d| d.union(&common)));
            }
            let (first, last, maps) = match piece {
                Piece::Map(m, _) => (m.stamp_ns, m.stamp_ns, 1),
                Piece::Patch(p) => (p.first_ns, p.last_ns, p.maps),
            };
            if maps > 0 {
                self.first_ns = self.first_ns.min(first);
                self.last_ns = self.last_ns.max(last);
            }
            self.maps += maps;
        }
    }

    /// Fuses one map (made after everything fused so far).
    pub fn accumulate_map(&mut self, map: MapView<'_>, rules: FusionRules) {
        self.accumulate(&[Piece::Map(map, rules)]);
    }
}

type RowMut<'a> = (&'a mut [f32], &'a mut [f32], &'a mut [f32]);
type Row<'a> = (&'a [f32], &'a [f32], &'a [f32]);

/// Algorithm 1's `Fusion` of one raw map row into the accumulator.
#[inline]
fn fold_map_row(acc: RowMut<'_>, src: Row<'_>, dz: f32, rules: &FusionRules) {
    match rules.elevation_min_reliability {
        None => fold_map_row_gated::<false>(acc, src, dz, 0.0, rules),
        Some(g) => fold_map_row_gated::<true>(acc, src, dz, g, rules),
    }
}

#[inline]
fn fold_map_row_gated<const GATE_ELEVATION: bool>(
    (ae, ar, at): RowMut<'_>,
    (se, sr, st): Row<'_>,
    dz: f32,
    elevation_gate: f32,
    rules: &FusionRules,
) {
    let thr = rules.traversability_min_reliability;
    for k in 0..ae.len() {
        let (e, r, t) = (se[k], sr[k], st[k]);
        // NaN compares false everywhere below, so unknown values never win.
        let v = e + dz;
        if (!GATE_ELEVATION || r >= elevation_gate) && v < ae[k] {
            ae[k] = v;
        }
        if r > ar[k] {
            ar[k] = r;
        }
        if r >= thr && !t.is_nan() {
            at[k] = t;
        }
    }
}

/// The transient-filter summary of one raw map row folded into the accumulator's: a reliable
/// free measurement sets "free before" or, once an obstacle was seen, "free after" and becomes
/// the latest free value; a reliable obstacle sets "obstacle".
#[inline]
fn fold_map_transient_row(
    (af, al): (&mut [u8], &mut [f32]),
    (sr, st): (&[f32], &[f32]),
    min_reliability: f32,
    rules: &TransientRules,
) {
    for k in 0..af.len() {
        let (r, t) = (sr[k], st[k]);
        // The same "reliable" as the traversability rule; NaN is neither free nor an obstacle.
        let reliable = r >= min_reliability && !t.is_nan();
        if !reliable {
            continue;
        }
        if t < rules.free_max {
            af[k] |= if af[k] & TRANSIENT_OBSTACLE != 0 {
                TRANSIENT_FREE_AFTER
            } else {
                TRANSIENT_FREE_BEFORE
            };
            al[k] = t;
        } else if t >= rules.obstacle_min {
            af[k] |= TRANSIENT_OBSTACLE;
        }
    }
}

/// Folds a later run's transient summary into an earlier run's. With `O`, `B`, `A` the bits
/// obstacle, free before the first obstacle (any free without one) and free after it:
/// if the earlier run holds an obstacle, its first obstacle is the whole's, so the later run's
/// frees (`B | A`) are all "after": `O₁ B₁ (A₁ | B₂ | A₂)`; otherwise the earlier run holds only
/// frees and the later run's first obstacle is the whole's: `(O₂, B₁ | B₂, A₂)`, a plain OR.
/// This is the usual "before/after the first event" monoid, so the fold is associative, and a
/// block's summary equals its maps' folded one by one (the patch tests check it exhaustively).
/// The latest free value is "latest wins", like the traversability.
#[inline]
fn fold_patch_transient_row((af, al): (&mut [u8], &mut [f32]), (sf, sl): (&[u8], &[f32])) {
    for k in 0..af.len() {
        let (a, b) = (af[k], sf[k]);
        af[k] = if a & TRANSIENT_OBSTACLE != 0 {
            if b & (TRANSIENT_FREE_BEFORE | TRANSIENT_FREE_AFTER) != 0 {
                a | TRANSIENT_FREE_AFTER
            } else {
                a
            }
        } else {
            a | b
        };
        if !sl[k].is_nan() {
            al[k] = sl[k];
        }
    }
}

/// Fuses a later partial result into an earlier one.
#[inline]
fn fold_patch_row((ae, ar, at): RowMut<'_>, (se, sr, st): Row<'_>) {
    for k in 0..ae.len() {
        let (e, r, t) = (se[k], sr[k], st[k]);
        if e < ae[k] {
            ae[k] = e;
        }
        if r > ar[k] {
            ar[k] = r;
        }
        if !t.is_nan() {
            at[k] = t;
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    const RULES: FusionRules = FusionRules {
        traversability_min_reliability: 0.5,
        elevation_min_reliability: None,
        transient: None,
    };

    fn rect(col0: i64, row0: i64, cols: usize, rows: usize) -> CellRect {
        CellRect {
            col0,
            row0,
            cols,
            rows,
        }
    }

    #[test]
    fn grow_and_crop_keep_values() {
        let mut p = FusedPatch::empty(rect(0, 0, 2, 2));
        let e = [1.0, 2.0, 3.0, 4.0];
        let r = [1.0; 4];
        let t = [0.1, 0.2, 0.3, 0.4];
        let view = MapView {
            rect: rect(0, 0, 2, 2),
            elevation: &e,
            reliability: &r,
            traversability: &t,
            dz: 0.0,
            stamp_ns: 5,
        };
        p.accumulate_map(view, RULES);
        p.ensure_covers(&rect(3, 3, 1, 1), 2);
        assert!(p.rect.contains(&rect(1, 1, 5, 5)) && p.rect.contains(&rect(0, 0, 2, 2)));
        p.crop_to_data();
        assert_eq!(p.rect, rect(0, 0, 2, 2));
        assert_eq!(p.elevation, e);
        assert_eq!(p.traversability, t);
        assert_eq!((p.first_ns, p.last_ns, p.maps), (5, 5, 1));
    }

    #[test]
    fn patches_fold_like_their_maps() {
        // Three one-row maps; fusing (m0, m1) then m2 equals fusing all three one by one.
        let e = [[3.0, f32::NAN, 0.0], [2.0, 1.0, -0.0], [2.5, f32::NAN, 0.0]];
        let r = [[0.9, 0.2, 1.0], [0.4, 0.6, 0.7], [0.6, f32::NAN, 0.1]];
        let t = [[0.1, 0.9, 0.5], [0.7, f32::NAN, 0.6], [0.3, 0.2, 0.4]];
        let view = |k: usize| MapView {
            rect: rect(0, 0, 3, 1),
            elevation: &e[k],
            reliability: &r[k],
            traversability: &t[k],
            dz: 0.0,
            stamp_ns: k as u64,
        };
        let mut direct = FusedPatch::empty(rect(0, 0, 3, 1));
        for k in 0..3 {
            direct.accumulate_map(view(k), RULES);
        }
        let mut first = FusedPatch::empty(rect(0, 0, 3, 1));
        first.accumulate_map(view(0), RULES);
        first.accumulate_map(view(1), RULES);
        let mut last = FusedPatch::empty(rect(0, 0, 3, 1));
        last.accumulate_map(view(2), RULES);
        let mut blocks = FusedPatch::empty(rect(0, 0, 3, 1));
        blocks.accumulate(&[Piece::Patch(&first), Piece::Patch(&last)]);
        for (a, b) in [
            (&direct.elevation, &blocks.elevation),
            (&direct.reliability, &blocks.reliability),
            (&direct.traversability, &blocks.traversability),
        ] {
            let bits = |v: &Vec<f32>| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(a), bits(b));
        }
        assert_eq!(direct.elevation[0], 2.0);
        // +0 came first: equal values keep the earliest, in both orders of folding.
        assert!(direct.elevation[2] == 0.0 && direct.elevation[2].is_sign_positive());
        assert_eq!(direct.reliability, vec![0.9, 0.6, 1.0]);
        // Cell 0: the latest reliable map is m2 (0.6 ≥ 0.5); cell 1: m1 has no value, m2 no
        // reliability, so m0's 0.9 (reliability 0.2) never counted; cell 2: m1 (0.7).
        assert_eq!(direct.traversability[0], 0.3);
        assert!(direct.traversability[1].is_nan());
        assert_eq!(direct.traversability[2], 0.6);
        assert_eq!((blocks.first_ns, blocks.last_ns, blocks.maps), (0, 2, 3));
    }

    /// The transient summary of a one-cell run straight from its definition.
    fn summary_by_definition(seq: &[(f32, f32)], rules: &FusionRules) -> (u8, u32) {
        let tr = rules.transient.unwrap();
        let reliable =
            |&(r, t): &(f32, f32)| r >= rules.traversability_min_reliability && !t.is_nan();
        let free = |m: &(f32, f32)| reliable(m) && m.1 < tr.free_max;
        let obstacle = |m: &(f32, f32)| reliable(m) && m.1 >= tr.obstacle_min;
        let first = seq.iter().position(obstacle);
        let mut bits = 0;
        if first.is_some() {
            bits |= TRANSIENT_OBSTACLE;
        }
        let split = first.unwrap_or(seq.len());
        if seq[..split].iter().any(free) {
            bits |= TRANSIENT_FREE_BEFORE;
        }
        if seq[split..].iter().any(free) {
            bits |= TRANSIENT_FREE_AFTER;
        }
        let latest = seq.iter().rev().find(|m| free(m)).map_or(f32::NAN, |m| m.1);
        (bits, latest.to_bits())
    }

    #[test]
    fn transient_summary_is_associative_exhaustively() {
        // Every sequence of up to 5 measurements of one cell from {free .1, free .2, obstacle,
        // medium, unreliable free, unknown}, fused map by map, and cut into three runs at every
        // pair of points, fused run by run: the same summary, equal to the definition.
        let rules = FusionRules {
            transient: Some(TransientRules {
                free_max: 0.3,
                obstacle_min: 0.7,
            }),
            ..RULES
        };
        let alphabet = [
            (0.9f32, 0.1f32),
            (0.6, 0.2),
            (0.8, 0.9),
            (0.9, 0.5),
            (0.1, 0.1),
            (f32::NAN, f32::NAN),
        ];
        let fuse = |seq: &[(f32, f32)]| {
            let mut p = FusedPatch::empty_with(rect(0, 0, 1, 1), true);
            for (k, &(r, t)) in seq.iter().enumerate() {
                let (e, r, t) = ([0.0f32], [r], [t]);
                p.accumulate_map(
                    MapView {
                        rect: rect(0, 0, 1, 1),
                        elevation: &e,
                        reliability: &r,
                        traversability: &t,
                        dz: 0.0,
                        stamp_ns: k as u64,
                    },
                    rules,
                );
            }
            p
        };
        let mut checked = 0;
        for len in 0..=5u32 {
            for code in 0..alphabet.len().pow(len) {
                let mut c = code;
                let seq: Vec<(f32, f32)> = (0..len)
                    .map(|_| {
                        let m = alphabet[c % alphabet.len()];
                        c /= alphabet.len();
                        m
                    })
                    .collect();
                let direct = fuse(&seq);
                let expected = summary_by_definition(&seq, &rules);
                assert_eq!(
                    (direct.transient[0], direct.latest_free[0].to_bits()),
                    expected,
                    "{seq:?}"
                );
                for i in 0..=seq.len() {
                    for j in i..=seq.len() {
                        let runs = [fuse(&seq[..i]), fuse(&seq[i..j]), fuse(&seq[j..])];
                        let mut acc = FusedPatch::empty_with(rect(0, 0, 1, 1), true);
                        acc.accumulate(&runs.each_ref().map(Piece::Patch));
                        assert_eq!(
                            (acc.transient[0], acc.latest_free[0].to_bits()),
                            expected,
                            "{seq:?} cut at {i}, {j}"
                        );
                        assert_eq!(
                            acc.traversability[0].to_bits(),
                            direct.traversability[0].to_bits()
                        );
                        checked += 1;
                    }
                }
            }
        }
        assert!(checked > 100_000, "{checked}");
    }

    #[test]
    fn transient_layers_survive_grow_and_crop_and_cost_nothing_when_off() {
        let off = FusedPatch::empty(rect(0, 0, 4, 4));
        assert!(off.transient.is_empty() && off.latest_free.is_empty());
        assert_eq!(off.bytes(), 16 * 12);
        let mut p = FusedPatch::empty_with(rect(0, 0, 2, 1), true);
        assert_eq!(p.bytes(), 2 * 17);
        let rules = FusionRules {
            transient: Some(TransientRules {
                free_max: 0.3,
                obstacle_min: 0.7,
            }),
            ..RULES
        };
        for (k, t) in [[0.1f32, 0.9], [0.9, 0.2]].iter().enumerate() {
            let (e, r) = ([0.0f32; 2], [1.0f32; 2]);
            p.accumulate_map(
                MapView {
                    rect: rect(0, 0, 2, 1),
                    elevation: &e,
                    reliability: &r,
                    traversability: t,
                    dz: 0.0,
                    stamp_ns: k as u64,
                },
                rules,
            );
        }
        let want = (p.transient.clone(), p.latest_free.clone());
        assert_eq!(
            want.0,
            vec![
                TRANSIENT_OBSTACLE | TRANSIENT_FREE_BEFORE,
                TRANSIENT_OBSTACLE | TRANSIENT_FREE_AFTER
            ]
        );
        p.ensure_covers(&rect(5, 5, 1, 1), 2);
        p.crop_to_data();
        assert_eq!(p.rect, rect(0, 0, 2, 1));
        assert_eq!(p.transient, want.0);
        assert_eq!(p.latest_free, want.1);
    }
}
