//! `apr register SOURCE TARGET`: registers two scans with FPFH + a global estimator (+ ICP) through
//! `apr-register` and prints the 4×4 `target_from_source`, the inliers, the iterations and the time
//! of each stage; with `--gt FILE` (a 4×4 text matrix, `p_target = T · p_source`, as the peers'
//! `gen_pairs.py` writes `gt.txt`: docs/REFERENCES.md, 'Peer benchmarks') also RRE, RTE and the
//! verdict under each criterion; with `--out aligned.ply` both full clouds, the source aligned,
//! coloured apart (source orange, target blue).
//!
//! The scans are voxelized as `apr eval` and training do (the first point of each voxel), so FPFH
//! here and FPFH in `apr eval` see the same voxels, descriptors and matches, and go through the
//! same estimators (`apr_register::register_features`). The estimator is the correspondence graph
//! by default (`--estimator ransac` runs the project's FPFH RANSAC baseline, the recipe of the
//! Open3D peer benchmark `bench_o3d_reg.py`; docs/REFERENCES.md, the FPFH baseline row). The voxel
//! follows the scans' density unless `--voxel` gives it (`apr_register::fpfh_voxel_for`), and the
//! voxel-dependent radii scale with it: normals 2 v / 30, FPFH 5 v / 100, RANSAC and ICP thresholds
//! 2 v, the graph's inlier threshold and NMS radius 2 v and compatibility 4 v.
//!
//! With `--weights CKPT` (an encoder checkpoint of `apr train`) the descriptors are the learned
//! encoder's, computed for every voxel as in training (the checkpoint's voxel size and range;
//! `--voxel` is ignored), and the estimator uses the reference evaluation's settings (RANSAC:
//! 0.3 m, `ransac_n` 4, EdgeLength 0.9, Distance 0.3 m, no mutual filter, `--ransac-iterations`
//! hypotheses, and for a Predator checkpoint Predator's tester's stop after 1 000 validated
//! hypotheses on its 5 000 score-sampled points; the graph: [`apr_register::GraphConfig::default`]),
//! exactly as one pair of `apr eval`; `--icp` refines on the voxel points.

use std::path::{Path, PathBuf};

use anyhow::Context;
use apr_cloud::Pose;
use apr_register::{
    Estimator, EstimatorKind, FpfhRegistrationConfig, GraphConfig, Registration, SuccessCriterion,
    encode_aligned_pair_ply, pose_error, register_fpfh,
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
    /// Voxel edge in metres, or `auto`: 0.3 m scaled by √(120 000 / points of the smaller
    /// scan), rounded to 0.05 m, within [0.3, 0.6] (0.3 m for an HDL-64E scan, 0.6 m for a
    /// 32-beam one; `apr_register::fpfh_voxel_for`). The search radii and thresholds scale with
    /// it.
    #[arg(long, default_value = "auto", value_parser = super::eval::parse_voxel)]
    pub voxel: super::eval::VoxelArg,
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
    #[arg(long, conflicts_with = "gt_poses")]
    pub gt: Option<PathBuf>,
    /// Ground truth from a KITTI-style poses file (one 3×4 pose per line, frame i on line i):
    /// T = P_target⁻¹ · P_source. The frames are the scans' numeric file names (000040.bin)
    /// unless `--frames` gives them.
    #[arg(long, value_name = "POSES")]
    pub gt_poses: Option<PathBuf>,
    /// With `--gt-poses`: the KITTI `calib.txt` whose `Tr` turns camera poses (KITTI odometry,
    /// SemanticKITTI) into LiDAR poses; without it the poses are taken as LiDAR poses.
    #[arg(long, requires = "gt_poses")]
    pub calib: Option<PathBuf>,
    /// With `--gt-poses`: the source's and the target's frame numbers, `I,J`.
    #[arg(long, value_name = "I,J", requires = "gt_poses", value_parser = parse_frames)]
    pub frames: Option<(usize, usize)>,
    /// Write both clouds, the source aligned, coloured apart, as a binary PLY.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Global estimator on the feature matches: `ransac` (Open3D's RANSAC) or `graph` (the
    /// correspondence-graph estimator: pairwise length consistency, second-order
    /// compatibility, seeds grown into consensus sets).
    #[arg(long, default_value = "graph", value_parser = parse_estimator)]
    pub estimator: EstimatorKind,
    /// RANSAC iteration cap (FPFH and learned descriptors alike).
    #[arg(long, default_value_t = 50_000)]
    pub ransac_iterations: usize,
    /// RANSAC seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print the result as one JSON object instead of text: `descriptor`, `points`, `voxels`,
    /// `voxel_m`, `target_from_source` (4 × 4, row-major), `estimator` (`graph` or `ransac`),
    /// the estimator's summary under that name and `icp` (inliers, correspondences, inlier
    /// ratio, RMSE in metres, hypotheses or iterations, converged), `time_ms`, and with `--gt`
    /// the `verdicts` per stage.
    #[arg(long)]
    pub json: bool,
    /// Worker threads (default: rayon's default, `RAYON_NUM_THREADS` or one per core).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Parses an [`EstimatorKind`] name for clap.
pub fn parse_estimator(s: &str) -> Result<EstimatorKind, String> {
    EstimatorKind::from_name(s).ok_or_else(|| {
        let names: Vec<&str> = EstimatorKind::ALL.iter().map(|k| k.name()).collect();
        format!("`{s}`: expected one of {}", names.join(", "))
    })
}

fn parse_frames(s: &str) -> Result<(usize, usize), String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    match parts.as_slice() {
        [a, b] => match (a.parse(), b.parse()) {
            (Ok(i), Ok(j)) => Ok((i, j)),
            _ => Err(format!("`{s}`: expected two frame numbers I,J")),
        },
        _ => Err(format!("`{s}`: expected two frame numbers I,J")),
    }
}

