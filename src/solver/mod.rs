//! Linear solvers for the velocity system: the seam between physics and linear algebra.
//!
//! A time step hands its assembled [`VelocitySystem`] to a [`LinearSolver`] and gets the new
//! fluid velocities (in place, starting from the initial guess of method.md §3.4) and a
//! [`SolveReport`] back. The native CG lives in [`native_cg`]; the PETSc KSP backend (cargo
//! feature `petsc`) implements the same trait.

pub mod config;
pub mod linalg;
pub mod native_cg;
#[cfg(feature = "petsc")]
pub mod petsc;
pub mod petsc_args;
pub mod schur;

pub use config::{Backend, Preconditioner};
pub use native_cg::NativeCg;
#[cfg(feature = "petsc")]
pub use petsc::PetscKsp;
pub use petsc_args::split_petsc_args;

use crate::system::{MixedSystem, VelocitySystem};

/// What one solve did.
#[derive(Debug, Clone, PartialEq)]
pub struct SolveReport {
    /// Krylov iterations taken.
    pub iterations: usize,
    /// Iterations of an inner solve inside the preconditioner, summed over the outer iterations
    /// (the pressure-Schur preconditioner's solves with `S`; for the mixed form's fieldsplit, the
    /// iterations of its pressure split, i.e. its applications of the pressure preconditioner
    /// when that split is `preonly`; 0 for every other).
    pub inner_iterations: usize,
    /// Final `||b - A x|| / ||b||` as the solver measured it.
    pub relative_residual: f64,
    /// Whether the convergence test was met.
    pub converged: bool,
    /// Why the solver stopped, by name (e.g. `CONVERGED_RTOL`, `DIVERGED_ITS`).
    pub reason: String,
    /// Krylov method used (e.g. `cg`, `gmres`).
    pub method: String,
    /// Preconditioner used (e.g. `jacobi`, `hypre`).
    pub preconditioner: String,
}

/// Errors a solver backend can raise.
#[derive(Debug, thiserror::Error)]
pub enum SolverError {
    /// The backend itself failed (PETSc error code, bad option, ...).
    #[error("linear solver backend error: {0}")]
    Backend(String),
    /// The system contains a non-finite value.
    #[error(
        "the velocity system contains a non-finite value ({0}); the step diverged before the solve"
    )]
    NonFinite(String),
}

/// A solver for the SPD velocity system `A U = b`.
pub trait LinearSolver {
    /// Short name for logs and diagnostics (e.g. `native-cg`, `petsc`).
    fn name(&self) -> String;
    /// Whether [`VelocitySystem::coupling`] must be assembled for this solver (the
    /// pressure-Schur preconditioner).
    fn needs_pressure_coupling(&self) -> bool {
        false
    }
    /// Whether the coupling must include the assembled `S = Λ⁻¹ + Cᵀ M⁻¹ C`, not only its
    /// diagonal (the pressure-Schur preconditioner; the mixed form's `user` Schur matrix).
    fn needs_schur_matrix(&self) -> bool {
        self.needs_pressure_coupling()
    }
    /// Solves `A x = b` with `x` holding the initial guess on entry and the solution on exit.
    /// A solve that does not converge is reported in [`SolveReport::converged`], not as an error;
    /// the caller decides (the time loop stops the run).
    fn solve(&mut self, system: &VelocitySystem, x: &mut [f64])
        -> Result<SolveReport, SolverError>;
    /// Whether [`LinearSolver::solve`] applies `A = M + K + C Λ Cᵀ` through
    /// [`VelocitySystem::coupling`] ([`VelocitySystem::apply`]), so that the step assembles only
    /// `M + K` and never the `2 R_P` reach of `C Λ Cᵀ` (the native pressure-Schur CG, which
    /// needs the coupling anyway).
    fn takes_implicit_coupling(&self) -> bool {
        false
    }
    /// Whether this solver takes the mixed system ([`LinearSolver::solve_mixed`]) instead.
    fn solves_mixed(&self) -> bool {
        false
    }
    /// Whether the step starts the mixed solve's `q` from the last step's pressure as well
    /// ([`crate::system::CarriedPressure`]), not only from the `q` consistent with `uⁿ`.
    fn carries_pressure(&self) -> bool {
        false
    }
    /// Solves the scaled mixed system ([`MixedSystem`]) with `y` holding the scaled initial
    /// guess on entry and the scaled solution on exit. Only the PETSc backend can.
    fn solve_mixed(
        &mut self,
        _system: &MixedSystem,
        _y: &mut [f64],
    ) -> Result<SolveReport, SolverError> {
        Err(SolverError::Backend(format!(
            "the {} solver cannot solve the mixed formulation; use --solver petsc",
            self.name()
        )))
    }
}

