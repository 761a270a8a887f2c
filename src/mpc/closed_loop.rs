//! Generic closed-loop core: a [`Positioner`], a [`PositionSensor`] and the [`Controller`], run
//! until the path end, a timeout, a collision or a stall, with per-step records (table `steps`),
//! a finely sampled true trajectory (table `trace`) and a trial summary (table `trials`).
//! The loop decides to stop from controller information only (projection and estimate at the
//! end); the outcome is judged on the true tip: `completed` only within `end_radius_um` of the
//! end point after a traversal in order ([`TrialOutcome`]).
//!
//! The controller only receives sensor readings; the true position (an optional [`Truth`]
//! handle, simulation only) is read here for evaluation (tracking error against the path as a
//! set, clearance ρ sampled every `eval_dt_s`), never fed back: the controller gets no truth in
//! its API, and the positioner has none. The trial module of the engine wires a simulated stage
//! or a hardware driver and the SEM + localizer through the same traits.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::Instant;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::controller::{ControlStep, Controller, SensorReading, StepStatus};
use super::MpcError;
use crate::axis::{Axis, Direction};
use crate::device::{ClockKind, Positioner, Truth, TruthHandle};
use crate::geometry::path::{norm, sub, Vec2};
use crate::plant::Drive;

/// Small time tolerance [s] for event alignment.
const TIME_EPS_S: f64 = 1e-9;
/// Tolerance when checking applied inputs against (15) [V or Hz].
const LIMIT_TOL: f64 = 1e-6;
/// Longest wait between two watchdog checks on a wall clock [s] (stop within one period of
/// this, far below the 100 ms target).
const WALL_POLL_S: f64 = 0.01;

/// Errors of a position sensor: its frame source or device failed (a lost localization is a
/// [`SensorReading::Lost`], not an error).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SensorError {
    #[error("frame source: {0}")]
    Source(String),
    #[error(transparent)]
    Device(#[from] crate::device::DeviceError),
}

/// A source of timestamped tip positions (an SEM + localizer, or an ideal sensor).
pub trait PositionSensor {
    /// The next clock time [s] at which the sensor needs to look (to capture a frame, a scan
    /// line, or to publish a result). The loop advances the clock exactly there.
    fn next_event_s(&self) -> f64;
    /// Looks at the world at clock time `now_s`; returns a reading if one became available.
    fn poll(&mut self, now_s: f64) -> Result<Option<SensorReading>, SensorError>;
}

/// Ideal position sensor (simulation only: it reads the truth handle): samples the true position
/// every `interval_s` at mid-frame
/// ((j + ½)·interval), publishes it `latency_s` later with Gaussian noise (σ = `noise_um` per
/// axis) and an optional loss probability; every draw from a seeded ChaCha8 generator.
pub struct IdealSensor {
    truth: TruthHandle,
    interval_s: f64,
    latency_s: f64,
    noise: Normal<f64>,
    loss_probability: f64,
    rng: ChaCha8Rng,
    next_capture_s: f64,
    pending: VecDeque<(f64, SensorReading)>,
}

impl IdealSensor {
    /// `interval_s` > 0 (SEM scan mode 1: 1.3 s), `noise_um` ≥ 0; latency defaults to half an
    /// interval (a mid-frame position available at the end of the frame).
    pub fn new(
        truth: TruthHandle,
        interval_s: f64,
        noise_um: f64,
        seed: u64,
    ) -> Result<IdealSensor, MpcError> {
        if !interval_s.is_finite() || interval_s <= 0.0 {
            return Err(MpcError::OutOfRange {
                field: "interval_s",
                value: interval_s,
                allowed: "greater than 0 s".into(),
            });
        }
        if !noise_um.is_finite() || noise_um < 0.0 {
            return Err(MpcError::OutOfRange {
                field: "noise_um",
                value: noise_um,
                allowed: "≥ 0 µm".into(),
            });
        }
        Ok(IdealSensor {
            truth,
            interval_s,
            latency_s: 0.5 * interval_s,
            noise: Normal::new(0.0, noise_um).expect("σ validated"),
            loss_probability: 0.0,
            rng: ChaCha8Rng::seed_from_u64(seed),
            next_capture_s: 0.5 * interval_s,
            pending: VecDeque::with_capacity(4),
        })
    }

    /// Delay between the instant a position refers to and its publication [s] (≥ 0).
    pub fn with_latency(mut self, latency_s: f64) -> Result<IdealSensor, MpcError> {
        if !latency_s.is_finite() || latency_s < 0.0 {
            return Err(MpcError::OutOfRange {
                field: "latency_s",
                value: latency_s,
                allowed: "≥ 0 s".into(),
            });
        }
        self.latency_s = latency_s;
        Ok(self)
    }

    /// Probability in [0, 1) that a frame yields no position.
    pub fn with_loss_probability(mut self, p: f64) -> Result<IdealSensor, MpcError> {
        if !(0.0..1.0).contains(&p) {
            return Err(MpcError::OutOfRange {
                field: "loss_probability",
                value: p,
                allowed: "0 to below 1".into(),
            });
        }
        self.loss_probability = p;
        Ok(self)
    }
}

impl PositionSensor for IdealSensor {
    fn next_event_s(&self) -> f64 {
        let publish = self.pending.front().map_or(f64::INFINITY, |p| p.0);
        self.next_capture_s.min(publish)
    }

