//! Inputs shared by the crate's benches: the KITTI frame they run on, its voxels nearest the
//! sensor, and seeded normal draws. Each bench uses part of it.
#![allow(dead_code)]

use std::path::PathBuf;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// KITTI 00 frame 0 under `../shared/data`, when it is there.
pub fn kitti_frame() -> Option<PathBuf> {
    let p = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data"))
        .join("kitti-00/sequences/00/velodyne/000000.bin");
    p.is_file().then_some(p)
}

/// The `n` voxels (of `voxel` m) of [`kitti_frame`] nearest the sensor, sorted
/// lexicographically and batched as `[0, x, y, z]` (the voxel set of the sparse-convolution
/// peers).
pub fn nearest_voxels(n: usize, voxel: f32) -> Option<Vec<[i32; 4]>> {
    let cloud = apr_cloud::io::read_kitti_bin(&kitti_frame()?).ok()?;
    let q = apr_cloud::voxel::quantize(cloud.positions(), voxel).ok()?;
    let mut v: Vec<([i32; 3], f64)> = q
        .coords
        .iter()
        .map(|c| {
            let d: f64 = c
                .iter()
                .map(|&x| ((x as f64 + 0.5) * voxel as f64).powi(2))
                .sum();
            (*c, d)
        })
        .collect();
    v.sort_by(|a, b| a.1.total_cmp(&b.1));
    let mut sel: Vec<[i32; 3]> = v.into_iter().take(n).map(|(c, _)| c).collect();
    sel.sort();
    Some(sel.into_iter().map(|c| [0, c[0], c[1], c[2]]).collect())
}

/// `n` draws of `N(0, scale²)` from a ChaCha8 stream of `seed`.
pub fn normal(seed: u64, n: usize, scale: f32) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| scale * <StandardNormal as Distribution<f32>>::sample(&StandardNormal, &mut rng))
        .collect()
}
