//! The fit's tables (`docs/velocity_map.md`): `sweep` (one measured operating point per row,
//! [`SweepRow`]), `map_residuals` ([`ResidualRow`]) and `map_coefficients` ([`CoefficientRow`])
//! — each table's name and columns defined once here, with the function that builds its frame;
//! the sweep writer, the CSV importer, the reader of a sweep for a re-fit (errors naming the
//! column and the row) and the report use these definitions.

use super::fit::{CoefficientRow, ResidualRow};
use super::rows::SweepRow;
use crate::store::{ColumnDef, TableDef};
use polars::prelude::*;

/// Column definitions of the fit's tables (a name shared by two tables is one definition).
pub mod col {
    use crate::store::ColumnDef;

    /// `x`, `y` or `z`.
    pub const AXIS: ColumnDef = ColumnDef::str("axis");
    /// `forward` or `backward`.
    pub const DIRECTION: ColumnDef = ColumnDef::str("direction");
    pub const AMPLITUDE_V: ColumnDef = ColumnDef::f64("amplitude_v");
    pub const FREQUENCY_HZ: ColumnDef = ColumnDef::f64("frequency_hz");
    /// 0-based repeat of the operating point.
    pub const REPEAT: ColumnDef = ColumnDef::i64("repeat");
    /// Signed: forward positive, backward negative.
    pub const VELOCITY_UM_S: ColumnDef = ColumnDef::f64("velocity_um_s");
    /// Standard error of the slope.
    pub const VELOCITY_SE_UM_S: ColumnDef = ColumnDef::f64("velocity_se_um_s");
    /// R² of the position-vs-time regression.
    pub const R2: ColumnDef = ColumnDef::f64("r2");
    /// Position samples used (lost samples excluded).
    pub const N_SAMPLES: ColumnDef = ColumnDef::i64("n_samples");
    /// Measurement window.
    pub const WINDOW_S: ColumnDef = ColumnDef::f64("window_s");
    /// `truth`, `sem`, …
    pub const SOURCE: ColumnDef = ColumnDef::str("source");

    /// `map_residuals`: the 0-based index of the sweep row.
    pub const ROW: ColumnDef = ColumnDef::i64("row");
    pub const FITTED_UM_S: ColumnDef = ColumnDef::f64("fitted_um_s");
    /// Measured − fitted.
    pub const RESIDUAL_UM_S: ColumnDef = ColumnDef::f64("residual_um_s");

    /// `map_coefficients`: the powers of a and f of the term.
    pub const POWER_A: ColumnDef = ColumnDef::i64("power_a");
    pub const POWER_F: ColumnDef = ColumnDef::i64("power_f");
    pub const COEFFICIENT_SCALED_UM_S: ColumnDef = ColumnDef::f64("coefficient_scaled_um_s");
    pub const COEFFICIENT_RAW: ColumnDef = ColumnDef::f64("coefficient_raw");
}

use col::*;

/// `sweep`: one row per measured operating point and repeat ([`SweepRow`]).
pub const SWEEP_TABLE: TableDef = TableDef {
    name: "sweep",
    columns: &[
        AXIS,
        DIRECTION,
        AMPLITUDE_V,
        FREQUENCY_HZ,
        REPEAT,
        VELOCITY_UM_S,
        VELOCITY_SE_UM_S,
        R2,
        N_SAMPLES,
        WINDOW_S,
        SOURCE,
    ],
};

/// `map_residuals`: every sweep row a map was fitted to, with the fitted value ([`ResidualRow`]).
pub const MAP_RESIDUALS_TABLE: TableDef = TableDef {
    name: "map_residuals",
    columns: &[
        AXIS,
        DIRECTION,
        ROW,
        AMPLITUDE_V,
        FREQUENCY_HZ,
        VELOCITY_UM_S,
        FITTED_UM_S,
        RESIDUAL_UM_S,
    ],
};

/// `map_coefficients`: the coefficients of every fitted map ([`CoefficientRow`]).
pub const MAP_COEFFICIENTS_TABLE: TableDef = TableDef {
    name: "map_coefficients",
    columns: &[
        AXIS,
        DIRECTION,
        POWER_A,
        POWER_F,
        COEFFICIENT_SCALED_UM_S,
        COEFFICIENT_RAW,
    ],
};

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

