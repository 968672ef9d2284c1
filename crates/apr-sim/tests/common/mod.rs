//! Shared helpers of the integration tests (each test crate uses some of them).
#![allow(dead_code)]

use apr_sim::SimConfig;

/// A light HDL-64E for tests: 500 firings per revolution instead of 2083, a 3 × 3-block town
/// with a narrow countryside band.
pub fn light_config() -> SimConfig {
    let mut c = SimConfig::hdl64e();
    c.sensor.num_columns = 500;
    c.world.num_blocks = [3, 3];
    c.world.outskirts_width = 40.0;
    c
}

/// Every file under `dir` (recursively) with its bytes, sorted by relative path.
pub fn tree_bytes(dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    fn walk(root: &std::path::Path, dir: &std::path::Path, out: &mut Vec<(String, Vec<u8>)>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().to_string();
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out);
    out.sort();
    out
}
