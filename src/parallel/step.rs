//! One rank's part in a distributed time step (issue 17): [`RankShare`] is the
//! [`StepDistribution`] of [`crate::step::Simulation::distributed`], over the layers of this
//! module (partition, exchange, the distributed solves).
//!
//! Decisions (the first distributed step):
//! - **Halo.** Ghosts within `R_max` of the rank's region, the reach every owned row and force
//!   needs once the ghosts' derived values (`ε`, `ε_P`, `nᵃ`, `G`) are exchanged after the
//!   density stage (`super::assemble`).
//! - **Regions** come from cell bisection of the particles, with cells of `R_max`; a rebalance
//!   (`Simulation::rebalance`, when `Simulation::rebalance_due`) gathers the particles and
//!   calls [`StepDistribution::share`] again with the current positions.
//! - **Solve.** The native block-Jacobi CG over ranks (`super::cg`), or (feature `petsc`)
//!   PETSc's KSP on one MPIAIJ matrix of the owned rows (`PetscKsp::solve_block_rows`), with
//!   every PETSc option.

use super::comm::Communicator;
use super::exchange::{FluidNumbering, LocalParticles};
#[cfg(feature = "petsc")]
use super::mixed::MixedNumbering;
use super::partition::{CellBisection, Decomposition, Partitioner};
use crate::particles::neighbours::BoxGeometry;
use crate::particles::Particles;
use crate::solver::{SolveReport, SolverError, SolverSettings};
use crate::step::StepDistribution;
use crate::system::{MixedSystem, VelocitySystem};

/// Who solves the owned rows.
pub enum RankSolver {
    /// The native block-Jacobi CG over ranks.
    NativeCg(SolverSettings),
    /// PETSc's KSP on the distributed matrix (velocity formulation).
    #[cfg(feature = "petsc")]
    Petsc(Box<crate::solver::PetscKsp>),
    /// PETSc's KSP on the distributed mixed matrix with the fields `u` and `p` (mixed
    /// formulation: the default PETSc strategy, PCFIELDSPLIT).
    #[cfg(feature = "petsc")]
    PetscMixed(Box<crate::solver::petsc::MixedKsp>),
}

impl RankSolver {
    /// The solver of a scene's `[solver]` table for a distributed run. Decisions: the native
    /// backend is the block-Jacobi CG over ranks (its pressure-Schur form is refused); PETSc
    /// solves the formulation it solves on one process: the mixed one unless the scene sets
    /// `formulation = "velocity"` or a `-pc_type` other than `fieldsplit` is asked for
    /// ([`crate::solver::petsc::unset_formulation_is_mixed`]). PETSc must be running.
    pub fn for_scene(solver: &crate::solver::config::Solver) -> Result<Self, String> {
        use crate::solver::config::{Backend, Preconditioner};
        let settings = SolverSettings {
            rtol: solver.rtol,
            max_iterations: solver.max_iterations,
        };
        match solver.backend {
            Backend::Native if solver.preconditioner == Preconditioner::PressureSchur => Err(
                "the native pressure-Schur CG does not run over MPI ranks yet: set [solver] preconditioner = \"block-jacobi\" (--set solver.preconditioner='\"block-jacobi\"'), or run with --solver petsc".into(),
            ),
            Backend::Native => Ok(RankSolver::NativeCg(settings)),
            #[cfg(feature = "petsc")]
            Backend::Petsc if Self::petsc_mixed(solver)? => {
                crate::solver::petsc::MixedKsp::new(&settings, &solver.petsc)
                    .map(|k| RankSolver::PetscMixed(Box::new(k)))
                    .map_err(|e| e.to_string())
            }
            #[cfg(feature = "petsc")]
            Backend::Petsc => crate::solver::PetscKsp::new(&settings, &solver.petsc)
                .map(|k| RankSolver::Petsc(Box::new(k)))
                .map_err(|e| e.to_string()),
            #[cfg(not(feature = "petsc"))]
            Backend::Petsc => Err("this mphflow was built without PETSc".into()),
        }
    }

    /// Whether PETSc solves the mixed formulation, as on one process.
    #[cfg(feature = "petsc")]
    fn petsc_mixed(solver: &crate::solver::config::Solver) -> Result<bool, String> {
        match solver.formulation {
            Some(f) => Ok(f == crate::solver::config::Formulation::Mixed),
            None => crate::solver::petsc::unset_formulation_is_mixed(&solver.petsc)
                .map_err(|e| e.to_string()),
        }
    }

