//! Velocity of one operating point from measured positions: ordinary least-squares slope of
//! position against time over the window, with its standard error and R² (paper §III via [21]).
//! Lost samples are dropped, never interpolated.

use super::probe::ProbeSample;
use serde::{Deserialize, Serialize};

/// Fewest valid samples for a slope with a standard error (n − 2 degrees of freedom ≥ 1).
pub const MIN_SAMPLES: usize = 3;

/// Result of the regression.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VelocityEstimate {
    /// Slope [µm/s].
    pub velocity_um_s: f64,
    /// Standard error of the slope [µm/s]: sqrt(SSR / (n − 2) / Sxx).
    pub velocity_se_um_s: f64,
    /// 1 − SSR/SST (1 when the positions are constant and fitted exactly).
    pub r2: f64,
    /// Samples used.
    pub n_samples: usize,
    /// Samples dropped (lost or non-finite).
    pub n_dropped: usize,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EstimateError {
    #[error("{valid} valid position samples ({dropped} lost), at least {MIN_SAMPLES} needed")]
    TooFewSamples { valid: usize, dropped: usize },
    #[error("all {0} valid samples have the same time: no slope")]
    NoTimeSpread(usize),
    #[error("sample time {0} s is not finite")]
    BadTime(f64),
}

/// Slope of position vs time: v = Sxy / Sxx over valid samples (centred sums for accuracy).
pub fn estimate_velocity(samples: &[ProbeSample]) -> Result<VelocityEstimate, EstimateError> {
    let mut n = 0usize;
    let (mut st, mut sp) = (0.0, 0.0);
    for s in samples {
        if !s.t_s.is_finite() {
            return Err(EstimateError::BadTime(s.t_s));
        }
        if let Some(p) = s.position_um.filter(|p| p.is_finite()) {
            n += 1;
            st += s.t_s;
            sp += p;
        }
    }
    let dropped = samples.len() - n;
    if n < MIN_SAMPLES {
        return Err(EstimateError::TooFewSamples { valid: n, dropped });
    }
    let (tm, pm) = (st / n as f64, sp / n as f64);
    let valid = || {
        samples
            .iter()
            .filter_map(|s| s.position_um.filter(|p| p.is_finite()).map(|p| (s.t_s, p)))
    };
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for (t, p) in valid() {
        let (dt, dp) = (t - tm, p - pm);
        sxx += dt * dt;
        sxy += dt * dp;
        syy += dp * dp;
    }
    if sxx <= 0.0 {
        return Err(EstimateError::NoTimeSpread(n));
    }
    let slope = sxy / sxx;
    let ssr: f64 = valid()
        .map(|(t, p)| {
            let r = p - pm - slope * (t - tm);
            r * r
        })
        .sum();
    let r2 = if syy > 0.0 { 1.0 - ssr / syy } else { 1.0 };
    Ok(VelocityEstimate {
        velocity_um_s: slope,
        velocity_se_um_s: (ssr / (n - 2) as f64 / sxx).sqrt(),
        r2,
        n_samples: n,
        n_dropped: dropped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(t: f64, p: Option<f64>) -> ProbeSample {
        ProbeSample {
            t_s: t,
            position_um: p,
        }
    }

    #[test]
    fn exact_line_and_dropped_samples() {
        let mut v: Vec<ProbeSample> = (0..11)
            .map(|k| s(k as f64, Some(3.0 - 2.5 * k as f64)))
            .collect();
        v[3].position_um = None;
        v[7].position_um = Some(f64::NAN);
        let e = estimate_velocity(&v).unwrap();
        assert!((e.velocity_um_s + 2.5).abs() < 1e-12);
        assert!(e.velocity_se_um_s < 1e-12);
        assert!((e.r2 - 1.0).abs() < 1e-12);
        assert_eq!((e.n_samples, e.n_dropped), (9, 2));
    }

    #[test]
    fn standard_error_matches_textbook_formula() {
        // t = 0..4, p = (0, 1.2, 1.8, 3.3, 3.9): slope 0.99, SSR = 0.151, Sxx = 10.
        let p = [0.0, 1.2, 1.8, 3.3, 3.9];
        let v: Vec<ProbeSample> = p
            .iter()
            .enumerate()
            .map(|(k, &x)| s(k as f64, Some(x)))
            .collect();
        let e = estimate_velocity(&v).unwrap();
        assert!((e.velocity_um_s - 0.99).abs() < 1e-12, "{e:?}");
        let ssr: f64 = p
            .iter()
            .enumerate()
            .map(|(k, &x)| (x - (0.06 + 0.99 * k as f64)).powi(2))
            .sum();
        assert!((e.velocity_se_um_s - (ssr / 3.0 / 10.0).sqrt()).abs() < 1e-12);
        let sst: f64 = p.iter().map(|x| (x - 2.04).powi(2)).sum();
        assert!((e.r2 - (1.0 - ssr / sst)).abs() < 1e-12);
    }

    #[test]
    fn too_few_samples_and_degenerate_times_are_errors() {
        let v = vec![s(0.0, Some(1.0)), s(1.0, None), s(2.0, Some(2.0))];
        assert_eq!(
            estimate_velocity(&v).unwrap_err(),
            EstimateError::TooFewSamples {
                valid: 2,
                dropped: 1
            }
        );
        let v = vec![s(1.0, Some(1.0)); 4];
        assert_eq!(
            estimate_velocity(&v).unwrap_err(),
            EstimateError::NoTimeSpread(4)
        );
        let c: Vec<ProbeSample> = (0..5).map(|k| s(k as f64, Some(7.0))).collect();
        let e = estimate_velocity(&c).unwrap();
        assert_eq!((e.velocity_um_s, e.r2), (0.0, 1.0));
    }
}
