//! The two-layer MPC controller (paper §V–VI): state estimation from timestamped position
//! measurements, the upper layer (direction d, period T_h), the lower layer (LTV prediction,
//! condensed QP solved by Clarabel) and the failure chain (shifted previous plan → L1-slack
//! retry → re-plan with other directions d → safe stop). It never sees the true position: only
//! measurements and its own model. The clearance rows are never relaxed: the robustness
//! additions (speed cap near obstacles, margin from the measured innovation, deadlock and
//! infeasibility re-plans, goal radius; docs/mpc.md) only tighten them or change d.
//!
//! Timing convention (documented deviation from the letter of eq. 5): the increment U_k computed
//! at instant k is applied at once, so the velocity held over [kT_h, (k+1)T_h] is
//! v_k = v_{k−1} + B_k U_k and p_{k+1} = p_k + T_h v_k. In the paper's matrices this is
//! X_{k+1} = A (X_k + B_k U_k); it removes a dead interval of T_h (2–8 s) between a decision
//! and its effect. The velocity before the first increment, v_init = F^d(a_k, f_k), is the map
//! at the applied inputs in the direction chosen by the upper layer (the paper's v^{d_h}|_k).

use std::collections::VecDeque;
use std::sync::Arc;

use super::config::MpcConfig;
use super::qp::{LtvQp, QpData, QpStatus, SolveInfo};
use super::upper::{self, AvoidanceMemory, AxisSwitchMemory, BypassMemory, UpperDecision};
use super::MpcError;
use crate::axis::{Axis, Direction, VelocityModel};
use crate::geometry::path::{
    add, norm, scale, segment_distance, sub, FrenetFrame, Projection, Vec2,
};
use crate::geometry::{Obstacle, ObstacleFrame, Path};

/// Tolerance on constraint rows when accepting a candidate plan [row units: V, Hz, µm].
const ACCEPT_TOL: f64 = 1e-5;
/// Search window forward from s = 0 for the very first projection [µm].
const INITIAL_SEARCH_UM: f64 = 100.0;

/// A position measurement of the tip with the time it refers to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SensorReading {
    Measured {
        position_um: Vec2,
        timestamp_s: f64,
    },
    /// A frame was acquired but the localizer lost the probe.
    Lost {
        timestamp_s: f64,
    },
}

/// What the controller asks of one axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisCommand {
    pub amplitude_v: f64,
    pub frequency_hz: f64,
    pub direction: Direction,
    /// Axis not driven (the loop stops it, below the dead zone): a safe stop, or the axis is
    /// switched off by the upper layer (direction "0", [`UpperDecision::axis_on`]).
    pub stopped: bool,
}

/// How the applied input of a step was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StepStatus {
    Solved,
    AlmostSolved,
    /// Primary QP failed; the previous plan, shifted by one step, still satisfied all current
    /// constraints and was applied.
    ShiftedPlan,
    /// Primary QP failed; the exact-penalty (L1 slack) retry on non-safety constraints solved.
    SlackRetry,
    /// Primary QP, shifted plan and slack retry failed; the QP solved with other directions d
    /// (reversed axes or a step back from the nearest obstacle, [`MpcConfig::infeasible_recovery`]).
    Replanned,
    /// Everything failed (or no measurement yet): amplitudes below the dead zone.
    SafeStop,
}

impl StepStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            StepStatus::Solved => "solved",
            StepStatus::AlmostSolved => "almost_solved",
            StepStatus::ShiftedPlan => "shifted_plan",
            StepStatus::SlackRetry => "slack_retry",
            StepStatus::Replanned => "replanned",
            StepStatus::SafeStop => "safe_stop",
        }
    }
}

/// Everything the controller decided at one control instant.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlStep {
    pub k: u64,
    pub t_s: f64,
    /// Estimated tip position at t_s (latest measurement propagated with the model) [µm].
    pub estimate_um: Vec2,
    /// Age of the measurement the estimate is based on [s] (NaN: none).
    pub measurement_age_s: f64,
    /// Controller's projection P_s of the estimate.
    pub projection: Projection,
    /// Map velocity at the applied inputs [µm/s].
    pub velocity_um_s: Vec2,
    pub command: [AxisCommand; 2],
    pub decision: UpperDecision,
    pub status: StepStatus,
    /// Failure reason (empty when the primary QP solved).
    pub detail: String,
    pub qp_iters: u32,
    /// Wall time of all QP assemblies + solves of this step [µs].
    pub solve_us: f64,
    /// Wall time of the whole step (upper layer, prediction, assembly, solves) [µs].
    pub step_us: f64,
    /// Online map-gain factors (x, y) used in this step.
    pub map_gain: Vec2,
}

/// The MPC controller for one path and a set of obstacles.
pub struct Controller {
    cfg: MpcConfig,
    path: Arc<Path>,
    obstacles: Vec<ObstacleFrame>,
    model: Arc<dyn VelocityModel>,
    qp: LtvQp,
    qp_soft: LtvQp,
    data: QpData,
    last_solver_soft: bool,
    /// Inputs in effect [a_x, f_x, a_y, f_y] and directions.
    applied: [f64; 4],
    directions: [Direction; 2],
    /// Safe stop in effect (both axes).
    stopped: bool,
    /// Per axis: not driven (safe stop or switched off); a restarted axis starts at once.
    axis_stopped: [bool; 2],
    switch_memory: AxisSwitchMemory,
    bypass_memory: BypassMemory,
    plan: Vec<f64>,
    plan_age: usize,
    plan_valid: bool,
    nominal: Vec<f64>,
    shifted: Vec<f64>,
    s_prev: Option<f64>,
    last_meas: Option<(f64, Vec2)>,
    /// Per axis: (time from which, velocity) of the commanded drives.
    segments: [VecDeque<(f64, f64)>; 2],
    /// The last commit: (control instant, per-axis delay to the period boundary) [s], until
    /// [`Controller::drives_received_at`] moves it to the measured receipt.
    last_commit: Option<(f64, [f64; 2])>,
    memory: AvoidanceMemory,
    k: u64,
    v_reach_um_s: f64,
    nom_state: Vec<[f64; 4]>,
    nom_vel: Vec<Vec2>,
    rho0: Vec<f64>,
    /// Online map-gain factors per axis (1 = map as fitted).
    gain: [f64; 2],
    /// Mean square innovation per axis [µm²] and mean interval between measurements [s]
    /// (exponential averages, [`MpcConfig::clearance_innovation_sigmas`]).
    innovation_var_um2: f64,
    meas_interval_s: f64,
    /// Age of the measurement behind the current step's estimate [s].
    age_now_s: f64,
    /// Model-error margin over the measurement's age at this step [µm]
    /// ([`MpcConfig::clearance_margin_over_age`]).
    age_margin_um: f64,
    /// Estimate at the previous step (projection window from the motion).
    p_prev_um: Option<Vec2>,
    /// (time, projection) when the projection last advanced by 2 µm (deadlock re-plan).
    progress_mark: Option<(f64, f64)>,
    /// Path tangent of the current step's frame (re-plan candidates keep progress along it).
    tangent_now: Vec2,
    /// Per obstacle: arclength and point where the path leaves every safety disc after P_c
    /// ([`MpcConfig::avoidance_frame_from_path`]).
    exits: Vec<(f64, Vec2)>,
    /// The obstacles with the frame the upper layer uses at this step (reused buffer).
    upper_frames: Vec<ObstacleFrame>,
    /// Per obstacle: passed by in the end approach this step, its clearance rows dropped
    /// ([`MpcConfig::end_approach_past_clear_obstacles`]).
    end_clear: Vec<bool>,
    /// The upper layer's obstacles without those passed by in the end approach (reused buffer).
    on_way_frames: Vec<ObstacleFrame>,
}

