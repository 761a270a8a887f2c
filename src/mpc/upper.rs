//! Upper layer of the two-layer scheme (paper §VI): from the tip position, its Frenet frame on
//! the path and the obstacles, choose the motion direction d = (d_x, d_y) (which velocity maps
//! the lower layer uses) and the sampling period T_h.
//!
//! In case 1 the direction vector v_s + δ j_s is continuous in the normal offset (δ blended
//! over `direction_blend_um`), so measurement noise on the path cannot flip an axis that moves
//! along it.
//!
//! With the rejoin rule an obstacle keeps the tip in case 2/3 while the path at its projection
//! is still inside the safety disc, and the circle tangent is oriented along the path there,
//! so a bypass round a corner rejoins the path after the disc, in order.
//!
//! After the last disc (case 1 after a bypass, the tip off the path) d and the driven axes can
//! be aimed at the path ahead ([`Situation::aim_return`]) instead of the paper's v_s + δ j_s.
//!
//! Several obstacles: the governing obstacle is the one in case 2/3 (ρ ≤ r_h1 and γ·v_b > 0)
//! with the smallest ρ; the chosen avoidance side is remembered while any obstacle keeps the
//! tip in case 2/3, so that overlapping safety discs are bypassed on one side instead of
//! being weaved between (which the paper excludes and which could deadlock).

use super::config::{AvoidanceDirection, AvoidanceSide, MpcConfig};
use crate::axis::Direction;
use crate::geometry::path::{add, dot, left_normal, norm, scale, sub, FrenetFrame, Vec2};
use crate::geometry::{ObstacleFrame, Path};

/// Which of the paper's three cases applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Case {
    /// Low collision risk: follow the path frame (v_s, j_s), T_h = T_h^min.
    One = 1,
    /// r_h2 < ρ ≤ r_h1 before l_border: obstacle frame (v_c, j_c), T_h interpolated.
    Two = 2,
    /// ρ ≤ r_h2 before l_border: obstacle frame, T_h = T_h^max.
    Three = 3,
}

impl Case {
    pub fn number(self) -> u8 {
        self as u8
    }
}

/// Output of the upper layer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UpperDecision {
    pub case: Case,
    /// (d_x, d_y): the paper's signs of v + δ j.
    pub directions: [Direction; 2],
    /// Per axis: driven (`true`) or switched off, the direction "0" of [`Situation::switch_axes`]
    /// (drive stopped below the dead zone, v_h = 0 over the horizon). The paper always drives
    /// both axes; `decide` returns both on.
    pub axis_on: [bool; 2],
    /// The vector v + δ j whose component signs gave d.
    pub direction_vector: Vec2,
    pub delta: f64,
    pub th_s: f64,
    /// Index of the governing obstacle (cases 2–3).
    pub obstacle: Option<usize>,
    /// ρ to the governing obstacle, or to the nearest obstacle in case 1 [µm]; NaN without
    /// obstacles.
    pub rho_um: f64,
}

/// What the upper layer sees at one control step: the controller's configuration, the
/// (estimated) tip p, the Frenet frame at its projection P_s, and the obstacles' frames (those
/// still on the way). The rules of this layer are its methods.
#[derive(Debug, Clone, Copy)]
pub struct Situation<'a> {
    pub cfg: &'a MpcConfig,
    pub p_um: Vec2,
    pub frame_s: &'a FrenetFrame,
    pub obstacles: &'a [ObstacleFrame],
}

impl<'a> Situation<'a> {
    pub fn new(
        cfg: &'a MpcConfig,
        p_um: Vec2,
        frame_s: &'a FrenetFrame,
        obstacles: &'a [ObstacleFrame],
    ) -> Self {
        Situation {
            cfg,
            p_um,
            frame_s,
            obstacles,
        }
    }
}

/// Avoidance side remembered across control steps.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct AvoidanceMemory {
    /// (δ, j_c it refers to) while an avoidance is in progress.
    side: Option<(f64, Vec2)>,
    /// Deadlock re-plan in effect: a new avoidance starts on the side opposite the rule's.
    reversed: bool,
}

impl AvoidanceMemory {
    /// Deadlock re-plan: reverses the remembered side (the other side of the obstacle), and
    /// makes an avoidance that starts later take the other side too, until [`Self::clear_reversal`].
    pub fn reverse_side(&mut self) {
        if let Some((d, _)) = &mut self.side {
            *d = -*d;
        }
        self.reversed = !self.reversed;
    }

    /// Progress resumed: sides are chosen by the rule again.
    pub fn clear_reversal(&mut self) {
        self.reversed = false;
    }
}

/// Component of v_s + δ j_s, relative to its length, below which an axis returns towards the
/// path ([`MpcConfig::return_toward_path_offset_um`]).
const RETURN_COMPONENT_RATIO: f64 = 0.25;

/// sign with sign(0) = +1 (the paper's sign is only used to pick a side).
fn sgn(v: f64) -> f64 {
    if v < 0.0 {
        -1.0
    } else {
        1.0
    }
}

/// δ of case 1 for the signed normal offset e = PP_s·j_s [µm]: the paper's sign(e) when
/// `direction_blend_um` is 0, else clamp(e/b, −1, 1), continuous in e.
fn case_one_delta(cfg: &MpcConfig, e_um: f64) -> f64 {
    let b = cfg.direction_blend_um;
    if b > 0.0 {
        (e_um / b).clamp(-1.0, 1.0)
    } else {
        sgn(e_um)
    }
}

