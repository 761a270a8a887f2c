//! Reading run folders without owning them (`nanompc runs`, `nanompc show`, reports): the
//! effective status of a run, and a check of every table file the manifest records.
//!
//! Invariants: nothing here writes. A folder under the runs folder is always listed — a folder
//! whose manifest cannot be read shows as `unreadable` with the reason, never silently dropped.
//! A table file that is missing or cannot be read is reported with its path, never counted as
//! zero rows.

use super::lock;
use super::manifest::{Manifest, RunStatus, TableRecord};
use super::parquet;
use super::run::{read_manifest, MANIFEST};
use super::unit::committed_units;
use super::StoreError;
use std::fs;
use std::path::{Path, PathBuf};

/// One table of a listed run: rows from the Parquet footers, or what is wrong with a file.
#[derive(Debug, Clone, PartialEq)]
pub struct TableSummary {
    pub name: String,
    /// Rows in the files that could be read.
    pub rows: usize,
    /// The first damaged file (path relative to the run folder) and why, if any.
    pub damage: Option<String>,
}

/// What `nanompc runs` lists for each run.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub dir: PathBuf,
    /// The run id (the folder name for an unreadable run).
    pub run_id: String,
    pub script: String,
    pub started_at: String,
    pub duration_s: Option<f64>,
    pub status: RunStatus,
    /// Why the run is `unreadable`.
    pub problem: Option<String>,
    pub tables: Vec<TableSummary>,
    /// Committed units of work on disk (kept until the run completes; reused by `--resume`).
    pub units_on_disk: usize,
}

impl RunSummary {
    /// Whether something of this run cannot be read (its manifest or a table file).
    pub fn is_damaged(&self) -> bool {
        self.problem.is_some() || self.tables.iter().any(|t| t.damage.is_some())
    }
}

/// The status a reader should show: a `running` run whose lock nobody holds has crashed.
fn effective_status(dir: &Path, m: &Manifest) -> RunStatus {
    if m.status == RunStatus::Running && !lock::is_held(dir) {
        RunStatus::Crashed
    } else {
        m.status
    }
}

/// Checks every file of a table record (footer and row count): rows, or the first file that
/// is missing or unreadable, named relative to the run folder, with the reason.
pub fn check_table(dir: &Path, rec: &TableRecord) -> (usize, Option<String>) {
    let mut rows = 0;
    if rec.files.is_empty() {
        return (0, Some("the manifest lists no file".into()));
    }
    for f in &rec.files {
        match parquet::count_rows(&dir.join(f)) {
            Ok(n) => rows += n,
            Err(e) => {
                let reason = match e {
                    StoreError::Io { source, .. } => source.to_string(),
                    StoreError::Parquet { source, .. } => source.to_string(),
                    other => other.to_string(),
                };
                return (rows, Some(format!("{f}: {reason}")));
            }
        }
    }
    (rows, None)
}

/// Lists the runs under `root`: readable runs oldest first, with their effective status (a
/// `running` run whose lock nobody holds shows as `crashed`) and row counts read from the
/// Parquet footers; then folders without a readable manifest, as `unreadable`. A `root` that is
/// not a folder is an error.
pub fn list_runs(root: &Path) -> Result<Vec<RunSummary>, StoreError> {
    let io = |e| StoreError::io(root, e);
    let meta = fs::metadata(root).map_err(io)?;
    if !meta.is_dir() {
        return Err(io(std::io::Error::new(
            std::io::ErrorKind::NotADirectory,
            "not a folder",
        )));
    }
    let mut readable = Vec::new();
    let mut broken = Vec::new();
    for entry in fs::read_dir(root).map_err(io)? {
        let entry = entry.map_err(io)?;
        let dir = entry.path();
        if !dir.is_dir() {
            continue;
        }
        if !dir.join(MANIFEST).exists() && lock::is_held(&dir) {
            // Being created right now: the manifest follows the lock.
            continue;
        }
        match read_manifest(&dir) {
            Ok(m) => readable.push(summarize(&dir, &m)),
            Err(e) => broken.push(unreadable(&dir, e)),
        }
    }
    readable.sort_by(|a, b| {
        a.started_at
            .cmp(&b.started_at)
            .then(a.run_id.cmp(&b.run_id))
    });
    broken.sort_by(|a, b| a.run_id.cmp(&b.run_id));
    readable.extend(broken);
    Ok(readable)
}

fn unreadable(dir: &Path, e: StoreError) -> RunSummary {
    let reason = match e {
        StoreError::NotARun { reason, .. } => format!("{MANIFEST}: {reason}"),
        other => other.to_string(),
    };
    RunSummary {
        dir: dir.to_path_buf(),
        run_id: dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        script: "-".into(),
        started_at: String::new(),
        duration_s: None,
        status: RunStatus::Unreadable,
        problem: Some(reason),
        tables: Vec::new(),
        units_on_disk: committed_units(dir),
    }
}

