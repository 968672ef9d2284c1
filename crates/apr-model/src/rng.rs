//! Random streams: every draw of a run comes from a ChaCha8 stream derived from the experiment
//! seed and the position in the run, so the state of every stream is a pure function of the
//! counters a checkpoint stores (stage, epoch, step, pair) and a resumed run draws exactly what
//! the uninterrupted run would have drawn. (candle's CPU generator cannot be seeded.)

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// What a stream is used for; part of its derivation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Purpose {
    /// Weight initialisation (`apr_sparse::seeded_var_builder`'s seed).
    Init = 1,
    /// The order of a stage's training pairs in an epoch: (stage, epoch).
    Shuffle = 2,
    /// The augmentation of one pair: (stage, epoch, position in the epoch).
    Augment = 3,
    /// The loss's sampling of positives and negative candidates: (stage, epoch, step).
    Loss = 4,
    /// The points sampled from a validation pair: (stage, pair) — the same every epoch, as
    /// FCGF resets its validation loader's seed.
    Validation = 5,
    /// The point sampling and RANSAC of one evaluation pair: (sequence hash, t0, t1, role).
    Evaluation = 6,
    /// Predator's neighbour calibration: the order of the pairs, then each pair's
    /// augmentation (pair position).
    Calibration = 7,
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A 64-bit key for (seed, purpose, indices).
pub fn derive(seed: u64, purpose: Purpose, indices: &[u64]) -> u64 {
    let mut h = splitmix64(seed ^ splitmix64(purpose as u64));
    for &i in indices {
        h = splitmix64(h ^ splitmix64(i.wrapping_add(0x632b_e59b_d9b4_e019)));
    }
    h
}

/// The stream of (seed, purpose, indices).
pub fn stream(seed: u64, purpose: Purpose, indices: &[u64]) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(derive(seed, purpose, indices))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngExt;

    #[test]
    fn streams_differ_by_every_part_and_repeat_exactly() {
        let a = derive(0, Purpose::Augment, &[0, 1, 2]);
        assert_eq!(a, derive(0, Purpose::Augment, &[0, 1, 2]));
        for other in [
            derive(1, Purpose::Augment, &[0, 1, 2]),
            derive(0, Purpose::Loss, &[0, 1, 2]),
            derive(0, Purpose::Augment, &[0, 2, 1]),
            derive(0, Purpose::Augment, &[0, 1]),
        ] {
            assert_ne!(a, other);
        }
        let x: u64 = stream(7, Purpose::Shuffle, &[3]).random();
        let y: u64 = stream(7, Purpose::Shuffle, &[3]).random();
        assert_eq!(x, y);
    }
}