/// Shortest period of the end approach [s].
const END_MIN_PERIOD_S: f64 = 0.5;
/// Weight of a new sample in the innovation and interval averages (≈ 10 frames).
const INNOVATION_ALPHA: f64 = 0.1;
/// Progress of the projection [µm] that resets the deadlock timer.
const DEADLOCK_PROGRESS_UM: f64 = 2.0;

const PLANE: [Axis; 2] = [Axis::X, Axis::Y];

/// The map sample of axis `h` scaled by a gain factor (velocity and both derivatives).
fn scaled_sample(
    model: &dyn VelocityModel,
    gain: f64,
    h: usize,
    d: Direction,
    a: f64,
    f: f64,
) -> crate::axis::VelocitySample {
    let s = model.sample(PLANE[h], d, a, f);
    crate::axis::VelocitySample {
        velocity_um_s: gain * s.velocity_um_s,
        d_da_um_s_per_v: gain * s.d_da_um_s_per_v,
        d_df_um_s_per_hz: gain * s.d_df_um_s_per_hz,
    }
}

/// Clearance margin from the measured uncertainty `[k·σ_inn, age, Δt_meas]`
/// ([`Controller::uncertainty`]) at `t_ahead_s` into a horizon of period `th_s` [µm]:
/// k·σ_inn·√max(1, (age + min(t, T_h))/Δt_meas) — one innovation per measurement interval,
/// accumulated as a random walk over the prediction time; it tightens along the first interval
/// and then stays constant (later intervals are re-planned with newer measurements).
fn uncertainty_margin_um(u: [f64; 3], t_ahead_s: f64, th_s: f64) -> f64 {
    let [k_sigma, age, dt] = u;
    if k_sigma <= 0.0 {
        return 0.0;
    }
    k_sigma * ((age + t_ahead_s.min(th_s)) / dt).max(1.0).sqrt()
}

/// Distance below which the tip counts as at the end point for the end approach [µm].
const END_POINT_EPS_UM: f64 = 1e-6;

/// The frame of the end approach ([`Controller::step`]): when the projection is clamped to the
/// path's end (s = L, the tip beside or beyond the last point) and the tip is off the end
/// point, the frame at the end point whose tangent points from the tip to it. `None` otherwise.
fn end_approach_frame(path: &Path, proj: &Projection, p_um: Vec2) -> Option<FrenetFrame> {
    let l = path.length_um();
    let end = path.end_um();
    let to_end = sub(end, p_um);
    let d = norm(to_end);
    if proj.s_um < l - END_POINT_EPS_UM || d <= END_POINT_EPS_UM {
        return None;
    }
    let t = scale(to_end, 1.0 / d);
    Some(FrenetFrame {
        s_um: l,
        origin_um: end,
        tangent: t,
        normal: [-t[1], t[0]],
        curvature_per_um: 0.0,
    })
}

impl Controller {
    pub fn new(
        cfg: MpcConfig,
        path: Arc<Path>,
        obstacles: &[Obstacle],
        model: Arc<dyn VelocityModel>,
    ) -> Result<Controller, MpcError> {
        cfg.validate()?;
        let n = cfg.horizon_steps;
        let m_pts = cfg.constraint_points_per_interval;
        let frames: Vec<ObstacleFrame> = obstacles.iter().map(|o| o.relative_to(&path)).collect();
        let no = frames.len();
        let l = cfg.limits;
        let applied = [
            cfg.optimizer_amplitude_min_v[0],
            l.frequency_min_hz[0],
            cfg.optimizer_amplitude_min_v[1],
            l.frequency_min_hz[1],
        ];
        // Fastest speed the model allows inside the limits: bounds how far the horizon reaches.
        let mut v_reach = 0.0f64;
        for (h, axis) in PLANE.iter().enumerate() {
            let mut m = 0.0f64;
            for d in Direction::BOTH {
                m = m.max(
                    model
                        .velocity_um_s(*axis, d, l.amplitude_max_v[h], l.frequency_max_hz[h])
                        .abs(),
                );
            }
            v_reach += m * m;
        }
        let v_reach = v_reach.sqrt().max(cfg.desired_speed_um_s);
        let mut data = QpData::new(n, no, m_pts);
        data.inc_max = [
            l.max_amplitude_step_v,
            l.max_frequency_step_hz,
            l.max_amplitude_step_v,
            l.max_frequency_step_hz,
        ];
        data.state_min = applied;
        data.state_max = [
            l.amplitude_max_v[0],
            l.frequency_max_hz[0],
            l.amplitude_max_v[1],
            l.frequency_max_hz[1],
        ];
        data.w_pos = cfg.weight_position_per_um2;
        data.w_speed = cfg.weight_speed;
        data.r_amp = cfg.weight_amplitude_step_per_v2;
        data.r_freq = cfg.weight_frequency_step_per_hz2;
        data.desired_speed_um_s = cfg.desired_speed_um_s;
        data.slack_penalty = cfg.slack_penalty;
        for k in 0..no * n * m_pts {
            data.clear_c[k] = frames[k / (n * m_pts)].obstacle.center_um();
        }
        let exits = (0..no)
            .map(|i| {
                let s = upper::safety_exit_arclength_um(&path, &frames, i);
                (s, path.point_at(s))
            })
            .collect();
        Ok(Controller {
            qp: LtvQp::new(
                n,
                no,
                m_pts,
                false,
                cfg.solver_max_iter,
                cfg.solver_tol,
                cfg.solver_iterative_refinement,
            ),
            qp_soft: LtvQp::new(
                n,
                no,
                m_pts,
                true,
                cfg.solver_max_iter,
                cfg.solver_tol,
                cfg.solver_iterative_refinement,
            ),
            data,
            last_solver_soft: false,
            applied,
            directions: [Direction::Forward; 2],
            stopped: true,
            axis_stopped: [true; 2],
            switch_memory: AxisSwitchMemory::default(),
            bypass_memory: BypassMemory::default(),
            plan: vec![0.0; 4 * n],
            plan_age: 0,
            plan_valid: false,
            nominal: vec![0.0; 4 * n],
            shifted: vec![0.0; 4 * n],
            s_prev: None,
            last_meas: None,
            segments: [VecDeque::with_capacity(16), VecDeque::with_capacity(16)],
            last_commit: None,
            memory: AvoidanceMemory::default(),
            k: 0,
            v_reach_um_s: v_reach,
            nom_state: vec![[0.0; 4]; n + 1],
            nom_vel: vec![[0.0; 2]; n],
            rho0: vec![0.0; no],
            gain: [1.0; 2],
            innovation_var_um2: cfg.clearance_innovation_init_um.powi(2),
            meas_interval_s: f64::NAN,
            age_now_s: 0.0,
            age_margin_um: 0.0,
            p_prev_um: None,
            progress_mark: None,
            tangent_now: [1.0, 0.0],
            exits,
            upper_frames: frames.clone(),
            end_clear: vec![false; no],
            on_way_frames: frames.clone(),
            cfg,
            path,
            obstacles: frames,
            model,
        })
    }

    pub fn config(&self) -> &MpcConfig {
        &self.cfg
    }
    pub fn path(&self) -> &Arc<Path> {
        &self.path
    }
    pub fn obstacles(&self) -> &[ObstacleFrame] {
        &self.obstacles
    }

    /// Feeds a sensor reading (newer measurements replace older ones; a lost frame keeps the
    /// prediction from the last good one).
    pub fn observe(&mut self, reading: SensorReading) {
        if let SensorReading::Measured {
            position_um,
            timestamp_s,
        } = reading
        {
            if self.last_meas.is_none_or(|(t, _)| timestamp_s >= t)
                && position_um[0].is_finite()
                && position_um[1].is_finite()
            {
                if let Some((tp, pp)) = self.last_meas {
                    self.update_innovation(tp, pp, timestamp_s, position_um);
                    self.adapt_gain(tp, pp, timestamp_s, position_um);
                }
                self.last_meas = Some((timestamp_s, position_um));
                // Drop velocity segments that ended before the measurement.
                for seg in &mut self.segments {
                    while seg.len() >= 2 && seg[1].0 <= timestamp_s {
                        seg.pop_front();
                    }
                }
            }
        }
    }

