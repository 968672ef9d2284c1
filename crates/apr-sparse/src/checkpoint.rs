//! Saving and loading the variables of a `VarMap` as safetensors, with the variables' names
//! as tensor names (the names are the module paths, e.g. `block1.conv1.kernel`,
//! `norm1.bn.running_var`, which are also the keys of the PyTorch `state_dict` of FCGF).

use std::path::Path;

use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;

use crate::{Error, Result};

/// Whether a variable is a batch-norm running statistic (no gradient, not optimised).
pub fn is_running_stat(name: &str) -> bool {
    name.ends_with("running_mean") || name.ends_with("running_var")
}

/// The variables of `varmap` sorted by name.
pub fn named_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = varmap.data().lock().unwrap_or_else(|e| e.into_inner());
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// The trainable variables (all but the running statistics), sorted by name.
pub fn trainable_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    named_vars(varmap)
        .into_iter()
        .filter(|(n, _)| !is_running_stat(n))
        .collect()
}

/// Number of trainable scalars.
pub fn num_trainable_parameters(varmap: &VarMap) -> usize {
    trainable_vars(varmap)
        .iter()
        .map(|(_, v)| v.elem_count())
        .sum()
}

/// Writes every variable of `varmap` to a safetensors file, atomically and durably through
/// the workspace's one writer (`apr_cloud::io::write_atomic_with`: temporary file, `fsync`,
/// rename, folder sync).
pub fn save(varmap: &VarMap, path: &Path) -> Result<()> {
    let tensors: Vec<(String, Tensor)> = named_vars(varmap)
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect();
    let bytes = safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), None)
        .map_err(|e| Error::Safetensors {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    apr_cloud::io::write_atomic(path, &bytes).map_err(|e| Error::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    })
}

/// Fills every variable of `varmap` from a safetensors file. Fails, naming the tensor, when
/// one is missing, has another shape, or when the file holds tensors the model lacks; values
/// are converted to each variable's dtype.
pub fn load(varmap: &VarMap, path: &Path) -> Result<()> {
    let bytes = std::fs::read(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let file = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| {
        Error::Safetensors {
            path: path.to_path_buf(),
            message: e.to_string(),
        }
    })?;
    let vars = named_vars(varmap);
    let mut extra: Vec<String> = file
        .keys()
        .filter(|k| !vars.iter().any(|(n, _)| n == *k))
        .cloned()
        .collect();
    if !extra.is_empty() {
        extra.sort();
        return Err(Error::UnexpectedTensors {
            path: path.to_path_buf(),
            names: extra,
        });
    }
    for (name, var) in &vars {
        let t = file.get(name).ok_or_else(|| Error::MissingTensor {
            path: path.to_path_buf(),
            name: name.clone(),
        })?;
        if t.dims() != var.dims() {
            return Err(Error::TensorShape {
                path: path.to_path_buf(),
                name: name.clone(),
                expected: var.dims().to_vec(),
                found: t.dims().to_vec(),
            });
        }
        var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
    }
    Ok(())
}
