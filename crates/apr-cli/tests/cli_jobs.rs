//! End-to-end tests of the long jobs as a user drives them: `apr train` stopped by SIGINT,
//! killed by SIGKILL, resumed, failing before its first step; `apr eval` killed and resumed,
//! and on pairs that cannot be loaded.
//! Every run trains a tiny FCGF on two small simulated sequences (16 beams, written by `apr
//! synth` into a temporary folder), so the file needs no dataset.

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn apr() -> Command {
    Command::new(env!("CARGO_BIN_EXE_apr"))
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Two simulated sequences (80 frames, 16 beams, 25 m), written once per test binary.
fn dataset() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let sim = dir.path().join("sim.toml");
        std::fs::write(
            &sim,
            "[sensor]\nnum_columns = 400\nmax_range = 25.0\n[[sensor.beam_blocks]]\n\
             num_beams = 16\nupper_deg = 2.0\nlower_deg = -24.8\n[world]\nnum_blocks = [2, 2]\n",
        )
        .unwrap();
        let out = apr()
            .args(["synth", "--sequences", "2", "--frames", "80", "--seed", "3"])
            .arg("--out")
            .arg(dir.path().join("data"))
            .arg("--config")
            .arg(&sim)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", text(&out.stderr));
        dir
    })
    .path()
}

/// A tiny FCGF run named `name` over [`dataset`]: 2 epochs of 4 steps, a checkpoint after every
/// step, validation on 2 pairs.
fn config(dir: &Path, name: &str, root: &Path) -> PathBuf {
    let text = format!(
        r#"name = "{name}"
seed = 5
[data]
root = "{root}"
train_sequences = ["00"]
val_sequences = ["01"]
max_range = 20.0
min_positive_pairs = 50
max_pairs_per_epoch = 8
[data.aggregate]
num_per_side = 1
spacing = 3.0
[data.pairs]
start = {{ position = 0 }}
step = {{ fixed = 5 }}
[data.augmentation]
rotation_range_deg = 10.0
rotation_axis = "vertical"
[model]
method = "fcgf"
[model.encoder]
channels = [8, 16, 16, 32]
tr_channels = [16, 16, 16, 16]
conv1_kernel_size = 3
out_channels = 16
[loss.contrastive]
num_pos_per_batch = 256
num_hn_samples_per_batch = 128
[schedule]
batch_size = 2
checkpoint_every_steps = 1
[[schedule.stages]]
name = "s"
min_distance = 2.0
max_distance = 6.0
num_epochs = 2
[evaluation]
hit_threshold = 1.0
max_pairs = 2
"#,
        root = root.display()
    );
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// `apr eval --pairs LIST --dataset DATA --out OUT`, more options to add.
fn eval(list: &Path, data: &Path, out: &Path) -> Command {
    let mut c = apr();
    c.arg("eval")
        .arg("--pairs")
        .arg(list)
        .arg("--dataset")
        .arg(data)
        .arg("--out")
        .arg(out);
    c
}

fn train(cfg: &Path, runs: &Path) -> Command {
    let mut c = apr();
    c.arg("train")
        .arg("--config")
        .arg(cfg)
        .arg("--runs-dir")
        .arg(runs);
    c
}

fn resume(name: &str, runs: &Path) -> Output {
    apr()
        .args(["train", "--resume", name, "--runs-dir"])
        .arg(runs)
        .output()
        .unwrap()
}

/// The records of `metrics.jsonl` without the wall times (which differ between runs).
fn curve(path: &Path) -> Vec<serde_json::Value> {
    let file = std::fs::File::open(path).unwrap();
    std::io::BufReader::new(file)
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(&l.unwrap()).unwrap();
            let o = v.as_object_mut().unwrap();
            o.remove("timing");
            o.remove("elapsed");
            v
        })
        .collect()
}

