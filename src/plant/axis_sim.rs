//! One simulated stick-slip axis: the sawtooth drive scheduler (periods, ramp and flyback
//! segments, drive changes at period boundaries, seeded period-to-period gain variation and slow
//! drift) and the two integrators of [`super::dynamics`]:
//!
//! * [`Integrator::EventDriven`] (default): exact matrix-exponential propagation while the
//!   contact sticks, with large steps once an energy bound proves the contact cannot break loose
//!   before the next input kink, and a closed-form affine solution once the transient has died
//!   out (the quasi-static ramp costs O(1)); classical RK4 at ≤ 0.25 µs sub-steps only while sliding.
//! * [`Integrator::ReferenceRk4`]: fixed-step RK4, every drive segment cut into equal steps of
//!   at most 0.25 µs. Kept for validation.
//!
//! The internal step grid never depends on when the state is queried: positions between grid
//! points are evaluated from the last committed grid state without committing, so logging at
//! any rate yields bit-identical trajectories.

use super::dynamics::{Affine, Dynamics, State, LEVELS, STICK_MARGIN};
use super::params::{dir_index, PlatformParams};
use super::{Drive, PlantError};
use crate::axis::{Axis, Direction};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Step of the reference RK4 and largest sub-step of the default integrator while sliding [µs].
pub const RK4_MAX_STEP_US: f64 = 0.25;
/// RK4 sub-step of the default integrator while the contact slides [µs]. At 0.25 µs it agrees
/// with the reference to ~1e-6 relative; 0.5 µs would halve the cost but the non-smooth
/// friction switching degrades the agreement to ~1e-3 (up to 7 nm at 150 V), see docs/plant.md §6.
pub const SLIDE_SUBSTEP_US: f64 = 0.25;
/// Base step h0 of the default integrator (upper bound; the flyback is cut into equal steps) [µs].
pub const BASE_STEP_US: f64 = 1.0;
/// Once every future deviation from the steady ramp motion is provably below this bound [µm]
/// (0.1 pm), the axis switches to the closed-form solution.
pub const SETTLE_TOLERANCE_UM: f64 = 1e-7;

/// Integration scheme of a simulated axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Integrator {
    /// Structure-exploiting integrator (default).
    #[default]
    EventDriven,
    /// Fixed-step RK4 at ≤ 0.25 µs (validation only: ≈ 4 million steps per simulated second).
    ReferenceRk4,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Idle,
    Ramp,
    Flyback,
}

/// The sawtooth period being executed.
#[derive(Debug, Clone, Copy)]
struct Period {
    start_s: f64,
    drive: Drive,
    ramp_s: f64,
    /// Effective gain of this period (direction gain × seeded variation) [µm/V].
    gain_um_per_v: f64,
}

/// A piece of the input with affine voltage: u(τ) = u0 + r τ, τ in µs since `start_s`.
#[derive(Debug, Clone, Copy)]
struct Segment {
    start_s: f64,
    len_us: f64,
    /// The input and the lag of its steady solution (stick model).
    input: Affine,
    dir: usize,
    /// Reference integrator step for this segment [µs].
    ref_step_us: f64,
}

/// One grid step: (state, τ [µs], settled contact offset, integrated while sliding).
type Step = (State, f64, Option<f64>, bool);

/// Slow drift of the measured position: constant rate plus a slow sinusoidal wander,
/// x_drift(t) = r t + A (sin(ω t + φ) − sin φ) (docs/plant.md §4).
///
/// sin(ω t + φ) is evaluated from anchors at t_k = k Δ (ω Δ ≤ 0.01 rad):
/// sin(ω t_k + φ) cos(ω δ) + cos(ω t_k + φ) sin(ω δ), δ = t − t_k, with short Taylor series of
/// cos(ω δ) and sin(ω δ) (truncation < 3e-18). The anchor k is a function of t alone (the kept
/// anchor only saves its two libm calls), so the drift stays a pure function of time.
#[derive(Debug, Clone, Copy)]
struct Drift {
    rate_um_s: f64,
    amplitude_um: f64,
    omega_rad_s: f64,
    phase_rad: f64,
    /// sin(φ), computed once (the wander starts at 0).
    sin_phase: f64,
    /// Anchor spacing Δ [s] and its inverse.
    anchor_step_s: f64,
    inv_anchor_step: f64,
    /// The anchor of the last `advance_to`.
    anchor: DriftAnchor,
}

