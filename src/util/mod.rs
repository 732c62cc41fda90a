//! Small helpers that know no domain type: atomic file replacement ([`atomic`]), the figures'
//! font ([`figure`]), quantiles, angle wrapping, and returning freed memory.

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

pub mod atomic;
pub mod figure;

/// `a` wrapped into (-π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let w = a.rem_euclid(two_pi);
    if w > std::f64::consts::PI { w - two_pi } else { w }
}

/// The `q`-quantile (nearest rank) of `values`; NaN when empty.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_angle_stays_in_range() {
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-12);
    }

    #[test]
    fn quantiles_take_the_nearest_rank_and_are_nan_when_empty() {
        let values = [4.0, 1.0, 3.0, 2.0];
        assert_eq!([0.0, 0.25, 0.5, 0.95, 1.0].map(|q| quantile(&values, q)), [1.0, 1.0, 2.0, 4.0, 4.0]);
        assert!(quantile(&[], 0.5).is_nan());
    }
}
