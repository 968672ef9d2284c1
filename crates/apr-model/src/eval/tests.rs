//! Tests of the evaluation driver and its reports on a small synthetic scene (FPFH, so no
//! weights are needed).

use std::collections::HashMap;
use std::sync::Arc;

use apr_cloud::{PointCloud, Pose};
use apr_data::Pair;
use nalgebra::Vector3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;

/// A street-like scene: ground, two building faces with windows, poles, boxes.
fn scene(seed: u64) -> Vec<[f32; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut p = Vec::new();
    let jitter = |v: f32, rng: &mut ChaCha8Rng| v + rng.random_range(-0.02f32..0.02);
    for i in 0..90 {
        for j in 0..40 {
            let (x, y) = (-13.5 + 0.3 * i as f32, -6.0 + 0.3 * j as f32);
            p.push([
                jitter(x, &mut rng),
                jitter(y, &mut rng),
                jitter(0.0, &mut rng),
            ]);
        }
    }
    for i in 0..90 {
        for k in 0..20 {
            let x = -13.5 + 0.3 * i as f32;
            let z = 0.3 * k as f32;
            // Window holes break the facade's symmetry.
            if (i % 11 < 3) && (5..12).contains(&k) {
                continue;
            }
            p.push([jitter(x, &mut rng), jitter(6.0 + 0.02 * x, &mut rng), z]);
            if i % 7 != 0 {
                p.push([jitter(x, &mut rng), jitter(-6.5, &mut rng), z * 0.8]);
            }
        }
    }
    for (cx, cy, h) in [
        (-9.0, 3.0, 4.0),
        (-2.0, -4.0, 3.0),
        (4.5, 2.0, 5.0),
        (10.0, -3.5, 2.5),
    ] {
        for k in 0..(h / 0.1) as usize {
            for a in 0..8 {
                let t = a as f32 * std::f32::consts::TAU / 8.0;
                p.push([cx + 0.15 * t.cos(), cy + 0.15 * t.sin(), 0.1 * k as f32]);
            }
        }
    }
    for (cx, cy, s) in [(-5.0, 1.0, 1.5), (7.0, -1.0, 2.0), (1.0, 4.0, 1.0)] {
        for i in 0..(s / 0.15) as usize {
            for k in 0..(s / 0.15) as usize {
                let u = 0.15 * i as f32;
                let w = 0.15 * k as f32;
                p.push([cx + u, cy, w]);
                p.push([cx, cy + u, w]);
                p.push([cx + u, cy + w, s]);
            }
        }
    }
    p
}

/// Source frame = scene; target frame sees the scene moved by `target_from_source`.
struct FakeSource {
    truths: HashMap<Pair, Pose>,
    frames: HashMap<(String, u64), PointCloud>,
    missing_truth: Vec<Pair>,
    frame_loads: HashMap<(String, u64), usize>,
}

impl PairSource for FakeSource {
    fn ground_truth(&mut self, pair: &Pair) -> std::result::Result<Pose, String> {
        if self.missing_truth.contains(pair) {
            return Err(format!("no pose for frame {}", pair.t1));
        }
        self.truths
            .get(pair)
            .copied()
            .ok_or_else(|| "unknown pair".to_string())
    }

    fn frame(
        &mut self,
        sequence: &str,
        frame: u64,
    ) -> std::result::Result<Arc<PointCloud>, String> {
        let key = (sequence.to_string(), frame);
        *self.frame_loads.entry(key.clone()).or_default() += 1;
        self.frames
            .get(&key)
            .cloned()
            .map(Arc::new)
            .ok_or_else(|| format!("{sequence}/velodyne/{frame:06}.bin: no such file"))
    }
}

fn pair(t0: u64, t1: u64) -> Pair {
    Pair {
        sequence: "05".to_string(),
        t0,
        t1,
    }
}

