//! PNG line plots for experiment reports (plotters, bitmap backend, a system TTF font).

use crate::error::{Error, Result};
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

/// One line of a plot.
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    /// Dashed-looking reference lines are drawn thinner.
    pub reference: bool,
}

/// One panel: title, axis labels, lines.
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

const FONT_CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];

/// Registers a system font once (plotters' ab_glyph backend has none built in).
pub(crate) fn ensure_font() -> Result<()> {
    // The outcome is cached for every later plot; an error is kept as its message.
    static FONT: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        for p in FONT_CANDIDATES {
            if let Ok(bytes) = std::fs::read(p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                return plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
                    .map_err(|_| format!("cannot load font {p}"));
            }
        }
        Err(format!(
            "no TTF font found (tried {}); install fonts-dejavu-core",
            FONT_CANDIDATES.join(", ")
        ))
    })
    .clone()
    .map_err(|m| Error::Model {
        what: "loading a font for the plots".into(),
        source: m.into(),
    })
}

/// Maps a plotters error on the PNG at `path` (`.map_err(drawing(path))`).
pub(crate) fn drawing<E: std::error::Error + Send + Sync + 'static>(
    path: &Path,
) -> impl FnOnce(E) -> Error + use<E> {
    Error::model(format!("drawing {}", path.display()))
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(100, 100, 100),
];

/// Draws panels stacked vertically into one PNG.
pub fn line_plot(path: &Path, panels: &[Panel]) -> Result<()> {
    ensure_font()?;
    let h = 320 * panels.len().max(1) as u32;
    let root = BitMapBackend::new(path, (960, h)).into_drawing_area();
    root.fill(&WHITE).map_err(drawing(path))?;
    let areas = root.split_evenly((panels.len().max(1), 1));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        let pts = panel.series.iter().flat_map(|s| s.points.iter());
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for (x, y) in pts {
            if x.is_finite() && y.is_finite() {
                x0 = x0.min(*x);
                x1 = x1.max(*x);
                y0 = y0.min(*y);
                y1 = y1.max(*y);
            }
        }
        if x0 > x1 {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        let pad = ((y1 - y0) * 0.08).max(1e-9);
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 20))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1.max(x0 + 1e-9), (y0 - pad)..(y1 + pad))
            .map_err(drawing(path))?;
        chart
            .configure_mesh()
            .x_desc(&panel.x_label)
            .y_desc(&panel.y_label)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(drawing(path))?;
        for (i, s) in panel.series.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            let width = if s.reference { 1 } else { 2 };
            chart
                .draw_series(LineSeries::new(
                    s.points.iter().copied(),
                    color.stroke_width(width),
                ))
                .map_err(drawing(path))?
                .label(&s.label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(drawing(path))?;
    }
    root.present().map_err(drawing(path))?;
    Ok(())
}

/// One group of a distribution panel: a label and one value per seed (failed seeds are left out
/// of the points and counted in the label by the caller).
pub struct Group {
    pub label: String,
    pub values: Vec<f64>,
}

/// A distribution panel: each group's values as dots, its median as a bar, an optional target.
pub struct StripPanel {
    pub title: String,
    pub y_label: String,
    pub groups: Vec<Group>,
    /// A horizontal reference line (a target or the paper's figure) with its label.
    pub reference: Option<(f64, String)>,
}

/// Draws distribution panels (figures over seeds) in a grid of two columns into one PNG.
pub fn strip_plot(path: &Path, panels: &[StripPanel]) -> Result<()> {
    ensure_font()?;
    let rows = panels.len().div_ceil(2).max(1);
    let root = BitMapBackend::new(path, (1200, 300 * rows as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(drawing(path))?;
    let areas = root.split_evenly((rows, 2));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        strip_panel(area, panel, path)?;
    }
    root.present().map_err(drawing(path))?;
    Ok(())
}

/// The range of a strip panel's finite values and its reference, (0, 1) when it has none.
fn strip_range(panel: &StripPanel) -> (f64, f64) {
    let vals = panel
        .groups
        .iter()
        .flat_map(|g| g.values.iter().copied())
        .chain(panel.reference.as_ref().map(|r| r.0))
        .filter(|v| v.is_finite());
    let (mut y0, mut y1) = (f64::MAX, f64::MIN);
    for v in vals {
        y0 = y0.min(v);
        y1 = y1.max(v);
    }
    if y0 > y1 {
        (y0, y1) = (0.0, 1.0);
    }
    (y0, y1)
}

/// One panel: each group's values as dots with their median, and the reference line.
fn strip_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    panel: &StripPanel,
    path: &Path,
) -> Result<()> {
    let (y0, y1) = strip_range(panel);
    let pad = ((y1 - y0) * 0.1).max(1e-6 * y1.abs().max(1.0));
    let n = panel.groups.len().max(1) as f64;
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d(-0.5..(n - 0.5), (y0 - pad)..(y1 + pad))
        .map_err(drawing(path))?;
    let labels: Vec<String> = panel.groups.iter().map(|g| g.label.clone()).collect();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(panel.groups.len().max(1))
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                labels.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_desc(&panel.y_label)
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(drawing(path))?;
    for (i, g) in panel.groups.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        let k = g.values.len().max(1) as f64;
        // Deterministic horizontal spread so that equal values stay visible.
        let dots = g
            .values
            .iter()
            .enumerate()
            .filter(|(_, v)| v.is_finite())
            .map(|(j, v)| {
                let dx = 0.3 * ((j as f64 + 0.5) / k - 0.5);
                Circle::new((i as f64 + dx, *v), 4, color.filled())
            });
        chart.draw_series(dots).map_err(drawing(path))?;
        let mut finite: Vec<f64> = g.values.iter().copied().filter(|v| v.is_finite()).collect();
        if !finite.is_empty() {
            finite.sort_by(f64::total_cmp);
            let med = finite[finite.len() / 2];
            chart
                .draw_series(LineSeries::new(
                    [(i as f64 - 0.25, med), (i as f64 + 0.25, med)],
                    BLACK.stroke_width(3),
                ))
                .map_err(drawing(path))?;
        }
    }
    if let Some((y, label)) = &panel.reference {
        chart
            .draw_series(LineSeries::new(
                [(-0.5, *y), (n - 0.5, *y)],
                COLORS[5].stroke_width(1),
            ))
            .map_err(drawing(path))?
            .label(label)
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], COLORS[5]));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 12))
            .draw()
            .map_err(drawing(path))?;
    }
    Ok(())
}
