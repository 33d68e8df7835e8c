//! PETSc KSP backend for the velocity system (cargo feature `petsc`).
//!
//! Start-up: [`initialize`] once per process (the CLI passes the PETSc options it split off argv),
//! then [`PetscKsp::new`] per run; [`options_left`] and [`finalize`] at the end.
//!
//! Options precedence, lowest first: the scene's `[solver.petsc] options`, the `PETSC_OPTIONS`
//! environment variable, the command line. PETSc itself reads the environment and the command line
//! at [`initialize`] (command line wins); [`PetscKsp::new`] then adds the scene options *only where
//! no value is set yet*. The solver defaults (GMRES, hypre BoomerAMG, rtol and iteration cap from
//! the scene) are set before `KSPSetFromOptions`, so every option source overrides them. GMRES
//! is preconditioned from the right unless `-ksp_pc_side` says otherwise, so its stopping test is
//! on the true residual like the native CG's.
//!
//! Decision: the system is symmetrically scaled by its diagonal before every solve
//! (`KSPSetDiagonalScale`, PETSc's `-ksp_diagonal_scale`; `-ksp_diagonal_scale false` turns it
//! off). At density ratio 1000 the gas rows of A = M + K + CΛCᵀ (method.md §4) are about 1000
//! times weaker than the liquid rows, so an unscaled residual of rtol leaves gas velocities with
//! an error of about 1000·rtol (GMRES + BoomerAMG at rtol 1e-10: 2.5e-8 from the native CG on
//! `bubble_rise`). With D^{-1/2} A D^{-1/2} every row counts alike and the same rtol gives 7.6e-9;
//! the stopping test is then on ||D^{-1/2}(b - Ax)|| / ||D^{-1/2} b||. The report's residual is
//! always the true, unscaled one.
//!
//! The options database is process global: options a test sets stay until it clears them
//! ([`set_option`], [`clear_option`]).

pub mod ffi;
mod mixed;
mod objects;
mod runtime;

pub use mixed::{
    unset_formulation_is_mixed, MixedKsp, LATTICE_AGGREGATION, MIXED_DEFAULTS, PRESSURE_CG_GAMG,
};
pub use objects::{
    BinaryViewer, BlockLayout, BlockRows, CsrArrays, IndexSet, Ksp, Mat, ShellProduct,
    SplitCsrArrays, Vector,
};
pub(crate) use runtime::{check_mpi, option_value};
pub use runtime::{
    clear_option, finalize, initialize, initialize_for_tests, initialize_ranks, options_left,
    set_option, PetscError,
};

use super::{check_finite, LinearSolver, SolveReport, SolverError, SolverSettings};
use crate::solver::config::PetscSettings;
use crate::solver::schur::SchurSolve;
use crate::system::VelocitySystem;
use runtime::check;
use std::path::{Path, PathBuf};

/// BoomerAMG settings mphflow uses unless the options database says otherwise (decision):
/// HMIS coarsening, extended+i interpolation with at most 4 entries per row, one level of
/// aggressive coarsening and strong threshold 0.5 (hypre's advice for 2D/3D systems) instead of
/// PETSc's Falgout/classical defaults. Measured on `bubble_rise` at spacing 0.01 (20,000 fluid
/// particles, 2 steps, one thread; `docs/studies/resolution_scaling.md`): GMRES needs the
/// same 1,004 iterations per step, at 40 s instead of 115 s per step, and the run peaks at
/// 224 MiB instead of 280–313 MiB (operator complexity 1.07 instead of 2.53).
pub const BOOMERAMG_DEFAULTS: &str = "-pc_hypre_boomeramg_coarsen_type HMIS \
     -pc_hypre_boomeramg_interp_type ext+i -pc_hypre_boomeramg_P_max 4 \
     -pc_hypre_boomeramg_agg_nl 1 -pc_hypre_boomeramg_strong_threshold 0.5";

