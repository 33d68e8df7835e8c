//! The run loop behind `mphflow run`: steps a scene to its end time and writes the run folder.
//!
//! The folder gets one VTU frame per output time, a PVD collection indexing them, the per-step
//! `diagnostics.csv`, the resolved scene (`scene.resolved.toml`, every default filled in), the
//! timing tree (`timings.txt`, also printed) and an energy plot (`energy.svg`). Every file is
//! written so that a run that stops early (error or kill) leaves the earlier output readable.

use crate::diagnostics::{DiagnosticsWriter, StepRecord};
use crate::output::{plot_series, PointField, PvdWriter, Timings, VtuWriter};
use crate::scene::Scene;
use crate::simulation::{Simulation, SimulationOptions, StepError};
use crate::solver::LinearSolver;
use crate::Vector;
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// How to run a scene.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Run folder (created if missing).
    pub out: PathBuf,
    /// Show a progress bar (when stderr is a terminal).
    pub progress: bool,
    /// Print the timing tree and the summary at the end.
    pub verbose: bool,
    /// Steps whose velocity system is handed to `dump` before the solve's result is used.
    pub dump_steps: Vec<usize>,
    /// Write into an existing folder even if it is not an mphflow run folder.
    pub force: bool,
}

/// Files whose presence marks a folder as an mphflow run folder.
const RUN_FOLDER_MARKERS: [&str; 3] = ["scene.resolved.toml", "diagnostics.csv", "frames.pvd"];

