//! Controller parameters: the paper's limits (15), the sampling-period range, the horizon and
//! the cost weights (which the paper does not give), and the robustness margins this
//! implementation adds. Every field is validated at construction with an error naming it.

use super::MpcError;
use crate::axis::{Axis, Direction};
use crate::velocity_map::{Domain, MapSet};
use serde::{Deserialize, Serialize};

/// A drive box as `a 35–80 V × f 5–20 Hz`.
fn fmt_box(b: &Domain) -> String {
    format!(
        "a {}–{} V × f {}–{} Hz",
        b.amplitude_min_v, b.amplitude_max_v, b.frequency_min_hz, b.frequency_max_hz
    )
}

/// How δ is chosen in cases 2–3 of the upper layer (§VI).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AvoidanceSide {
    /// The paper's literal rule δ = sign(PP_s·j_c): head back towards the path in the obstacle
    /// frame. With the direction fixed over the horizon this points into an obstacle that sits
    /// on the path, so the QP becomes infeasible and the controller stops safely (see
    /// docs/mpc.md); kept for comparison.
    PaperTowardPath,
    /// δ = sign((P − C)·j_c): move away from the obstacle centre on the side the tip is on
    /// (ties: the side opposite C, then +j_c), held while the avoidance lasts. Default.
    AwayFromObstacle,
}

/// Which vector gives the direction d in cases 2–3 of the upper layer (§VI).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AvoidanceDirection {
    /// The paper's literal rule: d from v_c + δ j_c, held until l_border. Past the point
    /// abeam C the avoiding axis still has to move away from the path at least at its minimum
    /// speed, so the tip swings wide (≈ 53 µm off a straight path, min ρ ≈ 28 µm; docs/mpc.md).
    PaperHeld,
    /// Before the tip is abeam C ((P − C)·v_c < 0) as the paper; from there on d from the
    /// tangent of the circle round C at the tip's angle, oriented forward on side δ:
    /// t = δ (n·j_c) v_c − δ (n·v_c) j_c with n = (P − C)/ρ. The avoiding axis then turns back
    /// towards the path as soon as the tip has passed C and the QP follows the planning circle
    /// down instead of moving away from it. Default.
    SafetyCircleTangent,
}

/// Input limits of the paper's eq. (13)–(15), per axis `[x, y]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InputLimits {
    /// |Δa| per step [V] (U_1, U_3 of (15)).
    pub max_amplitude_step_v: f64,
    /// |Δf| per step [Hz] (U_2, U_4 of (15)).
    pub max_frequency_step_hz: f64,
    pub amplitude_min_v: [f64; 2],
    pub amplitude_max_v: [f64; 2],
    pub frequency_min_hz: [f64; 2],
    pub frequency_max_hz: [f64; 2],
}

impl InputLimits {
    /// The paper's values (15): |Δa| ≤ 1 V, |Δf| ≤ 5 Hz, a_x ∈ [34, 80] V, a_y ∈ [30, 80] V,
    /// f ∈ [5, 20] Hz.
    pub const PAPER: InputLimits = InputLimits {
        max_amplitude_step_v: 1.0,
        max_frequency_step_hz: 5.0,
        amplitude_min_v: [34.0, 30.0],
        amplitude_max_v: [80.0, 80.0],
        frequency_min_hz: [5.0, 5.0],
        frequency_max_hz: [20.0, 20.0],
    };

    /// True if an applied drive of axis `h` is inside (15) (within `tol`).
    pub fn contains(&self, h: usize, amplitude_v: f64, frequency_hz: f64, tol: f64) -> bool {
        amplitude_v >= self.amplitude_min_v[h] - tol
            && amplitude_v <= self.amplitude_max_v[h] + tol
            && frequency_hz >= self.frequency_min_hz[h] - tol
            && frequency_hz <= self.frequency_max_hz[h] + tol
    }
}

impl Default for InputLimits {
    fn default() -> Self {
        InputLimits::PAPER
    }
}

