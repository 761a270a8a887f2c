//! The device layer: the small roles an instrument plays in a run, in the style of
//! Bluesky/ophyd device protocols, instead of one fat stage trait.
//!
//! - [`Actuator`] — set a sawtooth drive, stop, read the status, per axis.
//! - [`Clock`] — the run's time base: simulated (advancing integrates the physics) or the wall
//!   clock (advancing waits).
//! - [`Truth`] — the true tip position, which only a simulation has: for rendering the
//!   simulated SEM and for evaluation.
//!
//! [`Positioner`] = [`Actuator`] + [`Clock`] is what controllers, closed loops and sweep runners
//! drive. *Invariant (in the types):* a [`Positioner`] has no truth method; truth is a separate
//! handle ([`TruthHandle`]) given only to simulated sensors/probes and to the evaluator, never to
//! the controller or the sweep runner. Every device call returns `Result<_, DeviceError>`.
//!
//! Simulations are adapted by [`sim::SimStage`] (one simulated stage shared by a positioner and
//! its truth handle). The single set of test doubles lives in [`testing`].

use crate::axis::Axis;
use crate::plant::{Drive, PlantError};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

pub mod platform;
pub mod sim;
pub mod testing;
pub mod world;

pub use platform::{Devices, MicroscopeConfig, Platform, PlatformError, SimSpec, StageConfig};

pub use sim::{SimStage, SimTruth};
pub use world::World;

/// Errors of device calls (instrument drivers and simulations alike): the one error type of
/// every device role, whoever implements it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeviceError {
    /// No reply to `command` within the configured timeout (a driver then drops the link).
    #[error("{device}: no reply to `{command}` within {timeout_ms} ms")]
    Timeout {
        device: String,
        command: String,
        timeout_ms: u64,
    },
    /// The connection is gone (refused, reset, closed by the peer) and could not be restored.
    #[error("{device}: disconnected ({reason})")]
    Disconnected { device: String, reason: String },
    /// The controller refused a command with an error code (and its text).
    #[error("{device}: controller error {code} ({text}) on channel {channel} for `{command}`")]
    Controller {
        device: String,
        command: String,
        channel: i64,
        code: i64,
        text: String,
    },
    /// The controller answered something the protocol does not allow here.
    #[error("{device}: protocol error for `{command}`: {reason} (reply `{reply}`)")]
    Protocol {
        device: String,
        command: String,
        reply: String,
        reason: String,
    },
    /// A request the device cannot represent (e.g. an amplitude above the controller's range).
    #[error("{device}: {field} = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        device: String,
        field: &'static str,
        value: f64,
        allowed: String,
    },
    /// The axis has no channel in the device's configuration.
    #[error("{device}: axis {axis} has no channel (configured: {configured})")]
    NoSuchAxis {
        device: String,
        axis: Axis,
        configured: String,
    },
    /// A simulation refused a value (drive out of range, unknown axis, …).
    #[error("{device}: {reason}")]
    Rejected { device: String, reason: String },
    /// The run was interrupted or asked to stop while the device was in use.
    #[error("stopped: {reason}")]
    Stopped { reason: String },
}

impl DeviceError {
    /// A simulation's plant error as a rejected device call.
    pub fn from_plant(device: &str, e: PlantError) -> DeviceError {
        DeviceError::Rejected {
            device: device.to_string(),
            reason: e.to_string(),
        }
    }
}

/// What an axis is doing.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AxisStatus {
    /// The drive requested last (`None`: stop requested).
    pub requested: Option<Drive>,
    /// The drive of the sawtooth period being executed (`None`: at rest).
    pub active: Option<Drive>,
}

/// Actuation role: sawtooth drives per axis. A new drive takes effect at the next period
/// boundary of that axis (an idle axis starts at once), as a driver board applies it.
pub trait Actuator: Send {
    /// Axes this device actuates.
    fn axes(&self) -> &[Axis];
    /// Applies a sawtooth drive to `axis`.
    fn set_drive(&mut self, axis: Axis, drive: Drive) -> Result<(), DeviceError>;
    /// Stops driving `axis` (the voltage returns to zero at the end of the current period).
    fn stop(&mut self, axis: Axis) -> Result<(), DeviceError>;
    /// Requested and active drive of `axis`.
    fn status(&self, axis: Axis) -> Result<AxisStatus, DeviceError>;
    /// Largest drive frequency the device resolves [Hz].
    fn max_frequency_hz(&self) -> f64;
    /// Sends a stop to every axis, even when one fails; returns the first error.
    fn stop_all(&mut self) -> Result<(), DeviceError> {
        let axes = self.axes().to_vec();
        let mut first = None;
        for a in axes {
            if let Err(e) = self.stop(a) {
                first.get_or_insert(e);
            }
        }
        first.map_or(Ok(()), Err)
    }
}

/// Kind of time base.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClockKind {
    /// Simulated time: advancing integrates the simulation, as fast as it computes.
    Simulated,
    /// Wall-clock time (hardware, or a simulation paced to real time): advancing waits.
    Wall,
}

/// Allowed range of a time step `dt_s` ([`Clock::advance`], `plant::Stage::advance`).
pub const DT_S_ALLOWED: &str = "finite and at least 0 s";

