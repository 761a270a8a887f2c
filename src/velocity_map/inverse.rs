//! Inverse of a velocity map: the amplitude (or frequency) giving a desired speed with the other
//! variable fixed, and a chosen operating point (a, f) for a desired speed. Speeds are magnitudes
//! ≥ 0 in the map's direction: the solver looks for sign·F(a, f) = speed.
//!
//! Method: along a line of constant frequency (or amplitude) the map is a polynomial of degree
//! ≤ 3 in the scaled variable. Its stationary points split the admissible interval (bounds ∩
//! fitted domain, above the dead zone) into monotone pieces; the first piece whose ends bracket
//! the speed is bisected. Hence the result is exactly the lowest amplitude (or frequency)
//! reaching the speed, and the reachable range reported on failure is exact.
//! [`OperatingRule::LowestFrequency`] scans the frequency range at [`INVERSE_SCAN_POINTS`] points
//! and bisects the feasibility boundary.

use super::error::MapError;
use super::poly::{Domain, Line, VelocityMap};
use serde::{Deserialize, Serialize};

/// Points of the frequency scan of [`OperatingRule::LowestFrequency`] (resolution 1/(N − 1) of
/// the frequency range: a feasible frequency interval narrower than that can be missed).
pub const INVERSE_SCAN_POINTS: usize = 65;
/// Bisection steps after bracketing: 2^-80 of the interval is below f64 resolution, and the loop
/// stops earlier once the midpoint no longer moves.
const BISECTION_STEPS: usize = 80;

/// How [`VelocityMap::operating_point`] picks (a, f) for a desired speed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "rule", content = "value")]
pub enum OperatingRule {
    /// The lowest frequency within bounds at which some amplitude within bounds reaches the
    /// speed; at that frequency, the lowest such amplitude.
    LowestFrequency,
    /// Hold the amplitude [V] fixed and solve for the (lowest) frequency.
    FixedAmplitude(f64),
    /// Hold the frequency [Hz] fixed and solve for the (lowest) amplitude.
    FixedFrequency(f64),
}

/// A drive operating point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OperatingPoint {
    pub amplitude_v: f64,
    pub frequency_hz: f64,
}

enum Var {
    Amplitude,
    Frequency,
}

impl VelocityMap {
    /// The lowest amplitude a ∈ `amplitude_bounds_v` (intersected with the fitted domain and
    /// raised to the dead zone for a speed > 0) with sign·F(a, f) = `speed_um_s` at the given
    /// frequency. A zero speed is reached anywhere in the dead zone: if the bounds reach below
    /// it, the lower bound is returned. Error if the speed is not reachable within bounds.
    pub fn amplitude_for_speed(
        &self,
        speed_um_s: f64,
        frequency_hz: f64,
        amplitude_bounds_v: (f64, f64),
    ) -> Result<f64, MapError> {
        check_speed(speed_um_s)?;
        check_input("frequency_hz", frequency_hz)?;
        let (lo, hi) = amplitude_bounds_v;
        if speed_um_s == 0.0 && lo < self.dead_zone_v() && lo.is_finite() && lo <= hi {
            return Ok(lo);
        }
        let (lo, hi) = self.usable(Var::Amplitude, lo, hi)?;
        let line = self.line_in_amplitude(frequency_hz);
        self.solve(speed_um_s, lo, hi, line)
            .map_err(|(min, max)| MapError::Unreachable {
                axis: self.axis(),
                direction: self.direction(),
                speed_um_s,
                solving: "amplitude_v",
                fixed: format!("frequency_hz = {frequency_hz}, amplitude_v in [{lo}, {hi}]"),
                reachable_min_um_s: min,
                reachable_max_um_s: max,
            })
    }

    /// The lowest frequency f ∈ `frequency_bounds_hz` (intersected with the fitted domain) with
    /// sign·F(a, f) = `speed_um_s` at the given amplitude. Error if unreachable (this includes
    /// an amplitude in the dead zone with a speed > 0).
    pub fn frequency_for_speed(
        &self,
        speed_um_s: f64,
        amplitude_v: f64,
        frequency_bounds_hz: (f64, f64),
    ) -> Result<f64, MapError> {
        check_speed(speed_um_s)?;
        check_input("amplitude_v", amplitude_v)?;
        let (lo, hi) = self.usable(Var::Frequency, frequency_bounds_hz.0, frequency_bounds_hz.1)?;
        let line = self.line_in_frequency(amplitude_v);
        self.solve(speed_um_s, lo, hi, line)
            .map_err(|(min, max)| MapError::Unreachable {
                axis: self.axis(),
                direction: self.direction(),
                speed_um_s,
                solving: "frequency_hz",
                fixed: format!("amplitude_v = {amplitude_v}, frequency_hz in [{lo}, {hi}]"),
                reachable_min_um_s: min,
                reachable_max_um_s: max,
            })
    }

