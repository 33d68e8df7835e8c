//! `mphflow sweep`: one scene run over the cartesian product of parameter values (any `--set`
//! key) and solver strategies, each point as an `mphflow run` child process, then a report:
//! `sweep.csv`, `report.md` (table, reference run, Pareto-optimal runs) and three PNG plots.
//!
//! Accuracy (`--reference finest`): the observable is the centroid `c` and mean velocity `v` of
//! the lightest phase's particles in the last frame. The reference run is the completed run with
//! the smallest spacing, then the smallest dt, then the tightest `solver.rtol` (ties: the first
//! in grid order). A run's `error = |c - c_ref| + T |v - v_ref|` in metres (`T` the reference's
//! final time): the centroid error plus the distance the velocity error would carry over the
//! run. Both parts are also reported.
//!
//! `--reference analytical` exists for hydrostatic scenes only (one phase, gravity along the last
//! axis, static walls, fluid at rest at t = 0): `error` is the rms over the fluid particles of
//! `|p - ρ g (H - y)| / (ρ g H)` in the last frame, H the top particle row + l/2 (as E3 of
//! `mphflow validate`).

use crate::commands::bench::Strategy;
use crate::commands::child::{
    final_phase_observables, read_diagnostics, run_child, run_parallel, safe_name, threads_per_run,
    ChildOutcome, PhaseObservables, RunDiagnostics,
};
use crate::diagnostics::Hydrostatic;
use crate::scene::Scene;
use anyhow::{Context, Result};
use std::ffi::OsString;
use std::fmt::Write as _;
use std::path::PathBuf;

mod analysis;
mod grid;
mod report;

pub use analysis::*;
pub use grid::*;
pub use report::*;

/// What to compare each run's observable with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reference {
    /// The run with the smallest spacing, dt and rtol.
    Finest,
    /// The hydrostatic pressure `ρ g (H − y)` (hydrostatic scenes only, [`Hydrostatic::of_scene`]).
    Analytical,
}

/// How to run a sweep.
#[derive(Debug, Clone)]
pub struct SweepOptions {
    pub scene: PathBuf,
    pub grid: Grid,
    /// `--set` overrides for every run (after the grid's `end_time`, before the varied keys).
    pub set: Vec<String>,
    /// Runs at a time.
    pub jobs: usize,
    /// Timing mode: one run at a time (set `jobs` to 1).
    pub timing: bool,
    pub out: PathBuf,
    /// Rerun into an existing `out` (passed to every run as `--force`).
    pub force: bool,
    pub reference: Reference,
    /// PETSc options for every PETSc run (after the strategy's).
    pub petsc_options: Vec<String>,
    pub progress: bool,
}

/// One point of the grid, resolved before anything runs.
#[derive(Debug, Clone)]
pub struct Point {
    pub index: usize,
    /// `(key, value)` per axis.
    pub params: Vec<(String, String)>,
    /// Strategy label ("scene" when no strategy axis: the scene's own backend).
    pub strategy: String,
    pub label: String,
    pub run_dir: PathBuf,
    /// `mphflow run` arguments after the scene.
    pub args: Vec<OsString>,
    pub spacing: f64,
    pub dt: f64,
    pub rtol: f64,
    pub fluid_particles: usize,
    /// Why the point cannot run (its scene does not load).
    pub invalid: Option<String>,
}

/// Errors of a run's observable against the reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Errors {
    /// `|c - c_ref|` (m).
    pub centroid: f64,
    /// `|v - v_ref|` (m/s).
    pub velocity: f64,
    /// `centroid + T velocity` (m).
    pub combined: f64,
}

/// A finished point.
#[derive(Debug, Clone)]
pub struct SweepRun {
    pub point: Point,
    pub outcome: Option<ChildOutcome>,
    pub diagnostics: Option<RunDiagnostics>,
    pub observables: Option<PhaseObservables>,
    pub errors: Option<Errors>,
    pub pareto: bool,
}

impl SweepRun {
    pub fn ok(&self) -> bool {
        self.outcome.as_ref().is_some_and(|o| o.ok) && self.observables.is_some()
    }

