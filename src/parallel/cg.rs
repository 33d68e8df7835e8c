//! The native CG over ranks (issue 17): block-Jacobi conjugate gradients on the owned rows of
//! rank-local velocity systems ([`super::assemble`]), with the native solver's stopping test,
//! `‖r‖₂ < rtol ‖b‖₂` on the unpreconditioned residual (method.md §3.5).
//!
//! * **Dot products** add each rank's partial sum in rank order ([`comm::sum`]), so every rank
//!   takes the same step lengths and stops at the same iteration. `r · z` and `‖r‖` share one
//!   reduction: two per iteration, not three.
//! * **The product** `A p` of the owned rows needs `p` at the ghosts: their entries come from
//!   their owners ([`LocalParticles::ghost_values`]) before each product.
//!
//! Block Jacobi only: the pressure-Schur preconditioner's inner solve of `S` is not
//! distributed; under MPI it is PETSc's to run (`--solver petsc`).

use super::comm::{self, Communicator};
use super::exchange::{ExchangeError, LocalParticles};
use crate::solver::{SolveReport, SolverSettings};
use crate::system::VelocitySystem;

/// This rank's part of `a · b`.
fn partial(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Σ over ranks of `a · b` (this rank's owned entries).
fn dot(comm: &dyn Communicator, a: &[f64], b: &[f64]) -> Result<f64, ExchangeError> {
    Ok(comm::sum(comm, &[partial(a, b)])?[0])
}

/// `(r · z, ‖r‖)` over ranks in one reduction.
fn rz_and_norm(comm: &dyn Communicator, r: &[f64], z: &[f64]) -> Result<(f64, f64), ExchangeError> {
    let s = comm::sum(comm, &[partial(r, z), partial(r, r)])?;
    Ok((s[0], s[1].sqrt()))
}

/// Solves the owned rows `0..local.n_owned_fluid()` of `sys`; `x` holds this rank's owned
/// unknowns (initial guess, then answer). Every rank calls it together.
pub fn block_jacobi_cg<const D: usize>(
    comm: &dyn Communicator,
    local: &LocalParticles<D>,
    sys: &VelocitySystem,
    x: &mut [f64],
    settings: &SolverSettings,
) -> Result<SolveReport, ExchangeError> {
    let owned = local.n_owned_fluid();
    let n = D * owned;
    let a = &sys.matrix;
    assert_eq!(x.len(), n, "one value per owned unknown");
    // inverse diagonal blocks of the owned rows
    let inv: Vec<nalgebra::SMatrix<f64, D, D>> = (0..owned)
        .map(|i| {
            let p = a.find(i, i).expect("every row stores its diagonal block");
            let m = nalgebra::SMatrix::<f64, D, D>::from_row_slice(
                &a.values[p * D * D..(p + 1) * D * D],
            );
            m.try_inverse().unwrap_or_else(|| {
                nalgebra::SMatrix::<f64, D, D>::from_diagonal(&m.diagonal().map(|v| 1.0 / v))
            })
        })
        .collect();
    let precondition = |r: &[f64], z: &mut [f64]| {
        for i in 0..owned {
            let ri = nalgebra::SVector::<f64, D>::from_column_slice(&r[D * i..D * (i + 1)]);
            z[D * i..D * (i + 1)].copy_from_slice((inv[i] * ri).as_slice());
        }
    };
    // y = A p on the owned rows; `p_local` covers every local fluid particle
    let mut p_local = vec![0.0; D * sys.n_fluid];
    let mut product = |p: &[f64], y: &mut [f64]| -> Result<(), ExchangeError> {
        p_local[..n].copy_from_slice(p);
        local.ghost_values(comm, &mut p_local, D)?;
        for i in 0..owned {
            let mut yi = [0.0; D];
            for (m, &c) in a.row_cols(i).iter().enumerate() {
                let block = &a.row_values(i)[m * D * D..(m + 1) * D * D];
                let pc = &p_local[D * c as usize..D * (c as usize + 1)];
                for (r, y) in yi.iter_mut().enumerate() {
                    *y += (0..D).map(|s| block[r * D + s] * pc[s]).sum::<f64>();
                }
            }
            y[D * i..D * (i + 1)].copy_from_slice(&yi);
        }
        Ok(())
    };
    let b = &sys.rhs[..n];
    let b_norm = dot(comm, b, b)?.sqrt();
    let report = |iterations, relative_residual: f64, converged: bool| SolveReport {
        iterations,
        inner_iterations: 0,
        relative_residual,
        converged,
        reason: if converged {
            "converged"
        } else {
            "iteration cap"
        }
        .into(),
        method: "cg".into(),
        preconditioner: "block-jacobi".into(),
    };
    if b_norm == 0.0 {
        x.iter_mut().for_each(|v| *v = 0.0);
        return Ok(report(0, 0.0, true));
    }
    let (mut r, mut z, mut q) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    product(x, &mut q)?;
    r.iter_mut()
        .zip(b.iter().zip(&q))
        .for_each(|(r, (b, q))| *r = b - q);
    precondition(&r, &mut z);
    let mut p = z.clone();
    let (mut rz, mut r_norm) = rz_and_norm(comm, &r, &z)?;
    let mut k = 0;
    while r_norm >= settings.rtol * b_norm && k < settings.max_iterations {
        product(&p, &mut q)?;
        let alpha = rz / dot(comm, &p, &q)?;
        x.iter_mut().zip(&p).for_each(|(x, p)| *x += alpha * p);
        r.iter_mut().zip(&q).for_each(|(r, q)| *r -= alpha * q);
        precondition(&r, &mut z);
        let (rz_next, norm) = rz_and_norm(comm, &r, &z)?;
        let beta = rz_next / rz;
        (rz, r_norm) = (rz_next, norm);
        p.iter_mut().zip(&z).for_each(|(p, z)| *p = z + beta * *p);
        k += 1;
    }
    Ok(report(k, r_norm / b_norm, r_norm < settings.rtol * b_norm))
}
