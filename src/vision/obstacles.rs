//! Obstacle detection: the paper's restricted zones are covering discs (centre c, radius r_c,
//! §III) around objects seen on the SEM image. Objects are found once per run (they are static)
//! by thresholding a lightly smoothed frame, labelling connected components and keeping the
//! compact ones; users may also give discs by hand ([`CoveringDisc::new`]).

use super::frame::Frame;
use super::{check_range, VisionError};
use serde::{Deserialize, Serialize};

/// A covering disc in world (= stage) coordinates: the restricted zone of one obstacle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CoveringDisc {
    pub center_um: [f64; 2],
    pub radius_um: f64,
}

impl CoveringDisc {
    /// A disc given by hand (validated: finite centre, radius > 0).
    pub fn new(center_um: [f64; 2], radius_um: f64) -> Result<CoveringDisc, VisionError> {
        check_range("center_um[0]", center_um[0], -1.0e9, 1.0e9, " µm")?;
        check_range("center_um[1]", center_um[1], -1.0e9, 1.0e9, " µm")?;
        if !radius_um.is_finite() || radius_um <= 0.0 || radius_um > 1.0e6 {
            return Err(VisionError::OutOfRange {
                field: "radius_um",
                value: radius_um,
                allowed: "greater than 0 and at most 1000000 µm".into(),
            });
        }
        Ok(CoveringDisc {
            center_um,
            radius_um,
        })
    }
}

/// One detected object.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DetectedObstacle {
    /// Centroid [px].
    pub center_px: [f64; 2],
    /// Covering radius [px] (includes `margin_um`).
    pub radius_px: f64,
    /// Radius of the disc of the same area [px].
    pub equivalent_radius_px: f64,
    /// Pixels above the threshold.
    pub area_px: usize,
    /// The restricted zone in world coordinates.
    pub disc: CoveringDisc,
}

/// Settings of [`detect_obstacles`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DetectionConfig {
    /// Grey level separating objects (brighter) from the substrate; `None` = automatic:
    /// halfway between the median and the 99.9th percentile of the smoothed frame.
    pub threshold: Option<f64>,
    /// Automatic threshold only: when the 99.9th percentile exceeds the median by less than
    /// this (full scale), the frame holds no objects.
    pub min_contrast: f64,
    /// Half-width of the box filter applied before thresholding [px] (0 = none; 1 = 3 × 3).
    pub smoothing_px: usize,
    /// Objects with an equivalent radius outside this range are ignored [px].
    pub min_radius_px: f64,
    pub max_radius_px: f64,
    /// Minimum area / (π · (extent + 0.5 px)²): rejects elongated shapes such as the probe's
    /// bright edges.
    pub min_fill: f64,
    /// Ignore components touching the image border (the probe beam always does).
    pub drop_border_touching: bool,
    /// Pixel rectangles `[x0, y0, x1, y1]` to ignore (e.g. around the probe).
    pub exclude_px: Vec<[f64; 4]>,
    /// Safety margin added to every covering radius [µm].
    pub margin_um: f64,
}

impl Default for DetectionConfig {
    fn default() -> Self {
        DetectionConfig {
            threshold: None,
            min_contrast: 0.15,
            smoothing_px: 1,
            min_radius_px: 3.0,
            max_radius_px: 150.0,
            min_fill: 0.5,
            drop_border_touching: true,
            exclude_px: Vec::new(),
            margin_um: 0.0,
        }
    }
}

