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
//! Each solve builds a new KSP (the options database is read each time, so `-ksp_view` shows
//! every solve): a set-up PCFIELDSPLIT cannot take index sets of other sizes, and the `p` field
//! changes size whenever a wall particle comes within or leaves `R_P` of the fluid. With
//! `[solver.petsc] pc_lag = N` (`--pc-lag N`) the KSP and its preconditioner are kept for up to
//! `N` solves while both fields keep their sizes: the Krylov method then runs on the current
//! operator (the shell over this step's matrix) and applies the preconditioner built from an
//! earlier step's, so each solve still meets `rtol` on its own system.

use super::objects::{CsrArrays, IndexSet, Ksp, Mat, ShellProduct, SplitCsrArrays, Vector};
use super::runtime::{self, check, PetscError};
use super::{ffi, BOOMERAMG_DEFAULTS};
use crate::solver::config::PetscSettings;
use crate::solver::{LinearSolver, SolveReport, SolverError, SolverSettings};
use crate::system::{MixedSystem, VelocitySystem};

/// The mixed formulation's default strategy, below every other option source, chosen by the
/// measurements of `docs/studies/default_strategy/README.md` (`bubble_rise`, spacings 0.02 to
/// 0.005, and `bubble_rise_3d`): flexible GMRES around an upper Schur factorisation (as fast as
/// `full` in iterations, one `u`-block application fewer per iteration), the `u` block by one
/// Jacobi sweep (`M + K` is dominated by its diagonal `ρ/Δt`: ILU or a CG to 1e-6 on it left the
/// outer count unchanged), and the Schur complement by mphflow's own `S = Λ⁻¹ + Cᵀ M⁻¹ C`
/// (`user`, assembled over the pattern of `Cᵀ C`), solved inside the `preonly` `p` split by a CG
/// to rtol 0.1 with GAMG (PCKSP; its smoother is [`PRESSURE_CG_GAMG`], its aggregation
/// [`LATTICE_AGGREGATION`] with the lattice's modes in 2D). The outer count is
/// then 6–7 at every spacing where one BoomerAMG V-cycle on `selfp` (the default until 482820d)
/// needed 21–52, and the step took 0.86× the native pressure-Schur CG's time at 0.02, 0.67× at
/// 0.01, 0.48× at 0.005 and 0.71× in 3D (one `run.sh`, 7aca371). rtol 0.1 was the fastest or
/// within 5 % of it at every size (0.3 and 0.01 measured); BoomerAMG inside the CG took
/// 1.2–1.3× the time with the velocity form's settings, 3–5× with PETSc's.
pub const MIXED_DEFAULTS: &str = "-pc_fieldsplit_type schur \
     -pc_fieldsplit_schur_fact_type upper -pc_fieldsplit_schur_precondition user \
     -fieldsplit_u_ksp_type preonly -fieldsplit_u_pc_type jacobi \
     -fieldsplit_p_ksp_type preonly -fieldsplit_p_pc_type ksp \
     -fieldsplit_p_ksp_ksp_type cg -fieldsplit_p_ksp_ksp_rtol 0.1 -fieldsplit_p_ksp_pc_type gamg";

/// GAMG's level smoother in the default's pressure CG: one Richardson + SOR sweep per level, as
/// in the native pressure-Schur CG's inner solve ([`super::SchurKsp`]), with a diagonal shift
/// of 1e-12. With the lattice's modes as `S`'s near-null space (2D: see
/// [`LATTICE_AGGREGATION`]) an aggregate of fewer carriers than modes leaves zero rows and
/// diagonals on the coarse levels, where SOR would divide by zero. Such a row's restricted
/// residual is zero too, so the shifted sweep leaves its unknown at zero; `S`'s scaled diagonal
/// is 1, so the shift changes no other row measurably. (Before the shift the lattice's modes
/// fell back to GAMG's Chebyshev smoother, with which the V-cycles still grew 1.46× and 1.30×
/// per halving of the spacing.)
pub const PRESSURE_CG_GAMG: &str = "-fieldsplit_p_ksp_mg_levels_ksp_type richardson \
     -fieldsplit_p_ksp_mg_levels_pc_type sor -fieldsplit_p_ksp_mg_levels_ksp_max_it 1 \
     -fieldsplit_p_ksp_mg_levels_pc_sor_diagonal_shift 1e-12";