/// Frames 0..=3: frame k is the scene seen from `poses[k]`; frame 9 is referenced but absent.
fn fixture() -> (FakeSource, Vec<Pair>) {
    let base = scene(1);
    // world_from_frame of each frame.
    let poses = [
        Pose::identity(),
        Pose::new(Vector3::new(3.0, 0.5, 0.0), Vector3::new(0.0, 0.0, 0.12)),
        Pose::new(Vector3::new(7.0, -0.5, 0.0), Vector3::new(0.0, 0.0, -0.2)),
        Pose::new(Vector3::new(10.0, 0.2, 0.0), Vector3::new(0.0, 0.0, 0.05)),
    ];
    let mut frames = HashMap::new();
    for (k, p) in poses.iter().enumerate() {
        let inv = p.inverse();
        let mut pts = base.clone();
        apr_cloud::transform_points(&mut pts, &inv);
        frames.insert(("05".to_string(), k as u64), PointCloud::new(pts));
    }
    let pairs = vec![pair(0, 1), pair(0, 2), pair(1, 9), pair(2, 3), pair(1, 3)];
    let mut truths = HashMap::new();
    for p in &pairs {
        let w0 = poses[p.t0 as usize];
        // Frame 9 has a pose but no scan.
        let w1 = poses
            .get(p.t1 as usize)
            .copied()
            .unwrap_or(Pose::translation(9.0, 0.0, 0.0));
        truths.insert(p.clone(), w1.inverse() * w0);
    }
    let source = FakeSource {
        truths,
        frames,
        missing_truth: vec![pair(1, 3)],
        frame_loads: HashMap::new(),
    };
    (source, pairs)
}

fn quick_config() -> EvalConfig {
    let mut cfg = EvalConfig::default();
    cfg.ransac.max_iterations = 20_000;
    cfg.bins = vec![[0.0, 5.0], [5.0, 10.0]];
    cfg
}

#[derive(Default)]
struct Recorder {
    started: Option<(usize, Vec<String>)>,
    seen: Vec<PairRecord>,
    /// Stop once this many records were seen.
    stop_after: Option<usize>,
    /// `on_pair_done` calls: the pair's index and its number of records.
    pairs_done: Vec<(usize, usize)>,
}

impl EvalObserver for Recorder {
    fn on_start(&mut self, num_pairs: usize, methods: &[String]) {
        self.started = Some((num_pairs, methods.to_vec()));
    }
    fn on_record(&mut self, record: &PairRecord) {
        self.seen.push(record.clone());
    }
    fn should_stop(&mut self) -> bool {
        self.stop_after.is_some_and(|n| self.seen.len() >= n)
    }
    fn on_pair_done(&mut self, index: usize, records: &[PairRecord]) {
        self.pairs_done.push((index, records.len()));
    }
}

/// Records without their costs (wall times, and which record described a frame first: a
/// continued run describes again the frames its first pairs shared).
fn timeless(records: &[PairRecord]) -> Vec<PairRecord> {
    records
        .iter()
        .map(|r| PairRecord {
            frames_described: 0,
            features_s: 0.0,
            registration_s: 0.0,
            matching_s: r.matching_s.map(|_| 0.0),
            ransac_s: r.ransac_s.map(|_| 0.0),
            icp_s: r.icp_s.map(|_| 0.0),
            ..r.clone()
        })
        .collect()
}

/// An evaluation stopped after two pairs reports those two as partial; continued from their
/// records it evaluates only the other pairs and ends with the uninterrupted report.
#[test]
fn a_stopped_evaluation_continues_to_the_uninterrupted_report() {
    let (whole, _, _) = run_fixture();
    assert!(!whole.is_partial());
    assert_eq!(whole.num_pairs_listed, 5);
    let second_fpfh = EvalMethod {
        name: "FPFH-2".to_string(),
        ..EvalMethod::fpfh()
    };
    let methods = [EvalMethod::fpfh(), second_fpfh];
    let (mut source, pairs) = fixture();
    let whole2 = evaluate(&methods, &pairs, &mut source, &quick_config(), &mut ()).unwrap();
    let (mut source, pairs) = fixture();
    let mut first = Recorder {
        stop_after: Some(4),
        ..Recorder::default()
    };
    let part = evaluate(&methods, &pairs, &mut source, &quick_config(), &mut first).unwrap();
    assert!(part.is_partial());
    assert_eq!((part.num_pairs_done(), part.num_pairs_listed), (2, 5));
    assert!(
        part.to_markdown("t", &[])
            .contains("Partial: 2 of the 5 pairs")
    );
    assert_eq!(timeless(&part.records), timeless(&whole2.records[..4]));
    let done: BTreeMap<usize, Vec<PairRecord>> = part
        .records
        .chunks(2)
        .enumerate()
        .map(|(i, c)| (i, c.to_vec()))
        .collect();
    let (mut source, pairs) = fixture();
    let mut second = Recorder::default();
    let rest = evaluate_from(
        &methods,
        &pairs,
        &mut source,
        &quick_config(),
        &mut second,
        &done,
    )
    .unwrap();
    assert_eq!(
        second.seen.len(),
        6,
        "only the three pairs left are evaluated"
    );
    assert_eq!(first.pairs_done, [(0, 2), (1, 2)]);
    assert_eq!(second.pairs_done, [(2, 2), (3, 2), (4, 2)]);
    assert!(!rest.is_partial());
    assert_eq!(timeless(&rest.records), timeless(&whole2.records));
    assert_eq!(rest.table3_markdown(), whole2.table3_markdown());
    // Records that do not belong to their pair are evaluated anew.
    let mut wrong = done.clone();
    wrong.get_mut(&1).unwrap()[0].t1 = 77;
    let mut third = Recorder::default();
    let (mut source, pairs) = fixture();
    evaluate_from(
        &methods,
        &pairs,
        &mut source,
        &quick_config(),
        &mut third,
        &wrong,
    )
    .unwrap();
    assert_eq!(third.seen.len(), 8);
}

