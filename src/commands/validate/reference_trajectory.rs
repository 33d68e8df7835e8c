//! `reference_trajectory`: the published form of MPH-I (`[method] form = "published"`) against
//! its reference implementation's own trajectory of the seed bubble (issue 12).
//!
//! The reference's numbers (`cases/validation/reference_seed_bubble.csv`, every 2 ms to
//! t = 0.1 s; its header says how they were made) come from the scene of `cases/bubble_rise.toml`
//! at spacing 0.02, dt = 1e-4, its solver stopping at `‖r‖/‖b‖ < 1e-6`. This case runs the same
//! scene in the published form, solved by the native CG with the pressure-Schur preconditioner
//! to rtol 1e-6 on the true residual, and samples the state after exactly `round(t/Δt)` steps
//! (the kinetic energy grows about 2 % per step early on, so a step off would show). Gated at
//! every 10 ms: the gas centroid's rise within 5 % of the reference's rise plus 1e-6 m, and the
//! fluid's kinetic energy within 1 %. Reported (full set only): the same figures for mphflow's
//! default form. The quick set (CI) compares up to t = 0.03 s.

use super::{CaseOutcome, CaseRun, CaseRunOutput, Level, Quantity, Tolerance, ValidateOptions};
use crate::output::plot::{Chart, Series, SeriesStyle};
use anyhow::{Context, Result};

/// One row of the reference CSV.
#[derive(Debug, Clone, Copy)]
pub struct ReferenceRow {
    pub t: f64,
    pub gas_centroid_y: f64,
    pub kinetic_total: f64,
}

/// Reads the reference trajectory (lines starting with `#` are its header).
pub fn read_reference(path: &std::path::Path) -> Result<Vec<ReferenceRow>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading the reference trajectory {}", path.display()))?;
    let body: String = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| format!("{l}\n"))
        .collect();
    let mut r = csv::Reader::from_reader(body.as_bytes());
    let h = r.headers()?.clone();
    let col = |name: &str| {
        h.iter()
            .position(|c| c == name)
            .with_context(|| format!("{}: no column `{name}`", path.display()))
    };
    let (t, y, k) = (col("t")?, col("gas_centroid_y")?, col("kinetic_total")?);
    r.records()
        .map(|rec| {
            let rec = rec?;
            let num = |i: usize| -> Result<f64> {
                rec.get(i)
                    .unwrap_or("")
                    .trim()
                    .parse()
                    .with_context(|| format!("{}: a bad number in {rec:?}", path.display()))
            };
            Ok(ReferenceRow {
                t: num(t)?,
                gas_centroid_y: num(y)?,
                kinetic_total: num(k)?,
            })
        })
        .collect()
}

/// `(t, gas centroid y, kinetic energy)` of one form at the comparison steps.
struct Trajectory {
    samples: Vec<(f64, f64, f64)>,
    particles: usize,
    steps: usize,
}

/// Runs bubble_rise in `form` to the last comparison time, sampling after `round(t/Δt)` steps.
fn trajectory(form: &str, times: &[f64], opts: &ValidateOptions) -> Result<Trajectory> {
    let end = times.last().copied().unwrap_or(0.0);
    let overrides = [
        format!("method.form=\"{form}\""),
        format!("end_time={end}"),
        crate::solver::config::backend_override("native"),
        "solver.preconditioner=\"pressure-schur\"".into(),
        "solver.rtol=1e-6".into(),
    ];
    let o: Vec<&str> = overrides.iter().map(String::as_str).collect();
    let mut run = CaseRun::start("../bubble_rise.toml", &o, opts, &format!("bubble {form}"))?;
    let dt = run.sim.scene.dt;
    let gas = run
        .sim
        .scene
        .phases
        .iter()
        .position(|p| p.name == "gas")
        .context("bubble_rise has no phase `gas`")? as u16;
    let at: Vec<usize> = times.iter().map(|t| (t / dt).round() as usize).collect();
    let mut samples = vec![];
    run.run(|sim| {
        if at.contains(&sim.step) {
            let p = &sim.particles;
            let ys: Vec<f64> = (0..p.n_fluid)
                .filter(|&i| p.type_id[i] == gas)
                .map(|i| p.x[i][1])
                .collect();
            let y = ys.iter().sum::<f64>() / ys.len().max(1) as f64;
            samples.push((sim.time, y, sim.kinetic_energy()));
        }
    })?;
    Ok(Trajectory {
        samples,
        particles: run.sim.particles.len(),
        steps: run.steps,
    })
}

