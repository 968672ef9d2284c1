//! `cargo xtask <task>`: project automation (matklad's cargo-xtask pattern).
//!
//! The alias in `.cargo/config.toml` builds this binary with `--release`, because tasks such as
//! pair distillation do numeric work. `main` only dispatches; each task lives in its own module.

mod distill_lokitti;
mod fuzz_readers;
mod sweep;
mod tidy;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "cargo xtask",
    about = "Project automation for the apr workspace"
)]
struct Cli {
    #[command(subcommand)]
    task: Task,
}

#[derive(Debug, Subcommand)]
enum Task {
    /// Check repository policy: `//!` headers, no printing in libraries, crates named in ARCHITECTURE.md.
    Tidy,
    /// Run seeded mutated and random inputs through every point-cloud decoder; fail on a panic.
    FuzzReaders(fuzz_readers::Args),
    /// Distil LoKITTI-style low-overlap pairs (overlap <= 30 %) from KITTI sequences.
    DistillLokitti(distill_lokitti::Args),
    /// Run a parameter study (`configs/sweeps/*.toml`) with a release build of `apr`:
    /// `apr sweep SPEC [--dry-run] [--only KEY=VALUE]`.
    Sweep(sweep::Args),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.task {
        Task::Tidy => tidy::run(&project_root()),
        Task::FuzzReaders(args) => fuzz_readers::run(&args, &project_root()),
        Task::DistillLokitti(args) => distill_lokitti::run(&args),
        Task::Sweep(args) => sweep::run(&args, &project_root()),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// The workspace root (the parent of this crate's folder).
pub fn project_root() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("xtask lives one level below the root")
        .to_path_buf()
}
