//! End-to-end tests of `apr sweep` (what `cargo xtask sweep` runs): a tiny two-point sweep
//! with a trained baseline, FPFH and an evaluation axis, stopped by a signal mid-training,
//! resumed, finished, and run again (nothing is retrained or re-evaluated); `--dry-run`,
//! `--only`, and specs refused before anything trains.
//! The data are two small simulated sequences written by `apr synth` into a temporary folder.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn apr() -> Command {
    Command::new(env!("CARGO_BIN_EXE_apr"))
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Two simulated sequences (60 frames, 16 beams, 25 m).
fn dataset(dir: &Path) -> PathBuf {
    let sim = dir.join("sim.toml");
    std::fs::write(
        &sim,
        "[sensor]\nnum_columns = 400\nmax_range = 25.0\n[[sensor.beam_blocks]]\n\
         num_beams = 16\nupper_deg = 2.0\nlower_deg = -24.8\n[world]\nnum_blocks = [2, 2]\n",
    )
    .unwrap();
    let data = dir.join("data");
    let out = apr()
        .args(["synth", "--sequences", "2", "--frames", "60", "--seed", "3"])
        .arg("--out")
        .arg(&data)
        .arg("--config")
        .arg(&sim)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    // The pairs of the evaluation (APR's rule with a short window, for 60-frame drives).
    let out = apr()
        .arg("distill")
        .arg("--dataset")
        .arg(&data)
        .args([
            "--range",
            "2,6",
            "--sequences",
            "01",
            "--psi",
            "1",
            "--alpha",
            "3",
        ])
        .args(["--start", "0", "--out"])
        .arg(dir.join("pairs.csv"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    data
}

/// A tiny FCGF base config (4 steps of 2 pairs, a checkpoint after every step) and a spec
/// sweeping its learning rate, with a baseline of another momentum, FPFH, and the source
/// thinning as an evaluation axis.
fn spec(dir: &Path, data: &Path, extra: &str) -> PathBuf {
    let base = dir.join("base.toml");
    std::fs::write(
        &base,
        format!(
            r#"name = "tiny"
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
num_epochs = 1
[evaluation]
hit_threshold = 1.0
max_pairs = 2
"#,
            root = data.display()
        ),
    )
    .unwrap();
    let spec = dir.join("sweep.toml");
    std::fs::write(
        &spec,
        format!(
            r#"name = "tiny-sweep"
description = "A test sweep."
base = "{base}"
{extra}
[[axes]]
key = "optimiser.learning_rate"
label = "lr"
values = [0.05, 0.1]
[[axes]]
key = "eval.downsample_source"
label = "ratio"
values = [0.5, 1.0]
[[baselines]]
name = "FCGF-m0.5"
set = {{ optimiser = {{ momentum = 0.5 }} }}
[eval]
method = "FCGF"
pairs = "{pairs}"
max_pairs = 2
ransac_iterations = 2000
fpfh = true
"#,
            base = base.display(),
            pairs = dir.join("pairs.csv").display()
        ),
    )
    .unwrap();
    spec
}

fn sweep(spec: &Path, runs: &Path) -> Command {
    let mut c = apr();
    c.arg("sweep").arg(spec).arg("--sweeps-dir").arg(runs);
    c
}

fn steps(metrics: &Path) -> usize {
    std::fs::read_to_string(metrics)
        .map(|t| t.lines().filter(|l| l.contains(r#""type":"step""#)).count())
        .unwrap_or(0)
}

#[test]
fn a_stopped_sweep_resumes_and_a_finished_one_is_not_rerun() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let spec = spec(dir.path(), &data, "mode = \"grid\"");
    let runs = dir.path().join("sweeps");
    let root = runs.join("tiny-sweep");

    // Dry run: the points in training order, nothing written.
    let out = sweep(&spec, &runs).arg("--dry-run").output().unwrap();
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    let order: Vec<&str> = err
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .filter(|w| w.starts_with("lr-") || w.starts_with("ref-"))
        .collect();
    assert_eq!(order, ["lr-0.05", "ref-fcgf-m0.5", "lr-0.1"], "{err}");
    assert!(err.contains("4 steps left"), "{err}");
    assert!(!root.exists());

    // Stopped by SIGTERM once the first point has trained a step: the child finishes its step,
    // checkpoints, and the sweep exits with 130 and the command that continues.
    let mut child = sweep(&spec, &runs)
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let metrics = root.join("lr-0.05/metrics.jsonl");
    let start = Instant::now();
    while steps(&metrics) < 1 {
        assert!(child.try_wait().unwrap().is_none(), "the sweep ended early");
        assert!(start.elapsed() < Duration::from_secs(180), "no progress");
        std::thread::sleep(Duration::from_millis(20));
    }
    let ok = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
    let out = child.wait_with_output().unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert!(err.contains("continue with `cargo xtask sweep"), "{err}");
    let done_then = steps(&metrics);
    assert!(done_then < 4, "stopped after {done_then} of 4 steps: {err}");
    assert!(!root.join("sweep.lock").exists(), "the lock is released");

    // The stopped point's ETA is at its own pace (it has timed steps), the others' at the
    // sweep's mean.
    let out = sweep(&spec, &runs).arg("--dry-run").output().unwrap();
    let err = text(&out.stderr);
    let line = err.lines().find(|l| l.contains("lr-0.05")).unwrap();
    assert!(
        line.contains(&format!("{} steps left", 4 - done_then)) && line.contains("s per step"),
        "{err}"
    );

    // Resumed: the point continues from its checkpoint, every run and evaluation is done.
    let out = sweep(&spec, &runs).output().unwrap();
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains(&format!("resuming at step {done_then}")),
        "{err}"
    );
    for run in ["lr-0.05", "lr-0.1", "ref-fcgf-m0.5"] {
        assert_eq!(
            steps(&root.join(run).join("metrics.jsonl")),
            4,
            "{run}: {err}"
        );
        for ev in ["eval_ratio-0.5", "eval_ratio-1.0"] {
            assert!(
                root.join(run).join(ev).join("report.json").is_file(),
                "{run}/{ev}"
            );
        }
    }
    assert!(root.join("fpfh/eval_ratio-0.5/report.json").is_file());
    // The thinned evaluation saw fewer source voxels than the whole one.
    let voxels = |ev: &str| -> u64 {
        let r: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(root.join("lr-0.1").join(ev).join("report.json")).unwrap(),
        )
        .unwrap();
        r["records"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|x| x["num_source_voxels"].as_u64())
            .sum()
    };
    assert!(voxels("eval_ratio-0.5") < voxels("eval_ratio-1.0"));
    let md = std::fs::read_to_string(root.join("report.md")).unwrap();
    assert!(md.contains("| lr = 0.05, ratio = 0.5 |"), "{md}");
    assert!(md.contains("| FCGF-m0.5 (ratio = 1.0) |"), "{md}");
    assert!(md.contains("| FPFH (ratio = 0.5) |"), "{md}");
    assert!(!md.contains("not run"), "{md}");
    // Each evaluation's own command, the axis value in it.
    assert!(
        md.contains("- `eval_ratio-0.5`: `apr eval") && md.contains("--downsample-source 0.5"),
        "{md}"
    );
    assert!(md.contains("- `eval_ratio-1.0`: `apr eval"), "{md}");
    let csv = std::fs::read_to_string(root.join("results.csv")).unwrap();
    // 3 models and FPFH, 2 evaluations, RANSAC only.
    assert_eq!(csv.lines().count(), 1 + 4 * 2, "{csv}");
    for png in ["rr.png", "rre.png", "rte.png"] {
        let bytes = std::fs::read(root.join(png)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{png}");
    }
    assert!(root.join("configs/lr-0.1.toml").is_file());

    // Run again, on another thread count: nothing trains or evaluates (the thread count
    // changes the speed, not the result), the report is the same.
    let before = std::fs::read_to_string(root.join("lr-0.1/eval_ratio-1.0/report.json")).unwrap();
    let out = sweep(&spec, &runs)
        .args(["--threads", "1"])
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(!err.contains("] training `"), "nothing retrained: {err}");
    assert!(!err.contains("[eval "), "nothing re-evaluated: {err}");
    let after = std::fs::read_to_string(root.join("lr-0.1/eval_ratio-1.0/report.json")).unwrap();
    assert_eq!(before, after);
    assert_eq!(std::fs::read_to_string(root.join("report.md")).unwrap(), md);

    // --only: one point (and the baselines it needs), here all done already.
    let out = sweep(&spec, &runs)
        .args(["--only", "lr=0.1", "--dry-run"])
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("(2 selected)"), "{err}");
    assert!(!err.contains("lr-0.05"), "{err}");

    // Other evaluation options (the spec edited): the evaluations run again, afresh, and
    // nothing retrains.
    std::fs::write(
        &spec,
        std::fs::read_to_string(&spec)
            .unwrap()
            .replace("ransac_iterations = 2000", "ransac_iterations = 1000"),
    )
    .unwrap();
    let out = sweep(&spec, &runs).output().unwrap();
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("[eval 8/8]") && !err.contains("resuming"),
        "{err}"
    );
    assert!(!err.contains("] training `"), "{err}");

    // A second spec with the same base point reuses the trained run instead of training it.
    let other = dir.path().join("other.toml");
    std::fs::write(
        &other,
        std::fs::read_to_string(&spec)
            .unwrap()
            .replace("name = \"tiny-sweep\"", "name = \"other\"")
            .replace("values = [0.05, 0.1]", "values = [0.1]"),
    )
    .unwrap();
    let out = sweep(&other, &runs).arg("--dry-run").output().unwrap();
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("trained as"), "{err}");
    assert!(err.contains("training left: 0 steps"), "{err}");

    // The base config edited under finished points: refused, nothing retrained or mixed.
    let base = dir.path().join("base.toml");
    std::fs::write(
        &base,
        std::fs::read_to_string(&base)
            .unwrap()
            .replace("seed = 5", "seed = 6"),
    )
    .unwrap();
    let out = sweep(&spec, &runs).output().unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("holds a run of another config"), "{err}");
}

