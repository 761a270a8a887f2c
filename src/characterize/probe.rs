//! Position probes: where the sweep runner gets measured positions from. A probe advances the
//! stage through a measurement window and returns timestamped positions along one axis, with
//! lost samples as `None`. [`TruthProbe`] samples a simulation's truth handle (simulation only,
//! `source = "truth"`); the frame-source + localizer probe (`crate::feedback::SemProbe`)
//! implements the same trait. Invariant: a probe gets the run's [`Positioner`] (no truth); only
//! the truth probe holds truth, by construction.

use crate::axis::Axis;
use crate::device::{DeviceError, Positioner, TruthHandle};
use crate::plant::PlantError;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// One measured position along an axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProbeSample {
    /// Stage clock time the position refers to [s].
    pub t_s: f64,
    /// Position along the axis [µm] (increasing in the forward direction), None if lost.
    pub position_um: Option<f64>,
}

#[derive(Debug, thiserror::Error)]
pub enum ProbeError {
    #[error(transparent)]
    Plant(#[from] PlantError),
    #[error(transparent)]
    Device(#[from] DeviceError),
    #[error("invalid probe parameter `{field}` = {value}: allowed {allowed}")]
    InvalidParameter {
        field: &'static str,
        value: f64,
        allowed: &'static str,
    },
    #[error("no valid position sample: {0}")]
    NoPosition(String),
    #[error("probe `{probe}` failed: {source}")]
    Other {
        probe: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// A source of measured positions.
pub trait PositionProbe {
    /// Value of the `source` column for rows measured with this probe ("truth", "sem", …).
    fn source(&self) -> &str;

    /// Advances the stage through `window_s` seconds while measuring the position along `axis`;
    /// returns the samples in time order. `window_s = 0` asks for at least one sample now.
    fn measure(
        &mut self,
        stage: &mut dyn Positioner,
        axis: Axis,
        window_s: f64,
    ) -> Result<Vec<ProbeSample>, ProbeError>;

    /// Current position along `axis` [µm]: by default the last valid sample of a zero-length
    /// measurement.
    fn locate(&mut self, stage: &mut dyn Positioner, axis: Axis) -> Result<f64, ProbeError> {
        let samples = self.measure(stage, axis, 0.0)?;
        samples
            .iter()
            .rev()
            .find_map(|s| s.position_um)
            .ok_or_else(|| ProbeError::NoPosition(format!("{} samples, all lost", samples.len())))
    }

    /// Centre of the field of view along `axis` in probe coordinates [µm], if the probe knows
    /// it (an image-based probe does). None: the runner takes the position at the start of the
    /// axis' sweep as the centre.
    fn field_centre_um(&self, _axis: Axis) -> Option<f64> {
        None
    }
}

/// Samples a simulation's true position at a fixed rate, with optional seeded Gaussian noise and
/// random sample loss (to exercise the estimators). Simulation only.
#[derive(Clone)]
pub struct TruthProbe {
    truth: TruthHandle,
    sample_rate_hz: f64,
    noise_sigma_um: f64,
    loss_probability: f64,
    rng: ChaCha8Rng,
}

impl TruthProbe {
    /// `sample_rate_hz` > 0, `noise_sigma_um` ≥ 0; draws come from ChaCha8 seeded by `seed`.
    pub fn new(
        truth: TruthHandle,
        sample_rate_hz: f64,
        noise_sigma_um: f64,
        seed: u64,
    ) -> Result<TruthProbe, ProbeError> {
        if !sample_rate_hz.is_finite() || sample_rate_hz <= 0.0 {
            return Err(ProbeError::InvalidParameter {
                field: "sample_rate_hz",
                value: sample_rate_hz,
                allowed: "a finite rate > 0 Hz",
            });
        }
        if !noise_sigma_um.is_finite() || noise_sigma_um < 0.0 {
            return Err(ProbeError::InvalidParameter {
                field: "noise_sigma_um",
                value: noise_sigma_um,
                allowed: "a finite standard deviation ≥ 0 µm",
            });
        }
        Ok(TruthProbe {
            truth,
            sample_rate_hz,
            noise_sigma_um,
            loss_probability: 0.0,
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    /// Each sample is independently lost with this probability (in [0, 1)).
    pub fn with_loss_probability(mut self, p: f64) -> Result<TruthProbe, ProbeError> {
        if !(0.0..1.0).contains(&p) {
            return Err(ProbeError::InvalidParameter {
                field: "loss_probability",
                value: p,
                allowed: "a probability in [0, 1)",
            });
        }
        self.loss_probability = p;
        Ok(self)
    }

    fn sample(&mut self, stage: &dyn Positioner, axis: Axis) -> Result<ProbeSample, ProbeError> {
        let pos = self.truth.true_position_um()[axis.index()];
        // Both draws are made for every sample so the stream does not depend on outcomes.
        let lost = self.rng.random::<f64>() < self.loss_probability;
        let z: f64 = StandardNormal.sample(&mut self.rng);
        Ok(ProbeSample {
            t_s: stage.now_s(),
            position_um: (!lost).then_some(pos + self.noise_sigma_um * z),
        })
    }
}

impl PositionProbe for TruthProbe {
    fn source(&self) -> &str {
        "truth"
    }

    /// Samples at t0, t0 + dt, …, t0 + window with dt ≤ 1/rate (n = ⌈window·rate⌉ steps).
    fn measure(
        &mut self,
        stage: &mut dyn Positioner,
        axis: Axis,
        window_s: f64,
    ) -> Result<Vec<ProbeSample>, ProbeError> {
        if !window_s.is_finite() || window_s < 0.0 {
            return Err(ProbeError::InvalidParameter {
                field: "window_s",
                value: window_s,
                allowed: "a finite duration ≥ 0 s",
            });
        }
        // Tolerance against rounding of window·rate just above an integer.
        let steps = (window_s * self.sample_rate_hz - 1e-9).ceil().max(0.0) as usize;
        let mut out = Vec::with_capacity(steps + 1);
        out.push(self.sample(stage, axis)?);
        if steps > 0 {
            let dt = window_s / steps as f64;
            for _ in 0..steps {
                stage.advance(dt)?;
                out.push(self.sample(stage, axis)?);
            }
        }
        Ok(out)
    }

    fn locate(&mut self, _stage: &mut dyn Positioner, axis: Axis) -> Result<f64, ProbeError> {
        // A located position is never lost (a localizer retries until it has a frame).
        let pos = self.truth.true_position_um()[axis.index()];
        let z: f64 = StandardNormal.sample(&mut self.rng);
        Ok(pos + self.noise_sigma_um * z)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::axis::Direction;
    use crate::axis::VelocityModel;
    use crate::device::testing::{sweep_stage, AnalyticVelocityModel};
    use crate::device::{Actuator, SimStage};
    use crate::plant::Drive;

    #[test]
    fn truth_probe_samples_window_and_is_seeded() {
        let mut stage = sweep_stage();
        let d = Drive::new(60.0, 10.0, Direction::Forward, 1000.0).unwrap();
        stage.set_drive(Axis::X, d).unwrap();
        let mut p = TruthProbe::new(stage.truth(), 5.0, 0.0, 1).unwrap();
        let s = p.measure(&mut stage, Axis::X, 2.0).unwrap();
        assert_eq!(s.len(), 11);
        assert!((s[10].t_s - 2.0).abs() < 1e-12);
        let v = (s[10].position_um.unwrap() - s[0].position_um.unwrap()) / 2.0;
        assert!(
            (v - AnalyticVelocityModel::sweep_like().velocity_um_s(
                Axis::X,
                Direction::Forward,
                60.0,
                10.0
            ))
            .abs()
                < 1e-9
        );

        let run = |seed| {
            let mut st: SimStage = sweep_stage();
            let mut p = TruthProbe::new(st.truth(), 10.0, 0.1, seed)
                .unwrap()
                .with_loss_probability(0.3)
                .unwrap();
            p.measure(&mut st, Axis::Y, 5.0).unwrap()
        };
        let a = run(4);
        assert_eq!(a, run(4));
        assert_ne!(a, run(5));
        assert!(a.iter().any(|s| s.position_um.is_none()));
        let truth = sweep_stage().truth();
        assert!(TruthProbe::new(truth.clone(), 0.0, 0.0, 0).is_err());
        assert!(TruthProbe::new(truth, 1.0, 0.0, 0)
            .unwrap()
            .with_loss_probability(1.0)
            .is_err());
    }
}
