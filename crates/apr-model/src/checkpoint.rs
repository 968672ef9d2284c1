//! Checkpoints: safetensors files written atomically, holding everything a run needs to
//! continue exactly.
//!
//! * tensors `model.<name>`: every variable of the training model (`model.encoder.conv1.kernel`,
//!   `model.decoder.linear0.weight`, batch-norm running statistics included), in its dtype;
//! * tensors `<slot>.<name>`: the optimiser's state per trainable variable (training
//!   checkpoints only): `momentum.<name>` for SGD, `exp_avg.<name>`, `exp_avg_sq.<name>` and the
//!   F64 scalar `adam_step.<name>` for Adam/AdamW ([`SLOTS`]);
//! * metadata (the safetensors header's string map): `apr.format`, `apr.kind` (`training` or
//!   `weights`), `apr.config` (the resolved experiment config as TOML), `apr.state` (the
//!   [`TrainingState`] as JSON: stage, epoch, step, counters, best metric). The random streams
//!   need no state of their own: they are functions of these counters ([`crate::rng`]);
//!   `apr.neighbor_limits` (Predator only: the calibrated neighbour limits of the input
//!   pyramid's layers as a JSON list, part of the model like its weights).
//!
//! A save goes to a temporary file in the same folder, is flushed to disk (`fsync`), renamed
//! over the old file and the folder is synced, so a crash at any point leaves either the old
//! checkpoint or the new one under the final name, never a torn file
//! ([`write_atomic_with`]).
//!
//! This module is the format and its reader, with no training code: inference loads weights
//! through it ([`crate::Encoder`]), and `apr-train` writes training checkpoints with
//! [`encode`], [`metadata`] and [`write_atomic_with`] and restores a run with
//! [`Checkpoint::load_vars`] and [`Checkpoint::optimiser_state`].

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use apr_backbone::FcgfConfig;
use candle_core::{DType, Device, Tensor};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use candle_core::Var;

use crate::config::ExperimentConfig;
use crate::{Error, Result};

/// Checkpoint slot of the SGD momentum buffer `b`.
pub const SLOT_MOMENTUM: &str = "momentum";
/// Checkpoint slot of Adam's first-moment average `m`.
pub const SLOT_EXP_AVG: &str = "exp_avg";
/// Checkpoint slot of Adam's second-moment average `v`.
pub const SLOT_EXP_AVG_SQ: &str = "exp_avg_sq";
/// Checkpoint slot of Adam's per-parameter step count `t` (an F64 scalar).
pub const SLOT_ADAM_STEP: &str = "adam_step";
/// Every slot a checkpoint may hold, whatever the kind.
pub const SLOTS: [&str; 4] = [SLOT_MOMENTUM, SLOT_EXP_AVG, SLOT_EXP_AVG_SQ, SLOT_ADAM_STEP];

/// The metadata key of a Predator model's neighbour limits.
pub const NEIGHBOR_LIMITS_KEY: &str = "apr.neighbor_limits";

/// The value of `apr.format`.
pub const FORMAT: &str = "apr-train checkpoint v1";

/// Where a run stands; stored in every checkpoint.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingState {
    /// The stage in progress (index into `schedule.stages`).
    pub stage: usize,
    /// Epochs of the stage completed.
    pub epoch: usize,
    /// Batches of the current epoch completed.
    pub step_in_epoch: usize,
    /// Batches completed over the whole run (optimiser steps and skipped ones).
    pub global_step: u64,
    /// Optimiser steps taken over the whole run.
    pub num_optimiser_steps: u64,
    /// Steps skipped for a non-finite loss or gradient.
    pub num_nonfinite: usize,
    /// Steps skipped because no pair of the batch was usable.
    pub num_empty_batches: usize,
    /// Training pairs left out of their batch (too few positives, empty APC), over the run.
    pub num_dropped_samples: usize,
    /// Best validation feature-match recall of the current stage.
    pub best_metric: Option<f64>,
    /// Epoch (1-based, as FCGF counts) of the best validation of the current stage.
    pub best_epoch: Option<usize>,
    /// Whether the current stage's validation before training is done.
    pub initial_validation_done: bool,
    /// Whether every stage is done.
    pub finished: bool,
    /// Predator: whether the matchability loss is on (switched after each validation by
    /// `predator.saliency_recall_threshold`).
    #[serde(default)]
    pub saliency_on: bool,
    /// Sums over the current epoch's steps so far (an epoch resumed mid-way reports the
    /// same means as an uninterrupted one).
    pub epoch_sums: EpochSums,
}

