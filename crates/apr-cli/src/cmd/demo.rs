//! `apr demo`: the whole method on a fresh machine, no dataset needed.
//!
//! ```text
//! apr demo                 # a few minutes on 2 cores (release build)
//! apr demo --quick         # one pair per distance bin (the end-to-end test runs this)
//! apr demo --random-init   # also the untrained encoder, the floor the trained ones must beat
//! ```
//!
//! 1. Plans synthetic sequence 05 of world seed 0 (`apr_sim::sequence_seed(0, 5)`, 300 frames,
//!    HDL-64E): exactly the sequence `apr synth --out data/synth --sequences 7 --frames 300
//!    --seed 0` writes as `05`, which the shipped models never saw (they train on 00–03 and
//!    validate on 04; 05–06 are the test split).
//! 2. Distils pairs from its poses with APR's rule (ψ = 3, α = 10 m, neighbourhoods required,
//!    start at frame 0, next t0 five frames on, distance seed 0: the `data.pairs` of
//!    `configs/fcgf-synth.toml`) for each distance bin [5, 10], [10, 20], [20, 30], [30, 40],
//!    [40, 50] m and keeps `--pairs-per-bin` of each (default 5, `--quick` 1): the list is cut
//!    into that many stretches of the drive and each gives its pair closest to the bin's
//!    middle distance.
//! 3. Simulates only the frames those pairs use and writes them in the KITTI layout under
//!    `OUT/data` (byte-identical to the full sequence's scans), and the list as
//!    `OUT/pairs.csv`.
//! 4. Evaluates FPFH, FCGF (`models/fcgf-synth.safetensors`), FCGF+APR(a)
//!    (`models/fcgf-apr-a-synth.safetensors`) and FCGF+APR(s)
//!    (`models/fcgf-apr-s-synth.safetensors`) exactly as `apr eval --estimator ransac,graph`
//!    does: each with the reference's RANSAC, budget 4 000 000 hypotheses (`--quick`:
//!    1 000 000; `--ransac-iterations` sets another), and with the correspondence-graph
//!    estimator on the same matches (rows `NAME [graph]`); writes `OUT/report.md`, `OUT/results.csv`, `OUT/report.json`,
//!    `OUT/rr_vs_distance.png` and `OUT/bev/`. Most hypotheses fail the EdgeLength checker
//!    before any fit, so the budget costs about 1.5 s per pair on 2 cores (release build).
//! 5. Prints Table 3 (RR per distance bin, normal criterion) and Table 1.
//!
//! **Stopping and resuming.** The first Ctrl-C lets the pair in progress finish and writes
//! every output for the pairs done, marked partial. `apr demo --resume` (same options, same
//! `--out`) keeps the frames already simulated and the pairs already evaluated
//! (`OUT/records.jsonl`, as `apr eval --resume`) and ends with the report of an uninterrupted
//! demo; it refuses a folder whose settings differ.
//!
//! The models are encoder checkpoints written by `apr train` from `configs/fcgf-synth.toml`,
//! `configs/fcgf-apr-a-synth.toml` and `configs/fcgf-apr-s-synth.toml`. They are looked up, in
//! this order: `--models DIR` when given (and only there); the folder named by the environment
//! variable `APR_MODELS`; `models/` in the working directory; the `models/` folder of the
//! workspace this binary was built from (its path is compiled in), so that an installed `apr`
//! (`cargo install --path crates/apr-cli`) runs its main job from any directory.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use apr_data::{
    AprPairConfig, Dataset, DistilledPair, Pair, PairList, PoseSource, SequenceOptions, StartFrame,
    Step, distill_apr,
};
use apr_model::eval::{EvalConfig, EvalMethod, EvalReport, NamedCriterion};
use apr_sim::{SimConfig, Simulation, sequence_seed};
use indicatif::{ProgressBar, ProgressStyle};

use super::eval::{load_encoder, set_threads};
use super::output::{DatasetSource, Progress, print_tables, write_outputs};

