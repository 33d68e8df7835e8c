//! Surface tension by the density-gradient potential model (method.md §5): the attractive
//! pressure force `F^a` and the diffuse-interface force `F^G`, derived from
//! `U_A + U_G` (so `F^a + F^G = -∇(U_A + U_G)`).
//!
//! Deliberate difference from the reference (method.md §9.1): `a_j` in `F^G` is taken from the
//! type of `j` (`a_j = CofA_{t_j} K²`). The reference's `master` uses the type of `i`, which
//! makes the force non-conservative and breaks momentum between types with different σ.

use crate::particles::kernel::Kernels;
use crate::particles::neighbours::NeighborLists;
use crate::particles::MaterialTable;
use crate::Vector;
use rayon::prelude::*;

/// The surface-tension effect; holds its per-particle scratch.
#[derive(Debug, Clone, Default)]
pub struct SurfaceTension {
    /// Attractive pressure `P^a` of every particle (method.md §5).
    pub attractive_pressure: Vec<f64>,
}

impl SurfaceTension {
    /// `P^a_i = (A_i / l)(n^a_i - N_0a)` where `n^a_i < N_0a`, else 0 (method.md §5).
    pub fn update_attractive_pressure(
        &mut self,
        k: &Kernels,
        mats: &MaterialTable,
        types: &[u16],
        n_a: &[f64],
    ) {
        let l = k.spacing;
        self.attractive_pressure.clear();
        self.attractive_pressure
            .par_extend(n_a.par_iter().zip(types.par_iter()).map(|(na, t)| {
                let a = mats.cof_a[*t as usize];
                if *na < k.n0a {
                    a / l * (na - k.n0a)
                } else {
                    0.0
                }
            }));
    }

    /// Adds `F^a + F^G` (method.md §5) to the forces of the first `forces.len()` particles.
    /// Requires [`SurfaceTension::update_attractive_pressure`] for this step.
    pub fn add_forces<const D: usize>(
        &self,
        k: &Kernels,
        nl: &NeighborLists<D>,
        mats: &MaterialTable,
        types: &[u16],
        grad: &[Vector<D>],
        forces: &mut [Vector<D>],
    ) {
        let v = k.volume;
        let l = k.spacing;
        let rg = k.r_g();
        let cg = v / l * rg / k.r2g;
        let pa = &self.attractive_pressure;
        forces.par_iter_mut().enumerate().for_each(|(i, f)| {
            let ti = types[i];
            let ai = mats.a[ti as usize];
            let mut fa = Vector::<D>::zeros();
            let mut fg = Vector::<D>::zeros();
            for e in nl.within(i, k.r_a.max(rg)) {
                if e.r == 0.0 {
                    continue;
                }
                let j = e.j as usize;
                let tj = types[j];
                let eij = e.dx / e.r;
                let (bij, bji) = (mats.beta(ti, tj), mats.beta(tj, ti));
                if e.r < k.r_a {
                    fa += ((bij * pa[i] + bji * pa[j]) * k.dw_a(e.r)) * eij;
                }
                if e.r < rg {
                    let q = (mats.a[tj as usize] * bji) * grad[j] - (ai * bij) * grad[i];
                    fg += k.w_q(e.r, rg) * q + (q.dot(&e.dx) * k.dw_q(e.r, rg)) * eij;
                }
            }
            *f += v * fa - cg * fg;
        });
    }

    /// `U_A + U_G = Σ_k (A_k / 2l) min(n^a_k - N_0a, 0)² V + (a_k / 2l) |G_k|² V` over all
    /// particles, walls included (method.md §5, §7).
    pub fn energy<const D: usize>(
        k: &Kernels,
        mats: &MaterialTable,
        types: &[u16],
        n_a: &[f64],
        grad: &[Vector<D>],
        ghost: Option<&[bool]>,
    ) -> f64 {
        let l = k.spacing;
        let v = k.volume;
        crate::reduce::sum(types.len(), |i| {
            if ghost.is_some_and(|g| g[i]) {
                return 0.0;
            }
            let t = types[i] as usize;
            let dn = (n_a[i] - k.n0a).min(0.0);
            (mats.cof_a[t] * dn * dn + mats.a[t] * grad[i].norm_squared()) * v / (2.0 * l)
        })
    }
}

impl<const D: usize> super::Effect<D> for SurfaceTension {
    fn name(&self) -> &'static str {
        "surface_tension"
    }
    fn has_forces(&self) -> bool {
        true
    }
    fn add_forces(&mut self, s: &super::StepState<D>, f: &mut [Vector<D>]) {
        let types = &s.particles.type_id;
        self.update_attractive_pressure(s.kernels, s.materials, types, s.n_a);
        SurfaceTension::add_forces(self, s.kernels, s.neighbors, s.materials, types, s.grad, f);
    }
    fn energy_column(&self) -> Option<super::EnergyColumn> {
        Some(super::EnergyColumn::Surface)
    }
    fn energy(&self, s: &super::StepState<D>) -> f64 {
        let types = &s.particles.type_id;
        SurfaceTension::energy(s.kernels, s.materials, types, s.n_a, s.grad, s.ghost)
    }
}
