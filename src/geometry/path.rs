//! Reference paths in the control plane [µm], all stored in one arclength-sampled representation
//! so that every path shape shares the same point-at-arclength, projection, Frenet-frame and
//! curvature code (paper §IV: the path Γ, the projection P_s of P onto Γ and its Frenet frame
//! {P_s, v_s, j_s}).
//!
//! A path is built from a parametric description (line, sinusoid, Gerono eight, polyline, or a
//! centripetal Catmull–Rom curve through user clicks), resampled at a uniform arclength step and
//! kept as a dense polyline. Between samples the path is linear (chord error ≈ κ·ds²/8, below
//! 1 nm for the default step and the curvatures used here).
//!
//! Orientation conventions: the tangent v_s points towards increasing arclength; the normal j_s
//! is v_s rotated by +90° (left normal), so the signed curvature is positive when the path turns
//! left. The paper's Frenet normal is only used through sign tests, which are insensitive to this
//! choice as long as it is used consistently.

use super::GeometryError;
use serde::{Deserialize, Serialize};

/// Default arclength spacing of the sampled representation [µm].
pub const DEFAULT_SAMPLE_STEP_UM: f64 = 0.5;
/// Oversampling factor of the parameter when estimating the arclength of a parametric curve.
const PARAM_OVERSAMPLING: usize = 16;

/// A 2-D point or vector [µm] (or a unit vector, dimensionless).
pub type Vec2 = [f64; 2];

#[inline]
pub fn sub(a: Vec2, b: Vec2) -> Vec2 {
    [a[0] - b[0], a[1] - b[1]]
}
#[inline]
pub fn add(a: Vec2, b: Vec2) -> Vec2 {
    [a[0] + b[0], a[1] + b[1]]
}
#[inline]
pub fn scale(a: Vec2, k: f64) -> Vec2 {
    [a[0] * k, a[1] * k]
}
#[inline]
pub fn dot(a: Vec2, b: Vec2) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}
#[inline]
pub fn norm(a: Vec2) -> f64 {
    a[0].hypot(a[1])
}
/// Distance from `c` to the segment a–b [µm].
pub fn segment_distance(a: Vec2, b: Vec2, c: Vec2) -> f64 {
    let ab = sub(b, a);
    let l2 = dot(ab, ab);
    let t = if l2 > 0.0 {
        (dot(sub(c, a), ab) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    norm(sub(add(a, scale(ab, t)), c))
}
/// Rotation by +90°: the left normal of a tangent.
#[inline]
pub fn left_normal(t: Vec2) -> Vec2 {
    [-t[1], t[0]]
}

/// The shape a path was built from (kept for labels in tables and for reproducibility).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum PathSpec {
    /// Straight segment from `start_um` to `end_um`.
    Line { start_um: Vec2, end_um: Vec2 },
    /// y = y0 + amplitude·sin(2π (x − x0)/wavelength) for x from x0 to x0 + length.
    Sinusoid {
        start_um: Vec2,
        length_um: f64,
        amplitude_um: f64,
        wavelength_um: f64,
    },
    /// Gerono lemniscate (scaled): x = cx + (w/2)·sin τ, y = cy + (h/2)·sin 2τ, τ ∈ [0, 2π].
    /// Starts and ends at the crossing (the centre), leaving it towards +x, +y.
    Eight {
        center_um: Vec2,
        width_um: f64,
        height_um: f64,
    },
    /// Straight segments through the points, in order.
    Polyline { points_um: Vec<Vec2> },
    /// Centripetal Catmull–Rom spline through the points (C¹, no cusps or self-loops within a
    /// segment), the natural curve through user clicks.
    Smooth { points_um: Vec<Vec2> },
}

impl PathSpec {
    /// Short label for tables (`line`, `sinusoid`, `eight`, `polyline`, `smooth`).
    pub fn kind(&self) -> &'static str {
        match self {
            PathSpec::Line { .. } => "line",
            PathSpec::Sinusoid { .. } => "sinusoid",
            PathSpec::Eight { .. } => "eight",
            PathSpec::Polyline { .. } => "polyline",
            PathSpec::Smooth { .. } => "smooth",
        }
    }
}

