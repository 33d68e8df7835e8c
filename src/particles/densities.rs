//! Number densities of method.md §2 step 7: volumetric strain `ε`, and for surface tension the
//! attractive number density `n^a` and the density-gradient vector `G`.

use crate::particles::kernel::Kernels;
use crate::particles::neighbours::NeighborLists;
use crate::particles::MaterialTable;
use crate::Vector;
use rayon::prelude::*;

/// Volumetric strain `ε_i = Σ_{r ≤ R_E} w_e(r_ij) - N_0e` for every particle (no β); with the
/// published elastic kernel this is method.md §2 step 7's `Σ_{r ≤ R_P} w_p(r_ij) - N_0p`.
/// Coincident particles (`r = 0`) count here although force sums skip them (method.md §9.8).
pub fn volumetric_strain<const D: usize>(k: &Kernels, nl: &NeighborLists<D>, out: &mut Vec<f64>) {
    let n = nl.len();
    out.clear();
    out.par_extend(
        (0..n)
            .into_par_iter()
            .map(|i| nl.within(i, k.r_e).iter().map(|e| k.w_e(e.r)).sum::<f64>() - k.n0e),
    );
}

/// The published strain `ε_P,i = Σ_{r ≤ R_P} w_p(r_ij) - N_0p` for every particle, which the
/// stabiliser of a separate elastic kernel compares with `ε_e` (`Kernels::with_elastic_stabiliser`).
pub fn pressure_kernel_strain<const D: usize>(
    k: &Kernels,
    nl: &NeighborLists<D>,
    out: &mut Vec<f64>,
) {
    let n = nl.len();
    out.clear();
    out.par_extend((0..n).into_par_iter().map(|i| {
        nl.within(i, k.r_p)
            .iter()
            .map(|e| k.w_q(e.r, k.r_p))
            .sum::<f64>()
            - k.n0p
    }));
}

/// `n^a_i = Σ β_{t_i t_j} w_a(r_ij)` and `G_i = (R_G / R_2g) Σ β_{t_i t_j} w_g(r_ij) x_ij` for every
/// particle, walls included (method.md §2 step 7).
pub fn surface_densities<const D: usize>(
    k: &Kernels,
    nl: &NeighborLists<D>,
    types: &[u16],
    mats: &MaterialTable,
    n_a: &mut Vec<f64>,
    grad: &mut Vec<Vector<D>>,
) {
    let n = nl.len();
    let scale = k.r_g() / k.r2g;
    let rg = k.r_g();
    n_a.resize(n, 0.0);
    grad.resize(n, Vector::<D>::zeros());
    n_a.par_iter_mut()
        .zip(grad.par_iter_mut())
        .enumerate()
        .for_each(|(i, (na_i, g_i))| {
            let ti = types[i];
            let mut na = 0.0;
            let mut g = Vector::<D>::zeros();
            for e in nl.within(i, k.r_a.max(rg)) {
                let b = mats.beta(ti, types[e.j as usize]);
                if b == 0.0 {
                    continue;
                }
                na += b * k.w_a(e.r);
                g += (b * k.w_q(e.r, rg)) * e.dx;
            }
            *na_i = na;
            *g_i = scale * g;
        });
}
