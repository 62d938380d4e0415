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
        decay_factor(t, self.t, half_life)
    }
}

/// Decay factor from a voxel's time `vt` to `t`.
#[inline]
fn decay_factor(t: f32, vt: f32, half_life: f32) -> f32 {
    if t <= vt {
        1.0
    } else {
        exp2_neg((t - vt) / half_life)
    }
}

/// Hard and soft obstacle evidence of a voxel from its class votes; unlabelled hits count as
/// `unlabelled_hard` hard evidence.
#[inline]
fn semantics(v: &Voxel, unlabelled_hard: f32) -> (f32, f32) {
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
    /// Bit `c` set: class `c` is vegetation that hides the ground.
    pub(crate) vegetation_mask: u32,
}

/// What the extraction gives per output cell (row-major, NaN = unknown for elevation).
#[derive(Debug, Clone, Default)]
pub(crate) struct ColumnLayers {
    pub(crate) elevation: Vec<f32>,
    pub(crate) hard: Vec<f32>,
    pub(crate) soft: Vec<f32>,
    pub(crate) count: Vec<f32>,
    pub(crate) reliability: Vec<f32>,
    /// Share of the surface voxel's labelled hits with a vegetation class (0 where unknown).
    pub(crate) vegetation: Vec<f32>,
}

