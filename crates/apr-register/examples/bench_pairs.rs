//! Runs the FPFH + RANSAC + ICP pipeline of `apr-register` on the peers' synthetic pairs (and
//! optionally the KITTI pair 10 → 0) with the parameters of the Open3D peer benchmark
//! (`bench_o3d_reg.py`, docs/REFERENCES.md 'Peer benchmarks'), `--repeats` seeds per pair, and
//! prints stage medians and the recall table in the same form as the Open3D script, so the two
//! can be compared row by row. Writes the raw runs as JSON.
//!
//! ```text
//! cargo run --release -p apr-register --example bench_pairs -- \
//!     [--data $PEERS_ROOT/data] [--repeats 5] [--kitti ../shared/data/kitti-00] [--json out.json]
//! ```

use std::path::{Path, PathBuf};
use std::time::Instant;

use apr_cloud::Pose;
use apr_register::{
    FpfhRegistrationConfig, PoseError, SuccessCriterion, pose_error, recall, register_fpfh,
};

fn read_matrix(path: &Path) -> Result<Pose, String> {
    apr_cloud::io::read_pose_matrix(path).map_err(|e| e.to_string())
}

fn numbers(line: &str) -> Vec<f64> {
    line.split_whitespace()
        .filter_map(|s| s.parse().ok())
        .collect()
}

