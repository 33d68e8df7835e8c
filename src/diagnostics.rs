//! Per-step diagnostics: the energy budget of method.md §7, momenta, solver report and stage
//! times, written one row per step to `diagnostics.csv`.

use crate::solver::SolveReport;
use crate::system::EnergyFlows;

/// The column names of `diagnostics.csv`, defined once: the writer ([`DiagnosticsWriter`]), the
/// plot of a run folder and the readers of child runs all take them from here.
pub mod column {
    pub const STEP: &str = "step";
    pub const TIME: &str = "time";
    pub const KINETIC: &str = "kinetic";
    pub const ELASTIC: &str = "elastic";
    pub const SURFACE: &str = "surface";
    pub const GRAVITY_POTENTIAL: &str = "gravity_potential";
    pub const TOTAL_H: &str = "total_h";
    pub const DISSIPATED_VISCOUS: &str = "dissipated_viscous";
    pub const DISSIPATED_BULK: &str = "dissipated_bulk";
    pub const DAMPING_NUMERICAL: &str = "damping_numerical";
    pub const WALL_WORK: &str = "wall_work";
    pub const RESIDUAL_WORK: &str = "residual_work";
    pub const ENERGY_BUDGET: &str = "energy_budget";
    pub const MAX_SPEED: &str = "max_speed";
    pub const SOLVER_ITERATIONS: &str = "solver_iterations";
    pub const SOLVER_INNER_ITERATIONS: &str = "solver_inner_iterations";
    pub const SOLVER_RELATIVE_RESIDUAL: &str = "solver_relative_residual";
    pub const SOLVER_REASON: &str = "solver_reason";
    pub const KSP_TYPE: &str = "ksp_type";
    pub const PC_TYPE: &str = "pc_type";
    /// A distributed run's fewest and most particles owned by one rank (issue 17).
    pub const RANK_PARTICLES_MIN: &str = "rank_particles_min";
    pub const RANK_PARTICLES_MAX: &str = "rank_particles_max";
    /// Prefix of the wall-time columns, one per active stage (`seconds_assembly_viscosity`).
    pub const SECONDS_PREFIX: &str = "seconds_";

    /// The columns before the momenta: step, time, energies and the energy budget.
    pub const LEADING: [&str; 13] = [
        STEP,
        TIME,
        KINETIC,
        ELASTIC,
        SURFACE,
        GRAVITY_POTENTIAL,
        TOTAL_H,
        DISSIPATED_VISCOUS,
        DISSIPATED_BULK,
        DAMPING_NUMERICAL,
        WALL_WORK,
        RESIDUAL_WORK,
        ENERGY_BUDGET,
    ];
    /// The columns after the momenta, before the stage times.
    pub const SOLVER: [&str; 7] = [
        MAX_SPEED,
        SOLVER_ITERATIONS,
        SOLVER_INNER_ITERATIONS,
        SOLVER_RELATIVE_RESIDUAL,
        SOLVER_REASON,
        KSP_TYPE,
        PC_TYPE,
    ];

    /// `momentum_<axis>` for axis 0, 1, 2.
    pub fn momentum(axis: usize) -> String {
        format!("momentum_{}", ["x", "y", "z"][axis])
    }

    /// `angular_momentum_<axis>` (2D has only `z`: axis 2).
    pub fn angular_momentum(axis: usize) -> String {
        format!("angular_momentum_{}", ["x", "y", "z"][axis])
    }

    /// The wall-time column of a stage path (`assembly/viscosity` → `seconds_assembly_viscosity`).
    pub fn seconds(stage: &str) -> String {
        format!("{SECONDS_PREFIX}{}", stage.replace('/', "_"))
    }
}

