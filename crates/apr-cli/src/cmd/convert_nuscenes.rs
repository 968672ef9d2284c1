//! `apr convert-nuscenes`: nuScenes v1.0 (native tables and `samples/LIDAR_TOP`) into the
//! KITTI-style layout the APR reference trains on (`OUT/<split>/sequences/<log>/…`; see
//! `apr_data::nuscenes`).
//!
//! ```text
//! apr convert-nuscenes --nuscenes-root /data/nuscenes --tables v1.0-test --split test --out /data/nuscenes-kitti
//! ```

use std::path::PathBuf;

use anyhow::{Context, bail};
use apr_data::nuscenes::{read_nuscenes_logs, write_converted_log};
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `apr convert-nuscenes`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The nuScenes root (holding `samples/` and the version folder).
    #[arg(long)]
    nuscenes_root: PathBuf,
    /// The table version folder (`v1.0-mini`, `v1.0-trainval`, `v1.0-test`).
    #[arg(long, default_value = "v1.0-mini")]
    tables: String,
    /// The split folder to write (`train`, `val`, `test`).
    #[arg(long, default_value = "test")]
    split: String,
    /// Only these logs (comma-separated log names); default: every log of the version.
    #[arg(long, value_delimiter = ',')]
    logs: Vec<String>,
    /// The output root.
    #[arg(long)]
    out: PathBuf,
}

/// Converts and prints one line per log.
pub fn run(args: Args) -> anyhow::Result<()> {
    let mut logs = read_nuscenes_logs(&args.nuscenes_root, &args.tables)
        .with_context(|| format!("reading the {} tables", args.tables))?;
    if !args.logs.is_empty() {
        let unknown: Vec<&String> = args
            .logs
            .iter()
            .filter(|l| !logs.iter().any(|x| &x.name == *l))
            .collect();
        if !unknown.is_empty() {
            bail!("logs not in {}: {unknown:?}", args.tables);
        }
        logs.retain(|l| args.logs.contains(&l.name));
    }
    let total: usize = logs.iter().map(|l| l.frames.len()).sum();
    let bar = ProgressBar::new(total as u64).with_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} sweeps {elapsed_precise} ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    for log in &logs {
        let dir = write_converted_log(log, &args.out, &args.split, &|| bar.inc(1))
            .with_context(|| format!("converting log {}", log.name))?;
        bar.println(format!("{}: {} sweeps", dir.display(), log.frames.len()));
    }
    bar.finish_and_clear();
    println!(
        "{}: {} logs, {} sweeps into split `{}`",
        args.out.display(),
        logs.len(),
        total,
        args.split
    );
    Ok(())
}
