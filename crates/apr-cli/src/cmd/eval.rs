//! `apr eval`: registration recall of trained encoders on a pair list, against FPFH.
//!
//! ```text
//! apr eval --run runs/fcgf-synth --dataset data/synth --sequences 05,06 --range 5,50
//! apr eval --weights FCGF=models/fcgf-synth.safetensors \
//!          --weights "FCGF+APR(a)=models/fcgf-apr-a-synth.safetensors" \
//!          --pairs pairs.csv --dataset data/synth --out runs/eval-synth
//! apr eval --weights ck.safetensors --config configs/fcgf-kitti.toml --pairs datasets/lokitti_50.csv
//! ```
//!
//! Methods: FPFH (always, unless `--no-fpfh`), every `--run` (its
//! `checkpoints/encoder.safetensors`, or `last.safetensors` while training runs; named by the
//! run's config) and every `--weights [NAME=]CHECKPOINT` (named NAME or the file stem);
//! `--random-init` adds each learned method's seeded initial weights (`NAME untrained`).
//!
//! Pairs: `--pairs LIST` (a CSV of `apr distill`), or `--range d1,d2` distilled with APR's rule
//! over `--sequences` (default: the test split) with `--start` / `--stride` as `apr distill`.
//! The dataset is `--dataset ROOT`, or the `data.root` of `--config` or of the first
//! checkpoint's config (also the pose source).
//!
//! Per pair and method: descriptors of every voxel of both frames, nearest neighbours in
//! feature space, RANSAC with the reference settings (0.3 m, n = 4, EdgeLength 0.9,
//! Distance 0.3 m) and `--ransac-iterations` hypotheses (the reference: 4 000 000); Predator
//! checkpoints get Predator's tester (5 000 score-sampled points, 50 000 hypotheses stopping
//! after 1 000 validated ones; `--predator-ransac shared` gives them the budget above);
//! `--sample-points 5000` for `test_fcgf.py`'s sampling mode, `--icp` to refine; RRE, RTE and
//! the loose / normal / strict verdicts. Pairs that fail to load or register are failures in
//! every table, never dropped.
//!
//! Writes into `--out` (default `RUN/eval` with one `--run`, else `runs/eval`):
//! `pairs.csv` (the list evaluated), `results.csv` (one row per pair and method, columns in
//! `apr_model::eval::report::CSV_COLUMNS`), `report.md` (Table 1 and Table 3 of the paper),
//! `report.json` (everything, for scripts), `rr_vs_distance.png` (RR per distance bin, one
//! line per method) and `bev/<method>-{best,worst}.png` (the source under the estimate in
//! orange over the target in blue).
//!
//! **Stopping and resuming.** Each pair's records are appended to `records.jsonl` (after a
//! first line holding the evaluation's settings) and synced as soon as the pair is done. The
//! first Ctrl-C (SIGINT, SIGTERM, SIGHUP) lets the pair in progress finish, writes every output
//! for the pairs done with `report.md` marked **Partial**, prints the command that continues and
//! exits with status 130; a second one quits at once. `--resume` (same options, same `--out`)
//! skips the pairs in `records.jsonl` and ends with the report of an uninterrupted run (every
//! random stream is derived from the pair itself); it refuses a folder whose settings differ.
//! Without `--resume` the outputs of an earlier evaluation in `--out` are removed first, so
//! nothing stale sits beside the new ones.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use apr_data::{
    AprPairConfig, Dataset, Pair, PairList, PairRule, SequenceOptions, Splits, StartFrame, Step,
    distill_dataset,
};
use apr_model::eval::{EvalConfig, EvalMethod, EvalReport, NamedCriterion, PairSource, PairStatus};
use apr_model::{Encoder, ExperimentConfig};
use apr_register::RansacConfig;

use super::output::{
    DatasetSource, Logged, Progress, RECORDS_LOG, RecordLog, print_tables, read_log,
    remove_outputs, slug, write, write_outputs,
};