    /// Why it failed, if it did.
    pub fn reason(&self) -> Option<String> {
        if let Some(e) = &self.point.invalid {
            return Some(e.clone());
        }
        match &self.outcome {
            Some(o) if !o.ok => o.reason.clone(),
            None => Some("not run".into()),
            Some(_) if self.observables.is_none() => Some("no observable in the last frame".into()),
            _ => None,
        }
    }

    pub fn wall_seconds(&self) -> f64 {
        self.outcome
            .as_ref()
            .map_or(f64::NAN, |o| o.wall.as_secs_f64())
    }

    /// Stepping seconds per step (the stage columns of diagnostics.csv).
    pub fn seconds_per_step(&self) -> f64 {
        match &self.diagnostics {
            Some(d) if d.steps > 0 => d.step_seconds() / d.steps as f64,
            _ => f64::NAN,
        }
    }
}

/// A finished sweep.
#[derive(Debug, Clone)]
pub struct SweepReport {
    pub scene: PathBuf,
    pub axes: Vec<String>,
    pub runs: Vec<SweepRun>,
    /// Index of the reference run (`None` for an analytical reference).
    pub reference: Option<usize>,
    /// What the errors are measured against.
    pub mode: Reference,
    /// Name of the phase whose observable is compared.
    pub phase: String,
    pub jobs: usize,
}

impl SweepReport {
    pub fn failed(&self) -> usize {
        self.runs.iter().filter(|r| !r.ok()).count()
    }
}

/// The lightest phase of a scene: (type id, name).
fn lightest_phase(scene: &Scene) -> Result<(usize, String)> {
    scene
        .phases
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.density.total_cmp(&b.1.density))
        .map(|(i, p)| (i, p.name.clone()))
        .context("the scene has no [[phase]]")
}

fn fluid_count(scene: &Scene) -> usize {
    match scene.dim {
        2 => crate::scene::fill::fill::<2>(scene).n_fluid,
        3 => crate::scene::fill::fill::<3>(scene).n_fluid,
        _ => 0,
    }
}

/// Resolves every grid point: its overrides, run folder, scene figures and child arguments.
pub fn resolve_points(opts: &SweepOptions) -> Result<Vec<Point>> {
    anyhow::ensure!(!opts.grid.is_empty(), "the sweep grid is empty");
    let mut base: Vec<String> = vec![];
    if let Some(t) = opts.grid.end_time {
        base.push(format!("end_time={t}"));
    }
    base.extend(opts.set.iter().cloned());
    let mut needed = vec!["velocity", "type"];
    if opts.reference == Reference::Analytical {
        let scene = Scene::load(&opts.scene, &base)?;
        Hydrostatic::of_scene(&scene).with_context(|| {
            format!(
                "--reference analytical is not supported for {}; use --reference finest",
                opts.scene.display()
            )
        })?;
        needed.push("pressure");
    }
    let mut points = vec![];
    for (index, params) in opts.grid.points().into_iter().enumerate() {
        let mut sets = base.clone();
        let mut strat: Option<Strategy> = None;
        for (k, v) in &params {
            if k == STRATEGY_KEY {
                strat = Some(strategy(v)?);
            } else {
                sets.push(format!("{k}={v}"));
            }
        }
        let mut petsc: Vec<String> = vec![];
        let strategy_label = match &strat {
            Some(s) => {
                anyhow::ensure!(
                    s.is_native() || cfg!(feature = "petsc"),
                    "strategy `{}` needs PETSc; this build (without the `petsc` feature) has only `native`",
                    s.name
                );
                let backend = if s.is_native() {
                    crate::solver::Backend::Native
                } else {
                    crate::solver::Backend::Petsc
                };
                sets.push(crate::solver::config::backend_override(backend.name()));
                let (settings, options) = s.parts();
                sets.extend(settings.iter().map(|kv| format!("solver.{kv}")));
                petsc.extend(options);
                s.name.clone()
            }
            None => "scene".into(),
        };
        let label = format!(
            "{index:03}_{}",
            safe_name(
                &params
                    .iter()
                    .map(|(k, v)| format!("{k}-{v}"))
                    .collect::<Vec<_>>()
                    .join("_")
            )
        );
        let run_dir = opts.out.join("runs").join(&label);
        let mut point = Point {
            index,
            params: params.clone(),
            strategy: strategy_label,
            label,
            run_dir: run_dir.clone(),
            args: vec![],
            spacing: f64::NAN,
            dt: f64::NAN,
            rtol: f64::NAN,
            fluid_particles: 0,
            invalid: None,
        };
        match Scene::load(&opts.scene, &sets) {
            Err(e) => point.invalid = Some(crate::commands::child::condense(&e.to_string())),
            Ok(scene) => {
                if strat.is_none() && scene.solver.backend == crate::solver::Backend::Petsc {
                    point.strategy = "scene (petsc)".into();
                } else if strat.is_none() {
                    point.strategy = format!("scene ({})", scene.solver.backend);
                }
                // The observables need these fields in the frames.
                let mut fields = scene.output.fields.clone();
                for f in &needed {
                    if !fields.iter().any(|x| x == f) {
                        fields.push(f.to_string());
                    }
                }
                if fields != scene.output.fields {
                    let list: Vec<String> = fields.iter().map(|f| format!("\"{f}\"")).collect();
                    sets.push(format!("output.fields=[{}]", list.join(",")));
                }
                point.spacing = scene.spacing;
                point.dt = scene.dt;
                point.rtol = scene.solver.rtol;
                point.fluid_particles = fluid_count(&scene);
            }
        }
        let mut args: Vec<OsString> = vec![
            "run".into(),
            opts.scene.clone().into(),
            "--out".into(),
            run_dir.into(),
        ];
        if opts.force {
            args.push("--force".into());
        }
        for s in &sets {
            args.push("--set".into());
            args.push(s.into());
        }
        petsc.extend(opts.petsc_options.iter().cloned());
        if !petsc.is_empty() {
            args.push("--".into());
            args.extend(petsc.into_iter().map(OsString::from));
        }
        point.args = args;
        points.push(point);
    }
    if let Some(e) = points
        .iter()
        .map(|p| p.invalid.as_ref())
        .collect::<Option<Vec<_>>>()
    {
        // Every point fails to load: most likely a typo in a key, so say it now.
        anyhow::bail!("no sweep point loads: {}", e[0]);
    }
    Ok(points)
}

