//! Splitting one scene across MPI ranks (issue 17), built up in parts.
//!
//! * [`partition`]: which rank owns which part of the box ([`partition::Partitioner`], with
//!   recursive coordinate bisection along the cell grid as the first implementation), which
//!   particles each rank needs as ghosts, and when the counts have drifted far enough apart to
//!   rebalance.
//! * [`halo`]: what each rank sends, decided from its own particles: the migrants to their new
//!   owners, then its ghosts to the ranks whose regions they are near.
//!
//! The transport (PETSc's own MPI layer) and the distributed step build on these; until they
//! land, `mphflow` refuses to start as more than one rank.

pub mod halo;
pub mod partition;
