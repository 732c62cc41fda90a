//! The process's CPU threading, set once by `main` before anything else runs.

/// The process's CPU threading for the model, unless the environment already sets it:
/// RAYON_NUM_THREADS to the available cores, CANDLE_NUM_THREADS to 1, products unsplit.
///
/// candle asks for its thread count on every matrix product, and without RAYON_NUM_THREADS
/// that re-reads /proc/cpuinfo each time (most of a `cpu`-preset rollout's wall time on the
/// shared machine); rayon's own pool keeps every core for data-parallel work. candle splits
/// element-wise kernels of ≥ 64 Ki elements over a pool of spinning workers sized by
/// CANDLE_NUM_THREADS, which on two shared cores costs more than it gives, as does
/// splitting products ([`crate::model::split_gemm_across_threads`]).
///
/// # Safety
/// Sets environment variables: call it before any other thread starts.
pub unsafe fn configure_cpu_threads() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        // SAFETY: the caller guarantees no other thread runs.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", cores.to_string()) };
    }
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: as above.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    crate::model::split_gemm_across_threads(false);
}
