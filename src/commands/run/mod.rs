//! `mphflow run`: one scene into one run folder.
//!
//! * [`run_loop`]: the loop that steps the scene and writes the folder ([`run`]).
//! * [`signals`]: SIGINT/SIGTERM/SIGHUP stop the run after a checkpoint.
//! * [`dump`]: the `--dump-system` writer.

pub mod dump;
pub mod ranks;
pub mod run_loop;
pub mod signals;

pub use run_loop::*;

use crate::output::run_folder::RunFolder;
use crate::scene::Scene;
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Arguments of `mphflow run`.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Scene file (TOML); optional with --resume, which takes the checkpoint's scene.
    #[arg(required_unless_present = "resume")]
    scene: Option<PathBuf>,
    /// Run folder.
    #[arg(long, value_name = "DIR", conflicts_with = "resume")]
    out: Option<PathBuf>,
    /// Continue the run folder DIR from its newest checkpoint, appending to its frames.pvd
    /// and diagnostics.csv (only --end-time and [output] keys may differ from the first run).
    #[arg(long, value_name = "DIR")]
    resume: Option<PathBuf>,
    /// Write a checkpoint every T seconds of simulated time (sets `output.checkpoint_every`).
    #[arg(long, value_name = "T")]
    checkpoint_every: Option<f64>,
    /// Stop at this simulated time instead of the scene's end_time (s).
    #[arg(long, value_name = "T")]
    end_time: Option<f64>,
    /// Override a scene key, e.g. `--set dt=5e-5`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Linear solver backend (overrides `[solver] backend`).
    #[arg(long, value_name = "native|petsc")]
    solver: Option<String>,
    /// The system a step solves (overrides `[solver] formulation`): the velocity system, or
    /// the velocity-pressure saddle point under PETSc's PCFIELDSPLIT (needs --solver petsc).
    #[arg(long, value_name = "velocity|mixed")]
    formulation: Option<String>,
    /// Rebuild the PETSc preconditioner only every N steps (overrides `[solver.petsc] pc_lag`).
    #[arg(long, value_name = "N")]
    pc_lag: Option<usize>,
    /// Write the velocity system of these steps in PETSc binary format (comma-separated).
    #[arg(long, value_name = "STEP[,STEP...]", value_delimiter = ',')]
    dump_system: Vec<usize>,
    /// No progress bar and no summary.
    #[arg(long, short)]
    quiet: bool,
    /// Write into an existing --out folder: an earlier run's checkpoints, frames and
    /// diagnostics there are deleted first; other files are left alone.
    #[arg(long)]
    force: bool,
    /// Refuse to start if `mphflow check` would warn (thin walls, CFL, kappa*dt > 2*lambda, ...).
    #[arg(long)]
    strict: bool,
}

impl RunArgs {
    /// The `--set` overrides, with the flags that are shorthands for scene keys appended.
    fn overrides(&self) -> Vec<String> {
        let mut set = self.set.clone();
        if let Some(t) = self.end_time {
            set.push(format!("end_time={t}"));
        }
        if let Some(t) = self.checkpoint_every {
            set.push(format!("output.checkpoint_every={t}"));
        }
        if let Some(b) = &self.solver {
            set.push(crate::solver::config::backend_override(b));
        }
        if let Some(f) = &self.formulation {
            set.push(format!("solver.formulation=\"{f}\""));
        }
        if let Some(n) = self.pc_lag {
            set.push(format!("solver.petsc.pc_lag={n}"));
        }
        set
    }

    /// `--resume DIR`, else `--out`, else `runs/<scene stem>`.
    fn folder(&self) -> PathBuf {
        self.resume.clone().or(self.out.clone()).unwrap_or_else(|| {
            PathBuf::from("runs").join(
                self.scene
                    .as_deref()
                    .and_then(|p| p.file_stem())
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_else(|| "run".into()),
            )
        })
    }
}

/// `check`'s warnings of a scene, printed at the start of `run`; `--strict` refuses them.
fn start_warnings(s: &Scene, name: &Path, strict: bool) -> Result<Vec<String>> {
    let warnings = crate::commands::check::check(s).warnings;
    if strict {
        super::refuse_warnings(name, &warnings)?;
    }
    Ok(warnings)
}