/// Waits until `metrics.jsonl` holds at least `n` step records, then returns.
fn wait_for_steps(child: &mut Child, metrics: &Path, n: usize) {
    let start = Instant::now();
    loop {
        let steps = std::fs::read_to_string(metrics)
            .map(|t| t.lines().filter(|l| l.contains(r#""type":"step""#)).count())
            .unwrap_or(0);
        if steps >= n {
            return;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before {n} steps"
        );
        assert!(start.elapsed() < Duration::from_secs(120), "no progress");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .arg(format!("-{sig}"))
        .arg(child.id().to_string())
        .status()
        .unwrap();
    assert!(ok.success());
}

#[test]
fn interrupted_and_killed_runs_resume_to_the_uninterrupted_curve() {
    let data = dataset().join("data");
    let dir = tempfile::tempdir().unwrap();
    let runs = dir.path().join("runs");

    let out = train(&config(dir.path(), "whole", &data), &runs)
        .args(["--log-every", "2"])
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    // A log that is not a terminal gets a line every `--log-every` steps, without ANSI codes.
    let step_lines = err
        .lines()
        .filter(|l| l.trim_start().starts_with("step "))
        .count();
    assert_eq!(step_lines, 4, "{err}");
    assert!(!err.contains('\u{1b}'), "{err}");
    let whole = curve(&runs.join("whole/metrics.jsonl"));
    // The run names the code that ran: the revision compiled into the binary.
    let version = text(&apr().arg("--version").output().unwrap().stdout);
    let revision = std::fs::read_to_string(runs.join("whole/git-revision")).unwrap();
    assert!(
        !revision.trim().is_empty() && version.contains(&format!("({})", revision.trim())),
        "{version} / {revision}"
    );
    assert_eq!(
        whole.iter().filter(|v| v["type"] == "step").count(),
        8,
        "{whole:?}"
    );
    let same = |name: &str| {
        let c = curve(&runs.join(name).join("metrics.jsonl"));
        assert_eq!(c.len(), whole.len(), "{name}: {c:?}");
        for (a, b) in c.iter().zip(&whole) {
            assert_eq!(a, b, "{name}");
        }
    };

    // `apr eval` stopped by SIGINT after a pair: exit 130, a report marked partial, and
    // `--resume` finishes it. The shipped FCGF encoder with a 12-heading search takes about a
    // second per pair here, so the signal lands mid-list.
    let encoder = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/fcgf-synth.safetensors");
    assert!(encoder.is_file(), "{} is committed", encoder.display());
    let list = dir.path().join("pairs10.csv");
    let rows: String = (0..10)
        .map(|k| format!("00,{},{}\n", 2 + 6 * k, 5 + 6 * k))
        .collect();
    std::fs::write(&list, format!("sequence,t0,t1\n{rows}")).unwrap();
    let eval_out = dir.path().join("eval-int");
    let searched = || {
        let mut c = eval(&list, &data, &eval_out);
        c.arg("--weights")
            .arg(format!("FCGF={}", encoder.display()))
            .args(["--no-fpfh", "--heading-search", "12"]);
        c
    };
    let child = searched().stderr(Stdio::piped()).spawn().unwrap();
    let log = eval_out.join("records.jsonl");
    let start = Instant::now();
    while std::fs::read_to_string(&log).map_or(0, |t| t.lines().count()) < 2 {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no pair finished"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    signal(&child, "INT");
    let out = child.wait_with_output().unwrap();
    let err = text(&out.stderr);
    let done = std::fs::read_to_string(&log).unwrap().lines().count() - 1;
    assert!(
        done < 10,
        "the evaluation ended before the interrupt: {err}"
    );
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert!(err.contains("--resume"), "{err}");
    let md = std::fs::read_to_string(eval_out.join("report.md")).unwrap();
    assert!(
        md.contains(&format!("Partial: {done} of the 10 pairs")),
        "{md}"
    );
    let out = searched().arg("--resume").output().unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    let md = std::fs::read_to_string(eval_out.join("report.md")).unwrap();
    assert!(!md.contains("Partial"), "{md}");
    assert_eq!(std::fs::read_to_string(&log).unwrap().lines().count(), 11);

    // A second interrupt quits at once: sent while a pair is in progress (the first arrived
    // just after the previous pair was logged, so the next one, about a second long, has just
    // begun), it ends the process before that pair finishes, with no outputs written.
    let twice_out = dir.path().join("eval-twice");
    let mut c = eval(&list, &data, &twice_out);
    c.arg("--weights")
        .arg(format!("FCGF={}", encoder.display()))
        .args(["--no-fpfh", "--heading-search", "12"]);
    let mut child = c.stderr(Stdio::piped()).spawn().unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            let _ = tx.send(line);
        }
    });
    let twice_log = twice_out.join("records.jsonl");
    let lines = || std::fs::read_to_string(&twice_log).map_or(0, |t| t.lines().count());
    let start = Instant::now();
    while lines() < 2 {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no pair finished"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    let logged = lines();
    signal(&child, "INT");
    let mut seen = Vec::new();
    loop {
        let line = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("the first interrupt is acknowledged");
        let ack = line.contains("stopping after this pair");
        seen.push(line);
        if ack {
            break;
        }
    }
    signal(&child, "INT");
    let status = child.wait().unwrap();
    seen.extend(rx.try_iter());
    let err = seen.join("\n");
    assert_eq!(status.code(), Some(130), "{err}");
    assert!(err.contains("interrupted twice: quitting now"), "{err}");
    assert!(!err.contains("--resume"), "no graceful ending: {err}");
    assert_eq!(
        lines(),
        logged,
        "the pair in progress was not finished: {err}"
    );
    assert!(!twice_out.join("report.md").exists(), "{err}");

    // SIGINT: the step finishes, a checkpoint is written, the resume command printed, exit 130.
    let mut child = train(&config(dir.path(), "int", &data), &runs)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for_steps(&mut child, &runs.join("int/metrics.jsonl"), 3);
    signal(&child, "INT");
    let out = child.wait_with_output().unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert!(err.contains("apr train --resume"), "{err}");
    assert!(runs.join("int/checkpoints/last.safetensors").is_file());
    let partial = curve(&runs.join("int/metrics.jsonl"));
    assert!(partial.len() < whole.len(), "{err}");
    let out = resume("int", &runs);
    assert!(out.status.success(), "{}", text(&out.stderr));
    same("int");

    // SIGKILL at some step: no chance to clean up; the resumed curve is still the whole one,
    // and the temporary file of an interrupted save is removed on resume.
    let mut child = train(&config(dir.path(), "kill", &data), &runs)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_for_steps(&mut child, &runs.join("kill/metrics.jsonl"), 5);
    signal(&child, "KILL");
    child.wait().unwrap();
    let stale = runs.join("kill/checkpoints/.last.safetensors.tmp99999999");
    std::fs::write(&stale, b"half a checkpoint").unwrap();
    // Resuming with another config is refused, naming both files, and changes nothing.
    let other = config(dir.path(), "kill-other", &data);
    let out = apr()
        .args(["train", "--resume", "kill", "--runs-dir"])
        .arg(&runs)
        .arg("--config")
        .arg(&other)
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("kill-other.toml") && err.contains("differs"),
        "{err}"
    );
    assert!(stale.exists());
    let out = resume("kill", &runs);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(!stale.exists());
    same("kill");
}

#[test]
fn a_new_run_that_fails_before_its_first_step_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let runs = dir.path().join("runs");
    let missing = dir.path().join("no-such-dataset");
    let out = train(&config(dir.path(), "bad-root", &missing), &runs)
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("data.root") && err.contains("no-such-dataset"),
        "{err}"
    );
    assert!(!runs.join("bad-root").exists(), "{err}");

    // A range no 80-frame drive spans fails inside the trainer, before any step: also nothing left.
    let cfg = config(dir.path(), "no-pairs", &dataset().join("data"));
    let t = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("max_distance = 6.0", "max_distance = 600.0")
        .replace("min_distance = 2.0", "min_distance = 500.0");
    std::fs::write(&cfg, t).unwrap();
    let out = train(&cfg, &runs).output().unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(!runs.join("no-pairs").exists(), "{err}");
}