fn run_fixture() -> (EvalReport, FakeSource, Recorder) {
    let (mut source, pairs) = fixture();
    let mut rec = Recorder::default();
    let report = evaluate(
        &[EvalMethod::fpfh()],
        &pairs,
        &mut source,
        &quick_config(),
        &mut rec,
    )
    .unwrap();
    (report, source, rec)
}

#[test]
fn failed_pairs_count_in_every_denominator() {
    let (report, source, rec) = run_fixture();
    assert_eq!(rec.started, Some((5, vec!["FPFH".to_string()])));
    assert_eq!(rec.seen, report.records);
    let by = |t0, t1| {
        report
            .records
            .iter()
            .find(|r| r.t0 == t0 && r.t1 == t1)
            .unwrap()
    };
    // Registrable pairs are right (RANSAC without a refit: within the normal criterion, and
    // 0.3 m).
    for (t0, t1) in [(0, 1), (0, 2), (2, 3)] {
        let r = by(t0, t1);
        assert_eq!(r.status, PairStatus::Registered, "{r:?}");
        assert!(r.normal, "{r:?}");
        assert!(r.rte_m.unwrap() < 0.3, "{r:?}");
    }
    // A missing frame and a missing ground truth are failures, with messages naming them.
    let missing = by(1, 9);
    assert_eq!(missing.status, PairStatus::LoadFailed);
    assert!(
        missing.message.as_deref().unwrap().contains("000009.bin"),
        "{missing:?}"
    );
    assert!(missing.distance_m.is_some());
    let no_truth = by(1, 3);
    assert_eq!(no_truth.status, PairStatus::LoadFailed);
    assert!(
        no_truth
            .message
            .as_deref()
            .unwrap()
            .contains("ground truth")
    );
    assert_eq!(no_truth.distance_m, None);
    assert_eq!(no_truth.pose_error(), apr_register::PoseError::NO_ESTIMATE);

    let m = report.method("FPFH").unwrap();
    assert_eq!(m.num_pairs, 5);
    assert_eq!(m.num_registered, 3);
    assert_eq!(m.num_load_failed, 2);
    let normal = m.under(NamedCriterion::Normal).unwrap();
    assert_eq!(normal.num_pairs, 5);
    assert_eq!(normal.num_successful, 3);
    assert!((normal.recall - 0.6).abs() < 1e-12);
    // Bins: (0,1) 3.0 m and (2,3) 3.1 m in [0, 5]; (0,2) 7.0 m and (1,9) 6.0 m (frame 9 has
    // a pose but no scan) in [5, 10]; (1,3) has no distance and goes to `other`.
    assert_eq!(m.bins[0].num_pairs, 2);
    assert_eq!(m.bins[0].num_successful, 2);
    assert_eq!(m.bins[1].num_pairs, 2);
    assert_eq!(m.bins[1].num_successful, 1);
    assert_eq!(m.bins[1].recall, Some(0.5));
    assert_eq!((m.num_unbinned, m.num_unbinned_successful), (1, 0));
    // Frames shared by several pairs are loaded once (frame 9 too: its failure is cached).
    for (key, n) in &source.frame_loads {
        assert_eq!(*n, 1, "{key:?} loaded {n} times");
    }
    assert!(m.mean_features_s.unwrap() > 0.0);
    // Stage times: registered pairs have matching and RANSAC times within their registration
    // time; failures before matching have none; no ICP was configured.
    for r in &report.records {
        match r.status {
            PairStatus::Registered => {
                let (mt, rt) = (r.matching_s.unwrap(), r.ransac_s.unwrap());
                assert!(mt > 0.0 && rt > 0.0, "{r:?}");
                assert!(mt + rt <= r.registration_s + 1e-9, "{r:?}");
            }
            _ => assert_eq!((r.matching_s, r.ransac_s), (None, None), "{r:?}"),
        }
        assert_eq!(r.icp_s, None);
    }
    let registered = |f: fn(&PairRecord) -> Option<f64>| -> Vec<f64> {
        report.records.iter().filter_map(f).collect()
    };
    assert_eq!(
        m.median_ransac_s,
        apr_register::median(registered(|r| r.ransac_s))
    );
    assert_eq!(registered(|r| r.matching_s).len(), 3);
    assert_eq!(m.median_icp_s, None);
}