impl Situation<'_> {
    /// The paper's cases 1–3. `p` is the (estimated) tip, `frame_s` the Frenet frame at its
    /// projection P_s.
    pub fn decide(&self, memory: &mut AvoidanceMemory) -> UpperDecision {
        let Situation {
            cfg,
            p_um,
            frame_s,
            obstacles,
        } = *self;
        let pp_s = sub(frame_s.origin_um, p_um);
        let mut nearest = f64::NAN;
        let mut governing: Option<(usize, f64)> = None;
        for (i, o) in obstacles.iter().enumerate() {
            let rho = o.obstacle.rho_um(p_um);
            if nearest.is_nan() || rho < nearest {
                nearest = rho;
            }
            // Case 2/3 condition: ρ ≤ r_h1 and γ·v_b > 0 (or, with the rejoin rule, P_s inside
            // the safety disc).
            if self.in_avoidance(o) && governing.is_none_or(|(_, r)| rho < r) {
                governing = Some((i, rho));
            }
        }
        let Some((oi, rho)) = governing else {
            // Case 1: δ = sign(PP_s·j_s) (paper), here blended over `direction_blend_um` so that
            // v_s + δ j_s is continuous in the normal offset; d from it, T_h = T_h^min.
            memory.side = None;
            let e = dot(pp_s, frame_s.normal);
            let delta = case_one_delta(cfg, e);
            let dv = add(frame_s.tangent, scale(frame_s.normal, delta));
            let mut directions = [Direction::from_sign(dv[0]), Direction::from_sign(dv[1])];
            if cfg.return_toward_path_offset_um > 0.0
                && e.abs() >= cfg.return_toward_path_offset_um
                && self.after_bypass()
            {
                // Far from the path after the obstacles: an axis that v_s + δ j_s barely uses
                // moves towards the path.
                for h in 0..2 {
                    if dv[h].abs() < RETURN_COMPONENT_RATIO * norm(dv) {
                        directions[h] = Direction::from_sign(delta * frame_s.normal[h]);
                    }
                }
            }
            return UpperDecision {
                case: Case::One,
                directions,
                axis_on: [true; 2],
                direction_vector: dv,
                delta,
                th_s: cfg.th_min_s,
                obstacle: None,
                rho_um: nearest,
            };
        };
        let o = &obstacles[oi];
        let (v_c, j_c) = (o.frame_c.tangent, o.frame_c.normal);
        let (r1, r2) = (o.r_h1_um, o.r_h2_um);
        let delta = match cfg.avoidance_side {
            AvoidanceSide::PaperTowardPath => sgn(dot(pp_s, j_c)),
            AvoidanceSide::AwayFromObstacle => match memory.side {
                // Keep the side chosen at the start of this avoidance (re-expressed in this j_c).
                Some((d, j_prev)) => {
                    let d = d * sgn(dot(j_prev, j_c));
                    if cfg.avoidance_frame_from_path {
                        // The frame turns with P_s: keep the side relative to the latest j.
                        memory.side = Some((d, j_c));
                    }
                    d
                }
                None => {
                    let c = o.obstacle.center_um();
                    let path_side = dot(sub(o.frame_c.origin_um, c), j_c);
                    let lateral = if cfg.cluster_side_from_path_at_start
                        && frame_s.s_um <= START_SIDE_MAX_UM
                        && path_side.abs() >= START_SIDE_MIN_UM
                        && in_cluster(o, obstacles)
                    {
                        // At the path's start beside a cluster: the side on which the path passes C.
                        path_side
                    } else {
                        dot(sub(p_um, c), j_c)
                    };
                    let d = if lateral.abs() > 1e-9 {
                        sgn(lateral)
                    } else {
                        // Tip exactly in line with C: go to the side of the path opposite C.
                        -sgn(dot(sub(c, o.frame_c.origin_um), j_c) - 1e-12)
                    };
                    let d = if memory.reversed { -d } else { d };
                    memory.side = Some((d, j_c));
                    d
                }
            },
        };
        let dv = match cfg.avoidance_direction {
            AvoidanceDirection::SafetyCircleTangent => {
                { self.circle_tangent(delta, j_c) }
                    // The paper's v_c + δ j_c until the tip is abeam every obstacle in case 2/3.
                    .unwrap_or(add(v_c, scale(j_c, delta)))
            }
            AvoidanceDirection::PaperHeld => add(v_c, scale(j_c, delta)),
        };
        let (case, th_s) = if rho > r2 {
            // Case 2: T_h = T_min + (T_max − T_min)/(r_h1 − r_h2)·(r_h1 − ρ).
            (
                Case::Two,
                cfg.th_min_s + (cfg.th_max_s - cfg.th_min_s) / (r1 - r2) * (r1 - rho),
            )
        } else {
            (Case::Three, cfg.th_max_s)
        };
        debug_assert!(norm(dv) > 0.0);
        UpperDecision {
            case,
            directions: [Direction::from_sign(dv[0]), Direction::from_sign(dv[1])],
            axis_on: [true; 2],
            direction_vector: dv,
            delta,
            th_s,
            obstacle: Some(oi),
            rho_um: rho,
        }
    }

    /// After a bypass: an obstacle passed along the path (P_s beyond P_b) and every other one
    /// passed or beyond r_h1 plus the horizon's preview N·T_h^min·V_d (a return across the path
    /// before an obstacle re-enters case 2 at the same place makes the two alternate; on a path
    /// without obstacles the paper's signs are kept).
    fn after_bypass(&self) -> bool {
        let Situation {
            cfg,
            p_um,
            frame_s,
            obstacles,
        } = *self;
        let preview_um = cfg.horizon_steps as f64 * cfg.th_min_s * cfg.desired_speed_um_s;
        let passed = |o: &ObstacleFrame| o.s_b_um.is_some_and(|s_b| frame_s.s_um >= s_b);
        obstacles.iter().any(passed)
            && obstacles
                .iter()
                .all(|o| passed(o) || o.obstacle.rho_um(p_um) > o.r_h1_um + preview_um)
    }

    /// The aim w = V_d·v_s + PP_s/τ [µm/s] (along the path at V_d, closing the offset to P_s in
    /// `tau_s`) and each axis' relative demand |w_h| / v_min,h, v_min,h the axis' slowest driven
    /// speed in the direction of w_h (`v_min_um_s[h][0]` forward, `[1]` backward).
    fn aim_demand(&self, tau_s: f64, v_min_um_s: [[f64; 2]; 2]) -> (Vec2, [f64; 2]) {
        let Situation {
            cfg, p_um, frame_s, ..
        } = *self;
        let pp_s = sub(frame_s.origin_um, p_um);
        let w = add(
            scale(frame_s.tangent, cfg.desired_speed_um_s),
            scale(pp_s, 1.0 / tau_s),
        );
        let rel = [0, 1].map(|h| w[h].abs() / v_min_um_s[h][if w[h] < 0.0 { 1 } else { 0 }]);
        (w, rel)
    }

    /// Aimed return after the last disc ([`MpcConfig::return_aim_time_s`], an addition to §VI):
    /// in case 1 after a bypass with the tip at least `return_toward_path_offset_um` off the path,
    /// d and the driven axes come from w = V_d·v_s + PP_s/τ (along the path at V_d, closing the
    /// offset to P_s in τ), as in [`Situation::switch_axes`]: axis h takes the sign of w_h and is off when
    /// |w_h| < `axis_off_ratio`·v_min,h (at least one axis stays on). The paper's v_s + δ j_s
    /// lies 45° off the tangent, and with both axes at their floor speeds the tip can run parallel
    /// to the path beside it. `v_min_um_s[h][0]` forward, `[1]` backward, as in [`Situation::switch_axes`].
    /// Returns whether the aim was applied.
    pub fn aim_return(&self, dec: &mut UpperDecision, v_min_um_s: [[f64; 2]; 2]) -> bool {
        let Situation {
            cfg, p_um, frame_s, ..
        } = *self;
        let pp_s = sub(frame_s.origin_um, p_um);
        let e = dot(pp_s, frame_s.normal);
        if cfg.return_aim_time_s <= 0.0
            || cfg.return_toward_path_offset_um <= 0.0
            || dec.case != Case::One
            || e.abs() < cfg.return_toward_path_offset_um
            || !self.after_bypass()
        {
            return false;
        }
        let (w, rel) = self.aim_demand(cfg.return_aim_time_s, v_min_um_s);
        let mut on = [rel[0] >= cfg.axis_off_ratio, rel[1] >= cfg.axis_off_ratio];
        if !on[0] && !on[1] {
            // Never both off: keep the axis with the larger relative demand.
            on[if rel[0] >= rel[1] { 0 } else { 1 }] = true;
        }
        dec.directions = [Direction::from_sign(w[0]), Direction::from_sign(w[1])];
        dec.axis_on = on;
        dec.direction_vector = w;
        true
    }

    /// Whether obstacle `o` is in case 2/3 at `p` with the frame `frame_s` at its projection P_s:
    /// ρ ≤ r_h1 and γ·v_b > 0 (§VI), or, with [`MpcConfig::rejoin_outside_safety_disc`], ρ ≤ r_h1
    /// and P_s still inside the safety disc (the path has not left it yet, so case 1 would steer
    /// into it). With [`MpcConfig::avoidance_arclength_gate`] an obstacle whose P_c lies more than
    /// r_h1 + 10 µm ahead of P_s along the path is not in case 2/3 yet.
    fn in_avoidance(&self, o: &ObstacleFrame) -> bool {
        let Situation {
            cfg, p_um, frame_s, ..
        } = *self;
        let r_h1 = o.r_h1_um;
        o.obstacle.rho_um(p_um) <= r_h1
            && (!cfg.avoidance_arclength_gate
                || o.frame_c.s_um - frame_s.s_um <= r_h1 + ARCLENGTH_GATE_SLACK_UM)
            && (o.gamma_dot_vb_um(p_um) > 0.0
                || (cfg.rejoin_outside_safety_disc
                    && o.obstacle.rho_um(frame_s.origin_um) < o.obstacle.r_s_um()))
    }
}