/// One dialect: the dataset root is `--dataset` (or `--root`) and a distance range `--range
/// d1,d2` in `apr distill` as in `apr eval`.
#[test]
fn distill_and_eval_share_their_flags() {
    let data = dataset().join("data");
    let dir = tempfile::tempdir().unwrap();
    let by_range = dir.path().join("a.csv");
    let by_ends = dir.path().join("b.csv");
    for (flags, out) in [
        (vec!["--dataset", "DATA", "--range", "2,6"], &by_range),
        (
            vec!["--root", "DATA", "--min-dist", "2", "--max-dist", "6"],
            &by_ends,
        ),
    ] {
        let mut c = apr();
        c.arg("distill");
        for f in flags {
            if f == "DATA" {
                c.arg(&data);
            } else {
                c.arg(f);
            }
        }
        let o = c
            .args([
                "--sequences",
                "00",
                "--psi",
                "1",
                "--alpha",
                "3",
                "--start",
                "0",
            ])
            .arg("--out")
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", text(&o.stderr));
    }
    let a = std::fs::read_to_string(&by_range).unwrap();
    let b = std::fs::read_to_string(&by_ends).unwrap();
    let rows = |t: &str| {
        t.lines()
            .filter(|l| !l.starts_with('#'))
            .map(String::from)
            .collect::<Vec<_>>()
    };
    assert!(rows(&a).len() > 1, "{a}");
    assert_eq!(rows(&a), rows(&b));
    let o = apr()
        .args(["eval", "--no-fpfh", "--root"])
        .arg(&data)
        .arg("--pairs")
        .arg(&by_range)
        .output()
        .unwrap();
    assert!(
        text(&o.stderr).contains("nothing to evaluate"),
        "{}",
        text(&o.stderr)
    );
}