/// The PETSc solver: one KSP for the whole run, a new AIJ matrix every step.
pub struct PetscKsp {
    ksp: Ksp,
    /// Rebuild the preconditioner every `pc_lag` solves (1: every solve).
    pc_lag: usize,
    /// Solves since the preconditioner was last rebuilt; `None` before the first build.
    solves_since_setup: Option<usize>,
    /// Unknowns of the previous solve; a change resets the KSP.
    last_unknowns: Option<usize>,
}

impl PetscKsp {
    /// A KSP with the defaults GMRES + hypre BoomerAMG and `settings`' rtol and iteration cap,
    /// then overridden by the options database (scene options added below env and command line).
    /// Needs [`initialize`] first.
    pub fn new(settings: &SolverSettings, petsc: &PetscSettings) -> Result<PetscKsp, SolverError> {
        runtime::ensure_running()?;
        runtime::insert_with_lowest_precedence(&petsc.options)?;
        let ksp = Ksp::create()?;
        let max_it = ffi::PetscInt::try_from(settings.max_iterations).unwrap_or(ffi::PetscInt::MAX);
        let pc = ksp.pc()?;
        // SAFETY: valid KSP and PC; type names are static C strings.
        unsafe {
            check(ffi::KSPSetType(ksp.0, ffi::KSPGMRES.as_ptr() as _))?;
            check(ffi::PCSetType(pc, ffi::PCHYPRE.as_ptr() as _))?;
            check(ffi::PCHYPRESetType(pc, c"boomeramg".as_ptr()))?;
            let default = ffi::PETSC_DEFAULT as f64;
            check(ffi::KSPSetTolerances(
                ksp.0,
                settings.rtol,
                default,
                default,
                max_it,
            ))?;
            check(ffi::KSPSetInitialGuessNonzero(
                ksp.0,
                ffi::PetscBool::PETSC_TRUE,
            ))?;
            check(ffi::KSPSetDiagonalScale(ksp.0, ffi::PetscBool::PETSC_TRUE))?;
            check(ffi::KSPSetFromOptions(ksp.0))?;
        }
        if ksp.preconditioner()? == "hypre" && !runtime::option_is_set("-pc_hypre_type")? {
            runtime::insert_with_lowest_precedence(BOOMERAMG_DEFAULTS)?;
            // SAFETY: valid KSP; reads the BoomerAMG options just added.
            check(unsafe { ffi::KSPSetFromOptions(ksp.0) })?;
        }
        // GMRES preconditioned from the right monitors the true residual, so `rtol` means
        // ||b - Ax|| / ||b|| as for the native CG; `-ksp_pc_side left` restores PETSc's default.
        if ksp.method()? == "gmres" && !runtime::option_is_set("-ksp_pc_side")? {
            // SAFETY: valid KSP.
            check(unsafe { ffi::KSPSetPCSide(ksp.0, ffi::PCSide::PC_RIGHT) })?;
        }
        Ok(PetscKsp {
            ksp,
            pc_lag: petsc.pc_lag.unwrap_or(1).max(1),
            solves_since_setup: None,
            last_unknowns: None,
        })
    }

    /// The Krylov method after options (e.g. `gmres`, `cg`).
    pub fn method(&self) -> Result<String, SolverError> {
        Ok(self.ksp.method()?)
    }

    /// The preconditioner type after options (e.g. `hypre`, `jacobi`).
    pub fn preconditioner(&self) -> Result<String, SolverError> {
        Ok(self.ksp.preconditioner()?)
    }

    /// `(rtol, max_it)` after options.
    pub fn tolerances(&self) -> Result<(f64, usize), SolverError> {
        Ok(self.ksp.tolerances()?)
    }

    fn report(
        &self,
        iterations: usize,
        relative_residual: f64,
        reason: (bool, String),
    ) -> Result<SolveReport, PetscError> {
        Ok(SolveReport {
            iterations,
            inner_iterations: 0,
            relative_residual,
            converged: reason.0,
            reason: reason.1,
            method: self.ksp.method()?,
            preconditioner: self.ksp.preconditioner()?,
        })
    }

