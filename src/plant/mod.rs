//! The actuated platform: sawtooth drive description, the [`Stage`] trait that the trial loop,
//! the sweeps and the engine are written against, and its implementations (the simulated
//! stick-slip physics stage and an ideal kinematic stage).
//!
//! Architecture invariant: nothing outside this module knows how a stage moves. Controllers see
//! a stage only through [`Stage`]; the true position is for evaluation and for rendering the
//! simulated SEM, never for feedback.

use crate::axis::{Axis, Direction};

pub mod axis_sim;
pub mod calibrate;
pub mod dynamics;
pub mod ideal;
pub mod params;
pub mod physics_stage;
pub mod trajectory;

pub use axis_sim::{AxisSimulator, Integrator};
pub use ideal::IdealStage;
pub use params::{AxisParams, DirectionParams, PlatformParams, RealismParams};
pub use physics_stage::PhysicsStage;
pub use trajectory::{
    drive_for, record, record_axes, trajectory_frame, TrajectorySample, TRAJECTORY_TABLE,
};

/// Largest sawtooth amplitude accepted by any stage [V] (amplifier limit of the platform).
pub const MAX_AMPLITUDE_V: f64 = 150.0;

/// Errors of the plant layer: invalid drive values, invalid parameter files, stage faults.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    #[error("{field} = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        field: &'static str,
        value: f64,
        allowed: String,
    },
    #[error("invalid platform parameter `{field}`: {reason}")]
    InvalidParameter { field: String, reason: String },
    #[error("cannot read platform file {path}: {reason}")]
    ParameterFile { path: String, reason: String },
    #[error("axis {0} is not available on this stage")]
    NoSuchAxis(Axis),
    /// A device call failed while a simulation-side consumer (a frame source) used the run's
    /// device through [`crate::device::World`].
    #[error("{0}")]
    DeviceCall(String),
}

/// A sawtooth drive of one axis: amplitude a [V], frequency f [Hz], direction (slope sign).
/// Construct with [`Drive::new`], which validates; fields are read-only afterwards.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Drive {
    amplitude_v: f64,
    frequency_hz: f64,
    direction: Direction,
}

impl Drive {
    /// Validates amplitude in [0, 150] V and frequency in (0, `max_frequency_hz`] Hz.
    pub fn new(
        amplitude_v: f64,
        frequency_hz: f64,
        direction: Direction,
        max_frequency_hz: f64,
    ) -> Result<Drive, PlantError> {
        if !amplitude_v.is_finite() || !(0.0..=MAX_AMPLITUDE_V).contains(&amplitude_v) {
            return Err(PlantError::OutOfRange {
                field: "amplitude_v",
                value: amplitude_v,
                allowed: format!("0 to {MAX_AMPLITUDE_V} V"),
            });
        }
        if !frequency_hz.is_finite() || frequency_hz <= 0.0 || frequency_hz > max_frequency_hz {
            return Err(PlantError::OutOfRange {
                field: "frequency_hz",
                value: frequency_hz,
                allowed: format!("greater than 0 and at most {max_frequency_hz} Hz"),
            });
        }
        Ok(Drive {
            amplitude_v,
            frequency_hz,
            direction,
        })
    }

    pub fn amplitude_v(&self) -> f64 {
        self.amplitude_v
    }
    pub fn frequency_hz(&self) -> f64 {
        self.frequency_hz
    }
    pub fn direction(&self) -> Direction {
        self.direction
    }
    pub fn period_s(&self) -> f64 {
        1.0 / self.frequency_hz
    }
}

/// A simulated multi-axis positioning stage: actuation, its own clock [s] and the true position
/// in one model. Runs never drive this trait directly: [`crate::device::SimStage`] splits it
/// into the device roles (a positioner without truth, and a truth handle), and frame sources
/// scan it through [`crate::device::World`].
///
/// A new drive takes effect at the next sawtooth period boundary of that axis, as a driver board
/// applies it (the current period is completed first); an idle axis starts at once.
pub trait Stage {
    /// Axes this stage actuates.
    fn axes(&self) -> &[Axis];
    /// Applies a sawtooth drive to `axis` (effective at the next period boundary).
    fn set_drive(&mut self, axis: Axis, drive: Drive) -> Result<(), PlantError>;
    /// Stops driving `axis` (the voltage returns to zero at the end of the current period).
    fn stop(&mut self, axis: Axis) -> Result<(), PlantError>;
    /// The drive currently requested for `axis`, if any.
    fn drive(&self, axis: Axis) -> Option<Drive>;
    /// The drive of the sawtooth period being executed on `axis` (`None` while it rests). A
    /// requested drive becomes active at the next period boundary. Defaults to [`Stage::drive`]
    /// for stages that apply drives at once.
    fn active_drive(&self, axis: Axis) -> Option<Drive> {
        self.drive(axis)
    }
    /// Advances (simulation) or waits (hardware) by `dt_s` seconds.
    fn advance(&mut self, dt_s: f64) -> Result<(), PlantError>;
    /// The stage clock [s].
    fn time_s(&self) -> f64;
    /// True tip position [µm] per axis (x, y, z); `None` on hardware. Evaluation and SEM
    /// rendering only — never controller feedback.
    fn true_position_um(&self) -> Option<[f64; 3]>;
    /// Largest drive frequency this stage resolves [Hz].
    fn max_frequency_hz(&self) -> f64;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drive_validation_names_field_and_range() {
        let e = Drive::new(160.0, 10.0, Direction::Forward, 1000.0).unwrap_err();
        assert_eq!(
            e.to_string(),
            "amplitude_v = 160 is out of range: allowed 0 to 150 V"
        );
        let e = Drive::new(50.0, 0.0, Direction::Forward, 1000.0).unwrap_err();
        assert!(e.to_string().contains("frequency_hz = 0"), "{e}");
        assert!(Drive::new(f64::NAN, 10.0, Direction::Forward, 1000.0).is_err());
        let d = Drive::new(90.0, 20.0, Direction::Backward, 1000.0).unwrap();
        assert_eq!(d.period_s(), 0.05);
    }
}
