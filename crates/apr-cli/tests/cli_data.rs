//! End-to-end tests of `apr distill`, `apr aggregate` and `apr convert-nuscenes` on the real
//! KITTI frames of `../shared/data/kitti-00` (skipped with a message where absent) and on the
//! hand-written nuScenes tables of `apr-data`'s fixtures.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn apr(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_apr"))
        .args(args)
        .output()
        .expect("the apr binary runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn kitti00() -> Option<PathBuf> {
    let p = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/data/kitti-00"
    ));
    if p.join("sequences/00").is_dir() {
        Some(p)
    } else {
        eprintln!("skipping: {} is absent", p.display());
        None
    }
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn distill_writes_a_documented_list_and_check_reports_missing_frames() {
    let Some(root) = kitti00() else { return };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pairs.csv");
    let o = apr(&[
        "distill",
        "--root",
        s(&root),
        "--sequences",
        "0",
        "--min-dist",
        "5",
        "--max-dist",
        "10",
        "--psi",
        "1",
        "--alpha",
        "2",
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(
        text(&o.stdout).contains("pairs (0: "),
        "{}",
        text(&o.stdout)
    );
    let csv = std::fs::read_to_string(&out).unwrap();
    assert!(
        csv.contains("# rule: apr d1=5 d2=10 psi=1 alpha=2"),
        "{csv}"
    );
    assert!(csv.contains("\nsequence,t0,t1\n0,"), "{csv}");
    // The list it wrote checks out; the published LoKITTI list names absent sequences.
    let o = apr(&["distill", "--root", s(&root), "--check", s(&out)]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let lokitti = concat!(env!("CARGO_MANIFEST_DIR"), "/../../datasets/lokitti_50.csv");
    let o = apr(&["distill", "--root", s(&root), "--check", lokitti]);
    assert_eq!(o.status.code(), Some(1));
    let e = text(&o.stderr);
    assert!(
        e.starts_with("error: ") && e.contains("sequence 08") && e.contains("368 pairs"),
        "{e}"
    );
    // FCGF's fixed rule on the official poses.
    let o = apr(&[
        "distill",
        "--root",
        s(&root),
        "--sequences",
        "0",
        "--rule",
        "fixed",
        "--poses",
        "odometry",
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(
        text(&o.stdout).contains("fixed distance=10 window=100"),
        "{}",
        text(&o.stdout)
    );
}

#[test]
fn aggregate_writes_an_apc_and_fails_clearly_without_a_neighbourhood() {
    let Some(root) = kitti00() else { return };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("apc.ply");
    let cache = dir.path().join("cache");
    let args = [
        "aggregate",
        "--root",
        s(&root),
        "--sequence",
        "0",
        "--frame",
        "15",
        "--psi",
        "1",
        "--alpha",
        "5",
        "--out",
        s(&out),
        "--cache",
        s(&cache),
    ];
    let o = apr(&args);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let line = text(&o.stdout);
    assert!(
        line.contains("from frames [8, 21]") && line.contains("cache: Built"),
        "{line}"
    );
    let apc = apr_cloud::io::read(&out).unwrap();
    assert!(apc.len() > 10_000);
    let o = apr(&args);
    assert!(
        text(&o.stdout).contains("cache: Hit"),
        "{}",
        text(&o.stdout)
    );
    // The paper's ψ = 3, α = 10 m cannot fit into 25 m of driving.
    let o = apr(&[
        "aggregate",
        "--root",
        s(&root),
        "--sequence",
        "0",
        "--frame",
        "15",
        "--out",
        s(&out),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        text(&o.stderr).contains("no complete neighbourhood"),
        "{}",
        text(&o.stderr)
    );
}

#[test]
fn convert_nuscenes_reads_the_tables_and_writes_the_layout() {
    let fixture = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../apr-data/tests/fixtures/nuscenes"
    ));
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("nuscenes");
    std::fs::create_dir_all(root.join("v1.0-mini")).unwrap();
    for e in std::fs::read_dir(fixture.join("v1.0-mini")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), root.join("v1.0-mini").join(e.file_name())).unwrap();
    }
    // One point per keyframe sweep is enough for the layout.
    let sd: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root.join("v1.0-mini/sample_data.json")).unwrap(),
    )
    .unwrap();
    for r in sd.as_array().unwrap() {
        let f = r["filename"].as_str().unwrap();
        if f.starts_with("samples/LIDAR_TOP/") {
            let p = root.join(f);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            let c =
                apr_cloud::PointCloud::with_intensity(vec![[0.0, 10.0, 0.0]], vec![7.0]).unwrap();
            apr_cloud::io::write(&p, &c).unwrap();
        }
    }
    let out = dir.path().join("converted");
    let o = apr(&[
        "convert-nuscenes",
        "--nuscenes-root",
        s(&root),
        "--tables",
        "v1.0-mini",
        "--split",
        "test",
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(
        text(&o.stdout).contains("2 logs, 7 sweeps"),
        "{}",
        text(&o.stdout)
    );
    let seq = out.join("test/sequences/n008-2018-08-01-15-34-25-0400");
    for f in [
        "poses.npy",
        "poses.txt",
        "calib.txt",
        "times.txt",
        "velodyne/000004.bin",
    ] {
        assert!(seq.join(f).is_file(), "{f}");
    }
    // 10 m ahead in nuScenes' LIDAR_TOP (+y) is +x in the KITTI axes.
    let c = apr_cloud::io::read(&seq.join("velodyne/000000.bin")).unwrap();
    let p = c.positions()[0];
    assert!((p[0] - 10.0).abs() < 1e-5 && p[1].abs() < 1e-5, "{p:?}");
    let o = apr(&[
        "convert-nuscenes",
        "--nuscenes-root",
        s(&root),
        "--tables",
        "v1.0-mini",
        "--logs",
        "n000-unknown",
        "--out",
        s(&out),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        text(&o.stderr).contains("n000-unknown"),
        "{}",
        text(&o.stderr)
    );
}

#[test]
fn eval_exports_pairs_for_the_peers_and_times_each_stage() {
    let Some(root) = kitti00() else { return };
    let dir = tempfile::tempdir().unwrap();
    let list = dir.path().join("pairs.csv");
    std::fs::write(&list, "sequence,t0,t1\n00,0,10\n00,4,12\n").unwrap();
    let export = dir.path().join("peers");
    let out = dir.path().join("eval");
    let run = apr(&[
        "eval",
        "--pairs",
        s(&list),
        "--dataset",
        s(&root),
        "--out",
        s(&out),
        "--export-pairs",
        s(&export),
        "--threads",
        "2",
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    assert_eq!(
        std::fs::read_to_string(export.join("pairs.txt")).unwrap(),
        "00_000000_000010\n00_000004_000012\n"
    );
    // The scans are written back byte for byte; gt.txt is a rigid 4 × 4 of the right length.
    let velodyne = root.join("sequences/00/velodyne");
    for (name, t0, t1) in [("00_000000_000010", 0, 10), ("00_000004_000012", 4, 12)] {
        let folder = export.join(name);
        for (file, frame) in [("source.bin", t0), ("target.bin", t1)] {
            let want = std::fs::read(velodyne.join(format!("{frame:06}.bin"))).unwrap();
            let got = std::fs::read(folder.join(file)).unwrap();
            assert!(got == want, "{name}/{file} differs from frame {frame}");
        }
        let m: Vec<f64> = std::fs::read_to_string(folder.join("gt.txt"))
            .unwrap()
            .split_whitespace()
            .map(|v| v.parse().unwrap())
            .collect();
        assert_eq!(m.len(), 16);
        assert_eq!(&m[12..], &[0.0, 0.0, 0.0, 1.0]);
        let r = nalgebra::Matrix3::from_fn(|i, j| m[4 * i + j]);
        assert!((r.transpose() * r - nalgebra::Matrix3::identity()).norm() < 1e-9);
        let t = (m[3].powi(2) + m[7].powi(2) + m[11].powi(2)).sqrt();
        assert!((4.0..12.0).contains(&t), "{name}: {t} m");
    }
    // The report carries the per-stage times of both pairs.
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    let tables = apr_model::eval::parse_markdown_tables(&md);
    let timing = tables
        .iter()
        .find(|t| t.heading.starts_with("Time per pair"))
        .expect("timing table");
    for column in [
        "Descriptors, 2 frames (ms)",
        "Matching (ms)",
        "Estimator (ms)",
    ] {
        let v: f64 = timing.cell("FPFH", column).unwrap().parse().unwrap();
        assert!(v >= 0.0, "{column}: {v}");
    }
    let report = apr_model::eval::EvalReport::from_json(
        &std::fs::read_to_string(out.join("report.json")).unwrap(),
    )
    .unwrap();
    assert!(
        report
            .records
            .iter()
            .all(|r| r.matching_s.is_some() && r.ransac_s.is_some())
    );
}