    fn solve_checked(
        &mut self,
        system: &VelocitySystem,
        x: &mut [f64],
    ) -> Result<SolveReport, PetscError> {
        let n = system.unknowns();
        if system.matrix.bs != system.dim
            || system.matrix.block_rows() != system.n_fluid
            || system.rhs.len() != n
        {
            return Err(PetscError::wrapper(format!(
                "inconsistent velocity system: dim {}, block size {}, {} fluid particles, {} block rows, rhs length {}",
                system.dim,
                system.matrix.bs,
                system.n_fluid,
                system.matrix.block_rows(),
                system.rhs.len()
            )));
        }
        if x.len() != n {
            return Err(PetscError::wrapper(format!(
                "initial guess has length {}, the system {n} unknowns",
                x.len()
            )));
        }
        if system.rhs.iter().all(|&b| b == 0.0) {
            x.iter_mut().for_each(|v| *v = 0.0);
            return self.report(0, 0.0, (true, "CONVERGED_ATOL".into()));
        }
        let a = Mat::from_block_csr(&system.matrix)?;
        let (mut xv, mut bv) = a.create_vecs()?;
        bv.copy_from(&system.rhs)?;
        self.run(&a, &mut xv, &bv, x, n)?;
        let (iterations, converged, reason) = self.ksp.outcome()?;
        // The KSP's own norm may be the preconditioned one (GMRES, left preconditioning).
        let relative_residual = system.relative_residual(x);
        self.report(iterations, relative_residual, (converged, reason))
    }
}

impl PetscKsp {
    /// One KSP solve of `a` with right-hand side `bv` and initial guess `x` (this rank's
    /// part), the answer written back to `x` and left in `xv`; `n` is the global number of
    /// unknowns.
    fn run(
        &mut self,
        a: &Mat,
        xv: &mut Vector,
        bv: &Vector,
        x: &mut [f64],
        n: usize,
    ) -> Result<(), PetscError> {
        if self.last_unknowns.is_some_and(|m| m != n) {
            // PETSc cannot change operator sizes on a set-up KSP.
            // SAFETY: valid KSP; keeps its type and options.
            check(unsafe { ffi::KSPReset(self.ksp.0) })?;
            self.solves_since_setup = None;
        }
        self.last_unknowns = Some(n);
        let rebuild = self.solves_since_setup.is_none_or(|k| k >= self.pc_lag);
        let reuse = if rebuild {
            ffi::PetscBool::PETSC_FALSE
        } else {
            ffi::PetscBool::PETSC_TRUE
        };
        xv.copy_from(x)?;
        // SAFETY: valid KSP, Mat and Vecs; the KSP takes its own reference to the Mat.
        unsafe {
            check(ffi::KSPSetOperators(self.ksp.0, a.0, a.0))?;
            check(ffi::KSPSetReusePreconditioner(self.ksp.0, reuse))?;
            check(ffi::KSPSolve(self.ksp.0, bv.0, xv.0))?;
        }
        self.solves_since_setup = Some(if rebuild {
            1
        } else {
            self.solves_since_setup.unwrap_or(0) + 1
        });
        xv.copy_to(x)
    }