impl DetectionConfig {
    pub fn validate(&self) -> Result<(), VisionError> {
        if let Some(t) = self.threshold {
            check_range("threshold", t, 0.0, 1.0, "")?;
        }
        check_range("min_contrast", self.min_contrast, 0.0, 1.0, "")?;
        check_range("smoothing_px", self.smoothing_px as f64, 0.0, 20.0, " px")?;
        check_range("min_radius_px", self.min_radius_px, 0.0, 1.0e4, " px")?;
        check_range(
            "max_radius_px",
            self.max_radius_px,
            self.min_radius_px,
            1.0e5,
            " px (at least min_radius_px)",
        )?;
        check_range("min_fill", self.min_fill, 0.0, 1.0, "")?;
        check_range("margin_um", self.margin_um, 0.0, 1.0e5, " µm")?;
        for r in &self.exclude_px {
            if r.iter().any(|v| !v.is_finite()) || r[2] < r[0] || r[3] < r[1] {
                return Err(VisionError::InvalidSetting {
                    field: "exclude_px".into(),
                    reason: format!("{r:?} is not a rectangle [x0, y0, x1, y1]"),
                });
            }
        }
        Ok(())
    }
}

/// Detects bright compact objects on `frame` and returns their covering discs, largest first.
pub fn detect_obstacles(
    frame: &Frame,
    cfg: &DetectionConfig,
) -> Result<Vec<DetectedObstacle>, VisionError> {
    cfg.validate()?;
    let (w, h) = (frame.width(), frame.height());
    let img = box_smooth(frame, cfg.smoothing_px);
    let threshold = match cfg.threshold {
        Some(t) => t as f32,
        None => {
            let median = percentile(&img, 0.5);
            let high = percentile(&img, 0.999);
            if high - median < cfg.min_contrast as f32 {
                return Ok(Vec::new());
            }
            0.5 * (median + high)
        }
    };
    let excluded = |x: usize, y: usize| {
        cfg.exclude_px.iter().any(|r| {
            (x as f64) >= r[0] && (x as f64) <= r[2] && (y as f64) >= r[1] && (y as f64) <= r[3]
        })
    };
    // Connected components (4-connectivity) of pixels above the threshold.
    let mut label = vec![0u32; w * h];
    let mut stack: Vec<usize> = Vec::new();
    let mut members: Vec<usize> = Vec::new();
    let mut out = Vec::new();
    let mut next = 0u32;
    for start in 0..w * h {
        if label[start] != 0 || img[start] <= threshold || excluded(start % w, start / w) {
            continue;
        }
        next += 1;
        label[start] = next;
        stack.clear();
        members.clear();
        stack.push(start);
        let mut touches_border = false;
        while let Some(k) = stack.pop() {
            members.push(k);
            let (x, y) = (k % w, k / w);
            if x == 0 || y == 0 || x + 1 == w || y + 1 == h {
                touches_border = true;
            }
            let mut visit = |nk: usize| {
                if label[nk] == 0 && img[nk] > threshold && !excluded(nk % w, nk / w) {
                    label[nk] = next;
                    stack.push(nk);
                }
            };
            if x > 0 {
                visit(k - 1);
            }
            if x + 1 < w {
                visit(k + 1);
            }
            if y > 0 {
                visit(k - w);
            }
            if y + 1 < h {
                visit(k + w);
            }
        }
        if touches_border && cfg.drop_border_touching {
            continue;
        }
        let n = members.len() as f64;
        let (sx, sy) = members.iter().fold((0.0, 0.0), |(a, b), &k| {
            (a + (k % w) as f64, b + (k / w) as f64)
        });
        let c = [sx / n, sy / n];
        // Farthest pixel centre: for a disc of radius r the pixel centres above the half-level
        // threshold reach r (the edge lies at r), so this estimates r without a half-pixel term.
        let extent = members
            .iter()
            .map(|&k| ((k % w) as f64 - c[0]).hypot((k / w) as f64 - c[1]))
            .fold(0.0, f64::max);
        let r_eq = (n / std::f64::consts::PI).sqrt();
        if r_eq < cfg.min_radius_px || r_eq > cfg.max_radius_px {
            continue;
        }
        let reach = extent + 0.5;
        if n / (std::f64::consts::PI * reach * reach) < cfg.min_fill {
            continue;
        }
        let r_px = extent.max(r_eq) + cfg.margin_um / frame.scale_um_per_px();
        out.push(DetectedObstacle {
            center_px: c,
            radius_px: r_px,
            equivalent_radius_px: r_eq,
            area_px: members.len(),
            disc: CoveringDisc {
                center_um: frame.px_to_um(c),
                radius_um: r_px * frame.scale_um_per_px(),
            },
        });
    }
    out.sort_by_key(|o| std::cmp::Reverse(o.area_px));
    Ok(out)
}