    /// Displacement predicted by the (unscaled) map between t0 and t1 [µm].
    fn map_displacement_um(&self, t0: f64, t1: f64) -> Vec2 {
        let mut d = [0.0; 2];
        for (h, seg) in self.segments.iter().enumerate() {
            for (i, &(t_from, v)) in seg.iter().enumerate() {
                let t_to = seg.get(i + 1).map_or(f64::INFINITY, |s| s.0);
                let a = t_from.max(t0);
                let b = t_to.min(t1);
                if b > a {
                    d[h] += v * (b - a);
                }
            }
        }
        d
    }

    /// Innovation of a new measurement: its distance to the position predicted from the
    /// previous one with the drives commanded in between (before the gain update). Updates the
    /// mean square innovation per axis and the mean measurement interval.
    fn update_innovation(&mut self, tp: f64, pp: Vec2, tm: f64, pm: Vec2) {
        if tm <= tp {
            return;
        }
        let d = self.map_displacement_um(tp, tm);
        let pred = [pp[0] + self.gain[0] * d[0], pp[1] + self.gain[1] * d[1]];
        let inn2 = 0.5 * norm(sub(pm, pred)).powi(2);
        if inn2.is_finite() {
            self.innovation_var_um2 =
                (1.0 - INNOVATION_ALPHA) * self.innovation_var_um2 + INNOVATION_ALPHA * inn2;
        }
        let dt = tm - tp;
        self.meas_interval_s = if self.meas_interval_s.is_nan() {
            dt
        } else {
            (1.0 - INNOVATION_ALPHA) * self.meas_interval_s + INNOVATION_ALPHA * dt
        };
    }

    /// RMS innovation per axis [µm] (the measured uncertainty of the estimate).
    pub fn innovation_rms_um(&self) -> f64 {
        self.innovation_var_um2.sqrt()
    }

    /// Returns (k·σ_inn, age, Δt_meas) for [`uncertainty_margin_um`].
    fn uncertainty(&self, th_s: f64) -> [f64; 3] {
        let dt = if self.meas_interval_s.is_finite() && self.meas_interval_s > 0.0 {
            self.meas_interval_s
        } else {
            th_s
        };
        [
            self.cfg.clearance_innovation_sigmas * self.innovation_rms_um(),
            self.age_now_s.max(0.0),
            dt,
        ]
    }

    /// Whether `estimate_um` is within the goal radius of the path's end point
    /// ([`MpcConfig::goal_radius_um`]); the closed loop stops at the end only then.
    pub fn goal_reached(&self, estimate_um: Vec2) -> bool {
        norm(sub(estimate_um, self.path.end_um())) <= self.cfg.goal_radius_um
    }

    /// Online map-gain correction from two consecutive measurements (see
    /// [`MpcConfig::map_gain_adaptation`]).
    fn adapt_gain(&mut self, tp: f64, pp: Vec2, tm: f64, pm: Vec2) {
        let alpha = self.cfg.map_gain_adaptation;
        if alpha <= 0.0 || tm <= tp {
            return;
        }
        let pred = self.map_displacement_um(tp, tm);
        let [lo, hi] = self.cfg.map_gain_range;
        for h in 0..2 {
            if pred[h].abs() >= self.cfg.map_gain_min_displacement_um {
                let ratio = (pm[h] - pp[h]) / pred[h];
                if ratio.is_finite() {
                    self.gain[h] = (1.0 - alpha) * self.gain[h] + alpha * ratio.clamp(lo, hi);
                }
            }
        }
    }

    /// Current map-gain factors per axis (x, y).
    pub fn map_gain(&self) -> Vec2 {
        self.gain
    }

    /// Position estimate at `now_s`: the latest measurement propagated with the map velocity of
    /// the drives commanded since (latency compensation). None before the first measurement.
    pub fn estimate_um(&self, now_s: f64) -> Option<(Vec2, f64)> {
        let (tm, pm) = self.last_meas?;
        let mut p = pm;
        for (h, seg) in self.segments.iter().enumerate() {
            for (i, &(t_from, v)) in seg.iter().enumerate() {
                let t_to = seg.get(i + 1).map_or(f64::INFINITY, |s| s.0);
                let a = t_from.max(tm);
                let b = t_to.min(now_s);
                if b > a {
                    p[h] += self.gain[h] * v * (b - a);
                }
            }
        }
        Some((p, now_s - tm))
    }

    /// Map velocity of the drive in effect (gain-scaled; 0 on a stopped axis) [µm/s].
    fn velocity_now_um_s(&self) -> Vec2 {
        let mut v = [0.0; 2];
        for (h, vh) in v.iter_mut().enumerate() {
            if !self.axis_stopped[h] {
                let (a, f) = (self.applied[2 * h], self.applied[2 * h + 1]);
                *vh = self.sample(h, self.directions[h], a, f).velocity_um_s;
            }
        }
        v
    }

    /// Map sample scaled by the online gain of axis `h`.
    fn sample(&self, h: usize, d: Direction, a: f64, f: f64) -> crate::axis::VelocitySample {
        scaled_sample(&*self.model, self.gain[h], h, d, a, f)
    }

    /// Predicts the nominal trajectory of `self.nominal` (nonlinear map) and fills the QP data
    /// (B_j along the prediction, speed directions, clearance normals).
    fn linearize(&mut self, p0: Vec2, dec: &UpperDecision, rho0: &[f64]) {
        let n = self.cfg.horizon_steps;
        let m_pts = self.cfg.constraint_points_per_interval;
        let th = dec.th_s;
        let unc = self.uncertainty(th);
        let d = &mut self.data;
        let dirs = dec.directions;
        let gain = self.gain;
        let clamp = |c: usize, v: f64| v.clamp(d.state_min[c], d.state_max[c]);
        self.nom_state[0] = d.prev_inputs;
        for j in 0..n {
            let s = self.nom_state[j];
            let mut next = [0.0; 4];
            for c in 0..4 {
                next[c] = clamp(c, s[c] + self.nominal[4 * j + c]);
            }
            self.nom_state[j + 1] = next;
        }
        for j in 0..n {
            let s = self.nom_state[j];
            let dr = self.nom_state[j + 1];
            let mut bj = [0.0; 4];
            let mut vj = [0.0; 2];
            for h in 0..2 {
                // B_{k+j}: derivatives at the predicted state before the increment (eq. 7).
                let smp = scaled_sample(&*self.model, gain[h], h, dirs[h], s[2 * h], s[2 * h + 1]);
                bj[2 * h] = smp.d_da_um_s_per_v;
                bj[2 * h + 1] = smp.d_df_um_s_per_hz;
                vj[h] = gain[h]
                    * self
                        .model
                        .velocity_um_s(PLANE[h], dirs[h], dr[2 * h], dr[2 * h + 1]);
                if !dec.axis_on[h] {
                    // Direction "0": the drive is stopped, v_h = 0 whatever U_h (Tikhonov
                    // keeps U_h = 0, the parked inputs stay at the optimizer floor).
                    bj[2 * h] = 0.0;
                    bj[2 * h + 1] = 0.0;
                    vj[h] = 0.0;
                }
            }
            d.b[j] = bj;
            self.nom_vel[j] = vj;
            let sp = norm(vj);
            d.speed_dir[j] = if sp > 1e-9 {
                scale(vj, 1.0 / sp)
            } else {
                let dv = dec.direction_vector;
                scale(dv, 1.0 / norm(dv))
            };
        }
        // Clearance rows: tangent half-plane at the nominal point of each constraint instant.
        let no = self.obstacles.len();
        for o in 0..no {
            let ob = &self.obstacles[o];
            let c = ob.obstacle.center_um();
            let r_plan = self.cfg.planning_radius_um(ob.obstacle.r_s_um(), th) + self.age_margin_um;
            let active = rho0[o] - r_plan <= n as f64 * th * self.v_reach_um_s;
            let mut p = p0;
            for j in 0..n {
                // One interval's relative velocity error at the speed planned for it.
                let r_plan = if self.cfg.clearance_margin_plan_speed {
                    let extra = norm(self.nom_vel[j]) - self.cfg.near_obstacle_speed_um_s();
                    r_plan + self.cfg.clearance_model_error * extra.max(0.0) * th
                } else {
                    r_plan
                };
                for t in 0..m_pts {
                    let theta = (t + 1) as f64 / m_pts as f64;
                    let q = add(p, scale(self.nom_vel[j], theta * th));
                    let k = (o * n + j) * m_pts + t;
                    let mut nv = sub(q, c);
                    let l = norm(nv);
                    if l > 1e-6 {
                        nv = scale(nv, 1.0 / l);
                    } else {
                        let l0 = norm(sub(p0, c));
                        nv = if l0 > 1e-6 {
                            scale(sub(p0, c), 1.0 / l0)
                        } else {
                            ob.frame_c.normal
                        };
                    }
                    let t_ahead = (j as f64 + theta) * th;
                    let r_need = r_plan + uncertainty_margin_um(unc, t_ahead, th);
                    let r_eff = if rho0[o] < r_need {
                        r_need.min(rho0[o] + self.cfg.clearance_recovery_um_s * t_ahead)
                    } else {
                        r_need
                    };
                    d.clear_n[k] = nv;
                    d.clear_r_um[k] = r_eff;
                    // End approach: rows beyond the first interval of an obstacle passed by
                    // dropped ([`MpcConfig::end_approach_past_clear_obstacles`]).
                    d.clear_active[k] = active && !(j > 0 && self.end_clear[o]);
                }
                p = add(p, scale(self.nom_vel[j], th));
            }
        }
    }

