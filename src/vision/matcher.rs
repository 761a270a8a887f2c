//! Templates and template-matching backends. The score is the zero-mean normalized
//! cross-correlation, defined exactly as OpenCV's `TM_CCOEFF_NORMED`:
//!
//! R(x, y) = Σ T'(x', y')·I'(x + x', y + y') / √(Σ T'² · Σ I'²),
//! T' = T − mean(T), I' = I − mean of the image window under the template,
//!
//! with OpenCV's guards (a flat window scores 0, |R| is clipped to 1). Backends implement
//! [`TemplateMatcher`] and return a [`ScoreMap`] over template top-left positions; the localizer
//! does the peak search and sub-pixel refinement on that map, so any backend (pure Rust here, an
//! OpenCV `imgproc::match_template` one behind the `opencv` feature) gives the same positions when
//! its scores agree.
//!
//! The pure-Rust backend computes the numerator directly (Σ T'·I, since Σ T' = 0) with an
//! AXPY-style kernel over output rows (two template rows × 8 taps per pass) that the compiler
//! vectorizes; AVX-512F or AVX2 code is chosen at run time. Every path evaluates the same
//! expression tree without fused multiply-add, so results are bit-identical on every CPU. The
//! window sums Σ I, Σ I² come from summed-area tables in f64. Large maps are split over rows
//! with rayon.

use super::frame::{read_grey, Frame};
use super::VisionError;
use rayon::prelude::*;
use std::path::Path;

/// The files written by [`Template::save`].
#[derive(Debug, Clone, PartialEq)]
pub struct TemplateFiles {
    pub image: std::path::PathBuf,
    pub mask: Option<std::path::PathBuf>,
    pub meta: std::path::PathBuf,
}

/// `<stem>.json` beside a saved template.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TemplateMeta {
    width_px: usize,
    height_px: usize,
    /// Tip point inside the template [px], pixel (0, 0) centre = (0, 0).
    anchor_px: [f64; 2],
    /// Image file name, beside the JSON file.
    image: String,
    /// Mask file name (255 = used), masked templates only.
    mask: Option<String>,
    used_pixels: usize,
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// A template with its anchor: the tip point's position inside the template, in template pixel
/// coordinates (pixel (0, 0) centre = (0, 0)).
///
/// Optionally masked: only mask pixels take part in the correlation (OpenCV's `matchTemplate`
/// with a binary mask: T' and I' are taken over the mask, with mask means). A mask on the probe
/// and a thin band around it keeps nearby objects out of the score.
#[derive(Debug, Clone, PartialEq)]
pub struct Template {
    width: usize,
    height: usize,
    pixels: Vec<f32>,
    /// T − mean over the mask inside the mask, 0 outside.
    zero_mean: Vec<f32>,
    norm: f64,
    anchor_px: [f64; 2],
    mask: Option<Vec<bool>>,
    /// Mask runs (row, first column, end column) — used for the window sums.
    runs: Vec<(usize, usize, usize)>,
    /// Pixels taking part (mask count, or width · height).
    count: usize,
}

impl Template {
    /// Builds a template from row-major grey pixels. Errors: empty, non-finite, or constant.
    pub fn new(
        width: usize,
        height: usize,
        pixels: Vec<f32>,
        anchor_px: [f64; 2],
    ) -> Result<Template, VisionError> {
        if width == 0 || height == 0 || pixels.is_empty() {
            return Err(VisionError::EmptyTemplate);
        }
        if pixels.len() != width * height {
            return Err(VisionError::InvalidSetting {
                field: "template pixels".into(),
                reason: format!("{} values for a {width} x {height} template", pixels.len()),
            });
        }
        if pixels.iter().any(|v| !v.is_finite()) {
            return Err(VisionError::InvalidSetting {
                field: "template pixels".into(),
                reason: "contains a non-finite value".into(),
            });
        }
        if !anchor_px[0].is_finite() || !anchor_px[1].is_finite() {
            return Err(VisionError::InvalidSetting {
                field: "anchor_px".into(),
                reason: format!("{anchor_px:?} is not finite"),
            });
        }
        Template::build(width, height, pixels, anchor_px, None)
    }

    /// The same template restricted to `mask` (row-major, `true` = used). Errors: wrong size,
    /// empty mask, constant inside the mask.
    pub fn with_mask(self, mask: Vec<bool>) -> Result<Template, VisionError> {
        if mask.len() != self.width * self.height {
            return Err(VisionError::InvalidSetting {
                field: "template mask".into(),
                reason: format!(
                    "{} values for a {} x {} template",
                    mask.len(),
                    self.width,
                    self.height
                ),
            });
        }
        Template::build(
            self.width,
            self.height,
            self.pixels,
            self.anchor_px,
            Some(mask),
        )
    }

