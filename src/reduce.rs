//! Deterministic parallel sums: the same bits for every run and every rayon thread count.
//!
//! Floating-point addition is not associative, and rayon's `sum`/`reduce` combine partial sums
//! along a tree that follows work stealing, so the last digits change from run to run. Here
//! `0..n` is split at fixed points (halves of whole chunks), each chunk is summed sequentially
//! and the halves are added in order: the tree depends only on `n` and the chunk length.
//! No allocation; inputs of one chunk or less are summed on the calling thread. The solvers'
//! dot product sums along the same tree (`solver::linalg::dot`).

use std::ops::Range;

/// Chunk length of [`sum`] and [`sums`] (per-particle terms, often a neighbour loop each).
pub const ITEM_CHUNK: usize = 256;

/// Sums `leaf(chunk)` over the fixed chunks of `range`, pairwise in a fixed tree.
pub(crate) fn tree<const K: usize, L>(range: Range<usize>, chunk: usize, leaf: &L) -> [f64; K]
where
    L: Fn(Range<usize>) -> [f64; K] + Sync,
{
    let len = range.end - range.start;
    if len <= chunk {
        return leaf(range);
    }
    let mid = range.start + len.div_ceil(chunk) / 2 * chunk;
    let (a, b) = rayon::join(
        || tree(range.start..mid, chunk, leaf),
        || tree(mid..range.end, chunk, leaf),
    );
    std::array::from_fn(|k| a[k] + b[k])
}

/// `K` sums in one pass: component `k` is `Σ_{i < n} f(i)[k]`.
pub fn sums<const K: usize>(n: usize, f: impl Fn(usize) -> [f64; K] + Sync) -> [f64; K] {
    tree(0..n, ITEM_CHUNK, &|r: Range<usize>| {
        let mut acc = [0.0; K];
        for i in r {
            let v = f(i);
            for k in 0..K {
                acc[k] += v[k];
            }
        }
        acc
    })
}

/// `Σ_{i < n} f(i)`.
pub fn sum(n: usize, f: impl Fn(usize) -> f64 + Sync) -> f64 {
    let [s] = sums(n, |i| [f(i)]);
    s
}

/// Test inputs shared with [`crate::solver::linalg`]'s tests.
#[cfg(test)]
pub(crate) mod test_values {
    /// Values of mixed signs over 6 orders of magnitude: the summation order shows in the last bits.
    pub(crate) fn values(n: usize) -> Vec<f64> {
        let mut s = 0x2545_f491_4f6c_dd1du64;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                let u = (s >> 11) as f64 / (1u64 << 53) as f64;
                (u - 0.3) * 10f64.powi((s % 7) as i32 - 3)
            })
            .collect()
    }

    /// `f` on a rayon pool of `threads` threads.
    pub(crate) fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(f)
    }
}

#[cfg(test)]
mod tests {
    use super::test_values::{in_pool, values};
    use super::*;

    #[test]
    fn sums_are_bit_identical_for_any_thread_count() {
        let (a, b) = (values(100_003), values(100_004)[1..].to_vec());
        let run = || {
            let [s0, s1] = sums(a.len(), |i| [a[i], a[i] * b[i]]);
            [sum(a.len(), |i| a[i]), s0, s1].map(f64::to_bits)
        };
        let one = in_pool(1, run);
        for threads in [2, 3, 7] {
            for _ in 0..5 {
                assert_eq!(in_pool(threads, run), one, "{threads} threads");
            }
        }
        // the same numbers as the sum it replaces, up to rounding
        let exact: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
        let scale: f64 = a.iter().zip(&b).map(|(x, y)| (x * y).abs()).sum();
        assert!((f64::from_bits(one[2]) - exact).abs() <= 1e-12 * scale);
    }

    #[test]
    fn short_inputs_are_the_plain_sequential_sum() {
        let a = values(ITEM_CHUNK);
        let seq = a.iter().fold(0.0, |s, x| s + x);
        assert_eq!(sum(a.len(), |i| a[i]).to_bits(), seq.to_bits());
        assert_eq!(sum(0, |_| 1.0), 0.0);
        assert_eq!(sums::<2>(3, |i| [i as f64, 1.0]), [3.0, 3.0]);
    }
}
