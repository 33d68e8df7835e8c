//! Effects, one module each, behind one interface ([`Effect`]). [`build`] makes the list a
//! scene calls for, once, in pipeline order, and `Simulation` runs it: surface tension only if
//! some σ > 0, gravity only if g ≠ 0, a body force only on a phase that sets one, wall motion
//! only for moving walls, periodic wrap only on periodic axes, the repulsive core only where
//! `kernel.core` sets it. The timing tree (each effect's [`Effect::stage`]) and `check`'s
//! active effects ([`Effect::name`]) come from the same list.
//!
//! A new effect is one module implementing [`Effect`] plus one line in [`build`], guarded by
//! a flag of [`ActiveEffects`] when the scene decides whether it runs.

pub mod body_force;
pub mod elastic;
pub mod gravity;
pub mod periodic;
pub mod repulsive_core;
pub mod surface_tension;
pub mod wall_motion;

pub use body_force::BodyForce;
pub use elastic::ElasticForce;
pub use gravity::Gravity;
pub use periodic::PeriodicWrap;
pub use repulsive_core::RepulsiveCore;
pub use surface_tension::SurfaceTension;
pub use wall_motion::WallMotion;

use crate::particles::kernel::Kernels;
use crate::particles::neighbours::{BoxGeometry, NeighborLists};
use crate::particles::{MaterialTable, Particles};
use crate::scene::Scene;
use crate::system::{EnergyFlows, VelocitySystem};
use crate::Vector;

/// What an effect reads in a step: the particles at the post-convection positions `X^n`, their
/// neighbours and what the density stage made of them (method.md §2 steps 6–7).
pub struct StepState<'a, const D: usize> {
    pub kernels: &'a Kernels,
    pub neighbors: &'a NeighborLists<D>,
    pub particles: &'a Particles<D>,
    pub materials: &'a MaterialTable,
    /// Fluid masses.
    pub masses: &'a [f64],
    /// Volumetric strain `ε` (of the elastic kernel when it has its own).
    pub strain: &'a [f64],
    /// The published strain `ε_P` with the elastic stabiliser (else empty).
    pub strain_p: &'a [f64],
    /// `n^a` (surface tension only, else empty).
    pub n_a: &'a [f64],
    /// `G` (surface tension only, else empty).
    pub grad: &'a [Vector<D>],
    /// In a distributed step, which particles are ghosts (another rank owns them, and counts
    /// their energy); `None` on one rank.
    pub ghost: Option<&'a [bool]>,
}

impl<const D: usize> StepState<'_, D> {
    /// Whether particle `i`'s energy is counted here: it is not a ghost.
    #[inline]
    pub fn counts(&self, i: usize) -> bool {
        self.ghost.is_none_or(|g| !g[i])
    }
}

/// The `diagnostics.csv` energy column an effect's potential energy belongs to (method.md §7).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EnergyColumn {
    /// `elastic`: `U_el` and the repulsive core's `U_c`.
    Elastic,
    /// `surface`: `U_A + U_G`.
    Surface,
    /// `gravity_potential`: the uniform external forces' `-Σ m g·x`, `-Σ V f·x`.
    GravityPotential,
}

/// One effect of the step pipeline. Every method has a do-nothing default, so an effect
/// implements the parts it has: positions (method.md §2 steps 3–4), an explicit force with
/// its potential energy (steps 9–11, §7), an explicit pressure for the velocity system's
/// right-hand side, terms of its matrix with their energy flows (step 13), and state a
/// checkpoint keeps.
pub trait Effect<const D: usize>: Send {
    /// The name `check` lists among the active effects.
    fn name(&self) -> &'static str;
    /// Whether `check` lists it. An effect kept only for the energy bookkeeping (the elastic
    /// force when every κ is 0) is not listed.
    fn is_active(&self) -> bool {
        true
    }
    /// The stage name of its work in the step: the timing tree's path and the
    /// `seconds_<stage>` column of `diagnostics.csv`.
    fn stage(&self) -> &'static str {
        self.name()
    }
    /// Whether it moves particles after convection.
    fn moves_particles(&self) -> bool {
        false
    }
    /// Moves particles after convection, before the neighbour search.
    fn move_particles(&mut self, _p: &mut Particles<D>, _dt: f64) {}
    /// Whether it has an explicit force ([`Effect::add_forces`]).
    fn has_forces(&self) -> bool {
        false
    }
    /// Whether the step adds its force explicitly. The published elastic force has a force
    /// (checked against its energy) but the step hands it to the velocity system's
    /// right-hand side instead.
    fn forces_in_step(&self) -> bool {
        self.has_forces()
    }
    /// Adds its force on the fluid particles (`f` has one entry per fluid particle).
    fn add_forces(&mut self, _s: &StepState<D>, _f: &mut [Vector<D>]) {}
    /// The energy column of its potential energy, if it has one.
    fn energy_column(&self) -> Option<EnergyColumn> {
        None
    }
    /// Its potential energy at the current positions (0 without an [`Effect::energy_column`]).
    fn energy(&self, _s: &StepState<D>) -> f64 {
        0.0
    }
    /// Adds its explicit pressure to `p_k`, which the velocity system's right-hand side
    /// carries as `-V C p` (method.md §3.2): the published elastic term `κ ε⁺`.
    fn add_explicit_pressure(&self, _s: &StepState<D>, _p: &mut [f64]) {}
    /// Adds its terms to the assembled velocity system; returns the stage name to time them
    /// under, or `None` if it has none.
    fn add_to_system(
        &self,
        _s: &StepState<D>,
        _dt: f64,
        _sys: &mut VelocitySystem,
    ) -> Option<&'static str> {
        None
    }
    /// Books its system terms in the step's energy flows (`u_new`: the solution).
    fn adjust_flows(&self, _s: &StepState<D>, _u_new: &[f64], _dt: f64, _f: &mut EnergyFlows) {}
    /// Appends the state a checkpoint must keep (the centres of moving walls).
    fn save_state(&self, _into: &mut Vec<Vector<D>>) {}
    /// How many entries [`Effect::save_state`] appends.
    fn state_len(&self) -> usize {
        0
    }
    /// Restores what [`Effect::save_state`] kept; `elapsed` is the restored time minus the
    /// current one.
    fn restore_state(&mut self, _from: &[Vector<D>], _p: &mut Particles<D>, _elapsed: f64) {}
}