/// Largest arclength of P_s [µm] at which an avoidance counts as starting at the path's start,
/// and least offset of P_c from C across the frame [µm], for
/// [`MpcConfig::cluster_side_from_path_at_start`].
const START_SIDE_MAX_UM: f64 = 1.0;
const START_SIDE_MIN_UM: f64 = 1.0;

/// Whether the safety disc of `o` overlaps that of another obstacle.
fn in_cluster(o: &ObstacleFrame, obstacles: &[ObstacleFrame]) -> bool {
    let c = o.obstacle.center_um();
    obstacles.iter().any(|q| {
        let d = norm(sub(q.obstacle.center_um(), c));
        d > 0.0 && d < o.obstacle.r_s_um() + q.obstacle.r_s_um()
    })
}

/// Slack of the arclength gate over r_h1 [µm]: on a straight path the arclength to P_c is at
/// most ρ, so the gate never delays the paper's entry into case 2; on a gently curved path
/// (the paper's sinusoid) the arclength exceeds the chord by less than this.
const ARCLENGTH_GATE_SLACK_UM: f64 = 10.0;

impl Situation<'_> {
    /// Tangent of the circle round C at the tip's angle, oriented forward on side δ
    /// ([`AvoidanceDirection::SafetyCircleTangent`]): t = δ' (n·j) v − δ' (n·v) j with n = (P − C)/ρ
    /// in the obstacle's frame (v, j) and δ' = δ re-expressed in it. `None` while the tip is not
    /// yet abeam ((P − C)·v_c ≥ 0) every obstacle in case 2/3; otherwise the tangent of the one
    /// passed last (the shallowest turn back, which keeps clear of obstacles still overhead).
    /// With [`MpcConfig::rejoin_outside_safety_disc`] the tangent is oriented along the path at
    /// the tip's projection (t·v_s ≥ 0) rather than along v_c: where the path bends round the
    /// obstacle (P_c on another segment than the tip's), v_c's "forward" would send the tip back.
    fn circle_tangent(&self, delta: f64, j_gov: Vec2) -> Option<Vec2> {
        let Situation {
            cfg,
            p_um,
            frame_s,
            obstacles,
        } = *self;
        let mut best: Option<(f64, Vec2)> = None;
        for o in obstacles.iter().filter(|o| self.in_avoidance(o)) {
            let (v, j) = (o.frame_c.tangent, o.frame_c.normal);
            let cp = sub(p_um, o.obstacle.center_um());
            let along = dot(cp, v);
            let r = norm(cp);
            if along < 0.0 || r <= 1e-9 {
                return None;
            }
            let d = delta * sgn(dot(j_gov, j));
            let n = scale(cp, 1.0 / r);
            let mut t = add(scale(v, d * dot(n, j)), scale(j, -d * dot(n, v)));
            if cfg.rejoin_outside_safety_disc && dot(t, frame_s.tangent) < 0.0 {
                t = scale(t, -1.0);
            }
            if best.is_none_or(|(a, _)| along < a) {
                best = Some((along, t));
            }
        }
        best.map(|(_, t)| t)
    }
}

