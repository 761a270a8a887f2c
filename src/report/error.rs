//! Errors of the report module: a folder that is not a run, an unreadable table, a figure that
//! cannot be drawn from the tables present, drawing and file errors.

use crate::store::StoreError;

/// Errors of [`build_report`](super::build_report) and [`plot`](super::plot).
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The folder has no readable `manifest.json`.
    #[error("{path} is not a nanompc run folder: {reason}")]
    NotARun { path: String, reason: String },
    /// A table exists but could not be read or has an unusable column.
    #[error("table `{table}`: {reason}")]
    Table { table: String, reason: String },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Polars(#[from] polars::error::PolarsError),
    /// Figure numbers are those of the paper: 2 and 5–10.
    #[error("no figure {0}: the report draws figures 2, 5, 6, 7, 8, 9 and 10 (paper numbering)")]
    UnknownFigure(u32),
    /// The run lacks the tables or columns a figure needs.
    #[error("figure {figure} skipped: {reason}")]
    FigureUnavailable { figure: u32, reason: String },
    /// plotters failed while drawing.
    #[error("figure {figure}: drawing failed: {message}")]
    Draw { figure: u32, message: String },
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    /// Unknown `--format`.
    #[error("unknown image format `{0}` (expected png or svg)")]
    UnknownFormat(String),
}