/// The rolling voxel map: a square ring buffer of columns addressed by world cell modulo its
/// side, so moving the vehicle never copies data; a column whose key differs from the cell asked
/// for belongs to a cell that left the window and is reset on first write.
#[derive(Debug)]
pub struct VoxelMap {
    resolution: f64,
    side: usize,
    columns: Vec<Column>,
    /// Per ring slot, what the extraction needs of the column's surface (see [`SurfaceCache`]).
    surfaces: Vec<SurfaceCache>,
    /// Pass 1's per-output-cell buffers, kept between maps: fresh multi-MB buffers cost page
    /// faults on every map.
    scratch_surfaces: Vec<Surface>,
    scratch_lowest: Vec<f32>,
    half_life_s: f32,
    hard: [f32; NUM_CLASSES],
    soft: [f32; NUM_CLASSES],
    /// The extraction's parameters, when known: the integration then refreshes the surface cache
    /// of the columns it writes while they are in cache (see [`VoxelMap::set_extract_params`]).
    eager: Option<ExtractParams>,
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
            surfaces: vec![SurfaceCache::STALE; side * side],
            scratch_surfaces: Vec::new(),
            scratch_lowest: Vec::new(),
            half_life_s: half_life_s.max(1e-3) as f32,
            hard,
            soft,
            eager: None,
        }
    }

    /// Tells the map the parameters its extractions use, so that [`VoxelMap::integrate`]
    /// recomputes the surface cache of each column it writes right away: the column is in cache
    /// then, where the extraction found most of the tens of thousands of changed columns per map
    /// in main memory. An entry made at integration time is the one the extraction would make
    /// (the lowest occupied voxel only changes by new points, which refresh it again, or by
    /// decay, which [`SurfaceCache::evaluate`] checks), so the maps are the same to the bit.
    pub(crate) fn set_extract_params(&mut self, p: ExtractParams) {
        self.eager = Some(p);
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
        let eager = self.eager;
        let res = self.resolution as f32;
        self.columns
            .par_chunks_mut(n)
            .zip(self.surfaces.par_chunks_mut(n))
            .enumerate()
            .for_each_init(Vec::new, |touched, (r, (row, cached))| {
                touched.clear();
                for p in &sorted[starts[r]..starts[r + 1]] {
                    let slot = p.ix.rem_euclid(n as i32) as usize;
                    if cached[slot].state != CacheState::Stale {
                        touched.push(slot);
                    }
                    cached[slot].state = CacheState::Stale;
                    let col = &mut row[slot];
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
                if let Some(ep) = &eager {
                    for &slot in touched.iter() {
                        let col = &row[slot];
                        if let Some(key) = col.key {
                            cached[slot] = SurfaceCache::of(Some(col), key, t, half_life, ep, res);
                        }
                    }
                }
            });
    }

    /// Drops voxels whose weight decayed below `min_weight` at time `t`, and the columns of
    /// cells outside the window centred on cell `(cx, cy)`, bounding the memory.
    #[cfg(test)]
    pub(crate) fn prune(&mut self, t: f32, min_weight: f32, cx: i32, cy: i32) {
        self.prune_part(t, min_weight, cx, cy, 0, 1);
    }

    /// [`Self::prune`] for the ring rows of part `part` of `parts` equal parts: pruning every
    /// column at once was a spike of several map periods' worth of extraction time.
    pub(crate) fn prune_part(
        &mut self,
        t: f32,
        min_weight: f32,
        cx: i32,
        cy: i32,
        part: usize,
        parts: usize,
    ) {
        let half_life = self.half_life_s;
        let half = (self.side / 2) as i32;
        let n = self.side;
        let parts = parts.clamp(1, n.max(1));
        let (r0, r1) = (part % parts * n / parts, (part % parts + 1) * n / parts);
        self.columns[r0 * n..r1 * n]
            .par_iter_mut()
            .zip(self.surfaces[r0 * n..r1 * n].par_iter_mut())
            .for_each(|(col, cached)| {
                if let Some((ix, iy)) = col.key {
                    if (ix - cx).abs() > half || (iy - cy).abs() > half {
                        cached.state = CacheState::Stale;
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
                    if kept != col.voxels.len() {
                        cached.state = CacheState::Stale;
                    }
                    col.voxels.truncate(kept);
                    col.classes.truncate(kept);
                }
            });
    }

    /// Extracts the layers of the `rows x cols` output window whose cell `(0, 0)` is world cell
    /// `(ix0, iy0)`, at time `t` (`rows` and `cols` at most the ring's side).
    pub(crate) fn extract(
        &mut self,
        ix0: i32,
        iy0: i32,
        rows: usize,
        cols: usize,
        t: f32,
        p: &ExtractParams,
    ) -> ColumnLayers {
        let res = self.resolution as f32;
        let half_life = self.half_life_s;
        let n = self.side;
        let columns = &self.columns;
        let slot = |ix: i32, iy: i32| -> usize {
            let m = n as i32;
            (iy.rem_euclid(m) * m + ix.rem_euclid(m)) as usize
        };
        let column = |r: usize, c: usize| -> Option<&Column> {
            let (ix, iy) = (ix0 + c as i32, iy0 + r as i32);
            let col = &columns[slot(ix, iy)];
            (col.key == Some((ix, iy))).then_some(col)
        };
        let height = |v: &Voxel| v.iz as f32 * res + v.sum_dz / v.w;
        // Pass 1: the surface of every column and its own class (a bush or a low rock is the
        // ground here; unlabelled ground is not an obstacle), and whether anything lies above
        // it. The column array is tens of MB at the paper's grid and walking it was most of the
        // extraction, so each ring slot caches what its surface depends on; a cached surface
        // holds until points land in the column, pruning changes it, or its lowest voxel decays
        // below the occupancy weight. Pass 3 walks only the columns with voxels above.
        let mut ring_rows: Vec<Option<&mut [SurfaceCache]>> =
            self.surfaces.chunks_mut(n).map(Some).collect();
        let cache_rows: Vec<&mut [SurfaceCache]> = (0..rows.min(n))
            .filter_map(|r| ring_rows[(iy0 + r as i32).rem_euclid(n as i32) as usize].take())
            .collect();
        let mut surfaces = std::mem::take(&mut self.scratch_surfaces);
        let mut lowest = std::mem::take(&mut self.scratch_lowest);
        surfaces.resize(rows * cols, Surface::NONE);
        lowest.resize(rows * cols, f32::NAN);
        surfaces
            .par_chunks_mut(cols)
            .zip(lowest.par_chunks_mut(cols))
            .zip(cache_rows.into_par_iter())
            .enumerate()
            .for_each(|(r, ((out, low), cached))| {
                let iy = iy0 + r as i32;
                for (c, (o, l)) in out.iter_mut().zip(low.iter_mut()).enumerate() {
                    let ix = ix0 + c as i32;
                    let entry = &mut cached[ix.rem_euclid(n as i32) as usize];
                    let mut s = entry.evaluate((ix, iy), t, half_life, p.occupied_weight);
                    if s.is_none() {
                        *entry = SurfaceCache::of(column(r, c), (ix, iy), t, half_life, p, res);
                        s = entry.evaluate((ix, iy), t, half_life, p.occupied_weight);
                    }
                    // Every cell is written: the buffers hold the previous map's values.
                    let s = s.flatten().unwrap_or(Surface::NONE);
                    *o = s;
                    *l = s.z;
                }
            });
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
            vegetation: vec![0.0; n],
        };
        out.elevation
            .par_chunks_mut(cols)
            .zip(out.hard.par_chunks_mut(cols))
            .zip(out.soft.par_chunks_mut(cols))
            .zip(out.count.par_chunks_mut(cols))
            .zip(out.reliability.par_chunks_mut(cols))
            .zip(out.vegetation.par_chunks_mut(cols))
            .enumerate()
            .for_each(|(r, (((((elev, hard), soft), count), rel), veg))| {
                for c in 0..cols {
                    let k = r * cols + c;
                    let s = surfaces[k];
                    let z_ref = reference[k];
                    let ceiling = z_ref + p.canopy_clearance_m;
                    if s.z.is_nan() || z_ref.is_nan() || s.z > ceiling {
                        continue;
                    }
                    let (mut h, mut sf) = (s.hard, s.soft);
                    let mut n_obs = s.w;
                    if s.above > 0 {
                        if let Some(col) = column(r, c) {
                            for v in &col.voxels.as_slice()[s.above as usize..] {
                                let w = v.w * v.decay(t, half_life);
                                if w < p.occupied_weight {
                                    continue;
                                }
                                let z = height(v);
                                if z > ceiling {
                                    break;
                                }
                                n_obs += w;
                                if z - s.z > p.obstacle_height_m {
                                    let (vh, vs) = semantics(v, p.unlabelled_hard);
                                    h = h.max(vh);
                                    sf = sf.max(vs);
                                }
                            }
                        }
                    }
                    elev[c] = s.z;
                    veg[c] = s.veg;
                    hard[c] = h;
                    soft[c] = sf;
                    count[c] = n_obs;
                    rel[c] = 1.0 - (-n_obs / p.reliability_points.max(1e-3)).exp();
                }
            });
        self.scratch_surfaces = surfaces;
        self.scratch_lowest = lowest;
        out
    }
}