    /// Solves the block rows this rank owns (issue 17) of a velocity system assembled on its
    /// local particles, owned fluid first: rows `0..rows.owned` of `system` go into a
    /// distributed AIJ matrix (MPIAIJ with block size `dim`) in the global numbering `rows`,
    /// with every option of the single-rank path. `x` holds this rank's `dim · rows.owned`
    /// unknowns: the initial guess, then the answer. Every rank must call it together. The
    /// reported residual is the true `‖b − A x‖ / ‖b‖` over all ranks.
    pub fn solve_block_rows(
        &mut self,
        system: &VelocitySystem,
        rows: &BlockRows,
        x: &mut [f64],
    ) -> Result<SolveReport, SolverError> {
        check_finite(system)?;
        let d = system.dim;
        let n_local = d * rows.owned;
        if x.len() != n_local || system.rhs.len() < n_local || system.matrix.bs != d {
            return Err(SolverError::Backend(format!(
                "inconsistent distributed system: {} owned block rows of size {d}, block size {}, rhs length {}, initial guess length {}",
                rows.owned,
                system.matrix.bs,
                system.rhs.len(),
                x.len()
            )));
        }
        let a = Mat::from_block_rows(&system.matrix, rows, true)?;
        let (mut xv, mut bv) = a.create_vecs()?;
        bv.copy_from(&system.rhs[..n_local])?;
        let b_norm = bv.norm()?;
        if b_norm == 0.0 {
            x.iter_mut().for_each(|v| *v = 0.0);
            return Ok(self.report(0, 0.0, (true, "CONVERGED_ATOL".into()))?);
        }
        // `-ksp_diagonal_scale` leaves A and b scaled after the solve unless told to undo it;
        // the true residual below needs them as assembled.
        // SAFETY: valid KSP.
        check(unsafe { ffi::KSPSetDiagonalScaleFix(self.ksp.0, ffi::PetscBool::PETSC_TRUE) })
            .map_err(SolverError::from)?;
        self.run(&a, &mut xv, &bv, x, d * rows.total)?;
        let (iterations, converged, reason) = self.ksp.outcome()?;
        let (mut r, _) = a.create_vecs()?;
        a.mult(&xv, &mut r)?;
        r.subtract_from(&bv)?;
        let relative_residual = r.norm()? / b_norm;
        Ok(self.report(iterations, relative_residual, (converged, reason))?)
    }
}

impl LinearSolver for PetscKsp {
    fn name(&self) -> String {
        crate::solver::Backend::Petsc.name().into()
    }

    fn solve(
        &mut self,
        system: &VelocitySystem,
        x: &mut [f64],
    ) -> Result<SolveReport, SolverError> {
        check_finite(system)?;
        self.solve_checked(system, x).map_err(|e| {
            // PetscMallocAlign's failures arrive with other codes too (4008 seen here)
            let oom = e.code == PETSC_ERR_MEM || e.message.starts_with("PetscMallocAlign()");
            if !oom {
                return e.into();
            }
            let strategy = match (self.ksp.method(), self.ksp.preconditioner()) {
                (Ok(k), Ok(p)) => format!("-ksp_type {k} -pc_type {p}"),
                _ => "this KSP and PC".into(),
            };
            SolverError::Backend(format!(
                "out of memory: PETSc could not allocate what {strategy} needs for {} unknowns ({}); a direct factorization (-pc_type lu or cholesky) grows much faster than the system, so choose an iterative preconditioner (e.g. -pc_type hypre or gamg) or a coarser spacing",
                system.unknowns(),
                e.message
            ))
        })
    }
}

/// mphflow's own entry in PETSc's options database: `-mphflow_near_null lattice` gives every `S`
/// that mphflow hands to PETSc (the pressure-Schur CG's inner matrix, the mixed form's
/// `-pc_fieldsplit_schur_precondition user` matrix) the lattice's pressure modes as its
/// near-null space ([`crate::system::PressureCoupling::lattice_modes`]); `none` gives none.
/// GAMG builds its coarse spaces from them, other PCs ignore them. Unset, the mixed form's `S`
/// gets them in 2D (on one process and over ranks) and the pressure-Schur CG's never ([`LATTICE_AGGREGATION`]
/// says why).
pub const NEAR_NULL_OPTION: &str = "-mphflow_near_null";

/// Whether [`NEAR_NULL_OPTION`] asks for the lattice's pressure modes, `unset` where it is not
/// given; an unknown value is an error naming the option and its values. Needs [`initialize`]
/// first.
pub fn lattice_near_null(unset: bool) -> Result<bool, PetscError> {
    match runtime::option_value(NEAR_NULL_OPTION)?.as_deref() {
        None => Ok(unset),
        Some("none") => Ok(false),
        Some("lattice") => Ok(true),
        Some("") => Err(PetscError::wrapper(format!(
            "{NEAR_NULL_OPTION} needs a value: lattice or none"
        ))),
        Some(other) => Err(PetscError::wrapper(format!(
            "{NEAR_NULL_OPTION} {other}: unknown value; use lattice (the lattice's pressure modes as the near-null space of S, for GAMG) or none"
        ))),
    }
}