    /// An operating point within `bounds` (intersected with the fitted domain) reaching
    /// `speed_um_s`, chosen by `rule` (see [`OperatingRule`]).
    pub fn operating_point(
        &self,
        speed_um_s: f64,
        bounds: &Domain,
        rule: OperatingRule,
    ) -> Result<OperatingPoint, MapError> {
        check_speed(speed_um_s)?;
        bounds.validate()?;
        let a_b = (bounds.amplitude_min_v, bounds.amplitude_max_v);
        let f_b = (bounds.frequency_min_hz, bounds.frequency_max_hz);
        match rule {
            OperatingRule::FixedAmplitude(a) => {
                let f = self.frequency_for_speed(speed_um_s, a, f_b)?;
                Ok(OperatingPoint {
                    amplitude_v: a,
                    frequency_hz: f,
                })
            }
            OperatingRule::FixedFrequency(f) => {
                let a = self.amplitude_for_speed(speed_um_s, f, a_b)?;
                Ok(OperatingPoint {
                    amplitude_v: a,
                    frequency_hz: f,
                })
            }
            OperatingRule::LowestFrequency => self.lowest_frequency_point(speed_um_s, a_b, f_b),
        }
    }

    fn lowest_frequency_point(
        &self,
        speed_um_s: f64,
        a_b: (f64, f64),
        f_b: (f64, f64),
    ) -> Result<OperatingPoint, MapError> {
        let (flo, fhi) = self.usable(Var::Frequency, f_b.0, f_b.1)?;
        let feasible = |f: f64| self.amplitude_for_speed(speed_um_s, f, a_b);
        let step = (fhi - flo) / (INVERSE_SCAN_POINTS - 1) as f64;
        let mut prev_infeasible = None;
        let mut first_error = None;
        for k in 0..INVERSE_SCAN_POINTS {
            let f = if k + 1 == INVERSE_SCAN_POINTS {
                fhi
            } else {
                flo + step * k as f64
            };
            match feasible(f) {
                Ok(a) => {
                    let Some(mut lo) = prev_infeasible else {
                        return Ok(OperatingPoint {
                            amplitude_v: a,
                            frequency_hz: f,
                        });
                    };
                    // Bisect the feasibility boundary, keeping the feasible end.
                    let (mut hi, mut a_hi) = (f, a);
                    for _ in 0..BISECTION_STEPS {
                        let mid = 0.5 * (lo + hi);
                        if mid <= lo || mid >= hi {
                            break;
                        }
                        match feasible(mid) {
                            Ok(a_mid) => {
                                hi = mid;
                                a_hi = a_mid;
                            }
                            Err(_) => lo = mid,
                        }
                    }
                    return Ok(OperatingPoint {
                        amplitude_v: a_hi,
                        frequency_hz: hi,
                    });
                }
                Err(e) => {
                    if first_error.is_none() {
                        first_error = Some(e);
                    }
                    prev_infeasible = Some(f);
                }
            }
        }
        // Unreachable at every frequency: report the full speed range over the box.
        let (mut min, mut max) = (f64::INFINITY, f64::NEG_INFINITY);
        let (alo, ahi) = self
            .usable(Var::Amplitude, a_b.0, a_b.1)
            .unwrap_or((a_b.0, a_b.1));
        for i in 0..INVERSE_SCAN_POINTS {
            for k in 0..INVERSE_SCAN_POINTS {
                let a = alo + (ahi - alo) * i as f64 / (INVERSE_SCAN_POINTS - 1) as f64;
                let f = flo + (fhi - flo) * k as f64 / (INVERSE_SCAN_POINTS - 1) as f64;
                let v = self.direction().sign() * self.velocity_um_s(a, f);
                min = min.min(v);
                max = max.max(v);
            }
        }
        match first_error {
            Some(MapError::Unreachable { .. }) | None => Err(MapError::Unreachable {
                axis: self.axis(),
                direction: self.direction(),
                speed_um_s,
                solving: "amplitude_v and frequency_hz",
                fixed: format!("amplitude_v in [{alo}, {ahi}], frequency_hz in [{flo}, {fhi}]"),
                reachable_min_um_s: min,
                reachable_max_um_s: max,
            }),
            Some(e) => Err(e),
        }
    }

