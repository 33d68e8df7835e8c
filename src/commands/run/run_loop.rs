//! The run loop behind `mphflow run`: steps a scene to its end time and writes the run folder.
//!
//! The folder gets one VTU frame per output time, a PVD collection indexing them, the per-step
//! `diagnostics.csv`, the resolved scene (`scene.resolved.toml`, every default filled in), the
//! timing tree (`timings.txt`, also printed), an energy plot (`energy.svg`) and checkpoints
//! (`checkpoint_*.mphck`, see [`crate::output::checkpoint`]). Every file is written so that a run that
//! stops early (error or kill) leaves the earlier output readable.
//!
//! A run stops early in three ways, each after writing a checkpoint and a frame:
//! * a stop request ([`RunOptions::stop`], set by SIGINT/SIGTERM in the CLI) after the current
//!   step: [`Interrupted`];
//! * a fault of a step ([`StepError`]): the checkpoint and frame are of the last good step, the
//!   frame marks the particles involved (point field `offending` = 1);
//! * a kill: the newest checkpoint written before it.
//!
//! [`RunOptions::resume`] continues a run folder from a checkpoint: rows of `diagnostics.csv`
//! and `frames.pvd` entries after it are dropped, then the run appends.
//!
//! The run holds its folder ([`crate::output::run_folder`]) from before its first check to its end, and
//! every check (folder, checkpoint, scene, particles, rows) comes before the first write. Nothing
//! is kept per step in memory.

use super::ranks::{agreed, Ranks};
use crate::diagnostics::{DiagnosticsWriter, StepRecord};
use crate::output::checkpoint::{self, Checkpoint};
use crate::output::run_folder::{self, RunFolder};
use crate::output::{PointField, PvdWriter, Timings, VtuWriter};
use crate::parallel::step::{RankShare, RankSolver};
use crate::scene::Scene;
use crate::solver::LinearSolver;
use crate::step::{RankLayout, SimState, Simulation, SimulationOptions, StepError};
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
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
    /// Claim an existing folder: an earlier run there is replaced, other files stay.
    pub force: bool,
    /// Continue `out` from this checkpoint (see [`checkpoint::latest`]).
    pub resume: Option<Checkpoint>,
    /// Stop request: when non-zero after a step, the run writes a checkpoint and the last frame
    /// and returns [`Interrupted`] with this number as the signal.
    pub stop: Option<Arc<AtomicUsize>>,
    /// PETSc command-line options, recorded in checkpoints.
    pub petsc_options: Vec<String>,
    /// The claimed run folder (its lock), if the caller took it before choosing the checkpoint;
    /// otherwise the run claims `out` itself (rank 0 of a distributed run only).
    pub folder: Option<Arc<RunFolder>>,
    /// The MPI ranks of a distributed run (issue 17, [`super::ranks`]); `None` on one process.
    /// Each rank steps its share of the scene; rank 0 owns the folder.
    pub ranks: Option<Ranks>,
}

impl RunOptions {
    /// Options for a fresh run into `out` with no progress output.
    pub fn new(out: impl Into<PathBuf>) -> Self {
        RunOptions {
            out: out.into(),
            progress: false,
            verbose: false,
            dump_steps: vec![],
            force: false,
            resume: None,
            stop: None,
            petsc_options: vec![],
            folder: None,
            ranks: None,
        }
    }
}