/// The validate case.
pub fn reference_trajectory(opts: &ValidateOptions) -> Result<CaseRunOutput> {
    let reference = read_reference(&super::cases_dir().join("reference_seed_bubble.csv"))?;
    let last = match opts.level {
        Level::Quick => 0.03,
        Level::Full => 0.1,
    };
    let times: Vec<f64> = (1..=10)
        .map(|k| 0.01 * k as f64)
        .filter(|t| *t <= last + 1e-9)
        .collect();
    let ref_at = |t: f64| {
        reference
            .iter()
            .find(|r| (r.t - t).abs() < 1e-9)
            .copied()
            .with_context(|| format!("the reference has no row at t = {t}"))
    };
    let y0 = ref_at(0.0)?.gas_centroid_y;
    let published = trajectory("published", &times, opts)?;
    // the default form is reported only: in the full set, to keep the CI set short
    let default = match opts.level {
        Level::Full => trajectory("mphflow", &times, opts)?,
        Level::Quick => Trajectory {
            samples: vec![],
            particles: 0,
            steps: 0,
        },
    };
    let mut quantities = vec![];
    let mut forms = vec![("published", &published, true)];
    if opts.level == Level::Full {
        forms.push(("mphflow", &default, false));
    }
    for (form, traj, tol) in forms {
        anyhow::ensure!(
            traj.samples.len() == times.len(),
            "the {form} run sampled {} of {} times",
            traj.samples.len(),
            times.len()
        );
        for (t, y, k) in &traj.samples {
            let r = ref_at((t * 100.0).round() / 100.0)?;
            let rise = r.gas_centroid_y - y0;
            let gate = |t: Tolerance| if tol { t } else { Tolerance::Report };
            quantities.push(Quantity::new(
                &format!("{form} rise of the gas centroid at t = {t:.2} s (m)"),
                rise,
                y - y0,
                gate(Tolerance::Absolute(0.05 * rise.abs() + 1e-6)),
            ));
            quantities.push(Quantity::new(
                &format!("{form} kinetic energy at t = {t:.2} s (J/m)"),
                r.kinetic_total,
                *k,
                gate(Tolerance::Relative(0.01)),
            ));
        }
    }
    let series = |name: &str, pts: Vec<(f64, f64)>, style| Series {
        name: name.into(),
        points: pts,
        style,
    };
    let reference_in = |f: &dyn Fn(&ReferenceRow) -> f64| -> Vec<(f64, f64)> {
        reference
            .iter()
            .filter(|r| r.t <= last + 1e-9)
            .map(|r| (r.t, f(r)))
            .collect()
    };
    let of = |traj: &Trajectory, f: &dyn Fn(&(f64, f64, f64)) -> f64| -> Vec<(f64, f64)> {
        traj.samples.iter().map(|s| (s.0, f(s))).collect()
    };
    let charts = vec![
        Chart {
            title: "Seed bubble: rise of the gas centroid".into(),
            x_label: "t (s)".into(),
            y_label: "y_c − y_c(0) (m)".into(),
            series: vec![
                series(
                    "reference implementation",
                    reference_in(&|r| r.gas_centroid_y - y0),
                    SeriesStyle::Line,
                ),
                series(
                    "mphflow, published form",
                    of(&published, &|s| s.1 - y0),
                    SeriesStyle::Markers,
                ),
                series(
                    "mphflow, default form",
                    of(&default, &|s| s.1 - y0),
                    SeriesStyle::Dashed,
                ),
            ],
        },
        Chart {
            title: "Seed bubble: kinetic energy".into(),
            x_label: "t (s)".into(),
            y_label: "E_kin (J/m)".into(),
            series: vec![
                series(
                    "reference implementation",
                    reference_in(&|r| r.kinetic_total),
                    SeriesStyle::Line,
                ),
                series(
                    "mphflow, published form",
                    of(&published, &|s| s.2),
                    SeriesStyle::Markers,
                ),
                series(
                    "mphflow, default form",
                    of(&default, &|s| s.2),
                    SeriesStyle::Dashed,
                ),
            ],
        },
    ];
    let outcome = CaseOutcome {
        quantities,
        charts,
        notes: vec![
            "bubble_rise (spacing 0.02, dt = 1e-4, density ratio 1000) in the published form against the reference implementation's output on the same scene (cases/validation/reference_seed_bubble.csv). Native CG with the pressure-Schur preconditioner to ‖r‖/‖b‖ ≤ 1e-6 on the true residual, as the reference stops; each state is taken after exactly round(t/Δt) steps. Gated: the published form's centroid rise within 5 % of the reference's rise + 1e-6 m, its kinetic energy within 1 %. The default form's figures are reported, to show how far mphflow's switches move the answer (at this water viscosity they barely show).".into(),
        ],
    };
    Ok(CaseRunOutput {
        resolution: format!(
            "l = 0.02 (25 particles per bubble diameter), to t = {last} s{}",
            if opts.level == Level::Full {
                ", both forms"
            } else {
                ", published form"
            }
        ),
        particles: published.particles,
        steps: published.steps + default.steps,
        outcome,
    })
}
