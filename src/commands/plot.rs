//! `mphflow plot`: the summary figure of a run folder ([`crate::output::plot_run`]).

use anyhow::Result;
use std::path::PathBuf;

/// Arguments of `mphflow plot`.
#[derive(clap::Args, Debug)]
pub struct PlotArgs {
    /// Run folder written by `mphflow run`.
    run_dir: PathBuf,
    /// Figure to write (`.png` or `.svg`; default RUN_DIR/summary.png).
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
}

/// Writes the figure and prints its path.
pub fn execute(a: PlotArgs, petsc_options: &[String]) -> Result<()> {
    super::no_petsc_options("plot", petsc_options)?;
    let written = crate::output::plot_run(&a.run_dir, a.out.as_deref())?;
    println!("{}", written.display());
    Ok(())
}
