//! Line charts and heat maps as PNG or SVG (chosen by the file extension).
//!
//! Drawn with plotters; text uses DejaVu Sans, bundled in `assets/fonts` (Bitstream Vera
//! licence, see `DejaVuSans-LICENSE` there), so no system fonts are needed. Every file is written
//! atomically. Bad input (no series, no finite point, mismatched lengths) is an error, never a
//! panic.

use plotters::coord::Shift;
use plotters::prelude::*;
use std::ops::Range;
use std::path::Path;
use std::sync::Once;

const WIDTH: u32 = 960;
const PANEL_HEIGHT: u32 = 540;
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
const FONT: &str = "sans-serif";

/// How a series is drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SeriesStyle {
    Line,
    Dashed,
    Markers,
}

/// One named curve or point set.
#[derive(Clone, Debug)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub style: SeriesStyle,
}

impl Series {
    /// A series from parallel `x`, `y` slices (extra values of the longer one are dropped).
    pub fn from_xy(name: &str, x: &[f64], y: &[f64], style: SeriesStyle) -> Series {
        Series {
            name: name.into(),
            points: x.iter().copied().zip(y.iter().copied()).collect(),
            style,
        }
    }
}

/// One panel: a title, axis labels and its series.
#[derive(Clone, Debug, Default)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

/// A grid of values over two categorical axes, each cell coloured and labelled.
#[derive(Clone, Debug, Default)]
pub struct HeatMap {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub x_ticks: Vec<String>,
    pub y_ticks: Vec<String>,
    /// `values[row = y index][col = x index]`; NaN: no value (drawn grey).
    pub values: Vec<Vec<f64>>,
    /// Text written in each cell (same shape as `values`, or empty for none).
    pub cell_text: Vec<Vec<String>>,
    pub colour_label: String,
}

/// Why a figure could not be drawn or written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The data cannot make this figure (no chart, no finite point, mismatched sizes, ...).
    #[error("{0}")]
    Input(String),
    /// plotters failed to draw.
    #[error("plot: {0}")]
    Draw(String),
    /// The PNG encoder failed.
    #[error("png: {0}")]
    Png(String),
    /// The file could not be written.
    #[error("writing {}: {source}", path.display())]
    Write {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}

/// Writes `charts` stacked vertically to `path` (`.png` or `.svg`).
pub fn write_charts(path: &Path, charts: &[Chart]) -> Result<(), PlotError> {
    if charts.is_empty() {
        return Err(PlotError::Input("plot: no chart given".into()));
    }
    let prepared = charts
        .iter()
        .map(PreparedChart::new)
        .collect::<Result<Vec<_>, _>>()?;
    let size = (WIDTH, PANEL_HEIGHT * charts.len() as u32);
    render_to(path, size, &Charts(prepared))
}

/// Writes `map` to `path` (`.png` or `.svg`), with a colour bar. The colour scale is linear,
/// or logarithmic (said in the bar's label) when all values are positive and span more than
/// a factor 100.
pub fn write_heatmap(path: &Path, map: &HeatMap) -> Result<(), PlotError> {
    let (nx, ny) = (map.x_ticks.len(), map.y_ticks.len());
    if nx == 0 || ny == 0 {
        return Err(PlotError::Input("heat map: no rows or columns".into()));
    }
    if map.values.len() != ny || map.values.iter().any(|r| r.len() != nx) {
        return Err(PlotError::Input(format!(
            "heat map: values must be {ny} rows of {nx} (one per y tick and x tick)"
        )));
    }
    if !map.cell_text.is_empty()
        && (map.cell_text.len() != ny || map.cell_text.iter().any(|r| r.len() != nx))
    {
        return Err(PlotError::Input(format!(
            "heat map: cell_text must be {ny} rows of {nx}"
        )));
    }
    let scale = ColourScale::new(map.values.iter().flatten().copied());
    let size = (WIDTH, 160 + 70 * ny as u32);
    render_to(path, size, &Heat { map, scale })
}

