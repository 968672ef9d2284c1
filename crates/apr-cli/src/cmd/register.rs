//! `apr register SOURCE TARGET`: registers two scans with FPFH + RANSAC (+ ICP) through
//! `apr-register` and prints the 4×4 `target_from_source`, the inliers, the iterations and the
//! time of each stage; with `--gt FILE` (a 4×4 text matrix, `p_target = T · p_source`, as
//! `../shared/peers/gen_pairs.py` writes `gt.txt`) also RRE, RTE and the verdict under each
//! criterion; with `--out aligned.ply` both full clouds, the source aligned, coloured apart
//! (source orange, target blue).
//!
//! The parameters are the project's FPFH baseline (`FpfhRegistrationConfig::default()`, the
//! recipe of `../shared/peers/bench_o3d_reg.py`) with the voxel-dependent radii scaled to
//! `--voxel`: normals 2 v / 30, FPFH 5 v / 100, RANSAC and ICP thresholds 2 v.
//!
//! With `--weights CKPT` (an encoder checkpoint of `apr train`) the descriptors are the learned
//! encoder's, computed for every voxel as in training (the checkpoint's voxel size and range;
//! `--voxel` is ignored), and RANSAC uses the reference evaluation's settings (0.3 m,
//! `ransac_n` 4, EdgeLength 0.9, Distance 0.3 m, no mutual filter) with `--ransac-iterations`
//! hypotheses, exactly as one pair of `apr eval`; `--icp` refines on the voxel points.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use apr_cloud::Pose;
use apr_register::{
    FpfhRegistrationConfig, SuccessCriterion, encode_aligned_pair_ply, pose_error, register_fpfh,
};

/// Descriptor used for the correspondences.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FeatureKind {
    /// Fast point feature histograms (33-D, Rusu 2009), computed on the voxelized clouds.
    Fpfh,
}

/// Arguments of `apr register`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Source cloud (any format `apr info` reads); it is moved onto the target.
    pub source: PathBuf,
    /// Target cloud.
    pub target: PathBuf,
    /// Voxel edge [m]; the search radii and thresholds scale with it.
    #[arg(long, default_value_t = 0.3)]
    pub voxel: f32,
    /// Hand-crafted descriptor for the correspondences (`--weights` gives learned ones instead).
    #[arg(long, value_enum, default_value_t = FeatureKind::Fpfh, conflicts_with = "weights")]
    pub features: FeatureKind,
    /// Learned descriptors instead of FPFH: an encoder checkpoint of `apr train`.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Refine the RANSAC estimate with point-to-plane ICP.
    #[arg(long)]
    pub icp: bool,
    /// Ground truth: a 4×4 (or 3×4) text matrix with p_target = T · p_source.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Write both clouds, the source aligned, coloured apart, as a binary PLY.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// RANSAC iteration cap [count] (FPFH and learned descriptors alike).
    #[arg(long, default_value_t = 50_000)]
    pub ransac_iterations: usize,
    /// RANSAC seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Reads a 4×4 or 3×4 row-major text matrix (whitespace or commas between numbers).
pub fn read_matrix(path: &Path) -> anyhow::Result<Pose> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let values: Vec<f64> = text
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<f64>()
                .with_context(|| format!("{}: `{s}` is not a number", path.display()))
        })
        .collect::<anyhow::Result<_>>()?;
    if values.len() != 16 && values.len() != 12 {
        bail!(
            "{}: expected a 4x4 or 3x4 matrix (16 or 12 numbers), found {} numbers",
            path.display(),
            values.len()
        );
    }
    if values.iter().any(|v| !v.is_finite()) {
        bail!("{}: the matrix has a non-finite entry", path.display());
    }
    let rows: [[f64; 4]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| values[4 * r + c]));
    Ok(apr_cloud::pose_from_rows(&rows))
}

