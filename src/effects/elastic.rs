//! The elastic force of a separate elastic kernel: `F_i = -V Σ_k (-w_e'(r_ik)) (π_i + π_k) e_ik`
//! with `π_k = κ_k ε_k⁺`, the exact negative gradient of `U_el = Σ_k ½ κ_k (ε_k⁺)² V` when `ε` is
//! measured with `w_e` (method.md §7, with `w_e` in place of `w_p`), and the particle-scale
//! stabiliser `U_s` of [`Kernels::with_elastic_stabiliser`].

use crate::particles::kernel::Kernels;
use crate::particles::neighbours::NeighborLists;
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

/// Adds the published elastic pressure `κ_k ε_k⁺` of every particle, walls included, to `out`
/// (the explicit pressures of the velocity system's right-hand side, method.md §3.2).
pub fn add_published_pressure<const D: usize>(
    p: &Particles<D>,
    mats: &MaterialTable,
    strain: &[f64],
    out: &mut [f64],
) {
    out.par_iter_mut().enumerate().for_each(|(i, o)| {
        *o += mats.bulk_modulus[p.type_id[i] as usize] * strain[i].max(0.0);
    });
}

/// The pressures of a separate elastic kernel: `pi` acting through `w_e`, `pi_p` through `w_p`.
///
/// Every particle `k`, walls included: `π_k = κ_k ε_e,k⁺` through `w_e`, and with the
/// stabiliser `U_s,k = ½ α κ_k (ε_P,k⁺ − c ε_e,k⁺)² V` ([`Kernels::with_elastic_stabiliser`]):
/// with `s_k = α κ_k (ε_P⁺ − c ε_e⁺)`, `∂U_s,k/∂x = V s_k (H(ε_P,k) ∂ε_P,k − c H(ε_e,k) ∂ε_e,k)`,
/// so `π_k` loses `c s_k H(ε_e,k)` and `pi_p[k]` is `s_k H(ε_P,k)`.
///
/// Tried and rejected (issue 14): walls on the published potential `½ κ (ε_P⁺)² V` alone,
/// whose `w_p` neighbourhood is complete in a wall of two layers. The mixed kernels at the wall
/// face made the quick E3 tank worse (rms / max 1.4 % / 4.6 % against 0.8 % / 3.2 %).
pub fn own_kernel_pressures<const D: usize>(
    k: &Kernels,
    p: &Particles<D>,
    mats: &MaterialTable,
    strain_e: &[f64],
    strain_p: &[f64],
    pi: &mut Vec<f64>,
    pi_p: &mut Vec<f64>,
) {
    pi.clear();
    pi_p.clear();
    if k.stabiliser == 0.0 {
        // no stabiliser: `pi_p` stays empty and `strain_p` is not read (nor computed)
        elastic_pressure(p, mats, strain_e, pi);
        return;
    }
    // in place: the buffers are the step's, reused from one step to the next
    pi.resize(p.len(), 0.0);
    pi_p.resize(p.len(), 0.0);
    pi.par_iter_mut()
        .zip(pi_p.par_iter_mut())
        .enumerate()
        .for_each(|(i, (pi_i, pp_i))| {
            let kappa = mats.bulk_modulus[p.type_id[i] as usize];
            let (ee, ep) = (strain_e[i], strain_p[i]);
            let s = k.stabiliser * kappa * stabiliser_strain(k, ee, ep);
            *pi_i = kappa * ee.max(0.0) - if ee > 0.0 { k.stabiliser_c * s } else { 0.0 };
            *pp_i = if ep > 0.0 { s } else { 0.0 };
        });
}