    /// Intersects [lo, hi] with the fitted domain (and, for amplitudes, with a ≥ dead zone).
    fn usable(&self, var: Var, lo: f64, hi: f64) -> Result<(f64, f64), MapError> {
        let d = self.domain();
        let (field, dlo, dhi) = match var {
            Var::Amplitude => (
                "amplitude_v",
                d.amplitude_min_v.max(self.dead_zone_v()),
                d.amplitude_max_v,
            ),
            Var::Frequency => ("frequency_hz", d.frequency_min_hz, d.frequency_max_hz),
        };
        if !lo.is_finite() || !hi.is_finite() || lo > hi {
            return Err(MapError::InvalidParameter {
                field,
                value: hi,
                allowed: format!("finite bounds with lower ≤ upper (got [{lo}, {hi}])"),
            });
        }
        let (ulo, uhi) = (lo.max(dlo), hi.min(dhi));
        if ulo > uhi {
            return Err(MapError::BoundsOutsideDomain {
                axis: self.axis(),
                direction: self.direction(),
                field,
                lo,
                hi,
                usable_lo: dlo,
                usable_hi: dhi,
            });
        }
        Ok((ulo, uhi))
    }

    /// Lowest x in [lo, hi] (raw units) with sign·F = speed along `line` (None: F ≡ 0 on the
    /// line); Err((min, max)) of sign·F over [lo, hi] otherwise.
    fn solve(
        &self,
        speed_um_s: f64,
        lo: f64,
        hi: f64,
        line: Option<Line>,
    ) -> Result<f64, (f64, f64)> {
        let Some(line) = line else {
            return if speed_um_s == 0.0 {
                Ok(lo)
            } else {
                Err((0.0, 0.0))
            };
        };
        let sign = self.direction().sign();
        let g = |t: f64| sign * line.eval(t) - speed_um_s;
        let (tlo, thi) = (line.scale.apply(lo), line.scale.apply(hi));
        let to_raw = |t: f64| (line.scale.mid + t / line.scale.k).clamp(lo, hi);
        // Breakpoints: the ends and the interior stationary points; g is monotone between them.
        let mut knots = vec![tlo];
        knots.extend(line.stationary_points(tlo, thi));
        knots.push(thi);
        let values: Vec<f64> = knots.iter().map(|&t| g(t)).collect();
        for k in 0..knots.len() {
            if values[k] == 0.0 {
                return Ok(if k == 0 {
                    lo
                } else if k + 1 == knots.len() {
                    hi
                } else {
                    to_raw(knots[k])
                });
            }
            if k + 1 < knots.len() && (values[k] < 0.0) != (values[k + 1] < 0.0) {
                let t = bisect(&g, knots[k], values[k], knots[k + 1]);
                return Ok(to_raw(t));
            }
        }
        let min = values
            .iter()
            .fold(f64::INFINITY, |m, v| m.min(v + speed_um_s));
        let max = values
            .iter()
            .fold(f64::NEG_INFINITY, |m, v| m.max(v + speed_um_s));
        Err((min, max))
    }
}

/// Bisection of g on [a, b] with g(a) = ga and a sign change over the interval.
fn bisect(g: &impl Fn(f64) -> f64, mut a: f64, mut ga: f64, mut b: f64) -> f64 {
    for _ in 0..BISECTION_STEPS {
        let m = 0.5 * (a + b);
        if m <= a || m >= b {
            break;
        }
        let gm = g(m);
        if gm == 0.0 {
            return m;
        }
        if (gm < 0.0) == (ga < 0.0) {
            a = m;
            ga = gm;
        } else {
            b = m;
        }
    }
    0.5 * (a + b)
}

fn check_speed(speed_um_s: f64) -> Result<(), MapError> {
    if !speed_um_s.is_finite() || speed_um_s < 0.0 {
        return Err(MapError::InvalidParameter {
            field: "speed_um_s",
            value: speed_um_s,
            allowed: "a finite speed magnitude ≥ 0 µm/s (the direction is the map's)".into(),
        });
    }
    Ok(())
}

