//! A stand-in for the paper's segmentation network: the true per-pixel classes corrupted with the
//! kinds of error a real network makes, so downstream semantics are not unrealistically clean.
//!
//! Three error kinds, applied per output pixel (each pixel independent, so rows can run in
//! parallel and still give identical bytes):
//! 1. **Boundary bleed**: labels are read through a smooth random displacement field of at most
//!    `boundary_px` pixels (coherent over `boundary_cell_px`), so class edges wander by 1–2 px the
//!    way a network's upsampled logits do; uniform regions are unaffected.
//! 2. **Confusion** between similar classes (grass ↔ tall grass, ground ↔ trail, bush ↔ tree
//!    trunk): each `confusion_cell_px` cell holds, with probability
//!    `confusion_rate · ramp(depth / confusion_range_m)`, a round patch (radius 0.35–0.7 cells)
//!    inside which confusable classes take their partner class; the ramp is clamped to [0.3, 1]
//!    for the ground-cover pairs (confused at any distance) and to [0, 1] for bush ↔ trunk
//!    (confused only far away). A patch covers about 0.9 of a cell, so the confused fraction of
//!    a confusable region is about 0.9 · rate · ramp.
//! 3. **Blobs**: each 16 x 16 cell holds, with probability `blob_rate`, a disc of radius
//!    1..=`blob_radius_px` painted with a random plausible class.

use crate::scene::SemanticClass;

use super::noise::{Stream, mix64, unit};

/// Size of the cells that may hold a noise blob, pixels.
const BLOB_CELL_PX: f32 = 16.0;

// Purposes of the random draws, so no two decisions reuse the same bits.
const P_DISPLACE_X: u64 = 0x51;
const P_DISPLACE_Y: u64 = 0x52;
const P_CONFUSE: u64 = 0x53;
const P_BLOB: u64 = 0x54;

/// Error model of the simulated segmentation network (see the module docs for each term).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentationNoise {
    /// Largest edge displacement, pixels (0 disables boundary bleed).
    pub boundary_px: f32,
    /// Correlation length of the displacement field, pixels.
    pub boundary_cell_px: f32,
    /// Probability that a confusion cell holds a patch, at full range.
    pub confusion_rate: f32,
    /// Depth at which confusion reaches `confusion_rate`, metres.
    pub confusion_range_m: f32,
    /// Size of the confusion cells, pixels.
    pub confusion_cell_px: u32,
    /// Probability that a 16 x 16 pixel cell holds a noise blob.
    pub blob_rate: f32,
    /// Largest blob radius, pixels (at most 16).
    pub blob_radius_px: f32,
}

impl Default for SegmentationNoise {
    fn default() -> Self {
        Self {
            boundary_px: 1.5,
            boundary_cell_px: 8.0,
            confusion_rate: 0.1,
            confusion_range_m: 40.0,
            confusion_cell_px: 24,
            blob_rate: 0.01,
            blob_radius_px: 3.0,
        }
    }
}

/// The class a confusable class is mistaken for, and the ramp floor of that confusion.
fn partner(class: u8) -> Option<(u8, f32)> {
    use SemanticClass as C;
    let c = SemanticClass::from_label(class)?;
    let (other, floor) = match c {
        C::Grass => (C::TallGrass, 0.3),
        C::TallGrass => (C::Grass, 0.3),
        C::Ground => (C::Trail, 0.3),
        C::Trail => (C::Ground, 0.3),
        C::Bush => (C::TreeTrunk, 0.0),
        C::TreeTrunk => (C::Bush, 0.0),
        _ => return None,
    };
    Some((other as u8, floor))
}

/// Classes a blob may take: what a network hallucinates in off-road scenes.
const BLOB_CLASSES: [SemanticClass; 7] = [
    SemanticClass::Ground,
    SemanticClass::Trail,
    SemanticClass::Grass,
    SemanticClass::TallGrass,
    SemanticClass::Bush,
    SemanticClass::Rock,
    SemanticClass::TreeTrunk,
];

/// The true classes and depths of one rendered image, row-major.
pub(crate) struct TruthImage<'a> {
    /// True class labels.
    pub(crate) labels: &'a [u8],
    /// Depth along the optical axis, metres (infinite for sky).
    pub(crate) depth: &'a [f32],
    /// Image width, pixels.
    pub(crate) width: usize,
    /// Image height, pixels.
    pub(crate) height: usize,
}

