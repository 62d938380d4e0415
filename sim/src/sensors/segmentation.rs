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

/// 16 bits of `g` from bit `shift` as a fraction in [0, 1).
fn frac(g: u64, shift: u32) -> f32 {
    ((g >> shift) & 0xFFFF) as f32 / 65_536.0
}

/// Random discs on a lattice of `cell` pixels: each cell holds one with probability `p`, centred
/// uniformly in the cell, with radius `radius(g)` (at most one cell). Returns the disc's random
/// bits `g` when (x, y) lies inside a disc of its own or a neighbouring cell.
fn disc_at(
    stream: &Stream,
    x: f32,
    y: f32,
    cell: f32,
    purpose: u64,
    p: f64,
    radius: impl Fn(u64) -> f32,
) -> Option<u64> {
    let (cx, cy) = ((x / cell).floor() as i64, (y / cell).floor() as i64);
    for ny in cy - 1..=cy + 1 {
        for nx in cx - 1..=cx + 1 {
            let h = stream.bits(cell_index(nx, ny), purpose);
            if unit(h) >= p {
                continue;
            }
            let g = mix64(h);
            let bx = (nx as f32 + frac(g, 0)) * cell;
            let by = (ny as f32 + frac(g, 16)) * cell;
            let r = radius(g).min(cell);
            if (x - bx).powi(2) + (y - by).powi(2) <= r * r {
                return Some(g);
            }
        }
    }
    None
}

fn cell_index(cx: i64, cy: i64) -> u64 {
    // Offsets keep small negative cell coordinates distinct.
    (((cy + 1024) as u64) << 32) ^ ((cx + 1024) as u64)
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

    /// Smooth value noise in [-1, 1] on a lattice of `cell` pixels.
    fn displacement(stream: &Stream, x: f32, y: f32, cell: f32, purpose: u64) -> f32 {
        let (fx, fy) = (x / cell, y / cell);
        let (x0, y0) = (fx.floor(), fy.floor());
        let (tx, ty) = (fx - x0, fy - y0);
        let (ix, iy) = (x0 as i64, y0 as i64);
        let corner = |dx: i64, dy: i64| {
            (stream.uniform(cell_index(ix + dx, iy + dy), purpose) * 2.0 - 1.0) as f32
        };
        let top = corner(0, 0) * (1.0 - tx) + corner(1, 0) * tx;
        let bottom = corner(0, 1) * (1.0 - tx) + corner(1, 1) * tx;
        top * (1.0 - ty) + bottom * ty
    }

    /// The noisy label of pixel (x, y) given the true labels and per-pixel depth (metres).
    fn label_at(&self, stream: &Stream, truth: &TruthImage<'_>, x: usize, y: usize) -> u8 {
        let (width, height) = (truth.width, truth.height);
        let (mut sx, mut sy) = (x, y);
        if self.boundary_px > 0.0 {
            let cell = self.boundary_cell_px.max(1.0);
            let dx = Self::displacement(stream, x as f32, y as f32, cell, P_DISPLACE_X);
            let dy = Self::displacement(stream, x as f32, y as f32, cell, P_DISPLACE_Y);
            let clamp = |v: f32, n: usize| (v.round() as i64).clamp(0, n as i64 - 1) as usize;
            sx = clamp(x as f32 + dx * self.boundary_px, width);
            sy = clamp(y as f32 + dy * self.boundary_px, height);
        }
        let i = sy * width + sx;
        let mut label = truth.labels[i];
        if self.confusion_rate > 0.0
            && let Some((other, floor)) = partner(label)
        {
            let cell = self.confusion_cell_px.max(2) as f32;
            let ramp = (truth.depth[i] / self.confusion_range_m.max(1e-3)).clamp(floor, 1.0);
            let p = f64::from(self.confusion_rate * ramp);
            let radius = |g: u64| cell * (0.35 + 0.35 * frac(g, 32));
            if disc_at(stream, sx as f32, sy as f32, cell, P_CONFUSE, p, radius).is_some() {
                label = other;
            }
        }
        if self.blob_rate > 0.0 {
            let r_max = self.blob_radius_px.clamp(1.0, BLOB_CELL_PX);
            let radius = |g: u64| 1.0 + frac(g, 32) * (r_max - 1.0);
            let p = f64::from(self.blob_rate);
            if let Some(g) = disc_at(stream, x as f32, y as f32, BLOB_CELL_PX, P_BLOB, p, radius) {
                label = BLOB_CLASSES[(g >> 48) as usize % BLOB_CLASSES.len()] as u8;
            }
        }
        label
    }

    /// Fills one row of the noisy label image.
    pub(crate) fn apply_row(
        &self,
        stream: &Stream,
        truth: &TruthImage<'_>,
        y: usize,
        out: &mut [u8],
    ) {
        for (x, o) in out.iter_mut().enumerate() {
            *o = self.label_at(stream, truth, x, y);
        }
    }
}
