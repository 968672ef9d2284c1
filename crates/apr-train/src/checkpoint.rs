//! Writing checkpoints of a training run. The format, its reader and the atomic file writer
//! are `apr_model::checkpoint` (re-exported here): inference reads what training writes
//! without depending on training.

use std::path::Path;

use candle_core::Tensor;

pub use apr_model::checkpoint::*;

use crate::Result;
use crate::config::ExperimentConfig;
use crate::model::Model;
use crate::optim::Optimiser;

/// The bytes of a training checkpoint of `model`, `optimiser` and `state`.
pub fn training_bytes(
    config: &ExperimentConfig,
    model: &Model,
    optimiser: &Optimiser,
    state: &TrainingState,
) -> Result<Vec<u8>> {
    let mut tensors: Vec<(String, Tensor)> = model
        .named_vars()
        .into_iter()
        .map(|(n, v)| (format!("model.{n}"), v.as_tensor().clone()))
        .collect();
    tensors.extend(optimiser.state_tensors()?);
    encode(
        &tensors,
        metadata(Kind::Training, config, Some(state), model.neighbor_limits())?,
    )
}

/// Saves a training checkpoint atomically.
pub fn save_training(
    path: &Path,
    config: &ExperimentConfig,
    model: &Model,
    optimiser: &Optimiser,
    state: &TrainingState,
) -> Result<()> {
    let bytes = training_bytes(config, model, optimiser, state)?;
    Ok(write_atomic_with(path, |w| w.write_all(&bytes))?)
}

/// Saves the encoder's weights only (with the config, for feature extraction), atomically.
pub fn save_encoder(path: &Path, config: &ExperimentConfig, model: &Model) -> Result<()> {
    let tensors: Vec<(String, Tensor)> = model
        .named_vars()
        .into_iter()
        .filter(|(n, _)| n.starts_with("encoder."))
        .map(|(n, v)| (format!("model.{n}"), v.as_tensor().clone()))
        .collect();
    let bytes = encode(
        &tensors,
        metadata(Kind::Weights, config, None, model.neighbor_limits())?,
    )?;
    Ok(write_atomic_with(path, |w| w.write_all(&bytes))?)
}