/// The `sweep` table of `rows`.
pub fn sweep_frame(rows: &[SweepRow]) -> PolarsResult<DataFrame> {
    let f =
        |c: ColumnDef, g: fn(&SweepRow) -> f64| c.column(rows.iter().map(g).collect::<Vec<_>>());
    let n = |c: ColumnDef, g: fn(&SweepRow) -> u32| {
        c.column(rows.iter().map(|r| g(r) as i64).collect::<Vec<_>>())
    };
    let t =
        |c: ColumnDef, g: fn(&SweepRow) -> &str| c.column(rows.iter().map(g).collect::<Vec<_>>());
    SWEEP_TABLE.frame(vec![
        t(AXIS, |r| r.axis.as_str()),
        t(DIRECTION, |r| r.direction.as_str()),
        f(AMPLITUDE_V, |r| r.amplitude_v),
        f(FREQUENCY_HZ, |r| r.frequency_hz),
        n(REPEAT, |r| r.repeat),
        f(VELOCITY_UM_S, |r| r.velocity_um_s),
        f(VELOCITY_SE_UM_S, |r| r.velocity_se_um_s),
        f(R2, |r| r.r2),
        n(N_SAMPLES, |r| r.n_samples),
        f(WINDOW_S, |r| r.window_s),
        t(SOURCE, |r| r.source.as_str()),
    ])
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
    for c in SWEEP_TABLE.columns {
        column(df, c.name)?;
    }
    let axis = labels(df, AXIS.name)?;
    let direction = labels(df, DIRECTION.name)?;
    let amplitude_v = floats(df, AMPLITUDE_V.name)?;
    let frequency_hz = floats(df, FREQUENCY_HZ.name)?;
    let repeat = counts(df, REPEAT.name)?;
    let velocity_um_s = floats(df, VELOCITY_UM_S.name)?;
    let velocity_se_um_s = floats(df, VELOCITY_SE_UM_S.name)?;
    let r2 = floats(df, R2.name)?;
    let n_samples = counts(df, N_SAMPLES.name)?;
    let window_s = floats(df, WINDOW_S.name)?;
    let source = labels(df, SOURCE.name)?;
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
    let f =
        |c: ColumnDef, g: fn(&ResidualRow) -> f64| c.column(rows.iter().map(g).collect::<Vec<_>>());
    MAP_RESIDUALS_TABLE.frame(vec![
        AXIS.column(rows.iter().map(|r| r.axis.as_str()).collect::<Vec<_>>()),
        DIRECTION.column(
            rows.iter()
                .map(|r| r.direction.as_str())
                .collect::<Vec<_>>(),
        ),
        ROW.column(rows.iter().map(|r| r.row as i64).collect::<Vec<_>>()),
        f(AMPLITUDE_V, |r| r.amplitude_v),
        f(FREQUENCY_HZ, |r| r.frequency_hz),
        f(VELOCITY_UM_S, |r| r.velocity_um_s),
        f(FITTED_UM_S, |r| r.fitted_um_s),
        f(RESIDUAL_UM_S, |r| r.residual_um_s),
    ])
}

/// The `map_coefficients` table.
pub fn coefficient_frame(rows: &[CoefficientRow]) -> PolarsResult<DataFrame> {
    let f = |c: ColumnDef, g: fn(&CoefficientRow) -> f64| {
        c.column(rows.iter().map(g).collect::<Vec<_>>())
    };
    let n = |c: ColumnDef, g: fn(&CoefficientRow) -> usize| {
        c.column(rows.iter().map(|r| g(r) as i64).collect::<Vec<_>>())
    };
    MAP_COEFFICIENTS_TABLE.frame(vec![
        AXIS.column(rows.iter().map(|r| r.axis.as_str()).collect::<Vec<_>>()),
        DIRECTION.column(
            rows.iter()
                .map(|r| r.direction.as_str())
                .collect::<Vec<_>>(),
        ),
        n(POWER_A, |r| r.power_a),
        n(POWER_F, |r| r.power_f),
        f(COEFFICIENT_SCALED_UM_S, |r| r.coefficient_scaled_um_s),
        f(COEFFICIENT_RAW, |r| r.coefficient_raw),
    ])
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
            SWEEP_TABLE.column_names()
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
