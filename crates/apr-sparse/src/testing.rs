//! Helpers shared by the crate's unit tests.

use candle_core::{DType, Tensor};

/// The largest absolute difference between two tensors of one shape, in `f64`.
pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    a.to_dtype(DType::F64)
        .unwrap()
        .sub(&b.to_dtype(DType::F64).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}
