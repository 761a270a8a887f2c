//! Probe localization on SEM frames: template matching in a search region around the predicted
//! tip position, sub-pixel refinement of the score peak, full-frame re-acquisition when the score
//! drops, and a `lost` status below a threshold — a measurement never jumps silently.
//! Also the rows of the `localization` table (defined in `tables.rs`).

use super::frame::Frame;
use super::matcher::{PureRustMatcher, ScoreMap, SearchRegion, Template, TemplateMatcher};
use super::{check_positive, check_range, VisionError};
use serde::{Deserialize, Serialize};

/// Sub-pixel refinement of the integer score peak.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Subpixel {
    /// Integer peak only.
    None,
    /// Separate parabolas through the 3 scores along x and along y.
    Parabola1d,
    /// Least-squares paraboloid z = a + bx + cy + dx² + exy + fy² over the 3 × 3 neighbourhood,
    /// peak at its stationary point (falls back to `Parabola1d` when not a maximum within 1 px).
    Paraboloid3x3,
}

/// Settings of the localizer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LocalizerConfig {
    /// Half-size of the searched square of tip positions around the prediction [px].
    pub search_radius_px: f64,
    /// Region score below which the whole frame is searched; also the score a full-frame peak
    /// away from the prediction needs to be accepted (`reacquired`).
    pub reacquire_below: f64,
    /// Region score below which the measurement is `lost` (when the full frame offers no peak
    /// scoring at least `reacquire_below` either).
    pub lost_below: f64,
    pub subpixel: Subpixel,
}

impl Default for LocalizerConfig {
    fn default() -> Self {
        LocalizerConfig {
            search_radius_px: 20.0,
            reacquire_below: 0.5,
            lost_below: 0.5,
            subpixel: Subpixel::Paraboloid3x3,
        }
    }
}

impl LocalizerConfig {
    pub fn validate(&self) -> Result<(), VisionError> {
        check_positive("search_radius_px", self.search_radius_px, 1.0e4, " px")?;
        check_range("lost_below", self.lost_below, -1.0, 1.0, "")?;
        check_range(
            "reacquire_below",
            self.reacquire_below,
            self.lost_below,
            1.0,
            " (at least lost_below)",
        )?;
        Ok(())
    }
}

/// Outcome of one localization.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LocalizationStatus {
    /// Found in the search region around the prediction.
    Tracked,
    /// Found by a full-frame search with a score ≥ `reacquire_below` (first frame, no
    /// prediction, or the region score was too low).
    Reacquired,
    /// No acceptable peak: the position is the best full-frame candidate, for diagnostics only;
    /// it must not be used as feedback.
    Lost,
}

impl LocalizationStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            LocalizationStatus::Tracked => "tracked",
            LocalizationStatus::Reacquired => "reacquired",
            LocalizationStatus::Lost => "lost",
        }
    }
    /// Whether the measurement may be used as position feedback.
    pub fn is_valid(self) -> bool {
        self != LocalizationStatus::Lost
    }
}

impl std::fmt::Display for LocalizationStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One tip measurement = one row of the `localization` table
/// ([`LOCALIZATION_TABLE`](super::tables::LOCALIZATION_TABLE)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Measurement {
    /// Acquisition time of the image line through the tip [s]: `t_start + y_px · line_period`.
    pub t_s: f64,
    /// Tip position in the image [px] (pixel-centre coordinates).
    pub x_px: f64,
    pub y_px: f64,
    /// Tip position in world (= stage) coordinates [µm].
    pub x_um: f64,
    pub y_um: f64,
    /// Normalized cross-correlation at the integer peak (−1..1).
    pub score: f64,
    pub status: LocalizationStatus,
    /// True stage position at the tip's line [µm], when the frame is simulated.
    pub x_true_um: Option<f64>,
    pub y_true_um: Option<f64>,
}

/// A row of the `localization` table.
pub type LocalizationRow = Measurement;

/// Tracks the tip over frames with one template and one matcher backend.
#[derive(Debug)]
pub struct Localizer {
    template: Template,
    matcher: Box<dyn TemplateMatcher>,
    config: LocalizerConfig,
    last_tip_px: Option<[f64; 2]>,
    scores: ScoreMap,
}

impl Localizer {
    /// A localizer with the pure-Rust backend.
    pub fn new(template: Template, config: LocalizerConfig) -> Result<Localizer, VisionError> {
        Localizer::with_matcher(template, Box::new(PureRustMatcher::default()), config)
    }

