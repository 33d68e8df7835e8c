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

/// Exit status of a run stopped at a fault of a step (after its checkpoint and frame).
const EXIT_FAULT: u8 = 3;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let (clap_args, petsc_options) = mphflow::solver::split_petsc_args(args);
    let cli = Cli::parse_from(clap_args);
    if let Some(why) = cli.command.refuse_mpi(mphflow::commands::mpi_launch_size()) {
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
            // under mpirun, rank 0 reports what every rank agreed on; the others exit quietly
            // with the same status
            let step = e.downcast_ref::<mphflow::step::StepError>();
            let agreed = mphflow::commands::run::ranks::failure_was_agreed()
                || matches!(step, Some(mphflow::step::StepError::OnRank { .. }))
                || e.downcast_ref::<mphflow::commands::run::Interrupted>()
                    .is_some();
            let quiet = agreed && mphflow::commands::mpi_launch_rank() > 0;
            if let Some(i) = e.downcast_ref::<mphflow::commands::run::Interrupted>() {
                if !quiet {
                    eprintln!("mphflow: {e:#}");
                }
                return ExitCode::from(128 + i.signal.clamp(0, 127) as u8);
            }
            if !quiet {
                eprintln!("mphflow: error: {e:#}");
            }
            if e.downcast_ref::<mphflow::step::StepError>().is_some() {
                return ExitCode::from(EXIT_FAULT);
            }
            ExitCode::FAILURE
        }
    }
}