    fn build(
        width: usize,
        height: usize,
        pixels: Vec<f32>,
        anchor_px: [f64; 2],
        mask: Option<Vec<bool>>,
    ) -> Result<Template, VisionError> {
        let used = |k: usize| mask.as_ref().is_none_or(|m| m[k]);
        let count = (0..pixels.len()).filter(|&k| used(k)).count();
        if count == 0 {
            return Err(VisionError::EmptyTemplate);
        }
        let n = count as f64;
        let mean = (0..pixels.len())
            .filter(|&k| used(k))
            .map(|k| pixels[k] as f64)
            .sum::<f64>()
            / n;
        let zero_mean: Vec<f32> = (0..pixels.len())
            .map(|k| {
                if used(k) {
                    (pixels[k] as f64 - mean) as f32
                } else {
                    0.0
                }
            })
            .collect();
        let norm = zero_mean
            .iter()
            .map(|&v| v as f64 * v as f64)
            .sum::<f64>()
            .sqrt();
        // A template whose RMS deviation is below 1e-6 of full scale carries no pattern.
        if norm <= 1e-6 * n.sqrt() {
            return Err(VisionError::FlatTemplate);
        }
        let mut runs = Vec::new();
        if mask.is_some() {
            for r in 0..height {
                let mut c = 0;
                while c < width {
                    if used(r * width + c) {
                        let start = c;
                        while c < width && used(r * width + c) {
                            c += 1;
                        }
                        runs.push((r, start, c));
                    } else {
                        c += 1;
                    }
                }
            }
        }
        Ok(Template {
            width,
            height,
            pixels,
            zero_mean,
            norm,
            anchor_px,
            mask,
            runs,
            count,
        })
    }

    /// The mask, when the template is masked.
    pub fn mask(&self) -> Option<&[bool]> {
        self.mask.as_deref()
    }
    /// Pixels taking part in the correlation.
    pub fn used_pixels(&self) -> usize {
        self.count
    }

    /// Cuts the window `[left, left + width) × [top, top + height)` out of `frame`; the anchor is
    /// the tip point `tip_px` (frame pixel coordinates) relative to the window.
    pub fn from_frame(
        frame: &Frame,
        left: usize,
        top: usize,
        width: usize,
        height: usize,
        tip_px: [f64; 2],
    ) -> Result<Template, VisionError> {
        if width == 0 || height == 0 {
            return Err(VisionError::EmptyTemplate);
        }
        if left + width > frame.width() || top + height > frame.height() {
            return Err(VisionError::TemplateWindow {
                reason: format!(
                    "[{left}, {}) x [{top}, {}) does not fit in the {} x {} frame",
                    left + width,
                    top + height,
                    frame.width(),
                    frame.height()
                ),
            });
        }
        let mut px = Vec::with_capacity(width * height);
        for y in top..top + height {
            px.extend_from_slice(&frame.row(y)[left..left + width]);
        }
        Template::new(
            width,
            height,
            px,
            [tip_px[0] - left as f64, tip_px[1] - top as f64],
        )
    }

    /// Cuts a `width × height` window centred on the (clicked) point `tip_px`, which becomes the
    /// anchor.
    pub fn around(
        frame: &Frame,
        tip_px: [f64; 2],
        width: usize,
        height: usize,
    ) -> Result<Template, VisionError> {
        let left = (tip_px[0] - (width as f64 - 1.0) / 2.0).round();
        let top = (tip_px[1] - (height as f64 - 1.0) / 2.0).round();
        if !(left >= 0.0 && top >= 0.0) {
            return Err(VisionError::TemplateWindow {
                reason: format!("around {tip_px:?} starts outside the frame"),
            });
        }
        Template::from_frame(frame, left as usize, top as usize, width, height, tip_px)
    }

