//! The MPH-I time step (method.md §2), composed once from the scene.
//!
//! [`Simulation::new`] builds the effect list once ([`effects::build`]): surface tension only if
//! some σ > 0, gravity only if g ≠ 0, wall motion only for moving walls, periodic wrap only on
//! periodic axes; the viscous block only if some μ > 0, wall terms only if there are walls.
//! [`Simulation::step`] runs the list through the [`Effect`] interface, each effect as one
//! stage that reports its wall time; an effect the scene does not call for never runs.

use crate::densities;
use crate::diagnostics::StepRecord;
use crate::effects::{self, elastic, Effect, EnergyColumn, StepState};
use crate::kernel::{cof_k, ElasticKernel, Kernels};
use crate::neighbors::{BoxGeometry, NeighborLists};
use crate::particles::{MaterialTable, Particles};
use crate::reduce;
use crate::scene::fill::{fill, to_vector};
use crate::scene::Scene;
use crate::solver::{LinearSolver, SolveReport, SolverError};
use crate::system::{
    step_energy_flows, Coupling, EnergyFlows, MixedSystem, VelocityAssembler, VelocitySystem,
};
use crate::Vector;
use rayon::prelude::*;
use std::time::Instant;

/// Why a step could not complete. Each variant names the step and the particles involved
/// (indices into the particle arrays, which are never reordered).
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    /// Particles left the box through a non-periodic side.
    #[error("step {step}: {kind} particle {index} left the domain at {position} (particles outside: {}); enlarge [domain], add walls, or reduce dt", list_ids(particles))]
    LeftDomain {
        step: usize,
        kind: &'static str,
        index: usize,
        position: String,
        /// Every particle outside the box.
        particles: Vec<usize>,
    },
    /// NaN or infinity appeared.
    #[error("step {step}: non-finite {what} (particles: {}); the run diverged (reduce dt, check kappa*dt <= 2*lambda with `mphflow check`)", list_ids(particles))]
    NonFinite {
        step: usize,
        what: String,
        /// Particles whose quantity is not finite.
        particles: Vec<usize>,
    },
    /// The linear solve did not converge.
    #[error("step {step}: the velocity solve did not converge ({}: {} iterations, relative residual {:.3e}, {}+{}; largest residuals at fluid particles {}); {hint}", report.reason, report.iterations, report.relative_residual, report.method, report.preconditioner, list_ids(particles))]
    NotConverged {
        step: usize,
        /// What to change: the iteration limit that stopped it, or the tolerance or method.
        hint: String,
        /// The solver's report (boxed: it is large and errors are rare).
        report: Box<SolveReport>,
        /// Fluid particles with the largest residual `|b - A U|` (at most [`MAX_LISTED`]).
        particles: Vec<usize>,
    },
    /// The solver backend failed.
    #[error("step {step}: {error}")]
    Solver {
        step: usize,
        /// Printed in the message, so not a `source` (an error chain would print it twice).
        error: SolverError,
        /// Particles involved, when the backend's failure points at some.
        particles: Vec<usize>,
    },
}

/// How many particle ids an error message lists before "and N more".
pub const MAX_LISTED: usize = 10;

fn list_ids(ids: &[usize]) -> String {
    if ids.is_empty() {
        return "none identified".into();
    }
    let shown: Vec<String> = ids.iter().take(MAX_LISTED).map(|i| i.to_string()).collect();
    if ids.len() > MAX_LISTED {
        format!("{} and {} more", shown.join(", "), ids.len() - MAX_LISTED)
    } else {
        shown.join(", ")
    }
}

impl StepError {
    /// The step that failed.
    pub fn step(&self) -> usize {
        match self {
            StepError::LeftDomain { step, .. }
            | StepError::NonFinite { step, .. }
            | StepError::NotConverged { step, .. }
            | StepError::Solver { step, .. } => *step,
        }
    }

    /// The particles involved (indices into the particle arrays).
    pub fn particles(&self) -> &[usize] {
        match self {
            StepError::LeftDomain { particles, .. }
            | StepError::NonFinite { particles, .. }
            | StepError::NotConverged { particles, .. }
            | StepError::Solver { particles, .. } => particles,
        }
    }
}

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