/// Ground truth of KITTI frames 10 → 0 from SemanticKITTI poses and `Tr`.
fn kitti_truth(seq: &Path) -> Result<Pose, String> {
    let rows = |v: &[f64]| -> [[f64; 4]; 3] {
        std::array::from_fn(|r| std::array::from_fn(|c| v[4 * r + c]))
    };
    let calib = std::fs::read_to_string(seq.join("calib.txt")).map_err(|e| e.to_string())?;
    let tr = calib
        .lines()
        .find_map(|l| l.strip_prefix("Tr:"))
        .ok_or("no Tr line")?;
    let tr = apr_cloud::pose_from_rows(&rows(&numbers(tr)));
    let poses = std::fs::read_to_string(seq.join("poses.txt")).map_err(|e| e.to_string())?;
    let p: Vec<Pose> = poses
        .lines()
        .map(|l| tr.inverse() * apr_cloud::pose_from_rows(&rows(&numbers(l))) * tr)
        .collect();
    Ok(p[0].inverse() * p[10])
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

struct Pair {
    name: String,
    group: String,
    source: PathBuf,
    target: PathBuf,
    truth: Pose,
}

struct Run {
    group: String,
    times_ms: [f64; 6],
    ransac: PoseError,
    final_: PoseError,
}

fn main() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let get = |k: &str| {
        args.iter()
            .position(|a| a == k)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let root = std::env::var("PEERS_ROOT").unwrap_or_else(|_| "peers-work".into());
    let data = PathBuf::from(get("--data").unwrap_or(format!("{root}/data")));
    let repeats: u64 = get("--repeats")
        .map_or(Ok(5), |s| s.parse())
        .map_err(|e| format!("{e}"))?;
    let mut pairs = Vec::new();
    if let Ok(list) = std::fs::read_to_string(data.join("pairs.txt")) {
        for name in list.lines().map(str::trim).filter(|l| !l.is_empty()) {
            let d = data.join(name);
            let group = if name.contains("d10") {
                "d=10 m"
            } else if name.contains("d30") {
                "d=30 m"
            } else {
                "other"
            };
            pairs.push(Pair {
                name: name.into(),
                group: group.into(),
                source: d.join("source.bin"),
                target: d.join("target.bin"),
                truth: read_matrix(&d.join("gt.txt"))?,
            });
        }
    }
    if let Some(k) = get("--kitti") {
        let seq = Path::new(&k).join("sequences/00");
        pairs.push(Pair {
            name: "kitti00_10_to_0".into(),
            group: "KITTI 10->0".into(),
            source: seq.join("velodyne/000010.bin"),
            target: seq.join("velodyne/000000.bin"),
            truth: kitti_truth(&seq)?,
        });
    }
    if pairs.is_empty() {
        return Err(format!(
            "no pairs: {} has no pairs.txt and no --kitti given",
            data.display()
        ));
    }
    let mut runs = Vec::new();
    let mut json = String::from("[\n");
    for p in &pairs {
        let src = apr_cloud::io::read_kitti_bin(&p.source).map_err(|e| e.to_string())?;
        let tgt = apr_cloud::io::read_kitti_bin(&p.target).map_err(|e| e.to_string())?;
        for seed in 0..repeats {
            let mut cfg = FpfhRegistrationConfig::default();
            cfg.estimator = cfg.estimator.with_seed(seed);
            let t0 = Instant::now();
            let out = register_fpfh(&src, &tgt, &cfg);
            let wall = t0.elapsed().as_secs_f64() * 1e3;
            let (times, e_r, e_f) = match &out {
                Ok(o) => {
                    let t = &o.timings;
                    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
                    (
                        [
                            ms(t.voxel),
                            ms(t.features),
                            ms(t.matching),
                            ms(t.estimation),
                            ms(t.icp),
                            ms(t.total()),
                        ],
                        pose_error(&o.global.target_from_source, &p.truth),
                        pose_error(&o.registration.target_from_source, &p.truth),
                    )
                }
                Err(e) => {
                    println!("{} seed {seed}: {e}", p.name);
                    (
                        [f64::NAN, f64::NAN, f64::NAN, f64::NAN, f64::NAN, wall],
                        PoseError::NO_ESTIMATE,
                        PoseError::NO_ESTIMATE,
                    )
                }
            };
            println!(
                "{} seed {seed}: total {:.0} ms (voxel {:.0}, normals+fpfh {:.0}, matching {:.0}, ransac {:.0}, icp {:.0}) | RANSAC rre {:.3} rte {:.3} | +ICP rre {:.3} rte {:.3}",
                p.name,
                times[5],
                times[0],
                times[1],
                times[2],
                times[3],
                times[4],
                e_r.rre_deg,
                e_r.rte_m,
                e_f.rre_deg,
                e_f.rte_m
            );
            json.push_str(&format!(
                "  {{\"pair\": \"{}\", \"seed\": {seed}, \"voxel_ms\": {}, \"features_ms\": {}, \"matching_ms\": {}, \"ransac_ms\": {}, \"icp_ms\": {}, \"total_ms\": {}, \"ransac_rre_deg\": {}, \"ransac_rte_m\": {}, \"icp_rre_deg\": {}, \"icp_rte_m\": {}}},\n",
                p.name, times[0], times[1], times[2], times[3], times[4], times[5], e_r.rre_deg, e_r.rte_m, e_f.rre_deg, e_f.rte_m
            ));
            runs.push(Run {
                group: p.group.clone(),
                times_ms: times,
                ransac: e_r,
                final_: e_f,
            });
        }
    }
    if json.ends_with(",\n") {
        json.truncate(json.len() - 2);
        json.push('\n');
    }
    json.push_str("]\n");
    if let Some(path) = get("--json") {
        std::fs::write(&path, json).map_err(|e| format!("{path}: {e}"))?;
    }
    let names = [
        "voxel",
        "normals+fpfh",
        "matching",
        "ransac",
        "icp",
        "total_excl_load",
    ];
    println!("\n| stage | median all runs (ms) |\n| --- | ---: |");
    for (k, n) in names.iter().enumerate() {
        println!(
            "| {n} | {:.1} |",
            median(
                runs.iter()
                    .map(|r| r.times_ms[k])
                    .filter(|v| v.is_finite())
                    .collect()
            )
        );
    }
    let mut groups: Vec<String> = Vec::new();
    for r in &runs {
        if !groups.contains(&r.group) {
            groups.push(r.group.clone());
        }
    }
    groups.push("all".into());
    println!(
        "\n| method | pairs | runs | recall loose | recall normal | recall strict | median RRE deg (successful, normal) | median RTE m (successful, normal) |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|");
    for (method, pick) in [("ransac", 0), ("ransac_icp", 1)] {
        for g in &groups {
            let errs: Vec<PoseError> = runs
                .iter()
                .filter(|r| g == "all" || &r.group == g)
                .map(|r| if pick == 0 { r.ransac } else { r.final_ })
                .collect();
            let s: Vec<_> = SuccessCriterion::NAMED
                .iter()
                .map(|(_, c)| recall(&errs, c))
                .collect();
            let f = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.3}"));
            println!(
                "| {method} | {g} | {} | {:.0}% | {:.0}% | {:.0}% | {} | {} |",
                errs.len(),
                100.0 * s[0].recall,
                100.0 * s[1].recall,
                100.0 * s[2].recall,
                f(s[1].median_rre_deg_successful),
                f(s[1].median_rte_m_successful)
            );
        }
    }
    Ok(())
}
