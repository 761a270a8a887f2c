//! Figure descriptions as plain data (panels of lines, markers, circles and horizontal lines,
//! with axis labels and legends) and their rendering with plotters to PNG (bitmap backend,
//! encoded by `image`) or SVG. Builders in `figures` only fill these structs.

use super::font;
use super::ReportError;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::error::Error;
use std::path::Path;

/// Output format of a figure file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ImageFormat {
    Png,
    Svg,
}

impl ImageFormat {
    pub fn extension(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Svg => "svg",
        }
    }
}

impl std::str::FromStr for ImageFormat {
    type Err = ReportError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "png" => Ok(ImageFormat::Png),
            "svg" => Ok(ImageFormat::Svg),
            _ => Err(ReportError::UnknownFormat(s.to_string())),
        }
    }
}

/// How a line is stroked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stroke {
    Solid,
    Dashed,
    Dotted,
}

/// A polyline; NaN points break it into segments.
#[derive(Debug, Clone, PartialEq)]
pub struct Line {
    pub label: Option<String>,
    pub points: Vec<(f64, f64)>,
    pub color: RGBColor,
    pub width: u32,
    pub stroke: Stroke,
}

/// Scattered points.
#[derive(Debug, Clone, PartialEq)]
pub struct Markers {
    pub label: Option<String>,
    pub points: Vec<(f64, f64)>,
    pub color: RGBColor,
    pub size: u32,
}

/// A circle (centre, radius in data units), filled or stroked.
#[derive(Debug, Clone, PartialEq)]
pub struct Disc {
    pub label: Option<String>,
    pub center: (f64, f64),
    pub radius: f64,
    pub color: RGBColor,
    pub filled: bool,
    pub stroke: Stroke,
}

/// A horizontal line across the panel at `y`.
#[derive(Debug, Clone, PartialEq)]
pub struct HLine {
    pub label: Option<String>,
    pub y: f64,
    pub color: RGBColor,
    pub stroke: Stroke,
}

/// Where a panel's legend goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Corner {
    #[default]
    UpperRight,
    UpperLeft,
    LowerRight,
    LowerLeft,
}

/// One chart of a figure.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub lines: Vec<Line>,
    pub markers: Vec<Markers>,
    pub discs: Vec<Disc>,
    pub hlines: Vec<HLine>,
    /// Same scale on both axes (trajectories in the plane).
    pub equal_aspect: bool,
    /// Fixed ranges; None: fitted to the data with a margin.
    pub x_range: Option<(f64, f64)>,
    pub y_range: Option<(f64, f64)>,
    /// Corner of the legend.
    pub legend: Corner,
}

/// A figure: a title over a grid of panels.
#[derive(Debug, Clone, PartialEq)]
pub struct FigureSpec {
    pub number: u32,
    pub title: String,
    pub columns: usize,
    pub panel_size: (u32, u32),
    pub panels: Vec<Panel>,
}

const TITLE_H: u32 = 56;
const CAPTION_PX: u32 = 22;
const LABEL_PX: u32 = 19;
const TICK_PX: u32 = 16;
const LEGEND_PX: u32 = 15;
const X_AREA: u32 = 55;
const Y_AREA: u32 = 78;
const MARGIN: u32 = 14;
const CIRCLE_POINTS: usize = 180;

impl FigureSpec {
    /// Pixel size of the whole figure.
    pub fn size(&self) -> (u32, u32) {
        let cols = self.columns.max(1) as u32;
        let rows = self.panels.len().div_ceil(self.columns.max(1)).max(1) as u32;
        (self.panel_size.0 * cols, TITLE_H + self.panel_size.1 * rows)
    }

    /// Renders to `path` in `format` (written atomically).
    pub fn render(&self, path: &Path, format: ImageFormat) -> Result<(), ReportError> {
        if !font::ensure_registered() {
            return self.draw_err("the embedded font could not be registered");
        }
        let (w, h) = self.size();
        let bytes = match format {
            ImageFormat::Png => {
                let mut buf = vec![0u8; (w as usize) * (h as usize) * 3];
                {
                    let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
                    self.draw(&root)
                        .or_else(|e| self.draw_err(&e.to_string()))?;
                    root.present().or_else(|e| self.draw_err(&e.to_string()))?;
                }
                let mut png = Vec::new();
                image::ImageEncoder::write_image(
                    image::codecs::png::PngEncoder::new(&mut png),
                    &buf,
                    w,
                    h,
                    image::ExtendedColorType::Rgb8,
                )
                .or_else(|e| self.draw_err(&e.to_string()))?;
                png
            }
            ImageFormat::Svg => {
                let mut svg = String::new();
                {
                    let root = SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area();
                    self.draw(&root)
                        .or_else(|e| self.draw_err(&e.to_string()))?;
                    root.present().or_else(|e| self.draw_err(&e.to_string()))?;
                }
                svg.into_bytes()
            }
        };
        crate::store::parquet::write_bytes_atomic(path, &bytes).map_err(|e| ReportError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })
    }

    fn draw_err<T>(&self, message: &str) -> Result<T, ReportError> {
        Err(ReportError::Draw {
            figure: self.number,
            message: message.to_string(),
        })
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), Box<dyn Error>>
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE)?;
        let (body_title, body) = root.split_vertically(TITLE_H);
        body_title.titled(
            &self.title,
            (font::FAMILY, 26).into_font().style(FontStyle::Bold),
        )?;
        let cols = self.columns.max(1);
        let rows = self.panels.len().div_ceil(cols).max(1);
        let cells = body.split_evenly((rows, cols));
        for (panel, cell) in self.panels.iter().zip(cells.iter()) {
            draw_panel(cell, panel, self.panel_size)?;
        }
        Ok(())
    }
}

