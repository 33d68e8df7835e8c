//! `mphflow stability`: a rising-bubble scene stepped over a grid of gas/liquid density ratios ×
//! viscosity ratios (and solver backends), one cell after another in this process.
//!
//! Each cell is the base scene (`cases/validation/stability_bubble.toml`) with
//! `phase.gas.density = ρ_liquid / density_ratio` and
//! `phase.gas.shear_viscosity = μ_liquid / viscosity_ratio`, set through the scene loader's
//! `--set` overrides, and is stepped a fixed number of steps with the scene's own `dt` (one dt
//! for the whole grid; the scene's header says why). Per cell it records:
//!
//! * **completed**: every step ran, or the [`StepError`] text of the step that stopped it;
//! * **max speed / v_ref**: the largest fluid speed over all steps over
//!   `v_ref = sqrt(g D)`, Hysing's velocity scale (validation.md §1.2, `Re = ρ₁ sqrt(g) L^{3/2} / μ₁`
//!   with `L = D`), `D` the diameter of the circle (sphere) with the gas's initial area
//!   (volume). The buoyancy-weighted `sqrt(g D (1 − ρ_g/ρ_l))` would vanish at density ratio 1,
//!   where any motion is spurious. Hysing case 1 peaks at `v_c = 0.24 = 0.35 v_ref`;
//! * **energy rise**: `max_n (H^n − H^0) / max_n E_kin`, with `H^n` the staggered energy of
//!   method.md §7 (`StepRecord::total_h`, `n = 0 … steps − 1`) and the peak fluid kinetic energy
//!   after any step. With fixed walls `H` should not grow (method.md §7), so this is the energy
//!   the scheme creates, relative to the energy of the flow;
//! * **energy regained** (reported, not judged): `max_n (H^n − min_{m≤n} H^m) / max_n E_kin`. The
//!   settling of the column under gravity lowers `H` well below `H^0` in the first steps, so a
//!   growing instability can run for a long time before `H` climbs back over `H^0`; this figure
//!   sees it as soon as `H` starts to grow;
//! * **lost / non-finite**: fluid particles outside the domain or more than one spacing outside
//!   the bounding box of the initial fluid (through a wall), and particles with a non-finite
//!   position or velocity, counted in the final state (at the failing step for a failed cell);
//! * **solver iterations**: mean and max over the steps taken.
//!
//! A cell **passes** when it completed, lost no particle, has no non-finite value and, for density
//! ratios up to [`ENERGY_CRITERION_MAX_DENSITY_RATIO`], its energy rise is below
//! [`ENERGY_RISE_LIMIT`]. Beyond that ratio the energy rise is reported, not judged.
//!
//! Findings (800 steps = 0.2 s per cell at spacing 0.04, `--set spacing=0.04`, both backends):
//! every cell completes, loses no particle and stays finite, and `H` never rises above `H^0`
//! (dH+/KE = 0 everywhere: the settling transient keeps `H` below `H^0`). `H` is non-increasing
//! in every cell except density ratio 10000 with viscosity ratio 100 (ρ_g = 0.1, μ_g = 0.1): there it
//! regains 43 % (native) / 38 % (PETSc) of the peak kinetic energy after settling, and single gas
//! particles reach 17–21 v_ref. That cell is unstable at dt = 2.5e-4: the gas-lattice (geometric
//! stiffness) instability of hysing_case2.toml, which κ dt ≤ 2λ does not cover; more gas viscosity
//! (ratio 10, μ_g = 1) suppresses it. Speeds of 2–6 v_ref at ratios ≥ 100 with
//! μ ratio ≥ 10 are single gas particles churning while `H` still falls (hysing_case2.toml).
//! Those PETSc figures are the velocity form's GMRES + BoomerAMG, the default then.
//!
//! With PETSc's default since issue 15, the mixed form's Schur fieldsplit (commit 8fe61eb,
//! `docs/studies/stability_matrix/`): 15 of 15 cells pass, dH+/KE = 0 everywhere, and the
//! 10000 × 100 cell regains 1.1 % of its peak kinetic energy (fastest particle 12.4 v_ref,
//! 14.0 iterations per step) where the velocity form regained 38 %. A likely reason, not tested:
//! its stopping test is on a residual scaled row by row, so the gas rows, 10⁴ times lighter, are
//! solved to rtol as the liquid's are; an unscaled `‖r‖/‖b‖` lets them carry far larger
//! relative errors. Under the pressure CG default (commit 482820d, the same folder) 15 of 15 pass
//! again and that cell regains 0.41 % (11.1 v_ref); its outer count rises where the gas is light
//! and as viscous as the liquid (21.0 against 9.8 per step at 10000 × 1), since mphflow's `S`
//! is built with the mass alone.

