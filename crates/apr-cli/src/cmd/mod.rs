//! One module per `apr` subcommand.

pub mod aggregate;
pub mod bench;
pub mod convert;
pub mod convert_nuscenes;
pub mod demo;
pub mod distill;
pub mod eval;
pub mod features;
pub mod info;
pub mod output;
pub mod register;
pub mod sweep;
pub mod synth;
pub mod train;
pub mod view;

/// Reads an experiment config file, naming it in errors (only binaries read config files).
pub fn read_config(path: &std::path::Path) -> anyhow::Result<apr_model::ExperimentConfig> {
    use anyhow::Context as _;
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(apr_model::ExperimentConfig::from_toml_str(
        &text,
        &path.display().to_string(),
    )?)
}