/// sin and cos of the wander phase at t_k = k Δ.
#[derive(Debug, Clone, Copy)]
struct DriftAnchor {
    k: i64,
    sin: f64,
    cos: f64,
}

/// Largest phase step ω Δ between drift anchors [rad].
const DRIFT_ANCHOR_PHASE_RAD: f64 = 0.01;

impl Drift {
    fn new(rate_um_s: f64, amplitude_um: f64, period_s: f64, phase_rad: f64) -> Drift {
        let omega_rad_s = 2.0 * std::f64::consts::PI / period_s;
        let anchor_step_s = (DRIFT_ANCHOR_PHASE_RAD / omega_rad_s).min(1.0);
        let mut d = Drift {
            rate_um_s,
            amplitude_um,
            omega_rad_s,
            phase_rad,
            sin_phase: phase_rad.sin(),
            anchor_step_s,
            inv_anchor_step: 1.0 / anchor_step_s,
            anchor: DriftAnchor {
                k: 0,
                sin: 0.0,
                cos: 0.0,
            },
        };
        d.anchor = d.anchor_at(0);
        d
    }

    #[inline]
    fn is_off(&self) -> bool {
        self.amplitude_um == 0.0 && self.rate_um_s == 0.0
    }

    #[inline]
    fn anchor_index(&self, t_s: f64) -> i64 {
        (t_s * self.inv_anchor_step) as i64
    }

    fn anchor_at(&self, k: i64) -> DriftAnchor {
        let phase = self.omega_rad_s * (k as f64 * self.anchor_step_s) + self.phase_rad;
        DriftAnchor {
            k,
            sin: phase.sin(),
            cos: phase.cos(),
        }
    }

    /// Keeps the anchor of `t_s` (called as the axis advances).
    #[inline]
    fn follow(&mut self, t_s: f64) {
        let k = self.anchor_index(t_s);
        if k != self.anchor.k && !self.is_off() {
            self.anchor = self.anchor_at(k);
        }
    }

    #[inline]
    fn at(&self, t_s: f64) -> f64 {
        if self.is_off() {
            return 0.0;
        }
        let k = self.anchor_index(t_s);
        let a = if k == self.anchor.k {
            self.anchor
        } else {
            self.anchor_at(k)
        };
        let x = self.omega_rad_s * (t_s - k as f64 * self.anchor_step_s);
        let x2 = x * x;
        let sin_x = x * (1.0 - x2 * (1.0 / 6.0) * (1.0 - x2 * (1.0 / 20.0)));
        let cos_x = 1.0 - x2 * 0.5 * (1.0 - x2 * (1.0 / 12.0) * (1.0 - x2 * (1.0 / 30.0)));
        self.rate_um_s * t_s
            + self.amplitude_um * ((a.sin * cos_x + a.cos * sin_x) - self.sin_phase)
    }
}

/// One simulated axis (see the module documentation).
#[derive(Debug, Clone)]
pub struct AxisSimulator {
    axis: Axis,
    dynamics: [Dynamics; 2],
    integrator: Integrator,
    flyback_s: f64,
    max_frequency_hz: f64,
    step_variation_rel: f64,
    rng: ChaCha8Rng,
    drift: Drift,
    requested: Option<Drive>,
    period: Option<Period>,
    phase: Phase,
    seg: Segment,
    /// Committed state at τ = `tau_us` in the current segment.
    x: State,
    tau_us: f64,
    /// Contact offset c when the transient has died out (closed-form mode).
    settled_c_um: Option<f64>,
    /// The next grid step from the committed state when a query stopped short of it (it is a
    /// pure function of the committed state, so keeping it changes nothing but the cost).
    pending: Option<Step>,
    /// Number of committed integration steps (diagnostics and benchmarks).
    steps: u64,
    /// Committed steps that needed RK4 (sliding contact).
    slide_steps: u64,
}

