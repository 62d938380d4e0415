//! The rolling, vehicle-centred voxel map and the per-column extraction of elevation, obstacle
//! evidence, reliability and observation counts (see the crate docs for the formulas).

use rayon::prelude::*;
use sim::scene::SemanticClass;
use sim::world::class_obstacle_probabilities;

/// Number of semantic labels a voxel keeps evidence for (`SemanticClass` values 0..=13).
pub const NUM_CLASSES: usize = 14;

/// Label of a point no camera saw.
pub const UNLABELLED: u8 = u8::MAX;

/// One occupied voxel: decayed hit weight and decayed sum of hit heights above the voxel floor,
/// as of time `t`. Its decayed per-class votes live in the column's parallel `classes` vector:
/// the extraction walks every voxel of every column but reads votes only for the surface and
/// obstacle voxels, and 16-byte voxels keep that walk in cache.
#[derive(Debug, Clone, Copy)]
struct Voxel {
    iz: i32,
    t: f32,
    w: f32,
    sum_dz: f32,
    /// Decayed Σ of the votes (labelled hits), and of the votes weighted by the class's hard and
    /// soft obstacle probability: what the risk needs from the votes, kept hot.
    labelled: f32,
    hard: f32,
    soft: f32,
}

/// Decayed per-class votes of one voxel (same decay clock as the voxel).
type ClassVotes = [f32; NUM_CLASSES];

impl Voxel {
    /// Decay factor from the voxel's time to `t`.
    #[inline]
    fn decay(&self, t: f32, half_life: f32) -> f32 {
        if t <= self.t {
            1.0
        } else {
            exp2_neg((t - self.t) / half_life)
        }
    }
}

/// `2^(−x)` for `x ≥ 0` to a relative error below 2e-5: the integer part goes into the exponent
/// bits, the fraction through a degree-5 polynomial. Decay factors are taken for every voxel of
/// every column on every map; `f32::exp2` there cost about a fifth of the extraction.
#[inline]
fn exp2_neg(x: f32) -> f32 {
    if x.is_nan() {
        return f32::NAN;
    }
    if x >= 126.0 {
        return 0.0;
    }
    let i = x.round();
    // 2^(−x) = 2^(−i) · 2^(i − x), with i − x in [−0.5, 0.5]: the degree-5 Taylor series of
    // 2^f = e^(f ln 2) is then within 3e-6.
    let f = i - x;
    let p = 1.0
        + f * (std::f32::consts::LN_2
            + f * (0.240_226_5 + f * (0.055_504_1 + f * (0.009_618_1 + f * 0.001_333_4))));
    p * f32::from_bits(((127 - i as i32) as u32) << 23)
}

/// Voxels a column holds inline before it spills to the heap.
const INLINE_VOXELS: usize = 4;

/// A column's voxels: the first few inline in the column itself, so walking a row of columns
/// streams through one array instead of chasing a heap pointer per column (most columns hold
/// one to three voxels: the ground and what stands on it).
#[derive(Debug, Clone)]
struct VoxelVec {
    len: usize,
    inline: [Voxel; INLINE_VOXELS],
    spill: Vec<Voxel>,
}

impl Default for VoxelVec {
    fn default() -> Self {
        Self {
            len: 0,
            inline: [Voxel {
                iz: 0,
                t: 0.0,
                w: 0.0,
                sum_dz: 0.0,
                labelled: 0.0,
                hard: 0.0,
                soft: 0.0,
            }; INLINE_VOXELS],
            spill: Vec::new(),
        }
    }
}

impl VoxelVec {
    #[inline]
    fn as_slice(&self) -> &[Voxel] {
        if self.spill.is_empty() {
            &self.inline[..self.len]
        } else {
            &self.spill
        }
    }

    #[inline]
    fn as_mut_slice(&mut self) -> &mut [Voxel] {
        if self.spill.is_empty() {
            &mut self.inline[..self.len]
        } else {
            &mut self.spill
        }
    }

    fn len(&self) -> usize {
        self.as_slice().len()
    }

    fn insert(&mut self, i: usize, v: Voxel) {
        if self.spill.is_empty() && self.len < INLINE_VOXELS {
            self.inline.copy_within(i..self.len, i + 1);
            self.inline[i] = v;
            self.len += 1;
        } else {
            if self.spill.is_empty() {
                self.spill.extend_from_slice(&self.inline[..self.len]);
            }
            self.spill.insert(i, v);
        }
    }

