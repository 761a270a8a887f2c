//! Figure descriptions as plain data (panels of lines, markers, circles and horizontal lines,
//! with axis labels and legends) and their rendering with plotters to PNG (bitmap backend,
//! encoded by `image`) or SVG. Builders in `figures` only fill these structs.

use super::font;
use super::ReportError;
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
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
    /// The candidate position covering the fewest data points.
    #[default]
    Auto,
    UpperRight,
    UpperLeft,
    UpperMiddle,
    LowerRight,
    LowerLeft,
    LowerMiddle,
}

/// Candidate legend positions of [`Corner::Auto`], in order of preference on ties.
const AUTO_CORNERS: [Corner; 6] = [
    Corner::UpperRight,
    Corner::UpperLeft,
    Corner::LowerRight,
    Corner::LowerLeft,
    Corner::UpperMiddle,
    Corner::LowerMiddle,
];
/// Approximate legend geometry [px]: per character of the longest label, per entry, frame.
const LEGEND_CHAR_PX: f64 = 8.5;
const LEGEND_ENTRY_PX: f64 = 20.0;
const LEGEND_FRAME_PX: f64 = 48.0;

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

/// Picks the legend position covering the fewest drawn points (segments are sampled so long
/// straight pieces count too). `labels` are the legend entries; ranges and pixel size of the plot.
fn auto_corner(
    p: &Panel,
    labels: &[&str],
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
    plot_px: (f64, f64),
) -> Corner {
    let longest = labels.iter().map(|l| l.chars().count()).max().unwrap_or(0) as f64;
    let w = ((longest * LEGEND_CHAR_PX + LEGEND_FRAME_PX) / plot_px.0.max(1.0)).min(1.0);
    let h = ((labels.len() as f64 * LEGEND_ENTRY_PX + 12.0) / plot_px.1.max(1.0)).min(1.0);
    let region = |c: Corner| -> ((f64, f64), (f64, f64)) {
        let xs = match c {
            Corner::UpperLeft | Corner::LowerLeft => (0.0, w),
            Corner::UpperMiddle | Corner::LowerMiddle => (0.5 - w / 2.0, 0.5 + w / 2.0),
            _ => (1.0 - w, 1.0),
        };
        let ys = match c {
            Corner::LowerLeft | Corner::LowerRight | Corner::LowerMiddle => (0.0, h),
            _ => (1.0 - h, 1.0),
        };
        (xs, ys)
    };
    let mut pts: Vec<(f64, f64)> = Vec::new();
    let norm = |(x, y): (f64, f64)| ((x - x0) / (x1 - x0), (y - y0) / (y1 - y0));
    let mut add_line = |points: &[(f64, f64)]| {
        for seg in segments(points) {
            for w2 in seg.windows(2) {
                let (a, b) = (norm(w2[0]), norm(w2[1]));
                let n = (((b.0 - a.0).abs() + (b.1 - a.1).abs()) * 40.0)
                    .ceil()
                    .max(1.0) as usize;
                for i in 0..n {
                    let t = i as f64 / n as f64;
                    pts.push((a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1)));
                }
            }
            if let Some(&last) = seg.last() {
                pts.push(norm(last));
            }
        }
    };
    for l in &p.lines {
        add_line(&l.points);
    }
    for d in &p.discs {
        add_line(&circle_points(d));
    }
    for h in &p.hlines {
        add_line(&[(x0, h.y), (x1, h.y)]);
    }
    for m in &p.markers {
        pts.extend(m.points.iter().map(|&q| norm(q)));
    }
    let count = |c: Corner| {
        let ((a, b), (lo, hi)) = region(c);
        pts.iter()
            .filter(|q| q.0 >= a && q.0 <= b && q.1 >= lo && q.1 <= hi)
            .count()
    };
    AUTO_CORNERS
        .into_iter()
        .min_by_key(|&c| count(c))
        .unwrap_or(Corner::UpperRight)
}

/// Clips a segment to the box (Liang–Barsky); None when it lies outside.
fn clip_segment(
    a: (f64, f64),
    b: (f64, f64),
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, a.0 - x0),
        (dx, x1 - a.0),
        (-dy, a.1 - y0),
        (dy, y1 - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    (t0 <= t1).then_some({
        (
            (a.0 + t0 * dx, a.1 + t0 * dy),
            (a.0 + t1 * dx, a.1 + t1 * dy),
        )
    })
}

