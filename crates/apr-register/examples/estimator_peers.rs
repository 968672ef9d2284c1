//! The two global estimators of `apr-register` on exactly the correspondences that TEASER++
//! gets in `benches/peer_teaser.py`: for every pair of a folder in the peers' layout (`apr eval
//! --export-pairs DIR` writes it: `DIR/pairs.txt`, `DIR/NAME/{source.bin, target.bin,
//! gt.txt}`), FPFH at 0.3 m voxels (the FPFH baseline's normals and radii), mutual matching,
//! then the graph estimator and RANSAC (the FPFH baseline, seed 0), each with and without the
//! ground weighting, no ICP. Writes the
//! correspondences as `DIR/NAME/corr.bin` (little-endian f32, one row `sx sy sz tx ty tz` per
//! correspondence) and the results as `DIR/apr_estimators.json`.
//!
//! ```text
//! cargo run --release -p apr-register --example estimator_peers -- DIR
//! python3 crates/apr-register/benches/peer_teaser.py DIR   # TEASER++ on corr.bin, the table
//! ```

use std::path::{Path, PathBuf};
use std::time::Instant;

use apr_cloud::{Pose, voxel};
use apr_register::{
    Estimator, FpfhConfig, GraphConfig, GroundConfig, NormalConfig, RansacConfig,
    compute_normals_and_fpfh, match_with_distances, pose_error,
};

fn read_matrix(path: &Path) -> Result<Pose, String> {
    apr_cloud::io::read_pose_matrix(path).map_err(|e| e.to_string())
}

fn run(dir: &Path) -> Result<(), String> {
    let list = std::fs::read_to_string(dir.join("pairs.txt"))
        .map_err(|e| format!("{}: {e}", dir.join("pairs.txt").display()))?;
    let estimators = [
        ("graph", Estimator::Graph(GraphConfig::fpfh())),
        (
            "graph_unweighted",
            Estimator::Graph(GraphConfig {
                ground: None,
                ..GraphConfig::fpfh()
            }),
        ),
        ("ransac", Estimator::Ransac(RansacConfig::fpfh_baseline())),
        (
            "ransac_ground",
            Estimator::Ransac(RansacConfig {
                ground: Some(GroundConfig::default()),
                ..RansacConfig::fpfh_baseline()
            }),
        ),
    ];
    let mut rows = Vec::new();
    for name in list.lines().map(str::trim).filter(|l| !l.is_empty()) {
        let folder = dir.join(name);
        let load = |f: &str| {
            let p = folder.join(f);
            let c = apr_cloud::io::read(&p).map_err(|e| format!("{}: {e}", p.display()))?;
            voxel::voxel_downsample(&c, 0.3).map_err(|e| e.to_string())
        };
        let (src, tgt) = (load("source.bin")?, load("target.bin")?);
        let truth = read_matrix(&folder.join("gt.txt"))?;
        let fpfh = |c: &apr_cloud::PointCloud| {
            compute_normals_and_fpfh(
                c.positions(),
                &NormalConfig::default(),
                &FpfhConfig::default(),
            )
            .map(|x| x.1)
            .map_err(|e| e.to_string())
        };
        let (fs, ft) = (fpfh(&src)?, fpfh(&tgt)?);
        let m = match_with_distances(fs.view(), ft.view(), true, 9).map_err(|e| e.to_string())?;
        let mut bytes = Vec::with_capacity(m.correspondences.len() * 24);
        let mut correct = 0usize;
        for c in &m.correspondences {
            let a = src.positions()[c.source as usize];
            let b = tgt.positions()[c.target as usize];
            for v in a.iter().chain(&b) {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            let p = apr_cloud::transform_point(&a, &truth);
            correct += (apr_cloud::dist_sq(&p, &b) < 0.36) as usize;
        }
        let corr_path = folder.join("corr.bin");
        std::fs::write(&corr_path, &bytes).map_err(|e| format!("{}: {e}", corr_path.display()))?;
        // What supports each pose under RANSAC's count (0.6 m) and the truncated score, and how
        // much of the identity's support is ground (below 1.2 m under a sensor at 1.73 m).
        let support = |pose: &Pose| {
            let (mut count, mut truncated, mut ground) = (0usize, 0f64, 0usize);
            for c in &m.correspondences {
                let a = src.positions()[c.source as usize];
                let b = tgt.positions()[c.target as usize];
                let d2 = apr_cloud::dist_sq(&apr_cloud::transform_point(&a, pose), &b) as f64;
                if d2 < 0.36 {
                    count += 1;
                    truncated += 1.0 - d2 / 0.36;
                    ground += (a[2] < -1.2 && b[2] < -1.2) as usize;
                }
            }
            serde_json::json!({"count": count, "truncated": truncated, "ground": ground})
        };
        let mut row = serde_json::json!({
            "support_truth": support(&truth),
            "support_identity": support(&Pose::identity()),
            "pair": name,
            "distance_m": truth.translation.vector.norm(),
            "correspondences": m.correspondences.len(),
            "truth_inlier_ratio": correct as f64 / m.correspondences.len().max(1) as f64,
        });
        for (label, est) in &estimators {
            let t = Instant::now();
            let r = est.estimate(
                src.positions(),
                tgt.positions(),
                &m.correspondences,
                Some(&m.distance_sq),
            );
            let ms = t.elapsed().as_secs_f64() * 1e3;
            row[*label] = match r {
                Ok(r) => {
                    let e = pose_error(&r.target_from_source, &truth);
                    serde_json::json!({"rre_deg": e.rre_deg, "rte_m": e.rte_m, "ms": ms,
                        "iterations": r.num_iterations,
                        "support": support(&r.target_from_source)})
                }
                Err(e) => serde_json::json!({"error": e.to_string(), "ms": ms}),
            };
        }
        eprintln!("{row}");
        rows.push(row);
    }
    let out = dir.join("apr_estimators.json");
    let text = serde_json::to_string_pretty(&rows).map_err(|e| e.to_string())?;
    std::fs::write(&out, text).map_err(|e| format!("{}: {e}", out.display()))?;
    eprintln!("wrote {} pairs into {}", rows.len(), out.display());
    Ok(())
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [dir] = args.as_slice() else {
        eprintln!("usage: estimator_peers DIR   (DIR from `apr eval --export-pairs DIR`)");
        std::process::exit(2);
    };
    if let Err(e) = run(&PathBuf::from(dir)) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