    fn clear(&mut self) {
        self.len = 0;
        self.spill.clear();
    }

    fn truncate(&mut self, n: usize) {
        if self.spill.is_empty() {
            self.len = self.len.min(n);
        } else if n <= INLINE_VOXELS {
            self.inline[..n].copy_from_slice(&self.spill[..n]);
            self.len = n;
            self.spill = Vec::new();
        } else {
            self.spill.truncate(n);
        }
    }

    fn heap_bytes(&self) -> usize {
        self.spill.capacity() * std::mem::size_of::<Voxel>()
    }
}

/// One map column: its world cell key, its voxels sorted by height and their class votes.
#[derive(Debug, Clone, Default)]
struct Column {
    key: Option<(i32, i32)>,
    voxels: VoxelVec,
    classes: Vec<ClassVotes>,
}

/// A point ready for integration: world voxel indices, height above the voxel floor and label.
#[derive(Debug, Clone, Copy)]
pub(crate) struct MapPoint {
    pub(crate) ix: i32,
    pub(crate) iy: i32,
    pub(crate) iz: i32,
    pub(crate) dz: f32,
    pub(crate) label: u8,
}

/// Parameters of the column extraction.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ExtractParams {
    pub(crate) occupied_weight: f32,
    pub(crate) reference_radius_cells: usize,
    pub(crate) canopy_clearance_m: f32,
    pub(crate) obstacle_height_m: f32,
    pub(crate) unlabelled_hard: f32,
    pub(crate) reliability_points: f32,
}

/// What the extraction gives per output cell (row-major, NaN = unknown for elevation).
#[derive(Debug, Clone, Default)]
pub(crate) struct ColumnLayers {
    pub(crate) elevation: Vec<f32>,
    pub(crate) hard: Vec<f32>,
    pub(crate) soft: Vec<f32>,
    pub(crate) count: Vec<f32>,
    pub(crate) reliability: Vec<f32>,
}

/// The rolling voxel map: a square ring buffer of columns addressed by world cell modulo its
/// side, so moving the vehicle never copies data; a column whose key differs from the cell asked
/// for belongs to a cell that left the window and is reset on first write.
#[derive(Debug)]
pub struct VoxelMap {
    resolution: f64,
    side: usize,
    columns: Vec<Column>,
    half_life_s: f32,
    hard: [f32; NUM_CLASSES],
    soft: [f32; NUM_CLASSES],
}

impl VoxelMap {
    /// A map of `side x side` columns of `resolution` metres whose evidence halves every
    /// `half_life_s` seconds.
    pub(crate) fn new(resolution: f64, side: usize, half_life_s: f64) -> Self {
        let mut hard = [0.0; NUM_CLASSES];
        let mut soft = [0.0; NUM_CLASSES];
        for label in 0..NUM_CLASSES {
            if let Some(c) = SemanticClass::from_label(label as u8) {
                (hard[label], soft[label]) = class_obstacle_probabilities(c);
            }
        }
        Self {
            resolution,
            side,
            columns: vec![Column::default(); side * side],
            half_life_s: half_life_s.max(1e-3) as f32,
            hard,
            soft,
        }
    }

    /// Side of the ring buffer, columns.
    pub(crate) fn side(&self) -> usize {
        self.side
    }

    /// Number of occupied voxels held (any weight).
    pub fn voxel_count(&self) -> usize {
        self.columns.iter().map(|c| c.voxels.len()).sum()
    }

    /// Approximate heap bytes held by the map.
    pub fn heap_bytes(&self) -> usize {
        self.columns.len() * std::mem::size_of::<Column>()
            + self
                .columns
                .iter()
                .map(|c| {
                    c.voxels.heap_bytes() + c.classes.capacity() * std::mem::size_of::<ClassVotes>()
                })
                .sum::<usize>()
    }

    fn slot(&self, ix: i32, iy: i32) -> usize {
        let n = self.side as i32;
        (iy.rem_euclid(n) * n + ix.rem_euclid(n)) as usize
    }