    fn poll(&mut self, t: f64) -> Result<Option<SensorReading>, SensorError> {
        while t >= self.next_capture_s - TIME_EPS_S {
            let tc = self.next_capture_s;
            let lost =
                self.loss_probability > 0.0 && self.rng.random::<f64>() < self.loss_probability;
            let (nx, ny) = (
                self.noise.sample(&mut self.rng),
                self.noise.sample(&mut self.rng),
            );
            let p = self.truth.true_position_um();
            let reading = match p[0].is_finite() {
                true if !lost => SensorReading::Measured {
                    position_um: [p[0] + nx, p[1] + ny],
                    timestamp_s: tc,
                },
                _ => SensorReading::Lost { timestamp_s: tc },
            };
            self.pending.push_back((tc + self.latency_s, reading));
            self.next_capture_s += self.interval_s;
        }
        let mut out = None;
        while self.pending.front().is_some_and(|p| p.0 <= t + TIME_EPS_S) {
            out = self.pending.pop_front().map(|p| p.1);
        }
        Ok(out)
    }
}

/// How a trial ended (docs/scripting.md, "Outcomes"). Exactly one applies; the summary's
/// `reason` says why for every outcome but `Completed`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TrialOutcome {
    /// The goal was reached: the loop stopped at the path end (controller projection within
    /// `end_tolerance_um` of L and its estimate within `end_radius_um` of the end point), the
    /// TRUE tip (the estimate where there is no truth) is within `end_radius_um` of the end
    /// point, and the path was traversed in order (the true tip's continued projection reached
    /// L − `end_radius_um` and every checkpoint of the path was visited).
    Completed,
    /// `max_duration_s` elapsed first.
    Timeout,
    /// True ρ < r_c for some obstacle (checked at every trace sample and control instant).
    Collision,
    /// The trial ended short of the goal: no progress of the controller's projection by
    /// `stall_min_progress_um` over `stall_window_s` (e.g. repeated safe stops, an infeasible
    /// QP), or the loop stopped at the path end while the true tip was outside `end_radius_um`
    /// of the end point or had not traversed the path in order.
    Stalled,
    /// Stopped by the watchdog (lost frames, stale frames, device error, deadline overrun) or by
    /// Ctrl-C / a stop request; the reason is in the summary.
    Aborted,
}

impl TrialOutcome {
    pub fn as_str(self) -> &'static str {
        match self {
            TrialOutcome::Completed => "completed",
            TrialOutcome::Timeout => "timeout",
            TrialOutcome::Collision => "collision",
            TrialOutcome::Stalled => "stalled",
            TrialOutcome::Aborted => "aborted",
        }
    }
}

/// The safety watchdog of a closed loop: any trigger sends a stop to every axis within one
/// control period and ends the trial `aborted` with the reason. `None` disables a check. (A
/// stop request comes through [`crate::live::LiveHooks`], and so does the run's interrupt flag,
/// which ends the trial as interrupted, axes stopped, rather than aborted.)
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Watchdog {
    /// Abort after this many consecutive frames without a valid localization.
    pub max_lost_frames: Option<u32>,
    /// Abort when the newest frame is older than this [s].
    pub max_frame_age_s: Option<f64>,
    /// On a wall clock: abort when a control step is applied later than this after its
    /// instant (lateness + compute time) [s].
    pub deadline_s: Option<f64>,
}

/// Watchdog state during one trial.
struct Guard<'a> {
    wd: &'a Watchdog,
    live: &'a crate::live::LiveHooks,
    lost_in_row: u32,
    newest_frame_s: f64,
}

impl Guard<'_> {
    /// Lets `dt_s` pass on the run's clock (paced, on a simulation shown live), polls the
    /// sensor at the new time and gives a new reading to the guard and the controller. Returns
    /// whether it was a measurement; a device or sensor fault is the [`Break`] that ends the loop.
    fn advance(
        &mut self,
        stage: &mut dyn Positioner,
        sensor: &mut dyn PositionSensor,
        pacer: &crate::live::Pacer,
        controller: &mut Controller,
        dt_s: f64,
    ) -> Result<bool, Break> {
        let polled = stage.advance(dt_s).map_err(MpcError::from).and_then(|()| {
            pacer.wait(stage.now_s(), self.live);
            sensor.poll(stage.now_s()).map_err(MpcError::from)
        });
        match polled {
            Ok(Some(r)) => {
                self.observe(&r);
                let measured = matches!(r, SensorReading::Measured { .. });
                controller.observe(r);
                Ok(measured)
            }
            Ok(None) => Ok(false),
            Err(e) => Err(classify(e)),
        }
    }

    fn observe(&mut self, r: &SensorReading) {
        match *r {
            SensorReading::Measured { timestamp_s, .. } => {
                self.lost_in_row = 0;
                self.newest_frame_s = self.newest_frame_s.max(timestamp_s);
            }
            SensorReading::Lost { timestamp_s } => {
                self.lost_in_row += 1;
                self.newest_frame_s = self.newest_frame_s.max(timestamp_s);
            }
        }
    }

    /// The interrupt flag (Ctrl-C, SIGTERM): stop every axis, then end the trial with
    /// `Interrupted` (the run ends `interrupted`; the trial is not committed).
    fn interrupt(&self, stage: &mut dyn Positioner) -> Result<(), MpcError> {
        if let Err(i) = self.live.check_interrupt() {
            if let Err(e) = stage.stop_all() {
                tracing::warn!("stopping the stage on an interrupt: {e}");
            }
            return Err(MpcError::Interrupted(i));
        }
        Ok(())
    }

    /// A stop request (checked before the first frame too, when frame checks do not apply).
    fn wd_only_check(&self) -> Option<String> {
        self.live
            .stop_requested()
            .then(|| "stop requested".to_string())
    }

    /// The reason to abort now, if any.
    fn check(&self, now_s: f64) -> Option<String> {
        if let Some(r) = self.wd_only_check() {
            return Some(r);
        }
        if let Some(max) = self.wd.max_lost_frames {
            if self.lost_in_row >= max {
                return Some(format!(
                    "lost frames: {} frames in a row without a valid localization \
                     (max_lost_frames = {max})",
                    self.lost_in_row
                ));
            }
        }
        if let Some(max) = self.wd.max_frame_age_s {
            let age = now_s - self.newest_frame_s;
            if age > max {
                return Some(format!(
                    "lost frames: the newest frame is {age:.3} s old (max_frame_age_s = {max} s)"
                ));
            }
        }
        None
    }
}