    /// One control step at stage time `now_s`: estimate, decide, optimize, commit. The caller
    /// applies `command` to the stage and calls again after `decision.th_s`.
    pub fn step(&mut self, now_s: f64) -> ControlStep {
        let t_start = std::time::Instant::now();
        let k = self.k;
        self.k += 1;
        let Some((p0, age)) = self.estimate_um(now_s) else {
            let proj = self.path.project_near(self.path.start_um(), 0.0, 0.0, 1.0);
            let frame = self.path.frame_at(0.0);
            let dec = upper::Situation::new(&self.cfg, proj.point_um, &frame, &[])
                .decide(&mut self.memory);
            return self.safe_stop(
                k,
                now_s,
                proj.point_um,
                f64::NAN,
                proj,
                dec,
                "no measurement yet".into(),
                0,
                0.0,
                t_start,
            );
        };
        let l = self.path.length_um();
        self.age_now_s = age;
        let moved_um = self.p_prev_um.map_or(0.0, |q| norm(sub(p0, q)));
        self.p_prev_um = Some(p0);
        let proj = match self.s_prev {
            Some(s) => {
                let fwd = if self.cfg.projection_window_from_motion {
                    // Continued in arclength by at most twice the motion since the last step.
                    self.cfg.projection_forward_um + 2.0 * moved_um
                } else {
                    self.cfg.projection_forward_um
                        + 3.0 * self.cfg.desired_speed_um_s * self.cfg.th_max_s
                };
                self.path
                    .project_near(p0, s, self.cfg.projection_back_um, fwd)
            }
            None => self
                .path
                .project_near(p0, 0.0, 0.0, INITIAL_SEARCH_UM.min(l)),
        };
        self.s_prev = Some(proj.s_um);
        // End approach: with the projection clamped to the end (the tip beside or beyond the
        // last point), the last stretch is the segment from the tip to the end point, so the
        // tip converges to the end point instead of following the final tangent away from it.
        let end_target = end_approach_frame(&self.path, &proj, p0);
        let frame = end_target.unwrap_or_else(|| self.path.frame_at(proj.s_um));
        // The upper layer plans with the same radius as the QP: the uncertainty margin at
        // T_h^max is added to the fixed margin.
        let speed_um_s = norm(self.velocity_now_um_s());
        // The estimate is propagated over its age with the same model as the plan: the
        // model-error term e·V·T_h of the planning radius also covers e·V·age.
        self.age_margin_um = if self.cfg.clearance_margin_over_age {
            self.cfg.clearance_model_error
                * speed_um_s.max(self.cfg.near_obstacle_speed_um_s())
                * age.max(0.0)
        } else {
            0.0
        };
        let mut cfg = MpcConfig {
            clearance_margin_um: self.cfg.clearance_margin_um
                + self.age_margin_um
                + uncertainty_margin_um(
                    self.uncertainty(self.cfg.th_max_s),
                    self.cfg.th_max_s,
                    self.cfg.th_max_s,
                ),
            ..self.cfg.clone()
        };
        // The obstacles' frames for the upper layer: at P_c (the paper), or from the path at
        // the tip's projection (the path's own frame there, not the end approach's, whose
        // tangent points from the tip back to the end point); switching radii widened from
        // the planning radius and the speed flown (`avoidance_lead_periods`).
        let mut frames = std::mem::take(&mut self.upper_frames);
        frames.clear();
        let path_frame = self.path.frame_at(proj.s_um);
        for (o, &(s_exit, p_exit)) in self.obstacles.iter().zip(&self.exits) {
            let mut f = if self.cfg.avoidance_frame_from_path {
                upper::path_obstacle_frame(o, &path_frame, s_exit, p_exit)
            } else {
                *o
            };
            (f.r_h1_um, f.r_h2_um) = cfg.switching_radii_um(&o.obstacle, speed_um_s);
            frames.push(f);
        }
        // Speed near obstacles: V_d capped within r_h1 + N·T_h^min·V_d of any obstacle.
        let preview_um =
            self.cfg.horizon_steps as f64 * self.cfg.th_min_s * self.cfg.desired_speed_um_s;
        let near = frames
            .iter()
            .any(|o| o.obstacle.rho_um(p0) <= o.r_h1_um + preview_um);
        let vd = if near {
            self.cfg.near_obstacle_speed_um_s()
        } else {
            self.cfg.desired_speed_um_s
        };
        cfg.desired_speed_um_s = vd;
        let deadlock = self.check_deadlock(now_s, proj.s_um, p0, &frames);
        // End approach past clear obstacles: an obstacle whose planning radius R(T_h^max) the
        // segment tip → end point does not cut is not on the way: the upper layer leaves it
        // out, and the QP keeps its clearance rows for the first interval only (the one flown
        // before the next re-plan; the horizon beyond it runs on past the end point).
        self.end_clear.iter_mut().for_each(|c| *c = false);
        if self.cfg.end_approach_past_clear_obstacles && end_target.is_some() {
            let end = self.path.end_um();
            for (c, o) in self.end_clear.iter_mut().zip(&frames) {
                let r_plan = cfg.planning_radius_um(o.obstacle.r_s_um(), cfg.th_max_s);
                *c = segment_distance(p0, end, o.obstacle.center_um()) > r_plan;
            }
        }
        let mut on_way = std::mem::take(&mut self.on_way_frames);
        on_way.clear();
        on_way.extend(
            frames
                .iter()
                .zip(&self.end_clear)
                .filter(|(_, &c)| !c)
                .map(|(f, _)| *f),
        );
        let situation = upper::Situation::new(&cfg, p0, &frame, &on_way);
        let mut dec = situation.decide(&mut self.memory);
        let n = self.cfg.horizon_steps;
        // Minor-axis switch-off against each axis' slowest driven speed (map at the floor).
        let mut v_min = [[0.0; 2]; 2];
        for (h, vm) in v_min.iter_mut().enumerate() {
            for (i, d) in Direction::BOTH.into_iter().enumerate() {
                vm[i] = self
                    .sample(
                        h,
                        d,
                        self.data.state_min[2 * h],
                        self.data.state_min[2 * h + 1],
                    )
                    .velocity_um_s
                    .abs()
                    .max(1e-6);
            }
        }
        situation.switch_axes(&mut dec, v_min, &mut self.switch_memory);
        // After the last disc: d and the driven axes aimed at the path ahead.
        situation.aim_return(&mut dec, v_min);
        let mut v_now = [0.0; 2];
        for (h, v) in v_now.iter_mut().enumerate() {
            let (a, f) = (self.applied[2 * h], self.applied[2 * h + 1]);
            *v = self.sample(h, dec.directions[h], a, f).velocity_um_s;
        }
        situation.bypass_axes(&mut dec, v_min, v_now, &mut self.bypass_memory);
        if self.cfg.avoidance_period_max_intervals > 0.0 && dec.case != upper::Case::One {
            // §VI case 2/3 T_h capped at k measurement intervals (T_h^min before an interval is
            // known): the estimate is corrected at least every k frames near an obstacle.
            let dt = self.meas_interval_s;
            let cap = if dt.is_finite() {
                self.cfg.avoidance_period_max_intervals * dt
            } else {
                0.0
            };
            dec.th_s = dec.th_s.min(cap.max(self.cfg.th_min_s));
        }
        if self.cfg.short_period_inside_planning_radius
            && frames.iter().any(|o| {
                o.obstacle.rho_um(p0) < cfg.planning_radius_um(o.obstacle.r_s_um(), cfg.th_min_s)
            })
        {
            // The estimate inside even the smallest planning radius: the margin for one period
            // of model error is spent, so the period is T_h^min, not case 3's T_h^max (§VI).
            dec.th_s = cfg.th_min_s;
        }
        self.upper_frames = frames;
        self.on_way_frames = on_way;
        if end_target.is_some() && self.cfg.goal_radius_um < 5.0 {
            // End approach: a last period no longer than the slowest driven motion needs to
            // cover the distance to the end point (not below 0.5 s), so the tip settles on it
            // instead of stepping round it by ≥ v_min·T_h^min.
            let mut floor2 = 0.0;
            for h in 0..2 {
                if dec.axis_on[h] {
                    let i = if dec.directions[h] == Direction::Forward {
                        0
                    } else {
                        1
                    };
                    floor2 += v_min[h][i] * v_min[h][i];
                }
            }
            let dist = norm(sub(self.path.end_um(), p0));
            if floor2 > 0.0 {
                dec.th_s = dec.th_s.min((dist / floor2.sqrt()).max(END_MIN_PERIOD_S));
            }
        }
        self.tangent_now = frame.tangent;
        let th = dec.th_s;

        // Previous inputs (restart from the optimizer minimum after a stop).
        if self.stopped {
            self.applied = self.data.state_min;
            self.plan_valid = false;
        }
        for h in 0..2 {
            if !dec.axis_on[h] || self.axis_stopped[h] {
                // Off, or restarting after being off: parked at the optimizer floor.
                self.applied[2 * h] = self.data.state_min[2 * h];
                self.applied[2 * h + 1] = self.data.state_min[2 * h + 1];
            }
        }
        for c in 0..4 {
            self.applied[c] = self.applied[c].clamp(self.data.state_min[c], self.data.state_max[c]);
        }
        // Shifted previous plan as the nominal (eq. 9 predicted with the previous solution).
        self.shifted.iter_mut().for_each(|v| *v = 0.0);
        if self.plan_valid {
            self.shifted[..4 * (n - 1)].copy_from_slice(&self.plan[4..]);
        }
        self.nominal.copy_from_slice(&self.shifted);

        let dirs = dec.directions;
        {
            let d = &mut self.data;
            d.th_s = th;
            d.p0_um = p0;
            d.prev_inputs = self.applied;
        }
        let mut v_init = [0.0; 2];
        for h in 0..2 {
            v_init[h] = if dec.axis_on[h] {
                self.sample(h, dirs[h], self.applied[2 * h], self.applied[2 * h + 1])
                    .velocity_um_s
            } else {
                0.0
            };
        }
        self.data.v_init_um_s = v_init;
        // p_s|k+m: where a tip moving along Γ at V_d from the current projection would be
        // (the projection of the predicted position when tracking is perfect). Beyond the end
        // the reference continues along the final tangent, so the speed does not sag before
        // the end is reached.
        let end_frame = self.path.frame_at(l);
        // Desired speed of the QP: V_d (capped near obstacles); in the end approach no more
        // than the distance to the end point per period, so the tip settles on it.
        self.data.desired_speed_um_s = match end_target {
            Some(_) => vd.min(norm(sub(end_frame.origin_um, p0)) / th),
            None => vd,
        };
        for m in 1..=n {
            let s = proj.s_um + m as f64 * th * vd;
            self.data.refs_um[m - 1] = if end_target.is_some() {
                // End approach: every reference is the end point.
                end_frame.origin_um
            } else if s <= l {
                self.path.point_at(s)
            } else {
                add(end_frame.origin_um, scale(end_frame.tangent, s - l))
            };
        }
        let mut rho0 = std::mem::take(&mut self.rho0);
        for (o, ob) in self.obstacles.iter().enumerate() {
            rho0[o] = ob.obstacle.rho_um(p0);
        }
        let mut out = self.finish_step(now_s, k, p0, age, proj, dec, &rho0, t_start);
        self.rho0 = rho0;
        if let Some(note) = deadlock {
            out.detail = if out.detail.is_empty() {
                note
            } else {
                format!("{note}; {}", out.detail)
            };
        }
        out
    }

