//! One velocity map: the bivariate polynomial F(a, f) = Σ c_ij u^i w^j of one axis and
//! direction in scaled variables u, w ∈ [−1, 1] over the fitted box, with its dead zone, the
//! clamping rule outside the box and analytic partial derivatives. Evaluation is allocation free.

use super::error::MapError;
use crate::axis::{Axis, Direction, VelocitySample};
use serde::{Deserialize, Serialize};

/// Largest polynomial degree per variable (cross-validation searches up to 3 × 3).
pub const MAX_DEGREE: usize = 3;
const N: usize = MAX_DEGREE + 1;

/// A box in the drive plane: amplitude [V] × frequency [Hz]. Used for the fitted domain of a map
/// and for the bounds given to the inverse.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Domain {
    pub amplitude_min_v: f64,
    pub amplitude_max_v: f64,
    pub frequency_min_hz: f64,
    pub frequency_max_hz: f64,
}

impl Domain {
    /// Validates finite bounds with min < max for both variables.
    pub fn new(
        amplitude_min_v: f64,
        amplitude_max_v: f64,
        frequency_min_hz: f64,
        frequency_max_hz: f64,
    ) -> Result<Domain, MapError> {
        let d = Domain {
            amplitude_min_v,
            amplitude_max_v,
            frequency_min_hz,
            frequency_max_hz,
        };
        d.validate()?;
        Ok(d)
    }

    pub(crate) fn validate(&self) -> Result<(), MapError> {
        check_pair(
            "amplitude_min_v",
            "amplitude_max_v",
            self.amplitude_min_v,
            self.amplitude_max_v,
        )?;
        check_pair(
            "frequency_min_hz",
            "frequency_max_hz",
            self.frequency_min_hz,
            self.frequency_max_hz,
        )
    }

    /// Whether (a, f) lies inside the closed box.
    pub fn contains(&self, amplitude_v: f64, frequency_hz: f64) -> bool {
        (self.amplitude_min_v..=self.amplitude_max_v).contains(&amplitude_v)
            && (self.frequency_min_hz..=self.frequency_max_hz).contains(&frequency_hz)
    }
}

fn check_pair(
    lo_name: &'static str,
    hi_name: &'static str,
    lo: f64,
    hi: f64,
) -> Result<(), MapError> {
    if !lo.is_finite() {
        return Err(MapError::InvalidParameter {
            field: lo_name,
            value: lo,
            allowed: "a finite number".into(),
        });
    }
    if !hi.is_finite() || hi <= lo {
        return Err(MapError::InvalidParameter {
            field: hi_name,
            value: hi,
            allowed: format!("a finite number greater than {lo_name} = {lo}"),
        });
    }
    Ok(())
}

/// Affine map x ↦ (x − mid)·k taking [lo, hi] onto [−1, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Scale {
    pub lo: f64,
    pub hi: f64,
    pub mid: f64,
    pub k: f64,
}

impl Scale {
    pub fn new(lo: f64, hi: f64) -> Scale {
        Scale {
            lo,
            hi,
            mid: 0.5 * (lo + hi),
            k: 2.0 / (hi - lo),
        }
    }
    #[inline]
    pub fn apply(&self, x: f64) -> f64 {
        (x - self.mid) * self.k
    }
}

/// The velocity map of one axis and direction.
///
/// F(a, f) = Σ_{i ≤ deg_a, j ≤ deg_f} c_ij u^i w^j with u = 2(a − a_mid)/(a_max − a_min) and
/// w = 2(f − f_mid)/(f_max − f_min) over the fitted [`Domain`] (paper eq. 2, polynomial fit).
/// Rules, in order: a < dead zone or f ≤ 0 → F = 0 with zero derivatives; otherwise a and f are
/// clamped to the domain, and the derivative along a clamped variable is zero. Non-finite inputs
/// give NaN.
#[derive(Debug, Clone, PartialEq)]
pub struct VelocityMap {
    axis: Axis,
    direction: Direction,
    deg_a: usize,
    deg_f: usize,
    /// c[i][j], zero beyond the degrees.
    coefficients: [[f64; N]; N],
    domain: Domain,
    dead_zone_v: f64,
    scale_a: Scale,
    scale_f: Scale,
}