/// mphflow's own entry in PETSc's options database for the mixed form's start:
/// `-mphflow_pressure_start carried` (unset: the default) starts each solve's `q` on the line
/// between the `q` consistent with `uⁿ` and the last step's pressure, at the point of least
/// residual; `consistent` starts from the first alone, as before issue 15's carried start
/// ([`crate::system::CarriedPressure`] says why and what it saves).
pub const PRESSURE_START_OPTION: &str = "-mphflow_pressure_start";

/// Whether [`PRESSURE_START_OPTION`] asks for the carried start; an unknown value is an error
/// naming the option and its values. Needs [`initialize`] first.
pub fn pressure_start_carried() -> Result<bool, PetscError> {
    match runtime::option_value(PRESSURE_START_OPTION)?.as_deref() {
        None | Some("carried") => Ok(true),
        Some("consistent") => Ok(false),
        Some(other) => Err(PetscError::wrapper(format!(
            "{PRESSURE_START_OPTION} {}: unknown value; use carried (q from the last step's pressure as well, the default) or consistent (q = Λ(Cᵀuⁿ + d^w) alone)",
            if other.is_empty() { "with no value" } else { other }
        ))),
    }
}

/// PETSc's `PETSC_ERR_MEM` (petscerror.h): unable to allocate requested memory.
const PETSC_ERR_MEM: i32 = 55;

/// The inner solver of the pressure-Schur preconditioner ([`crate::solver::schur`]): a KSP with
/// options prefix `schur_` on the scalar pressure matrix `S`. Defaults: CG to rtol 1e-7 with
/// GAMG, whose level smoother is one Richardson + SOR sweep; every default yields to
/// `-schur_…` options. Measured on `bubble_rise` (docs/performance.md) against rtol 1e-6 with two
/// sweeps: 0.74 instead of 1.03 s per step at spacing 0.01 (2 outer iterations instead of 3),
/// 5.7 instead of 7.4 s at 0.005, and 5 % slower at 0.02. The operator and vectors are
/// replaced each step; the KSP lives for the run.
pub struct SchurKsp {
    ksp: Ksp,
    operator: Option<(Mat, Vector, Vector)>,
    rows: Option<usize>,
    /// The near-null vectors for the next operator (orthonormal), and how many.
    near_null: (Vec<f64>, usize),
    /// Whether `-mphflow_near_null lattice` asks for them.
    lattice_near_null: bool,
    /// The smoother defaults this KSP set, cleared with it so that the next strategy of a
    /// `bench` run starts from the same database.
    defaults: Vec<String>,
}

impl Drop for SchurKsp {
    fn drop(&mut self) {
        if runtime::running() {
            for name in &self.defaults {
                let _ = runtime::clear_option(name);
            }
        }
    }
}

impl SchurKsp {
    /// A new inner KSP; the scene's `[solver.petsc] options` join the database at lowest
    /// precedence as for [`PetscKsp::new`]. Needs [`initialize`] first.
    pub fn new(petsc: &PetscSettings) -> Result<SchurKsp, SolverError> {
        runtime::ensure_running()?;
        runtime::insert_with_lowest_precedence(&petsc.options)?;
        let ksp = Ksp::create()?;
        let pc = ksp.pc()?;
        let default = ffi::PETSC_DEFAULT as f64;
        // SAFETY: valid KSP and PC; prefix and type names are static C strings.
        unsafe {
            check(ffi::KSPSetOptionsPrefix(ksp.0, c"schur_".as_ptr()))?;
            check(ffi::KSPSetType(ksp.0, ffi::KSPCG.as_ptr() as _))?;
            check(ffi::KSPSetTolerances(ksp.0, 1e-7, default, default, 10_000))?;
            check(ffi::PCSetType(pc, ffi::PCGAMG.as_ptr() as _))?;
            check(ffi::KSPSetFromOptions(ksp.0))?;
        }
        // GAMG's default Chebyshev/Jacobi smoother needs 1.5 times the iterations on S; the
        // SOR smoother is set only when GAMG is in use, so no option is left unused otherwise.
        // With the lattice's near-null space GAMG's coarse levels can have zero diagonals
        // (an aggregate with fewer particles than modes), where SOR fails: GAMG keeps its own.
        let near_null = lattice_near_null(false)?;
        let mut defaults = vec![];
        if ksp.preconditioner()? == "gamg" && !near_null {
            defaults = runtime::insert_with_lowest_precedence(
                "-schur_mg_levels_ksp_type richardson -schur_mg_levels_pc_type sor \
                 -schur_mg_levels_ksp_max_it 1",
            )?;
            // SAFETY: valid KSP.
            check(unsafe { ffi::KSPSetFromOptions(ksp.0) })?;
        }
        Ok(SchurKsp {
            ksp,
            operator: None,
            rows: None,
            near_null: (Vec::new(), 0),
            lattice_near_null: near_null,
            defaults,
        })
    }
}