/// Sends a stop to every axis; returns the time from `trigger` to the stop commands being sent
/// [s].
fn safe_stop(stage: &mut dyn Positioner, trigger: Instant) -> f64 {
    if let Err(e) = stage.stop_all() {
        tracing::warn!("safe stop: {e}");
    }
    trigger.elapsed().as_secs_f64()
}

/// Parameters of one closed-loop run.
#[derive(Debug, Clone, PartialEq)]
pub struct ClosedLoopConfig {
    /// Trial number written in every row.
    pub trial: u64,
    /// Seed of the trial (recorded in the summary; the caller seeds sensor and stage with it).
    pub seed: u64,
    /// Evaluation sampling of the true trajectory [s].
    pub eval_dt_s: f64,
    /// Timeout [s]; None: 3·L/V_d + 60 s.
    pub max_duration_s: Option<f64>,
    /// The loop stops at the path end when the controller's projection reaches L − this [µm]
    /// and its estimate is within `end_radius_um` of the end point.
    pub end_tolerance_um: f64,
    /// Radius round the path's end point [µm]: the estimate must be inside it for the loop to
    /// stop at the end, the true tip for the trial to count as completed.
    pub end_radius_um: f64,
    /// Stalled when the projection advanced less than `stall_min_progress_um` over
    /// `stall_window_s`.
    pub stall_window_s: f64,
    pub stall_min_progress_um: f64,
    /// Give up if no measurement arrives within this time at the start [s].
    pub first_measurement_timeout_s: f64,
    /// Control steps whose QP is written as Clarabel JSON into `export_dir`.
    pub export_qp_steps: Vec<u64>,
    pub export_dir: Option<PathBuf>,
    /// Live sink, stop request, pacing (`crate::live`).
    pub live: crate::live::LiveHooks,
    /// Safety watchdog (all checks off by default).
    pub watchdog: Watchdog,
}

impl Default for ClosedLoopConfig {
    fn default() -> Self {
        ClosedLoopConfig {
            trial: 0,
            seed: 0,
            eval_dt_s: 0.1,
            max_duration_s: None,
            end_tolerance_um: 2.0,
            end_radius_um: 5.0,
            stall_window_s: 60.0,
            stall_min_progress_um: 2.0,
            first_measurement_timeout_s: 10.0,
            export_qp_steps: Vec::new(),
            export_dir: None,
            live: Default::default(),
            watchdog: Watchdog::default(),
        }
    }
}

/// One row of table `steps` (one control instant). Column names are the field names; NaN marks
/// a value that does not exist (no true position on hardware, no obstacle).
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    pub trial: u64,
    pub k: u64,
    pub t_s: f64,
    /// Controller's estimate [µm].
    pub x_um: f64,
    pub y_um: f64,
    /// True tip (evaluation only) [µm].
    pub x_true_um: f64,
    pub y_true_um: f64,
    /// Controller's projection P_s and its arclength [µm].
    pub xs_um: f64,
    pub ys_um: f64,
    pub s_um: f64,
    /// Distance from the TRUE tip to the path (global, independent of the controller) [µm].
    pub err_um: f64,
    /// Map velocity at the applied inputs [µm/s].
    pub vx_um_s: f64,
    pub vy_um_s: f64,
    pub speed_um_s: f64,
    pub amplitude_x_v: f64,
    pub frequency_x_hz: f64,
    pub amplitude_y_v: f64,
    pub frequency_y_hz: f64,
    pub dir_x: Direction,
    pub dir_y: Direction,
    pub th_s: f64,
    /// Upper-layer case 1–3.
    pub case: u8,
    /// Controller's ρ to the governing (case 2–3) or nearest obstacle [µm].
    pub rho_um: f64,
    /// True ρ to the nearest obstacle [µm].
    pub rho_true_um: f64,
    pub qp_status: StepStatus,
    /// Failure reason (empty when solved).
    pub qp_detail: String,
    pub qp_iters: u32,
    pub solve_us: f64,
    pub step_us: f64,
    pub measurement_age_s: f64,
    /// Both axes stopped (safe stop or path end).
    pub stopped: bool,
    /// Axis x / y not driven at this step: stopped as above, or switched off by the upper layer
    /// (direction "0", `MpcConfig::axis_switch_off`). Its amplitude is then the stop amplitude
    /// (below the dead zone) and its velocity 0.
    pub stopped_x: bool,
    pub stopped_y: bool,
    /// Online map-gain factors (dimensionless, 1 = map as fitted).
    pub map_gain_x: f64,
    pub map_gain_y: f64,
    /// Wall time of the controller step and of sending its commands on a wall clock [s] (0 on a
    /// simulated clock, which stands still while the controller computes: see `step_us`).
    pub compute_s: f64,
    /// Age of the newest frame at this control instant [s] (measured on the run's clock).
    pub frame_age_s: f64,
    /// How late the control instant was on a wall clock (0 on a simulated clock) [s].
    pub late_s: f64,
    /// Wall clock only: lateness + compute time exceeded the deadline.
    pub deadline_miss: bool,
}