/// Box filter of half-width `r` (edges clamped), via a summed-area table.
fn box_smooth(frame: &Frame, r: usize) -> Vec<f32> {
    let (w, h) = (frame.width(), frame.height());
    if r == 0 {
        return frame.pixels().to_vec();
    }
    let w1 = w + 1;
    let mut s = vec![0.0f64; w1 * (h + 1)];
    for y in 0..h {
        let mut acc = 0.0;
        for x in 0..w {
            acc += frame.pixel(x, y) as f64;
            s[(y + 1) * w1 + x + 1] = s[y * w1 + x + 1] + acc;
        }
    }
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            let sum = s[y1 * w1 + x1] - s[y0 * w1 + x1] - s[y1 * w1 + x0] + s[y0 * w1 + x0];
            out[y * w + x] = (sum / ((x1 - x0) * (y1 - y0)) as f64) as f32;
        }
    }
    out
}

/// The `q` quantile of values in [0, 1] from a 4096-bin histogram (resolution 1/4096).
fn percentile(v: &[f32], q: f64) -> f32 {
    const BINS: usize = 4096;
    let mut hist = [0usize; BINS];
    for &x in v {
        hist[((x.clamp(0.0, 1.0) * (BINS - 1) as f32) as usize).min(BINS - 1)] += 1;
    }
    let target = (q * v.len() as f64).ceil() as usize;
    let mut acc = 0;
    for (i, &c) in hist.iter().enumerate() {
        acc += c;
        if acc >= target.max(1) {
            return (i as f32 + 0.5) / (BINS - 1) as f32;
        }
    }
    1.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manual_discs_are_validated() {
        assert!(CoveringDisc::new([1.0, 2.0], 18.0).is_ok());
        let e = CoveringDisc::new([1.0, 2.0], 0.0).unwrap_err().to_string();
        assert!(e.contains("radius_um"), "{e}");
        assert!(CoveringDisc::new([f64::NAN, 2.0], 5.0).is_err());
    }

    #[test]
    fn flat_frame_has_no_objects_and_config_is_checked() {
        let f = Frame::new(50, 40, vec![0.3; 2000], 1.0, [0.0; 2], 0.0, 0.0).unwrap();
        assert!(detect_obstacles(&f, &DetectionConfig::default())
            .unwrap()
            .is_empty());
        let cfg = DetectionConfig {
            min_radius_px: 10.0,
            max_radius_px: 5.0,
            ..DetectionConfig::default()
        };
        let e = detect_obstacles(&f, &cfg).unwrap_err().to_string();
        assert!(e.contains("max_radius_px"), "{e}");
    }

    #[test]
    fn synthetic_disc_is_found_with_its_radius() {
        let (w, h) = (80, 60);
        let mut px = vec![0.2f32; w * h];
        for y in 0..h {
            for x in 0..w {
                if ((x as f64 - 40.3).powi(2) + (y as f64 - 25.7).powi(2)).sqrt() <= 12.0 {
                    px[y * w + x] = 0.9;
                }
            }
        }
        let f = Frame::new(w, h, px, 2.0, [100.0, 0.0], 0.0, 0.0).unwrap();
        let found = detect_obstacles(&f, &DetectionConfig::default()).unwrap();
        assert_eq!(found.len(), 1);
        let o = found[0];
        // 1 px: the acceptance tolerance of the issue.
        assert!((o.center_px[0] - 40.3).abs() < 1.0 && (o.center_px[1] - 25.7).abs() < 1.0);
        assert!((o.radius_px - 12.0).abs() < 1.0, "{}", o.radius_px);
        assert!((o.disc.center_um[0] - (100.0 + 2.0 * o.center_px[0])).abs() < 1e-9);
        assert!((o.disc.radius_um - 2.0 * o.radius_px).abs() < 1e-9);
    }
}
