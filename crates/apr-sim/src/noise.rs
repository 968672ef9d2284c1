//! Random numbers that do not depend on threads.
//!
//! World generation is serial and draws from one ChaCha8 stream per town. Sensor noise is
//! drawn in parallel, so it must not depend on which thread handles which ray: every ray gets
//! its own fixed window of a ChaCha8 keystream. The key comes from the sequence seed, the
//! stream number is the frame index, and the window of ray `r` starts at word `r ·
//! WORDS_PER_RAY` ([`RayNoise::for_ray`] seeks there with `set_word_pos`, which ChaCha does in
//! constant time). Each ray consumes exactly [`DRAWS_PER_RAY`] `u64`s whether it hits or not,
//! so the noise of a ray is a pure function of (seed, frame, ray).

use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `u64` draws each ray consumes.
pub(crate) const DRAWS_PER_RAY: u64 = 6;
const WORDS_PER_RAY: u128 = 2 * DRAWS_PER_RAY as u128;

/// A standard normal deviate (Box–Muller) from `rng`.
pub(crate) fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random();
    let u2: f64 = rng.random();
    box_muller(1.0 - u1, u2).0
}

/// Two independent standard normal deviates from uniforms `u1` in (0, 1] and `u2` in [0, 1).
pub(crate) fn box_muller(u1: f64, u2: f64) -> (f64, f64) {
    let r = (-2.0 * u1.ln()).sqrt();
    let a = std::f64::consts::TAU * u2;
    (r * a.cos(), r * a.sin())
}

/// A uniform in [0, 1) from the top 53 bits of `x`.
pub(crate) fn unit(x: u64) -> f64 {
    (x >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// SplitMix64's finaliser: a bijective mix used to derive seeds.
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The seed of part `part` (e.g. a sequence index) of something seeded with `seed`.
pub(crate) fn derive_seed(seed: u64, part: u64) -> u64 {
    mix64(mix64(seed) ^ part.wrapping_mul(0xd6e8_feb8_6659_fd93))
}

/// The per-frame noise source: one keystream per frame, one window per ray.
#[derive(Debug, Clone)]
pub(crate) struct RayNoise {
    rng: ChaCha8Rng,
}

impl RayNoise {
    /// The noise of frame `frame` of a sequence seeded with `seed`.
    pub(crate) fn new(seed: u64, frame: u64) -> RayNoise {
        let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, 0x006e_6f69_7365));
        rng.set_stream(frame);
        RayNoise { rng }
    }

    /// A generator positioned at the window of ray `ray`.
    pub(crate) fn for_ray(&self, ray: u64) -> ChaCha8Rng {
        let mut rng = self.rng.clone();
        rng.set_word_pos(u128::from(ray) * WORDS_PER_RAY);
        rng
    }
}

/// Reads the next [`DRAWS_PER_RAY`] uniforms of a ray's window.
pub(crate) fn ray_uniforms(rng: &mut ChaCha8Rng) -> [f64; DRAWS_PER_RAY as usize] {
    std::array::from_fn(|_| unit(rng.next_u64()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_windows_do_not_depend_on_how_rays_are_visited() {
        let n = RayNoise::new(42, 3);
        // Sequentially: one generator walking through rays 0..10.
        let mut seq = n.for_ray(0);
        let walked: Vec<_> = (0..10).map(|_| ray_uniforms(&mut seq)).collect();
        // Out of order, each ray seeking its own window.
        for r in (0..10).rev() {
            assert_eq!(ray_uniforms(&mut n.for_ray(r)), walked[r as usize]);
        }
        // Another frame or seed gives other numbers.
        assert_ne!(
            ray_uniforms(&mut RayNoise::new(42, 4).for_ray(0)),
            walked[0]
        );
        assert_ne!(
            ray_uniforms(&mut RayNoise::new(43, 3).for_ray(0)),
            walked[0]
        );
    }

    #[test]
    fn box_muller_has_unit_variance() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let xs: Vec<f64> = (0..20000).map(|_| gaussian(&mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / xs.len() as f64;
        assert!(mean.abs() < 0.03, "{mean}");
        assert!((var - 1.0).abs() < 0.04, "{var}");
        assert!(unit(u64::MAX) < 1.0 && unit(0) == 0.0);
        assert_ne!(derive_seed(1, 0), derive_seed(1, 1));
    }
}
