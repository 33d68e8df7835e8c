//! `mphflow bench`: the same scene stepped with several linear-solver strategies in one process,
//! reported as a table with each strategy's cost relative to the native CG baseline of the same
//! run (machines are shared and noisy: compare ratios, not seconds).

use crate::scene::Scene;
use crate::solver::solver_for_scene;
use crate::step::{Simulation, SimulationOptions};
use anyhow::{Context, Result};
use std::time::Instant;

/// A solver strategy: a name and PETSc options, or `native` for the native CG, optionally
/// followed by `[solver]` settings and PETSc options for its inner solve, e.g.
/// `native preconditioner=pressure-schur -schur_pc_type ml`.
#[derive(Debug, Clone)]
pub struct Strategy {
    /// Label in the table.
    pub name: String,
    /// `native [KEY=VALUE..] [-option value..]`, or PETSc options like
    /// `-ksp_type cg -pc_type gamg`.
    pub options: String,
}

impl Strategy {
    /// Parses `NAME=OPTIONS` (or `native`).
    pub fn parse(s: &str) -> Result<Strategy> {
        if s == "native" {
            return Ok(Strategy {
                name: "native".into(),
                options: "native".into(),
            });
        }
        let (name, options) = s.split_once('=').context("write a strategy as NAME=PETSC OPTIONS, e.g. \"cg+gamg=-ksp_type cg -pc_type gamg\", or `native`, or NAME=native KEY=VALUE.., e.g. \"schur=native preconditioner=pressure-schur\"")?;
        Ok(Strategy {
            name: name.trim().into(),
            options: options.trim().into(),
        })
    }

    /// The strategies of the "Choosing a solver" table of docs/solvers.md: the native ones, the PETSc
    /// default (the mixed formulation's fieldsplit) and the velocity form's PETSc strategies.
    pub fn defaults() -> Vec<Strategy> {
        [
            ("native", "native"),
            ("pressure-schur", PRESSURE_SCHUR),
            ("mixed fieldsplit", "formulation=mixed"),
            (
                "gmres+hypre",
                "formulation=velocity -ksp_type gmres -pc_type hypre",
            ),
            (
                "cg+hypre",
                "formulation=velocity -ksp_type cg -pc_type hypre",
            ),
            ("cg+gamg", "formulation=velocity -ksp_type cg -pc_type gamg"),
            (
                "cg+jacobi",
                "formulation=velocity -ksp_type cg -pc_type jacobi",
            ),
            (
                "cholesky+mumps",
                "formulation=velocity -pc_type cholesky -pc_factor_mat_solver_type mumps",
            ),
        ]
        .iter()
        .map(|(n, o)| Strategy {
            name: n.to_string(),
            options: o.to_string(),
        })
        .collect()
    }
}

/// The native CG with the pressure-Schur preconditioner (its inner solve PETSc's when built
/// with it).
pub const PRESSURE_SCHUR: &str = "native preconditioner=pressure-schur";

impl Strategy {
    /// True for the native CG (with or without settings).
    pub fn is_native(&self) -> bool {
        self.options == "native" || self.options.starts_with("native ")
    }

    /// The strategy's `KEY=VALUE` `[solver]` settings (e.g. `formulation=mixed`) and its PETSc
    /// option words (`-name [value]`; for a native strategy, those of the pressure-Schur inner
    /// solve).
    pub fn parts(&self) -> (Vec<String>, Vec<String>) {
        let (mut settings, mut petsc): (Vec<String>, Vec<String>) = (vec![], vec![]);
        let skip = usize::from(self.is_native());
        for w in self.options.split_whitespace().skip(skip) {
            let option_value = !w.contains('=')
                && !w.starts_with('-')
                && petsc.last().is_some_and(|p| p.starts_with('-'));
            if w.starts_with('-') || option_value {
                petsc.push(w.into());
            } else {
                settings.push(w.into());
            }
        }
        (settings, petsc)
    }
}