    /// Loads a template image (PNG/TIFF, 8 or 16 bit); `anchor_px` defaults to the centre.
    pub fn load(path: &Path, anchor_px: Option<[f64; 2]>) -> Result<Template, VisionError> {
        let (w, h, px) = read_grey(path)?;
        let anchor = anchor_px.unwrap_or([(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0]);
        Template::new(w, h, px, anchor)
    }

    /// Saves the template so other tools can check a localization: `path` gets the grey
    /// pixels as a 16-bit PNG, `<stem>.mask.png` the mask (255 = used, masked templates only) and
    /// `<stem>.json` the anchor and geometry. [`Template::load_saved`] reads the three back to
    /// the same template. Each file is written to a temporary name and renamed.
    pub fn save(&self, path: &Path) -> Result<TemplateFiles, VisionError> {
        let stem = path.with_extension("");
        let mask_path = self.mask.as_ref().map(|_| stem.with_extension("mask.png"));
        let json_path = stem.with_extension("json");
        self.to_frame()
            .save_png(path, super::frame::BitDepth::Sixteen)?;
        if let (Some(m), Some(mp)) = (&self.mask, &mask_path) {
            let px: Vec<f32> = m.iter().map(|&u| if u { 1.0 } else { 0.0 }).collect();
            Frame::new(self.width, self.height, px, 1.0, [0.0, 0.0], 0.0, 0.0)
                .expect("mask has the template's size")
                .save_png(mp, super::frame::BitDepth::Eight)?;
        }
        let meta = TemplateMeta {
            width_px: self.width,
            height_px: self.height,
            anchor_px: self.anchor_px,
            image: file_name(path),
            mask: mask_path.as_deref().map(file_name),
            used_pixels: self.count,
        };
        let text = serde_json::to_string_pretty(&meta).expect("plain data serializes");
        crate::store::parquet::write_bytes_atomic(&json_path, text.as_bytes()).map_err(|e| {
            VisionError::Write {
                path: json_path.display().to_string(),
                reason: e.to_string(),
            }
        })?;
        Ok(TemplateFiles {
            image: path.to_path_buf(),
            mask: mask_path,
            meta: json_path,
        })
    }

    /// Reads a template written by [`Template::save`] from its `.json` file or its image path
    /// (the `.json` beside it): pixels, anchor and mask exactly as saved (pixels to 16 bits).
    pub fn load_saved(path: &Path) -> Result<Template, VisionError> {
        let json_path = path.with_extension("json");
        let text =
            std::fs::read_to_string(&json_path).map_err(|e| VisionError::UnreadableFrame {
                path: json_path.display().to_string(),
                reason: e.to_string(),
            })?;
        let meta: TemplateMeta = serde_json::from_str(&text).map_err(|e| VisionError::Sidecar {
            path: json_path.display().to_string(),
            line: e.line(),
            reason: e.to_string(),
        })?;
        let dir = json_path.parent().unwrap_or(Path::new("."));
        let t = Template::load(&dir.join(&meta.image), Some(meta.anchor_px))?;
        if (t.width, t.height) != (meta.width_px, meta.height_px) {
            return Err(VisionError::InvalidSetting {
                field: "template image".into(),
                reason: format!(
                    "{} is {} x {} px, {} says {} x {}",
                    meta.image,
                    t.width,
                    t.height,
                    json_path.display(),
                    meta.width_px,
                    meta.height_px
                ),
            });
        }
        match &meta.mask {
            None => Ok(t),
            Some(m) => {
                let (w, h, px) = read_grey(&dir.join(m))?;
                if (w, h) != (t.width, t.height) {
                    return Err(VisionError::InvalidSetting {
                        field: "template mask".into(),
                        reason: format!(
                            "{m} is {w} x {h} px, the template {} x {}",
                            t.width, t.height
                        ),
                    });
                }
                t.with_mask(px.iter().map(|&v| v > 0.5).collect())
            }
        }
    }

    /// The template as a frame (scale 1, time 0), e.g. to save it with [`Frame::save_png`].
    pub fn to_frame(&self) -> Frame {
        Frame::new(
            self.width,
            self.height,
            self.pixels.clone(),
            1.0,
            [0.0, 0.0],
            0.0,
            0.0,
        )
        .expect("a valid template is a valid frame")
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn pixels(&self) -> &[f32] {
        &self.pixels
    }
    /// Template minus its mean (T').
    pub fn zero_mean(&self) -> &[f32] {
        &self.zero_mean
    }
    /// √(Σ T'²).
    pub fn norm(&self) -> f64 {
        self.norm
    }
    /// Tip point inside the template [px].
    pub fn anchor_px(&self) -> [f64; 2] {
        self.anchor_px
    }

    /// Checks that the template fits in `frame`.
    pub fn check_fits(&self, frame: &Frame) -> Result<(), VisionError> {
        if self.width > frame.width() || self.height > frame.height() {
            return Err(VisionError::TemplateLargerThanImage {
                template_w: self.width,
                template_h: self.height,
                image_w: frame.width(),
                image_h: frame.height(),
            });
        }
        Ok(())
    }
}

/// An inclusive range of template top-left positions `[x0, x1] × [y0, y1]` to score.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SearchRegion {
    pub x0: usize,
    pub y0: usize,
    pub x1: usize,
    pub y1: usize,
}

impl SearchRegion {
    /// Every position where the template fits in the frame.
    pub fn full(frame: &Frame, template: &Template) -> Result<SearchRegion, VisionError> {
        template.check_fits(frame)?;
        Ok(SearchRegion {
            x0: 0,
            y0: 0,
            x1: frame.width() - template.width(),
            y1: frame.height() - template.height(),
        })
    }

    /// Positions whose tip point lies within `radius_px` (per axis) of `tip_px`, clipped to the
    /// frame. A prediction far outside the frame gives the nearest valid band.
    pub fn around_tip(
        frame: &Frame,
        template: &Template,
        tip_px: [f64; 2],
        radius_px: f64,
    ) -> Result<SearchRegion, VisionError> {
        let full = SearchRegion::full(frame, template)?;
        let a = template.anchor_px();
        let clip = |v: f64, hi: usize| v.clamp(0.0, hi as f64) as usize;
        let cx = tip_px[0] - a[0];
        let cy = tip_px[1] - a[1];
        Ok(SearchRegion {
            x0: clip((cx - radius_px).floor(), full.x1),
            x1: clip((cx + radius_px).ceil(), full.x1),
            y0: clip((cy - radius_px).floor(), full.y1),
            y1: clip((cy + radius_px).ceil(), full.y1),
        })
    }

    pub fn width(&self) -> usize {
        self.x1 - self.x0 + 1
    }
    pub fn height(&self) -> usize {
        self.y1 - self.y0 + 1
    }
    pub fn positions(&self) -> usize {
        self.width() * self.height()
    }
}

/// Scores over a [`SearchRegion`]: `scores[(y − y0)·width + (x − x0)]` for top-left (x, y).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ScoreMap {
    pub x0: usize,
    pub y0: usize,
    pub width: usize,
    pub height: usize,
    pub scores: Vec<f32>,
}