/// Point of the path closest to a query point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// Arclength of the projection P_s [µm].
    pub s_um: f64,
    /// P_s [µm].
    pub point_um: Vec2,
    /// Distance from the query point to P_s [µm].
    pub distance_um: f64,
}

/// Frenet frame of the path at one arclength: origin, unit tangent v_s, unit (left) normal j_s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrenetFrame {
    pub s_um: f64,
    pub origin_um: Vec2,
    pub tangent: Vec2,
    pub normal: Vec2,
    /// Signed curvature [1/µm] (positive when turning left).
    pub curvature_per_um: f64,
}

/// A reference path Γ sampled at (nearly) uniform arclength.
#[derive(Debug, Clone)]
pub struct Path {
    spec: PathSpec,
    /// Cumulative arclength of each sample [µm], s[0] = 0.
    s_um: Vec<f64>,
    pts: Vec<Vec2>,
    tangents: Vec<Vec2>,
    curvature: Vec<f64>,
    step_um: f64,
}

fn check_finite(field: &'static str, v: f64) -> Result<(), GeometryError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(GeometryError::OutOfRange {
            field,
            value: v,
            allowed: "a finite number".into(),
        })
    }
}

fn check_positive(field: &'static str, v: f64) -> Result<(), GeometryError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(GeometryError::OutOfRange {
            field,
            value: v,
            allowed: "greater than 0 µm".into(),
        })
    }
}

fn check_points(points: &[Vec2]) -> Result<(), GeometryError> {
    if points.len() < 2 {
        return Err(GeometryError::TooFewPoints(points.len()));
    }
    for p in points {
        check_finite("points_um", p[0])?;
        check_finite("points_um", p[1])?;
    }
    Ok(())
}

/// Removes consecutive duplicate points (zero-length segments have no tangent).
fn dedup(points: &[Vec2]) -> Vec<Vec2> {
    let mut out: Vec<Vec2> = Vec::with_capacity(points.len());
    for &p in points {
        if out.last().is_none_or(|q| norm(sub(p, *q)) > 1e-9) {
            out.push(p);
        }
    }
    out
}

/// Centripetal Catmull–Rom segment between p1 and p2 (α = 0.5), evaluated at u ∈ [0, 1].
fn catmull_rom(p0: Vec2, p1: Vec2, p2: Vec2, p3: Vec2, u: f64) -> Vec2 {
    let knot = |a: Vec2, b: Vec2| norm(sub(b, a)).sqrt().max(1e-9);
    let t0 = 0.0;
    let t1 = t0 + knot(p0, p1);
    let t2 = t1 + knot(p1, p2);
    let t3 = t2 + knot(p2, p3);
    let t = t1 + u * (t2 - t1);
    let lerp = |a: Vec2, b: Vec2, ta: f64, tb: f64| {
        let w = (t - ta) / (tb - ta);
        add(scale(a, 1.0 - w), scale(b, w))
    };
    let a1 = lerp(p0, p1, t0, t1);
    let a2 = lerp(p1, p2, t1, t2);
    let a3 = lerp(p2, p3, t2, t3);
    let b1 = lerp(a1, a2, t0, t2);
    let b2 = lerp(a2, a3, t1, t3);
    lerp(b1, b2, t1, t2)
}

impl Path {
    /// Straight line from `start_um` to `end_um`.
    pub fn line(start_um: Vec2, end_um: Vec2) -> Result<Path, GeometryError> {
        Path::from_spec(PathSpec::Line { start_um, end_um })
    }

    /// Sinusoid along +x from `start_um`.
    pub fn sinusoid(
        start_um: Vec2,
        length_um: f64,
        amplitude_um: f64,
        wavelength_um: f64,
    ) -> Result<Path, GeometryError> {
        Path::from_spec(PathSpec::Sinusoid {
            start_um,
            length_um,
            amplitude_um,
            wavelength_um,
        })
    }