/// Shortest chord of the avoidance frame from the path [µm]; below it the tangent at P_s.
const CHORD_MIN_UM: f64 = 1.0;

/// Arclength [µm] of the first path point at or after P_c of obstacle `i` that lies outside
/// every safety disc (the exit of the cluster of discs the path runs through there), or L
/// ([`MpcConfig::avoidance_frame_from_path`]).
pub fn safety_exit_arclength_um(path: &Path, obstacles: &[ObstacleFrame], i: usize) -> f64 {
    let l = path.length_um();
    let mut s = obstacles[i].frame_c.s_um;
    while s < l {
        let p = path.point_at(s);
        if obstacles
            .iter()
            .all(|o| o.obstacle.rho_um(p) >= o.obstacle.r_s_um())
        {
            return s;
        }
        s += path.step_um();
    }
    l
}

/// The obstacle with its frame taken from the path at the tip's projection
/// ([`MpcConfig::avoidance_frame_from_path`]): v is the unit chord from P_s to the exit point
/// `exit_um` at arclength `exit_s_um` ([`safety_exit_arclength_um`]), or the tangent at P_s once
/// P_s is within 1 µm of it or past it; j = v turned left. l_border keeps its meaning,
/// {q : (q − C)·v = r_s}; P_c and its arclength (the gate) are unchanged. On a straight path
/// v = v_c.
pub fn path_obstacle_frame(
    o: &ObstacleFrame,
    frame_s: &FrenetFrame,
    exit_s_um: f64,
    exit_um: Vec2,
) -> ObstacleFrame {
    let chord = sub(exit_um, frame_s.origin_um);
    let len = norm(chord);
    let v = if exit_s_um - frame_s.s_um >= CHORD_MIN_UM && len >= CHORD_MIN_UM {
        scale(chord, 1.0 / len)
    } else {
        frame_s.tangent
    };
    let c = o.obstacle.center_um();
    ObstacleFrame {
        frame_c: FrenetFrame {
            tangent: v,
            normal: left_normal(v),
            ..o.frame_c
        },
        border_offset_um: o.obstacle.r_s_um() + dot(sub(c, o.frame_c.origin_um), v),
        ..*o
    }
}

/// Per-axis on/off state of the minor-axis switch-off, kept across control steps for the
/// hysteresis.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct AxisSwitchMemory {
    off: [bool; 2],
}