fn style_of(color: RGBColor, width: u32) -> ShapeStyle {
    ShapeStyle {
        color: color.to_rgba(),
        filled: false,
        stroke_width: width,
    }
}

fn circle_points(d: &Disc) -> Vec<(f64, f64)> {
    (0..=CIRCLE_POINTS)
        .map(|i| {
            let t = std::f64::consts::TAU * i as f64 / CIRCLE_POINTS as f64;
            (
                d.center.0 + d.radius * t.cos(),
                d.center.1 + d.radius * t.sin(),
            )
        })
        .collect()
}

/// Finite data bounds of a panel: ((x0, x1), (y0, y1)).
fn bounds(p: &Panel) -> Option<((f64, f64), (f64, f64))> {
    let mut xs = Vec::new();
    let mut ys = Vec::new();
    let mut add = |x: f64, y: f64| {
        if x.is_finite() && y.is_finite() {
            xs.push(x);
            ys.push(y);
        }
    };
    for l in &p.lines {
        l.points.iter().for_each(|&(x, y)| add(x, y));
    }
    for m in &p.markers {
        m.points.iter().for_each(|&(x, y)| add(x, y));
    }
    for d in &p.discs {
        add(d.center.0 - d.radius, d.center.1 - d.radius);
        add(d.center.0 + d.radius, d.center.1 + d.radius);
    }
    if xs.is_empty() {
        return None;
    }
    let mm = |v: &[f64]| {
        v.iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(x), b.max(x))
            })
    };
    let (x, mut y) = (mm(&xs), mm(&ys));
    for h in &p.hlines {
        if h.y.is_finite() {
            y = (y.0.min(h.y), y.1.max(h.y));
        }
    }
    Some((x, y))
}

fn padded((lo, hi): (f64, f64), frac: f64) -> (f64, f64) {
    let span = hi - lo;
    if span <= 0.0 || !span.is_finite() {
        let d = if lo.abs() > 0.0 { lo.abs() * 0.1 } else { 1.0 };
        return (lo - d, hi + d);
    }
    (lo - frac * span, hi + frac * span)
}

/// Panel ranges, expanded to equal scale when asked (plot area of about `plot_px` pixels).
fn ranges(p: &Panel, plot_px: (f64, f64)) -> ((f64, f64), (f64, f64)) {
    let data = bounds(p);
    let mut x = p
        .x_range
        .or(data.map(|d| padded(d.0, 0.04)))
        .unwrap_or((0.0, 1.0));
    let mut y = p
        .y_range
        .or(data.map(|d| padded(d.1, 0.06)))
        .unwrap_or((0.0, 1.0));
    if p.equal_aspect && plot_px.0 > 0.0 && plot_px.1 > 0.0 {
        let (sx, sy) = ((x.1 - x.0) / plot_px.0, (y.1 - y.0) / plot_px.1);
        if sx > sy {
            let c = 0.5 * (y.0 + y.1);
            let half = 0.5 * sx * plot_px.1;
            y = (c - half, c + half);
        } else {
            let c = 0.5 * (x.0 + x.1);
            let half = 0.5 * sy * plot_px.0;
            x = (c - half, c + half);
        }
    }
    (x, y)
}

