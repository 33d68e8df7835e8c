//! Splitting one scene across MPI ranks (issue 17), built up in parts.
//!
//! * [`partition`]: which rank owns which part of the box ([`partition::Partitioner`], with
//!   recursive coordinate bisection along the cell grid as the first implementation), which
//!   particles each rank needs as ghosts, and when the counts have drifted far enough apart to
//!   rebalance.
//! * [`halo`]: what each rank sends, decided from its own particles: the migrants to their new
//!   owners, then its ghosts to the ranks whose regions they are near.
//!
//! * [`comm`]: the collectives ([`comm::Communicator`]): reductions folded in rank order and an
//!   all-to-all of records; one-rank [`comm::SingleProcess`] in every build, and (feature
//!   `petsc`) `mpi::MpiWorld` over the MPI that PETSc runs on.
//! * [`exchange`]: the particles a rank holds ([`exchange::LocalParticles`]: its own and its
//!   ghosts, by global id), migration and the ghost refresh over a communicator.
//! * [`assemble`]: the velocity system of one rank's particles, whose owned rows are the
//!   serial system's; `PetscKsp::solve_block_rows` solves them over all ranks as one MPIAIJ
//!   matrix.
//! * [`mixed`]: the global numbering of one rank's rows of the mixed system (velocity rows,
//!   then pressure rows, carriers going with their particles), for one distributed matrix with
//!   the fields `u` and `p`.
//! * [`cg`]: the native block-Jacobi CG over ranks, on the same rows (dot products folded in
//!   rank order).
//!
//! * [`step`]: [`step::RankShare`], one rank's part in a distributed time step
//!   ([`crate::step::Simulation::distributed`]).
//!
//! The run loop's part (the folder on rank 0, frames per rank, agreed writes and signals) is
//! `crate::commands::run::ranks`; `mpirun -n N mphflow run` runs all of it.

pub mod assemble;
pub mod cg;
pub mod comm;
pub mod exchange;
pub mod halo;
pub mod mixed;
#[cfg(feature = "petsc")]
pub mod mpi;
pub mod partition;
pub mod step;
