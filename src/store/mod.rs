//! The run store: one folder per run with a `manifest.json` (provenance, status, tables), crash-safe
//! Parquet tables with units and key-value metadata, units of work for resume, and listing of
//! past runs.
//!
//! Architecture invariant: `store` knows nothing of Rhai, of the simulator or of the controller.
//! It stores named polars frames and small JSON records; everything above decides what they mean.

mod manifest;
pub mod parquet;
mod run;
pub mod shard;
mod table;

pub use manifest::{
    ErrorRecord, Manifest, ResumeRecord, RunStatus, ScriptRecord, TableColumn, TableRecord,
};
pub use run::{
    list_runs, open_manifest, process_alive, sha256_hex, summarize, Run, RunSpec, RunSummary,
    UnitRecord, DEFAULT_RUNS_DIR,
};
pub use table::{unit_of, units_of, validate_name, TableBuf, Value};

use std::path::Path;

/// Errors of the run store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("parquet {path}: {source}")]
    Parquet {
        path: String,
        #[source]
        source: polars::error::PolarsError,
    },
    #[error(transparent)]
    Polars(#[from] polars::error::PolarsError),
    #[error("table `{table}`, row {row}: {reason}")]
    Row {
        table: String,
        row: usize,
        reason: String,
    },
    #[error("table `{table}`: appended columns ({got}) do not match the table ({expected})")]
    Schema {
        table: String,
        expected: String,
        got: String,
    },
    #[error("invalid {kind} name `{name}`: use letters, digits, `_` or `-` (at most 128)")]
    InvalidName { kind: &'static str, name: String },
    #[error("{path} is not a nanompc run folder (no readable manifest.json): {reason}")]
    NotARun { path: String, reason: String },
    #[error("run {path} is still running (process {pid} holds its lock)")]
    Live { path: String, pid: u32 },
    #[error("run {path} already completed; nothing to resume")]
    AlreadyCompleted { path: String },
    #[error("no table `{0}` in this run")]
    NoSuchTable(String),
    #[error("unit of work `{key}`: {reason}")]
    Unit { key: String, reason: String },
}

impl StoreError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> StoreError {
        StoreError::Io {
            path: path.display().to_string(),
            source,
        }
    }
}
