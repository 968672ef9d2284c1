//! Pins the simulator's output: a fixed seed must keep producing exactly the same files.
//!
//! The encoders shipped in `models/` were trained on `apr synth --seed 0` output and `apr demo`
//! simulates its test sequence with the current code, so a change of the output (even in the
//! last bit of a coordinate) silently moves the demo's data away from the training data. Speed
//! work on the ray caster must keep every ray's arithmetic; this test catches it when it does
//! not. A deliberate change of the simulator must update the digest below *and* retrain the
//! shipped models (models/README.md).

mod common;

use apr_sim::{Simulation, output::write_kitti_sequence};

/// FNV-1a (64 bit) over every file's name and bytes, in name order.
fn digest(files: &[(String, Vec<u8>)]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for (name, bytes) in files {
        eat(name.as_bytes());
        eat(&(bytes.len() as u64).to_le_bytes());
        eat(bytes);
    }
    h
}

#[test]
fn seed_7_light_sequence_is_unchanged() {
    let dir = tempfile::tempdir().unwrap();
    let sim = Simulation::new(&common::light_config(), 7, 3).unwrap();
    write_kitti_sequence(dir.path(), 0, &sim, |_| {}).unwrap();
    let files = common::tree_bytes(dir.path());
    assert!(files.len() >= 3 * 2, "{} files", files.len());
    let d = digest(&files);
    assert_eq!(
        d, GOLDEN,
        "the simulator's output changed (digest {d:#018x}); see this file's header"
    );
}

/// The digest of the output of commit 45073bb (the shipped models' training data) for this config.
const GOLDEN: u64 = 0x1b4b_dcc5_27b6_175c;
