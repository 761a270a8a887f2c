//! The fit's tables as polars frames: `sweep` rows to and from a frame (reading a Parquet sweep
//! back for a re-fit, with errors naming the column and the row), and the `map_residuals` /
//! `map_coefficients` report tables.

use super::fit::{CoefficientRow, ResidualRow};
use super::rows::{SweepRow, SWEEP_COLUMNS};
use polars::prelude::*;

/// A sweep frame that cannot be read as sweep rows.
#[derive(Debug, thiserror::Error)]
pub enum SweepTableError {
    #[error("missing column `{column}` (the sweep table has: {present})")]
    MissingColumn { column: String, present: String },
    #[error("column `{column}` has type {found}, expected {expected}")]
    WrongType {
        column: String,
        found: String,
        expected: &'static str,
    },
    #[error("column `{column}`, row {row}: value is missing (null)")]
    Null { column: String, row: usize },
    #[error("column `{column}`, row {row}: value {value} is not a non-negative integer")]
    NotACount {
        column: String,
        row: usize,
        value: f64,
    },
    #[error(transparent)]
    Polars(#[from] PolarsError),
}

/// The `sweep` table of `rows`, columns in [`SWEEP_COLUMNS`] order.
pub fn sweep_frame(rows: &[SweepRow]) -> PolarsResult<DataFrame> {
    df!(
        "axis" => rows.iter().map(|r| r.axis.as_str()).collect::<Vec<_>>(),
        "direction" => rows.iter().map(|r| r.direction.as_str()).collect::<Vec<_>>(),
        "amplitude_v" => rows.iter().map(|r| r.amplitude_v).collect::<Vec<_>>(),
        "frequency_hz" => rows.iter().map(|r| r.frequency_hz).collect::<Vec<_>>(),
        "repeat" => rows.iter().map(|r| r.repeat as i64).collect::<Vec<_>>(),
        "velocity_um_s" => rows.iter().map(|r| r.velocity_um_s).collect::<Vec<_>>(),
        "velocity_se_um_s" => rows.iter().map(|r| r.velocity_se_um_s).collect::<Vec<_>>(),
        "r2" => rows.iter().map(|r| r.r2).collect::<Vec<_>>(),
        "n_samples" => rows.iter().map(|r| r.n_samples as i64).collect::<Vec<_>>(),
        "window_s" => rows.iter().map(|r| r.window_s).collect::<Vec<_>>(),
        "source" => rows.iter().map(|r| r.source.as_str()).collect::<Vec<_>>(),
    )
}

fn column<'a>(df: &'a DataFrame, name: &str) -> Result<&'a Column, SweepTableError> {
    df.column(name).map_err(|_| SweepTableError::MissingColumn {
        column: name.to_string(),
        present: df
            .get_column_names()
            .iter()
            .map(|s| s.to_string())
            .collect::<Vec<_>>()
            .join(", "),
    })
}

fn floats(df: &DataFrame, name: &str) -> Result<Vec<f64>, SweepTableError> {
    let c = column(df, name)?;
    if !c.dtype().is_primitive_numeric() {
        return Err(SweepTableError::WrongType {
            column: name.into(),
            found: c.dtype().to_string(),
            expected: "a number",
        });
    }
    let c = c.cast(&DataType::Float64)?;
    c.f64()?
        .iter()
        .enumerate()
        .map(|(row, v)| {
            v.ok_or(SweepTableError::Null {
                column: name.into(),
                row,
            })
        })
        .collect()
}

fn counts(df: &DataFrame, name: &str) -> Result<Vec<u32>, SweepTableError> {
    floats(df, name)?
        .into_iter()
        .enumerate()
        .map(|(row, v)| {
            if v >= 0.0 && v.fract() == 0.0 && v <= u32::MAX as f64 {
                Ok(v as u32)
            } else {
                Err(SweepTableError::NotACount {
                    column: name.into(),
                    row,
                    value: v,
                })
            }
        })
        .collect()
}

fn labels(df: &DataFrame, name: &str) -> Result<Vec<String>, SweepTableError> {
    let c = column(df, name)?;
    let s = c.str().map_err(|_| SweepTableError::WrongType {
        column: name.into(),
        found: c.dtype().to_string(),
        expected: "text",
    })?;
    s.iter()
        .enumerate()
        .map(|(row, v)| {
            v.map(str::to_string).ok_or(SweepTableError::Null {
                column: name.into(),
                row,
            })
        })
        .collect()
}

