//! The HDL-64E preset reproduces KITTI's point statistics on a typical street: points per
//! frame in 100k–130k and, for every horizontal-range bin and for the share of points lower
//! than 1.4 m below the sensor, within a factor of 1.5 of KITTI 00 (12 / 41 / 34 / 10 / 4 % and
//! 55 %, measured on `../shared/data/kitti-00`; checked again below when that data is here).
//! The full comparison table is produced by `examples/realism.rs` (docs/RESULTS.md).

use std::path::Path;

use apr_sim::stats::{FrameStats, frame_stats, mean_stats};
use apr_sim::{SimConfig, Simulation, sequence_seed};

/// KITTI 00's figures: fractions per bin (0–5, 5–10, 10–20, 20–40, 40–80 m) and low fraction.
const KITTI_RANGE: [f64; 5] = [0.12, 0.41, 0.34, 0.10, 0.04];
const KITTI_LOW: f64 = 0.55;

fn within(sim: f64, real: f64, factor: f64) -> bool {
    sim <= real * factor && sim >= real / factor
}

fn check(s: &FrameStats, what: &str) {
    for k in 0..5 {
        assert!(
            within(s.range_fractions[k], KITTI_RANGE[k], 1.5),
            "{what}: range bin {k}: {:.3} vs KITTI {:.3}",
            s.range_fractions[k],
            KITTI_RANGE[k]
        );
    }
    assert!(
        within(s.low_fraction, KITTI_LOW, 1.5),
        "{what}: low fraction {:.3}",
        s.low_fraction
    );
}

#[test]
fn hdl64e_frames_look_like_kitti() {
    let cfg = SimConfig::hdl64e();
    let mut frames = Vec::new();
    for s in 0..2 {
        // Frames 2 s apart along each drive.
        let sim = Simulation::new(&cfg, sequence_seed(0, s), 41).unwrap();
        for i in [0, 20, 40] {
            let scan = sim.scan(i).unwrap();
            let st = frame_stats(scan.cloud.positions());
            assert!(
                (100_000.0..=130_000.0).contains(&st.num_points),
                "sequence {s} frame {i}: {} points",
                st.num_points
            );
            frames.push(st);
        }
    }
    let mean = mean_stats(&frames);
    check(&mean, "simulated");
    // The density falls with range: the 5–10 m bin holds more than the 20–40 m bin, which
    // holds more than the 40–80 m bin.
    assert!(mean.range_fractions[1] > 2.0 * mean.range_fractions[3]);
    assert!(mean.range_fractions[3] > mean.range_fractions[4]);

    let real = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/kitti-00/sequences/00/velodyne");
    if !real.is_dir() {
        println!("skipping the real-KITTI half: {} is absent", real.display());
        return;
    }
    let mut stats = Vec::new();
    for i in (0..31).step_by(5) {
        let cloud = apr_cloud::io::read_kitti_bin(&real.join(format!("{i:06}.bin"))).unwrap();
        let st = frame_stats(cloud.positions());
        assert!(
            (113_000.0..=125_000.0).contains(&st.num_points),
            "{}",
            st.num_points
        );
        stats.push(st);
    }
    let real = mean_stats(&stats);
    // The reference figures are what the real frames give (to 2 percentage points).
    for k in 0..5 {
        assert!(
            (real.range_fractions[k] - KITTI_RANGE[k]).abs() < 0.02,
            "bin {k}"
        );
    }
    assert!((real.low_fraction - KITTI_LOW).abs() < 0.02);
    check(&real, "real");
}
