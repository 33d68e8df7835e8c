//! `mphflow`: the command-line front end, a dispatcher. Every command is a module of
//! `mphflow::commands`; all work happens in the library.

use clap::Parser;
use mphflow::commands::Command;
use std::process::ExitCode;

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
    let args: Vec<String> = std::env::args().collect();
    let (clap_args, petsc_options) = mphflow::solver::split_petsc_args(args);
    let cli = Cli::parse_from(clap_args);
    if let Some(why) = cli.command.refuse_mpi(mpi_launch_size()) {
        eprintln!("mphflow: error: {why}");
        return ExitCode::from(2);
    }
    if !matches!(cli.command, Command::Run(_)) {
        // `mphflow check x.toml | head`: end quietly, as other command-line tools do, instead
        // of panicking on the closed pipe. `run` keeps ignoring SIGPIPE: it prints no results to
        // stdout, and a closed terminal must not kill it before its checkpoint (SIGHUP does that).
        // SAFETY: restoring a signal's default disposition installs no handler code.
        #[cfg(unix)]
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    match cli.command.execute(petsc_options) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            if let Some(i) = e.downcast_ref::<mphflow::commands::run::Interrupted>() {
                eprintln!("mphflow: {e:#}");
                return ExitCode::from(128 + i.signal.clamp(0, 127) as u8);
            }
            eprintln!("mphflow: error: {e:#}");
            if e.downcast_ref::<mphflow::step::StepError>().is_some() {
                return ExitCode::from(EXIT_FAULT);
            }
            ExitCode::FAILURE
        }
    }
}