/// Pieces of a polyline inside the box (plotters would pin outside points to the border).
fn clip_polyline(points: &[(f64, f64)], xr: (f64, f64), yr: (f64, f64)) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    for seg in segments(points) {
        if seg.len() == 1 {
            let p = seg[0];
            if p.0 >= xr.0 && p.0 <= xr.1 && p.1 >= yr.0 && p.1 <= yr.1 {
                out.push(seg);
            }
            continue;
        }
        let mut cur: Vec<(f64, f64)> = Vec::new();
        for w in seg.windows(2) {
            match clip_segment(w[0], w[1], xr, yr) {
                Some((a, b)) => {
                    if cur.last() != Some(&a) {
                        if !cur.is_empty() {
                            out.push(std::mem::take(&mut cur));
                        }
                        cur.push(a);
                    }
                    cur.push(b);
                }
                None => {
                    if !cur.is_empty() {
                        out.push(std::mem::take(&mut cur));
                    }
                }
            }
        }
        if !cur.is_empty() {
            out.push(cur);
        }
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
        for seg in clip_polyline(&line.points, (x0, x1), (y0, y1)) {
            let ann = match line.stroke {
                Stroke::Solid => chart.draw_series(LineSeries::new(seg, style))?,
                Stroke::Dashed => chart.draw_series(DashedLineSeries::new(seg, 9, 6, style))?,
                Stroke::Dotted => chart.draw_series(DashedLineSeries::new(seg, 2, 5, style))?,
            };
            if first {
                if let Some(l) = &line.label {
                    labelled = true;
                    let (color, w, stroke) = (line.color, line.width.max(2), line.stroke);
                    ann.label(l.as_str()).legend(move |(x, y)| {
                        let (dash, gap) = match stroke {
                            Stroke::Solid => (20, 0),
                            Stroke::Dashed => (6, 3),
                            Stroke::Dotted => (2, 3),
                        };
                        DashedPathElement::new(
                            vec![(x, y), (x + 21, y)],
                            dash,
                            gap,
                            style_of(color, w),
                        )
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
        let labels: Vec<&str> = p
            .lines
            .iter()
            .filter_map(|l| l.label.as_deref())
            .chain(p.markers.iter().filter_map(|m| m.label.as_deref()))
            .chain(p.discs.iter().filter_map(|d| d.label.as_deref()))
            .chain(p.hlines.iter().filter_map(|h| h.label.as_deref()))
            .collect();
        let corner = match p.legend {
            Corner::Auto => auto_corner(p, &labels, (x0, x1), (y0, y1), plot_px),
            c => c,
        };
        chart
            .configure_series_labels()
            .position(match corner {
                Corner::UpperLeft => SeriesLabelPosition::UpperLeft,
                Corner::UpperMiddle => SeriesLabelPosition::UpperMiddle,
                Corner::LowerRight => SeriesLabelPosition::LowerRight,
                Corner::LowerLeft => SeriesLabelPosition::LowerLeft,
                Corner::LowerMiddle => SeriesLabelPosition::LowerMiddle,
                Corner::UpperRight | Corner::Auto => SeriesLabelPosition::UpperRight,
            })
            .label_font((font::FAMILY, LEGEND_PX))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(150, 150, 150))
            .draw()?;
    }
    Ok(())
}

/// Ten distinguishable colours (matplotlib's tab10, red swapped) for trials and amplitudes.
pub const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    // tab10's red is replaced by teal: red marks bounds and safety circles.
    RGBColor(0, 128, 128),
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
    fn polylines_are_clipped_to_the_view() {
        let pieces = clip_polyline(
            &[(-1.0, 0.5), (0.5, 0.5), (2.0, 0.5), (2.0, 0.7), (0.5, 0.7)],
            (0.0, 1.0),
            (0.0, 1.0),
        );
        assert_eq!(
            pieces,
            vec![
                vec![(0.0, 0.5), (0.5, 0.5), (1.0, 0.5)],
                vec![(1.0, 0.7), (0.5, 0.7)]
            ]
        );
        assert!(clip_polyline(&[(2.0, 2.0), (3.0, 3.0)], (0.0, 1.0), (0.0, 1.0)).is_empty());
    }

    #[test]
    fn auto_legend_avoids_the_data() {
        // Data along the top edge and down the right side: the lower left is free.
        let p = Panel {
            lines: vec![Line {
                label: Some("trial 0".into()),
                points: vec![(0.0, 10.0), (10.0, 10.0), (10.0, 0.0)],
                color: BLACK,
                width: 1,
                stroke: Stroke::Solid,
            }],
            ..Default::default()
        };
        let c = auto_corner(&p, &["trial 0"], (0.0, 10.0), (0.0, 10.0), (600.0, 400.0));
        assert_eq!(c, Corner::LowerLeft);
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
