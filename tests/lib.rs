//! The workspace's end-to-end test package (`tests/`): tests that cross the libraries from a
//! scan on disk to `target_from_source`, and the committed fixture pair they share
//! (`tests/fixtures/synth-05-51-55/`, two small synthetic HDL-64E scans 5.4 m apart with their
//! ground truth), so that registration is tested on every machine, with or without the real
//! KITTI frames of `../shared/data`. The command-line end-to-end tests (`apr demo`, `apr
//! train` stopped and resumed, `apr eval --resume`, `apr sweep`) live in `crates/apr-cli/tests`,
//! where cargo provides the freshly built `apr` binary (`CARGO_BIN_EXE_apr` exists only for the
//! binary's own package).

use std::path::{Path, PathBuf};

use apr_cloud::{PointCloud, Pose};

/// The folder of the fixture pair.
pub fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/synth-05-51-55")
}

/// The fixture pair: (source, target, ground-truth `target_from_source`).
pub fn fixture_pair() -> (PointCloud, PointCloud, Pose) {
    let dir = fixture_dir();
    let read = |name: &str| {
        apr_cloud::io::read_kitti_bin(&dir.join(name))
            .unwrap_or_else(|e| panic!("the committed fixture {name}: {e}"))
    };
    let text = std::fs::read_to_string(dir.join("gt.txt")).expect("the committed fixture gt.txt");
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse().expect("a number in gt.txt"))
        .collect();
    assert_eq!(v.len(), 16, "gt.txt holds a 4 × 4 matrix");
    let rows = [
        [v[0], v[1], v[2], v[3]],
        [v[4], v[5], v[6], v[7]],
        [v[8], v[9], v[10], v[11]],
    ];
    (
        read("source.bin"),
        read("target.bin"),
        apr_cloud::pose_from_rows(&rows),
    )
}