#[test]
fn specs_that_cannot_run_are_refused_before_anything_trains() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("absent");
    let runs = dir.path().join("sweeps");
    for (extra, needle) in [
        ("mode = \"zip\"\nbogus = 1", "bogus"),
        ("[set.data]\nvoxel_sise = 0.3", "voxel_sise"),
        ("mode = \"sideways\"", "sideways"),
    ] {
        let spec = spec(dir.path(), &data, extra);
        let out = sweep(&spec, &runs).output().unwrap();
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{extra}: {err}");
        assert!(err.contains(needle), "{extra}: {err}");
        assert!(!runs.exists(), "{extra}: nothing written");
    }
    let out = sweep(&spec(dir.path(), &data, ""), &runs)
        .args(["--only", "momentum=1"])
        .output()
        .unwrap();
    assert!(text(&out.stderr).contains("no axis `momentum`"));
    // A folder another live process holds (here: this test's pid in the lock).
    let held = runs.join("tiny-sweep");
    std::fs::create_dir_all(&held).unwrap();
    std::fs::write(
        held.join("sweep.lock"),
        format!("{{\"pid\": {}, \"child\": null}}", std::process::id()),
    )
    .unwrap();
    let out = sweep(&spec(dir.path(), &data, ""), &runs).output().unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("is still running"), "{err}");
    assert!(
        held.join("sweep.lock").exists(),
        "another's lock is left alone"
    );
}
