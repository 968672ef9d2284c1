//! Registers two KITTI `.bin` scans with FPFH + RANSAC + ICP using only `apr-register` (and
//! `apr-cloud` to read the files), and prints the pose, the stage times and, when a ground
//! truth 4×4 (`p_target = T · p_source`) is given, RRE/RTE and the verdicts.
//!
//! ```text
//! cargo run --release -p apr-register --example register_pair -- SOURCE.bin TARGET.bin [GT.txt]
//! ```

use std::error::Error;

use apr_register::{FpfhRegistrationConfig, SuccessCriterion, pose_error, register_fpfh};

fn read_gt(path: &str) -> Result<apr_cloud::Pose, Box<dyn Error>> {
    let text = std::fs::read_to_string(path)?;
    let v: Vec<f64> = text
        .split_whitespace()
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    if v.len() != 16 && v.len() != 12 {
        return Err(format!("{path}: expected 12 or 16 numbers, found {}", v.len()).into());
    }
    let rows: [[f64; 4]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| v[4 * r + c]));
    Ok(apr_cloud::pose_from_rows(&rows))
}

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        return Err("usage: register_pair SOURCE.bin TARGET.bin [GT.txt]".into());
    }
    let source = apr_cloud::io::read_kitti_bin(args[0].as_ref())?;
    let target = apr_cloud::io::read_kitti_bin(args[1].as_ref())?;
    let cfg = FpfhRegistrationConfig::default();
    let out = register_fpfh(&source, &target, &cfg)?;
    println!(
        "target_from_source =\n{}",
        out.registration.target_from_source.to_homogeneous()
    );
    println!("RANSAC: {}", out.global);
    if let Some(icp) = &out.icp {
        println!("ICP:    {icp}");
    }
    let t = &out.timings;
    println!(
        "points {} / {} after {} m voxels; ms: voxel {:.1}, normals+fpfh {:.1}, matching {:.1}, ransac {:.1}, icp {:.1}, total {:.1}",
        out.source.len(),
        out.target.len(),
        cfg.voxel_size,
        t.voxel.as_secs_f64() * 1e3,
        t.features.as_secs_f64() * 1e3,
        t.matching.as_secs_f64() * 1e3,
        t.estimation.as_secs_f64() * 1e3,
        t.icp.as_secs_f64() * 1e3,
        t.total().as_secs_f64() * 1e3,
    );
    if let Some(gt) = args.get(2) {
        let truth = read_gt(gt)?;
        for (stage, reg) in [
            ("RANSAC", Some(&out.global)),
            ("final", Some(&out.registration)),
        ] {
            let Some(reg) = reg else { continue };
            let e = pose_error(&reg.target_from_source, &truth);
            let verdicts: Vec<String> = SuccessCriterion::NAMED
                .iter()
                .map(|(name, c)| format!("{name} {}", if c.accepts(&e) { "ok" } else { "FAIL" }))
                .collect();
            println!(
                "{stage}: RRE {:.3} deg, RTE {:.3} m; {}",
                e.rre_deg,
                e.rte_m,
                verdicts.join(", ")
            );
        }
    }
    Ok(())
}