    /// Deadlock re-plan ([`MpcConfig::deadlock_window_s`]): when the projection has advanced
    /// less than 2 µm over the window with an obstacle within r_h1, the avoidance side is
    /// reversed (once per window). Returns the note for the step record.
    fn check_deadlock(
        &mut self,
        now_s: f64,
        s_um: f64,
        p_um: Vec2,
        frames: &[ObstacleFrame],
    ) -> Option<String> {
        let w = self.cfg.deadlock_window_s;
        if w <= 0.0 {
            return None;
        }
        match self.progress_mark {
            Some((_, s0)) if s_um < s0 + DEADLOCK_PROGRESS_UM => {}
            Some(_) | None => {
                if self.progress_mark.is_some() {
                    self.memory.clear_reversal();
                }
                self.progress_mark = Some((now_s, s_um));
                return None;
            }
        }
        let (t0, s0) = self.progress_mark?;
        let near = frames.iter().any(|o| o.obstacle.rho_um(p_um) <= o.r_h1_um);
        if now_s - t0 < w || !near {
            return None;
        }
        self.memory.reverse_side();
        self.progress_mark = Some((now_s, s0));
        Some(format!(
            "deadlock: projection advanced < {DEADLOCK_PROGRESS_UM} µm in {w} s at s = {s0:.2} \
             µm; avoidance side reversed"
        ))
    }