use crate::output::plot::{write_heatmap, HeatMap};
use crate::scene::Scene;
use crate::solver::solver_for_scene;
use crate::step::{Simulation, SimulationOptions, StepError};
use crate::Vector;
use anyhow::{bail, Context, Result};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Gas/liquid density ratios `ρ_l / ρ_g` of the matrix.
pub const DENSITY_RATIOS: [f64; 5] = [1.0, 10.0, 100.0, 1000.0, 10000.0];
/// Liquid/gas viscosity ratios `μ_l / μ_g` of the matrix.
pub const VISCOSITY_RATIOS: [f64; 3] = [1.0, 10.0, 100.0];
/// Largest allowed energy rise `max(H − H⁰) / max E_kin` (1 %).
pub const ENERGY_RISE_LIMIT: f64 = 0.01;
/// The energy criterion applies to density ratios up to this one.
pub const ENERGY_CRITERION_MAX_DENSITY_RATIO: f64 = 1000.0;
/// Steps per cell of the full matrix (0.2 s at dt = 2.5e-4: long enough for the gas-lattice
/// instability at density ratio 10000 to show; hysing_case2.toml saw H grow by t = 0.2).
pub const FULL_STEPS: usize = 800;
/// Steps per cell of the quick (CI) matrix.
pub const QUICK_STEPS: usize = 40;
/// Spacing override of the quick matrix (4 times fewer particles than the base scene's 0.02).
pub const QUICK_SPACING: f64 = 0.04;

/// The base scene shipped with the crate.
pub fn default_scene_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("cases/validation/stability_bubble.toml")
}

/// What to run.
#[derive(Debug, Clone)]
pub struct StabilityOptions {
    /// Base scene with phases named `liquid` and `gas`.
    pub scene: PathBuf,
    /// `key=value` overrides applied before each cell's own (a cell's gas density and viscosity win).
    pub overrides: Vec<String>,
    /// Steps per cell.
    pub steps: usize,
    /// Solver backends, each a `[solver] backend` name (`native`, `petsc`).
    pub backends: Vec<String>,
    /// `ρ_l / ρ_g` values.
    pub density_ratios: Vec<f64>,
    /// `μ_l / μ_g` values.
    pub viscosity_ratios: Vec<f64>,
    /// PETSc options from the command line (highest precedence), for the PETSc cells.
    pub petsc_options: Vec<String>,
    /// Show a progress bar (the caller checks that stderr is a terminal).
    pub progress: bool,
}

/// Backends this build has.
pub fn available_backends() -> Vec<String> {
    crate::solver::Backend::available()
        .iter()
        .map(|b| b.name().to_string())
        .collect()
}

impl StabilityOptions {
    /// The full matrix: the base scene as shipped, [`FULL_STEPS`] steps, every backend built in.
    pub fn full(scene: PathBuf) -> Self {
        StabilityOptions {
            scene,
            overrides: vec![],
            steps: FULL_STEPS,
            backends: available_backends(),
            density_ratios: DENSITY_RATIOS.to_vec(),
            viscosity_ratios: VISCOSITY_RATIOS.to_vec(),
            petsc_options: vec![],
            progress: false,
        }
    }

    /// The CI-sized matrix: spacing [`QUICK_SPACING`], [`QUICK_STEPS`] steps, every backend.
    pub fn quick(scene: PathBuf) -> Self {
        StabilityOptions {
            overrides: vec![format!("spacing={QUICK_SPACING}")],
            steps: QUICK_STEPS,
            ..StabilityOptions::full(scene)
        }
    }
}

/// The figures of one cell.
#[derive(Debug, Clone)]
pub struct CellResult {
    /// Solver backend.
    pub backend: String,
    /// `ρ_l / ρ_g`.
    pub density_ratio: f64,
    /// `μ_l / μ_g`.
    pub viscosity_ratio: f64,
    /// Gas density set (kg/m³).
    pub gas_density: f64,
    /// Gas shear viscosity set (Pa s).
    pub gas_viscosity: f64,
    /// Time step (s), the scene's.
    pub dt: f64,
    /// Steps asked for.
    pub steps: usize,
    /// Steps completed.
    pub steps_done: usize,
    /// Why the cell stopped early (the step error), if it did.
    pub error: Option<String>,
    /// `v_ref = sqrt(g D)` (m/s).
    pub v_ref: f64,
    /// Largest fluid speed over all steps (m/s).
    pub max_speed: f64,
    /// `max_n (H^n − H^0)` (J, per metre in 2D), ≥ 0.
    pub energy_rise: f64,
    /// Largest fluid kinetic energy after any step.
    pub peak_kinetic: f64,
    /// `max_n (H^n − min_{m≤n} H^m)`, ≥ 0.
    pub energy_regained: f64,
    /// Fluid particles lost (outside the domain, or through a wall).
    pub lost: usize,
    /// Particles with a non-finite position or velocity.
    pub non_finite: usize,
    /// Mean solver iterations per step.
    pub iterations_mean: f64,
    /// Most solver iterations in one step.
    pub iterations_max: usize,
    /// Wall time of the cell.
    pub wall: Duration,
}