/// `x.floor()` for `0 <= x < 2^31`, inline: the baseline x86-64 target calls libm's `floorf`,
/// several times per pixel here.
#[inline(always)]
fn floor_nonneg(x: f32) -> f32 {
    x as i32 as f32
}

/// `v.round()` (half away from zero) for `|v| < 2^31`, inline for the same reason as
/// [`floor_nonneg`]; `v - trunc(v)` is exact, so the halfway test is too.
#[inline(always)]
fn round_f32(v: f32) -> f32 {
    let t = v as i32 as f32;
    let d = v - t;
    if d >= 0.5 {
        t + 1.0
    } else if d <= -0.5 {
        t - 1.0
    } else {
        t
    }
}

/// 16 bits of `g` from bit `shift` as a fraction in [0, 1).
fn frac(g: u64, shift: u32) -> f32 {
    ((g >> shift) & 0xFFFF) as f32 / 65_536.0
}

fn cell_index(cx: i64, cy: i64) -> u64 {
    // Offsets keep small negative cell coordinates distinct.
    (((cy + 1024) as u64) << 32) ^ ((cx + 1024) as u64)
}

/// The candidate disc of one lattice cell: present when `u < p`, centred at `(bx, by)` with
/// radius `r` (at most one cell), carrying its random bits `g`.
#[derive(Debug, Clone, Copy)]
struct Disc {
    u: f64,
    bx: f32,
    by: f32,
    r: f32,
    g: u64,
}

/// Random discs on a lattice of `cell` pixels covering a whole image, drawn once per image (each
/// pixel tests the nine cells around it, and neighbouring pixels and rows share them).
struct DiscBand {
    cell: f32,
    nx0: i64,
    ny0: i64,
    cols: usize,
    discs: Vec<Disc>,
    /// The largest `p` [`Self::at`] may use the `present` list for.
    p_max: f64,
    /// Per lattice row (from `ny0`), the range of `present` holding that row's discs.
    row_start: Vec<usize>,
    /// `(nx, disc)` of every disc with `u < p_max`, in row-major cell order: at a few per cent
    /// presence, a pixel then tests a handful of discs instead of loading nine cells.
    present: Vec<(i64, Disc)>,
}

impl DiscBand {
    /// Discs of every cell a pixel with `x` in `0..width` and `y` in `y_lo..=y_hi` can reach;
    /// `p_max` bounds the presence probability most lookups will ask for.
    fn new(
        stream: &Stream,
        cell: f32,
        purpose: u64,
        width: usize,
        (y_lo, y_hi): (f32, f32),
        p_max: f64,
        radius: impl Fn(u64) -> f32,
    ) -> Self {
        let cx_hi = ((width.saturating_sub(1)) as f32 / cell).floor() as i64;
        let (cy_lo, cy_hi) = ((y_lo / cell).floor() as i64, (y_hi / cell).floor() as i64);
        let (nx0, ny0) = (-1, cy_lo - 1);
        let cols = (cx_hi + 3) as usize;
        let rows = (cy_hi - cy_lo + 3) as usize;
        let mut discs = Vec::with_capacity(cols * rows);
        let mut row_start = Vec::with_capacity(rows + 1);
        let mut present = Vec::new();
        for ny in ny0..ny0 + rows as i64 {
            row_start.push(present.len());
            for nx in nx0..nx0 + cols as i64 {
                let h = stream.bits(cell_index(nx, ny), purpose);
                let g = mix64(h);
                let d = Disc {
                    u: unit(h),
                    bx: (nx as f32 + frac(g, 0)) * cell,
                    by: (ny as f32 + frac(g, 16)) * cell,
                    r: radius(g).min(cell),
                    g,
                };
                discs.push(d);
                if d.u < p_max {
                    present.push((nx, d));
                }
            }
        }
        row_start.push(present.len());
        Self {
            cell,
            nx0,
            ny0,
            cols,
            discs,
            p_max,
            row_start,
            present,
        }
    }