/// The ground truth of `--gt-poses` (module docs of the flag): `P_target⁻¹ · P_source` in
/// LiDAR coordinates.
fn truth_from_poses(args: &Args, poses_path: &Path) -> anyhow::Result<Pose> {
    let mut poses = apr_data::kitti::read_poses(poses_path)?;
    if let Some(c) = &args.calib {
        let tr = apr_data::kitti::read_calib_tr(c)?;
        poses = apr_data::kitti::lidar_poses(&poses, &tr);
    }
    let (i, j) = match args.frames {
        Some(f) => f,
        None => (
            super::view::frame_index(&args.source)?,
            super::view::frame_index(&args.target)?,
        ),
    };
    let get = |k: usize| {
        poses.get(k).copied().with_context(|| {
            format!(
                "frame {k} has no pose: {} holds {} lines",
                poses_path.display(),
                poses.len()
            )
        })
    };
    Ok(get(j)?.inverse() * get(i)?)
}

/// Reads a 4×4 or 3×4 row-major text matrix (`apr_cloud::io::read_pose_matrix`).
pub fn read_matrix(path: &Path) -> anyhow::Result<Pose> {
    Ok(apr_cloud::io::read_pose_matrix(path)?)
}

/// The configuration for a voxel size: the baseline's radii and thresholds scaled from 0.3 m
/// (the graph estimator's: inlier threshold and NMS radius 2 v, compatibility 4 v).
pub fn config_for(
    voxel: f32,
    icp: bool,
    estimator: EstimatorKind,
    ransac_iterations: usize,
    seed: u64,
) -> FpfhRegistrationConfig {
    // The first point of each voxel, as `apr eval` and training voxelize: one pair of `apr
    // register` is one pair of `apr eval` (same voxels, descriptors, matching and estimator).
    let mut cfg = FpfhRegistrationConfig {
        voxel_size: voxel,
        downsample: apr_register::Downsample::FirstPoint,
        ..Default::default()
    };
    cfg.normals.radius = 2.0 * voxel;
    cfg.fpfh.radius = 5.0 * voxel;
    let v = voxel as f64;
    cfg.estimator = match estimator {
        EstimatorKind::Ransac => {
            let mut r = apr_register::RansacConfig::fpfh_baseline();
            r.max_correspondence_distance = 2.0 * v;
            r.distance_threshold = Some(2.0 * v);
            r.max_iterations = ransac_iterations;
            r.seed = seed;
            Estimator::Ransac(r)
        }
        EstimatorKind::Graph => Estimator::Graph(GraphConfig {
            inlier_threshold: 2.0 * v,
            compatibility_threshold: 4.0 * v,
            nms_radius: 2.0 * v,
            ..GraphConfig::fpfh()
        }),
    };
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

/// How the text output names the estimator's stage.
fn stage_name(kind: EstimatorKind) -> &'static str {
    match kind {
        EstimatorKind::Ransac => "RANSAC",
        EstimatorKind::Graph => "graph",
    }
}

