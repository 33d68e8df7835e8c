//! The divergence measure of the bulk-viscosity term (method.md §3.1 `D_k`): as published, or
//! with each neighbourhood's second moment made isotropic ([`BulkDivergence`]).

use crate::particles::kernel::{BulkDivergence, Kernels};
use crate::particles::neighbours::NeighborLists;
use crate::Vector;
use nalgebra::{DMatrix, SMatrix};
use rayon::prelude::*;

/// Per centre `k`, the matrix `L_k` that turns the plain coefficient `g_kj e_kj` of
/// `D_k = Σ_j g_kj e_kj·(u_k − u_j)` into the isotropic one (`L_k = I` for
/// [`BulkDivergence::Plain`], stored as nothing).
#[derive(Debug, Clone, Default)]
pub struct DivergenceMetric {
    dim: usize,
    /// `dim × dim` column-major entries per particle; empty for the plain measure.
    l: Vec<f64>,
}

impl DivergenceMetric {
    /// Recomputes `L_k` for every particle from its `R_P` neighbours.
    pub fn update<const D: usize>(&mut self, k: &Kernels, nl: &NeighborLists<D>, n: usize) {
        self.dim = D;
        self.l.clear();
        if k.divergence == BulkDivergence::Plain {
            return;
        }
        self.l.resize(n * D * D, 0.0);
        self.l
            .par_chunks_mut(D * D)
            .enumerate()
            .for_each(|(i, out)| {
                let mut b = SMatrix::<f64, D, D>::zeros();
                for e in nl.within(i, k.r_p) {
                    if e.r > 0.0 {
                        b += (-k.dw_q(e.r, k.r_p) / e.r) * e.dx * e.dx.transpose();
                    }
                }
                out.copy_from_slice(isotropic_metric(&b).as_slice());
            });
    }

    /// True when it holds a matrix for each of `n` particles, or is the plain measure.
    pub fn covers(&self, n: usize) -> bool {
        self.l.is_empty() || self.l.len() == n * self.dim * self.dim
    }

    /// True for the plain (published) measure.
    pub fn is_plain(&self) -> bool {
        self.l.is_empty()
    }

    /// `L_k c`: the coefficient `c` of centre `k`'s divergence in the measure in force.
    #[inline]
    pub fn apply<const D: usize>(&self, centre: usize, c: Vector<D>) -> Vector<D> {
        if self.l.is_empty() {
            return c;
        }
        let m =
            SMatrix::<f64, D, D>::from_column_slice(&self.l[centre * D * D..(centre + 1) * D * D]);
        m * c
    }
}