impl AxisSimulator {
    /// A resting axis at position 0; `seed` drives the step variation and the drift.
    pub fn new(
        platform: &PlatformParams,
        axis: Axis,
        seed: u64,
        integrator: Integrator,
    ) -> AxisSimulator {
        let ap = platform.axis(axis);
        let flyback_us = ap.flyback_time_us;
        let n = (flyback_us / BASE_STEP_US - 1e-9).ceil().max(1.0);
        let h0_us = flyback_us / n;
        let dynamics = [
            Dynamics::new(ap, ap.direction(Direction::Forward), h0_us),
            Dynamics::new(ap, ap.direction(Direction::Backward), h0_us),
        ];
        let idle_input = dynamics[0].affine(0.0, 0.0);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(axis.index() as u64 + 1);
        let r = &platform.realism;
        let rate_draw: f64 = rng.sample(StandardNormal);
        let phase_draw: f64 = rng.random::<f64>();
        let drift = Drift::new(
            rate_draw * r.drift_rate_sigma_nm_s * 1e-3,
            r.drift_wander_amplitude_nm * 1e-3,
            r.drift_wander_period_s,
            2.0 * std::f64::consts::PI * phase_draw,
        );
        AxisSimulator {
            axis,
            dynamics,
            integrator,
            flyback_s: flyback_us * 1e-6,
            max_frequency_hz: platform.max_frequency_hz,
            step_variation_rel: r.step_variation_rel,
            rng,
            drift,
            requested: None,
            period: None,
            phase: Phase::Idle,
            seg: Segment {
                start_s: 0.0,
                len_us: f64::INFINITY,
                input: idle_input,
                dir: 0,
                ref_step_us: RK4_MAX_STEP_US,
            },
            x: [0.0; 5],
            tau_us: 0.0,
            settled_c_um: Some(0.0),
            pending: None,
            steps: 0,
            slide_steps: 0,
        }
    }

    pub fn axis(&self) -> Axis {
        self.axis
    }
    pub fn integrator(&self) -> Integrator {
        self.integrator
    }
    pub fn max_frequency_hz(&self) -> f64 {
        self.max_frequency_hz
    }
    /// Committed integration steps so far (closed-form jumps are not counted).
    pub fn step_count(&self) -> u64 {
        self.steps
    }
    /// True once the transient after the last input kink has died out (closed-form motion).
    pub fn is_settled(&self) -> bool {
        self.settled_c_um.is_some()
    }
    /// Committed steps integrated with RK4 because the contact was sliding.
    pub fn slide_step_count(&self) -> u64 {
        self.slide_steps
    }
    /// The drive last requested (`None` after `stop`).
    pub fn requested_drive(&self) -> Option<Drive> {
        self.requested
    }
    /// The drive of the period being executed (`None` while idle).
    pub fn active_drive(&self) -> Option<Drive> {
        match self.phase {
            Phase::Idle => None,
            _ => self.period.map(|p| p.drive),
        }
    }
    /// Start time of the period being executed [s] (`None` while idle).
    pub fn period_start_s(&self) -> Option<f64> {
        match self.phase {
            Phase::Idle => None,
            _ => self.period.map(|p| p.start_s),
        }
    }

    /// Requests a drive at stage time `t_s`: it starts at once on an idle axis, otherwise at the
    /// next period boundary. `t_s` must not precede earlier calls.
    pub fn set_drive(&mut self, drive: Drive, t_s: f64) -> Result<(), PlantError> {
        if drive.frequency_hz() > self.max_frequency_hz {
            return Err(PlantError::OutOfRange {
                field: "frequency_hz",
                value: drive.frequency_hz(),
                allowed: format!("greater than 0 and at most {} Hz", self.max_frequency_hz),
            });
        }
        self.advance_to(t_s);
        self.requested = Some(drive);
        if self.phase == Phase::Idle {
            // Commit exactly to t_s, then start the first period there.
            let tau = (t_s - self.seg.start_s) * 1e6;
            if tau > self.tau_us {
                self.x = self.eval(tau);
                self.tau_us = tau;
                self.pending = None;
            }
            if let Some(c) = self.settled_c_um {
                self.x = self
                    .current_dyn()
                    .particular(&self.seg.input, c, self.tau_us);
            }
            self.start_period(t_s);
        }
        Ok(())
    }

    /// Stops the drive: the current period is completed, then the axis rests.
    pub fn stop(&mut self) {
        self.requested = None;
    }

    fn current_dyn(&self) -> &Dynamics {
        &self.dynamics[self.seg.dir]
    }