#[test]
fn reports_parse_back_to_the_same_numbers() {
    let (report, _, _) = run_fixture();
    // CSV round trip, exactly (floats in shortest round-trip form).
    let csv = records_csv(&report.records);
    let back = parse_records_csv(&csv, "results.csv").unwrap();
    assert_eq!(back, report.records);
    let again = summarize(back, &["FPFH".to_string()], &report.config);
    assert_eq!(again, report);
    // JSON round trip.
    let json = report.to_json().unwrap();
    assert_eq!(EvalReport::from_json(&json).unwrap(), report);
    // Markdown: Table 3's cells and Table 1's RR read back as the summary says.
    let md = report.to_markdown("t", &["command: test".to_string()]);
    let tables = parse_markdown_tables(&md);
    assert_eq!(tables.len(), 4, "{md}");
    let timing = tables
        .iter()
        .find(|t| t.heading.starts_with("Time per pair"))
        .unwrap();
    let m = report.method("FPFH").unwrap();
    let ms = |v: f64| format!("{:.0}", v * 1e3);
    assert_eq!(
        timing.cell("FPFH", "Estimator (ms)"),
        Some(ms(m.median_ransac_s.unwrap()).as_str())
    );
    assert_eq!(
        timing.cell("FPFH", "Descriptors, 2 frames (ms)"),
        Some(ms(2.0 * m.median_features_s.unwrap()).as_str())
    );
    assert_eq!(timing.cell("FPFH", "ICP (ms)"), Some("–"));
    let t3 = tables
        .iter()
        .find(|t| t.heading.starts_with("Table 3"))
        .unwrap();
    assert_eq!(t3.header, ["Method", "[0, 5]", "[5, 10]", "other"]);
    assert_eq!(t3.cell("FPFH", "[0, 5]"), Some("100.0 [34, 100] (2/2)"));
    assert_eq!(t3.cell("FPFH", "[5, 10]"), Some("50.0 [9, 91] (1/2)"));
    assert_eq!(t3.cell("FPFH", "other"), Some("0.0 [0, 79] (0/1)"));
    let t1 = tables
        .iter()
        .find(|t| t.heading.starts_with("Table 1"))
        .unwrap();
    assert_eq!(t1.cell("FPFH", "normal RR (%)"), Some("60.0"));
    assert_eq!(t1.cell("FPFH", "Pairs"), Some("5"));
    assert_eq!(t1.cell("FPFH", "Failed"), Some("2"));
}

#[test]
fn csv_quoting_and_errors() {
    let (report, _, _) = run_fixture();
    let mut recs = report.records.clone();
    recs[0].message = Some("a, \"quoted\"\nmessage".to_string());
    recs[0].method = "FCGF+APR(a), v2".to_string();
    let back = parse_records_csv(&records_csv(&recs), "x.csv").unwrap();
    assert_eq!(back, recs);

    let csv = records_csv(&report.records);
    let mut lines: Vec<String> = csv.lines().map(String::from).collect();
    lines[2] = lines[2]
        .replacen(",05,", ",05,x", 1)
        .replacen(",0,2,", ",zero,2,", 1);
    let e = parse_records_csv(&lines.join("\n"), "x.csv")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("x.csv") && e.contains("line 3") && e.contains("t0"),
        "{e}"
    );
    let e = parse_records_csv("method,foo\n", "y.csv")
        .unwrap_err()
        .to_string();
    assert!(e.contains("y.csv") && e.contains("header"), "{e}");
    let truncated = csv.lines().take(2).collect::<Vec<_>>().join("\n") + "\nFPFH,05,1";
    let e = parse_records_csv(&truncated, "z.csv")
        .unwrap_err()
        .to_string();
    assert!(e.contains("line 3") && e.contains("3 fields"), "{e}");
}

