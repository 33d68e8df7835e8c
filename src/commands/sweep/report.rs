//! The sweep report: `sweep.csv`, `report.md` and the plots.

use super::*;

use crate::output::plot::{write_charts, Chart, Series, SeriesStyle};
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

/// The progress line of a finished run.
pub fn progress_line(r: &SweepRun) -> String {
    match r.reason() {
        Some(e) => format!("{:<40} FAILED  {e}", r.point.label),
        None => format!(
            "{:<40} ok      {} particles, {:.1} s, {:.4} s/step, {:.1} its/step",
            r.point.label,
            r.point.fluid_particles,
            r.wall_seconds(),
            r.seconds_per_step(),
            r.diagnostics
                .as_ref()
                .map_or(f64::NAN, |d| d.iterations_mean)
        ),
    }
}

fn num(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.6e}")
    } else {
        String::new()
    }
}

/// Writes `sweep.csv`, `report.md` and the plots into `dir`; returns the files written.
pub fn write_report(dir: &Path, report: &SweepReport) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let dim = report
        .runs
        .iter()
        .find_map(|r| r.observables.as_ref().map(|o| o.centroid.len()))
        .unwrap_or(0);
    let axes_xyz = ["x", "y", "z"];
    // Stage columns: the union over runs, in first-seen order.
    let mut stages: Vec<String> = vec![];
    for r in &report.runs {
        for (s, _) in r.diagnostics.iter().flat_map(|d| &d.stage_seconds) {
            if !stages.contains(s) {
                stages.push(s.clone());
            }
        }
    }
    // a varied `strategy` is the `strategy` column below, not a second one
    let axes: Vec<&String> = report.axes.iter().filter(|a| *a != STRATEGY_KEY).collect();
    let mut header: Vec<String> = vec!["run".into()];
    header.extend(axes.iter().map(|a| a.to_string()));
    header.extend(
        [
            "strategy",
            "ksp_pc",
            "status",
            "resolved_spacing",
            "resolved_dt",
            "resolved_rtol",
            "fluid_particles",
            "steps",
            "simulated_time",
            "wall_seconds",
            "step_seconds",
            "seconds_per_step",
        ]
        .map(String::from),
    );
    header.extend(stages.iter().map(|s| format!("seconds_{s}")));
    header.extend(
        [
            "iterations_mean",
            "iterations_max",
            "inner_iterations_mean",
            "peak_rss_mib",
        ]
        .map(String::from),
    );
    header.extend((0..dim).map(|k| format!("centroid_{}", axes_xyz[k])));
    header.extend((0..dim).map(|k| format!("mean_velocity_{}", axes_xyz[k])));
    header.extend(
        [
            "centroid_error",
            "velocity_error",
            "error",
            "reference",
            "pareto",
            "run_dir",
            "reason",
        ]
        .map(String::from),
    );
    let mut csv = csv::Writer::from_writer(Vec::new());
    csv.write_record(&header)?;
    for (i, r) in report.runs.iter().enumerate() {
        let d = r.diagnostics.clone().unwrap_or_default();
        let mut row: Vec<String> = vec![r.point.label.clone()];
        for a in &axes {
            row.push(
                r.point
                    .params
                    .iter()
                    .find(|(k, _)| k == *a)
                    .map(|(_, v)| v.clone())
                    .unwrap_or_default(),
            );
        }
        row.push(r.point.strategy.clone());
        row.push(d.method.clone());
        row.push(if r.ok() { "ok" } else { "failed" }.into());
        row.extend([r.point.spacing, r.point.dt, r.point.rtol].map(|v| format!("{v}")));
        row.push(r.point.fluid_particles.to_string());
        row.push(d.steps.to_string());
        row.push(format!("{}", d.time));
        row.push(num(r.wall_seconds()));
        row.push(num(d.step_seconds()));
        row.push(num(r.seconds_per_step()));
        for s in &stages {
            let v = d.stage_seconds.iter().find(|x| &x.0 == s).map(|x| x.1);
            row.push(v.map(num).unwrap_or_default());
        }
        row.push(format!("{:.3}", d.iterations_mean));
        row.push(d.iterations_max.to_string());
        row.push(format!("{:.3}", d.inner_iterations_mean));
        row.push(
            r.outcome
                .as_ref()
                .and_then(|o| o.peak_rss_kib)
                .map(|k| format!("{:.1}", k as f64 / 1024.0))
                .unwrap_or_default(),
        );
        for k in 0..dim {
            row.push(
                r.observables
                    .as_ref()
                    .map_or(String::new(), |o| num(o.centroid[k])),
            );
        }
        for k in 0..dim {
            row.push(
                r.observables
                    .as_ref()
                    .map_or(String::new(), |o| num(o.mean_velocity[k])),
            );
        }
        let e = r.errors;
        row.push(e.map_or(String::new(), |e| num(e.centroid)));
        row.push(e.map_or(String::new(), |e| num(e.velocity)));
        row.push(e.map_or(String::new(), |e| num(e.combined)));
        row.push((report.reference == Some(i)).to_string());
        row.push(r.pareto.to_string());
        row.push(r.point.run_dir.display().to_string());
        row.push(r.reason().unwrap_or_default());
        csv.write_record(&row)?;
    }
    let csv_bytes = csv.into_inner().context("writing sweep.csv")?;
    let mut files = vec![];
    let csv_path = dir.join("sweep.csv");
    crate::output::write_atomic(&csv_path, |f| std::io::Write::write_all(f, &csv_bytes))
        .with_context(|| format!("writing {}", csv_path.display()))?;
    files.push(csv_path);
    let (plots, notes) = write_plots(dir, report);
    files.extend(plots.iter().cloned());
    let md = markdown(report, &plots, &notes)?;
    let md_path = dir.join("report.md");
    crate::output::write_atomic(&md_path, |f| std::io::Write::write_all(f, md.as_bytes()))
        .with_context(|| format!("writing {}", md_path.display()))?;
    files.push(md_path);
    Ok(files)
}

