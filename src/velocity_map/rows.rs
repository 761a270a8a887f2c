//! The `sweep` table row (one measured operating point; the table's definition is
//! `tables::SWEEP_TABLE`) and its validation for fitting: labels, finite values and ranges, with
//! errors naming the column and the 0-based row index.

use super::error::FitError;
use super::tables::col;
use crate::axis::{Axis, Direction};
use serde::{Deserialize, Serialize};

/// One row of the `sweep` table ([`SWEEP_TABLE`](super::tables::SWEEP_TABLE)): the velocity
/// measured at one operating point and repeat. Labels are kept as text so that rows read from a
/// file are validated by the fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepRow {
    /// "x", "y" or "z".
    pub axis: String,
    /// "forward" or "backward".
    pub direction: String,
    pub amplitude_v: f64,
    pub frequency_hz: f64,
    pub repeat: u32,
    /// Slope of the position-vs-time regression [µm/s], signed (forward positive).
    pub velocity_um_s: f64,
    /// Standard error of the slope [µm/s].
    pub velocity_se_um_s: f64,
    /// R² of the regression.
    pub r2: f64,
    /// Position samples used (lost samples excluded).
    pub n_samples: u32,
    /// Measurement window [s].
    pub window_s: f64,
    /// Measurement source ("truth" for the stage's true position, "sem" for the localizer).
    pub source: String,
}

/// A validated row reduced to what the fit uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Point {
    pub row: usize,
    pub amplitude_v: f64,
    pub frequency_hz: f64,
    pub velocity_um_s: f64,
}

/// Validated rows of one (axis, direction), in row order.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Group {
    pub axis: Axis,
    pub direction: Direction,
    pub points: Vec<Point>,
}

