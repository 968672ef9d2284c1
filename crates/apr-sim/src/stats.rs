//! Realism statistics of a frame: the figures `docs/RESULTS.md` compares with real KITTI.
//!
//! Horizontal range `√(x² + y²)` in the LiDAR frame, binned as 0–5, 5–10, 10–20, 20–40 and
//! 40–80 m (points beyond 80 m fall in no bin); and the fraction of points more than 1.4 m
//! below the sensor (`z < −1.4`), which for a sensor 1.73 m up is essentially the ground.

/// Upper edges of the horizontal-range bins \[m\]; the first bin starts at 0.
pub const RANGE_EDGES: [f64; 5] = [5.0, 10.0, 20.0, 40.0, 80.0];

/// Height below the sensor that counts as low (ground) \[m\].
pub const LOW_DEPTH: f64 = 1.4;

/// Statistics of one frame or the mean over frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameStats {
    /// Points (mean over frames for an average).
    pub num_points: f64,
    /// Fraction of points per range bin ([`RANGE_EDGES`]).
    pub range_fractions: [f64; 5],
    /// Fraction of points with `z < −`[`LOW_DEPTH`].
    pub low_fraction: f64,
}

/// The statistics of one cloud (LiDAR frame).
pub fn frame_stats(points: &[[f32; 3]]) -> FrameStats {
    let mut bins = [0usize; 5];
    let mut low = 0usize;
    for p in points {
        let r = f64::from(p[0]).hypot(f64::from(p[1]));
        if let Some(k) = RANGE_EDGES.iter().position(|&e| r < e) {
            bins[k] += 1;
        }
        if f64::from(p[2]) < -LOW_DEPTH {
            low += 1;
        }
    }
    let n = points.len().max(1) as f64;
    FrameStats {
        num_points: points.len() as f64,
        range_fractions: bins.map(|b| b as f64 / n),
        low_fraction: low as f64 / n,
    }
}

/// The mean of per-frame statistics (every frame weighs the same).
pub fn mean_stats(frames: &[FrameStats]) -> FrameStats {
    let n = frames.len().max(1) as f64;
    let mut out = FrameStats {
        num_points: 0.0,
        range_fractions: [0.0; 5],
        low_fraction: 0.0,
    };
    for f in frames {
        out.num_points += f.num_points / n;
        out.low_fraction += f.low_fraction / n;
        for k in 0..5 {
            out.range_fractions[k] += f.range_fractions[k] / n;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_and_low_fraction() {
        let pts = [
            [1.0, 0.0, -1.6],
            [0.0, 7.0, -1.5],
            [12.0, 0.0, 0.0],
            [-30.0, 0.0, 2.0],
            [0.0, -50.0, 0.0],
            [100.0, 0.0, 0.0],
            [3.0, 4.0, -1.39],
            [5.0, 0.0, 0.0],
        ];
        let s = frame_stats(&pts);
        assert_eq!(s.num_points, 8.0);
        assert_eq!(
            s.range_fractions,
            [1.0 / 8.0, 3.0 / 8.0, 1.0 / 8.0, 1.0 / 8.0, 1.0 / 8.0]
        );
        assert_eq!(s.low_fraction, 2.0 / 8.0);
        let m = mean_stats(&[s, frame_stats(&[[1.0, 0.0, -2.0]])]);
        assert_eq!(m.num_points, 4.5);
        assert_eq!(m.low_fraction, 0.5 * (0.25 + 1.0));
    }
}