fn params_text(p: &Point) -> String {
    p.params
        .iter()
        .map(|(k, v)| format!("{k}={v}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The unit of `error`.
fn unit(report: &SweepReport) -> &'static str {
    match report.mode {
        Reference::Finest => "m",
        Reference::Analytical => "relative",
    }
}

fn markdown(report: &SweepReport, plots: &[PathBuf], notes: &[String]) -> Result<String> {
    let mut md = String::new();
    let unit = unit(report);
    let n = report.runs.len();
    writeln!(md, "# mphflow sweep: {}\n", report.scene.display())?;
    writeln!(
        md,
        "{n} runs over {} ({} failed), {} at a time{}. Wall time is the whole `mphflow run` \
         process; s/step is the stepping time per step (the stage columns of `diagnostics.csv`).\n",
        report.axes.join(" × "),
        report.failed(),
        report.jobs,
        if report.jobs > 1 {
            " (concurrent runs share the machine: use --timing for timings to compare)"
        } else {
            ""
        }
    )?;
    match report.reference {
        None if report.mode == Reference::Analytical => writeln!(
            md,
            "**Reference:** the analytical hydrostatic pressure p = ρ g (H − y). **error** = the \
             rms over the fluid particles of |p − ρ g (H − y)| / (ρ g H) in each run's last \
             frame, H = the top particle row + l/2 (as E3 of `mphflow validate`); the centroid \
             and velocity errors do not apply.\n"
        )?,
        Some(r) => {
            let p = &report.runs[r].point;
            writeln!(
                md,
                "**Reference:** run `{}` ({}), the completed run with the smallest spacing ({}), \
                 then dt ({}), then solver.rtol ({}). **Observable:** the centroid c and mean \
                 velocity v of the lightest phase of the scene (`{}`) in each run's last frame. \
                 **error** = |c − c_ref| + T·|v − v_ref| (m), T = the reference's final time.\n",
                p.label,
                params_text(p),
                p.spacing,
                p.dt,
                p.rtol,
                report.phase
            )?;
        }
        None => writeln!(
            md,
            "**No run completed**, so there is no reference and no error.\n"
        )?,
    }
    writeln!(
        md,
        "| run | parameters | strategy (KSP+PC used) | status | particles | steps | wall (s) | s/step | its mean / max | peak MiB | centroid err (m) | velocity err (m/s) | error ({unit}) | |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    )?;
    for (i, r) in report.runs.iter().enumerate() {
        let d = r.diagnostics.clone().unwrap_or_default();
        let mark = match (report.reference == Some(i), r.pareto) {
            (true, true) => "reference, Pareto",
            (true, false) => "reference",
            (false, true) => "Pareto",
            _ => "",
        };
        let status = match r.reason() {
            None => "ok".to_string(),
            Some(e) => format!("**failed**: {}", e.replace('|', "/")),
        };
        let e = r.errors;
        let fmt = |v: Option<f64>| {
            v.filter(|v| v.is_finite())
                .map_or(String::new(), |v| format!("{v:.3e}"))
        };
        writeln!(
            md,
            "| {} | {} | {} ({}) | {status} | {} | {} | {:.2} | {:.4} | {:.1} / {} | {} | {} | {} | {} | {mark} |",
            r.point.index,
            params_text(&r.point),
            r.point.strategy,
            d.method,
            r.point.fluid_particles,
            d.steps,
            r.wall_seconds(),
            r.seconds_per_step(),
            d.iterations_mean,
            d.iterations_max,
            r.outcome
                .as_ref()
                .and_then(|o| o.peak_rss_kib)
                .map_or(String::new(), |k| format!("{:.0}", k as f64 / 1024.0)),
            fmt(e.map(|e| e.centroid)),
            fmt(e.map(|e| e.velocity)),
            fmt(e.map(|e| e.combined)),
        )?;
    }
    let front: Vec<&SweepRun> = {
        let mut f: Vec<&SweepRun> = report.runs.iter().filter(|r| r.pareto).collect();
        f.sort_by(|a, b| a.wall_seconds().total_cmp(&b.wall_seconds()));
        f
    };
    writeln!(
        md,
        "\n## Pareto-optimal runs (wall time against error)\n\nNo other run is both faster and \
         at least as accurate as these, fastest first:\n"
    )?;
    if front.is_empty() {
        writeln!(md, "none (no completed run has an error)")?;
    }
    for r in front {
        writeln!(
            md,
            "* run {} ({}, {}): {:.2} s, error {:.3e} {unit}",
            r.point.index,
            params_text(&r.point),
            r.point.strategy,
            r.wall_seconds(),
            r.errors.map_or(f64::NAN, |e| e.combined)
        )?;
    }
    writeln!(md, "\n## Plots\n")?;
    for p in plots {
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned());
        let name = name.unwrap_or_default();
        writeln!(md, "![{name}]({name})\n")?;
    }
    for n in notes {
        writeln!(md, "* {n}")?;
    }
    Ok(md)
}

/// Completed runs grouped by strategy, in first-seen order.
fn by_strategy(report: &SweepReport) -> Vec<(String, Vec<&SweepRun>)> {
    let mut groups: Vec<(String, Vec<&SweepRun>)> = vec![];
    for r in report.runs.iter().filter(|r| r.ok()) {
        match groups.iter_mut().find(|g| g.0 == r.point.strategy) {
            Some(g) => g.1.push(r),
            None => groups.push((r.point.strategy.clone(), vec![r])),
        }
    }
    groups
}

/// The three plots; a plot without data is skipped with a note instead.
fn write_plots(dir: &Path, report: &SweepReport) -> (Vec<PathBuf>, Vec<String>) {
    let mut written = vec![];
    let mut notes = vec![];
    let mut emit = |name: &str, chart: Option<Chart>| {
        let path = dir.join(name);
        match chart.map(|c| write_charts(&path, &[c])) {
            Some(Ok(())) => written.push(path),
            Some(Err(e)) => notes.push(format!("{name} not written: {e}")),
            None => notes.push(format!("{name} not written: no completed run to plot")),
        }
    };
    emit("error_vs_wall_time.png", error_chart(report));
    let groups = by_strategy(report);
    let iterations: Vec<Series> = groups
        .iter()
        .map(|(s, runs)| Series {
            name: s.clone(),
            points: runs
                .iter()
                .filter_map(|r| {
                    let d = r.diagnostics.as_ref()?;
                    Some((r.point.fluid_particles as f64, d.iterations_mean))
                })
                .collect(),
            style: SeriesStyle::Markers,
        })
        .collect();
    emit(
        "iterations_vs_particles.png",
        (!groups.is_empty()).then(|| Chart {
            title: "Solver iterations per step against particle count".into(),
            x_label: "fluid particles".into(),
            y_label: "mean iterations per step".into(),
            series: iterations,
        }),
    );
    let mut series = vec![];
    for (s, runs) in &groups {
        let pts: Vec<(f64, f64)> = runs
            .iter()
            .map(|r| (r.point.fluid_particles as f64, r.seconds_per_step()))
            .filter(|p| p.0 > 0.0 && p.1 > 0.0)
            .map(|p| (p.0.log10(), p.1.log10()))
            .collect();
        let fit = fit_line(&pts);
        let name = match fit {
            Some((k, _)) => format!("{s}: t/step ∝ N^{k:.2}"),
            None => format!("{s} (one particle count: no fit)"),
        };
        if let Some((k, b)) = fit {
            let lo = pts.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
            let hi = pts.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
            series.push(Series {
                name: format!("{s} fit"),
                points: vec![(lo, k * lo + b), (hi, k * hi + b)],
                style: SeriesStyle::Dashed,
            });
        }
        series.push(Series {
            name,
            points: pts,
            style: SeriesStyle::Markers,
        });
    }
    emit(
        "time_per_step_vs_particles.png",
        (!groups.is_empty()).then(|| Chart {
            title: "Time per step against particle count (log-log, fitted exponent)".into(),
            x_label: "log10 fluid particles".into(),
            y_label: "log10 s/step".into(),
            series,
        }),
    );
    (written, notes)
}

fn error_chart(report: &SweepReport) -> Option<Chart> {
    let pts: Vec<(f64, f64, bool)> = report
        .runs
        .iter()
        .filter_map(|r| Some((r.wall_seconds(), r.errors?.combined, r.pareto)))
        .filter(|p| p.0 > 0.0 && p.1.is_finite() && p.1 >= 0.0)
        .collect();
    if pts.is_empty() {
        return None;
    }
    // Log scale: errors of 0 (the reference) are drawn at a tenth of the smallest positive one.
    let min_pos = pts
        .iter()
        .map(|p| p.1)
        .filter(|e| *e > 0.0)
        .fold(f64::INFINITY, f64::min);
    let floor = if min_pos.is_finite() {
        min_pos / 10.0
    } else {
        1.0
    };
    let map = |p: &(f64, f64, bool)| (p.0.log10(), p.1.max(floor).log10());
    let all: Vec<(f64, f64)> = pts.iter().map(map).collect();
    let mut front: Vec<(f64, f64)> = pts.iter().filter(|p| p.2).map(map).collect();
    front.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut series = vec![Series {
        name: "runs".into(),
        points: all,
        style: SeriesStyle::Markers,
    }];
    if front.len() >= 2 {
        series.push(Series {
            name: "Pareto front".into(),
            points: front.clone(),
            style: SeriesStyle::Line,
        });
    }
    series.push(Series {
        name: "Pareto-optimal".into(),
        points: front,
        style: SeriesStyle::Markers,
    });
    let title = if pts.iter().any(|p| p.1 == 0.0) {
        format!("Error against wall time (log-log; error 0 drawn at {floor:.1e})")
    } else {
        "Error against wall time (log-log)".into()
    };
    Some(Chart {
        title,
        x_label: "log10 wall time [s]".into(),
        y_label: format!("log10 error [{}]", unit(report)),
        series,
    })
}
