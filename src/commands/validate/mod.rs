//! `mphflow validate`: named validation cases (validation.md) run in-process, each measured
//! quantity compared with its reference value and tolerance, and a report folder written:
//! `report.md` (the table, how each quantity is measured), `results.csv` and one PNG per case.
//!
//! Each case is a scene in `cases/validation/` plus a measurement in [`cases`]. A case has a
//! quick resolution (the CI set, `--quick`) and a full one (`--all`); the report says which ran.
//! Quantities are *gated* (their pass/fail sets the exit status) or *reported* (no reference
//! number exists, e.g. Hysing case 2).

pub mod cases;
pub mod measure;
pub mod reference_trajectory;

use crate::output::plot::{write_charts, Chart};
use crate::scene::Scene;
use crate::solver::solver_for_scene;
use crate::step::{Simulation, SimulationOptions};
use anyhow::{Context, Result};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// How a measured value is compared with its expected value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Tolerance {
    /// |measured − expected| ≤ value.
    Absolute(f64),
    /// |measured − expected| ≤ value·|expected|.
    Relative(f64),
    /// measured ≤ value (the expected value is the ideal, e.g. 0).
    AtMost(f64),
    /// No gate: reported only.
    Report,
}

impl Tolerance {
    fn passes(&self, expected: f64, measured: f64) -> bool {
        if !measured.is_finite() {
            return matches!(self, Tolerance::Report);
        }
        match *self {
            Tolerance::Absolute(t) => (measured - expected).abs() <= t,
            Tolerance::Relative(t) => (measured - expected).abs() <= t * expected.abs(),
            Tolerance::AtMost(t) => measured <= t,
            Tolerance::Report => true,
        }
    }

    fn describe(&self) -> String {
        match *self {
            Tolerance::Absolute(t) => format!("± {}", fmt_num(t)),
            Tolerance::Relative(t) => format!("± {} %", fmt_num(100.0 * t)),
            Tolerance::AtMost(t) => format!("≤ {}", fmt_num(t)),
            Tolerance::Report => "reported".into(),
        }
    }
}

/// One compared quantity.
#[derive(Clone, Debug)]
pub struct Quantity {
    /// Check id and name, e.g. "A1 v_c,max".
    pub name: String,
    pub expected: f64,
    pub measured: f64,
    pub tolerance: Tolerance,
}

impl Quantity {
    pub fn new(name: &str, expected: f64, measured: f64, tolerance: Tolerance) -> Quantity {
        Quantity {
            name: name.into(),
            expected,
            measured,
            tolerance,
        }
    }

    pub fn passes(&self) -> bool {
        self.tolerance.passes(self.expected, self.measured)
    }
}

/// What a case's run function returns.
pub struct CaseRunOutput {
    pub resolution: String,
    pub particles: usize,
    pub steps: usize,
    pub outcome: CaseOutcome,
}

/// What one case produced.
#[derive(Debug, Default)]
pub struct CaseOutcome {
    pub quantities: Vec<Quantity>,
    pub charts: Vec<Chart>,
    /// Measurement notes for the report (methods, sensitivity).
    pub notes: Vec<String>,
}

/// What one case run produced, with its cost.
#[derive(Debug)]
pub struct CaseResult {
    pub name: &'static str,
    pub title: &'static str,
    pub resolution: String,
    pub particles: usize,
    pub steps: usize,
    pub wall_seconds: f64,
    /// `Err`: the run failed (message), everything gated fails.
    pub outcome: std::result::Result<CaseOutcome, String>,
}

impl CaseResult {
    pub fn passes(&self) -> bool {
        self.outcome
            .as_ref()
            .is_ok_and(|o| o.quantities.iter().all(Quantity::passes))
    }
}

/// Resolution set.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Level {
    Quick,
    Full,
}