impl CellResult {
    /// Every step ran.
    pub fn completed(&self) -> bool {
        self.error.is_none() && self.steps_done == self.steps
    }

    /// `max speed / v_ref`.
    pub fn speed_ratio(&self) -> f64 {
        self.max_speed / self.v_ref
    }

    /// `max(H − H⁰) / max E_kin` (NaN when nothing moved or no step ran).
    pub fn energy_rise_ratio(&self) -> f64 {
        if self.peak_kinetic > 0.0 {
            self.energy_rise / self.peak_kinetic
        } else {
            f64::NAN
        }
    }

    /// `max(H − running min of H) / max E_kin` (NaN when nothing moved or no step ran).
    pub fn energy_regained_ratio(&self) -> f64 {
        if self.peak_kinetic > 0.0 {
            self.energy_regained / self.peak_kinetic
        } else {
            f64::NAN
        }
    }

    /// Whether the energy criterion applies to this cell.
    pub fn energy_judged(&self) -> bool {
        self.density_ratio <= ENERGY_CRITERION_MAX_DENSITY_RATIO
    }

    /// The criteria this cell fails, in words (empty: it passes).
    pub fn failures(&self) -> Vec<String> {
        let mut f = vec![];
        if !self.completed() {
            f.push(format!(
                "did not complete ({} of {} steps): {}",
                self.steps_done,
                self.steps,
                self.error.as_deref().unwrap_or("stopped")
            ));
        }
        if self.lost > 0 {
            f.push(format!("{} particles lost", self.lost));
        }
        if self.non_finite > 0 {
            f.push(format!("{} particles non-finite", self.non_finite));
        }
        let e = self.energy_rise_ratio();
        if self.energy_judged() && (e.is_nan() || e >= ENERGY_RISE_LIMIT) {
            f.push(format!(
                "energy rise {} is not below {:.0} % of the peak kinetic energy",
                percent(e),
                ENERGY_RISE_LIMIT * 100.0
            ));
        }
        f
    }

    /// No failed criterion.
    pub fn passes(&self) -> bool {
        self.failures().is_empty()
    }

    /// Label like `native 1000/100`.
    pub fn label(&self) -> String {
        format!(
            "{} rho {}/mu {}",
            self.backend,
            ratio(self.density_ratio),
            ratio(self.viscosity_ratio)
        )
    }
}

/// The whole matrix.
#[derive(Debug, Clone)]
pub struct StabilityReport {
    /// Base scene file.
    pub scene_file: String,
    /// Overrides applied to every cell (before the cell's own).
    pub overrides: Vec<String>,
    /// Spacing (m).
    pub spacing: f64,
    /// Time step (s).
    pub dt: f64,
    /// Steps per cell.
    pub steps: usize,
    /// Fluid and wall particle counts.
    pub particles: (usize, usize),
    /// `ρ_l` and `μ_l` of the base scene.
    pub liquid: (f64, f64),
    /// Backends in run order.
    pub backends: Vec<String>,
    /// Density ratios (x axis).
    pub density_ratios: Vec<f64>,
    /// Viscosity ratios (y axis).
    pub viscosity_ratios: Vec<f64>,
    /// One per backend × density ratio × viscosity ratio.
    pub cells: Vec<CellResult>,
}

impl StabilityReport {
    /// Cells that fail a criterion.
    pub fn failed(&self) -> Vec<&CellResult> {
        self.cells.iter().filter(|c| !c.passes()).collect()
    }

    /// The cell of a backend and ratios.
    pub fn cell(
        &self,
        backend: &str,
        density_ratio: f64,
        viscosity_ratio: f64,
    ) -> Option<&CellResult> {
        self.cells.iter().find(|c| {
            c.backend == backend
                && c.density_ratio == density_ratio
                && c.viscosity_ratio == viscosity_ratio
        })
    }
}

fn ratio(r: f64) -> String {
    format!("{r}")
}

