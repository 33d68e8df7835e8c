//! `mphflow`: the command-line front end. All work happens in the library.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use mphflow::run_folder::RunFolder;
use mphflow::runner::{run, RunOptions};
use mphflow::scene::Scene;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

/// MPH-I particle simulator for incompressible single- and multi-phase flow.
///
/// PETSc options (`-ksp_type cg -pc_type gamg -ksp_monitor ...`) may follow the scene of `run`;
/// they go to PETSc's options database with the highest precedence.
#[derive(Parser, Debug)]
#[command(version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Validate a scene and print particle counts, active effects, memory, CFL and stability checks.
    Check {
        /// Scene file (TOML).
        scene: PathBuf,
        /// Override a scene key, e.g. `--set dt=5e-5` or `--set solver.rtol=1e-8`.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Treat every warning (thin walls, CFL, kappa*dt > 2*lambda, ...) as an error.
        #[arg(long)]
        strict: bool,
    },
    /// Run a scene and write frames, diagnostics, timings and checkpoints into a run folder.
    ///
    /// A run folder belongs to one run: an existing one is refused unless --force (continue it
    /// with --resume), and a folder another process writes is refused with its PID.
    /// SIGINT/SIGTERM/SIGHUP finish the current step, write a checkpoint and the last frame and
    /// exit with status 130/143/129 (a second signal exits at once, saying what is kept); a
    /// fault (diverged or unconverged solve, non-finite value, particle out of the domain)
    /// writes a checkpoint and a frame of the last good step and exits with status 3; other
    /// errors (a full disk or file-size limit included) exit with 1.
    Run {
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
    },
    /// Plot a run folder's diagnostics.csv: energies and budget, momentum, solver iterations.
    Plot {
        /// Run folder written by `mphflow run`.
        run_dir: PathBuf,
        /// Figure to write (`.png` or `.svg`; default RUN_DIR/summary.png).
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
    },
    /// Step a scene with several solver strategies and print a cost table (ratios against the
    /// first strategy, measured in the same run), steps per second and seconds per stage.
    Bench {
        /// Scene file (TOML).
        scene: PathBuf,
        /// Steps per strategy.
        #[arg(long, default_value_t = 100)]
        steps: usize,
        /// Override a scene key, e.g. `--set spacing=0.04`.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// A strategy `NAME=[formulation=mixed] PETSC OPTIONS`, `native`, or `NAME=native
        /// KEY=VALUE.. [-schur_..]` (e.g. `ps=native preconditioner=pressure-schur`,
        /// `fs=formulation=mixed -fieldsplit_p_pc_type gamg`; repeatable; default: the README
        /// table's seven and the mixed formulation's fieldsplit).
        #[arg(long = "strategy", value_name = "NAME=OPTIONS")]
        strategies: Vec<String>,
        /// Also write the table as CSV here.
        #[arg(long, value_name = "FILE")]
        csv: Option<PathBuf>,
        /// The system the PETSc strategies solve (a strategy's own `formulation=..` word wins);
        /// native strategies always solve the velocity system.
        #[arg(long, value_name = "velocity|mixed")]
        formulation: Option<String>,
    },
    /// Run validation cases against published and analytical references and write a report
    /// (report.md, results.csv, one PNG per case); non-zero exit if any gated quantity fails.
    Validate {
        /// Cases to run (default: the quick set with --quick, every case with --all).
        cases: Vec<String>,
        /// Every case.
        #[arg(long, conflicts_with = "quick")]
        all: bool,
        /// The CI-sized set at coarse resolutions (the default when neither is given).
        #[arg(long)]
        quick: bool,
        /// Full resolutions for the named cases (implied by --all).
        #[arg(long)]
        full: bool,
        /// Report folder.
        #[arg(long, default_value = "validation-report")]
        out: PathBuf,
        /// Solver backend for every case (overrides the scenes' `native`).
        #[arg(long, value_name = "native|petsc")]
        solver: Option<String>,
        /// Override a key in every case scene, e.g. `--set solver.rtol=1e-10`.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// List the cases and exit.
        #[arg(long)]
        list: bool,
    },
    /// Step a rising bubble over density ratios 1..10000 x viscosity ratios 1..100 (and both
    /// solver backends) and report, per cell, completion, speeds, energy rise, lost particles and
    /// solver iterations (stability.md, .csv, .png). Fails if any cell fails its criterion.
    Stability {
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
    },
    /// Run several scenes (a folder stands for its *.toml files) as separate processes, up to
    /// --jobs at a time, each into OUT/<scene stem>/; writes OUT/summary.md and summary.csv.
    /// PETSc options after the scenes (or after `--`) go to every run.
    Batch {
        /// Scene files or folders of scenes.
        #[arg(required = true)]
        scenes: Vec<PathBuf>,
        /// Runs at a time (default: the number of cores); each run uses one thread.
        #[arg(long, short, value_name = "N")]
        jobs: Option<usize>,
        /// Output folder.
        #[arg(long, value_name = "DIR", default_value = "runs/batch")]
        out: PathBuf,
        /// Override a key in every scene, e.g. `--set end_time=0.01`.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Linear solver backend for every scene.
        #[arg(long, value_name = "native|petsc")]
        solver: Option<String>,
        /// Rerun into an existing --out folder; each run gets --force and replaces its folder.
        #[arg(long)]
        force: bool,
    },
    /// Run one scene over the cartesian product of parameter values and solver strategies
    /// (`strategy` = native, gmres+hypre, cg+hypre, cg+gamg, cg+jacobi, cholesky+mumps or
    /// NAME=PETSC OPTIONS); writes sweep.csv, report.md (reference, errors, Pareto front) and plots.
    Sweep {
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
    },
}