/// Settings shared by every case.
#[derive(Clone, Debug)]
pub struct ValidateOptions {
    pub level: Level,
    /// Overrides of the solver backend (`--solver`).
    pub solver: Option<String>,
    /// Extra `--set` overrides applied to every scene after the level's.
    pub overrides: Vec<String>,
    /// Progress bar on stderr.
    pub progress: bool,
}

/// The scene folder: `cases/validation/` next to the crate (or `MPHFLOW_CASES`).
pub fn cases_dir() -> PathBuf {
    std::env::var_os("MPHFLOW_CASES")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("cases"))
        .join("validation")
}

/// A 2D simulation of a case scene, stepped with a callback after each step.
pub struct CaseRun {
    pub sim: Simulation<2>,
    bar: Option<indicatif::ProgressBar>,
    pub steps: usize,
}

impl CaseRun {
    /// Loads `cases/validation/<file>` with the level's and the user's overrides.
    pub fn start(
        file: &str,
        level_overrides: &[&str],
        opts: &ValidateOptions,
        label: &str,
    ) -> Result<CaseRun> {
        let path = cases_dir().join(file);
        let mut o: Vec<String> = level_overrides.iter().map(|s| s.to_string()).collect();
        o.extend(opts.overrides.iter().cloned());
        if let Some(b) = &opts.solver {
            o.push(crate::solver::config::backend_override(b));
        }
        let scene = Scene::load(&path, &o)?;
        anyhow::ensure!(
            scene.dim == 2,
            "{}: validation cases are 2D",
            path.display()
        );
        let solver = solver_for_scene(&scene.solver, &[])?;
        let steps = scene.step_count();
        let bar = opts.progress.then(|| {
            let b = indicatif::ProgressBar::new(steps as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{prefix:>18} [{bar:30}] {pos}/{len} steps {elapsed}<{eta}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                .progress_chars("=> "),
            );
            b.set_prefix(label.to_string());
            b
        });
        Ok(CaseRun {
            sim: Simulation::<2>::new(scene, solver, SimulationOptions::default()),
            bar,
            steps,
        })
    }

    /// Steps to the scene's end time, calling `each` after every step (and once before the first).
    pub fn run(&mut self, mut each: impl FnMut(&Simulation<2>)) -> Result<()> {
        each(&self.sim);
        for _ in 0..self.steps {
            self.sim.step().map_err(|e| anyhow::anyhow!("{e}"))?;
            each(&self.sim);
            if let Some(b) = &self.bar {
                b.inc(1);
            }
        }
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
        Ok(())
    }

    pub fn spacing(&self) -> f64 {
        self.sim.scene.spacing
    }
}

/// Runs the named cases (all registered cases for an empty list) and returns their results.
/// `after_each` sees the results so far after every case (e.g. to rewrite the report, so a
/// long run that is stopped keeps what it finished).
pub fn run_cases(
    names: &[String],
    opts: &ValidateOptions,
    mut after_each: impl FnMut(&[CaseResult]) -> Result<()>,
) -> Result<Vec<CaseResult>> {
    let registry = cases::registry();
    let chosen: Vec<&cases::CaseSpec> = if names.is_empty() {
        registry
            .iter()
            .filter(|c| opts.level == Level::Full || c.in_quick_set)
            .collect()
    } else {
        names
            .iter()
            .map(|n| {
                registry.iter().find(|c| c.name == n).ok_or_else(|| {
                    anyhow::anyhow!(
                        "unknown validation case `{n}`; known: {}",
                        registry
                            .iter()
                            .map(|c| c.name)
                            .collect::<Vec<_>>()
                            .join(", ")
                    )
                })
            })
            .collect::<Result<_>>()?
    };
    let mut results = Vec::new();
    for case in chosen {
        if !opts.progress {
            eprintln!("validate: {} ({})", case.name, case.title);
        }
        let start = Instant::now();
        let run = (case.run)(opts);
        let wall_seconds = start.elapsed().as_secs_f64();
        let (resolution, particles, steps, outcome) = match run {
            Ok(r) => (r.resolution, r.particles, r.steps, Ok(r.outcome)),
            Err(e) => (String::new(), 0, 0, Err(format!("{e:#}"))),
        };
        results.push(CaseResult {
            name: case.name,
            title: case.title,
            resolution,
            particles,
            steps,
            wall_seconds,
            outcome,
        });
        after_each(&results)?;
    }
    Ok(results)
}

