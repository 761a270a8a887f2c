//! [`WallStage`]: a hardware stage driver written against the simulation-model trait
//! [`plant::Stage`] (its `advance` waits in real time, its clock is the wall clock, it has no
//! true position) as a [`Positioner`](super::Positioner) on a wall clock.
//!
//! Invariant: the adapter exposes no truth (whatever the driver reports), and dropping it sends
//! a stop to every axis.

use super::{Actuator, AxisStatus, Clock, ClockKind, DeviceError};
use crate::axis::Axis;
use crate::plant::{self, Drive};

pub struct WallStage<S: plant::Stage + Send> {
    name: String,
    inner: S,
}

impl<S: plant::Stage + Send> WallStage<S> {
    /// `name` names the device in errors (e.g. "smaract-mcs 127.0.0.1:5000").
    pub fn new(name: &str, inner: S) -> WallStage<S> {
        WallStage {
            name: name.to_string(),
            inner,
        }
    }

    fn err(&self, e: plant::PlantError) -> DeviceError {
        match e {
            plant::PlantError::Device(d) => d.into(),
            e => DeviceError::Driver {
                device: self.name.clone(),
                reason: e.to_string(),
            },
        }
    }
}

impl<S: plant::Stage + Send> Actuator for WallStage<S> {
    fn axes(&self) -> &[Axis] {
        self.inner.axes()
    }
    fn set_drive(&mut self, axis: Axis, drive: Drive) -> Result<(), DeviceError> {
        self.inner.set_drive(axis, drive).map_err(|e| self.err(e))
    }
    fn stop(&mut self, axis: Axis) -> Result<(), DeviceError> {
        self.inner.stop(axis).map_err(|e| self.err(e))
    }
    fn status(&self, axis: Axis) -> Result<AxisStatus, DeviceError> {
        Ok(AxisStatus {
            requested: self.inner.drive(axis),
            active: self.inner.active_drive(axis),
        })
    }
    fn max_frequency_hz(&self) -> f64 {
        self.inner.max_frequency_hz()
    }
}

impl<S: plant::Stage + Send> Clock for WallStage<S> {
    fn now_s(&self) -> f64 {
        self.inner.time_s()
    }
    fn advance(&mut self, dt_s: f64) -> Result<(), DeviceError> {
        self.inner.advance(dt_s).map_err(|e| self.err(e))
    }
    fn kind(&self) -> ClockKind {
        ClockKind::Wall
    }
}

impl<S: plant::Stage + Send> Drop for WallStage<S> {
    fn drop(&mut self) {
        if let Err(e) = self.stop_all() {
            tracing::warn!("{}: stopping on close: {e}", self.name);
        }
    }
}