/// Whether a [`SurfaceCache`] entry can be used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CacheState {
    /// Must be recomputed from the column.
    Stale,
    /// The column has no occupied voxel (and gets none until points land in it).
    Empty,
    /// The fields describe the column's lowest occupied voxel.
    Surface,
}

/// What a column's surface depends on, kept between maps: occupied weights only decay between
/// integrations, so the lowest occupied voxel stays the lowest until it decays below the
/// occupancy weight, and the surface's height and class are ratios of decayed sums that decay
/// cannot change. Evaluating an entry repeats [`surface`]'s arithmetic on the cached values,
/// so the result is the same to the bit.
#[derive(Debug, Clone, Copy)]
struct SurfaceCache {
    key: (i32, i32),
    state: CacheState,
    /// Index of the lowest occupied voxel, and the column's voxel count.
    lowest: u32,
    len: u32,
    /// Whether the voxel above may merge into the surface (adjacent, mean within a voxel).
    mergeable: bool,
    /// Mean heights, raw weights and times of the lowest voxel and the one above.
    z0: f32,
    a0: f32,
    t0: f32,
    z1: f32,
    a1: f32,
    t1: f32,
    /// Hard and soft evidence of the lowest voxel's own class, and its vegetation share.
    hard: f32,
    soft: f32,
    veg: f32,
}

impl SurfaceCache {
    const STALE: SurfaceCache = SurfaceCache {
        key: (0, 0),
        state: CacheState::Stale,
        lowest: 0,
        len: 0,
        mergeable: false,
        z0: 0.0,
        a0: 0.0,
        t0: 0.0,
        z1: 0.0,
        a1: 0.0,
        t1: 0.0,
        hard: 0.0,
        soft: 0.0,
        veg: 0.0,
    };

    /// The entry for cell `key` whose column is `col` (None: the slot holds another cell).
    fn of(
        col: Option<&Column>,
        key: (i32, i32),
        t: f32,
        half_life: f32,
        p: &ExtractParams,
        res: f32,
    ) -> Self {
        let mut e = SurfaceCache {
            key,
            state: CacheState::Empty,
            ..Self::STALE
        };
        let Some(col) = col else { return e };
        let voxels = col.voxels.as_slice();
        let mean = |v: &Voxel| v.iz as f32 * res + v.sum_dz / v.w;
        let Some((i, v0)) = voxels
            .iter()
            .enumerate()
            .find(|(_, v)| v.w * v.decay(t, half_life) >= p.occupied_weight)
        else {
            return e;
        };
        (e.hard, e.soft) = semantics(v0, 0.0);
        if v0.labelled > 0.0 {
            let votes = &col.classes[i];
            let veg: f32 = (0..NUM_CLASSES)
                .filter(|&k| p.vegetation_mask & (1 << k) != 0)
                .map(|k| votes[k])
                .sum();
            e.veg = (veg / v0.labelled).min(1.0);
        }
        e.state = CacheState::Surface;
        e.lowest = i as u32;
        e.len = voxels.len() as u32;
        (e.z0, e.a0, e.t0) = (mean(v0), v0.w, v0.t);
        if let Some(v1) = voxels.get(i + 1) {
            let z1 = mean(v1);
            if v1.iz == v0.iz + 1 && z1 - e.z0 < res {
                e.mergeable = true;
                (e.z1, e.a1, e.t1) = (z1, v1.w, v1.t);
            }
        }
        e
    }