    /// Each cell holds its disc with probability `p`; returns the bits of the first disc (in
    /// row-major cell order) containing `(x, y)`.
    #[inline]
    fn at(&self, x: f32, y: f32, p: f64) -> Option<u64> {
        // x, y are pixel coordinates (never negative).
        let (cx, cy) = (
            floor_nonneg(x / self.cell) as i64,
            floor_nonneg(y / self.cell) as i64,
        );
        // The three lattice rows around the pixel are one run of the row-major `present` list.
        let rows = usize::try_from(cy - 1 - self.ny0)
            .ok()
            .and_then(|r| self.row_start.get(r..r + 4));
        // A disc the list leaves out has u >= p_max >= p, so every cell test would skip it.
        let (Some(rows), true) = (rows, p <= self.p_max) else {
            return self.at_all(cx, cy, x, y, p);
        };
        for &(nx, d) in &self.present[rows[0]..rows[3]] {
            if nx < cx - 1 || nx > cx + 1 || d.u >= p {
                continue;
            }
            if (x - d.bx).powi(2) + (y - d.by).powi(2) <= d.r * d.r {
                return Some(d.g);
            }
        }
        None
    }

    /// [`Self::at`] over every cell, for a `p` the `present` list may not cover.
    #[cold]
    fn at_all(&self, cx: i64, cy: i64, x: f32, y: f32, p: f64) -> Option<u64> {
        for ny in cy - 1..=cy + 1 {
            let row = (ny - self.ny0) as usize * self.cols;
            for nx in cx - 1..=cx + 1 {
                let d = self.discs.get(row + (nx - self.nx0) as usize)?;
                if d.u >= p {
                    continue;
                }
                if (x - d.bx).powi(2) + (y - d.by).powi(2) <= d.r * d.r {
                    return Some(d.g);
                }
            }
        }
        None
    }
}

/// Smooth value noise in [-1, 1] on a lattice of `cell` pixels over a whole image: the lattice
/// values of every lattice row an image row interpolates between, drawn once per image.
struct DisplacementField {
    cell: f32,
    /// Lattice values per lattice row.
    cols: usize,
    values: Vec<f32>,
}

impl DisplacementField {
    fn new(stream: &Stream, cell: f32, purpose: u64, width: usize, height: usize) -> Self {
        let cols = (((width.saturating_sub(1)) as f32 / cell).floor() as i64 + 2) as usize;
        let iy_hi = ((height.saturating_sub(1)) as f32 / cell).floor() as i64 + 1;
        let corner =
            |ix: i64, iy: i64| (stream.uniform(cell_index(ix, iy), purpose) * 2.0 - 1.0) as f32;
        let mut values = Vec::with_capacity(cols * (iy_hi + 1) as usize);
        for iy in 0..=iy_hi {
            values.extend((0..cols as i64).map(|ix| corner(ix, iy)));
        }
        Self { cell, cols, values }
    }

    /// The field along image row `y`.
    fn row(&self, y: f32) -> DisplacementRow<'_> {
        let fy = y / self.cell;
        let y0 = fy.floor();
        let iy = y0 as usize;
        let line = |k: usize| {
            self.values
                .get(k * self.cols..(k + 1) * self.cols)
                .unwrap_or(&[])
        };
        DisplacementRow {
            cell: self.cell,
            ty: fy - y0,
            top: line(iy),
            bottom: line(iy + 1),
        }
    }
}

/// [`DisplacementField`] along one image row: the two lattice rows around it.
struct DisplacementRow<'a> {
    cell: f32,
    ty: f32,
    top: &'a [f32],
    bottom: &'a [f32],
}

impl DisplacementRow<'_> {
    #[inline]
    fn at(&self, x: f32) -> f32 {
        // x is a pixel column (never negative).
        let fx = x / self.cell;
        let x0 = floor_nonneg(fx);
        let tx = fx - x0;
        let ix = x0 as usize;
        let (Some(&t0), Some(&t1), Some(&b0), Some(&b1)) = (
            self.top.get(ix),
            self.top.get(ix + 1),
            self.bottom.get(ix),
            self.bottom.get(ix + 1),
        ) else {
            return 0.0;
        };
        let top = t0 * (1.0 - tx) + t1 * tx;
        let bottom = b0 * (1.0 - tx) + b1 * tx;
        top * (1.0 - self.ty) + bottom * self.ty
    }
}

/// The random lattices of one image's segmentation errors, drawn once and shared by its rows.
pub(crate) struct SegmentationFrame {
    displace: Option<(DisplacementField, DisplacementField)>,
    confuse: Option<DiscBand>,
    blobs: Option<DiscBand>,
}

