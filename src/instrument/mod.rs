//! Real instruments: the SmarAct MCS stick-slip controller driven over TCP with its ASCII
//! programming interface ([`smaract`], protocol subset in [`mcs`], platform-file table in
//! [`config`]) and an emulator of that controller backed by the physics stage, with fault
//! injection and a simulated SEM writing frames into a folder ([`emulator`]).
//!
//! Invariants: every device call returns `Result<_, DeviceError>`; a driver never leaves an axis
//! moving — it sends a stop to every channel on drop and on every error path, and every motion
//! command is a bounded burst (at most [`config::SmaractConfig::burst_s`] or the requested hold
//! time), so even a vanished host stops the positioners at the burst end. The emulator's true
//! stage state reaches the outside only through its protocol and its image files (tests read it
//! through [`emulator::Emulator`] accessors, never the driver).

pub mod config;
pub mod emulator;
pub mod mcs;
pub mod smaract;

pub use config::{AxisChannel, SmaractConfig, SmaractConfigError};
pub use emulator::{Emulator, EmulatorConfig, EmulatorError};
pub use smaract::{SmaractStage, StepCommand};

use crate::axis::Axis;
use crate::plant::Drive;

/// Errors of a device call.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeviceError {
    /// No reply within the configured timeout (the link is then considered broken).
    #[error("{device}: no reply to `{command}` within {timeout_ms} ms")]
    Timeout {
        device: String,
        command: String,
        timeout_ms: u64,
    },
    /// The connection is gone (refused, reset, closed by the peer) and could not be restored.
    #[error("{device}: disconnected ({reason})")]
    Disconnected { device: String, reason: String },
    /// The controller refused a command with an error code.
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
    /// The axis has no channel in the configuration.
    #[error("{device}: axis {axis} has no channel (configured: {configured})")]
    NoSuchAxis {
        device: String,
        axis: Axis,
        configured: String,
    },
}

/// Motion state of one axis as the controller reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AxisStatus {
    /// Not moving (stopped, or holding a position).
    Idle,
    /// Executing a motion command.
    Moving,
    /// Emergency stop: the controller refuses movement.
    Locked,
}

/// The actuation role of a stage: set a drive, stop, read the status, per axis. Time and truth
/// are not part of it.
pub trait Actuator {
    /// Axes this actuator drives.
    fn actuated_axes(&self) -> Vec<Axis>;
    /// Drives `axis` with `drive` for `hold_s` seconds, rounded to whole sawtooth periods, after
    /// which the axis stops at a period boundary by itself (paper's (a, f, d, T_h)); `None`
    /// stops the axis now.
    fn set_drive(
        &mut self,
        axis: Axis,
        drive: Option<Drive>,
        hold_s: f64,
    ) -> Result<(), DeviceError>;
    /// Stops every axis. Tries every channel even when one fails; returns the first error.
    fn stop_all(&mut self) -> Result<(), DeviceError>;
    /// The controller's status of `axis`.
    fn status(&mut self, axis: Axis) -> Result<AxisStatus, DeviceError>;
}