    #[allow(clippy::too_many_arguments)]
    fn finish_step(
        &mut self,
        now_s: f64,
        k: u64,
        p0: Vec2,
        age: f64,
        proj: Projection,
        mut dec: UpperDecision,
        rho0: &[f64],
        t_start: std::time::Instant,
    ) -> ControlStep {
        let n = self.cfg.horizon_steps;
        let mut iters = 0u32;
        let mut solve_us = 0.0;
        let mut solved: Option<SolveInfo> = None;
        let mut failure: Option<String> = None;
        for _ in 0..self.cfg.relinearizations {
            self.linearize(p0, &dec, rho0);
            self.qp.assemble(&self.data);
            match self.qp.solve() {
                Ok(info) => {
                    iters += info.iterations;
                    solve_us += info.solve_us;
                    if info.is_solved()
                        && self.qp.violation(None).0 <= ACCEPT_TOL.max(self.cfg.solver_tol * 100.0)
                    {
                        solved = Some(info);
                        self.nominal.copy_from_slice(self.qp.inputs());
                    } else {
                        failure = Some(format!("primary QP {:?}", info.status));
                        break;
                    }
                }
                Err(e) => {
                    failure = Some(format!("primary QP error: {e}"));
                    break;
                }
            }
        }
        let (status, detail) = match (solved, failure) {
            (Some(info), None) => {
                self.last_solver_soft = false;
                let st = if matches!(info.status, QpStatus::Solved) {
                    StepStatus::Solved
                } else {
                    StepStatus::AlmostSolved
                };
                self.plan.copy_from_slice(&self.nominal);
                self.plan_age = 0;
                (st, String::new())
            }
            (Some(info), Some(f)) => {
                // A later re-linearization failed: keep the last good solution.
                self.last_solver_soft = false;
                self.plan.copy_from_slice(&self.nominal);
                self.plan_age = 0;
                let st = if matches!(info.status, QpStatus::Solved) {
                    StepStatus::Solved
                } else {
                    StepStatus::AlmostSolved
                };
                (st, format!("{f} at re-linearization; kept previous pass"))
            }
            (None, f) => {
                let f = f.unwrap_or_else(|| "primary QP not solved".into());
                // 1. Shifted previous plan, if it satisfies every current constraint.
                if self.plan_valid
                    && self.plan_age + 1 < n
                    && self.qp.violation(Some(&self.shifted)).0 <= ACCEPT_TOL
                {
                    self.plan.copy_from_slice(&self.shifted);
                    self.plan_age += 1;
                    (
                        StepStatus::ShiftedPlan,
                        format!("{f}; applied shifted previous plan"),
                    )
                } else {
                    // 2. Exact-penalty retry: L1 slack on (13)/(14) of steps ≥ 1, clearance hard.
                    self.qp_soft.assemble(&self.data);
                    let failed = match self.qp_soft.solve() {
                        Ok(info) => {
                            iters += info.iterations;
                            solve_us += info.solve_us;
                            if info.is_solved() && self.qp_soft.violation(None).1 <= ACCEPT_TOL {
                                None
                            } else {
                                Some(format!("{f}; slack retry {:?}", info.status))
                            }
                        }
                        Err(e) => Some(format!("{f}; slack retry error: {e}")),
                    };
                    match failed {
                        None => {
                            self.plan.copy_from_slice(self.qp_soft.inputs());
                            self.plan_age = 0;
                            self.last_solver_soft = true;
                            (
                                StepStatus::SlackRetry,
                                format!("{f}; L1 slack retry solved"),
                            )
                        }
                        Some(reason) => {
                            // 3. Re-plan with other directions, else a safe stop.
                            match self.replan(p0, &dec, rho0, &mut iters, &mut solve_us) {
                                Some((new_dec, what)) => {
                                    dec = new_dec;
                                    self.plan.copy_from_slice(self.qp.inputs());
                                    self.plan_age = 0;
                                    self.last_solver_soft = false;
                                    (StepStatus::Replanned, format!("{reason}; {what}"))
                                }
                                None => {
                                    return self.safe_stop(
                                        k, now_s, p0, age, proj, dec, reason, iters, solve_us,
                                        t_start,
                                    );
                                }
                            }
                        }
                    }
                }
            }
        };
        // Apply the first increment of the plan.
        let mut new_inputs = [0.0; 4];
        for c in 0..4 {
            let inc = if dec.axis_on[c / 2] {
                self.plan[c].clamp(-self.data.inc_max[c], self.data.inc_max[c])
            } else {
                0.0
            };
            new_inputs[c] =
                (self.applied[c] + inc).clamp(self.data.state_min[c], self.data.state_max[c]);
        }
        self.plan_valid = true;
        let off = [!dec.axis_on[0], !dec.axis_on[1]];
        self.commit(now_s, new_inputs, dec.directions, off);
        self.stopped = false;
        let mut command = [AxisCommand {
            amplitude_v: 0.0,
            frequency_hz: 0.0,
            direction: Direction::Forward,
            stopped: false,
        }; 2];
        let mut vel = [0.0; 2];
        for h in 0..2 {
            if off[h] {
                command[h] = AxisCommand {
                    amplitude_v: self.cfg.safe_stop_amplitude_v,
                    frequency_hz: new_inputs[2 * h + 1],
                    direction: dec.directions[h],
                    stopped: true,
                };
                continue;
            }
            command[h] = AxisCommand {
                amplitude_v: new_inputs[2 * h],
                frequency_hz: new_inputs[2 * h + 1],
                direction: dec.directions[h],
                stopped: false,
            };
            vel[h] = self
                .sample(
                    h,
                    dec.directions[h],
                    new_inputs[2 * h],
                    new_inputs[2 * h + 1],
                )
                .velocity_um_s;
        }
        ControlStep {
            k,
            t_s: now_s,
            estimate_um: p0,
            measurement_age_s: age,
            projection: proj,
            velocity_um_s: vel,
            command,
            decision: dec,
            status,
            detail,
            qp_iters: iters,
            solve_us,
            step_us: t_start.elapsed().as_secs_f64() * 1e6,
            map_gain: self.gain,
        }
    }

    /// Re-plan after every QP of the failure chain failed ([`MpcConfig::infeasible_recovery`]):
    /// tries other directions d against the nearest obstacle C — the axes moving towards C
    /// reversed, then both axes away from C (a step back), then the step back on the axis with
    /// the larger |P − C| component alone — each with a fresh nominal plan. Returns the decision
    /// whose primary QP solved (its solution is in `self.qp`) and what was done.
    fn replan(
        &mut self,
        p0: Vec2,
        dec: &UpperDecision,
        rho0: &[f64],
        iters: &mut u32,
        solve_us: &mut f64,
    ) -> Option<(UpperDecision, String)> {
        if !self.cfg.infeasible_recovery {
            return None;
        }
        let (oi, _) = rho0.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
        let u = sub(p0, self.obstacles[oi].obstacle.center_um());
        let away = [Direction::from_sign(u[0]), Direction::from_sign(u[1])];
        let mut candidates: Vec<(UpperDecision, &'static str)> = Vec::with_capacity(5);
        let mut push = |c: UpperDecision, what: &'static str| {
            if c != *dec && !candidates.iter().any(|(o, _)| *o == c) {
                candidates.push((c, what));
            }
        };
        // 1. One axis turned away from C (driven if it was off), the axis that contributes
        //    least to the progress along the path first: the other keeps its direction.
        let t = self.tangent_now;
        let order = if t[0].abs() <= t[1].abs() {
            [0, 1]
        } else {
            [1, 0]
        };
        for h in order {
            if !dec.axis_on[h] || dec.directions[h] != away[h] {
                let mut c = *dec;
                c.axis_on[h] = true;
                c.directions[h] = away[h];
                push(c, "one axis turned away from the obstacle");
            }
        }
        // 2. A step back: both axes away from C; 3. the step back on the major axis alone.
        let back = UpperDecision {
            directions: away,
            axis_on: [true; 2],
            ..*dec
        };
        push(back, "step back from the obstacle");
        let major = if u[0].abs() >= u[1].abs() { 0 } else { 1 };
        let mut one = back;
        one.axis_on[1 - major] = false;
        push(one, "step back from the obstacle on one axis");
        let n = self.cfg.horizon_steps;
        for (cand, what) in candidates {
            for h in 0..2 {
                if !cand.axis_on[h] {
                    self.applied[2 * h] = self.data.state_min[2 * h];
                    self.applied[2 * h + 1] = self.data.state_min[2 * h + 1];
                }
            }
            self.data.prev_inputs = self.applied;
            for h in 0..2 {
                self.data.v_init_um_s[h] = if cand.axis_on[h] {
                    self.sample(
                        h,
                        cand.directions[h],
                        self.applied[2 * h],
                        self.applied[2 * h + 1],
                    )
                    .velocity_um_s
                } else {
                    0.0
                };
            }
            self.nominal.iter_mut().for_each(|v| *v = 0.0);
            self.linearize(p0, &cand, rho0);
            self.qp.assemble(&self.data);
            if let Ok(info) = self.qp.solve() {
                *iters += info.iterations;
                *solve_us += info.solve_us;
                if info.is_solved()
                    && self.qp.violation(None).0 <= ACCEPT_TOL.max(self.cfg.solver_tol * 100.0)
                {
                    let d = |h: usize| {
                        if !cand.axis_on[h] {
                            "0"
                        } else if cand.directions[h] == Direction::Forward {
                            "+"
                        } else {
                            "-"
                        }
                    };
                    debug_assert_eq!(self.qp.inputs().len(), 4 * n);
                    return Some((
                        cand,
                        format!("re-planned: {what}, d = ({}, {})", d(0), d(1)),
                    ));
                }
            }
        }
        None
    }

