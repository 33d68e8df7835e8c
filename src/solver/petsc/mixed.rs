//! The PETSc solver of the mixed formulation ([`MixedSystem`], `[solver] formulation =
//! "mixed"`): one AIJ matrix with the fields `u` and `p` registered by name
//! (`PCFieldSplitSetIS`), so every PCFIELDSPLIT option works from the command line
//! (`-pc_fieldsplit_type`, `-pc_fieldsplit_schur_fact_type`,
//! `-pc_fieldsplit_schur_precondition`, `-fieldsplit_u_…`, `-fieldsplit_p_…`).
//!
//! `-pc_fieldsplit_schur_precondition user` takes mphflow's `S = Λ⁻¹ + Cᵀ M⁻¹ C`
//! ([`MixedSystem::schur`]) as the matrix the `p` split's preconditioner is built from.
//!
//! `-pc_fieldsplit_type gkb` is refused by PETSc ("Matrix is not symmetric/hermitian, GKB is not
//! applicable"): Golub–Kahan needs a symmetric saddle point, and this one is negated on its
//! pressure rows (see [`MixedSystem`]) and has `Λ⁻¹` on its pressure block.
//!
//! Each solve builds a new KSP: the splits' index sets change with the particle count every step,
//! and a set-up PCFIELDSPLIT cannot take new ones. The options database is read each time, so
//! `-ksp_view` shows every solve.

use super::objects::{CsrArrays, IndexSet, Ksp, Mat};
use super::runtime::{self, check, PetscError};
use super::{ffi, BOOMERAMG_DEFAULTS};
use crate::scene::PetscSettings;
use crate::solver::{LinearSolver, SolveReport, SolverError, SolverSettings};
use crate::system::{MixedSystem, VelocitySystem};

/// The mixed formulation's default strategy, below every other option source, chosen by the
/// measurements of `docs/studies/preconditioners.md` (`bubble_rise`, spacings 0.02 to 0.005):
/// flexible GMRES around an upper Schur factorisation (as fast as `full` in iterations, one
/// `u`-block application fewer per iteration), the `u` block by one Jacobi sweep (`M + K` is
/// dominated by its diagonal `ρ/Δt`: ILU or a CG to 1e-6 on it left the outer count unchanged),
/// the Schur complement approximated by `selfp`, `Λ⁻¹ + Cᵀ diag(M + K)⁻¹ C` (an inner CG to 1e-6
/// on it cuts the outer count to 2–3: the approximation is good, the V-cycle is the weak part),
/// with one BoomerAMG V-cycle (the velocity form's settings, and `PRESSURE_SWEEPS`).
pub const MIXED_DEFAULTS: &str = "-pc_fieldsplit_type schur \
     -pc_fieldsplit_schur_fact_type upper -pc_fieldsplit_schur_precondition selfp \
     -fieldsplit_u_ksp_type preonly -fieldsplit_u_pc_type jacobi \
     -fieldsplit_p_ksp_type preonly -fieldsplit_p_pc_type hypre";

/// BoomerAMG's smoothing sweeps per level on the `p` split, by dimension (index `dim - 2`), set
/// at the first solve, when the dimension is known. In 2D two sweeps took the outer count from
/// 32 to 23 (0.02) and from 79 to 52 (0.005) at the same or less time per step; in 3D
/// (`bubble_rise_3d`) they took it from 27 to 19.5 but cost 20 % more per step, so 3D keeps one.
/// No other coarsening, interpolation, threshold, cycle or smoother setting measured moved the
/// count by more than 10 %.
pub const PRESSURE_SWEEPS: [usize; 2] = [2, 1];

/// Whether a PETSc run whose scene leaves `[solver] formulation` unset solves the mixed system:
/// yes unless a `-pc_type` other than `fieldsplit` is asked for (on the command line, in
/// `PETSC_OPTIONS`, or in the scene's `[solver.petsc] options`). Decision: a `-pc_type` names a
/// preconditioner for the velocity system (`-ksp_type cg -pc_type gamg` keeps working as it
/// always has), PCFIELDSPLIT the one the mixed system is made for; `formulation = "mixed"`
/// puts any other PC on the saddle point. Needs [`super::initialize`] first.
pub fn unset_formulation_is_mixed(petsc: &PetscSettings) -> Result<bool, PetscError> {
    let pc = match runtime::option_value("-pc_type")? {
        Some(pc) => Some(pc),
        None => {
            let words: Vec<&str> = petsc.options.split_whitespace().collect();
            words
                .iter()
                .rposition(|w| *w == "-pc_type")
                .and_then(|at| words.get(at + 1))
                .map(|w| w.to_string())
        }
    };
    Ok(pc.is_none_or(|pc| pc == "fieldsplit"))
}