/// `solver` with `[solver]` keys set from `KEY=VALUE` words (a value that is not TOML is a
/// string, so `preconditioner=pressure-schur` needs no quotes); `pc_lag=N` sets
/// `[solver.petsc] pc_lag`.
fn with_settings(solver: &crate::scene::Solver, settings: &[&str]) -> Result<crate::scene::Solver> {
    let mut table = toml::Table::try_from(solver)?;
    for w in settings {
        let (key, value) = w
            .split_once('=')
            .with_context(|| format!("`{w}` is not KEY=VALUE"))?;
        let value = toml::from_str::<toml::Table>(&format!("v = {value}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.into()));
        if key == "pc_lag" {
            // `[solver.petsc] pc_lag`, the one `[solver.petsc]` key that is not a PETSc option
            let petsc = table
                .entry("petsc")
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            if let Some(petsc) = petsc.as_table_mut() {
                petsc.insert(key.into(), value);
            }
            continue;
        }
        table.insert(key.into(), value);
    }
    table
        .try_into()
        .context("unknown or mistyped [solver] key (see `mphflow check` for the scene format)")
}

/// Sets PETSc options given as command-line words; returns the names set.
#[cfg(feature = "petsc")]
fn set_petsc_words(words: &[&str]) -> Result<Vec<String>> {
    // any rank count: under mpirun, PETSc started before the strategies
    crate::solver::petsc::initialize_ranks(&[])?;
    let mut names = vec![];
    let mut i = 0;
    while i < words.len() {
        let name = words[i];
        let value = words
            .get(i + 1)
            .filter(|v| !v.starts_with('-') || v.parse::<f64>().is_ok())
            .copied();
        crate::solver::petsc::set_option(name, value)?;
        names.push(name.to_string());
        i += if value.is_some() { 2 } else { 1 };
    }
    Ok(names)
}

/// One row of the table.
#[derive(Debug, Clone)]
pub struct BenchRow {
    /// Strategy label.
    pub name: String,
    /// KSP / PC actually used.
    pub method: String,
    /// Mean iterations per step.
    pub iterations: f64,
    /// Mean inner iterations per step (pressure-Schur's solves with `S`).
    pub inner_iterations: f64,
    /// Mean solve seconds per step.
    pub solve_seconds: f64,
    /// Mean total seconds per step.
    pub step_seconds: f64,
    /// Mean seconds per step of each timed stage, in the order the step runs them.
    pub stage_seconds: Vec<(String, f64)>,
    /// `step_seconds` over the baseline's (first strategy).
    pub ratio: f64,
    /// Error, if the strategy failed.
    pub error: Option<String>,
}

/// The `[solver]` table of strategy `s` on `scene`, with its PETSc options set in PETSc's
/// database (their names returned, to clear them after the strategy).
fn settings_for(scene: &Scene, s: &Strategy) -> Result<(crate::scene::Solver, Vec<String>)> {
    let mut solver = scene.solver.clone();
    if s.is_native() {
        solver.backend = crate::solver::Backend::Native;
        solver.formulation = Some(crate::scene::Formulation::Velocity);
        let (settings, petsc) = s.parts();
        let settings: Vec<&str> = settings.iter().map(String::as_str).collect();
        let petsc: Vec<&str> = petsc.iter().map(String::as_str).collect();
        if !settings.is_empty() {
            solver = with_settings(&solver, &settings)
                .with_context(|| format!("strategy `{}`", s.name))?;
        }
        if petsc.is_empty() {
            #[cfg(feature = "petsc")]
            if solver.uses_petsc() {
                crate::solver::petsc::initialize_ranks(&[])?;
            }
            return Ok((solver, vec![]));
        }
        #[cfg(feature = "petsc")]
        {
            let names = set_petsc_words(&petsc)?;
            return Ok((solver, names));
        }
        #[cfg(not(feature = "petsc"))]
        anyhow::bail!(
            "strategy `{}` gives PETSc options; this build has only the native solver",
            s.name
        );
    }
    #[cfg(feature = "petsc")]
    {
        solver.backend = crate::solver::Backend::Petsc;
        let (settings, petsc) = s.parts();
        let settings: Vec<&str> = settings.iter().map(String::as_str).collect();
        if !settings.is_empty() {
            solver = with_settings(&solver, &settings)
                .with_context(|| format!("strategy `{}`", s.name))?;
        }
        let words: Vec<&str> = petsc.iter().map(String::as_str).collect();
        let names = set_petsc_words(&words)?;
        Ok((solver, names))
    }
    #[cfg(not(feature = "petsc"))]
    anyhow::bail!(
        "strategy `{}` needs PETSc; this build has only the native solver",
        s.name
    )
}

/// The simulation of strategy `s` on `scene`, with the names of the PETSc options it set.
/// Under MPI (`ranks`) each rank steps its share, and the rank solver of `s` solves it
/// ([`crate::parallel::step::RankSolver::for_scene`]: strategies that are not distributed yet
/// are refused by name).
fn simulation_for<const D: usize>(
    scene: &Scene,
    s: &Strategy,
    ranks: Option<&super::run::ranks::Ranks>,
) -> Result<(Simulation<D>, Vec<String>)> {
    let (settings, names) = settings_for(scene, s)?;
    let Some(r) = ranks else {
        let solver = solver_for_scene(&settings, &[])?;
        let sim = Simulation::<D>::new(scene.clone(), solver, SimulationOptions::default());
        return Ok((sim, names));
    };
    let built = (|| {
        let rank_solver = crate::parallel::step::RankSolver::for_scene(&settings)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let step_solver = crate::parallel::step::RankSolver::step_solver(&settings)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let mut scene = scene.clone();
        scene.solver = settings;
        let share = crate::parallel::step::RankShare::<D>::new(
            r.communicator(),
            crate::step::box_geometry(&scene),
            scene.r_max(),
            scene.phases.len(),
            rank_solver,
        );
        Simulation::<D>::distributed(
            scene,
            step_solver,
            SimulationOptions::default(),
            Box::new(share),
        )
        .map_err(|e| anyhow::anyhow!("{e}"))
    })();
    match r.agree(built) {
        Ok(sim) => Ok((sim, names)),
        Err(e) => {
            clear(&names);
            Err(e)
        }
    }
}

fn clear(names: &[String]) {
    #[cfg(feature = "petsc")]
    for n in names {
        let _ = crate::solver::petsc::clear_option(n);
    }
    #[cfg(not(feature = "petsc"))]
    let _ = names;
}

/// Steps `scene` `steps` times with each strategy (a fresh simulation each) and tabulates.
/// Under MPI (`ranks`), every rank steps its share of each strategy's run; the wall times are
/// each rank's own (the ranks meet every step), and rank 0 reports them.
pub fn bench<const D: usize>(
    scene: &Scene,
    steps: usize,
    strategies: &[Strategy],
    ranks: Option<&super::run::ranks::Ranks>,
    mut progress: impl FnMut(&BenchRow),
) -> Vec<BenchRow> {
    let mut rows: Vec<BenchRow> = vec![];
    for s in strategies {
        let mut row = BenchRow {
            name: s.name.clone(),
            method: String::new(),
            iterations: 0.0,
            inner_iterations: 0.0,
            solve_seconds: 0.0,
            step_seconds: 0.0,
            stage_seconds: vec![],
            ratio: f64::NAN,
            error: None,
        };
        match simulation_for::<D>(scene, s, ranks) {
            Err(e) => row.error = Some(format!("{e:#}")),
            Ok((mut sim, names)) => {
                let t = Instant::now();
                for _ in 0..steps {
                    match sim.step() {
                        Ok(r) => {
                            row.iterations += r.solve.iterations as f64;
                            row.inner_iterations += r.solve.inner_iterations as f64;
                            row.solve_seconds += r
                                .stage_seconds
                                .iter()
                                .filter(|s| s.0 == "solve")
                                .map(|s| s.1)
                                .sum::<f64>();
                            row.method = format!("{}+{}", r.solve.method, r.solve.preconditioner);
                            for (name, sec) in &r.stage_seconds {
                                match row.stage_seconds.iter_mut().find(|s| &s.0 == name) {
                                    Some(s) => s.1 += sec,
                                    None => row.stage_seconds.push((name.to_string(), *sec)),
                                }
                            }
                        }
                        Err(e) => {
                            row.error = Some(e.to_string());
                            break;
                        }
                    }
                }
                let n = sim.step.max(1) as f64;
                row.step_seconds = t.elapsed().as_secs_f64() / n;
                row.iterations /= n;
                row.inner_iterations /= n;
                row.stage_seconds.iter_mut().for_each(|s| s.1 /= n);
                row.solve_seconds /= n;
                drop(sim);
                clear(&names);
            }
        }
        if let Some(base) = rows.first() {
            row.ratio = row.step_seconds / base.step_seconds;
        } else {
            row.ratio = 1.0;
        }
        progress(&row);
        rows.push(row);
    }
    rows
}

/// The table as Markdown.
pub fn markdown(rows: &[BenchRow]) -> String {
    let mut s = String::from("| strategy | KSP+PC | iterations/step | inner its/step | solve s/step | total s/step | total vs first |\n|---|---|---|---|---|---|---|\n");
    for r in rows {
        match &r.error {
            Some(e) => {
                s += &format!(
                    "| {} | – | failed: {} | | | | |\n",
                    r.name,
                    e.replace('|', "/")
                )
            }
            None => {
                s += &format!(
                    "| {} | {} | {:.1} | {:.1} | {:.4} | {:.4} | {:.2} |\n",
                    r.name,
                    r.method,
                    r.iterations,
                    r.inner_iterations,
                    r.solve_seconds,
                    r.step_seconds,
                    r.ratio
                )
            }
        }
    }
    s
}

/// Seconds per step by stage (rows) and strategy (columns), as Markdown.
pub fn stage_markdown(rows: &[BenchRow]) -> String {
    let ok: Vec<&BenchRow> = rows.iter().filter(|r| r.error.is_none()).collect();
    let mut stages: Vec<&str> = vec![];
    for r in &ok {
        for (name, _) in &r.stage_seconds {
            if !stages.contains(&name.as_str()) {
                stages.push(name);
            }
        }
    }
    let mut s = String::from("| stage (s/step) |");
    for r in &ok {
        s += &format!(" {} |", r.name);
    }
    s += "\n|---|";
    s += &"---|".repeat(ok.len());
    s += "\n";
    for stage in stages {
        s += &format!("| {stage} |");
        for r in &ok {
            match r.stage_seconds.iter().find(|x| x.0 == stage) {
                Some((_, v)) => s += &format!(" {v:.4} |"),
                None => s += " – |",
            }
        }
        s += "\n";
    }
    s += "| **whole step** |";
    for r in &ok {
        s += &format!(" **{:.4}** |", r.step_seconds);
    }
    s + "\n"
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pc_lag_goes_to_the_petsc_table_and_other_keys_stay_in_solver() {
        let mut solver = crate::scene::Solver::default();
        solver.petsc.options = "-ksp_monitor".into();
        let s = with_settings(&solver, &["pc_lag=5", "rtol=1e-8"]).unwrap();
        assert_eq!(s.petsc.pc_lag, Some(5));
        assert_eq!(
            s.petsc.options, "-ksp_monitor",
            "the scene's options are kept"
        );
        assert_eq!(s.rtol, 1e-8);
        let e = with_settings(&solver, &["pc_lagg=5"]).unwrap_err();
        assert!(format!("{e:#}").contains("unknown"), "{e:#}");
    }
}

/// Writes the table as CSV (`mphflow bench --csv`).
pub fn write_csv(rows: &[BenchRow], path: &std::path::Path) -> Result<()> {
    let mut w =
        csv::Writer::from_path(path).with_context(|| format!("creating {}", path.display()))?;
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
    for r in rows {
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
    Ok(())
}

/// Arguments of `mphflow bench`.
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Scene file (TOML).
    scene: std::path::PathBuf,
    /// Steps per strategy.
    #[arg(long, default_value_t = 100)]
    steps: usize,
    /// Override a scene key, e.g. `--set spacing=0.04`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// A strategy `NAME=[formulation=mixed] PETSC OPTIONS`, `native`, or `NAME=native
    /// KEY=VALUE.. [-schur_..]` (e.g. `ps=native preconditioner=pressure-schur`,
    /// `fs=formulation=mixed -fieldsplit_p_pc_type gamg`; repeatable; default: the seven of
    /// docs/solvers.md and the mixed formulation's fieldsplit).
    #[arg(long = "strategy", value_name = "NAME=OPTIONS")]
    strategies: Vec<String>,
    /// Also write the table as CSV here.
    #[arg(long, value_name = "FILE")]
    csv: Option<std::path::PathBuf>,
    /// The system the PETSc strategies solve (a strategy's own `formulation=..` word wins);
    /// native strategies always solve the velocity system.
    #[arg(long, value_name = "velocity|mixed")]
    formulation: Option<String>,
}

/// Steps every strategy, prints the tables, writes the CSV. Under `mpirun`, PETSc and MPI
/// start first, every rank steps its share, and rank 0 prints and writes.
pub fn execute(a: BenchArgs) -> Result<()> {
    let ranks = super::run::start_ranks(&["-no_signal_handler".to_string()])?;
    let first = ranks
        .as_ref()
        .is_none_or(super::run::ranks::Ranks::is_first);
    let mut s = super::load(&a.scene, &a.set)?;
    if let Some(f) = &a.formulation {
        s.solver.formulation = Some(
            toml::Value::String(f.clone())
                .try_into()
                .with_context(|| format!("--formulation {f}: write velocity or mixed"))?,
        );
    }
    let strategies = if a.strategies.is_empty() {
        Strategy::defaults()
    } else {
        a.strategies
            .iter()
            .map(|s| Strategy::parse(s))
            .collect::<Result<Vec<_>>>()?
    };
    if first {
        eprintln!(
            "mphflow bench: {} steps of {} per strategy, rtol {}{}",
            a.steps,
            a.scene.display(),
            s.solver.rtol,
            ranks
                .as_ref()
                .map(|r| format!(", each split across {} MPI ranks", r.size()))
                .unwrap_or_default()
        );
    }
    let show = |r: &BenchRow| match &r.error {
        _ if !first => {}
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
        2 => bench::<2>(&s, a.steps, &strategies, ranks.as_ref(), show),
        _ => bench::<3>(&s, a.steps, &strategies, ranks.as_ref(), show),
    };
    let written = if first {
        print!("{}", markdown(&rows));
        print!("\n{}", stage_markdown(&rows));
        match &a.csv {
            Some(path) => write_csv(&rows, path),
            None => Ok(()),
        }
    } else {
        Ok(())
    };
    let written = super::run::ranks::agreed(ranks.as_ref(), written);
    super::finish_petsc(
        cfg!(feature = "petsc")
            && (ranks.is_some()
                || strategies
                    .iter()
                    .any(|s| !s.is_native() || s.options.contains("pressure-schur"))),
        true,
    );
    written
}
