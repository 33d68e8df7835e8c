//! The repulsive core (opt-in, `kernel.core`): a short-range pair potential that keeps two
//! particles from sitting closer than `r_c` (a fraction of the spacing), treated linearly
//! implicitly so that its stiffness sets no time-step limit (only the closing speed of a pair
//! does, below).
//!
//! `U_c = Σ_{pairs r < r_c} ½ κ_c,ij V (1 − r/r_c)²` with `κ_c,ij = β min(κ_i, κ_j)` over
//! fluid–fluid and fluid–wall pairs (wall–wall pairs move rigidly or not at all).
//!
//! **Why (issue 14).** The Gaussian elastic kernel carries the pressure without the shear
//! stiffness of `w_p`, but its transform at the particle wavenumber is about `e^{−π²}` of its
//! mean: particle-scale rearrangements cost no elastic energy. In a flowing gas they drift into
//! pairs (Hysing 1 at 25 particles per diameter: 30 % of the gas particles within 0.7 l of a
//! neighbour at t = 0.7, from the interface inwards, with or without surface tension) until the
//! run fails. A damping (the bulk term, any `D_k`) only slows such a drift; it takes a restoring
//! potential. `U_c` is zero on any lattice whose nearest neighbours are farther than `r_c`, so it
//! adds no stress and no shear stiffness to a resting or hydrostatically compressed tank, whatever
//! the depth; it acts only on the close pairs that disorder makes.
//!
//! **Measured: a tool, not the fix** (docs/validation/lattice-rigidity.md §7). With the Gaussian
//! and the isotropic divergence, `core = 0.01` keeps Hysing 1 at 25 per diameter alive to t = 3
//! (no particle lost, area drift 5.8e-4) and leaves the resting tank E3 unchanged, but the pairs
//! it holds at `r_c` resist the flow: v_c is 0.185 / 0.204 / 0.126 at t = 0.5 / 1 / 2 against
//! Hysing's 0.196 / 0.241 / 0.198, and the forced disk loses 3 %.
//!
//! **Decision: linearly implicit, with a margin.** The force `−∇U_c` at `x^n` is explicit, and
//! its Gauss–Newton Hessian along the pair inside the core, `K = κ_c V / r_c² e eᵀ`, sets a
//! pair damping `c = ½ Δt κ_c / r_c²` per volume in the velocity matrix for every pair closer
//! than the damping radius `r_d = 1.2 r_c` ([`DAMPING_REACH`]), not only `r_c`. Method.md §7's
//! remainder of the pair's step, at most `½ Δt² K (e·u_ij)²` (exactly that for a pair that
//! stays inside, where `U_c` is quadratic along the pair; less for one that enters), is then
//! equal to or below the damping's dissipation `Δt c V (e·u_ij)²`, the same margin as method.md
//! §7's rule `κ Δt ≤ 2 λ`: inside the core, and for a pair that enters it during the step,
//! which a damping at `r_c` alone would miss: the pair would gain `½ K δ²` for its whole first
//! penetration `δ` (`tests/repulsive_core.rs`: a stiff collision gains 36 times its energy so,
//! a soft one 17 %; with half this `c` the soft one still gains 3 %). So the energy bound holds at any stiffness and any `Δt`
//! while no pair closes by more than `r_d − r_c = 0.2 r_c` in one step (`check` prints the
//! relative speed that means); in Hysing 1 at 25 per diameter, with fluid speeds up to 0.4 m/s,
//! a pair closes by at most 0.05 r_c per step. `r_d` stays below a spacing, so the resting lattice feels no damping
//! either. The matrix stays SPD; the damping vanishes with `Δt` and is reported with the
//! implicit-Euler damping (`damping_numerical`). Forces are central and pairwise: momentum and
//! angular momentum are conserved.

use crate::particles::kernel::Kernels;
use crate::particles::neighbours::NeighborLists;
use crate::particles::{MaterialTable, Particles};
use crate::system::{add_pair_term, for_each_row, Partner, VelocitySystem};
use crate::Vector;
use rayon::prelude::*;

pub use crate::particles::kernel::CORE_DAMPING_REACH as DAMPING_REACH;

