//! The MPH-I time step (method.md §2), composed once from the scene.
//!
//! [`Simulation::new`] builds the effect list once ([`effects::build`]): surface tension only if
//! some σ > 0, gravity only if g ≠ 0, wall motion only for moving walls, periodic wrap only on
//! periodic axes; the viscous block only if some μ > 0, wall terms only if there are walls.
//! [`Simulation::step`] runs the list through the [`Effect`] interface, each effect as one
//! stage that reports its wall time; an effect the scene does not call for never runs.
//!
//! The folder: [`Simulation`] and its state here, the step itself in `advance.rs`, the
//! composition from the scene (kernels, materials, effect names) in `setup.rs`, the energies,
//! momenta and pressure it reports in `measures.rs`, and [`StepError`] in `errors.rs`.

use crate::effects::{self, Effect};
use crate::particles::densities;
use crate::particles::kernel::Kernels;
use crate::particles::neighbours::{BoxGeometry, NeighborLists};
use crate::particles::{MaterialTable, Particles};
use crate::scene::fill::fill;
use crate::scene::Scene;
use crate::solver::LinearSolver;
use crate::system::{EnergyFlows, MixedSystem, VelocityAssembler, VelocitySystem};
use crate::Vector;

/// The [`StepState`] of a simulation, borrowed field by field (so that its effect list can be
/// borrowed mutably beside it).
macro_rules! step_state {
    ($s:ident) => {
        $crate::effects::StepState {
            kernels: &$s.kernels,
            neighbors: &$s.neighbors,
            particles: &$s.particles,
            materials: &$s.materials,
            masses: &$s.masses,
            strain: &$s.strain,
            strain_p: &$s.strain_p,
            n_a: &$s.n_a,
            grad: &$s.grad,
            ghost: $s.distribution.as_ref().map(|d| d.ghosts()),
        }
    };
}

mod advance;
pub mod distribution;
mod errors;
mod measures;
mod setup;

pub use distribution::StepDistribution;
pub use errors::{StepError, MAX_LISTED};
use setup::active_names;
pub use setup::{active_effect_names, box_geometry, material_table, scene_kernels};

/// Everything a step reads that a restart must restore bit for bit (method.md §2 "State", plus
/// the moving-wall centres of §6 and the summed energy flows of §7).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SimState<const D: usize> {
    /// Positions.
    pub x: Vec<Vector<D>>,
    /// Velocities.
    pub u: Vec<Vector<D>>,
    /// Unwrapped fluid positions.
    pub x_unwrapped: Vec<Vector<D>>,
    /// Centre of each moving wall group, in [`effects::WallMotion`] order.
    pub wall_centers: Vec<Vector<D>>,
    /// Steps taken.
    pub step: usize,
    /// Simulated time (s).
    pub time: f64,
    /// Energy flows summed over the steps taken.
    pub energy_flows: EnergyFlows,
}

/// Options that change which stages run, for tests and studies.
#[derive(Debug, Clone, Copy, Default)]
pub struct SimulationOptions {
    /// Run the surface-tension stage even when every σ is 0.
    pub force_surface_tension: bool,
}

pub use crate::effects::ActiveEffects;

/// A running simulation of dimension `D`.
pub struct Simulation<const D: usize> {
    /// The validated scene.
    pub scene: Scene,
    /// Kernels and constants.
    pub kernels: Kernels,
    /// Per-type materials.
    pub materials: MaterialTable,
    /// The box.
    pub geometry: BoxGeometry<D>,
    /// Particle state.
    pub particles: Particles<D>,
    /// Neighbour lists at the current positions.
    pub neighbors: NeighborLists<D>,
    /// Volumetric strain `ε` per particle.
    pub strain: Vec<f64>,
    /// The published strain `ε_P` per particle with the elastic stabiliser on (else empty).
    pub strain_p: Vec<f64>,
    /// `n^a` per particle (surface tension only).
    pub n_a: Vec<f64>,
    /// `G` per particle (surface tension only).
    pub grad: Vec<Vector<D>>,
    /// Which effects run.
    pub effects: ActiveEffects,
    /// The last assembled system.
    pub system: VelocitySystem,
    /// Simulated time (s).
    pub time: f64,
    /// Steps taken.
    pub step: usize,
    /// Energy flows summed over the steps taken (method.md §7).
    pub energy_flows: EnergyFlows,
    /// The effects the scene calls for, in pipeline order ([`effects::build`]).
    pipeline: Vec<Box<dyn Effect<D>>>,
    assembler: VelocityAssembler<D>,
    solver: Box<dyn LinearSolver>,
    masses: Vec<f64>,
    forces: Vec<Vector<D>>,
    u_star: Vec<Vector<D>>,
    solution: Vec<f64>,
    /// The mixed system of the last step (mixed formulation only; empty otherwise).
    pub mixed: MixedSystem,
    /// Its scaled solution.
    mixed_solution: Vec<f64>,
    /// `A U` scratch of the energy flows.
    product: Vec<f64>,
    /// This rank's part in a distributed run ([`Simulation::distributed`]); `None` on one rank.
    distribution: Option<Box<dyn StepDistribution<D>>>,
}

