//! Draws `docs/studies/resolution_scaling.png` from `mphflow sweep` runs over `spacing` and
//! `strategy` (the commands are in docs/studies/resolution_scaling.md): time per step and solver
//! iterations per step against fluid particle count, log–log, one line per scene and strategy,
//! each labelled with its least-squares exponent; prints the exponents as a Markdown table.
//! For the pressure-Schur strategy the iterations drawn are the inner ones (its solves with
//! `S`), from `inner_iterations_mean` or, in older sweeps, from each run's `diagnostics.csv`.
//!
//! `cargo run --release --example scaling_study -- OUT.png LABEL[/NOTE]=SWEEP_CSV...`
//! (`NOTE` is appended to that file's series names, e.g. `bubble 2D/PETSc's AMG defaults`).

use mphflow::output::plot::{write_charts, Chart, Series, SeriesStyle};
use std::path::Path;

/// Points of one line: `(log10 x, log10 y)`.
type Points = Vec<(f64, f64)>;

/// Least-squares slope of `y` against `x`.
fn slope(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    let (mx, my) = points
        .iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x / n, b + y / n));
    let sxy: f64 = points.iter().map(|(x, y)| (x - mx) * (y - my)).sum();
    let sxx: f64 = points.iter().map(|(x, _)| (x - mx) * (x - mx)).sum();
    sxy / sxx
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(
        args.len() >= 2,
        "usage: scaling_study OUT.png LABEL=SWEEP_CSV..."
    );
    // (label, strategy) -> points (log10 particles, log10 s/step), (log10 particles, log10 its)
    let mut groups: Vec<(String, Points, Points)> = vec![];
    for spec in &args[1..] {
        let (label, path) = spec
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("`{spec}` is not LABEL=SWEEP_CSV"))?;
        let (label, note) = match label.split_once('/') {
            Some((l, n)) => (l, format!(" ({n})")),
            None => (label, String::new()),
        };
        let mut csv = csv::Reader::from_path(path)?;
        let header = csv.headers()?.clone();
        let col = |name: &str| {
            header
                .iter()
                .position(|c| c == name)
                .ok_or_else(|| anyhow::anyhow!("{path}: no column `{name}`"))
        };
        let (status, strategy, particles, seconds, iterations, run_dir) = (
            col("status")?,
            col("strategy")?,
            col("fluid_particles")?,
            col("seconds_per_step")?,
            col("iterations_mean")?,
            col("run_dir")?,
        );
        let inner = col("inner_iterations_mean").ok();
        for row in csv.records() {
            let row = row?;
            if &row[status] != "ok" {
                continue;
            }
            let n: f64 = row[particles].parse()?;
            let s: f64 = row[seconds].parse()?;
            let mut its: f64 = row[iterations].parse()?;
            let inner_its = match inner {
                Some(c) => row[c].parse()?,
                None => mphflow::commands::child::read_diagnostics(Path::new(&row[run_dir]))
                    .map_or(0.0, |d| d.inner_iterations_mean),
            };
            let mut name = format!("{label} {}", &row[strategy]);
            if inner_its > 0.0 {
                its = inner_its;
                name += " (inner)";
            }
            name += &note;
            let entry = match groups.iter_mut().position(|g| g.0 == name) {
                Some(i) => &mut groups[i],
                None => {
                    groups.push((name, vec![], vec![]));
                    groups.last_mut().expect("just pushed")
                }
            };
            entry.1.push((n.log10(), s.log10()));
            entry.2.push((n.log10(), its.max(1.0).log10()));
        }
    }
    println!("| scene, strategy | points | particles | time/step exponent | iterations exponent |");
    println!("|---|---|---|---|---|");
    for (name, t, i) in &groups {
        let (pt, pi) = if t.len() >= 2 {
            (format!("{:.2}", slope(t)), format!("{:.2}", slope(i)))
        } else {
            ("–".into(), "–".into())
        };
        let range = format!(
            "{:.0}–{:.0}",
            10f64.powf(t.first().map_or(0.0, |p| p.0)),
            10f64.powf(t.last().map_or(0.0, |p| p.0))
        );
        println!("| {name} | {} | {range} | {pt} | {pi} |", t.len());
    }
    let mut labels: Vec<&str> = vec![];
    for spec in &args[1..] {
        let label = spec.split_once('=').map_or("", |s| s.0);
        let label = label.split_once('/').map_or(label, |s| s.0);
        if !labels.contains(&label) {
            labels.push(label);
        }
    }
    let mut charts = vec![];
    for label in labels {
        let mut time_series = vec![];
        let mut its_series = vec![];
        for (name, t, i) in groups
            .iter()
            .filter(|g| g.0.starts_with(&format!("{label} ")))
        {
            let short = &name[label.len() + 1..];
            let fits = t.len() >= 2;
            let style = if fits {
                SeriesStyle::Line
            } else {
                SeriesStyle::Markers
            };
            let p = |v: &[(f64, f64)]| {
                if fits {
                    format!(" (p = {:.2})", slope(v))
                } else {
                    String::new()
                }
            };
            time_series.push(Series {
                name: format!("{short}{}", p(t)),
                points: t.clone(),
                style,
            });
            its_series.push(Series {
                name: format!("{short}{}", p(i)),
                points: i.clone(),
                style,
            });
        }
        charts.push(Chart {
            title: format!("{label}: time per step against particle count"),
            x_label: "log10(fluid particles)".into(),
            y_label: "log10(seconds per step)".into(),
            series: time_series,
        });
        charts.push(Chart {
            title: format!("{label}: solver iterations per step"),
            x_label: "log10(fluid particles)".into(),
            y_label: "log10(iterations per step)".into(),
            series: its_series,
        });
    }
    write_charts(Path::new(&args[0]), &charts).map_err(anyhow::Error::msg)?;
    Ok(())
}