/// Splits at non-finite points.
fn segments(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut out = Vec::new();
    let mut cur = Vec::new();
    for &(x, y) in points {
        if x.is_finite() && y.is_finite() {
            cur.push((x, y));
        } else if !cur.is_empty() {
            out.push(std::mem::take(&mut cur));
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    p: &Panel,
    size: (u32, u32),
) -> Result<(), Box<dyn Error>>
where
    DB::ErrorType: 'static,
{
    let plot_px = (
        size.0.saturating_sub(Y_AREA + 2 * MARGIN) as f64,
        size.1.saturating_sub(X_AREA + 2 * MARGIN + CAPTION_PX + 12) as f64,
    );
    let ((x0, x1), (y0, y1)) = ranges(p, plot_px);
    let mut chart = ChartBuilder::on(area)
        .margin(MARGIN)
        .caption(&p.title, (font::FAMILY, CAPTION_PX))
        .x_label_area_size(X_AREA)
        .y_label_area_size(Y_AREA)
        .build_cartesian_2d(x0..x1, y0..y1)?;
    chart
        .configure_mesh()
        .x_desc(&p.x_label)
        .y_desc(&p.y_label)
        .axis_desc_style((font::FAMILY, LABEL_PX))
        .label_style((font::FAMILY, TICK_PX))
        .light_line_style(RGBColor(236, 236, 236))
        .bold_line_style(RGBColor(210, 210, 210))
        .x_labels(7)
        .y_labels(7)
        .draw()?;
    let mut labelled = false;
    for d in p.discs.iter().filter(|d| d.filled) {
        let pts = circle_points(d);
        let color = d.color;
        let ann =
            chart.draw_series(std::iter::once(Polygon::new(pts, color.mix(0.85).filled())))?;
        if let Some(l) = &d.label {
            labelled = true;
            ann.label(l.as_str()).legend(move |(x, y)| {
                Rectangle::new([(x, y - 6), (x + 20, y + 6)], color.mix(0.85).filled())
            });
        }
    }
    let mut stroked: Vec<Line> = p
        .discs
        .iter()
        .filter(|d| !d.filled)
        .map(|d| Line {
            label: d.label.clone(),
            points: circle_points(d),
            color: d.color,
            width: 2,
            stroke: d.stroke,
        })
        .collect();
    stroked.extend(p.hlines.iter().map(|h| Line {
        label: h.label.clone(),
        points: vec![(x0, h.y), (x1, h.y)],
        color: h.color,
        width: 2,
        stroke: h.stroke,
    }));
    for line in p.lines.iter().chain(stroked.iter()) {
        let style = style_of(line.color, line.width);
        let mut first = true;
        for seg in segments(&line.points) {
            let ann = match line.stroke {
                Stroke::Solid => chart.draw_series(LineSeries::new(seg, style))?,
                Stroke::Dashed => chart.draw_series(DashedLineSeries::new(seg, 9, 6, style))?,
                Stroke::Dotted => chart.draw_series(DashedLineSeries::new(seg, 2, 5, style))?,
            };
            if first {
                if let Some(l) = &line.label {
                    labelled = true;
                    let (color, w) = (line.color, line.width.max(2));
                    ann.label(l.as_str()).legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], style_of(color, w))
                    });
                }
            }
            first = false;
        }
    }
    for m in &p.markers {
        let color = m.color;
        let size = m.size;
        let ann = chart.draw_series(
            m.points
                .iter()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .map(move |&pt| Circle::new(pt, size, color.filled())),
        )?;
        if let Some(l) = &m.label {
            labelled = true;
            ann.label(l.as_str())
                .legend(move |(x, y)| Circle::new((x + 10, y), size.max(3), color.filled()));
        }
    }
    if labelled {
        chart
            .configure_series_labels()
            .position(match p.legend {
                Corner::UpperRight => SeriesLabelPosition::UpperRight,
                Corner::UpperLeft => SeriesLabelPosition::UpperLeft,
                Corner::LowerRight => SeriesLabelPosition::LowerRight,
                Corner::LowerLeft => SeriesLabelPosition::LowerLeft,
            })
            .label_font((font::FAMILY, LEGEND_PX))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(150, 150, 150))
            .draw()?;
    }
    Ok(())
}

/// Ten distinguishable colours (matplotlib's tab10) for trials and amplitudes.
pub const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Colour of item `i` (cycling).
pub fn color(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_break_at_nan() {
        let s = segments(&[(0.0, 1.0), (1.0, f64::NAN), (2.0, 2.0), (3.0, 3.0)]);
        assert_eq!(s, vec![vec![(0.0, 1.0)], vec![(2.0, 2.0), (3.0, 3.0)]]);
    }

    #[test]
    fn equal_aspect_gives_equal_scales() {
        let p = Panel {
            lines: vec![Line {
                label: None,
                points: vec![(0.0, 0.0), (100.0, 10.0)],
                color: BLACK,
                width: 1,
                stroke: Stroke::Solid,
            }],
            equal_aspect: true,
            ..Default::default()
        };
        let ((x0, x1), (y0, y1)) = ranges(&p, (400.0, 300.0));
        let rel = ((x1 - x0) / 400.0 - (y1 - y0) / 300.0).abs() / ((x1 - x0) / 400.0);
        assert!(rel < 1e-12, "scales differ by {rel}");
        assert!(x0 <= 0.0 && x1 >= 100.0 && y0 <= 0.0 && y1 >= 10.0);
    }
}
