//! Calibration and validation helpers for the physics model: per-period steps of one axis under
//! a constant drive, steady velocities over the paper's characterization grid, and the
//! comparison of the default integrator with the fixed-step RK4 reference.

use super::axis_sim::{AxisSimulator, Integrator};
use super::params::PlatformParams;
use super::{Drive, PlantError};
use crate::axis::{Axis, Direction};

/// Frequencies of the paper's characterization grid [Hz] (§III).
pub const PAPER_FREQUENCIES_HZ: [f64; 11] =
    [1.0, 3.0, 5.0, 7.0, 9.0, 11.0, 13.0, 15.0, 17.0, 19.0, 20.0];
/// Amplitudes of the paper's characterization grid [V] (§III).
pub const PAPER_AMPLITUDES_V: [f64; 5] = [35.0, 40.0, 60.0, 80.0, 90.0];

/// Slider displacement [µm] over each of `periods` consecutive sawtooth periods of a constant
/// drive started on a resting axis at t = 0, without drift. Positions are taken at the end of
/// each ramp (just before the flyback), where the contact has settled: step k is the motion from
/// the end of ramp k to the end of ramp k + 1 (one flyback with its ringing plus one ramp).
pub fn period_steps_um(
    platform: &PlatformParams,
    axis: Axis,
    drive: Drive,
    periods: usize,
    integrator: Integrator,
    seed: u64,
) -> Result<Vec<f64>, PlantError> {
    let mut sim = AxisSimulator::new(platform, axis, seed, integrator);
    sim.set_drive(drive, 0.0)?;
    let t_period = drive.period_s();
    let ramp_end_s = t_period - platform.axis(axis).flyback_time_us * 1e-6;
    sim.advance_to(ramp_end_s);
    let mut prev = sim.state_at(ramp_end_s)[2];
    let mut out = Vec::with_capacity(periods);
    for k in 1..=periods {
        let t = k as f64 * t_period + ramp_end_s;
        sim.advance_to(t);
        let x = sim.state_at(t)[2];
        out.push(x - prev);
        prev = x;
    }
    Ok(out)
}

/// Mean steady velocity [µm/s] of `periods` periods after one warm-up period.
pub fn steady_velocity_um_s(
    platform: &PlatformParams,
    axis: Axis,
    direction: Direction,
    amplitude_v: f64,
    frequency_hz: f64,
    periods: usize,
    integrator: Integrator,
) -> Result<f64, PlantError> {
    let drive = Drive::new(
        amplitude_v,
        frequency_hz,
        direction,
        platform.max_frequency_hz,
    )?;
    let steps = period_steps_um(platform, axis, drive, periods + 1, integrator, 0)?;
    let mean = steps[1..].iter().sum::<f64>() / periods as f64;
    Ok(mean * frequency_hz)
}

/// Maximum disagreement between the default and the reference integrator for one drive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgreementReport {
    /// Largest |Δ step| over the periods [µm].
    pub max_step_error_um: f64,
    /// Largest |Δ step| relative to the reference step (0 when the step is below 2 nm).
    pub max_step_error_rel: f64,
    /// Largest |Δ x_s| over the intra-period samples [µm].
    pub max_trajectory_error_um: f64,
    /// Mean reference step [µm].
    pub reference_step_um: f64,
}

/// Runs both integrators on the same drive (same seed, so the same per-period variation) for
/// `periods` periods (at least 2; steps are counted between ramp ends, so `periods − 1` steps) and compares the per-period steps and the slider position at
/// `samples_per_period` evenly spaced instants of each period, plus a dense window of 400
/// samples over the 1 ms from each flyback start (where the contact rings and slides).
pub fn compare_with_reference(
    platform: &PlatformParams,
    axis: Axis,
    drive: Drive,
    periods: usize,
    samples_per_period: usize,
) -> Result<AgreementReport, PlantError> {
    let mut fast = AxisSimulator::new(platform, axis, 7, Integrator::EventDriven);
    let mut refr = AxisSimulator::new(platform, axis, 7, Integrator::ReferenceRk4);
    fast.set_drive(drive, 0.0)?;
    refr.set_drive(drive, 0.0)?;
    let tp = drive.period_s();
    let ramp_s = tp - platform.axis(axis).flyback_time_us * 1e-6;
    let (mut pf, mut pr) = (f64::NAN, f64::NAN);
    let (mut max_abs, mut max_rel, mut sum_ref, mut max_traj) = (0.0f64, 0.0f64, 0.0, 0.0f64);
    let mut times = Vec::with_capacity(samples_per_period + 400);
    for k in 0..periods {
        let t0 = k as f64 * tp;
        times.clear();
        // Dense window over the previous flyback and the ringing that follows (1 ms at 2.5 µs),
        // then evenly spaced samples over the period.
        if k > 0 {
            let fly_start = t0 - (tp - ramp_s);
            times.extend((1..400).map(|j| fly_start + j as f64 * 2.5e-6));
        }
        times.extend(
            (1..samples_per_period).map(|j| t0 + tp * j as f64 / samples_per_period as f64),
        );
        times.sort_by(f64::total_cmp);
        for &t in &times {
            fast.advance_to(t);
            refr.advance_to(t);
            max_traj = max_traj.max((fast.state_at(t)[2] - refr.state_at(t)[2]).abs());
        }
        // Per-period step between consecutive ramp ends (settled contact).
        let t = t0 + ramp_s;
        fast.advance_to(t);
        refr.advance_to(t);
        let (xf, xr) = (fast.state_at(t)[2], refr.state_at(t)[2]);
        max_traj = max_traj.max((xf - xr).abs());
        let (sf, sr) = (xf - pf, xr - pr);
        pf = xf;
        pr = xr;
        if k == 0 {
            continue;
        }
        let err = (sf - sr).abs();
        max_abs = max_abs.max(err);
        if sr.abs() > 2e-3 {
            max_rel = max_rel.max(err / sr.abs());
        }
        sum_ref += sr;
    }
    Ok(AgreementReport {
        max_step_error_um: max_abs,
        max_step_error_rel: max_rel,
        max_trajectory_error_um: max_traj,
        reference_step_um: sum_ref / (periods - 1) as f64,
    })
}