/// All controller parameters. `Default` gives the values justified in docs/mpc.md.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MpcConfig {
    /// Desired speed V_d [µm/s] (paper: 3 µm/s).
    pub desired_speed_um_s: f64,
    /// Horizon N [steps]. Default 10: with T_h = 2 s it previews 20 s ≈ 60 µm at 3 µm/s, more
    /// than r_h1 = 54 µm, so an obstacle enters the horizon before the upper layer switches.
    pub horizon_steps: usize,
    /// w_1, w_2 of (12): weight of the x and y position error [1/µm²].
    pub weight_position_per_um2: [f64; 2],
    /// w_3 of (12): weight of the speed error [1/(µm/s)²]. Default 30 (feasibility study).
    pub weight_speed: f64,
    /// Small Tikhonov weights on Δa [1/V²] and Δf [1/Hz²]: the map is nearly bilinear, so many
    /// (a, f) pairs give the same velocity; this picks the smallest change and makes the QP
    /// strictly convex. Not in the paper.
    pub weight_amplitude_step_per_v2: f64,
    pub weight_frequency_step_per_hz2: f64,
    /// T_h^min, T_h^max [s] (paper: 2 s, 8 s).
    pub th_min_s: f64,
    pub th_max_s: f64,
    /// Limits (15).
    pub limits: InputLimits,
    /// Lower amplitude bound used inside the optimizer [V] per axis; must lie inside (15).
    /// Default 35 V, the velocity map's dead-zone threshold (feasibility study, DESIGN §8).
    pub optimizer_amplitude_min_v: [f64; 2],
    /// Planning radius = r_s + margin, margin = `clearance_margin_um` +
    /// `clearance_model_error` · V_d · T_h: covers one T_h of relative velocity-model error.
    pub clearance_margin_um: f64,
    pub clearance_model_error: f64,
    /// Clearance half-planes per predicted interval (at fractions 1/M … M/M of the interval);
    /// 2 bounds the chord cut between samples (at T_h = 8 s the probe moves ≈ 24 µm).
    pub constraint_points_per_interval: usize,
    /// When the estimate is already inside the planning radius, the required clearance grows
    /// from the current ρ at this rate [µm/s] instead of jumping to the planning radius.
    pub clearance_recovery_um_s: f64,
    /// Prediction → linearization → solve passes per step (≥ 1).
    pub relinearizations: usize,
    /// Exact-penalty weight of the L1 slack retry [cost per unit violation].
    pub slack_penalty: f64,
    pub avoidance_side: AvoidanceSide,
    /// Direction vector of cases 2–3 ([`AvoidanceDirection`]).
    pub avoidance_direction: AvoidanceDirection,
    /// Avoiding-axis switch-off in cases 2–3 (an addition to §VI, docs/mpc.md, upper.rs
    /// `bypass_axes`): the progress axis g is the one with the larger |v_c| component, the
    /// avoiding axis h the other. Before the tip is abeam C, h goes off (direction "0") once
    /// moving along g alone keeps every obstacle's planning radius at T_h^max plus
    /// `bypass_axis_off_margin_um`; it stays off while that ray still clears every planning
    /// radius, and past C until the direction vector's slope |d_h|/|d_g| reaches
    /// v_min,h / (`bypass_axis_on_speed_ratio` · V_d). `false`: the paper's rule, both axes driven.
    pub bypass_axis_off: bool,
    pub bypass_axis_off_margin_um: f64,
    pub bypass_axis_on_speed_ratio: f64,
    /// Projection window behind / ahead of the previous projection [µm]; the forward window is
    /// extended by 3·V_d·T_h.
    pub projection_back_um: f64,
    pub projection_forward_um: f64,
    /// Amplitude commanded by a safe stop [V] (below the ≈ 10 V dead zone).
    pub safe_stop_amplitude_v: f64,
    /// Online map-gain correction: after each measurement, the per-axis ratio of measured to
    /// map-predicted displacement since the previous measurement updates a gain factor
    /// g ← (1 − α) g + α·ratio (ratio clipped to `map_gain_range`), which scales the map in the
    /// estimator and the prediction. α = `map_gain_adaptation` (0 disables it); ratios are only
    /// taken when the predicted displacement exceeds `map_gain_min_displacement_um`.
    pub map_gain_adaptation: f64,
    pub map_gain_range: [f64; 2],
    pub map_gain_min_displacement_um: f64,
    /// Minor-axis switch-off (an addition to the paper's upper layer, docs/mpc.md): in case 1,
    /// far from every obstacle, an axis whose desired velocity component
    /// w_h = V_d·v_s,h + (PP_s)_h / `axis_off_error_time_s` is below `axis_off_ratio` times the
    /// axis' minimum speed (the map at the optimizer floor: a_min, f_min) gets direction "0":
    /// its drive is stopped below the dead zone and the lower layer holds v_h = 0 over the
    /// horizon. It is switched on again when |w_h| reaches `axis_on_ratio` times that minimum
    /// (hysteresis). Without it, an axis that should barely move still moves at ≥ v_min
    /// (≈ 2 µm/s on the fitted maps) and ‖v‖ sits above V_d on the near-straight parts.
    /// `false` gives the paper's rule (both axes always driven).
    pub axis_switch_off: bool,
    /// Off threshold |w_h| < ratio · v_min,h (dimensionless, 0 < off < on).
    pub axis_off_ratio: f64,
    /// On threshold |w_h| ≥ ratio · v_min,h (dimensionless).
    pub axis_on_ratio: f64,
    /// Time over which the position error to the path is to be closed in w_h [s].
    pub axis_off_error_time_s: f64,
    /// Width of the blend of δ in case 1 [µm] (an addition to §VI, docs/mpc.md): δ =
    /// clamp(e/b, −1, 1) with e = PP_s·j_s the signed normal offset, instead of the paper's
    /// sign(e). The direction vector v_s + δ j_s is then continuous in e: on the path d follows
    /// the tangent, and a measurement offset of a few 0.01 µm cannot flip an axis that moves
    /// along the path. 0 gives the paper's sign rule.
    pub direction_blend_um: f64,
    /// Used by `trial()`/`trials()`, not by the controller: when the velocity maps do not cover
    /// the box the controller can command ([`MpcConfig::input_box`]), shrink the limits (15)
    /// and the optimizer floor to the maps' fitted box (and say so in the log) instead of
    /// refusing the maps.
    pub fit_bounds_to_map: bool,
    /// Speed cap near obstacles [µm/s] (an addition to the paper, docs/mpc.md "Robustness"):
    /// while any obstacle is within r_h1 + N·T_h^min·V_d (cases 2–3 and the preview before
    /// them), the QP's desired speed and the reference spacing use min(V_d, this). One frame of
    /// travel then stays a few µm, comparable to r_s − r_c. 0 disables it (the paper: V_d
    /// everywhere).
    pub obstacle_speed_um_s: f64,
    /// Clearance margin from the measured uncertainty (an addition): the planning radius grows by
    /// `clearance_innovation_sigmas` · σ_inn · max(1, (age + t)/Δt_meas), with σ_inn the RMS
    /// innovation of the estimator (measured position − position predicted from the previous
    /// measurement, an exponential average over ≈ 10 frames, started at
    /// `clearance_innovation_init_um`), age the measurement's age, Δt_meas the mean interval
    /// between measurements and t the time ahead in the horizon, capped at one T_h: the
    /// constraint tightens along the first interval and stays there. The innovation holds the
    /// noise, the latency error and the velocity-model error at this speed, so the margin grows
    /// with V_d × latency. 0 disables it (the paper's fixed margin only).
    pub clearance_innovation_sigmas: f64,
    pub clearance_innovation_init_um: f64,
    /// Rejoin after a bypass (an addition to §VI): an obstacle within r_h1 keeps the tip in
    /// case 2/3 while the path at the tip's projection P_s is still inside its safety disc
    /// (ρ(P_s) < r_s), not only until l_border. On a path that bends round the obstacle (a
    /// corner next to it) the paper's l_border is crossed while the path still runs inside the
    /// disc, and case 1 then steers into it (infeasible QP, safe stops). On a straight path the
    /// two criteria coincide. `false`: the paper's γ·v_b only.
    pub rejoin_outside_safety_disc: bool,
    /// Arclength gate of case 2/3 (an addition): an obstacle within r_h1 of the tip enters
    /// case 2/3 only when its P_c lies at most r_h1 + 10 µm ahead of the tip's projection along
    /// the path. On a curved path an obstacle can be within r_h1 while the path reaches it
    /// only much later (a sinusoid's next flank); the obstacle frame (v_c, j_c) there points
    /// away from the path and the tip left it. The QP's clearance rows still hold against
    /// every obstacle. On a straight path the gate never applies. `false`: the paper's ρ ≤ r_h1.
    pub avoidance_arclength_gate: bool,
    /// Recovery from an infeasible QP (an addition): when the primary QP, the shifted plan and
    /// the slack retry all fail, the step is re-planned with other directions d before a safe
    /// stop: the axes that move towards the nearest obstacle reversed, then a step back (both
    /// axes away from it), then the step back on one axis. The first candidate whose QP solves
    /// is applied (`qp_status` `replanned`). `false`: the paper's chain ends in a safe stop.
    pub infeasible_recovery: bool,
    /// Deadlock re-plan (an addition): when the projection advanced less than 2 µm over this
    /// time [s] while an obstacle is within r_h1, the avoidance side δ is reversed (the other
    /// side of the obstacle) and T_h is T_h^max until the projection advances again. 0 disables
    /// it. Must be below the closed loop's stall window (60 s).
    pub deadlock_window_s: f64,
    /// Goal radius [µm]: the controller reports the end reached
    /// ([`crate::mpc::Controller::goal_reached`]) only with its estimate this close to the end
    /// point, so that the estimation error leaves the true tip inside the trial's 5 µm end
    /// radius. In the end approach the desired speed falls to the distance to cover in one
    /// T_h. Must be > 0; 5 µm (the loop's end radius) is the behaviour without it.
    pub goal_radius_um: f64,
    /// Projection window from the motion (an addition): the forward window of the continued
    /// projection is `projection_forward_um` + 2 × the estimate's displacement since the
    /// previous step, instead of `projection_forward_um` + 3·V_d·T_h^max (≈ 92 µm at 3 µm/s),
    /// so that a tip beside the path cannot project onto a later segment it has not reached.
    pub projection_window_from_motion: bool,
    /// Avoidance frame from the path (an addition to §VI): in cases 2–3 the frame (v, j) of the
    /// direction v + δ j, of the circle tangent, of the progress axis and of l_border is the
    /// chord from the tip's projection P_s to the point where the path next leaves every
    /// safety disc after P_c (v its unit vector, j = v turned left), instead of the Frenet
    /// frame at P_c. On a straight path the chord is v_c, so this is the paper's frame there;
    /// on a curved path (a sinusoid's steep flank, an obstacle beyond a crest) the frame at
    /// P_c points along another part of the path, and the tip was sent away from it (cases
    /// 1 and 2 alternating until the stall). Past that exit point the tangent at P_s is used.
    /// `false`: the frame at P_c (the paper).
    pub avoidance_frame_from_path: bool,
    /// Model-error margin from the planned speed (an addition): the term
    /// `clearance_model_error` · V · T_h of the planning radius uses, per predicted interval,
    /// V = max(speed near obstacles, ‖v̄‖ of the nominal plan in that interval) instead of the
    /// desired speed alone. The speed cap near obstacles is only the QP's desired speed, and
    /// the position terms can pull the tip faster (5.5 µm/s flown against a 3 µm/s cap in a
    /// case-3 period of 8 s): the margin for a relative velocity error then covers the distance
    /// actually flown. `false`: the desired speed near obstacles (before).
    pub clearance_margin_plan_speed: bool,
    /// Largest angle [°] between the progress axis and the obstacle frame's v for which
    /// `bypass_axis_off` may switch the avoiding axis off (an addition). Moving along one axis
    /// alone runs at this angle to the path: on a diagonal path (45°) the tip left the path by
    /// 40–50 µm along the axis before case 1 brought it back, and missed checkpoints. 90: any
    /// angle (the default since `bypass_axis_off_side_check`, which answers what the limit
    /// was kept for: without the check an exact ±45° path, the zig-zag of tests/trial.rs,
    /// stalls at 45° and 90°). 40° was the default before; 20° fails the CI slice; the
    /// 1000-trial campaign completes 985 at 40° without the check (docs/mpc.md).
    pub bypass_axis_off_max_angle_deg: f64,
    /// Return towards the path in case 1 (an addition to §VI): with the tip at least this far
    /// [µm] from the path (|PP_s·j_s|) after a bypass (an obstacle passed along the path, P_s
    /// beyond P_b, and every other one passed or beyond r_h1 + N·T_h^min·V_d), an axis whose component of v_s + δ j_s is below a
    /// quarter of the vector's length takes the sign of δ j_s on that axis (towards the path).
    /// With δ = ±1 the paper's vector lies 45° off the tangent: on a path heading ±45° (or
    /// ±135°) one component is ≈ 0, its sign is noise, and d = (+, −) along a −45° path sends
    /// the tip parallel to the path, 20–50 µm beside it after a bypass. 0: the paper's signs.
    pub return_toward_path_offset_um: f64,
    /// Switching radii from the planning radius (an addition to §VI): r_h1 = 3 r_c and
    /// r_h2 = 2 r_c are both moved out by max(0, R(T_h^max) + k·T_h^min·V − 2 r_c), with R the
    /// upper layer's planning radius (uncertainty margin included), V the larger of the speed
    /// near obstacles and the speed of the drive in effect and k this value. Case 3 then starts
    /// at least k control periods of travel before the planning circle; with the paper's radii
    /// a small obstacle (r_c = 10 µm, r_s = 14 µm) has r_h2 = 20 µm at or inside the planning
    /// radius, and the tip reached case 3 already inside it (campaign trial 698). 0: the
    /// paper's radii.
    pub avoidance_lead_periods: f64,
    /// Short period inside the planning radius (an addition): while the estimate is inside an
    /// obstacle's planning radius at T_h^min, T_h = T_h^min in every case. The margin for one
    /// period of model error is then spent, and case 3's T_h^max = 8 s flew up to 40 µm on
    /// the recovery rule alone (trial 698). `false`: the paper's T_h.
    pub short_period_inside_planning_radius: bool,
    /// Longest period of cases 2–3 in measurement intervals (an addition to §VI): T_h ≤
    /// max(T_h^min, k·Δt_meas) with Δt_meas the mean interval between measurements (T_h^min
    /// before two measurements). With SEM scan mode 2 (a frame every 2.4 s) case 3's
    /// T_h^max = 8 s flew three frames blind on a map whose gain error the estimator had not
    /// learnt yet (trial 537: 4 µm off the plan in one period). 0: the paper's T_h.
    pub avoidance_period_max_intervals: f64,
    /// Model-error margin over the measurement's age (an addition): the planning radius of the
    /// QP and of the upper layer grows by `clearance_model_error` · V · age, V the larger of
    /// the speed near obstacles and the speed of the drive in effect. The estimate is the
    /// measurement propagated over its age with the same map as the plan, so a relative map
    /// error acts over age + T_h, not T_h alone (trial 918: 3 µm of estimate error at
    /// 6 µm/s with a 2.7 s old frame). `false`: the term covers T_h only (the paper's margin).
    pub clearance_margin_over_age: bool,
    /// End approach past clear obstacles (an addition): in the end approach (the projection at
    /// the path's end, the tip steering to the end point) an obstacle whose planning radius
    /// R(T_h^max) the segment from the tip to the end point does not cut is not avoided by
    /// the upper layer, and the QP keeps its clearance rows for the first interval only (the
    /// one flown before the next re-plan). The drive cannot go slower than its floor speed,
    /// so the horizon predicts the tip running on past the end point (N·T_h at ≥ v_min) into
    /// discs the tip never goes near: the QP became infeasible, or case 2 steered the tip
    /// round an obstacle beside the end point (trials 253, 589, 684 stalled 4.6–16 µm from
    /// the end). `false`: every obstacle as on the way.
    pub end_approach_past_clear_obstacles: bool,
    /// Side of a cluster from the path at the start (an addition): with
    /// [`AvoidanceSide::AwayFromObstacle`], an avoidance that starts with P_s at the path's
    /// start (the start inside a widened r_h1) at an obstacle whose safety disc overlaps
    /// another's takes the side on which the path passes its centre, sgn((P_c − C)·j), not the
    /// tip's side of C in the chord frame (trial 15 went round the other side of two discs and
    /// left the path backwards). `false`: the tip's side.
    pub cluster_side_from_path_at_start: bool,
    /// Axis-off ray on the avoidance side (an addition): `bypass_axis_off` may switch the
    /// avoiding axis off only when the progress-axis ray passes the governing obstacle's
    /// centre on the remembered side δ ((q − C)·j_c has the sign of δ at the ray's point q
    /// closest to C). On a path at ≈ 45° the larger |v_c| component flips between the axes
    /// from step to step, and the axis whose ray crosses to the other side of C cleared the
    /// planning radius there too: the tip ran in line with the centre and stalled in case 3
    /// (the zig-zag of tests/trial.rs at a 45° or 90° angle limit). With the check the angle
    /// limit is no longer needed. `false`: any ray that clears.
    pub bypass_axis_off_side_check: bool,
    /// Aimed return after the last disc (an addition to §VI): in case 1 after a bypass (as for
    /// `return_toward_path_offset_um`, and at least that far from the path), d and the axes
    /// driven come from the aim w = V_d·v_s + PP_s/τ with τ this value [s] (towards the path
    /// point P_s while moving along the path at V_d), as in the minor-axis switch-off: axis h
    /// takes the sign of w_h and is switched off when |w_h| < `axis_off_ratio`·v_min,h. With
    /// both axes driven at their floor speeds the paper's d = sign(v_s + δ j_s) can run parallel
    /// to the path 14–25 µm beside it, and the references spaced at V_d along the path pull the
    /// tip along more than towards it: the checkpoints after the last disc were missed
    /// (campaign trials 446, 768). 0: off (the paper's d with the return rule above).
    pub return_aim_time_s: f64,
    /// Clarabel iteration limit and tolerances.
    pub solver_max_iter: u32,
    pub solver_tol: f64,
    /// Clarabel's iterative refinement of each KKT solve. Off by default: on these small,
    /// regularized problems it doubled the solve time without changing the trajectories
    /// (docs/mpc.md); every accepted solution is still checked against the constraints.
    pub solver_iterative_refinement: bool,
}

