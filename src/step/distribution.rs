//! The hooks by which one step runs on one MPI rank's share of a scene (issue 17).
//!
//! With a [`StepDistribution`] ([`super::Simulation::distributed`]), the simulation's particles
//! are the rank's own and its ghosts, fluid first (`[owned fluid | ghost fluid | owned walls |
//! ghost walls]`, `crate::parallel::exchange`). Every stage of the serial step runs on them
//! unchanged; the distribution steps in at three points:
//!
//! 1. after convection and before the neighbour search: migration and the ghost refresh
//!    ([`StepDistribution::redistribute`]);
//! 2. after the density stage: the ghosts' `ε` (and `ε_P`, `nᵃ`, `G`) from their owners
//!    ([`StepDistribution::exchange`]), so that every owned particle's forces and matrix rows
//!    are the serial step's;
//! 3. the solve: the owned rows over all ranks, then the ghosts' velocities from their owners
//!    ([`StepDistribution::solve`]).
//!
//! The ghosts' own rows and forces are computed too and never used (their neighbourhoods are
//! cut at the halo). Every method is collective: each rank calls it at the same point of the
//! same step.
//!
//! In the mixed formulation the solve is [`StepDistribution::solve_mixed`], on the rank's mixed
//! system, whose ghost scales come from their owners through [`StepDistribution::exchange`]
//! before it is filled (`crate::parallel::mixed`).
//!
//! Decisions: no moving or periodic walls, no repulsive core, no native pressure-Schur
//! ([`super::Simulation::distributed`] refuses them by name). The step's diagnostics row is the whole scene's: energies, momenta and H summed over
//! each rank's own particles ([`crate::effects::StepState::ghost`]) and added in rank order,
//! the largest speed of any rank; the energy flows alike, over each rank's own rows and pressure
//! carriers ([`crate::system::counted_energy_flows`]); `rank_particles` has the fewest and most
//! particles one rank owns.
//!
//! **Faults.** A fault found on one rank (a particle out of the box, a non-finite system or
//! answer, an unconverged solve) is agreed at the point where it is found, before the next
//! collective, so no rank waits in an exchange the others have left: every rank returns
//! [`super::StepError::OnRank`] with the message of the lowest rank that failed. Particles
//! named in it are this rank's local indices, and only the failing rank names any.

use crate::particles::Particles;
use crate::solver::{SolveReport, SolverError};
use crate::system::{MixedSystem, VelocitySystem};

/// What a distributed step asks of the layer that splits the scene across ranks
/// (`crate::parallel::step::RankShare`). Every method is collective.
pub trait StepDistribution<const D: usize> {
    /// This rank's particles at the start: its share of the whole scene `all` (which every rank
    /// builds alike), with its ghosts.
    fn share(&mut self, all: &Particles<D>) -> Result<Particles<D>, String>;
    /// Migrates the owned particles that left this rank's region and refreshes the ghosts;
    /// replaces `particles` by the new layout.
    fn redistribute(&mut self, particles: &mut Particles<D>) -> Result<(), String>;
    /// Copies the owned particles' `width` values in `values` (per local particle, or per local
    /// fluid particle) to the ranks that hold them as ghosts.
    fn exchange(&self, values: &mut [f64], width: usize) -> Result<(), String>;
    /// Solves the owned rows of the rank-local `system` over all ranks. `x` holds `D` values
    /// per local fluid particle: the initial guess, then the answer, the ghosts' from their
    /// owners.
    fn solve(&mut self, system: &VelocitySystem, x: &mut [f64])
        -> Result<SolveReport, SolverError>;
    /// Whether [`StepDistribution::solve_mixed`] solves (the PETSc fieldsplit over ranks).
    fn solves_mixed(&self) -> bool {
        false
    }
    /// Whether the mixed solve starts `q` from the last step's pressure as well
    /// (`crate::solver::LinearSolver::carries_pressure`).
    fn carries_pressure(&self) -> bool {
        false
    }
    /// Solves the owned rows of the rank-local scaled mixed system `sys` over all ranks (its
    /// ghosts' scales exchanged). `y` holds the scaled unknowns: the initial guess, then the
    /// answer in the owned rows, and the ghosts' velocity unknowns from their owners.
    fn solve_mixed(
        &mut self,
        _sys: &MixedSystem,
        _y: &mut [f64],
    ) -> Result<SolveReport, SolverError> {
        Err(SolverError::Backend(
            "this distribution does not solve the mixed system".into(),
        ))
    }
    /// Owned fluid particles: they come first in the layout.
    fn owned_fluid(&self) -> usize;
    /// Each local particle's global id (its index in the scene's initial particle list).
    fn global_ids(&self) -> &[u64];
    /// Whether each local particle is a ghost.
    fn ghosts(&self) -> &[bool];
    /// Each rank's `values` summed in rank order, on every rank.
    fn sum(&self, values: &[f64]) -> Result<Vec<f64>, String>;
    /// Every rank's `bytes`, in rank order, on every rank.
    fn all_gather(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>, String>;
    /// This rank, `0..ranks()`.
    fn rank(&self) -> usize;
    /// The number of ranks.
    fn ranks(&self) -> usize;
}
