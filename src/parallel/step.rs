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
use super::partition::{CellBisection, Decomposition, Partitioner};
use crate::particles::neighbours::BoxGeometry;
use crate::particles::Particles;
use crate::solver::{SolveReport, SolverError, SolverSettings};
use crate::step::StepDistribution;
use crate::system::VelocitySystem;

/// Who solves the owned rows.
pub enum RankSolver {
    /// The native block-Jacobi CG over ranks.
    NativeCg(SolverSettings),
    /// PETSc's KSP on the distributed matrix (velocity formulation).
    #[cfg(feature = "petsc")]
    Petsc(Box<crate::solver::PetscKsp>),
}

impl RankSolver {
    /// The solver of a scene's `[solver]` table for a distributed run. Decisions: the native
    /// backend is the block-Jacobi CG over ranks (its pressure-Schur form is refused); PETSc
    /// solves the velocity formulation, which an unset `formulation` means under MPI (the mixed
    /// form is not distributed yet, and asking for it is refused). PETSc must be running.
    pub fn for_scene(solver: &crate::solver::config::Solver) -> Result<Self, String> {
        use crate::solver::config::{Backend, Formulation, Preconditioner};
        let settings = SolverSettings {
            rtol: solver.rtol,
            max_iterations: solver.max_iterations,
        };
        match solver.backend {
            Backend::Native if solver.preconditioner == Preconditioner::PressureSchur => Err(
                "the native pressure-Schur CG does not run over MPI ranks yet: set [solver] preconditioner = \"block-jacobi\" (--set solver.preconditioner='\"block-jacobi\"'), or run with --solver petsc".into(),
            ),
            Backend::Native => Ok(RankSolver::NativeCg(settings)),
            Backend::Petsc if solver.formulation == Some(Formulation::Mixed) => Err(
                "the mixed formulation does not run over MPI ranks yet: use --formulation velocity, or run on one process".into(),
            ),
            #[cfg(feature = "petsc")]
            Backend::Petsc => crate::solver::PetscKsp::new(&settings, &solver.petsc)
                .map(|k| RankSolver::Petsc(Box::new(k)))
                .map_err(|e| e.to_string()),
            #[cfg(not(feature = "petsc"))]
            Backend::Petsc => Err("this mphflow was built without PETSc".into()),
        }
    }

    /// The solver a distributed [`crate::step::Simulation`] is built with: it only tells the
    /// step which system to assemble (the velocity system with an assembled `C Λ Cᵀ`); the
    /// rank solver solves it.
    pub fn step_solver(
        solver: &crate::solver::config::Solver,
    ) -> Box<dyn crate::solver::LinearSolver> {
        Box::new(crate::solver::native_cg::NativeCg::new(
            SolverSettings {
                rtol: solver.rtol,
                max_iterations: solver.max_iterations,
            },
            crate::solver::config::Preconditioner::BlockJacobi,
        ))
    }

    /// What the run's header calls it.
    pub fn name(&self) -> String {
        match self {
            RankSolver::NativeCg(_) => "native block-Jacobi CG over the ranks".into(),
            #[cfg(feature = "petsc")]
            RankSolver::Petsc(_) => {
                "PETSc KSP on the MPIAIJ matrix of all ranks (velocity formulation)".into()
            }
        }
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
        };
        x[..owned].copy_from_slice(&mine);
        local
            .ghost_values(&*self.comm, x, D)
            .map_err(|e| SolverError::Backend(e.to_string()))?;
        Ok(report)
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