/// Writes an SVG or PNG line plot of each `(name, y)` series against `x` to `path`.
///
/// Points where `x` or `y` is not finite are left out (the line breaks there). Errors on: no
/// series, empty `x`, a series whose length differs from `x`, or no finite point at all.
pub fn plot_series(
    path: &Path,
    title: &str,
    x_label: &str,
    x: &[f64],
    series: &[(&str, &[f64])],
) -> Result<(), PlotError> {
    write_charts(path, &[line_chart(title, x_label, x, series)?])
}

fn line_chart(
    title: &str,
    x_label: &str,
    x: &[f64],
    series: &[(&str, &[f64])],
) -> Result<Chart, PlotError> {
    if x.is_empty() {
        return Err(PlotError::Input("plot: no x values".into()));
    }
    if let Some((name, y)) = series.iter().find(|(_, y)| y.len() != x.len()) {
        return Err(PlotError::Input(format!(
            "plot: series '{name}' has {} values, x has {}",
            y.len(),
            x.len()
        )));
    }
    Ok(Chart {
        title: title.into(),
        x_label: x_label.into(),
        y_label: String::new(),
        series: series
            .iter()
            .map(|(n, y)| Series::from_xy(n, x, y, SeriesStyle::Line))
            .collect(),
    })
}

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
        // The bundled file is a valid TrueType font; should it not load, text drawing errors.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, bytes);
    });
}

/// Something drawable on any plotters backend.
trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError>;
}

fn plot_err<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// Renders `figure` on the backend `path`'s extension names and writes the file atomically.
fn render_to<F: Figure>(path: &Path, (w, h): (u32, u32), figure: &F) -> Result<(), PlotError> {
    register_font();
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let bytes = match ext.as_deref() {
        Some("svg") => {
            let mut svg = String::new();
            {
                let root = SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area();
                root.fill(&WHITE).map_err(plot_err)?;
                figure.draw(&root)?;
                root.present().map_err(plot_err)?;
            }
            svg.into_bytes()
        }
        Some("png") => {
            let mut rgb = vec![255u8; (w * h * 3) as usize];
            {
                let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
                figure.draw(&root)?;
                root.present().map_err(plot_err)?;
            }
            encode_png(&rgb, w, h)?
        }
        _ => {
            return Err(PlotError::Input(format!(
                "plot: {} must end in .png or .svg",
                path.display()
            )))
        }
    };
    super::write_atomic(path, |f| std::io::Write::write_all(f, &bytes)).map_err(|source| {
        PlotError::Write {
            path: path.to_path_buf(),
            source,
        }
    })
}

fn encode_png(rgb: &[u8], w: u32, h: u32) -> Result<Vec<u8>, PlotError> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc
        .write_header()
        .map_err(|e| PlotError::Png(e.to_string()))?;
    writer
        .write_image_data(rgb)
        .map_err(|e| PlotError::Png(e.to_string()))?;
    writer.finish().map_err(|e| PlotError::Png(e.to_string()))?;
    Ok(out)
}

/// Finite-value runs of one series: each run is drawn as one polyline.
fn finite_runs(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut runs = Vec::new();
    let mut run = Vec::new();
    for &(a, b) in points {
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
fn padded(lo: f64, hi: f64, margin: f64) -> Result<Range<f64>, PlotError> {
    let span = hi - lo;
    if !span.is_finite() {
        return Err(PlotError::Input("data range too large to plot".into()));
    }
    let pad = if span > 0.0 {
        span * margin
    } else {
        (lo.abs() * 0.05).max(1e-12)
    };
    let (a, b) = (lo - pad, hi + pad);
    if !(a.is_finite() && b.is_finite()) || a >= b {
        return Err(PlotError::Input("data range too large to plot".into()));
    }
    Ok(a..b)
}

/// A chart checked and split into finite runs, with its axis ranges.
struct PreparedChart<'a> {
    chart: &'a Chart,
    runs: Vec<Vec<Vec<(f64, f64)>>>,
    x_range: Range<f64>,
    y_range: Range<f64>,
}

impl<'a> PreparedChart<'a> {
    fn new(chart: &'a Chart) -> Result<Self, PlotError> {
        if chart.series.is_empty() {
            return Err(PlotError::Input(format!(
                "plot '{}': no series given",
                chart.title
            )));
        }
        let runs: Vec<_> = chart
            .series
            .iter()
            .map(|s| finite_runs(&s.points))
            .collect();
        let all = || runs.iter().flatten().flatten();
        if all().next().is_none() {
            return Err(PlotError::Input(format!(
                "plot '{}': no finite data point",
                chart.title
            )));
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
        Ok(PreparedChart {
            chart,
            runs,
            x_range: padded(x0, x1, 0.0)?,
            y_range: padded(y0, y1, 0.05)?,
        })
    }
}

struct Charts<'a>(Vec<PreparedChart<'a>>);

impl Figure for Charts<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError> {
        root.fill(&WHITE).map_err(plot_err)?;
        let panels = root.split_evenly((self.0.len(), 1));
        for (panel, chart) in panels.iter().zip(&self.0) {
            draw_chart(panel, chart)?;
        }
        Ok(())
    }
}

