//! Assembly of the implicit velocity system `A U = b` (method.md §3.2).
//!
//! `A = M + K + C Λ Cᵀ` with `d × d` blocks; the block pattern of row `i` is `i` and every fluid
//! neighbour within `R_max` (which covers both `R_V` and the `2 R_P` reach of `C Λ Cᵀ`). The
//! `C Λ Cᵀ` blocks are formed row by row from the centre particles `k ∈ {i} ∪ N_P(i)`:
//! block `(i, j) += λ_k C_ik C_jkᵀ` for fluid `j ∈ {k} ∪ N_P(k)` (the scatter form of §3.2).
//! Wall particles are pressure carriers (columns of `C`) and viscous partners with prescribed
//! velocities, which enter the right-hand side.

use super::{BlockCsr, DivergenceMetric, RowSlots, VelocitySystem};
use crate::particles::kernel::{ElasticKernel, Kernels};
use crate::particles::neighbours::NeighborLists;
use crate::particles::{MaterialTable, Particles};
use crate::Vector;
use rayon::prelude::*;

/// Splits block values into one mutable slice per block row.
fn split_rows<'a>(values: &'a mut [f64], row_ptr: &[usize], b2: usize) -> Vec<&'a mut [f64]> {
    let mut rows = Vec::with_capacity(row_ptr.len().saturating_sub(1));
    let mut rest = values;
    for w in row_ptr.windows(2) {
        let (a, b) = rest.split_at_mut((w[1] - w[0]) * b2);
        rows.push(a);
        rest = b;
    }
    rows
}

/// Runs `row(i, slots, cols, blocks, rhs)` for every block row `i` of `sys` in parallel: `cols`
/// are the row's block columns, `blocks` its `D × D` blocks in that order, `rhs` its `D`
/// right-hand-side entries, and `slots` this thread's [`RowSlots`] table, not yet loaded with
/// `cols` (a row with nothing to add skips the load).
pub(crate) fn for_each_row<const D: usize, F>(sys: &mut VelocitySystem, row: F)
where
    F: Fn(usize, &mut RowSlots, &[u32], &mut [f64], &mut [f64]) + Sync + Send,
{
    let a: &mut BlockCsr = &mut sys.matrix;
    let (row_ptr, col_idx) = (&a.row_ptr, &a.col_idx);
    let n = row_ptr.len().saturating_sub(1);
    split_rows(&mut a.values, row_ptr, D * D)
        .into_par_iter()
        .zip(sys.rhs.par_chunks_mut(D))
        .enumerate()
        .for_each_init(
            || RowSlots::new(n),
            |slots, (i, (vals, rhs))| {
                row(i, slots, &col_idx[row_ptr[i]..row_ptr[i + 1]], vals, rhs)
            },
        );
}

/// `blk += s a bᵀ` for one `D × D` block.
#[inline]
pub(crate) fn add_outer<const D: usize>(blk: &mut [f64], s: f64, a: &Vector<D>, b: &Vector<D>) {
    for r in 0..D {
        for c in 0..D {
            blk[r * D + c] += s * a[r] * b[c];
        }
    }
}

/// The other end of a pair term in [`add_pair_term`].
pub(crate) enum Partner<'a, const D: usize> {
    /// A fluid particle, at this slot of the row.
    Fluid(usize),
    /// A wall particle with this prescribed velocity.
    Wall(&'a Vector<D>),
}

/// Adds the pair term `c x xᵀ (u_i − u_j)` of row `i` (own block at slot `di`): `−c x xᵀ` at a
/// fluid partner's block, or `c (x·W_j) x` on the right-hand side for a wall partner.
#[inline]
pub(crate) fn add_pair_term<const D: usize>(
    vals: &mut [f64],
    rhs: &mut [f64],
    di: usize,
    partner: Partner<'_, D>,
    c: f64,
    x: &Vector<D>,
) {
    let b2 = D * D;
    add_outer(&mut vals[di * b2..(di + 1) * b2], c, x, x);
    match partner {
        Partner::Fluid(q) => add_outer(&mut vals[q * b2..(q + 1) * b2], -c, x, x),
        Partner::Wall(w) => {
            let f = (c * x.dot(w)) * x;
            for r in 0..D {
                rhs[r] += f[r];
            }
        }
    }
}