impl Default for MpcConfig {
    fn default() -> Self {
        MpcConfig {
            desired_speed_um_s: 3.0,
            horizon_steps: 10,
            weight_position_per_um2: [1.0, 1.0],
            weight_speed: 30.0,
            weight_amplitude_step_per_v2: 1e-3,
            weight_frequency_step_per_hz2: 1e-4,
            th_min_s: 2.0,
            th_max_s: 8.0,
            limits: InputLimits::PAPER,
            optimizer_amplitude_min_v: [35.0, 35.0],
            clearance_margin_um: 0.5,
            clearance_model_error: 0.1,
            constraint_points_per_interval: 2,
            clearance_recovery_um_s: 0.2,
            relinearizations: 1,
            slack_penalty: 1e4,
            avoidance_side: AvoidanceSide::AwayFromObstacle,
            avoidance_direction: AvoidanceDirection::SafetyCircleTangent,
            bypass_axis_off: true,
            bypass_axis_off_margin_um: 0.5,
            bypass_axis_on_speed_ratio: 2.0,
            projection_back_um: 10.0,
            projection_forward_um: 20.0,
            safe_stop_amplitude_v: 0.0,
            map_gain_adaptation: 0.1,
            map_gain_range: [0.6, 1.6],
            map_gain_min_displacement_um: 1.0,
            axis_switch_off: true,
            axis_off_ratio: 0.5,
            axis_on_ratio: 0.8,
            axis_off_error_time_s: 4.0,
            direction_blend_um: 1.0,
            fit_bounds_to_map: false,
            obstacle_speed_um_s: 3.0,
            clearance_innovation_sigmas: 2.0,
            clearance_innovation_init_um: 0.5,
            rejoin_outside_safety_disc: true,
            avoidance_arclength_gate: true,
            infeasible_recovery: true,
            deadlock_window_s: 30.0,
            goal_radius_um: 3.0,
            projection_window_from_motion: true,
            avoidance_frame_from_path: true,
            clearance_margin_plan_speed: true,
            bypass_axis_off_max_angle_deg: 90.0,
            return_toward_path_offset_um: 5.0,
            avoidance_lead_periods: 1.0,
            short_period_inside_planning_radius: true,
            avoidance_period_max_intervals: 2.0,
            clearance_margin_over_age: true,
            end_approach_past_clear_obstacles: true,
            cluster_side_from_path_at_start: true,
            bypass_axis_off_side_check: true,
            return_aim_time_s: 4.0,
            solver_max_iter: 100,
            solver_tol: 1e-7,
            solver_iterative_refinement: false,
        }
    }
}

