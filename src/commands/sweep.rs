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
use crate::output::plot::{write_charts, Chart, Series, SeriesStyle};
use crate::scene::Scene;
use anyhow::{Context, Result};
use std::ffi::OsString;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The special axis that selects a solver strategy.
pub const STRATEGY_KEY: &str = "strategy";

/// One varied key and its values, as `--set` value text (strategy values are names).
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    pub key: String,
    pub values: Vec<String>,
}

/// The axes of a sweep and an optional end time.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Grid {
    pub axes: Vec<Axis>,
    /// `end_time` for every run (a `--set end_time=...` overrides it).
    pub end_time: Option<f64>,
}

impl Grid {
    /// Number of runs (the product of the axes' lengths).
    pub fn len(&self) -> usize {
        self.axes.iter().map(|a| a.values.len()).product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Adds an axis; a key given twice is an error.
    pub fn push(&mut self, axis: Axis) -> Result<()> {
        anyhow::ensure!(
            !self.axes.iter().any(|a| a.key == axis.key),
            "`{}` is varied twice; give all its values in one --vary {}=v1,v2,...",
            axis.key,
            axis.key
        );
        anyhow::ensure!(
            !axis.values.is_empty(),
            "`{}` is varied over no value",
            axis.key
        );
        self.axes.push(axis);
        Ok(())
    }

    /// Every combination, the last axis varying fastest: `(key, value)` per axis.
    pub fn points(&self) -> Vec<Vec<(String, String)>> {
        let mut out: Vec<Vec<(String, String)>> = vec![vec![]];
        for a in &self.axes {
            out = out
                .into_iter()
                .flat_map(|p| {
                    a.values.iter().map(move |v| {
                        let mut q = p.clone();
                        q.push((a.key.clone(), v.clone()));
                        q
                    })
                })
                .collect();
        }
        out
    }
}

/// Parses `--vary KEY=v1,v2,...` (commas inside `[...]`, `{...}` or quotes do not split).
pub fn parse_vary(spec: &str) -> Result<Axis> {
    let (key, values) = spec.split_once('=').with_context(|| {
        format!("--vary `{spec}`: write KEY=v1,v2,..., e.g. --vary dt=2e-4,1e-4")
    })?;
    let key = key.trim();
    anyhow::ensure!(!key.is_empty(), "--vary `{spec}`: empty key");
    let values: Vec<String> = split_top_level(values)
        .into_iter()
        .map(|v| v.trim().to_string())
        .collect();
    anyhow::ensure!(
        values.iter().all(|v| !v.is_empty()),
        "--vary `{spec}`: an empty value"
    );
    Ok(Axis {
        key: key.into(),
        values,
    })
}

fn split_top_level(s: &str) -> Vec<String> {
    let (mut out, mut cur, mut depth, mut quote) = (vec![], String::new(), 0i32, None);
    for c in s.chars() {
        match (quote, c) {
            (Some(q), c) if c == q => quote = None,
            (Some(_), _) => {}
            (None, '"' | '\'') => quote = Some(c),
            (None, '[' | '{') => depth += 1,
            (None, ']' | '}') => depth -= 1,
            (None, ',') if depth == 0 => {
                out.push(std::mem::take(&mut cur));
                continue;
            }
            _ => {}
        }
        cur.push(c);
    }
    out.push(cur);
    out
}

/// `sweep.toml`: `[vary]` with one array per key (dotted keys address nested scene keys, e.g.
/// `solver.rtol = [1e-6, 1e-8]` or `"phase.gas.density" = [1.0, 10.0]`) and an optional
/// `end_time`.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct GridFile {
    vary: toml::Table,
    end_time: Option<f64>,
}

/// Reads a grid file.
pub fn load_grid(path: &Path) -> Result<Grid> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse_grid(&text).with_context(|| format!("in the sweep grid {}", path.display()))
}

/// Parses grid text (see [`load_grid`]).
pub fn parse_grid(text: &str) -> Result<Grid> {
    let file: GridFile = toml::from_str(text)?;
    let mut grid = Grid {
        axes: vec![],
        end_time: file.end_time,
    };
    flatten(&file.vary, "", &mut grid)?;
    anyhow::ensure!(!grid.axes.is_empty(), "[vary] holds no key");
    Ok(grid)
}

