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
use crate::system::{CarriedPressure, EnergyFlows, MixedSystem, VelocityAssembler, VelocitySystem};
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
    /// The simulation is to be split across ranks ([`Simulation::distribute`]): skip the
    /// whole scene's neighbour search and densities, which each rank does on its share.
    pub to_be_distributed: bool,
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
    /// The pressure of the last mixed solve, the next one's start for `q`.
    carried_pressure: CarriedPressure,
    /// `A U` scratch of the energy flows.
    product: Vec<f64>,
    /// This rank's part in a distributed run ([`Simulation::distributed`]); `None` on one rank.
    distribution: Option<Box<dyn StepDistribution<D>>>,
    /// The whole scene's particles and fluid particles (a distributed run only). Each rank
    /// keeps no copy of the whole scene: it fills it anew when the ranks share a state again
    /// ([`Simulation::reshare`]).
    scene_counts: Option<(usize, usize)>,
    /// The per-rank imbalance right after the last (re)partition (a distributed run only).
    partition_imbalance: f64,
}

/// Where one rank's particles sit in the whole scene at one moment ([`Simulation::layout`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RankLayout {
    /// Each local particle's global id.
    pub ids: Vec<u64>,
    /// Whether each local particle is a ghost.
    pub ghost: Vec<bool>,
    /// Local fluid particles (owned and ghost): they come first.
    pub n_fluid: usize,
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
            carried_pressure: CarriedPressure::default(),
            product: vec![],
            distribution: None,
            scene_counts: None,
            partition_imbalance: 0.0,
        };
        if !options.to_be_distributed {
            sim.refresh_neighbors_and_densities();
        }
        sim
    }

    /// The simulation of one MPI rank's share of the scene (issue 17; [`distribution`]): every
    /// rank fills the whole scene, keeps its share with ghosts, and steps it with the others.
    /// `solver` only tells the step which system to assemble; `dist` solves it. Refuses, by
    /// name, what the distributed step does not do yet: the native pressure-Schur CG, moving
    /// walls, periodic axes, the repulsive core.
    pub fn distributed(
        scene: Scene,
        solver: Box<dyn LinearSolver>,
        options: SimulationOptions,
        dist: Box<dyn StepDistribution<D>>,
    ) -> Result<Self, String> {
        let options = SimulationOptions {
            to_be_distributed: true,
            ..options
        };
        Simulation::new(scene, solver, options).distribute(dist)
    }

    /// [`Simulation::distributed`] from this whole-scene simulation as it stands (a restored
    /// checkpoint's state included): each rank keeps its share of the current particles.
    pub fn distribute(mut self, mut dist: Box<dyn StepDistribution<D>>) -> Result<Self, String> {
        let mixed = self.solver.solves_mixed();
        if mixed != dist.solves_mixed() || (!mixed && self.solver.takes_implicit_coupling()) {
            return Err(format!(
                "the distributed step solves the velocity formulation with an assembled C Λ Cᵀ, or the mixed one with PETSc's fieldsplit; the {} solver with this rank solver wants another form: set [solver] formulation = \"velocity\" or \"mixed\" (PETSc) or preconditioner = \"block-jacobi\" (native)",
                self.solver.name()
            ));
        }
        if self.effects.wall_motion {
            return Err("the distributed step does not move walls yet: run a scene with moving walls on one rank".into());
        }
        if self.effects.repulsive_core {
            return Err("the distributed step has no repulsive core yet: run a scene with [method] core on one rank".into());
        }
        if self.effects.periodic_wrap {
            return Err(
                "the distributed step has no periodic axes yet: run a periodic scene on one rank"
                    .into(),
            );
        }
        let share = dist.share(&self.particles)?;
        self.scene_counts = Some((self.particles.len(), self.particles.n_fluid));
        // the whole scene's particles go, and so do the neighbour lists' buffers if they were
        // built for it: a rank holds its own particles and its ghosts
        self.particles = share;
        let mut neighbors = NeighborLists::default();
        neighbors.cache_prefixes(&self.kernels.pair_radii());
        self.neighbors = neighbors;
        for v in [&mut self.strain, &mut self.strain_p, &mut self.n_a] {
            *v = vec![];
        }
        self.grad = vec![];
        self.masses = self.fluid_masses();
        self.distribution = Some(dist);
        self.refresh_neighbors_and_densities();
        self.exchange_densities().map_err(|e| e.to_string())?;
        self.partition_imbalance = self.imbalance()?;
        Ok(self)
    }

    /// `max / mean − 1` of the particles each rank owns now (0 on one process). Collective.
    fn imbalance(&self) -> Result<f64, String> {
        let (Some(dist), Some((n, _))) = (&self.distribution, self.scene_counts) else {
            return Ok(0.0);
        };
        let owned = dist.ghosts().iter().filter(|g| !**g).count() as u64;
        let every = dist.all_gather(&owned.to_le_bytes())?;
        let max = every
            .iter()
            .filter_map(|b| Some(u64::from_le_bytes(b.as_slice().try_into().ok()?)))
            .max()
            .unwrap_or(0);
        Ok(crate::parallel::partition::imbalance_of_max(
            max as usize,
            dist.ranks(),
            n,
        ))
    }

    /// Cuts the box anew from the current positions and shares the particles again (a
    /// distributed run; one process: nothing). Collective. The step calls it when the counts
    /// have drifted apart ([`Simulation::rebalance_due`]).
    pub fn rebalance(&mut self) -> Result<(), String> {
        let Some(layout) = self.layout() else {
            return Ok(());
        };
        let whole = self.global_state(&self.state(), &layout)?;
        self.reshare(&whole)
    }

    /// Decision: a distributed run rebalances when the largest rank's share has grown by more
    /// than [`crate::parallel::partition::REBALANCE_IMBALANCE`] (10 % of the mean) beyond what
    /// the last cut left. The cut follows whole cells of the neighbour grid, so it is seldom
    /// exact; measuring the drift from it keeps a coarse scene from rebalancing every step.
    /// `max`: the most particles one rank owns now.
    pub fn rebalance_due(&self, max: u64) -> bool {
        let (Some(dist), Some((n, _))) = (&self.distribution, self.scene_counts) else {
            return false;
        };
        let now = crate::parallel::partition::imbalance_of_max(max as usize, dist.ranks(), n);
        now - self.partition_imbalance > crate::parallel::partition::REBALANCE_IMBALANCE
    }

    /// How many particles, and fluid particles, the whole scene has (a distributed run
    /// only): the global ids number them.
    pub fn scene_counts(&self) -> Option<(usize, usize)> {
        self.scene_counts
    }

    /// Where this rank's particles sit in the whole scene (a distributed run only), to be kept
    /// beside a [`SimState`] saved by [`Simulation::save_state`] for [`Simulation::global_state`].
    pub fn layout(&self) -> Option<RankLayout> {
        let dist = self.distribution.as_ref()?;
        Some(RankLayout {
            ids: dist.global_ids().to_vec(),
            ghost: dist.ghosts().to_vec(),
            n_fluid: self.particles.n_fluid,
        })
    }

    /// The whole scene's state from every rank's `state` (saved with its `layout`): each
    /// rank's own particles, placed by global id, on every rank. Collective.
    pub fn global_state(
        &self,
        state: &SimState<D>,
        layout: &RankLayout,
    ) -> Result<SimState<D>, String> {
        let (Some(dist), Some((n, n_fluid))) = (&self.distribution, self.scene_counts) else {
            return Ok(state.clone());
        };
        // one record per own particle: id, x, u, x_unwrapped (zeros for a wall)
        let width = 1 + 3 * D;
        let mut mine = Vec::with_capacity(width * state.x.len());
        for (k, &id) in layout.ids.iter().enumerate() {
            if layout.ghost[k] {
                continue;
            }
            mine.push(id as f64);
            mine.extend(state.x[k].iter());
            mine.extend(state.u[k].iter());
            match state.x_unwrapped.get(k).filter(|_| k < layout.n_fluid) {
                Some(xu) => mine.extend(xu.iter()),
                None => mine.extend([0.0; D]),
            }
        }
        let every = dist.all_gather(&crate::parallel::comm::f64_bytes(&mine))?;
        let mut global = SimState {
            x: vec![Vector::<D>::zeros(); n],
            u: vec![Vector::<D>::zeros(); n],
            x_unwrapped: vec![Vector::<D>::zeros(); n_fluid],
            wall_centers: state.wall_centers.clone(),
            step: state.step,
            time: state.time,
            energy_flows: state.energy_flows,
        };
        let mut seen = vec![false; n];
        for bytes in &every {
            for r in crate::parallel::comm::bytes_f64(bytes).chunks_exact(width) {
                let id = r[0] as usize;
                if id >= n || seen[id] {
                    return Err(format!(
                        "gathering the state: particle id {id} is out of range or owned twice"
                    ));
                }
                seen[id] = true;
                global.x[id] = Vector::<D>::from_column_slice(&r[1..1 + D]);
                global.u[id] = Vector::<D>::from_column_slice(&r[1 + D..1 + 2 * D]);
                if id < n_fluid {
                    global.x_unwrapped[id] = Vector::<D>::from_column_slice(&r[1 + 2 * D..]);
                }
            }
        }
        if let Some(id) = seen.iter().position(|s| !s) {
            return Err(format!(
                "gathering the state: no rank owns particle id {id}"
            ));
        }
        Ok(global)
    }

    /// Restarts a distributed run from a whole-scene state (of [`Simulation::global_state`]):
    /// the ranks share it anew, as at the start. Collective. One rank: [`Simulation::restore_state`].
    ///
    /// Decision: every rank fills the scene anew for it (types and wall frames are the fill's,
    /// since a distributed run has no moving walls) and keeps its share, as at the start; no
    /// rank keeps a copy of the whole scene between rebalances.
    pub fn reshare(&mut self, s: &SimState<D>) -> Result<(), String> {
        let Some((n, n_fluid)) = self.scene_counts else {
            return self.restore_state(s);
        };
        if s.x.len() != n || s.x_unwrapped.len() != n_fluid {
            return Err(format!(
                "the saved state has {} particles ({} unwrapped), the scene fills {n} ({n_fluid})",
                s.x.len(),
                s.x_unwrapped.len(),
            ));
        }
        let mut all = fill::<D>(&self.scene);
        if (all.len(), all.n_fluid) != (n, n_fluid) {
            return Err(format!(
                "the scene fills {} particles ({} fluid) now, {n} ({n_fluid}) at the start",
                all.len(),
                all.n_fluid
            ));
        }
        all.x.clone_from(&s.x);
        all.u.clone_from(&s.u);
        all.x_unwrapped.clone_from(&s.x_unwrapped);
        let dist = self
            .distribution
            .as_mut()
            .ok_or("a distributed run without its distribution")?;
        self.particles = dist.share(&all)?;
        self.step = s.step;
        self.time = s.time;
        self.energy_flows = s.energy_flows;
        self.masses = self.fluid_masses();
        self.refresh_neighbors_and_densities();
        self.exchange_densities().map_err(|e| e.to_string())?;
        self.partition_imbalance = self.imbalance()?;
        Ok(())
    }

    /// A fault found on this rank (`local`), agreed with every other rank before the step's
    /// next collective ([`distribution`], "Faults"). One rank: `local` itself.
    fn agree<T>(&self, step: usize, local: Result<T, StepError>) -> Result<T, StepError> {
        let Some(dist) = &self.distribution else {
            return local;
        };
        let message = match &local {
            Ok(_) => String::new(),
            Err(e) => e.to_string(),
        };
        let every = dist
            .all_gather(message.as_bytes())
            .map_err(|message| StepError::Distribution { step, message })?;
        let Some((rank, first)) = every.iter().enumerate().find(|(_, m)| !m.is_empty()) else {
            return local;
        };
        let particles = match local {
            Err(e) if rank == dist.rank() => e.particles().to_vec(),
            _ => vec![],
        };
        Err(StepError::OnRank {
            step,
            rank,
            ranks: dist.ranks(),
            message: String::from_utf8_lossy(first).into_owned(),
            particles,
        })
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