/// Assembles the velocity system in stages with reusable scratch.
#[derive(Debug, Default)]
pub struct VelocityAssembler<const D: usize> {
    /// `C_kk = Σ_{m ∈ N_P(k)} g_km e_km` per particle (method.md §3.2).
    c_self: Vec<Vector<D>>,
    /// Explicit pressure `p_k` per particle (method.md §3.2, right-hand side).
    pub explicit_pressure: Vec<f64>,
    /// Wall-velocity part `d_k^w = Σ_j g_kj e_kj · (u_k[k wall] - u_j[j wall])` of the
    /// divergence of each particle (zero without walls), so that `p_k` holds `λ_k d_k^w`.
    pub wall_divergence: Vec<f64>,
    /// The bulk term's divergence measure ([`DivergenceMetric`]), from
    /// [`Self::explicit_pressure`]; copied into the system by [`Self::inertia_and_pressure`].
    pub divergence: DivergenceMetric,
}

impl<const D: usize> VelocityAssembler<D> {
    /// Block pattern from the neighbour lists: a column block for every fluid neighbour within
    /// [`Kernels::matrix_reach`] (`max(2 R_P, R_V)`, method.md §3.2; the neighbour lists may reach
    /// further, for the elastic kernel). Zeroes values and right-hand side.
    pub fn pattern(
        &mut self,
        k: &Kernels,
        nl: &NeighborLists<D>,
        n_fluid: usize,
        sys: &mut VelocitySystem,
    ) {
        self.pattern_within(k, nl, n_fluid, k.matrix_reach(), sys);
    }

    /// As [`Self::pattern`] with the block reach given: `R_V` for the `M + K` of the mixed
    /// formulation, which assembles no `C Λ Cᵀ`.
    pub fn pattern_within(
        &mut self,
        _k: &Kernels,
        nl: &NeighborLists<D>,
        n_fluid: usize,
        reach: f64,
        sys: &mut VelocitySystem,
    ) {
        // the margin keeps pairs at r_ik + r_kj just under 2 R_P that round above it
        let reach = reach * (1.0 + 1e-9);
        sys.implicit_coupling = false;
        sys.dim = D;
        sys.n_fluid = n_fluid;
        let a = &mut sys.matrix;
        a.bs = D;
        a.row_ptr.clear();
        a.row_ptr.par_extend((0..=n_fluid).into_par_iter().map(|i| {
            // row lengths, shifted by one for the prefix sum below
            match i {
                0 => 0,
                i => {
                    1 + nl
                        .within(i - 1, reach)
                        .iter()
                        .filter(|e| (e.j as usize) < n_fluid)
                        .count()
                }
            }
        }));
        for i in 0..n_fluid {
            a.row_ptr[i + 1] += a.row_ptr[i];
        }
        let acc = a.row_ptr[n_fluid];
        a.col_idx.clear();
        a.col_idx.resize(acc, 0);
        let mut rows: Vec<&mut [u32]> = Vec::with_capacity(n_fluid);
        let mut rest = &mut a.col_idx[..];
        for w in a.row_ptr.windows(2) {
            let (x, y) = rest.split_at_mut(w[1] - w[0]);
            rows.push(x);
            rest = y;
        }
        rows.into_par_iter().enumerate().for_each(|(i, cols)| {
            cols[0] = i as u32;
            let mut m = 1;
            for e in nl.within(i, reach) {
                if (e.j as usize) < n_fluid {
                    cols[m] = e.j;
                    m += 1;
                }
            }
            cols.sort_unstable();
        });
        // zeroed in parallel: about 10⁸ bytes per 3D step
        a.values.resize(acc * D * D, 0.0);
        a.values
            .par_chunks_mut(1 << 14)
            .for_each(|chunk| chunk.fill(0.0));
        sys.rhs.clear();
        sys.rhs.resize(n_fluid * D, 0.0);
    }