/// The repulsive core of [`Kernels::core`] and [`Kernels::r_core`] (module doc).
#[derive(Debug, Clone, Copy)]
pub struct RepulsiveCore {
    /// `β`: the core's stiffness as a fraction of the smaller `κ` of the pair.
    pub beta: f64,
    /// Its radius `r_c` (m).
    pub r_c: f64,
}

/// The core's energy flows of one step (J, J/m in 2D), all with the factor `Δt V`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CoreFlows {
    /// `Uᵀ K_c U` of the assembled blocks (fluid unknowns only).
    pub quadratic_form: f64,
    /// Its dissipation `Σ_pairs c (e·(u_i − u_j))²` with the walls' velocities.
    pub dissipation: f64,
    /// Work of moving walls `Σ_fluid–wall c (e·(W − U))(e·W)`.
    pub wall_work: f64,
}

impl RepulsiveCore {
    /// The core of kernels `k`, if switched on.
    pub fn of(k: &Kernels) -> Option<Self> {
        (k.core > 0.0).then_some(RepulsiveCore {
            beta: k.core,
            r_c: k.r_core,
        })
    }

    #[inline]
    fn stiffness(&self, mats: &MaterialTable, ti: u16, tj: u16) -> f64 {
        let kappa = |t: u16| mats.bulk_modulus[t as usize];
        self.beta * kappa(ti).min(kappa(tj))
    }

    /// The damping radius `r_d = 1.2 r_c` (module doc).
    pub fn damping_radius(&self) -> f64 {
        DAMPING_REACH * self.r_c
    }

    /// The close pairs of fluid particle `i`: `(j, κ_c, neighbour entry)` with `0 < r < radius`.
    fn pairs<'a, const D: usize>(
        &'a self,
        nl: &'a NeighborLists<D>,
        p: &'a Particles<D>,
        mats: &'a MaterialTable,
        i: usize,
        radius: f64,
    ) -> impl Iterator<Item = (usize, f64, &'a crate::particles::neighbours::Neighbor<D>)> + 'a
    {
        let ti = p.type_id[i];
        nl.within(i, radius)
            .iter()
            .filter(|e| e.r > 0.0)
            .map(move |e| {
                let j = e.j as usize;
                (j, self.stiffness(mats, ti, p.type_id[j]), e)
            })
            .filter(|(_, kc, _)| *kc > 0.0)
    }

    /// `U_c` (module doc): each fluid pair once, each fluid–wall pair once.
    pub fn energy<const D: usize>(
        &self,
        k: &Kernels,
        nl: &NeighborLists<D>,
        p: &Particles<D>,
        mats: &MaterialTable,
    ) -> f64 {
        let nf = p.n_fluid;
        let v = k.volume;
        crate::reduce::sum(nf, |i| {
            self.pairs(nl, p, mats, i, self.r_c)
                .map(|(j, kc, e)| {
                    let half = if j < nf { 0.5 } else { 1.0 };
                    half * 0.5 * kc * v * (1.0 - e.r / self.r_c).powi(2)
                })
                .sum()
        })
    }

    /// Adds `−∇U_c` to the fluid forces: `F_i = Σ_j κ_c V / r_c (1 − r/r_c) (x_i − x_j)/r`.
    pub fn add_forces<const D: usize>(
        &self,
        k: &Kernels,
        nl: &NeighborLists<D>,
        p: &Particles<D>,
        mats: &MaterialTable,
        forces: &mut [Vector<D>],
    ) {
        let v = k.volume;
        forces.par_iter_mut().enumerate().for_each(|(i, fi)| {
            for (_, kc, e) in self.pairs(nl, p, mats, i, self.r_c) {
                *fi -= (kc * v / self.r_c * (1.0 - e.r / self.r_c) / e.r) * e.dx;
            }
        });
    }

    /// The pair damping coefficient `c = ½ Δt κ_c / r_c²` (per volume; module doc).
    #[inline]
    fn damping(&self, kc: f64, dt: f64) -> f64 {
        0.5 * dt * kc / (self.r_c * self.r_c)
    }

    /// Adds the linearised-implicit blocks `c e eᵀ` of every pair within `r_d` to the velocity
    /// matrix and, for a wall partner, `c (e·W_j) e` to the right-hand side. The pattern covers
    /// them (`r_d` < one spacing < `R_V`).
    pub fn add_damping<const D: usize>(
        &self,
        nl: &NeighborLists<D>,
        p: &Particles<D>,
        mats: &MaterialTable,
        dt: f64,
        sys: &mut VelocitySystem,
    ) {
        let nf = p.n_fluid;
        for_each_row::<D, _>(sys, |i, slots, cols, vals, rhs| {
            let reach = self.damping_radius();
            let mut close = self.pairs(nl, p, mats, i, reach).peekable();
            if close.peek().is_none() {
                return;
            }
            slots.load(cols);
            let pos = |j: usize| slots.slot(cols, j, "the pattern covers the core (r_c < R_V)");
            let di = pos(i);
            for (j, kc, e) in close {
                // c e eᵀ = c / r² x xᵀ
                let c = self.damping(kc, dt) / (e.r * e.r);
                let partner = if j < nf {
                    Partner::Fluid(pos(j))
                } else {
                    Partner::Wall(&p.u[j])
                };
                add_pair_term(vals, rhs, di, partner, c, &e.dx);
            }
        });
    }

    /// The core's part of one step's energy flows ([`CoreFlows`]): `u_new` is the solution
    /// (component `r` of fluid particle `i` at `D i + r`), `p.u` holds the walls' velocities.
    pub fn flows<const D: usize>(
        &self,
        k: &Kernels,
        nl: &NeighborLists<D>,
        p: &Particles<D>,
        mats: &MaterialTable,
        u_new: &[f64],
        dt: f64,
    ) -> CoreFlows {
        let nf = p.n_fluid;
        let fluid = |i: usize| Vector::<D>::from_fn(|r, _| u_new[i * D + r]);
        let [form, diss, work] = crate::reduce::sums(nf, |i| {
            let ui = fluid(i);
            let mut s = [0.0; 3];
            for (j, kc, e) in self.pairs(nl, p, mats, i, self.damping_radius()) {
                let c = self.damping(kc, dt) / (e.r * e.r);
                if j < nf {
                    // each fluid pair is seen from both ends
                    let x_du = e.dx.dot(&(ui - fluid(j)));
                    s[0] += 0.5 * c * x_du * x_du;
                    s[1] += 0.5 * c * x_du * x_du;
                } else {
                    let (x_u, x_w) = (e.dx.dot(&ui), e.dx.dot(&p.u[j]));
                    s[0] += c * x_u * x_u;
                    s[1] += c * (x_u - x_w) * (x_u - x_w);
                    s[2] += c * (x_w - x_u) * x_w;
                }
            }
            s
        });
        let dtv = dt * k.volume;
        CoreFlows {
            quadratic_form: dtv * form,
            dissipation: dtv * diss,
            wall_work: dtv * work,
        }
    }
}

