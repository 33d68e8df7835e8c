//! SVG line plots, e.g. kinetic, potential and total energy against time.
//!
//! Uses plotters' SVG backend without font features: text is written as SVG `<text>` elements
//! (rendered by the viewer), so no system fonts are needed.

use plotters::prelude::*;
use std::ops::Range;
use std::path::Path;

const WIDTH: u32 = 960;
const HEIGHT: u32 = 600;
const COLOURS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// Writes an SVG line plot of each `(name, y)` series against `x` to `path` (atomically).
///
/// Points where `x` or `y` is NaN or infinite are left out (the line breaks there). Errors,
/// never panics, on: no series, empty `x`, a series whose length differs from `x`, or no
/// finite point at all.
pub fn plot_series(
    path: &Path,
    title: &str,
    x_label: &str,
    x: &[f64],
    series: &[(&str, &[f64])],
) -> Result<(), String> {
    let svg = render(title, x_label, x, series)?;
    super::write_atomic(path, |w| std::io::Write::write_all(w, svg.as_bytes()))
        .map_err(|e| format!("writing {}: {e}", path.display()))
}

/// Finite-value runs of one series: each run is drawn as one polyline.
fn finite_runs(x: &[f64], y: &[f64]) -> Vec<Vec<(f64, f64)>> {
    let mut runs = Vec::new();
    let mut run = Vec::new();
    for (&a, &b) in x.iter().zip(y) {
        if a.is_finite() && b.is_finite() {
            run.push((a, b));
        } else if !run.is_empty() {
            runs.push(std::mem::take(&mut run));
        }
    }
    if !run.is_empty() {
        runs.push(run);
    }
    runs
}

/// A range covering `lo..hi` with a margin, never empty and with a finite span.
fn padded(lo: f64, hi: f64, margin: f64) -> Result<Range<f64>, String> {
    let span = hi - lo;
    if !span.is_finite() {
        return Err("data range too large to plot".into());
    }
    let pad = if span > 0.0 {
        span * margin
    } else {
        (lo.abs() * 0.05).max(1e-12)
    };
    let (a, b) = (lo - pad, hi + pad);
    if !(a.is_finite() && b.is_finite()) || a >= b {
        return Err("data range too large to plot".into());
    }
    Ok(a..b)
}

fn render(
    title: &str,
    x_label: &str,
    x: &[f64],
    series: &[(&str, &[f64])],
) -> Result<String, String> {
    if series.is_empty() {
        return Err("plot: no series given".into());
    }
    if x.is_empty() {
        return Err("plot: no x values".into());
    }
    if let Some((name, y)) = series.iter().find(|(_, y)| y.len() != x.len()) {
        return Err(format!(
            "plot: series '{name}' has {} values, x has {}",
            y.len(),
            x.len()
        ));
    }
    let runs: Vec<_> = series.iter().map(|(_, y)| finite_runs(x, y)).collect();
    let all = || runs.iter().flatten().flatten();
    if all().next().is_none() {
        return Err("plot: no finite data point".into());
    }
    let fold = |f: fn(&(f64, f64)) -> f64| {
        all()
            .map(f)
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                (lo.min(v), hi.max(v))
            })
    };
    let (x0, x1) = fold(|p| p.0);
    let (y0, y1) = fold(|p| p.1);
    let x_range = padded(x0, x1, 0.0)?;
    let y_range = padded(y0, y1, 0.05)?;

    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (WIDTH, HEIGHT)).into_drawing_area();
        let err = |e: DrawingAreaErrorKind<_>| format!("plot: {e}");
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 24))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(96)
            .build_cartesian_2d(x_range, y_range)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(err)?;
        for (k, ((name, _), runs)) in series.iter().zip(&runs).enumerate() {
            let colour = COLOURS[k % COLOURS.len()];
            let style = ShapeStyle::from(&colour).stroke_width(2);
            // One labelled (possibly empty) series for the legend, then the finite runs.
            let mut runs = runs.iter();
            let first = runs.next().cloned().unwrap_or_default();
            chart
                .draw_series(LineSeries::new(first, style))
                .map_err(err)?
                .label(*name)
                .legend(move |(lx, ly)| PathElement::new(vec![(lx, ly), (lx + 20, ly)], style));
            for run in runs {
                chart
                    .draw_series(LineSeries::new(run.iter().copied(), style))
                    .map_err(err)?;
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_bad_input() {
        let x = [0.0, 1.0];
        assert!(render("t", "x", &[], &[("a", &[])]).is_err());
        assert!(render("t", "x", &x, &[]).is_err());
        let e = render("t", "x", &x, &[("short", &[1.0])]).unwrap_err();
        assert!(e.contains("short"), "{e}");
        let nan = [f64::NAN, f64::INFINITY];
        assert!(render("t", "x", &x, &[("nan", &nan)]).is_err());
        assert!(render("t", "x", &x, &[("huge", &[-f64::MAX, f64::MAX])]).is_err());
    }

    #[test]
    fn constant_and_gappy_series_render() {
        let x = [0.0, 1.0, 2.0, 3.0];
        let svg = render(
            "E",
            "t",
            &x,
            &[("flat", &[2.0; 4]), ("gap", &[1.0, f64::NAN, 3.0, 4.0])],
        )
        .unwrap();
        assert!(svg.contains("flat") && svg.contains("gap"));
        assert_eq!(finite_runs(&x, &[1.0, f64::NAN, 3.0, 4.0]).len(), 2);
        let single = render("one", "t", &[5.0], &[("p", &[1.0])]).unwrap();
        assert!(single.starts_with("<svg"));
    }
}