fn flatten(table: &toml::Table, prefix: &str, grid: &mut Grid) -> Result<()> {
    for (k, v) in table {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(t) => flatten(t, &key, grid)?,
            toml::Value::Array(items) => {
                let values = items
                    .iter()
                    .map(|item| match item {
                        toml::Value::String(s) if key == STRATEGY_KEY => s.clone(),
                        other => other.to_string(),
                    })
                    .collect();
                grid.push(Axis { key, values })?;
            }
            other => anyhow::bail!(
                "[vary] {key} = {other}: give a list of values, e.g. {key} = [{other}]"
            ),
        }
    }
    Ok(())
}

/// A `strategy` value: a name of [`Strategy::defaults`] or `NAME=PETSC OPTIONS`.
pub fn strategy(value: &str) -> Result<Strategy> {
    if let Some(s) = Strategy::defaults().into_iter().find(|s| s.name == value) {
        return Ok(s);
    }
    anyhow::ensure!(
        value.contains('='),
        "unknown strategy `{value}`: use one of {} or NAME=PETSC OPTIONS",
        Strategy::defaults()
            .iter()
            .map(|s| s.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Strategy::parse(value)
}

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

/// The rms of `|p − ρ g (H − y)| / (ρ g H)` over the fluid (type 0) in a run's last frame.
pub fn hydrostatic_error(
    run_dir: &Path,
    rho: f64,
    g: f64,
    dim: usize,
    spacing: f64,
) -> Result<f64> {
    let frame = crate::commands::child::last_frame(run_dir)?;
    let data =
        crate::output::read_vtu(&frame).with_context(|| format!("reading {}", frame.display()))?;
    let get = |name: &str| {
        data.field(name)
            .with_context(|| format!("{} has no `{name}` field", frame.display()))
    };
    let (types, pressure) = match (&get("type")?.values, &get("pressure")?.values) {
        (crate::output::FieldData::I32(t), crate::output::FieldData::F64(p)) => (t, p),
        _ => anyhow::bail!("{}: unexpected type or pressure arrays", frame.display()),
    };
    let fluid: Vec<usize> = (0..data.points.len()).filter(|&i| types[i] == 0).collect();
    anyhow::ensure!(
        !fluid.is_empty(),
        "{} has no fluid particle",
        frame.display()
    );
    let y = |i: usize| data.points[i][dim - 1];
    let heights: Vec<f64> = fluid.iter().map(|&i| y(i)).collect();
    let pressure: Vec<f64> = fluid.iter().map(|&i| pressure[i]).collect();
    let (_, errors) = Hydrostatic { rho, g }.relative_errors(&heights, &pressure, spacing);
    Ok((errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt())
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

fn distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

/// The completed run with the smallest (spacing, dt, rtol), first in grid order on ties.
pub fn finest(runs: &[SweepRun]) -> Option<usize> {
    runs.iter()
        .enumerate()
        .filter(|(_, r)| r.ok())
        .min_by(|(i, a), (j, b)| {
            let key = |r: &SweepRun| (r.point.spacing, r.point.dt, r.point.rtol);
            let (x, y) = (key(a), key(b));
            x.0.total_cmp(&y.0)
                .then(x.1.total_cmp(&y.1))
                .then(x.2.total_cmp(&y.2))
                .then(i.cmp(j))
        })
        .map(|(i, _)| i)
}

/// Indices of the points `(cost, error)` that no other point dominates (both finite; lower is
/// better in both), sorted by cost.
pub fn pareto_front(points: &[(f64, f64)]) -> Vec<usize> {
    let finite = |p: &(f64, f64)| p.0.is_finite() && p.1.is_finite();
    let mut front: Vec<usize> = (0..points.len())
        .filter(|&i| finite(&points[i]))
        .filter(|&i| {
            let (c, e) = points[i];
            !points
                .iter()
                .any(|q| finite(q) && q.0 <= c && q.1 <= e && (q.0 < c || q.1 < e))
        })
        .collect();
    front.sort_by(|&a, &b| points[a].0.total_cmp(&points[b].0));
    front
}

/// Least-squares slope and intercept of `y` on `x`; `None` with fewer than two distinct `x`.
pub fn fit_line(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    let n = points.len() as f64;
    if n < 2.0 {
        return None;
    }
    let mx = points.iter().map(|p| p.0).sum::<f64>() / n;
    let my = points.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    if sxx <= 1e-24 {
        return None;
    }
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let slope = sxy / sxx;
    Some((slope, my - slope * mx))
}

/// The progress line of a finished run.
pub fn progress_line(r: &SweepRun) -> String {
    match r.reason() {
        Some(e) => format!("{:<40} FAILED  {e}", r.point.label),
        None => format!(
            "{:<40} ok      {} particles, {:.1} s, {:.4} s/step, {:.1} its/step",
            r.point.label,
            r.point.fluid_particles,
            r.wall_seconds(),
            r.seconds_per_step(),
            r.diagnostics
                .as_ref()
                .map_or(f64::NAN, |d| d.iterations_mean)
        ),
    }
}

fn num(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.6e}")
    } else {
        String::new()
    }
}

/// Writes `sweep.csv`, `report.md` and the plots into `dir`; returns the files written.
pub fn write_report(dir: &Path, report: &SweepReport) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let dim = report
        .runs
        .iter()
        .find_map(|r| r.observables.as_ref().map(|o| o.centroid.len()))
        .unwrap_or(0);
    let axes_xyz = ["x", "y", "z"];
    // Stage columns: the union over runs, in first-seen order.
    let mut stages: Vec<String> = vec![];
    for r in &report.runs {
        for (s, _) in r.diagnostics.iter().flat_map(|d| &d.stage_seconds) {
            if !stages.contains(s) {
                stages.push(s.clone());
            }
        }
    }
    // a varied `strategy` is the `strategy` column below, not a second one
    let axes: Vec<&String> = report.axes.iter().filter(|a| *a != STRATEGY_KEY).collect();
    let mut header: Vec<String> = vec!["run".into()];
    header.extend(axes.iter().map(|a| a.to_string()));
    header.extend(
        [
            "strategy",
            "ksp_pc",
            "status",
            "resolved_spacing",
            "resolved_dt",
            "resolved_rtol",
            "fluid_particles",
            "steps",
            "simulated_time",
            "wall_seconds",
            "step_seconds",
            "seconds_per_step",
        ]
        .map(String::from),
    );
    header.extend(stages.iter().map(|s| format!("seconds_{s}")));
    header.extend(
        [
            "iterations_mean",
            "iterations_max",
            "inner_iterations_mean",
            "peak_rss_mib",
        ]
        .map(String::from),
    );
    header.extend((0..dim).map(|k| format!("centroid_{}", axes_xyz[k])));
    header.extend((0..dim).map(|k| format!("mean_velocity_{}", axes_xyz[k])));
    header.extend(
        [
            "centroid_error",
            "velocity_error",
            "error",
            "reference",
            "pareto",
            "run_dir",
            "reason",
        ]
        .map(String::from),
    );
    let mut csv = csv::Writer::from_writer(Vec::new());
    csv.write_record(&header)?;
    for (i, r) in report.runs.iter().enumerate() {
        let d = r.diagnostics.clone().unwrap_or_default();
        let mut row: Vec<String> = vec![r.point.label.clone()];
        for a in &axes {
            row.push(
                r.point
                    .params
                    .iter()
                    .find(|(k, _)| k == *a)
                    .map(|(_, v)| v.clone())
                    .unwrap_or_default(),
            );
        }
        row.push(r.point.strategy.clone());
        row.push(d.method.clone());
        row.push(if r.ok() { "ok" } else { "failed" }.into());
        row.extend([r.point.spacing, r.point.dt, r.point.rtol].map(|v| format!("{v}")));
        row.push(r.point.fluid_particles.to_string());
        row.push(d.steps.to_string());
        row.push(format!("{}", d.time));
        row.push(num(r.wall_seconds()));
        row.push(num(d.step_seconds()));
        row.push(num(r.seconds_per_step()));
        for s in &stages {
            let v = d.stage_seconds.iter().find(|x| &x.0 == s).map(|x| x.1);
            row.push(v.map(num).unwrap_or_default());
        }
        row.push(format!("{:.3}", d.iterations_mean));
        row.push(d.iterations_max.to_string());
        row.push(format!("{:.3}", d.inner_iterations_mean));
        row.push(
            r.outcome
                .as_ref()
                .and_then(|o| o.peak_rss_kib)
                .map(|k| format!("{:.1}", k as f64 / 1024.0))
                .unwrap_or_default(),
        );
        for k in 0..dim {
            row.push(
                r.observables
                    .as_ref()
                    .map_or(String::new(), |o| num(o.centroid[k])),
            );
        }
        for k in 0..dim {
            row.push(
                r.observables
                    .as_ref()
                    .map_or(String::new(), |o| num(o.mean_velocity[k])),
            );
        }
        let e = r.errors;
        row.push(e.map_or(String::new(), |e| num(e.centroid)));
        row.push(e.map_or(String::new(), |e| num(e.velocity)));
        row.push(e.map_or(String::new(), |e| num(e.combined)));
        row.push((report.reference == Some(i)).to_string());
        row.push(r.pareto.to_string());
        row.push(r.point.run_dir.display().to_string());
        row.push(r.reason().unwrap_or_default());
        csv.write_record(&row)?;
    }
    let csv_bytes = csv.into_inner().context("writing sweep.csv")?;
    let mut files = vec![];
    let csv_path = dir.join("sweep.csv");
    crate::output::write_atomic(&csv_path, |f| std::io::Write::write_all(f, &csv_bytes))
        .with_context(|| format!("writing {}", csv_path.display()))?;
    files.push(csv_path);
    let (plots, notes) = write_plots(dir, report);
    files.extend(plots.iter().cloned());
    let md = markdown(report, &plots, &notes)?;
    let md_path = dir.join("report.md");
    crate::output::write_atomic(&md_path, |f| std::io::Write::write_all(f, md.as_bytes()))
        .with_context(|| format!("writing {}", md_path.display()))?;
    files.push(md_path);
    Ok(files)
}

fn params_text(p: &Point) -> String {
    p.params
        .iter()
        .map(|(k, v)| format!("{k}={v}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The unit of `error`.
fn unit(report: &SweepReport) -> &'static str {
    match report.mode {
        Reference::Finest => "m",
        Reference::Analytical => "relative",
    }
}

fn markdown(report: &SweepReport, plots: &[PathBuf], notes: &[String]) -> Result<String> {
    let mut md = String::new();
    let unit = unit(report);
    let n = report.runs.len();
    writeln!(md, "# mphflow sweep: {}\n", report.scene.display())?;
    writeln!(
        md,
        "{n} runs over {} ({} failed), {} at a time{}. Wall time is the whole `mphflow run` \
         process; s/step is the stepping time per step (the stage columns of `diagnostics.csv`).\n",
        report.axes.join(" × "),
        report.failed(),
        report.jobs,
        if report.jobs > 1 {
            " (concurrent runs share the machine: use --timing for timings to compare)"
        } else {
            ""
        }
    )?;
    match report.reference {
        None if report.mode == Reference::Analytical => writeln!(
            md,
            "**Reference:** the analytical hydrostatic pressure p = ρ g (H − y). **error** = the \
             rms over the fluid particles of |p − ρ g (H − y)| / (ρ g H) in each run's last \
             frame, H = the top particle row + l/2 (as E3 of `mphflow validate`); the centroid \
             and velocity errors do not apply.\n"
        )?,
        Some(r) => {
            let p = &report.runs[r].point;
            writeln!(
                md,
                "**Reference:** run `{}` ({}), the completed run with the smallest spacing ({}), \
                 then dt ({}), then solver.rtol ({}). **Observable:** the centroid c and mean \
                 velocity v of the lightest phase of the scene (`{}`) in each run's last frame. \
                 **error** = |c − c_ref| + T·|v − v_ref| (m), T = the reference's final time.\n",
                p.label,
                params_text(p),
                p.spacing,
                p.dt,
                p.rtol,
                report.phase
            )?;
        }
        None => writeln!(
            md,
            "**No run completed**, so there is no reference and no error.\n"
        )?,
    }
    writeln!(
        md,
        "| run | parameters | strategy (KSP+PC used) | status | particles | steps | wall (s) | s/step | its mean / max | peak MiB | centroid err (m) | velocity err (m/s) | error ({unit}) | |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    )?;
    for (i, r) in report.runs.iter().enumerate() {
        let d = r.diagnostics.clone().unwrap_or_default();
        let mark = match (report.reference == Some(i), r.pareto) {
            (true, true) => "reference, Pareto",
            (true, false) => "reference",
            (false, true) => "Pareto",
            _ => "",
        };
        let status = match r.reason() {
            None => "ok".to_string(),
            Some(e) => format!("**failed**: {}", e.replace('|', "/")),
        };
        let e = r.errors;
        let fmt = |v: Option<f64>| {
            v.filter(|v| v.is_finite())
                .map_or(String::new(), |v| format!("{v:.3e}"))
        };
        writeln!(
            md,
            "| {} | {} | {} ({}) | {status} | {} | {} | {:.2} | {:.4} | {:.1} / {} | {} | {} | {} | {} | {mark} |",
            r.point.index,
            params_text(&r.point),
            r.point.strategy,
            d.method,
            r.point.fluid_particles,
            d.steps,
            r.wall_seconds(),
            r.seconds_per_step(),
            d.iterations_mean,
            d.iterations_max,
            r.outcome
                .as_ref()
                .and_then(|o| o.peak_rss_kib)
                .map_or(String::new(), |k| format!("{:.0}", k as f64 / 1024.0)),
            fmt(e.map(|e| e.centroid)),
            fmt(e.map(|e| e.velocity)),
            fmt(e.map(|e| e.combined)),
        )?;
    }
    let front: Vec<&SweepRun> = {
        let mut f: Vec<&SweepRun> = report.runs.iter().filter(|r| r.pareto).collect();
        f.sort_by(|a, b| a.wall_seconds().total_cmp(&b.wall_seconds()));
        f
    };
    writeln!(
        md,
        "\n## Pareto-optimal runs (wall time against error)\n\nNo other run is both faster and \
         at least as accurate as these, fastest first:\n"
    )?;
    if front.is_empty() {
        writeln!(md, "none (no completed run has an error)")?;
    }
    for r in front {
        writeln!(
            md,
            "* run {} ({}, {}): {:.2} s, error {:.3e} {unit}",
            r.point.index,
            params_text(&r.point),
            r.point.strategy,
            r.wall_seconds(),
            r.errors.map_or(f64::NAN, |e| e.combined)
        )?;
    }
    writeln!(md, "\n## Plots\n")?;
    for p in plots {
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned());
        let name = name.unwrap_or_default();
        writeln!(md, "![{name}]({name})\n")?;
    }
    for n in notes {
        writeln!(md, "* {n}")?;
    }
    Ok(md)
}

/// Completed runs grouped by strategy, in first-seen order.
fn by_strategy(report: &SweepReport) -> Vec<(String, Vec<&SweepRun>)> {
    let mut groups: Vec<(String, Vec<&SweepRun>)> = vec![];
    for r in report.runs.iter().filter(|r| r.ok()) {
        match groups.iter_mut().find(|g| g.0 == r.point.strategy) {
            Some(g) => g.1.push(r),
            None => groups.push((r.point.strategy.clone(), vec![r])),
        }
    }
    groups
}

/// The three plots; a plot without data is skipped with a note instead.
fn write_plots(dir: &Path, report: &SweepReport) -> (Vec<PathBuf>, Vec<String>) {
    let mut written = vec![];
    let mut notes = vec![];
    let mut emit = |name: &str, chart: Option<Chart>| {
        let path = dir.join(name);
        match chart.map(|c| write_charts(&path, &[c])) {
            Some(Ok(())) => written.push(path),
            Some(Err(e)) => notes.push(format!("{name} not written: {e}")),
            None => notes.push(format!("{name} not written: no completed run to plot")),
        }
    };
    emit("error_vs_wall_time.png", error_chart(report));
    let groups = by_strategy(report);
    let iterations: Vec<Series> = groups
        .iter()
        .map(|(s, runs)| Series {
            name: s.clone(),
            points: runs
                .iter()
                .filter_map(|r| {
                    let d = r.diagnostics.as_ref()?;
                    Some((r.point.fluid_particles as f64, d.iterations_mean))
                })
                .collect(),
            style: SeriesStyle::Markers,
        })
        .collect();
    emit(
        "iterations_vs_particles.png",
        (!groups.is_empty()).then(|| Chart {
            title: "Solver iterations per step against particle count".into(),
            x_label: "fluid particles".into(),
            y_label: "mean iterations per step".into(),
            series: iterations,
        }),
    );
    let mut series = vec![];
    for (s, runs) in &groups {
        let pts: Vec<(f64, f64)> = runs
            .iter()
            .map(|r| (r.point.fluid_particles as f64, r.seconds_per_step()))
            .filter(|p| p.0 > 0.0 && p.1 > 0.0)
            .map(|p| (p.0.log10(), p.1.log10()))
            .collect();
        let fit = fit_line(&pts);
        let name = match fit {
            Some((k, _)) => format!("{s}: t/step ∝ N^{k:.2}"),
            None => format!("{s} (one particle count: no fit)"),
        };
        if let Some((k, b)) = fit {
            let lo = pts.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
            let hi = pts.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
            series.push(Series {
                name: format!("{s} fit"),
                points: vec![(lo, k * lo + b), (hi, k * hi + b)],
                style: SeriesStyle::Dashed,
            });
        }
        series.push(Series {
            name,
            points: pts,
            style: SeriesStyle::Markers,
        });
    }
    emit(
        "time_per_step_vs_particles.png",
        (!groups.is_empty()).then(|| Chart {
            title: "Time per step against particle count (log-log, fitted exponent)".into(),
            x_label: "log10 fluid particles".into(),
            y_label: "log10 s/step".into(),
            series,
        }),
    );
    (written, notes)
}

fn error_chart(report: &SweepReport) -> Option<Chart> {
    let pts: Vec<(f64, f64, bool)> = report
        .runs
        .iter()
        .filter_map(|r| Some((r.wall_seconds(), r.errors?.combined, r.pareto)))
        .filter(|p| p.0 > 0.0 && p.1.is_finite() && p.1 >= 0.0)
        .collect();
    if pts.is_empty() {
        return None;
    }
    // Log scale: errors of 0 (the reference) are drawn at a tenth of the smallest positive one.
    let min_pos = pts
        .iter()
        .map(|p| p.1)
        .filter(|e| *e > 0.0)
        .fold(f64::INFINITY, f64::min);
    let floor = if min_pos.is_finite() {
        min_pos / 10.0
    } else {
        1.0
    };
    let map = |p: &(f64, f64, bool)| (p.0.log10(), p.1.max(floor).log10());
    let all: Vec<(f64, f64)> = pts.iter().map(map).collect();
    let mut front: Vec<(f64, f64)> = pts.iter().filter(|p| p.2).map(map).collect();
    front.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut series = vec![Series {
        name: "runs".into(),
        points: all,
        style: SeriesStyle::Markers,
    }];
    if front.len() >= 2 {
        series.push(Series {
            name: "Pareto front".into(),
            points: front.clone(),
            style: SeriesStyle::Line,
        });
    }
    series.push(Series {
        name: "Pareto-optimal".into(),
        points: front,
        style: SeriesStyle::Markers,
    });
    let title = if pts.iter().any(|p| p.1 == 0.0) {
        format!("Error against wall time (log-log; error 0 drawn at {floor:.1e})")
    } else {
        "Error against wall time (log-log)".into()
    };
    Some(Chart {
        title,
        x_label: "log10 wall time [s]".into(),
        y_label: format!("log10 error [{}]", unit(report)),
        series,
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