    /// Gerono eight of the given bounding box, starting at its centre (the crossing).
    pub fn eight(center_um: Vec2, width_um: f64, height_um: f64) -> Result<Path, GeometryError> {
        Path::from_spec(PathSpec::Eight {
            center_um,
            width_um,
            height_um,
        })
    }

    /// Straight segments through `points_um`.
    pub fn polyline(points_um: Vec<Vec2>) -> Result<Path, GeometryError> {
        Path::from_spec(PathSpec::Polyline { points_um })
    }

    /// Smooth (centripetal Catmull–Rom) curve through `points_um`.
    pub fn smooth(points_um: Vec<Vec2>) -> Result<Path, GeometryError> {
        Path::from_spec(PathSpec::Smooth { points_um })
    }

    /// Builds a path from its description with the default sample step.
    pub fn from_spec(spec: PathSpec) -> Result<Path, GeometryError> {
        Path::from_spec_with_step(spec, DEFAULT_SAMPLE_STEP_UM)
    }

    /// Builds a path from its description with an explicit arclength sample step [µm].
    pub fn from_spec_with_step(spec: PathSpec, step_um: f64) -> Result<Path, GeometryError> {
        check_positive("step_um", step_um)?;
        let raw: Vec<Vec2> = match &spec {
            PathSpec::Line { start_um, end_um } => {
                for v in [start_um[0], start_um[1], end_um[0], end_um[1]] {
                    check_finite("line endpoint", v)?;
                }
                if norm(sub(*end_um, *start_um)) <= 0.0 {
                    return Err(GeometryError::Degenerate(
                        "line start and end coincide".into(),
                    ));
                }
                vec![*start_um, *end_um]
            }
            PathSpec::Polyline { points_um } => {
                check_points(points_um)?;
                let pts = dedup(points_um);
                if pts.len() < 2 {
                    return Err(GeometryError::Degenerate("all points coincide".into()));
                }
                pts
            }
            PathSpec::Sinusoid {
                start_um,
                length_um,
                amplitude_um,
                wavelength_um,
            } => {
                check_finite("start_um", start_um[0])?;
                check_finite("start_um", start_um[1])?;
                check_positive("length_um", *length_um)?;
                check_finite("amplitude_um", *amplitude_um)?;
                check_positive("wavelength_um", *wavelength_um)?;
                let (x0, y0, len, a, wl) = (
                    start_um[0],
                    start_um[1],
                    *length_um,
                    *amplitude_um,
                    *wavelength_um,
                );
                let arc_guess = len * (1.0 + (2.0 * std::f64::consts::PI * a / wl).powi(2));
                let n = ((arc_guess / step_um).ceil() as usize).max(2) * PARAM_OVERSAMPLING;
                (0..=n)
                    .map(|i| {
                        let x = len * i as f64 / n as f64;
                        [x0 + x, y0 + a * (2.0 * std::f64::consts::PI * x / wl).sin()]
                    })
                    .collect()
            }
            PathSpec::Eight {
                center_um,
                width_um,
                height_um,
            } => {
                check_finite("center_um", center_um[0])?;
                check_finite("center_um", center_um[1])?;
                check_positive("width_um", *width_um)?;
                check_positive("height_um", *height_um)?;
                let (cx, cy, hw, hh) =
                    (center_um[0], center_um[1], width_um / 2.0, height_um / 2.0);
                let arc_guess = 4.0 * (width_um + height_um);
                let n = ((arc_guess / step_um).ceil() as usize).max(8) * PARAM_OVERSAMPLING;
                (0..=n)
                    .map(|i| {
                        let tau = 2.0 * std::f64::consts::PI * i as f64 / n as f64;
                        [cx + hw * tau.sin(), cy + hh * (2.0 * tau).sin()]
                    })
                    .collect()
            }
            PathSpec::Smooth { points_um } => {
                check_points(points_um)?;
                let pts = dedup(points_um);
                if pts.len() < 2 {
                    return Err(GeometryError::Degenerate("all points coincide".into()));
                }
                let m = pts.len();
                // Phantom end points by reflection so that the curve passes through all points.
                let ext = |i: isize| -> Vec2 {
                    if i < 0 {
                        sub(scale(pts[0], 2.0), pts[1])
                    } else if i as usize >= m {
                        sub(scale(pts[m - 1], 2.0), pts[m - 2])
                    } else {
                        pts[i as usize]
                    }
                };
                let mut out = Vec::new();
                for seg in 0..m - 1 {
                    let (p0, p1, p2, p3) = (
                        ext(seg as isize - 1),
                        ext(seg as isize),
                        ext(seg as isize + 1),
                        ext(seg as isize + 2),
                    );
                    let chord = norm(sub(p2, p1));
                    let n = ((chord / step_um).ceil() as usize).max(1) * PARAM_OVERSAMPLING;
                    let start = if seg == 0 { 0 } else { 1 };
                    for i in start..=n {
                        out.push(catmull_rom(p0, p1, p2, p3, i as f64 / n as f64));
                    }
                }
                out
            }
        };
        Path::from_dense(spec, &raw, step_um)
    }