    /// Adds points (all inside the current window) at time `t` seconds; columns are updated in
    /// parallel by ring-buffer row.
    pub(crate) fn integrate(&mut self, points: &[MapPoint], t: f32) {
        let n = self.side;
        // Counting sort of the points by ring row, so each row's columns are touched by one
        // thread.
        let mut starts = vec![0usize; n + 1];
        for p in points {
            starts[p.iy.rem_euclid(n as i32) as usize + 1] += 1;
        }
        for r in 0..n {
            starts[r + 1] += starts[r];
        }
        let mut fill = starts.clone();
        let mut sorted = vec![
            MapPoint {
                ix: 0,
                iy: 0,
                iz: 0,
                dz: 0.0,
                label: 0
            };
            points.len()
        ];
        for p in points {
            let r = p.iy.rem_euclid(n as i32) as usize;
            sorted[fill[r]] = *p;
            fill[r] += 1;
        }
        let half_life = self.half_life_s;
        let (hard_c, soft_c) = (&self.hard, &self.soft);
        self.columns
            .par_chunks_mut(n)
            .enumerate()
            .for_each(|(r, row)| {
                for p in &sorted[starts[r]..starts[r + 1]] {
                    let col = &mut row[p.ix.rem_euclid(n as i32) as usize];
                    if col.key != Some((p.ix, p.iy)) {
                        col.key = Some((p.ix, p.iy));
                        col.voxels.clear();
                        col.classes.clear();
                    }
                    let i = col.voxels.as_slice().partition_point(|v| v.iz < p.iz);
                    if i == col.voxels.len() || col.voxels.as_slice()[i].iz != p.iz {
                        col.voxels.insert(
                            i,
                            Voxel {
                                iz: p.iz,
                                t,
                                w: 0.0,
                                sum_dz: 0.0,
                                labelled: 0.0,
                                hard: 0.0,
                                soft: 0.0,
                            },
                        );
                        col.classes.insert(i, [0.0; NUM_CLASSES]);
                    }
                    let v = &mut col.voxels.as_mut_slice()[i];
                    let votes = &mut col.classes[i];
                    let f = v.decay(t, half_life);
                    if f < 1.0 {
                        v.w *= f;
                        v.sum_dz *= f;
                        v.labelled *= f;
                        v.hard *= f;
                        v.soft *= f;
                        votes.iter_mut().for_each(|c| *c *= f);
                    }
                    v.t = v.t.max(t);
                    v.w += 1.0;
                    v.sum_dz += p.dz;
                    let k = p.label as usize;
                    if k < NUM_CLASSES {
                        votes[k] += 1.0;
                        v.labelled += 1.0;
                        v.hard += hard_c[k];
                        v.soft += soft_c[k];
                    }
                }
            });
    }

    /// Drops voxels whose weight decayed below `min_weight` at time `t`, and the columns of
    /// cells outside the window centred on cell `(cx, cy)`, bounding the memory.
    pub(crate) fn prune(&mut self, t: f32, min_weight: f32, cx: i32, cy: i32) {
        let half_life = self.half_life_s;
        let half = (self.side / 2) as i32;
        self.columns.par_iter_mut().for_each(|col| {
            if let Some((ix, iy)) = col.key {
                if (ix - cx).abs() > half || (iy - cy).abs() > half {
                    col.key = None;
                    col.voxels = VoxelVec::default();
                    col.classes = Vec::new();
                    return;
                }
                let mut kept = 0;
                for i in 0..col.voxels.len() {
                    let v = col.voxels.as_slice()[i];
                    if v.w * v.decay(t, half_life) >= min_weight {
                        col.voxels.as_mut_slice()[kept] = v;
                        col.classes[kept] = col.classes[i];
                        kept += 1;
                    }
                }
                col.voxels.truncate(kept);
                col.classes.truncate(kept);
            }
        });
    }

