//! Native preconditioned conjugate gradients for the SPD velocity system.
//!
//! The stopping test is the reference's: `||r||_2 < rtol * ||b||_2` on the unpreconditioned
//! residual (method.md §3.5). `b = 0` is guarded (the solution is `x = 0`, method.md §9.8).
//!
//! With the pressure-Schur preconditioner (see [`super::schur`]) the inner solve of `S` may be
//! inexact, so the preconditioner need not be a fixed linear map; the iteration then uses the
//! flexible (Polak–Ribière) `β = zₖ₊₁·(rₖ₊₁ − rₖ) / zₖ·rₖ`, which equals the classical `β` for a
//! fixed symmetric preconditioner.

use super::config::Preconditioner;
use super::linalg::{axpy, difference, dot, norm, xpby, MIN_LEN};
use super::schur::{JacobiCg, PressureSchur, SchurSolve};
use super::{check_finite, check_values, LinearSolver, SolveReport, SolverError, SolverSettings};
use crate::system::VelocitySystem;
use rayon::prelude::*;

/// Preconditioned CG with reusable work vectors.
#[derive(Debug)]
pub struct NativeCg {
    settings: SolverSettings,
    preconditioner: Preconditioner,
    inv_diag: Vec<f64>,
    r: Vec<f64>,
    z: Vec<f64>,
    p: Vec<f64>,
    q: Vec<f64>,
    r_prev: Vec<f64>,
    schur: Option<PressureSchur>,
    /// Work vectors of [`VelocitySystem::apply_with`] for an implicit `C Λ Cᵀ`.
    coupling_scratch: (Vec<f64>, Vec<f64>),
}

impl NativeCg {
    /// A solver with the given tolerance, iteration cap and preconditioner.
    pub fn new(settings: SolverSettings, preconditioner: Preconditioner) -> Self {
        Self::with_schur_inner(settings, preconditioner, Box::new(JacobiCg::default()))
    }

    /// As [`NativeCg::new`], with the inner solver of the pressure-Schur preconditioner given.
    pub fn with_schur_inner(
        settings: SolverSettings,
        preconditioner: Preconditioner,
        inner: Box<dyn SchurSolve>,
    ) -> Self {
        let schur =
            (preconditioner == Preconditioner::PressureSchur).then(|| PressureSchur::new(inner));
        NativeCg {
            r_prev: vec![],
            schur,
            coupling_scratch: (vec![], vec![]),
            settings,
            preconditioner,
            inv_diag: vec![],
            r: vec![],
            z: vec![],
            p: vec![],
            q: vec![],
        }
    }

    /// Fills `inv_diag` with `bs*bs` values per particle: the inverse diagonal block (block
    /// Jacobi) or a diagonal matrix of inverse diagonal entries (point Jacobi).
    fn setup_preconditioner(&mut self, sys: &VelocitySystem) {
        let bs = sys.dim;
        let b2 = bs * bs;
        let a = &sys.matrix;
        let pc = self.preconditioner;
        self.inv_diag.resize(sys.n_fluid * b2, 0.0);
        self.inv_diag
            .par_chunks_mut(b2)
            .enumerate()
            .for_each(|(i, out)| {
                let p = a
                    .find(i, i)
                    .expect("velocity system rows always store their diagonal block");
                let blk = &a.values[p * b2..(p + 1) * b2];
                out.iter_mut().for_each(|v| *v = 0.0);
                let inverted = pc != Preconditioner::Jacobi && {
                    let m = nalgebra::DMatrix::from_row_slice(bs, bs, blk);
                    match m.try_inverse() {
                        Some(inv) => {
                            for r in 0..bs {
                                for c in 0..bs {
                                    out[r * bs + c] = inv[(r, c)];
                                }
                            }
                            true
                        }
                        None => false,
                    }
                };
                if !inverted {
                    for r in 0..bs {
                        let d = blk[r * bs + r];
                        out[r * bs + r] = if d != 0.0 { 1.0 / d } else { 0.0 };
                    }
                }
            });
    }

    fn apply_block_diagonal(inv_diag: &[f64], bs: usize, r: &[f64], z: &mut [f64]) {
        let b2 = bs * bs;
        z.par_chunks_mut(bs)
            .zip(r.par_chunks(bs))
            .enumerate()
            .with_min_len(MIN_LEN / 4)
            .for_each(|(i, (zi, ri))| {
                let m = &inv_diag[i * b2..(i + 1) * b2];
                for a in 0..bs {
                    zi[a] = (0..bs).map(|c| m[a * bs + c] * ri[c]).sum();
                }
            });
    }
}

