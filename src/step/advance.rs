//! One MPH-I time step (method.md §2 steps 2–13).

use super::errors::{largest_residuals, non_finite_rows};
use super::{Simulation, StepError};
use crate::diagnostics::StepRecord;
use crate::solver::SolverError;
use crate::system::{counted_energy_flows, Coupling};
use crate::Vector;
use rayon::prelude::*;
use std::time::Instant;

impl<const D: usize> Simulation<D> {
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
        self.agree(step, self.check_inside(step))?;
        if let Some(dist) = &mut self.distribution {
            dist.redistribute(&mut self.particles)
                .map_err(|message| StepError::Distribution { step, message })?;
            self.masses = self.fluid_masses();
            lap(&mut stages, "exchange/particles");
        }
        let nf = self.particles.n_fluid;
        // 6.–7. neighbours, densities
        self.neighbors
            .build(&self.geometry, &self.particles.x, self.list_radius());
        lap(&mut stages, "neighbour_search");
        self.update_densities();
        lap(&mut stages, "densities");
        if self.distribution.is_some() {
            self.exchange_densities()?;
            lap(&mut stages, "exchange/densities");
        }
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
            if let Some(dist) = &self.distribution {
                // the ghosts' scales from their owners (crate::parallel::mixed)
                self.mixed
                    .rebuild_with_ghosts(
                        &self.system,
                        &self.system.coupling,
                        &self.assembler.wall_divergence,
                        self.particles.len(),
                        |values, width| dist.exchange(values, width),
                    )
                    .map_err(|message| StepError::Distribution { step, message })?;
            } else {
                self.mixed.rebuild(
                    &self.system,
                    &self.system.coupling,
                    &self.assembler.wall_divergence,
                );
            }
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
            // q from the last step's pressure too (CarriedPressure's doc)
            let carry = self
                .distribution
                .as_ref()
                .map_or(self.solver.carries_pressure(), |d| d.carries_pressure());
            if carry {
                self.carried_pressure_stage(step, false)?;
            }
            let distributed = self.distribution.is_some();
            let r = if distributed {
                // a rank with a non-finite system would stop before the solve's collectives
                // (its own rows only: a ghost's are cut at the halo and never used)
                let ghosts = self.distribution.as_ref().map_or(&[][..], |d| d.ghosts());
                let bad = self
                    .mixed
                    .non_finite_particles(|i| !ghosts.get(i).copied().unwrap_or(false));
                self.agree_finite(step, bad, "mixed system row of particle")?;
                let dist = self.distribution.as_mut().expect("a distributed step");
                dist.solve_mixed(&self.mixed, &mut self.mixed_solution)
            } else {
                self.solver
                    .solve_mixed(&self.mixed, &mut self.mixed_solution)
            };
            self.mixed
                .velocities(&self.mixed_solution, &mut self.solution);
            if carry && r.as_ref().is_ok_and(|r| r.converged) {
                self.carried_pressure_stage(step, true)?;
            }
            r
        } else if self.distribution.is_some() {
            // a rank with a non-finite system would stop before the solve's collectives
            let bad = non_finite_rows(&self.system);
            self.agree_finite(step, bad, "velocity system row of fluid particle")?;
            let dist = self.distribution.as_mut().expect("checked above");
            dist.solve(&self.system, &mut self.solution)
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
        });
        let report = self.agree(step, report)?;
        lap(&mut stages, "solve");
        let checked = self.check_solution(step, &report);
        self.agree(step, checked)?;
        // method.md §7 balance terms, while p.u still holds u^n
        let mut step_flows = counted_energy_flows(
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
            self.distribution.as_ref().map(|d| d.ghosts()),
        );
        for e in &self.pipeline {
            e.adjust_flows(&step_state!(self), &self.solution, dt, &mut step_flows);
        }
        if let Some(dist) = &self.distribution {
            let f = &mut step_flows;
            let total = dist
                .sum(&[f.viscous, f.bulk, f.damping, f.wall_work, f.residual_work])
                .map_err(|message| StepError::Distribution { step, message })?;
            [f.viscous, f.bulk, f.damping, f.wall_work, f.residual_work] =
                [total[0], total[1], total[2], total[3], total[4]];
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
            rank_particles: None,
            stage_seconds: vec![],
        };
        let record = self
            .reduce_over_ranks(record)
            .map_err(|message| StepError::Distribution { step, message })?;
        lap(&mut stages, "diagnostics");
        if let Some([_, max]) = record.rank_particles {
            // every rank has the same counts, so every rank decides alike; the stage is timed
            // every step, so that each row of diagnostics.csv has the same columns
            if self.rebalance_due(max) {
                self.rebalance()
                    .map_err(|message| StepError::Distribution { step, message })?;
            }
            lap(&mut stages, "rebalance");
        }
        Ok(StepRecord {
            stage_seconds: stages,
            ..record
        })
    }

    /// A distributed step's diagnostics over all ranks: each rank's sums of its own particles
    /// added in rank order, the largest speed of any rank, the fewest and most particles a rank
    /// owns (the energy flows are added where they are computed, before they accumulate). One
    /// rank: unchanged.
    fn reduce_over_ranks(&self, record: StepRecord) -> Result<StepRecord, String> {
        let Some(dist) = &self.distribution else {
            return Ok(record);
        };
        let mut sums = vec![
            record.kinetic,
            record.elastic,
            record.surface,
            record.gravity,
            record.total_h,
        ];
        sums.extend(&record.momentum);
        sums.extend(&record.angular_momentum);
        let total = dist.sum(&sums)?;
        let (scalars, rest) = total.split_at(5);
        let (momentum, angular) = rest.split_at(record.momentum.len());
        let owned = dist.ghosts().iter().filter(|g| !**g).count();
        let every = dist.all_gather(&crate::parallel::comm::f64_bytes(&[
            record.max_speed,
            owned as f64,
        ]))?;
        let (mut max_speed, mut counts) = (f64::NEG_INFINITY, [u64::MAX, 0]);
        for b in &every {
            let v = crate::parallel::comm::bytes_f64(b);
            let [speed, n] = v[..] else {
                return Err(format!("a rank sent {} values for 2", v.len()));
            };
            max_speed = max_speed.max(speed);
            counts = [counts[0].min(n as u64), counts[1].max(n as u64)];
        }
        Ok(StepRecord {
            kinetic: scalars[0],
            elastic: scalars[1],
            surface: scalars[2],
            gravity: scalars[3],
            total_h: scalars[4],
            momentum: momentum.to_vec(),
            angular_momentum: angular.to_vec(),
            max_speed,
            rank_particles: Some(counts),
            ..record
        })
    }

    /// Agrees over the ranks that no rank's system holds a non-finite value, before the
    /// solve's collectives; `bad` lists this rank's particles whose rows do, and `what` names
    /// such a row in the error, followed by the first particle.
    fn agree_finite(&self, step: usize, bad: Vec<usize>, what: &str) -> Result<(), StepError> {
        let finite = match bad.first() {
            None => Ok(()),
            Some(&i) => Err(StepError::NonFinite {
                step,
                what: format!("{what} {i}"),
                particles: bad,
            }),
        };
        self.agree(step, finite)
    }

    /// The solve converged and its answer is finite.
    fn check_solution(
        &mut self,
        step: usize,
        report: &crate::solver::SolveReport,
    ) -> Result<(), StepError> {
        let nf = self.particles.n_fluid;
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
            let mut particles = largest_residuals(&self.system, &self.solution, &mut self.product);
            if let Some(dist) = &self.distribution {
                // a ghost's row is cut at the halo: only the rank's own rows are residuals
                particles.retain(|&i| i < dist.owned_fluid());
            }
            return Err(StepError::NotConverged {
                step,
                hint,
                report: Box::new(report.clone()),
                particles,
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
        Ok(())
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

    /// The mixed solve's start from the last step's pressure (`keep == false`, before the
    /// solve), or keeping this step's pressure for the next (after a converged solve): see
    /// [`crate::system::CarriedPressure`]. Collective in a distributed step.
    fn carried_pressure_stage(&mut self, step: usize, keep: bool) -> Result<(), StepError> {
        let dist = self.distribution.as_ref();
        let ids = dist.map(|d| d.global_ids());
        let ghosts = dist.map(|d| d.ghosts());
        let (assembler, p, mats) = (&self.assembler, &self.particles, &self.materials);
        let explicit = |k: usize| assembler.row_pressure(k, p, mats, Coupling::InPressureRows);
        let id = |k: usize| ids.map_or(k, |ids| ids[k] as usize);
        let owned = |k: usize| ghosts.is_none_or(|g| !g[k]);
        if keep {
            self.carried_pressure
                .keep(&self.mixed, &self.mixed_solution, explicit, id, owned);
            return Ok(());
        }
        let sum = |dots: [f64; 2]| match dist {
            Some(d) => d.sum(&dots).map(|s| [s[0], s[1]]),
            None => Ok(dots),
        };
        self.carried_pressure
            .start(
                &self.mixed,
                explicit,
                id,
                owned,
                sum,
                &mut self.mixed_solution,
            )
            .map_err(|message| StepError::Distribution { step, message })?;
        Ok(())
    }
}