    /// Extracts the layers of the `rows x cols` output window whose cell `(0, 0)` is world cell
    /// `(ix0, iy0)`, at time `t`.
    pub(crate) fn extract(
        &self,
        ix0: i32,
        iy0: i32,
        rows: usize,
        cols: usize,
        t: f32,
        p: &ExtractParams,
    ) -> ColumnLayers {
        let res = self.resolution as f32;
        let half_life = self.half_life_s;
        let column = |r: usize, c: usize| -> Option<&Column> {
            let (ix, iy) = (ix0 + c as i32, iy0 + r as i32);
            let col = &self.columns[self.slot(ix, iy)];
            (col.key == Some((ix, iy))).then_some(col)
        };
        let height = |v: &Voxel| v.iz as f32 * res + v.sum_dz / v.w;
        // Pass 1: the surface of every column: (lowest occupied voxel, first voxel above the
        // surface, height, weight).
        let mut surfaces: Vec<Option<(u32, u32, f32, f32)>> = vec![None; rows * cols];
        surfaces
            .par_chunks_mut(cols)
            .enumerate()
            .for_each(|(r, out)| {
                for (c, o) in out.iter_mut().enumerate() {
                    if let Some(col) = column(r, c) {
                        *o = surface(
                            col.voxels.as_slice(),
                            t,
                            half_life,
                            p.occupied_weight,
                            res,
                            f32::INFINITY,
                        )
                        .map(|(lowest, above, z, w)| (lowest as u32, above as u32, z, w));
                    }
                }
            });
        let lowest: Vec<f32> = surfaces
            .iter()
            .map(|s| s.map_or(f32::NAN, |(_, _, z, _)| z))
            .collect();
        // Pass 2: the ground reference, the lowest surface within the reference radius; voxels
        // more than the canopy clearance above it are overhang (canopy) and ignored.
        let reference = min_filter(&lowest, rows, cols, p.reference_radius_cells);
        // Pass 3: elevation, obstacle evidence, counts.
        let n = rows * cols;
        let mut out = ColumnLayers {
            elevation: vec![f32::NAN; n],
            hard: vec![0.0; n],
            soft: vec![0.0; n],
            count: vec![0.0; n],
            reliability: vec![0.0; n],
        };
        let semantics = |v: &Voxel, unlabelled_hard: f32| -> (f32, f32) {
            let labelled = v.labelled;
            let mut hard = 0.0;
            let mut soft = 0.0;
            if labelled > 0.0 {
                hard = v.hard / v.w.max(labelled);
                soft = v.soft / v.w.max(labelled);
            }
            let unlabelled = ((v.w - labelled) / v.w).clamp(0.0, 1.0);
            (
                (hard + unlabelled * unlabelled_hard).min(1.0),
                soft.min(1.0),
            )
        };
        out.elevation
            .par_chunks_mut(cols)
            .zip(out.hard.par_chunks_mut(cols))
            .zip(out.soft.par_chunks_mut(cols))
            .zip(out.count.par_chunks_mut(cols))
            .zip(out.reliability.par_chunks_mut(cols))
            .enumerate()
            .for_each(|(r, ((((elev, hard), soft), count), rel))| {
                for c in 0..cols {
                    let Some(col) = column(r, c) else { continue };
                    let z_ref = reference[r * cols + c];
                    if z_ref.is_nan() {
                        continue;
                    }
                    let ceiling = z_ref + p.canopy_clearance_m;
                    let Some((lowest, above, z0, w0)) = surfaces[r * cols + c] else {
                        continue;
                    };
                    if z0 > ceiling {
                        continue;
                    }
                    let above = above as usize;
                    // The surface's own class: a bush or a low rock is the ground here;
                    // unlabelled ground is not an obstacle.
                    let voxels = col.voxels.as_slice();
                    let (mut h, mut s) = semantics(&voxels[lowest as usize], 0.0);
                    let mut n_obs = w0;
                    for v in &voxels[above..] {
                        let w = v.w * v.decay(t, half_life);
                        if w < p.occupied_weight {
                            continue;
                        }
                        let z = height(v);
                        if z > ceiling {
                            break;
                        }
                        n_obs += w;
                        if z - z0 > p.obstacle_height_m {
                            let (vh, vs) = semantics(v, p.unlabelled_hard);
                            h = h.max(vh);
                            s = s.max(vs);
                        }
                    }
                    let surface = Some(z0);
                    if let Some(z) = surface {
                        elev[c] = z;
                        hard[c] = h;
                        soft[c] = s;
                        count[c] = n_obs;
                        rel[c] = 1.0 - (-n_obs / p.reliability_points.max(1e-3)).exp();
                    }
                }
            });
        out
    }
}

