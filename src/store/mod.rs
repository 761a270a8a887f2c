//! The run store: one folder per run with a `manifest.json` (provenance, status, tables), crash-safe
//! Parquet tables with units and key-value metadata, units of work for resume, and listing of
//! past runs. A run is owned through an OS advisory lock on `<run>/.lock`, held for the run's
//! lifetime (`lock.rs`); readers (`listing.rs`) never write.
//!
//! Architecture invariant: `store` knows nothing of Rhai, of the simulator or of the controller.
//! It stores named polars frames and small JSON records; everything above decides what they mean.

mod listing;
mod lock;
mod manifest;
pub mod parquet;
mod run;
mod schema;
pub mod shard;
mod table;
mod unit;

pub use listing::{check_table, list_runs, open_manifest, summarize, RunSummary, TableSummary};
pub use lock::{read_holder, LockHolder};
pub use manifest::{
    ErrorRecord, Manifest, PlatformFile, ResumeRecord, RunStatus, ScriptRecord, TableColumn,
    TableLayout, TableRecord,
};
pub use run::{sha256_hex, verify_platform, verify_platform_files, Run, RunSpec, DEFAULT_RUNS_DIR};
pub use schema::{ColumnDef, Dtype, TableDef, EXPERIMENT, TRIAL};
pub use table::{unit_of, units_of, validate_name, TableBuf, Value};
pub use unit::{committed_units, UnitChecksums, UnitRecord, UnitReuse};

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
    #[error("table name `{0}` is reserved: the run folder keeps its own `{0}/` folder")]
    ReservedName(String),
    #[error("{path} is not a nanompc run folder (no readable manifest.json): {reason}")]
    NotARun { path: String, reason: String },
    #[error("run {path} is still running: {holder} holds its lock")]
    Live { path: String, holder: String },
    #[error("run {path} already completed; nothing to resume")]
    AlreadyCompleted { path: String },
    #[error("no table `{0}` in this run")]
    NoSuchTable(String),
    #[error("unit of work `{key}`: {reason}")]
    Unit { key: String, reason: String },
    #[error(
        "platform file {path} {reason}; the run was started with it (sha256 {sha256}): restore \
         it, or start a new run"
    )]
    PlatformChanged {
        path: String,
        reason: String,
        sha256: String,
    },
    #[error(
        "--platform {given} is not the platform the run was started with ({recorded}); resume \
         without --platform to use the recorded one"
    )]
    PlatformMismatch { given: String, recorded: String },
}

impl StoreError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> StoreError {
        StoreError::Io {
            path: path.display().to_string(),
            source,
        }
    }
}