fn draw_chart<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    p: &PreparedChart,
) -> Result<(), PlotError> {
    let mut chart = ChartBuilder::on(area)
        .caption(&p.chart.title, (FONT, 22))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(96)
        .build_cartesian_2d(p.x_range.clone(), p.y_range.clone())
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc(p.chart.x_label.as_str())
        .y_desc(p.chart.y_label.as_str())
        .label_style((FONT, 14))
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(plot_err)?;
    for (k, (series, runs)) in p.chart.series.iter().zip(&p.runs).enumerate() {
        let colour = COLOURS[k % COLOURS.len()];
        let style = ShapeStyle::from(&colour).stroke_width(2);
        let legend =
            move |(lx, ly): (i32, i32)| PathElement::new(vec![(lx, ly), (lx + 20, ly)], style);
        let points = || runs.iter().flatten().copied();
        let drawn = match series.style {
            SeriesStyle::Markers => chart.draw_series(
                points().map(move |q| Circle::new(q, 4, ShapeStyle::from(&colour).filled())),
            ),
            SeriesStyle::Line => {
                for run in runs.iter().skip(1) {
                    chart
                        .draw_series(LineSeries::new(run.iter().copied(), style))
                        .map_err(plot_err)?;
                }
                let first = runs.first().cloned().unwrap_or_default();
                chart.draw_series(LineSeries::new(first, style))
            }
            SeriesStyle::Dashed => {
                for run in runs.iter().skip(1) {
                    chart
                        .draw_series(DashedLineSeries::new(run.iter().copied(), 8, 6, style))
                        .map_err(plot_err)?;
                }
                let first = runs.first().cloned().unwrap_or_default();
                chart.draw_series(DashedLineSeries::new(first, 8, 6, style))
            }
        };
        drawn
            .map_err(plot_err)?
            .label(series.name.as_str())
            .legend(legend);
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FONT, 14))
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err)?;
    Ok(())
}

/// Maps values to colours: linear, or log10 when all finite values are positive and span > 100×.
struct ColourScale {
    lo: f64,
    hi: f64,
    log: bool,
}

impl ColourScale {
    fn new(values: impl Iterator<Item = f64>) -> ColourScale {
        let finite: Vec<f64> = values.filter(|v| v.is_finite()).collect();
        let lo = finite.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = finite.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let log = lo > 0.0 && hi / lo > 100.0;
        let (lo, hi) = if log {
            (lo.log10(), hi.log10())
        } else {
            (lo, hi)
        };
        ColourScale { lo, hi, log }
    }

    /// Position in [0, 1]; `None` for a non-finite value.
    fn position(&self, v: f64) -> Option<f64> {
        let v = if self.log { v.log10() } else { v };
        if !(v.is_finite() && self.lo.is_finite() && self.hi.is_finite()) {
            return None;
        }
        Some(if self.hi > self.lo {
            ((v - self.lo) / (self.hi - self.lo)).clamp(0.0, 1.0)
        } else {
            0.5
        })
    }

    fn colour(&self, v: f64) -> RGBColor {
        self.position(v).map_or(RGBColor(200, 200, 200), viridis)
    }
}

/// The viridis colour map (plotters' eight-stop `ViridisRGB`), `t` in [0, 1].
fn viridis(t: f64) -> RGBColor {
    use plotters::style::colors::colormaps::{ColorMap, ViridisRGB};
    ViridisRGB.get_color(t.clamp(0.0, 1.0))
}