/// Checks the scene, claims (or locks and resumes) the folder, sets up the solver and runs.
/// Under `mpirun` ([`super::mpi_launch_size`]), PETSc and MPI start first, rank 0 alone claims
/// or locks the folder and chooses the checkpoint, and every rank steps its share
/// ([`ranks`]).
pub fn execute(a: RunArgs, petsc_options: Vec<String>) -> Result<()> {
    let set = a.overrides();
    let out = a.folder();
    // PETSc's own SIGINT/SIGTERM handler would abort before the checkpoint
    let with_no_handler = |options: &[String]| {
        let mut init = options.to_vec();
        if !init.iter().any(|o| o == "-no_signal_handler") {
            init.insert(0, "-no_signal_handler".into());
        }
        init
    };
    let ranks = start_ranks(&with_no_handler(&petsc_options))?;
    let first = ranks.as_ref().is_none_or(ranks::Ranks::is_first);
    // The scene is checked before the folder is touched; the folder is locked before
    // its checkpoint is chosen, so no other process can change it meanwhile.
    let given = match &a.scene {
        Some(path) => Some(super::load(path, &set)?),
        None => None,
    };
    let (folder, s, checkpoint, warnings) = match &a.resume {
        Some(dir) => {
            let chosen = (|| {
                if !first {
                    return Ok(None);
                }
                if !dir.is_dir() {
                    // the checkpoint module names what is wrong with DIR
                    crate::output::checkpoint::latest(dir)?;
                }
                let folder = RunFolder::lock(dir)?;
                let (ck, warnings) = folder.latest_checkpoint()?;
                for w in warnings {
                    eprintln!("mphflow: warning: skipping a damaged checkpoint: {w}");
                }
                Ok(Some((folder, ck)))
            })();
            let (folder, ck) = ranks::agreed(ranks.as_ref(), chosen)?.unzip();
            let ck = match &ranks {
                // every rank reads the checkpoint rank 0 chose
                Some(r) => {
                    let chosen = ck.as_ref().map(|c| c.path.to_string_lossy().into_owned());
                    let path = r.from_first(chosen.unwrap_or_default().as_bytes())?;
                    let read = match ck {
                        Some(ck) => Ok(ck),
                        None => crate::output::checkpoint::Checkpoint::read(Path::new(
                            &*String::from_utf8_lossy(&path),
                        ))
                        .map_err(Into::into),
                    };
                    ranks::agreed(Some(r), read)?
                }
                None => ck.expect("one process chooses the checkpoint"),
            };
            let s = match given {
                Some(s) => s,
                None => Scene::from_toml_str(
                    &ck.header.scene,
                    &format!("the scene of {}", ck.path.display()),
                    &set,
                )?,
            };
            ck.check_scene(&s)?;
            let warnings = start_warnings(&s, dir, a.strict)?;
            (folder, s, Some(ck), warnings)
        }
        None => {
            let s = given.expect("clap requires SCENE without --resume");
            let warnings = start_warnings(&s, a.scene.as_deref().unwrap_or(&out), a.strict)?;
            let folder = if first {
                Some(RunFolder::claim_fresh(&out, a.force))
            } else {
                None
            };
            let folder = ranks::agreed(ranks.as_ref(), folder.transpose())?;
            (folder, s, None, warnings)
        }
    };
    if first {
        for w in &warnings {
            eprintln!("mphflow: warning: {w}");
        }
    }
    // a resumed run reuses the first run's PETSc options unless new ones are given
    let petsc_options = match &checkpoint {
        Some(ck) if petsc_options.is_empty() => ck.header.petsc_options.clone(),
        _ => petsc_options,
    };
    let uses_petsc = s.solver.uses_petsc();
    let solver = match &ranks {
        // PETSc runs already; the step's solver only says which system to assemble (the
        // velocity system), the ranks' solver is built by the run
        Some(_) => {
            reuse_checkpoint_options(&petsc_options)?;
            crate::parallel::step::RankSolver::step_solver(&s.solver)
                .map_err(|e| anyhow::anyhow!("setting up the linear solver: {e}"))?
        }
        None => crate::solver::solver_for_scene(
            &s.solver,
            &if uses_petsc {
                with_no_handler(&petsc_options)
            } else {
                petsc_options.clone()
            },
        )
        .context("setting up the linear solver")?,
    };
    let stop = signals::StopSignals::register(out.clone())?;
    let opts = RunOptions {
        out,
        progress: first && !a.quiet && std::io::IsTerminal::is_terminal(&std::io::stderr()),
        verbose: first && !a.quiet,
        dump_steps: a.dump_system.clone(),
        force: a.force,
        resume: checkpoint,
        stop: Some(stop.flag()),
        petsc_options: petsc_options.clone(),
        folder: folder.map(Arc::new),
        ranks: ranks.clone(),
    };
    let scene_path = a
        .scene
        .as_deref()
        .map(|p| p.display().to_string())
        .unwrap_or_else(|| opts.out.join("scene.resolved.toml").display().to_string());
    let result = if a.dump_system.is_empty() {
        run(s, solver, &opts, None)
    } else {
        anyhow::ensure!(
            ranks.is_none(),
            "--dump-system writes one process's system; run it without mpirun"
        );
        let mut dump = dump::system_dumper(scene_path, uses_petsc, &petsc_options)?;
        run(s, solver, &opts, Some(&mut *dump))
    };
    super::finish_petsc(
        uses_petsc || !a.dump_system.is_empty() || ranks.is_some(),
        a.quiet || !first,
    );
    result.map(|_| ())
}

/// The ranks of an `mpirun` launch, with PETSc and MPI started (`init`: PETSc's options);
/// `None` for one process.
pub(crate) fn start_ranks(init: &[String]) -> Result<Option<ranks::Ranks>> {
    let launch = super::mpi_launch_size();
    if launch <= 1 {
        return Ok(None);
    }
    #[cfg(feature = "petsc")]
    {
        let world = crate::parallel::mpi::MpiWorld::start(init)
            .context("starting MPI (through PETSc) for a distributed run")?;
        Ok(Some(ranks::Ranks::new(std::rc::Rc::new(world))))
    }
    #[cfg(not(feature = "petsc"))]
    {
        let _ = init;
        anyhow::bail!("started as {launch} MPI ranks, but this mphflow was built without PETSc, whose MPI a distributed run uses: build with the default features")
    }
}

/// A resumed distributed run's PETSc options from its checkpoint, put in PETSc's database
/// (MPI started before the checkpoint was read, so they missed PETSc's start). Options already
/// set from the command line are left alone.
fn reuse_checkpoint_options(options: &[String]) -> Result<()> {
    #[cfg(feature = "petsc")]
    {
        let mut words = options.iter().peekable();
        while let Some(name) = words.next() {
            let value = words
                .next_if(|w| !w.starts_with('-') || w.parse::<f64>().is_ok())
                .map(String::as_str);
            if crate::solver::petsc::option_value(name)?.is_none() {
                crate::solver::petsc::set_option(name, value)?;
            }
        }
    }
    #[cfg(not(feature = "petsc"))]
    let _ = options;
    Ok(())
}