impl SchurSolve for SchurKsp {
    /// `ksp+pc`, e.g. `preonly+hypre`.
    fn name(&self) -> String {
        match (self.ksp.method(), self.ksp.preconditioner()) {
            (Ok(m), Ok(p)) => format!("{m}+{p}"),
            _ => "petsc".into(),
        }
    }

    /// Kept for the next [`SchurSolve::setup`], under `-mphflow_near_null lattice` only; the
    /// Mat orthonormalises them ([`Mat::set_near_null_space`]).
    fn set_near_null_space(&mut self, vectors: &[f64], count: usize) {
        let (kept, n) = &mut self.near_null;
        kept.clear();
        *n = 0;
        if self.lattice_near_null && count > 0 && vectors.len().is_multiple_of(count) {
            kept.extend_from_slice(vectors);
            *n = count;
        }
    }

    /// Takes this step's `S` (scalar) as operator, with the near-null space if asked for; the
    /// preconditioner is rebuilt at the next solve.
    fn setup(&mut self, s: &crate::system::BlockCsr) -> Result<(), SolverError> {
        let a = Mat::from_block_csr(s)?;
        let (vectors, count) = &self.near_null;
        if *count > 0 && vectors.len() == count * s.rows() {
            a.set_near_null_space(vectors, *count)?;
        }
        let n = s.rows();
        if self.rows.is_some_and(|m| m != n) {
            // SAFETY: valid KSP; sizes cannot change on a set-up KSP.
            check(unsafe { ffi::KSPReset(self.ksp.0) })?;
        }
        self.rows = Some(n);
        let (x, b) = a.create_vecs()?;
        // SAFETY: valid KSP and Mat; the KSP takes its own reference.
        check(unsafe { ffi::KSPSetOperators(self.ksp.0, a.0, a.0) })?;
        self.operator = Some((a, x, b));
        Ok(())
    }

    /// `y ≈ S⁻¹ t` (the operator is the `S` of the last setup); returns the inner iterations
    /// (at least 1: `preonly` reports 0).
    fn solve(
        &mut self,
        _s: &crate::system::BlockCsr,
        t: &[f64],
        y: &mut [f64],
    ) -> Result<usize, SolverError> {
        let Some((_, x, b)) = &mut self.operator else {
            return Err(PetscError::wrapper("pressure-Schur inner solve before its setup").into());
        };
        b.copy_from(t)?;
        let mut iterations: ffi::PetscInt = 0;
        let mut reason = ffi::KSPConvergedReason(0);
        // SAFETY: valid KSP and Vecs of the operator's size; out-pointers are valid.
        unsafe {
            check(ffi::KSPSolve(self.ksp.0, b.0, x.0))?;
            check(ffi::KSPGetIterationNumber(self.ksp.0, &mut iterations))?;
            check(ffi::KSPGetConvergedReason(self.ksp.0, &mut reason))?;
        }
        if reason.0 < 0 {
            return Err(SolverError::Backend(format!(
                "the pressure-Schur inner solve ({}) diverged (KSPConvergedReason {}); try -schur_ksp_type preonly or another -schur_pc_type",
                self.name(),
                reason.0
            )));
        }
        x.copy_to(y)?;
        Ok(iterations.max(1) as usize)
    }
}

