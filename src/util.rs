//! Small process-level helpers that know no domain type.

/// Hands the memory the allocator holds free back to the operating system.
///
/// A registration or a job allocates hundreds of megabytes in many mid-sized blocks (a track's
/// samples, a batch of windows); once they are dropped, glibc keeps the freed pages in its
/// arenas, so resident memory stays at the peak for the life of the process. Called after each
/// job and each registration, this returns them (`malloc_trim(0)` trims every arena). Elsewhere
/// than glibc it does nothing.
pub fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only walks the allocator's own free lists; it takes no pointer.
    unsafe {
        libc::malloc_trim(0);
    }
}

pub mod figure;

/// The `q`-quantile (nearest rank) of `values`; NaN when empty.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1]
}
