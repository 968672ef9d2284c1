//! `apr`: the command line of the APR workspace.
//!
//! One module per subcommand under `cmd/`; each exposes an `Args` struct (clap derive) and a
//! `run(args) -> anyhow::Result<()>`. Errors print as one line (`error: <context>: <cause>`)
//! and exit with status 1; a long job stopped by an interrupt (`apr train`, `apr eval`,
//! `apr demo`: SIGINT, SIGTERM or SIGHUP; `stop.rs`) exits with status 130 after its checkpoint
//! or its partial report; `RUST_LOG` controls the `tracing` output on stderr.
//!
//! # One dialect
//! The same flag means the same thing in every command: `--dataset` (alias `--root`) is a
//! dataset root; `--range d1,d2` a distance range in metres; `--threads` the worker threads of
//! every command that works in parallel; `--json` machine-readable output on stdout (`info`,
//! `register`, `eval`); `--out` is where the command's result goes: a file when it writes one
//! (`distill`, `aggregate`, `features`, `register`, `view`), a folder when it writes several
//! (`synth`, `eval`, `demo`); `apr train` writes one folder per run under `--runs-dir`.
//!
//! # Evaluation
//! ```text
//! apr demo                      # no dataset: simulate, distil, evaluate FPFH, FCGF, FCGF+APR(a)
//! apr demo --quick              # one pair per distance bin (about a minute)
//! apr eval --run runs/fcgf-synth --dataset data/synth --sequences 05,06 --range 5,50
//! apr eval --weights FCGF=models/fcgf-synth.safetensors --pairs pairs.csv --dataset data/synth
//! apr register a.bin b.bin --weights models/fcgf-synth.safetensors --gt gt.txt
//! ```
//! `apr eval` writes `results.csv`, `report.md` (the paper's Table 1 and Table 3), `report.json`,
//! `rr_vs_distance.png` and `bev/` into its run folder (`cmd/eval.rs` lists the options: RANSAC
//! budget, the 5000-point sampling mode, ICP); `apr demo` writes the same under `runs/demo/`
//! (`cmd/demo.rs`). Pairs that fail to load or register count as failures.

mod cmd;
mod font;
mod plot;
mod stop;

use clap::{Parser, Subcommand};