impl ScoreMap {
    /// Score at map coordinates (i, j) = top-left (x0 + i, y0 + j).
    pub fn at(&self, i: usize, j: usize) -> f32 {
        self.scores[j * self.width + i]
    }
    /// Map coordinates and value of the highest score (first one on ties, row-major).
    pub fn argmax(&self) -> Option<(usize, usize, f32)> {
        let mut best: Option<(usize, f32)> = None;
        for (k, &v) in self.scores.iter().enumerate() {
            if best.is_none_or(|(_, b)| v > b) {
                best = Some((k, v));
            }
        }
        best.map(|(k, v)| (k % self.width, k / self.width, v))
    }
    /// Resets the map to `region` (reusing the allocation) with all scores 0.
    pub fn reset(&mut self, region: SearchRegion) {
        self.x0 = region.x0;
        self.y0 = region.y0;
        self.width = region.width();
        self.height = region.height();
        self.scores.clear();
        self.scores.resize(self.width * self.height, 0.0);
    }
}

/// A template-matching backend producing `TM_CCOEFF_NORMED` scores.
pub trait TemplateMatcher: Send + Sync + std::fmt::Debug {
    /// Short backend name (`"rust"`, `"opencv"`).
    fn name(&self) -> &'static str;
    /// Scores every top-left position of `region` into `out` (resized as needed).
    fn match_region(
        &self,
        frame: &Frame,
        template: &Template,
        region: SearchRegion,
        out: &mut ScoreMap,
    ) -> Result<(), VisionError>;
}

/// Pure-Rust backend (default build).
#[derive(Debug, Clone)]
pub struct PureRustMatcher {
    /// Maps with at least this many positions are computed in parallel (rayon) by rows.
    pub parallel_min_positions: usize,
}

impl Default for PureRustMatcher {
    fn default() -> Self {
        PureRustMatcher {
            parallel_min_positions: 20_000,
        }
    }
}

/// Summed-area tables of I and I² over a window of the frame, in f64.
struct SumTables {
    w1: usize,
    s1: Vec<f64>,
    s2: Vec<f64>,
}

impl SumTables {
    fn new(frame: &Frame, x0: usize, y0: usize, ww: usize, wh: usize) -> SumTables {
        let w1 = ww + 1;
        let mut s1 = vec![0.0f64; w1 * (wh + 1)];
        let mut s2 = vec![0.0f64; w1 * (wh + 1)];
        for y in 0..wh {
            let row = &frame.row(y0 + y)[x0..x0 + ww];
            let (mut r1, mut r2) = (0.0f64, 0.0f64);
            for (x, &v) in row.iter().enumerate() {
                let v = v as f64;
                r1 += v;
                r2 += v * v;
                let k = (y + 1) * w1 + x + 1;
                s1[k] = s1[k - w1] + r1;
                s2[k] = s2[k - w1] + r2;
            }
        }
        SumTables { w1, s1, s2 }
    }
    /// (Σ I, Σ I²) over the rectangle with window corner (x, y) and size (w, h).
    #[inline]
    fn rect(&self, x: usize, y: usize, w: usize, h: usize) -> (f64, f64) {
        let a = y * self.w1 + x;
        let b = a + w;
        let c = (y + h) * self.w1 + x;
        let d = c + w;
        (
            self.s1[d] - self.s1[b] - self.s1[c] + self.s1[a],
            self.s2[d] - self.s2[b] - self.s2[c] + self.s2[a],
        )
    }
}

/// Row prefix sums of I and I² over a window of the frame, in f64: `p[y·w1 + x] = Σ_{c < x}`.
/// Masked window sums add one difference per mask run, vectorized along an output row.
struct RowPrefix {
    w1: usize,
    p1: Vec<f64>,
    p2: Vec<f64>,
}

impl RowPrefix {
    fn new(frame: &Frame, x0: usize, y0: usize, ww: usize, wh: usize) -> RowPrefix {
        let w1 = ww + 1;
        let mut p1 = vec![0.0f64; w1 * wh];
        let mut p2 = vec![0.0f64; w1 * wh];
        for y in 0..wh {
            let row = &frame.row(y0 + y)[x0..x0 + ww];
            let (mut r1, mut r2) = (0.0f64, 0.0f64);
            for (x, &v) in row.iter().enumerate() {
                let v = v as f64;
                r1 += v;
                r2 += v * v;
                p1[y * w1 + x + 1] = r1;
                p2[y * w1 + x + 1] = r2;
            }
        }
        RowPrefix { w1, p1, p2 }
    }

