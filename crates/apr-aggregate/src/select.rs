//! Non-key-frame selection (FCGF_APR's `_get_complement_frames`, `lib/complement_data_loader.py`).
//!
//! For a key frame `k` with LiDAR centre `c_k` and `R = ψ·α`:
//!
//! * left window `[max(0, k − W), k)`, right window `[k, k + W)` with `W = 10·R` frames;
//! * for `i = 1..=ψ`: `L_i` = the **last** frame of the left window farther than `i·α` from
//!   `c_k` (the temporally nearest such frame behind), `R_i` = the **first** frame of the right
//!   window farther than `i·α` (the nearest ahead);
//! * the result is `[L_1, …, L_ψ, R_1, …, R_ψ]` (the key frame itself never belongs to it), or
//!   `None` as soon as one `L_i` or `R_i` does not exist.
//!
//! Distances are Euclidean between LiDAR centres (pose translations), not along the trajectory.
//! Like the reference, a frame may appear twice when the distance to the key frame is not
//! monotone in time (the vehicle turning back).

/// Euclidean distance of two centres \[m\].
#[inline]
pub fn centre_distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

/// The 2ψ non-key frames of `key` (positions into `centres`), or `None` when the
/// neighbourhood is incomplete or `key` is out of range; see the module docs.
///
/// `num_per_side` = ψ, `spacing` = α \[m\], `window` = W \[frames\].
pub fn select_non_key_frames(
    centres: &[[f64; 3]],
    key: usize,
    num_per_side: usize,
    spacing: f64,
    window: usize,
) -> Option<Vec<usize>> {
    let ck = centres.get(key)?;
    let mut out = Vec::with_capacity(2 * num_per_side);
    let lo = key.saturating_sub(window);
    for i in 1..=num_per_side {
        let thr = i as f64 * spacing;
        let found = (lo..key)
            .rev()
            .find(|&j| centre_distance(&centres[j], ck) > thr)?;
        out.push(found);
    }
    let hi = key.saturating_add(window).min(centres.len());
    for i in 1..=num_per_side {
        let thr = i as f64 * spacing;
        let found = (key..hi).find(|&j| centre_distance(&centres[j], ck) > thr)?;
        out.push(found);
    }
    Some(out)
}

/// Whether `key` has a complete neighbourhood (cheaper to read than `.is_some()` at call sites).
pub fn has_non_key_frames(
    centres: &[[f64; 3]],
    key: usize,
    num_per_side: usize,
    spacing: f64,
    window: usize,
) -> bool {
    select_non_key_frames(centres, key, num_per_side, spacing, window).is_some()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames 1 m apart on a straight line.
    fn line(n: usize) -> Vec<[f64; 3]> {
        (0..n).map(|i| [i as f64, 0.0, 0.0]).collect()
    }

    #[test]
    fn nearest_frames_beyond_each_multiple_of_alpha() {
        let c = line(100);
        // Key 50, ψ = 2, α = 10: behind, last frame with d > 10 is 39, d > 20 is 29;
        // ahead, first with d > 10 is 61, d > 20 is 71.
        assert_eq!(
            select_non_key_frames(&c, 50, 2, 10.0, 200),
            Some(vec![39, 29, 61, 71])
        );
        // Strictly farther: a frame at exactly 10 m does not count.
        assert_eq!(select_non_key_frames(&c, 50, 1, 10.0, 200).unwrap()[0], 39);
    }

    #[test]
    fn incomplete_neighbourhoods_are_none() {
        let c = line(100);
        // Not enough frames behind frame 15 for d > 20.
        assert_eq!(select_non_key_frames(&c, 15, 2, 10.0, 200), None);
        // Not enough ahead of frame 85.
        assert_eq!(select_non_key_frames(&c, 85, 2, 10.0, 200), None);
        // The window limits the search: 15 frames cannot reach 20 m.
        assert_eq!(select_non_key_frames(&c, 50, 2, 10.0, 15), None);
        // Window 21 frames reaches exactly: left [29, 50), right [50, 71) (71 excluded).
        assert_eq!(select_non_key_frames(&c, 50, 2, 10.0, 21), None);
        assert!(select_non_key_frames(&c, 50, 2, 10.0, 22).is_some());
        assert_eq!(select_non_key_frames(&c, 100, 1, 1.0, 10), None);
    }

    #[test]
    fn a_stop_is_skipped_in_time_not_in_frames() {
        // The vehicle stands still for 30 frames at x = 5 before moving on.
        let mut c: Vec<[f64; 3]> = (0..5).map(|i| [i as f64, 0.0, 0.0]).collect();
        c.extend((0..30).map(|_| [5.0, 0.0, 0.0]));
        c.extend((6..40).map(|i| [i as f64, 0.0, 0.0]));
        // Key = the first frame after the stop (x = 6, index 35): behind, d > 3 first happens
        // at x = 2 (index 2); the stationary frames at x = 5 are 1 m away.
        let nk = select_non_key_frames(&c, 35, 1, 3.0, 100).unwrap();
        assert_eq!(nk, vec![2, 39]);
    }
}