fn ms(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// What one registration printed: the same fields as text or as JSON (`--json`), from either
/// descriptor path.
struct Summary {
    descriptor: String,
    points: [usize; 2],
    voxels: [usize; 2],
    voxel_m: f32,
    estimate: Pose,
    /// The global estimator's name (`ransac`, `graph`) and result.
    global: (EstimatorKind, Registration),
    icp: Option<Registration>,
    /// (stage, milliseconds), in order.
    time_ms: Vec<(&'static str, f64)>,
    truth: Option<Pose>,
}

fn registration_json(r: &Registration) -> serde_json::Value {
    serde_json::json!({
        "inliers": r.num_inliers,
        "correspondences": r.num_correspondences,
        "inlier_ratio": r.inlier_ratio,
        "inlier_rmse_m": r.inlier_rmse,
        "iterations": r.num_iterations,
        "converged": r.converged,
    })
}

impl Summary {
    /// The stages with their estimates (the global estimator, then ICP when it ran).
    fn stages(&self) -> Vec<(&'static str, Pose)> {
        let mut v = vec![(stage_name(self.global.0), self.global.1.target_from_source)];
        if let Some(icp) = &self.icp {
            v.push(("ICP", icp.target_from_source));
        }
        v
    }

    /// Each stage's pose error against the ground truth (none without one).
    fn errors(&self) -> Vec<(&'static str, apr_register::PoseError)> {
        let Some(truth) = &self.truth else {
            return Vec::new();
        };
        self.stages()
            .into_iter()
            .map(|(name, estimate)| (name, pose_error(&estimate, truth)))
            .collect()
    }

    fn print_text(&self) {
        println!("target_from_source =");
        let m = self.estimate.to_homogeneous();
        for r in 0..4 {
            println!(
                "  {:>13.9} {:>13.9} {:>13.9} {:>13.6}",
                m[(r, 0)],
                m[(r, 1)],
                m[(r, 2)],
                m[(r, 3)]
            );
        }
        println!(
            "points: source {} -> {}, target {} -> {} voxels at {} m; {}",
            self.points[0],
            self.voxels[0],
            self.points[1],
            self.voxels[1],
            self.voxel_m,
            self.descriptor
        );
        println!("{}: {}", stage_name(self.global.0), self.global.1);
        if let Some(icp) = &self.icp {
            println!("ICP:    {icp}");
        }
        let times: Vec<String> = self
            .time_ms
            .iter()
            .map(|(n, t)| format!("{n} {t:.1}"))
            .collect();
        println!("time [ms]: {}", times.join(", "));
        for (name, e) in self.errors() {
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

    fn to_json(&self) -> serde_json::Value {
        let m = self.estimate.to_homogeneous();
        let rows: Vec<[f64; 4]> = (0..4)
            .map(|r| [m[(r, 0)], m[(r, 1)], m[(r, 2)], m[(r, 3)]])
            .collect();
        let verdicts = self.truth.is_some().then(|| {
            self.errors()
                .into_iter()
                .map(|(name, e)| {
                    let mut v = serde_json::json!({
                        "stage": name,
                        "rre_deg": e.rre_deg,
                        "rte_m": e.rte_m,
                    });
                    for (n, c) in SuccessCriterion::NAMED {
                        v[n] = serde_json::Value::Bool(c.accepts(&e));
                    }
                    v
                })
                .collect::<Vec<_>>()
        });
        serde_json::json!({
            "descriptor": self.descriptor,
            "points": self.points,
            "voxels": self.voxels,
            // The f32's shortest decimal (0.3, not 0.30000001192092896).
            "voxel_m": self.voxel_m.to_string().parse::<f64>().unwrap_or(f64::NAN),
            "target_from_source": rows,
            "estimator": self.global.0.name(),
            self.global.0.name(): registration_json(&self.global.1),
            "icp": self.icp.as_ref().map(registration_json),
            "time_ms": self.time_ms.iter().map(|(n, t)| (n.to_string(), serde_json::json!(t))).collect::<serde_json::Map<_, _>>(),
            "verdicts": verdicts,
        })
    }

    fn print(&self, json: bool) {
        if json {
            println!("{}", self.to_json());
        } else {
            self.print_text();
        }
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
    eprintln!(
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
    let c = encoder.config();
    let voxel = match c.backbone() {
        apr_model::Backbone::Fcgf => c.data.voxel_size,
        apr_model::Backbone::Predator => c.model.predator.first_subsampling,
    };
    let method = apr_model::eval::EvalMethod::encoder("learned", encoder);
    let mut cfg = apr_model::eval::EvalConfig::default();
    cfg.ransac.max_iterations = args.ransac_iterations;
    cfg.ransac.seed = args.seed;
    if let Some(r) = cfg.predator_ransac.as_mut() {
        r.max_iterations = args.ransac_iterations;
        r.seed = args.seed;
    }
    cfg.estimators = vec![args.estimator];
    if args.icp {
        cfg.icp = Some(apr_register::IcpConfig::default());
    }
    let (s, t, reg) =
        apr_model::eval::register_pair(&method, source, target, &cfg).context("registering")?;
    let mut time_ms = vec![
        ("descriptors", 1e3 * (s.seconds + t.seconds)),
        ("matching", 1e3 * reg.matching_seconds),
        (args.estimator.name(), 1e3 * reg.estimation_seconds),
    ];
    if let Some(icp) = reg.icp_seconds {
        time_ms.push(("icp", 1e3 * icp));
    }
    time_ms.push(("total", 1e3 * (s.seconds + t.seconds + reg.seconds)));
    Summary {
        descriptor: format!("{}-d learned descriptors ({})", s.dim, weights.display()),
        points: [source.len(), target.len()],
        voxels: [s.points.len(), t.points.len()],
        voxel_m: voxel,
        estimate: reg.estimate,
        global: (args.estimator, reg.global),
        icp: reg.icp,
        time_ms,
        truth,
    }
    .print(args.json);
    if let Some(path) = &args.out {
        write_aligned(path, source, target, &reg.estimate)?;
    }
    Ok(())
}

/// Runs `apr register`.
pub fn run(args: Args) -> anyhow::Result<()> {
    super::eval::set_threads(args.threads)?;
    let FeatureKind::Fpfh = args.features;
    let source = apr_cloud::io::read(&args.source)
        .with_context(|| format!("reading {}", args.source.display()))?;
    let target = apr_cloud::io::read(&args.target)
        .with_context(|| format!("reading {}", args.target.display()))?;
    let truth = match (&args.gt, &args.gt_poses) {
        (Some(m), _) => Some(read_matrix(m)?),
        (None, Some(p)) => Some(truth_from_poses(&args, p)?),
        (None, None) => None,
    };
    if let Some(w) = &args.weights {
        return run_learned(&args, w, &source, &target, truth);
    }
    let voxel = match args.voxel {
        super::eval::VoxelArg::Metres(v) => v,
        super::eval::VoxelArg::Auto => apr_register::fpfh_voxel_for(source.len().min(target.len())),
    };
    let cfg = config_for(
        voxel,
        args.icp,
        args.estimator,
        args.ransac_iterations,
        args.seed,
    );
    let out = register_fpfh(&source, &target, &cfg).context("registering")?;
    let reg = &out.registration;
    let t = &out.timings;
    Summary {
        descriptor: "FPFH".to_string(),
        points: [source.len(), target.len()],
        voxels: [out.source.len(), out.target.len()],
        voxel_m: voxel,
        estimate: reg.target_from_source,
        global: (args.estimator, out.global),
        icp: out.icp,
        time_ms: vec![
            ("voxel", ms(t.voxel)),
            ("normals+fpfh", ms(t.features)),
            ("matching", ms(t.matching)),
            (args.estimator.name(), ms(t.estimation)),
            ("icp", ms(t.icp)),
            ("total", ms(t.total())),
        ],
        truth,
    }
    .print(args.json);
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
        let c = config_for(0.5, true, EstimatorKind::Ransac, 1000, 3);
        assert_eq!(c.normals.radius, 1.0);
        assert_eq!(c.fpfh.radius, 2.5);
        let Estimator::Ransac(r) = c.estimator else {
            panic!("{:?}", c.estimator)
        };
        assert_eq!(r.max_correspondence_distance, 1.0);
        assert_eq!(c.icp.unwrap().max_correspondence_distance, 1.0);
        assert_eq!(r.seed, 3);
        assert!(
            config_for(0.3, false, EstimatorKind::Ransac, 10, 0)
                .icp
                .is_none()
        );
        // At 0.3 m the scaled values are the baseline's defaults.
        let d = config_for(0.3, true, EstimatorKind::Ransac, 50_000, 0);
        assert!((d.estimator.inlier_threshold() - 0.6).abs() < 1e-6);
        let g = config_for(0.5, false, EstimatorKind::Graph, 10, 0);
        let Estimator::Graph(g) = g.estimator else {
            panic!("{:?}", g.estimator)
        };
        assert_eq!(
            (g.inlier_threshold, g.compatibility_threshold, g.nms_radius),
            (1.0, 2.0, 1.0)
        );
        let d = config_for(0.3, false, EstimatorKind::Graph, 10, 0);
        assert!(
            (d.estimator.inlier_threshold() - GraphConfig::fpfh().inlier_threshold).abs() < 1e-6
        );
    }
}