    /// The solver a distributed [`crate::step::Simulation`] is built with: it only tells the
    /// step which system to assemble (the velocity system with an assembled `C Λ Cᵀ`, or the
    /// mixed system); the rank solver solves it.
    pub fn step_solver(
        solver: &crate::solver::config::Solver,
    ) -> Result<Box<dyn crate::solver::LinearSolver>, String> {
        #[cfg(feature = "petsc")]
        if solver.backend == crate::solver::config::Backend::Petsc && Self::petsc_mixed(solver)? {
            return Ok(Box::new(MixedAssembly));
        }
        Ok(Box::new(crate::solver::native_cg::NativeCg::new(
            SolverSettings {
                rtol: solver.rtol,
                max_iterations: solver.max_iterations,
            },
            crate::solver::config::Preconditioner::BlockJacobi,
        )))
    }

    /// What the run's header calls it.
    pub fn name(&self) -> String {
        match self {
            RankSolver::NativeCg(_) => "native block-Jacobi CG over the ranks".into(),
            #[cfg(feature = "petsc")]
            RankSolver::Petsc(_) => {
                "PETSc KSP on the MPIAIJ matrix of all ranks (velocity formulation)".into()
            }
            #[cfg(feature = "petsc")]
            RankSolver::PetscMixed(_) => {
                "PETSc KSP on the mixed system of all ranks, fields u and p (mixed formulation)"
                    .into()
            }
        }
    }
}

/// The step solver of a distributed mixed run ([`RankSolver::step_solver`]): it asks for the
/// mixed system (with `S` where `-pc_fieldsplit_schur_precondition user` wants it) and solves
/// nothing itself; [`RankSolver::PetscMixed`] does.
#[cfg(feature = "petsc")]
struct MixedAssembly;

#[cfg(feature = "petsc")]
impl crate::solver::LinearSolver for MixedAssembly {
    fn name(&self) -> String {
        crate::solver::Backend::Petsc.name().into()
    }

    fn needs_pressure_coupling(&self) -> bool {
        true
    }

    fn solves_mixed(&self) -> bool {
        true
    }

    fn needs_schur_matrix(&self) -> bool {
        crate::solver::petsc::MixedKsp::wants_schur_matrix()
    }

    fn solve(&mut self, _: &VelocitySystem, _: &mut [f64]) -> Result<SolveReport, SolverError> {
        Err(SolverError::Backend(
            "a distributed mixed step is solved by its ranks' solver, not the step's".into(),
        ))
    }
}

/// One rank's share of the scene and the exchanges of its steps.
pub struct RankShare<const D: usize> {
    comm: Box<dyn Communicator>,
    geometry: BoxGeometry<D>,
    reach: f64,
    n_phases: usize,
    decomposition: Option<Decomposition<D>>,
    local: Option<LocalParticles<D>>,
    numbering: Option<FluidNumbering>,
    solver: RankSolver,
}

impl<const D: usize> RankShare<D> {
    /// The share of rank `comm.rank()` of a scene in `geometry` with `n_phases` fluid phases,
    /// ghosts within `reach` (the scene's `R_max`).
    pub fn new(
        comm: Box<dyn Communicator>,
        geometry: BoxGeometry<D>,
        reach: f64,
        n_phases: usize,
        solver: RankSolver,
    ) -> Self {
        RankShare {
            comm,
            geometry,
            reach,
            n_phases,
            decomposition: None,
            local: None,
            numbering: None,
            solver,
        }
    }

    /// The regions of the ranks.
    pub fn decomposition(&self) -> Option<&Decomposition<D>> {
        self.decomposition.as_ref()
    }

    /// This rank's particles with their global ids and ghost flags, as of the last exchange.
    pub fn local(&self) -> Option<&LocalParticles<D>> {
        self.local.as_ref()
    }

    fn local_ref(&self) -> Result<&LocalParticles<D>, String> {
        self.local
            .as_ref()
            .ok_or_else(|| "the rank holds no share yet".to_string())
    }

    /// Migration and ghost refresh of `local` (holding the step's particles), and the new
    /// row numbering.
    fn exchange_particles(&mut self, mut local: LocalParticles<D>) -> Result<(), String> {
        let d = self
            .decomposition
            .as_ref()
            .ok_or("the rank has no region yet")?;
        let comm = &*self.comm;
        local.migrate(comm, d).map_err(|e| e.to_string())?;
        local
            .refresh_ghosts(comm, d, self.reach)
            .map_err(|e| e.to_string())?;
        self.numbering = Some(local.fluid_numbering(comm).map_err(|e| e.to_string())?);
        self.local = Some(local);
        Ok(())
    }
}