/// Frames of the demo's sequence: as the training data (`apr synth --frames 300`).
pub const FRAMES: usize = 300;
/// The shipped encoders, relative to `--models`: (method name, file, config that trained it).
pub const MODELS: [(&str, &str, &str); 3] = [
    ("FCGF", "fcgf-synth.safetensors", "configs/fcgf-synth.toml"),
    (
        "FCGF+APR(a)",
        "fcgf-apr-a-synth.safetensors",
        "configs/fcgf-apr-a-synth.toml",
    ),
    (
        "FCGF+APR(s)",
        "fcgf-apr-s-synth.safetensors",
        "configs/fcgf-apr-s-synth.toml",
    ),
];
/// The global estimators, each a row per method: the reference's RANSAC and the
/// correspondence graph on the same matches.
pub const ESTIMATORS: [apr_register::EstimatorKind; 2] = [
    apr_register::EstimatorKind::Ransac,
    apr_register::EstimatorKind::Graph,
];
/// The distance bins \[m\].
pub const BINS: [[f64; 2]; 5] = [
    [5.0, 10.0],
    [10.0, 20.0],
    [20.0, 30.0],
    [30.0, 40.0],
    [40.0, 50.0],
];

/// Arguments of `apr demo`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output folder (created; earlier demo files in it are overwritten).
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// One pair per distance bin and a RANSAC budget of 1 000 000 (about a minute).
    #[arg(long)]
    pub quick: bool,
    /// Folder holding the shipped encoder checkpoints (default: `$APR_MODELS`, else `models/`
    /// here, else the `models/` of the workspace `apr` was built from).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Also evaluate the seeded, untrained encoder of the FCGF config (`FCGF untrained`).
    #[arg(long)]
    pub random_init: bool,
    /// Pairs per distance bin (default 5; `--quick` 1).
    #[arg(long)]
    pub pairs_per_bin: Option<usize>,
    /// RANSAC iteration budget in hypotheses (default: the reference's 4 000 000; `--quick`
    /// 1 000 000).
    #[arg(long)]
    pub ransac_iterations: Option<usize>,
    /// World seed; with the default 0 and `--sequence 5` the sequence is the training data's
    /// held-out test sequence 05.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Sequence index (its world seed is derived from `--seed` and the index, as `apr synth`
    /// derives it for the sequence of that index).
    #[arg(long, default_value_t = 5)]
    pub sequence: usize,
    /// Worker threads (default: rayon's default).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Continue the demo that `--out` holds (stopped or killed): its simulated frames and
    /// evaluated pairs are kept. The other options must be the same.
    #[arg(long)]
    pub resume: bool,
}

/// `count` pairs evenly spread over the drive, each representative of its bin: the list (in
/// t0 order) is cut into `count` equal stretches and each gives the pair whose distance is
/// closest to the bin's middle (ties: the earlier pair).
fn pick(pairs: &[DistilledPair], count: usize, bin: [f64; 2]) -> Vec<DistilledPair> {
    let mid = 0.5 * (bin[0] + bin[1]);
    let n = pairs.len();
    let count = count.min(n);
    (0..count)
        .filter_map(|k| {
            let stretch = &pairs[k * n / count..(k + 1) * n / count];
            stretch
                .iter()
                .min_by(|a, b| {
                    (a.distance - mid)
                        .abs()
                        .total_cmp(&(b.distance - mid).abs())
                })
                .copied()
        })
        .collect()
}

/// The demo's pair rule for one bin: `configs/*-synth.toml`'s `data.pairs` with its range.
fn pair_rule(bin: [f64; 2]) -> AprPairConfig {
    AprPairConfig {
        min_distance: bin[0],
        max_distance: bin[1],
        start: StartFrame::Position(0),
        step: Step::Fixed(5),
        seed: 0,
        ..AprPairConfig::default()
    }
}

fn check_models(dir: &Path) -> anyhow::Result<Vec<(String, PathBuf)>> {
    MODELS
        .iter()
        .map(|(name, file, config)| {
            let p = dir.join(file);
            anyhow::ensure!(
                p.is_file(),
                "{} is missing: `apr demo` evaluates the encoders shipped in the repository \
                 (written by `apr train --config {config}`, then copied from \
                 runs/<name>/checkpoints/encoder.safetensors); pass --models DIR or set \
                 APR_MODELS to the folder that holds them",
                p.display()
            );
            Ok((name.to_string(), p))
        })
        .collect()
}