/// GAMG's aggregation in the default's pressure CG where `S` carries the lattice's pressure
/// modes as its near-null space (`-mphflow_near_null`; unset: `lattice` in 2D, on one process
/// and over ranks, `none` in 3D): plain aggregation, on the squared graph at every level. A
/// smoothed prolongator with four columns per aggregate spreads over `S`'s wide stencil and cost
/// more, in its product and in every V-cycle, than its fewer V-cycles saved. Squaring the graph
/// at every level (`square_graph 10`; PETSc's default squares the finest only) coarsens faster:
/// 0.86–0.88× the time per step at 0.005 (53.5 against 60.0 V-cycles), 0.90–0.95× at 0.01, the same at
/// 0.02, at density ratio 10⁴ and in the viscous `hydrostatic` tank, in two pairs of `bench`
/// rows each (de8611f; in 3D it changed nothing).
///
/// Measured (`docs/studies/default_strategy/README.md`, "The lattice's modes in the default"):
/// without the modes the V-cycles per step grew 1.56× and 1.53× per halving of the spacing at a
/// fixed Δt (GAMG's coarse space misses the near-null pressure fields that alternate with the
/// lattice); with them they grew 1.19× and 1.29× over 5 steps, 1.35× and 1.17× over 10, at
/// 1.00–1.16×, 0.78–0.96× and 0.75–0.89× the time per step at 0.02, 0.01 and 0.005. In 3D the
/// eight modes made the step 1.16× slower, so 3D leaves them out. A distributed `S` gets each
/// rank's rows of the modes, orthonormalised over the ranks ([`Mat::set_near_null_space`]).
pub const LATTICE_AGGREGATION: &str =
    "-fieldsplit_p_ksp_pc_gamg_agg_nsmooths 0 -fieldsplit_p_ksp_pc_gamg_square_graph 10";

/// BoomerAMG's settings on the `p` split by dimension (index `dim - 2`) where
/// `-fieldsplit_p_pc_type hypre` asks for it (the default before the pressure CG), set at the
/// first solve, when the dimension is known, above the velocity form's [`BOOMERAMG_DEFAULTS`].
/// They were measured with `-pc_fieldsplit_schur_precondition selfp`.
/// - 2D: two smoothing sweeps per level took the outer count from 32 to 23 (0.02) and from 79 to
///   52 (0.005) at the same or less time per step. No other coarsening, interpolation,
///   threshold, cycle or smoother setting moved the count by more than 10 %; a threshold of 0.9
///   cost 13–15 % more time per step at 0.02 and 0.01.
/// - 3D (`bubble_rise_3d`): two sweeps took the count from 27 to 19.5 but cost 20 % more per
///   step, so 3D keeps one. `selfp` couples every particle with those within 2 R_P there (about
///   180), and the V-cycle is the most expensive part of the solve: a strength threshold of 0.9,
///   at most 2 interpolation weights per row and aggressive coarsening on 2 levels make it
///   cheaper at the same count (26 against 27), 0.85–0.88× the time per step
///   (docs/studies/default_strategy/README.md).
pub const PRESSURE_AMG: [&str; 2] = [
    "-fieldsplit_p_pc_hypre_boomeramg_grid_sweeps_all 2",
    "-fieldsplit_p_pc_hypre_boomeramg_grid_sweeps_all 1 \
     -fieldsplit_p_pc_hypre_boomeramg_strong_threshold 0.9 \
     -fieldsplit_p_pc_hypre_boomeramg_P_max 2 -fieldsplit_p_pc_hypre_boomeramg_agg_nl 2",
];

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
    /// [`LATTICE_AGGREGATION`] and BoomerAMG's defaults on the `p` split ([`PRESSURE_AMG`],
    /// then [`BOOMERAMG_DEFAULTS`]) still to be decided, at the first solve, which knows the
    /// dimension.
    first_solve_pending: bool,
    /// `-mphflow_pressure_start` ([`super::PRESSURE_START_OPTION`]): whether the step starts `q`
    /// from the last step's pressure as well.
    carries_pressure: bool,
    /// PETSc's copy of the matrix, refilled at every preconditioner build (the Mat over it
    /// lives as long as that preconditioner), under a PC other than PCFIELDSPLIT.
    arrays: CsrArrays,
    /// The same copy as its four field blocks (`uu`, `up`, `pu`, `pp`), the MATNEST under
    /// PCFIELDSPLIT.
    field_arrays: [CsrArrays; 4],
    /// PETSc's copy of mphflow's scaled `S`, the `user` Schur preconditioner (refilled and
    /// living as `arrays`).
    schur_arrays: CsrArrays,
    /// This rank's rows in a distributed solve, refilled every solve (the Mat over them lives
    /// only for that solve).
    split: SplitCsrArrays,
    /// The four field blocks of this rank's rows in a distributed PCFIELDSPLIT solve.
    blocks: [SplitCsrArrays; 4],
    /// This rank's rows of the distributed `user` Schur preconditioner.
    schur_split: SplitCsrArrays,
    /// Rebuild the preconditioner every `pc_lag` solves (1: every solve).
    pc_lag: usize,
    /// The KSP and preconditioner kept for the next solves under `pc_lag > 1`.
    kept: Option<KeptSetup>,
}