/// `apr eval` on a list none of whose pairs can be loaded fails (exit 1) and says why, after
/// writing the per-pair reasons; a pair of one frame with itself is refused when the list is read.
#[test]
fn eval_fails_when_no_pair_can_be_loaded() {
    let data = dataset().join("data");
    let dir = tempfile::tempdir().unwrap();
    let list = dir.path().join("far.csv");
    std::fs::write(&list, "sequence,t0,t1\n00,500,510\n00,600,620\n").unwrap();
    let out = eval(&list, &data, &dir.path().join("eval"))
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("no pair could be loaded"), "{err}");
    assert!(err.contains("results.csv"), "{err}");
    let csv = std::fs::read_to_string(dir.path().join("eval/results.csv")).unwrap();
    assert_eq!(csv.matches("load_failed").count(), 2, "{csv}");

    std::fs::write(&list, "sequence,t0,t1\n00,5,12\n00,7,7\n").unwrap();
    let out = eval(&list, &data, &dir.path().join("eval2"))
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("far.csv:3") && err.contains("t0 = t1 = 7"),
        "{err}"
    );
}

/// `results.csv` without the columns that measure cost (wall times, frames described).
fn outcome_columns(path: &Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let keep: Vec<usize> = header
        .iter()
        .enumerate()
        .filter(|(_, h)| !h.ends_with("_s") && **h != "frames_described")
        .map(|(i, _)| i)
        .collect();
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| f[i].to_string()).collect()
        })
        .collect()
}