/// Per-epoch sums of the step losses.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpochSums {
    /// Steps that updated the weights.
    pub num_steps: usize,
    /// Steps skipped.
    pub num_skipped: usize,
    /// Σ total loss over the updating steps \[1\].
    pub total: f64,
    /// Σ metric loss \[1\].
    pub metric: f64,
    /// Σ Chamfer \[m²\].
    pub chamfer: f64,
    /// Σ offset L2 \[m²\].
    pub offset_l2: f64,
}

/// What a checkpoint holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Model, optimiser state and training state: a run resumes from it.
    Training,
    /// Model weights only (e.g. the encoder for feature extraction).
    Weights,
}

impl Kind {
    /// The value of `apr.kind`.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Training => "training",
            Kind::Weights => "weights",
        }
    }
}

/// The workspace's atomic writer (`apr_cloud::io`): checkpoints are written through it.
pub use apr_cloud::io::{is_temporary_name, remove_stale_temporaries, write_atomic_with};

fn tensor_bytes(t: &Tensor) -> Result<(Dtype, Vec<usize>, Vec<u8>)> {
    let shape = t.dims().to_vec();
    let flat = t.flatten_all()?;
    Ok(match t.dtype() {
        DType::F32 => (
            Dtype::F32,
            shape,
            flat.to_vec1::<f32>()?
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        ),
        DType::F64 => (
            Dtype::F64,
            shape,
            flat.to_vec1::<f64>()?
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        ),
        other => {
            return Err(Error::config(
                "tensor dtype",
                format!("{other:?}"),
                "checkpoints hold f32 and f64 tensors",
            ));
        }
    })
}

/// Serialises tensors and metadata to safetensors bytes.
pub fn encode(tensors: &[(String, Tensor)], metadata: HashMap<String, String>) -> Result<Vec<u8>> {
    let mut raw = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        raw.push((name.clone(), tensor_bytes(t)?));
    }
    let mut views = Vec::with_capacity(raw.len());
    for (name, (dtype, shape, bytes)) in &raw {
        let view = TensorView::new(*dtype, shape.clone(), bytes)
            .map_err(|e| Error::checkpoint("<encoding>", format!("tensor {name}: {e}")))?;
        views.push((name.clone(), view));
    }
    safetensors::serialize(views, Some(metadata))
        .map_err(|e| Error::checkpoint("<encoding>", e.to_string()))
}

/// A checkpoint read back.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    path: PathBuf,
    kind: Kind,
    config: ExperimentConfig,
    config_text: String,
    state: Option<TrainingState>,
    neighbor_limits: Option<Vec<usize>>,
    model: BTreeMap<String, Tensor>,
    optimiser: BTreeMap<String, Tensor>,
}

/// The metadata map of a checkpoint of `kind` (module docs); `neighbor_limits` for a Predator
/// model.
pub fn metadata(
    kind: Kind,
    config: &ExperimentConfig,
    state: Option<&TrainingState>,
    neighbor_limits: Option<&[usize]>,
) -> Result<HashMap<String, String>> {
    let mut m = HashMap::new();
    if let Some(l) = neighbor_limits {
        let json = serde_json::to_string(l)
            .map_err(|e| Error::checkpoint("<encoding>", format!("neighbour limits: {e}")))?;
        m.insert(NEIGHBOR_LIMITS_KEY.to_string(), json);
    }
    m.insert("apr.format".to_string(), FORMAT.to_string());
    m.insert("apr.kind".to_string(), kind.name().to_string());
    m.insert("apr.config".to_string(), config.to_toml_string()?);
    if let Some(s) = state {
        let json = serde_json::to_string(s)
            .map_err(|e| Error::checkpoint("<encoding>", format!("state: {e}")))?;
        m.insert("apr.state".to_string(), json);
    }
    Ok(m)
}

