//! Draws Study 4's plot (`docs/studies/preconditioners.png`) from its slice-1 `mphflow sweep`
//! over `spacing` × `phase.gas.density` × `strategy` on `cases/bubble_rise.toml`: seconds per
//! step and outer iterations per step (both log10) against the liquid/gas density ratio, one line per
//! strategy, one pair of charts per spacing (the commands are in docs/studies/preconditioners.md).
//!
//! `cargo run --release --example preconditioner_study -- SWEEP_CSV OUT.png`

use mphflow::output::plot::{write_charts, Chart, Series, SeriesStyle};
use std::path::Path;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(
        args.len() == 2,
        "usage: preconditioner_study SWEEP_CSV OUT.png"
    );
    let mut csv = csv::Reader::from_path(&args[0])?;
    let header = csv.headers()?.clone();
    let col = |name: &str| {
        header
            .iter()
            .position(|c| c == name)
            .ok_or_else(|| anyhow::anyhow!("{}: no column `{name}`", args[0]))
    };
    let (spacing, density, strategy, status) = (
        col("spacing")?,
        col("phase.gas.density")?,
        col("strategy")?,
        col("status")?,
    );
    let (seconds, iterations) = (col("seconds_per_step")?, col("iterations_mean")?);
    // (spacing, [seconds series, iteration series])
    let mut charts: Vec<(String, [Vec<Series>; 2])> = Vec::new();
    for row in csv.records() {
        let row = row?;
        if &row[status] != "ok" {
            continue;
        }
        let x = (1000.0 / row[density].parse::<f64>()?).log10();
        // log10 of both: the velocity form's strategies are 10-50× dearer than the rest
        let values = [
            row[seconds].parse::<f64>()?.log10(),
            row[iterations].parse::<f64>()?.max(1.0).log10(),
        ];
        let at = match charts.iter().position(|c| c.0 == row[spacing]) {
            Some(at) => at,
            None => {
                charts.push((row[spacing].to_string(), [vec![], vec![]]));
                charts.len() - 1
            }
        };
        for (k, v) in values.iter().enumerate() {
            let series = &mut charts[at].1[k];
            match series.iter_mut().find(|s| s.name == row[strategy]) {
                Some(s) => s.points.push((x, *v)),
                None => series.push(Series {
                    name: row[strategy].to_string(),
                    points: vec![(x, *v)],
                    style: SeriesStyle::Line,
                }),
            }
        }
    }
    let mut out = vec![];
    for (spacing, [secs, its]) in charts {
        out.push(Chart {
            title: format!("bubble_rise, spacing {spacing}: seconds per step"),
            x_label: "log10(ρ_liquid / ρ_gas)".into(),
            y_label: "log10(s/step), 20 steps, one run at a time".into(),
            series: secs,
        });
        out.push(Chart {
            title: format!("bubble_rise, spacing {spacing}: outer iterations"),
            x_label: "log10(ρ_liquid / ρ_gas)".into(),
            y_label: "log10(outer iterations per step, mean)".into(),
            series: its,
        });
    }
    write_charts(Path::new(&args[1]), &out).map_err(anyhow::Error::msg)?;
    Ok(())
}
