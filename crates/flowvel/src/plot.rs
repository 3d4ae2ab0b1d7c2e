//! PNG figures for the studies and reports (plotters, bitmap backend).
//!
//! Text needs a TrueType font: we load DejaVu Sans (Debian's
//! fonts-dejavu-core) or the file named by `FLOWVEL_FONT` once per process,
//! so the binary carries no font and links no fontconfig.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, bail, Context, Result};
use plotters::prelude::*;
use plotters::style::FontStyle;

const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];

static FONT: OnceLock<Result<(), String>> = OnceLock::new();

fn ensure_font() -> Result<()> {
    FONT.get_or_init(|| {
        let mut tried: Vec<String> = Vec::new();
        let env = std::env::var("FLOWVEL_FONT").ok();
        for p in env.iter().map(String::as_str).chain(FONT_PATHS.iter().copied()) {
            if let Ok(bytes) = std::fs::read(p) {
                let leaked: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                return plotters::style::register_font("sans-serif", FontStyle::Normal, leaked)
                    .map_err(|_| format!("{p} is not a usable TrueType font"));
            }
            tried.push(p.to_string());
        }
        Err(format!(
            "no TrueType font for the plots (tried {}); install fonts-dejavu-core or set FLOWVEL_FONT",
            tried.join(", ")
        ))
    })
    .clone()
    .map_err(|e| anyhow!(e))
}

/// The palette: colour-blind safe (Okabe-Ito).
pub const COLORS: [RGBColor; 7] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
    RGBColor(0, 0, 0),
];

/// One line with optional error bars (y +- err).
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub color: RGBColor,
    pub points: Vec<(f64, f64, f64)>,
    pub dashed: bool,
}

impl Series {
    pub fn new(name: impl Into<String>, color: RGBColor, points: Vec<(f64, f64, f64)>) -> Self {
        Self { name: name.into(), color, points, dashed: false }
    }

    pub fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }
}

/// A panel of lines.
#[derive(Debug, Clone)]
pub struct LinePanel {
    pub title: String,
    pub xlabel: String,
    pub ylabel: String,
    pub logx: bool,
    pub series: Vec<Series>,
}

/// A panel of overlaid histograms.
#[derive(Debug, Clone)]
pub struct HistPanel {
    pub title: String,
    pub xlabel: String,
    pub range: (f64, f64),
    pub bins: usize,
    pub groups: Vec<(String, RGBColor, Vec<f64>)>,
}

#[derive(Debug, Clone)]
pub enum Panel {
    Lines(LinePanel),
    Hist(HistPanel),
}

fn finite_range(vals: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in vals.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return None;
    }
    if hi - lo < 1e-12 * (1.0 + lo.abs()) {
        let pad = 0.5 * (1e-3 + lo.abs() * 0.05);
        return Some((lo - pad, hi + pad));
    }
    let pad = 0.06 * (hi - lo);
    Some((lo - pad, hi + pad))
}