impl SegmentationNoise {
    /// No errors at all: the label image equals the true classes.
    pub fn none() -> Self {
        Self {
            boundary_px: 0.0,
            confusion_rate: 0.0,
            blob_rate: 0.0,
            ..Self::default()
        }
    }

    /// Draws the random lattices of one `width` x `height` image.
    pub(crate) fn frame(&self, stream: &Stream, width: usize, height: usize) -> SegmentationFrame {
        let displace = (self.boundary_px > 0.0).then(|| {
            let cell = self.boundary_cell_px.max(1.0);
            (
                DisplacementField::new(stream, cell, P_DISPLACE_X, width, height),
                DisplacementField::new(stream, cell, P_DISPLACE_Y, width, height),
            )
        });
        // Displaced rows stay within the image; the lattice covers all of it.
        let y_range = (0.0, height.saturating_sub(1) as f32);
        let confusion_cell = self.confusion_cell_px.max(2) as f32;
        let confuse = (self.confusion_rate > 0.0).then(|| {
            let radius = |g: u64| confusion_cell * (0.35 + 0.35 * frac(g, 32));
            let p_max = f64::from(self.confusion_rate);
            DiscBand::new(
                stream,
                confusion_cell,
                P_CONFUSE,
                width,
                y_range,
                p_max,
                radius,
            )
        });
        let blobs = (self.blob_rate > 0.0).then(|| {
            let r_max = self.blob_radius_px.clamp(1.0, BLOB_CELL_PX);
            let radius = |g: u64| 1.0 + frac(g, 32) * (r_max - 1.0);
            let p_max = f64::from(self.blob_rate);
            DiscBand::new(stream, BLOB_CELL_PX, P_BLOB, width, y_range, p_max, radius)
        });
        SegmentationFrame {
            displace,
            confuse,
            blobs,
        }
    }

    /// Fills one row of the noisy label image.
    pub(crate) fn apply_row(
        &self,
        frame: &SegmentationFrame,
        truth: &TruthImage<'_>,
        y: usize,
        out: &mut [u8],
    ) {
        let (width, height) = (truth.width, truth.height);
        let yf = y as f32;
        let displace = frame
            .displace
            .as_ref()
            .map(|(fx, fy)| (fx.row(yf), fy.row(yf)));
        let confuse = frame.confuse.as_ref();
        let blobs = frame.blobs.as_ref();
        for (x, o) in out.iter_mut().enumerate() {
            let (mut sx, mut sy) = (x, y);
            if let Some((dx_row, dy_row)) = &displace {
                let (dx, dy) = (dx_row.at(x as f32), dy_row.at(x as f32));
                let clamp =
                    |v: f32, n: usize| (round_f32(v) as i64).clamp(0, n as i64 - 1) as usize;
                sx = clamp(x as f32 + dx * self.boundary_px, width);
                sy = clamp(yf + dy * self.boundary_px, height);
            }
            let i = sy * width + sx;
            let mut label = truth.labels[i];
            if let Some(band) = confuse
                && let Some((other, floor)) = partner(label)
            {
                let ramp = (truth.depth[i] / self.confusion_range_m.max(1e-3)).clamp(floor, 1.0);
                let p = f64::from(self.confusion_rate * ramp);
                if band.at(sx as f32, sy as f32, p).is_some() {
                    label = other;
                }
            }
            if let Some(band) = blobs
                && let Some(g) = band.at(x as f32, yf, f64::from(self.blob_rate))
            {
                label = BLOB_CLASSES[(g >> 48) as usize % BLOB_CLASSES.len()] as u8;
            }
            *o = label;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inline_floor_and_round_match_std() {
        for k in -40_000..40_000 {
            let v = k as f32 * 0.000_25 + (k % 7) as f32 * 0.5;
            assert_eq!(round_f32(v), v.round(), "{v}");
            if v >= 0.0 {
                assert_eq!(floor_nonneg(v), v.floor(), "{v}");
            }
        }
        for v in [
            0.5f32,
            -0.5,
            1.5,
            -1.5,
            0.499_999_97,
            -0.499_999_97,
            2.5,
            1e7 + 0.5,
        ] {
            assert_eq!(round_f32(v), v.round(), "{v}");
        }
    }
}