impl<const D: usize> StepDistribution<D> for RankShare<D> {
    fn share(&mut self, all: &Particles<D>) -> Result<Particles<D>, String> {
        let part = CellBisection { cell: self.reach };
        let d = part.partition(&self.geometry, &all.x, self.comm.size());
        let local = LocalParticles::own_share(all, self.n_phases, &d, self.comm.rank());
        self.decomposition = Some(d);
        self.exchange_particles(local)?;
        Ok(self.local_ref()?.particles.clone())
    }

    fn redistribute(&mut self, particles: &mut Particles<D>) -> Result<(), String> {
        let mut local = self.local.take().ok_or("the rank holds no share yet")?;
        local.particles = std::mem::take(particles);
        self.exchange_particles(local)?;
        particles.clone_from(&self.local_ref()?.particles);
        Ok(())
    }

    fn exchange(&self, values: &mut [f64], width: usize) -> Result<(), String> {
        self.local_ref()?
            .ghost_values(&*self.comm, values, width)
            .map_err(|e| e.to_string())
    }

    fn solve(
        &mut self,
        system: &VelocitySystem,
        x: &mut [f64],
    ) -> Result<SolveReport, SolverError> {
        let local = self
            .local
            .as_ref()
            .ok_or_else(|| SolverError::Backend("the rank holds no share yet".into()))?;
        let owned = D * local.n_owned_fluid();
        let mut mine = x[..owned].to_vec();
        let report = match &mut self.solver {
            RankSolver::NativeCg(settings) => {
                super::cg::block_jacobi_cg(&*self.comm, local, system, &mut mine, settings)
                    .map_err(|e| SolverError::Backend(e.to_string()))?
            }
            #[cfg(feature = "petsc")]
            RankSolver::Petsc(ksp) => {
                let numbering = self.numbering.as_ref().ok_or_else(|| {
                    SolverError::Backend(
                        "no row numbering: the particles were not exchanged".into(),
                    )
                })?;
                ksp.solve_block_rows(system, &numbering.block_rows(), &mut mine)?
            }
            #[cfg(feature = "petsc")]
            RankSolver::PetscMixed(_) => {
                return Err(SolverError::Backend(
                    "the mixed-formulation rank solver was handed the velocity system".into(),
                ))
            }
        };
        x[..owned].copy_from_slice(&mine);
        local
            .ghost_values(&*self.comm, x, D)
            .map_err(|e| SolverError::Backend(e.to_string()))?;
        Ok(report)
    }

    fn solves_mixed(&self) -> bool {
        #[cfg(feature = "petsc")]
        return matches!(self.solver, RankSolver::PetscMixed(_));
        #[cfg(not(feature = "petsc"))]
        false
    }

    fn carries_pressure(&self) -> bool {
        #[cfg(feature = "petsc")]
        if let RankSolver::PetscMixed(ksp) = &self.solver {
            return crate::solver::LinearSolver::carries_pressure(&**ksp);
        }
        false
    }

    #[cfg_attr(not(feature = "petsc"), allow(unused_variables))]
    fn solve_mixed(
        &mut self,
        sys: &MixedSystem,
        y: &mut [f64],
    ) -> Result<SolveReport, SolverError> {
        let backend = |e: String| SolverError::Backend(e);
        let local = self
            .local
            .as_ref()
            .ok_or_else(|| backend("the rank holds no share yet".into()))?;
        #[cfg(feature = "petsc")]
        if let RankSolver::PetscMixed(ksp) = &mut self.solver {
            let numbering =
                MixedNumbering::new(&*self.comm, local, sys).map_err(|e| backend(e.to_string()))?;
            let report = ksp.solve_owned_rows(sys, &numbering, y)?;
            // the ghosts' velocity unknowns (D per local fluid particle) from their owners,
            // scaled alike since their scales are the owners' too
            local
                .ghost_values(&*self.comm, &mut y[..sys.n_u], D)
                .map_err(|e| backend(e.to_string()))?;
            return Ok(report);
        }
        Err(backend(
            "this rank solver does not solve the mixed system: it is set up for the velocity formulation".into(),
        ))
    }

    fn owned_fluid(&self) -> usize {
        self.local.as_ref().map_or(0, |l| l.n_owned_fluid())
    }

    fn global_ids(&self) -> &[u64] {
        self.local.as_ref().map_or(&[], |l| &l.id)
    }

    fn ghosts(&self) -> &[bool] {
        self.local.as_ref().map_or(&[], |l| &l.ghost)
    }

    fn sum(&self, values: &[f64]) -> Result<Vec<f64>, String> {
        super::comm::sum(&*self.comm, values).map_err(|e| e.to_string())
    }

    fn all_gather(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>, String> {
        self.comm.all_gather(bytes).map_err(|e| e.to_string())
    }

    fn rank(&self) -> usize {
        self.comm.rank()
    }

    fn ranks(&self) -> usize {
        self.comm.size()
    }
}