    /// Explicit elastic pressure `p_k = κ_k ε_k⁺` for every particle (method.md §3.2), and the
    /// pressure-coupling vectors `C_kk`.
    ///
    /// Only while the elastic kernel is the pressure kernel (the default, as published) is the
    /// elastic force `-V C (κ ε⁺)` part of `b`; with an elastic kernel of its own it is an
    /// explicit force in `u*` ([`crate::effects::elastic`]) and `p_k` starts at 0 here.
    pub fn explicit_pressure(
        &mut self,
        k: &Kernels,
        nl: &NeighborLists<D>,
        p: &Particles<D>,
        mats: &MaterialTable,
        strain: &[f64],
    ) {
        self.begin_explicit_pressure(k, nl, p.len());
        if k.elastic == ElasticKernel::Pressure {
            crate::effects::elastic::add_published_pressure(
                p,
                mats,
                strain,
                &mut self.explicit_pressure,
            );
        }
    }

    /// Starts `p_k` at 0 for `n` particles (and updates the divergence measure and `C`'s self
    /// terms); the effects then add theirs ([`Self::explicit_pressure_mut`],
    /// `crate::effects::Effect::add_explicit_pressure`), and [`Self::wall_pressure`] the walls'.
    pub fn begin_explicit_pressure(&mut self, k: &Kernels, nl: &NeighborLists<D>, n: usize) {
        self.divergence.update(k, nl, n);
        let metric = &self.divergence;
        self.c_self.clear();
        self.c_self.par_extend((0..n).into_par_iter().map(|i| {
            let mut c = Vector::<D>::zeros();
            for e in nl.within(i, k.r_p) {
                if e.r > 0.0 {
                    c += (-k.dw_q(e.r, k.r_p) / e.r) * e.dx;
                }
            }
            metric.apply(i, c)
        }));
        self.explicit_pressure.clear();
        self.explicit_pressure.resize(n, 0.0);
    }

    /// The explicit pressures `p_k` of this step, one per particle, for the effects to add to.
    pub fn explicit_pressure_mut(&mut self) -> &mut [f64] {
        &mut self.explicit_pressure
    }

    /// Adds the wall-velocity part of `p_k`, `λ_k Σ_j g_kj e_kj · (u_k[k wall] - u_j[j wall])`
    /// (method.md §3.2); only scenes with walls run it.
    pub fn wall_pressure(
        &mut self,
        k: &Kernels,
        nl: &NeighborLists<D>,
        p: &Particles<D>,
        mats: &MaterialTable,
    ) {
        let nf = p.n_fluid;
        let metric = &self.divergence;
        self.wall_divergence.clear();
        self.wall_divergence.resize(p.len(), 0.0);
        self.explicit_pressure
            .par_iter_mut()
            .zip(self.wall_divergence.par_iter_mut())
            .enumerate()
            .for_each(|(i, (pk, dw))| {
                let lam = mats.bulk_viscosity[p.type_id[i] as usize];
                if lam == 0.0 {
                    return;
                }
                let ui = if i >= nf {
                    p.u[i]
                } else {
                    Vector::<D>::zeros()
                };
                let mut d = 0.0;
                for e in nl.within(i, k.r_p) {
                    let j = e.j as usize;
                    if e.r == 0.0 || (i < nf && j < nf) {
                        continue;
                    }
                    let uj = if j >= nf {
                        p.u[j]
                    } else {
                        Vector::<D>::zeros()
                    };
                    d += metric
                        .apply(i, (-k.dw_q(e.r, k.r_p) / e.r) * e.dx)
                        .dot(&(ui - uj));
                }
                *dw = d;
                *pk += lam * d;
            });
    }