    /// Resamples a dense polyline at uniform arclength and derives tangents and curvature.
    fn from_dense(spec: PathSpec, raw: &[Vec2], step_um: f64) -> Result<Path, GeometryError> {
        let raw = dedup(raw);
        if raw.len() < 2 {
            return Err(GeometryError::Degenerate("path has zero length".into()));
        }
        let mut cum = Vec::with_capacity(raw.len());
        cum.push(0.0);
        for w in raw.windows(2) {
            let last = *cum.last().unwrap();
            cum.push(last + norm(sub(w[1], w[0])));
        }
        let total = *cum.last().unwrap();
        let polyline = matches!(spec, PathSpec::Polyline { .. } | PathSpec::Line { .. });
        let mut pts: Vec<Vec2> = Vec::new();
        if polyline {
            // Keep the corners exactly: sample each segment separately.
            for (i, w) in raw.windows(2).enumerate() {
                let len = cum[i + 1] - cum[i];
                let n = ((len / step_um).ceil() as usize).max(1);
                let start = if i == 0 { 0 } else { 1 };
                for j in start..=n {
                    let u = j as f64 / n as f64;
                    pts.push(add(scale(w[0], 1.0 - u), scale(w[1], u)));
                }
            }
        } else {
            let n = ((total / step_um).ceil() as usize).max(1);
            let mut seg = 0usize;
            for i in 0..=n {
                let s = total * i as f64 / n as f64;
                while seg + 2 < cum.len() && cum[seg + 1] < s {
                    seg += 1;
                }
                let len = (cum[seg + 1] - cum[seg]).max(1e-300);
                let u = ((s - cum[seg]) / len).clamp(0.0, 1.0);
                pts.push(add(scale(raw[seg], 1.0 - u), scale(raw[seg + 1], u)));
            }
        }
        let pts = dedup(&pts);
        let n = pts.len();
        let mut s_um = Vec::with_capacity(n);
        s_um.push(0.0);
        for w in pts.windows(2) {
            let last = *s_um.last().unwrap();
            s_um.push(last + norm(sub(w[1], w[0])));
        }
        // Tangent at a sample: average of the adjacent unit segment directions.
        let seg_dir = |i: usize| -> Vec2 {
            let d = sub(pts[i + 1], pts[i]);
            scale(d, 1.0 / norm(d))
        };
        let mut tangents = Vec::with_capacity(n);
        let mut curvature = Vec::with_capacity(n);
        for i in 0..n {
            let t = if i == 0 {
                seg_dir(0)
            } else if i == n - 1 {
                seg_dir(n - 2)
            } else {
                let a = seg_dir(i - 1);
                let b = seg_dir(i);
                let m = add(a, b);
                let l = norm(m);
                if l > 1e-12 {
                    scale(m, 1.0 / l)
                } else {
                    b
                }
            };
            tangents.push(t);
            // Signed curvature from the turning angle between adjacent segments.
            let k = if i == 0 || i == n - 1 {
                0.0
            } else {
                let a = seg_dir(i - 1);
                let b = seg_dir(i);
                let ang = (a[0] * b[1] - a[1] * b[0]).atan2(dot(a, b));
                let ds = 0.5 * (s_um[i + 1] - s_um[i - 1]);
                ang / ds
            };
            curvature.push(k);
        }
        if n >= 3 {
            curvature[0] = curvature[1];
            curvature[n - 1] = curvature[n - 2];
        }
        Ok(Path {
            spec,
            s_um,
            pts,
            tangents,
            curvature,
            step_um,
        })
    }