    /// Records the new drive: inputs, and the velocity segment used by the estimator. A new
    /// drive takes effect at the next period boundary, on average half a period later.
    /// `off[h]`: axis h is not driven (stopped below the dead zone).
    fn commit(&mut self, now_s: f64, inputs: [f64; 4], dirs: [Direction; 2], off: [bool; 2]) {
        let mut delays = [0.0; 2];
        for h in 0..2 {
            let latency = if self.axis_stopped[h] {
                0.0
            } else {
                0.5 / self.applied[2 * h + 1].max(1e-3)
            };
            delays[h] = latency;
            let v = if off[h] {
                0.0
            } else {
                // Segments hold the unscaled map velocity; the estimator applies the gain.
                self.model
                    .velocity_um_s(PLANE[h], dirs[h], inputs[2 * h], inputs[2 * h + 1])
            };
            let t_from = now_s + latency;
            let seg = &mut self.segments[h];
            while seg.back().is_some_and(|s| s.0 >= t_from) {
                seg.pop_back();
            }
            seg.push_back((t_from, v));
        }
        self.applied = inputs;
        self.directions = dirs;
        self.axis_stopped = off;
        self.last_commit = Some((now_s, delays));
    }

    /// The measured instants [s] (x, y) at which the stage received the drives of the last step,
    /// on a wall clock: the velocity segments of that step then start at the receipt plus the
    /// delay to the period boundary instead of at the control instant plus that delay (the
    /// compute time and the command's way to the controller are measured, not assumed; the
    /// boundary delay — half the previous period on average — stays a model, as the phase of
    /// a running sawtooth is not reported). An instant before the control instant counts as
    /// the control instant; at most once per step. In simulated time the caller does not call
    /// this (the receipt is the control instant).
    pub fn drives_received_at(&mut self, received_s: [f64; 2]) {
        let Some((t_ctrl, delays)) = self.last_commit.take() else {
            return;
        };
        for h in 0..2 {
            let from = t_ctrl + delays[h];
            let to = received_s[h].max(t_ctrl) + delays[h];
            // Later segments cannot exist (the step's commit pushed the last one), so moving the
            // last start later keeps the segments in time order.
            if let Some(last) = self.segments[h].back_mut() {
                if last.0 == from && to.is_finite() {
                    last.0 = to;
                }
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn safe_stop(
        &mut self,
        k: u64,
        now_s: f64,
        p0: Vec2,
        age: f64,
        proj: Projection,
        dec: UpperDecision,
        reason: String,
        iters: u32,
        solve_us: f64,
        t_start: std::time::Instant,
    ) -> ControlStep {
        let a = self.cfg.safe_stop_amplitude_v;
        let f = self.cfg.limits.frequency_min_hz;
        self.plan_valid = false;
        let dirs = self.directions;
        self.commit(now_s, [a, f[0], a, f[1]], dirs, [true; 2]);
        self.stopped = true;
        self.memory = AvoidanceMemory::default();
        self.switch_memory = AxisSwitchMemory::default();
        self.bypass_memory = BypassMemory::default();
        let command = [0, 1].map(|h| AxisCommand {
            amplitude_v: a,
            frequency_hz: f[h],
            direction: dirs[h],
            stopped: true,
        });
        ControlStep {
            k,
            t_s: now_s,
            estimate_um: p0,
            measurement_age_s: age,
            projection: proj,
            velocity_um_s: [0.0; 2],
            command,
            decision: UpperDecision {
                th_s: self.cfg.th_min_s,
                ..dec
            },
            status: StepStatus::SafeStop,
            detail: reason,
            qp_iters: iters,
            solve_us,
            step_us: t_start.elapsed().as_secs_f64() * 1e6,
            map_gain: self.gain,
        }
    }

    /// Writes the QP solved last (primary or slack retry) as Clarabel JSON.
    pub fn save_last_qp(&self, path: &std::path::Path) -> Result<(), MpcError> {
        if self.last_solver_soft {
            self.qp_soft.save_json(path)
        } else {
            self.qp.save_json(path)
        }
    }

    /// Sizes of the primary QP: (variables, constraints).
    pub fn qp_size(&self) -> (usize, usize) {
        (self.qp.n_variables(), self.qp.n_constraints())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device::testing::AnalyticVelocityModel;

    /// Pure floating-point tolerance of the propagated estimate [µm].
    const EST_TOL_UM: f64 = 1e-9;

    /// Controller on a line along x with both axes always driven (the paper's rule): these
    /// tests check the estimator and the map gain on both axes, which the minor-axis
    /// switch-off would leave with a stopped y axis on this path.
    fn controller(obstacles: &[Obstacle]) -> Controller {
        let cfg = MpcConfig {
            axis_switch_off: false,
            ..MpcConfig::default()
        };
        controller_with(obstacles, cfg)
    }

    fn controller_with(obstacles: &[Obstacle], cfg: MpcConfig) -> Controller {
        let path = Arc::new(Path::line([0.0, 0.0], [200.0, 0.0]).unwrap());
        let model: Arc<dyn VelocityModel> = Arc::new(AnalyticVelocityModel::paper_like());
        Controller::new(cfg, path, obstacles, model).unwrap()
    }

    #[test]
    fn minor_axis_switches_off_and_back_on_with_hysteresis() {
        // Line along x: on the path the desired y component is 0, so y is stopped (direction
        // "0") and the estimate does not move in y; x alone carries V_d.
        let mut c = controller_with(&[], MpcConfig::default());
        c.observe(SensorReading::Measured {
            position_um: [1.0, 0.0],
            timestamp_s: 0.0,
        });
        let out = c.step(0.0);
        assert_eq!(out.decision.axis_on, [true, false]);
        assert!(out.command[1].stopped && !out.command[0].stopped);
        assert!(out.command[1].amplitude_v < 10.0, "below the dead zone");
        assert_eq!(out.velocity_um_s[1], 0.0);
        assert!(
            (out.velocity_um_s[0] - 3.0).abs() < 0.3,
            "{:?}",
            out.velocity_um_s
        );
        let (p, _) = c.estimate_um(2.0).unwrap();
        assert_eq!(p[1], 0.0);
        // v_min,y at (35 V, 5 Hz): forward 1.35 µm/s, backward 1.79 µm/s; τ = 4 s.
        // Error 4 µm below the path: |w_y| = 1.0 < 0.8·1.35 = 1.08, still off (hysteresis).
        c.observe(SensorReading::Measured {
            position_um: [7.0, -4.0],
            timestamp_s: 2.0,
        });
        let out = c.step(2.0);
        assert_eq!(out.decision.axis_on, [true, false]);
        // Error 5 µm: |w_y| = 1.25 ≥ 1.08: y is driven again, forward, from the optimizer floor.
        c.observe(SensorReading::Measured {
            position_um: [13.0, -5.0],
            timestamp_s: 4.0,
        });
        let out = c.step(4.0);
        assert_eq!(out.decision.axis_on, [true, true]);
        assert_eq!(out.command[1].direction, Direction::Forward);
        assert!(!out.command[1].stopped);
        assert!((35.0..=36.0).contains(&out.command[1].amplitude_v));
        assert!(out.velocity_um_s[1] > 0.0);
        // Back near the path: |w_y| = 0.5 < 0.5·1.35 → off again.
        c.observe(SensorReading::Measured {
            position_um: [19.0, -2.0],
            timestamp_s: 6.0,
        });
        let out = c.step(6.0);
        assert_eq!(out.decision.axis_on, [true, false]);
        // The paper's rule keeps both axes driven.
        let mut c = controller(&[]);
        c.observe(SensorReading::Measured {
            position_um: [1.0, 0.0],
            timestamp_s: 0.0,
        });
        let out = c.step(0.0);
        assert_eq!(out.decision.axis_on, [true, true]);
        assert!(!out.command[1].stopped);
    }

    #[test]
    fn estimate_propagates_latest_measurement_with_commanded_velocity() {
        let mut c = controller(&[]);
        assert!(c.estimate_um(0.0).is_none());
        let out = c.step(0.0);
        assert_eq!(out.status, StepStatus::SafeStop, "no measurement yet");
        c.observe(SensorReading::Measured {
            position_um: [1.0, 2.0],
            timestamp_s: 0.5,
        });
        let out = c.step(1.0);
        assert!(matches!(
            out.status,
            StepStatus::Solved | StepStatus::AlmostSolved
        ));
        // Restart after a stop: the new drive applies at once (no period to finish).
        let v = out.velocity_um_s;
        let (p, age) = c.estimate_um(3.0).unwrap();
        assert!((age - 2.5).abs() < EST_TOL_UM);
        assert!(
            (p[0] - (1.0 + 2.0 * v[0])).abs() < EST_TOL_UM,
            "{p:?} {v:?}"
        );
        assert!((p[1] - (2.0 + 2.0 * v[1])).abs() < EST_TOL_UM);
        // A lost frame keeps the prediction; an older measurement is ignored.
        c.observe(SensorReading::Lost { timestamp_s: 2.0 });
        c.observe(SensorReading::Measured {
            position_um: [50.0, 50.0],
            timestamp_s: 0.1,
        });
        let (p2, _) = c.estimate_um(3.0).unwrap();
        assert_eq!(p, p2);
        // Inputs stay inside the optimizer bounds and (15).
        for h in 0..2 {
            let cmd = out.command[h];
            assert!(cmd.amplitude_v >= 35.0 && cmd.amplitude_v <= 80.0);
            assert!(cmd.frequency_hz >= 5.0 && cmd.frequency_hz <= 20.0);
        }
    }

    /// On a wall clock the drives take effect from their measured receipt (plus the boundary
    /// delay), not from the control instant: the estimate lags by exactly the receipt delay.
    #[test]
    fn drives_count_from_their_measured_receipt() {
        let run = |received: Option<[f64; 2]>| {
            let mut c = controller(&[]);
            c.observe(SensorReading::Measured {
                position_um: [1.0, 2.0],
                timestamp_s: 0.5,
            });
            let out = c.step(1.0);
            if let Some(r) = received {
                c.drives_received_at(r);
                // Only once per step.
                c.drives_received_at([9.0, 9.0]);
            }
            (out.velocity_um_s, c.estimate_um(3.0).unwrap().0)
        };
        let (v, assumed) = run(None);
        let (_, at_instant) = run(Some([1.0, 0.5]));
        assert_eq!(
            assumed, at_instant,
            "a receipt at (or before) the instant changes nothing"
        );
        let (_, measured) = run(Some([1.25, 1.1]));
        // Restart from rest: no boundary delay, so the drives run from 1.25 s and 1.1 s.
        assert!(
            (measured[0] - (1.0 + 1.75 * v[0])).abs() < EST_TOL_UM,
            "{measured:?}"
        );
        assert!(
            (measured[1] - (2.0 + 1.9 * v[1])).abs() < EST_TOL_UM,
            "{measured:?}"
        );
        assert!((assumed[0] - measured[0] - 0.25 * v[0]).abs() < EST_TOL_UM);
    }

    #[test]
    fn clearance_margin_covers_the_planned_speed() {
        // Near the obstacle the desired speed is capped at 1.5 µm/s, below the analytic
        // model's both-axes floor (≈ 1.9 µm/s): the plan flies faster than the cap, and with
        // `clearance_margin_plan_speed` each interval's radius grows by e·(‖v̄‖ − 1.5)·T_h.
        let obs = [Obstacle::new([100.0, 30.0], 18.0, 20.0).unwrap()];
        let rows = |on: bool| {
            let cfg = MpcConfig {
                obstacle_speed_um_s: 1.5,
                clearance_margin_plan_speed: on,
                ..MpcConfig::default()
            };
            let mut c = controller_with(&obs, cfg);
            for (k, x) in [40.0, 44.0].into_iter().enumerate() {
                let t = 2.0 * k as f64;
                c.observe(SensorReading::Measured {
                    position_um: [x, 0.0],
                    timestamp_s: t,
                });
                c.step(t);
            }
            (c.data.clear_r_um.clone(), c.nom_vel.clone(), c.data.th_s)
        };
        let (on, vel, th) = rows(true);
        let (off, _, _) = rows(false);
        let cfg = MpcConfig::default();
        let m = cfg.constraint_points_per_interval;
        let mut wider = 0;
        for (j, v) in vel.iter().enumerate() {
            let extra = cfg.clearance_model_error * (norm(*v) - 1.5).max(0.0) * th;
            for t in 0..m {
                let k = j * m + t;
                assert!(
                    (on[k] - off[k] - extra).abs() < 1e-9,
                    "row {k}: {on:?} {off:?}"
                );
                if extra > 0.0 {
                    wider += 1;
                }
            }
        }
        assert!(wider > 0, "{vel:?}");
    }

    #[test]
    fn map_gain_converges_to_the_plant_bias() {
        let mut c = controller(&[]);
        c.observe(SensorReading::Measured {
            position_um: [0.0, 0.0],
            timestamp_s: 0.0,
        });
        let out = c.step(0.0);
        // Unscaled map velocity of the command (gain is still 1).
        let v = out.velocity_um_s;
        assert_eq!(c.map_gain(), [1.0, 1.0]);
        // The plant is 20 % faster on x and 10 % slower on y than the map.
        let bias = [1.2, 0.9];
        for k in 1..=60 {
            let t = 1.3 * k as f64;
            c.observe(SensorReading::Measured {
                position_um: [bias[0] * v[0] * t, bias[1] * v[1] * t],
                timestamp_s: t,
            });
        }
        let g = c.map_gain();
        // 60 updates with α = 0.1 leave (0.9)^60 ≈ 0.2 % of the initial error.
        assert!(
            (g[0] - 1.2).abs() < 1e-3 && (g[1] - 0.9).abs() < 1e-3,
            "{g:?}"
        );
        // The estimate now propagates with the corrected velocity.
        let (p, _) = c.estimate_um(78.0 + 2.0).unwrap();
        let expect = bias[0] * v[0] * 78.0 + g[0] * v[0] * 2.0;
        assert!((p[0] - expect).abs() < 1e-6, "{p:?} vs {expect}");
    }
}
