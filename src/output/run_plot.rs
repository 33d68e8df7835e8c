//! `mphflow plot RUN_DIR`: a summary figure of a run folder's `diagnostics.csv`.
//!
//! Three stacked panels against time: the energies and the energy budget (method.md §7), linear
//! and angular momentum, and solver iterations per step. Columns are found by name, so any run
//! folder works, including ones written before the budget columns existed (those series are
//! then left out).

use super::plot::{write_charts, Chart, Series, SeriesStyle};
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
const REQUIRED: [&str; 8] = [
    "time",
    "kinetic",
    "elastic",
    "surface",
    "gravity_potential",
    "total_h",
    "solver_iterations",
    "momentum_x",
];

/// Columns of `diagnostics.csv` by name.
struct Table {
    path: PathBuf,
    names: Vec<String>,
    columns: Vec<Vec<f64>>,
}

impl Table {
    /// Reads the numeric columns `wanted` that exist (by name); text columns are skipped.
    fn read(path: &Path, wanted: &[String]) -> Result<Table, RunPlotError> {
        let malformed = |message: String| RunPlotError::Malformed {
            path: path.to_path_buf(),
            message,
        };
        let mut reader = csv::Reader::from_path(path).map_err(|e| malformed(e.to_string()))?;
        let header = reader
            .headers()
            .map_err(|e| malformed(format!("cannot read the header: {e}")))?
            .clone();
        for name in REQUIRED {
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
        for record in reader.records() {
            let record = record.map_err(|e| malformed(e.to_string()))?;
            let line = record.position().map_or(0, |p| p.line());
            for ((name, i), column) in found.iter().zip(&mut columns) {
                let text = record.get(*i).unwrap_or("").trim();
                let value = text.parse::<f64>().map_err(|_| {
                    malformed(format!(
                        "line {line}: column `{name}`: `{text}` is not a number"
                    ))
                })?;
                column.push(value);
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
    let time = t.require("time");
    let series = |name: &str, y: &[f64], style| Series::from_xy(name, time, y, style);
    // potentials and H relative to the first row, so their changes share a scale with E_kin
    let h0 = t.require("total_h")[0];
    let shifted = |y: &[f64], by: f64| y.iter().map(|v| v - by).collect::<Vec<_>>();
    let gravity = t.require("gravity_potential");
    let mut energy = vec![
        series("kinetic", t.require("kinetic"), SeriesStyle::Line),
        series("elastic", t.require("elastic"), SeriesStyle::Line),
        series("surface", t.require("surface"), SeriesStyle::Line),
        series(
            "gravity potential - first",
            &shifted(gravity, gravity[0]),
            SeriesStyle::Line,
        ),
        series(
            "total H - first",
            &shifted(t.require("total_h"), h0),
            SeriesStyle::Line,
        ),
    ];
    if let (Some(v), Some(b), Some(d), Some(w)) = (
        t.get("dissipated_viscous"),
        t.get("dissipated_bulk"),
        t.get("damping_numerical"),
        t.get("wall_work"),
    ) {
        let dissipated: Vec<f64> = (0..v.len()).map(|i| v[i] + b[i] + d[i]).collect();
        energy.push(series(
            "dissipated (viscous + bulk + damping)",
            &dissipated,
            SeriesStyle::Dashed,
        ));
        energy.push(series("wall work", w, SeriesStyle::Dashed));
    }
    if let Some(budget) = t.get("energy_budget") {
        energy.push(series(
            "budget (H + dissipated - wall work) - first H",
            &shifted(budget, h0),
            SeriesStyle::Dashed,
        ));
    }
    let momentum = MOMENTUM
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
                t.require("solver_iterations"),
                SeriesStyle::Markers,
            )],
        },
    ]
}

/// Budget columns (absent in runs written before they existed).
const BUDGET: [&str; 5] = [
    "dissipated_viscous",
    "dissipated_bulk",
    "damping_numerical",
    "wall_work",
    "energy_budget",
];

const MOMENTUM: [&str; 6] = [
    "momentum_x",
    "momentum_y",
    "momentum_z",
    "angular_momentum_x",
    "angular_momentum_y",
    "angular_momentum_z",
];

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
    for name in REQUIRED.iter().chain(&BUDGET).chain(&MOMENTUM) {
        if !wanted.iter().any(|w| w == name) {
            wanted.push(name.to_string());
        }
    }
    let table = Table::read(&csv, &wanted)?;
    let out = out.map_or_else(|| run_dir.join("summary.png"), Path::to_path_buf);
    write_charts(&out, &charts(&table))
        .map_err(|e| RunPlotError::Write(format!("plotting {}: {e}", table.path.display())))?;
    Ok(out)
}