/// Energy of a separate elastic kernel over all particles: `Σ ½ κ (ε_e⁺)² V` plus the
/// stabiliser's `U_s` (see [`own_kernel_pressures`]).
pub fn own_kernel_energy<const D: usize>(
    k: &Kernels,
    p: &Particles<D>,
    mats: &MaterialTable,
    strain_e: &[f64],
    strain_p: &[f64],
    ghost: Option<&[bool]>,
) -> f64 {
    let v = k.volume;
    crate::reduce::sum(strain_e.len(), |i| {
        if ghost.is_some_and(|g| g[i]) {
            return 0.0;
        }
        let kappa = mats.bulk_modulus[p.type_id[i] as usize];
        let ee = strain_e[i];
        let stab = if k.stabiliser > 0.0 {
            k.stabiliser * stabiliser_strain(k, ee, strain_p[i]).powi(2)
        } else {
            0.0
        };
        0.5 * kappa * (ee.max(0.0).powi(2) + stab) * v
    })
}

/// The stabiliser's strain `ε_P⁺ − c ε_e⁺` of particle `i` (see [`Kernels::with_elastic_stabiliser`]).
#[inline]
pub fn stabiliser_strain(k: &Kernels, strain_e: f64, strain_p: f64) -> f64 {
    strain_p.max(0.0) - k.stabiliser_c * strain_e.max(0.0)
}

/// Adds the elastic force of pressures `pi` (from [`elastic_pressure`]) to the fluid forces.
pub fn add_elastic_forces<const D: usize>(
    k: &Kernels,
    nl: &NeighborLists<D>,
    pi: &[f64],
    forces: &mut [Vector<D>],
) {
    add_pair_forces(k, nl, k.r_e, |r| k.dw_e(r), pi, forces);
}

/// Adds the force through `w_p` of pressures `pi_p` (from [`own_kernel_pressures`]) to the
/// fluid forces; nothing when `pi_p` is empty (no stabiliser).
pub fn add_narrow_kernel_forces<const D: usize>(
    k: &Kernels,
    nl: &NeighborLists<D>,
    pi_p: &[f64],
    forces: &mut [Vector<D>],
) {
    if pi_p.is_empty() {
        return;
    }
    add_pair_forces(k, nl, k.r_p, |r| k.dw_q(r, k.r_p), pi_p, forces);
}

/// The elastic part of particle `i`'s pressure for a separate elastic kernel: its virial
/// `−(1/2d) Σ_j [(π_i + π_j) w_e'(r) + (a_i + a_j) w_p'(r)] r` over `γ_e`, with `π` the elastic
/// pressures (stabiliser included) and `a` the stabiliser's pressures acting through `w_p`
/// (empty without it), both from [`own_kernel_pressures`].
/// For a uniform state it is `κ ε_e⁺` (the stabiliser's two parts cancel by the choice of `c`);
/// where the state varies within `R_E`, as in the rows under a free surface, it is the local
/// mean stress the pair forces exert, not a value read off one particle's strain.
pub fn virial_pressure<const D: usize>(
    k: &Kernels,
    nl: &NeighborLists<D>,
    pi: &[f64],
    pi_p: &[f64],
    i: usize,
) -> f64 {
    let mut s = 0.0;
    for e in nl.within(i, k.r_e) {
        if e.r > 0.0 {
            let j = e.j as usize;
            s += (pi[i] + pi[j]) * k.dw_e(e.r) * e.r;
            if !pi_p.is_empty() && e.r <= k.r_p {
                s += (pi_p[i] + pi_p[j]) * k.dw_q(e.r, k.r_p) * e.r;
            }
        }
    }
    -s / (2.0 * D as f64 * k.elastic_virial)
}

/// `F_i -= V Σ_{r ≤ radius} (-w'(r)) (π_i + π_k) / r · dx`: the negative gradient of
/// `Σ_k V π_k Σ_j w(r_kj)` at fixed `π` (pairwise and central).
fn add_pair_forces<const D: usize>(
    k: &Kernels,
    nl: &NeighborLists<D>,
    radius: f64,
    dw: impl Fn(f64) -> f64 + Sync,
    pi: &[f64],
    forces: &mut [Vector<D>],
) {
    let v = k.volume;
    forces.par_iter_mut().enumerate().for_each(|(i, fi)| {
        for e in nl.within(i, radius) {
            if e.r > 0.0 {
                let g = -dw(e.r);
                *fi -= (v * g * (pi[i] + pi[e.j as usize]) / e.r) * e.dx;
            }
        }
    });
}

