//! Partial fusion results on the lattice and the cell kernels of Algorithm 1's `Fusion`.
//!
//! A [`FusedPatch`] holds the fusion of a time-ordered run of maps over a lattice rectangle:
//! elevation = minimum (`+inf` = none yet), reliability = maximum (0 = none), traversability =
//! the latest measurement whose reliability passed the confidence threshold (NaN = none yet).
//! All three rules are associative, so fusing patches of consecutive runs in time order gives
//! bit for bit what fusing their maps one by one gives: min and max keep the earliest of equal
//! values (`if new < acc`), and the later run's traversability wins wherever it has one.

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
}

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
    /// A patch holding the defaults everywhere.
    pub fn empty(rect: CellRect) -> Self {
        let n = rect.len();
        Self {
            rect,
            elevation: vec![f32::INFINITY; n],
            reliability: vec![0.0; n],
            traversability: vec![f32::NAN; n],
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
        self.rect = rect;
        self.data_rect = None;
        self.first_ns = u64::MAX;
        self.last_ns = 0;
        self.maps = 0;
    }

    /// Heap bytes held.
    pub fn bytes(&self) -> usize {
        (self.elevation.capacity() + self.reliability.capacity() + self.traversability.capacity())
            * std::mem::size_of::<f32>()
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
        let mut out = FusedPatch::empty(target);
        if let Some(common) = self.rect.intersect(&target) {
            for row in common.row0..common.row_end() {
                let src = self.offset(row, common.col0);
                let dst = out.offset(row, common.col0);
                let w = common.cols;
                out.elevation[dst..dst + w].copy_from_slice(&self.elevation[src..src + w]);
                out.reliability[dst..dst + w].copy_from_slice(&self.reliability[src..src + w]);
                out.traversability[dst..dst + w]
                    .copy_from_slice(&self.traversability[src..src + w]);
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
        self.elevation
            .par_chunks_mut(chunk)
            .zip(self.reliability.par_chunks_mut(chunk))
            .zip(self.traversability.par_chunks_mut(chunk))
            .enumerate()
            .for_each(|(strip, ((elev, rel), trav))| {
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
                            Piece::Map(m, rules) => fold_map_row(
                                acc,
                                (
                                    &m.elevation[b..b + w],
                                    &m.reliability[b..b + w],
                                    &m.traversability[b..b + w],
                                ),
                                m.dz,
                                rules,
                            ),
                            Piece::Patch(p) => fold_patch_row(
                                acc,
                                (
                                    &p.elevation[b..b + w],
                                    &p.reliability[b..b + w],
                                    &p.traversability[b..b + w],
                                ),
                            ),
                        }
                    }
                }
            });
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
}
