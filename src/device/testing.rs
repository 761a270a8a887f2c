//! The one set of test doubles of the crate (used by unit tests, integration tests and
//! benchmarks; always compiled so that `tests/` and `benches/` can use them): an analytic
//! velocity model, an ideal kinematic stage, and helpers that turn a test stage into devices.
//! They exist so that the controller, the sweeps and their tests do not depend on the fitted
//! maps or on the physics stage; they are not models of the real platform.
//!
//! The analytic model is the feasibility study's idealized plant (DESIGN §8): v = sign·f·g·(a − a₀)
//! above a dead zone a₀ = 10 V, zero below, with one gain g per axis and direction chosen so that
//! the maxima at (90 V, 20 Hz) match the paper's Y axis (+17.23 µm/s, −22.96 µm/s); optionally
//! with a frequency roll-off factor (1 − c·f).

use crate::axis::{Axis, Direction, VelocityModel, VelocitySample};
use crate::device::{Actuator, AxisStatus, Clock, ClockKind, DeviceError, SimStage, TruthHandle};
use crate::mpc::{PositionSensor, SensorError, SensorReading};
use crate::plant::{Drive, PlantError, Stage};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

/// v = sign·f·g·(a − a₀) for a > a₀, else 0 (bilinear map with a dead zone).
#[derive(Debug, Clone, PartialEq)]
pub struct AnalyticVelocityModel {
    /// g [µm per V per period], index [axis][direction] (axis x, y, z; forward, backward).
    pub gain_um_per_v: [[f64; 2]; 3],
    /// Dead-zone threshold a₀ [V].
    pub dead_zone_v: f64,
    /// Frequency roll-off c [1/Hz]: v is multiplied by (1 − c·f) (0: bilinear).
    pub curvature_per_hz: f64,
}

impl AnalyticVelocityModel {
    /// Gains that put the (90 V, 20 Hz) velocities at the paper's Y maxima; X slightly
    /// asymmetric as well.
    pub fn paper_like() -> Self {
        let span = 20.0 * (90.0 - 10.0);
        AnalyticVelocityModel {
            gain_um_per_v: [
                [19.0 / span, 20.5 / span],
                [17.23 / span, 22.96 / span],
                [15.0 / span, 15.0 / span],
            ],
            dead_zone_v: 10.0,
            curvature_per_hz: 0.0,
        }
    }

    /// The sweeps' test plant: v = sign·f·g·(a − 10 V)·(1 − 0.01·f), y maxima at (90 V, 20 Hz)
    /// as in the paper, x somewhat slower, z slow; curved in f so that fits have work to do.
    pub fn sweep_like() -> Self {
        let c = 0.01;
        let norm = 20.0 * 80.0 * (1.0 - c * 20.0);
        AnalyticVelocityModel {
            gain_um_per_v: [
                [15.0 / norm, 19.0 / norm],
                [17.23 / norm, 22.96 / norm],
                [1.0 / norm; 2],
            ],
            dead_zone_v: 10.0,
            curvature_per_hz: c,
        }
    }

    fn gain(&self, axis: Axis, direction: Direction) -> f64 {
        let d = match direction {
            Direction::Forward => 0,
            Direction::Backward => 1,
        };
        self.gain_um_per_v[axis.index()][d]
    }
}