fn check_input(field: &'static str, value: f64) -> Result<(), MapError> {
    if !value.is_finite() {
        return Err(MapError::InvalidParameter {
            field,
            value,
            allowed: "a finite number".into(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::axis::{Axis, Direction};

    /// Speed agreement of a solved inverse: bisection converges to f64 resolution of the
    /// variable, so the speed matches to rounding of a ~20 µm/s polynomial.
    const SPEED_TOL_UM_S: f64 = 1e-9;

    /// Backward map v = −0.01·(a − 10)·f on [35, 90] × [1, 20] written in scaled variables.
    fn bilinear_backward() -> VelocityMap {
        // a = 62.5 + 27.5u, f = 10.5 + 9.5w; (a − 10) f = (52.5 + 27.5u)(10.5 + 9.5w).
        let g = -0.01;
        let c = vec![
            vec![g * 52.5 * 10.5, g * 52.5 * 9.5],
            vec![g * 27.5 * 10.5, g * 27.5 * 9.5],
        ];
        VelocityMap::new(
            Axis::X,
            Direction::Backward,
            &c,
            Domain::new(35.0, 90.0, 1.0, 20.0).unwrap(),
            35.0,
        )
        .unwrap()
    }

    #[test]
    fn amplitude_and_frequency_inverse_are_exact_on_bilinear_map() {
        let m = bilinear_backward();
        assert!((m.velocity_um_s(60.0, 10.0) + 5.0).abs() < 1e-12);
        let a = m.amplitude_for_speed(5.0, 10.0, (0.0, 150.0)).unwrap();
        assert!((a - 60.0).abs() < 1e-9, "{a}");
        let f = m.frequency_for_speed(5.0, 60.0, (5.0, 20.0)).unwrap();
        assert!((f - 10.0).abs() < 1e-9, "{f}");
        // Zero speed: anywhere in the dead zone.
        assert_eq!(
            m.amplitude_for_speed(0.0, 10.0, (30.0, 80.0)).unwrap(),
            30.0
        );
    }

    #[test]
    fn unreachable_and_bad_bounds_are_errors() {
        let m = bilinear_backward();
        let e = m.amplitude_for_speed(50.0, 10.0, (35.0, 90.0)).unwrap_err();
        let s = e.to_string();
        assert!(matches!(e, MapError::Unreachable { .. }), "{s}");
        assert!(
            s.contains("solving for amplitude_v") && s.contains("8.0000"),
            "{s}"
        );
        let e = m.amplitude_for_speed(-1.0, 10.0, (35.0, 90.0)).unwrap_err();
        assert!(e.to_string().contains("speed_um_s = -1"), "{e}");
        let e = m.frequency_for_speed(1.0, 60.0, (30.0, 40.0)).unwrap_err();
        assert!(matches!(e, MapError::BoundsOutsideDomain { .. }), "{e}");
        let e = m.frequency_for_speed(1.0, 20.0, (1.0, 20.0)).unwrap_err();
        assert!(matches!(e, MapError::Unreachable { .. }), "{e}");
    }

    #[test]
    fn lowest_frequency_rule_finds_boundary() {
        let m = bilinear_backward();
        let bounds = Domain::new(34.0, 80.0, 5.0, 20.0).unwrap();
        // 3 µm/s: at f = 5 Hz, a = 10 + 3/(0.01·5) = 70 V ≤ 80 → f = 5 Hz.
        let p = m
            .operating_point(3.0, &bounds, OperatingRule::LowestFrequency)
            .unwrap();
        assert_eq!(p.frequency_hz, 5.0);
        assert!((p.amplitude_v - 70.0).abs() < 1e-9, "{p:?}");
        // 7 µm/s needs f ≥ 7/(0.01·70) = 10 Hz at a = 80 V.
        let p = m
            .operating_point(7.0, &bounds, OperatingRule::LowestFrequency)
            .unwrap();
        assert!((p.frequency_hz - 10.0).abs() < 1e-9, "{p:?}");
        assert!((p.amplitude_v - 80.0).abs() < 1e-6, "{p:?}");
        let v = -m.velocity_um_s(p.amplitude_v, p.frequency_hz);
        assert!((v - 7.0).abs() < SPEED_TOL_UM_S, "{v}");
        let e = m
            .operating_point(20.0, &bounds, OperatingRule::LowestFrequency)
            .unwrap_err();
        assert!(
            e.to_string().contains("amplitude_v and frequency_hz"),
            "{e}"
        );
        let p = m
            .operating_point(3.0, &bounds, OperatingRule::FixedAmplitude(40.0))
            .unwrap();
        assert!((p.frequency_hz - 10.0).abs() < 1e-9, "{p:?}");
        let p = m
            .operating_point(3.0, &bounds, OperatingRule::FixedFrequency(6.0))
            .unwrap();
        assert!((p.amplitude_v - 60.0).abs() < 1e-9, "{p:?}");
        // 3 µm/s at 15 Hz would need a = 30 V, inside the dead zone: unreachable.
        let e = m
            .operating_point(3.0, &bounds, OperatingRule::FixedFrequency(15.0))
            .unwrap_err();
        assert!(matches!(e, MapError::Unreachable { .. }), "{e}");
    }
}