impl LinearSolver for NativeCg {
    fn name(&self) -> String {
        super::Backend::Native.name().into()
    }

    fn needs_pressure_coupling(&self) -> bool {
        self.schur.is_some()
    }

    /// The pressure-Schur CG has `C`, `Λ` at hand and applies `C Λ Cᵀ` through them.
    fn takes_implicit_coupling(&self) -> bool {
        self.schur.is_some()
    }

    fn solve(&mut self, sys: &VelocitySystem, x: &mut [f64]) -> Result<SolveReport, SolverError> {
        let mut report = self.solve_cg(sys, x)?;
        if let Some(s) = &self.schur {
            report.inner_iterations = s.inner_iterations;
            report.preconditioner = s.name();
        }
        Ok(report)
    }
}

impl NativeCg {
    fn solve_cg(
        &mut self,
        sys: &VelocitySystem,
        x: &mut [f64],
    ) -> Result<SolveReport, SolverError> {
        if self.schur.is_some() {
            check_values(sys)?;
        } else {
            check_finite(sys)?;
        }
        let n = sys.unknowns();
        assert_eq!(x.len(), n, "initial guess has the wrong length");
        let pc_name = match self.preconditioner {
            Preconditioner::Jacobi => "jacobi",
            Preconditioner::BlockJacobi => "block-jacobi",
            Preconditioner::PressureSchur => "pressure-schur",
        };
        let report = |iterations, rel: f64, converged: bool, reason: &str| SolveReport {
            iterations,
            inner_iterations: 0,
            relative_residual: rel,
            converged,
            reason: reason.to_string(),
            method: "cg".into(),
            preconditioner: pc_name.into(),
        };
        let b_norm = norm(&sys.rhs);
        if b_norm == 0.0 {
            x.iter_mut().for_each(|v| *v = 0.0);
            return Ok(report(0, 0.0, true, "CONVERGED_ATOL"));
        }
        match &mut self.schur {
            Some(schur) => schur.setup(sys)?,
            None => self.setup_preconditioner(sys),
        }
        for v in [
            &mut self.r,
            &mut self.z,
            &mut self.p,
            &mut self.q,
            &mut self.r_prev,
        ] {
            v.resize(n, 0.0);
        }
        let (r, z, p, q) = (&mut self.r, &mut self.z, &mut self.p, &mut self.q);
        let flexible = self.schur.is_some();
        let inv_diag = &self.inv_diag;
        let schur = &mut self.schur;
        let scratch = &mut self.coupling_scratch;
        let mut precondition = |r: &[f64], z: &mut [f64]| -> Result<(), SolverError> {
            match schur {
                Some(s) => s.apply(sys, r, z),
                None => {
                    Self::apply_block_diagonal(inv_diag, sys.dim, r, z);
                    Ok(())
                }
            }
        };
        sys.apply_with(x, q, scratch);
        difference(r, &sys.rhs, q);
        let tol = self.settings.rtol * b_norm;
        let mut r_norm = norm(r);
        if r_norm <= tol {
            return Ok(report(0, r_norm / b_norm, true, "CONVERGED_RTOL"));
        }
        precondition(r, z)?;
        p.copy_from_slice(z);
        let mut rz = dot(r, z);
        for it in 1..=self.settings.max_iterations {
            sys.apply_with(p, q, scratch);
            let pq = dot(p, q);
            if pq.is_nan() || pq <= 0.0 || pq.is_infinite() {
                return Ok(report(
                    it,
                    r_norm / b_norm,
                    false,
                    "DIVERGED_INDEFINITE_MAT",
                ));
            }
            let alpha = rz / pq;
            if flexible {
                self.r_prev.copy_from_slice(r);
            }
            axpy(x, alpha, p);
            axpy(r, -alpha, q);
            r_norm = norm(r);
            if !r_norm.is_finite() {
                return Ok(report(it, r_norm, false, "DIVERGED_NANORINF"));
            }
            if r_norm <= tol {
                return Ok(report(it, r_norm / b_norm, true, "CONVERGED_RTOL"));
            }
            precondition(r, z)?;
            let rz_new = dot(r, z);
            let beta = if flexible {
                (rz_new - dot(&self.r_prev, z)) / rz
            } else {
                rz_new / rz
            };
            rz = rz_new;
            xpby(p, z, beta);
        }
        Ok(report(
            self.settings.max_iterations,
            r_norm / b_norm,
            false,
            "DIVERGED_ITS",
        ))
    }
}