impl<const D: usize> Simulation<D> {
    /// Fills the scene's particles and composes the step pipeline.
    pub fn new(scene: Scene, solver: Box<dyn LinearSolver>, options: SimulationOptions) -> Self {
        assert_eq!(
            scene.dim, D,
            "Simulation::<{D}> built for a {}D scene",
            scene.dim
        );
        let kernels = scene_kernels(&scene);
        let materials = material_table(&scene, &kernels);
        let mut effects = ActiveEffects::of(&scene);
        effects.surface_tension |= options.force_surface_tension;
        let geometry = box_geometry(&scene);
        let particles = fill::<D>(&scene);
        let masses = particles.type_id[..particles.n_fluid]
            .iter()
            .map(|t| materials.density[*t as usize] * kernels.volume)
            .collect();
        let mut neighbors = NeighborLists::default();
        neighbors.cache_prefixes(&kernels.pair_radii());
        let mut sim = Simulation {
            pipeline: effects::build(&scene, &kernels, geometry, &effects),
            scene,
            kernels,
            materials,
            geometry,
            particles,
            neighbors,
            strain: vec![],
            strain_p: vec![],
            n_a: vec![],
            grad: vec![],
            effects,
            system: VelocitySystem::default(),
            time: 0.0,
            step: 0,
            energy_flows: EnergyFlows::default(),
            assembler: VelocityAssembler::default(),
            solver,
            masses,
            forces: vec![],
            u_star: vec![],
            solution: vec![],
            mixed: MixedSystem::default(),
            mixed_solution: vec![],
            product: vec![],
            distribution: None,
        };
        sim.refresh_neighbors_and_densities();
        sim
    }

    /// The simulation of one MPI rank's share of the scene (issue 17; [`distribution`]): every
    /// rank fills the whole scene, keeps its share with ghosts, and steps it with the others.
    /// `solver` only tells the step which system to assemble; `dist` solves it. Refuses, by
    /// name, what the distributed step does not do yet: the mixed formulation and the
    /// assembled-coupling-free solvers (pressure-Schur), moving walls, periodic axes.
    pub fn distributed(
        scene: Scene,
        solver: Box<dyn LinearSolver>,
        options: SimulationOptions,
        mut dist: Box<dyn StepDistribution<D>>,
    ) -> Result<Self, String> {
        if solver.solves_mixed() || solver.takes_implicit_coupling() {
            return Err(format!(
                "the distributed step solves the velocity formulation with an assembled C Λ Cᵀ; the {} solver wants the mixed or pressure-Schur form: set [solver] formulation = \"velocity\" (PETSc) or preconditioner = \"block-jacobi\" (native)",
                solver.name()
            ));
        }
        let mut sim = Simulation::new(scene, solver, options);
        if sim.effects.wall_motion {
            return Err("the distributed step does not move walls yet: run a scene with moving walls on one rank".into());
        }
        if sim.effects.repulsive_core {
            return Err("the distributed step has no repulsive core yet: run a scene with [method] core on one rank".into());
        }
        if sim.effects.periodic_wrap {
            return Err(
                "the distributed step has no periodic axes yet: run a periodic scene on one rank"
                    .into(),
            );
        }
        sim.particles = dist.share(&sim.particles)?;
        sim.masses = sim.fluid_masses();
        sim.distribution = Some(dist);
        sim.refresh_neighbors_and_densities();
        sim.exchange_densities().map_err(|e| e.to_string())?;
        Ok(sim)
    }

    /// This rank's part in a distributed run, if it is one.
    pub fn distribution(&self) -> Option<&dyn StepDistribution<D>> {
        self.distribution.as_deref()
    }

    /// Each fluid particle's mass `ρ V`.
    fn fluid_masses(&self) -> Vec<f64> {
        let p = &self.particles;
        p.type_id[..p.n_fluid]
            .iter()
            .map(|t| self.materials.density[*t as usize] * self.kernels.volume)
            .collect()
    }