/// `--reference` of `sweep`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum ReferenceChoice {
    /// The run with the smallest spacing, dt and solver.rtol.
    Finest,
    /// The hydrostatic pressure rho g (H - y) (one-phase scenes at rest under gravity only).
    Analytical,
}

/// `--backend` of `stability`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum BackendChoice {
    Native,
    Petsc,
    Both,
}

/// Writes a step's systems (`--dump-system`): the velocity system, and the mixed one in the
/// mixed formulation.
type Dumper = Box<
    dyn FnMut(
        &mphflow::system::VelocitySystem,
        Option<&mphflow::system::MixedSystem>,
        usize,
        &std::path::Path,
    ) -> Result<()>,
>;

/// The `--dump-system` writer: PETSc binary files plus a JSON sidecar per step.
#[cfg(feature = "petsc")]
fn system_dumper(
    scene: String,
    petsc_initialised: bool,
    petsc_options: &[String],
) -> Result<Dumper> {
    if !petsc_initialised {
        mphflow::solver::petsc::initialize(petsc_options)?;
    }
    Ok(Box::new(
        move |sys: &mphflow::system::VelocitySystem,
              mixed: Option<&mphflow::system::MixedSystem>,
              step: usize,
              dir: &std::path::Path|
              -> Result<()> {
            let stem = format!("system_step_{step:06}");
            // the mixed formulation keeps C Λ Cᵀ implicit; the dump assembles it
            let sys = &sys.explicit();
            let bin = mphflow::solver::petsc::dump_system(sys, dir, &stem)?;
            let file_name =
                |p: &std::path::Path| p.file_name().map(|f| f.to_string_lossy().into_owned());
            let mut info = serde_json::json!({
                "scene": scene,
                "step": step,
                "dim": sys.dim,
                "block_size": sys.matrix.bs,
                "fluid_particles": sys.n_fluid,
                "unknowns": sys.unknowns(),
                "stored_blocks": sys.matrix.stored_blocks(),
                "nonzeros": sys.matrix.stored_blocks() * sys.matrix.bs * sys.matrix.bs,
                "file": file_name(&bin),
                "contents": "PETSc binary: the matrix A (MatLoad), then the right-hand side b (VecLoad)",
            });
            if let Some(m) = mixed {
                let bin =
                    mphflow::solver::petsc::dump_mixed_system(m, dir, &format!("{stem}_mixed"))?;
                info["mixed"] = serde_json::json!({
                    "file": file_name(&bin),
                    "contents": "PETSc binary: the scaled mixed matrix [[M+K, C], [-C^T, 1/Lambda]] (MatLoad), its right-hand side (VecLoad), the index set of field u (ISLoad), then of field p (ISLoad); src/system/mixed.rs documents the layout and the scaling",
                    "velocity_unknowns": m.n_u,
                    "pressure_unknowns": m.n_q,
                    "nonzeros": m.matrix.values.len(),
                    "fields": ["u", "p"],
                    "example": "python3 examples/fieldsplit_mixed.py <file>",
                });
            }
            std::fs::write(
                dir.join(format!("{stem}.json")),
                serde_json::to_string_pretty(&info)?,
            )?;
            Ok(())
        },
    ))
}

