//! Ideal kinematic stage: each axis moves at exactly the velocity a [`VelocityModel`] gives for
//! its drive, v = F_h^d(a, f) (paper eq. 2), with the same drive semantics as the physics stage
//! (a new drive takes effect at the next period boundary, an idle axis starts at once, `stop`
//! completes the current period). For controller tests without model mismatch.

use super::{Drive, PlantError, Stage};
use crate::axis::{Axis, VelocityModel};
use std::sync::Arc;

#[derive(Debug, Clone, Copy)]
struct Running {
    drive: Drive,
    start_s: f64,
    start_um: f64,
    velocity_um_s: f64,
}

#[derive(Debug, Clone, Copy, Default)]
struct IdealAxis {
    requested: Option<Drive>,
    running: Option<Running>,
    rest_um: f64,
}

/// Stage that moves exactly by a velocity model.
#[derive(Clone)]
pub struct IdealStage {
    model: Arc<dyn VelocityModel>,
    max_frequency_hz: f64,
    axes: [IdealAxis; 3],
    t_s: f64,
}

impl std::fmt::Debug for IdealStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IdealStage")
            .field("max_frequency_hz", &self.max_frequency_hz)
            .field("t_s", &self.t_s)
            .finish_non_exhaustive()
    }
}

impl IdealStage {
    /// All axes at rest at the origin, time 0.
    pub fn new(
        model: Arc<dyn VelocityModel>,
        max_frequency_hz: f64,
    ) -> Result<IdealStage, PlantError> {
        if !max_frequency_hz.is_finite() || max_frequency_hz <= 0.0 {
            return Err(PlantError::OutOfRange {
                field: "max_frequency_hz",
                value: max_frequency_hz,
                allowed: "finite and greater than 0 Hz".to_string(),
            });
        }
        Ok(IdealStage {
            model,
            max_frequency_hz,
            axes: [IdealAxis::default(); 3],
            t_s: 0.0,
        })
    }

    fn start(&self, axis: Axis, drive: Drive, start_s: f64, start_um: f64) -> Running {
        Running {
            drive,
            start_s,
            start_um,
            velocity_um_s: self.model.velocity_um_s(
                axis,
                drive.direction(),
                drive.amplitude_v(),
                drive.frequency_hz(),
            ),
        }
    }

    fn roll_periods(&mut self, axis: Axis, t_s: f64) {
        let i = axis.index();
        while let Some(r) = self.axes[i].running {
            let end = r.start_s + r.drive.period_s();
            if end > t_s {
                break;
            }
            let x_end = r.start_um + r.velocity_um_s * r.drive.period_s();
            self.axes[i].running = self.axes[i]
                .requested
                .map(|d| self.start(axis, d, end, x_end));
            self.axes[i].rest_um = x_end;
        }
    }

    fn position(&self, axis: Axis, t_s: f64) -> f64 {
        let a = &self.axes[axis.index()];
        match a.running {
            Some(r) => r.start_um + r.velocity_um_s * (t_s - r.start_s),
            None => a.rest_um,
        }
    }
}

impl Stage for IdealStage {
    fn axes(&self) -> &[Axis] {
        &Axis::ALL
    }

    fn set_drive(&mut self, axis: Axis, drive: Drive) -> Result<(), PlantError> {
        if drive.frequency_hz() > self.max_frequency_hz {
            return Err(PlantError::OutOfRange {
                field: "frequency_hz",
                value: drive.frequency_hz(),
                allowed: format!("greater than 0 and at most {} Hz", self.max_frequency_hz),
            });
        }
        let i = axis.index();
        self.axes[i].requested = Some(drive);
        if self.axes[i].running.is_none() {
            let r = self.start(axis, drive, self.t_s, self.axes[i].rest_um);
            self.axes[i].running = Some(r);
        }
        Ok(())
    }

    fn stop(&mut self, axis: Axis) -> Result<(), PlantError> {
        self.axes[axis.index()].requested = None;
        Ok(())
    }

    fn drive(&self, axis: Axis) -> Option<Drive> {
        self.axes[axis.index()].requested
    }

    fn active_drive(&self, axis: Axis) -> Option<Drive> {
        self.axes[axis.index()].running.map(|r| r.drive)
    }

    fn advance(&mut self, dt_s: f64) -> Result<(), PlantError> {
        crate::device::check_dt_s(dt_s)?;
        self.t_s += dt_s;
        for a in Axis::ALL {
            self.roll_periods(a, self.t_s);
        }
        Ok(())
    }

    fn time_s(&self) -> f64 {
        self.t_s
    }

    fn true_position_um(&self) -> Option<[f64; 3]> {
        Some(Axis::ALL.map(|a| self.position(a, self.t_s)))
    }

    fn max_frequency_hz(&self) -> f64 {
        self.max_frequency_hz
    }
}
