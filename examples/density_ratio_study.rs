//! Draws `docs/studies/density_ratio.png` from a `mphflow sweep` over `phase.gas.density` and
//! `strategy` on `cases/bubble_rise.toml`: mean solver iterations per step against the
//! liquid/gas density ratio, one line per strategy (the command is in docs/studies/density_ratio.md).
//!
//! `cargo run --release --example density_ratio_study -- SWEEP_CSV OUT.png`

use mphflow::output::plot::{write_charts, Chart, Series, SeriesStyle};
use std::path::Path;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(
        args.len() == 2,
        "usage: density_ratio_study SWEEP_CSV OUT.png"
    );
    let mut csv = csv::Reader::from_path(&args[0])?;
    let header = csv.headers()?.clone();
    let col = |name: &str| {
        header
            .iter()
            .position(|c| c == name)
            .ok_or_else(|| anyhow::anyhow!("{}: no column `{name}`", args[0]))
    };
    let (density, strategy, iterations) = (
        col("phase.gas.density")?,
        col("strategy")?,
        col("iterations_mean")?,
    );
    let mut series: Vec<Series> = Vec::new();
    for row in csv.records() {
        let row = row?;
        let ratio = 1000.0 / row[density].parse::<f64>()?;
        let point = (ratio.log10(), row[iterations].parse::<f64>()?);
        match series.iter_mut().find(|s| s.name == row[strategy]) {
            Some(s) => s.points.push(point),
            None => series.push(Series {
                name: row[strategy].to_string(),
                points: vec![point],
                style: SeriesStyle::Line,
            }),
        }
    }
    let chart = Chart {
        title: "bubble_rise, spacing 0.04, 20 steps: solver cost against density ratio".into(),
        x_label: "log10(ρ_liquid / ρ_gas)".into(),
        y_label: "iterations per step (mean)".into(),
        series,
    };
    write_charts(Path::new(&args[1]), &[chart]).map_err(anyhow::Error::msg)?;
    Ok(())
}