    /// `p_k` as the velocity rows' `−(C p)_i` sees it (method.md §3.2): without the wall part
    /// `λ_k d_k^w` under [`Coupling::InPressureRows`], whose pressure rows carry it. Needs
    /// [`Self::explicit_pressure`] (and [`Self::wall_pressure`]) first.
    pub fn row_pressure(
        &self,
        kk: usize,
        p: &Particles<D>,
        mats: &MaterialTable,
        coupling: Coupling,
    ) -> f64 {
        let pk = self.explicit_pressure[kk];
        if coupling == Coupling::Assembled || self.wall_divergence.is_empty() {
            pk
        } else {
            pk - mats.bulk_viscosity[p.type_id[kk] as usize] * self.wall_divergence[kk]
        }
    }

    /// Adds inertia `M`, pressure coupling `C Λ Cᵀ` and the right-hand side
    /// `ρ_i/Δt u*_i - (C p)_i` (method.md §3.2). Needs [`Self::explicit_pressure`] (and
    /// [`Self::wall_pressure`]) first. With [`Coupling::InPressureRows`] (the `u` block of the
    /// mixed system, [`super::MixedSystem`]) it adds neither `C Λ Cᵀ` nor the wall part `λ d^w`
    /// of `p`, which the pressure rows carry there.
    #[allow(clippy::too_many_arguments)]
    pub fn inertia_and_pressure(
        &self,
        k: &Kernels,
        nl: &NeighborLists<D>,
        p: &Particles<D>,
        mats: &MaterialTable,
        u_star: &[Vector<D>],
        dt: f64,
        coupling: Coupling,
        sys: &mut VelocitySystem,
    ) {
        let couple = coupling == Coupling::Assembled;
        let nf = p.n_fluid;
        let b2 = D * D;
        let c_self = &self.c_self;
        let metric = &self.divergence;
        sys.divergence.clone_from(metric);
        let dw = &self.wall_divergence;
        let p_of = |kk: usize| self.row_pressure(kk, p, mats, coupling);
        // With the isotropic measure only the λ part λ_k d_k^w of p_k acts through L_k C; the
        // elastic part κ ε⁺ stays the gradient of U_el (plain C).
        let split = !metric.is_plain() && couple && !dw.is_empty();
        let bulk_of = |kk: usize| {
            if split {
                mats.bulk_viscosity[p.type_id[kk] as usize] * dw[kk]
            } else {
                0.0
            }
        };
        let rp = k.r_p;
        for_each_row::<D, _>(sys, |i, slots, cols, vals, rhs| {
            slots.load(cols);
            let pos = |j: usize| slots.slot(cols, j, "the pattern covers 2 R_P");
            let rho = mats.density[p.type_id[i] as usize];
            let di = pos(i);
            for r in 0..D {
                vals[di * b2 + r * D + r] += rho / dt;
            }
            // Centre particles k ∈ {i} ∪ N_P(i), each with C_ik.
            let mut add_centre = |kk: usize, c_ik: Vector<D>| {
                let lam = mats.bulk_viscosity[p.type_id[kk] as usize];
                if lam == 0.0 || !couple {
                    return;
                }
                if kk < nf {
                    let q = pos(kk);
                    add_outer(&mut vals[q * b2..(q + 1) * b2], lam, &c_ik, &c_self[kk]);
                }
                for e in nl.within(kk, rp) {
                    let j = e.j as usize;
                    if j >= nf || e.r == 0.0 {
                        continue;
                    }
                    // C_jk = g_kj e_jk = -g_kj e_kj
                    let c_jk = metric.apply(kk, (k.dw_q(e.r, rp) / e.r) * e.dx);
                    let q = pos(j);
                    add_outer(&mut vals[q * b2..(q + 1) * b2], lam, &c_ik, &c_jk);
                }
            };
            add_centre(i, c_self[i]);
            let mut f = Vector::<D>::zeros();
            for e in nl.within(i, rp) {
                if e.r == 0.0 {
                    continue;
                }
                let kk = e.j as usize;
                let g_over_r = -k.dw_q(e.r, rp) / e.r;
                add_centre(kk, metric.apply(kk, g_over_r * e.dx));
                if split {
                    let (bi, bk) = (bulk_of(i), bulk_of(kk));
                    f += (g_over_r * (p_of(i) - bi + p_of(kk) - bk)) * e.dx
                        + metric.apply(i, (g_over_r * bi) * e.dx)
                        + metric.apply(kk, (g_over_r * bk) * e.dx);
                } else {
                    f += (g_over_r * (p_of(i) + p_of(kk))) * e.dx;
                }
            }
            let b = (rho / dt) * u_star[i] - f;
            for r in 0..D {
                rhs[r] += b[r];
            }
        });
    }