/// Arguments of `apr eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// A training run (its folder, or its name under `--runs-dir`); repeatable.
    #[arg(long)]
    pub run: Vec<String>,
    /// An encoder checkpoint of `apr train`, optionally named: `NAME=PATH`; repeatable.
    #[arg(long)]
    pub weights: Vec<String>,
    /// An experiment config giving the dataset (`data.root`, `data.pose_source`) when
    /// `--dataset` is absent; its encoder must match the checkpoints'.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Pair list (CSV `sequence,t0,t1`, as `apr distill` writes).
    #[arg(long, conflicts_with = "range")]
    pub pairs: Option<PathBuf>,
    /// Distil pairs for this distance range instead: `d1,d2` in metres.
    #[arg(long, value_parser = parse_range)]
    pub range: Option<(f64, f64)>,
    /// Dataset root (`--root` is the same flag, as in `apr distill` and `apr aggregate`).
    #[arg(long, visible_alias = "root")]
    pub dataset: Option<PathBuf>,
    /// Sequences for `--range`, comma-separated (default: the test split, KITTI 08–10).
    #[arg(long, value_delimiter = ',')]
    pub sequences: Vec<String>,
    /// `--range`: start position (default: the reference's min(5·ψ·α, N/2)).
    #[arg(long)]
    pub start: Option<usize>,
    /// `--range`: continue at t0 + STRIDE after a pair (default: t1 + 1).
    #[arg(long)]
    pub stride: Option<usize>,
    /// Evaluate at most this many pairs, evenly spread over the list.
    #[arg(long)]
    pub max_pairs: Option<usize>,
    /// FPFH's voxel edge in metres, or `auto`: 0.3 m scaled by the square root of 120 000 over
    /// the points of the list's first source scan (an HDL-64E scan has about 120 000),
    /// rounded to 0.05 m and kept within [0.3, 0.6] (`apr_register::fpfh_voxel_for`). Normals,
    /// FPFH radii and FPFH's estimator thresholds follow the voxel (2 v, 5 v; 2 v, 4 v).
    #[arg(long, default_value = "auto", value_parser = parse_voxel)]
    pub fpfh_voxel: VoxelArg,
    /// Leave out the FPFH baseline.
    #[arg(long)]
    pub no_fpfh: bool,
    /// Also evaluate each learned method's seeded, untrained initial weights.
    #[arg(long)]
    pub random_init: bool,
    /// Global estimators, comma-separated, each a row per method: `ransac` (Open3D's, the
    /// reference), `graph` (the correspondence-graph estimator; rows named `NAME [graph]`).
    #[arg(long, value_delimiter = ',', default_value = "ransac",
          value_parser = super::register::parse_estimator)]
    pub estimator: Vec<apr_register::EstimatorKind>,
    /// RANSAC iteration budget in hypotheses (the reference: 4 000 000, never stopping early).
    #[arg(long, default_value_t = 4_000_000)]
    pub ransac_iterations: usize,
    /// RANSAC of Predator checkpoints: `predator` (Predator's tester: 50 000 hypotheses,
    /// stopping after 1 000 validated ones, as the paper's Predator rows) or `shared` (the
    /// learned descriptors' RANSAC, `--ransac-iterations`, for a comparison under one budget).
    #[arg(long, value_enum, default_value_t = PredatorRansacArg::Predator)]
    pub predator_ransac: PredatorRansacArg,
    /// Match this many random voxels per cloud (`test_fcgf.py`: 5000) instead of all.
    #[arg(long)]
    pub sample_points: Option<usize>,
    /// Refine each RANSAC estimate with point-to-plane ICP (0.6 m, 50 iterations).
    #[arg(long)]
    pub icp: bool,
    /// Seed of RANSAC and the sampling (mixed with each pair's identity).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the evaluation that `--out` holds (stopped or killed): the pairs of its
    /// `records.jsonl` are not evaluated again. The other options must be the same.
    #[arg(long)]
    pub resume: bool,
    /// Print the summary as one JSON object on stdout instead of the tables: `pairs`,
    /// `pairs_done`, `partial`, `out` and `methods` (per method the registration recall per
    /// criterion and per distance bin, mean errors, failures and median stage times, as in
    /// `report.json`, which also holds every pair's record).
    #[arg(long)]
    pub json: bool,
    /// Folder of run directories (for `--run NAME`).
    #[arg(long, default_value = "runs")]
    pub runs_dir: PathBuf,
    /// Worker threads (default: rayon's default).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Also write every pair as files (`DIR/NAME/{source.bin, target.bin, gt.txt}` and
    /// `DIR/pairs.txt`), so that other tools (e.g. Open3D's FPFH pipeline) run on exactly
    /// these pairs.
    #[arg(long, value_name = "DIR")]
    pub export_pairs: Option<PathBuf>,
    /// Turn every scan by a random heading about its sensor, uniform over ±180° and seeded by
    /// this value per (sequence, frame), with the ground truth adjusted: the pairs of vehicles
    /// that meet at any heading.
    #[arg(long, value_name = "SEED")]
    pub turn_seed: Option<u64>,
    /// The density study (the paper's Table 5): keep this fraction of every source scan's raw
    /// points, drawn at random (seeded by `--seed` and the frame) before voxelization, so one
    /// cloud of each pair is sparser than the other; the target stays whole. In (0, 1].
    #[arg(long, value_name = "RATIO", value_parser = parse_fraction)]
    pub downsample_source: Option<f64>,
    /// Test-time heading search for the learned encoders: describe each source scan under N
    /// headings (360°/N apart; 12 keeps every heading within 15° of one tried, 24 within
    /// 7.5°), score each (`--heading-probe`), fully register the best `--heading-finalists` and
    /// keep the one with the most RANSAC inliers. FPFH is not searched. docs/RESULTS.md
    /// compares 12 and 24 (24 costs twice the descriptors; neither wins everywhere).
    #[arg(long, value_name = "N")]
    pub heading_search: Option<usize>,
    /// RANSAC hypotheses of each heading's probe (with `--heading-probe ransac`).
    #[arg(long, default_value_t = 100_000, value_name = "N")]
    pub heading_probe_iterations: usize,
    /// Voxels sampled for each heading's probe: from the source (mutual) or from each cloud
    /// (ransac).
    #[arg(long, default_value_t = 3_000, value_name = "N")]
    pub heading_probe_points: usize,
    /// Headings with the best probe scores that get the full registration; the one with the
    /// most RANSAC inliers wins (with `--heading-search`; N is the exhaustive search).
    #[arg(long, default_value_t = 2, value_name = "K")]
    pub heading_finalists: usize,
    /// How each heading is scored before the finalists are chosen (with `--heading-search`).
    #[arg(long, value_enum, default_value_t = HeadingProbeArg::Mutual)]
    pub heading_probe: HeadingProbeArg,
}

