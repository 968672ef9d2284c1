//! Process-wide settings for sparse-tensor work, applied by binaries (never by libraries):
//! [`tune`] is the first call in `apr`'s `main` and in the benches.
//!
//! * The allocator ([`crate::alloc::tune_allocator`]).
//! * candle's element-wise thread pool. candle 0.11 runs large element-wise ops (the
//!   gradient accumulation of every autograd node, `add`, `zeros`-then-`add`) on its own pool of
//!   spin-waiting workers, beside rayon's pool, which runs this crate's kernels. On a
//!   two-core machine the two pools take turns spinning on each other's cores: `perf` put 9 % of
//!   a BN2C forward + backward in candle's barrier wait, and a one-worker pool made the APR
//!   training step 4–11 % faster in alternating runs (docs/PERFORMANCE.md). [`tune`] therefore
//!   sets `CANDLE_NUM_THREADS=1` (those ops then run on the calling thread; they are
//!   memory-bound) unless the variable is already set. It does not change rayon's pool
//!   (`RAYON_NUM_THREADS`), the one that runs the convolutions and GEMMs.

/// What [`tune`] changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tuning {
    /// glibc's tunables were set ([`crate::alloc::tune_allocator`]).
    pub allocator: bool,
    /// `CANDLE_NUM_THREADS` was set to 1 by this call.
    pub candle_pool: bool,
}

/// Applies the module's settings. Call once, first thing in `main`, before any other thread
/// exists and before the first candle op (candle reads its thread count once).
pub fn tune() -> Tuning {
    let allocator = crate::alloc::tune_allocator();
    let candle_pool = std::env::var_os("CANDLE_NUM_THREADS").is_none();
    if candle_pool {
        // SAFETY: called at the start of `main`, before other threads exist (the contract
        // above), so no thread can read the environment concurrently.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    Tuning {
        allocator,
        candle_pool,
    }
}