    /// The ghosts' `ε`, `ε_P`, `nᵃ` and `G` from their owners (a distributed step only).
    fn exchange_densities(&mut self) -> Result<(), StepError> {
        let Some(dist) = &self.distribution else {
            return Ok(());
        };
        let fail = |message: String| StepError::Distribution {
            step: self.step + 1,
            message,
        };
        dist.exchange(&mut self.strain, 1).map_err(fail)?;
        if !self.strain_p.is_empty() {
            dist.exchange(&mut self.strain_p, 1).map_err(fail)?;
        }
        if !self.n_a.is_empty() {
            dist.exchange(&mut self.n_a, 1).map_err(fail)?;
            let mut flat: Vec<f64> = self.grad.iter().flat_map(|g| g.iter().copied()).collect();
            dist.exchange(&mut flat, D).map_err(fail)?;
            for (g, v) in self.grad.iter_mut().zip(flat.chunks_exact(D)) {
                *g = Vector::<D>::from_column_slice(v);
            }
        }
        Ok(())
    }

    /// Copies the state a step reads into `into` (reusing its buffers).
    pub fn save_state(&self, into: &mut SimState<D>) {
        into.x.clone_from(&self.particles.x);
        into.u.clone_from(&self.particles.u);
        into.x_unwrapped.clone_from(&self.particles.x_unwrapped);
        into.wall_centers.clear();
        for e in &self.pipeline {
            e.save_state(&mut into.wall_centers);
        }
        into.step = self.step;
        into.time = self.time;
        into.energy_flows = self.energy_flows;
    }

    /// The state a step reads.
    pub fn state(&self) -> SimState<D> {
        let mut s = SimState::default();
        self.save_state(&mut s);
        s
    }

    /// Restores a saved state (same scene: array lengths and moving walls must match) and
    /// rebuilds neighbour lists and densities for output.
    pub fn restore_state(&mut self, s: &SimState<D>) -> Result<(), String> {
        let p = &self.particles;
        if s.x.len() != p.x.len()
            || s.u.len() != p.u.len()
            || s.x_unwrapped.len() != p.x_unwrapped.len()
        {
            return Err(format!(
                "the saved state has {} particles ({} unwrapped), the scene fills {} ({})",
                s.x.len(),
                s.x_unwrapped.len(),
                p.x.len(),
                p.x_unwrapped.len()
            ));
        }
        let walls: usize = self.pipeline.iter().map(|e| e.state_len()).sum();
        if s.wall_centers.len() != walls {
            return Err(format!(
                "the saved state has {} moving walls, the scene {walls}",
                s.wall_centers.len()
            ));
        }
        self.particles.x.clone_from(&s.x);
        self.particles.u.clone_from(&s.u);
        self.particles.x_unwrapped.clone_from(&s.x_unwrapped);
        let mut from = &s.wall_centers[..];
        for e in &mut self.pipeline {
            let (mine, rest) = from.split_at(e.state_len());
            e.restore_state(mine, &mut self.particles, s.time - self.time);
            from = rest;
        }
        self.step = s.step;
        self.time = s.time;
        self.energy_flows = s.energy_flows;
        self.refresh_neighbors_and_densities();
        Ok(())
    }

    /// Name of the solver backend.
    pub fn solver_name(&self) -> String {
        self.solver.name()
    }

    /// The neighbour-list radius this step needs ([`Kernels::list_radius`]): `2 R_P` only when
    /// `C Λ Cᵀ` (velocity form) or `S` (pressure-Schur, the mixed form's `user` Schur matrix)
    /// is assembled.
    fn list_radius(&self) -> f64 {
        let mixed = self.solver.solves_mixed();
        self.kernels
            .list_radius(!mixed || self.solver.needs_schur_matrix())
    }

    /// Rebuilds neighbour lists and densities at the current positions (for output of the
    /// initial state; the step does this itself).
    pub fn refresh_neighbors_and_densities(&mut self) {
        self.neighbors
            .build(&self.geometry, &self.particles.x, self.list_radius());
        self.update_densities();
    }

    /// Volumetric strain, and `n^a`, `G` when surface tension is active (method.md §2 step 7).
    fn update_densities(&mut self) {
        densities::volumetric_strain(&self.kernels, &self.neighbors, &mut self.strain);
        if self.kernels.stabiliser > 0.0 {
            densities::pressure_kernel_strain(&self.kernels, &self.neighbors, &mut self.strain_p);
        }
        if self.effects.surface_tension {
            let p = &self.particles;
            densities::surface_densities(
                &self.kernels,
                &self.neighbors,
                &p.type_id,
                &self.materials,
                &mut self.n_a,
                &mut self.grad,
            );
        }
    }

    /// The names `check` lists: the active effects of the pipeline, then the terms of the
    /// velocity system the scene has (`wall_terms`, `viscosity`).
    pub fn effect_names(&self) -> Vec<&'static str> {
        active_names(&self.pipeline, &self.effects)
    }
}
