//! The one place this crate asks which SIMD instructions the CPU has. Every kernel that picks an
//! implementation at run time (feature matching, FPFH histograms, RANSAC's checkers and
//! scoring, the correspondence graph) asks here, so a forced fallback or a new target is one
//! edit. Each kernel computes what its portable version computes (ARCHITECTURE.md,
//! "Determinism"), so the answers never depend on the machine.
//!
//! `std::arch::is_x86_feature_detected!` caches its answer, so these are cheap to call per
//! batch.

/// AVX2 (256-bit integer and float lanes).
#[inline]
pub fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// AVX2 with fused multiply-add (the matching kernel's dot products).
#[inline]
pub fn avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        avx2() && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// AVX2 with POPCNT (the graph's bit-row intersections).
#[inline]
pub fn avx2_popcnt() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        avx2() && std::arch::is_x86_feature_detected!("popcnt")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// AVX-512 Foundation (512-bit lanes).
#[inline]
pub fn avx512f() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn wider_sets_imply_the_narrower_ones() {
        assert!(!super::avx2_fma() || super::avx2());
        assert!(!super::avx2_popcnt() || super::avx2());
    }
}