    fn start_period(&mut self, t0_s: f64) {
        self.settled_c_um = None;
        let Some(drive) = self.requested else {
            let dir = self.seg.dir;
            self.phase = Phase::Idle;
            self.period = None;
            self.set_segment(t0_s, f64::INFINITY, 0.0, 0.0, dir);
            return;
        };
        let draw: f64 = self.rng.sample(StandardNormal);
        let scale = 1.0 + self.step_variation_rel * draw.clamp(-3.0, 3.0);
        let dir = dir_index(drive.direction());
        let gain = self.dynamics[dir].gain_um_per_v * scale;
        let ramp_s = drive.period_s() - self.flyback_s;
        self.period = Some(Period {
            start_s: t0_s,
            drive,
            ramp_s,
            gain_um_per_v: gain,
        });
        self.phase = Phase::Ramp;
        let u_top = drive.direction().sign() * gain * drive.amplitude_v();
        let len = ramp_s * 1e6;
        self.set_segment(t0_s, len, 0.0, u_top / len, dir);
    }

    fn set_segment(&mut self, start_s: f64, len_us: f64, u0_um: f64, r_um_us: f64, dir: usize) {
        let ref_step_us = if len_us.is_finite() {
            len_us / (len_us / RK4_MAX_STEP_US - 1e-9).ceil().max(1.0)
        } else {
            RK4_MAX_STEP_US
        };
        self.seg = Segment {
            start_s,
            len_us,
            input: self.dynamics[dir].affine(u0_um, r_um_us),
            dir,
            ref_step_us,
        };
        self.tau_us = 0.0;
        self.pending = None;
    }

    fn next_segment(&mut self) {
        // Materialize the closed-form state at the segment end.
        if let Some(c) = self.settled_c_um {
            self.x = self
                .current_dyn()
                .particular(&self.seg.input, c, self.seg.len_us);
        }
        self.settled_c_um = None;
        let p = self.period.expect("a finite segment belongs to a period");
        match self.phase {
            Phase::Ramp => {
                self.phase = Phase::Flyback;
                let u_top = p.drive.direction().sign() * p.gain_um_per_v * p.drive.amplitude_v();
                let len = self.flyback_s * 1e6;
                let dir = self.seg.dir;
                self.set_segment(p.start_s + p.ramp_s, len, u_top, -u_top / len, dir);
            }
            Phase::Flyback => self.start_period(p.start_s + p.drive.period_s()),
            Phase::Idle => unreachable!("the idle segment has no end"),
        }
    }

    /// Advances the committed state to the last grid point not after `t_s`.
    pub fn advance_to(&mut self, t_s: f64) {
        self.drift.follow(t_s);
        loop {
            let tau_target = (t_s - self.seg.start_s) * 1e6;
            if tau_target >= self.seg.len_us {
                while self.settled_c_um.is_none() && self.tau_us < self.seg.len_us {
                    let (x, tau, settled, slide) = self.next_step();
                    self.commit(x, tau, settled, slide);
                }
                self.next_segment();
                continue;
            }
            while self.settled_c_um.is_none() {
                let step = self.next_step();
                if step.1 > tau_target {
                    self.pending = Some(step);
                    break;
                }
                let (x, tau, settled, slide) = step;
                self.commit(x, tau, settled, slide);
            }
            return;
        }
    }

    #[inline]
    fn commit(&mut self, x: State, tau: f64, settled: Option<f64>, slide: bool) {
        self.x = x;
        self.tau_us = tau;
        self.settled_c_um = settled;
        self.steps += 1;
        self.slide_steps += slide as u64;
    }

    /// The next grid step: the one kept from the last query, or a fresh [`Self::try_step`].
    #[inline]
    fn next_step(&mut self) -> Step {
        match self.pending.take() {
            Some(step) => step,
            None => self.try_step(),
        }
    }

