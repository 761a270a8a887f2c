//! The localization tables (`docs/vision.md`, "Table `localization`"): `localization` (one row
//! per localized frame, [`Measurement`]) and `trial_localization` (the same columns after the
//! trial's `experiment, trial`, every frame a trial's SEM sensor localized) — each table's name
//! and columns defined once here, with the function that builds its frame.

use super::Measurement;
use crate::store::{ColumnDef, TableDef, EXPERIMENT, TRIAL};
use polars::prelude::*;

/// Column definitions of the localization tables.
pub mod col {
    use crate::store::ColumnDef;
    pub use crate::store::{EXPERIMENT, TRIAL};

    /// Acquisition time of the tip's image line.
    pub const T_S: ColumnDef = ColumnDef::f64("t_s");
    /// Tip position in the image (pixel-centre coordinates).
    pub const X_PX: ColumnDef = ColumnDef::f64("x_px");
    pub const Y_PX: ColumnDef = ColumnDef::f64("y_px");
    /// Tip position in stage coordinates.
    pub const X_UM: ColumnDef = ColumnDef::f64("x_um");
    pub const Y_UM: ColumnDef = ColumnDef::f64("y_um");
    /// Normalized cross-correlation at the integer peak.
    pub const SCORE: ColumnDef = ColumnDef::f64("score");
    /// `tracked`, `reacquired` or `lost`.
    pub const STATUS: ColumnDef = ColumnDef::str("status");
    /// True stage position at the tip's line (simulation; null when unknown).
    pub const X_TRUE_UM: ColumnDef = ColumnDef::f64("x_true_um");
    pub const Y_TRUE_UM: ColumnDef = ColumnDef::f64("y_true_um");
}

use col::*;

const LOCALIZATION_COLUMNS: [ColumnDef; 9] = [
    T_S, X_PX, Y_PX, X_UM, Y_UM, SCORE, STATUS, X_TRUE_UM, Y_TRUE_UM,
];

/// `experiment, trial` followed by `columns`.
const fn after_trial_keys(columns: [ColumnDef; 9]) -> [ColumnDef; 11] {
    let mut out = [EXPERIMENT; 11];
    out[1] = TRIAL;
    let mut i = 0;
    while i < columns.len() {
        out[i + 2] = columns[i];
        i += 1;
    }
    out
}

const TRIAL_LOCALIZATION_COLUMNS: [ColumnDef; 11] = after_trial_keys(LOCALIZATION_COLUMNS);

/// `localization`: one row per frame localized by a script's localizer.
pub const LOCALIZATION_TABLE: TableDef = TableDef {
    name: "localization",
    columns: &LOCALIZATION_COLUMNS,
};

/// `trial_localization`: every frame a trial's SEM sensor localized, after the trial's keys.
pub const TRIAL_LOCALIZATION_TABLE: TableDef = TableDef {
    name: "trial_localization",
    columns: &TRIAL_LOCALIZATION_COLUMNS,
};

/// The columns of the `localization` table of `rows`, in table order.
fn localization_columns(rows: &[Measurement]) -> Vec<Column> {
    let f =
        |c: ColumnDef, g: fn(&Measurement) -> f64| c.column(rows.iter().map(g).collect::<Vec<_>>());
    let o = |c: ColumnDef, g: fn(&Measurement) -> Option<f64>| {
        c.column(rows.iter().map(g).collect::<Vec<_>>())
    };
    vec![
        f(T_S, |m| m.t_s),
        f(X_PX, |m| m.x_px),
        f(Y_PX, |m| m.y_px),
        f(X_UM, |m| m.x_um),
        f(Y_UM, |m| m.y_um),
        f(SCORE, |m| m.score),
        STATUS.column(rows.iter().map(|m| m.status.as_str()).collect::<Vec<_>>()),
        o(X_TRUE_UM, |m| m.x_true_um),
        o(Y_TRUE_UM, |m| m.y_true_um),
    ]
}

/// The `localization` rows of `rows`.
pub fn localization_frame(rows: &[Measurement]) -> PolarsResult<DataFrame> {
    LOCALIZATION_TABLE.frame(localization_columns(rows))
}

/// The `trial_localization` rows of trial `trial` of experiment `exp`.
pub fn trial_localization_frame(
    exp: &str,
    trial: u64,
    rows: &[Measurement],
) -> PolarsResult<DataFrame> {
    let mut columns = vec![
        EXPERIMENT.column(vec![exp; rows.len()]),
        TRIAL.column(vec![trial as i64; rows.len()]),
    ];
    columns.extend(localization_columns(rows));
    TRIAL_LOCALIZATION_TABLE.frame(columns)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::LocalizationStatus;

    #[test]
    fn a_trial_s_localizations_are_the_localization_columns_after_the_trial_keys() {
        let names = TRIAL_LOCALIZATION_TABLE.column_names();
        assert_eq!(names[..2], ["experiment", "trial"]);
        assert_eq!(names[2..], LOCALIZATION_TABLE.column_names());
        let m = Measurement {
            t_s: 1.5,
            x_px: 10.0,
            y_px: 20.0,
            x_um: 1.0,
            y_um: 2.0,
            score: 0.9,
            status: LocalizationStatus::Tracked,
            x_true_um: None,
            y_true_um: Some(2.1),
        };
        let df = trial_localization_frame("e", 3, &[m, m]).unwrap();
        assert_eq!(df.shape(), (2, 11));
        assert_eq!(df.column("x_true_um").unwrap().null_count(), 2);
        let local = localization_frame(&[m]).unwrap();
        assert_eq!(
            local.column("status").unwrap().str().unwrap().get(0),
            Some("tracked")
        );
    }
}