fn range(field: &'static str, value: f64, ok: bool, allowed: String) -> Result<(), MpcError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(MpcError::OutOfRange {
            field,
            value,
            allowed,
        })
    }
}

impl MpcConfig {
    /// Checks every field; the error names the field and its allowed range.
    pub fn validate(&self) -> Result<(), MpcError> {
        let c = self;
        range(
            "desired_speed_um_s",
            c.desired_speed_um_s,
            c.desired_speed_um_s > 0.0,
            "greater than 0 µm/s".into(),
        )?;
        range(
            "horizon_steps",
            c.horizon_steps as f64,
            (1..=100).contains(&c.horizon_steps),
            "1 to 100".into(),
        )?;
        for w in c.weight_position_per_um2 {
            range("weight_position_per_um2", w, w >= 0.0, "≥ 0".into())?;
        }
        range(
            "weight_speed",
            c.weight_speed,
            c.weight_speed >= 0.0,
            "≥ 0".into(),
        )?;
        range(
            "weight_amplitude_step_per_v2",
            c.weight_amplitude_step_per_v2,
            c.weight_amplitude_step_per_v2 > 0.0,
            "greater than 0".into(),
        )?;
        range(
            "weight_frequency_step_per_hz2",
            c.weight_frequency_step_per_hz2,
            c.weight_frequency_step_per_hz2 > 0.0,
            "greater than 0".into(),
        )?;
        range(
            "th_min_s",
            c.th_min_s,
            c.th_min_s > 0.0,
            "greater than 0 s".into(),
        )?;
        range(
            "th_max_s",
            c.th_max_s,
            c.th_max_s >= c.th_min_s,
            format!("≥ th_min_s = {} s", c.th_min_s),
        )?;
        let l = &c.limits;
        range(
            "limits.max_amplitude_step_v",
            l.max_amplitude_step_v,
            l.max_amplitude_step_v > 0.0,
            "greater than 0 V".into(),
        )?;
        range(
            "limits.max_frequency_step_hz",
            l.max_frequency_step_hz,
            l.max_frequency_step_hz > 0.0,
            "greater than 0 Hz".into(),
        )?;
        for h in 0..2 {
            range(
                "limits.amplitude_min_v",
                l.amplitude_min_v[h],
                l.amplitude_min_v[h] > 0.0 && l.amplitude_min_v[h] < l.amplitude_max_v[h],
                "greater than 0 V and below amplitude_max_v".into(),
            )?;
            range(
                "limits.amplitude_max_v",
                l.amplitude_max_v[h],
                l.amplitude_max_v[h] <= crate::plant::MAX_AMPLITUDE_V,
                format!("at most {} V", crate::plant::MAX_AMPLITUDE_V),
            )?;
            range(
                "limits.frequency_min_hz",
                l.frequency_min_hz[h],
                l.frequency_min_hz[h] > 0.0 && l.frequency_min_hz[h] < l.frequency_max_hz[h],
                "greater than 0 Hz and below frequency_max_hz".into(),
            )?;
            range(
                "limits.frequency_max_hz",
                l.frequency_max_hz[h],
                l.frequency_max_hz[h] > 0.0,
                "greater than 0 Hz".into(),
            )?;
            range(
                "optimizer_amplitude_min_v",
                c.optimizer_amplitude_min_v[h],
                c.optimizer_amplitude_min_v[h] >= l.amplitude_min_v[h]
                    && c.optimizer_amplitude_min_v[h] < l.amplitude_max_v[h],
                format!(
                    "inside (15): {} to below {} V",
                    l.amplitude_min_v[h], l.amplitude_max_v[h]
                ),
            )?;
        }
        range(
            "clearance_margin_um",
            c.clearance_margin_um,
            c.clearance_margin_um >= 0.0,
            "≥ 0 µm".into(),
        )?;
        range(
            "clearance_model_error",
            c.clearance_model_error,
            (0.0..=1.0).contains(&c.clearance_model_error),
            "0 to 1".into(),
        )?;
        range(
            "constraint_points_per_interval",
            c.constraint_points_per_interval as f64,
            (1..=8).contains(&c.constraint_points_per_interval),
            "1 to 8".into(),
        )?;
        range(
            "clearance_recovery_um_s",
            c.clearance_recovery_um_s,
            c.clearance_recovery_um_s >= 0.0,
            "≥ 0 µm/s".into(),
        )?;
        range(
            "relinearizations",
            c.relinearizations as f64,
            (1..=10).contains(&c.relinearizations),
            "1 to 10".into(),
        )?;
        range(
            "slack_penalty",
            c.slack_penalty,
            c.slack_penalty > 0.0,
            "greater than 0".into(),
        )?;
        range(
            "projection_back_um",
            c.projection_back_um,
            c.projection_back_um >= 0.0,
            "≥ 0 µm".into(),
        )?;
        range(
            "projection_forward_um",
            c.projection_forward_um,
            c.projection_forward_um > 0.0,
            "greater than 0 µm".into(),
        )?;
        range(
            "safe_stop_amplitude_v",
            c.safe_stop_amplitude_v,
            (0.0..10.0).contains(&c.safe_stop_amplitude_v),
            "0 to below the 10 V dead zone".into(),
        )?;
        range(
            "map_gain_adaptation",
            c.map_gain_adaptation,
            (0.0..1.0).contains(&c.map_gain_adaptation),
            "0 to below 1".into(),
        )?;
        range(
            "map_gain_range",
            c.map_gain_range[0],
            c.map_gain_range[0] > 0.0 && c.map_gain_range[0] <= 1.0 && c.map_gain_range[1] >= 1.0,
            "[lo, hi] with 0 < lo ≤ 1 ≤ hi".into(),
        )?;
        range(
            "map_gain_min_displacement_um",
            c.map_gain_min_displacement_um,
            c.map_gain_min_displacement_um > 0.0,
            "greater than 0 µm".into(),
        )?;
        range(
            "axis_off_ratio",
            c.axis_off_ratio,
            c.axis_off_ratio > 0.0 && c.axis_off_ratio < c.axis_on_ratio,
            format!(
                "greater than 0 and below axis_on_ratio = {}",
                c.axis_on_ratio
            ),
        )?;
        range(
            "axis_on_ratio",
            c.axis_on_ratio,
            c.axis_on_ratio > 0.0 && c.axis_on_ratio <= 10.0,
            "greater than 0 and at most 10".into(),
        )?;
        range(
            "axis_off_error_time_s",
            c.axis_off_error_time_s,
            c.axis_off_error_time_s > 0.0,
            "greater than 0 s".into(),
        )?;
        range(
            "bypass_axis_off_margin_um",
            c.bypass_axis_off_margin_um,
            c.bypass_axis_off_margin_um >= 0.0 && c.bypass_axis_off_margin_um <= 20.0,
            "between 0 and 20 µm".into(),
        )?;
        range(
            "bypass_axis_on_speed_ratio",
            c.bypass_axis_on_speed_ratio,
            c.bypass_axis_on_speed_ratio > 0.0 && c.bypass_axis_on_speed_ratio <= 10.0,
            "greater than 0 and at most 10".into(),
        )?;
        range(
            "direction_blend_um",
            c.direction_blend_um,
            (0.0..=100.0).contains(&c.direction_blend_um),
            "0 to 100 µm".into(),
        )?;
        range(
            "obstacle_speed_um_s",
            c.obstacle_speed_um_s,
            c.obstacle_speed_um_s >= 0.0,
            "≥ 0 µm/s (0: no cap)".into(),
        )?;
        range(
            "clearance_innovation_sigmas",
            c.clearance_innovation_sigmas,
            (0.0..=10.0).contains(&c.clearance_innovation_sigmas),
            "0 to 10".into(),
        )?;
        range(
            "clearance_innovation_init_um",
            c.clearance_innovation_init_um,
            (0.0..=20.0).contains(&c.clearance_innovation_init_um),
            "0 to 20 µm".into(),
        )?;
        range(
            "deadlock_window_s",
            c.deadlock_window_s,
            (0.0..60.0).contains(&c.deadlock_window_s),
            "0 (off) to below the 60 s stall window".into(),
        )?;
        range(
            "bypass_axis_off_max_angle_deg",
            c.bypass_axis_off_max_angle_deg,
            (0.0..=90.0).contains(&c.bypass_axis_off_max_angle_deg),
            "0 to 90°".into(),
        )?;
        range(
            "return_toward_path_offset_um",
            c.return_toward_path_offset_um,
            c.return_toward_path_offset_um >= 0.0,
            "≥ 0 µm (0: off)".into(),
        )?;
        range(
            "return_aim_time_s",
            c.return_aim_time_s,
            (0.0..=100.0).contains(&c.return_aim_time_s),
            "0 (off) to 100 s".into(),
        )?;
        range(
            "avoidance_lead_periods",
            c.avoidance_lead_periods,
            (0.0..=20.0).contains(&c.avoidance_lead_periods),
            "0 (the paper's radii) to 20".into(),
        )?;
        range(
            "avoidance_period_max_intervals",
            c.avoidance_period_max_intervals,
            (0.0..=100.0).contains(&c.avoidance_period_max_intervals),
            "0 (the paper's T_h) to 100".into(),
        )?;
        range(
            "goal_radius_um",
            c.goal_radius_um,
            c.goal_radius_um > 0.0 && c.goal_radius_um <= 100.0,
            "greater than 0 and at most 100 µm".into(),
        )?;
        range(
            "solver_max_iter",
            c.solver_max_iter as f64,
            c.solver_max_iter >= 5,
            "at least 5".into(),
        )?;
        range(
            "solver_tol",
            c.solver_tol,
            c.solver_tol > 0.0 && c.solver_tol < 1e-2,
            "between 0 and 1e-2".into(),
        )?;
        Ok(())
    }

