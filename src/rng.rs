//! SplitMix64 (Steele, Lea & Flood, "Fast splittable pseudorandom number
//! generators", OOPSLA 2014; Vigna's reference `splitmix64.c`): the one small
//! generator and 64-bit mix of the crate.
//!
//! - [`splitmix64`] is a stateless hash: the generator's output for a given
//!   state. It backs the stable curve choice of [`crate::bake`] (seeded by
//!   curve identity, so the same on every run, platform and thread count).
//! - [`SplitMix64`] is the seeded stream, for deterministic test scenes,
//!   benchmarks and synthetic clouds.
//!
//! Nothing here is thread-local or time-seeded: a value depends only on its
//! seed and position in the stream.

/// The stream's increment: 2⁶⁴ / φ, odd.
pub const GOLDEN_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// SplitMix64's output for the state `x`: `x + GOLDEN_GAMMA` through the
/// finaliser (a bijection of `u64`). `splitmix64(s)` is the first value of
/// [`SplitMix64::new(s)`](SplitMix64::new).
#[inline]
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(GOLDEN_GAMMA);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Uniform in [0, 1) from the top 24 bits of `h` (exact in f32).
#[inline]
pub fn unit_f32(h: u64) -> f32 {
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Uniform in [0, 1) from the top 53 bits of `h` (exact in f64).
#[inline]
pub fn unit_f64(h: u64) -> f64 {
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// The seeded SplitMix64 stream: each output is [`splitmix64`] of the state,
/// which then advances by the increment ([`GOLDEN_GAMMA`] unless given).
#[derive(Clone, Debug)]
pub struct SplitMix64 {
    state: u64,
    gamma: u64,
}

impl SplitMix64 {
    /// The reference stream (Vigna's `splitmix64.c` seeded with `seed`).
    pub fn new(seed: u64) -> Self {
        Self::with_gamma(seed, GOLDEN_GAMMA)
    }

    /// A stream from `state` with its own increment `gamma` (Steele et al.'s
    /// splittable generators carry one each; any odd `gamma` gives the full
    /// period 2⁶⁴). Outputs `splitmix64(state)`, `splitmix64(state + gamma)`, …
    pub fn with_gamma(state: u64, gamma: u64) -> Self {
        Self { state, gamma }
    }

    pub fn next_u64(&mut self) -> u64 {
        let z = splitmix64(self.state);
        self.state = self.state.wrapping_add(self.gamma);
        z
    }

    /// Uniform in [0, 1) ([`unit_f32`] of the next value).
    pub fn next_f32(&mut self) -> f32 {
        unit_f32(self.next_u64())
    }

    /// A uniformly random unit vector (rejection from the cube: points in the
    /// unit ball, not too near its centre, normalised).
    pub fn unit_vector(&mut self) -> glam::Vec3 {
        loop {
            let v = glam::Vec3::new(self.next_f32(), self.next_f32(), self.next_f32()) * 2.0 - glam::Vec3::ONE;
            let l = v.length_squared();
            if l > 1e-4 && l <= 1.0 {
                return v / l.sqrt();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // Vigna's splitmix64.c seeded with 1234567.
    #[test]
    fn the_stream_matches_the_reference_generator() {
        let mut r = SplitMix64::new(1_234_567);
        assert_eq!(
            [r.next_u64(), r.next_u64(), r.next_u64()],
            [6_457_827_717_110_365_317, 3_203_168_211_198_807_973, 9_817_491_932_198_370_423]
        );
        assert_eq!(splitmix64(1_234_567), 6_457_827_717_110_365_317);
    }

    #[test]
    fn a_custom_increment_steps_the_state_by_it() {
        let mut r = SplitMix64::with_gamma(10, 1);
        assert_eq!([r.next_u64(), r.next_u64()], [splitmix64(10), splitmix64(11)]);
    }

    #[test]
    fn unit_maps_cover_zero_to_one_exclusive() {
        assert_eq!(unit_f32(0), 0.0);
        assert_eq!(unit_f64(0), 0.0);
        assert!(unit_f32(u64::MAX) < 1.0);
        assert!(unit_f64(u64::MAX) < 1.0);
        assert_eq!(unit_f32(1 << 63), 0.5);
        assert_eq!(unit_f64(1 << 63), 0.5);
    }

    #[test]
    fn unit_vectors_are_unit() {
        let mut r = SplitMix64::new(3);
        for _ in 0..1000 {
            assert!((r.unit_vector().length() - 1.0).abs() < 1e-6);
        }
    }
}