/// The folders searched for the shipped models when `--models` is not given, in order (module
/// docs), each with where it came from.
fn model_folders() -> Vec<(PathBuf, &'static str)> {
    let mut v = Vec::new();
    if let Some(dir) = std::env::var_os("APR_MODELS") {
        v.push((PathBuf::from(dir), "$APR_MODELS"));
    }
    v.push((PathBuf::from("models"), "the working directory"));
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    v.push((built, "the workspace apr was built from"));
    v
}

/// The shipped models: from `given` only when set, else from the first folder of
/// [`model_folders`] that holds all of them.
fn find_models(given: Option<&Path>) -> anyhow::Result<Vec<(String, PathBuf)>> {
    if let Some(dir) = given {
        return check_models(dir);
    }
    let folders = model_folders();
    for (dir, _) in &folders {
        if let Ok(m) = check_models(dir) {
            return Ok(m);
        }
    }
    let (first, _) = &folders[0];
    check_models(first).with_context(|| {
        format!(
            "no folder holds the shipped models; searched {}",
            folders
                .iter()
                .map(|(d, why)| format!("{} ({why})", d.display()))
                .collect::<Vec<_>>()
                .join(", ")
        )
    })
}

/// Runs `apr demo`.
pub fn run(args: Args) -> anyhow::Result<()> {
    set_threads(args.threads)?;
    let started = Instant::now();
    let models = find_models(args.models.as_deref())?;
    let mut methods = vec![EvalMethod::fpfh()];
    let mut fcgf_config = None;
    for (name, path) in &models {
        let enc = load_encoder(path)?;
        fcgf_config.get_or_insert_with(|| enc.config().clone());
        methods.push(EvalMethod::encoder(name.clone(), enc));
    }
    if let (true, Some(config)) = (args.random_init, &fcgf_config) {
        let untrained = apr_model::Encoder::random(config)?;
        methods.push(EvalMethod::encoder("FCGF untrained", untrained));
    }
    let per_bin = args
        .pairs_per_bin
        .unwrap_or(if args.quick { 1 } else { 5 })
        .max(1);
    let iterations =
        args.ransac_iterations
            .unwrap_or(if args.quick { 1_000_000 } else { 4_000_000 });

    // 1–2: plan the drive, distil the pairs from its poses.
    let seq_seed = sequence_seed(args.seed, args.sequence);
    let sim = Simulation::new(&SimConfig::hdl64e(), seq_seed, FRAMES)
        .with_context(|| format!("planning sequence {} of seed {}", args.sequence, args.seed))?;
    let centres: Vec<[f64; 3]> = sim
        .lidar_poses()
        .iter()
        .map(|p| {
            let t = p.translation.vector;
            [t.x, t.y, t.z]
        })
        .collect();
    let folder = format!("{:02}", args.sequence);
    let list_name = args.sequence.to_string();
    let mut pairs = Vec::new();
    let mut per_bin_found = Vec::new();
    for bin in BINS {
        let all = distill_apr(&centres, &pair_rule(bin))?;
        per_bin_found.push(all.len());
        for d in pick(&all, per_bin, bin) {
            pairs.push(Pair {
                sequence: list_name.clone(),
                t0: d.t0 as u64,
                t1: d.t1 as u64,
            });
        }
    }
    anyhow::ensure!(
        !pairs.is_empty(),
        "the drive of sequence {} (seed {}) gave no pair in any bin",
        args.sequence,
        args.seed
    );
    let mut frames: Vec<usize> = pairs
        .iter()
        .flat_map(|p| [p.t0 as usize, p.t1 as usize])
        .collect();
    frames.sort_unstable();
    frames.dedup();
    println!(
        "apr demo: synthetic sequence {folder} of world seed {} (sequence seed {seq_seed}, {FRAMES} \
         frames, HDL-64E; the held-out test sequence of `apr synth --seed 0`), {} pairs in {} \
         distance bins ({} per bin of {:?} distilled), {} frames to simulate, {} methods, RANSAC \
         budget {iterations} hypotheses",
        args.seed,
        pairs.len(),
        BINS.len(),
        per_bin,
        per_bin_found,
        frames.len(),
        methods.len()
    );

    // 3: simulate the frames the pairs use (on --resume, those not yet written: a scan's
    // label file is written, atomically, after its points).
    let data = args.out.join("data");
    let labels = data.join("sequences").join(&folder).join("labels");
    let frames: Vec<usize> = if args.resume {
        let missing: Vec<usize> = frames
            .iter()
            .copied()
            .filter(|f| !labels.join(format!("{f:06}.label")).is_file())
            .collect();
        println!(
            "resuming: {} of the {} frames are simulated already",
            frames.len() - missing.len(),
            frames.len()
        );
        missing
    } else {
        frames
    };
    let bar = ProgressBar::new(frames.len() as u64).with_style(
        ProgressStyle::with_template(
            "simulate [{bar:30}] {pos}/{len} frames {elapsed_precise} ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let t = Instant::now();
    let summary = apr_sim::output::write_kitti_frames(&data, args.sequence, &sim, &frames, |i| {
        bar.inc(1);
        if bar.is_hidden()
            && (bar.position().is_multiple_of(10) || bar.position() == frames.len() as u64)
        {
            eprintln!(
                "simulated {}/{} frames (frame {i})",
                bar.position(),
                frames.len()
            );
        }
    })
    .with_context(|| format!("writing frames under {}", data.display()))?;
    bar.finish_and_clear();
    println!(
        "simulated {} frames ({:.0} points each) into {} in {:.0} s",
        summary.num_frames,
        summary.num_points as f64 / summary.num_frames.max(1) as f64,
        summary.dir.display(),
        t.elapsed().as_secs_f64()
    );
    let mut comments = vec![
        "apr pair list".to_string(),
        format!(
            "dataset: {} (apr demo: sequence {folder} of `apr synth --seed {} --frames {FRAMES}`)",
            data.display(),
            args.seed
        ),
        format!("sequences: {folder}"),
    ];
    for bin in BINS {
        comments.push(format!(
            "rule: {} (at most {per_bin} pairs: per stretch of the drive, the closest to the \
             bin's middle)",
            pair_rule(bin).describe()
        ));
    }
    let list = PairList::new(comments, pairs);
    let settings = serde_json::json!({
            "job": "demo",
            "seed": args.seed,
            "sequence": args.sequence,
            "pairs": list.pairs.iter().map(|p| format!("{},{},{}", p.sequence, p.t0, p.t1)).collect::<Vec<_>>(),
            "methods": methods.iter().map(|m| m.name.clone()).collect::<Vec<_>>(),
            "models": models.iter().map(|(n, p)| format!("{n}={}", p.display())).collect::<Vec<_>>(),
            "ransac_iterations": iterations,
            "estimators": ESTIMATORS.iter().map(|k| k.name()).collect::<Vec<_>>(),
    });
    let log_path = args.out.join(super::output::RECORDS_LOG);
    let done = if args.resume && log_path.is_file() {
        super::output::read_log(&log_path, &settings)?
    } else {
        // A report of an earlier demo must not sit beside this one's pairs if this one stops.
        super::output::remove_outputs(&args.out)?;
        Default::default()
    };
    let mut log = super::output::RecordLog::open(&log_path, &settings, &done)?;
    let pairs_csv = args.out.join("pairs.csv");
    list.write(&pairs_csv)
        .with_context(|| format!("writing {}", pairs_csv.display()))?;

    // 4: evaluate.
    let dataset = Dataset::kitti(
        &data,
        SequenceOptions {
            pose_source: PoseSource::SemanticKitti,
            frame_cache_capacity: 4,
        },
    );
    let mut cfg = EvalConfig::default();
    cfg.ransac.max_iterations = iterations;
    cfg.estimators = ESTIMATORS.to_vec();
    cfg.bins = BINS.to_vec();
    cfg.bin_criterion = NamedCriterion::Normal;
    let t = Instant::now();
    let mut source = DatasetSource::new(&dataset);
    crate::stop::install("after this pair")?;
    if !done.is_empty() {
        println!(
            "resuming: {} of the {} pairs are in {}",
            done.len(),
            list.pairs.len(),
            log_path.display()
        );
    }
    let mut progress = Progress::new("evaluate");
    let report = {
        let mut observer = super::output::Logged {
            progress: &mut progress,
            log: &mut log,
            reused: done.len(),
        };
        apr_model::eval::evaluate_from(
            &methods,
            &list.pairs,
            &mut source,
            &cfg,
            &mut observer,
            &done,
        )
    };
    progress.finish();
    let report: EvalReport = report?;
    if let Some(e) = log.error.take() {
        return Err(e);
    }
    let eval_s = t.elapsed().as_secs_f64();
    let model_args: Vec<String> = models
        .iter()
        .map(|(n, p)| format!("--weights \"{n}={}\"", p.display()))
        .collect();
    let reproduce = format!(
        "apr eval {} --pairs {} --dataset {} --ransac-iterations {iterations} --estimator \
         ransac,graph{} --out {}",
        model_args.join(" "),
        pairs_csv.display(),
        data.display(),
        if args.random_init {
            " --random-init"
        } else {
            ""
        },
        args.out.join("eval").display()
    );
    let preamble = vec![
        format!(
            "Data: synthetic sequence {folder} of world seed {} ({FRAMES} frames, HDL-64E), \
             simulated by `apr demo` into `{}`; pairs in `{}`",
            args.seed,
            data.display(),
            pairs_csv.display()
        ),
        format!(
            "Models: {}",
            models
                .iter()
                .map(|(n, p)| format!("{n} = `{}`", p.display()))
                .collect::<Vec<_>>()
                .join(", ")
        ),
        format!("The same evaluation by hand: `{reproduce}`"),
    ];
    let written = write_outputs(&report, &args.out, &mut source, "apr demo", &preamble)?;

    // 5: tell.
    print_tables(&report);
    println!(
        "\nevaluated in {eval_s:.0} s, {:.0} s in all. Written under {}:\n  \
         {}  (Table 1, Table 3, failures, time per stage)\n  {}  (one row per pair and method)\n  {}\n  {}  \
         (RR against distance)\n  {}  ({} bird's-eye views: best and worst pair per method)\n  \
         {}  (the simulated frames)\n  {}",
        started.elapsed().as_secs_f64(),
        args.out.display(),
        written.report_md.display(),
        written.results_csv.display(),
        written.report_json.display(),
        written.chart_png.display(),
        args.out.join("bev").display(),
        written.bev.len(),
        data.display(),
        pairs_csv.display()
    );
    if report.is_partial() {
        return Err(crate::stop::Stopped(format!(
            "stopped after {} of the {} pairs (the tables above and report.md, marked partial, \
             cover those); continue with `apr demo --resume` and the same options",
            report.num_pairs_done(),
            report.num_pairs_listed
        ))
        .into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn picks_spread_over_the_drive_closest_to_the_bin_middle() {
        let d = |t0: usize, distance: f64| DistilledPair {
            t0,
            t1: t0 + 10,
            target_distance: distance,
            distance,
        };
        let pairs = [
            d(0, 6.0),
            d(5, 7.4),
            d(10, 9.9),
            d(15, 7.6),
            d(20, 5.1),
            d(25, 8.0),
        ];
        let t0s = |v: Vec<DistilledPair>| v.iter().map(|p| p.t0).collect::<Vec<_>>();
        assert_eq!(t0s(pick(&pairs, 1, [5.0, 10.0])), vec![5]);
        assert_eq!(t0s(pick(&pairs, 2, [5.0, 10.0])), vec![5, 15]);
        assert_eq!(t0s(pick(&pairs, 3, [5.0, 10.0])), vec![5, 15, 25]);
        assert_eq!(pick(&pairs, 9, [5.0, 10.0]).len(), 6);
        assert!(pick(&[], 2, [5.0, 10.0]).is_empty());
    }

    #[test]
    fn a_missing_model_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let e = check_models(dir.path()).unwrap_err().to_string();
        assert!(e.contains("fcgf-synth.safetensors is missing"), "{e}");
        assert!(e.contains("configs/fcgf-synth.toml"), "{e}");
    }
}