/// A set-up KSP kept for later solves of a system with the same field sizes (`pc_lag`).
struct KeptSetup {
    ksp: Ksp,
    /// The assembled Pmat the preconditioner was built from, over [`MixedKsp::field_arrays`]
    /// (or [`MixedKsp::arrays`]), with `S` over [`MixedKsp::schur_arrays`]; those are not
    /// refilled while it lives.
    pmat: Mat,
    /// The splits' index sets and `user` Schur matrix, alive as long as the PC that holds them.
    _fields: (IndexSet, IndexSet),
    _schur_pre: Option<Mat>,
    /// `(n_u, n_q)` of the system it was built for.
    sizes: (usize, usize),
    /// Solves since it was built, that one included.
    solves: usize,
    /// The `p` split's total iterations after the previous solve (PETSc sums them from set-up).
    inner_total: usize,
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
        runtime::ensure_running()?;
        runtime::insert_with_lowest_precedence(&petsc.options)?;
        let pc_is_fieldsplit = Self::pc_is_fieldsplit()?;
        let mut defaults = vec![];
        if pc_is_fieldsplit {
            defaults = runtime::insert_with_lowest_precedence(MIXED_DEFAULTS)?;
            defaults.extend(runtime::insert_with_lowest_precedence(PRESSURE_CG_GAMG)?);
            // an unknown -mphflow_near_null value is an error before the first step
            super::lattice_near_null(true)?;
        }
        let carries_pressure = super::pressure_start_carried()?;
        Ok(MixedKsp {
            carries_pressure,
            rtol: settings.rtol,
            max_iterations: settings.max_iterations,
            first_solve_pending: pc_is_fieldsplit,
            defaults,
            arrays: CsrArrays::default(),
            field_arrays: Default::default(),
            schur_arrays: CsrArrays::default(),
            split: SplitCsrArrays::default(),
            blocks: Default::default(),
            schur_split: SplitCsrArrays::default(),
            pc_lag: petsc.pc_lag.unwrap_or(1).max(1),
            kept: None,
        })
    }

    /// Whether an option asks a PC to use the operator (not the preconditioning matrix) for its
    /// blocks: `-pc_use_amat`, `-pc_fieldsplit_diag_use_amat`, `-pc_fieldsplit_off_diag_use_amat`.
    fn pc_uses_amat() -> Result<bool, PetscError> {
        for name in [
            "-pc_use_amat",
            "-pc_fieldsplit_diag_use_amat",
            "-pc_fieldsplit_off_diag_use_amat",
        ] {
            let value = runtime::option_value(name)?.map(|v| v.to_ascii_lowercase());
            if value.is_some_and(|v| !matches!(v.as_str(), "false" | "no" | "0")) {
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// Whether a mixed step must assemble mphflow's whole `S`: only a Schur fieldsplit under
    /// `-pc_fieldsplit_schur_precondition user` (the default, [`MIXED_DEFAULTS`]) uses it (the
    /// scaling needs only its diagonal; an additive or multiplicative fieldsplit has no Schur
    /// preconditioner); yes when the options cannot be read.
    pub fn wants_schur_matrix() -> bool {
        Self::schur_pre_is_user().unwrap_or(true)
    }

    /// `-pc_fieldsplit_type schur` (PETSc reads enum values case-insensitively) with
    /// `-pc_fieldsplit_schur_precondition user`.
    fn schur_pre_is_user() -> Result<bool, PetscError> {
        let is = |name: &str, value: &str| -> Result<bool, PetscError> {
            Ok(runtime::option_value(name)?.is_some_and(|v| v.eq_ignore_ascii_case(value)))
        };
        Ok(is("-pc_fieldsplit_type", "schur")? && is("-pc_fieldsplit_schur_precondition", "user")?)
    }

    /// Whether the PC is PCFIELDSPLIT: no `-pc_type`, or `-pc_type fieldsplit`.
    fn pc_is_fieldsplit() -> Result<bool, PetscError> {
        Ok(runtime::option_value("-pc_type")?.is_none_or(|pc| pc == "fieldsplit"))
    }

    fn option_value_is(name: &str, value: &str) -> Result<bool, PetscError> {
        Ok(runtime::option_value(name)?.as_deref() == Some(value))
    }

    /// The defaults that wait for the first solve, which knows the dimension: plain aggregation
    /// where `S` gets the lattice's modes ([`LATTICE_AGGREGATION`]), and BoomerAMG's settings
    /// on the `p` split while it is hypre's BoomerAMG: this dimension's ([`PRESSURE_AMG`]), then
    /// the velocity form's (each only where no other source set it).
    fn set_first_solve_defaults(&mut self, dim: usize) -> Result<(), PetscError> {
        if !std::mem::take(&mut self.first_solve_pending) {
            return Ok(());
        }
        if super::lattice_near_null(dim == 2)? {
            self.defaults
                .extend(runtime::insert_with_lowest_precedence(LATTICE_AGGREGATION)?);
        }
        if Self::option_value_is("-fieldsplit_p_pc_type", "hypre")?
            && runtime::option_value("-fieldsplit_p_pc_hypre_type")?
                .is_none_or(|t| t == "boomeramg")
        {
            let prefixed: String = BOOMERAMG_DEFAULTS
                .split_whitespace()
                .map(|w| match w.strip_prefix('-') {
                    Some(name) => format!("-fieldsplit_p_{name}"),
                    None => w.to_string(),
                })
                .collect::<Vec<_>>()
                .join(" ");
            let this_dim = PRESSURE_AMG[dim.clamp(2, 3) - 2];
            self.defaults
                .extend(runtime::insert_with_lowest_precedence(this_dim)?);
            self.defaults
                .extend(runtime::insert_with_lowest_precedence(&prefixed)?);
        }
        Ok(())
    }

    /// Sets up `ksp` on the operator `amat` and the Pmat `a`: flexible GMRES and PCFIELDSPLIT
    /// unless options say otherwise, then the options database; with PCFIELDSPLIT, the splits
    /// `u` and `p` and, under `-pc_fieldsplit_schur_precondition user`, the matrix `schur()`
    /// builds, which is returned to be kept alive as long as the PC.
    fn set_up(
        (rtol, max_iterations): (f64, usize),
        ksp: &Ksp,
        amat: &Mat,
        a: &Mat,
        fields: &(IndexSet, IndexSet),
        schur: impl FnOnce() -> Result<Mat, PetscError>,
    ) -> Result<Option<Mat>, PetscError> {
        let pc = ksp.pc()?;
        let max_it = ffi::PetscInt::try_from(max_iterations).unwrap_or(ffi::PetscInt::MAX);
        let default = ffi::PETSC_DEFAULT as f64;
        // SAFETY: valid KSP, PC, Mat and index sets; names are static C strings. The PC takes its
        // own references to the index sets, the KSP to the Mat.
        unsafe {
            check(ffi::KSPSetType(ksp.0, ffi::KSPFGMRES.as_ptr() as _))?;
            check(ffi::PCSetType(pc, ffi::PCFIELDSPLIT.as_ptr() as _))?;
            check(ffi::KSPSetTolerances(ksp.0, rtol, default, default, max_it))?;
            check(ffi::KSPSetInitialGuessNonzero(
                ksp.0,
                ffi::PetscBool::PETSC_TRUE,
            ))?;
            check(ffi::KSPSetOperators(ksp.0, amat.0, a.0))?;
            check(ffi::KSPSetFromOptions(ksp.0))?;
        }
        if ksp.preconditioner()? != "fieldsplit" {
            return Ok(None);
        }
        // SAFETY: as above; the splits are named `u` and `p` for the option prefixes.
        unsafe {
            check(ffi::PCFieldSplitSetIS(pc, c"u".as_ptr(), fields.0 .0))?;
            check(ffi::PCFieldSplitSetIS(pc, c"p".as_ptr(), fields.1 .0))?;
        }
        // only a Schur fieldsplit has a Schur preconditioner to ask about (GetSchurPre errs
        // for additive, multiplicative and gkb), so the options are read directly
        if !Self::schur_pre_is_user()? {
            return Ok(None);
        }
        let s = schur()?;
        // SAFETY: valid PC and Mat; the PC takes its own reference.
        check(unsafe {
            ffi::PCFieldSplitSetSchurPre(
                pc,
                ffi::PCFieldSplitSchurPreType::PC_FIELDSPLIT_SCHUR_PRE_USER,
                s.0,
            )
        })?;
        Ok(Some(s))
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
        self.set_first_solve_defaults(sys.dim)?;
        let sizes = (sys.n_u, sys.n_q);
        let over_arrays = runtime::option_value("-mat_type")?.is_none();
        let shell_allowed = over_arrays && !Self::pc_uses_amat()?;
        let keep = self.pc_lag > 1;
        if self
            .kept
            .as_ref()
            .is_some_and(|k| !keep || k.sizes != sizes || k.solves >= self.pc_lag)
        {
            // its Pmat points into `self.arrays`: gone before they are refilled
            self.kept = None;
        }
        let mut stale = None;
        if let Some(kept) = self.kept.as_mut() {
            let report = Self::solve_kept(kept, sys, y, shell_allowed)?;
            if report.converged {
                return Ok(report);
            }
            // the kept preconditioner did not converge on this system: a fresh one solves it,
            // and the report counts both attempts
            self.kept = None;
            stale = Some(report);
        }
        // The Pmat over mphflow's own arrays (no insertion), unless `-mat_type` asks for another
        // type: under PCFIELDSPLIT a MATNEST of the four field blocks, from which the fieldsplit
        // takes its blocks without extracting them, else one AIJ. (Extracting them from one
        // AIJ took 12 ms of a 0.12 s step at `bubble_rise` spacing 0.02. A MATNEST had been
        // slower when it was also the Krylov method's operator: 0.114 against 0.108 s per solve
        // at 0.02, 3.44 against 2.89 s in 3D; the operator is now mphflow's own product.)
        // The Mats point into `self.arrays` or `self.field_arrays`, which outlive them (the
        // Mats and the KSP holding them are dropped at the end of this call, or in `self.kept`
        // before the next refill).
        let fields = (
            IndexSet::range(0, sys.n_u)?,
            IndexSet::range(sys.n_u, sys.n_q)?,
        );
        let nested = over_arrays && Self::pc_is_fieldsplit()?;
        let a = if nested {
            let [uu, up, pu, pp] = &mut self.field_arrays;
            CsrArrays::refill_blocks(&sys.matrix, sys.n_u, [uu, up, pu, pp])?;
            let mut blocks = Vec::with_capacity(4);
            for arrays in &mut self.field_arrays {
                blocks.push(Mat::over_csr_arrays(arrays)?);
            }
            Mat::nest([&blocks[0], &blocks[1], &blocks[2], &blocks[3]], &fields)?
        } else if over_arrays {
            self.arrays.refill(&sys.matrix)?;
            Mat::over_csr_arrays(&mut self.arrays)?
        } else {
            Mat::from_block_csr_unsymmetric(&sys.matrix)?
        };
        let ksp = Ksp::create()?;
        // The Krylov method's operator: mphflow's parallel product, unless a PC is told to take
        // its blocks from the operator (which a shell cannot give) or `-mat_type` is set.
        let shell = if shell_allowed {
            // SAFETY: `sys` is borrowed for this whole call; the KSP, the only holder of
            // the shell, is destroyed before the call returns or has its operator set back to
            // the Pmat (`release_operator`).
            Some(unsafe { Mat::shell_over_product(sys)? })
        } else {
            None
        };
        let amat = shell.as_ref().unwrap_or(&a);
        let tolerances = (self.rtol, self.max_iterations);
        let schur_arrays = &mut self.schur_arrays;
        let schur_pre = Self::set_up(tolerances, &ksp, amat, &a, &fields, || {
            if sys.schur.block_rows() != sys.n_q {
                return Err(PetscError::wrapper(
                    "-pc_fieldsplit_schur_precondition user asks for mphflow's S, but this mixed system was built without it (the option was set after the step assembled)",
                ));
            }
            // over mphflow's arrays, as the Pmat (inserting its entries took 6–7 ms of a 0.12 s
            // step at `bubble_rise` spacing 0.02)
            let s = if over_arrays {
                schur_arrays.refill(&sys.schur)?;
                Mat::over_csr_arrays(schur_arrays)?
            } else {
                Mat::from_block_csr(&sys.schur)?
            };
            s.mark_spd()?;
            if super::lattice_near_null(sys.dim == 2)? {
                // not orthonormalised here: the Mat does it, as for a distributed `S`
                let (modes, count) = sys.schur_lattice_modes();
                if count > 0 {
                    s.set_near_null_space(&modes, count)?;
                }
            }
            Ok(s)
        })?;
        let mut kept = KeptSetup {
            ksp,
            pmat: a,
            _fields: fields,
            _schur_pre: schur_pre,
            sizes,
            solves: 0,
            inner_total: 0,
        };
        let mut solved = Self::run_solve(&mut kept, sys, y);
        if keep && solved.as_ref().is_ok_and(|r| r.converged) {
            kept.release_operator()?;
            self.kept = Some(kept);
        }
        drop(shell);
        if let (Ok(report), Some(stale)) = (solved.as_mut(), stale) {
            report.iterations += stale.iterations;
            report.inner_iterations += stale.inner_iterations;
        }
        solved
    }

    /// A solve on the kept preconditioner: this step's operator (the shell over it, or an AIJ
    /// copy where `-mat_type` or a `use_amat` option rules the shell out), the earlier Pmat.
    fn solve_kept(
        kept: &mut KeptSetup,
        sys: &MixedSystem,
        y: &mut [f64],
        shell_allowed: bool,
    ) -> Result<SolveReport, PetscError> {
        let amat = if shell_allowed {
            // SAFETY: `sys` is borrowed for this whole call, and the KSP's operator is set
            // back to the Pmat before it returns.
            unsafe { Mat::shell_over_product(sys)? }
        } else {
            Mat::from_block_csr_unsymmetric(&sys.matrix)?
        };
        // SAFETY: valid KSP and Mats of equal sizes (checked by the caller through `sizes`).
        unsafe {
            check(ffi::KSPSetOperators(kept.ksp.0, amat.0, kept.pmat.0))?;
            check(ffi::KSPSetReusePreconditioner(
                kept.ksp.0,
                ffi::PetscBool::PETSC_TRUE,
            ))?;
        }
        let solved = Self::run_solve(kept, sys, y);
        kept.release_operator()?;
        solved
    }

    /// The distributed solve (issue 17): this rank's rows of the mixed system, numbered over
    /// the ranks by `numbering` (its velocity rows, then its pressure rows, after the lower
    /// ranks'), solved as one matrix of all ranks with the fields `u` and `p` as this rank's
    /// two ranges. Under `-pc_fieldsplit_schur_precondition user`, mphflow's `S` is distributed
    /// too (its rows numbered within the `p` field). On exit `y` holds the answer in the owned
    /// rows (the ghosts' are left to the caller).
    ///
    /// Decisions:
    /// - **The matrix.** Under PCFIELDSPLIT (the default), a MATNEST of the four field blocks,
    ///   each an MPIAIJ over mphflow's arrays: the fieldsplit then takes its blocks from the
    ///   nest instead of extracting them, which took 0.46 s of 10 steps at `bubble_rise` 0.01 on
    ///   2 ranks, as much as on one. Any other PC gets one MPIAIJ over mphflow's arrays, and
    ///   `-mat_type` one matrix of the type it names, filled row by row.
    /// - Every solve builds its KSP (`pc_lag` keeps one only on one process), and the operator
    ///   is the assembled matrix (mphflow's own product is a one-process shell).
    /// - The reported residual is `‖b − 𝒜 y‖ / ‖b‖` of the scaled system over all ranks, as on
    ///   one process.
    pub fn solve_owned_rows(
        &mut self,
        sys: &MixedSystem,
        numbering: &crate::parallel::mixed::MixedNumbering,
        y: &mut [f64],
    ) -> Result<SolveReport, SolverError> {
        let rows = numbering.block_rows();
        let owned_u = numbering.owned_u;
        let local = &numbering.rows;
        if y.len() != sys.unknowns() || owned_u > rows.owned {
            return Err(SolverError::Backend(format!(
                "inconsistent distributed mixed system: {} unknowns, guess length {}, {owned_u} of {} owned rows velocity rows",
                sys.unknowns(),
                y.len(),
                rows.owned
            )));
        }
        self.set_first_solve_defaults(sys.dim)?;
        let fields = (
            IndexSet::range(rows.first, owned_u)?,
            IndexSet::range(rows.first + owned_u, rows.owned - owned_u)?,
        );
        let fieldsplit = Self::pc_is_fieldsplit()?;
        let mat_type_set = runtime::option_value("-mat_type")?.is_some();
        // The Mats point into `self.split` and `self.blocks`, which outlive them (all are
        // dropped at the end of this call, before the next refill).
        let mut blocks = vec![];
        let a = if mat_type_set {
            // the format `-mat_type` names, filled row by row
            Mat::from_block_rows(&sys.matrix, &rows, false)?
        } else if fieldsplit {
            for (arrays, (r, c)) in self.blocks.iter_mut().zip([(0, 0), (0, 1), (1, 0), (1, 1)]) {
                arrays.refill_block(&sys.matrix, &numbering.field_block(sys.n_u, r, c))?;
                blocks.push(Mat::over_split_arrays(arrays)?);
            }
            Mat::nest([&blocks[0], &blocks[1], &blocks[2], &blocks[3]], &fields)?
        } else {
            self.split.refill(&sys.matrix, &rows)?;
            Mat::over_split_arrays(&mut self.split)?
        };
        let ksp = Ksp::create()?;
        let schur = numbering.schur_rows();
        let tolerances = (self.rtol, self.max_iterations);
        let schur_split = &mut self.schur_split;
        let _schur_pre = Self::set_up(tolerances, &ksp, &a, &a, &fields, || {
            if sys.schur.block_rows() != sys.n_q {
                return Err(PetscError::wrapper(
                    "-pc_fieldsplit_schur_precondition user asks for mphflow's S, but this mixed system was built without it",
                ));
            }
            // over mphflow's arrays unless `-mat_type` names a format, as on one process
            let s = if mat_type_set {
                Mat::from_block_rows(&sys.schur, &schur, true)?
            } else {
                schur_split.refill(&sys.schur, &schur)?;
                let s = Mat::over_split_arrays(schur_split)?;
                s.mark_spd()?;
                s
            };
            if super::lattice_near_null(sys.dim == 2)? {
                // this rank's rows of every mode (the same count on every rank, each call
                // below is collective), orthonormalised over the ranks by the Mat
                let count = 1 << sys.dim;
                let (modes, have) = sys.schur_lattice_modes();
                let mut picked = Vec::with_capacity(count * numbering.q_rows.len());
                for k in 0..count {
                    picked.extend(numbering.q_rows.iter().map(|&q| match have == count {
                        true => modes[k * sys.n_q + q],
                        false => 0.0,
                    }));
                }
                s.set_near_null_space(&picked, count)?;
            }
            Ok(s)
        })?;
        let pick = |v: &[f64]| local.iter().map(|&i| v[i]).collect::<Vec<f64>>();
        let (mut xv, mut bv) = (
            Vector::mpi(rows.owned, rows.total)?,
            Vector::mpi(rows.owned, rows.total)?,
        );
        bv.copy_from(&pick(&sys.rhs))?;
        xv.copy_from(&pick(y))?;
        // SAFETY: valid KSP and Vecs of the operator's size.
        check(unsafe { ffi::KSPSolve(ksp.0, bv.0, xv.0) })?;
        let mut mine = vec![0.0; rows.owned];
        xv.copy_to(&mut mine)?;
        for (&i, v) in local.iter().zip(mine) {
            y[i] = v;
        }
        let (iterations, converged, reason) = ksp.outcome()?;
        let inner_iterations = if Self::option_value_is("-pc_fieldsplit_type", "gkb")? {
            0
        } else {
            ksp.last_split_total_iterations()?.unwrap_or(0)
        };
        let mut r = Vector::mpi(rows.owned, rows.total)?;
        a.mult(&xv, &mut r)?;
        r.subtract_from(&bv)?;
        let b_norm = bv.norm()?;
        let r_norm = r.norm()?;
        Ok(SolveReport {
            iterations,
            inner_iterations,
            relative_residual: if b_norm > 0.0 {
                r_norm / b_norm
            } else {
                r_norm
            },
            converged,
            reason,
            method: ksp.method()?,
            preconditioner: ksp.preconditioner()?,
        })
    }

    /// Solves with `kept`'s KSP, whose operators are set, and counts the solve.
    fn run_solve(
        kept: &mut KeptSetup,
        sys: &MixedSystem,
        y: &mut [f64],
    ) -> Result<SolveReport, PetscError> {
        let ksp = &kept.ksp;
        let (mut xv, mut bv) = kept.pmat.create_vecs()?;
        bv.copy_from(&sys.rhs)?;
        xv.copy_from(y)?;
        // SAFETY: valid KSP and Vecs of the operator's size.
        check(unsafe { ffi::KSPSolve(ksp.0, bv.0, xv.0) })?;
        xv.copy_to(y)?;
        kept.solves += 1;
        let (iterations, converged, reason) = ksp.outcome()?;
        // gkb has no sub-KSP for the pressure; PETSc refuses it before a solve anyway
        let gkb = Self::option_value_is("-pc_fieldsplit_type", "gkb")?;
        let total = if gkb {
            0
        } else {
            ksp.last_split_total_iterations()?.unwrap_or(0)
        };
        let inner_iterations = total.saturating_sub(kept.inner_total);
        kept.inner_total = total;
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

impl KeptSetup {
    /// Sets the KSP's operator back to the Pmat, so that it holds no shell over a matrix that
    /// is about to go; the preconditioner stays as it is (reuse is set for the next solve).
    fn release_operator(&mut self) -> Result<(), PetscError> {
        // SAFETY: valid KSP and Mat.
        unsafe {
            check(ffi::KSPSetReusePreconditioner(
                self.ksp.0,
                ffi::PetscBool::PETSC_TRUE,
            ))?;
            check(ffi::KSPSetOperators(self.ksp.0, self.pmat.0, self.pmat.0))
        }
    }
}

/// The Krylov method's operator: [`MixedSystem::mul_vec`], which streams the u block in
/// `dim × dim` blocks (2.1 against 2.9 ms per product at `bubble_rise` spacing 0.01, one
/// process on this 2-core machine), and the scalar matrix's transpose.
impl ShellProduct for MixedSystem {
    fn rows(&self) -> usize {
        self.unknowns()
    }

    fn mul(&self, x: &[f64], y: &mut [f64]) {
        self.mul_vec(x, y);
    }

    fn mul_transpose(&self, x: &[f64], y: &mut [f64]) {
        self.matrix.mul_transpose(x, y);
    }
}

impl LinearSolver for MixedKsp {
    fn name(&self) -> String {
        crate::solver::Backend::Petsc.name().into()
    }

    fn needs_pressure_coupling(&self) -> bool {
        true
    }

    fn solves_mixed(&self) -> bool {
        true
    }

    fn carries_pressure(&self) -> bool {
        self.carries_pressure
    }

    fn needs_schur_matrix(&self) -> bool {
        Self::wants_schur_matrix()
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

#[cfg(test)]
mod tests {
    use super::{LATTICE_AGGREGATION, MIXED_DEFAULTS, PRESSURE_CG_GAMG};
    use std::collections::BTreeMap;

    /// The `"name": "value"` lines of the dict `name = {…}` in the offline script.
    fn script_dict(script: &str, name: &str) -> BTreeMap<String, String> {
        let start = script
            .find(&format!("{name} = {{"))
            .unwrap_or_else(|| panic!("no {name} in examples/fieldsplit_mixed.py"));
        let body = &script[start..start + script[start..].find('}').unwrap()];
        body.lines()
            .filter_map(|line| {
                let (k, v) = line.trim().trim_end_matches(',').split_once(": ")?;
                Some((
                    k.trim_matches('"').to_string(),
                    v.trim_matches('"').to_string(),
                ))
            })
            .collect()
    }

    fn options(words: &str) -> BTreeMap<String, String> {
        let words: Vec<&str> = words.split_whitespace().collect();
        words
            .chunks(2)
            .map(|pair| {
                (
                    pair[0].trim_start_matches('-').to_string(),
                    pair[1].to_string(),
                )
            })
            .collect()
    }

    /// `examples/fieldsplit_mixed.py` runs mphflow's default offline: its defaults must be
    /// this module's, so that a change of the default cannot leave the script behind.
    #[test]
    fn the_offline_script_runs_the_default() {
        let script = include_str!("../../../examples/fieldsplit_mixed.py");
        assert_eq!(script_dict(script, "DEFAULTS"), options(MIXED_DEFAULTS));
        assert_eq!(script_dict(script, "GAMG"), options(PRESSURE_CG_GAMG));
        assert_eq!(script_dict(script, "LATTICE"), options(LATTICE_AGGREGATION));
    }
}