/// A run stopped on request (SIGINT/SIGTERM) after a step, with its checkpoint written.
#[derive(Debug, thiserror::Error)]
#[error("interrupted by signal {signal} after step {step} (t = {time} s); checkpoint {} and the last frame are written; continue with `mphflow run --resume {}`", checkpoint.display(), out.display())]
pub struct Interrupted {
    /// The signal number (2 = SIGINT, 15 = SIGTERM).
    pub signal: i32,
    /// Steps taken.
    pub step: usize,
    /// Simulated time reached.
    pub time: f64,
    /// The checkpoint written.
    pub checkpoint: PathBuf,
    /// The run folder.
    pub out: PathBuf,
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

/// A system dumper, called with (velocity system, mixed system in the mixed formulation, step,
/// run folder); the PETSc backend provides one.
pub type SystemDump<'a> = &'a mut dyn FnMut(
    &crate::system::VelocitySystem,
    Option<&crate::system::MixedSystem>,
    usize,
    &Path,
) -> Result<()>;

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

struct FrameWriter {
    vtu: VtuWriter,
    /// The frame collection (rank 0 of a distributed run only).
    pvd: Option<PvdWriter>,
    dir: PathBuf,
    stem: String,
    frames: usize,
    /// The time of the newest frame (every rank keeps it).
    last: Option<f64>,
    ranks: Option<Ranks>,
}

impl FrameWriter {
    /// Writes the current state as a frame and lists it in the PVD (once per time). With
    /// `offending`, the frame also gets the point field `offending` (1 for those particles).
    /// Distributed: every rank writes the piece of its own particles (with point fields `id`,
    /// the global id, and `rank`), then rank 0 the `.pvtu` index; collective and agreed.
    fn write<const D: usize>(
        &mut self,
        sim: &Simulation<D>,
        offending: Option<&[usize]>,
    ) -> Result<PathBuf> {
        let p = &sim.particles;
        let n = p.len();
        // a distributed run writes its own particles only, never its ghosts
        let keep: Vec<usize> = match sim.distribution() {
            Some(d) => (0..n).filter(|&i| !d.ghosts()[i]).collect(),
            None => (0..n).collect(),
        };
        let points: Vec<[f64; 3]> = keep
            .iter()
            .map(|&i| [p.x[i][0], p.x[i][1], if D == 3 { p.x[i][2] } else { 0.0 }])
            .collect();
        let fields = &sim.scene.output.fields;
        let want = |f: &str| fields.iter().any(|x| x == f);
        let velocity: Vec<f64> = keep
            .iter()
            .flat_map(|&i| [p.u[i][0], p.u[i][1], if D == 3 { p.u[i][2] } else { 0.0 }])
            .collect();
        let speed: Vec<f64> = keep.iter().map(|&i| p.u[i].norm()).collect();
        let pick = |all: &[f64]| -> Vec<f64> { keep.iter().map(|&i| all[i]).collect() };
        let pressure = if want("pressure") {
            pick(&sim.pressure())
        } else {
            vec![]
        };
        let strain = if want("strain") {
            pick(&sim.strain)
        } else {
            vec![]
        };
        let n_a = if want("number_density") && sim.n_a.len() == n {
            pick(&sim.n_a)
        } else {
            vec![]
        };
        let types: Vec<i32> = keep.iter().map(|&i| p.type_id[i] as i32).collect();
        let wall: Vec<i32> = keep.iter().map(|&i| p.is_wall(i) as i32).collect();
        let mut marks = vec![0i32; if offending.is_some() { n } else { 0 }];
        for &i in offending.unwrap_or(&[]) {
            if let Some(m) = marks.get_mut(i) {
                *m = 1;
            }
        }
        let marks: Vec<i32> = if offending.is_some() {
            keep.iter().map(|&i| marks[i]).collect()
        } else {
            vec![]
        };
        let (ids, rank): (Vec<i32>, Vec<i32>) = match (sim.distribution(), &self.ranks) {
            (Some(d), Some(r)) => (
                keep.iter().map(|&i| d.global_ids()[i] as i32).collect(),
                vec![r.rank() as i32; keep.len()],
            ),
            _ => (vec![], vec![]),
        };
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
            out.push(PointField::f64("volumetric_strain", 1, &strain));
        }
        if !n_a.is_empty() {
            out.push(PointField::f64("number_density", 1, &n_a));
        }
        if want("type") {
            out.push(PointField::i32("type", 1, &types));
        }
        if want("wall") {
            out.push(PointField::i32("wall", 1, &wall));
        }
        if offending.is_some() {
            out.push(PointField::i32("offending", 1, &marks));
        }
        if !ids.is_empty() {
            out.push(PointField::i32("id", 1, &ids));
            out.push(PointField::i32("rank", 1, &rank));
        }
        let (name, path) = match &self.ranks {
            None => {
                let name = format!("{}_{:06}.vtu", self.stem, sim.step);
                let path = self.dir.join(&name);
                self.vtu
                    .write(&path, &points, &out)
                    .with_context(|| format!("writing frame {}", path.display()))?;
                (name, path)
            }
            Some(r) => {
                let piece = |k: usize| format!("{}_{:06}_r{k}.vtu", self.stem, sim.step);
                let mine = self.dir.join(piece(r.rank()));
                r.agree(
                    self.vtu
                        .write(&mine, &points, &out)
                        .with_context(|| format!("writing frame piece {}", mine.display())),
                )?;
                let name = format!("{}_{:06}.pvtu", self.stem, sim.step);
                let path = self.dir.join(&name);
                let index = if r.is_first() {
                    let pieces: Vec<String> = (0..r.size()).map(piece).collect();
                    crate::output::write_pvtu(&path, &pieces, &out)
                        .with_context(|| format!("writing frame {}", path.display()))
                } else {
                    Ok(())
                };
                r.agree(index)?;
                (name, path)
            }
        };
        if self.last != Some(sim.time) {
            let listed = match &mut self.pvd {
                Some(pvd) => pvd
                    .add(sim.time, &name)
                    .with_context(|| format!("updating {}", pvd.path().display())),
                None => Ok(()),
            };
            agreed(self.ranks.as_ref(), listed)?;
            self.last = Some(sim.time);
            self.frames += 1;
        }
        Ok(path)
    }