/// Summary of one run folder.
pub fn summarize(dir: &Path, m: &Manifest) -> RunSummary {
    let duration_s = m.ended_at.as_ref().and_then(|end| {
        let s: jiff::Timestamp = m.started_at.parse().ok()?;
        let e: jiff::Timestamp = end.parse().ok()?;
        Some(e.duration_since(s).as_secs_f64())
    });
    let tables = m
        .tables
        .iter()
        .map(|(name, rec)| {
            let (rows, damage) = check_table(dir, rec);
            TableSummary {
                name: name.clone(),
                rows,
                damage,
            }
        })
        .collect();
    RunSummary {
        dir: dir.to_path_buf(),
        run_id: m.run_id.clone(),
        script: m.script.path.clone(),
        started_at: m.started_at.clone(),
        duration_s,
        status: effective_status(dir, m),
        problem: None,
        tables,
        units_on_disk: committed_units(dir),
    }
}

/// Reads a run folder's manifest and effective status (for `nanompc show`).
pub fn open_manifest(dir: &Path) -> Result<(Manifest, RunStatus), StoreError> {
    let m = read_manifest(dir)?;
    let status = effective_status(dir, &m);
    Ok((m, status))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::{Run, RunSpec};
    use polars::prelude::*;

    fn spec() -> RunSpec {
        RunSpec::for_test()
    }

    #[test]
    fn unreadable_runs_are_listed_with_their_reason_and_a_missing_root_is_an_error() {
        let root = tempfile::tempdir().unwrap();
        let run = Run::create(root.path(), spec()).unwrap();
        run.finish(RunStatus::Completed, None).unwrap();
        let bad = root.path().join("20261213T000000Z-bad-000000");
        fs::create_dir(&bad).unwrap();
        fs::write(bad.join(MANIFEST), "{ not json").unwrap();
        fs::create_dir(root.path().join("stray")).unwrap();
        let l = list_runs(root.path()).unwrap();
        assert_eq!(l.len(), 3, "{l:?}");
        assert_eq!(l[0].status, RunStatus::Completed);
        assert_eq!(l[1].run_id, "20261213T000000Z-bad-000000");
        assert_eq!(l[1].status, RunStatus::Unreadable);
        assert!(l[1].problem.as_deref().unwrap().contains("manifest.json"));
        assert_eq!(l[2].run_id, "stray");
        assert!(l[2].is_damaged());
        let e = list_runs(&root.path().join("nope")).unwrap_err();
        assert!(matches!(e, StoreError::Io { .. }), "{e}");
    }

    #[test]
    fn a_damaged_table_file_is_named_not_counted_as_zero_rows() {
        let root = tempfile::tempdir().unwrap();
        let mut run = Run::create(root.path(), spec()).unwrap();
        let mut df = df!("experiment" => ["a", "b"], "x_um" => [1.0, 2.0]).unwrap();
        run.write_partitioned("steps", "steps", &mut df, "experiment")
            .unwrap();
        let mut df = df!("t_s" => [0.0]).unwrap();
        run.write_table("trials", "trials", &mut df).unwrap();
        let dir = run.dir().to_path_buf();
        run.finish(RunStatus::Completed, None).unwrap();
        let part = dir.join("steps/experiment=b/part-0.parquet");
        let bytes = fs::read(&part).unwrap();
        fs::write(&part, &bytes[..bytes.len() / 2]).unwrap(); // truncated
        fs::remove_file(dir.join("trials.parquet")).unwrap();
        let l = list_runs(root.path()).unwrap();
        assert!(l[0].is_damaged());
        let steps = &l[0].tables[0];
        assert_eq!(steps.name, "steps");
        assert!(
            steps
                .damage
                .as_deref()
                .unwrap()
                .starts_with("steps/experiment=b/part-0.parquet: "),
            "{steps:?}"
        );
        assert!(l[0].tables[1]
            .damage
            .as_deref()
            .unwrap()
            .starts_with("trials.parquet: "));
    }

    #[test]
    fn a_running_run_whose_lock_is_free_has_crashed() {
        let root = tempfile::tempdir().unwrap();
        let run = Run::create(root.path(), spec()).unwrap();
        let dir = run.dir().to_path_buf();
        assert_eq!(open_manifest(&dir).unwrap().1, RunStatus::Running);
        drop(run); // as if the process died: the OS drops the lock
        assert!(lock::wait_released(&dir));
        assert_eq!(open_manifest(&dir).unwrap().1, RunStatus::Crashed);
        assert_eq!(
            list_runs(root.path()).unwrap()[0].status,
            RunStatus::Crashed
        );
    }
}