/// Refuses an existing, non-empty `out` that holds none of [`RUN_FOLDER_MARKERS`] (so a typo in
/// `--out` cannot scatter frames over a folder of other files), unless `force`.
pub fn check_run_folder(out: &Path, force: bool) -> Result<()> {
    if force || !out.exists() {
        return Ok(());
    }
    anyhow::ensure!(
        out.is_dir(),
        "--out {} exists and is not a folder; choose another --out",
        out.display()
    );
    let empty = std::fs::read_dir(out)
        .with_context(|| format!("cannot read the run folder {}", out.display()))?
        .next()
        .is_none();
    let is_run = RUN_FOLDER_MARKERS.iter().any(|m| out.join(m).exists());
    anyhow::ensure!(
        empty || is_run,
        "--out {} exists and is not an mphflow run folder (none of {}); choose another --out, or pass --force to write into it",
        out.display(),
        RUN_FOLDER_MARKERS.join(", ")
    );
    Ok(())
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct RunSummary {
    /// Steps taken.
    pub steps: usize,
    /// Simulated time reached (s).
    pub time: f64,
    /// Wall time of the stepping loop.
    pub wall: Duration,
    /// Mean solver iterations per step.
    pub mean_iterations: f64,
    /// Frames written.
    pub frames: usize,
    /// The timing tree.
    pub timings: Timings,
}

/// A system dumper, called with (system, step, run folder); the PETSc backend provides one.
pub type SystemDump<'a> =
    &'a mut dyn FnMut(&crate::system::VelocitySystem, usize, &Path) -> Result<()>;

/// Runs a validated scene with a solver; dispatches on the scene's dimension.
pub fn run(
    scene: Scene,
    solver: Box<dyn LinearSolver>,
    opts: &RunOptions,
    dump: Option<SystemDump>,
) -> Result<RunSummary> {
    match scene.dim {
        2 => run_dim::<2>(scene, solver, opts, dump),
        3 => run_dim::<3>(scene, solver, opts, dump),
        d => anyhow::bail!("dim = {d} is not supported (2 or 3)"),
    }
}

/// Number of steps to reach `end_time` (the reference's `t < T_end + 1e-5 dt` loop).
pub fn step_count(scene: &Scene) -> usize {
    ((scene.end_time / scene.dt) + 1e-5).floor() as usize
}

struct FrameWriter {
    vtu: VtuWriter,
    pvd: PvdWriter,
    dir: PathBuf,
    stem: String,
    frames: usize,
}

impl FrameWriter {
    fn write<const D: usize>(&mut self, sim: &Simulation<D>) -> Result<()> {
        let p = &sim.particles;
        let n = p.len();
        let points: Vec<[f64; 3]> =
            p.x.iter()
                .map(|x| [x[0], x[1], if D == 3 { x[2] } else { 0.0 }])
                .collect();
        let fields = &sim.scene.output.fields;
        let want = |f: &str| fields.iter().any(|x| x == f);
        let velocity: Vec<f64> =
            p.u.iter()
                .flat_map(|u| [u[0], u[1], if D == 3 { u[2] } else { 0.0 }])
                .collect();
        let speed: Vec<f64> = p.u.iter().map(Vector::<D>::norm).collect();
        let pressure = if want("pressure") {
            sim.pressure()
        } else {
            vec![]
        };
        let types: Vec<i32> = p.type_id.iter().map(|t| *t as i32).collect();
        let wall: Vec<i32> = (0..n).map(|i| p.is_wall(i) as i32).collect();
        let mut out = vec![];
        if want("velocity") {
            out.push(PointField::f64("velocity", 3, &velocity));
        }
        if want("speed") {
            out.push(PointField::f64("speed", 1, &speed));
        }
        if want("pressure") {
            out.push(PointField::f64("pressure", 1, &pressure));
        }
        if want("strain") {
            out.push(PointField::f64("volumetric_strain", 1, &sim.strain));
        }
        if want("number_density") && sim.n_a.len() == n {
            out.push(PointField::f64("number_density", 1, &sim.n_a));
        }
        if want("type") {
            out.push(PointField::i32("type", 1, &types));
        }
        if want("wall") {
            out.push(PointField::i32("wall", 1, &wall));
        }
        let name = format!("{}_{:06}.vtu", self.stem, sim.step);
        let path = self.dir.join(&name);
        self.vtu
            .write(&path, &points, &out)
            .with_context(|| format!("writing frame {}", path.display()))?;
        self.pvd
            .add(sim.time, &name)
            .with_context(|| format!("updating {}", self.pvd.path().display()))?;
        self.frames += 1;
        Ok(())
    }
}

fn run_dim<const D: usize>(
    scene: Scene,
    solver: Box<dyn LinearSolver>,
    opts: &RunOptions,
    mut dump: Option<SystemDump>,
) -> Result<RunSummary> {
    let out = &opts.out;
    check_run_folder(out, opts.force)?;
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create the run folder {}", out.display()))?;
    std::fs::write(out.join("scene.resolved.toml"), scene.to_toml())
        .context("writing scene.resolved.toml")?;
    let mut timings = Timings::new();
    let t_setup = Instant::now();
    let n_steps = step_count(&scene);
    let mut sim = Simulation::<D>::new(scene, solver, SimulationOptions::default());
    timings.add("run/setup", t_setup.elapsed());
    if opts.verbose {
        eprintln!(
            "mphflow: {}D, {} fluid + {} wall particles, {} steps of dt = {} s, solver {}",
            D,
            sim.particles.n_fluid,
            sim.particles.n_wall(),
            n_steps,
            sim.scene.dt,
            sim.solver_name()
        );
        eprintln!(
            "mphflow: active effects: {}",
            sim.effects.names().join(", ")
        );
    }
    let stem = "frame".to_string();
    let mut frames = FrameWriter {
        vtu: VtuWriter::new(),
        pvd: PvdWriter::new(out.join("frames.pvd")).context("creating frames.pvd")?,
        dir: out.clone(),
        stem,
        frames: 0,
    };
    let t_out = Instant::now();
    frames.write(&sim)?;
    timings.add("run/output", t_out.elapsed());
    let mut diag = DiagnosticsWriter::create(&out.join("diagnostics.csv"))
        .context("creating diagnostics.csv")?;
    let interval = sim.scene.output.interval;
    let dt = sim.scene.dt;
    let mut next_output = interval;
    let bar = if opts.progress {
        let b = indicatif::ProgressBar::new(n_steps as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {msg}  ETA {eta}")
                .expect("valid template"),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut history: Vec<(f64, f64, f64, f64)> = Vec::with_capacity(n_steps);
    let mut total_iterations = 0usize;
    let mut snapshot: (Vec<Vector<D>>, Vec<Vector<D>>, Vec<Vector<D>>) = (vec![], vec![], vec![]);
    let t_loop = Instant::now();
    let mut last_bar = Instant::now();
    for _ in 0..n_steps {
        let t_step = Instant::now();
        snapshot.0.clone_from(&sim.particles.x);
        snapshot.1.clone_from(&sim.particles.u);
        snapshot.2.clone_from(&sim.particles.x_unwrapped);
        let record: Result<StepRecord, StepError> = sim.step();
        let record = match record {
            Ok(r) => r,
            Err(e) => {
                bar.abandon();
                // Write the last good state as a frame, then fail with the step's error.
                sim.particles.x = std::mem::take(&mut snapshot.0);
                sim.particles.u = std::mem::take(&mut snapshot.1);
                sim.particles.x_unwrapped = std::mem::take(&mut snapshot.2);
                sim.step = sim.step.min(e_step(&e).saturating_sub(1));
                sim.time = sim.step as f64 * dt;
                if frames.pvd.entries().last().map(|e| e.0) != Some(sim.time) {
                    sim.refresh_neighbors_and_densities();
                    let _ = frames.write(&sim);
                }
                let _ = timings.write(&out.join("timings.txt"));
                return Err(anyhow::Error::new(e).context(format!(
                    "run stopped; the last good state (step {}) is in {}",
                    sim.step,
                    out.display()
                )));
            }
        };
        if opts.dump_steps.contains(&record.step) {
            if let Some(d) = dump.as_mut() {
                d(&sim.system, record.step, out)?;
            }
        }
        let mut parent: Option<(&str, f64)> = None;
        for (name, s) in &record.stage_seconds {
            timings.add(&format!("run/step/{name}"), Duration::from_secs_f64(*s));
            // sub-stages ("assembly/pattern") also count towards their parent stage
            if let Some((p, _)) = name.split_once('/') {
                parent = match parent {
                    Some((q, acc)) if q == p => Some((q, acc + s)),
                    Some((q, acc)) => {
                        timings.add(&format!("run/step/{q}"), Duration::from_secs_f64(acc));
                        Some((p, *s))
                    }
                    None => Some((p, *s)),
                };
            }
        }
        if let Some((q, acc)) = parent {
            timings.add(&format!("run/step/{q}"), Duration::from_secs_f64(acc));
        }
        total_iterations += record.solve.iterations;
        history.push((
            record.time,
            record.kinetic,
            record.elastic + record.surface + record.gravity,
            record.total_h,
        ));
        diag.write(&record).context("writing diagnostics.csv")?;
        timings.add("run/step", t_step.elapsed());
        if interval > 0.0 && sim.time + 1e-5 * dt >= next_output {
            let t_out = Instant::now();
            frames.write(&sim)?;
            timings.add("run/output", t_out.elapsed());
            while next_output <= sim.time + 1e-5 * dt {
                next_output += interval;
            }
        }
        bar.inc(1);
        if last_bar.elapsed() > Duration::from_millis(200) {
            let rate = sim.step as f64 / t_loop.elapsed().as_secs_f64();
            bar.set_message(format!(
                "t = {:.4} s  {:.1} steps/s  {} its  max|u| {:.3} m/s",
                sim.time, rate, record.solve.iterations, record.max_speed
            ));
            last_bar = Instant::now();
        }
    }
    bar.finish_and_clear();
    let wall = t_loop.elapsed();
    if interval <= 0.0 || frames.pvd.entries().last().map(|e| e.0) != Some(sim.time) {
        frames.write(&sim)?;
    }
    timings.add("run", wall + timings.total("run/setup"));
    timings
        .write(&out.join("timings.txt"))
        .context("writing timings.txt")?;
    if history.len() >= 2 {
        let t: Vec<f64> = history.iter().map(|h| h.0).collect();
        let k: Vec<f64> = history.iter().map(|h| h.1).collect();
        let u: Vec<f64> = history.iter().map(|h| h.2 - history[0].2).collect();
        let h: Vec<f64> = history.iter().map(|h| h.3 - history[0].3).collect();
        plot_series(
            &out.join("energy.svg"),
            "Energy budget (potential and H relative to step 1)",
            "time [s]",
            &t,
            &[("kinetic", &k), ("potential - U(1)", &u), ("H - H(1)", &h)],
        )
        .map_err(|e| anyhow::anyhow!("writing energy.svg: {e}"))?;
    }
    let summary = RunSummary {
        steps: sim.step,
        time: sim.time,
        wall,
        mean_iterations: if sim.step > 0 {
            total_iterations as f64 / sim.step as f64
        } else {
            0.0
        },
        frames: frames.frames,
        timings,
    };
    if opts.verbose {
        eprintln!("{}", summary.timings.report());
        eprintln!(
            "mphflow: {} steps to t = {:.6} s in {:.2} s ({:.2} steps/s), {:.1} solver iterations per step, {} frames in {}",
            summary.steps,
            summary.time,
            wall.as_secs_f64(),
            summary.steps as f64 / wall.as_secs_f64().max(1e-12),
            summary.mean_iterations,
            summary.frames,
            out.display()
        );
    }
    Ok(summary)
}

fn e_step(e: &StepError) -> usize {
    match e {
        StepError::LeftDomain { step, .. }
        | StepError::NonFinite { step, .. }
        | StepError::NotConverged { step, .. }
        | StepError::Solver { step, .. } => *step,
    }
}