/// Writes `report.md`, `results.csv` and `<case>.png` into `dir` (created if needed).
pub fn write_report(
    dir: &Path,
    results: &[CaseResult],
    opts: &ValidateOptions,
    commit: &str,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut md = String::new();
    let level = match opts.level {
        Level::Quick => "quick (CI) resolutions",
        Level::Full => "full resolutions",
    };
    let passed = results.iter().filter(|r| r.passes()).count();
    writeln!(md, "# mphflow validation report\n")?;
    writeln!(
        md,
        "Produced by `mphflow validate` ({level}) from commit `{commit}`; {passed} of {} cases pass. \
         Reference values and tolerances: `shared/docs/validation.md` (check ids in the first column). \
         `reported` quantities have no reference number and do not gate.\n",
        results.len()
    )?;
    writeln!(
        md,
        "| case | quantity | expected | measured | tolerance | result | resolution | wall time |"
    )?;
    writeln!(md, "|---|---|---|---|---|---|---|---|")?;
    let mut csv = csv::Writer::from_writer(Vec::new());
    csv.write_record([
        "case",
        "quantity",
        "expected",
        "measured",
        "tolerance",
        "pass",
        "resolution",
        "particles",
        "steps",
        "wall_seconds",
    ])?;
    for r in results {
        let wall = format!("{:.1} s", r.wall_seconds);
        match &r.outcome {
            Err(e) => {
                writeln!(
                    md,
                    "| {} | run | completes | **failed**: {} | | FAIL | {} | {wall} |",
                    r.name,
                    e.replace('|', "/").replace('\n', " "),
                    r.resolution
                )?;
                csv.write_record([
                    r.name,
                    "run",
                    "completes",
                    "failed",
                    "",
                    "false",
                    &r.resolution,
                    &r.particles.to_string(),
                    &r.steps.to_string(),
                    &format!("{:.3}", r.wall_seconds),
                ])?;
            }
            Ok(o) => {
                for q in &o.quantities {
                    let verdict = match (q.tolerance, q.passes()) {
                        (Tolerance::Report, _) => "—",
                        (_, true) => "pass",
                        (_, false) => "**FAIL**",
                    };
                    let expected = if q.tolerance == Tolerance::Report && q.expected.is_nan() {
                        "—".into()
                    } else {
                        fmt_num(q.expected)
                    };
                    writeln!(
                        md,
                        "| {} | {} | {} | {} | {} | {} | {} | {wall} |",
                        r.name,
                        q.name.replace('|', "\\|"),
                        expected,
                        fmt_num(q.measured),
                        q.tolerance.describe(),
                        verdict,
                        r.resolution
                    )?;
                    csv.write_record([
                        r.name.to_string(),
                        q.name.clone(),
                        format!("{:e}", q.expected),
                        format!("{:e}", q.measured),
                        q.tolerance.describe(),
                        (q.tolerance == Tolerance::Report || q.passes()).to_string(),
                        r.resolution.clone(),
                        r.particles.to_string(),
                        r.steps.to_string(),
                        format!("{:.3}", r.wall_seconds),
                    ])?;
                }
            }
        }
    }
    writeln!(md, "\n## Cases\n")?;
    for r in results {
        writeln!(md, "### {}: {}\n", r.name, r.title)?;
        writeln!(
            md,
            "{} fluid and wall particles, {} steps, {:.1} s wall; resolution {}.\n",
            r.particles, r.steps, r.wall_seconds, r.resolution
        )?;
        if let Ok(o) = &r.outcome {
            for n in &o.notes {
                writeln!(md, "- {n}")?;
            }
            if !o.charts.is_empty() {
                let png = format!("{}.png", r.name);
                write_charts(&dir.join(&png), &o.charts)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", r.name))?;
                writeln!(md, "\n![{}]({png})\n", r.name)?;
            }
        }
        writeln!(md)?;
    }
    let csv_bytes = csv.into_inner().map_err(|e| anyhow::anyhow!("{e}"))?;
    std::fs::write(dir.join("results.csv"), csv_bytes)?;
    std::fs::write(dir.join("report.md"), md)?;
    Ok(())
}

