//! Error types of the velocity-map module: map construction and inversion, fitting from sweep
//! rows (naming the column and the row), and map files.

use crate::axis::{Axis, Direction, LabelError};
use std::path::PathBuf;

/// Errors of map construction, evaluation requests and inversion.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MapError {
    #[error("{field} = {value} is invalid: allowed {allowed}")]
    InvalidParameter {
        field: &'static str,
        value: f64,
        allowed: String,
    },
    #[error("invalid map coefficients: {reason}")]
    InvalidCoefficients { reason: String },
    #[error(
        "speed {speed_um_s} µm/s is not reachable by the {axis}/{direction} map solving for \
         {solving} at {fixed}: reachable speeds within bounds are {reachable_min_um_s:.4} to \
         {reachable_max_um_s:.4} µm/s"
    )]
    Unreachable {
        axis: Axis,
        direction: Direction,
        speed_um_s: f64,
        solving: &'static str,
        fixed: String,
        reachable_min_um_s: f64,
        reachable_max_um_s: f64,
    },
    #[error(
        "bounds {field} [{lo}, {hi}] do not overlap the usable range [{usable_lo}, {usable_hi}] \
         of the {axis}/{direction} map (fitted domain above the dead zone)"
    )]
    BoundsOutsideDomain {
        axis: Axis,
        direction: Direction,
        field: &'static str,
        lo: f64,
        hi: f64,
        usable_lo: f64,
        usable_hi: f64,
    },
    #[error("no velocity map for axis {axis}, direction {direction}")]
    MissingMap { axis: Axis, direction: Direction },
}

/// Errors of fitting maps from sweep rows. Row indices are 0-based positions in the slice given
/// to the fit.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    #[error("no sweep rows to fit")]
    NoRows,
    #[error("column `{column}`, row {row}: {source}")]
    BadLabel {
        column: &'static str,
        row: usize,
        #[source]
        source: LabelError,
    },
    #[error("column `{column}`, row {row}: value {value} is not finite")]
    NonFinite {
        column: &'static str,
        row: usize,
        value: f64,
    },
    #[error("column `{column}`, row {row}: value {value} is out of range (allowed {allowed})")]
    OutOfRange {
        column: &'static str,
        row: usize,
        value: f64,
        allowed: String,
    },
    #[error(
        "too few points for degree ({deg_a}, {deg_f}) in {axis}/{direction}: column `{column}` \
         has {found} {what} above the dead zone (rows {rows}), at least {needed} needed"
    )]
    TooFewPoints {
        axis: Axis,
        direction: Direction,
        deg_a: usize,
        deg_f: usize,
        column: &'static str,
        what: &'static str,
        found: usize,
        needed: usize,
        rows: String,
    },
    #[error(
        "{axis}/{direction}: mean velocity {mean_um_s} µm/s contradicts the sign convention \
         (forward positive, backward negative); rows {rows}"
    )]
    SignConvention {
        axis: Axis,
        direction: Direction,
        mean_um_s: f64,
        rows: String,
    },
    #[error(
        "{axis}/{direction}: the sweep points do not determine a degree ({deg_a}, {deg_f}) \
         polynomial (design matrix rank deficient)"
    )]
    RankDeficient {
        axis: Axis,
        direction: Direction,
        deg_a: usize,
        deg_f: usize,
    },
    #[error(
        "{axis}/{direction}: cross-validation could not evaluate any candidate degree ({reason})"
    )]
    NoCandidate {
        axis: Axis,
        direction: Direction,
        reason: String,
    },
    #[error("column `{column}` has {len} rows, column `{reference}` has {expected}")]
    ColumnLength {
        column: &'static str,
        len: usize,
        reference: &'static str,
        expected: usize,
    },
    #[error("invalid fit setting `{field}`: {reason}")]
    InvalidSettings { field: &'static str, reason: String },
    #[error(transparent)]
    Map(#[from] MapError),
}

/// Errors of reading and writing map files.
#[derive(Debug, thiserror::Error)]
pub enum MapFileError {
    #[error("cannot {action} map file {path}: {source}")]
    Io {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("map file {path} is not valid JSON for a velocity map: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("map file {path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
}