struct Heat<'a> {
    map: &'a HeatMap,
    scale: ColourScale,
}

impl Figure for Heat<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError> {
        draw_heatmap(root, self.map, &self.scale)
    }
}

fn draw_heatmap<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    map: &HeatMap,
    scale: &ColourScale,
) -> Result<(), PlotError> {
    root.fill(&WHITE).map_err(plot_err)?;
    let (main, bar) = root.split_horizontally(WIDTH - 170);
    let (nx, ny) = (map.x_ticks.len(), map.y_ticks.len());
    let mut chart = ChartBuilder::on(&main)
        .caption(&map.title, (FONT, 22))
        .margin(16)
        .x_label_area_size(56)
        .y_label_area_size(110)
        .build_cartesian_2d(0.0..nx as f64, 0.0..ny as f64)
        .map_err(plot_err)?;
    let tick = |ticks: &[String], v: f64| {
        let i = v - 0.5;
        if (i - i.round()).abs() < 1e-9 && i >= 0.0 {
            ticks.get(i.round() as usize).cloned().unwrap_or_default()
        } else {
            String::new()
        }
    };
    let x_fmt = |v: &f64| tick(&map.x_ticks, *v);
    let y_fmt = |v: &f64| tick(&map.y_ticks, *v);
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(2 * nx + 1)
        .y_labels(2 * ny + 1)
        .x_label_formatter(&x_fmt)
        .y_label_formatter(&y_fmt)
        .x_desc(map.x_label.as_str())
        .y_desc(map.y_label.as_str())
        .label_style((FONT, 14))
        .draw()
        .map_err(plot_err)?;
    for (j, row) in map.values.iter().enumerate() {
        for (i, &v) in row.iter().enumerate() {
            let (x, y) = (i as f64, j as f64);
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x, y), (x + 1.0, y + 1.0)],
                    scale.colour(v).filled(),
                )))
                .map_err(plot_err)?;
            let text = map
                .cell_text
                .get(j)
                .and_then(|r| r.get(i))
                .map_or(String::new(), Clone::clone);
            if !text.is_empty() {
                let dark = scale.position(v).is_some_and(|t| t < 0.6);
                let colour = if dark { WHITE } else { BLACK };
                let style = TextStyle::from((FONT, 15).into_font()).color(&colour).pos(
                    plotters::style::text_anchor::Pos::new(
                        plotters::style::text_anchor::HPos::Center,
                        plotters::style::text_anchor::VPos::Center,
                    ),
                );
                chart
                    .draw_series(std::iter::once(Text::new(text, (x + 0.5, y + 0.5), style)))
                    .map_err(plot_err)?;
            }
        }
    }
    draw_colour_bar(&bar, map, scale)
}

