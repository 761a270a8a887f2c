//! [`World`]: the view a frame source scans — the run's positioner (to let time pass while a
//! frame is acquired) and, in a simulation, the truth (to draw the probe). It implements the
//! simulation-model trait [`plant::Stage`] that [`crate::vision::FrameSource`] consumes.
//!
//! Invariant: a world built without truth reports no true position (a real microscope images
//! the real probe); the first device error met while scanning is kept for the caller.

use super::{DeviceError, Positioner, Truth};
use crate::axis::Axis;
use crate::plant::{self, Drive, PlantError};

pub struct World<'a> {
    stage: &'a mut dyn Positioner,
    truth: Option<&'a dyn Truth>,
    error: Option<DeviceError>,
}

impl<'a> World<'a> {
    pub fn new(stage: &'a mut dyn Positioner, truth: Option<&'a dyn Truth>) -> World<'a> {
        World {
            stage,
            truth,
            error: None,
        }
    }

    /// The first device error met through this view, if any.
    pub fn take_error(&mut self) -> Option<DeviceError> {
        self.error.take()
    }

    fn keep(&mut self, e: DeviceError) -> PlantError {
        let text = e.to_string();
        self.error.get_or_insert(e);
        PlantError::DeviceCall(text)
    }
}

impl plant::Stage for World<'_> {
    fn axes(&self) -> &[Axis] {
        self.stage.axes()
    }
    fn set_drive(&mut self, axis: Axis, drive: Drive) -> Result<(), PlantError> {
        self.stage.set_drive(axis, drive).map_err(|e| self.keep(e))
    }
    fn stop(&mut self, axis: Axis) -> Result<(), PlantError> {
        self.stage.stop(axis).map_err(|e| self.keep(e))
    }
    fn drive(&self, axis: Axis) -> Option<Drive> {
        self.stage.status(axis).ok().and_then(|s| s.requested)
    }
    fn active_drive(&self, axis: Axis) -> Option<Drive> {
        self.stage.status(axis).ok().and_then(|s| s.active)
    }
    fn advance(&mut self, dt_s: f64) -> Result<(), PlantError> {
        self.stage.advance(dt_s).map_err(|e| self.keep(e))
    }
    fn time_s(&self) -> f64 {
        self.stage.now_s()
    }
    fn true_position_um(&self) -> Option<[f64; 3]> {
        self.truth.map(|t| t.true_position_um())
    }
    fn max_frequency_hz(&self) -> f64 {
        self.stage.max_frequency_hz()
    }
}