/// What a scene switches on, as flags: [`build`] makes the effect list from them, and the
/// step reads the system terms (`viscosity`, `walls`) from them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ActiveEffects {
    /// Some σ > 0.
    pub surface_tension: bool,
    /// g ≠ 0.
    pub gravity: bool,
    /// Some phase has a non-zero `body_force`.
    pub body_force: bool,
    /// Some wall moves.
    pub wall_motion: bool,
    /// Some axis is periodic.
    pub periodic_wrap: bool,
    /// Some μ > 0.
    pub viscosity: bool,
    /// The scene has walls.
    pub walls: bool,
    /// Some κ > 0.
    pub elasticity: bool,
    /// `kernel.core` > 0 and some κ > 0 (the repulsive core).
    pub repulsive_core: bool,
}

impl ActiveEffects {
    /// Effects of a validated scene.
    pub fn of(scene: &Scene) -> Self {
        let m = scene.materials();
        ActiveEffects {
            surface_tension: m.iter().any(|m| m.surface_tension > 0.0),
            gravity: scene.active_gravity().is_some(),
            body_force: m.iter().any(|m| {
                m.body_force
                    .as_ref()
                    .is_some_and(|f| f.iter().any(|c| *c != 0.0))
            }),
            wall_motion: scene.walls.iter().any(|w| {
                w.velocity
                    .as_ref()
                    .is_some_and(|v| v.iter().any(|c| *c != 0.0))
                    || w.angular_velocity
                        .as_ref()
                        .is_some_and(|v| v.iter().any(|c| *c != 0.0))
            }),
            periodic_wrap: (0..scene.dim).any(|k| scene.periodic(k)),
            viscosity: m.iter().any(|m| m.shear_viscosity > 0.0),
            walls: !scene.walls.is_empty(),
            elasticity: m.iter().any(|m| m.bulk_modulus > 0.0),
            repulsive_core: scene.kernel.core.is_some_and(|b| b > 0.0)
                && m.iter().any(|m| m.bulk_modulus > 0.0),
        }
    }
}

/// The effects a scene calls for, in pipeline order: positions first (wall motion, periodic
/// wrap), then the explicit forces (surface tension, gravity, body force, elastic force,
/// repulsive core), as `flags` switch them on.
pub fn build<const D: usize>(
    scene: &Scene,
    kernels: &Kernels,
    geometry: BoxGeometry<D>,
    flags: &ActiveEffects,
) -> Vec<Box<dyn Effect<D>>> {
    let mut list: Vec<Box<dyn Effect<D>>> = Vec::new();
    if let Some(w) = WallMotion::<D>::from_scene(scene).filter(|_| flags.wall_motion) {
        list.push(Box::new(w));
    }
    if flags.periodic_wrap {
        list.push(Box::new(PeriodicWrap { geometry }));
    }
    if flags.surface_tension {
        list.push(Box::new(SurfaceTension::default()));
    }
    if let Some(g) = scene.active_gravity().filter(|_| flags.gravity) {
        list.push(Box::new(Gravity {
            g: crate::scene::fill::to_vector(g),
        }));
    }
    if let Some(b) =
        BodyForce::<D>::of(&scene.materials(), kernels.volume).filter(|_| flags.body_force)
    {
        list.push(Box::new(b));
    }
    list.push(Box::new(ElasticForce::new(kernels, flags.elasticity)));
    if let Some(c) = RepulsiveCore::of(kernels).filter(|_| flags.repulsive_core) {
        list.push(Box::new(c));
    }
    list
}