/// Settings every backend receives from the scene's `[solver]` table.
#[derive(Debug, Clone, PartialEq)]
pub struct SolverSettings {
    /// Relative tolerance on `||r|| / ||b||`.
    pub rtol: f64,
    /// Iteration cap.
    pub max_iterations: usize,
}

/// Rejects systems with NaN or infinity before any backend sees them, and velocity systems
/// whose `C Λ Cᵀ` is implicit (only [`LinearSolver::solve_mixed`] and the solvers that
/// [`LinearSolver::takes_implicit_coupling`] take those).
pub fn check_finite(system: &VelocitySystem) -> Result<(), SolverError> {
    if system.implicit_coupling {
        return Err(SolverError::Backend(
            "this velocity system holds only M + K (the mixed formulation's); solve its mixed system".into(),
        ));
    }
    check_values(system)
}

/// The NaN and infinity checks of [`check_finite`] alone, for solvers that apply an implicit
/// `C Λ Cᵀ` themselves.
pub fn check_values(system: &VelocitySystem) -> Result<(), SolverError> {
    if let Some(p) = system.rhs.iter().position(|v| !v.is_finite()) {
        return Err(SolverError::NonFinite(format!(
            "right-hand side entry {p} (fluid particle {}) is {}",
            p / system.dim.max(1),
            system.rhs[p]
        )));
    }
    if let Some(p) = system.matrix.values.iter().position(|v| !v.is_finite()) {
        return Err(SolverError::NonFinite(format!(
            "matrix value {p} is {}",
            system.matrix.values[p]
        )));
    }
    Ok(())
}

/// The inner solver of the pressure-Schur preconditioner that `[solver] schur_inner` asks for
/// (`auto`: PETSc when built with it, else native).
fn schur_inner(
    solver: &config::Solver,
    petsc_options: &[String],
) -> Result<Box<dyn schur::SchurSolve>, SolverError> {
    use config::SchurInnerKind;
    let native = || -> Box<dyn schur::SchurSolve> {
        Box::new(schur::JacobiCg::new(
            solver.schur_rtol,
            solver.max_iterations,
        ))
    };
    match solver.schur_inner {
        #[cfg(feature = "petsc")]
        SchurInnerKind::Auto | SchurInnerKind::Petsc => {
            petsc::initialize(petsc_options)?;
            Ok(Box::new(petsc::SchurKsp::new(&solver.petsc)?))
        }
        #[cfg(not(feature = "petsc"))]
        SchurInnerKind::Petsc => Err(SolverError::Backend(
            "[solver] schur_inner = \"petsc\" needs a build with the `petsc` feature; use \"native\"".into(),
        )),
        #[cfg(not(feature = "petsc"))]
        SchurInnerKind::Auto if petsc_options.is_empty() => Ok(native()),
        SchurInnerKind::Native if petsc_options.is_empty() => Ok(native()),
        _ => Err(SolverError::Backend(format!(
            "PETSc options ({}) were given but the pressure-Schur inner solve is native; set [solver] schur_inner = \"petsc\"",
            petsc_options.join(" ")
        ))),
    }
}

/// The solver a scene's `[solver]` table asks for. `petsc_options` are PETSc options from the
/// command line (highest precedence); the native backend rejects them. The PETSc backend
/// initialises PETSc (once per process) with them.
pub fn solver_for_scene(
    solver: &config::Solver,
    petsc_options: &[String],
) -> Result<Box<dyn LinearSolver>, SolverError> {
    let settings = SolverSettings {
        rtol: solver.rtol,
        max_iterations: solver.max_iterations,
    };
    match solver.backend {
        Backend::Native if solver.preconditioner == Preconditioner::PressureSchur => {
            let inner = schur_inner(solver, petsc_options)?;
            Ok(Box::new(NativeCg::with_schur_inner(
                settings,
                solver.preconditioner,
                inner,
            )))
        }
        Backend::Native => {
            if !petsc_options.is_empty() {
                return Err(SolverError::Backend(format!(
                    "PETSc options ({}) were given but the solver backend is `native`; add --solver petsc or set [solver] backend = \"petsc\"",
                    petsc_options.join(" ")
                )));
            }
            Ok(Box::new(NativeCg::new(settings, solver.preconditioner)))
        }
        #[cfg(feature = "petsc")]
        Backend::Petsc => {
            petsc::initialize(petsc_options)?;
            let mixed = match solver.formulation {
                Some(f) => f == config::Formulation::Mixed,
                None => petsc::unset_formulation_is_mixed(&solver.petsc)?,
            };
            if mixed {
                Ok(Box::new(petsc::MixedKsp::new(&settings, &solver.petsc)?))
            } else {
                Ok(Box::new(petsc::PetscKsp::new(&settings, &solver.petsc)?))
            }
        }
        #[cfg(not(feature = "petsc"))]
        Backend::Petsc => Err(SolverError::Backend(
            "solver backend `petsc` is not available in this build (built without the `petsc` feature)".into(),
        )),
    }
}
