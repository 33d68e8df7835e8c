//! The pressure-Schur preconditioner of the velocity system (an mphflow decision; the
//! reference uses the cell multigrid of method.md §3.6 instead).
//!
//! `A = M + K + C Λ Cᵀ` (method.md §3.2). Dropping the viscous block `K`, the
//! Sherman–Morrison–Woodbury identity gives
//!
//! `B = (M + C Λ Cᵀ)⁻¹ = M⁻¹ − M⁻¹ C S⁻¹ Cᵀ M⁻¹,   S = Λ⁻¹ + Cᵀ M⁻¹ C`,
//!
//! so one application of `B` is two diagonal scalings, one product with `C` and one with `Cᵀ`,
//! and one solve with the scalar matrix `S` (one row per pressure carrier, a variable-coefficient
//! Poisson operator plus the diagonal `Λ⁻¹`). With an exact inner solve `B` is SPD and `B A =
//! I + B K`: when `K` is small next to `M` (water, `bubble_rise`) CG needs a handful of
//! iterations whatever the density ratio, the `λ` ratio and the resolution. The quality of the
//! whole rests on the inner solve:
//! - [`JacobiCg`]: Jacobi-preconditioned CG on `S` to a relative tolerance (no PETSc needed;
//!   the inner iteration count grows with resolution like any Poisson solve).
//! - `solver::petsc::SchurKsp` (feature `petsc`): a PETSc KSP with options prefix `schur_`, by
//!   default CG + GAMG (one SOR sweep per level) to rtol 1e-7; every PETSc option for it is
//!   reachable as `-schur_…`.
//!
//! Both implement [`SchurSolve`]; the solver factory (`solver::solver_for_scene`) picks one from
//! `[solver] schur_inner` and hands it to [`PressureSchur::new`], so this module knows no
//! backend.
//!
//! The inner solve must be accurate: `B r` is the difference of `M⁻¹ r` and a correction of
//! nearly the same size (for the pressure-dominated components `A⁻¹ r` is about `λ`-ratio times
//! smaller than `M⁻¹ r`), so an inner error ε comes out amplified. Measured on `bubble_rise`
//! (spacing 0.02, 5 steps, outer rtol 1e-6): inner rtol 1e-3 → 36 outer iterations, 1e-4 → 5.4,
//! 1e-6 → 2, one BoomerAMG V-cycle (`-schur_ksp_type preonly -schur_pc_type hypre`) → 206.
//! An inexact inner solve makes `B` vary slightly from call to call, which the outer CG absorbs
//! with the flexible `β` (see [`super::native_cg`]).
//!
//! The outer CG applies `A` with `C Λ Cᵀ` implicit ([`crate::system::VelocitySystem::apply_with`]):
//! `C` and `Λ` are assembled for `B` anyway, and the step then builds only the `R_V` pattern of
//! `M + K` instead of the `2 R_P` pairs of pairs of `C Λ Cᵀ`.

use super::linalg::{axpy, dot, norm, scale, xpby};
use super::SolverError;
use crate::system::{BlockCsr, PressureCoupling, VelocitySystem};
use rayon::prelude::*;

/// A solver for the pressure system `S y = t` inside one preconditioner application.
pub trait SchurSolve {
    /// Short name for reports (`jacobi-cg`, or the PETSc `ksp+pc`).
    fn name(&self) -> String;
    /// Takes the near-null space of the next [`SchurSolve::setup`]'s `S`: `count` vectors that
    /// span it, one after the other (the lattice's pressure modes, which GAMG builds its coarse
    /// spaces from). Ignored unless the solver can use it and was asked to.
    fn set_near_null_space(&mut self, _vectors: &[f64], _count: usize) {}
    /// Takes this step's `S` (at least one row).
    fn setup(&mut self, s: &BlockCsr) -> Result<(), SolverError>;
    /// `y ≈ S⁻¹ t` with the `S` of the last [`SchurSolve::setup`]; returns the iterations taken.
    fn solve(&mut self, s: &BlockCsr, t: &[f64], y: &mut [f64]) -> Result<usize, SolverError>;
}

/// Jacobi-preconditioned CG from `y = 0` to `||t − S y|| ≤ rtol ||t||` (at most
/// `max_iterations`).
#[derive(Debug, Clone)]
pub struct JacobiCg {
    rtol: f64,
    max_iterations: usize,
    inv_diag: Vec<f64>,
    work: [Vec<f64>; 4],
}

impl JacobiCg {
    /// An inner CG with relative tolerance `rtol` and iteration cap `max_iterations`.
    pub fn new(rtol: f64, max_iterations: usize) -> JacobiCg {
        JacobiCg {
            rtol,
            max_iterations,
            inv_diag: vec![],
            work: Default::default(),
        }
    }
}

impl Default for JacobiCg {
    /// rtol 1e-7, at most 10000 iterations.
    fn default() -> JacobiCg {
        JacobiCg::new(1e-7, 10_000)
    }
}

impl SchurSolve for JacobiCg {
    fn name(&self) -> String {
        "jacobi-cg".into()
    }

    fn setup(&mut self, s: &BlockCsr) -> Result<(), SolverError> {
        let ns = s.rows();
        self.inv_diag.clear();
        self.inv_diag.par_extend((0..ns).into_par_iter().map(|i| {
            let d = s.find(i, i).map_or(0.0, |p| s.values[p]);
            if d > 0.0 {
                1.0 / d
            } else {
                0.0
            }
        }));
        for v in &mut self.work {
            v.resize(ns, 0.0);
        }
        Ok(())
    }