    /// The next grid step from the committed state (pure): (state, τ, settled offset).
    fn try_step(&self) -> Step {
        let seg = &self.seg;
        let d = self.current_dyn();
        let remaining = seg.len_us - self.tau_us;
        match self.integrator {
            Integrator::ReferenceRk4 => {
                let h = seg.ref_step_us.min(remaining);
                let u0 = seg.input.u0_um + seg.input.r_um_us * self.tau_us;
                let x = d.rk4_step(&self.x, u0, seg.input.r_um_us, h);
                let tau = if h == remaining {
                    seg.len_us
                } else {
                    self.tau_us + h
                };
                (x, tau, None, true)
            }
            Integrator::EventDriven => {
                if d.is_elastic(&self.x) {
                    let (e, c) = d.deviation(&self.x, &seg.input, self.tau_us);
                    let energy = d.transient_energy_j(&e);
                    let zb = d.z_bound_um(energy);
                    if zb <= STICK_MARGIN * d.z_ba_um {
                        if d.slider_bound_um(energy, zb) <= SETTLE_TOLERANCE_UM {
                            let x = d.particular(&seg.input, c, self.tau_us);
                            return (x, self.tau_us, Some(c), false);
                        }
                        let big = d.level_us[LEVELS - 1];
                        let (h, tau) = clip(big, remaining, self.tau_us, seg.len_us);
                        let e2 = d.propagate(&e, h);
                        return (d.from_deviation(&e2, &seg.input, c, tau), tau, None, false);
                    }
                    let (h, tau) = clip(d.h0_us, remaining, self.tau_us, seg.len_us);
                    let e2 = d.propagate(&e, h);
                    let x2 = d.from_deviation(&e2, &seg.input, c, tau);
                    if d.is_safely_elastic(&x2) {
                        return (x2, tau, None, false);
                    }
                }
                let (h, tau) = clip(d.h0_us, remaining, self.tau_us, seg.len_us);
                (self.rk4_span(&self.x, self.tau_us, h), tau, None, true)
            }
        }
    }

    /// RK4 over `h` µs from τ0 with equal sub-steps of at most [`SLIDE_SUBSTEP_US`].
    fn rk4_span(&self, x0: &State, tau0: f64, h: f64) -> State {
        let seg = &self.seg;
        let d = self.current_dyn();
        let (n, hs) = substeps(h);
        let u0 = seg.input.u0_um + seg.input.r_um_us * tau0;
        d.rk4_steps(x0, u0, seg.input.r_um_us, hs, n)
    }

    /// State at τ (µs into the current segment), τ at or after the committed point and before
    /// the next grid point; evaluated without committing.
    fn eval(&self, tau: f64) -> State {
        let seg = &self.seg;
        let d = self.current_dyn();
        if let Some(c) = self.settled_c_um {
            return d.particular(&seg.input, c, tau);
        }
        let dt = tau - self.tau_us;
        if dt <= 0.0 {
            return self.x;
        }
        match self.integrator {
            Integrator::ReferenceRk4 => {
                let u0 = seg.input.u0_um + seg.input.r_um_us * self.tau_us;
                d.rk4_step(&self.x, u0, seg.input.r_um_us, dt)
            }
            Integrator::EventDriven => {
                if d.is_elastic(&self.x) {
                    let (e, c) = d.deviation(&self.x, &seg.input, self.tau_us);
                    let zb = d.z_bound_um(d.transient_energy_j(&e));
                    let x2 = d.from_deviation(&d.propagate(&e, dt), &seg.input, c, tau);
                    if zb <= STICK_MARGIN * d.z_ba_um || d.is_safely_elastic(&x2) {
                        return x2;
                    }
                }
                self.rk4_span(&self.x, self.tau_us, dt)
            }
        }
    }

    /// Full internal state at `t_s` (after `advance_to(t_s)`): `[x_p µm, v_p m/s, x_s µm,
    /// v_s m/s, z µm]`, without drift.
    pub fn state_at(&self, t_s: f64) -> State {
        self.eval((t_s - self.seg.start_s) * 1e6)
    }

    /// True slider position [µm] at `t_s` (after `advance_to(t_s)`), including the slow drift.
    pub fn position_um(&self, t_s: f64) -> f64 {
        self.state_at(t_s)[2] + self.drift.at(t_s)
    }
}

/// The equal RK4 sub-steps of at most [`SLIDE_SUBSTEP_US`] that cover `h` µs: (count, length).
#[inline]
fn substeps(h: f64) -> (usize, f64) {
    let n = ceil_count(h / SLIDE_SUBSTEP_US - 1e-9);
    (n, h / n as f64)
}

