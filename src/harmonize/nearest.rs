//! A fixed-size, allocation-free set of the `N` nearest items, ordered on a rounding-proof key grid.

/// The `N` smallest keys offered, without allocating.
pub(super) struct Nearest<const N: usize> {
    keys: [f64; N],
    items: [(u32, u32); N],
    len: usize,
}

impl<const N: usize> Nearest<N> {
    pub(super) fn new() -> Self {
        Nearest { keys: [f64::INFINITY; N], items: [(0, 0); N], len: 0 }
    }

    /// Offers `item` at distance `key`. Keys are compared on a 1 µm (or 1e-12 m²) grid so
    /// that entities at the same distance up to rounding — the shared approach of two movements
    /// — are ordered by index, not by floating-point noise. The kept set is the `N` smallest
    /// (key, item) pairs whatever the order of the offers.
    #[inline]
    pub(super) fn offer(&mut self, key: f64, item: (u32, u32)) {
        if self.rejects(key, item) {
            return;
        }
        let key = round_key(key * 1e6);
        let mut i = if self.len < N { self.len } else { N - 1 };
        while i > 0 && (self.keys[i - 1] > key || (self.keys[i - 1] == key && self.items[i - 1] > item)) {
            self.keys[i] = self.keys[i - 1];
            self.items[i] = self.items[i - 1];
            i -= 1;
        }
        self.keys[i] = key;
        self.items[i] = item;
        self.len = (self.len + 1).min(N);
    }

    /// Whether [`Nearest::offer`] would leave the set unchanged: it is full and (key, item)
    /// is not below its largest pair. Most far entities are turned away before rounding.
    #[inline]
    pub(super) fn rejects(&self, key: f64, item: (u32, u32)) -> bool {
        if self.len < N {
            return false;
        }
        let scaled = key * 1e6;
        // Keys are whole numbers: above `last + 0.5`, `scaled` rounds to more than `last`.
        let last = self.keys[N - 1];
        scaled > last + 0.5 || (round_key(scaled), item) >= (last, self.items[N - 1])
    }

    pub(super) fn sorted(&self) -> &[(u32, u32)] {
        &self.items[..self.len]
    }
}

/// `x.round()` (half away from zero), without the library call for the keys `Nearest` sees:
/// positive and below 2^52, where truncation through `i64` and the fraction are exact.
#[inline]
fn round_key(x: f64) -> f64 {
    if x.is_sign_positive() && x < 4.5e15 {
        let t = (x as i64) as f64;
        if x - t >= 0.5 { t + 1.0 } else { t }
    } else {
        x.round()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_keeps_smallest_in_order() {
        let mut n = Nearest::<3>::new();
        for (k, v) in [(5.0, 5), (1.0, 1), (4.0, 4), (2.0, 2), (3.0, 3)] {
            n.offer(k, (v, 0));
        }
        assert_eq!(n.sorted(), &[(1, 0), (2, 0), (3, 0)]);
    }

    #[test]
    fn nearest_keeps_the_smallest_pairs_whatever_the_offer_order() {
        // Equal keys are ordered by item, also when the equal key arrives at a full set.
        let offers = [(2.0, 7), (1.0, 1), (2.0, 3), (2.0, 5), (3.0, 0)];
        let mut forward = Nearest::<3>::new();
        let mut backward = Nearest::<3>::new();
        for &(k, v) in &offers {
            forward.offer(k, (v, 0));
        }
        for &(k, v) in offers.iter().rev() {
            backward.offer(k, (v, 0));
        }
        assert_eq!(forward.sorted(), &[(1, 0), (3, 0), (5, 0)]);
        assert_eq!(backward.sorted(), forward.sorted());
    }

    #[test]
    fn round_key_is_round() {
        let xs = [0.0, 0.49999999999999994, 0.5, 1.5, 2.5, 1e6 + 0.5, 123456789.4999, 4.4e15 + 0.5, 5e15, -0.0, -0.5, -2.5, f64::NAN];
        for x in xs {
            assert_eq!(round_key(x).to_bits(), x.round().to_bits(), "{x}");
        }
        let mut rng = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..100_000 {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            let x = (rng >> 11) as f64 / (1u64 << 53) as f64 * 3e8;
            assert_eq!(round_key(x).to_bits(), x.round().to_bits(), "{x}");
        }
    }
}