impl Situation<'_> {
    /// Minor-axis switch-off (addition to §VI, [`MpcConfig::axis_switch_off`]): sets
    /// `dec.axis_on`. Applies only in case 1 with every obstacle beyond r_h1 + N·T_h^min·V_d
    /// (nearer, the paper's rule, both axes driven, is kept and the memory is reset). The desired velocity is
    /// w = V_d·v_s + PP_s/τ; axis h goes off when |w_h| < r_off·v_min,h and back on when
    /// |w_h| ≥ r_on·v_min,h, with v_min,h the axis' slowest driven speed in the direction of w_h
    /// (`v_min_um_s[h][0]` forward, `[1]` backward, both > 0). At least one axis stays on.
    pub fn switch_axes(
        &self,
        dec: &mut UpperDecision,
        v_min_um_s: [[f64; 2]; 2],
        memory: &mut AxisSwitchMemory,
    ) {
        let Situation {
            cfg,
            p_um,
            obstacles,
            ..
        } = *self;
        // Near an obstacle (within r_h1 plus the horizon's preview N·T_h^min·V_d) both axes are
        // driven: with an axis off the QP cannot steer round an obstacle entering the horizon.
        let preview_um = cfg.horizon_steps as f64 * cfg.th_min_s * cfg.desired_speed_um_s;
        let near = obstacles
            .iter()
            .any(|o| o.obstacle.rho_um(p_um) <= o.r_h1_um + preview_um);
        if !cfg.axis_switch_off || dec.case != Case::One || near {
            memory.off = [false; 2];
            dec.axis_on = [true; 2];
            return;
        }
        let (_, rel) = self.aim_demand(cfg.axis_off_error_time_s, v_min_um_s);
        for (off, r) in memory.off.iter_mut().zip(rel) {
            let thr = if *off {
                cfg.axis_on_ratio
            } else {
                cfg.axis_off_ratio
            };
            *off = r < thr;
        }
        if memory.off[0] && memory.off[1] {
            // Never both: keep the axis with the larger relative demand.
            let keep = if rel[0] >= rel[1] { 0 } else { 1 };
            memory.off[keep] = false;
        }
        dec.axis_on = [!memory.off[0], !memory.off[1]];
    }
}

/// Avoiding-axis switch-off in cases 2–3 ([`MpcConfig::bypass_axis_off`]), remembered across
/// steps.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BypassMemory {
    /// The avoiding axis currently switched off.
    off: Option<usize>,
}

/// Smallest distance [µm] from C to the ray p + t·e, t ≥ 0 (e a unit axis vector).
fn ray_clearance_um(p_um: Vec2, e: Vec2, c_um: Vec2) -> f64 {
    let cp = sub(c_um, p_um);
    let t = dot(cp, e).max(0.0);
    norm(sub(cp, scale(e, t)))
}

/// Whether the ray p + t·e, t ≥ 0, passes the obstacle's centre C on side δ of its frame:
/// (q − C)·j_c has the sign of δ at the ray's point q closest to C
/// ([`MpcConfig::bypass_axis_off_side_check`]).
fn ray_on_side(p_um: Vec2, e: Vec2, o: &ObstacleFrame, delta: f64) -> bool {
    let c = o.obstacle.center_um();
    let t = dot(sub(c, p_um), e).max(0.0);
    let q = add(p_um, scale(e, t));
    delta * dot(sub(q, c), o.frame_c.normal) > 0.0
}