/// Writes `A` then `b` to `dir/stem.bin` in PETSc binary format (plus PETSc's `dir/stem.bin.info`
/// with the block size), readable by `MatLoad`/`VecLoad` (e.g. KSP tutorial ex10 `-f0`) and by
/// [`load_system`]. `dir` must exist. Returns the path of the `.bin` file.
pub fn dump_system(
    system: &VelocitySystem,
    dir: &Path,
    stem: &str,
) -> Result<PathBuf, SolverError> {
    let path = dir.join(format!("{stem}.bin"));
    let a = Mat::from_block_csr(&system.matrix)?;
    let (_, mut b) = a.create_vecs()?;
    b.copy_from(&system.rhs)?;
    let viewer = BinaryViewer::open(&path, true)?;
    a.view(&viewer)?;
    b.view(&viewer)?;
    viewer.close()?;
    Ok(path)
}

/// What [`dump_mixed_system`] wrote besides the matrix, the right-hand side and the fields.
pub struct MixedDump {
    /// The file.
    pub path: PathBuf,
    /// Whether mphflow's scaled `S` (the `user` Schur preconditioner) follows the index sets.
    pub schur: bool,
    /// How many near-null vectors of that `S` (`-mphflow_near_null lattice`) follow it.
    pub near_null_vectors: usize,
}

/// Writes the mixed system ([`MixedSystem`](crate::system::MixedSystem)) to `dir/stem.bin` in
/// PETSc binary format: the matrix, the right-hand side, the index sets of the fields `u` and
/// `p` (`MatLoad`, `VecLoad`, `ISLoad`, `ISLoad`), then, where the step assembled it, mphflow's
/// scaled `S` (`MatLoad`) and its orthonormal lattice near-null vectors (`VecLoad` each), so that
/// `examples/fieldsplit_mixed.py` can run the default's `user` Schur preconditioner offline.
pub fn dump_mixed_system(
    system: &crate::system::MixedSystem,
    dir: &Path,
    stem: &str,
) -> Result<MixedDump, SolverError> {
    let path = dir.join(format!("{stem}.bin"));
    let a = Mat::from_block_csr_unsymmetric(&system.matrix)?;
    let (_, mut b) = a.create_vecs()?;
    b.copy_from(&system.rhs)?;
    let viewer = BinaryViewer::open(&path, true)?;
    a.view(&viewer)?;
    b.view(&viewer)?;
    IndexSet::range(0, system.n_u)?.view(&viewer)?;
    IndexSet::range(system.n_u, system.n_q)?.view(&viewer)?;
    let schur = system.schur.block_rows() == system.n_q && system.n_q > 0;
    let mut near_null_vectors = 0;
    if schur {
        let s = Mat::from_block_csr(&system.schur)?;
        s.view(&viewer)?;
        let (modes, count) = system.schur_near_null_space();
        let (_, mut v) = s.create_vecs()?;
        for mode in modes.chunks_exact(system.n_q) {
            v.copy_from(mode)?;
            v.view(&viewer)?;
        }
        near_null_vectors = count;
    }
    viewer.close()?;
    Ok(MixedDump {
        path,
        schur,
        near_null_vectors,
    })
}

/// Reads a system written by [`dump_system`] (needs its `.info` file for the block size).
pub fn load_system(path: &Path) -> Result<VelocitySystem, SolverError> {
    let viewer = BinaryViewer::open(path, false)?;
    let a = Mat::load(&viewer)?;
    let b = Vector::load(&viewer)?;
    let matrix = a.to_block_csr()?;
    let mut rhs = vec![0.0; b.size()?];
    b.copy_to(&mut rhs)?;
    Ok(VelocitySystem {
        dim: matrix.bs,
        n_fluid: matrix.block_rows(),
        matrix,
        rhs,
        coupling: Default::default(),
        divergence: Default::default(),
        implicit_coupling: false,
    })
}
