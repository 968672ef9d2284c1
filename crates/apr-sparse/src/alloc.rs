//! The process's allocator policy for sparse-tensor work (called by binaries, never by libraries).
//!
//! Sparse convolution allocates and frees feature and gradient buffers of a few MB per layer.
//! Above glibc's mmap threshold each is a fresh `mmap` (page faults on first touch) and a `munmap`
//! (a TLB shootdown on every core running the process): measured here, this made the backward pass
//! of one 3³ 64→64 convolution on 20k voxels 2.5× slower on two threads (90.6 ms against 36.6 ms)
//! and slower than on one thread. [`tune_allocator`] raises the threshold to glibc's maximum
//! (32 MiB) and keeps up to 1 GiB of freed heap, so the buffers are reused (docs/PERFORMANCE.md).

/// Sets glibc's `M_MMAP_THRESHOLD` to 32 MiB, `M_TRIM_THRESHOLD` to 1 GiB and `M_TOP_PAD` to
/// 256 MiB, unless one of `MALLOC_MMAP_THRESHOLD_`, `MALLOC_TRIM_THRESHOLD_`, `MALLOC_TOP_PAD_`
/// is set (the user's choice wins). Call once, first thing in `main`, before other threads
/// exist. A no-op off Linux/glibc. Returns whether the tunables were set.
pub fn tune_allocator() -> bool {
    imp::tune()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
mod imp {
    pub fn tune() -> bool {
        let vars = [
            "MALLOC_MMAP_THRESHOLD_",
            "MALLOC_TRIM_THRESHOLD_",
            "MALLOC_TOP_PAD_",
        ];
        if vars.iter().any(|v| std::env::var_os(v).is_some()) {
            return false;
        }
        // SAFETY: `mallopt` only changes allocator tunables and is thread-safe in glibc; a
        // rejected value (return 0) leaves the default in place.
        let ok = unsafe {
            [
                libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20),
                libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30),
                libc::mallopt(libc::M_TOP_PAD, 256 << 20),
            ]
        };
        ok.iter().all(|&r| r == 1)
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
mod imp {
    pub fn tune() -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_accepts_the_tunables() {
        if std::env::var_os("MALLOC_MMAP_THRESHOLD_").is_none()
            && std::env::var_os("MALLOC_TRIM_THRESHOLD_").is_none()
            && std::env::var_os("MALLOC_TOP_PAD_").is_none()
        {
            assert!(super::tune_allocator());
            // A large allocation still works and is usable after the change.
            let v = vec![1u8; 8 << 20];
            assert_eq!(v.iter().map(|&b| b as usize).sum::<usize>(), 8 << 20);
        }
    }
}