    /// Keeps `M`, `C`, `Λ` and the diagonal of `S = Λ⁻¹ + Cᵀ M⁻¹ C` in `sys.coupling`, and `S`
    /// itself when `with_schur` (the pressure-Schur preconditioner, the mixed form's `user` Schur
    /// matrix). Needs [`Self::explicit_pressure`] first (for `C_kk`).
    #[allow(clippy::too_many_arguments)]
    pub fn pressure_coupling(
        &self,
        k: &Kernels,
        nl: &NeighborLists<D>,
        p: &Particles<D>,
        mats: &MaterialTable,
        dt: f64,
        with_schur: bool,
        sys: &mut VelocitySystem,
    ) {
        sys.coupling.assemble(
            k,
            nl,
            p,
            mats,
            &self.c_self,
            &self.divergence,
            dt,
            with_schur,
        );
    }

    /// Adds the viscous block `K` and its wall right-hand side `Σ_wall c_ij e eᵀ u_j`
    /// (method.md §3.2); `c_ij = C_v μ_ij (-w_v'(r))/r` with the harmonic-mean `μ_ij` and
    /// `C_v = Kernels::viscous_coefficient` (lattice-normalised `2(d+2)` by default). A wall pair's
    /// `c_ij` carries [`Particles::no_slip_factor`] (mirrored wall velocity).
    pub fn viscosity(
        &self,
        k: &Kernels,
        nl: &NeighborLists<D>,
        p: &Particles<D>,
        mats: &MaterialTable,
        sys: &mut VelocitySystem,
    ) {
        let nf = p.n_fluid;
        let rv = k.r_v;
        let factor = k.viscous_coefficient;
        for_each_row::<D, _>(sys, |i, slots, cols, vals, rhs| {
            slots.load(cols);
            let pos = |j: usize| slots.slot(cols, j, "the pattern covers R_V");
            let ti = p.type_id[i];
            let di = pos(i);
            for e in nl.within(i, rv) {
                if e.r == 0.0 {
                    continue;
                }
                let j = e.j as usize;
                let mu = mats.mu_pair(ti, p.type_id[j]);
                if mu == 0.0 {
                    continue;
                }
                // c_ij e eᵀ = c_ij / r² x xᵀ; wall pairs scaled by the no-slip factor
                let mut c = factor * mu * (-k.dw_q(e.r, rv)) / e.r / (e.r * e.r);
                if j >= nf {
                    c *= p.no_slip_factor(j, &e.dx);
                }
                let partner = if j < nf {
                    Partner::Fluid(pos(j))
                } else {
                    Partner::Wall(&p.u[j])
                };
                add_pair_term(vals, rhs, di, partner, c, &e.dx);
            }
        });
    }
}

/// Where `C Λ Cᵀ` goes ([`VelocityAssembler::inertia_and_pressure`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Coupling {
    /// Into the velocity matrix (the velocity formulation).
    Assembled,
    /// Nowhere: the mixed formulation's pressure rows carry it.
    InPressureRows,
}