/// Validates every row and groups them by (axis, direction), sorted by axis then direction.
pub(crate) fn validate_and_group(rows: &[SweepRow]) -> Result<Vec<Group>, FitError> {
    if rows.is_empty() {
        return Err(FitError::NoRows);
    }
    let mut groups: Vec<Group> = Vec::new();
    for (k, r) in rows.iter().enumerate() {
        let axis: Axis = r.axis.parse().map_err(|source| FitError::BadLabel {
            column: col::AXIS.name,
            row: k,
            source,
        })?;
        let direction: Direction = r.direction.parse().map_err(|source| FitError::BadLabel {
            column: col::DIRECTION.name,
            row: k,
            source,
        })?;
        for (column, value) in [
            (col::AMPLITUDE_V.name, r.amplitude_v),
            (col::FREQUENCY_HZ.name, r.frequency_hz),
            (col::VELOCITY_UM_S.name, r.velocity_um_s),
            (col::VELOCITY_SE_UM_S.name, r.velocity_se_um_s),
            (col::R2.name, r.r2),
            (col::WINDOW_S.name, r.window_s),
        ] {
            if !value.is_finite() {
                return Err(FitError::NonFinite {
                    column,
                    row: k,
                    value,
                });
            }
        }
        let range_checks: [(&'static str, f64, bool, &str); 4] = [
            (
                col::AMPLITUDE_V.name,
                r.amplitude_v,
                r.amplitude_v >= 0.0,
                "≥ 0 V",
            ),
            (
                col::FREQUENCY_HZ.name,
                r.frequency_hz,
                r.frequency_hz > 0.0,
                "> 0 Hz",
            ),
            (
                col::VELOCITY_SE_UM_S.name,
                r.velocity_se_um_s,
                r.velocity_se_um_s >= 0.0,
                "≥ 0 µm/s",
            ),
            (col::WINDOW_S.name, r.window_s, r.window_s >= 0.0, "≥ 0 s"),
        ];
        for (column, value, ok, allowed) in range_checks {
            if !ok {
                return Err(FitError::OutOfRange {
                    column,
                    row: k,
                    value,
                    allowed: allowed.to_string(),
                });
            }
        }
        let point = Point {
            row: k,
            amplitude_v: r.amplitude_v,
            frequency_hz: r.frequency_hz,
            velocity_um_s: r.velocity_um_s,
        };
        match groups
            .iter_mut()
            .find(|g| g.axis == axis && g.direction == direction)
        {
            Some(g) => g.points.push(point),
            None => groups.push(Group {
                axis,
                direction,
                points: vec![point],
            }),
        }
    }
    groups.sort_by_key(|g| (g.axis, g.direction));
    Ok(groups)
}

/// "3, 7, 12" or "3, 7, 12, … (40 rows)" for error messages.
pub(crate) fn row_list(points: &[Point]) -> String {
    const SHOWN: usize = 8;
    let mut s: Vec<String> = points
        .iter()
        .take(SHOWN)
        .map(|p| p.row.to_string())
        .collect();
    if points.len() > SHOWN {
        s.push(format!("… ({} rows)", points.len()));
    }
    if s.is_empty() {
        "none".into()
    } else {
        s.join(", ")
    }
}

impl SweepRow {
    /// A row with typed labels (the text forms are stored).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        axis: Axis,
        direction: Direction,
        amplitude_v: f64,
        frequency_hz: f64,
        repeat: u32,
        velocity_um_s: f64,
        velocity_se_um_s: f64,
        r2: f64,
        n_samples: u32,
        window_s: f64,
        source: &str,
    ) -> SweepRow {
        SweepRow {
            axis: axis.as_str().to_string(),
            direction: direction.as_str().to_string(),
            amplitude_v,
            frequency_hz,
            repeat,
            velocity_um_s,
            velocity_se_um_s,
            r2,
            n_samples,
            window_s,
            source: source.to_string(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(axis: &str, dir: &str, a: f64, f: f64, v: f64) -> SweepRow {
        SweepRow {
            axis: axis.into(),
            direction: dir.into(),
            amplitude_v: a,
            frequency_hz: f,
            repeat: 0,
            velocity_um_s: v,
            velocity_se_um_s: 0.01,
            r2: 0.99,
            n_samples: 20,
            window_s: 10.0,
            source: "truth".into(),
        }
    }

    #[test]
    fn errors_name_column_and_row() {
        let mut rows = vec![
            row("x", "forward", 40.0, 5.0, 1.0),
            row("y", "backward", 40.0, 5.0, -1.0),
        ];
        rows.push(row("w", "forward", 40.0, 5.0, 1.0));
        let e = validate_and_group(&rows).unwrap_err().to_string();
        assert!(
            e.starts_with("column `axis`, row 2: unknown axis `w`"),
            "{e}"
        );
        rows[2] = row("x", "sideways", 40.0, 5.0, 1.0);
        let e = validate_and_group(&rows).unwrap_err().to_string();
        assert!(e.starts_with("column `direction`, row 2"), "{e}");
        rows[2] = row("x", "-", 40.0, 5.0, f64::INFINITY);
        let e = validate_and_group(&rows).unwrap_err().to_string();
        assert_eq!(e, "column `velocity_um_s`, row 2: value inf is not finite");
        rows[2] = row("x", "-", 40.0, 0.0, -1.0);
        let e = validate_and_group(&rows).unwrap_err().to_string();
        assert!(
            e.starts_with("column `frequency_hz`, row 2: value 0 is out of range"),
            "{e}"
        );
        rows[2].frequency_hz = 3.0;
        rows[2].r2 = f64::NAN;
        let e = validate_and_group(&rows).unwrap_err().to_string();
        assert!(e.starts_with("column `r2`, row 2"), "{e}");
        assert_eq!(validate_and_group(&[]).unwrap_err(), FitError::NoRows);
    }

    #[test]
    fn groups_are_sorted_and_keep_row_indices() {
        let rows = vec![
            row("y", "backward", 40.0, 5.0, -1.0),
            row("x", "forward", 40.0, 5.0, 1.0),
            row("y", "backward", 60.0, 5.0, -2.0),
        ];
        let g = validate_and_group(&rows).unwrap();
        assert_eq!(g.len(), 2);
        assert_eq!((g[0].axis, g[0].direction), (Axis::X, Direction::Forward));
        assert_eq!(
            g[1].points.iter().map(|p| p.row).collect::<Vec<_>>(),
            vec![0, 2]
        );
    }
}
