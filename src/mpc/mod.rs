//! Model predictive path following with obstacle avoidance (paper §IV–VI): configuration
//! ([`config`]), the upper layer choosing direction and sampling period ([`upper`]), the
//! sparse LTV QP behind a solver backend trait, Clarabel implementation ([`qp`]), the controller with state estimation and failure
//! handling ([`controller`]), a generic closed-loop core with metrics ([`closed_loop`]) and test
//! doubles ([`testing`]).

pub mod closed_loop;
pub mod config;
pub mod controller;
pub mod qp;
pub mod tables;
pub mod upper;

pub use closed_loop::{
    run_closed_loop, ClosedLoopConfig, IdealSensor, PositionSensor, SensorError, StepRecord,
    TracePoint, TrialOutcome, TrialRun, TrialSummary, Watchdog,
};
pub use config::{AvoidanceDirection, AvoidanceSide, InputLimits, MpcConfig};
pub use controller::{AxisCommand, ControlStep, Controller, SensorReading, StepStatus};
pub use upper::{Case, UpperDecision};

/// Errors of the controller layer.
#[derive(Debug, thiserror::Error)]
pub enum MpcError {
    #[error("{field} = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        field: &'static str,
        value: f64,
        allowed: String,
    },
    #[error("QP solver: {0}")]
    Solver(String),
    #[error("QP export: {0}")]
    Export(String),
    /// The velocity maps do not cover the controller's input box (15) (axis, direction, boxes).
    #[error("velocity maps: {0}")]
    MapCoverage(String),
    /// The run's interrupt flag was raised during the trial (Ctrl-C, SIGTERM).
    #[error("trial stopped: {0}")]
    Interrupted(#[source] crate::interrupt::Interrupted),
    #[error("no position measurement within {0} s")]
    NoMeasurement(f64),
    #[error(transparent)]
    Plant(#[from] crate::plant::PlantError),
    #[error(transparent)]
    Device(#[from] crate::device::DeviceError),
    #[error(transparent)]
    Sensor(#[from] SensorError),
}
