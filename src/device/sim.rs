//! Simulations as devices: one simulated stage (a [`plant::Stage`] model: physics or ideal, or a
//! test double) shared by its [`Positioner`] face ([`SimStage`]) and its truth handle
//! ([`SimTruth`]). Optionally paced to the wall clock (`realtime`), so the wall-clock timing code
//! runs without hardware.
//!
//! Invariant: the positioner face exposes no truth; truth leaves only through
//! [`SimStage::truth`]. Pacing never changes the simulated trajectory (only when it is computed).

use super::{Actuator, AxisStatus, Clock, ClockKind, DeviceError, Truth, TruthHandle};
use crate::axis::Axis;
use crate::plant::{self, Drive};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

type Shared = Arc<Mutex<Box<dyn plant::Stage + Send>>>;

/// Device name used in error messages.
const NAME: &str = "simulated stage";

/// A simulated stage as a [`Positioner`](super::Positioner).
pub struct SimStage {
    stage: Shared,
    axes: Vec<Axis>,
    max_frequency_hz: f64,
    /// Wall-clock pacing: (wall instant, simulated time) at the start of pacing.
    paced: Option<(Instant, f64)>,
}

fn lock(s: &Shared) -> MutexGuard<'_, Box<dyn plant::Stage + Send>> {
    // A panic while holding the lock leaves a consistent stage (every call is atomic).
    s.lock().unwrap_or_else(|p| p.into_inner())
}

impl SimStage {
    pub fn new(stage: Box<dyn plant::Stage + Send>) -> SimStage {
        let axes = stage.axes().to_vec();
        let max_frequency_hz = stage.max_frequency_hz();
        SimStage {
            stage: Arc::new(Mutex::new(stage)),
            axes,
            max_frequency_hz,
            paced: None,
        }
    }

    /// Paces the simulation to the wall clock from now on: `advance(dt)` returns no earlier
    /// than `dt` of wall time after the previous pacing point, and the clock reports
    /// [`ClockKind::Wall`].
    pub fn paced_to_wall_clock(mut self) -> SimStage {
        let t = lock(&self.stage).time_s();
        self.paced = Some((Instant::now(), t));
        self
    }

    /// The truth handle of this simulation (for simulated sensors and evaluation only).
    pub fn truth(&self) -> TruthHandle {
        Arc::new(SimTruth(self.stage.clone()))
    }
}

/// The true position of a [`SimStage`].
pub struct SimTruth(Shared);

impl Truth for SimTruth {
    fn true_position_um(&self) -> [f64; 3] {
        lock(&self.0).true_position_um().unwrap_or([f64::NAN; 3])
    }
}

fn rejected(e: plant::PlantError) -> DeviceError {
    DeviceError::from_plant(NAME, e)
}

impl Actuator for SimStage {
    fn axes(&self) -> &[Axis] {
        &self.axes
    }
    fn set_drive(&mut self, axis: Axis, drive: Drive) -> Result<(), DeviceError> {
        lock(&self.stage).set_drive(axis, drive).map_err(rejected)
    }
    fn stop(&mut self, axis: Axis) -> Result<(), DeviceError> {
        lock(&self.stage).stop(axis).map_err(rejected)
    }
    fn status(&self, axis: Axis) -> Result<AxisStatus, DeviceError> {
        let s = lock(&self.stage);
        if !s.axes().contains(&axis) {
            return Err(rejected(plant::PlantError::NoSuchAxis(axis)));
        }
        Ok(AxisStatus {
            requested: s.drive(axis),
            active: s.active_drive(axis),
        })
    }
    fn max_frequency_hz(&self) -> f64 {
        self.max_frequency_hz
    }
}

impl Clock for SimStage {
    fn now_s(&self) -> f64 {
        lock(&self.stage).time_s()
    }
    fn advance(&mut self, dt_s: f64) -> Result<(), DeviceError> {
        let t = {
            let mut s = lock(&self.stage);
            s.advance(dt_s).map_err(rejected)?;
            s.time_s()
        };
        if let Some((wall0, t0)) = self.paced {
            let due = wall0 + Duration::from_secs_f64((t - t0).max(0.0));
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        Ok(())
    }
    fn kind(&self) -> ClockKind {
        if self.paced.is_some() {
            ClockKind::Wall
        } else {
            ClockKind::Simulated
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::axis::{Direction, VelocityModel};
    use crate::device::testing::{AnalyticVelocityModel, KinematicStage};

    #[test]
    fn positioner_and_truth_share_one_simulation() {
        let m = AnalyticVelocityModel::paper_like();
        let mut st = SimStage::new(Box::new(KinematicStage::new(m.clone(), [1.0, 2.0])));
        let truth = st.truth();
        assert_eq!(truth.true_position_um(), [1.0, 2.0, 0.0]);
        let d = Drive::new(50.0, 10.0, Direction::Forward, 1000.0).unwrap();
        st.set_drive(Axis::X, d).unwrap();
        assert_eq!(st.status(Axis::X).unwrap().active, Some(d));
        st.advance(0.5).unwrap();
        let v = m.velocity_um_s(Axis::X, Direction::Forward, 50.0, 10.0);
        assert!((truth.true_position_um()[0] - (1.0 + 0.5 * v)).abs() < 1e-12);
        assert!((st.now_s() - 0.5).abs() < 1e-12);
        st.stop_all().unwrap();
        assert_eq!(st.status(Axis::X).unwrap().requested, None);
        // Errors are device errors naming the device.
        let e = st.set_drive(Axis::Z, d).unwrap_err().to_string();
        assert!(e.starts_with("simulated stage: axis z"), "{e}");
        assert_eq!(st.kind(), ClockKind::Simulated);
    }

    #[test]
    fn paced_simulation_is_a_wall_clock_with_the_same_trajectory() {
        let m = AnalyticVelocityModel::paper_like();
        let run = |paced: bool| {
            let mut st = SimStage::new(Box::new(KinematicStage::new(m.clone(), [0.0, 0.0])));
            if paced {
                st = st.paced_to_wall_clock();
            }
            let d = Drive::new(60.0, 20.0, Direction::Backward, 1000.0).unwrap();
            st.set_drive(Axis::Y, d).unwrap();
            for _ in 0..4 {
                st.advance(0.01).unwrap();
            }
            (st.kind(), st.truth().true_position_um())
        };
        let (k_fast, p_fast) = run(false);
        let (k_paced, p_paced) = run(true);
        assert_eq!((k_fast, k_paced), (ClockKind::Simulated, ClockKind::Wall));
        assert_eq!(p_fast, p_paced);
    }
}