impl VelocityMap {
    /// Builds a map from scaled-variable coefficients `coefficients[i][j]` (i: amplitude power,
    /// j: frequency power), which must have shape (deg_a + 1) × (deg_f + 1) with deg ≤ 3.
    pub fn new(
        axis: Axis,
        direction: Direction,
        coefficients: &[Vec<f64>],
        domain: Domain,
        dead_zone_v: f64,
    ) -> Result<VelocityMap, MapError> {
        domain.validate()?;
        if !dead_zone_v.is_finite() || dead_zone_v < 0.0 {
            return Err(MapError::InvalidParameter {
                field: "dead_zone_v",
                value: dead_zone_v,
                allowed: "a finite number ≥ 0 V".into(),
            });
        }
        if coefficients.is_empty() || coefficients.len() > N {
            return Err(MapError::InvalidCoefficients {
                reason: format!(
                    "{} amplitude rows; expected 1 to {N} (degree ≤ {MAX_DEGREE})",
                    coefficients.len()
                ),
            });
        }
        let cols = coefficients[0].len();
        if cols == 0 || cols > N {
            return Err(MapError::InvalidCoefficients {
                reason: format!(
                    "{cols} frequency columns; expected 1 to {N} (degree ≤ {MAX_DEGREE})"
                ),
            });
        }
        let mut c = [[0.0; N]; N];
        for (i, row) in coefficients.iter().enumerate() {
            if row.len() != cols {
                return Err(MapError::InvalidCoefficients {
                    reason: format!("row {i} has {} columns, row 0 has {cols}", row.len()),
                });
            }
            for (j, &v) in row.iter().enumerate() {
                if !v.is_finite() {
                    return Err(MapError::InvalidCoefficients {
                        reason: format!("c[{i}][{j}] = {v} is not finite"),
                    });
                }
                c[i][j] = v;
            }
        }
        Ok(VelocityMap {
            axis,
            direction,
            deg_a: coefficients.len() - 1,
            deg_f: cols - 1,
            coefficients: c,
            domain,
            dead_zone_v,
            scale_a: Scale::new(domain.amplitude_min_v, domain.amplitude_max_v),
            scale_f: Scale::new(domain.frequency_min_hz, domain.frequency_max_hz),
        })
    }

    pub fn axis(&self) -> Axis {
        self.axis
    }
    pub fn direction(&self) -> Direction {
        self.direction
    }
    /// (deg_a, deg_f).
    pub fn degree(&self) -> (usize, usize) {
        (self.deg_a, self.deg_f)
    }
    pub fn domain(&self) -> &Domain {
        &self.domain
    }
    pub fn dead_zone_v(&self) -> f64 {
        self.dead_zone_v
    }

    /// Scaled-variable coefficients c[i][j] with shape (deg_a + 1) × (deg_f + 1).
    pub fn coefficients(&self) -> Vec<Vec<f64>> {
        (0..=self.deg_a)
            .map(|i| self.coefficients[i][..=self.deg_f].to_vec())
            .collect()
    }

    /// Coefficients d[p][q] of the same polynomial in raw variables, F = Σ d_pq a^p f^q with a in
    /// V and f in Hz (valid inside the domain; obtained by binomial expansion of u = k(a − mid)).
    pub fn raw_coefficients(&self) -> Vec<Vec<f64>> {
        let ea = expansion(self.deg_a, &self.scale_a);
        let ef = expansion(self.deg_f, &self.scale_f);
        let mut d = vec![vec![0.0; self.deg_f + 1]; self.deg_a + 1];
        for i in 0..=self.deg_a {
            for j in 0..=self.deg_f {
                let c = self.coefficients[i][j];
                for (p, row) in d.iter_mut().enumerate().take(i + 1) {
                    for (q, cell) in row.iter_mut().enumerate().take(j + 1) {
                        *cell += c * ea[i][p] * ef[j][q];
                    }
                }
            }
        }
        d
    }

    /// Velocity [µm/s] (signed) with ∂F/∂a and ∂F/∂f at (a, f), following the rules in the type
    /// documentation. Allocation free.
    #[inline]
    pub fn sample(&self, amplitude_v: f64, frequency_hz: f64) -> VelocitySample {
        if amplitude_v < self.dead_zone_v || frequency_hz <= 0.0 {
            return VelocitySample::default();
        }
        let ac = amplitude_v.clamp(self.domain.amplitude_min_v, self.domain.amplitude_max_v);
        let fc = frequency_hz.clamp(self.domain.frequency_min_hz, self.domain.frequency_max_hz);
        let (p, dp_du, dp_dw) = self.eval_scaled(self.scale_a.apply(ac), self.scale_f.apply(fc));
        // Chain rule through the affine scaling; zero along a clamped variable.
        let d_da = if ac == amplitude_v {
            dp_du * self.scale_a.k
        } else {
            0.0
        };
        let d_df = if fc == frequency_hz {
            dp_dw * self.scale_f.k
        } else {
            0.0
        };
        VelocitySample {
            velocity_um_s: p,
            d_da_um_s_per_v: d_da,
            d_df_um_s_per_hz: d_df,
        }
    }

    /// Velocity only [µm/s].
    #[inline]
    pub fn velocity_um_s(&self, amplitude_v: f64, frequency_hz: f64) -> f64 {
        self.sample(amplitude_v, frequency_hz).velocity_um_s
    }