    fn solve(&mut self, s: &BlockCsr, t: &[f64], y: &mut [f64]) -> Result<usize, SolverError> {
        Ok(jacobi_cg(
            s,
            &self.inv_diag,
            t,
            y,
            &mut self.work,
            self.rtol,
            self.max_iterations,
        ))
    }
}

/// The preconditioner with its work vectors and inner solver.
pub struct PressureSchur {
    inner: Box<dyn SchurSolve>,
    w: Vec<f64>,
    t: Vec<f64>,
    y: Vec<f64>,
    cy: Vec<f64>,
    /// Inner iterations since the last [`PressureSchur::setup`].
    pub inner_iterations: usize,
}

impl std::fmt::Debug for PressureSchur {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PressureSchur")
            .field("inner", &self.inner.name())
            .field("inner_iterations", &self.inner_iterations)
            .finish()
    }
}

impl PressureSchur {
    /// A preconditioner solving `S` with `inner`.
    pub fn new(inner: Box<dyn SchurSolve>) -> PressureSchur {
        PressureSchur {
            inner,
            w: vec![],
            t: vec![],
            y: vec![],
            cy: vec![],
            inner_iterations: 0,
        }
    }

    /// Name for reports, e.g. `pressure-schur(jacobi-cg)`.
    pub fn name(&self) -> String {
        format!("pressure-schur({})", self.inner.name())
    }

    /// Prepares the inner solver for this step's `S`.
    pub fn setup(&mut self, sys: &VelocitySystem) -> Result<(), SolverError> {
        let c = &sys.coupling;
        if c.is_empty() || c.inertia.len() != sys.n_fluid {
            return Err(SolverError::Backend(
                "the pressure-Schur preconditioner needs the pressure coupling of this step, \
                 which was not assembled"
                    .into(),
            ));
        }
        self.inner_iterations = 0;
        let ns = c.schur_rows();
        self.w.resize(sys.unknowns(), 0.0);
        self.cy.resize(sys.unknowns(), 0.0);
        self.t.resize(ns, 0.0);
        self.y.resize(ns, 0.0);
        if ns > 0 {
            self.inner
                .set_near_null_space(&c.lattice_modes, c.lattice_mode_count());
            self.inner.setup(&c.schur)?;
        }
        Ok(())
    }

    /// `z = B r` (module docs).
    pub fn apply(
        &mut self,
        sys: &VelocitySystem,
        r: &[f64],
        z: &mut [f64],
    ) -> Result<(), SolverError> {
        let c: &PressureCoupling = &sys.coupling;
        let d = sys.dim;
        scale_by_inverse_mass(c, d, r, &mut self.w);
        if c.schur_rows() == 0 {
            // no pressure carrier (every λ = 0): A has no C Λ Cᵀ part and B = M⁻¹
            z.copy_from_slice(&self.w);
            return Ok(());
        }
        c.apply_ct(&self.w, &mut self.t);
        self.inner_iterations += self.inner.solve(&c.schur, &self.t, &mut self.y)?;
        c.apply_c(&self.y, &mut self.cy);
        let (w, cy) = (&self.w, &self.cy);
        z.par_chunks_mut(d)
            .enumerate()
            .with_min_len(256)
            .for_each(|(i, zi)| {
                let inv_m = 1.0 / c.inertia[i];
                for (a, v) in zi.iter_mut().enumerate() {
                    *v = w[i * d + a] - inv_m * cy[i * d + a];
                }
            });
        Ok(())
    }
}

fn scale_by_inverse_mass(c: &PressureCoupling, d: usize, r: &[f64], w: &mut [f64]) {
    w.par_chunks_mut(d)
        .zip(r.par_chunks(d))
        .enumerate()
        .with_min_len(256)
        .for_each(|(i, (wi, ri))| {
            let inv_m = 1.0 / c.inertia[i];
            for (a, v) in wi.iter_mut().enumerate() {
                *v = inv_m * ri[a];
            }
        });
}

/// Jacobi-preconditioned CG on the scalar `s` from `y = 0`; returns the iterations taken.
fn jacobi_cg(
    s: &BlockCsr,
    inv_diag: &[f64],
    t: &[f64],
    y: &mut [f64],
    work: &mut [Vec<f64>; 4],
    rtol: f64,
    max_iterations: usize,
) -> usize {
    let [r, z, p, q] = work;
    y.iter_mut().for_each(|v| *v = 0.0);
    r.copy_from_slice(t);
    let t_norm = norm(t);
    if t_norm == 0.0 {
        return 0;
    }
    let tol = rtol * t_norm;
    scale(z, inv_diag, r);
    p.copy_from_slice(z);
    let mut rz = dot(r, z);
    for it in 1..=max_iterations {
        s.mul_vec(p, q);
        let pq = dot(p, q);
        if pq.is_nan() || pq <= 0.0 || pq.is_infinite() {
            return it;
        }
        let alpha = rz / pq;
        axpy(y, alpha, p);
        axpy(r, -alpha, q);
        if norm(r) <= tol {
            return it;
        }
        scale(z, inv_diag, r);
        let rz_new = dot(r, z);
        let beta = rz_new / rz;
        rz = rz_new;
        xpby(p, z, beta);
    }
    max_iterations
}
