//! Counter-based randomness for the sensor models.
//!
//! Every random draw is a pure function of (seed, sensor, frame, element, purpose), so the output
//! does not depend on which thread computed which pixel or point, and rendering in parallel gives
//! the same bytes as rendering serially.

pub(crate) use crate::random::unit;

/// One SplitMix64 step: the increment, then the finaliser (so that 0 does not map to 0).
#[inline]
pub(crate) fn mix64(x: u64) -> u64 {
    crate::random::mix64(x.wrapping_add(crate::random::GOLDEN))
}

/// FNV-1a of a sensor name, so each sensor gets its own random stream.
pub(crate) fn name_id(name: &str) -> u64 {
    let mut h: u64 = 0xCBF2_9CE4_8422_2325;
    for b in name.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01B3);
    }
    h
}

/// A random stream keyed by seed, sensor and frame; draws are indexed by element and purpose.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Stream {
    key: u64,
}

impl Stream {
    /// The stream of one sensor's frame (or sweep).
    pub(crate) fn new(seed: u64, sensor: u64, frame: u64) -> Self {
        Self {
            key: mix64(mix64(mix64(seed) ^ sensor) ^ frame),
        }
    }

    /// 64 random bits for draw `purpose` of element `index`.
    #[inline]
    pub(crate) fn bits(&self, index: u64, purpose: u64) -> u64 {
        mix64(self.key ^ mix64(index.wrapping_mul(0x100) ^ purpose))
    }

    /// Uniform in [0, 1).
    #[inline]
    pub(crate) fn uniform(&self, index: u64, purpose: u64) -> f64 {
        unit(self.bits(index, purpose))
    }

    /// Standard normal (Box–Muller on two independent draws).
    #[inline]
    pub(crate) fn normal(&self, index: u64, purpose: u64) -> f64 {
        let h = self.bits(index, purpose);
        let u1 = ((h >> 32) as f64 + 0.5) / 4_294_967_296.0;
        let u2 = (h & 0xFFFF_FFFF) as f64 / 4_294_967_296.0;
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

impl Stream {
    /// Approximately standard normal from one hash (Irwin–Hall sum of four 16-bit uniforms),
    /// for per-pixel noise where a transcendental per draw would cost more than the ray.
    #[inline]
    pub(crate) fn approx_normal(&self, index: u64, purpose: u64) -> f64 {
        let h = self.bits(index, purpose);
        let s = (h & 0xFFFF) + ((h >> 16) & 0xFFFF) + ((h >> 32) & 0xFFFF) + (h >> 48);
        // Sum of four U(0,1): mean 2, variance 4/12.
        (s as f64 / 65_536.0 - 2.0) * 3f64.sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_and_normal_have_the_right_moments() {
        let s = Stream::new(7, name_id("camera_front"), 3);
        let n = 200_000u64;
        let (mut su, mut sn, mut sn2) = (0.0, 0.0, 0.0);
        for i in 0..n {
            let u = s.uniform(i, 0);
            assert!((0.0..1.0).contains(&u));
            su += u;
            let g = s.normal(i, 1);
            sn += g;
            sn2 += g * g;
        }
        let nf = n as f64;
        assert!((su / nf - 0.5).abs() < 0.005);
        assert!((sn / nf).abs() < 0.01);
        assert!((sn2 / nf - 1.0).abs() < 0.02);
    }

    #[test]
    fn streams_differ_by_sensor_and_frame() {
        let a = Stream::new(1, name_id("lidar_front"), 0);
        let b = Stream::new(1, name_id("lidar_left"), 0);
        let c = Stream::new(1, name_id("lidar_front"), 1);
        assert_ne!(a.bits(5, 0), b.bits(5, 0));
        assert_ne!(a.bits(5, 0), c.bits(5, 0));
        assert_eq!(
            a.bits(5, 0),
            Stream::new(1, name_id("lidar_front"), 0).bits(5, 0)
        );
    }
}