    /// The polynomial and its partials in scaled variables, by nested Horner schemes.
    #[inline]
    fn eval_scaled(&self, u: f64, w: f64) -> (f64, f64, f64) {
        let (mut p, mut dpu, mut dpw) = (0.0, 0.0, 0.0);
        for i in (0..=self.deg_a).rev() {
            let row = &self.coefficients[i];
            let (mut g, mut dg) = (0.0, 0.0);
            for j in (0..=self.deg_f).rev() {
                dg = dg * w + g;
                g = g * w + row[j];
            }
            dpu = dpu * u + p;
            p = p * u + g;
            dpw = dpw * u + dg;
        }
        (p, dpu, dpw)
    }

    /// The restriction of the polynomial to a line of constant frequency (clamped to the
    /// domain), as coefficients of u^i; None when F ≡ 0 on that line (f ≤ 0).
    pub(crate) fn line_in_amplitude(&self, frequency_hz: f64) -> Option<Line> {
        if frequency_hz <= 0.0 {
            return None;
        }
        let fc = frequency_hz.clamp(self.domain.frequency_min_hz, self.domain.frequency_max_hz);
        let w = self.scale_f.apply(fc);
        let mut p = [0.0; N];
        for (i, pi) in p.iter_mut().enumerate().take(self.deg_a + 1) {
            *pi = (0..=self.deg_f)
                .rev()
                .fold(0.0, |g, j| g * w + self.coefficients[i][j]);
        }
        Some(Line {
            p,
            deg: self.deg_a,
            scale: self.scale_a,
        })
    }

    /// The restriction to a line of constant amplitude (clamped to the domain), as
    /// coefficients of w^j; None when F ≡ 0 on that line (a in the dead zone).
    pub(crate) fn line_in_frequency(&self, amplitude_v: f64) -> Option<Line> {
        if amplitude_v < self.dead_zone_v {
            return None;
        }
        let ac = amplitude_v.clamp(self.domain.amplitude_min_v, self.domain.amplitude_max_v);
        let u = self.scale_a.apply(ac);
        let mut p = [0.0; N];
        for (j, pj) in p.iter_mut().enumerate().take(self.deg_f + 1) {
            *pj = (0..=self.deg_a)
                .rev()
                .fold(0.0, |g, i| g * u + self.coefficients[i][j]);
        }
        Some(Line {
            p,
            deg: self.deg_f,
            scale: self.scale_f,
        })
    }

    /// Unclamped polynomial value at raw (a, f), used by cross-validation (extrapolates).
    pub(crate) fn polynomial_um_s(&self, amplitude_v: f64, frequency_hz: f64) -> f64 {
        self.eval_scaled(
            self.scale_a.apply(amplitude_v),
            self.scale_f.apply(frequency_hz),
        )
        .0
    }
}

/// A univariate polynomial Σ p_k t^k (k ≤ deg) in the scaled variable t of `scale`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Line {
    pub p: [f64; N],
    pub deg: usize,
    pub scale: Scale,
}

impl Line {
    #[inline]
    pub fn eval(&self, t: f64) -> f64 {
        (0..=self.deg).rev().fold(0.0, |acc, k| acc * t + self.p[k])
    }

    /// Stationary points (roots of the derivative) strictly inside (lo, hi), sorted.
    pub fn stationary_points(&self, lo: f64, hi: f64) -> Vec<f64> {
        // p' = d0 + d1 t + d2 t² (degree ≤ 3 ⇒ derivative ≤ 2).
        let d = [self.p[1], 2.0 * self.p[2], 3.0 * self.p[3]];
        let mut roots = Vec::with_capacity(2);
        if self.deg >= 3 && d[2] != 0.0 {
            let disc = d[1] * d[1] - 4.0 * d[2] * d[0];
            if disc >= 0.0 {
                // Numerically stable quadratic roots.
                let q = -0.5 * (d[1] + d[1].signum() * disc.sqrt());
                if q != 0.0 {
                    roots.push(q / d[2]);
                    roots.push(d[0] / q);
                } else {
                    roots.push(0.0);
                }
            }
        } else if self.deg >= 2 && d[1] != 0.0 {
            roots.push(-d[0] / d[1]);
        }
        roots.retain(|t| t.is_finite() && *t > lo && *t < hi);
        roots.sort_by(f64::total_cmp);
        roots.dedup();
        roots
    }
}