/// A time step `dt_s` outside [`DT_S_ALLOWED`].
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("`dt_s` = {dt_s} s out of range (allowed: finite and at least 0 s)")]
pub struct BadTimeStep {
    pub dt_s: f64,
}

/// The one check of a time step, shared by every clock and simulated stage: `dt_s` must be
/// finite and ≥ 0 s.
pub fn check_dt_s(dt_s: f64) -> Result<(), BadTimeStep> {
    if dt_s.is_finite() && dt_s >= 0.0 {
        Ok(())
    } else {
        Err(BadTimeStep { dt_s })
    }
}

impl BadTimeStep {
    /// As the error of device `device`.
    pub fn on_device(self, device: impl Into<String>) -> DeviceError {
        DeviceError::OutOfRange {
            device: device.into(),
            field: "dt_s",
            value: self.dt_s,
            allowed: DT_S_ALLOWED.into(),
        }
    }
}

impl From<BadTimeStep> for PlantError {
    fn from(e: BadTimeStep) -> PlantError {
        PlantError::OutOfRange {
            field: "dt_s",
            value: e.dt_s,
            allowed: DT_S_ALLOWED.into(),
        }
    }
}

/// Clock role: the run's time [s] and the way to let it pass.
pub trait Clock: Send {
    /// Current time [s].
    fn now_s(&self) -> f64;
    /// Lets `dt_s` ≥ 0 seconds pass (simulation: integrate; wall clock: wait).
    fn advance(&mut self, dt_s: f64) -> Result<(), DeviceError>;
    fn kind(&self) -> ClockKind {
        ClockKind::Simulated
    }
}

/// What controllers, closed loops and sweep runners drive: actuation and a clock, no truth.
pub trait Positioner: Actuator + Clock {}
impl<T: Actuator + Clock + ?Sized> Positioner for T {}

/// A positioner that refuses to let time pass once the run's interrupt flag (Ctrl-C) or stop
/// request is set (`advance` fails with [`DeviceError::Stopped`] and stops every axis), so that
/// long native loops (sweeps) stop within one `advance` call.
pub struct Interruptible<'a> {
    inner: &'a mut dyn Positioner,
    flags: Vec<(Arc<AtomicBool>, &'static str)>,
}

impl<'a> Interruptible<'a> {
    pub fn new(
        inner: &'a mut dyn Positioner,
        interrupt: Arc<AtomicBool>,
        stop_request: Arc<AtomicBool>,
    ) -> Interruptible<'a> {
        Interruptible {
            inner,
            flags: vec![
                (interrupt, "interrupted (Ctrl-C)"),
                (stop_request, "stop requested"),
            ],
        }
    }
}

impl Actuator for Interruptible<'_> {
    fn axes(&self) -> &[Axis] {
        self.inner.axes()
    }
    fn set_drive(&mut self, axis: Axis, drive: Drive) -> Result<(), DeviceError> {
        self.inner.set_drive(axis, drive)
    }
    fn stop(&mut self, axis: Axis) -> Result<(), DeviceError> {
        self.inner.stop(axis)
    }
    fn status(&self, axis: Axis) -> Result<AxisStatus, DeviceError> {
        self.inner.status(axis)
    }
    fn max_frequency_hz(&self) -> f64 {
        self.inner.max_frequency_hz()
    }
}

impl Clock for Interruptible<'_> {
    fn now_s(&self) -> f64 {
        self.inner.now_s()
    }
    fn advance(&mut self, dt_s: f64) -> Result<(), DeviceError> {
        if let Some((_, reason)) = self.flags.iter().find(|(f, _)| f.load(Ordering::Relaxed)) {
            let reason = reason.to_string();
            if let Err(e) = self.inner.stop_all() {
                tracing::warn!("stopping after `{reason}`: {e}");
            }
            return Err(DeviceError::Stopped { reason });
        }
        self.inner.advance(dt_s)
    }
    fn kind(&self) -> ClockKind {
        self.inner.kind()
    }
}

/// Ground-truth role (simulation only): the true tip position [µm] per axis (x, y, z).
pub trait Truth: Send + Sync {
    fn true_position_um(&self) -> [f64; 3];
}

/// A shared handle to a simulation's truth.
pub type TruthHandle = Arc<dyn Truth>;

#[cfg(test)]
mod tests {
    use super::testing::{AnalyticVelocityModel, KinematicStage};
    use super::*;
    use crate::plant::Stage;

    #[test]
    fn a_time_step_is_checked_once_with_the_field_and_its_range() {
        for ok in [0.0, 1e-9, 3.5] {
            assert_eq!(check_dt_s(ok), Ok(()));
        }
        for bad in [-1e-12, f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let e = check_dt_s(bad).unwrap_err();
            assert!(
                e.to_string().contains("`dt_s`") && e.to_string().contains(DT_S_ALLOWED),
                "{e}"
            );
            assert!(matches!(
                e.on_device("mcs"),
                DeviceError::OutOfRange { field: "dt_s", ref allowed, ref device, .. }
                    if allowed == DT_S_ALLOWED && device == "mcs"
            ));
        }
        let mut stage = KinematicStage::new(AnalyticVelocityModel::paper_like(), [0.0, 0.0]);
        assert!(matches!(
            stage.advance(-1.0),
            Err(PlantError::OutOfRange { field: "dt_s", value, ref allowed })
                if value == -1.0 && allowed == DT_S_ALLOWED
        ));
    }
}