/// `--predator-ransac`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PredatorRansacArg {
    /// Predator's KITTI tester (`apr_register::RansacConfig::predator`).
    Predator,
    /// The RANSAC of every other learned method.
    Shared,
}

/// `--heading-probe`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum HeadingProbeArg {
    /// Inliers of a short RANSAC on sampled voxels of both sides.
    Ransac,
    /// Mutual feature-space nearest neighbours between sampled source voxels and the target.
    Mutual,
}

/// A voxel edge given on the command line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum VoxelArg {
    /// Chosen from the scans' density (`apr_register::fpfh_voxel_for`).
    Auto,
    /// Given \[m\].
    Metres(f32),
}

/// A voxel edge in metres or `auto`.
pub(crate) fn parse_voxel(s: &str) -> Result<VoxelArg, String> {
    if s == "auto" {
        return Ok(VoxelArg::Auto);
    }
    match s.parse::<f32>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(VoxelArg::Metres(v)),
        _ => Err(format!(
            "`{s}`: expected `auto` or a positive voxel edge in metres"
        )),
    }
}

/// A fraction in (0, 1].
pub(crate) fn parse_fraction(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v <= 1.0 => Ok(v),
        _ => Err(format!("`{s}`: expected a fraction in (0, 1], e.g. 0.2")),
    }
}