/// One row of `diagnostics.csv` (one time step).
///
/// Energies follow method.md §7: `kinetic` is `E_kin(u^{n+1})`; the potentials are evaluated at
/// the post-convection positions `X^n` where this step's forces were computed; `total_h` is the
/// staggered `H^n = E_kin(u^n) + U(X^n)`, which is non-increasing for κ = σ = 0 and stationary
/// walls. Angular momentum is `Σ m X × u^{n+1}` (exactly conserved by central and
/// rotation-invariant forces under this update).
///
/// `flows` are the energy flows of [`EnergyFlows`] summed over the steps *before* this one, so
/// they pair with `total_h = H^n`: [`StepRecord::energy_budget`] `= H^n + Σ (dissipation +
/// damping - wall work)` stays constant up to `flows.residual_work` and 𝓡 (method.md §7; 𝓡 = 0
/// for κ = σ = 0). This step's own flows are `step_flows`; they enter the next row.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// Step number (1-based: the first step after the initial state is 1).
    pub step: usize,
    /// Time after the step (s).
    pub time: f64,
    /// Kinetic energy of the fluid (J, or J/m in 2D).
    pub kinetic: f64,
    /// Elastic energy `Σ ½ κ (ε⁺)² V` over all particles.
    pub elastic: f64,
    /// Surface energy `U_A + U_G`.
    pub surface: f64,
    /// Potential of the uniform external forces: gravity's `-Σ m g·x` plus any phase body
    /// force's `-Σ V f·x` (column `gravity_potential`).
    pub gravity: f64,
    /// Staggered total `H^n`.
    pub total_h: f64,
    /// Energy flows summed over steps `1..step` (exclusive), pairing with `total_h`.
    pub flows: EnergyFlows,
    /// This step's energy flows (`H^{n+1} - H^n = -step_flows.net_loss() - residual + 𝓡`).
    pub step_flows: EnergyFlows,
    /// Linear momentum of the fluid, `dim` components.
    pub momentum: Vec<f64>,
    /// Angular momentum about the origin (1 component in 2D, 3 in 3D).
    pub angular_momentum: Vec<f64>,
    /// Largest fluid speed after the step.
    pub max_speed: f64,
    /// The linear solve.
    pub solve: SolveReport,
    /// A distributed run's fewest and most particles (fluid and wall) owned by one rank; `None`
    /// on one process.
    pub rank_particles: Option<[u64; 2]>,
    /// Wall seconds per active stage, in pipeline order.
    pub stage_seconds: Vec<(&'static str, f64)>,
}

impl StepRecord {
    /// `H^n + viscous + bulk + damping - wall_work` (summed flows): constant for κ = σ = 0 up
    /// to the summed residual term (method.md §7).
    pub fn energy_budget(&self) -> f64 {
        self.total_h + self.flows.net_loss()
    }
}

/// Writes `diagnostics.csv` row by row, flushing each row so a killed run leaves a readable file.
///
/// Columns, in order: `step`, `time`; energies `kinetic`, `elastic`, `surface`,
/// `gravity_potential`, `total_h` (staggered `H^n`, method.md §7); the energy budget, summed over
/// the steps before this row so that it pairs with `total_h` ([`StepRecord::flows`]):
/// `dissipated_viscous` (Δt 2𝒟 of the μ term), `dissipated_bulk` (Δt 2𝒟 of the λ term),
/// `damping_numerical` (`½ Σ m |u^{n+1} - u^n|²`), `wall_work` (work done by moving walls),
/// `residual_work` (`Δt V r·U`, solver error) and `energy_budget`
/// (`total_h + dissipated_viscous + dissipated_bulk + damping_numerical - wall_work`, constant for κ = σ = 0 up to
/// `residual_work`); then `momentum_x`.., `angular_momentum_z` (or `_x`, `_y`, `_z` in 3D),
/// `max_speed`, `solver_iterations`, `solver_inner_iterations`, `solver_relative_residual`, `solver_reason`, `ksp_type`,
/// `pc_type`, in a distributed run `rank_particles_min` and `rank_particles_max`, and
/// `seconds_<stage>` per active stage.
pub struct DiagnosticsWriter {
    csv: csv::Writer<std::fs::File>,
    header_written: bool,
}

impl DiagnosticsWriter {
    /// Creates (truncates) the CSV file.
    pub fn create(path: &std::path::Path) -> std::io::Result<Self> {
        Ok(DiagnosticsWriter {
            csv: csv::Writer::from_writer(std::fs::File::create(path)?),
            header_written: false,
        })
    }