    /// The drive box the controller can command on axis `h` (0 = x, 1 = y): amplitude from the
    /// optimizer floor to the upper bound of (15), frequency over (15). A velocity map of each
    /// direction of the axis must cover it.
    pub fn input_box(&self, h: usize) -> Domain {
        let l = &self.limits;
        Domain {
            amplitude_min_v: self.optimizer_amplitude_min_v[h],
            amplitude_max_v: l.amplitude_max_v[h],
            frequency_min_hz: l.frequency_min_hz[h],
            frequency_max_hz: l.frequency_max_hz[h],
        }
    }

    /// Checks that `maps` has a map for both directions of x and y whose fitted box covers
    /// [`MpcConfig::input_box`] (paper eq. 15 with the optimizer floor). The error names the
    /// axis and direction, the map's box and the needed box.
    pub fn check_map_coverage(&self, maps: &MapSet) -> Result<(), MpcError> {
        for (h, axis) in Axis::PLANE.into_iter().enumerate() {
            let need = self.input_box(h);
            for d in Direction::BOTH {
                let Some(m) = maps.get(axis, d) else {
                    return Err(MpcError::MapCoverage(format!(
                        "no velocity map for {} {}: the controller drives both axes in both \
                         directions over {}",
                        axis.as_str(),
                        d.as_str(),
                        fmt_box(&need)
                    )));
                };
                let have = m.domain();
                let tol = 1e-9;
                if have.amplitude_min_v > need.amplitude_min_v + tol
                    || have.amplitude_max_v < need.amplitude_max_v - tol
                    || have.frequency_min_hz > need.frequency_min_hz + tol
                    || have.frequency_max_hz < need.frequency_max_hz - tol
                {
                    return Err(MpcError::MapCoverage(format!(
                        "the {} {} map is fitted on {} but the controller's input box (15) is \
                         {}; fit the map on a box that covers it, or set \
                         `fit_bounds_to_map: true` in `controller` to shrink the controller's \
                         bounds to the map",
                        axis.as_str(),
                        d.as_str(),
                        fmt_box(have),
                        fmt_box(&need)
                    )));
                }
            }
        }
        Ok(())
    }

