//! Real instruments: the SmarAct MCS stick-slip controller driven over TCP with its ASCII
//! programming interface ([`smaract`], protocol subset in [`mcs`], platform-file table in
//! [`config`]) and an emulator of that controller backed by the physics stage, with fault
//! injection and a simulated SEM writing frames into a folder ([`emulator`]).
//!
//! The driver implements the device layer's roles directly ([`crate::device::Actuator`] on a
//! wall [`crate::device::Clock`]) and returns the device layer's one error type,
//! [`crate::device::DeviceError`].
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
pub use emulator::{Emulator, EmulatorConfig, EmulatorError, TruthLogConfig};
pub use smaract::{SmaractStage, StepCommand};
