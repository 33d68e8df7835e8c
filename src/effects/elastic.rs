//! The elastic force of a separate elastic kernel: `F_i = -V Σ_k (-w_e'(r_ik)) (π_i + π_k) e_ik`
//! with `π_k = κ_k ε_k⁺`, the exact negative gradient of `U_el = Σ_k ½ κ_k (ε_k⁺)² V` when `ε` is
//! measured with `w_e` (method.md §7, with `w_e` in place of `w_p`).

use crate::kernel::Kernels;
use crate::neighbors::NeighborLists;
use crate::particles::{MaterialTable, Particles};
use crate::Vector;
use rayon::prelude::*;

/// Elastic pressures `π_k = κ_k ε_k⁺` of every particle, walls included.
pub fn elastic_pressure<const D: usize>(
    p: &Particles<D>,
    mats: &MaterialTable,
    strain: &[f64],
    out: &mut Vec<f64>,
) {
    out.clear();
    out.par_extend(
        (0..p.len())
            .into_par_iter()
            .map(|i| mats.bulk_modulus[p.type_id[i] as usize] * strain[i].max(0.0)),
    );
}

/// Adds the elastic force of pressures `pi` (from [`elastic_pressure`]) to the fluid forces.
pub fn add_elastic_forces<const D: usize>(
    k: &Kernels,
    nl: &NeighborLists<D>,
    pi: &[f64],
    forces: &mut [Vector<D>],
) {
    let v = k.volume;
    forces.par_iter_mut().enumerate().for_each(|(i, fi)| {
        for e in nl.within(i, k.r_e) {
            if e.r > 0.0 {
                let g = -k.dw_e(e.r);
                *fi -= (v * g * (pi[i] + pi[e.j as usize]) / e.r) * e.dx;
            }
        }
    });
}