/// `L = (tr B / d) B⁻¹` with `B`'s eigenvalues clamped below at a quarter of their mean
/// ([`BulkDivergence::Isotropic`]); the identity for a neighbourhood without neighbours.
pub fn isotropic_metric<const D: usize>(b: &SMatrix<f64, D, D>) -> SMatrix<f64, D, D> {
    let mean = b.trace() / D as f64;
    if mean.is_nan() || mean <= 0.0 {
        return SMatrix::identity();
    }
    let clamp = |v: f64| mean / v.max(0.25 * mean);
    // fixed-size decompositions for 2D and 3D (no allocation per particle)
    match D {
        2 => {
            let mut e = nalgebra::Matrix2::from_column_slice(b.as_slice()).symmetric_eigen();
            e.eigenvalues.apply(|v| *v = clamp(*v));
            SMatrix::from_column_slice(e.recompose().as_slice())
        }
        3 => {
            let mut e = nalgebra::Matrix3::from_column_slice(b.as_slice()).symmetric_eigen();
            e.eigenvalues.apply(|v| *v = clamp(*v));
            SMatrix::from_column_slice(e.recompose().as_slice())
        }
        _ => {
            let mut e = DMatrix::from_column_slice(D, D, b.as_slice()).symmetric_eigen();
            e.eigenvalues.apply(|v| *v = clamp(*v));
            SMatrix::from_column_slice(e.recompose().as_slice())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::particles::neighbours::{BoxGeometry, NeighborLists};

    /// A square lattice of `n × n` particles, jittered by `jitter · l` (a fixed pseudo-random
    /// sequence), and the plain and isotropic divergences of `u = A x` at the interior ones.
    fn divergences(jitter: f64, a: [[f64; 2]; 2]) -> Vec<(f64, f64)> {
        let l = 0.1;
        let n = 14;
        let k = Kernels::new(2, l, 3.5, 1.75, 3.5).with_bulk_divergence(BulkDivergence::Isotropic);
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let x: Vec<Vector<2>> = (0..n * n)
            .map(|m| {
                let (i, j) = ((m % n) as f64, (m / n) as f64);
                Vector::<2>::new((i + jitter * rnd()) * l, (j + jitter * rnd()) * l)
            })
            .collect();
        let u: Vec<Vector<2>> = x
            .iter()
            .map(|p| {
                Vector::<2>::new(
                    a[0][0] * p[0] + a[0][1] * p[1],
                    a[1][0] * p[0] + a[1][1] * p[1],
                )
            })
            .collect();
        let geom = BoxGeometry::<2> {
            min: Vector::<2>::new(-1.0, -1.0),
            max: Vector::<2>::new(n as f64 * l + 1.0, n as f64 * l + 1.0),
            periodic: [false; 2],
        };
        let mut nl = NeighborLists::<2>::default();
        nl.build(&geom, &x, k.r_max);
        let mut metric = DivergenceMetric::default();
        metric.update(&k, &nl, x.len());
        let interior = |m: usize| {
            let (i, j) = (m % n, m / n);
            (3..n - 3).contains(&i) && (3..n - 3).contains(&j)
        };
        (0..x.len())
            .filter(|&m| interior(m))
            .map(|m| {
                let (mut plain, mut iso) = (0.0, 0.0);
                for e in nl.within(m, k.r_p) {
                    if e.r > 0.0 {
                        let c = (-k.dw_q(e.r, k.r_p) / e.r) * e.dx;
                        let du = u[m] - u[e.j as usize];
                        plain += c.dot(&du);
                        iso += metric.apply(m, c).dot(&du);
                    }
                }
                (plain, iso)
            })
            .collect()
    }

    #[test]
    fn the_metric_is_the_identity_on_the_lattice() {
        let shear = [[0.0, 1.0], [0.0, 0.0]];
        for (plain, iso) in divergences(0.0, shear) {
            assert!(plain.abs() < 1e-9 && iso.abs() < 1e-9, "{plain} {iso}");
        }
        // and a compression reads the same in both measures
        for (plain, iso) in divergences(0.0, [[1.0, 0.0], [0.0, 1.0]]) {
            assert!((plain - iso).abs() < 1e-9 * plain.abs(), "{plain} {iso}");
        }
    }

    #[test]
    fn divergence_free_linear_fields_read_zero_on_a_jittered_set() {
        let expansion = divergences(0.3, [[1.0, 0.0], [0.0, 1.0]]);
        let scale = expansion.iter().map(|v| v.1.abs()).fold(0.0, f64::max);
        assert!(scale > 0.0);
        // a pure shear, a simple shear and a rigid rotation
        for a in [
            [[1.0, 0.0], [0.0, -1.0]],
            [[0.0, 1.0], [0.0, 0.0]],
            [[0.0, -1.0], [1.0, 0.0]],
        ] {
            let d = divergences(0.3, a);
            let plain = d.iter().map(|v| v.0.abs()).fold(0.0, f64::max);
            let iso = d.iter().map(|v| v.1.abs()).fold(0.0, f64::max);
            // the plain measure reads a shear as divergence; the isotropic one does not
            assert!(iso < 1e-9 * scale, "isotropic {iso} against {scale}");
            if a[0][1] != -a[1][0] {
                assert!(plain > 0.05 * scale, "plain {plain} against {scale}");
            }
        }
    }

    /// `L B = (tr B / d) I` for a well-conditioned `B`, in 2D and 3D (the fixed-size paths).
    #[test]
    fn the_metric_inverts_the_anisotropy_in_2d_and_3d() {
        let b2 = SMatrix::<f64, 2, 2>::new(1.2, 0.3, 0.3, 0.9);
        let l2 = isotropic_metric(&b2);
        assert!(
            (l2 * b2 - SMatrix::<f64, 2, 2>::identity() * 1.05).norm() < 1e-12,
            "{l2}"
        );
        let b3 = SMatrix::<f64, 3, 3>::new(1.1, 0.2, -0.1, 0.2, 0.9, 0.05, -0.1, 0.05, 1.0);
        let l3 = isotropic_metric(&b3);
        assert!(
            (l3 * b3 - SMatrix::<f64, 3, 3>::identity() * 1.0).norm() < 1e-12,
            "{l3}"
        );
        assert!((l3 - l3.transpose()).norm() < 1e-14, "L is symmetric");
    }

    #[test]
    fn one_sided_neighbourhoods_are_amplified_at_most_four_times() {
        let b = SMatrix::<f64, 2, 2>::new(1.0, 0.0, 0.0, 1e-6);
        let l = isotropic_metric(&b);
        let mean = 0.5 * (1.0 + 1e-6);
        assert!(
            (l[(1, 1)] - 4.0).abs() < 1e-9 && (l[(0, 0)] - mean).abs() < 1e-9,
            "{l}"
        );
    }
}