    pub fn spec(&self) -> &PathSpec {
        &self.spec
    }
    /// Total arclength L [µm].
    pub fn length_um(&self) -> f64 {
        *self.s_um.last().unwrap()
    }
    /// Nominal sample step [µm].
    pub fn step_um(&self) -> f64 {
        self.step_um
    }
    /// The sampled points [µm] (for plotting).
    pub fn samples_um(&self) -> &[Vec2] {
        &self.pts
    }
    pub fn start_um(&self) -> Vec2 {
        self.pts[0]
    }
    pub fn end_um(&self) -> Vec2 {
        *self.pts.last().unwrap()
    }

    /// Index i of the segment [s_i, s_{i+1}] containing s (clamped to the path).
    fn segment_at(&self, s_um: f64) -> (usize, f64) {
        let n = self.pts.len();
        let s = s_um.clamp(0.0, self.length_um());
        let i = match self.s_um.binary_search_by(|v| v.total_cmp(&s)) {
            Ok(i) => i.min(n - 2),
            Err(i) => i.saturating_sub(1).min(n - 2),
        };
        let len = self.s_um[i + 1] - self.s_um[i];
        (i, ((s - self.s_um[i]) / len).clamp(0.0, 1.0))
    }

    /// Point at arclength s [µm] (s clamped to [0, L]).
    pub fn point_at(&self, s_um: f64) -> Vec2 {
        let (i, u) = self.segment_at(s_um);
        add(scale(self.pts[i], 1.0 - u), scale(self.pts[i + 1], u))
    }

    /// Frenet frame at arclength s (s clamped to [0, L]); tangent and curvature are
    /// interpolated between samples.
    pub fn frame_at(&self, s_um: f64) -> FrenetFrame {
        let (i, u) = self.segment_at(s_um);
        let t = add(
            scale(self.tangents[i], 1.0 - u),
            scale(self.tangents[i + 1], u),
        );
        let l = norm(t);
        let tangent = if l > 1e-12 {
            scale(t, 1.0 / l)
        } else {
            let d = sub(self.pts[i + 1], self.pts[i]);
            scale(d, 1.0 / norm(d))
        };
        FrenetFrame {
            s_um: s_um.clamp(0.0, self.length_um()),
            origin_um: add(scale(self.pts[i], 1.0 - u), scale(self.pts[i + 1], u)),
            tangent,
            normal: left_normal(tangent),
            curvature_per_um: self.curvature[i] * (1.0 - u) + self.curvature[i + 1] * u,
        }
    }

    /// Signed curvature at arclength s [1/µm].
    pub fn curvature_at(&self, s_um: f64) -> f64 {
        self.frame_at(s_um).curvature_per_um
    }

    /// Closest point on segments `lo..hi` (segment i joins samples i and i+1).
    fn project_range(&self, p: Vec2, lo: usize, hi: usize) -> Projection {
        let mut best = Projection {
            s_um: 0.0,
            point_um: self.pts[lo],
            distance_um: f64::INFINITY,
        };
        let mut best_d2 = f64::INFINITY;
        for i in lo..hi {
            let a = self.pts[i];
            let b = self.pts[i + 1];
            let ab = sub(b, a);
            let len2 = dot(ab, ab);
            let u = (dot(sub(p, a), ab) / len2).clamp(0.0, 1.0);
            let q = add(a, scale(ab, u));
            let d = sub(p, q);
            let d2 = dot(d, d);
            if d2 < best_d2 {
                best_d2 = d2;
                best = Projection {
                    s_um: self.s_um[i] + u * (self.s_um[i + 1] - self.s_um[i]),
                    point_um: q,
                    distance_um: 0.0,
                };
            }
        }
        best.distance_um = best_d2.sqrt();
        best
    }