    /// Masked window sums for output row `j`: acc[i] = Σ over runs of the run's row sum at
    /// output position i. Dispatches to a wider-vector build of the same code (the same
    /// operations in the same order, no fused multiply-add, so every CPU gives the same bits).
    fn masked_row(
        &self,
        runs: &[(usize, usize, usize)],
        j: usize,
        acc1: &mut Vec<f64>,
        acc2: &mut Vec<f64>,
        ow: usize,
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports AVX-512F (checked just above).
                unsafe { self.masked_row_avx512(runs, j, acc1, acc2, ow) };
                return;
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above).
                unsafe { self.masked_row_avx2(runs, j, acc1, acc2, ow) };
                return;
            }
        }
        self.masked_row_generic(runs, j, acc1, acc2, ow)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn masked_row_avx512(
        &self,
        runs: &[(usize, usize, usize)],
        j: usize,
        acc1: &mut Vec<f64>,
        acc2: &mut Vec<f64>,
        ow: usize,
    ) {
        self.masked_row_generic(runs, j, acc1, acc2, ow)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn masked_row_avx2(
        &self,
        runs: &[(usize, usize, usize)],
        j: usize,
        acc1: &mut Vec<f64>,
        acc2: &mut Vec<f64>,
        ow: usize,
    ) {
        self.masked_row_generic(runs, j, acc1, acc2, ow)
    }

    #[inline(always)]
    fn masked_row_generic(
        &self,
        runs: &[(usize, usize, usize)],
        j: usize,
        acc1: &mut Vec<f64>,
        acc2: &mut Vec<f64>,
        ow: usize,
    ) {
        acc1.clear();
        acc1.resize(ow, 0.0);
        acc2.clear();
        acc2.resize(ow, 0.0);
        for &(r, c0, c1) in runs {
            let base = (j + r) * self.w1;
            let (lo1, hi1) = (
                &self.p1[base + c0..base + c0 + ow],
                &self.p1[base + c1..base + c1 + ow],
            );
            for ((o, &h), &l) in acc1.iter_mut().zip(hi1).zip(lo1) {
                *o += h - l;
            }
            let (lo2, hi2) = (
                &self.p2[base + c0..base + c0 + ow],
                &self.p2[base + c1..base + c1 + ow],
            );
            for ((o, &h), &l) in acc2.iter_mut().zip(hi2).zip(lo2) {
                *o += h - l;
            }
        }
    }
}

/// OpenCV's normalization of a correlation numerator (templmatch.cpp, `common_matchTemplate`).
#[inline]
fn normalize(num: f64, sum1: f64, sum2: f64, n: f64, templ_norm: f64) -> f32 {
    let mean2 = sum1 * sum1 / n;
    let diff2 = (sum2 - mean2).max(0.0);
    let t = if diff2 <= (0.5f64).min(10.0 * f32::EPSILON as f64 * sum2) {
        0.0
    } else {
        diff2.sqrt() * templ_norm
    };
    let r = if num.abs() < t {
        num / t
    } else if num.abs() < t * 1.125 {
        num.signum()
    } else {
        0.0
    };
    r as f32
}

/// acc[i] += Σ_tx t[tx] · img[i + tx] (one template row against one image row), 4 taps at a
/// time; `img.len() ≥ acc.len() + t.len() − 1`.
#[inline(always)]
fn correlate_row_generic(acc: &mut [f32], img: &[f32], t: &[f32]) {
    let n = acc.len();
    let mut tx = 0;
    while tx + 8 <= t.len() {
        let k: [f32; 8] = t[tx..tx + 8].try_into().expect("8 taps");
        correlate_8(acc, &img[tx..tx + n + 7], &k);
        tx += 8;
    }
    while tx + 4 <= t.len() {
        let (a, b, c, d) = (t[tx], t[tx + 1], t[tx + 2], t[tx + 3]);
        let r0 = &img[tx..tx + n];
        let r1 = &img[tx + 1..tx + 1 + n];
        let r2 = &img[tx + 2..tx + 2 + n];
        let r3 = &img[tx + 3..tx + 3 + n];
        for ((((o, &x0), &x1), &x2), &x3) in acc.iter_mut().zip(r0).zip(r1).zip(r2).zip(r3) {
            *o += a * x0 + b * x1 + c * x2 + d * x3;
        }
        tx += 4;
    }
    while tx < t.len() {
        let a = t[tx];
        for (o, &x) in acc.iter_mut().zip(&img[tx..tx + n]) {
            *o += a * x;
        }
        tx += 1;
    }
}

/// Numerators of one output row: out[i] = Σ_ty Σ_tx T'[ty][tx] · I[y + ty][x0 + i + tx].
#[inline(always)]
fn numerator_row_generic(out: &mut [f32], frame: &Frame, template: &Template, x0: usize, y: usize) {
    numerator_row_impl::<true>(out, frame, template, x0, y)
}

