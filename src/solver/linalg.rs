//! The vector operations the Krylov solvers share ([`super::native_cg`] and the native inner
//! solve of [`super::schur`]): a dot product with the same bits for every rayon thread count
//! (summed along [`crate::reduce`]'s fixed tree) and element-wise updates, which are exact in
//! any order.

use rayon::prelude::*;

/// Chunk length of [`dot`] (cheap terms; tiny tasks cost more than they save).
pub const DOT_CHUNK: usize = 4096;

/// Smallest piece of a vector one rayon task updates (tiny tasks cost more than they save).
pub const MIN_LEN: usize = 4096;

/// `a · b` (panics on different lengths).
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "dot of vectors of different lengths");
    let [s] = crate::reduce::tree(0..a.len(), DOT_CHUNK, &|r: std::ops::Range<usize>| {
        [a[r.clone()].iter().zip(&b[r]).map(|(x, y)| x * y).sum()]
    });
    s
}

/// `‖a‖₂`.
pub fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}

/// `y ← y + α x`.
pub fn axpy(y: &mut [f64], alpha: f64, x: &[f64]) {
    y.par_iter_mut()
        .with_min_len(MIN_LEN)
        .zip(x.par_iter())
        .for_each(|(y, x)| *y += alpha * x);
}

/// `p ← z + β p` (the CG search direction).
pub fn xpby(p: &mut [f64], z: &[f64], beta: f64) {
    p.par_iter_mut()
        .with_min_len(MIN_LEN)
        .zip(z.par_iter())
        .for_each(|(p, z)| *p = z + beta * *p);
}

/// `r ← b − q` (a residual from `q = A x`).
pub fn difference(r: &mut [f64], b: &[f64], q: &[f64]) {
    r.par_iter_mut()
        .with_min_len(MIN_LEN)
        .zip(b.par_iter())
        .zip(q.par_iter())
        .for_each(|((r, b), q)| *r = b - q);
}

/// `z ← d ⊙ r` (point Jacobi with the inverse diagonal `d`).
pub fn scale(z: &mut [f64], d: &[f64], r: &[f64]) {
    z.par_iter_mut()
        .with_min_len(MIN_LEN)
        .zip(r.par_iter().zip(d.par_iter()))
        .for_each(|(z, (r, m))| *z = m * r);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reduce::test_values::{in_pool, values};

    #[test]
    fn dot_is_bit_identical_for_any_thread_count() {
        let (a, b) = (values(100_003), values(100_004)[1..].to_vec());
        let one = in_pool(1, || dot(&a, &b).to_bits());
        for threads in [2, 3, 7] {
            for _ in 0..5 {
                assert_eq!(
                    in_pool(threads, || dot(&a, &b).to_bits()),
                    one,
                    "{threads} threads"
                );
            }
        }
        let exact: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
        let scale: f64 = a.iter().zip(&b).map(|(x, y)| (x * y).abs()).sum();
        assert!((f64::from_bits(one) - exact).abs() <= 1e-12 * scale);
        assert_eq!(dot(&[], &[]), 0.0);
        assert_eq!(norm(&[3.0, 4.0]), 5.0);
    }

    #[test]
    fn updates_are_the_element_wise_formulas() {
        let (x, z) = (values(9_000), values(9_001)[1..].to_vec());
        let (alpha, beta) = (0.37, -1.9);
        let mut y = z.clone();
        axpy(&mut y, -alpha, &x);
        let mut p = x.clone();
        xpby(&mut p, &z, beta);
        let mut r = vec![0.0; x.len()];
        difference(&mut r, &z, &x);
        let mut s = vec![0.0; x.len()];
        scale(&mut s, &z, &x);
        for i in 0..x.len() {
            assert_eq!(y[i].to_bits(), (z[i] - alpha * x[i]).to_bits());
            assert_eq!(p[i].to_bits(), (z[i] + beta * x[i]).to_bits());
            assert_eq!(r[i].to_bits(), (z[i] - x[i]).to_bits());
            assert_eq!(s[i].to_bits(), (z[i] * x[i]).to_bits());
        }
    }
}