#[test]
fn a_pair_does_not_depend_on_its_list() {
    let (mut a, _) = fixture();
    let (mut b, _) = fixture();
    let cfg = quick_config();
    let m = [EvalMethod::fpfh()];
    let ra = evaluate(&m, &[pair(0, 2), pair(2, 3)], &mut a, &cfg, &mut ()).unwrap();
    let rb = evaluate(
        &m,
        &[pair(2, 3), pair(0, 1), pair(0, 2)],
        &mut b,
        &cfg,
        &mut (),
    )
    .unwrap();
    let get = |r: &EvalReport| {
        r.records
            .iter()
            .find(|x| x.t0 == 0 && x.t1 == 2)
            .unwrap()
            .clone()
    };
    let (x, y) = (get(&ra), get(&rb));
    assert_eq!(x.estimate, y.estimate);
    assert_eq!(x.num_inliers, y.num_inliers);
}

#[test]
fn bins_include_both_edges_and_configs_are_checked() {
    let mut cfg = EvalConfig::default();
    assert!(cfg.validate().is_ok());
    let rec = |d: f64| {
        let mut r = PairRecord::failed("m", &pair(0, 1), Some(d), PairStatus::RegistrationFailed);
        r.message = Some("x".to_string());
        r
    };
    let report = summarize(
        vec![rec(10.0), rec(5.0), rec(50.0), rec(50.5), rec(4.9)],
        &["m".to_string()],
        &cfg,
    );
    let m = &report.methods[0];
    let counts: Vec<usize> = m.bins.iter().map(|b| b.num_pairs).collect();
    assert_eq!(counts, [2, 0, 0, 0, 1]);
    assert_eq!(m.num_unbinned, 2);
    assert_eq!(m.bins[1].recall, None);
    assert!(report.table3_markdown().contains("– (0/0)"));

    cfg.bins.push([30.0, 20.0]);
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("bins[5]"), "{e}");
    let cfg = EvalConfig {
        sample_points: Some(0),
        ..EvalConfig::default()
    };
    assert!(
        cfg.validate()
            .unwrap_err()
            .to_string()
            .contains("sample_points")
    );
    let mut cfg = EvalConfig::default();
    cfg.ransac.ransac_n = 2;
    assert!(cfg.validate().unwrap_err().to_string().contains("ransac_n"));
}

#[test]
fn duplicate_or_missing_methods_are_errors() {
    let (mut s, pairs) = fixture();
    let cfg = quick_config();
    let e = evaluate(&[], &pairs, &mut s, &cfg, &mut ()).unwrap_err();
    assert!(e.to_string().contains("methods"), "{e}");
    let two = [EvalMethod::fpfh(), EvalMethod::fpfh()];
    let e = evaluate(&two, &pairs, &mut s, &cfg, &mut ()).unwrap_err();
    assert!(e.to_string().contains("FPFH"), "{e}");
}

#[test]
fn sampling_mode_and_icp_register_too() {
    let (mut s, _) = fixture();
    let mut cfg = quick_config();
    cfg.sample_points = Some(1500);
    cfg.icp = Some(apr_register::IcpConfig::default());
    // FPFH under the learned descriptors' RANSAC: no mutual filter, one match per voxel.
    cfg.fpfh_ransac = None;
    let r = evaluate(&[EvalMethod::fpfh()], &[pair(0, 1)], &mut s, &cfg, &mut ()).unwrap();
    let rec = &r.records[0];
    assert_eq!(rec.status, PairStatus::Registered, "{rec:?}");
    assert!(rec.strict, "{rec:?}");
    // RANSAC scored one correspondence per sampled source voxel.
    assert_eq!(rec.num_correspondences, Some(1500));
    // (Sampling both clouds independently keeps a source voxel's true partner with
    // probability 1500 / 6556, so the ratio is far below the unsampled one.)
    assert!(rec.truth_inlier_ratio.unwrap() > 0.03, "{rec:?}");
}

