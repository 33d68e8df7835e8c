//! `mphflow plot RUN_DIR`: a summary figure of a run folder's `diagnostics.csv`.
//!
//! Three stacked panels against time: the energies and the energy budget (method.md §7), linear
//! and angular momentum, and solver iterations per step. Columns are found by name, so any run
//! folder works, including ones written before the budget columns existed (those series are
//! then left out).

use super::plot::{write_charts, Chart, Series, SeriesStyle};
use crate::diagnostics::column;
use std::path::{Path, PathBuf};

/// Why a run folder could not be plotted.
#[derive(Debug, thiserror::Error)]
pub enum RunPlotError {
    /// The run folder does not exist.
    #[error("run folder {0} does not exist")]
    NoFolder(PathBuf),
    /// The folder has no `diagnostics.csv`.
    #[error("{0} not found; is the folder a run folder written by `mphflow run`?")]
    NoDiagnostics(PathBuf),
    /// The CSV could not be read or lacks what the plot needs.
    #[error("{path}: {message}")]
    Malformed { path: PathBuf, message: String },
    /// Drawing or writing the figure failed.
    #[error("{0}")]
    Write(String),
}

/// Columns every `diagnostics.csv` has.
fn required() -> Vec<String> {
    let mut c: Vec<String> = [
        column::TIME,
        column::KINETIC,
        column::ELASTIC,
        column::SURFACE,
        column::GRAVITY_POTENTIAL,
        column::TOTAL_H,
        column::SOLVER_ITERATIONS,
    ]
    .map(String::from)
    .to_vec();
    c.push(column::momentum(0));
    c
}

/// Columns of `diagnostics.csv` by name.
struct Table {
    path: PathBuf,
    names: Vec<String>,
    columns: Vec<Vec<f64>>,
}

impl Table {
    /// Reads the numeric columns `wanted` that exist (by name); text columns are skipped. At
    /// most `2 max_rows` rows are kept: every k-th row, k doubling as the file goes on, plus the
    /// last, so memory does not grow with the number of steps.
    fn read(path: &Path, wanted: &[String], max_rows: usize) -> Result<Table, RunPlotError> {
        let malformed = |message: String| RunPlotError::Malformed {
            path: path.to_path_buf(),
            message,
        };
        let mut reader = csv::Reader::from_path(path).map_err(|e| malformed(e.to_string()))?;
        let header = reader
            .headers()
            .map_err(|e| malformed(format!("cannot read the header: {e}")))?
            .clone();
        for name in required() {
            if !header.iter().any(|h| h == name) {
                return Err(malformed(format!(
                    "no column `{name}` (columns: {})",
                    header.iter().collect::<Vec<_>>().join(", ")
                )));
            }
        }
        let found: Vec<(String, usize)> = wanted
            .iter()
            .filter_map(|w| header.iter().position(|h| h == w).map(|i| (w.clone(), i)))
            .collect();
        let mut columns = vec![Vec::new(); found.len()];
        let max_rows = max_rows.max(1);
        let mut stride = 1usize;
        let mut last: Option<Vec<f64>> = None;
        for (row, record) in reader.records().enumerate() {
            let record = record.map_err(|e| malformed(e.to_string()))?;
            let line = record.position().map_or(0, |p| p.line());
            let mut values = Vec::with_capacity(found.len());
            for (name, i) in &found {
                let text = record.get(*i).unwrap_or("").trim();
                let value = text.parse::<f64>().map_err(|_| {
                    malformed(format!(
                        "line {line}: column `{name}`: `{text}` is not a number"
                    ))
                })?;
                values.push(value);
            }
            if row % stride == 0 {
                for (column, v) in columns.iter_mut().zip(&values) {
                    column.push(*v);
                }
                last = None;
                if columns.first().is_some_and(|c| c.len() >= 2 * max_rows) {
                    // keep every other kept row: rows 0, 2k, 4k, ...
                    for column in &mut columns {
                        let thinned: Vec<f64> = column.iter().step_by(2).copied().collect();
                        *column = thinned;
                    }
                    stride *= 2;
                }
            } else {
                last = Some(values);
            }
        }
        if let Some(values) = last {
            for (column, v) in columns.iter_mut().zip(values) {
                column.push(v);
            }
        }
        if columns.first().is_none_or(Vec::is_empty) {
            return Err(malformed("no data rows".into()));
        }
        Ok(Table {
            path: path.to_path_buf(),
            names: found.into_iter().map(|(n, _)| n).collect(),
            columns,
        })
    }

    fn get(&self, name: &str) -> Option<&[f64]> {
        self.names
            .iter()
            .position(|n| n == name)
            .map(|i| self.columns[i].as_slice())
    }

    fn require(&self, name: &str) -> &[f64] {
        self.get(name)
            .expect("required columns are checked on read")
    }
}