impl Checkpoint {
    /// Reads a checkpoint written by this crate.
    pub fn read(path: &Path) -> Result<Checkpoint> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Checkpoint::decode(&bytes, path)
    }

    /// Parses checkpoint bytes; `path` names them in errors.
    pub fn decode(bytes: &[u8], path: &Path) -> Result<Checkpoint> {
        let bad = |r: String| Error::checkpoint(path, r);
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let meta = header.metadata().clone().unwrap_or_default();
        let get = |k: &str| {
            meta.get(k).cloned().ok_or_else(|| {
                bad(format!(
                    "metadata `{k}` is missing (not written by apr train?)"
                ))
            })
        };
        let format = get("apr.format")?;
        if format != FORMAT {
            return Err(bad(format!("format `{format}`, expected `{FORMAT}`")));
        }
        let kind = match get("apr.kind")?.as_str() {
            "training" => Kind::Training,
            "weights" => Kind::Weights,
            k => return Err(bad(format!("unknown kind `{k}`"))),
        };
        let config_text = get("apr.config")?;
        let config = ExperimentConfig::from_toml_str(&config_text, &format!("{}", path.display()))?;
        let state = match meta.get("apr.state") {
            Some(s) => Some(
                serde_json::from_str::<TrainingState>(s)
                    .map_err(|e| bad(format!("metadata apr.state: {e}")))?,
            ),
            None => None,
        };
        let neighbor_limits = match meta.get(NEIGHBOR_LIMITS_KEY) {
            Some(s) => Some(
                serde_json::from_str::<Vec<usize>>(s)
                    .map_err(|e| bad(format!("metadata {NEIGHBOR_LIMITS_KEY}: {e}")))?,
            ),
            None => None,
        };
        if kind == Kind::Training && state.is_none() {
            return Err(bad("a training checkpoint without `apr.state`".to_string()));
        }
        let mut model = BTreeMap::new();
        let mut optimiser = BTreeMap::new();
        for (name, view) in st.tensors() {
            let dtype = match view.dtype() {
                Dtype::F32 => DType::F32,
                Dtype::F64 => DType::F64,
                d => {
                    return Err(Error::CheckpointTensor {
                        path: path.to_path_buf(),
                        name,
                        reason: format!("dtype {d:?} (expected F32 or F64)"),
                    });
                }
            };
            let t = Tensor::from_raw_buffer(view.data(), dtype, view.shape(), &Device::Cpu)?;
            if let Some(n) = name.strip_prefix("model.") {
                model.insert(n.to_string(), t);
            } else if name
                .split_once('.')
                .is_some_and(|(slot, _)| SLOTS.contains(&slot))
            {
                optimiser.insert(name, t);
            } else {
                return Err(Error::CheckpointTensor {
                    path: path.to_path_buf(),
                    name,
                    reason: format!(
                        "neither `model.` nor an optimiser slot ({})",
                        SLOTS.map(|s| format!("`{s}.`")).join(", ")
                    ),
                });
            }
        }
        Ok(Checkpoint {
            path: path.to_path_buf(),
            kind,
            config,
            config_text,
            state,
            neighbor_limits,
            model,
            optimiser,
        })
    }

    /// The file it was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Training state or weights only.
    pub fn kind(&self) -> Kind {
        self.kind
    }

    /// The experiment config it was written with.
    pub fn config(&self) -> &ExperimentConfig {
        &self.config
    }

    /// That config as the TOML text stored in the file.
    pub fn config_text(&self) -> &str {
        &self.config_text
    }

    /// The encoder's configuration.
    pub fn encoder_config(&self) -> &FcgfConfig {
        &self.config.model.encoder
    }

    /// The calibrated neighbour limits of a Predator model, one per pyramid layer.
    pub fn neighbor_limits(&self) -> Option<&[usize]> {
        self.neighbor_limits.as_deref()
    }

    /// The training state (training checkpoints).
    pub fn state(&self) -> Option<&TrainingState> {
        self.state.as_ref()
    }

    /// The model tensors by variable name.
    pub fn model_tensors(&self) -> &BTreeMap<String, Tensor> {
        &self.model
    }

    /// Copies the stored values into the variables `vars` (named as under `model.`, e.g.
    /// `encoder.conv1.kernel`). With `strict`, every variable must be stored and nothing else;
    /// otherwise every encoder variable must be stored, decoder variables the file lacks keep
    /// their values, and stored tensors without a variable are ignored (an FCGF checkpoint can
    /// start an APR run, and the other way round; an encoder loads from any checkpoint).
    pub fn load_vars(&self, vars: &[(String, Var)], strict: bool) -> Result<()> {
        if strict
            && let Some(extra) = self
                .model
                .keys()
                .find(|k| !vars.iter().any(|(n, _)| n == *k))
        {
            return Err(Error::CheckpointTensor {
                path: self.path.clone(),
                name: format!("model.{extra}"),
                reason: "the model has no such variable".to_string(),
            });
        }
        for (name, var) in vars {
            let Some(t) = self.model.get(name) else {
                if strict || name.starts_with("encoder.") {
                    return Err(Error::CheckpointTensor {
                        path: self.path.clone(),
                        name: format!("model.{name}"),
                        reason: "missing".to_string(),
                    });
                }
                tracing::warn!(variable = %name, path = %self.path.display(), "not in the checkpoint; keeping its initial value");
                continue;
            };
            if t.dims() != var.dims() {
                return Err(Error::CheckpointTensor {
                    path: self.path.clone(),
                    name: format!("model.{name}"),
                    reason: format!("shape {:?}, the model's is {:?}", t.dims(), var.dims()),
                });
            }
            var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
        }
        Ok(())
    }

    /// The optimiser state by `<slot>.<variable>` (`apr_train::Optimiser::set_state` takes it), each
    /// tensor checked against its trainable variable, moved to its device and converted to its
    /// dtype (the step counts stay F64 scalars).
    pub fn optimiser_state(&self, trainable: &[(String, Var)]) -> Result<BTreeMap<String, Tensor>> {
        let vars: BTreeMap<String, Var> = trainable.iter().cloned().collect();
        let mut out = BTreeMap::new();
        for (key, t) in &self.optimiser {
            let bad = |reason: String| Error::CheckpointTensor {
                path: self.path.clone(),
                name: key.clone(),
                reason,
            };
            let (slot, name) = key.split_once('.').expect("checked when read");
            let var = vars
                .get(name)
                .ok_or_else(|| bad("no trainable variable of that name".to_string()))?;
            let t = if slot == SLOT_ADAM_STEP {
                if !t.dims().is_empty() {
                    return Err(bad(format!(
                        "shape {:?}, a step count is a scalar",
                        t.dims()
                    )));
                }
                t.to_dtype(DType::F64)?.to_device(var.device())?
            } else {
                if t.dims() != var.dims() {
                    return Err(bad(format!(
                        "shape {:?}, the variable's is {:?}",
                        t.dims(),
                        var.dims()
                    )));
                }
                t.to_dtype(var.dtype())?.to_device(var.device())?
            };
            out.insert(key.clone(), t);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tensors_and_metadata_round_trip_exactly() {
        let dev = Device::Cpu;
        let a = Tensor::new(
            &[[1.5f32, -0.0, f32::MIN_POSITIVE], [3.0, 4.0, 1e-30]],
            &dev,
        )
        .unwrap();
        let b = Tensor::new(&[std::f64::consts::PI, -1e300], &dev).unwrap();
        let mut meta = HashMap::new();
        meta.insert("k".to_string(), "v".to_string());
        let bytes = encode(
            &[
                ("model.a".to_string(), a.clone()),
                ("momentum.b".to_string(), b.clone()),
            ],
            meta,
        )
        .unwrap();
        // Not a checkpoint of this crate: the metadata lacks `apr.format`.
        let e = Checkpoint::decode(&bytes, Path::new("x"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("apr.format"), "{e}");
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let va = st.tensor("model.a").unwrap();
        let ta = Tensor::from_raw_buffer(va.data(), DType::F32, va.shape(), &dev).unwrap();
        assert_eq!(
            ta.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            a.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        assert!(Checkpoint::decode(b"garbage", Path::new("g")).is_err());
    }

    #[test]
    fn a_failed_write_leaves_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f.bin");
        write_atomic_with(&p, |w| w.write_all(b"old")).unwrap();
        let e = write_atomic_with(&p, |w| {
            w.write_all(b"new, half written")?;
            Err(std::io::Error::other("simulated crash"))
        })
        .unwrap_err();
        assert!(e.to_string().contains("simulated crash"));
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        // No temporary file is left behind.
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn stale_temporaries_are_recognised_and_removed() {
        assert!(is_temporary_name(&format!(
            ".last.safetensors.tmp{}",
            std::process::id()
        )));
        assert!(is_temporary_name(".last.safetensors.tmp123"));
        for keep in [
            "last.safetensors",
            ".last.safetensors.tmp",
            ".x.tmpab",
            "a.tmp12",
        ] {
            assert!(!is_temporary_name(keep), "{keep}");
        }
        let dir = tempfile::tempdir().unwrap();
        for f in [".last.safetensors.tmp42", "last.safetensors"] {
            std::fs::write(dir.path().join(f), b"x").unwrap();
        }
        let removed = remove_stale_temporaries(dir.path()).unwrap();
        assert_eq!(removed, [dir.path().join(".last.safetensors.tmp42")]);
        assert!(dir.path().join("last.safetensors").exists());
    }
}