/// One row of table `trace`: the true trajectory every `eval_dt_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TracePoint {
    pub trial: u64,
    pub t_s: f64,
    pub x_true_um: f64,
    pub y_true_um: f64,
    pub err_um: f64,
    pub rho_true_um: f64,
}

/// One row of table `trials`.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialSummary {
    pub trial: u64,
    pub seed: u64,
    /// Path kind (`line`, `sinusoid`, `eight`, `polyline`, `smooth`).
    pub path: String,
    pub outcome: TrialOutcome,
    /// Mean / max distance of the true tip to the path over the trace samples [µm].
    pub mean_error_um: f64,
    pub max_error_um: f64,
    /// True path length between control instants / duration [µm/s] (the paper's ‖v‖).
    pub mean_speed_um_s: f64,
    /// Time mean of the controller's ‖v‖ (map at the applied inputs) [µm/s].
    pub mean_model_speed_um_s: f64,
    /// Arclength progress / duration [µm/s].
    pub progress_speed_um_s: f64,
    /// Distance of the true tip (the estimate where there is no truth) to the path's end point
    /// when the trial ended [µm].
    pub end_distance_um: f64,
    /// Why the trial ended, for every outcome but `completed` (empty then).
    pub reason: String,
    /// Smallest true ρ over trace samples and control instants [µm] (NaN: no obstacle).
    pub min_rho_um: f64,
    pub duration_s: f64,
    pub steps: u64,
    /// Steps whose applied (non-stop) input left (15) or whose increment exceeded (13).
    pub constraint_violations: u64,
    /// Trace samples with true ρ < r_s.
    pub clearance_violations: u64,
    pub safe_stops: u64,
    /// Steps that needed the shifted plan, the slack retry or a re-plan with other directions.
    pub qp_fallbacks: u64,
    pub mean_solve_us: f64,
    pub max_solve_us: f64,
    /// Time from the abort trigger to the stop commands to every axis [s] (NaN: not aborted).
    pub stop_latency_s: f64,
    /// Control steps that missed their deadline (wall clock only).
    pub deadline_misses: u64,
}

/// Everything a closed-loop run produced.
#[derive(Debug, Clone)]
pub struct TrialRun {
    pub steps: Vec<StepRecord>,
    pub trace: Vec<TracePoint>,
    pub summary: TrialSummary,
}

/// Window of the true tip's continued projection behind / ahead of the previous one [µm]
/// (evaluated every `eval_dt_s` and at control instants, ≤ 1 µm of travel apart).
const PROGRESS_BACK_UM: f64 = 10.0;
const PROGRESS_FORWARD_UM: f64 = 30.0;
/// First projection of the true tip: searched this far from s = 0 [µm].
const PROGRESS_INITIAL_UM: f64 = 100.0;
/// Checkpoints along the path every this arclength [µm]: each must be visited by the tip.
const CHECKPOINT_STEP_UM: f64 = 5.0;
/// A checkpoint is visited when the tip comes within this distance [µm] of it, widened near an
/// obstacle by how far the point lies inside r_h1 + `CHECKPOINT_OBSTACLE_MARGIN_UM` (the
/// detour round it runs outside r_s and rejoins the path after l_border).
const CHECKPOINT_RADIUS_UM: f64 = 10.0;
const CHECKPOINT_OBSTACLE_MARGIN_UM: f64 = 20.0;

struct Evaluator {
    path: std::sync::Arc<crate::geometry::Path>,
    obstacles: Vec<crate::geometry::Obstacle>,
    err_sum: f64,
    err_n: u64,
    err_max: f64,
    min_rho: f64,
    clearance_violations: u64,
    /// (obstacle index, true ρ) of the first collision.
    collision: Option<(usize, f64)>,
    /// Continued (windowed) projection of the true tip: it can only advance along the path
    /// in order, so reaching L means the path was traversed.
    s_true_um: Option<f64>,
    /// Checkpoints (point, visit radius, visited) every `CHECKPOINT_STEP_UM` of arclength.
    checkpoints: Vec<(Vec2, f64, bool)>,
}

impl Evaluator {
    /// Evaluates a true position: (err, nearest ρ, point). Accumulates statistics when
    /// `sample` (trace samples); control instants only update min ρ and collision.
    fn eval(&mut self, truth: Option<&dyn Truth>, sample: bool) -> (f64, f64, Vec2) {
        let Some(p) = truth.map(|t| t.true_position_um()) else {
            return (f64::NAN, f64::NAN, [f64::NAN; 2]);
        };
        let q = [p[0], p[1]];
        let err = self.path.distance_um(q);
        self.track(q);
        if sample {
            self.err_sum += err;
            self.err_n += 1;
            self.err_max = self.err_max.max(err);
        }
        let mut rho = f64::NAN;
        for (i, o) in self.obstacles.iter().enumerate() {
            let r = norm(sub(q, o.center_um()));
            if rho.is_nan() || r < rho {
                rho = r;
            }
            if sample && r < o.r_s_um() {
                self.clearance_violations += 1;
            }
            if r < o.r_c_um() && self.collision.is_none() {
                self.collision = Some((i, r));
            }
        }
        if !rho.is_nan() && (self.min_rho.is_nan() || rho < self.min_rho) {
            self.min_rho = rho;
        }
        (err, rho, q)
    }