pub(crate) fn parse_range(s: &str) -> Result<(f64, f64), String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [a, b] = parts.as_slice() else {
        return Err(format!("`{s}`: expected d1,d2 (e.g. 5,50)"));
    };
    let a: f64 = a.parse().map_err(|_| format!("`{a}` is not a number"))?;
    let b: f64 = b.parse().map_err(|_| format!("`{b}` is not a number"))?;
    if !(a.is_finite() && b.is_finite() && 0.0 <= a && a < b) {
        return Err(format!("`{s}`: need 0 <= d1 < d2"));
    }
    Ok((a, b))
}

/// Sets the global thread pool once.
pub fn set_threads(threads: Option<usize>) -> anyhow::Result<()> {
    if let Some(n) = threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("setting up the thread pool")?;
    }
    Ok(())
}

/// Loads a checkpoint's encoder, naming the file in errors.
pub fn load_encoder(path: &Path) -> anyhow::Result<Encoder> {
    Encoder::load(path).with_context(|| format!("loading encoder weights {}", path.display()))
}

/// Appends `NAME untrained` methods for the learned methods with distinct initialisations
/// (same encoder config and seed give the same weights: one is enough).
pub fn add_untrained(methods: &mut Vec<EvalMethod>) -> anyhow::Result<()> {
    let mut seen: Vec<(String, u64)> = Vec::new();
    let mut extra = Vec::new();
    for m in methods.iter() {
        if let apr_model::eval::MethodKind::Encoder(enc) = &m.kind {
            let c = enc.config();
            let key = (
                format!("{:?} {:?}", c.model.encoder, c.data.max_range),
                c.seed,
            );
            if seen.contains(&key) {
                continue;
            }
            seen.push(key);
            extra.push(EvalMethod::encoder(
                format!("{} untrained", m.name),
                Encoder::random(c)?,
            ));
        }
    }
    methods.extend(extra);
    Ok(())
}

fn open_run(run: &str, runs_dir: &Path) -> anyhow::Result<(String, PathBuf)> {
    let dir = if Path::new(run).is_dir() {
        PathBuf::from(run)
    } else {
        runs_dir.join(run)
    };
    let ck = dir.join("checkpoints");
    let path = ["encoder.safetensors", "last.safetensors"]
        .iter()
        .map(|f| ck.join(f))
        .find(|p| p.is_file())
        .with_context(|| {
            format!(
                "{} holds neither encoder.safetensors nor last.safetensors",
                ck.display()
            )
        })?;
    let name = dir
        .file_name()
        .map_or_else(|| run.to_string(), |n| n.to_string_lossy().to_string());
    Ok((name, path))
}

/// The folder name of `pair` in the peers' layout.
fn peer_pair_name(pair: &Pair) -> String {
    format!("{}_{:06}_{:06}", slug(&pair.sequence), pair.t0, pair.t1)
}