/// `check`'s active effects of a scene: those of the effect list a [`Simulation`] of it runs
/// ([`effects::build`]), then the system terms.
pub fn active_effect_names(scene: &Scene) -> Vec<&'static str> {
    fn of<const D: usize>(scene: &Scene) -> Vec<&'static str> {
        let k = scene_kernels(scene);
        let flags = ActiveEffects::of(scene);
        let pipeline = effects::build::<D>(scene, &k, box_geometry(scene), &flags);
        active_names(&pipeline, &flags)
    }
    match scene.dim {
        2 => of::<2>(scene),
        _ => of::<3>(scene),
    }
}

/// The scene's box as the neighbour search sees it.
fn box_geometry<const D: usize>(scene: &Scene) -> BoxGeometry<D> {
    BoxGeometry {
        min: to_vector(&scene.domain.min),
        max: to_vector(&scene.domain.max),
        periodic: std::array::from_fn(|k| scene.periodic(k)),
    }
}

/// Builds the per-type material table (method.md §5 coefficients included).
pub fn material_table(scene: &Scene, k: &Kernels) -> MaterialTable {
    let m = scene.materials();
    let kk = cof_k(scene.dim);
    let cof_a: Vec<f64> = m.iter().map(|m| k.cof_a(m.surface_tension)).collect();
    MaterialTable {
        names: m.iter().map(|m| m.name.clone()).collect(),
        density: m.iter().map(|m| m.density).collect(),
        shear_viscosity: m.iter().map(|m| m.shear_viscosity).collect(),
        bulk_modulus: m.iter().map(|m| m.bulk_modulus).collect(),
        bulk_viscosity: m.iter().map(|m| m.bulk_viscosity).collect(),
        surface_tension: m.iter().map(|m| m.surface_tension).collect(),
        a: cof_a.iter().map(|c| c * kk * kk).collect(),
        cof_a,
        beta: scene.beta_matrix().into_iter().flatten().collect(),
        n_phases: scene.phases.len(),
    }
}

/// Kernels of a scene.
pub fn scene_kernels(scene: &Scene) -> Kernels {
    let k = Kernels::new(
        scene.dim,
        scene.spacing,
        scene.kernel.attraction,
        scene.kernel.pressure,
        scene.kernel.viscosity,
    );
    let k = match scene.kernel.elastic() {
        ElasticKernel::Pressure => k,
        ElasticKernel::Gaussian => k
            .with_gaussian_elastic_kernel(
                scene.kernel.elastic_reach(),
                scene
                    .kernel
                    .elastic_width
                    .unwrap_or(crate::scene::ELASTIC_WIDTH),
            )
            .with_elastic_stabiliser(scene.kernel.elastic_stabiliser.unwrap_or(0.0)),
    };
    let k = k
        .with_bulk_divergence(scene.kernel.divergence.unwrap_or_default())
        .with_repulsive_core(
            scene.kernel.core.unwrap_or(0.0),
            scene
                .kernel
                .core_radius
                .unwrap_or(crate::scene::CORE_RADIUS),
        );
    match scene.kernel.viscosity_normalisation() {
        crate::scene::ViscosityNormalisation::Lattice => k,
        crate::scene::ViscosityNormalisation::Continuum => k.with_continuum_viscosity(),
    }
}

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
}

/// The [`StepState`] of a simulation, borrowed field by field (so that its effect list can be
/// borrowed mutably beside it).
macro_rules! step_state {
    ($s:ident) => {
        StepState {
            kernels: &$s.kernels,
            neighbors: &$s.neighbors,
            particles: &$s.particles,
            materials: &$s.materials,
            masses: &$s.masses,
            strain: &$s.strain,
            strain_p: &$s.strain_p,
            n_a: &$s.n_a,
            grad: &$s.grad,
        }
    };
}