#[test]
fn an_encoder_runs_through_the_driver_deterministically() {
    let mut config = crate::ExperimentConfig::default();
    config.model.encoder.channels = [4, 8, 8, 8];
    config.model.encoder.tr_channels = [8, 8, 8, 8];
    config.model.encoder.out_channels = 8;
    let method = || EvalMethod::encoder("tiny", Encoder::random(&config).unwrap());
    let run = || {
        let (mut s, _) = fixture();
        let mut cfg = quick_config();
        cfg.ransac.max_iterations = 2_000;
        evaluate(
            &[method()],
            &[pair(0, 1), pair(1, 9)],
            &mut s,
            &cfg,
            &mut (),
        )
        .unwrap()
    };
    let a = run();
    let r = &a.records[0];
    // The descriptors came out row-aligned with the voxels (any error would be a
    // `features_failed` or a feature-shape registration error), RANSAC ran on every voxel.
    assert!(
        matches!(
            r.status,
            PairStatus::Registered | PairStatus::RegistrationFailed
        ),
        "{r:?}"
    );
    assert!(
        r.message.as_deref().is_none_or(|m| m.contains("hypothes")),
        "{r:?}"
    );
    assert_eq!(r.num_correspondences, r.num_source_voxels);
    assert!(r.truth_inlier_ratio.is_some());
    assert_eq!(a.records[1].status, PairStatus::LoadFailed);
    // Same seed, same weights, same result.
    let b = run();
    assert_eq!(a.records[0].estimate, b.records[0].estimate);
    assert_eq!(
        a.records[0].truth_inlier_ratio,
        b.records[0].truth_inlier_ratio
    );
}

#[test]
fn turned_descriptions_keep_the_scans_own_points() {
    let cloud = PointCloud::new(scene(3));
    let d = EvalMethod::fpfh().describe_turned(&cloud, 0.7).unwrap();
    assert!(d.points.len() > 1000);
    // Every voxel point is a raw point of the scan, turned and turned back.
    let tree = apr_cloud::KdTree::new(cloud.positions()).unwrap();
    for p in &d.points {
        let n = tree.nearest(p).unwrap();
        assert!(
            n.distance_sq < 1e-8,
            "{p:?} is {} m from the scan",
            n.distance_sq.sqrt()
        );
    }
    // The normals came back too: on the ground they stay vertical.
    let n = d.normals.as_ref().unwrap();
    let vertical = d
        .points
        .iter()
        .zip(n)
        .filter(|(p, _)| p[2].abs() < 0.05 && p[0].abs() < 10.0 && p[1].abs() < 4.0)
        .filter(|(_, n)| n[2].abs() > 0.95)
        .count();
    assert!(vertical > 100, "{vertical}");
}

#[test]
fn heading_search_registers_the_candidate_that_matches() {
    // Target: the scene; its descriptors are distinct random codes per point. Candidate 0
    // carries random codes unrelated to the target (a heading the encoder cannot match),
    // candidate 1 the target's codes of the corresponding points (the right heading).
    let points = {
        let mut v = scene(4);
        v.truncate(3000);
        v
    };
    let truth = Pose::from_parts(
        nalgebra::Translation3::new(3.0, -1.0, 0.1),
        nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3),
    );
    let dim = 8;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let codes: Vec<f32> = (0..points.len() * dim)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    let noise: Vec<f32> = (0..points.len() * dim)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    let described = |pts: Vec<[f32; 3]>, features: Vec<f32>| Described {
        points: pts,
        features,
        dim,
        normals: None,
        scored: None,
        num_input_points: points.len(),
        seconds: 0.0,
    };
    let target = described(
        points
            .iter()
            .map(|p| apr_cloud::transform_point(p, &truth))
            .collect(),
        codes.clone(),
    );
    let wrong = Arc::new(described(points.clone(), noise));
    let right = Arc::new(described(points.clone(), codes));
    let mut cfg = quick_config();
    cfg.ransac.max_iterations = 5_000;
    let p = pair(0, 1);
    let ok = |r: &PairRegistration| {
        let e = apr_register::pose_error(&r.estimate, &truth);
        e.rre_deg < 0.5 && e.rte_m < 0.1
    };
    // Without a search only the first candidate is used: it cannot register.
    let plain = register_searched(
        &[wrong.clone(), right.clone()],
        &target,
        &p,
        &Estimator::Ransac(cfg.ransac),
        &cfg,
        None,
    );
    assert!(plain.as_ref().map_or(true, |r| !ok(r)));
    // With it, the matching candidate wins, whichever position it has.
    cfg.heading_search = Some(HeadingSearch {
        num_headings: 2,
        probe_iterations: 500,
        probe_points: 1000,
        finalists: 1,
        probe: HeadingProbe::Ransac,
    });
    for (finalists, probe) in [
        (1, HeadingProbe::Ransac),
        (2, HeadingProbe::Ransac),
        (5, HeadingProbe::Ransac),
        (1, HeadingProbe::MutualMatches),
        (2, HeadingProbe::MutualMatches),
    ] {
        let h = cfg.heading_search.as_mut().unwrap();
        h.finalists = finalists;
        h.probe = probe;
        for sources in [
            vec![wrong.clone(), right.clone()],
            vec![right.clone(), wrong.clone()],
        ] {
            let r = register_searched(
                &sources,
                &target,
                &p,
                &Estimator::Ransac(cfg.ransac),
                &cfg,
                Some(&truth),
            )
            .unwrap();
            assert!(
                ok(&r),
                "{finalists} finalists, {probe:?}: {:?}",
                apr_register::pose_error(&r.estimate, &truth)
            );
            assert!(r.truth_inlier_ratio.unwrap() > 0.9);
            assert!(r.seconds >= r.matching_seconds + r.estimation_seconds);
        }
    }
    // Bad settings are named.
    cfg.heading_search.as_mut().unwrap().finalists = 0;
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("heading_search.finalists"), "{e}");
    cfg.heading_search = Some(HeadingSearch {
        num_headings: 1,
        probe_iterations: 500,
        probe_points: 1000,
        finalists: 1,
        probe: HeadingProbe::Ransac,
    });
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("heading_search.num_headings"), "{e}");
}

