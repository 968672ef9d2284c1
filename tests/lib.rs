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
    let truth = apr_cloud::io::read_pose_matrix(&dir.join("gt.txt"))
        .unwrap_or_else(|e| panic!("the committed fixture gt.txt: {e}"));
    (read("source.bin"), read("target.bin"), truth)
}
