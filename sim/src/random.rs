//! The simulator's one source of deterministic randomness: SplitMix64 mixing, uniform values
//! from hashes and a SplitMix64 stream. World generation, sensor noise and odometry drift all
//! derive their draws from these, so the same arguments give the same bytes on any thread count.

/// SplitMix64's increment (the golden-ratio constant).
pub(crate) const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// SplitMix64's finaliser: a strong, bijective 64-bit mix.
#[inline]
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The top 53 bits of a hash as a uniform value in [0, 1).
#[inline]
pub(crate) fn unit(h: u64) -> f64 {
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// A SplitMix64 stream.
#[derive(Debug, Clone)]
pub(crate) struct SplitMix(u64);

impl SplitMix {
    /// A stream starting from `seed`.
    pub(crate) fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// Next 64 random bits.
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(GOLDEN);
        mix64(self.0)
    }

    /// Uniform in [0, 1).
    pub(crate) fn f64(&mut self) -> f64 {
        unit(self.next_u64())
    }

    /// Uniform in [lo, hi).
    pub(crate) fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.f64()
    }

    /// A standard normal sample (Box–Muller).
    pub(crate) fn normal(&mut self) -> f64 {
        let u1 = self.f64().max(1e-300);
        let u2 = self.f64();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_moments() {
        let mut r = SplitMix::new(42);
        let n = 20_000;
        let (mut s, mut s2, mut g2) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let u = r.f64();
            s += u;
            s2 += u * u;
            g2 += r.normal().powi(2);
        }
        let mean = s / n as f64;
        assert!((mean - 0.5).abs() < 0.01, "{mean}");
        assert!((s2 / n as f64 - 1.0 / 3.0).abs() < 0.01);
        assert!((g2 / n as f64 - 1.0).abs() < 0.05);
        assert_eq!(SplitMix::new(7).next_u64(), SplitMix::new(7).next_u64());
    }
}