/// Reads sweep rows from a frame (e.g. a Parquet `sweep` table). Labels and values are checked
/// later by the fit, which names the column and row of any invalid entry.
pub fn rows_from_frame(df: &DataFrame) -> Result<Vec<SweepRow>, SweepTableError> {
    for (name, _) in SWEEP_COLUMNS {
        column(df, name)?;
    }
    let axis = labels(df, "axis")?;
    let direction = labels(df, "direction")?;
    let amplitude_v = floats(df, "amplitude_v")?;
    let frequency_hz = floats(df, "frequency_hz")?;
    let repeat = counts(df, "repeat")?;
    let velocity_um_s = floats(df, "velocity_um_s")?;
    let velocity_se_um_s = floats(df, "velocity_se_um_s")?;
    let r2 = floats(df, "r2")?;
    let n_samples = counts(df, "n_samples")?;
    let window_s = floats(df, "window_s")?;
    let source = labels(df, "source")?;
    Ok((0..df.height())
        .map(|i| SweepRow {
            axis: axis[i].clone(),
            direction: direction[i].clone(),
            amplitude_v: amplitude_v[i],
            frequency_hz: frequency_hz[i],
            repeat: repeat[i],
            velocity_um_s: velocity_um_s[i],
            velocity_se_um_s: velocity_se_um_s[i],
            r2: r2[i],
            n_samples: n_samples[i],
            window_s: window_s[i],
            source: source[i].clone(),
        })
        .collect())
}

/// The `map_residuals` table.
pub fn residual_frame(rows: &[ResidualRow]) -> PolarsResult<DataFrame> {
    df!(
        "axis" => rows.iter().map(|r| r.axis.as_str()).collect::<Vec<_>>(),
        "direction" => rows.iter().map(|r| r.direction.as_str()).collect::<Vec<_>>(),
        "row" => rows.iter().map(|r| r.row as i64).collect::<Vec<_>>(),
        "amplitude_v" => rows.iter().map(|r| r.amplitude_v).collect::<Vec<_>>(),
        "frequency_hz" => rows.iter().map(|r| r.frequency_hz).collect::<Vec<_>>(),
        "velocity_um_s" => rows.iter().map(|r| r.velocity_um_s).collect::<Vec<_>>(),
        "fitted_um_s" => rows.iter().map(|r| r.fitted_um_s).collect::<Vec<_>>(),
        "residual_um_s" => rows.iter().map(|r| r.residual_um_s).collect::<Vec<_>>(),
    )
}

/// The `map_coefficients` table.
pub fn coefficient_frame(rows: &[CoefficientRow]) -> PolarsResult<DataFrame> {
    df!(
        "axis" => rows.iter().map(|r| r.axis.as_str()).collect::<Vec<_>>(),
        "direction" => rows.iter().map(|r| r.direction.as_str()).collect::<Vec<_>>(),
        "power_a" => rows.iter().map(|r| r.power_a as i64).collect::<Vec<_>>(),
        "power_f" => rows.iter().map(|r| r.power_f as i64).collect::<Vec<_>>(),
        "coefficient_scaled_um_s" => rows.iter().map(|r| r.coefficient_scaled_um_s).collect::<Vec<_>>(),
        "coefficient_raw" => rows.iter().map(|r| r.coefficient_raw).collect::<Vec<_>>(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::axis::{Axis, Direction};

    fn row(a: f64) -> SweepRow {
        SweepRow::new(
            Axis::Y,
            Direction::Forward,
            a,
            20.0,
            0,
            17.2,
            0.01,
            0.999,
            40,
            10.0,
            "truth",
        )
    }

    #[test]
    fn sweep_rows_round_trip_through_a_frame() {
        let rows = vec![row(90.0), row(40.0)];
        let df = sweep_frame(&rows).unwrap();
        assert_eq!(
            df.get_column_names()
                .iter()
                .map(|s| s.as_str())
                .collect::<Vec<_>>(),
            SWEEP_COLUMNS.iter().map(|(n, _)| *n).collect::<Vec<_>>()
        );
        assert_eq!(rows_from_frame(&df).unwrap(), rows);
    }

    #[test]
    fn bad_frames_name_column_and_row() {
        let df = sweep_frame(&[row(90.0)]).unwrap().drop("r2").unwrap();
        let e = rows_from_frame(&df).unwrap_err().to_string();
        assert!(e.starts_with("missing column `r2`"), "{e}");
        let mut df = sweep_frame(&[row(90.0), row(40.0)]).unwrap();
        df.replace(
            "amplitude_v",
            Column::new("amplitude_v".into(), [Some(1.0), None]),
        )
        .unwrap();
        let e = rows_from_frame(&df).unwrap_err().to_string();
        assert_eq!(e, "column `amplitude_v`, row 1: value is missing (null)");
        let mut df = sweep_frame(&[row(90.0)]).unwrap();
        df.replace("axis", Column::new("axis".into(), [1i64]))
            .unwrap();
        let e = rows_from_frame(&df).unwrap_err().to_string();
        assert_eq!(e, "column `axis` has type i64, expected text");
    }
}