/// `git describe`-style id of the source tree (`<hash>` or `<hash>-dirty`), or `unknown`.
pub fn source_commit() -> String {
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match git(&["rev-parse", "--short=12", "HEAD"]) {
        Some(h) => {
            let dirty = git(&["status", "--porcelain", "--untracked-files=no"])
                .is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{h}-dirty")
            } else {
                h
            }
        }
        None => "unknown".into(),
    }
}

/// Four significant digits, scientific outside [1e-3, 1e5).
pub fn fmt_num(v: f64) -> String {
    if v.is_nan() {
        return "NaN".into();
    }
    let a = v.abs();
    if a != 0.0 && !(1e-3..1e5).contains(&a) {
        format!("{v:.3e}")
    } else {
        let s = format!("{v:.4}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        if s.is_empty() || s == "-" {
            "0".into()
        } else {
            s.into()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tolerances_gate_as_documented() {
        assert!(Tolerance::Absolute(0.1).passes(1.0, 1.1 - 1e-12));
        assert!(!Tolerance::Absolute(0.1).passes(1.0, 1.2));
        assert!(Tolerance::Relative(0.03).passes(0.2417, 0.2489));
        assert!(!Tolerance::Relative(0.03).passes(0.2417, 0.25));
        assert!(Tolerance::AtMost(1e-3).passes(0.0, 5e-4));
        assert!(!Tolerance::AtMost(1e-3).passes(0.0, 2e-3));
        assert!(!Tolerance::Absolute(1.0).passes(0.0, f64::NAN));
        assert!(Tolerance::Report.passes(f64::NAN, f64::NAN));
        assert_eq!(fmt_num(0.24170), "0.2417");
        assert_eq!(fmt_num(2.0e-6), "2.000e-6");
        assert_eq!(fmt_num(0.0), "0");
    }
}

/// Arguments of `mphflow validate`.
#[derive(clap::Args, Debug)]
pub struct ValidateArgs {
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
}

/// Runs the cases, rewriting the report after each; fails if a gated quantity fails.
pub fn execute(a: ValidateArgs) -> Result<()> {
    use std::io::IsTerminal;
    if a.list {
        for c in cases::registry() {
            let q = if c.in_quick_set { "quick" } else { "full only" };
            println!("{:<18} {:<10} {}", c.name, q, c.title);
        }
        return Ok(());
    }
    let level = if a.all || (a.full && !a.quick) {
        Level::Full
    } else {
        Level::Quick
    };
    let opts = ValidateOptions {
        level,
        solver: a.solver.clone(),
        overrides: a.set,
        progress: std::io::stderr().is_terminal(),
    };
    // The commit is taken before the runs, so later commits cannot relabel the report.
    let commit = source_commit();
    let results = run_cases(&a.cases, &opts, |done| {
        write_report(&a.out, done, &opts, &commit)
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
    super::finish_petsc(
        a.solver.as_deref() == Some(crate::solver::Backend::Petsc.name()),
        true,
    );
    let failed = results.iter().filter(|r| !r.passes()).count();
    anyhow::ensure!(
        failed == 0,
        "{failed} of {} validation cases failed; see {}",
        results.len(),
        a.out.join("report.md").display()
    );
    eprintln!(
        "all {} cases pass; report in {}",
        results.len(),
        a.out.join("report.md").display()
    );
    Ok(())
}