    /// The surface of cell `key` at time `t`: `None` when the entry cannot say (stale, another
    /// cell, or its lowest voxel no longer occupied), `Some(None)` for a column without one.
    #[inline]
    fn evaluate(
        &self,
        key: (i32, i32),
        t: f32,
        half_life: f32,
        occupied: f32,
    ) -> Option<Option<Surface>> {
        if self.key != key {
            return None;
        }
        match self.state {
            CacheState::Stale => None,
            CacheState::Empty => Some(None),
            CacheState::Surface => {
                let w0 = self.a0 * decay_factor(t, self.t0, half_life);
                if w0 < occupied {
                    return None;
                }
                let mut above = self.lowest + 1;
                let (mut z, mut w) = (self.z0, w0);
                if self.mergeable {
                    let w1 = self.a1 * decay_factor(t, self.t1, half_life);
                    if w1 >= occupied {
                        above += 1;
                        (z, w) = ((self.z0 * w0 + self.z1 * w1) / (w0 + w1), w0 + w1);
                    }
                }
                Some(Some(Surface {
                    above: if above < self.len { above } else { 0 },
                    z,
                    w,
                    hard: self.hard,
                    soft: self.soft,
                    veg: self.veg,
                }))
            }
        }
    }
}

/// What pass 1 of the extraction keeps per output cell: the index of the first voxel above the
/// surface (0 when there is none), the surface height (NaN: no surface), its weight and the
/// hard and soft obstacle evidence of its own class.
#[derive(Debug, Clone, Copy)]
struct Surface {
    above: u32,
    z: f32,
    w: f32,
    hard: f32,
    soft: f32,
    veg: f32,
}

impl Surface {
    const NONE: Surface = Surface {
        above: 0,
        z: f32::NAN,
        w: 0.0,
        hard: 0.0,
        soft: 0.0,
        veg: 0.0,
    };
}