fn draw_colour_bar<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    map: &HeatMap,
    scale: &ColourScale,
) -> Result<(), PlotError> {
    if !(scale.lo.is_finite() && scale.hi.is_finite()) {
        return Ok(());
    }
    let (lo, hi) = if scale.hi > scale.lo {
        (scale.lo, scale.hi)
    } else {
        (scale.lo - 0.5, scale.lo + 0.5)
    };
    let label = if scale.log {
        format!("{} (log10)", map.colour_label)
    } else {
        map.colour_label.clone()
    };
    let mut bar = ChartBuilder::on(area)
        .margin_top(56)
        .margin_bottom(72)
        .margin_right(8)
        .y_label_area_size(72)
        .build_cartesian_2d(0.0..1.0, lo..hi)
        .map_err(plot_err)?;
    bar.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_desc(label)
        .label_style((FONT, 13))
        .draw()
        .map_err(plot_err)?;
    let steps = 64;
    bar.draw_series((0..steps).map(|k| {
        let a = lo + (hi - lo) * k as f64 / steps as f64;
        let b = lo + (hi - lo) * (k + 1) as f64 / steps as f64;
        let t = (k as f64 + 0.5) / steps as f64;
        Rectangle::new([(0.0, a), (1.0, b)], viridis(t).filled())
    }))
    .map_err(plot_err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chart(series: Vec<Series>) -> Chart {
        Chart {
            title: "t".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            series,
        }
    }

    #[test]
    fn rejects_bad_input() {
        let dir = tempfile::tempdir().unwrap();
        let png = dir.path().join("a.png");
        assert!(write_charts(&png, &[]).is_err());
        assert!(write_charts(&png, &[chart(vec![])]).is_err());
        let nan = Series::from_xy(
            "nan",
            &[0.0, 1.0],
            &[f64::NAN, 1.0 / 0.0],
            SeriesStyle::Line,
        );
        assert!(write_charts(&png, &[chart(vec![nan])]).is_err());
        let huge = Series::from_xy("h", &[0.0, 1.0], &[-f64::MAX, f64::MAX], SeriesStyle::Line);
        assert!(write_charts(&png, &[chart(vec![huge])]).is_err());
        let ok = Series::from_xy("ok", &[0.0, 1.0], &[0.0, 1.0], SeriesStyle::Line);
        let e = write_charts(&dir.path().join("a.jpg"), &[chart(vec![ok])])
            .unwrap_err()
            .to_string();
        assert!(e.contains(".png or .svg"), "{e}");
        let e = line_chart("t", "x", &[0.0, 1.0], &[("short", &[1.0])])
            .unwrap_err()
            .to_string();
        assert!(e.contains("short"), "{e}");
        let bad = HeatMap {
            x_ticks: vec!["a".into()],
            y_ticks: vec!["b".into()],
            values: vec![vec![1.0, 2.0]],
            ..Default::default()
        };
        assert!(write_heatmap(&png, &bad).is_err());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn png_and_svg_charts_with_every_style() {
        let dir = tempfile::tempdir().unwrap();
        let x = [0.0, 1.0, 2.0, 3.0];
        let charts = [
            chart(vec![
                Series::from_xy("flat", &x, &[2.0; 4], SeriesStyle::Line),
                Series::from_xy("gap", &x, &[1.0, f64::NAN, 3.0, 4.0], SeriesStyle::Dashed),
            ]),
            chart(vec![Series::from_xy("p", &x, &x, SeriesStyle::Markers)]),
        ];
        let png = dir.path().join("c.png");
        write_charts(&png, &charts).unwrap();
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        let decoder = png::Decoder::new(std::io::Cursor::new(&bytes));
        let info = decoder.read_info().unwrap().info().clone();
        assert_eq!((info.width, info.height), (WIDTH, 2 * PANEL_HEIGHT));
        let svg = dir.path().join("c.svg");
        write_charts(&svg, &charts).unwrap();
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.starts_with("<svg") && text.contains("flat") && text.contains("gap"));
        assert_eq!(finite_runs(&charts[0].series[1].points).len(), 2);
    }

    #[test]
    fn heat_map_scales_and_labels() {
        let dir = tempfile::tempdir().unwrap();
        let map = HeatMap {
            title: "energy".into(),
            x_label: "density ratio".into(),
            y_label: "viscosity ratio".into(),
            x_ticks: vec!["1".into(), "10".into(), "100".into()],
            y_ticks: vec!["1".into(), "10".into()],
            values: vec![vec![1e-6, 1e-3, f64::NAN], vec![1e-2, 0.5, 1.0]],
            cell_text: vec![
                vec!["a".into(), "b".into(), "–".into()],
                vec!["d".into(), "e".into(), "f".into()],
            ],
            colour_label: "dH / KE".into(),
        };
        let svg = dir.path().join("h.svg");
        write_heatmap(&svg, &map).unwrap();
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.contains("density ratio") && text.contains("(log10)"));
        write_heatmap(&dir.path().join("h.png"), &map).unwrap();
        let scale = ColourScale::new([1e-6, 1.0].into_iter());
        assert!(scale.log);
        assert_eq!(scale.position(1e-6), Some(0.0));
        assert_eq!(scale.position(1.0), Some(1.0));
        assert_eq!(scale.position(f64::NAN), None);
        let linear = ColourScale::new([-1.0, 1.0].into_iter());
        assert!(!linear.log && linear.position(0.0) == Some(0.5));
        assert_eq!(viridis(0.0), RGBColor(68, 1, 84));
        assert_eq!(viridis(1.0), RGBColor(254, 232, 37));
        assert_eq!(viridis(2.0), viridis(1.0));
    }
}