/// Solves [`MixedSystem`]s with PETSc (see the module documentation).
pub struct MixedKsp {
    rtol: f64,
    max_iterations: usize,
    /// The default options this solver put in the database, taken out again on drop so that a
    /// later solver (another `bench` strategy) does not inherit them.
    defaults: Vec<String>,
    /// [`PRESSURE_SWEEPS`] still to be set (at the first solve, which knows the dimension).
    sweeps_pending: bool,
}

impl Drop for MixedKsp {
    fn drop(&mut self) {
        if runtime::running() {
            for name in &self.defaults {
                let _ = runtime::clear_option(name);
            }
        }
    }
}

impl MixedKsp {
    /// The mixed solver; the scene's `[solver.petsc] options` and then [`MIXED_DEFAULTS`] join
    /// the options database at lowest precedence. Needs [`super::initialize`] first.
    pub fn new(settings: &SolverSettings, petsc: &PetscSettings) -> Result<MixedKsp, SolverError> {
        if let Some(lag) = petsc.pc_lag.filter(|&lag| lag > 1) {
            return Err(SolverError::Backend(format!(
                "[solver.petsc] pc_lag = {lag} (--pc-lag) reuses the velocity system's preconditioner, but this run solves the mixed system, which needs a new fieldsplit every step (its fields change size with the particles): add --formulation velocity (or a -pc_type) to lag the velocity system's preconditioner, or drop --pc-lag"
            )));
        }
        runtime::ensure_running()?;
        runtime::insert_with_lowest_precedence(&petsc.options)?;
        let pc_is_fieldsplit = !runtime::option_is_set("-pc_type")?
            || Self::option_value_is("-pc_type", "fieldsplit")?;
        let mut defaults = vec![];
        if pc_is_fieldsplit {
            defaults = runtime::insert_with_lowest_precedence(MIXED_DEFAULTS)?;
            // BoomerAMG's settings of the velocity form, on the p split while it is hypre's
            if !runtime::option_is_set("-fieldsplit_p_pc_hypre_type")?
                && Self::option_value_is("-fieldsplit_p_pc_type", "hypre")?
            {
                let prefixed: String = BOOMERAMG_DEFAULTS
                    .split_whitespace()
                    .map(|w| match w.strip_prefix('-') {
                        Some(name) => format!("-fieldsplit_p_{name}"),
                        None => w.to_string(),
                    })
                    .collect::<Vec<_>>()
                    .join(" ");
                defaults.extend(runtime::insert_with_lowest_precedence(&prefixed)?);
            }
        }
        Ok(MixedKsp {
            rtol: settings.rtol,
            max_iterations: settings.max_iterations,
            sweeps_pending: pc_is_fieldsplit,
            defaults,
        })
    }

    fn option_value_is(name: &str, value: &str) -> Result<bool, PetscError> {
        Ok(runtime::option_value(name)?.as_deref() == Some(value))
    }