/// The numerator kernel. With `SKIP_ZERO`, 8-tap chunks whose template taps are all zero (a
/// masked template is 0 outside its mask) are skipped, and a chunk pair with one zero half
/// adds only the other half. Exact: the skipped terms are products of 0 with finite pixels,
/// i.e. ±0, and adding ±0 to a sum that starts at +0 changes no bit; the order of the other
/// terms is kept.
#[inline(always)]
fn numerator_row_impl<const SKIP_ZERO: bool>(
    out: &mut [f32],
    frame: &Frame,
    template: &Template,
    x0: usize,
    y: usize,
) {
    out.iter_mut().for_each(|v| *v = 0.0);
    let tw = template.width();
    let n = out.len();
    let span = n + tw - 1;
    let zero = |k: &[f32; 8]| SKIP_ZERO && k.iter().all(|v| *v == 0.0);
    let mut ty = 0;
    // Two template rows per pass, 8 taps each: 16 products per load/store of the accumulator.
    while ty + 2 <= template.height() {
        let ia = &frame.row(y + ty)[x0..x0 + span];
        let ib = &frame.row(y + ty + 1)[x0..x0 + span];
        let ta = &template.zero_mean()[ty * tw..(ty + 1) * tw];
        let tb = &template.zero_mean()[(ty + 1) * tw..(ty + 2) * tw];
        let mut tx = 0;
        while tx + 8 <= tw {
            let ka: [f32; 8] = ta[tx..tx + 8].try_into().expect("8 taps");
            let kb: [f32; 8] = tb[tx..tx + 8].try_into().expect("8 taps");
            let ra = &ia[tx..tx + n + 7];
            let rb = &ib[tx..tx + n + 7];
            match (zero(&ka), zero(&kb)) {
                (true, true) => {}
                (true, false) => correlate_8(out, rb, &kb),
                (false, true) => correlate_8(out, ra, &ka),
                (false, false) => {
                    for (i, o) in out.iter_mut().enumerate() {
                        let a = &ra[i..i + 8];
                        let b = &rb[i..i + 8];
                        *o += ((ka[0] * a[0] + ka[1] * a[1] + ka[2] * a[2] + ka[3] * a[3])
                            + (ka[4] * a[4] + ka[5] * a[5] + ka[6] * a[6] + ka[7] * a[7]))
                            + ((kb[0] * b[0] + kb[1] * b[1] + kb[2] * b[2] + kb[3] * b[3])
                                + (kb[4] * b[4] + kb[5] * b[5] + kb[6] * b[6] + kb[7] * b[7]));
                    }
                }
            }
            tx += 8;
        }
        if tx < tw {
            correlate_row_generic(out, &ia[tx..], &ta[tx..]);
            correlate_row_generic(out, &ib[tx..], &tb[tx..]);
        }
        ty += 2;
    }
    if ty < template.height() {
        let img = &frame.row(y + ty)[x0..x0 + span];
        let t = &template.zero_mean()[ty * tw..(ty + 1) * tw];
        correlate_row_generic(out, img, t);
    }
}

/// acc[i] += Σ_{tx<8} k[tx] · r[i + tx], grouped as one half of the paired kernel above.
#[inline(always)]
fn correlate_8(acc: &mut [f32], r: &[f32], k: &[f32; 8]) {
    for (i, o) in acc.iter_mut().enumerate() {
        let w = &r[i..i + 8];
        *o += (k[0] * w[0] + k[1] * w[1] + k[2] * w[2] + k[3] * w[3])
            + (k[4] * w[4] + k[5] * w[5] + k[6] * w[6] + k[7] * w[7]);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn numerator_row_avx2(out: &mut [f32], frame: &Frame, template: &Template, x0: usize, y: usize) {
    numerator_row_generic(out, frame, template, x0, y)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn numerator_row_avx512(out: &mut [f32], frame: &Frame, template: &Template, x0: usize, y: usize) {
    numerator_row_generic(out, frame, template, x0, y)
}

fn numerator_row(out: &mut [f32], frame: &Frame, template: &Template, x0: usize, y: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked just above).
            unsafe { numerator_row_avx512(out, frame, template, x0, y) };
            return;
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            unsafe { numerator_row_avx2(out, frame, template, x0, y) };
            return;
        }
    }
    numerator_row_generic(out, frame, template, x0, y)
}