    /// Shrinks the limits (15) and the optimizer floor of each axis to the intersection of
    /// the fitted boxes of its two maps ([`MpcConfig::fit_bounds_to_map`]). Returns one line
    /// per axis whose bounds changed, for the log. Errors when a map is missing or the
    /// intersection leaves no drive range.
    pub fn fit_bounds_to_maps(&mut self, maps: &MapSet) -> Result<Vec<String>, MpcError> {
        let mut notes = Vec::new();
        for (h, axis) in Axis::PLANE.into_iter().enumerate() {
            let need = self.input_box(h);
            let mut b = need;
            for d in Direction::BOTH {
                let m = maps.get(axis, d).ok_or_else(|| {
                    MpcError::MapCoverage(format!(
                        "no velocity map for {} {}: the controller drives both axes in both \
                         directions",
                        axis.as_str(),
                        d.as_str()
                    ))
                })?;
                let have = m.domain();
                b.amplitude_min_v = b.amplitude_min_v.max(have.amplitude_min_v);
                b.amplitude_max_v = b.amplitude_max_v.min(have.amplitude_max_v);
                b.frequency_min_hz = b.frequency_min_hz.max(have.frequency_min_hz);
                b.frequency_max_hz = b.frequency_max_hz.min(have.frequency_max_hz);
            }
            if b.amplitude_min_v >= b.amplitude_max_v || b.frequency_min_hz >= b.frequency_max_hz {
                return Err(MpcError::MapCoverage(format!(
                    "the {} maps' fitted boxes and the controller's input box {} leave no drive \
                     range ({})",
                    axis.as_str(),
                    fmt_box(&need),
                    fmt_box(&b)
                )));
            }
            if b != need {
                self.optimizer_amplitude_min_v[h] = b.amplitude_min_v;
                let l = &mut self.limits;
                l.amplitude_min_v[h] = l.amplitude_min_v[h].min(b.amplitude_min_v);
                l.amplitude_max_v[h] = b.amplitude_max_v;
                l.frequency_min_hz[h] = b.frequency_min_hz;
                l.frequency_max_hz[h] = b.frequency_max_hz;
                notes.push(format!(
                    "controller bounds of {} shrunk to the maps' box: {} (was {})",
                    axis.as_str(),
                    fmt_box(&b),
                    fmt_box(&need)
                ));
            }
        }
        self.validate()?;
        Ok(notes)
    }