#[cfg(not(feature = "petsc"))]
fn system_dumper(
    _scene: String,
    _petsc_initialised: bool,
    _petsc_options: &[String],
) -> Result<Dumper> {
    anyhow::bail!(
        "--dump-system writes PETSc binary files and needs a build with the `petsc` feature"
    )
}

/// Reports PETSc options nobody used (like `-options_left`) and finalises PETSc.
#[cfg(feature = "petsc")]
fn finish_petsc(used: bool, quiet: bool) {
    if !used {
        return;
    }
    match mphflow::solver::petsc::options_left() {
        Ok(left) if !left.is_empty() => {
            eprintln!(
                "mphflow: warning: PETSc options never used (misspelled?): {}",
                left.join(", ")
            )
        }
        Ok(_) => {
            if !quiet {
                eprintln!("mphflow: every PETSc option was used");
            }
        }
        Err(e) => eprintln!("mphflow: warning: could not list unused PETSc options: {e}"),
    }
    if let Err(e) = mphflow::solver::petsc::finalize() {
        eprintln!("mphflow: warning: {e}");
    }
}

#[cfg(not(feature = "petsc"))]
fn finish_petsc(_used: bool, _quiet: bool) {}

/// `mphflow stability`: runs the matrix, writes the report, fails if a cell fails.
fn stability(
    opts: &mphflow::stability::StabilityOptions,
    out: &std::path::Path,
    quiet: bool,
) -> Result<()> {
    if !quiet {
        eprintln!(
            "mphflow stability: {} with {} steps per cell, backends {}",
            opts.scene.display(),
            opts.steps,
            opts.backends.join(", ")
        );
    }
    let report = mphflow::stability::run_matrix(opts, |c| {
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
    let files = mphflow::stability::write_report(&report, out)?;
    print!("{}", mphflow::stability::markdown(&report));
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

fn load(scene: &std::path::Path, set: &[String]) -> Result<Scene> {
    Ok(Scene::load(scene, set)?)
}

/// `--strict`: the check warnings of a scene as one error.
fn refuse_warnings(scene: &std::path::Path, warnings: &[String]) -> Result<()> {
    if warnings.is_empty() {
        return Ok(());
    }
    anyhow::bail!(
        "{}: {} warning(s), refused with --strict (fix them or drop --strict):\n  {}",
        scene.display(),
        warnings.len(),
        warnings.join("\n  ")
    )
}

/// `check`'s warnings of a scene, printed at the start of `run`; `--strict` refuses them.
fn start_warnings(s: &Scene, name: &std::path::Path, strict: bool) -> Result<Vec<String>> {
    let warnings = mphflow::check::check(s).warnings;
    if strict {
        refuse_warnings(name, &warnings)?;
    }
    Ok(warnings)
}

/// Ranks of an MPI launch (`mpirun -n N`), from the launcher's environment.
fn mpi_launch_size() -> usize {
    ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_SIZE"]
        .iter()
        .filter_map(|v| std::env::var(v).ok()?.parse().ok())
        .max()
        .unwrap_or(1)
}

/// Exit status of a run stopped at a fault of a step (after its checkpoint and frame).
const EXIT_FAULT: u8 = 3;

fn main() -> ExitCode {
    let ranks = mpi_launch_size();
    if ranks > 1 {
        eprintln!(
            "mphflow: error: started as {ranks} MPI ranks; multi-rank runs are not supported yet (every rank would run the whole scene). Run one process: the velocity system is solved by PETSc on one rank."
        );
        return ExitCode::from(2);
    }
    let args: Vec<String> = std::env::args().collect();
    let (clap_args, petsc_options) = mphflow::solver::split_petsc_args(args);
    let cli = Cli::parse_from(clap_args);
    if !matches!(cli.command, Command::Run { .. }) {
        // `mphflow check x.toml | head`: end quietly, as other command-line tools do, instead
        // of panicking on the closed pipe. `run` keeps ignoring SIGPIPE: it prints no results to
        // stdout, and a closed terminal must not kill it before its checkpoint (SIGHUP does that).
        // SAFETY: restoring a signal's default disposition installs no handler code.
        #[cfg(unix)]
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    match real_main(cli, petsc_options) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            if let Some(i) = e.downcast_ref::<mphflow::runner::Interrupted>() {
                eprintln!("mphflow: {e:#}");
                return ExitCode::from(128 + i.signal.clamp(0, 127) as u8);
            }
            eprintln!("mphflow: error: {e:#}");
            if e.downcast_ref::<mphflow::simulation::StepError>().is_some() {
                return ExitCode::from(EXIT_FAULT);
            }
            ExitCode::FAILURE
        }
    }
}

fn real_main(cli: Cli, petsc_options: Vec<String>) -> Result<()> {
    match cli.command {
        Command::Batch {
            scenes,
            jobs,
            out,
            set,
            solver,
            force,
        } => batch(scenes, jobs, out, set, solver, force, petsc_options),
        Command::Sweep {
            scene,
            grid,
            vary,
            jobs,
            timing,
            out,
            mut set,
            formulation,
            force,
            reference,
            quiet,
        } => {
            if let Some(f) = &formulation {
                set.push(format!("solver.formulation=\"{f}\""));
            }
            let mut g = match &grid {
                Some(path) => mphflow::sweep::load_grid(path)?,
                None => mphflow::sweep::Grid::default(),
            };
            for v in &vary {
                g.push(mphflow::sweep::parse_vary(v)?)?;
            }
            let opts = mphflow::sweep::SweepOptions {
                scene,
                grid: g,
                set,
                jobs: jobs.unwrap_or_else(mphflow::batch::default_jobs),
                timing,
                out,
                force,
                reference: match reference {
                    ReferenceChoice::Finest => mphflow::sweep::Reference::Finest,
                    ReferenceChoice::Analytical => mphflow::sweep::Reference::Analytical,
                },
                petsc_options,
                progress: !quiet && std::io::stderr().is_terminal(),
            };
            sweep(&opts)
        }
        Command::Plot { run_dir, out } => {
            if !petsc_options.is_empty() {
                anyhow::bail!(
                    "`plot` takes no PETSc options (got {})",
                    petsc_options.join(" ")
                );
            }
            let written = mphflow::output::plot_run(&run_dir, out.as_deref())?;
            println!("{}", written.display());
            Ok(())
        }
        Command::Check { scene, set, strict } => {
            if !petsc_options.is_empty() {
                anyhow::bail!(
                    "`check` takes no PETSc options (got {})",
                    petsc_options.join(" ")
                );
            }
            let s = load(&scene, &set)?;
            let report = mphflow::check::check(&s);
            print!("{}", report.text);
            if strict {
                refuse_warnings(&scene, &report.warnings)?;
            }
            Ok(())
        }
        Command::Bench {
            scene,
            steps,
            set,
            strategies,
            csv,
            formulation,
        } => {
            let mut s = load(&scene, &set)?;
            if let Some(f) = &formulation {
                s.solver.formulation = Some(
                    toml::Value::String(f.clone())
                        .try_into()
                        .with_context(|| format!("--formulation {f}: write velocity or mixed"))?,
                );
            }
            let strategies = if strategies.is_empty() {
                mphflow::bench::Strategy::defaults()
            } else {
                strategies
                    .iter()
                    .map(|s| mphflow::bench::Strategy::parse(s))
                    .collect::<Result<Vec<_>>>()?
            };
            eprintln!(
                "mphflow bench: {} steps of {} per strategy, rtol {}",
                steps,
                scene.display(),
                s.solver.rtol
            );
            let show = |r: &mphflow::bench::BenchRow| match &r.error {
                Some(e) => eprintln!("  {:<16} failed: {e}", r.name),
                None => eprintln!(
                    "  {:<16} {:>8.1} its/step {:>9.4} s solve/step {:>9.4} s/step \
                     ({:.2} steps/s)  x{:.2}",
                    r.name,
                    r.iterations,
                    r.solve_seconds,
                    r.step_seconds,
                    1.0 / r.step_seconds,
                    r.ratio
                ),
            };
            let rows = match s.dim {
                2 => mphflow::bench::bench::<2>(&s, steps, &strategies, show),
                _ => mphflow::bench::bench::<3>(&s, steps, &strategies, show),
            };
            print!("{}", mphflow::bench::markdown(&rows));
            print!("\n{}", mphflow::bench::stage_markdown(&rows));
            if let Some(path) = csv {
                let mut w = csv::Writer::from_path(&path)
                    .with_context(|| format!("creating {}", path.display()))?;
                w.write_record([
                    "strategy",
                    "ksp_pc",
                    "iterations_per_step",
                    "inner_iterations_per_step",
                    "solve_seconds_per_step",
                    "seconds_per_step",
                    "ratio",
                    "error",
                ])?;
                for r in &rows {
                    w.write_record([
                        r.name.clone(),
                        r.method.clone(),
                        r.iterations.to_string(),
                        r.inner_iterations.to_string(),
                        r.solve_seconds.to_string(),
                        r.step_seconds.to_string(),
                        r.ratio.to_string(),
                        r.error.clone().unwrap_or_default(),
                    ])?;
                }
                w.flush()?;
            }
            finish_petsc(
                cfg!(feature = "petsc")
                    && strategies
                        .iter()
                        .any(|s| !s.is_native() || s.options.contains("pressure-schur")),
                true,
            );
            Ok(())
        }
        Command::Validate {
            cases,
            all,
            quick,
            full,
            out,
            solver,
            set,
            list,
        } => {
            use mphflow::validate;
            if list {
                for c in validate::cases::registry() {
                    let q = if c.in_quick_set { "quick" } else { "full only" };
                    println!("{:<18} {:<10} {}", c.name, q, c.title);
                }
                return Ok(());
            }
            let level = if all || (full && !quick) {
                validate::Level::Full
            } else {
                validate::Level::Quick
            };
            let opts = validate::ValidateOptions {
                level,
                solver: solver.clone(),
                overrides: set,
                progress: std::io::stderr().is_terminal(),
            };
            // The commit is taken before the runs, so later commits cannot relabel the report.
            let commit = validate::source_commit();
            let results = validate::run_cases(&cases, &opts, |done| {
                validate::write_report(&out, done, &opts, &commit)
            })?;
            for r in &results {
                eprintln!(
                    "  {:<18} {:<5} {:>7.1} s  {}",
                    r.name,
                    if r.passes() { "pass" } else { "FAIL" },
                    r.wall_seconds,
                    r.resolution
                );
            }
            finish_petsc(solver.as_deref() == Some("petsc"), true);
            let failed = results.iter().filter(|r| !r.passes()).count();
            anyhow::ensure!(
                failed == 0,
                "{failed} of {} validation cases failed; see {}",
                results.len(),
                out.join("report.md").display()
            );
            eprintln!(
                "all {} cases pass; report in {}",
                results.len(),
                out.join("report.md").display()
            );
            Ok(())
        }
        Command::Stability {
            quick,
            out,
            steps,
            scene,
            set,
            backend,
            quiet,
        } => {
            let scene = scene.unwrap_or_else(mphflow::stability::default_scene_path);
            let mut opts = if quick {
                mphflow::stability::StabilityOptions::quick(scene)
            } else {
                mphflow::stability::StabilityOptions::full(scene)
            };
            opts.overrides.extend(set);
            if let Some(n) = steps {
                opts.steps = n;
            }
            opts.backends = match backend {
                None => mphflow::stability::available_backends(),
                Some(BackendChoice::Native) => vec!["native".into()],
                Some(BackendChoice::Petsc) => vec!["petsc".into()],
                Some(BackendChoice::Both) => vec!["native".into(), "petsc".into()],
            };
            opts.petsc_options = petsc_options;
            opts.progress = !quiet && std::io::stderr().is_terminal();
            let uses_petsc = opts.backends.iter().any(|b| b == "petsc");
            let result = stability(&opts, &out, quiet);
            finish_petsc(cfg!(feature = "petsc") && uses_petsc, true);
            result
        }
        Command::Run {
            scene,
            out,
            resume,
            checkpoint_every,
            end_time,
            mut set,
            solver,
            formulation,
            pc_lag,
            dump_system,
            quiet,
            force,
            strict,
        } => {
            if let Some(t) = end_time {
                set.push(format!("end_time={t}"));
            }
            if let Some(t) = checkpoint_every {
                set.push(format!("output.checkpoint_every={t}"));
            }
            if let Some(b) = &solver {
                set.push(format!("solver.backend=\"{b}\""));
            }
            if let Some(f) = &formulation {
                set.push(format!("solver.formulation=\"{f}\""));
            }
            if let Some(n) = pc_lag {
                set.push(format!("solver.petsc.pc_lag={n}"));
            }
            let out = resume.clone().or(out).unwrap_or_else(|| {
                PathBuf::from("runs").join(
                    scene
                        .as_deref()
                        .and_then(|p| p.file_stem())
                        .map(|s| s.to_string_lossy().into_owned())
                        .unwrap_or_else(|| "run".into()),
                )
            });
            // The scene is checked before the folder is touched; the folder is locked before
            // its checkpoint is chosen, so no other process can change it meanwhile.
            let given = match &scene {
                Some(path) => Some(load(path, &set)?),
                None => None,
            };
            let (folder, s, checkpoint, warnings) = match &resume {
                Some(dir) => {
                    if !dir.is_dir() {
                        // the checkpoint module names what is wrong with DIR
                        mphflow::checkpoint::latest(dir)?;
                    }
                    let folder = RunFolder::lock(dir)?;
                    let (ck, warnings) = folder.latest_checkpoint()?;
                    for w in warnings {
                        eprintln!("mphflow: warning: skipping a damaged checkpoint: {w}");
                    }
                    let s = match given {
                        Some(s) => s,
                        None => Scene::from_toml_str(
                            &ck.header.scene,
                            &format!("the scene of {}", ck.path.display()),
                            &set,
                        )?,
                    };
                    ck.check_scene(&s)?;
                    let warnings = start_warnings(&s, dir, strict)?;
                    (folder, s, Some(ck), warnings)
                }
                None => {
                    let s = given.expect("clap requires SCENE without --resume");
                    let warnings = start_warnings(&s, scene.as_deref().unwrap_or(&out), strict)?;
                    (RunFolder::claim_fresh(&out, force)?, s, None, warnings)
                }
            };
            for w in &warnings {
                eprintln!("mphflow: warning: {w}");
            }
            // a resumed run reuses the first run's PETSc options unless new ones are given
            let petsc_options = match &checkpoint {
                Some(ck) if petsc_options.is_empty() => ck.header.petsc_options.clone(),
                _ => petsc_options,
            };
            let uses_petsc = s.solver.uses_petsc();
            // PETSc's own SIGINT/SIGTERM handler would abort before the checkpoint
            let mut petsc_init = petsc_options.clone();
            if uses_petsc && !petsc_init.iter().any(|o| o == "-no_signal_handler") {
                petsc_init.insert(0, "-no_signal_handler".into());
            }
            let solver = mphflow::solver::solver_for_scene(
                &s.solver,
                if uses_petsc {
                    &petsc_init
                } else {
                    &petsc_options
                },
            )
            .context("setting up the linear solver")?;
            let stop = StopSignals::register(out.clone())?;
            let opts = RunOptions {
                out,
                progress: !quiet && std::io::stderr().is_terminal(),
                verbose: !quiet,
                dump_steps: dump_system.clone(),
                force,
                resume: checkpoint,
                stop: Some(stop.flag()),
                petsc_options: petsc_options.clone(),
                folder: Some(Arc::new(folder)),
            };
            let scene_path = scene
                .as_deref()
                .map(|p| p.display().to_string())
                .unwrap_or_else(|| opts.out.join("scene.resolved.toml").display().to_string());
            let result = if dump_system.is_empty() {
                run(s, solver, &opts, None)
            } else {
                let mut dump = system_dumper(scene_path, uses_petsc, &petsc_options)?;
                run(s, solver, &opts, Some(&mut *dump))
            };
            finish_petsc(uses_petsc || !dump_system.is_empty(), quiet);
            result.map(|_| ())
        }
    }
}

/// The stop signals of `mphflow run`. SIGINT, SIGTERM and SIGHUP (a closed terminal or ssh
/// connection) set the stop flag to the signal, which the run loop checks after each step; a
/// second one exits at once with 128 + signal, after printing what the folder keeps. SIGXFSZ
/// (a file-size limit, `ulimit -f`) is ignored, so the write that hit the limit fails with an
/// error the run reports, after writing a checkpoint if one still fits.
struct StopSignals {
    flag: Arc<AtomicUsize>,
}

impl StopSignals {
    fn register(out: PathBuf) -> Result<Self> {
        use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
        // SAFETY: setting a signal's disposition to SIG_IGN installs no handler code.
        #[cfg(unix)]
        unsafe {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
        }
        let flag = Arc::new(AtomicUsize::new(0));
        let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP])
            .context("installing the signal handlers")?;
        let seen = flag.clone();
        std::thread::Builder::new()
            .name("stop-signals".into())
            .spawn(move || {
                for sig in signals.forever() {
                    if seen.load(Ordering::SeqCst) == 0 {
                        seen.store(sig as usize, Ordering::SeqCst);
                        eprintln!(
                            "\nmphflow: {}: finishing the step, then writing a checkpoint (send it again to stop at once)",
                            signal_name(sig)
                        );
                        continue;
                    }
                    eprintln!(
                        "\nmphflow: second {}: stopping at once, without a new checkpoint. {}",
                        signal_name(sig),
                        kept(&out)
                    );
                    std::process::exit(128 + sig);
                }
            })
            .context("starting the signal thread")?;
        Ok(StopSignals { flag })
    }

    fn flag(&self) -> Arc<AtomicUsize> {
        self.flag.clone()
    }
}