/// Two estimators give each method two rows, `NAME` (RANSAC) and `NAME [graph]`, from one
/// description of each frame; both register the fixture's pairs, and an estimator listed twice
/// or none is a config error.
#[test]
fn every_estimator_is_a_row_of_its_own() {
    let (mut s, _) = fixture();
    let mut cfg = quick_config();
    cfg.estimators = vec![EstimatorKind::Ransac, EstimatorKind::Graph];
    let pairs = [pair(0, 1), pair(0, 2)];
    let mut rec = Recorder::default();
    let r = evaluate(&[EvalMethod::fpfh()], &pairs, &mut s, &cfg, &mut rec).unwrap();
    assert_eq!(
        rec.started.as_ref().unwrap().1,
        vec!["FPFH".to_string(), "FPFH [graph]".to_string()]
    );
    let names: Vec<&str> = r.records.iter().map(|r| r.method.as_str()).collect();
    assert_eq!(names, ["FPFH", "FPFH [graph]", "FPFH", "FPFH [graph]"]);
    for record in &r.records {
        assert_eq!(record.status, PairStatus::Registered, "{record:?}");
        assert!(record.normal, "{record:?}");
    }
    // The graph row's hypotheses are its seeds: at most seed_ratio of the graph.
    let g = cfg.graph_for(&EvalMethod::fpfh());
    let max_seeds = (g.max_correspondences as f64 * g.seed_ratio).ceil() as usize;
    assert!(r.records[1].ransac_iterations.unwrap() <= max_seeds);
    assert_eq!(r.methods.len(), 2);
    // Each frame was loaded once for both rows.
    assert!(
        s.frame_loads.values().all(|&n| n == 1),
        "{:?}",
        s.frame_loads
    );
    for bad in [vec![], vec![EstimatorKind::Graph, EstimatorKind::Graph]] {
        let cfg = EvalConfig {
            estimators: bad,
            ..quick_config()
        };
        let e = evaluate(&[EvalMethod::fpfh()], &pairs, &mut s, &cfg, &mut ()).unwrap_err();
        assert!(e.to_string().contains("estimators"), "{e}");
    }
}

