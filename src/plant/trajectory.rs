//! Trajectory logging at a chosen rate (never per integration step): rows of the `trajectory`
//! table (`t_s, axis, x_um, amplitude_v, frequency_hz, direction`) recorded while a stage is
//! driven or coasts.

use super::{Drive, PlantError, Stage};
use crate::axis::{Axis, Direction};
use serde::Serialize;

/// One row of the `trajectory` table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrajectorySample {
    /// Stage clock [s].
    pub t_s: f64,
    /// Logged axis.
    pub axis: Axis,
    /// True position of that axis [µm] (simulation; NaN on hardware without a true position).
    pub x_um: f64,
    /// Amplitude of the drive being executed [V] (0 while the axis rests).
    pub amplitude_v: f64,
    /// Frequency of the drive being executed [Hz] (0 while the axis rests).
    pub frequency_hz: f64,
    /// Direction of the drive being executed (the last requested one while resting).
    pub direction: Direction,
}

/// Applies `drive` to `axis` (effective at the next period boundary, at once if idle), advances
/// the stage by `duration_s` and returns samples every `log_period_s` (including the start and
/// the end). The drive keeps running afterwards; call [`Stage::stop`] to end it.
pub fn drive_for(
    stage: &mut dyn Stage,
    axis: Axis,
    drive: Drive,
    duration_s: f64,
    log_period_s: f64,
) -> Result<Vec<TrajectorySample>, PlantError> {
    check_axis(stage, axis)?;
    check_durations(duration_s, log_period_s)?;
    stage.set_drive(axis, drive)?;
    record(stage, axis, duration_s, log_period_s)
}

/// Advances the stage by `duration_s` without changing any drive, sampling `axis` every
/// `log_period_s` (start and end included).
pub fn record(
    stage: &mut dyn Stage,
    axis: Axis,
    duration_s: f64,
    log_period_s: f64,
) -> Result<Vec<TrajectorySample>, PlantError> {
    record_axes(stage, &[axis], duration_s, log_period_s)
}

/// Like [`record`] for several axes: at each instant one row per axis, in the order given.
pub fn record_axes(
    stage: &mut dyn Stage,
    axes: &[Axis],
    duration_s: f64,
    log_period_s: f64,
) -> Result<Vec<TrajectorySample>, PlantError> {
    for &axis in axes {
        check_axis(stage, axis)?;
    }
    check_durations(duration_s, log_period_s)?;
    let t0 = stage.time_s();
    let n = (duration_s / log_period_s - 1e-9).ceil().max(0.0) as usize;
    let mut out = Vec::with_capacity((n + 1) * axes.len());
    let fallback: Vec<Option<Direction>> = axes
        .iter()
        .map(|&a| stage.drive(a).map(|d| d.direction()))
        .collect();
    for k in 0..=n {
        if k > 0 {
            let target = t0 + (k as f64 * log_period_s).min(duration_s);
            stage.advance(target - stage.time_s())?;
        }
        for (&axis, &fb) in axes.iter().zip(&fallback) {
            out.push(sample(stage, axis, fb));
        }
    }
    Ok(out)
}

fn sample(stage: &dyn Stage, axis: Axis, fallback: Option<Direction>) -> TrajectorySample {
    let active = stage.active_drive(axis);
    let x_um = stage
        .true_position_um()
        .map(|p| p[axis.index()])
        .unwrap_or(f64::NAN);
    TrajectorySample {
        t_s: stage.time_s(),
        axis,
        x_um,
        amplitude_v: active.map_or(0.0, |d| d.amplitude_v()),
        frequency_hz: active.map_or(0.0, |d| d.frequency_hz()),
        direction: active
            .map(|d| d.direction())
            .or(fallback)
            .unwrap_or(Direction::Forward),
    }
}

fn check_axis(stage: &dyn Stage, axis: Axis) -> Result<(), PlantError> {
    if stage.axes().contains(&axis) {
        Ok(())
    } else {
        Err(PlantError::NoSuchAxis(axis))
    }
}

fn check_durations(duration_s: f64, log_period_s: f64) -> Result<(), PlantError> {
    if !duration_s.is_finite() || duration_s < 0.0 {
        return Err(PlantError::OutOfRange {
            field: "duration_s",
            value: duration_s,
            allowed: "finite and at least 0 s".to_string(),
        });
    }
    if !log_period_s.is_finite() || log_period_s <= 0.0 {
        return Err(PlantError::OutOfRange {
            field: "log_period_s",
            value: log_period_s,
            allowed: "finite and greater than 0 s".to_string(),
        });
    }
    Ok(())
}