fn draw_lines<DB: DrawingBackend>(area: &DrawingArea<DB, plotters::coord::Shift>, p: &LinePanel) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let xs = || p.series.iter().flat_map(|s| s.points.iter().map(|q| q.0));
    let ys = || p.series.iter().flat_map(|s| s.points.iter().flat_map(|q| [q.1 - q.2.max(0.0), q.1 + q.2.max(0.0)]));
    let (x0, x1) = finite_range(xs()).unwrap_or((0.0, 1.0));
    let (y0, y1) = finite_range(ys()).unwrap_or((0.0, 1.0));
    let mut b = ChartBuilder::on(area);
    b.caption(&p.title, ("sans-serif", 22)).margin(12).x_label_area_size(46).y_label_area_size(78);
    macro_rules! body {
        ($chart:expr, $tx:expr) => {{
            let mut chart = $chart;
            chart
                .configure_mesh()
                .x_desc(&p.xlabel)
                .y_desc(&p.ylabel)
                .label_style(("sans-serif", 15))
                .axis_desc_style(("sans-serif", 17))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()
                .map_err(|e| anyhow!("{e:?}"))?;
            for s in &p.series {
                let pts: Vec<(f64, f64)> =
                    s.points.iter().filter(|q| q.1.is_finite()).map(|q| ($tx(q.0), q.1)).collect();
                let color = s.color;
                let style = ShapeStyle { color: color.to_rgba(), filled: false, stroke_width: 2 };
                let drawn = if s.dashed {
                    chart.draw_series(DashedLineSeries::new(pts.clone(), 8, 5, style)).map_err(|e| anyhow!("{e:?}"))?
                } else {
                    chart.draw_series(LineSeries::new(pts.clone(), style)).map_err(|e| anyhow!("{e:?}"))?
                };
                drawn
                    .label(s.name.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(3)));
                chart
                    .draw_series(pts.iter().map(|&(x, y)| Circle::new((x, y), 3, color.filled())))
                    .map_err(|e| anyhow!("{e:?}"))?;
                let bars: Vec<_> = s
                    .points
                    .iter()
                    .filter(|q| q.1.is_finite() && q.2.is_finite() && q.2 > 0.0)
                    .map(|q| ErrorBar::new_vertical($tx(q.0), q.1 - q.2, q.1, q.1 + q.2, color.stroke_width(1), 6))
                    .collect();
                chart.draw_series(bars).map_err(|e| anyhow!("{e:?}"))?;
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(180, 180, 180))
                .label_font(("sans-serif", 15))
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(|e| anyhow!("{e:?}"))?;
        }};
    }
    if p.logx {
        let lo = xs().filter(|v| *v > 0.0).fold(f64::INFINITY, f64::min);
        let lo = if lo.is_finite() { lo * 0.8 } else { 1.0 };
        let chart = b.build_cartesian_2d((lo..x1.max(lo * 2.0)).log_scale(), y0..y1).map_err(|e| anyhow!("{e:?}"))?;
        body!(chart, |x: f64| x);
    } else {
        let chart = b.build_cartesian_2d(x0..x1, y0..y1).map_err(|e| anyhow!("{e:?}"))?;
        body!(chart, |x: f64| x);
    }
    Ok(())
}

fn draw_hist<DB: DrawingBackend>(area: &DrawingArea<DB, plotters::coord::Shift>, p: &HistPanel) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let (lo, hi) = p.range;
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) || p.bins == 0 {
        bail!("histogram '{}' has an empty range", p.title);
    }
    let w = (hi - lo) / p.bins as f64;
    let counts: Vec<Vec<u32>> = p
        .groups
        .iter()
        .map(|(_, _, v)| {
            let mut c = vec![0u32; p.bins];
            for &x in v.iter().filter(|x| x.is_finite() && **x >= lo && **x < hi) {
                c[(((x - lo) / w) as usize).min(p.bins - 1)] += 1;
            }
            c
        })
        .collect();
    let ymax = counts.iter().flatten().copied().max().unwrap_or(1).max(1) as f64 * 1.1;
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(60)
        .build_cartesian_2d(lo..hi, 0.0..ymax)
        .map_err(|e| anyhow!("{e:?}"))?;
    chart
        .configure_mesh()
        .x_desc(&p.xlabel)
        .y_desc("count")
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 16))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| anyhow!("{e:?}"))?;
    for ((name, color, _), c) in p.groups.iter().zip(&counts) {
        let color = *color;
        chart
            .draw_series(c.iter().enumerate().filter(|(_, n)| **n > 0).map(|(i, &n)| {
                let x = lo + i as f64 * w;
                Rectangle::new([(x, 0.0), (x + w, n as f64)], color.mix(0.45).filled())
            }))
            .map_err(|e| anyhow!("{e:?}"))?
            .label(name.clone())
            .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 16, y + 6)], color.mix(0.6).filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(|e| anyhow!("{e:?}"))?;
    Ok(())
}

/// Draws panels in a grid of `cols` columns into a PNG.
pub fn save_png(path: &Path, title: &str, panels: &[Panel], cols: usize) -> Result<()> {
    ensure_font()?;
    let cols = cols.max(1).min(panels.len().max(1));
    let rows = panels.len().div_ceil(cols).max(1);
    let (w, h) = (620 * cols as u32, 460 * rows as u32 + 50);
    let root = BitMapBackend::new(path, (w.max(900), h)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e:?}"))?;
    let (top, body) = root.split_vertically(50);
    top.titled(title, ("sans-serif", 26)).map_err(|e| anyhow!("{e:?}"))?;
    let areas = body.split_evenly((rows, cols));
    for (area, p) in areas.iter().zip(panels) {
        match p {
            Panel::Lines(l) => draw_lines(area, l)?,
            Panel::Hist(hp) => draw_hist(area, hp)?,
        }
    }
    root.present().with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