    /// Time of the newest frame.
    fn last_time(&self) -> Option<f64> {
        self.last
    }
}

/// The first of `interval, 2 interval, ...` (summed as the run loop sums them, so a resumed run
/// hits the same bits) after `time`; infinity for `interval <= 0`.
fn next_mark(interval: f64, time: f64, dt: f64) -> f64 {
    if interval <= 0.0 {
        return f64::INFINITY;
    }
    let mut m = interval;
    while m <= time + 1e-5 * dt {
        m += interval;
    }
    m
}

/// Writes a checkpoint of `state` and keeps the newest [`checkpoint::KEEP`]. Distributed:
/// `state` is this rank's, saved with `layout`; the whole scene's is gathered and rank 0 writes
/// it ([`super::ranks`]); collective and agreed.
fn write_checkpoint<const D: usize>(
    sim: &Simulation<D>,
    state: &SimState<D>,
    layout: Option<&RankLayout>,
    opts: &RunOptions,
) -> Result<PathBuf> {
    let path = checkpoint::checkpoint_path(&opts.out, state.step);
    let whole = match layout {
        Some(l) => Some(agreed(
            opts.ranks.as_ref(),
            sim.global_state(state, l)
                .map_err(|e| anyhow::anyhow!("gathering the state for a checkpoint: {e}")),
        )?),
        None => None,
    };
    if opts.ranks.as_ref().is_some_and(|r| !r.is_first()) {
        agreed(opts.ranks.as_ref(), Ok(()))?;
        return Ok(path);
    }
    let written = (|| {
        Checkpoint::new(sim, whole.as_ref().unwrap_or(state), &opts.petsc_options)
            .write(&path)
            .context("writing a checkpoint")?;
        checkpoint::prune(&opts.out, checkpoint::KEEP, None)
            .with_context(|| format!("removing old checkpoints in {}", opts.out.display()))
    })();
    agreed(opts.ranks.as_ref(), written)?;
    Ok(path)
}

/// What a resume drops, found before anything is written ([`ResumePlan::apply`] writes).
struct ResumePlan {
    /// Bytes of `diagnostics.csv` kept (header and rows through the checkpoint's step).
    csv_keep: u64,
    /// The PVD with the frames through the checkpoint's time.
    pvd: PvdWriter,
    /// Frames to delete: listed after the checkpoint, or written after it but never listed.
    frames: Vec<PathBuf>,
    step: usize,
}