/// The surface of a column at time `t`: its lowest occupied voxel, merged with the voxel right
/// above when that one is occupied too and their mean heights lie within one voxel of each other
/// (a surface crossing the boundary between two voxels, as sloped or noisy ground does, would
/// otherwise leave only its lower part in the lowest voxel and bias the height down). Returns the
/// index of the lowest occupied voxel, the index of the first voxel above the surface, the
/// surface height and its weight.
#[inline]
fn surface(
    voxels: &[Voxel],
    t: f32,
    half_life: f32,
    occupied: f32,
    res: f32,
    ceiling: f32,
) -> Option<(usize, usize, f32, f32)> {
    let mean = |v: &Voxel| v.iz as f32 * res + v.sum_dz / v.w;
    let (i, v0) = voxels
        .iter()
        .enumerate()
        .find(|(_, v)| v.w * v.decay(t, half_life) >= occupied)?;
    let z0 = mean(v0);
    if z0 > ceiling {
        return None;
    }
    let f0 = v0.decay(t, half_life);
    if let Some(v1) = voxels.get(i + 1) {
        let f1 = v1.decay(t, half_life);
        let z1 = mean(v1);
        if v1.iz == v0.iz + 1 && v1.w * f1 >= occupied && z1 - z0 < res {
            let (w0, w1) = (v0.w * f0, v1.w * f1);
            return Some((i, i + 2, (z0 * w0 + z1 * w1) / (w0 + w1), w0 + w1));
        }
    }
    Some((i, i + 1, z0, v0.w * f0))
}