    /// Checks `diagnostics.csv` for a run resumed after step `through`, reading only: rows
    /// `1..=through` must all be there once, in order (a last line cut by a crash and rows after
    /// `through` are dropped later). Returns the byte length of the header and rows kept. The
    /// file is streamed, so memory does not grow with the number of steps.
    pub fn plan_resume(path: &std::path::Path, through: usize) -> Result<u64, String> {
        use std::io::BufRead;
        let name = path.display();
        let file = match std::fs::File::open(path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound && through == 0 => return Ok(0),
            Err(e) => return Err(format!("{name}: {e}")),
        };
        let mut reader = std::io::BufReader::with_capacity(1 << 16, file);
        let mut line = Vec::new();
        let mut kept: u64 = 0;
        let mut expect = 0usize; // 0: the header
        loop {
            line.clear();
            let n = reader
                .read_until(b'\n', &mut line)
                .map_err(|e| format!("{name}: {e}"))?;
            // a line without its newline was cut by a crash mid-write
            if n == 0 || line.last() != Some(&b'\n') {
                break;
            }
            if expect > 0 {
                // the row's first field, as the csv crate reads it (the line's bytes are
                // counted here, so the file is cut exactly after the rows it keeps)
                let record = csv::ReaderBuilder::new()
                    .has_headers(false)
                    .from_reader(&line[..])
                    .records()
                    .next()
                    .and_then(Result::ok);
                let step: usize = record
                    .as_ref()
                    .and_then(|r| r.get(0))
                    .and_then(|s| s.trim().parse().ok())
                    .ok_or_else(|| {
                        format!(
                            "{name}: row `{}` has no step number",
                            String::from_utf8_lossy(&line).trim_end()
                        )
                    })?;
                if step > through {
                    break;
                }
                if step != expect {
                    return Err(format!(
                        "{name}: expected the row of step {expect}, found step {step}; the file does not match the checkpoint"
                    ));
                }
            }
            kept += n as u64;
            expect += 1;
        }
        if Some(expect.max(1)) != through.checked_add(1) {
            return Err(format!(
                "{name}: has rows up to step {} but the checkpoint is at step {through}; cannot continue it without a gap",
                expect.saturating_sub(1)
            ));
        }
        Ok(kept)
    }

    /// Reopens `diagnostics.csv` after [`DiagnosticsWriter::plan_resume`]: cuts it to `keep`
    /// bytes (one `ftruncate`, so a crash leaves either the old or the cut file) and appends.
    pub fn resume(path: &std::path::Path, keep: u64) -> std::io::Result<Self> {
        if keep == 0 {
            return Self::create(path);
        }
        let file = std::fs::OpenOptions::new().append(true).open(path)?;
        file.set_len(keep)?;
        file.sync_all()?;
        Ok(DiagnosticsWriter {
            csv: csv::Writer::from_writer(file),
            header_written: true,
        })
    }