impl<const D: usize> super::Effect<D> for RepulsiveCore {
    fn name(&self) -> &'static str {
        "repulsive_core"
    }
    fn has_forces(&self) -> bool {
        true
    }
    fn add_forces(&mut self, s: &super::StepState<D>, f: &mut [Vector<D>]) {
        RepulsiveCore::add_forces(self, s.kernels, s.neighbors, s.particles, s.materials, f);
    }
    fn energy_column(&self) -> Option<super::EnergyColumn> {
        Some(super::EnergyColumn::Elastic)
    }
    /// `U_c`, reported with the elastic energy.
    fn energy(&self, s: &super::StepState<D>) -> f64 {
        RepulsiveCore::energy(self, s.kernels, s.neighbors, s.particles, s.materials)
    }
    fn add_to_system(
        &self,
        s: &super::StepState<D>,
        dt: f64,
        sys: &mut VelocitySystem,
    ) -> Option<&'static str> {
        self.add_damping(s.neighbors, s.particles, s.materials, dt, sys);
        Some("assembly/core")
    }
    /// The matrix's `K` holds the core's damping: move it from `viscous` to `damping`.
    fn adjust_flows(
        &self,
        s: &super::StepState<D>,
        u_new: &[f64],
        dt: f64,
        f: &mut crate::system::EnergyFlows,
    ) {
        let core = self.flows(s.kernels, s.neighbors, s.particles, s.materials, u_new, dt);
        f.viscous -= core.quadratic_form;
        f.damping += core.dissipation;
        f.wall_work += core.wall_work;
    }
}
