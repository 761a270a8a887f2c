//! Trajectory logging at a chosen rate (never per integration step): rows of the `trajectory`
//! table recorded while a stage is driven or coasts, and the table's definition
//! ([`TRAJECTORY_TABLE`]) with the function that builds its frame.

use super::{Drive, PlantError, Stage};
use crate::axis::{Axis, Direction};
use crate::store::{ColumnDef, TableDef};
use polars::prelude::{DataFrame, PolarsResult};
use serde::Serialize;

/// Column definitions of the `trajectory` table.
pub mod col {
    use crate::store::ColumnDef;

    pub const T_S: ColumnDef = ColumnDef::f64("t_s");
    /// `x`, `y` or `z`.
    pub const AXIS: ColumnDef = ColumnDef::str("axis");
    pub const X_UM: ColumnDef = ColumnDef::f64("x_um");
    pub const AMPLITUDE_V: ColumnDef = ColumnDef::f64("amplitude_v");
    pub const FREQUENCY_HZ: ColumnDef = ColumnDef::f64("frequency_hz");
    /// `forward` or `backward`.
    pub const DIRECTION: ColumnDef = ColumnDef::str("direction");
}

/// `trajectory`: the logged samples of `Stage.drive` / `Stage.record` ([`TrajectorySample`]).
pub const TRAJECTORY_TABLE: TableDef = TableDef {
    name: "trajectory",
    columns: &[
        col::T_S,
        col::AXIS,
        col::X_UM,
        col::AMPLITUDE_V,
        col::FREQUENCY_HZ,
        col::DIRECTION,
    ],
};

/// The `trajectory` rows of `rows`.
pub fn trajectory_frame(rows: &[TrajectorySample]) -> PolarsResult<DataFrame> {
    let f = |c: ColumnDef, g: fn(&TrajectorySample) -> f64| {
        c.column(rows.iter().map(g).collect::<Vec<_>>())
    };
    TRAJECTORY_TABLE.frame(vec![
        f(col::T_S, |r| r.t_s),
        col::AXIS.column(rows.iter().map(|r| r.axis.as_str()).collect::<Vec<_>>()),
        f(col::X_UM, |r| r.x_um),
        f(col::AMPLITUDE_V, |r| r.amplitude_v),
        f(col::FREQUENCY_HZ, |r| r.frequency_hz),
        col::DIRECTION.column(
            rows.iter()
                .map(|r| r.direction.as_str())
                .collect::<Vec<_>>(),
        ),
    ])
}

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