impl ResumePlan {
    /// Reads and checks `out`'s diagnostics and frames against checkpoint `ck`, changing nothing.
    /// `ranks`: the ranks of this run (1 for one process).
    fn new(out: &Path, ck: &Checkpoint, ranks: usize) -> Result<Self> {
        same_launch_kind(&out.join("diagnostics.csv"), ranks)?;
        let csv_keep = DiagnosticsWriter::plan_resume(&out.join("diagnostics.csv"), ck.step())
            .map_err(|e| anyhow::anyhow!("cannot resume diagnostics: {e}"))?;
        let (pvd, dropped) = PvdWriter::resume(out.join("frames.pvd"), ck.time)
            .with_context(|| format!("cannot resume {}", out.join("frames.pvd").display()))?;
        // only plain names in the run folder: a hand-edited PVD cannot delete elsewhere
        let mut frames: Vec<PathBuf> = dropped
            .into_iter()
            .filter(|(_, f)| {
                !f.contains('/')
                    && !f.contains('\\')
                    && (f.ends_with(".vtu") || f.ends_with(".pvtu"))
            })
            .map(|(_, f)| out.join(f))
            .collect();
        frames.extend(
            run_folder::frame_files(out)
                .into_iter()
                .filter(|(k, _)| *k > ck.step())
                .map(|(_, p)| p),
        );
        Ok(ResumePlan {
            csv_keep,
            pvd,
            frames,
            step: ck.step(),
        })
    }

    /// Drops newer checkpoints, stale temporaries, rows, PVD entries and frames after the
    /// checkpoint; returns the frame collection and the diagnostics writer.
    fn apply(self, out: &Path) -> Result<(PvdWriter, DiagnosticsWriter)> {
        crate::output::remove_stale_temporaries(out)
            .with_context(|| format!("cleaning {}", out.display()))?;
        checkpoint::prune(out, usize::MAX, Some(self.step))
            .with_context(|| format!("removing checkpoints after step {}", self.step))?;
        let diag = DiagnosticsWriter::resume(&out.join("diagnostics.csv"), self.csv_keep)
            .with_context(|| format!("cannot resume {}", out.join("diagnostics.csv").display()))?;
        self.pvd
            .save()
            .with_context(|| format!("updating {}", self.pvd.path().display()))?;
        for f in &self.frames {
            match std::fs::remove_file(f) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(e).with_context(|| format!("removing {}", f.display()))
                }
                _ => {}
            }
        }
        Ok((self.pvd, diag))
    }
}

/// Decision: a checkpoint holds the whole scene, so it restarts on any rank count; but the
/// rows of `diagnostics.csv` have the columns of their launch (a distributed run adds the
/// per-rank particle counts and its exchange stages). So a run that ran on several ranks
/// resumes on any number of ranks above one, and a one-process run on one process.
fn same_launch_kind(csv: &Path, ranks: usize) -> Result<()> {
    let header = std::fs::read_to_string(csv)
        .ok()
        .and_then(|t| t.lines().next().map(str::to_string))
        .unwrap_or_default();
    if header.is_empty() {
        return Ok(());
    }
    let distributed = header
        .split(',')
        .any(|c| c == crate::diagnostics::column::RANK_PARTICLES_MIN);
    match (distributed, ranks > 1) {
        (true, false) => anyhow::bail!(
            "{}: this run ran on several MPI ranks and its rows have their columns; resume it under mpirun (any number of ranks above one)",
            csv.display()
        ),
        (false, true) => anyhow::bail!(
            "{}: this run ran as one process and its rows have its columns; resume it as one process, without mpirun",
            csv.display()
        ),
        _ => Ok(()),
    }
}