    /// Planning radius for an obstacle of safety radius r_s at sampling period T_h [µm], with
    /// the speed in effect near obstacles ([`MpcConfig::near_obstacle_speed_um_s`]).
    pub fn planning_radius_um(&self, r_s_um: f64, th_s: f64) -> f64 {
        r_s_um
            + self.clearance_margin_um
            + self.clearance_model_error * self.near_obstacle_speed_um_s() * th_s
    }

    /// Switching radii (r_h1, r_h2) of obstacle `o` [µm] at the flown speed `speed_um_s`
    /// ([`MpcConfig::avoidance_lead_periods`]).
    pub fn switching_radii_um(&self, o: &crate::geometry::Obstacle, speed_um_s: f64) -> (f64, f64) {
        let (r1, r2) = (o.r_h1_um(), o.r_h2_um());
        if self.avoidance_lead_periods <= 0.0 {
            return (r1, r2);
        }
        // §VI r_h1 = 3 r_c, r_h2 = 2 r_c, shifted so that r_h2 ≥ R(T_h^max) + k·T_h^min·V.
        let v = speed_um_s.max(self.near_obstacle_speed_um_s());
        let lead = self.avoidance_lead_periods * self.th_min_s * v;
        let shift = (self.planning_radius_um(o.r_s_um(), self.th_max_s) + lead - r2).max(0.0);
        (r1 + shift, r2 + shift)
    }