/// `x` as a percentage with 3 significant digits ("0 %" for 0, "–" for NaN).
fn percent(x: f64) -> String {
    let p = 100.0 * x;
    if !p.is_finite() {
        "–".into()
    } else if p == 0.0 {
        "0 %".into()
    } else if p.abs() < 0.01 {
        format!("{p:.2e} %")
    } else {
        format!("{p:.3} %")
    }
}

fn material_of<'a>(scene: &'a Scene, name: &str, file: &str) -> Result<&'a crate::scene::Material> {
    scene
        .phases
        .iter()
        .find(|p| p.name == name)
        .with_context(|| format!("{file}: the stability matrix needs a [[phase]] named `{name}`"))
}

/// Runs every cell; `on_cell` sees each result as it finishes.
pub fn run_matrix(
    opts: &StabilityOptions,
    mut on_cell: impl FnMut(&CellResult),
) -> Result<StabilityReport> {
    if opts.steps == 0 {
        bail!("--steps must be at least 1");
    }
    if opts.backends.is_empty() {
        bail!("no solver backend to run");
    }
    for b in &opts.backends {
        if !available_backends().contains(b) {
            bail!(
                "solver backend `{b}` is not available in this build (available: {}); build with the `petsc` feature or use --backend native",
                available_backends().join(", ")
            );
        }
    }
    for r in opts.density_ratios.iter().chain(&opts.viscosity_ratios) {
        if !(r.is_finite() && *r > 0.0) {
            bail!("ratios must be positive numbers, got {r}");
        }
    }
    let file = opts.scene.display().to_string();
    let base = Scene::load(&opts.scene, &opts.overrides)?;
    let liquid = material_of(&base, "liquid", &file)?;
    let (rho_l, mu_l) = (liquid.density, liquid.shear_viscosity);
    material_of(&base, "gas", &file)?;
    let text = crate::scene::read_scene_text(&opts.scene, &file)?;
    let n_cells = opts.backends.len() * opts.density_ratios.len() * opts.viscosity_ratios.len();
    let bar = if opts.progress {
        let b = indicatif::ProgressBar::new((n_cells * opts.steps) as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {msg}  ETA {eta}")
                .expect("valid template"),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut cells = vec![];
    let mut particles = (0, 0);
    for backend in &opts.backends {
        for &vr in &opts.viscosity_ratios {
            for &dr in &opts.density_ratios {
                let (rho_g, mu_g) = (rho_l / dr, mu_l / vr);
                let mut overrides = opts.overrides.clone();
                overrides.extend([
                    format!("phase.gas.density={rho_g:e}"),
                    format!("phase.gas.shear_viscosity={mu_g:e}"),
                    format!("solver.backend=\"{backend}\""),
                ]);
                let scene = Scene::from_toml_str(&text, &file, &overrides)?;
                let label = format!("{backend} rho {dr}/mu {vr}");
                bar.set_message(label);
                let cell = match scene.dim {
                    2 => run_cell::<2>(scene, opts, &bar, &mut particles),
                    3 => run_cell::<3>(scene, opts, &bar, &mut particles),
                    d => bail!("dim = {d} is not supported (2 or 3)"),
                };
                let cell = CellResult {
                    backend: backend.clone(),
                    density_ratio: dr,
                    viscosity_ratio: vr,
                    gas_density: rho_g,
                    gas_viscosity: mu_g,
                    ..cell
                };
                bar.suspend(|| on_cell(&cell));
                cells.push(cell);
            }
        }
    }
    bar.finish_and_clear();
    Ok(StabilityReport {
        scene_file: file,
        overrides: opts.overrides.clone(),
        spacing: base.spacing,
        dt: base.dt,
        steps: opts.steps,
        particles,
        liquid: (rho_l, mu_l),
        backends: opts.backends.clone(),
        density_ratios: opts.density_ratios.clone(),
        viscosity_ratios: opts.viscosity_ratios.clone(),
        cells,
    })
}

/// Steps one cell's scene and measures it; the caller fills in the cell's identity.
fn run_cell<const D: usize>(
    scene: Scene,
    opts: &StabilityOptions,
    bar: &indicatif::ProgressBar,
    particles: &mut (usize, usize),
) -> CellResult {
    let start = Instant::now();
    let mut cell = CellResult {
        backend: String::new(),
        density_ratio: f64::NAN,
        viscosity_ratio: f64::NAN,
        gas_density: f64::NAN,
        gas_viscosity: f64::NAN,
        dt: scene.dt,
        steps: opts.steps,
        steps_done: 0,
        error: None,
        v_ref: f64::NAN,
        max_speed: 0.0,
        energy_rise: 0.0,
        peak_kinetic: 0.0,
        energy_regained: 0.0,
        lost: 0,
        non_finite: 0,
        iterations_mean: 0.0,
        iterations_max: 0,
        wall: Duration::ZERO,
    };
    let solver = match solver_for_scene(&scene.solver, &opts.petsc_options) {
        Ok(s) => s,
        Err(e) => {
            cell.error = Some(format!("solver setup: {e}"));
            bar.inc(opts.steps as u64);
            return cell;
        }
    };
    let gas = scene.type_index("gas").expect("checked by run_matrix") as u16;
    let g = scene
        .active_gravity()
        .map_or(0.0, |g| g.iter().map(|c| c * c).sum::<f64>().sqrt());
    let spacing = scene.spacing;
    let mut sim = Simulation::<D>::new(scene, solver, SimulationOptions::default());
    *particles = (sim.particles.n_fluid, sim.particles.n_wall());
    cell.v_ref = (g * equivalent_diameter::<D>(&sim, gas, spacing)).sqrt();
    // bounding box of the initial fluid, one spacing wider: a fluid particle beyond it went
    // through a wall
    let nf = sim.particles.n_fluid;
    let (mut lo, mut hi) = (
        Vector::<D>::repeat(f64::INFINITY),
        Vector::<D>::repeat(f64::NEG_INFINITY),
    );
    for x in &sim.particles.x[..nf] {
        lo = lo.inf(x);
        hi = hi.sup(x);
    }
    lo.add_scalar_mut(-spacing);
    hi.add_scalar_mut(spacing);
    let mut h0 = None;
    let mut h_min = f64::INFINITY;
    let mut iterations = 0usize;
    let mut started = 0;
    for _ in 0..opts.steps {
        started += 1;
        bar.inc(1);
        match sim.step() {
            Ok(r) => {
                let h0 = *h0.get_or_insert(r.total_h);
                cell.energy_rise = cell.energy_rise.max(r.total_h - h0);
                h_min = h_min.min(r.total_h);
                cell.energy_regained = cell.energy_regained.max(r.total_h - h_min);
                cell.peak_kinetic = cell.peak_kinetic.max(r.kinetic);
                cell.max_speed = cell.max_speed.max(r.max_speed);
                iterations += r.solve.iterations;
                cell.iterations_max = cell.iterations_max.max(r.solve.iterations);
                cell.steps_done += 1;
                if !(r.total_h.is_finite() && r.kinetic.is_finite() && r.max_speed.is_finite()) {
                    cell.error = Some(
                        StepError::NonFinite {
                            step: r.step,
                            what: "energy or speed".into(),
                            particles: vec![],
                        }
                        .to_string(),
                    );
                    break;
                }
            }
            Err(e) => {
                cell.error = Some(e.to_string());
                break;
            }
        }
    }
    bar.inc((opts.steps - started) as u64);
    if cell.steps_done > 0 {
        cell.iterations_mean = iterations as f64 / cell.steps_done as f64;
    }
    let p = &sim.particles;
    cell.non_finite = (0..p.len())
        .filter(|&i| {
            !(p.x[i].iter().all(|c| c.is_finite()) && p.u[i].iter().all(|c| c.is_finite()))
        })
        .count();
    cell.lost = p.x[..nf]
        .iter()
        .filter(|x| x.iter().all(|c| c.is_finite()))
        .filter(|x| !sim.geometry.contains(x) || (0..D).any(|k| x[k] < lo[k] || x[k] > hi[k]))
        .count();
    cell.wall = start.elapsed();
    cell
}

/// Diameter of the circle (2D) or sphere (3D) with the initial gas area (volume), `n l^d`.
fn equivalent_diameter<const D: usize>(sim: &Simulation<D>, gas: u16, spacing: f64) -> f64 {
    let n = sim.particles.type_id[..sim.particles.n_fluid]
        .iter()
        .filter(|t| **t == gas)
        .count() as f64;
    let size = n * spacing.powi(D as i32);
    if D == 2 {
        2.0 * (size / std::f64::consts::PI).sqrt()
    } else {
        (6.0 * size / std::f64::consts::PI).cbrt()
    }
}

/// How each figure is defined (the report's preamble).
const DEFINITIONS: &str = "\
* **completed**: every step ran; otherwise the error of the step that stopped the cell.
* **max speed / v_ref**: largest fluid speed over all steps over `v_ref = sqrt(g D)` (Hysing's velocity \
scale, validation.md §1.2), `D` the diameter of the circle with the gas's initial area. Hysing \
case 1 peaks at a bubble speed of 0.35 v_ref.
* **dH+/KE**: `max_n (H^n - H^0) / max_n E_kin`: the largest rise of the staggered energy `H` \
(method.md §7, `total_h` of diagnostics.csv, n = 0 .. steps-1) over the peak fluid kinetic \
energy. With fixed walls `H` should not grow.
* **regained**: `max_n (H^n - min_{m<=n} H^m) / max_n E_kin`, reported, not judged: the column's \
settling under gravity lowers `H` far below `H^0` first, so an instability shows here long \
before `H` is back above `H^0`.
* **lost**: fluid particles outside the domain, or more than one spacing outside the bounding \
box of the initial fluid (through a wall). **non-finite**: particles with a NaN or infinite \
position or velocity. Both counted in the final state (at the failing step for a cell that \
stopped).
* **its mean / max**: linear-solver iterations per step.
* **stability.png**: dH+/KE in % per cell, the worst over backends; stability_BACKEND.png: per \
backend; stability_regained.png: the regained figure, worst over backends.
* **pass**: completed, no lost and no non-finite particle, and, for density ratios up to 1000, \
dH+/KE below 1 %. Above 1000 the energy rise is reported, not judged.
";

/// The report as Markdown: settings, definitions, one energy matrix per backend, the full table.
pub fn markdown(r: &StabilityReport) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Stability matrix\n");
    let _ = writeln!(
        s,
        "Base scene `{}`{}; spacing {} m ({} fluid + {} wall particles), dt = {} s for every cell \
         (the scene's), {} steps per cell ({:.4} s simulated). Liquid rho = {}, mu = {}; each cell sets \
         the gas density to rho/ratio and the gas viscosity to mu/ratio.\n",
        r.scene_file,
        if r.overrides.is_empty() {
            String::new()
        } else {
            format!(" with `--set {}`", r.overrides.join(" --set "))
        },
        r.spacing,
        r.particles.0,
        r.particles.1,
        r.dt,
        r.steps,
        r.steps as f64 * r.dt,
        r.liquid.0,
        r.liquid.1,
    );
    let failed = r.failed();
    let _ = writeln!(
        s,
        "**{} of {} cells pass.**\n",
        r.cells.len() - failed.len(),
        r.cells.len()
    );
    s += DEFINITIONS;
    for b in &r.backends {
        let _ = writeln!(
            s,
            "\n## {b}: dH+/KE (rows: viscosity ratio mu_l/mu_g, columns: density ratio rho_l/rho_g)\n"
        );
        s += "| mu ratio |";
        for d in &r.density_ratios {
            let _ = write!(s, " {} |", ratio(*d));
        }
        s += "\n|---|";
        s += &"---|".repeat(r.density_ratios.len());
        s += "\n";
        for v in &r.viscosity_ratios {
            let _ = write!(s, "| {} |", ratio(*v));
            for d in &r.density_ratios {
                let text = match r.cell(b, *d, *v) {
                    Some(c) if c.completed() => format!(
                        "{}{}",
                        percent(c.energy_rise_ratio()),
                        if c.passes() { "" } else { " FAIL" }
                    ),
                    Some(c) => format!("stopped at step {}", c.steps_done + 1),
                    None => "–".into(),
                };
                let _ = write!(s, " {text} |");
            }
            s += "\n";
        }
    }
    s += "\n## All cells\n\n| backend | rho ratio | mu ratio | completed | max speed / v_ref | dH+/KE | regained | lost | non-finite | its mean | its max | pass |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n";
    for c in &r.cells {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {:.3} | {} | {} | {} | {} | {:.1} | {} | {} |",
            c.backend,
            ratio(c.density_ratio),
            ratio(c.viscosity_ratio),
            match &c.error {
                None if c.completed() => "yes".to_string(),
                e => format!(
                    "no, {} steps: {}",
                    c.steps_done,
                    e.as_deref().unwrap_or("").replace('|', "/")
                ),
            },
            c.speed_ratio(),
            percent(c.energy_rise_ratio()),
            percent(c.energy_regained_ratio()),
            c.lost,
            c.non_finite,
            c.iterations_mean,
            c.iterations_max,
            if c.passes() { "yes" } else { "**no**" }
        );
    }
    if !failed.is_empty() {
        s += "\n## Failed criteria\n\n";
        for c in failed {
            let _ = writeln!(s, "* {}: {}", c.label(), c.failures().join("; "));
        }
    }
    s
}

/// Writes the table as CSV, one row per cell.
pub fn write_csv(r: &StabilityReport, path: &Path) -> Result<()> {
    let mut w =
        csv::Writer::from_path(path).with_context(|| format!("creating {}", path.display()))?;
    w.write_record([
        "backend",
        "density_ratio",
        "viscosity_ratio",
        "gas_density",
        "gas_viscosity",
        "dt",
        "steps",
        "steps_done",
        "completed",
        "error",
        "v_ref",
        "max_speed",
        "max_speed_over_v_ref",
        "energy_rise",
        "peak_kinetic",
        "energy_rise_over_peak_kinetic",
        "energy_regained",
        "energy_regained_over_peak_kinetic",
        "lost",
        "non_finite",
        "iterations_mean",
        "iterations_max",
        "wall_seconds",
        "pass",
    ])?;
    for c in &r.cells {
        w.write_record([
            c.backend.clone(),
            c.density_ratio.to_string(),
            c.viscosity_ratio.to_string(),
            c.gas_density.to_string(),
            c.gas_viscosity.to_string(),
            c.dt.to_string(),
            c.steps.to_string(),
            c.steps_done.to_string(),
            c.completed().to_string(),
            c.error.clone().unwrap_or_default(),
            c.v_ref.to_string(),
            c.max_speed.to_string(),
            c.speed_ratio().to_string(),
            c.energy_rise.to_string(),
            c.peak_kinetic.to_string(),
            c.energy_rise_ratio().to_string(),
            c.energy_regained.to_string(),
            c.energy_regained_ratio().to_string(),
            c.lost.to_string(),
            c.non_finite.to_string(),
            c.iterations_mean.to_string(),
            c.iterations_max.to_string(),
            c.wall.as_secs_f64().to_string(),
            c.passes().to_string(),
        ])?;
    }
    w.flush()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Writes `dir/stability.md`, `dir/stability.csv` (and the heat maps); returns the paths.
pub fn write_report(r: &StabilityReport, dir: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the report folder {}", dir.display()))?;
    let md = dir.join("stability.md");
    std::fs::write(&md, markdown(r)).with_context(|| format!("writing {}", md.display()))?;
    let csv = dir.join("stability.csv");
    write_csv(r, &csv)?;
    let mut files = vec![md, csv];
    let png = dir.join("stability.png");
    write_heatmap(&png, &heat_map(r, None, false))?;
    files.push(png);
    // The regained figure sees growth after the settling transient, which max(H − H⁰) hides.
    let png = dir.join("stability_regained.png");
    write_heatmap(&png, &heat_map(r, None, true))?;
    files.push(png);
    if r.backends.len() > 1 {
        for b in &r.backends {
            let png = dir.join(format!("stability_{b}.png"));
            write_heatmap(&png, &heat_map(r, Some(b), false))?;
            files.push(png);
        }
    }
    Ok(files)
}

/// Heat map of dH+/KE in % (or, with `regained`, max(H − running min H)/KE) over density ratio
/// (x) × viscosity ratio (y), for one backend or the worst over all backends (`None`). A cell
/// that stopped has no value and says so.
pub fn heat_map(r: &StabilityReport, backend: Option<&str>, regained: bool) -> HeatMap {
    let figure = |c: &CellResult| {
        if regained {
            c.energy_regained_ratio()
        } else {
            c.energy_rise_ratio()
        }
    };
    let cells_at = |d: f64, v: f64| -> Vec<&CellResult> {
        r.cells
            .iter()
            .filter(|c| c.density_ratio == d && c.viscosity_ratio == v)
            .filter(|c| backend.is_none_or(|b| c.backend == b))
            .collect()
    };
    let (mut values, mut text) = (vec![], vec![]);
    for &v in &r.viscosity_ratios {
        let (mut row, mut row_text) = (vec![], vec![]);
        for &d in &r.density_ratios {
            let cells = cells_at(d, v);
            let stopped = cells.iter().find(|c| !c.completed());
            let worst = cells.iter().map(|c| figure(c)).fold(f64::NAN, f64::max);
            let failed = cells.iter().any(|c| !c.passes());
            match stopped {
                Some(c) => {
                    row.push(f64::NAN);
                    row_text.push(format!("{} stopped at {}", c.backend, c.steps_done + 1));
                }
                None => {
                    row.push(100.0 * worst);
                    row_text.push(format!(
                        "{}{}",
                        percent(worst),
                        if failed { " FAIL" } else { "" }
                    ));
                }
            }
        }
        values.push(row);
        text.push(row_text);
    }
    HeatMap {
        title: format!(
            "{} / peak KE, {}, {} steps of {} s, l = {} m",
            if regained {
                "max(H - running min H)"
            } else {
                "max(H - H0)"
            },
            backend.unwrap_or("worst backend"),
            r.steps,
            r.dt,
            r.spacing
        ),
        x_label: "density ratio rho_liquid / rho_gas".into(),
        y_label: "viscosity ratio mu_liquid / mu_gas".into(),
        x_ticks: r.density_ratios.iter().map(|d| ratio(*d)).collect(),
        y_ticks: r.viscosity_ratios.iter().map(|v| ratio(*v)).collect(),
        values,
        cell_text: text,
        colour_label: if regained {
            "energy regained [% of peak kinetic energy]".into()
        } else {
            "energy rise [% of peak kinetic energy]".into()
        },
    }
}

/// `--backend` of `stability`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum BackendChoice {
    Native,
    Petsc,
    Both,
}

/// Arguments of `mphflow stability`.
#[derive(clap::Args, Debug)]
pub struct StabilityArgs {
    /// The CI-sized matrix: spacing 0.04 and 40 steps per cell.
    #[arg(long)]
    quick: bool,
    /// Report folder.
    #[arg(long, value_name = "DIR", default_value = "runs/stability")]
    out: PathBuf,
    /// Steps per cell (default 800, or 40 with --quick).
    #[arg(long, value_name = "N")]
    steps: Option<usize>,
    /// Base scene (default: cases/validation/stability_bubble.toml of this crate).
    #[arg(long, value_name = "FILE")]
    scene: Option<PathBuf>,
    /// Override a base-scene key for every cell, e.g. `--set spacing=0.04`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Solver backend(s) to run every cell with (default: every backend this build has).
    #[arg(long, value_enum)]
    backend: Option<BackendChoice>,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

/// Runs the matrix, writes the report, fails if a cell fails.
pub fn execute(a: StabilityArgs, petsc_options: Vec<String>) -> Result<()> {
    use crate::solver::Backend;
    use std::io::IsTerminal;
    let scene = a.scene.unwrap_or_else(default_scene_path);
    let mut opts = if a.quick {
        StabilityOptions::quick(scene)
    } else {
        StabilityOptions::full(scene)
    };
    opts.overrides.extend(a.set);
    if let Some(n) = a.steps {
        opts.steps = n;
    }
    opts.backends = match a.backend {
        None => available_backends(),
        Some(BackendChoice::Native) => vec![Backend::Native.name().into()],
        Some(BackendChoice::Petsc) => vec![Backend::Petsc.name().into()],
        Some(BackendChoice::Both) => Backend::ALL.iter().map(|b| b.name().into()).collect(),
    };
    opts.petsc_options = petsc_options;
    opts.progress = !a.quiet && std::io::stderr().is_terminal();
    let uses_petsc = opts.backends.iter().any(|b| b == "petsc");
    let result = run_and_report(&opts, &a.out, a.quiet);
    super::finish_petsc(cfg!(feature = "petsc") && uses_petsc, true);
    result
}

/// Runs the matrix, writes the report, fails if a cell fails.
fn run_and_report(opts: &StabilityOptions, out: &Path, quiet: bool) -> Result<()> {
    if !quiet {
        eprintln!(
            "mphflow stability: {} with {} steps per cell, backends {}",
            opts.scene.display(),
            opts.steps,
            opts.backends.join(", ")
        );
    }
    let report = run_matrix(opts, |c| {
        if !quiet {
            eprintln!(
                "  {:<26} {:>4} max|u|/v_ref {:>7.3}  dH+/KE {:>9.3e}  regained {:>9.3e}  lost {} non-finite {}  its {:.1}/{}  {:.1} s",
                c.label(),
                if c.passes() { "pass" } else { "FAIL" },
                c.speed_ratio(),
                c.energy_rise_ratio(),
                c.energy_regained_ratio(),
                c.lost,
                c.non_finite,
                c.iterations_mean,
                c.iterations_max,
                c.wall.as_secs_f64()
            );
        }
    })?;
    let files = write_report(&report, out)?;
    print!("{}", markdown(&report));
    if !quiet {
        for f in &files {
            eprintln!("mphflow stability: wrote {}", f.display());
        }
    }
    let failed = report.failed();
    if !failed.is_empty() {
        anyhow::bail!(
            "{} of {} cells fail their criterion: {} (see {})",
            failed.len(),
            report.cells.len(),
            failed
                .iter()
                .map(|c| c.label())
                .collect::<Vec<_>>()
                .join(", "),
            out.join("stability.md").display()
        );
    }
    Ok(())
}