/// ⌈q⌉ as a count, at least 1 (`f64::ceil` is a libm call on baseline x86-64).
#[inline]
fn ceil_count(q: f64) -> usize {
    let n = q as usize;
    (if (n as f64) < q { n + 1 } else { n }).max(1)
}

#[inline]
fn clip(h: f64, remaining: f64, tau: f64, len: f64) -> (f64, f64) {
    if h >= remaining {
        (remaining, len)
    } else {
        (h, tau + h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sim(integrator: Integrator, seed: u64) -> AxisSimulator {
        AxisSimulator::new(
            &PlatformParams::default_platform(),
            Axis::X,
            seed,
            integrator,
        )
    }

    #[test]
    fn periods_follow_the_drive_and_both_integrators_draw_the_same_gains() {
        let d = Drive::new(50.0, 100.0, Direction::Forward, 1000.0).unwrap();
        let mut a = sim(Integrator::EventDriven, 5);
        let mut b = sim(Integrator::ReferenceRk4, 5);
        a.set_drive(d, 0.0).unwrap();
        b.set_drive(d, 0.0).unwrap();
        let mut gains = Vec::new();
        for k in 1..=5 {
            let t = k as f64 * 0.01 + 1e-4;
            a.advance_to(t);
            b.advance_to(t);
            assert!((a.period_start_s().unwrap() - k as f64 * 0.01).abs() < 1e-12);
            let (ga, gb) = (
                a.period.unwrap().gain_um_per_v,
                b.period.unwrap().gain_um_per_v,
            );
            assert_eq!(ga.to_bits(), gb.to_bits());
            gains.push(ga);
        }
        // The 1 % variation makes consecutive periods differ.
        assert!(gains.windows(2).all(|w| w[0] != w[1]));
        // Flyback phase just before a boundary.
        a.advance_to(0.06 - 2e-6);
        assert_eq!(a.phase, Phase::Flyback);
    }

    /// The anchored drift is the documented r t + A (sin(ω t + φ) − sin φ) to rounding, and a
    /// pure function of time: the same bits whatever was queried or advanced before.
    #[test]
    fn drift_is_the_documented_wander_and_a_function_of_time_alone() {
        let a = sim(Integrator::EventDriven, 7);
        let d = a.drift;
        let times: Vec<f64> = (0..4000)
            .map(|i| i as f64 * 0.7519 + 1e-3 * (i % 7) as f64)
            .collect();
        let mut following = d;
        for &t in &times {
            let direct = d.rate_um_s * t
                + d.amplitude_um * ((d.omega_rad_s * t + d.phase_rad).sin() - d.phase_rad.sin());
            assert!((d.at(t) - direct).abs() <= 1e-16 * (1.0 + t), "t = {t}");
            following.follow(t);
            assert_eq!(following.at(t).to_bits(), d.at(t).to_bits(), "t = {t}");
        }
        following.follow(1234.5);
        for &t in times.iter().rev() {
            assert_eq!(following.at(t).to_bits(), d.at(t).to_bits(), "t = {t}");
        }
        assert!(d.amplitude_um > 0.0 && d.anchor_step_s <= 1.0);
    }

    #[test]
    fn ceil_count_is_ceil() {
        for q in [
            -0.3,
            0.0,
            1e-12,
            0.5,
            1.0,
            3.999_999_999,
            4.0,
            4.000_000_1,
            1e6 + 0.5,
        ] {
            assert_eq!(ceil_count(q), q.ceil().max(1.0) as usize, "{q}");
        }
    }

    #[test]
    fn idle_axis_starts_at_once_and_stop_finishes_the_period() {
        let mut a = sim(Integrator::EventDriven, 0);
        a.advance_to(0.123);
        let d = Drive::new(30.0, 10.0, Direction::Backward, 1000.0).unwrap();
        a.set_drive(d, 0.123).unwrap();
        assert_eq!(a.period_start_s(), Some(0.123));
        a.stop();
        a.advance_to(0.2229);
        assert_eq!(a.active_drive(), Some(d));
        a.advance_to(0.2231);
        assert_eq!(a.active_drive(), None);
        let too_fast = Drive::new(30.0, 2000.0, Direction::Backward, 1e4).unwrap();
        assert!(a.set_drive(too_fast, 0.3).is_err());
    }
}