    /// The desired speed near obstacles: min(V_d, `obstacle_speed_um_s`), or V_d without a cap.
    pub fn near_obstacle_speed_um_s(&self) -> f64 {
        if self.obstacle_speed_um_s > 0.0 {
            self.desired_speed_um_s.min(self.obstacle_speed_um_s)
        } else {
            self.desired_speed_um_s
        }
    }

    /// The paper's literal controller: every addition of this implementation off (sign rule in
    /// case 1, δ towards the path, direction held until l_border, both axes always driven, no
    /// speed cap, fixed margin, no rejoin rule, no re-plan, pure map, wide projection window,
    /// the obstacle frame at P_c, the paper's signs in case 1). The goal radius stays at the
    /// loop's 5 µm.
    pub fn paper_literal() -> MpcConfig {
        MpcConfig {
            avoidance_side: AvoidanceSide::PaperTowardPath,
            avoidance_direction: AvoidanceDirection::PaperHeld,
            bypass_axis_off: false,
            axis_switch_off: false,
            direction_blend_um: 0.0,
            map_gain_adaptation: 0.0,
            ..MpcConfig::default().without_robustness()
        }
    }

    /// These defaults without the robustness additions of issue 13 (speed cap, innovation
    /// margin, rejoin rule, re-plan on infeasibility, deadlock re-plan, goal radius, projection
    /// window from the motion, avoidance frame from the path, margin from the planned speed,
    /// axis-off angle limit, return towards the path, switching radii from the planning radius,
    /// short period inside the planning radius, period cap in measurement intervals, margin
    /// over the measurement's age, end approach past clear obstacles, side of a cluster from
    /// the path at the start, aimed return after the last disc): the controller as it was
    /// before them.
    pub fn without_robustness(self) -> MpcConfig {
        MpcConfig {
            obstacle_speed_um_s: 0.0,
            clearance_innovation_sigmas: 0.0,
            rejoin_outside_safety_disc: false,
            avoidance_arclength_gate: false,
            infeasible_recovery: false,
            deadlock_window_s: 0.0,
            goal_radius_um: 5.0,
            projection_window_from_motion: false,
            avoidance_frame_from_path: false,
            clearance_margin_plan_speed: false,
            bypass_axis_off_max_angle_deg: 90.0,
            return_toward_path_offset_um: 0.0,
            avoidance_lead_periods: 0.0,
            short_period_inside_planning_radius: false,
            avoidance_period_max_intervals: 0.0,
            clearance_margin_over_age: false,
            end_approach_past_clear_obstacles: false,
            cluster_side_from_path_at_start: false,
            bypass_axis_off_side_check: false,
            return_aim_time_s: 0.0,
            ..self
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn switching_radii_move_out_with_the_planning_radius_and_speed() {
        let cfg = MpcConfig::default();
        // The paper's obstacle (r_c 18, r_s 20 µm): R(8 s) + 1·2 s·3 µm/s = 28.9 < 2 r_c = 36,
        // so the paper's radii are kept.
        let paper = crate::geometry::Obstacle::new([0.0, 0.0], 18.0, 20.0).unwrap();
        assert_eq!(cfg.switching_radii_um(&paper, 3.0), (54.0, 36.0));
        // A small obstacle (r_c 10, r_s 14 µm) flown at 5 µm/s: R = 14 + 0.5 + 0.1·3·8 = 16.9,
        // lead 1·2·5 = 10, so r_h2 = 26.9 (not 20) and r_h1 = r_h2 + r_c.
        let small = crate::geometry::Obstacle::new([0.0, 0.0], 10.0, 14.0).unwrap();
        let (r1, r2) = cfg.switching_radii_um(&small, 5.0);
        assert!(
            (r2 - 26.9).abs() < 1e-9 && (r1 - 36.9).abs() < 1e-9,
            "{r1} {r2}"
        );
        // Below the near-obstacle speed the lead uses that speed (3 µm/s).
        let (_, r2) = cfg.switching_radii_um(&small, 1.0);
        assert!((r2 - 22.9).abs() < 1e-9, "{r2}");
        let old = MpcConfig::default().without_robustness();
        assert_eq!(old.switching_radii_um(&small, 5.0), (30.0, 20.0));
    }

    #[test]
    fn default_is_valid_and_errors_name_fields() {
        MpcConfig::default().validate().unwrap();
        let c = MpcConfig {
            optimizer_amplitude_min_v: [33.0, 35.0],
            ..MpcConfig::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("optimizer_amplitude_min_v = 33"), "{e}");
        let c = MpcConfig {
            horizon_steps: 0,
            ..MpcConfig::default()
        };
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("horizon_steps"));
    }
}