/// The three panels: energy, momentum, solver iterations.
fn charts(t: &Table) -> Vec<Chart> {
    let time = t.require(column::TIME);
    let series = |name: &str, y: &[f64], style| Series::from_xy(name, time, y, style);
    // potentials and H relative to the first row, so their changes share a scale with E_kin
    let h0 = t.require(column::TOTAL_H)[0];
    let shifted = |y: &[f64], by: f64| y.iter().map(|v| v - by).collect::<Vec<_>>();
    let gravity = t.require(column::GRAVITY_POTENTIAL);
    let mut energy = vec![
        series("kinetic", t.require(column::KINETIC), SeriesStyle::Line),
        series("elastic", t.require(column::ELASTIC), SeriesStyle::Line),
        series("surface", t.require(column::SURFACE), SeriesStyle::Line),
        series(
            "gravity potential - first",
            &shifted(gravity, gravity[0]),
            SeriesStyle::Line,
        ),
        series(
            "total H - first",
            &shifted(t.require(column::TOTAL_H), h0),
            SeriesStyle::Line,
        ),
    ];
    if let (Some(v), Some(b), Some(d), Some(w)) = (
        t.get(column::DISSIPATED_VISCOUS),
        t.get(column::DISSIPATED_BULK),
        t.get(column::DAMPING_NUMERICAL),
        t.get(column::WALL_WORK),
    ) {
        let dissipated: Vec<f64> = (0..v.len()).map(|i| v[i] + b[i] + d[i]).collect();
        energy.push(series(
            "dissipated (viscous + bulk + damping)",
            &dissipated,
            SeriesStyle::Dashed,
        ));
        energy.push(series("wall work", w, SeriesStyle::Dashed));
    }
    if let Some(budget) = t.get(column::ENERGY_BUDGET) {
        energy.push(series(
            "budget (H + dissipated - wall work) - first H",
            &shifted(budget, h0),
            SeriesStyle::Dashed,
        ));
    }
    let momentum = momentum_columns()
        .iter()
        .filter_map(|name| t.get(name).map(|y| series(name, y, SeriesStyle::Line)))
        .collect();
    vec![
        Chart {
            title: "Energy (method.md §7)".into(),
            x_label: "time [s]".into(),
            y_label: "energy [J]".into(),
            series: energy,
        },
        Chart {
            title: "Momentum of the fluid".into(),
            x_label: "time [s]".into(),
            y_label: "momentum, angular momentum".into(),
            series: momentum,
        },
        Chart {
            title: "Solver iterations per step".into(),
            x_label: "time [s]".into(),
            y_label: "iterations".into(),
            series: vec![series(
                "solver iterations",
                t.require(column::SOLVER_ITERATIONS),
                SeriesStyle::Markers,
            )],
        },
    ]
}

/// Rows plotted at most (about; see [`Table::read`]).
const MAX_ROWS: usize = 20_000;

/// Budget columns (absent in runs written before they existed).
const BUDGET: [&str; 5] = [
    column::DISSIPATED_VISCOUS,
    column::DISSIPATED_BULK,
    column::DAMPING_NUMERICAL,
    column::WALL_WORK,
    column::ENERGY_BUDGET,
];

/// The momentum columns a run may have (2D runs have x, y and the angular z).
fn momentum_columns() -> Vec<String> {
    (0..3)
        .map(column::momentum)
        .chain((0..3).map(column::angular_momentum))
        .collect()
}

/// Plots `run_dir/diagnostics.csv` to `out` (default `run_dir/summary.png`; `.png` or `.svg`)
/// and returns the path written.
pub fn plot_run(run_dir: &Path, out: Option<&Path>) -> Result<PathBuf, RunPlotError> {
    if !run_dir.is_dir() {
        return Err(RunPlotError::NoFolder(run_dir.to_path_buf()));
    }
    let csv = run_dir.join("diagnostics.csv");
    if !csv.is_file() {
        return Err(RunPlotError::NoDiagnostics(csv));
    }
    let mut wanted: Vec<String> = vec![];
    let budget = BUDGET.map(String::from);
    for name in required().iter().chain(&budget).chain(&momentum_columns()) {
        if !wanted.iter().any(|w| w == name) {
            wanted.push(name.to_string());
        }
    }
    let table = Table::read(&csv, &wanted, MAX_ROWS)?;
    let out = out.map_or_else(|| run_dir.join("summary.png"), Path::to_path_buf);
    write_charts(&out, &charts(&table))
        .map_err(|e| RunPlotError::Write(format!("plotting {}: {e}", table.path.display())))?;
    Ok(out)
}

/// Writes `run_dir/energy.svg` (kinetic energy, potential and H relative to the first row)
/// from `diagnostics.csv`, and returns its path; `None` for fewer than two rows.
pub fn plot_energy(run_dir: &Path) -> Result<Option<PathBuf>, RunPlotError> {
    let csv = run_dir.join("diagnostics.csv");
    let wanted: Vec<String> = required()[..6].to_vec();
    let t = match Table::read(&csv, &wanted, MAX_ROWS) {
        Ok(t) if t.require(column::TIME).len() >= 2 => t,
        Ok(_) => return Ok(None),
        Err(RunPlotError::Malformed { message, .. }) if message == "no data rows" => {
            return Ok(None)
        }
        Err(e) => return Err(e),
    };
    let potential: Vec<f64> = (0..t.require(column::TIME).len())
        .map(|i| {
            t.require(column::ELASTIC)[i]
                + t.require(column::SURFACE)[i]
                + t.require(column::GRAVITY_POTENTIAL)[i]
        })
        .collect();
    let relative = |y: &[f64]| y.iter().map(|v| v - y[0]).collect::<Vec<f64>>();
    let out = run_dir.join("energy.svg");
    super::plot_series(
        &out,
        "Energy budget (potential and H relative to step 1)",
        "time [s]",
        t.require(column::TIME),
        &[
            ("kinetic", t.require(column::KINETIC)),
            ("potential - U(1)", &relative(&potential)),
            ("H - H(1)", &relative(t.require(column::TOTAL_H))),
        ],
    )
    .map_err(|e| RunPlotError::Write(format!("writing {}: {e}", out.display())))?;
    Ok(Some(out))
}