fn signal_name(sig: i32) -> &'static str {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    match sig {
        SIGINT => "SIGINT",
        SIGTERM => "SIGTERM",
        SIGHUP => "SIGHUP",
        _ => "signal",
    }
}

/// What a run folder keeps, for a run that stops at once: its newest checkpoint and rows.
fn kept(out: &std::path::Path) -> String {
    let resume = format!("resume with `mphflow run --resume {}`", out.display());
    match mphflow::checkpoint::list(out).last() {
        Some((step, path)) => format!(
            "{} keeps checkpoint {} (step {step}); {resume}, which drops the rows and frames after it",
            out.display(),
            path.display()
        ),
        None => format!(
            "{} has no checkpoint yet; its frames and diagnostics.csv rows so far are readable",
            out.display()
        ),
    }
}

/// A progress bar of `n` runs that prints one line per finished run (plain lines when hidden).
fn runs_bar(n: usize, show: bool) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let b = indicatif::ProgressBar::new(n as u64);
    b.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} runs  {elapsed}  ETA {eta}")
            .expect("valid template"),
    );
    b
}

fn bar_line(bar: &indicatif::ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("  {line}");
    } else {
        bar.println(format!("  {line}"));
    }
    bar.inc(1);
}

/// `mphflow batch`: runs, summarises, fails if any scene failed.
fn batch(
    inputs: Vec<PathBuf>,
    jobs: Option<usize>,
    out: PathBuf,
    set: Vec<String>,
    solver: Option<String>,
    force: bool,
    petsc_options: Vec<String>,
) -> Result<()> {
    let scenes = mphflow::batch::expand_scenes(&inputs)?;
    let opts = mphflow::batch::BatchOptions {
        jobs: jobs.unwrap_or_else(mphflow::batch::default_jobs).max(1),
        scenes,
        out,
        set,
        solver,
        force,
        petsc_options,
        progress: std::io::stderr().is_terminal(),
    };
    eprintln!(
        "mphflow batch: {} scenes, {} at a time, into {}",
        opts.scenes.len(),
        opts.jobs.min(opts.scenes.len()),
        opts.out.display()
    );
    let bar = runs_bar(opts.scenes.len(), opts.progress);
    let rows =
        mphflow::batch::run_batch(&opts, |r| bar_line(&bar, mphflow::batch::progress_line(r)))?;
    bar.finish_and_clear();
    let files = mphflow::batch::write_summary(&opts.out, &rows)?;
    for f in &files {
        eprintln!("mphflow batch: wrote {}", f.display());
    }
    let failed: Vec<&str> = rows
        .iter()
        .filter(|r| !r.outcome.ok)
        .map(|r| r.name.as_str())
        .collect();
    anyhow::ensure!(
        failed.is_empty(),
        "{} of {} scenes failed ({}); see {} and the .log files beside it",
        failed.len(),
        rows.len(),
        failed.join(", "),
        files[0].display()
    );
    Ok(())
}

/// `mphflow sweep`: runs the grid, writes the report, fails if any run failed.
fn sweep(opts: &mphflow::sweep::SweepOptions) -> Result<()> {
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
    let bar = runs_bar(n, opts.progress);
    let report =
        mphflow::sweep::run_sweep(opts, |r| bar_line(&bar, mphflow::sweep::progress_line(r)))?;
    bar.finish_and_clear();
    let files = mphflow::sweep::write_report(&opts.out, &report)?;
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
