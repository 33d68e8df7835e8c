//! What a sweep measures: the reference run, errors, the Pareto front, fits.

use super::*;

use crate::diagnostics::Hydrostatic;
use anyhow::{Context, Result};
use std::path::Path;

/// The rms of `|p − ρ g (H − y)| / (ρ g H)` over the fluid (type 0) in a run's last frame.
pub fn hydrostatic_error(
    run_dir: &Path,
    rho: f64,
    g: f64,
    dim: usize,
    spacing: f64,
) -> Result<f64> {
    let frame = crate::commands::child::last_frame(run_dir)?;
    let data =
        crate::output::read_vtu(&frame).with_context(|| format!("reading {}", frame.display()))?;
    let get = |name: &str| {
        data.field(name)
            .with_context(|| format!("{} has no `{name}` field", frame.display()))
    };
    let (types, pressure) = match (&get("type")?.values, &get("pressure")?.values) {
        (crate::output::FieldData::I32(t), crate::output::FieldData::F64(p)) => (t, p),
        _ => anyhow::bail!("{}: unexpected type or pressure arrays", frame.display()),
    };
    let fluid: Vec<usize> = (0..data.points.len()).filter(|&i| types[i] == 0).collect();
    anyhow::ensure!(
        !fluid.is_empty(),
        "{} has no fluid particle",
        frame.display()
    );
    let y = |i: usize| data.points[i][dim - 1];
    let heights: Vec<f64> = fluid.iter().map(|&i| y(i)).collect();
    let pressure: Vec<f64> = fluid.iter().map(|&i| pressure[i]).collect();
    let (_, errors) = Hydrostatic { rho, g }.relative_errors(&heights, &pressure, spacing);
    Ok((errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt())
}

pub(super) fn distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

/// The completed run with the smallest (spacing, dt, rtol), first in grid order on ties.
pub fn finest(runs: &[SweepRun]) -> Option<usize> {
    runs.iter()
        .enumerate()
        .filter(|(_, r)| r.ok())
        .min_by(|(i, a), (j, b)| {
            let key = |r: &SweepRun| (r.point.spacing, r.point.dt, r.point.rtol);
            let (x, y) = (key(a), key(b));
            x.0.total_cmp(&y.0)
                .then(x.1.total_cmp(&y.1))
                .then(x.2.total_cmp(&y.2))
                .then(i.cmp(j))
        })
        .map(|(i, _)| i)
}

/// Indices of the points `(cost, error)` that no other point dominates (both finite; lower is
/// better in both), sorted by cost.
pub fn pareto_front(points: &[(f64, f64)]) -> Vec<usize> {
    let finite = |p: &(f64, f64)| p.0.is_finite() && p.1.is_finite();
    let mut front: Vec<usize> = (0..points.len())
        .filter(|&i| finite(&points[i]))
        .filter(|&i| {
            let (c, e) = points[i];
            !points
                .iter()
                .any(|q| finite(q) && q.0 <= c && q.1 <= e && (q.0 < c || q.1 < e))
        })
        .collect();
    front.sort_by(|&a, &b| points[a].0.total_cmp(&points[b].0));
    front
}

/// Least-squares slope and intercept of `y` on `x`; `None` with fewer than two distinct `x`.
pub fn fit_line(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    let n = points.len() as f64;
    if n < 2.0 {
        return None;
    }
    let mx = points.iter().map(|p| p.0).sum::<f64>() / n;
    let my = points.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    if sxx <= 1e-24 {
        return None;
    }
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let slope = sxy / sxx;
    Some((slope, my - slope * mx))
}
