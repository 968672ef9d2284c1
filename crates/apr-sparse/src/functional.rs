//! Point-wise operations on sparse tensors: ReLU, residual addition, L2 normalisation and
//! channel concatenation (MinkowskiEngine's `MEF.relu`, `+`, `ME.cat`).

use candle_core::Tensor;

use crate::pointwise;
use crate::tensor::SparseTensor;
use crate::{Error, Result};

/// `max(x, 0)` on the features.
///
/// # Shapes
/// * `x`: features `[N, C]`; result `[N, C]` on the same coordinates
pub fn relu(x: &SparseTensor) -> Result<SparseTensor> {
    x.with_features(pointwise::relu(x.features())?)
}

/// `a + b` on the same coordinates (a residual connection).
///
/// # Shapes
/// * `a`, `b`: features `[N, C]` on one coordinate set; result `[N, C]`
pub fn add(a: &SparseTensor, b: &SparseTensor) -> Result<SparseTensor> {
    if !a.same_coordinates(b) {
        return Err(Error::CoordinateMismatch {
            op: "add",
            left: a.tensor_stride(),
            right: b.tensor_stride(),
        });
    }
    a.with_features((a.features() + b.features())?)
}

/// `max(a + b, 0)` on the same coordinates, fused (the end of a residual block).
///
/// # Shapes
/// * `a`, `b`: features `[N, C]` on one coordinate set; result `[N, C]`
pub fn add_relu(a: &SparseTensor, b: &SparseTensor) -> Result<SparseTensor> {
    if !a.same_coordinates(b) {
        return Err(Error::CoordinateMismatch {
            op: "add_relu",
            left: a.tensor_stride(),
            right: b.tensor_stride(),
        });
    }
    a.with_features(pointwise::add_relu(a.features(), b.features())?)
}

/// Per-row L2 normalisation `x / √(Σ_c x_c² + ε)` of a feature matrix. FCGF divides by the
/// plain norm (`normalize_feature` in its `model/resunet.py`); the `ε` keeps the gradient finite
/// for a zero row (the gradient of `√s` is infinite at `s = 0`).
///
/// # Shapes
/// * `x`: `[N, C]`; result `[N, C]`
pub fn l2_normalize_features(x: &Tensor, eps: f64) -> Result<Tensor> {
    if !(eps > 0.0 && eps.is_finite()) {
        return Err(Error::invalid("eps", eps, "must be positive and finite"));
    }
    if x.rank() != 2 {
        return Err(Error::shape("l2_normalize input", "[N, C]", x.dims()));
    }
    Ok(pointwise::l2_normalize(x, eps)?)
}

/// [`l2_normalize_features`] composed from candle ops (the oracle of the fused kernel).
///
/// # Shapes
/// * `x`: `[N, C]`; result `[N, C]`
pub fn l2_normalize_features_composed(x: &Tensor, eps: f64) -> Result<Tensor> {
    let norm = (x.sqr()?.sum_keepdim(1)? + eps)?.sqrt()?;
    Ok(x.broadcast_div(&norm)?)
}

/// [`l2_normalize_features`] on a sparse tensor.
///
/// # Shapes
/// * `x`: features `[N, C]`; result `[N, C]` with unit rows, on the same coordinates
pub fn l2_normalize(x: &SparseTensor, eps: f64) -> Result<SparseTensor> {
    x.with_features(l2_normalize_features(x.features(), eps)?)
}

/// Concatenates features along channels, in argument order (`ME.cat(a, b)` puts `a` first).
///
/// # Shapes
/// * `parts[i]`: features `[N, C_i]` on one coordinate set; result `[N, Σ C_i]`
pub fn cat(parts: &[&SparseTensor]) -> Result<SparseTensor> {
    let first = parts
        .first()
        .ok_or_else(|| Error::invalid("parts", 0, "cat needs at least one tensor"))?;
    for p in &parts[1..] {
        if !first.same_coordinates(p) {
            return Err(Error::CoordinateMismatch {
                op: "cat",
                left: first.tensor_stride(),
                right: p.tensor_stride(),
            });
        }
    }
    let feats: Vec<&Tensor> = parts.iter().map(|p| p.features()).collect();
    first.with_features(Tensor::cat(&feats, 1)?)
}