    fn new(
        path: std::sync::Arc<crate::geometry::Path>,
        obstacles: Vec<crate::geometry::Obstacle>,
    ) -> Evaluator {
        let l = path.length_um();
        let n = (l / CHECKPOINT_STEP_UM).ceil().max(1.0) as usize;
        let checkpoints = (0..=n)
            .map(|i| {
                let p = path.point_at(l * i as f64 / n as f64);
                let widen = obstacles
                    .iter()
                    .map(|o| {
                        (o.r_h1_um() + CHECKPOINT_OBSTACLE_MARGIN_UM - norm(sub(p, o.center_um())))
                            .max(0.0)
                    })
                    .fold(0.0, f64::max);
                (p, CHECKPOINT_RADIUS_UM + widen, false)
            })
            .collect();
        Evaluator {
            path,
            obstacles,
            err_sum: 0.0,
            err_n: 0,
            err_max: 0.0,
            min_rho: f64::NAN,
            clearance_violations: 0,
            collision: None,
            s_true_um: None,
            checkpoints,
        }
    }

    /// Arclength of the first checkpoint not visited, with the count missed.
    fn missed(&self) -> Option<(f64, usize)> {
        let n = self.checkpoints.len();
        let first = self.checkpoints.iter().position(|c| !c.2)?;
        let missed = self.checkpoints.iter().filter(|c| !c.2).count();
        let l = self.path.length_um();
        Some((l * first as f64 / (n - 1).max(1) as f64, missed))
    }

    /// Advances the continued projection of the tip at `q` and marks checkpoints visited.
    fn track(&mut self, q: Vec2) {
        for c in self.checkpoints.iter_mut().filter(|c| !c.2) {
            c.2 = norm(sub(q, c.0)) <= c.1;
        }
        let l = self.path.length_um();
        let pr = match self.s_true_um {
            Some(s) => self
                .path
                .project_near(q, s, PROGRESS_BACK_UM, PROGRESS_FORWARD_UM),
            None => self
                .path
                .project_near(q, 0.0, 0.0, PROGRESS_INITIAL_UM.min(l)),
        };
        self.s_true_um = Some(pr.s_um);
    }
}

/// Outcome and reason of a trial that reached the loop's end criterion at the path end:
/// completed only if the tip (true, else the estimate) is within `end_radius_um` of the end
/// point, its continued projection reached L − `end_radius_um` and no checkpoint was missed (the
/// true tip's, else — hardware — the estimate's at every control step).
fn end_outcome(
    cfg: &ClosedLoopConfig,
    l_um: f64,
    end_distance_um: f64,
    s_true_um: f64,
    missed: Option<(f64, usize)>,
) -> (TrialOutcome, String) {
    if end_distance_um.is_nan() || end_distance_um > cfg.end_radius_um {
        (
            TrialOutcome::Stalled,
            format!(
                "stopped at the path end but the tip is {} µm from the end point (allowed {} µm)",
                fmt_um(end_distance_um),
                cfg.end_radius_um
            ),
        )
    } else if s_true_um.is_nan() || s_true_um < l_um - cfg.end_radius_um {
        (
            TrialOutcome::Stalled,
            format!(
                "path not traversed in order: the tip's continued projection reached s = {} of \
                 {} µm",
                fmt_um(s_true_um),
                fmt_um(l_um)
            ),
        )
    } else if let Some((s_um, n)) = missed {
        (
            TrialOutcome::Stalled,
            format!(
                "path not traversed: the tip never came near the path at s = {} µm ({n} of the \
                 checkpoints every {CHECKPOINT_STEP_UM} µm missed)",
                fmt_um(s_um)
            ),
        )
    } else {
        (TrialOutcome::Completed, String::new())
    }
}

/// A length for a reason text: two decimals.
fn fmt_um(v: f64) -> String {
    format!("{v:.2}")
}

/// Sends the step's commands; returns, per axis, the measured instant the stage received its
/// command on the stage's clock: the middle of the call (send and acknowledgement), i.e. half
/// the measured round trip after sending. (In simulated time: the control instant.)
fn apply(stage: &mut dyn Positioner, step: &ControlStep) -> Result<[f64; 2], MpcError> {
    let mut received_s = [0.0; 2];
    for (h, axis) in [Axis::X, Axis::Y].into_iter().enumerate() {
        let c = step.command[h];
        let sent_s = stage.now_s();
        if c.stopped {
            stage.stop(axis)?;
        } else {
            let d = Drive::new(
                c.amplitude_v,
                c.frequency_hz,
                c.direction,
                stage.max_frequency_hz(),
            )?;
            stage.set_drive(axis, d)?;
        }
        received_s[h] = 0.5 * (sent_s + stage.now_s());
    }
    Ok(received_s)
}