impl TemplateMatcher for PureRustMatcher {
    fn name(&self) -> &'static str {
        "rust"
    }

    fn match_region(
        &self,
        frame: &Frame,
        template: &Template,
        region: SearchRegion,
        out: &mut ScoreMap,
    ) -> Result<(), VisionError> {
        template.check_fits(frame)?;
        let (tw, th) = (template.width(), template.height());
        if region.x0 > region.x1
            || region.y0 > region.y1
            || region.x1 + tw > frame.width()
            || region.y1 + th > frame.height()
        {
            return Err(VisionError::InvalidSetting {
                field: "search region".into(),
                reason: format!("{region:?} does not fit a {tw} x {th} template in the frame"),
            });
        }
        out.reset(region);
        let ow = region.width();
        let (ww, wh) = (ow + tw - 1, region.height() + th - 1);
        let n = template.used_pixels() as f64;
        let tn = template.norm();
        let masked = template.mask().is_some();
        let boxes = (!masked).then(|| SumTables::new(frame, region.x0, region.y0, ww, wh));
        let rows = masked.then(|| RowPrefix::new(frame, region.x0, region.y0, ww, wh));
        let do_row = |j: usize, row: &mut [f32], acc: &mut (Vec<f64>, Vec<f64>)| {
            numerator_row(row, frame, template, region.x0, region.y0 + j);
            if let Some(rp) = &rows {
                rp.masked_row(&template.runs, j, &mut acc.0, &mut acc.1, ow);
                for ((v, &s1), &s2) in row.iter_mut().zip(&acc.0).zip(&acc.1) {
                    *v = normalize(*v as f64, s1, s2, n, tn);
                }
            } else if let Some(sums) = &boxes {
                for (i, v) in row.iter_mut().enumerate() {
                    let (s1, s2) = sums.rect(i, j, tw, th);
                    *v = normalize(*v as f64, s1, s2, n, tn);
                }
            }
        };
        if region.positions() >= self.parallel_min_positions {
            out.scores.par_chunks_mut(ow).enumerate().for_each_init(
                || (Vec::new(), Vec::new()),
                |acc, (j, row)| do_row(j, row, acc),
            );
        } else {
            let mut acc = (Vec::new(), Vec::new());
            for (j, row) in out.scores.chunks_mut(ow).enumerate() {
                do_row(j, row, &mut acc);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct evaluation of the TM_CCOEFF_NORMED definition in f64 (reference), over the mask
    /// when there is one.
    fn reference_score(frame: &Frame, t: &Template, x: usize, y: usize) -> f64 {
        let used = |k: usize| t.mask().is_none_or(|m| m[k]);
        let mut win = Vec::new();
        let mut tpl = Vec::new();
        for ty in 0..t.height() {
            for tx in 0..t.width() {
                if used(ty * t.width() + tx) {
                    win.push(frame.pixel(x + tx, y + ty) as f64);
                    tpl.push(t.pixels()[ty * t.width() + tx] as f64);
                }
            }
        }
        let n = win.len() as f64;
        let mi = win.iter().sum::<f64>() / n;
        let mt = tpl.iter().sum::<f64>() / n;
        let (mut num, mut si, mut st) = (0.0, 0.0, 0.0);
        for (iv, tv) in win.iter().zip(&tpl) {
            num += (tv - mt) * (iv - mi);
            si += (iv - mi).powi(2);
            st += (tv - mt).powi(2);
        }
        num / (si * st).sqrt()
    }

    fn pseudo_frame(w: usize, h: usize, seed: u64) -> Frame {
        let mut s = seed;
        let px = (0..w * h)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 40) as f32 / (1u64 << 24) as f32
            })
            .collect();
        Frame::new(w, h, px, 1.0, [0.0; 2], 0.0, 0.0).unwrap()
    }

    #[test]
    fn scores_match_the_definition() {
        let f = pseudo_frame(60, 45, 1);
        let t = Template::from_frame(&f, 20, 11, 13, 9, [26.0, 15.0]).unwrap();
        let region = SearchRegion::full(&f, &t).unwrap();
        let mut map = ScoreMap::default();
        PureRustMatcher::default()
            .match_region(&f, &t, region, &mut map)
            .unwrap();
        assert_eq!((map.width, map.height), (48, 37));
        // Tolerance: f32 accumulation of ~100 products of values ≤ 1.
        for (i, j) in [(0, 0), (20, 11), (47, 36), (5, 30)] {
            let r = reference_score(&f, &t, i, j);
            assert!((map.at(i, j) as f64 - r).abs() < 1e-5, "({i},{j})");
        }
        let (bi, bj, bv) = map.argmax().unwrap();
        assert_eq!((bi, bj), (20, 11));
        assert!((bv - 1.0).abs() < 1e-5);
        // Parallel path gives the same scores bit for bit.
        let mut par = ScoreMap::default();
        PureRustMatcher {
            parallel_min_positions: 1,
        }
        .match_region(&f, &t, region, &mut par)
        .unwrap();
        assert_eq!(map, par);
    }

    #[test]
    fn masked_scores_match_the_masked_definition() {
        let f = pseudo_frame(50, 40, 4);
        let t = Template::from_frame(&f, 10, 12, 11, 9, [0.0; 2]).unwrap();
        // A disc-shaped mask with a hole: several runs per row.
        let mask: Vec<bool> = (0..99)
            .map(|k| {
                let (x, y) = ((k % 11) as f64 - 5.0, (k / 11) as f64 - 4.0);
                let r = x.hypot(y);
                (1.2..=4.5).contains(&r)
            })
            .collect();
        let t = t.with_mask(mask).unwrap();
        assert!(t.used_pixels() < 99);
        let mut map = ScoreMap::default();
        PureRustMatcher::default()
            .match_region(&f, &t, SearchRegion::full(&f, &t).unwrap(), &mut map)
            .unwrap();
        // Tolerance: f32 accumulation of < 100 products of values ≤ 1.
        for (i, j) in [(0, 0), (10, 12), (39, 31), (20, 5)] {
            let r = reference_score(&f, &t, i, j);
            assert!((map.at(i, j) as f64 - r).abs() < 1e-5, "({i},{j})");
        }
        assert_eq!(map.argmax().map(|(i, j, _)| (i, j)), Some((10, 12)));
        let mut par = ScoreMap::default();
        PureRustMatcher {
            parallel_min_positions: 1,
        }
        .match_region(&f, &t, SearchRegion::full(&f, &t).unwrap(), &mut par)
        .unwrap();
        assert_eq!(map, par, "parallel rows give the same bits");
        let e = Template::from_frame(&f, 0, 0, 3, 3, [0.0; 2])
            .unwrap()
            .with_mask(vec![false; 9])
            .unwrap_err();
        assert!(matches!(e, VisionError::EmptyTemplate), "{e}");
    }

    #[test]
    fn flat_window_scores_zero_and_bad_templates_fail() {
        let mut px = vec![0.5f32; 30 * 20];
        px[15 * 30 + 20] = 1.0;
        let f = Frame::new(30, 20, px, 1.0, [0.0; 2], 0.0, 0.0).unwrap();
        let t = Template::from_frame(&f, 18, 13, 5, 5, [20.0, 15.0]).unwrap();
        let mut map = ScoreMap::default();
        PureRustMatcher::default()
            .match_region(&f, &t, SearchRegion::full(&f, &t).unwrap(), &mut map)
            .unwrap();
        assert_eq!(map.at(0, 0), 0.0, "a flat window scores 0 as in OpenCV");
        assert!(matches!(
            Template::new(0, 0, vec![], [0.0; 2]),
            Err(VisionError::EmptyTemplate)
        ));
        assert!(matches!(
            Template::from_frame(&f, 0, 0, 4, 4, [0.0; 2]),
            Err(VisionError::FlatTemplate)
        ));
        let big = Template::new(40, 2, (0..80).map(|i| i as f32).collect(), [0.0; 2]).unwrap();
        let e = SearchRegion::full(&f, &big).unwrap_err();
        assert!(
            matches!(e, VisionError::TemplateLargerThanImage { .. }),
            "{e}"
        );
        assert!(e.to_string().contains("40 x 2"), "{e}");
    }

    proptest::proptest! {
        #![proptest_config(crate::device::testing::proptest_config(64))]
        /// Scores are correlations: within [−1, 1] for any image and template, and 1 where the
        /// template was cut (an exact copy).
        #[test]
        fn scores_are_bounded_and_one_at_the_source(
            seed in 0u64..1_000_000,
            tw in 1usize..12,
            th in 1usize..9,
            left in 0usize..20,
            top in 0usize..15,
        ) {
            let f = pseudo_frame(32, 24, seed);
            let t = match Template::from_frame(&f, left, top, tw, th, [0.0; 2]) {
                Ok(t) => t,
                Err(VisionError::FlatTemplate) => return Ok(()),
                Err(e) => panic!("{e}"),
            };
            // Nearly flat templates (RMS deviation < 0.01 of full scale) amplify the f32
            // rounding of the numerator beyond the 1e-4 tolerance below; they carry no pattern.
            if t.norm() < 0.01 * (t.used_pixels() as f64).sqrt() {
                return Ok(());
            }
            let mut map = ScoreMap::default();
            PureRustMatcher::default()
                .match_region(&f, &t, SearchRegion::full(&f, &t).unwrap(), &mut map)
                .unwrap();
            proptest::prop_assert!(map.scores.iter().all(|v| (-1.0..=1.0).contains(v)));
            // f32 accumulation over at most 99 products.
            proptest::prop_assert!((map.at(left, top) - 1.0).abs() < 1e-4);
        }
    }

    #[test]
    fn simd_and_generic_kernels_are_bit_identical() {
        // Odd template sizes exercise every remainder branch of the kernel.
        let f = pseudo_frame(97, 40, 3);
        let t = Template::from_frame(&f, 5, 3, 21, 13, [0.0; 2]).unwrap();
        let n = 97 - 21 + 1;
        let (mut a, mut b) = (vec![0.0f32; n], vec![0.0f32; n]);
        for y in [0usize, 7, 27] {
            numerator_row_generic(&mut a, &f, &t, 0, y);
            numerator_row(&mut b, &f, &t, 0, y);
            assert_eq!(a, b);
        }
    }

    #[test]
    fn skipping_zero_taps_is_bit_identical_to_the_dense_kernel() {
        let f = pseudo_frame(97, 40, 4);
        let t = Template::from_frame(&f, 5, 3, 24, 13, [0.0; 2]).unwrap();
        // A ring-like mask: whole zero chunks, pairs with one zero half, partial chunks.
        let mask: Vec<bool> = (0..24 * 13)
            .map(|k| {
                let (r, c) = ((k / 24) as f64 - 6.0, (k % 24) as f64 - 14.0);
                (4.0..7.0).contains(&(r * r + c * c).sqrt())
            })
            .collect();
        let t = t.with_mask(mask).unwrap();
        let n = 97 - 24 + 1;
        let (mut a, mut b, mut c) = (vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]);
        for y in [0usize, 11, 27] {
            numerator_row_impl::<false>(&mut a, &f, &t, 0, y);
            numerator_row_generic(&mut b, &f, &t, 0, y);
            numerator_row(&mut c, &f, &t, 0, y);
            assert_eq!(
                a.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                b.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
            assert_eq!(b, c);
        }
    }

    #[test]
    fn simd_and_generic_masked_sums_are_bit_identical() {
        let f = pseudo_frame(97, 40, 5);
        let rp = RowPrefix::new(&f, 0, 0, 97, 40);
        // Runs (template row, first column, end column) of a ring-like mask.
        let runs = [
            (0, 2, 9),
            (1, 0, 3),
            (1, 8, 11),
            (2, 0, 2),
            (2, 9, 11),
            (3, 1, 10),
        ];
        let ow = 97 - 11 + 1;
        let (mut a1, mut a2, mut b1, mut b2) = (vec![], vec![], vec![], vec![]);
        for j in [0usize, 9, 36] {
            rp.masked_row_generic(&runs, j, &mut a1, &mut a2, ow);
            rp.masked_row(&runs, j, &mut b1, &mut b2, ow);
            assert_eq!((&a1, &a2), (&b1, &b2));
            assert!(a1.iter().any(|v| *v != 0.0));
        }
    }

    #[test]
    fn region_around_tip_is_clipped() {
        let f = pseudo_frame(100, 80, 2);
        let t = Template::from_frame(&f, 10, 10, 20, 10, [15.0, 12.0]).unwrap();
        let r = SearchRegion::around_tip(&f, &t, [50.0, 40.0], 5.0).unwrap();
        assert_eq!((r.x0, r.x1, r.y0, r.y1), (40, 50, 33, 43));
        let r = SearchRegion::around_tip(&f, &t, [-500.0, 1e4], 5.0).unwrap();
        assert_eq!((r.x0, r.x1, r.y0, r.y1), (0, 0, 70, 70));
    }
}