/// The elastic force `−∂U_el/∂x` as an effect. With the published kernel (method.md §7) the
/// step hands `κ ε⁺` to the velocity system's right-hand side (`system::assembly`), so the
/// force is added only where the forces are checked against the energy; with an own elastic
/// kernel ([`Kernels::with_gaussian_elastic_kernel`]) it is explicit in the step. It is always
/// in the effect list, for the `elastic` energy column.
#[derive(Debug, Clone)]
pub struct ElasticForce {
    /// An own elastic kernel: the force is explicit.
    explicit: bool,
    /// Some κ > 0 (what `check` lists).
    active: bool,
    /// `κ ε⁺` per particle, reused from step to step.
    pressure: Vec<f64>,
    /// The stabiliser's pressures acting through `w_p` (stabiliser only).
    stabiliser_pressure: Vec<f64>,
}

impl ElasticForce {
    /// The elastic force of kernels `k`; `active`: some κ > 0.
    pub fn new(k: &Kernels, active: bool) -> Self {
        ElasticForce {
            explicit: k.elastic != crate::particles::kernel::ElasticKernel::Pressure,
            active,
            pressure: vec![],
            stabiliser_pressure: vec![],
        }
    }
}

impl<const D: usize> super::Effect<D> for ElasticForce {
    fn name(&self) -> &'static str {
        "elasticity"
    }
    fn stage(&self) -> &'static str {
        "elastic"
    }
    fn is_active(&self) -> bool {
        self.active
    }
    fn has_forces(&self) -> bool {
        true
    }
    fn forces_in_step(&self) -> bool {
        self.explicit
    }
    /// With the published kernel, `κ ε⁺` joins the explicit pressures of the velocity
    /// system's right-hand side instead of an explicit force.
    fn add_explicit_pressure(&self, s: &super::StepState<D>, p: &mut [f64]) {
        if !self.explicit {
            add_published_pressure(s.particles, s.materials, s.strain, p);
        }
    }
    /// `-V C (κ ε⁺)` with the published kernel (method.md §7), else the forces of
    /// [`own_kernel_pressures`].
    fn add_forces(&mut self, s: &super::StepState<D>, f: &mut [Vector<D>]) {
        let (k, p, m, nl) = (s.kernels, s.particles, s.materials, s.neighbors);
        let (pi, pi_p) = (&mut self.pressure, &mut self.stabiliser_pressure);
        if !self.explicit {
            elastic_pressure(p, m, s.strain, pi);
        } else {
            own_kernel_pressures(k, p, m, s.strain, s.strain_p, pi, pi_p);
            add_narrow_kernel_forces(k, nl, pi_p, f);
        }
        add_elastic_forces(k, nl, pi, f);
    }
    fn energy_column(&self) -> Option<super::EnergyColumn> {
        Some(super::EnergyColumn::Elastic)
    }
    /// `Σ ½ κ (ε⁺)² V` over all particles (method.md §7); with an own elastic kernel,
    /// [`own_kernel_energy`] (the stabiliser's `U_s` included).
    fn energy(&self, s: &super::StepState<D>) -> f64 {
        let (p, m, e) = (s.particles, s.materials, s.strain);
        if self.explicit {
            own_kernel_energy(s.kernels, p, m, e, s.strain_p, s.ghost)
        } else {
            let v = s.kernels.volume;
            let (t, k) = (&p.type_id, &m.bulk_modulus);
            crate::reduce::sum(e.len(), |i| {
                if s.counts(i) {
                    0.5 * k[t[i] as usize] * e[i].max(0.0).powi(2) * v
                } else {
                    0.0
                }
            })
        }
    }
}