/// Runs one closed-loop trial from the stage's current state (its clock and position). The
/// stage stays idle until the sensor delivers the first measurement. `truth` (simulation only)
/// is used for evaluation; without it the true-position columns are NaN.
///
/// On a wall clock (hardware, or a simulation paced to real time) the loop runs in real time,
/// checks the watchdog at least every 10 ms and records lateness and deadline misses. Every exit
/// path sends a stop to every axis; a watchdog trigger or a device/frame-source error ends the
/// trial `aborted` (the tables so far are returned).
pub fn run_closed_loop(
    stage: &mut dyn Positioner,
    truth: Option<&dyn Truth>,
    sensor: &mut dyn PositionSensor,
    controller: &mut Controller,
    cfg: &ClosedLoopConfig,
) -> Result<TrialRun, MpcError> {
    if !(cfg.eval_dt_s.is_finite() && cfg.eval_dt_s > 0.0) {
        return Err(MpcError::OutOfRange {
            field: "eval_dt_s",
            value: cfg.eval_dt_s,
            allowed: "greater than 0 s".into(),
        });
    }
    let result = closed_loop(stage, truth, sensor, controller, cfg);
    // Every exit path leaves the axes stopped (aborted runs were stopped already).
    if !matches!(&result, Ok(r) if r.summary.outcome == TrialOutcome::Aborted) {
        if let Err(e) = stage.stop_all() {
            tracing::warn!("stopping the stage after the trial: {e}");
        }
    }
    result
}

/// What ended a step of the loop early.
enum Break {
    /// Abort with this reason, triggered at this instant.
    Abort(String, Instant),
    /// A programming or configuration error (not a device fault).
    Error(MpcError),
}

fn classify(e: MpcError) -> Break {
    match e {
        MpcError::Device(d) => Break::Abort(format!("device error: {d}"), Instant::now()),
        MpcError::Sensor(s) => Break::Abort(s.to_string(), Instant::now()),
        e => Break::Error(e),
    }
}