    /// Appends one row (the header comes from the first row's shape).
    pub fn write(&mut self, r: &StepRecord) -> std::io::Result<()> {
        if !self.header_written {
            let mut h: Vec<String> = column::LEADING.iter().map(|s| s.to_string()).collect();
            h.extend((0..r.momentum.len()).map(column::momentum));
            if r.angular_momentum.len() == 1 {
                h.push(column::angular_momentum(2));
            } else {
                h.extend((0..3).map(column::angular_momentum));
            }
            h.extend(column::SOLVER.iter().map(|s| s.to_string()));
            if r.rank_particles.is_some() {
                h.extend(
                    [column::RANK_PARTICLES_MIN, column::RANK_PARTICLES_MAX].map(String::from),
                );
            }
            h.extend(r.stage_seconds.iter().map(|(n, _)| column::seconds(n)));
            self.csv.write_record(&h)?;
            self.header_written = true;
        }
        let mut row: Vec<String> = vec![r.step.to_string()];
        row.extend(
            [
                r.time, r.kinetic, r.elastic, r.surface, r.gravity, r.total_h,
            ]
            .iter()
            .map(|v| format!("{v:.12e}")),
        );
        // shortest round-trip form, so the budget's closure can be checked from the file
        row.extend(
            [
                r.flows.viscous,
                r.flows.bulk,
                r.flows.damping,
                r.flows.wall_work,
                r.flows.residual_work,
                r.energy_budget(),
            ]
            .iter()
            .map(|v| format!("{v:e}")),
        );
        row.extend(
            r.momentum
                .iter()
                .chain(&r.angular_momentum)
                .map(|v| format!("{v:.12e}")),
        );
        row.push(format!("{:.6e}", r.max_speed));
        row.push(r.solve.iterations.to_string());
        row.push(r.solve.inner_iterations.to_string());
        row.push(format!("{:.6e}", r.solve.relative_residual));
        row.push(r.solve.reason.clone());
        row.push(r.solve.method.clone());
        row.push(r.solve.preconditioner.clone());
        if let Some(counts) = r.rank_particles {
            row.extend(counts.map(|c| c.to_string()));
        }
        row.extend(r.stage_seconds.iter().map(|(_, s)| format!("{s:.6e}")));
        self.csv.write_record(&row)?;
        self.csv.flush()
    }
}

/// The hydrostatic reference `p = ρ g (H − y)` of a fluid at rest under gravity (E3 of
/// `mphflow validate`, `mphflow sweep --reference analytical`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hydrostatic {
    /// Density of the one phase (kg/m³).
    pub rho: f64,
    /// Gravity's magnitude, pointing down the last axis (m/s²).
    pub g: f64,
}

impl Hydrostatic {
    /// `(ρ, g)` of a hydrostatic scene: one phase, gravity only along the last axis and
    /// pointing down it, static walls, every region at rest; otherwise why not.
    pub fn of_scene(scene: &crate::scene::Scene) -> anyhow::Result<Hydrostatic> {
        use anyhow::Context as _;
        anyhow::ensure!(
            scene.phases.len() == 1,
            "the analytical reference is the hydrostatic pressure of one phase; this scene has {} phases",
            scene.phases.len()
        );
        let g = scene.active_gravity().context("the scene has no gravity")?;
        let d = scene.dim;
        anyhow::ensure!(
            g[..d - 1].iter().all(|v| *v == 0.0) && g[d - 1] < 0.0,
            "gravity must point down the last axis for the hydrostatic reference"
        );
        let moving = |v: &Option<Vec<f64>>| v.as_ref().is_some_and(|v| v.iter().any(|x| *x != 0.0));
        anyhow::ensure!(
            !scene
                .walls
                .iter()
                .any(|w| moving(&w.velocity) || moving(&w.angular_velocity)),
            "a wall moves, so the fluid is not hydrostatic"
        );
        anyhow::ensure!(
            !scene.regions.iter().any(|r| moving(&r.velocity)
                || moving(&r.angular_velocity)
                || r.velocity_gradient.is_some()),
            "a region starts in motion, so the fluid is not hydrostatic"
        );
        Ok(Hydrostatic {
            rho: scene.phases[0].density,
            g: -g[d - 1],
        })
    }

    /// The surface height `H`: the top particle's height + l/2.
    pub fn surface_height(heights: &[f64], spacing: f64) -> f64 {
        heights.iter().copied().fold(f64::NEG_INFINITY, f64::max) + 0.5 * spacing
    }

    /// The surface height `H` and, per particle, the signed
    /// error `(p − ρ g (H − y)) / (ρ g H)` for heights `y` along the last axis.
    pub fn relative_errors(
        &self,
        heights: &[f64],
        pressure: &[f64],
        spacing: f64,
    ) -> (f64, Vec<f64>) {
        let top = Hydrostatic::surface_height(heights, spacing);
        let scale = self.rho * self.g * top;
        let errors = heights
            .iter()
            .zip(pressure)
            .map(|(y, p)| (p - self.rho * self.g * (top - y)) / scale)
            .collect();
        (top, errors)
    }
}