/// The configuration for a voxel size: the baseline's radii and thresholds scaled from 0.3 m.
pub fn config_for(
    voxel: f32,
    icp: bool,
    ransac_iterations: usize,
    seed: u64,
) -> FpfhRegistrationConfig {
    let mut cfg = FpfhRegistrationConfig {
        voxel_size: voxel,
        ..Default::default()
    };
    cfg.normals.radius = 2.0 * voxel;
    cfg.fpfh.radius = 5.0 * voxel;
    cfg.ransac.max_correspondence_distance = 2.0 * voxel as f64;
    cfg.ransac.distance_threshold = Some(2.0 * voxel as f64);
    cfg.ransac.max_iterations = ransac_iterations;
    cfg.ransac.seed = seed;
    cfg.icp = if icp {
        cfg.icp.map(|mut c| {
            c.max_correspondence_distance = 2.0 * voxel as f64;
            c
        })
    } else {
        None
    };
    cfg
}

fn ms(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn print_matrix(pose: &Pose) {
    println!("target_from_source =");
    let m = pose.to_homogeneous();
    for r in 0..4 {
        println!(
            "  {:>13.9} {:>13.9} {:>13.9} {:>13.6}",
            m[(r, 0)],
            m[(r, 1)],
            m[(r, 2)],
            m[(r, 3)]
        );
    }
}

fn print_verdicts(stages: &[(&str, Pose)], truth: &Pose) {
    for (name, estimate) in stages {
        let e = pose_error(estimate, truth);
        let verdicts: Vec<String> = SuccessCriterion::NAMED
            .iter()
            .map(|(n, c)| format!("{n} {}", if c.accepts(&e) { "ok" } else { "FAIL" }))
            .collect();
        println!(
            "{name}: RRE {:.4} deg, RTE {:.4} m: {}",
            e.rre_deg,
            e.rte_m,
            verdicts.join(", ")
        );
    }
}

fn write_aligned(
    path: &Path,
    source: &apr_cloud::PointCloud,
    target: &apr_cloud::PointCloud,
    estimate: &Pose,
) -> anyhow::Result<()> {
    let mut moved = source.positions().to_vec();
    apr_cloud::transform_points(&mut moved, estimate);
    let bytes = encode_aligned_pair_ply(&moved, target.positions());
    apr_cloud::io::write_atomic(path, &bytes)
        .with_context(|| format!("writing {}", path.display()))?;
    println!(
        "wrote {} (source orange, target blue, {} points)",
        path.display(),
        moved.len() + target.len()
    );
    Ok(())
}

/// `apr register --weights`: one pair of `apr eval`.
fn run_learned(
    args: &Args,
    weights: &Path,
    source: &apr_cloud::PointCloud,
    target: &apr_cloud::PointCloud,
    truth: Option<Pose>,
) -> anyhow::Result<()> {
    let encoder = super::eval::load_encoder(weights)?;
    let voxel = encoder.config().data.voxel_size;
    let method = apr_train::eval::EvalMethod::encoder("learned", encoder);
    let mut cfg = apr_train::eval::EvalConfig::default();
    cfg.ransac.max_iterations = args.ransac_iterations;
    cfg.ransac.seed = args.seed;
    if args.icp {
        cfg.icp = Some(apr_register::IcpConfig::default());
    }
    let (s, t, reg) =
        apr_train::eval::register_pair(&method, source, target, &cfg).context("registering")?;
    print_matrix(&reg.estimate);
    println!(
        "points: source {} -> {}, target {} -> {} voxels at {voxel} m; {}-d learned descriptors \
         ({})",
        source.len(),
        s.points.len(),
        target.len(),
        t.points.len(),
        s.dim,
        weights.display()
    );
    println!("RANSAC: {}", reg.ransac);
    if let Some(icp) = &reg.icp {
        println!("ICP:    {icp}");
    }
    println!(
        "time [ms]: descriptors {:.1}, matching+ransac{} {:.1}",
        1e3 * (s.seconds + t.seconds),
        if reg.icp.is_some() { "+icp" } else { "" },
        1e3 * reg.seconds
    );
    if let Some(truth) = truth {
        let mut stages = vec![("RANSAC", reg.ransac.target_from_source)];
        if let Some(icp) = reg.icp {
            stages.push(("ICP", icp.target_from_source));
        }
        print_verdicts(&stages, &truth);
    }
    if let Some(path) = &args.out {
        write_aligned(path, source, target, &reg.estimate)?;
    }
    Ok(())
}

/// Runs `apr register`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let FeatureKind::Fpfh = args.features;
    let source = apr_cloud::io::read(&args.source)
        .with_context(|| format!("reading {}", args.source.display()))?;
    let target = apr_cloud::io::read(&args.target)
        .with_context(|| format!("reading {}", args.target.display()))?;
    let truth = args.gt.as_deref().map(read_matrix).transpose()?;
    if let Some(w) = &args.weights {
        return run_learned(&args, w, &source, &target, truth);
    }
    let cfg = config_for(args.voxel, args.icp, args.ransac_iterations, args.seed);
    let out = register_fpfh(&source, &target, &cfg).context("registering")?;
    let reg = &out.registration;
    print_matrix(&reg.target_from_source);
    println!(
        "points: source {} -> {}, target {} -> {} after {} m voxels",
        source.len(),
        out.source.len(),
        target.len(),
        out.target.len(),
        args.voxel
    );
    println!("RANSAC: {}", out.ransac);
    if let Some(icp) = &out.icp {
        println!("ICP:    {icp}");
    }
    let t = &out.timings;
    println!(
        "time [ms]: voxel {:.1}, normals+fpfh {:.1}, matching {:.1}, ransac {:.1}, icp {:.1}, total {:.1}",
        ms(t.voxel),
        ms(t.features),
        ms(t.matching),
        ms(t.ransac),
        ms(t.icp),
        ms(t.total())
    );
    if let Some(truth) = truth {
        let mut stages = vec![("RANSAC", out.ransac.target_from_source)];
        if let Some(icp) = out.icp {
            stages.push(("ICP", icp.target_from_source));
        }
        print_verdicts(&stages, &truth);
    }
    if let Some(path) = &args.out {
        write_aligned(path, &source, &target, &reg.target_from_source)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_4x4_and_3x4_matrices_and_rejects_others() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("gt.txt");
        std::fs::write(&p, "1 0 0 2\n0 1 0 3\n0 0 1 4\n0 0 0 1\n").unwrap();
        let m = read_matrix(&p).unwrap();
        let t = m.translation.vector;
        assert_eq!([t.x, t.y, t.z], [2.0, 3.0, 4.0]);
        std::fs::write(&p, "1,0,0,2, 0,1,0,3, 0,0,1,4").unwrap();
        assert!(read_matrix(&p).is_ok());
        std::fs::write(&p, "1 0 0 2\n0 1 0 3\n").unwrap();
        let e = read_matrix(&p).unwrap_err().to_string();
        assert!(e.contains("found 8 numbers"), "{e}");
        std::fs::write(&p, "1 0 0 x\n0 1 0 3\n0 0 1 4\n").unwrap();
        assert!(read_matrix(&p).unwrap_err().to_string().contains("`x`"));
    }

    #[test]
    fn config_scales_with_the_voxel() {
        let c = config_for(0.5, true, 1000, 3);
        assert_eq!(c.normals.radius, 1.0);
        assert_eq!(c.fpfh.radius, 2.5);
        assert_eq!(c.ransac.max_correspondence_distance, 1.0);
        assert_eq!(c.icp.unwrap().max_correspondence_distance, 1.0);
        assert_eq!(c.ransac.seed, 3);
        assert!(config_for(0.3, false, 10, 0).icp.is_none());
        // At 0.3 m the scaled values are the baseline's defaults.
        let d = config_for(0.3, true, 50_000, 0);
        assert!((d.ransac.max_correspondence_distance - 0.6).abs() < 1e-6);
    }
}
