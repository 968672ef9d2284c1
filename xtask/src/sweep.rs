//! `cargo xtask sweep SPEC [OPTIONS]`: builds the `apr` binary in release mode and runs
//! `apr sweep SPEC [OPTIONS]` (the sweep itself lives in `apr-cli`'s `cmd::sweep`, so that
//! every point trains and evaluates through the same commands a user runs, with their
//! resumption and graceful stop).

use std::process::Command;

use anyhow::{Context, bail};

/// Arguments: everything after `sweep`, passed on to `apr sweep`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// `apr sweep`'s arguments: the spec, then `--dry-run`, `--only KEY=VALUE`, `--sweeps-dir`,
    /// `--threads` (see `apr sweep --help`).
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, required = true)]
    pub args: Vec<String>,
}

/// Builds `apr` and runs the sweep; the exit status is `apr sweep`'s (130 when stopped).
pub fn run(args: &Args, root: &std::path::Path) -> anyhow::Result<()> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_string());
    let status = Command::new(&cargo)
        .args(["build", "--release", "-p", "apr-cli", "--bin", "apr"])
        .current_dir(root)
        .status()
        .context("running cargo build")?;
    if !status.success() {
        bail!("building apr failed");
    }
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map_or_else(|| root.join("target"), std::path::PathBuf::from);
    let apr = target.join("release").join("apr");
    let status = Command::new(&apr)
        .arg("sweep")
        .args(&args.args)
        .status()
        .with_context(|| format!("running {}", apr.display()))?;
    match status.code() {
        Some(0) => Ok(()),
        Some(code) => std::process::exit(code),
        None => bail!("apr sweep was killed by a signal"),
    }
}