/// `check`'s active effects: the pipeline's active effects, then the system terms.
fn active_names<const D: usize>(
    pipeline: &[Box<dyn Effect<D>>],
    flags: &ActiveEffects,
) -> Vec<&'static str> {
    let mut v: Vec<&'static str> = pipeline
        .iter()
        .filter(|e| e.is_active())
        .map(|e| e.name())
        .collect();
    if flags.walls {
        v.push("wall_terms");
    }
    if flags.viscosity {
        v.push("viscosity");
    }
    v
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
        };
        sim.refresh_neighbors_and_densities();
        sim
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

    /// Kinetic energy `Σ ½ m |u|²` of the fluid.
    pub fn kinetic_energy(&self) -> f64 {
        let (u, m) = (&self.particles.u, &self.masses);
        reduce::sum(self.particles.n_fluid, |i| 0.5 * m[i] * u[i].norm_squared())
    }

    /// Fluid masses.
    pub fn masses(&self) -> &[f64] {
        &self.masses
    }

    /// The potential energy of one `diagnostics.csv` column: the sum over the effects whose
    /// [`Effect::energy_column`] it is, in pipeline order (0 without any).
    fn column_energy(&self, column: EnergyColumn) -> f64 {
        let s = step_state!(self);
        self.pipeline
            .iter()
            .filter(|e| e.energy_column() == Some(column))
            .fold(0.0, |sum, e| sum + e.energy(&s))
    }

    /// Elastic energy `Σ ½ κ (ε⁺)² V` over all particles (method.md §7); with a separate
    /// elastic kernel, [`elastic::own_kernel_energy`] (the stabiliser's `U_s` included); with
    /// the repulsive core, its `U_c` too ([`effects::RepulsiveCore::energy`]).
    pub fn elastic_energy(&self) -> f64 {
        self.column_energy(EnergyColumn::Elastic)
    }

    /// Surface energy `U_A + U_G` (0 without surface tension).
    pub fn surface_energy(&self) -> f64 {
        self.column_energy(EnergyColumn::Surface)
    }

    /// Potential of the uniform external forces from unwrapped positions: gravity's
    /// `-Σ m g·x` plus the body forces' `-Σ V f·x` (0 without either).
    pub fn gravity_energy(&self) -> f64 {
        self.column_energy(EnergyColumn::GravityPotential)
    }

    /// Conservative forces on fluid particles at the current positions: every effect's force,
    /// the published elastic force `-V C (κ ε⁺)` included (method.md §7, test 1). Needs
    /// current densities.
    pub fn conservative_forces(&mut self) -> Vec<Vector<D>> {
        let nf = self.particles.n_fluid;
        let mut f = vec![Vector::<D>::zeros(); nf];
        for e in self.pipeline.iter_mut().filter(|e| e.has_forces()) {
            e.add_forces(&step_state!(self), &mut f);
        }
        f
    }

    /// The names `check` lists: the active effects of the pipeline, then the terms of the
    /// velocity system the scene has (`wall_terms`, `viscosity`).
    pub fn effect_names(&self) -> Vec<&'static str> {
        active_names(&self.pipeline, &self.effects)
    }

    /// Potential energy `U_el + U_A + U_G + U_grav` at the current positions.
    pub fn potential_energy(&self) -> f64 {
        self.elastic_energy() + self.surface_energy() + self.gravity_energy()
    }

    /// Advances one step (method.md §2 steps 2–13) and returns its diagnostics row.
    pub fn step(&mut self) -> Result<StepRecord, StepError> {
        let step = self.step + 1;
        let dt = self.scene.dt;
        let nf = self.particles.n_fluid;
        let mut stages: Vec<(&'static str, f64)> = Vec::with_capacity(12);
        let mut clock = Instant::now();
        let mut lap = |stages: &mut Vec<(&'static str, f64)>, name: &'static str| {
            let now = Instant::now();
            stages.push((name, (now - clock).as_secs_f64()));
            clock = now;
        };
        let kinetic_old = self.kinetic_energy();

        // 2. convection (fluid)
        {
            let p = &mut self.particles;
            let (xf, uf) = (&mut p.x[..nf], &p.u[..nf]);
            xf.par_iter_mut()
                .zip(uf.par_iter())
                .for_each(|(x, u)| *x += dt * u);
            p.x_unwrapped
                .par_iter_mut()
                .zip(uf.par_iter())
                .for_each(|(x, u)| *x += dt * u);
        }
        lap(&mut stages, "convection");
        // 3.–4. moving walls, periodic wrap
        for e in self.pipeline.iter_mut().filter(|e| e.moves_particles()) {
            e.move_particles(&mut self.particles, dt);
            lap(&mut stages, e.stage());
        }
        self.check_inside(step)?;
        // 6.–7. neighbours, densities
        self.neighbors
            .build(&self.geometry, &self.particles.x, self.list_radius());
        lap(&mut stages, "neighbour_search");
        self.update_densities();
        lap(&mut stages, "densities");
        // 9.–11. explicit forces
        self.forces.clear();
        self.forces.resize(nf, Vector::<D>::zeros());
        for e in self.pipeline.iter_mut().filter(|e| e.forces_in_step()) {
            e.add_forces(&step_state!(self), &mut self.forces);
            lap(&mut stages, e.stage());
        }
        // 12. explicit intermediate velocity
        self.u_star.clear();
        self.u_star.par_extend(
            self.particles.u[..nf]
                .par_iter()
                .zip(self.forces.par_iter())
                .zip(self.masses.par_iter())
                .map(|((u, f), m)| u + (dt / m) * f),
        );
        let potential = self.potential_energy();
        let total_h = kinetic_old + potential;
        lap(&mut stages, "energy");
        // 13. implicit velocity solve
        let (k, nl, p, mats) = (
            &self.kernels,
            &self.neighbors,
            &self.particles,
            &self.materials,
        );
        // In the mixed form, and for the native pressure-Schur CG, `self.system` holds only
        // M + K (pattern within R_V) and A = M + K + C Λ Cᵀ stays implicit
        // (VelocitySystem::apply): C Λ Cᵀ is never assembled.
        let mixed = self.solver.solves_mixed();
        let implicit = mixed || self.solver.takes_implicit_coupling();
        let reach = if implicit { k.r_v } else { k.matrix_reach() };
        self.assembler
            .pattern_within(k, nl, nf, reach, &mut self.system);
        lap(&mut stages, "assembly/pattern");
        self.assembler.begin_explicit_pressure(k, nl, p.len());
        for e in &self.pipeline {
            e.add_explicit_pressure(&step_state!(self), self.assembler.explicit_pressure_mut());
        }
        if self.effects.walls {
            self.assembler.wall_pressure(k, nl, p, mats);
        }
        let coupling = if implicit {
            Coupling::InPressureRows
        } else {
            Coupling::Assembled
        };
        self.assembler.inertia_and_pressure(
            k,
            nl,
            p,
            mats,
            &self.u_star,
            dt,
            coupling,
            &mut self.system,
        );
        lap(&mut stages, "assembly/pressure");
        if self.effects.viscosity {
            self.assembler.viscosity(k, nl, p, mats, &mut self.system);
            lap(&mut stages, "assembly/viscosity");
        }
        for e in &self.pipeline {
            if let Some(stage) = e.add_to_system(&step_state!(self), dt, &mut self.system) {
                lap(&mut stages, stage);
            }
        }
        if self.solver.needs_pressure_coupling() {
            let with_schur = self.solver.needs_schur_matrix();
            self.assembler
                .pressure_coupling(k, nl, p, mats, dt, with_schur, &mut self.system);
            if implicit && !mixed {
                self.system
                    .make_coupling_implicit(&self.assembler.wall_divergence);
            }
            lap(&mut stages, "assembly/pressure_schur");
        }
        if mixed {
            self.mixed.rebuild(
                &self.system,
                &self.system.coupling,
                &self.assembler.wall_divergence,
            );
            self.system
                .make_coupling_implicit(&self.assembler.wall_divergence);
            lap(&mut stages, "assembly/mixed");
        }
        self.solution.clear();
        self.solution.extend(
            self.particles.u[..nf]
                .iter()
                .flat_map(|u| u.iter().copied()),
        );
        let solved = if mixed {
            self.mixed
                .scaled_guess(&self.solution, &mut self.mixed_solution);
            let r = self
                .solver
                .solve_mixed(&self.mixed, &mut self.mixed_solution);
            self.mixed
                .velocities(&self.mixed_solution, &mut self.solution);
            r
        } else {
            self.solver.solve(&self.system, &mut self.solution)
        };
        let report = solved.map_err(|source| match source {
            SolverError::NonFinite(what) => StepError::NonFinite {
                step,
                what: format!("velocity system: {what}"),
                particles: non_finite_rows(&self.system),
            },
            error => StepError::Solver {
                step,
                error,
                particles: vec![],
            },
        })?;
        lap(&mut stages, "solve");
        if !report.converged {
            let limit = self.scene.solver.max_iterations;
            let hint = if report.reason == "DIVERGED_ITS" && report.iterations < limit {
                // the KSP stopped below [solver] max_iterations: an option set its own limit
                format!(
                    "the solver stopped at an iteration limit of {} set by a PETSc option (-ksp_max_it, below [solver] max_iterations = {limit}): raise or drop that option, loosen rtol, or try another preconditioner",
                    report.iterations
                )
            } else {
                "raise [solver] max_iterations, loosen rtol, or try another preconditioner".into()
            };
            return Err(StepError::NotConverged {
                step,
                hint,
                report: Box::new(report),
                particles: largest_residuals(&self.system, &self.solution, &mut self.product),
            });
        }
        if self.solution.iter().any(|v| !v.is_finite()) {
            let particles: Vec<usize> = (0..nf)
                .filter(|i| {
                    self.solution[i * D..(i + 1) * D]
                        .iter()
                        .any(|v| !v.is_finite())
                })
                .collect();
            return Err(StepError::NonFinite {
                step,
                what: format!("velocity of fluid particle {}", particles[0]),
                particles,
            });
        }
        // method.md §7 balance terms, while p.u still holds u^n
        let mut step_flows = step_energy_flows(
            &self.kernels,
            &self.neighbors,
            &self.particles,
            &self.materials,
            &self.masses,
            &self.system,
            &self.solution,
            dt,
            self.effects.wall_motion,
            &mut self.product,
        );
        for e in &self.pipeline {
            e.adjust_flows(&step_state!(self), &self.solution, dt, &mut step_flows);
        }
        lap(&mut stages, "energy_flows");
        for (i, u) in self.particles.u[..nf].iter_mut().enumerate() {
            *u = Vector::<D>::from_fn(|r, _| self.solution[i * D + r]);
        }
        let flows = self.energy_flows;
        self.energy_flows.accumulate(&step_flows);
        self.step = step;
        self.time = step as f64 * dt;
        let record = StepRecord {
            step,
            time: self.time,
            kinetic: self.kinetic_energy(),
            elastic: self.elastic_energy(),
            surface: self.surface_energy(),
            gravity: self.gravity_energy(),
            total_h,
            flows,
            step_flows,
            momentum: self.momentum().iter().copied().collect(),
            angular_momentum: self.angular_momentum(),
            max_speed: self.max_speed(),
            solve: report,
            stage_seconds: vec![],
        };
        lap(&mut stages, "diagnostics");
        Ok(StepRecord {
            stage_seconds: stages,
            ..record
        })
    }

    fn check_inside(&self, step: usize) -> Result<(), StepError> {
        let p = &self.particles;
        let geom = &self.geometry;
        let finite = |i: usize| p.x[i].iter().all(|c| c.is_finite());
        let bad: Vec<usize> = (0..p.len())
            .into_par_iter()
            .filter(|&i| !finite(i) || !geom.contains(&p.x[i]))
            .collect();
        let Some(&first) = bad.first() else {
            return Ok(());
        };
        let non_finite: Vec<usize> = bad.iter().copied().filter(|&i| !finite(i)).collect();
        if let Some(&i) = non_finite.first() {
            return Err(StepError::NonFinite {
                step,
                what: format!("position of particle {i}"),
                particles: non_finite,
            });
        }
        Err(StepError::LeftDomain {
            step,
            kind: if p.is_wall(first) { "wall" } else { "fluid" },
            index: first,
            position: format!("{:?}", p.x[first].as_slice()),
            particles: bad,
        })
    }

    /// Fluid linear momentum `Σ m u`.
    pub fn momentum(&self) -> Vector<D> {
        let nf = self.particles.n_fluid;
        self.particles.u[..nf]
            .iter()
            .zip(&self.masses)
            .map(|(u, m)| *m * u)
            .sum()
    }

    /// Fluid angular momentum `Σ m x × u` about the origin, from unwrapped positions.
    pub fn angular_momentum(&self) -> Vec<f64> {
        let p = &self.particles;
        let mut l = [0.0; 3];
        for i in 0..p.n_fluid {
            let (x, u, m) = (&p.x_unwrapped[i], &p.u[i], self.masses[i]);
            if D == 2 {
                l[2] += m * (x[0] * u[1] - x[1] * u[0]);
            } else {
                l[0] += m * (x[1] * u[2] - x[2] * u[1]);
                l[1] += m * (x[2] * u[0] - x[0] * u[2]);
                l[2] += m * (x[0] * u[1] - x[1] * u[0]);
            }
        }
        if D == 2 {
            vec![l[2]]
        } else {
            l.to_vec()
        }
    }

    /// Largest fluid speed.
    pub fn max_speed(&self) -> f64 {
        let nf = self.particles.n_fluid;
        self.particles.u[..nf]
            .par_iter()
            .map(|u| u.norm())
            .reduce(|| 0.0, f64::max)
    }

    /// Pressure `P_k = λ_k D_k(u) + κ_k ε_k⁺` of every particle with the current velocities and
    /// neighbour lists (method.md §4). With a separate elastic kernel the elastic part is the
    /// pair forces' virial ([`elastic::virial_pressure`]), which also holds the stabiliser's.
    pub fn pressure(&self) -> Vec<f64> {
        let (k, p, nl, mats, strain) = (
            &self.kernels,
            &self.particles,
            &self.neighbors,
            &self.materials,
            &self.strain,
        );
        let own_kernel = k.elastic != ElasticKernel::Pressure;
        // this step's measure (the plain one before the first step)
        let plain = crate::system::DivergenceMetric::default();
        let metric = match &self.assembler.divergence {
            m if m.covers(p.len()) => m,
            _ => &plain,
        };
        let (mut pi, mut pi_p) = (vec![], vec![]);
        if own_kernel {
            elastic::own_kernel_pressures(k, p, mats, strain, &self.strain_p, &mut pi, &mut pi_p);
        }
        (0..p.len())
            .into_par_iter()
            .map(|i| {
                let t = p.type_id[i] as usize;
                let mut d = 0.0;
                for e in nl.within(i, k.r_p) {
                    if e.r > 0.0 {
                        let c = metric.apply(i, (-k.dw_q(e.r, k.r_p) / e.r) * e.dx);
                        d += c.dot(&(p.u[i] - p.u[e.j as usize]));
                    }
                }
                let elastic = if own_kernel {
                    elastic::virial_pressure(k, nl, &pi, &pi_p, i)
                } else {
                    mats.bulk_modulus[t] * strain[i].max(0.0)
                };
                mats.bulk_viscosity[t] * d + elastic
            })
            .collect()
    }
}

/// Fluid particles whose rows of the velocity system hold a non-finite value.
fn non_finite_rows(sys: &VelocitySystem) -> Vec<usize> {
    let (bs, a) = (sys.dim.max(1), &sys.matrix);
    let b2 = a.bs * a.bs;
    (0..sys.n_fluid)
        .filter(|&i| {
            sys.rhs[i * bs..((i + 1) * bs).min(sys.rhs.len())]
                .iter()
                .any(|v| !v.is_finite())
                || a.row_ptr.get(i + 1).is_some_and(|&end| {
                    a.values[a.row_ptr[i] * b2..end * b2]
                        .iter()
                        .any(|v| !v.is_finite())
                })
        })
        .collect()
}

/// The fluid particles with the largest residual `|b - A U|` of an unconverged solve, largest
/// first (at most [`MAX_LISTED`]).
fn largest_residuals(sys: &VelocitySystem, u: &[f64], scratch: &mut Vec<f64>) -> Vec<usize> {
    let bs = sys.dim.max(1);
    scratch.resize(u.len(), 0.0);
    sys.apply(u, scratch);
    let mut r: Vec<(f64, usize)> = (0..sys.n_fluid)
        .map(|i| {
            let n2: f64 = (i * bs..(i + 1) * bs)
                .map(|k| (sys.rhs[k] - scratch[k]).powi(2))
                .sum();
            (if n2.is_nan() { f64::INFINITY } else { n2 }, i)
        })
        .collect();
    r.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    r.into_iter().take(MAX_LISTED).map(|(_, i)| i).collect()
}