/// Runs every point (`done` sees each as it finishes), picks the reference, computes errors and
/// the Pareto front.
pub fn run_sweep(opts: &SweepOptions, mut done: impl FnMut(&SweepRun)) -> Result<SweepReport> {
    let points = resolve_points(opts)?;
    let base = Scene::load(&opts.scene, &opts.set)?;
    let (type_id, phase) = lightest_phase(&base)?;
    let dim = base.dim;
    crate::output::run_folder::check_batch_folder(&opts.out, "sweep", opts.force)?;
    std::fs::create_dir_all(opts.out.join("runs"))
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    let exe = std::env::current_exe().context("cannot locate the mphflow executable")?;
    let jobs = if opts.timing { 1 } else { opts.jobs.max(1) };
    let threads = threads_per_run(
        crate::commands::batch::default_jobs(),
        jobs.min(points.len()),
    );
    let work = |_: usize, p: &Point| -> SweepRun {
        let mut run = SweepRun {
            point: p.clone(),
            outcome: None,
            diagnostics: None,
            observables: None,
            errors: None,
            pareto: false,
        };
        if p.invalid.is_some() {
            return run;
        }
        let log = opts.out.join("runs").join(format!("{}.log", p.label));
        run.outcome =
            Some(
                run_child(&exe, &p.args, &log, threads).unwrap_or_else(|e| ChildOutcome {
                    ok: false,
                    wall: Default::default(),
                    peak_rss_kib: None,
                    reason: Some(format!("{e:#}")),
                }),
            );
        run.diagnostics = read_diagnostics(&p.run_dir).ok();
        if run.outcome.as_ref().is_some_and(|o| o.ok) {
            match final_phase_observables(&p.run_dir, type_id, dim) {
                Ok(o) => run.observables = Some(o),
                Err(e) => {
                    if let Some(o) = run.outcome.as_mut() {
                        o.ok = false;
                        o.reason = Some(format!("{e:#}"));
                    }
                }
            }
        }
        run
    };
    let mut runs = run_parallel(&points, jobs, work, |_, r| done(r));
    let reference = match opts.reference {
        Reference::Finest => finest(&runs),
        Reference::Analytical => {
            let Hydrostatic { rho, g } = Hydrostatic::of_scene(&base)?;
            for run in runs.iter_mut().filter(|r| r.ok()) {
                match hydrostatic_error(&run.point.run_dir, rho, g, dim, run.point.spacing) {
                    Ok(e) => {
                        run.errors = Some(Errors {
                            centroid: f64::NAN,
                            velocity: f64::NAN,
                            combined: e,
                        })
                    }
                    Err(e) => {
                        run.observables = None;
                        if let Some(o) = run.outcome.as_mut() {
                            o.ok = false;
                            o.reason = Some(format!("{e:#}"));
                        }
                    }
                }
            }
            None
        }
    };
    if let Some(r) = reference {
        let obs = runs[r]
            .observables
            .clone()
            .expect("the reference completed");
        let t = runs[r].diagnostics.as_ref().map_or(0.0, |d| d.time);
        for run in &mut runs {
            if let Some(o) = &run.observables {
                let centroid = distance(&o.centroid, &obs.centroid);
                let velocity = distance(&o.mean_velocity, &obs.mean_velocity);
                run.errors = Some(Errors {
                    centroid,
                    velocity,
                    combined: centroid + t * velocity,
                });
            }
        }
    }
    let front = pareto_front(
        &runs
            .iter()
            .map(|r| (r.wall_seconds(), r.errors.map_or(f64::NAN, |e| e.combined)))
            .collect::<Vec<_>>(),
    );
    for i in front {
        runs[i].pareto = true;
    }
    Ok(SweepReport {
        scene: opts.scene.clone(),
        axes: opts.grid.axes.iter().map(|a| a.key.clone()).collect(),
        runs,
        reference,
        mode: opts.reference,
        phase,
        jobs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vary_splits_at_top_level_commas() {
        let a = parse_vary("gravity=[0.0,-1.0],[0.0,-9.8]").unwrap();
        assert_eq!(a.values, vec!["[0.0,-1.0]", "[0.0,-9.8]"]);
        let a = parse_vary("dt = 2e-4, 1e-4").unwrap();
        assert_eq!((a.key.as_str(), a.values.len()), ("dt", 2));
        assert!(parse_vary("dt").is_err());
        assert!(parse_vary("dt=1e-4,").is_err());
    }

    #[test]
    fn grid_file_and_product() {
        let g = parse_grid(
            "end_time = 0.01\n[vary]\nspacing = [0.04, 0.02]\nsolver.rtol = [1e-6]\nstrategy = [\"native\", \"cg+jacobi\"]\n",
        )
        .unwrap();
        assert_eq!(g.end_time, Some(0.01));
        assert_eq!(g.len(), 4);
        let keys: Vec<&str> = g.axes.iter().map(|a| a.key.as_str()).collect();
        assert!(keys.contains(&"solver.rtol") && keys.contains(&"strategy"));
        let s = g.axes.iter().find(|a| a.key == "strategy").unwrap();
        assert_eq!(s.values, vec!["native", "cg+jacobi"]);
        assert_eq!(g.points().len(), 4);
        assert!(parse_grid("[vary]\ndt = 1e-4\n").is_err());
        assert!(parse_grid("[vary]\n").is_err());
        assert!(parse_grid("steps = 3\n[vary]\ndt = [1e-4]\n").is_err());
        let mut g = Grid::default();
        g.push(parse_vary("dt=1,2").unwrap()).unwrap();
        assert!(g.push(parse_vary("dt=3").unwrap()).is_err());
    }

    #[test]
    fn strategies_by_name() {
        assert_eq!(strategy("native").unwrap().options, "native");
        assert!(strategy("cg+gamg").unwrap().options.contains("gamg"));
        assert_eq!(
            strategy("gmres+hypre").unwrap().options,
            "formulation=velocity -ksp_type gmres -pc_type hypre"
        );
        assert_eq!(
            strategy("mixed fieldsplit").unwrap().parts().0,
            vec!["formulation=mixed".to_string()]
        );
        assert_eq!(strategy("x=-ksp_type cg").unwrap().name, "x");
        assert!(strategy("bogus").is_err());
    }

    #[test]
    fn pareto_and_fit() {
        let pts = [
            (1.0, 5.0),
            (2.0, 1.0),
            (3.0, 2.0),
            (0.5, 9.0),
            (f64::NAN, 0.0),
        ];
        assert_eq!(pareto_front(&pts), vec![3, 0, 1]);
        let (k, b) = fit_line(&[(0.0, 1.0), (1.0, 3.0), (2.0, 5.0)]).unwrap();
        assert!((k - 2.0).abs() < 1e-12 && (b - 1.0).abs() < 1e-12);
        assert!(fit_line(&[(1.0, 1.0), (1.0, 2.0)]).is_none());
    }
}

/// `--reference` of `sweep`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum ReferenceChoice {
    /// The run with the smallest spacing, dt and solver.rtol.
    Finest,
    /// The hydrostatic pressure rho g (H - y) (one-phase scenes at rest under gravity only).
    Analytical,
}

/// Arguments of `mphflow sweep`.
#[derive(clap::Args, Debug)]
pub struct SweepArgs {
    /// Scene file (TOML).
    scene: PathBuf,
    /// Grid file: `[vary]` with a list of values per key, optional `end_time`.
    #[arg(long, value_name = "FILE", required_unless_present = "vary")]
    grid: Option<PathBuf>,
    /// Vary a key (any --set key, or `strategy`) over comma-separated values (repeatable).
    #[arg(long, value_name = "KEY=V1,V2,...")]
    vary: Vec<String>,
    /// Runs at a time (default: the number of cores).
    #[arg(long, short, value_name = "N")]
    jobs: Option<usize>,
    /// Timing mode: one run at a time, so wall times can be compared.
    #[arg(long)]
    timing: bool,
    /// Output folder.
    #[arg(long, value_name = "DIR", default_value = "runs/sweep")]
    out: PathBuf,
    /// Override a key in every run, e.g. `--set end_time=0.01`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// The system every run solves (sets `solver.formulation`; `mixed` needs PETSc strategies).
    #[arg(long, value_name = "velocity|mixed")]
    formulation: Option<String>,
    /// Rerun into an existing --out folder; each run gets --force and replaces its folder.
    #[arg(long)]
    force: bool,
    /// What errors are measured against.
    #[arg(long, value_enum, default_value = "finest")]
    reference: ReferenceChoice,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

/// Runs the grid, writes the report, fails if any run failed.
pub fn execute(a: SweepArgs, petsc_options: Vec<String>) -> Result<()> {
    use std::io::IsTerminal;
    let mut set = a.set;
    if let Some(f) = &a.formulation {
        set.push(format!("solver.formulation=\"{f}\""));
    }
    let mut grid = match &a.grid {
        Some(path) => load_grid(path)?,
        None => Grid::default(),
    };
    for v in &a.vary {
        grid.push(parse_vary(v)?)?;
    }
    let opts = SweepOptions {
        scene: a.scene,
        grid,
        set,
        jobs: a.jobs.unwrap_or_else(crate::commands::batch::default_jobs),
        timing: a.timing,
        out: a.out,
        force: a.force,
        reference: match a.reference {
            ReferenceChoice::Finest => Reference::Finest,
            ReferenceChoice::Analytical => Reference::Analytical,
        },
        petsc_options,
        progress: !a.quiet && std::io::stderr().is_terminal(),
    };
    let n = opts.grid.len();
    let jobs = if opts.timing { 1 } else { opts.jobs.max(1) };
    eprintln!(
        "mphflow sweep: {} runs of {} ({}), {} at a time, into {}",
        n,
        opts.scene.display(),
        opts.grid
            .axes
            .iter()
            .map(|a| format!("{} = {}", a.key, a.values.join(", ")))
            .collect::<Vec<_>>()
            .join("; "),
        jobs.min(n),
        opts.out.display()
    );
    let bar = super::runs_bar(n, opts.progress);
    let report = run_sweep(&opts, |r| super::bar_line(&bar, progress_line(r)))?;
    bar.finish_and_clear();
    let files = write_report(&opts.out, &report)?;
    for f in &files {
        eprintln!("mphflow sweep: wrote {}", f.display());
    }
    let failed = report.failed();
    anyhow::ensure!(
        failed == 0,
        "{failed} of {} sweep runs failed; see {}",
        report.runs.len(),
        opts.out.join("report.md").display()
    );
    Ok(())
}