/// e[i][p]: coefficient of x^p in (k(x − mid))^i.
fn expansion(deg: usize, s: &Scale) -> Vec<Vec<f64>> {
    let alpha = s.k;
    let beta = -s.k * s.mid;
    let mut e = vec![vec![0.0; deg + 1]; deg + 1];
    e[0][0] = 1.0;
    for i in 1..=deg {
        // (αx + β)^i = (αx + β)·(αx + β)^{i−1}
        for p in 0..=i {
            let from_beta = if p < i { beta * e[i - 1][p] } else { 0.0 };
            let from_alpha = if p > 0 { alpha * e[i - 1][p - 1] } else { 0.0 };
            e[i][p] = from_beta + from_alpha;
        }
    }
    e
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Relative agreement expected between algebraically identical evaluations (rounding only).
    const ROUNDING_TOL: f64 = 1e-9;

    fn test_map() -> VelocityMap {
        let c = vec![
            vec![5.0, 3.0, -0.2, 0.05],
            vec![4.0, 2.5, 0.1, 0.0],
            vec![-0.3, 0.2, 0.0, 0.01],
        ];
        VelocityMap::new(
            Axis::Y,
            Direction::Forward,
            &c,
            Domain::new(35.0, 90.0, 1.0, 20.0).unwrap(),
            35.0,
        )
        .unwrap()
    }

    fn naive(m: &VelocityMap, a: f64, f: f64) -> f64 {
        let u = m.scale_a.apply(a);
        let w = m.scale_f.apply(f);
        let mut s = 0.0;
        for (i, row) in m.coefficients().iter().enumerate() {
            for (j, c) in row.iter().enumerate() {
                s += c * u.powi(i as i32) * w.powi(j as i32);
            }
        }
        s
    }

    #[test]
    fn horner_matches_naive_sum_and_raw_expansion() {
        let m = test_map();
        let raw = m.raw_coefficients();
        for &(a, f) in &[(35.0, 1.0), (50.0, 7.5), (90.0, 20.0), (62.0, 13.0)] {
            let v = m.velocity_um_s(a, f);
            let n = naive(&m, a, f);
            let mut r = 0.0;
            for (p, row) in raw.iter().enumerate() {
                for (q, d) in row.iter().enumerate() {
                    r += d * a.powi(p as i32) * f.powi(q as i32);
                }
            }
            assert!(
                (v - n).abs() <= ROUNDING_TOL * n.abs().max(1.0),
                "{v} vs {n}"
            );
            assert!(
                (v - r).abs() <= ROUNDING_TOL * r.abs().max(1.0),
                "{v} vs raw {r}"
            );
        }
    }

    #[test]
    fn dead_zone_and_clamping() {
        let m = test_map();
        assert_eq!(m.sample(34.9, 10.0), VelocitySample::default());
        assert_eq!(m.sample(60.0, 0.0), VelocitySample::default());
        assert_eq!(m.sample(60.0, -3.0), VelocitySample::default());
        // Above the box: value of the edge, zero derivative along the clamped variable.
        let edge = m.sample(90.0, 10.0);
        let out = m.sample(120.0, 10.0);
        assert_eq!(out.velocity_um_s, edge.velocity_um_s);
        assert_eq!(out.d_da_um_s_per_v, 0.0);
        assert_eq!(out.d_df_um_s_per_hz, edge.d_df_um_s_per_hz);
        let fedge = m.sample(60.0, 20.0);
        let fout = m.sample(60.0, 40.0);
        assert_eq!(fout.velocity_um_s, fedge.velocity_um_s);
        assert_eq!(fout.d_df_um_s_per_hz, 0.0);
        assert_eq!(fout.d_da_um_s_per_v, fedge.d_da_um_s_per_v);
        assert!(m.sample(f64::NAN, 10.0).velocity_um_s.is_nan());
    }

    #[test]
    fn construction_rejects_bad_shapes_and_values() {
        let d = Domain::new(35.0, 90.0, 1.0, 20.0).unwrap();
        let e =
            VelocityMap::new(Axis::X, Direction::Forward, &[vec![1.0; 5]], d, 35.0).unwrap_err();
        assert!(e.to_string().contains("5 frequency columns"), "{e}");
        let e = VelocityMap::new(
            Axis::X,
            Direction::Forward,
            &[vec![1.0, 2.0], vec![1.0]],
            d,
            35.0,
        )
        .unwrap_err();
        assert!(e.to_string().contains("row 1 has 1 columns"), "{e}");
        let e =
            VelocityMap::new(Axis::X, Direction::Forward, &[vec![f64::NAN]], d, 35.0).unwrap_err();
        assert!(e.to_string().contains("c[0][0] = NaN"), "{e}");
        let e = Domain::new(35.0, 30.0, 1.0, 20.0).unwrap_err();
        assert!(e.to_string().contains("amplitude_max_v = 30"), "{e}");
        let e = VelocityMap::new(Axis::X, Direction::Forward, &[vec![1.0]], d, -1.0).unwrap_err();
        assert!(e.to_string().contains("dead_zone_v = -1"), "{e}");
    }
}