/// The density study's thinning: only the source side loses points, by the fraction asked,
/// identically in every run; a fraction of 1 is the plain evaluation, and out-of-range
/// fractions are refused.
#[test]
fn source_thinning_reaches_the_source_only() {
    let pairs = vec![pair(0, 1), pair(0, 2), pair(2, 3)];
    let run = |fraction: Option<f64>| {
        let (mut source, _) = fixture();
        let mut cfg = quick_config();
        cfg.source_keep_fraction = fraction;
        evaluate(&[EvalMethod::fpfh()], &pairs, &mut source, &cfg, &mut ()).unwrap()
    };
    let whole = run(None);
    let thin = run(Some(0.25));
    for (w, t) in whole.records.iter().zip(&thin.records) {
        let (ws, wt) = (w.num_source_voxels.unwrap(), w.num_target_voxels.unwrap());
        let (ts, tt) = (t.num_source_voxels.unwrap(), t.num_target_voxels.unwrap());
        // Frame 2 is the target of the second pair and the source of the third: thinned only
        // in its source role.
        assert_eq!(tt, wt, "the target is left whole");
        assert!(ts < ws * 3 / 4 && ts > ws / 8, "{ts} of {ws} voxels kept");
    }
    assert_eq!(
        timeless(&run(Some(0.25)).records),
        timeless(&thin.records),
        "seeded: the same points every run"
    );
    assert_eq!(timeless(&run(Some(1.0)).records), timeless(&whole.records));
    for bad in [0.0, -0.5, 1.5, f64::NAN] {
        let mut cfg = quick_config();
        cfg.source_keep_fraction = Some(bad);
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("source_keep_fraction"), "{err}");
    }
}

#[test]
fn scored_sampling_draws_by_score_and_keeps_every_positive_when_they_are_few() {
    let n = 200;
    let points: Vec<[f32; 3]> = (0..n).map(|i| [i as f32, 0.0, 0.0]).collect();
    let features: Vec<f32> = (0..n).map(|i| i as f32).collect();
    // Scores: 0 for the first half, 1 for the second.
    let scores: Vec<f32> = (0..n).map(|i| if i < n / 2 { 0.0 } else { 1.0 }).collect();
    let d = Described {
        points,
        features,
        dim: 1,
        normals: None,
        scored: Some(ScoredSampling {
            scores: scores.clone(),
            num_points: 50,
        }),
        num_input_points: n,
        seconds: 0.0,
    };
    let sc = d.scored.clone().unwrap();
    let (p, f) = sample_scored(&d, &sc, 3).unwrap();
    assert_eq!(p.len(), 50);
    assert!(
        f.iter().all(|&i| i >= (n / 2) as f32),
        "zero-score points are never drawn"
    );
    assert_eq!(f, sample_scored(&d, &sc, 3).unwrap().1, "seeded");
    // More points asked than positive scores: every positive one, then zero-score ones.
    let sc = ScoredSampling {
        scores,
        num_points: 150,
    };
    let (_, f) = sample_scored(&d, &sc, 3).unwrap();
    assert_eq!(f.len(), 150);
    let mut sorted = f.clone();
    sorted.sort_by(f32::total_cmp);
    sorted.dedup();
    assert_eq!(sorted.len(), 150, "without replacement");
    assert_eq!(f.iter().filter(|&&i| i >= (n / 2) as f32).count(), 100);
    // A scan with no more points than asked keeps all; a score count that does not fit fails.
    let all = ScoredSampling {
        scores: vec![0.5; n],
        num_points: n,
    };
    assert_eq!(sample_scored(&d, &all, 1).unwrap().0.len(), n);
    let bad = ScoredSampling {
        scores: vec![1.0; 3],
        num_points: 2,
    };
    assert!(sample_scored(&d, &bad, 1).is_err());
}

#[test]
fn predator_rows_take_predators_ransac_unless_told_to_share() {
    let mut config = crate::ExperimentConfig::default();
    config.model.method = crate::config::Method::Predator;
    config.model.predator = apr_backbone::predator::PredatorConfig::preset(
        apr_backbone::predator::PredatorPreset::Lite,
    );
    let predator = EvalMethod::encoder("Predator", Encoder::random(&config).unwrap());
    let fcgf = EvalMethod::encoder(
        "FCGF",
        Encoder::random(&crate::ExperimentConfig::default()).unwrap(),
    );
    let mut cfg = EvalConfig::default();
    assert_eq!(*cfg.ransac_for(&predator), RansacConfig::predator());
    assert_eq!(cfg.ransac_for(&predator).max_iterations, 50_000);
    assert_eq!(*cfg.ransac_for(&fcgf), cfg.ransac);
    assert_eq!(
        *cfg.ransac_for(&EvalMethod::fpfh()),
        RansacConfig::fpfh_baseline()
    );
    cfg.predator_ransac = None;
    assert_eq!(*cfg.ransac_for(&predator), cfg.ransac);
    // An invalid Predator recipe is refused by name.
    cfg.predator_ransac = Some(RansacConfig {
        ransac_n: 2,
        ..RansacConfig::predator()
    });
    let e = cfg.validate().unwrap_err();
    assert!(e.to_string().contains("predator_ransac"), "{e}");
}