    fn solve_checked(
        &mut self,
        sys: &MixedSystem,
        y: &mut [f64],
    ) -> Result<SolveReport, PetscError> {
        let n = sys.unknowns();
        if y.len() != n || sys.rhs.len() != n || sys.matrix.block_rows() != n {
            return Err(PetscError::wrapper(format!(
                "inconsistent mixed system: {} + {} unknowns, {} rows, rhs length {}, guess length {}",
                sys.n_u,
                sys.n_q,
                sys.matrix.block_rows(),
                sys.rhs.len(),
                y.len()
            )));
        }
        if std::mem::take(&mut self.sweeps_pending)
            && Self::option_value_is("-fieldsplit_p_pc_type", "hypre")?
        {
            let sweeps = PRESSURE_SWEEPS[sys.dim.clamp(2, 3) - 2];
            self.defaults
                .extend(runtime::insert_with_lowest_precedence(&format!(
                    "-fieldsplit_p_pc_hypre_boomeramg_grid_sweeps_all {sweeps}"
                ))?);
        }
        // One AIJ over mphflow's own arrays (no insertion), unless `-mat_type` asks for another
        // type. A MATNEST of the four field blocks was measured too and was slower: 0.114 against
        // 0.108 s per solve at `bubble_rise` spacing 0.02, 3.44 against 2.89 s in 3D.
        // Declared before the KSP, so dropped after it: the Mat points into these arrays.
        let mut arrays = match runtime::option_value("-mat_type")? {
            None => CsrArrays::new(&sys.matrix)?,
            Some(_) => None,
        };
        let ksp = Ksp::create()?;
        let pc = ksp.pc()?;
        let a = match arrays.as_mut() {
            Some(arrays) => Mat::over_csr_arrays(arrays)?,
            None => Mat::from_block_csr_unsymmetric(&sys.matrix)?,
        };
        let (fields_u, fields_p) = (
            IndexSet::range(0, sys.n_u)?,
            IndexSet::range(sys.n_u, sys.n_q)?,
        );
        let max_it = ffi::PetscInt::try_from(self.max_iterations).unwrap_or(ffi::PetscInt::MAX);
        let default = ffi::PETSC_DEFAULT as f64;
        // SAFETY: valid KSP, PC, Mat and index sets; names are static C strings. The PC takes its
        // own references to the index sets, the KSP to the Mat.
        unsafe {
            check(ffi::KSPSetType(ksp.0, ffi::KSPFGMRES.as_ptr() as _))?;
            check(ffi::PCSetType(pc, ffi::PCFIELDSPLIT.as_ptr() as _))?;
            check(ffi::KSPSetTolerances(
                ksp.0, self.rtol, default, default, max_it,
            ))?;
            check(ffi::KSPSetInitialGuessNonzero(
                ksp.0,
                ffi::PetscBool::PETSC_TRUE,
            ))?;
            check(ffi::KSPSetOperators(ksp.0, a.0, a.0))?;
            check(ffi::KSPSetFromOptions(ksp.0))?;
        }
        let mut schur_pre = None;
        if ksp.preconditioner()? == "fieldsplit" {
            // SAFETY: as above; the splits are named `u` and `p` for the option prefixes.
            unsafe {
                check(ffi::PCFieldSplitSetIS(pc, c"u".as_ptr(), fields_u.0))?;
                check(ffi::PCFieldSplitSetIS(pc, c"p".as_ptr(), fields_p.0))?;
            }
            // only a Schur fieldsplit has a Schur preconditioner to ask about (GetSchurPre errs
            // for additive, multiplicative and gkb), so the option is read directly
            if Self::option_value_is("-pc_fieldsplit_schur_precondition", "user")? {
                if sys.schur.block_rows() != sys.n_q {
                    return Err(PetscError::wrapper(
                        "-pc_fieldsplit_schur_precondition user asks for mphflow's S, but this mixed system was built without it (the option was set after the step assembled)",
                    ));
                }
                let s = Mat::from_block_csr(&sys.schur)?;
                // SAFETY: valid PC and Mat; the PC takes its own reference.
                check(unsafe {
                    ffi::PCFieldSplitSetSchurPre(
                        pc,
                        ffi::PCFieldSplitSchurPreType::PC_FIELDSPLIT_SCHUR_PRE_USER,
                        s.0,
                    )
                })?;
                schur_pre = Some(s);
            }
        }
        let (mut xv, mut bv) = a.create_vecs()?;
        bv.copy_from(&sys.rhs)?;
        xv.copy_from(y)?;
        // SAFETY: valid KSP and Vecs of the operator's size.
        check(unsafe { ffi::KSPSolve(ksp.0, bv.0, xv.0) })?;
        xv.copy_to(y)?;
        drop(schur_pre);
        let (iterations, converged, reason) = ksp.outcome()?;
        // gkb has no sub-KSP for the pressure; PETSc refuses it before a solve anyway
        let gkb = Self::option_value_is("-pc_fieldsplit_type", "gkb")?;
        let inner_iterations = if gkb {
            0
        } else {
            ksp.last_split_total_iterations()?.unwrap_or(0)
        };
        Ok(SolveReport {
            iterations,
            inner_iterations,
            relative_residual: sys.relative_residual(y),
            converged,
            reason,
            method: ksp.method()?,
            preconditioner: ksp.preconditioner()?,
        })
    }
}

impl LinearSolver for MixedKsp {
    fn name(&self) -> String {
        "petsc".into()
    }

    fn needs_pressure_coupling(&self) -> bool {
        true
    }

    fn solves_mixed(&self) -> bool {
        true
    }

    /// Only `-pc_fieldsplit_schur_precondition user` uses `S`; the scaling needs its diagonal.
    fn needs_schur_matrix(&self) -> bool {
        Self::option_value_is("-pc_fieldsplit_schur_precondition", "user").unwrap_or(true)
    }

    fn solve(&mut self, _: &VelocitySystem, _: &mut [f64]) -> Result<SolveReport, SolverError> {
        Err(SolverError::Backend(
            "the mixed-formulation solver was handed the velocity system; set [solver] formulation = \"velocity\" for it".into(),
        ))
    }

    fn solve_mixed(
        &mut self,
        sys: &MixedSystem,
        y: &mut [f64],
    ) -> Result<SolveReport, SolverError> {
        if let Some(at) = sys
            .rhs
            .iter()
            .chain(&sys.matrix.values)
            .position(|v| !v.is_finite())
        {
            return Err(SolverError::NonFinite(format!("mixed system entry {at}")));
        }
        Ok(self.solve_checked(sys, y)?)
    }
}