fn closed_loop(
    stage: &mut dyn Positioner,
    truth: Option<&dyn Truth>,
    sensor: &mut dyn PositionSensor,
    controller: &mut Controller,
    cfg: &ClosedLoopConfig,
) -> Result<TrialRun, MpcError> {
    let path = controller.path().clone();
    let l = path.length_um();
    let vd = controller.config().desired_speed_um_s;
    let limits = controller.config().limits;
    let wall = stage.kind() == ClockKind::Wall;
    // Longest single wait between watchdog checks [s].
    let max_chunk_s = if wall { WALL_POLL_S } else { f64::INFINITY };
    let mut guard = Guard {
        wd: &cfg.watchdog,
        live: &cfg.live,
        lost_in_row: 0,
        newest_frame_s: f64::NEG_INFINITY,
    };
    let mut steps: Vec<StepRecord> = Vec::new();
    let mut trace: Vec<TracePoint> = Vec::new();
    let t0 = stage.now_s();
    let pacer = cfg.live.pacer(t0);
    // Wait (stage idle) for the first measurement.
    let deadline = t0 + cfg.first_measurement_timeout_s;
    let mut got = false;
    let mut abort: Option<(String, Instant)> = None;
    while stage.now_s() < deadline {
        guard.interrupt(stage)?;
        if let Some(r) = guard.wd_only_check() {
            abort = Some((r, Instant::now()));
            break;
        }
        let now = stage.now_s();
        let t_next = sensor
            .next_event_s()
            .min(deadline)
            .min(now + max_chunk_s)
            .max(now + TIME_EPS_S);
        match guard.advance(stage, sensor, &pacer, controller, t_next - now) {
            Ok(true) => {
                got = true;
                break;
            }
            Ok(false) => {}
            Err(Break::Abort(r, at)) => {
                abort = Some((r, at));
                break;
            }
            Err(Break::Error(e)) => return Err(e),
        }
    }
    if !got && abort.is_none() {
        return Err(MpcError::NoMeasurement(cfg.first_measurement_timeout_s));
    }
    let t_begin = stage.now_s();
    let wall_begin = Instant::now();
    let max_t = t_begin + cfg.max_duration_s.unwrap_or(3.0 * l / vd + 60.0);
    let mut ev = Evaluator::new(
        path.clone(),
        controller.obstacles().iter().map(|o| o.obstacle).collect(),
    );
    let end_pt = path.end_um();
    let mut reason = String::new();
    // Last failure reported by the controller (status, detail, case, ρ), for a stall reason.
    let mut last_failure: Option<(StepStatus, String, u8, f64)> = None;
    let mut estimate: Vec2 = [f64::NAN; 2];
    let mut stop_latency_s = f64::NAN;
    let mut next_sample_s = t_begin;
    let mut outcome = TrialOutcome::Aborted;
    // Previous driven (a, f) per axis; None after the axis was stopped (a restart from the
    // optimizer floor is not an increment, as after a safe stop).
    let mut prev_cmd: [Option<[f64; 2]>; 2] = [None; 2];
    let mut violations = 0u64;
    let mut safe_stops = 0u64;
    let mut fallbacks = 0u64;
    let mut deadline_misses = 0u64;
    let mut stall_mark = (t_begin, f64::NEG_INFINITY);
    let mut true_len = 0.0;
    let mut last_true: Option<Vec2> = None;
    let mut model_speed_int = 0.0;
    let mut s_first = f64::NAN;
    let mut s_last = f64::NAN;
    let mut solve_sum = 0.0;
    let mut solve_max = 0.0f64;
    // The instant the next control step is due [s].
    let mut scheduled_s = t_begin;
    'outer: while abort.is_none() {
        let now = stage.now_s();
        guard.interrupt(stage)?;
        if let Some(r) = guard.check(now) {
            abort = Some((r, Instant::now()));
            break;
        }
        let late_s = if wall {
            let behind = wall_begin.elapsed().as_secs_f64() - (now - t_begin);
            (now - scheduled_s).max(behind).max(0.0)
        } else {
            0.0
        };
        let started = Instant::now();
        let mut step = controller.step(now);
        let s = step.projection.s_um;
        if s_first.is_nan() {
            s_first = s;
            stall_mark = (now, s);
        }
        s_last = s;
        estimate = step.estimate_um;
        if truth.is_none() && estimate.iter().all(|v| v.is_finite()) {
            // Without truth the continued projection and the checkpoints follow the estimate
            // at every control step (not only at the end: the path must be traversed).
            ev.track(estimate);
        }
        // The end criterion (controller information only): projection at the end and the
        // estimate inside the end radius.
        let completed = s >= l - cfg.end_tolerance_um
            && norm(sub(step.estimate_um, end_pt)) <= cfg.end_radius_um
            && controller.goal_reached(step.estimate_um);
        if completed {
            for c in &mut step.command {
                c.stopped = true;
            }
        }
        match apply(stage, &step) {
            // On a wall clock the drives count from their measured receipt (simulated time
            // stands still while commands are sent: nothing to correct).
            Ok(received_s) if wall => controller.drives_received_at(received_s),
            Ok(_) => {}
            Err(e) => match classify(e) {
                Break::Abort(r, at) => {
                    abort = Some((r, at));
                    break;
                }
                Break::Error(e) => return Err(e),
            },
        }
        // Simulated time stands still while the controller computes (its wall time is in
        // `step_us`), so a simulated loop's tables do not depend on the machine.
        let compute_s = if wall {
            started.elapsed().as_secs_f64()
        } else {
            0.0
        };
        let deadline_miss = wall
            && cfg
                .watchdog
                .deadline_s
                .is_some_and(|d| late_s + compute_s > d);
        if deadline_miss {
            deadline_misses += 1;
        }
        if cfg.export_qp_steps.contains(&step.k) {
            if let Some(dir) = &cfg.export_dir {
                std::fs::create_dir_all(dir)
                    .map_err(|e| MpcError::Export(format!("{}: {e}", dir.display())))?;
                controller
                    .save_last_qp(&dir.join(format!("qp_trial{}_k{}.json", cfg.trial, step.k)))?;
            }
        }
        // Evaluation at the control instant.
        let (err, rho_true, q) = ev.eval(truth, false);
        if let Some(lp) = last_true {
            if q[0].is_finite() {
                true_len += norm(sub(q, lp));
            }
        }
        if q[0].is_finite() {
            last_true = Some(q);
        }
        // Input checks against (13) and (15).
        let axis_stopped = [step.command[0].stopped, step.command[1].stopped];
        let stopped = axis_stopped[0] && axis_stopped[1];
        if step.status == StepStatus::SafeStop {
            safe_stops += 1;
        }
        if matches!(
            step.status,
            StepStatus::ShiftedPlan | StepStatus::SlackRetry | StepStatus::Replanned
        ) {
            fallbacks += 1;
        }
        let mut bad = false;
        for h in 0..2 {
            if axis_stopped[h] {
                prev_cmd[h] = None;
                continue;
            }
            let cmd = [step.command[h].amplitude_v, step.command[h].frequency_hz];
            bad |= !limits.contains(h, cmd[0], cmd[1], LIMIT_TOL);
            if let Some(p) = prev_cmd[h] {
                bad |= (cmd[0] - p[0]).abs() > limits.max_amplitude_step_v + LIMIT_TOL;
                bad |= (cmd[1] - p[1]).abs() > limits.max_frequency_step_hz + LIMIT_TOL;
            }
            prev_cmd[h] = Some(cmd);
        }
        if bad {
            violations += 1;
        }
        if !step.detail.is_empty() {
            last_failure = Some((
                step.status,
                step.detail.clone(),
                step.decision.case.number(),
                step.decision.rho_um,
            ));
        }
        solve_sum += step.solve_us;
        solve_max = solve_max.max(step.solve_us);
        let th = step.decision.th_s;
        let speed = norm(step.velocity_um_s);
        steps.push(StepRecord {
            trial: cfg.trial,
            k: step.k,
            t_s: now,
            x_um: step.estimate_um[0],
            y_um: step.estimate_um[1],
            x_true_um: q[0],
            y_true_um: q[1],
            xs_um: step.projection.point_um[0],
            ys_um: step.projection.point_um[1],
            s_um: s,
            err_um: err,
            vx_um_s: step.velocity_um_s[0],
            vy_um_s: step.velocity_um_s[1],
            speed_um_s: speed,
            amplitude_x_v: step.command[0].amplitude_v,
            frequency_x_hz: step.command[0].frequency_hz,
            amplitude_y_v: step.command[1].amplitude_v,
            frequency_y_hz: step.command[1].frequency_hz,
            dir_x: step.command[0].direction,
            dir_y: step.command[1].direction,
            th_s: th,
            case: step.decision.case.number(),
            rho_um: step.decision.rho_um,
            rho_true_um: rho_true,
            qp_status: step.status,
            qp_detail: std::mem::take(&mut step.detail),
            qp_iters: step.qp_iters,
            solve_us: step.solve_us,
            step_us: step.step_us,
            measurement_age_s: step.measurement_age_s,
            stopped,
            stopped_x: axis_stopped[0],
            stopped_y: axis_stopped[1],
            map_gain_x: step.map_gain[0],
            map_gain_y: step.map_gain[1],
            compute_s,
            frame_age_s: now - guard.newest_frame_s,
            late_s,
            deadline_miss,
        });
        cfg.live.step(&steps[steps.len() - 1]);
        if deadline_miss {
            abort = Some((
                format!(
                    "deadline overrun at step {}: applied {:.3} s after its instant \
                     (deadline_s = {} s)",
                    step.k,
                    late_s + compute_s,
                    cfg.watchdog.deadline_s.unwrap_or(f64::NAN)
                ),
                Instant::now(),
            ));
            break;
        }
        if ev.collision.is_some() {
            outcome = TrialOutcome::Collision;
            break;
        }
        if completed {
            outcome = TrialOutcome::Completed;
            break;
        }
        if s > stall_mark.1 + cfg.stall_min_progress_um {
            stall_mark = (now, s);
        } else if now - stall_mark.0 > cfg.stall_window_s {
            outcome = TrialOutcome::Stalled;
            reason = stall_reason(cfg, s, l, safe_stops, last_failure.as_ref());
            break;
        }
        if now >= max_t {
            outcome = TrialOutcome::Timeout;
            reason = format!(
                "timeout: {:.1} s elapsed at s = {} of {} µm",
                now - t_begin,
                fmt_um(s),
                fmt_um(l)
            );
            break;
        }
        // Advance one sampling period, sampling the true trajectory finely.
        let t_target = now + th;
        scheduled_s = t_target;
        while stage.now_s() < t_target - TIME_EPS_S {
            let t = stage.now_s();
            guard.interrupt(stage)?;
            if let Some(r) = guard.check(t) {
                abort = Some((r, Instant::now()));
                break 'outer;
            }
            let t_next = t_target
                .min(next_sample_s)
                .min(sensor.next_event_s())
                .min(t + max_chunk_s)
                .max(t + TIME_EPS_S);
            match guard.advance(stage, sensor, &pacer, controller, t_next - t) {
                Ok(_) => {}
                Err(Break::Abort(r, at)) => {
                    abort = Some((r, at));
                    break 'outer;
                }
                Err(Break::Error(e)) => return Err(e),
            }
            let t = stage.now_s();
            if t >= next_sample_s - TIME_EPS_S {
                next_sample_s += cfg.eval_dt_s;
                let (err, rho, q) = ev.eval(truth, true);
                trace.push(TracePoint {
                    trial: cfg.trial,
                    t_s: t,
                    x_true_um: q[0],
                    y_true_um: q[1],
                    err_um: err,
                    rho_true_um: rho,
                });
                if ev.collision.is_some() {
                    outcome = TrialOutcome::Collision;
                    break 'outer;
                }
            }
        }
        model_speed_int += speed * (stage.now_s() - now);
    }
    let mut reason = match abort {
        Some((why, trigger)) => {
            outcome = TrialOutcome::Aborted;
            stop_latency_s = safe_stop(stage, trigger);
            tracing::warn!(
                trial = cfg.trial,
                stop_latency_s,
                "trial aborted: {why}; stop sent to every axis"
            );
            why
        }
        None => reason,
    };
    let duration = (stage.now_s() - t_begin).max(TIME_EPS_S);
    let tip = match truth {
        Some(t) => {
            let p = t.true_position_um();
            [p[0], p[1]]
        }
        None => estimate,
    };
    let end_distance_um = norm(sub(tip, end_pt));
    if outcome == TrialOutcome::Completed {
        let s_true = ev.s_true_um.unwrap_or(f64::NAN);
        (outcome, reason) = end_outcome(cfg, l, end_distance_um, s_true, ev.missed());
    }
    if let Some((i, rho)) = ev.collision {
        let o = &ev.obstacles[i];
        reason = format!(
            "collision: true ρ = {} µm < r_c = {} µm of obstacle {i} at ({}, {}) µm",
            fmt_um(rho),
            o.r_c_um(),
            o.center_um()[0],
            o.center_um()[1]
        );
    }
    let n_steps = steps.len() as u64;
    let summary = TrialSummary {
        trial: cfg.trial,
        seed: cfg.seed,
        path: path.spec().kind().to_string(),
        outcome,
        mean_error_um: if ev.err_n > 0 {
            ev.err_sum / ev.err_n as f64
        } else {
            f64::NAN
        },
        max_error_um: if ev.err_n > 0 { ev.err_max } else { f64::NAN },
        mean_speed_um_s: true_len / duration,
        mean_model_speed_um_s: model_speed_int / duration,
        progress_speed_um_s: if s_first.is_nan() {
            0.0
        } else {
            (s_last - s_first) / duration
        },
        end_distance_um,
        min_rho_um: ev.min_rho,
        duration_s: duration,
        steps: n_steps,
        constraint_violations: violations,
        clearance_violations: ev.clearance_violations,
        safe_stops,
        qp_fallbacks: fallbacks,
        mean_solve_us: if n_steps > 0 {
            solve_sum / n_steps as f64
        } else {
            0.0
        },
        max_solve_us: solve_max,
        reason,
        stop_latency_s,
        deadline_misses,
    };
    Ok(TrialRun {
        steps,
        trace,
        summary,
    })
}

/// Reason of a stall: where, how often the controller stopped, and its last failure.
fn stall_reason(
    cfg: &ClosedLoopConfig,
    s_um: f64,
    l_um: f64,
    safe_stops: u64,
    last: Option<&(StepStatus, String, u8, f64)>,
) -> String {
    let mut r = format!(
        "no progress: the projection advanced less than {} µm in {} s at s = {} of {} µm; {} \
         safe stops",
        cfg.stall_min_progress_um,
        cfg.stall_window_s,
        fmt_um(s_um),
        fmt_um(l_um),
        safe_stops
    );
    if let Some((status, detail, case, rho)) = last {
        r.push_str(&format!(
            "; last failure: {} ({detail}) in case {case}",
            status.as_str()
        ));
        if rho.is_finite() {
            r.push_str(&format!(" at ρ = {} µm", fmt_um(*rho)));
        }
    }
    r
}
