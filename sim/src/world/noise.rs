//! Deterministic hashing, a SplitMix64 stream and 2-D gradient noise with fractal sums.
//!
//! All randomness of a world derives from these functions of (seed, integer coordinates), so the
//! same world id gives the same world bit for bit, independent of tile order or threads.

pub(crate) use crate::random::{SplitMix as Rng, mix64, unit};

/// Hash of a seed and a list of integer keys.
#[inline]
pub(crate) fn hash(seed: u64, keys: &[i64]) -> u64 {
    let mut h = mix64(seed ^ 0x9e37_79b9_7f4a_7c15);
    for &k in keys {
        h = mix64(h ^ (k as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
    }
    h
}

/// Sixteen unit gradient directions.
const GRADS: [(f64, f64); 16] = {
    let mut g = [(0.0, 0.0); 16];
    // cos/sin of k·22.5°, written out because const fn trigonometry is unavailable.
    let c = [
        1.0,
        0.923_879_532_511_286_7,
        std::f64::consts::FRAC_1_SQRT_2,
        0.382_683_432_365_089_8,
        0.0,
        -0.382_683_432_365_089_8,
        -std::f64::consts::FRAC_1_SQRT_2,
        -0.923_879_532_511_286_7,
    ];
    let mut k = 0;
    while k < 16 {
        let cos = if k < 8 { c[k] } else { -c[k - 8] };
        let sk = (k + 12) % 16; // sin(θ) = cos(θ − 90°)
        let sin = if sk < 8 { c[sk] } else { -c[sk - 8] };
        g[k] = (cos, sin);
        k += 1;
    }
    g
};

/// One-mix lattice hash for noise (the field seeds are already well mixed).
#[inline(always)]
fn lattice(seed: u64, cx: i64, cy: i64) -> u64 {
    mix64(
        seed ^ (cx as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
            ^ (cy as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f),
    )
}

/// (sin, cos) of 0.5·o for the per-octave rotation of [`fbm`].
const OCTAVE_ROT: [(f64, f64); 8] = [
    (0.0, 1.0),
    (0.479_425_538_604_203, 0.877_582_561_890_372_8),
    (0.841_470_984_807_896_5, 0.540_302_305_868_139_8),
    (0.997_494_986_604_054_4, 0.070_737_201_667_702_9),
    (0.909_297_426_825_681_7, -0.416_146_836_547_142_4),
    (0.598_472_144_103_956_5, -0.801_143_615_546_933_7),
    (0.141_120_008_059_867_2, -0.989_992_496_600_445_4),
    (-0.350_783_227_689_619_84, -0.936_456_687_290_796_3),
];

/// `floor` without the libm call the baseline x86-64 target makes of `f64::floor`.
#[inline(always)]
pub(crate) fn fast_floor(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x { i - 1 } else { i }
}

#[inline]
fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// 2-D gradient (Perlin-style) noise in [-1, 1] with unit lattice spacing.
#[inline]
pub(crate) fn gradient(seed: u64, x: f64, y: f64) -> f64 {
    let (ix, iy) = (fast_floor(x), fast_floor(y));
    let (xf, yf) = (ix as f64, iy as f64);
    let (fx, fy) = (x - xf, y - yf);
    let corner = |cx: i64, cy: i64, ox: f64, oy: f64| {
        let (gx, gy) = GRADS[(lattice(seed, cx, cy) >> 60) as usize];
        gx * ox + gy * oy
    };
    let n00 = corner(ix, iy, fx, fy);
    let n10 = corner(ix + 1, iy, fx - 1.0, fy);
    let n01 = corner(ix, iy + 1, fx, fy - 1.0);
    let n11 = corner(ix + 1, iy + 1, fx - 1.0, fy - 1.0);
    let (u, v) = (fade(fx), fade(fy));
    let a = n00 + (n10 - n00) * u;
    let b = n01 + (n11 - n01) * u;
    // 2-D gradient noise with unit gradients is bounded by √2/2; rescale to [-1, 1].
    ((a + (b - a) * v) * std::f64::consts::SQRT_2).clamp(-1.0, 1.0)
}

/// Fractal sum of `octaves` gradient-noise octaves (lacunarity 2, gain 0.5), normalised to
/// [-1, 1]; `x`, `y` in units of the largest wavelength.
pub(crate) fn fbm(seed: u64, x: f64, y: f64, octaves: u32) -> f64 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
    for o in 0..octaves {
        // Rotating each octave a little hides the lattice axes.
        let (s, c) = OCTAVE_ROT[o as usize % OCTAVE_ROT.len()];
        let (rx, ry) = (c * x - s * y, s * x + c * y);
        sum += amp * gradient(seed.wrapping_add(o as u64 * 7919), rx * f, ry * f);
        norm += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

/// Cheap value noise in [-1, 1] for colour textures (f32, unit lattice).
#[inline]
pub(crate) fn value(seed: u64, x: f64, y: f64) -> f32 {
    let (ix, iy) = (fast_floor(x), fast_floor(y));
    let (xf, yf) = (ix as f64, iy as f64);
    let (fx, fy) = ((x - xf) as f32, (y - yf) as f32);
    let v = |cx: i64, cy: i64| (unit(lattice(seed, cx, cy)) as f32) * 2.0 - 1.0;
    let (u, w) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let a = v(ix, iy) + (v(ix + 1, iy) - v(ix, iy)) * u;
    let b = v(ix, iy + 1) + (v(ix + 1, iy + 1) - v(ix, iy + 1)) * u;
    a + (b - a) * w
}

/// Hermite smoothstep of `x` between `e0` and `e1` (either order).
#[inline]
pub(crate) fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_continuous_and_seeded() {
        let mut max = 0.0f64;
        for i in 0..20_000 {
            let (x, y) = (i as f64 * 0.0137, (i % 97) as f64 * 0.31);
            let n = gradient(7, x, y);
            max = max.max(n.abs());
            assert!((gradient(7, x + 1e-7, y) - n).abs() < 1e-5);
            assert_eq!(fast_floor(x - 3.3), (x - 3.3).floor() as i64);
        }
        assert!(max > 0.5 && max <= 1.0, "{max}");
        assert_ne!(gradient(7, 0.3, 0.4), gradient(8, 0.3, 0.4));
        assert!(fbm(3, 12.3, -4.5, 5).abs() <= 1.0);
        assert_eq!(
            (fast_floor(-2.0), fast_floor(-1.5), fast_floor(0.0)),
            (-2, -2, 0)
        );
        for (o, (s, c)) in OCTAVE_ROT.iter().enumerate() {
            let (es, ec) = (0.5 * o as f64).sin_cos();
            assert!((s - es).abs() < 1e-12 && (c - ec).abs() < 1e-12);
        }
        for (k, g) in GRADS.iter().enumerate() {
            let a = k as f64 * 22.5f64.to_radians();
            assert!((g.0 - a.cos()).abs() < 1e-12 && (g.1 - a.sin()).abs() < 1e-12);
        }
    }
}