    /// Global closest point on the whole path (exhaustive over all segments).
    pub fn project(&self, p_um: Vec2) -> Projection {
        self.project_range(p_um, 0, self.pts.len() - 1)
    }

    /// Closest point within the arclength window [s_prev − back, s_prev + forward]: continues from
    /// the previous projection, so that a self-crossing path (the eight) is followed branch by
    /// branch instead of jumping to the other branch at the crossing.
    pub fn project_near(
        &self,
        p_um: Vec2,
        s_prev_um: f64,
        back_um: f64,
        forward_um: f64,
    ) -> Projection {
        let n = self.pts.len();
        let lo = self.segment_at(s_prev_um - back_um.max(0.0)).0;
        let hi = (self.segment_at(s_prev_um + forward_um.max(0.0)).0 + 1).min(n - 1);
        self.project_range(p_um, lo, hi.max(lo + 1))
    }

    /// Distance from a point to the path as a set [µm] (global, independent of any tracking
    /// state; used for evaluation).
    pub fn distance_um(&self, p_um: Vec2) -> f64 {
        self.project(p_um).distance_um
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Sampling tolerance on lengths [µm]: chord error of a 0.5 µm resampling of the curves used.
    const LENGTH_TOL_UM: f64 = 0.05;
    /// Chord error of the 0.5 µm resampling at a click point of the smooth curve [µm]
    /// (≈ κ·ds²/8 ≤ 0.01 µm for κ ≤ 1/3 µm⁻¹).
    const CHORD_TOL_UM: f64 = 0.01;
    /// Orthonormality tolerance (pure floating point).
    const ORTHO_TOL: f64 = 1e-9;

    #[test]
    fn line_length_and_points() {
        let p = Path::line([0.0, 0.0], [30.0, 40.0]).unwrap();
        assert!((p.length_um() - 50.0).abs() < 1e-9);
        let q = p.point_at(25.0);
        assert!((q[0] - 15.0).abs() < 1e-9 && (q[1] - 20.0).abs() < 1e-9);
        let f = p.frame_at(10.0);
        assert!((f.tangent[0] - 0.6).abs() < 1e-9 && (f.normal[0] + 0.8).abs() < 1e-9);
        assert!(f.curvature_per_um.abs() < 1e-9);
    }

    #[test]
    fn eight_has_expected_length_and_extent() {
        // Gerono eight 300 × 150 µm is ≈ 915 µm long (feasibility study, DESIGN §8).
        let p = Path::eight([0.0, 0.0], 300.0, 150.0).unwrap();
        assert!((p.length_um() - 915.0).abs() < 2.0, "{}", p.length_um());
        let xs = p.samples_um().iter().map(|q| q[0]);
        let max_x = xs.fold(f64::MIN, f64::max);
        assert!((max_x - 150.0).abs() < 0.01);
        assert!(norm(sub(p.start_um(), p.end_um())) < 1e-9);
    }

    #[test]
    fn circle_like_curvature_of_sinusoid_peak() {
        // At a crest of y = A sin(2πx/λ) the curvature is −A(2π/λ)².
        let (a, wl) = (10.0, 200.0);
        let p = Path::sinusoid([0.0, 0.0], 400.0, a, wl).unwrap();
        let pr = p.project([50.0, 10.0]);
        let k = p.curvature_at(pr.s_um);
        let expect = -a * (2.0 * std::f64::consts::PI / wl).powi(2);
        assert!((k - expect).abs() < 1e-4, "{k} vs {expect}");
    }

    #[test]
    fn eight_projection_continues_through_crossing() {
        let p = Path::eight([0.0, 0.0], 300.0, 150.0).unwrap();
        let half = p.length_um() / 2.0;
        // Arrive at the crossing from the first lobe: the windowed projection must stay near
        // s = L/2, not jump to s = 0 or s = L.
        let mut s = half - 20.0;
        for step in 0..40 {
            let target = half - 20.0 + step as f64;
            let q = add(p.point_at(target), [0.3, -0.2]);
            s = p.project_near(q, s, 10.0, 30.0).s_um;
            assert!((s - target).abs() < 1.0, "step {step}: {s} vs {target}");
        }
    }

    #[test]
    fn smooth_passes_through_points_and_polyline_keeps_corners() {
        let pts = vec![[0.0, 0.0], [50.0, 20.0], [100.0, 0.0], [150.0, 30.0]];
        let sm = Path::smooth(pts.clone()).unwrap();
        for q in &pts {
            assert!(sm.distance_um(*q) < CHORD_TOL_UM, "{q:?}");
        }
        let pl = Path::polyline(pts.clone()).unwrap();
        for q in &pts {
            assert!(pl.distance_um(*q) < 1e-9);
        }
        let expect: f64 = pts.windows(2).map(|w| norm(sub(w[1], w[0]))).sum();
        assert!((pl.length_um() - expect).abs() < 1e-9);
        assert!(sm.length_um() > expect - LENGTH_TOL_UM);
    }

    #[test]
    fn invalid_inputs_name_the_field() {
        let e = Path::eight([0.0, 0.0], -3.0, 10.0).unwrap_err().to_string();
        assert!(e.contains("width_um"), "{e}");
        assert!(Path::polyline(vec![[1.0, 1.0]]).is_err());
        assert!(Path::line([1.0, 1.0], [1.0, 1.0]).is_err());
        assert!(Path::sinusoid([0.0, 0.0], 100.0, f64::NAN, 10.0).is_err());
    }

    fn brute_force(p: &Path, q: Vec2) -> f64 {
        // Dense resampling of the path independent of the segment code.
        let n = 20_000;
        (0..=n)
            .map(|i| norm(sub(q, p.point_at(p.length_um() * i as f64 / n as f64))))
            .fold(f64::INFINITY, f64::min)
    }

    proptest! {
        #![proptest_config(crate::device::testing::proptest_config(64))]
        #[test]
        fn projection_is_closest_point(x in -200.0f64..200.0, y in -120.0f64..120.0, which in 0usize..3) {
            let p = match which {
                0 => Path::line([-100.0, -20.0], [150.0, 60.0]).unwrap(),
                1 => Path::sinusoid([-150.0, 0.0], 300.0, 30.0, 120.0).unwrap(),
                _ => Path::eight([0.0, 0.0], 300.0, 150.0).unwrap(),
            };
            let pr = p.project([x, y]);
            let bf = brute_force(&p, [x, y]);
            // Brute force samples every L/20000 ≤ 0.05 µm: it can exceed the exact distance by
            // at most half that spacing.
            prop_assert!(pr.distance_um <= bf + 1e-9);
            prop_assert!(bf - pr.distance_um < 0.05);
            let on = p.point_at(pr.s_um);
            prop_assert!(norm(sub(on, pr.point_um)) < 1e-6);
        }

        #[test]
        fn frenet_frame_is_orthonormal(s in 0.0f64..1.0, which in 0usize..4) {
            let p = match which {
                0 => Path::line([0.0, 0.0], [10.0, -5.0]).unwrap(),
                1 => Path::sinusoid([0.0, 0.0], 300.0, 30.0, 120.0).unwrap(),
                2 => Path::eight([0.0, 0.0], 300.0, 150.0).unwrap(),
                _ => Path::smooth(vec![[0.0, 0.0], [40.0, 30.0], [80.0, -10.0], [120.0, 0.0]]).unwrap(),
            };
            let f = p.frame_at(s * p.length_um());
            prop_assert!((norm(f.tangent) - 1.0).abs() < ORTHO_TOL);
            prop_assert!((norm(f.normal) - 1.0).abs() < ORTHO_TOL);
            prop_assert!(dot(f.tangent, f.normal).abs() < ORTHO_TOL);
            // Right-handed: normal is the tangent turned by +90°.
            prop_assert!((f.tangent[0] * f.normal[1] - f.tangent[1] * f.normal[0] - 1.0).abs() < ORTHO_TOL);
        }
    }
}