impl VelocityModel for AnalyticVelocityModel {
    fn sample(
        &self,
        axis: Axis,
        direction: Direction,
        amplitude_v: f64,
        frequency_hz: f64,
    ) -> VelocitySample {
        let g = self.gain(axis, direction) * direction.sign();
        if amplitude_v <= self.dead_zone_v {
            return VelocitySample::default();
        }
        // v = g·f·(a − a₀)·(1 − c·f)
        let (da, c, f) = (
            amplitude_v - self.dead_zone_v,
            self.curvature_per_hz,
            frequency_hz,
        );
        VelocitySample {
            velocity_um_s: g * f * da * (1.0 - c * f),
            d_da_um_s_per_v: g * f * (1.0 - c * f),
            d_df_um_s_per_hz: g * da * (1.0 - 2.0 * c * f),
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct AxisState {
    active: Option<Drive>,
    /// Drive requested for the next period boundary: Some(Some(d)) new drive, Some(None) stop.
    pending: Option<Option<Drive>>,
    /// Time of the next period boundary of the active drive [s].
    next_boundary_s: f64,
    /// Multiplicative step-size factor of the current period.
    factor: f64,
}

/// Ideal kinematic X–Y stage: each axis moves at the model velocity of its active drive; new
/// drives take effect at the next period boundary (idle axes start at once). Optional seeded
/// per-period step-size variation (relative σ) imitates model error, and an optional slip-back
/// gives the true position the stick-slip "staircase" within each period.
pub struct KinematicStage<M: VelocityModel> {
    model: M,
    /// Position at the mean velocity (the staircase's midline when slip-back is on).
    position_um: [f64; 3],
    axes: [AxisState; 2],
    time_s: f64,
    step_variation: f64,
    rng: ChaCha8Rng,
    max_frequency_hz: f64,
    slip_back_um: f64,
}

const PLANE: [Axis; 2] = [Axis::X, Axis::Y];

impl<M: VelocityModel> KinematicStage<M> {
    pub fn new(model: M, start_um: [f64; 2]) -> Self {
        KinematicStage {
            model,
            position_um: [start_um[0], start_um[1], 0.0],
            axes: [AxisState {
                active: None,
                pending: None,
                next_boundary_s: 0.0,
                factor: 1.0,
            }; 2],
            time_s: 0.0,
            step_variation: 0.0,
            rng: ChaCha8Rng::seed_from_u64(0),
            max_frequency_hz: 1000.0,
            slip_back_um: 0.0,
        }
    }

    /// Stick-slip within a period: the probe sticks and moves by |step| + `slip_back_um` along
    /// the ramp, then slips back by `slip_back_um` at the flyback, so the net step per period
    /// is still v/f while the true position shows the per-period "vibration" of the paper.
    pub fn with_slip_back(mut self, slip_back_um: f64) -> Self {
        self.slip_back_um = slip_back_um;
        self
    }

    /// Per-period uniform relative step-size variation in [−v, v], seeded.
    pub fn with_step_variation(mut self, relative: f64, seed: u64) -> Self {
        self.step_variation = relative;
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self
    }

    fn axis_index(axis: Axis) -> Result<usize, PlantError> {
        match axis {
            Axis::X => Ok(0),
            Axis::Y => Ok(1),
            Axis::Z => Err(PlantError::NoSuchAxis(Axis::Z)),
        }
    }

    fn draw_factor(&mut self) -> f64 {
        if self.step_variation > 0.0 {
            1.0 + self
                .rng
                .random_range(-self.step_variation..=self.step_variation)
        } else {
            1.0
        }
    }

    fn velocity(&self, h: usize) -> f64 {
        match self.axes[h].active {
            Some(d) => {
                self.axes[h].factor
                    * self.model.velocity_um_s(
                        PLANE[h],
                        d.direction(),
                        d.amplitude_v(),
                        d.frequency_hz(),
                    )
            }
            None => 0.0,
        }
    }
}

impl<M: VelocityModel> Stage for KinematicStage<M> {
    fn axes(&self) -> &[Axis] {
        &PLANE
    }

    fn set_drive(&mut self, axis: Axis, drive: Drive) -> Result<(), PlantError> {
        let h = Self::axis_index(axis)?;
        if self.axes[h].active.is_none() {
            self.axes[h].active = Some(drive);
            self.axes[h].pending = None;
            self.axes[h].next_boundary_s = self.time_s + drive.period_s();
            self.axes[h].factor = self.draw_factor();
        } else {
            self.axes[h].pending = Some(Some(drive));
        }
        Ok(())
    }

    fn stop(&mut self, axis: Axis) -> Result<(), PlantError> {
        let h = Self::axis_index(axis)?;
        if self.axes[h].active.is_some() {
            self.axes[h].pending = Some(None);
        }
        Ok(())
    }

    fn drive(&self, axis: Axis) -> Option<Drive> {
        let h = Self::axis_index(axis).ok()?;
        match self.axes[h].pending {
            Some(p) => p,
            None => self.axes[h].active,
        }
    }

    fn advance(&mut self, dt_s: f64) -> Result<(), PlantError> {
        crate::device::check_dt_s(dt_s)?;
        let t_end = self.time_s + dt_s;
        while self.time_s < t_end {
            // Next event: the earliest period boundary of an active axis, or the end.
            let mut t_next = t_end;
            for a in &self.axes {
                if a.active.is_some() && a.next_boundary_s < t_next {
                    t_next = a.next_boundary_s;
                }
            }
            let dt = t_next - self.time_s;
            for h in 0..2 {
                self.position_um[h] += self.velocity(h) * dt;
            }
            self.time_s = t_next;
            for h in 0..2 {
                let a = self.axes[h];
                if a.active.is_some() && a.next_boundary_s <= self.time_s {
                    let next = match a.pending {
                        Some(p) => p,
                        None => a.active,
                    };
                    self.axes[h].pending = None;
                    self.axes[h].active = next;
                    if let Some(d) = next {
                        self.axes[h].next_boundary_s = self.time_s + d.period_s();
                        self.axes[h].factor = self.draw_factor();
                    }
                }
            }
        }
        Ok(())
    }

    fn time_s(&self) -> f64 {
        self.time_s
    }

    fn true_position_um(&self) -> Option<[f64; 3]> {
        let mut p = self.position_um;
        if self.slip_back_um > 0.0 {
            for (h, a) in self.axes.iter().enumerate() {
                let (Some(d), v) = (a.active, self.velocity(h)) else {
                    continue;
                };
                if v != 0.0 {
                    // Fraction of the period elapsed: the ramp has gained slip_back·phase
                    // on top of the mean motion, lost again at the flyback.
                    let phase = 1.0 - (a.next_boundary_s - self.time_s) / d.period_s();
                    p[h] += v.signum() * self.slip_back_um * phase;
                }
            }
        }
        Some(p)
    }

    fn max_frequency_hz(&self) -> f64 {
        self.max_frequency_hz
    }
}

/// A stage whose tip drifts at a constant velocity from `p0_um`, whatever it is driven with
/// (or swings back and forth, [`DriftStage::with_swing`]); counts its clock advances (what a
/// frame's line-by-line rendering asks of the stage). Without truth
/// ([`DriftStage::without_truth`]) it stands for hardware, where the simulated SEM cannot render.
pub struct DriftStage {
    t_s: f64,
    p0_um: [f64; 2],
    v_um_s: [f64; 2],
    swing_period_s: Option<f64>,
    truth: bool,
    /// Calls to `advance` so far.
    pub advances: usize,
}

impl DriftStage {
    pub fn new(p0_um: [f64; 2], v_um_s: [f64; 2]) -> Self {
        DriftStage {
            t_s: 0.0,
            p0_um,
            v_um_s,
            swing_period_s: None,
            truth: true,
            advances: 0,
        }
    }

    /// Back and forth instead of on and on: p(t) = p0 + v·(T/2π)·sin(2πt/T), so the tip starts
    /// at `v_um_s` and stays within ±|v|·T/2π of `p0_um` however long it runs (benches).
    pub fn with_swing(mut self, period_s: f64) -> Self {
        self.swing_period_s = Some(period_s);
        self
    }

    /// A still stage that reports no true position (like hardware).
    pub fn without_truth() -> Self {
        DriftStage {
            truth: false,
            ..DriftStage::new([0.0, 0.0], [0.0, 0.0])
        }
    }

    /// The tip at time `t_s` [µm].
    pub fn at(&self, t_s: f64) -> [f64; 2] {
        // Time-like factor: t for the drift, (T/2π)·sin(2πt/T) for the swing.
        let tau_s = match self.swing_period_s {
            None => t_s,
            Some(period_s) => {
                let k = period_s / std::f64::consts::TAU;
                k * (t_s / k).sin()
            }
        };
        [
            self.p0_um[0] + self.v_um_s[0] * tau_s,
            self.p0_um[1] + self.v_um_s[1] * tau_s,
        ]
    }
}

impl Stage for DriftStage {
    fn axes(&self) -> &[Axis] {
        &Axis::PLANE
    }
    fn set_drive(&mut self, _axis: Axis, _drive: Drive) -> Result<(), PlantError> {
        Ok(())
    }
    fn stop(&mut self, _axis: Axis) -> Result<(), PlantError> {
        Ok(())
    }
    fn drive(&self, _axis: Axis) -> Option<Drive> {
        None
    }
    fn advance(&mut self, dt_s: f64) -> Result<(), PlantError> {
        self.t_s += dt_s;
        self.advances += 1;
        Ok(())
    }
    fn time_s(&self) -> f64 {
        self.t_s
    }
    fn true_position_um(&self) -> Option<[f64; 3]> {
        let p = self.at(self.t_s);
        self.truth.then_some([p[0], p[1], 0.0])
    }
    fn max_frequency_hz(&self) -> f64 {
        1000.0
    }
}

/// The sweeps' test stage: a [`KinematicStage`] on [`AnalyticVelocityModel::sweep_like`] at the
/// origin, as a device (positioner + truth handle through [`SimStage::truth`]).
pub fn sweep_stage() -> SimStage {
    SimStage::new(Box::new(KinematicStage::new(
        AnalyticVelocityModel::sweep_like(),
        [0.0, 0.0],
    )))
}

/// A test stage as a device and its truth handle.
pub fn sim_device<S: Stage + Send + 'static>(stage: S) -> (SimStage, TruthHandle) {
    let sim = SimStage::new(Box::new(stage));
    let truth = sim.truth();
    (sim, truth)
}

/// What [`FaultyStage`] does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StageFault {
    /// From clock time `after_s` on, every call except `stop` fails with
    /// [`DeviceError::Disconnected`] (an emulator killed mid-trial).
    DisconnectAfter { after_s: f64 },
    /// Every `set_drive` blocks for `delay` of wall time before it succeeds (a slow or
    /// congested link: the call returns, late).
    SlowDrive { delay: std::time::Duration },
}

/// A faulty device: wraps a [`SimStage`] and injects a [`StageFault`]. Every stop command sent
/// is recorded (also after a failure: a driver still tries).
pub struct FaultyStage {
    pub inner: SimStage,
    pub fault: StageFault,
    /// Axes a stop was sent to, in order.
    pub stops: Arc<Mutex<Vec<Axis>>>,
}

impl FaultyStage {
    pub fn new(inner: SimStage, fault: StageFault) -> FaultyStage {
        FaultyStage {
            inner,
            fault,
            stops: Arc::new(Mutex::new(Vec::new())),
        }
    }

