//! The velocity system of one rank's particles (issue 17): the serial stages run on the owned
//! particles and their ghosts, with the ghosts' ε taken from their owners in between.
//!
//! Every owned particle's neighbours within `R_max` are on the rank (owned or ghost), and
//! `R_max ≥ 2 R_P` covers the pairs of pairs of `C Λ Cᵀ` (method.md §3.2). So the owned rows
//! come out as the serial system's; the ghosts' rows are incomplete and are never used.

use super::comm::Communicator;
use super::exchange::{ExchangeError, LocalParticles};
use crate::particles::densities;
use crate::particles::kernel::Kernels;
use crate::particles::neighbours::{BoxGeometry, NeighborLists};
use crate::particles::MaterialTable;
use crate::system::{assemble_velocity_system, SystemTerms, VelocitySystem};
use crate::Vector;

/// Neighbours (radius `R_max`), ε with the ghosts' exchanged, and the one-call assembly of
/// `A U = b` (method.md §3.2) on `local`'s particles; `u_star` per local fluid particle.
/// Block rows `0..local.n_owned_fluid()` are this rank's.
#[allow(clippy::too_many_arguments)]
pub fn local_velocity_system<const D: usize>(
    comm: &dyn Communicator,
    local: &LocalParticles<D>,
    geometry: &BoxGeometry<D>,
    k: &Kernels,
    mats: &MaterialTable,
    u_star: &[Vector<D>],
    dt: f64,
    terms: SystemTerms,
) -> Result<VelocitySystem, ExchangeError> {
    let p = &local.particles;
    let mut nl = NeighborLists::<D>::default();
    nl.build(geometry, &p.x, k.r_max);
    let mut strain = vec![];
    densities::volumetric_strain(k, &nl, &mut strain);
    local.ghost_values(comm, &mut strain, 1)?;
    Ok(assemble_velocity_system(
        k, &nl, p, mats, &strain, u_star, dt, terms,
    ))
}