    /// A localizer with any [`TemplateMatcher`] backend.
    pub fn with_matcher(
        template: Template,
        matcher: Box<dyn TemplateMatcher>,
        config: LocalizerConfig,
    ) -> Result<Localizer, VisionError> {
        config.validate()?;
        Ok(Localizer {
            template,
            matcher,
            config,
            last_tip_px: None,
            scores: ScoreMap::default(),
        })
    }

    pub fn template(&self) -> &Template {
        &self.template
    }
    pub fn config(&self) -> &LocalizerConfig {
        &self.config
    }
    pub fn backend(&self) -> &'static str {
        self.matcher.name()
    }
    /// Last valid tip position [px] (used as prediction when none is given).
    pub fn last_tip_px(&self) -> Option<[f64; 2]> {
        self.last_tip_px
    }
    /// Forgets the track: the next frame is searched in full.
    pub fn reset(&mut self) {
        self.last_tip_px = None;
    }

    /// Localizes the tip in `frame`. `predicted_tip_px` (e.g. from the controller's model) sets
    /// the search region; without it the last valid position is used; without either the whole
    /// frame is searched.
    pub fn localize(
        &mut self,
        frame: &Frame,
        predicted_tip_px: Option<[f64; 2]>,
    ) -> Result<Measurement, VisionError> {
        self.template.check_fits(frame)?;
        let full = SearchRegion::full(frame, &self.template)?;
        let centre = predicted_tip_px.or(self.last_tip_px);
        let accept = self.config.reacquire_below;
        let weak = self.config.lost_below;
        let mut region_peak: Option<Peak> = None;
        if let Some(c) = centre.filter(|c| c[0].is_finite() && c[1].is_finite()) {
            let region =
                SearchRegion::around_tip(frame, &self.template, c, self.config.search_radius_px)?;
            let peak = self.search(frame, region)?;
            // A peak on the region border (not the frame border) is not a track: the tip moved
            // further than predicted or the match slid onto something else; the full-frame
            // search below decides.
            if !peak.on_region_border(region, full) {
                region_peak = Some(peak);
            }
        }
        // Near the prediction a moderate score is trusted (≥ lost_below); a jump elsewhere in the
        // frame needs a good one (≥ reacquire_below). Anything else is `lost`.
        let (peak, status) = match region_peak {
            Some(p) if p.score as f64 >= accept => (p, LocalizationStatus::Tracked),
            _ => {
                let f = self.search(frame, full)?;
                let same =
                    region_peak.is_some_and(|p| p.x.abs_diff(f.x) <= 1 && p.y.abs_diff(f.y) <= 1);
                match region_peak {
                    _ if f.score as f64 >= accept && !same => (f, LocalizationStatus::Reacquired),
                    Some(p) if p.score as f64 >= weak => (p, LocalizationStatus::Tracked),
                    _ => (f, LocalizationStatus::Lost),
                }
            }
        };
        let a = self.template.anchor_px();
        let tip = [
            peak.x as f64 + peak.dx + a[0],
            peak.y as f64 + peak.dy + a[1],
        ];
        if status.is_valid() {
            self.last_tip_px = Some(tip);
        }
        let um = frame.px_to_um(tip);
        let truth = frame.truth_at_line_um(tip[1]);
        Ok(Measurement {
            t_s: frame.line_time_s(tip[1]),
            x_px: tip[0],
            y_px: tip[1],
            x_um: um[0],
            y_um: um[1],
            score: peak.score as f64,
            status,
            x_true_um: truth.map(|t| t[0]),
            y_true_um: truth.map(|t| t[1]),
        })
    }

    /// Like [`Localizer::localize`] with the prediction in world coordinates [µm].
    pub fn localize_um(
        &mut self,
        frame: &Frame,
        predicted_um: Option<[f64; 2]>,
    ) -> Result<Measurement, VisionError> {
        let p = predicted_um.map(|p| frame.um_to_px(p));
        self.localize(frame, p)
    }

    /// Scores `region` and refines its peak.
    fn search(&mut self, frame: &Frame, region: SearchRegion) -> Result<Peak, VisionError> {
        self.matcher
            .match_region(frame, &self.template, region, &mut self.scores)?;
        let (i, j, score) = self.scores.argmax().ok_or(VisionError::EmptyTemplate)?;
        let (dx, dy) = refine(&self.scores, i, j, self.config.subpixel);
        Ok(Peak {
            x: region.x0 + i,
            y: region.y0 + j,
            dx,
            dy,
            score,
        })
    }
}

/// Integer peak (template top-left) and its sub-pixel offset.
#[derive(Debug, Clone, Copy)]
struct Peak {
    x: usize,
    y: usize,
    dx: f64,
    dy: f64,
    score: f32,
}