/// An evaluation killed after some pairs continues with `--resume` to the uninterrupted
/// report; `--resume` with other options is refused; a new evaluation into the same folder
/// removes the old one's outputs first.
#[test]
fn a_killed_evaluation_resumes_to_the_uninterrupted_report() {
    let data = dataset().join("data");
    let dir = tempfile::tempdir().unwrap();
    let list = dir.path().join("pairs.csv");
    let pairs: String = (0..6)
        .map(|k| format!("00,{},{}\n", 5 + 8 * k, 9 + 8 * k))
        .collect();
    std::fs::write(&list, format!("sequence,t0,t1\n{pairs}")).unwrap();
    let evaluate = |out: &str, extra: &[&str]| {
        eval(&list, &data, &dir.path().join(out))
            .args(extra)
            .output()
            .unwrap()
    };
    let out = evaluate("whole", &["--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let whole = outcome_columns(&dir.path().join("whole/results.csv"));
    assert_eq!(whole.len(), 6);
    // `--json`: one object on stdout, the summary of report.json.
    let summary: serde_json::Value = serde_json::from_str(&text(&out.stdout)).unwrap();
    assert_eq!(
        (summary["pairs"].as_u64(), summary["partial"].as_bool()),
        (Some(6), Some(false))
    );
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("whole/report.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(summary["methods"], report["methods"]);

    // What a kill during the fourth pair leaves: the settings, three pairs, a torn line.
    let run = dir.path().join("killed");
    let out = evaluate("killed", &[]);
    assert!(out.status.success());
    let log = std::fs::read_to_string(run.join("records.jsonl")).unwrap();
    let lines: Vec<&str> = log.lines().collect();
    assert_eq!(lines.len(), 7, "{log}");
    let torn = &lines[4][..lines[4].len() / 2];
    std::fs::write(
        run.join("records.jsonl"),
        format!("{}\n{torn}", lines[..4].join("\n")),
    )
    .unwrap();
    for f in ["report.md", "results.csv"] {
        std::fs::remove_file(run.join(f)).unwrap();
    }

    let out = evaluate("killed", &["--resume", "--seed", "1"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("`seed` differs"), "{err}");

    let out = evaluate("killed", &["--resume"]);
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("3 of the 6 pairs"), "{err}");
    assert_eq!(outcome_columns(&run.join("results.csv")), whole);
    let md = std::fs::read_to_string(run.join("report.md")).unwrap();
    assert!(!md.contains("Partial"), "{md}");
    assert_eq!(
        std::fs::read_to_string(run.join("records.jsonl"))
            .unwrap()
            .lines()
            .count(),
        7
    );

    // A new evaluation (no --resume) into a used folder starts from an empty one.
    let stale = run.join("bev").join("stale.png");
    std::fs::write(&stale, b"old").unwrap();
    let out = evaluate("killed", &["--max-pairs", "2"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(!stale.exists());
    assert_eq!(outcome_columns(&run.join("results.csv")).len(), 2);
}

/// `apr register --json` prints one JSON object with the estimate, the estimator's summary,
/// the stage times and, with `--gt`, the verdicts; the text output carries the same numbers.
/// The defaults are the graph estimator at the voxel that the scans' density gives;
/// `--estimator ransac --voxel 0.3` is the RANSAC baseline.
#[test]
fn register_prints_json_for_scripts() {
    let data = dataset().join("data/sequences/00/velodyne");
    let a = data.join("000010.bin");
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.txt");
    std::fs::write(&gt, "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    let run = |extra: &[&str]| -> serde_json::Value {
        let out = apr()
            .arg("register")
            .arg(&a)
            .arg(&a)
            .arg("--gt")
            .arg(&gt)
            .arg("--json")
            .args(extra)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", text(&out.stderr));
        let stdout = text(&out.stdout);
        assert_eq!(stdout.lines().count(), 1, "{stdout}");
        serde_json::from_str(&stdout).unwrap()
    };
    for (extra, key, stage) in [
        (&[][..], "graph", "graph"),
        (
            &["--estimator", "ransac", "--voxel", "0.3"][..],
            "ransac",
            "RANSAC",
        ),
    ] {
        let v = run(extra);
        assert_eq!(v["descriptor"], "FPFH");
        assert_eq!(v["estimator"], key);
        let points = v["points"][0].as_u64().unwrap() as usize;
        let voxel = if extra.is_empty() {
            apr_register::fpfh_voxel_for(points) as f64
        } else {
            0.3
        };
        assert!(
            (v["voxel_m"].as_f64().unwrap() - voxel).abs() < 1e-6,
            "{} for {points} points",
            v["voxel_m"]
        );
        let t = &v["target_from_source"];
        for r in 0..3 {
            assert!(t[r][3].as_f64().unwrap().abs() < 0.1, "{t}");
        }
        assert!(v[key]["inliers"].as_u64().unwrap() > 0, "{v}");
        assert!(v["time_ms"]["total"].as_f64().unwrap() > 0.0);
        assert_eq!(v["verdicts"][0]["stage"], stage);
        assert_eq!(v["verdicts"][0]["normal"], true);
        let out = apr()
            .arg("register")
            .arg(&a)
            .arg(&a)
            .args(extra)
            .output()
            .unwrap();
        let text_out = text(&out.stdout);
        assert!(text_out.contains("target_from_source ="), "{text_out}");
        assert!(
            text_out.contains(&format!(
                "{stage}: {} / {} inliers",
                v[key]["inliers"], v[key]["correspondences"]
            )),
            "{text_out}"
        );
    }
}

/// `apr register --gt-poses` takes the ground truth from a poses file (+ calib): the verdicts
/// equal those of the same truth written as a matrix for `--gt`, with the frames taken from the
/// file names or given by `--frames`.
#[test]
fn register_takes_the_truth_from_a_poses_file() {
    let data = dataset().join("data");
    let scans = data.join("sequences/00/velodyne");
    let (a, b) = (scans.join("000010.bin"), scans.join("000014.bin"));
    let poses = data.join("poses/00.txt");
    let calib = data.join("sequences/00/calib.txt");
    let cam = apr_data::kitti::read_poses(&poses).unwrap();
    let tr = apr_data::kitti::read_calib_tr(&calib).unwrap();
    let lidar = apr_data::kitti::lidar_poses(&cam, &tr);
    let truth = (lidar[14].inverse() * lidar[10]).to_homogeneous();
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.txt");
    let rows: Vec<String> = (0..4)
        .map(|r| {
            (0..4)
                .map(|c| format!("{:.17e}", truth[(r, c)]))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect();
    std::fs::write(&gt, rows.join("\n")).unwrap();
    let verdicts = |extra: &[&std::ffi::OsStr]| {
        let o = apr()
            .arg("register")
            .arg(&a)
            .arg(&b)
            .arg("--json")
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", text(&o.stderr));
        let v: serde_json::Value = serde_json::from_str(&text(&o.stdout)).unwrap();
        v["verdicts"].clone()
    };
    let by_matrix = verdicts(&["--gt".as_ref(), gt.as_os_str()]);
    let by_poses = verdicts(&[
        "--gt-poses".as_ref(),
        poses.as_os_str(),
        "--calib".as_ref(),
        calib.as_os_str(),
    ]);
    let by_frames = verdicts(&[
        "--gt-poses".as_ref(),
        poses.as_os_str(),
        "--calib".as_ref(),
        calib.as_os_str(),
        "--frames".as_ref(),
        "10,14".as_ref(),
    ]);
    let close = |x: &serde_json::Value, y: &serde_json::Value| {
        for k in ["rre_deg", "rte_m"] {
            let (p, q) = (x[0][k].as_f64().unwrap(), y[0][k].as_f64().unwrap());
            assert!((p - q).abs() < 1e-9, "{k}: {p} vs {q}");
        }
    };
    close(&by_matrix, &by_poses);
    close(&by_matrix, &by_frames);
    let o = apr()
        .arg("register")
        .arg(&a)
        .arg(&b)
        .arg("--gt-poses")
        .arg(&poses)
        .args(["--frames", "10,999"])
        .output()
        .unwrap();
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("frame 999 has no pose") && err.contains("00.txt"),
        "{err}"
    );
}

/// One pair of `apr register` is one pair of `apr eval`: FPFH of the same voxels, the same
/// matching and the same (deterministic) graph estimator give the same estimate.
#[test]
fn register_and_eval_take_one_path() {
    let data = dataset().join("data");
    let scans = data.join("sequences/00/velodyne");
    let dir = tempfile::tempdir().unwrap();
    let list = dir.path().join("pairs.csv");
    std::fs::write(&list, "sequence,t0,t1\n00,10,14\n").unwrap();
    let out = eval(&list, &data, &dir.path().join("eval"))
        .args(["--estimator", "graph", "--fpfh-voxel", "0.5"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("eval/report.json")).unwrap(),
    )
    .unwrap();
    let record = &report["records"][0];
    assert_eq!(record["method"], "FPFH [graph]");
    let out = apr()
        .arg("register")
        .arg(scans.join("000010.bin"))
        .arg(scans.join("000014.bin"))
        .args(["--voxel", "0.5", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(&text(&out.stdout)).unwrap();
    for r in 0..3 {
        for c in 0..4 {
            let (a, b) = (
                record["estimate"][r][c].as_f64().unwrap(),
                v["target_from_source"][r][c].as_f64().unwrap(),
            );
            assert!((a - b).abs() < 1e-9, "[{r}][{c}]: eval {a} vs register {b}");
        }
    }
    assert_eq!(v["graph"]["inliers"], record["num_inliers"]);
}

/// Predator+APR(a) through the commands a user types: `apr train` on a tiny three-layer
/// KPFCNN (one pair per step; the neighbour limits calibrated before the first step), `apr
/// eval --run` (its rows described pair by pair, points drawn by score), `apr register
/// --weights` on two scans.
#[test]
fn predator_trains_evaluates_and_registers_through_the_cli() {
    let data = dataset().join("data");
    let dir = tempfile::tempdir().unwrap();
    let runs = dir.path().join("runs");
    let text_cfg = std::fs::read_to_string(config(dir.path(), "p", &data)).unwrap();
    let text_cfg = text_cfg
        .replace("method = \"fcgf\"", "method = \"predator_apr\"")
        .replace("batch_size = 2", "batch_size = 1")
        .replace("max_pairs_per_epoch = 8", "max_pairs_per_epoch = 2")
        .replace("num_epochs = 2", "num_epochs = 1")
        + "[model.predator]\nfirst_channels = 16\nfinal_channels = 16\nnum_layers = 3\n\
           gnn_channels = 16\n[decoder.asymmetric]\nhidden_channels = [16]\n\
           [predator.calibration]\nmin_samples = 200\nmax_pairs = 4\n";
    let cfg = dir.path().join("p.toml");
    std::fs::write(&cfg, text_cfg).unwrap();
    let out = train(&cfg, &runs).output().unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    // The console names the recall that switches the matchability loss.
    assert!(
        text(&out.stderr).contains("circle recall"),
        "{}",
        text(&out.stderr)
    );
    let encoder = runs.join("p/checkpoints/encoder.safetensors");
    let ck = apr_model::Checkpoint::read(&encoder).unwrap();
    assert_eq!(ck.neighbor_limits().map(<[usize]>::len), Some(3));

    let list = dir.path().join("pairs.csv");
    std::fs::write(&list, "sequence,t0,t1\n01,10,14\n01,30,33\n").unwrap();
    let eval_out = dir.path().join("eval");
    let out = eval(&list, &data, &eval_out)
        .arg("--run")
        .arg(runs.join("p"))
        .args(["--no-fpfh", "--ransac-iterations", "20000"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    let records = std::fs::read_to_string(eval_out.join("results.csv")).unwrap();
    assert_eq!(records.lines().count(), 3, "{records}");
    assert!(
        records.lines().skip(1).all(|l| l.starts_with("p,")),
        "{records}"
    );
    // Described as pairs: both frames of each pair, nothing failed before registration.
    assert!(!records.contains("features_failed"), "{records}");
    assert!(!records.contains("load_failed"), "{records}");
    // Predator's tester's RANSAC, whatever the shared budget (`--ransac-iterations 20000`).
    let md = std::fs::read_to_string(eval_out.join("report.md")).unwrap();
    assert!(
        md.contains("Predator's RANSAC") && md.contains("stop after 1000 validated hypotheses"),
        "{md}"
    );

    let scans = data.join("sequences/01/velodyne");
    let out = apr()
        .arg("register")
        .arg(scans.join("000010.bin"))
        .arg(scans.join("000014.bin"))
        .arg("--weights")
        .arg(&encoder)
        .arg("--json")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(&text(&out.stdout)).unwrap();
    assert!(v["target_from_source"].is_array(), "{v}");
}