/// The surface of a column at time `t`: its lowest occupied voxel, merged with the voxel right
/// above when that one is occupied too and their mean heights lie within one voxel of each other
/// (a surface crossing the boundary between two voxels, as sloped or noisy ground does, would
/// otherwise leave only its lower part in the lowest voxel and bias the height down). Returns the
/// index of the lowest occupied voxel, the index of the first voxel above the surface, the
/// surface height and its weight. This is the definition; the extraction evaluates it through
/// [`SurfaceCache`], and a test holds the two equal.
#[cfg(test)]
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
/// window with no known cell gives NaN). Unknown cells enter as +∞, each row padded by `radius`
/// of them on both sides, so every window is a full slice and both passes are plain
/// branch-free minima of shifted rows that the compiler vectorises (the horizontal pass folded
/// each window cell by cell with NaN-aware `f32::min` and cost as much as pass 1 of the
/// extraction). The minimum is exact, so the order of the taps does not matter.
fn min_filter(data: &[f32], rows: usize, cols: usize, radius: usize) -> Vec<f32> {
    let mut tmp = vec![f32::INFINITY; rows * cols];
    tmp.par_chunks_mut(cols)
        .zip(data.par_chunks(cols))
        .for_each_init(
            || vec![f32::INFINITY; cols + 2 * radius],
            |padded, (out, row)| {
                for (p, &v) in padded[radius..radius + cols].iter_mut().zip(row) {
                    *p = if v.is_nan() { f32::INFINITY } else { v };
                }
                out.copy_from_slice(&padded[..cols]);
                for d in 1..=2 * radius {
                    for (o, &v) in out.iter_mut().zip(&padded[d..d + cols]) {
                        *o = if v < *o { v } else { *o };
                    }
                }
            },
        );
    let mut out = vec![f32::INFINITY; rows * cols];
    out.par_chunks_mut(cols).enumerate().for_each(|(r, o)| {
        let (lo, hi) = (r.saturating_sub(radius), (r + radius).min(rows - 1));
        for rr in lo..=hi {
            let line = &tmp[rr * cols..(rr + 1) * cols];
            for (a, &b) in o.iter_mut().zip(line) {
                *a = if b < *a { b } else { *a };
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
            vegetation_mask: 1 << SemanticClass::TallGrass as u32,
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
    fn cached_surfaces_match_the_definition_bit_for_bit() {
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng
        };
        let side = 12;
        // A short half-life, so lowest voxels decay below the occupancy weight between maps.
        let mut m = VoxelMap::new(0.2, side, 0.3);
        let p = params();
        // The same map with the cache refreshed at integration time: the same maps to the bit.
        let mut eager = VoxelMap::new(0.2, side, 0.3);
        eager.set_extract_params(p);
        let (mut checked, mut merged) = (0, 0);
        for step in 0..60 {
            let t = step as f32 * 0.1;
            let k = (next() % 40) as usize;
            let points: Vec<MapPoint> = (0..k)
                .map(|_| {
                    let (ix, iy) = ((next() % 10) as i32, (next() % 10) as i32);
                    let z = (next() % 1000) as f32 * 1e-3;
                    pt(ix, iy, z, (next() % 15) as u8)
                })
                .collect();
            m.integrate(&points, t);
            eager.integrate(&points, t);
            if step % 7 == 6 {
                m.prune(t, 0.2, 5, 5);
                eager.prune(t, 0.2, 5, 5);
            }
            let out = m.extract(0, 0, 10, 10, t, &p);
            let out_eager = eager.extract(0, 0, 10, 10, t, &p);
            for (layer, (a, b)) in [
                (&out.elevation, &out_eager.elevation),
                (&out.hard, &out_eager.hard),
                (&out.soft, &out_eager.soft),
                (&out.count, &out_eager.count),
                (&out.reliability, &out_eager.reliability),
                (&out.vegetation, &out_eager.vegetation),
            ]
            .iter()
            .enumerate()
            {
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(a), bits(b), "step {step} layer {layer}");
            }
            for r in 0..10 {
                for c in 0..10 {
                    let col = &m.columns[r * side + c];
                    let want = (col.key == Some((c as i32, r as i32)))
                        .then(|| surface(col.voxels.as_slice(), t, 0.3, 0.5, 0.2, f32::INFINITY))
                        .flatten();
                    let got = out.elevation[r * 10 + c];
                    match want {
                        // All heights lie within the canopy clearance, so every surface shows.
                        Some((lowest, above, z, _)) => {
                            assert_eq!(got.to_bits(), z.to_bits(), "step {step} ({r}, {c})");
                            merged += usize::from(above == lowest + 2);
                            checked += 1;
                        }
                        None => assert!(got.is_nan(), "step {step} ({r}, {c}): {got}"),
                    }
                }
            }
        }
        assert!(
            checked > 1000 && merged > 50,
            "{checked} surfaces, {merged} merged"
        );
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

    /// The previous min filter (windows folded cell by cell): the rewrite must match it.
    fn min_filter_reference(data: &[f32], rows: usize, cols: usize, radius: usize) -> Vec<f32> {
        let src: Vec<f32> = data
            .iter()
            .map(|&v| if v.is_nan() { f32::INFINITY } else { v })
            .collect();
        let mut out = vec![f32::NAN; rows * cols];
        for r in 0..rows {
            for c in 0..cols {
                let mut m = f32::INFINITY;
                for rr in r.saturating_sub(radius)..=(r + radius).min(rows - 1) {
                    let (lo, hi) = (c.saturating_sub(radius), (c + radius).min(cols - 1));
                    m = src[rr * cols + lo..=rr * cols + hi]
                        .iter()
                        .copied()
                        .fold(m, f32::min);
                }
                if m != f32::INFINITY {
                    out[r * cols + c] = m;
                }
            }
        }
        out
    }

    #[test]
    fn min_filter_matches_the_reference_bit_for_bit() {
        let mut rng = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng
        };
        for &(rows, cols, radius) in &[(1, 1, 1), (7, 30, 5), (40, 9, 2), (33, 57, 5), (5, 5, 9)] {
            let d: Vec<f32> = (0..rows * cols)
                .map(|_| {
                    let v = next();
                    if v % 4 == 0 {
                        (v >> 40) as f32 * 1e-4 - 50.0
                    } else {
                        f32::NAN
                    }
                })
                .collect();
            let (a, b) = (
                min_filter(&d, rows, cols, radius),
                min_filter_reference(&d, rows, cols, radius),
            );
            for (i, (x, y)) in a.iter().zip(&b).enumerate() {
                assert_eq!(
                    x.to_bits(),
                    y.to_bits(),
                    "{rows}x{cols} r {radius} cell {i}"
                );
            }
        }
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