/// Writes `pairs` under `dir` in the layout the peer scripts read (that of `gen_pairs.py`:
/// docs/REFERENCES.md, 'Peer benchmarks'): per pair a folder with the source (`t0`) and target
/// (`t1`) scans as KITTI `.bin` and `gt.txt`, the 4 × 4 `target_from_source`; `pairs.txt` lists the
/// folders. Returns the number written; a pair that fails to load is an error naming it.
pub fn export_pairs(dataset: &Dataset, pairs: &[Pair], dir: &Path) -> anyhow::Result<usize> {
    let mut source = DatasetSource::new(dataset);
    let mut names = String::new();
    for pair in pairs {
        let name = peer_pair_name(pair);
        let folder = dir.join(&name);
        std::fs::create_dir_all(&folder)
            .with_context(|| format!("creating {}", folder.display()))?;
        let what = || format!("pair {} {} -> {}", pair.sequence, pair.t0, pair.t1);
        let gt = source
            .ground_truth(pair)
            .map_err(anyhow::Error::msg)
            .with_context(what)?;
        for (file, frame) in [("source.bin", pair.t0), ("target.bin", pair.t1)] {
            let cloud = source
                .frame(&pair.sequence, frame)
                .map_err(anyhow::Error::msg)
                .with_context(what)?;
            let path = folder.join(file);
            apr_cloud::io::write(&path, &cloud)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        let m = gt.to_homogeneous();
        let mut text = String::new();
        for r in 0..4 {
            let row: Vec<String> = (0..4).map(|c| format!("{:.17e}", m[(r, c)])).collect();
            text.push_str(&row.join(" "));
            text.push('\n');
        }
        write(&folder.join("gt.txt"), text.as_bytes())?;
        names.push_str(&name);
        names.push('\n');
    }
    write(&dir.join("pairs.txt"), names.as_bytes())?;
    Ok(pairs.len())
}

/// Runs `apr eval`.
pub fn run(args: Args) -> anyhow::Result<()> {
    set_threads(args.threads)?;
    let mut methods = Vec::new();
    if !args.no_fpfh {
        methods.push(EvalMethod::fpfh());
    }
    let mut learned: Vec<(String, PathBuf)> = Vec::new();
    for r in &args.run {
        learned.push(open_run(r, &args.runs_dir)?);
    }
    for w in &args.weights {
        let (name, path) = match w.split_once('=') {
            Some((n, p)) if !n.is_empty() => (n.to_string(), PathBuf::from(p)),
            _ => {
                let p = PathBuf::from(w);
                let stem = p
                    .file_stem()
                    .map_or_else(|| w.clone(), |s| s.to_string_lossy().to_string());
                (stem, p)
            }
        };
        learned.push((name, path));
    }
    let config = args.config.as_deref().map(super::read_config).transpose()?;
    let mut first_config: Option<ExperimentConfig> = None;
    for (name, path) in &learned {
        let enc = load_encoder(path)?;
        if let Some(c) = &config
            && (c.model.encoder != enc.config().model.encoder
                || c.data.voxel_size != enc.config().data.voxel_size)
        {
            bail!(
                "{}: its encoder (or data.voxel_size) differs from {}'s; the checkpoint's own \
                 config is what it was trained with",
                path.display(),
                args.config.as_ref().expect("config given").display()
            );
        }
        eprintln!("{name}: {}", path.display());
        first_config.get_or_insert_with(|| enc.config().clone());
        methods.push(EvalMethod::encoder(name.clone(), enc));
    }
    if args.random_init {
        add_untrained(&mut methods)?;
    }
    anyhow::ensure!(
        !methods.is_empty(),
        "nothing to evaluate: give --run or --weights (or drop --no-fpfh)"
    );
    let data_config = config.as_ref().or(first_config.as_ref());
    let root = match (&args.dataset, data_config) {
        (Some(r), _) => r.clone(),
        (None, Some(c)) => c.data.root.clone(),
        (None, None) => bail!("give --dataset ROOT (no config names one)"),
    };
    let options = SequenceOptions {
        pose_source: data_config.map_or(SequenceOptions::default().pose_source, |c| {
            c.data.pose_source
        }),
        frame_cache_capacity: 4,
    };
    let dataset = Dataset::detect(&root, options)
        .with_context(|| format!("opening dataset {}", root.display()))?;
    let mut list = match (&args.pairs, args.range) {
        (Some(p), _) => {
            PairList::read(p).with_context(|| format!("reading pair list {}", p.display()))?
        }
        (None, Some((d1, d2))) => {
            let sequences = if args.sequences.is_empty() {
                Splits::default().test
            } else {
                args.sequences.clone()
            };
            let rule = PairRule::Apr(AprPairConfig {
                min_distance: d1,
                max_distance: d2,
                start: args
                    .start
                    .map_or(StartFrame::Reference, StartFrame::Position),
                step: args.stride.map_or(Step::AfterPartner, Step::Fixed),
                ..AprPairConfig::default()
            });
            distill_dataset(&dataset, &sequences, &rule).context("distilling pairs")?
        }
        (None, None) => bail!("give --pairs LIST or --range d1,d2"),
    };
    if let Some(max) = args.max_pairs
        && list.pairs.len() > max
    {
        list = list.every_nth(list.pairs.len().div_ceil(max.max(1)), max);
    }
    anyhow::ensure!(!list.pairs.is_empty(), "the pair list is empty");
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| match learned.as_slice() {
            [_] if args.run.len() == 1 => open_run(&args.run[0], &args.runs_dir).map_or(
                PathBuf::from("runs/eval"),
                |(_, p)| {
                    p.parent()
                        .and_then(Path::parent)
                        .map_or(PathBuf::from("runs/eval"), |d| d.join("eval"))
                },
            ),
            _ => PathBuf::from("runs/eval"),
        });
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    // FPFH's voxel: given, or from the density of the list's first source scan.
    let fpfh_voxel = match args.fpfh_voxel {
        VoxelArg::Metres(v) => v,
        VoxelArg::Auto if args.no_fpfh => 0.3,
        VoxelArg::Auto => {
            let p = &list.pairs[0];
            let n = DatasetSource::new(&dataset)
                .frame(&p.sequence, p.t0)
                .map_or(apr_register::REFERENCE_SCAN_POINTS, |c| c.len());
            apr_register::fpfh_voxel_for(n)
        }
    };
    if !args.no_fpfh {
        methods[0] = EvalMethod::fpfh_at(fpfh_voxel);
        eprintln!("FPFH at {fpfh_voxel} m voxels");
    }
    let settings = serde_json::json!({
        "fpfh_voxel": (!args.no_fpfh).then_some(fpfh_voxel),
        "dataset": dataset.root(),
        "pairs": list.pairs.iter().map(|p| format!("{},{},{}", p.sequence, p.t0, p.t1)).collect::<Vec<_>>(),
        "methods": methods.iter().map(|m| m.name.clone()).collect::<Vec<_>>(),
        "weights": learned.iter().map(|(n, p)| format!("{n}={}", p.display())).collect::<Vec<_>>(),
        "turn_seed": args.turn_seed,
        "downsample_source": args.downsample_source,
        "icp": args.icp,
        "seed": args.seed,
        "sample_points": args.sample_points,
        "ransac_iterations": args.ransac_iterations,
        "estimators": args.estimator.iter().map(|k| k.name()).collect::<Vec<_>>(),
        "heading": args.heading_search.map(|n| (n, args.heading_probe_iterations, args.heading_probe_points, args.heading_finalists, format!("{:?}", args.heading_probe))),
        // Every option as parsed, less those that do not change a record (where the outputs
        // go, threads, the summary's format, exports, --resume itself): a flag added later is
        // covered without being listed here.
        "options": options_fingerprint(&args),
    });
    let log_path = out.join(RECORDS_LOG);
    let done = if args.resume {
        read_log(&log_path, &settings)?
    } else {
        remove_outputs(&out)?;
        BTreeMap::new()
    };
    let mut log = RecordLog::open(&log_path, &settings, &done)?;
    list.write(&out.join("pairs.csv"))
        .with_context(|| format!("writing {}", out.join("pairs.csv").display()))?;

    if let Some(dir) = &args.export_pairs {
        let n = export_pairs(&dataset, &list.pairs, dir)?;
        eprintln!(
            "wrote {n} pairs in the peers' layout under {}",
            dir.display()
        );
    }

    let mut cfg = EvalConfig::default();
    cfg.ransac.max_iterations = args.ransac_iterations;
    cfg.ransac.seed = args.seed;
    if let Some(r) = cfg.fpfh_ransac.as_mut() {
        r.seed = args.seed;
    }
    cfg.predator_ransac = match args.predator_ransac {
        PredatorRansacArg::Predator => cfg.predator_ransac.map(|r| RansacConfig {
            seed: args.seed,
            ..r
        }),
        PredatorRansacArg::Shared => None,
    };
    cfg.sample_seed = args.seed;
    cfg.sample_points = args.sample_points;
    cfg.estimators = args.estimator.clone();
    cfg.source_keep_fraction = args.downsample_source;
    if (fpfh_voxel - 0.3).abs() > 1e-6 {
        cfg.scale_fpfh_estimators(fpfh_voxel);
    }
    if args.icp {
        cfg.icp = Some(apr_register::IcpConfig::default());
    }
    cfg.bin_criterion = NamedCriterion::Normal;
    cfg.heading_search = args.heading_search.map(|n| apr_model::eval::HeadingSearch {
        num_headings: n,
        probe_iterations: args.heading_probe_iterations,
        probe_points: args.heading_probe_points,
        finalists: args.heading_finalists,
        probe: match args.heading_probe {
            HeadingProbeArg::Ransac => apr_model::eval::HeadingProbe::Ransac,
            HeadingProbeArg::Mutual => apr_model::eval::HeadingProbe::MutualMatches,
        },
    });
    eprintln!(
        "{} pairs from {}, {} methods; writing into {}",
        list.pairs.len(),
        dataset.root().display(),
        methods.len(),
        out.display()
    );
    let started = std::time::Instant::now();
    let mut plain = DatasetSource::new(&dataset);
    let mut turned;
    let source: &mut dyn PairSource = match args.turn_seed {
        Some(seed) => {
            turned = apr_model::eval::Turned::new(&mut plain, seed);
            &mut turned
        }
        None => &mut plain,
    };
    if !done.is_empty() {
        eprintln!(
            "resuming: {} of the {} pairs are in {}",
            done.len(),
            list.pairs.len(),
            log_path.display()
        );
    }
    crate::stop::install("after this pair")?;
    let mut progress = Progress::new("eval");
    let report = {
        let mut observer = Logged {
            progress: &mut progress,
            log: &mut log,
            reused: done.len(),
        };
        apr_model::eval::evaluate_from(&methods, &list.pairs, source, &cfg, &mut observer, &done)
    };
    progress.finish();
    let report = report?;
    if let Some(e) = log.error.take() {
        return Err(e);
    }
    let command: Vec<String> = std::env::args().collect();
    let preamble = vec![
        format!("Command: `{}`", command.join(" ")),
        format!(
            "Dataset: {} ({} pairs{}{})",
            dataset.root().display(),
            list.pairs.len(),
            args.pairs
                .as_ref()
                .map_or(String::new(), |p| format!(" from {}", p.display())),
            args.turn_seed.map_or(String::new(), |s| format!(
                "; every scan turned by a random heading about its sensor, seed {s}"
            )) + &args.downsample_source.map_or(String::new(), |f| format!(
                "; every source scan thinned to {f} of its points"
            ))
        ),
        format!(
            "Methods: {}",
            methods
                .iter()
                .map(|m| m.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    ];
    let written = write_outputs(&report, &out, source, "Registration evaluation", &preamble)?;
    if args.json {
        let summary = serde_json::json!({
            "pairs": report.num_pairs_listed,
            "pairs_done": report.num_pairs_done(),
            "partial": report.is_partial(),
            "out": out,
            "methods": report.methods,
        });
        println!("{summary}");
    } else {
        print_tables(&report);
    }
    eprintln!(
        "\nevaluated in {:.0} s; wrote {}, {}, {}, {} and {} bird's-eye views under {}",
        started.elapsed().as_secs_f64(),
        written.report_md.display(),
        written.results_csv.display(),
        written.report_json.display(),
        written.chart_png.display(),
        written.bev.len(),
        out.join("bev").display()
    );
    if report.is_partial() {
        let mut again: Vec<String> = std::env::args().collect();
        if !again.iter().any(|a| a == "--resume") {
            again.push("--resume".to_string());
        }
        return Err(crate::stop::Stopped(format!(
            "stopped after {} of the {} pairs (the tables above cover those); continue with `{}`",
            report.num_pairs_done(),
            report.num_pairs_listed,
            again.join(" ")
        ))
        .into());
    }
    nothing_evaluated(&report, &written.results_csv)
}

/// The fingerprint of `args` that `--resume` compares (see the settings line).
fn options_fingerprint(args: &Args) -> String {
    let mut a = args.clone();
    a.resume = false;
    a.out = None;
    a.threads = None;
    a.json = false;
    a.export_pairs = None;
    format!("{a:?}")
}

/// An error when no pair of the list could be loaded (a wrong `--dataset`, frames out of
/// range, missing sequences): the tables of such a run are all failures and mean nothing. The
/// reasons are summarised, most frequent first; every pair's is in `results.csv`.
fn nothing_evaluated(report: &EvalReport, results_csv: &Path) -> anyhow::Result<()> {
    if report.records.is_empty()
        || report
            .records
            .iter()
            .any(|r| r.status != PairStatus::LoadFailed)
    {
        return Ok(());
    }
    let mut reasons: std::collections::BTreeMap<&str, usize> = Default::default();
    for r in &report.records {
        *reasons
            .entry(r.message.as_deref().unwrap_or("no reason recorded"))
            .or_default() += 1;
    }
    let mut reasons: Vec<(&str, usize)> = reasons.into_iter().collect();
    reasons.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(b.0)));
    let shown: Vec<String> = reasons
        .iter()
        .take(3)
        .map(|(m, n)| format!("{n}× {m}"))
        .collect();
    bail!(
        "no pair could be loaded ({} records; {}{}); every reason is in {}",
        report.records.len(),
        shown.join("; "),
        if reasons.len() > 3 { "; …" } else { "" },
        results_csv.display()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_resume_fingerprint_covers_every_option_that_changes_a_record() {
        use clap::Parser;
        #[derive(Parser)]
        struct Cli {
            #[command(flatten)]
            args: Args,
        }
        let parse = |extra: &[&str]| {
            let mut v = vec!["eval", "--pairs", "p.csv", "--dataset", "d"];
            v.extend_from_slice(extra);
            options_fingerprint(&Cli::parse_from(v).args)
        };
        let base = parse(&[]);
        // Where outputs go and how the summary prints do not matter...
        assert_eq!(
            parse(&["--out", "x", "--threads", "2", "--json", "--resume"]),
            base
        );
        // ...every option that changes a record does, including ones the settings line does
        // not list by name.
        for extra in [
            &["--seed", "1"][..],
            &["--downsample-source", "0.5"],
            &["--heading-probe-points", "10"],
            &["--max-pairs", "3"],
            &["--icp"],
        ] {
            assert_ne!(parse(extra), base, "{extra:?}");
        }
    }

    #[test]
    fn ranges_and_slugs() {
        assert_eq!(parse_range("5,50"), Ok((5.0, 50.0)));
        assert_eq!(parse_range(" 10 , 20 "), Ok((10.0, 20.0)));
        assert!(parse_range("20,10").is_err());
        assert!(parse_range("5").unwrap_err().contains("d1,d2"));
        assert!(parse_range("a,3").unwrap_err().contains("`a`"));
        assert_eq!(slug("FCGF+APR(a)"), "fcgf-apr-a");
        assert_eq!(slug("FCGF untrained"), "fcgf-untrained");
        let pair = Pair {
            sequence: "00".to_string(),
            t0: 3,
            t1: 25,
        };
        assert_eq!(peer_pair_name(&pair), "00_000003_000025");
    }
}
