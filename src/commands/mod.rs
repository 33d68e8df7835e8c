//! The subcommands of the `mphflow` binary, one module each: its command-line arguments
//! (clap) and its `execute`, beside the library code only that command uses.
//!
//! * [`run`]: `mphflow run` (the run loop, signals, `--dump-system`).
//! * [`check`]: `mphflow check`; [`plot`]: `mphflow plot`.
//! * [`bench`](mod@bench): `mphflow bench` (solver strategies compared in one process).
//! * [`validate`]: `mphflow validate` (validation cases against references, with a report).
//! * [`stability`]: `mphflow stability` (density ratio × viscosity ratio matrix).
//! * [`batch`] and [`sweep`]: many runs as child processes (see [`child`]).
//!
//! A new command is one file here plus one variant of [`Command`].

pub mod batch;
pub mod bench;
pub mod check;
pub mod child;
pub mod plot;
pub mod run;
pub mod stability;
pub mod sweep;
pub mod validate;

use crate::scene::Scene;
use anyhow::Result;
use std::path::Path;

/// The subcommands. Their doc comments are the `--help` texts (`<scene stem>` is not HTML).
#[allow(rustdoc::invalid_html_tags)]
#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Validate a scene and print particle counts, active effects, memory, CFL and stability checks.
    Check(check::CheckArgs),
    /// Run a scene and write frames, diagnostics, timings and checkpoints into a run folder.
    ///
    /// A run folder belongs to one run: an existing one is refused unless --force (continue it
    /// with --resume), and a folder another process writes is refused with its PID.
    /// SIGINT/SIGTERM/SIGHUP finish the current step, write a checkpoint and the last frame and
    /// exit with status 130/143/129 (a second signal exits at once, saying what is kept); a
    /// fault (diverged or unconverged solve, non-finite value, particle out of the domain)
    /// writes a checkpoint and a frame of the last good step and exits with status 3; other
    /// errors (a full disk or file-size limit included) exit with 1.
    Run(run::RunArgs),
    /// Plot a run folder's diagnostics.csv: energies and budget, momentum, solver iterations.
    Plot(plot::PlotArgs),
    /// Step a scene with several solver strategies and print a cost table (ratios against the
    /// first strategy, measured in the same run), steps per second and seconds per stage.
    Bench(bench::BenchArgs),
    /// Run validation cases against published and analytical references and write a report
    /// (report.md, results.csv, one PNG per case); non-zero exit if any gated quantity fails.
    Validate(validate::ValidateArgs),
    /// Step a rising bubble over density ratios 1..10000 x viscosity ratios 1..100 (and both
    /// solver backends) and report, per cell, completion, speeds, energy rise, lost particles and
    /// solver iterations (stability.md, .csv, .png). Fails if any cell fails its criterion.
    Stability(stability::StabilityArgs),
    /// Run several scenes (a folder stands for its *.toml files) as separate processes, up to
    /// --jobs at a time, each into OUT/<scene stem>/; writes OUT/summary.md and summary.csv.
    /// PETSc options after the scenes (or after `--`) go to every run.
    Batch(batch::BatchArgs),
    /// Run one scene over the cartesian product of parameter values and solver strategies
    /// (`strategy` = native, gmres+hypre, cg+hypre, cg+gamg, cg+jacobi, cholesky+mumps or
    /// NAME=PETSC OPTIONS); writes sweep.csv, report.md (reference, errors, Pareto front) and plots.
    Sweep(sweep::SweepArgs),
}

/// Ranks of an MPI launch (`mpirun -n N`), from the launcher's environment.
pub fn mpi_launch_size() -> usize {
    launch_env(&["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_SIZE"]).unwrap_or(1)
}

/// This process's rank in an MPI launch (0 without one), from the launcher's environment.
pub fn mpi_launch_rank() -> usize {
    launch_env(&["OMPI_COMM_WORLD_RANK", "PMI_RANK", "PMIX_RANK"]).unwrap_or(0)
}

fn launch_env(names: &[&str]) -> Option<usize> {
    names
        .iter()
        .filter_map(|v| std::env::var(v).ok()?.parse().ok())
        .max()
}

/// The subcommands meant to run as several MPI ranks (issue 17); every other one refuses.
pub const MPI_COMMANDS: [&str; 2] = ["run", "bench"];

impl Command {
    /// The subcommand's name on the command line.
    pub fn name(&self) -> &'static str {
        match self {
            Command::Check(_) => "check",
            Command::Run(_) => "run",
            Command::Plot(_) => "plot",
            Command::Bench(_) => "bench",
            Command::Validate(_) => "validate",
            Command::Stability(_) => "stability",
            Command::Batch(_) => "batch",
            Command::Sweep(_) => "sweep",
        }
    }

    /// Why the command cannot start as `ranks` MPI ranks: `None` for one rank, and for the
    /// commands of [`MPI_COMMANDS`], which split their scene across the ranks.
    pub fn refuse_mpi(&self, ranks: usize) -> Option<String> {
        let name = self.name();
        if ranks <= 1 || MPI_COMMANDS.contains(&name) {
            return None;
        }
        Some(format!(
            "`{name}` does not run under MPI (started as {ranks} ranks); only `{}` are meant to. Start `{name}` as one process, without mpirun.",
            MPI_COMMANDS.join("` and `")
        ))
    }

    /// Runs the command; `petsc_options` are the PETSc options of the command line.
    pub fn execute(self, petsc_options: Vec<String>) -> Result<()> {
        match self {
            Command::Check(a) => check::execute(a, &petsc_options),
            Command::Run(a) => run::execute(a, petsc_options),
            Command::Plot(a) => plot::execute(a, &petsc_options),
            Command::Bench(a) => bench::execute(a),
            Command::Validate(a) => validate::execute(a),
            Command::Stability(a) => stability::execute(a, petsc_options),
            Command::Batch(a) => batch::execute(a, petsc_options),
            Command::Sweep(a) => sweep::execute(a, petsc_options),
        }
    }
}

/// Refuses PETSc options for a command that solves nothing.
fn no_petsc_options(command: &str, petsc_options: &[String]) -> Result<()> {
    anyhow::ensure!(
        petsc_options.is_empty(),
        "`{command}` takes no PETSc options (got {})",
        petsc_options.join(" ")
    );
    Ok(())
}

fn load(scene: &Path, set: &[String]) -> Result<Scene> {
    Ok(Scene::load(scene, set)?)
}

/// `--strict`: the check warnings of a scene as one error.
fn refuse_warnings(scene: &Path, warnings: &[String]) -> Result<()> {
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

/// Reports PETSc options nobody used (like `-options_left`) and finalises PETSc.
#[cfg(feature = "petsc")]
fn finish_petsc(used: bool, quiet: bool) {
    if !used {
        return;
    }
    // under mpirun every rank sees the same options: rank 0 reports them
    let report = mpi_launch_rank() == 0;
    match crate::solver::petsc::options_left() {
        Ok(_) if !report => {}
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
    if let Err(e) = crate::solver::petsc::finalize() {
        eprintln!("mphflow: warning: {e}");
    }
}

#[cfg(not(feature = "petsc"))]
fn finish_petsc(_used: bool, _quiet: bool) {}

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
