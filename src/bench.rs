//! `mphflow bench`: the same scene stepped with several linear-solver strategies in one process,
//! reported as a table with each strategy's cost relative to the native CG baseline of the same
//! run (machines are shared and noisy: compare ratios, not seconds).

use crate::scene::Scene;
use crate::simulation::{Simulation, SimulationOptions};
use crate::solver::{solver_for_scene, LinearSolver};
use anyhow::{Context, Result};
use std::time::Instant;

/// A solver strategy: a name and PETSc options (`native` for the native CG).
#[derive(Debug, Clone)]
pub struct Strategy {
    /// Label in the table.
    pub name: String,
    /// `native`, or PETSc options like `-ksp_type cg -pc_type gamg`.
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
        let (name, options) = s.split_once('=').context("write a strategy as NAME=PETSC OPTIONS, e.g. \"cg+gamg=-ksp_type cg -pc_type gamg\", or `native`")?;
        Ok(Strategy {
            name: name.trim().into(),
            options: options.trim().into(),
        })
    }

    /// The strategies of the README's "Choosing a solver" table.
    pub fn defaults() -> Vec<Strategy> {
        [
            ("native", "native"),
            ("gmres+hypre", ""),
            ("cg+hypre", "-ksp_type cg -pc_type hypre"),
            ("cg+gamg", "-ksp_type cg -pc_type gamg"),
            ("cg+jacobi", "-ksp_type cg -pc_type jacobi"),
            (
                "cholesky+mumps",
                "-pc_type cholesky -pc_factor_mat_solver_type mumps",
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

/// One row of the table.
#[derive(Debug, Clone)]
pub struct BenchRow {
    /// Strategy label.
    pub name: String,
    /// KSP / PC actually used.
    pub method: String,
    /// Mean iterations per step.
    pub iterations: f64,
    /// Mean solve seconds per step.
    pub solve_seconds: f64,
    /// Mean total seconds per step.
    pub step_seconds: f64,
    /// `step_seconds` over the baseline's (first strategy).
    pub ratio: f64,
    /// Error, if the strategy failed.
    pub error: Option<String>,
}

fn solver_for(scene: &Scene, s: &Strategy) -> Result<(Box<dyn LinearSolver>, Vec<String>)> {
    let mut solver = scene.solver.clone();
    if s.options == "native" {
        solver.backend = "native".into();
        return Ok((solver_for_scene(&solver, &[])?, vec![]));
    }
    #[cfg(feature = "petsc")]
    {
        solver.backend = "petsc".into();
        crate::solver::petsc::initialize(&[])?;
        let mut names = vec![];
        let words: Vec<&str> = s.options.split_whitespace().collect();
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
        Ok((solver_for_scene(&solver, &[])?, names))
    }
    #[cfg(not(feature = "petsc"))]
    anyhow::bail!(
        "strategy `{}` needs PETSc; this build has only the native solver",
        s.name
    )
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
pub fn bench<const D: usize>(
    scene: &Scene,
    steps: usize,
    strategies: &[Strategy],
    mut progress: impl FnMut(&BenchRow),
) -> Vec<BenchRow> {
    let mut rows: Vec<BenchRow> = vec![];
    for s in strategies {
        let mut row = BenchRow {
            name: s.name.clone(),
            method: String::new(),
            iterations: 0.0,
            solve_seconds: 0.0,
            step_seconds: 0.0,
            ratio: f64::NAN,
            error: None,
        };
        match solver_for(scene, s) {
            Err(e) => row.error = Some(format!("{e:#}")),
            Ok((solver, names)) => {
                let mut sim =
                    Simulation::<D>::new(scene.clone(), solver, SimulationOptions::default());
                let t = Instant::now();
                for _ in 0..steps {
                    match sim.step() {
                        Ok(r) => {
                            row.iterations += r.solve.iterations as f64;
                            row.solve_seconds += r
                                .stage_seconds
                                .iter()
                                .filter(|s| s.0 == "solve")
                                .map(|s| s.1)
                                .sum::<f64>();
                            row.method = format!("{}+{}", r.solve.method, r.solve.preconditioner);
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
    let mut s = String::from("| strategy | KSP+PC | iterations/step | solve s/step | total s/step | total vs first |\n|---|---|---|---|---|---|\n");
    for r in rows {
        match &r.error {
            Some(e) => {
                s += &format!(
                    "| {} | – | failed: {} | | | |\n",
                    r.name,
                    e.replace('|', "/")
                )
            }
            None => {
                s += &format!(
                    "| {} | {} | {:.1} | {:.4} | {:.4} | {:.2} |\n",
                    r.name, r.method, r.iterations, r.solve_seconds, r.step_seconds, r.ratio
                )
            }
        }
    }
    s
}