impl Peak {
    fn on_region_border(&self, r: SearchRegion, full: SearchRegion) -> bool {
        (self.x == r.x0 && r.x0 > full.x0)
            || (self.x == r.x1 && r.x1 < full.x1)
            || (self.y == r.y0 && r.y0 > full.y0)
            || (self.y == r.y1 && r.y1 < full.y1)
    }
}

/// Sub-pixel offset of the peak at map coordinates (i, j). Offsets along an axis where the
/// neighbourhood is cut by the map border are 0.
pub(crate) fn refine(map: &ScoreMap, i: usize, j: usize, method: Subpixel) -> (f64, f64) {
    if method == Subpixel::None {
        return (0.0, 0.0);
    }
    let has_x = i > 0 && i + 1 < map.width;
    let has_y = j > 0 && j + 1 < map.height;
    let parabola = |m: f64, c: f64, p: f64| {
        // Vertex of the parabola through (−1, m), (0, c), (1, p).
        let den = m - 2.0 * c + p;
        if den < 0.0 {
            (0.5 * (m - p) / den).clamp(-0.5, 0.5)
        } else {
            0.0
        }
    };
    let v = |di: isize, dj: isize| {
        map.at((i as isize + di) as usize, (j as isize + dj) as usize) as f64
    };
    let c = v(0, 0);
    let dx1 = if has_x {
        parabola(v(-1, 0), c, v(1, 0))
    } else {
        0.0
    };
    let dy1 = if has_y {
        parabola(v(0, -1), c, v(0, 1))
    } else {
        0.0
    };
    if method == Subpixel::Parabola1d || !(has_x && has_y) {
        return (dx1, dy1);
    }
    // Least squares on the 3 × 3 grid (x, y ∈ {−1, 0, 1}): orthogonal-polynomial closed form.
    let (mut b, mut cc, mut e, mut d, mut f) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for dj in -1..=1isize {
        for di in -1..=1isize {
            let z = v(di, dj);
            let (x, y) = (di as f64, dj as f64);
            b += x * z / 6.0;
            cc += y * z / 6.0;
            e += x * y * z / 4.0;
            d += (x * x - 2.0 / 3.0) * z / 2.0;
            f += (y * y - 2.0 / 3.0) * z / 2.0;
        }
    }
    // Stationary point: [2d e; e 2f]·[x; y] = −[b; c]; a maximum needs d < 0 and 4df − e² > 0.
    let det = 4.0 * d * f - e * e;
    if d < 0.0 && det > 0.0 {
        let x = (-2.0 * f * b + e * cc) / det;
        let y = (-2.0 * d * cc + e * b) / det;
        if x.abs() <= 1.0 && y.abs() <= 1.0 {
            return (x, y);
        }
    }
    (dx1, dy1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map_from(f: impl Fn(f64, f64) -> f64, w: usize, h: usize) -> ScoreMap {
        let mut scores = Vec::new();
        for j in 0..h {
            for i in 0..w {
                scores.push(f(i as f64, j as f64) as f32);
            }
        }
        ScoreMap {
            x0: 0,
            y0: 0,
            width: w,
            height: h,
            scores,
        }
    }

    #[test]
    fn paraboloid_recovers_an_exact_quadratic_peak() {
        // A rotated quadratic peak at (3.3, 2.8): the 3 × 3 fit is exact for quadratics.
        let q = |x: f64, y: f64| {
            let (u, v) = (x - 3.3, y - 2.8);
            1.0 - 0.05 * u * u - 0.03 * v * v - 0.02 * u * v
        };
        let m = map_from(q, 7, 6);
        let (i, j, _) = m.argmax().unwrap();
        assert_eq!((i, j), (3, 3));
        let (dx, dy) = refine(&m, i, j, Subpixel::Paraboloid3x3);
        // f32 storage of the scores limits the precision to ≈ 1e-4 px here.
        assert!((i as f64 + dx - 3.3).abs() < 1e-3, "{dx}");
        assert!((j as f64 + dy - 2.8).abs() < 1e-3, "{dy}");
        let (dx1, _) = refine(&m, i, j, Subpixel::Parabola1d);
        assert!(dx1.abs() <= 0.5);
        assert_eq!(refine(&m, 0, 0, Subpixel::Paraboloid3x3), (0.0, 0.0));
        assert_eq!(refine(&m, i, j, Subpixel::None), (0.0, 0.0));
    }

    #[test]
    fn config_is_validated() {
        let c = LocalizerConfig {
            reacquire_below: 0.1,
            lost_below: 0.3,
            ..LocalizerConfig::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("reacquire_below"), "{e}");
        let c = LocalizerConfig {
            search_radius_px: 0.0,
            ..LocalizerConfig::default()
        };
        assert!(c.validate().is_err());
    }
}
