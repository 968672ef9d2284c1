//! Access to the CPU storage of the custom ops' operands (one place for the contiguity check).

use std::fmt::Display;

/// Runs `$body` with the type alias `$t` set to the element type of the storage `$s` (`f32` or
/// `f64`) and wraps its `Vec` result back into a [`CpuStorage`]; `$what` names the op in the
/// error for other types.
macro_rules! by_float_type {
    ($s:expr, $what:expr, |$t:ident| $body:expr) => {
        match $s {
            candle_core::CpuStorage::F32(_) => {
                #[allow(dead_code)]
                type $t = f32;
                candle_core::CpuStorage::F32($body?)
            }
            candle_core::CpuStorage::F64(_) => {
                #[allow(dead_code)]
                type $t = f64;
                candle_core::CpuStorage::F64($body?)
            }
            _ => candle_core::bail!("{}: features must be f32 or f64", $what),
        }
    };
}
pub(crate) use by_float_type;

use candle_core::{CpuStorage, Layout, Storage, Tensor, WithDType};

/// The elements of a contiguous operand; `what` names it in the error.
pub(crate) fn contiguous<'a, T: WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &dyn Display,
) -> candle_core::Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<T>()?[a..b]),
        None => candle_core::bail!("{what} must be contiguous"),
    }
}

/// Runs `f` on the elements of a contiguous CPU tensor that is not an operand of the op
/// (e.g. a forward output a backward kernel reads).
pub(crate) fn with_slice<T: WithDType, R>(
    t: &Tensor,
    what: &dyn Display,
    f: impl FnOnce(&[T]) -> candle_core::Result<R>,
) -> candle_core::Result<R> {
    let (s, l) = t.storage_and_layout();
    let Storage::Cpu(s) = &*s else {
        candle_core::bail!("{what} is not on the CPU");
    };
    f(contiguous::<T>(s, l, what)?)
}