    /// Stops sent to `axis` so far.
    pub fn stop_count(&self, axis: Axis) -> usize {
        self.stops
            .lock()
            .expect("stops")
            .iter()
            .filter(|&&a| a == axis)
            .count()
    }

    fn check(&self) -> Result<(), DeviceError> {
        match self.fault {
            StageFault::DisconnectAfter { after_s } if self.inner.now_s() >= after_s => {
                Err(DeviceError::Disconnected {
                    device: "failing test stage".into(),
                    reason: "connection reset".into(),
                })
            }
            _ => Ok(()),
        }
    }
}

impl Actuator for FaultyStage {
    fn axes(&self) -> &[Axis] {
        self.inner.axes()
    }
    fn set_drive(&mut self, axis: Axis, drive: Drive) -> Result<(), DeviceError> {
        self.check()?;
        if let StageFault::SlowDrive { delay } = self.fault {
            std::thread::sleep(delay);
        }
        self.inner.set_drive(axis, drive)
    }
    fn stop(&mut self, axis: Axis) -> Result<(), DeviceError> {
        self.stops.lock().expect("stops").push(axis);
        self.inner.stop(axis)
    }
    fn status(&self, axis: Axis) -> Result<AxisStatus, DeviceError> {
        self.check()?;
        self.inner.status(axis)
    }
    fn max_frequency_hz(&self) -> f64 {
        self.inner.max_frequency_hz()
    }
}

impl Clock for FaultyStage {
    fn now_s(&self) -> f64 {
        self.inner.now_s()
    }
    fn advance(&mut self, dt_s: f64) -> Result<(), DeviceError> {
        self.check()?;
        self.inner.advance(dt_s)
    }
    fn kind(&self) -> ClockKind {
        self.inner.kind()
    }
}

/// What [`FaultySensor`] does from `after_s` on.
#[derive(Debug, Clone)]
pub enum SensorFault {
    /// Every reading is lost (frames without a valid localization).
    LoseFrames,
    /// No readings at all (frames stop arriving).
    Silence,
    /// Sets this flag (Ctrl-C or a stop request at a known time).
    Raise(Arc<AtomicBool>),
    /// Every measurement is shifted by this offset [µm] (a calibration error).
    Offset([f64; 2]),
}

/// Wraps a sensor and injects a fault from clock time `after_s` on.
pub struct FaultySensor<S> {
    pub inner: S,
    pub after_s: f64,
    pub fault: SensorFault,
}

impl<S: PositionSensor> PositionSensor for FaultySensor<S> {
    fn next_event_s(&self) -> f64 {
        self.inner.next_event_s()
    }
    fn poll(&mut self, now_s: f64) -> Result<Option<SensorReading>, SensorError> {
        let r = self.inner.poll(now_s)?;
        if now_s < self.after_s {
            return Ok(r);
        }
        Ok(match &self.fault {
            SensorFault::LoseFrames => r.map(|r| SensorReading::Lost {
                timestamp_s: match r {
                    SensorReading::Measured { timestamp_s, .. } => timestamp_s,
                    SensorReading::Lost { timestamp_s } => timestamp_s,
                },
            }),
            SensorFault::Silence => None,
            SensorFault::Raise(flag) => {
                flag.store(true, Ordering::SeqCst);
                r
            }
            SensorFault::Offset(bias_um) => r.map(|r| match r {
                SensorReading::Measured {
                    position_um,
                    timestamp_s,
                } => SensorReading::Measured {
                    position_um: [position_um[0] + bias_um[0], position_um[1] + bias_um[1]],
                    timestamp_s,
                },
                lost => lost,
            }),
        })
    }
}

/// The configuration of every property test in the crate's unit tests: `cases` cases drawn from
/// a fixed seed (the same draws on every run and machine), no persistence file.
#[cfg(test)]
pub(crate) fn proptest_config(cases: u32) -> proptest::test_runner::Config {
    proptest::test_runner::Config {
        cases,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x6e_616e_6f6d_7063),
        failure_persistence: None,
        ..proptest::test_runner::Config::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn analytic_model_matches_paper_maxima_and_derivatives() {
        let m = AnalyticVelocityModel::paper_like();
        let f = m.velocity_um_s(Axis::Y, Direction::Forward, 90.0, 20.0);
        let b = m.velocity_um_s(Axis::Y, Direction::Backward, 90.0, 20.0);
        assert!((f - 17.23).abs() < 1e-9 && (b + 22.96).abs() < 1e-9);
        assert_eq!(m.velocity_um_s(Axis::X, Direction::Forward, 9.0, 20.0), 0.0);
        let s = m.sample(Axis::X, Direction::Backward, 50.0, 10.0);
        let h = 1e-6;
        let da =
            (m.velocity_um_s(Axis::X, Direction::Backward, 50.0 + h, 10.0) - s.velocity_um_s) / h;
        assert!((da - s.d_da_um_s_per_v).abs() < 1e-5);
    }

    #[test]
    fn kinematic_stage_switches_at_period_boundaries() {
        let m = AnalyticVelocityModel::paper_like();
        let mut st = KinematicStage::new(m.clone(), [0.0, 0.0]);
        let d1 = Drive::new(50.0, 10.0, Direction::Forward, 1000.0).unwrap();
        st.set_drive(Axis::X, d1).unwrap();
        st.advance(0.25).unwrap();
        let v1 = m.velocity_um_s(Axis::X, Direction::Forward, 50.0, 10.0);
        assert!((st.true_position_um().unwrap()[0] - 0.25 * v1).abs() < 1e-12);
        // New drive requested at 0.25 s takes effect at the boundary 0.3 s.
        let d2 = Drive::new(50.0, 10.0, Direction::Backward, 1000.0).unwrap();
        st.set_drive(Axis::X, d2).unwrap();
        st.advance(0.25).unwrap();
        let v2 = m.velocity_um_s(Axis::X, Direction::Backward, 50.0, 10.0);
        let expect = 0.3 * v1 + 0.2 * v2;
        assert!((st.true_position_um().unwrap()[0] - expect).abs() < 1e-9);
        st.stop(Axis::X).unwrap();
        st.advance(1.0).unwrap();
        let expect = 0.3 * v1 + 0.3 * v2;
        assert!((st.true_position_um().unwrap()[0] - expect).abs() < 1e-9);
        assert!(st.set_drive(Axis::Z, d1).is_err());
    }

    #[test]
    fn slip_back_makes_a_staircase_with_the_mean_step_per_period() {
        let m = AnalyticVelocityModel::paper_like();
        let mut st = KinematicStage::new(m.clone(), [0.0, 0.0]).with_slip_back(0.3);
        let d = Drive::new(50.0, 10.0, Direction::Backward, 1000.0).unwrap();
        st.set_drive(Axis::X, d).unwrap();
        let step = m.velocity_um_s(Axis::X, Direction::Backward, 50.0, 10.0) / 10.0;
        // Half-way through the first period: half the step plus half the slip-back ahead.
        st.advance(0.05).unwrap();
        let x = st.true_position_um().unwrap()[0];
        assert!((x - (0.5 * step - 0.5 * 0.3)).abs() < 1e-12, "{x}");
        // After three flybacks: three whole steps, plus a fifth of the fourth period's ramp.
        st.advance(0.27).unwrap();
        let x = st.true_position_um().unwrap()[0];
        assert!((x - (3.2 * step - 0.2 * 0.3)).abs() < 1e-9, "{x}");
    }

    #[test]
    fn drift_stage_moves_without_drives_and_hides_truth_on_request() {
        let mut st = DriftStage::new([1.0, 2.0], [3.0, -4.0]);
        st.advance(0.5).unwrap();
        st.advance(0.5).unwrap();
        assert_eq!(st.advances, 2);
        assert_eq!(st.true_position_um(), Some([4.0, -2.0, 0.0]));
        assert_eq!(DriftStage::without_truth().true_position_um(), None);
    }
}