/// Flags for the optional parts of the system.
#[derive(Debug, Clone, Copy)]
pub struct SystemTerms {
    /// Assemble the viscous block (some μ > 0).
    pub viscosity: bool,
    /// The scene has walls (wall-velocity terms of `p`).
    pub walls: bool,
}

/// The explicit pressure (and the walls' part of it), after the pattern: the stage both one-call
/// forms run before the matrix terms.
fn add_explicit_pressure<const D: usize>(
    asm: &mut VelocityAssembler<D>,
    k: &Kernels,
    nl: &NeighborLists<D>,
    p: &Particles<D>,
    mats: &MaterialTable,
    strain: &[f64],
    terms: SystemTerms,
) {
    asm.explicit_pressure(k, nl, p, mats, strain);
    if terms.walls {
        asm.wall_pressure(k, nl, p, mats);
    }
}

/// Inertia and pressure, then the viscous block when the scene has one, into `sys`.
#[allow(clippy::too_many_arguments)]
fn add_matrix_terms<const D: usize>(
    asm: &VelocityAssembler<D>,
    k: &Kernels,
    nl: &NeighborLists<D>,
    p: &Particles<D>,
    mats: &MaterialTable,
    u_star: &[Vector<D>],
    dt: f64,
    coupling: Coupling,
    terms: SystemTerms,
    sys: &mut VelocitySystem,
) {
    asm.inertia_and_pressure(k, nl, p, mats, u_star, dt, coupling, sys);
    if terms.viscosity {
        asm.viscosity(k, nl, p, mats, sys);
    }
}

/// One-call assembly of the whole system (tests and tools; the time loop calls the stages).
#[allow(clippy::too_many_arguments)]
pub fn assemble_velocity_system<const D: usize>(
    k: &Kernels,
    nl: &NeighborLists<D>,
    p: &Particles<D>,
    mats: &MaterialTable,
    strain: &[f64],
    u_star: &[Vector<D>],
    dt: f64,
    terms: SystemTerms,
) -> VelocitySystem {
    let (mut asm, mut sys) = (VelocityAssembler::<D>::default(), VelocitySystem::default());
    asm.pattern(k, nl, p.n_fluid, &mut sys);
    add_explicit_pressure(&mut asm, k, nl, p, mats, strain, terms);
    let whole = Coupling::Assembled;
    add_matrix_terms(&asm, k, nl, p, mats, u_star, dt, whole, terms, &mut sys);
    sys
}

/// One-call assembly of the velocity system and of the mixed system of the same step
/// ([`super::MixedSystem`]; tests and tools).
#[allow(clippy::too_many_arguments)]
pub fn assemble_mixed_system<const D: usize>(
    k: &Kernels,
    nl: &NeighborLists<D>,
    p: &Particles<D>,
    mats: &MaterialTable,
    strain: &[f64],
    u_star: &[Vector<D>],
    dt: f64,
    terms: SystemTerms,
) -> (VelocitySystem, super::MixedSystem) {
    let mut asm = VelocityAssembler::<D>::default();
    let (mut sys, mut base) = (VelocitySystem::default(), VelocitySystem::default());
    asm.pattern(k, nl, p.n_fluid, &mut sys);
    asm.pattern_within(k, nl, p.n_fluid, k.r_v, &mut base);
    add_explicit_pressure(&mut asm, k, nl, p, mats, strain, terms);
    let whole = Coupling::Assembled;
    add_matrix_terms(&asm, k, nl, p, mats, u_star, dt, whole, terms, &mut sys);
    let in_rows = Coupling::InPressureRows;
    add_matrix_terms(&asm, k, nl, p, mats, u_star, dt, in_rows, terms, &mut base);
    asm.pressure_coupling(k, nl, p, mats, dt, true, &mut sys);
    let mixed = super::MixedSystem::build(&base, &sys.coupling, &asm.wall_divergence);
    (sys, mixed)
}