fn run_dim<const D: usize>(
    scene: Scene,
    solver: Box<dyn LinearSolver>,
    opts: &RunOptions,
    mut dump: Option<SystemDump>,
) -> Result<RunSummary> {
    let out = &opts.out;
    let ranks = opts.ranks.as_ref();
    // rank 0 owns the folder; every other rank writes only its frame pieces
    let first = ranks.is_none_or(Ranks::is_first);
    // Every check comes before the first write into the folder.
    let folder = agreed(
        ranks,
        (|| {
            Ok(match &opts.folder {
                _ if !first => None,
                Some(f) => Some(f.clone()),
                None if opts.resume.is_some() => {
                    anyhow::ensure!(
                        out.is_dir(),
                        "--resume {}: the run folder does not exist",
                        out.display()
                    );
                    Some(Arc::new(RunFolder::lock(out)?))
                }
                None => Some(Arc::new(RunFolder::claim_fresh(out, opts.force)?)),
            })
        })(),
    )?;
    if let Some(ck) = &opts.resume {
        let checked = match &folder {
            Some(f) => f.check_checkpoint(ck),
            None => Ok(()),
        };
        agreed(ranks, checked)?;
        ck.check_scene(&scene)?;
    }
    let mut timings = Timings::new();
    let t_setup = Instant::now();
    let n_steps = scene.step_count();
    let options = SimulationOptions {
        to_be_distributed: ranks.is_some(),
        ..SimulationOptions::default()
    };
    let mut sim = Simulation::<D>::new(scene, solver, options);
    if let Some(ck) = &opts.resume {
        anyhow::ensure!(
            ck.header.dim == D
                && ck.header.n_fluid == sim.particles.n_fluid
                && ck.type_id == sim.particles.type_id,
            "{}: the checkpoint's particles ({}D, {} of them, {} fluid) are not the ones this scene fills ({}D, {}, {} fluid)",
            ck.path.display(),
            ck.header.dim,
            ck.header.n_particles,
            ck.header.n_fluid,
            D,
            sim.particles.len(),
            sim.particles.n_fluid
        );
        sim.restore_state(&ck.state::<D>())
            .map_err(|e| anyhow::anyhow!("{}: {e}", ck.path.display()))?;
    }
    let mut solver_name = sim.solver_name();
    if let Some(r) = ranks {
        let rank_solver =
            RankSolver::for_scene(&sim.scene.solver).map_err(|e| anyhow::anyhow!("{e}"))?;
        solver_name = format!("{} ({} ranks)", rank_solver.name(), r.size());
        let share = RankShare::<D>::new(
            r.communicator(),
            crate::step::box_geometry(&sim.scene),
            sim.scene.r_max(),
            sim.scene.phases.len(),
            rank_solver,
        );
        sim = sim
            .distribute(Box::new(share))
            .map_err(|e| anyhow::anyhow!("splitting the scene across {} ranks: {e}", r.size()))?;
    }
    let plan = match &opts.resume {
        Some(ck) => {
            let plan = agreed(
                ranks,
                if first {
                    ResumePlan::new(out, ck, ranks.map_or(1, Ranks::size)).map(Some)
                } else {
                    Ok(None)
                },
            )?;
            if ck.step() >= n_steps {
                // nothing to step; only what a crash left after the end is dropped (a cut last
                // row, stray frames), so a clean finished folder keeps every byte
                agreed(ranks, plan.map_or(Ok(()), |p| p.apply(out).map(|_| ())))?;
                if opts.verbose {
                    eprintln!(
                        "mphflow: {} had already finished: its checkpoint is at step {} (t = {} s), the scene ends at step {n_steps}; give a later --end-time to continue it",
                        out.display(),
                        ck.step(),
                        ck.time
                    );
                }
                return Ok(RunSummary {
                    steps: sim.step,
                    time: sim.time,
                    wall: Duration::ZERO,
                    mean_iterations: 0.0,
                    frames: 0,
                    timings,
                });
            }
            plan
        }
        None => None,
    };
    // The first writes.
    let started = (|| {
        let Some(folder) = &folder else {
            return Ok(None);
        };
        if opts.resume.is_none() && run_folder::is_run_folder(out) {
            // --force into an earlier run's folder: none of its files may pass for this run's
            folder.clear_earlier_run()?;
        }
        folder.record_owner()?;
        crate::output::write_atomic(&out.join("scene.resolved.toml"), |w| {
            std::io::Write::write_all(w, sim.scene.to_toml().as_bytes())
        })
        .context("writing scene.resolved.toml")?;
        Ok(Some(match plan {
            Some(p) => p.apply(out)?,
            None => (
                PvdWriter::new(out.join("frames.pvd")).context("creating frames.pvd")?,
                DiagnosticsWriter::create(&out.join("diagnostics.csv"))
                    .context("creating diagnostics.csv")?,
            ),
        }))
    })();
    let (pvd, mut diag) = agreed(ranks, started)?.unzip();
    timings.add("run/setup", t_setup.elapsed());
    if opts.verbose {
        let scene_counts = sim
            .scene_counts()
            .unwrap_or((sim.particles.len(), sim.particles.n_fluid));
        eprintln!(
            "mphflow: {}D, {} fluid + {} wall particles, {} steps of dt = {} s, solver {}",
            D,
            scene_counts.1,
            scene_counts.0 - scene_counts.1,
            n_steps,
            sim.scene.dt,
            solver_name
        );
        eprintln!("mphflow: active effects: {}", sim.effect_names().join(", "));
        if let Some(ck) = &opts.resume {
            eprintln!(
                "mphflow: resuming at step {} (t = {} s) from {}",
                ck.step(),
                ck.time,
                ck.path.display()
            );
        }
    }
    let mut frames = FrameWriter {
        vtu: VtuWriter::new(),
        last: match &opts.resume {
            // the checkpoint's frame is listed (a resume keeps the frames through its time)
            Some(ck) => pvd
                .as_ref()
                .map_or(Some(ck.time), |p| p.entries().last().map(|e| e.0)),
            None => None,
        },
        pvd,
        dir: out.clone(),
        stem: "frame".to_string(),
        frames: 0,
        ranks: ranks.cloned(),
    };
    if let Some(r) = ranks {
        // every rank must agree on the newest frame's time, as rank 0's PVD has it
        let last = frames.last.map_or(f64::NAN, |t| t);
        let bytes = r.from_first(&last.to_le_bytes())?;
        let t = f64::from_le_bytes(bytes[..8].try_into().expect("8 bytes"));
        frames.last = (!t.is_nan()).then_some(t);
    }
    if opts.resume.is_none() {
        let t_out = Instant::now();
        frames.write(&sim, None)?;
        timings.add("run/output", t_out.elapsed());
    }
    let interval = sim.scene.output.interval;
    let checkpoint_every = sim.scene.output.checkpoint_every;
    let dt = sim.scene.dt;
    let mut next_output = next_mark(interval, sim.time, dt);
    let mut next_checkpoint = next_mark(checkpoint_every, sim.time, dt);
    let bar = if opts.progress {
        let b = indicatif::ProgressBar::new(n_steps as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {msg}")
                .expect("valid template"),
        );
        b.set_position(sim.step as u64);
        b.set_message(format!("t = {:.4} s  first step  ETA ?", sim.time));
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let first_step = sim.step;
    let mut total_iterations = 0usize;
    let mut snapshot = SimState::<D>::default();
    let t_loop = Instant::now();
    let mut last_bar = Instant::now();
    for _ in first_step..n_steps {
        let t_step = Instant::now();
        sim.save_state(&mut snapshot);
        let snapshot_layout = sim.layout();
        let record: Result<StepRecord, StepError> = sim.step();
        let record = match record {
            Ok(r) => r,
            Err(e) => {
                bar.abandon();
                // Checkpoint and frame of the last good state, the frame marking the particles
                // involved; then fail with the step's error.
                let (saved, frame) = match &snapshot_layout {
                    None => {
                        sim.restore_state(&snapshot)
                            .map_err(|m| anyhow::anyhow!("restoring the last good state: {m}"))?;
                        (
                            write_checkpoint(&sim, &snapshot, None, opts),
                            frames.write(&sim, Some(e.particles())),
                        )
                    }
                    Some(layout) => {
                        let (saved, frame) = last_good_distributed(
                            &mut sim,
                            &snapshot,
                            layout,
                            &e,
                            opts,
                            &mut frames,
                        )?;
                        (Ok(saved), frame)
                    }
                };
                if first {
                    let _ = timings.write(&out.join("timings.txt"));
                }
                let files = match (&saved, &frame) {
                    (Ok(c), Ok(f)) => format!(
                        "checkpoint {} and frame {} (point field `offending` = 1 marks the particles involved)",
                        c.display(),
                        f.display()
                    ),
                    _ => format!(
                        "writing them failed: {}",
                        [saved.err(), frame.err()]
                            .into_iter()
                            .flatten()
                            .map(|e| format!("{e:#}"))
                            .collect::<Vec<_>>()
                            .join("; ")
                    ),
                };
                return Err(anyhow::Error::new(e).context(format!(
                    "run stopped; the last good state (step {}, t = {} s) is in {}: {files}",
                    sim.step,
                    sim.time,
                    out.display()
                )));
            }
        };
        if opts.dump_steps.contains(&record.step) {
            if let Some(d) = dump.as_mut() {
                let mixed = (sim.mixed.unknowns() > 0).then_some(&sim.mixed);
                d(&sim.system, mixed, record.step, out)?;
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
        let mut write_outputs = || -> Result<()> {
            let row = match &mut diag {
                Some(d) => d.write(&record).context("writing diagnostics.csv"),
                None => Ok(()),
            };
            agreed(ranks, row)?;
            timings.add("run/step", t_step.elapsed());
            if sim.time + 1e-5 * dt >= next_output {
                let t_out = Instant::now();
                frames.write(&sim, None)?;
                timings.add("run/output", t_out.elapsed());
                while next_output <= sim.time + 1e-5 * dt {
                    next_output += interval;
                }
            }
            if sim.time + 1e-5 * dt >= next_checkpoint {
                let t_out = Instant::now();
                write_checkpoint(&sim, &sim.state(), sim.layout().as_ref(), opts)?;
                timings.add("run/checkpoint", t_out.elapsed());
                while next_checkpoint <= sim.time + 1e-5 * dt {
                    next_checkpoint += checkpoint_every;
                }
            }
            Ok(())
        };
        if let Err(e) = write_outputs() {
            bar.abandon();
            // A disk or file-size limit (SIGXFSZ is ignored, so it arrives here as an error).
            // The step's row may be cut, so the checkpoint is of the step before: a resume
            // drops the cut row and takes this step again.
            let kept = match write_checkpoint(&sim, &snapshot, snapshot_layout.as_ref(), opts) {
                Ok(c) => format!(
                    "checkpoint {} of step {} is written; resume with `mphflow run --resume {}` once there is room",
                    c.display(),
                    snapshot.step,
                    out.display()
                ),
                Err(c) => format!(
                    "a checkpoint could not be written either ({c:#}); the newest one in {} is the one to resume from",
                    out.display()
                ),
            };
            return Err(e.context(format!(
                "writing the output of step {} failed; {kept}",
                sim.step
            )));
        }
        bar.inc(1);
        let done = sim.step - first_step;
        let elapsed = t_loop.elapsed().as_secs_f64();
        if last_bar.elapsed() > Duration::from_millis(100) || sim.step == n_steps {
            let per_step = elapsed / done.max(1) as f64;
            bar.set_message(format!(
                "t = {:.4} s  {:.2} steps/s  {} its  max|u| {:.3} m/s  ETA {}",
                sim.time,
                1.0 / per_step.max(1e-12),
                record.solve.iterations,
                record.max_speed,
                indicatif::HumanDuration(Duration::from_secs_f64(
                    per_step * (n_steps - sim.step) as f64
                ))
            ));
            last_bar = Instant::now();
        }
        let mut signal = opts.stop.as_ref().map_or(0, |s| s.load(Ordering::SeqCst));
        if let Some(r) = ranks {
            // one rank's signal stops every rank after the same step
            signal = r.first_nonzero(signal as u64)? as usize;
        }
        if signal != 0 && sim.step < n_steps {
            bar.abandon();
            let checkpoint = write_checkpoint(&sim, &sim.state(), sim.layout().as_ref(), opts)?;
            if frames.last_time() != Some(sim.time) {
                frames.write(&sim, None)?;
            }
            agreed(
                ranks,
                if first {
                    finish_files(out, &mut timings, t_loop.elapsed())
                } else {
                    Ok(())
                },
            )?;
            return Err(anyhow::Error::new(Interrupted {
                signal: signal as i32,
                step: sim.step,
                time: sim.time,
                checkpoint,
                out: out.clone(),
            }));
        }
    }
    bar.finish_and_clear();
    let wall = t_loop.elapsed();
    if frames.last_time() != Some(sim.time) {
        frames.write(&sim, None)?;
    }
    write_checkpoint(&sim, &sim.state(), sim.layout().as_ref(), opts)?;
    agreed(
        ranks,
        if first {
            finish_files(out, &mut timings, wall)
        } else {
            Ok(())
        },
    )?;
    let steps = sim.step - first_step;
    let summary = RunSummary {
        steps: sim.step,
        time: sim.time,
        wall,
        mean_iterations: if steps > 0 {
            total_iterations as f64 / steps as f64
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
            steps,
            summary.time,
            wall.as_secs_f64(),
            steps as f64 / wall.as_secs_f64().max(1e-12),
            summary.mean_iterations,
            summary.frames,
            out.display()
        );
    }
    Ok(summary)
}

/// A distributed run's last good state after the fault `e`: the whole scene's state of
/// `snapshot` (saved with `layout`) is gathered, shared anew over the ranks, checkpointed, and
/// written as a frame whose `offending` field marks the particles `e` names (by global id,
/// wherever they now live). Returns the checkpoint and the frame's outcome. Collective.
fn last_good_distributed<const D: usize>(
    sim: &mut Simulation<D>,
    snapshot: &SimState<D>,
    layout: &RankLayout,
    e: &StepError,
    opts: &RunOptions,
    frames: &mut FrameWriter,
) -> Result<(PathBuf, Result<PathBuf>)> {
    let ranks = opts.ranks.as_ref().expect("a distributed run has ranks");
    let now = sim.layout().unwrap_or_default();
    let named: Vec<f64> = e
        .particles()
        .iter()
        .filter_map(|&i| now.ids.get(i).map(|&id| id as f64))
        .collect();
    let named: std::collections::HashSet<u64> = ranks
        .all_gather(&crate::parallel::comm::f64_bytes(&named))?
        .iter()
        .flat_map(|b| crate::parallel::comm::bytes_f64(b))
        .map(|id| id as u64)
        .collect();
    let whole = agreed(
        Some(ranks),
        sim.global_state(snapshot, layout)
            .map_err(|m| anyhow::anyhow!("gathering the last good state: {m}")),
    )?;
    agreed(
        Some(ranks),
        sim.reshare(&whole)
            .map_err(|m| anyhow::anyhow!("restoring the last good state: {m}")),
    )?;
    let saved = write_checkpoint(sim, &sim.state(), sim.layout().as_ref(), opts)?;
    let ids = sim.layout().unwrap_or_default().ids;
    let marked: Vec<usize> = (0..ids.len())
        .filter(|&i| named.contains(&ids[i]))
        .collect();
    Ok((saved, frames.write(sim, Some(&marked))))
}

/// `timings.txt` and `energy.svg` (drawn from `diagnostics.csv`, so the run keeps no per-step
/// history in memory).
fn finish_files(out: &Path, timings: &mut Timings, wall: Duration) -> Result<()> {
    timings.add("run", wall + timings.total("run/setup"));
    timings
        .write(&out.join("timings.txt"))
        .context("writing timings.txt")?;
    crate::output::plot_energy(out)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A folder's `diagnostics.csv` says which launch wrote it: a distributed run's rows have
    /// the per-rank particle counts. Each launch resumes only its own kind (any rank count
    /// above one for a distributed run); a folder without rows resumes under either.
    #[test]
    fn a_run_resumes_only_under_the_launch_kind_that_wrote_its_rows() {
        let d = tempfile::tempdir().unwrap();
        let csv = d.path().join("diagnostics.csv");
        assert!(same_launch_kind(&csv, 1).is_ok() && same_launch_kind(&csv, 2).is_ok());
        std::fs::write(
            &csv,
            "step,time,max_speed,rank_particles_min,rank_particles_max\n1,0.1,0,3,4\n",
        )
        .unwrap();
        assert!(same_launch_kind(&csv, 2).is_ok() && same_launch_kind(&csv, 3).is_ok());
        let e = same_launch_kind(&csv, 1).unwrap_err().to_string();
        assert!(e.contains("resume it under mpirun"), "{e}");
        std::fs::write(&csv, "step,time,max_speed\n1,0.1,0\n").unwrap();
        assert!(same_launch_kind(&csv, 1).is_ok());
        let e = same_launch_kind(&csv, 2).unwrap_err().to_string();
        assert!(e.contains("resume it as one process"), "{e}");
    }
}
