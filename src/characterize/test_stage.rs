//! Test-only kinematic stage: v = sign·f·g_d·(a − 10 V)·(1 − c·f) above a 10 V dead zone, drives
//! applied at once. Deliberately independent of the physics stage.

use crate::axis::{Axis, Direction};
use crate::plant::{Drive, PlantError, Stage};

pub(crate) const DEAD_ZONE_V: f64 = 10.0;

pub(crate) struct KinematicStage {
    t_s: f64,
    pos_um: [f64; 3],
    drives: [Option<Drive>; 3],
    /// Gain per axis and direction (forward, backward) [µm per V per period].
    gain: [[f64; 2]; 3],
    /// Frequency curvature c [1/Hz].
    curvature_per_hz: f64,
}

impl KinematicStage {
    /// Y maxima as in the paper at (90 V, 20 Hz): +17.23 and −22.96 µm/s; x somewhat slower.
    pub fn paper_like() -> KinematicStage {
        let c = 0.01;
        let norm = 20.0 * 80.0 * (1.0 - c * 20.0);
        KinematicStage {
            t_s: 0.0,
            pos_um: [0.0; 3],
            drives: [None; 3],
            gain: [
                [15.0 / norm, 19.0 / norm],
                [17.23 / norm, 22.96 / norm],
                [1.0 / norm; 2],
            ],
            curvature_per_hz: c,
        }
    }

    pub fn true_velocity_um_s(&self, axis: Axis, d: Direction, a: f64, f: f64) -> f64 {
        if a <= DEAD_ZONE_V {
            return 0.0;
        }
        let g = self.gain[axis.index()][if d == Direction::Forward { 0 } else { 1 }];
        d.sign() * f * g * (a - DEAD_ZONE_V) * (1.0 - self.curvature_per_hz * f)
    }
}

impl Stage for KinematicStage {
    fn axes(&self) -> &[Axis] {
        &Axis::ALL
    }
    fn set_drive(&mut self, axis: Axis, drive: Drive) -> Result<(), PlantError> {
        self.drives[axis.index()] = Some(drive);
        Ok(())
    }
    fn stop(&mut self, axis: Axis) -> Result<(), PlantError> {
        self.drives[axis.index()] = None;
        Ok(())
    }
    fn drive(&self, axis: Axis) -> Option<Drive> {
        self.drives[axis.index()]
    }
    fn advance(&mut self, dt_s: f64) -> Result<(), PlantError> {
        for axis in Axis::ALL {
            if let Some(d) = self.drives[axis.index()] {
                let v =
                    self.true_velocity_um_s(axis, d.direction(), d.amplitude_v(), d.frequency_hz());
                self.pos_um[axis.index()] += v * dt_s;
            }
        }
        self.t_s += dt_s;
        Ok(())
    }
    fn time_s(&self) -> f64 {
        self.t_s
    }
    fn true_position_um(&self) -> Option<[f64; 3]> {
        Some(self.pos_um)
    }
    fn max_frequency_hz(&self) -> f64 {
        1000.0
    }
}
