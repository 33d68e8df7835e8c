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
//! - [`SchurInner::Native`]: Jacobi-preconditioned CG on `S` to a relative tolerance (no
//!   PETSc needed; the inner iteration count grows with resolution like any Poisson solve).
//! - `SchurInner::Petsc` (feature `petsc`): a PETSc KSP with options prefix `schur_`, by
//!   default CG + GAMG (one SOR sweep per level) to rtol 1e-7; every PETSc option for it is
//!   reachable as `-schur_…`.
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

use super::SolverError;
use crate::reduce::dot;
use crate::system::{BlockCsr, PressureCoupling, VelocitySystem};
use rayon::prelude::*;

/// How the pressure system `S y = t` is solved inside one preconditioner application.
pub enum SchurInner {
    /// Jacobi-preconditioned CG from `y = 0` to `||t − S y|| ≤ rtol ||t||` (at most
    /// `max_iterations`).
    Native {
        /// Relative tolerance of the inner solve.
        rtol: f64,
        /// Inner iteration cap.
        max_iterations: usize,
    },
    /// A PETSc KSP with options prefix `schur_`.
    #[cfg(feature = "petsc")]
    Petsc(super::petsc::SchurKsp),
}

impl SchurInner {
    /// The native inner solve with its defaults: rtol 1e-7, at most 10000 iterations.
    pub fn default_native() -> SchurInner {
        SchurInner::Native {
            rtol: 1e-7,
            max_iterations: 10_000,
        }
    }

    /// Short name for reports (`jacobi-cg`, or the PETSc `ksp+pc`).
    pub fn name(&self) -> String {
        match self {
            SchurInner::Native { .. } => "jacobi-cg".into(),
            #[cfg(feature = "petsc")]
            SchurInner::Petsc(k) => k.name(),
        }
    }
}

/// The preconditioner with its work vectors and inner solver.
pub struct PressureSchur {
    inner: SchurInner,
    inv_diag_s: Vec<f64>,
    w: Vec<f64>,
    t: Vec<f64>,
    y: Vec<f64>,
    cy: Vec<f64>,
    cg: [Vec<f64>; 4],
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
    pub fn new(inner: SchurInner) -> PressureSchur {
        PressureSchur {
            inner,
            inv_diag_s: vec![],
            w: vec![],
            t: vec![],
            y: vec![],
            cy: vec![],
            cg: Default::default(),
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
        match &mut self.inner {
            SchurInner::Native { .. } => {
                let s = &c.schur;
                self.inv_diag_s.clear();
                self.inv_diag_s.par_extend((0..ns).into_par_iter().map(|i| {
                    let d = s.find(i, i).map_or(0.0, |p| s.values[p]);
                    if d > 0.0 {
                        1.0 / d
                    } else {
                        0.0
                    }
                }));
                for v in &mut self.cg {
                    v.resize(ns, 0.0);
                }
            }
            #[cfg(feature = "petsc")]
            SchurInner::Petsc(k) if ns > 0 => k.setup(&c.schur)?,
            #[cfg(feature = "petsc")]
            SchurInner::Petsc(_) => {}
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
        match &mut self.inner {
            SchurInner::Native {
                rtol,
                max_iterations,
            } => {
                self.inner_iterations += jacobi_cg(
                    &c.schur,
                    &self.inv_diag_s,
                    &self.t,
                    &mut self.y,
                    &mut self.cg,
                    *rtol,
                    *max_iterations,
                );
            }
            #[cfg(feature = "petsc")]
            SchurInner::Petsc(k) => self.inner_iterations += k.solve(&self.t, &mut self.y)?,
        }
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
    let t_norm = dot(t, t).sqrt();
    if t_norm == 0.0 {
        return 0;
    }
    let tol = rtol * t_norm;
    z.par_iter_mut()
        .zip(r.par_iter().zip(inv_diag.par_iter()))
        .for_each(|(z, (r, m))| *z = m * r);
    p.copy_from_slice(z);
    let mut rz = dot(r, z);
    for it in 1..=max_iterations {
        s.mul_vec(p, q);
        let pq = dot(p, q);
        if pq.is_nan() || pq <= 0.0 || pq.is_infinite() {
            return it;
        }
        let alpha = rz / pq;
        y.par_iter_mut()
            .zip(p.par_iter())
            .for_each(|(y, p)| *y += alpha * p);
        r.par_iter_mut()
            .zip(q.par_iter())
            .for_each(|(r, q)| *r -= alpha * q);
        if dot(r, r).sqrt() <= tol {
            return it;
        }
        z.par_iter_mut()
            .zip(r.par_iter().zip(inv_diag.par_iter()))
            .for_each(|(z, (r, m))| *z = m * r);
        let rz_new = dot(r, z);
        let beta = rz_new / rz;
        rz = rz_new;
        p.par_iter_mut()
            .zip(z.par_iter())
            .for_each(|(p, z)| *p = z + beta * *p);
    }
    max_iterations
}