/// Separable min filter over a square window of half-width `radius` cells, ignoring NaN (a
/// window with no known cell gives NaN). Unknown cells enter as +∞, so the inner loops are plain
/// branch-free minima the compiler vectorises.
fn min_filter(data: &[f32], rows: usize, cols: usize, radius: usize) -> Vec<f32> {
    let src: Vec<f32> = data
        .iter()
        .map(|&v| if v.is_nan() { f32::INFINITY } else { v })
        .collect();
    let mut tmp = vec![f32::INFINITY; rows * cols];
    tmp.par_chunks_mut(cols)
        .zip(src.par_chunks(cols))
        .for_each(|(out, row)| {
            for (c, o) in out.iter_mut().enumerate() {
                let (lo, hi) = (c.saturating_sub(radius), (c + radius).min(cols - 1));
                *o = row[lo..=hi].iter().copied().fold(f32::INFINITY, f32::min);
            }
        });
    let mut out = vec![f32::INFINITY; rows * cols];
    out.par_chunks_mut(cols).enumerate().for_each(|(r, o)| {
        let (lo, hi) = (r.saturating_sub(radius), (r + radius).min(rows - 1));
        for rr in lo..=hi {
            let line = &tmp[rr * cols..(rr + 1) * cols];
            for (a, &b) in o.iter_mut().zip(line) {
                *a = a.min(b);
            }
        }
        for v in o.iter_mut() {
            if *v == f32::INFINITY {
                *v = f32::NAN;
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> ExtractParams {
        ExtractParams {
            occupied_weight: 0.5,
            reference_radius_cells: 2,
            canopy_clearance_m: 2.5,
            obstacle_height_m: 0.4,
            unlabelled_hard: 1.0,
            reliability_points: 3.0,
        }
    }

    fn pt(ix: i32, iy: i32, z: f32, label: u8) -> MapPoint {
        let iz = (z / 0.2).floor() as i32;
        MapPoint {
            ix,
            iy,
            iz,
            dz: z - iz as f32 * 0.2,
            label,
        }
    }

    #[test]
    fn fast_decay_matches_exp2() {
        for k in 0..20_000 {
            let x = k as f32 * 0.005;
            let (a, b) = (exp2_neg(x), (-x).exp2());
            assert!((a - b).abs() <= 2e-5 * b, "x {x}: {a} vs {b}");
        }
        assert_eq!(exp2_neg(0.0), 1.0);
        assert_eq!(exp2_neg(500.0), 0.0);
        assert_eq!(exp2_neg(f32::INFINITY), 0.0);
    }

    #[test]
    fn inline_voxels_spill_and_shrink_back() {
        let v = |iz: i32| Voxel {
            iz,
            t: 0.0,
            w: 1.0,
            sum_dz: 0.0,
            labelled: 0.0,
            hard: 0.0,
            soft: 0.0,
        };
        let mut vv = VoxelVec::default();
        for iz in [5, 1, 3, 9, 7, 2] {
            let i = vv.as_slice().partition_point(|x| x.iz < iz);
            vv.insert(i, v(iz));
        }
        let order: Vec<i32> = vv.as_slice().iter().map(|x| x.iz).collect();
        assert_eq!(order, [1, 2, 3, 5, 7, 9]);
        assert!(vv.heap_bytes() > 0);
        vv.truncate(3);
        assert_eq!(vv.heap_bytes(), 0);
        let order: Vec<i32> = vv.as_slice().iter().map(|x| x.iz).collect();
        assert_eq!(order, [1, 2, 3]);
        vv.clear();
        assert_eq!(vv.len(), 0);
    }

    #[test]
    fn min_filter_ignores_nan() {
        let d = vec![3.0, f32::NAN, 1.0, f32::NAN, f32::NAN, f32::NAN];
        let m = min_filter(&d, 2, 3, 1);
        assert_eq!(&m[..3], &[3.0, 1.0, 1.0]);
        assert_eq!(&m[3..], &[3.0, 1.0, 1.0]);
        let all_nan = min_filter(&[f32::NAN; 4], 2, 2, 1);
        assert!(all_nan.iter().all(|v| v.is_nan()));
    }

    #[test]
    fn elevation_is_the_mean_height_of_the_lowest_voxel_and_canopy_is_ignored() {
        let mut m = VoxelMap::new(0.2, 16, 5.0);
        let mut pts = Vec::new();
        for c in 0..4 {
            pts.push(pt(c, 0, 0.03, UNLABELLED));
            pts.push(pt(c, 0, 0.05, UNLABELLED));
        }
        // Canopy 5 m above cell 1, a trunk-labelled stack on cell 2, a bush on cell 3.
        pts.push(pt(1, 0, 5.0, SemanticClass::Canopy as u8));
        for z in [0.6, 1.0, 1.4] {
            pts.push(pt(2, 0, z, SemanticClass::TreeTrunk as u8));
        }
        pts.push(pt(3, 0, 0.04, SemanticClass::Bush as u8));
        m.integrate(&pts, 0.0);
        let out = m.extract(0, 0, 1, 4, 0.0, &params());
        assert!(
            (out.elevation[0] - 0.04).abs() < 1e-6,
            "{:?}",
            out.elevation
        );
        assert!((out.elevation[1] - 0.04).abs() < 1e-6);
        assert_eq!(
            out.hard[1], 0.0,
            "canopy above the clearance is not an obstacle"
        );
        assert_eq!(out.hard[2], 1.0, "a trunk below 2.5 m is a hard obstacle");
        assert_eq!(out.soft[0], 0.0);
        assert!(
            out.soft[3] > 0.3,
            "bush votes make the surface soft: {}",
            out.soft[3]
        );
        assert_eq!(out.count[0], 2.0);
        assert!((out.reliability[0] - (1.0 - (-2.0f32 / 3.0).exp())).abs() < 1e-6);
    }

    #[test]
    fn evidence_decays_and_old_columns_are_recycled() {
        let mut m = VoxelMap::new(0.2, 8, 1.0);
        m.integrate(&[pt(0, 0, 0.1, UNLABELLED)], 0.0);
        // After one half-life the single hit weighs 0.5: still occupied at threshold 0.5.
        let out = m.extract(0, 0, 1, 1, 1.0, &params());
        assert!((out.count[0] - 0.5).abs() < 1e-6);
        // After two it is gone.
        let out = m.extract(0, 0, 1, 1, 2.0, &params());
        assert!(out.elevation[0].is_nan());
        // Cell (8, 0) shares the ring slot of (0, 0): writing it resets the column.
        m.integrate(&[pt(8, 0, 3.0, UNLABELLED)], 2.0);
        let out = m.extract(0, 0, 1, 1, 2.0, &params());
        assert!(out.elevation[0].is_nan());
        let out = m.extract(8, 0, 1, 1, 2.0, &params());
        assert!((out.elevation[0] - 3.0).abs() < 1e-5);
        m.prune(10.0, 0.1, 8, 0);
        assert_eq!(m.voxel_count(), 0);
    }
}