impl Situation<'_> {
    /// Avoiding-axis switch-off in cases 2–3 (addition to §VI): sets `dec.axis_on` when
    /// `dec.case` is 2 or 3 and resets `memory` otherwise. The paper drives both axes, so the
    /// avoiding axis keeps moving away from the path at ≥ its minimum speed; here it is stopped
    /// as soon as moving along the progress axis alone clears every planning circle
    /// (r_s + margin at T_h^max), which makes the tip pass the obstacle at that clearance.
    /// While the avoiding axis is still on before the switch-off, T_h is shortened (not below
    /// T_h^min) to the time the avoiding axis needs at its current speed `v_now_um_s[h]` to make
    /// the ray clear, so that a long case-3 period does not carry the tip far beyond it.
    /// `v_min_um_s[h][0]` forward, `[1]` backward, as in [`Situation::switch_axes`].
    pub fn bypass_axes(
        &self,
        dec: &mut UpperDecision,
        v_min_um_s: [[f64; 2]; 2],
        v_now_um_s: [f64; 2],
        memory: &mut BypassMemory,
    ) {
        let Situation {
            cfg,
            p_um,
            obstacles,
            ..
        } = *self;
        let Some(oi) = dec
            .obstacle
            .filter(|_| cfg.bypass_axis_off && dec.case != Case::One)
        else {
            memory.off = None;
            return;
        };
        let o = &obstacles[oi];
        let v_c = o.frame_c.tangent;
        // Progress axis g: the larger |v_c| component; h the avoiding axis.
        let g = if v_c[0].abs() >= v_c[1].abs() { 0 } else { 1 };
        let h = 1 - g;
        let dv = dec.direction_vector;
        let aligned = v_c[g].abs() >= cfg.bypass_axis_off_max_angle_deg.to_radians().cos() - 1e-12;
        if dv[g] * v_c[g] <= 0.0 || !aligned {
            // The direction does not progress along g, or g is too far from the path's direction
            // (one axis alone would leave the path): both axes driven.
            memory.off = None;
            return;
        }
        let mut e = [0.0; 2];
        e[g] = dv[g].signum();
        if cfg.bypass_axis_off_side_check && !ray_on_side(p_um, e, o, dec.delta) {
            // The g-only ray passes C on the side opposite δ: it would carry the tip across the
            // obstacle's centre line (on a ≈ 45° path, where g flips between the axes).
            memory.off = None;
            return;
        }
        // Clearance of the g-only ray, relative to each obstacle's planning radius at T_h^max.
        let slack_um = obstacles
            .iter()
            .map(|ob| {
                ray_clearance_um(p_um, e, ob.obstacle.center_um())
                    - cfg.planning_radius_um(ob.obstacle.r_s_um(), cfg.th_max_s)
            })
            .fold(f64::INFINITY, f64::min);
        let abeam = cfg.avoidance_direction == AvoidanceDirection::SafetyCircleTangent
            && self.circle_tangent(dec.delta, o.frame_c.normal).is_some();
        let off = if memory.off == Some(h) {
            // Stay off while the ray clears and, past C, until the slope of d is steep enough
            // for the avoiding axis' minimum speed against a progress speed of ratio·V_d.
            let v_min = v_min_um_s[h][if dv[h] < 0.0 { 1 } else { 0 }];
            let steep = abeam
                && dv[h].abs()
                    >= dv[g].abs() * v_min
                        / (cfg.bypass_axis_on_speed_ratio * cfg.desired_speed_um_s);
            slack_um >= 0.0 && !steep
        } else {
            !abeam
                && dot(sub(p_um, o.obstacle.center_um()), v_c) < 0.0
                && slack_um >= cfg.bypass_axis_off_margin_um
        };
        if !off && !abeam && slack_um < cfg.bypass_axis_off_margin_um {
            // Time for the avoiding axis to make the ray clear at its current speed.
            let v_floor = v_min_um_s[h][if dv[h] < 0.0 { 1 } else { 0 }];
            let t_clear_s =
                (cfg.bypass_axis_off_margin_um - slack_um) / v_now_um_s[h].abs().max(v_floor);
            dec.th_s = dec.th_s.min(t_clear_s.max(cfg.th_min_s));
        }
        memory.off = if off { Some(h) } else { None };
        dec.axis_on = [true; 2];
        if off {
            dec.axis_on[h] = false;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Obstacle, Path};

    fn setup() -> (Path, Vec<ObstacleFrame>) {
        let path = Path::line([0.0, 0.0], [400.0, 0.0]).unwrap();
        let o = Obstacle::new([200.0, 0.0], 18.0, 20.0).unwrap();
        let f = o.relative_to(&path);
        (path, vec![f])
    }

    #[test]
    fn case_one_steers_towards_path() {
        let (path, obs) = setup();
        let cfg = MpcConfig::default();
        let mut mem = AvoidanceMemory::default();
        let p = [50.0, 3.0];
        let fr = path.frame_at(path.project(p).s_um);
        let d = Situation::new(&cfg, p, &fr, &obs).decide(&mut mem);
        assert_eq!(d.case, Case::One);
        assert_eq!(d.directions, [Direction::Forward, Direction::Backward]);
        assert_eq!(d.th_s, 2.0);
        assert!((d.rho_um - 150.03).abs() < 0.01);
    }

    #[test]
    fn cases_two_and_three_and_border() {
        let (path, obs) = setup();
        let cfg = MpcConfig::default();
        let mut mem = AvoidanceMemory::default();
        // ρ = 45: case 2, T_h = 2 + 6/18·(54 − 45) = 5 s; tip above the line → away = +y.
        let p = [155.0, 1.0];
        let rho = obs[0].obstacle.rho_um(p);
        let fr = path.frame_at(path.project(p).s_um);
        let d = Situation::new(&cfg, p, &fr, &obs).decide(&mut mem);
        assert_eq!(d.case, Case::Two);
        let expect = 2.0 + 6.0 / 18.0 * (54.0 - rho);
        assert!((d.th_s - expect).abs() < 1e-12);
        assert_eq!(d.directions, [Direction::Forward, Direction::Forward]);
        // Side is remembered even if the tip crosses below the centre line.
        let p = [175.0, -0.5];
        let fr = path.frame_at(path.project(p).s_um);
        let d = Situation::new(&cfg, p, &fr, &obs).decide(&mut mem);
        assert_eq!(d.case, Case::Three);
        assert_eq!(d.th_s, 8.0);
        assert_eq!(d.directions[1], Direction::Forward);
        // Past l_border (x > 220): case 1 again even though ρ ≤ r_h1.
        let p = [221.0, 25.0];
        let fr = path.frame_at(path.project(p).s_um);
        let d = Situation::new(&cfg, p, &fr, &obs).decide(&mut mem);
        assert_eq!(d.case, Case::One);
        assert_eq!(d.directions, [Direction::Forward, Direction::Backward]);
    }

    /// The obstacle frames the controller gives the upper layer at a tip position.
    fn frames_at(
        cfg: &MpcConfig,
        path: &Path,
        obs: &[ObstacleFrame],
        p: Vec2,
    ) -> (FrenetFrame, Vec<ObstacleFrame>) {
        let fr = path.frame_at(path.project(p).s_um);
        let frames = (0..obs.len())
            .map(|i| {
                if cfg.avoidance_frame_from_path {
                    let s = safety_exit_arclength_um(path, obs, i);
                    path_obstacle_frame(&obs[i], &fr, s, path.point_at(s))
                } else {
                    obs[i]
                }
            })
            .collect();
        (fr, frames)
    }

    #[test]
    fn path_frame_is_the_papers_on_a_line_and_follows_a_curved_path() {
        // Line: the chord from P_s to the disc's exit is v_c, so every decision is the paper's.
        let (path, obs) = setup();
        let cfg = MpcConfig::default();
        for p in [[155.0, 1.0], [175.0, -0.5], [195.0, 22.0], [221.0, 25.0]] {
            let (fr, frames) = frames_at(&cfg, &path, &obs, p);
            let t = frames[0].frame_c.tangent;
            assert!((t[0] - 1.0).abs() < 1e-12 && t[1].abs() < 1e-12, "{t:?}");
            let a = Situation::new(&cfg, p, &fr, &frames).decide(&mut AvoidanceMemory::default());
            let b = Situation::new(&cfg, p, &fr, &obs).decide(&mut AvoidanceMemory::default());
            assert_eq!(a.directions, b.directions);
            assert_eq!(a.case, b.case);
        }
        // Sinusoid (campaign trial 71): the tip descends a flank 41 µm from an obstacle beside
        // the next, rising flank. The frame at P_c points up that flank, and v_c + δ j_c sends
        // the tip backwards along x; the chord to where the path leaves the disc keeps it
        // moving forward, round the obstacle.
        let path = Path::sinusoid([0.0, 0.0], 202.35, 23.9, 119.72).unwrap();
        let obs = vec![Obstacle::new([107.67, 5.82], 16.57, 19.74)
            .unwrap()
            .relative_to(&path)];
        let p = [68.3, -7.24];
        let cfg = MpcConfig {
            avoidance_arclength_gate: false,
            ..MpcConfig::default()
        };
        let old = MpcConfig {
            avoidance_frame_from_path: false,
            ..cfg.clone()
        };
        let (fr, frames) = frames_at(&old, &path, &obs, p);
        let d = Situation::new(&old, p, &fr, &frames).decide(&mut AvoidanceMemory::default());
        assert_eq!(d.case, Case::Two);
        assert_eq!(d.directions[0], Direction::Backward, "{d:?}");
        let (fr, frames) = frames_at(&cfg, &path, &obs, p);
        let d = Situation::new(&cfg, p, &fr, &frames).decide(&mut AvoidanceMemory::default());
        assert_eq!(d.case, Case::Two);
        assert_eq!(d.directions[0], Direction::Forward, "{d:?}");
    }

    #[test]
    fn far_from_a_diagonal_path_case_one_returns_towards_it() {
        // Path heading −50°, tip 20 µm to its right: δ = 1 puts v_s + j_s 5° below the x axis,
        // so the paper's d = (+, −) runs nearly parallel to the path. Returning after a bypass,
        // y turns towards the path: d = (+, +).
        let a = (-50.0f64).to_radians();
        let path = Path::line([0.0, 0.0], [300.0 * a.cos(), 300.0 * a.sin()]).unwrap();
        let on = path.point_at(100.0);
        let j = [-a.sin(), a.cos()];
        let p = [on[0] - 20.0 * j[0], on[1] - 20.0 * j[1]];
        let fr = path.frame_at(path.project(p).s_um);
        // After a bypass: an obstacle on the path at s = 40 µm, passed.
        let obs = vec![Obstacle::new(path.point_at(40.0), 10.0, 12.0)
            .unwrap()
            .relative_to(&path)];
        let cfg = MpcConfig::default();
        let d = Situation::new(&cfg, p, &fr, &obs).decide(&mut AvoidanceMemory::default());
        assert_eq!(d.case, Case::One);
        assert_eq!(d.directions, [Direction::Forward, Direction::Forward]);
        let old = MpcConfig {
            return_toward_path_offset_um: 0.0,
            ..cfg.clone()
        };
        let d = Situation::new(&old, p, &fr, &obs).decide(&mut AvoidanceMemory::default());
        assert_eq!(d.directions, [Direction::Forward, Direction::Backward]);
        // Without a bypass (no obstacle) the paper's signs are kept.
        let d = Situation::new(&cfg, p, &fr, &[]).decide(&mut AvoidanceMemory::default());
        assert_eq!(d.directions, [Direction::Forward, Direction::Backward]);
    }

    /// (δ, axes driven) after `decide` and `bypass_axes` with the tip at `p` in case 2.
    fn axes_on_in_case_two(
        cfg: &MpcConfig,
        path: &Path,
        obs: &[ObstacleFrame],
        p: Vec2,
    ) -> (f64, [bool; 2]) {
        let fr = path.frame_at(path.project(p).s_um);
        let mut d = Situation::new(cfg, p, &fr, obs).decide(&mut AvoidanceMemory::default());
        assert_eq!(d.case, Case::Two);
        let mut mem = BypassMemory::default();
        Situation::new(cfg, p, &fr, obs).bypass_axes(&mut d, [[1.5; 2]; 2], [2.0; 2], &mut mem);
        (d.delta, d.axis_on)
    }

    #[test]
    fn after_the_last_disc_the_return_aims_at_the_path() {
        // Campaign trial 446: the last segment heads (−0.48, −0.88), the tip 14 µm to its
        // right after the bypass at V_d = 1.97 µm/s. The paper's d = (−, −) with both axes at
        // their floor speeds (2.0 and 3.3 µm/s) runs parallel to the segment; the aim
        // w = V_d v_s + PP_s/τ points across it, along −x: y is switched off.
        let path = Path::polyline(vec![
            [0.0, 0.0],
            [-60.48, -38.85],
            [-110.71, -90.26],
            [-144.89, -153.49],
        ])
        .unwrap();
        let obs = vec![Obstacle::new([-119.02, -95.57], 10.39, 13.97)
            .unwrap()
            .relative_to(&path)];
        let p = [-125.74, -149.35];
        let fr = path.frame_at(path.project(p).s_um);
        let cfg = MpcConfig {
            desired_speed_um_s: 1.97,
            ..MpcConfig::default()
        };
        let v_min = [[2.0, 2.0], [2.7, 3.3]];
        let mut d = Situation::new(&cfg, p, &fr, &obs).decide(&mut AvoidanceMemory::default());
        assert_eq!(d.case, Case::One);
        assert_eq!(d.directions, [Direction::Backward, Direction::Backward]);
        assert!(Situation::new(&cfg, p, &fr, &obs).aim_return(&mut d, v_min));
        assert_eq!(d.directions[0], Direction::Backward);
        assert_eq!(d.axis_on, [true, false], "{d:?}");
        // The option off, or no bypass before (no obstacle): the paper's d, both axes on.
        let old = MpcConfig {
            return_aim_time_s: 0.0,
            ..cfg.clone()
        };
        let mut d = Situation::new(&old, p, &fr, &obs).decide(&mut AvoidanceMemory::default());
        assert!(!Situation::new(&old, p, &fr, &obs).aim_return(&mut d, v_min));
        assert_eq!(d.axis_on, [true, true]);
        let mut d = Situation::new(&cfg, p, &fr, &[]).decide(&mut AvoidanceMemory::default());
        assert!(!Situation::new(&cfg, p, &fr, &[]).aim_return(&mut d, v_min));
        assert_eq!(d.directions, [Direction::Backward, Direction::Backward]);
    }

    #[test]
    fn the_avoiding_axis_stays_on_along_a_diagonal_path() {
        // Path at −45° with an obstacle on it; the tip in case 2 before abeam, where moving
        // along x alone clears the planning circle. That motion leaves the path at 45°: with
        // the 26° limit both axes stay driven; at 90° (the default, no limit) y is switched off
        // (the x-only ray passes C on the avoidance side, `bypass_axis_off_side_check`).
        let path = Path::line([0.0, 0.0], [300.0, -300.0]).unwrap();
        let obs = vec![Obstacle::new([150.0, -150.0], 18.0, 20.0)
            .unwrap()
            .relative_to(&path)];
        let run = |cfg: &MpcConfig| axes_on_in_case_two(cfg, &path, &obs, [120.0, -110.0]).1;
        let cfg = MpcConfig {
            bypass_axis_off_max_angle_deg: 26.0,
            ..MpcConfig::default()
        };
        assert_eq!(run(&cfg), [true, true]);
        let old = MpcConfig {
            bypass_axis_off_max_angle_deg: 90.0,
            ..cfg
        };
        assert_eq!(run(&old), [true, false]);
    }

    #[test]
    fn the_axis_off_ray_must_pass_the_obstacle_on_the_avoidance_side() {
        // The zig-zag's last segment (tests/trial.rs), here at 44° so that x is the progress
        // axis: the tip is left of C (δ = +1), v_c + δ j_c points almost along +y, and moving
        // along x alone clears the planning circle, but below C, on the side opposite δ: with
        // the side check both axes stay driven.
        let a = 44f64.to_radians();
        let path = Path::line([120.0, 0.0], [120.0 + 90.0 * a.cos(), 90.0 * a.sin()]).unwrap();
        let obs = vec![Obstacle::new([170.0, 40.0], 18.0, 20.0)
            .unwrap()
            .relative_to(&path)];
        let run = |cfg: &MpcConfig| {
            let (delta, on) = axes_on_in_case_two(cfg, &path, &obs, [131.4, 12.2]);
            assert_eq!(delta, 1.0);
            on
        };
        let cfg = MpcConfig::default();
        assert_eq!(run(&cfg), [true, true]);
        let old = MpcConfig {
            bypass_axis_off_side_check: false,
            bypass_axis_off_max_angle_deg: 90.0,
            ..cfg.clone()
        };
        assert_eq!(run(&old), [true, false]);
    }

    #[test]
    fn paper_rule_heads_back_to_path() {
        let (path, obs) = setup();
        let cfg = MpcConfig {
            avoidance_side: AvoidanceSide::PaperTowardPath,
            ..MpcConfig::default()
        };
        let mut mem = AvoidanceMemory::default();
        let p = [170.0, 2.0];
        let fr = path.frame_at(path.project(p).s_um);
        let d = Situation::new(&cfg, p, &fr, &obs).decide(&mut mem);
        assert_eq!(d.case, Case::Three);
        assert_eq!(d.directions, [Direction::Forward, Direction::Backward]);
    }
}
