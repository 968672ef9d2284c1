//! Runtime selection of wider SIMD for the element-wise loops of the fused kernels.
//!
//! The workspace is compiled for the baseline x86-64 target (SSE2) so its binaries run on any
//! x86-64 machine; the GEMMs already pick AVX2/AVX-512 micro-kernels at run time (the `gemm`
//! crate). [`vectorized`] does the same for a closure: on a CPU with AVX-512F (or AVX2) the
//! closure is inlined into a function compiled with that feature, so its loops are
//! auto-vectorised 8 (or 4) `f64` lanes wide instead of 2.
//!
//! Results do not depend on the path taken: Rust never contracts `a·b + c` into a fused
//! multiply-add or reassociates floating-point sums, so a wider register only computes the
//! same IEEE operations on more elements at once.

/// Runs `f` compiled for the widest SIMD extension this CPU has (module docs). Keep the hot
/// loop inside `f` (a call that is not inlined into it runs at the baseline width).
#[inline(always)]
pub(crate) fn vectorized<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked just above).
            return unsafe { avx512(f) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { avx2(f) };
        }
    }
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The same arithmetic gives the same bits inside and outside the wide path.
    #[test]
    fn wide_path_gives_baseline_bits() {
        let x: Vec<f32> = (0..1000).map(|i| (i as f32 * 0.37).sin() * 1e3).collect();
        let run = |v: &[f32]| -> Vec<f32> {
            v.iter()
                .map(|&a| ((a as f64) * 1.000_000_3 + 0.25) as f32)
                .collect()
        };
        let wide = vectorized(|| run(&x));
        assert_eq!(wide, run(&x));
        assert_ne!(wide, x);
    }
}
