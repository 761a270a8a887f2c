//! `manifest.json`: what a run was (script, arguments, seed, versions, host), what happened
//! (status, error with position, start/end) and what it produced (tables with schema and units).

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Lifecycle of a run. `crashed` and `unreadable` are never written: readers infer `crashed` for
/// a `running` run whose lock nobody holds, and show `unreadable` for a folder without a readable
/// manifest.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunStatus {
    Running,
    Completed,
    Failed,
    Interrupted,
    Crashed,
    Unreadable,
}

impl RunStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            RunStatus::Running => "running",
            RunStatus::Completed => "completed",
            RunStatus::Failed => "failed",
            RunStatus::Interrupted => "interrupted",
            RunStatus::Crashed => "crashed",
            RunStatus::Unreadable => "unreadable",
        }
    }
}

/// A script or imported module as it was when the run started.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScriptRecord {
    pub path: String,
    pub sha256: String,
    pub text: String,
}

/// A file the run's devices were read from besides the `--platform` file: a platform file opened
/// by `platform(path)` in the script, or a file a platform file names (`[stage] parameters`,
/// `[stage] map`, `[microscope] template`, a capture `path`). Checked unchanged on resume.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PlatformFile {
    /// Absolute path.
    pub path: String,
    pub sha256: String,
    /// Who opened it: `platform()`, or `<platform file> [section] key`.
    pub named_by: String,
}

/// An error that ended the run, with its position when the script caused it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorRecord {
    pub message: String,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub file: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub line: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub column: Option<usize>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TableColumn {
    pub name: String,
    pub dtype: String,
    #[serde(skip_serializing_if = "String::is_empty", default)]
    pub unit: String,
}

/// How a table is stored — a property of the table, declared once and applied to every write,
/// whatever part of the run produced its rows: its kind and, for a hive-partitioned table, the
/// partition column (`<name>/<column>=<value>/part-0.parquet`; else `<name>.parquet`).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct TableLayout {
    pub kind: String,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub partition_by: Option<String>,
}

/// One table of the run: its file(s) relative to the run folder, rows, schema, units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TableRecord {
    pub files: Vec<String>,
    pub rows: usize,
    pub kind: String,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub partition_by: Option<String>,
    pub schema: Vec<TableColumn>,
    pub units: BTreeMap<String, String>,
}

impl TableRecord {
    /// The layout the table was written with.
    pub fn layout(&self) -> TableLayout {
        TableLayout {
            kind: self.kind.clone(),
            partition_by: self.partition_by.clone(),
        }
    }
}

/// One resumption of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResumeRecord {
    pub at: String,
    pub script_sha256: String,
    pub reused_units: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub run_id: String,
    pub script: ScriptRecord,
    #[serde(default)]
    pub modules: Vec<ScriptRecord>,
    pub arguments: Vec<String>,
    pub params: serde_json::Map<String, serde_json::Value>,
    pub seed: u64,
    pub nanompc_version: String,
    pub git_revision: Option<String>,
    pub rustc_version: String,
    pub host: String,
    pub started_at: String,
    pub ended_at: Option<String>,
    pub status: RunStatus,
    pub error: Option<ErrorRecord>,
    #[serde(default)]
    pub resumes: Vec<ResumeRecord>,
    #[serde(default)]
    pub units_completed: usize,
    pub tables: BTreeMap<String, TableRecord>,
    /// Set for shard I/N of a sharded run (`nanompc run --shard`): only its units ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<super::shard::ShardSpec>,
    /// The platform file the run was started with (`nanompc run --platform`: absolute path,
    /// SHA-256 and text); `None`: the embedded platform. A resume and a merge run on the same
    /// file, unchanged, or refuse.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub platform: Option<ScriptRecord>,
    /// Every other file the devices were read from (platform files opened by `platform(path)`,
    /// the files platform files name), once per path with its SHA-256: a resume and a merge
    /// refuse, naming the file, when one changed.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub platform_files: Vec<PlatformFile>,
}