/// Registration of LiDAR scans far apart, with APR-trained features.
#[derive(Debug, Parser)]
#[command(
    name = "apr",
    version = concat!(env!("CARGO_PKG_VERSION"), " (", env!("APR_GIT_REVISION"), ")"),
    about,
    propagate_version = true
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print format, point count, bounds, intensity range and NaN count of point-cloud files.
    #[command(after_help = "Examples:\n  apr info scan.bin other.pcd
  apr info --json sequences/00/velodyne/000000.bin")]
    Info(cmd::info::Args),
    /// Register two scans (FPFH or learned descriptors + the correspondence graph or RANSAC,
    /// optional ICP); --gt: verdicts.
    #[command(
        after_help = "Examples:\n  apr register a.bin b.bin                            # FPFH + the graph estimator
  apr register a.bin b.bin --estimator ransac --voxel 0.3  # the Open3D-style baseline
  apr register a.bin b.bin --icp --gt gt.txt --out aligned.ply
  apr register a.bin b.bin --weights models/fcgf-synth.safetensors --json"
    )]
    Register(cmd::register::Args),
    /// Convert a point cloud between formats, each chosen by its file extension.
    #[command(after_help = "Examples:\n  apr convert scan.bin scan.ply
  apr convert cloud.pcd cloud.npy")]
    Convert(cmd::convert::Args),
    /// Distil a pair list (APR distance range, FCGF 10 m, low overlap) or check one against a root.
    #[command(
        after_help = "Examples:\n  apr distill --dataset data/synth --sequences 05,06 --range 5,20 --out pairs.csv
  apr distill --dataset /data/kitti --sequences 8 --rule fixed --poses odometry --out fcgf_10m.csv
  apr distill --dataset /data/kitti --check datasets/lokitti_50.csv"
    )]
    Distill(cmd::distill::Args),
    /// Build one aggregated point cloud (APC) of a key frame and write it.
    #[command(
        after_help = "Examples:\n  apr aggregate --dataset data/synth --sequence 00 --frame 150 --out apc.ply"
    )]
    Aggregate(cmd::aggregate::Args),
    /// Convert nuScenes v1.0 tables and LIDAR_TOP sweeps into the KITTI-style layout of APR.
    #[command(
        after_help = "Examples:\n  apr convert-nuscenes --nuscenes-root /data/nuscenes --tables v1.0-test --split test --out /data/nuscenes-kitti"
    )]
    ConvertNuscenes(cmd::convert_nuscenes::Args),
    /// Train FCGF or FCGF+APR from an experiment config (`runs/<name>/`), or resume a run.
    #[command(after_help = "Examples:\n  apr train --config configs/fcgf-synth.toml
  apr train --resume fcgf-synth                  # after Ctrl-C, a kill or a crash
  apr train --config my.toml --runs-dir /scratch/runs --log-every 50 2> train.log")]
    Train(cmd::train::Args),
    /// Write per-voxel descriptors of a scan (.npy) with trained weights, and their coordinates.
    #[command(
        after_help = "Examples:\n  apr features scan.bin --weights models/fcgf-synth.safetensors --out f.npy"
    )]
    Features(cmd::features::Args),
    /// Time whole components on any scan (FCGF forward/backward), medians of repeats.
    #[command(after_help = "Examples:\n  apr bench fcgf scan.bin
  apr bench train-step a.bin b.bin --config configs/fcgf-synth.toml --repeats 5")]
    Bench(cmd::bench::Args),
    /// Simulate LiDAR sequences in a procedural town (KITTI or nuScenes layout, seeded).
    #[command(
        after_help = "Examples:\n  apr synth --out data/synth --sequences 7 --frames 300 --seed 0   # the shipped models' data
  apr synth --out data/synth-nu --sensor hdl32 --frames 80"
    )]
    Synth(cmd::synth::Args),
    /// Draw point clouds from above into a PNG (one colour per cloud, or by height).
    #[command(after_help = "Examples:\n  apr view a.bin b.bin --out bev.png
  apr view scan.bin --color height --max-height 3 --out scan.png")]
    View(cmd::view::Args),
    /// Evaluate trained encoders (and FPFH) on a pair list: RRE/RTE/RR tables, CSV, plots.
    #[command(
        after_help = "Examples:\n  apr eval --weights FCGF=models/fcgf-synth.safetensors --pairs datasets/synth0506_5_30_small.csv --dataset data/synth
  apr eval --run runs/fcgf-synth --dataset data/synth --sequences 05,06 --range 5,50 --out runs/e
  apr eval … --out runs/e --resume             # continue a stopped or killed evaluation"
    )]
    Eval(cmd::eval::Args),
    /// Simulate, distil and evaluate FPFH, FCGF, FCGF+APR(a) and FCGF+APR(s) with no dataset (minutes).
    #[command(
        after_help = "Examples:\n  apr demo              # a few minutes on 2 cores
  apr demo --quick      # one pair per distance bin"
    )]
    Demo(cmd::demo::Args),
    /// Run a parameter study (`configs/sweeps/*.toml`): train and evaluate every point, resumably,
    /// and tabulate and plot the results (`cargo xtask sweep` runs this).
    #[command(
        after_help = "Examples:\n  apr sweep configs/sweeps/table2-synth.toml --dry-run   # points, state, ETA
  apr sweep configs/sweeps/table2-synth.toml             # train, evaluate, report
  apr sweep configs/sweeps/table2-synth.toml --only phi=2"
    )]
    Sweep(cmd::sweep::Args),
    /// Print a shell completion script: `apr completions bash > ~/.local/share/bash-completion/completions/apr`.
    Completions {
        /// The shell.
        shell: clap_complete::Shell,
    },
}

/// The error's context chain joined by ": ", each cause once: the library errors print their
/// source inside their own message (`path: cause`) and also return it as `source()`, which
/// `{:#}` would print a second time.
fn one_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if line.ends_with(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}

fn main() {
    apr_sparse::runtime::tune();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Info(a) => cmd::info::run(a),
        Command::Register(a) => cmd::register::run(a),
        Command::Convert(a) => cmd::convert::run(a),
        Command::Distill(a) => cmd::distill::run(a),
        Command::Aggregate(a) => cmd::aggregate::run(a),
        Command::ConvertNuscenes(a) => cmd::convert_nuscenes::run(a),
        Command::Train(a) => cmd::train::run(a),
        Command::Features(a) => cmd::features::run(a),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Synth(a) => cmd::synth::run(a),
        Command::View(a) => cmd::view::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Demo(a) => cmd::demo::run(a),
        Command::Sweep(a) => cmd::sweep::run(a),
        Command::Completions { shell } => {
            use clap::CommandFactory;
            clap_complete::generate(shell, &mut Cli::command(), "apr", &mut std::io::stdout());
            Ok(())
        }
    };
    if let Err(e) = result {
        // One line: the context chain, each cause once.
        if let Some(s) = e.downcast_ref::<stop::Stopped>() {
            eprintln!("{s}");
            std::process::exit(stop::EXIT_STOPPED);
        }
        eprintln!("error: {}", one_line(&e));
        std::process::exit(1);
    }
}
