//! One run folder: creation with a unique id, the live lock, table writing, units of work (for
//! resume) and the final status. Every file is written atomically, and the manifest is rewritten
//! after each change, so a killed process leaves a folder that readers understand.

use super::manifest::*;
use super::parquet::{self, keys, SCHEMA_VERSION};
use super::table::{units_of, validate_name};
use super::StoreError;
use polars::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::path::{Path, PathBuf};

/// Where `nanompc run` puts runs unless `--out` says otherwise.
pub const DEFAULT_RUNS_DIR: &str = "data/runs";
const MANIFEST: &str = "manifest.json";
const LOCK: &str = ".lock";
const UNITS: &str = "units";
const UNIT_RECORD: &str = "unit.json";

/// A completed unit of work: its key, order, the rows it appended per table, its result value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UnitRecord {
    pub key: String,
    pub index: usize,
    /// Table name → file (relative to the unit folder) holding the rows the unit appended.
    pub tables: BTreeMap<String, String>,
    /// Table name → table kind, so a reused unit recreates tables of the right kind.
    #[serde(default)]
    pub kinds: BTreeMap<String, String>,
    pub result: serde_json::Value,
}

/// What `nanompc runs` lists for each run.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub dir: PathBuf,
    pub run_id: String,
    pub script: String,
    pub started_at: String,
    pub duration_s: Option<f64>,
    pub status: RunStatus,
    pub tables: Vec<(String, usize)>,
}

/// An open run folder owned by this process.
#[derive(Debug)]
pub struct Run {
    dir: PathBuf,
    manifest: Manifest,
    units: HashMap<String, (PathBuf, UnitRecord)>,
    next_unit_index: usize,
}

/// Provenance of a new run, supplied by the caller.
#[derive(Debug, Clone)]
pub struct RunSpec {
    pub script_path: PathBuf,
    pub script_text: String,
    pub arguments: Vec<String>,
    pub params: serde_json::Map<String, serde_json::Value>,
    pub seed: u64,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

fn now() -> String {
    jiff::Timestamp::now().to_string()
}

fn host_name() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| fs::read_to_string("/etc/hostname"))
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "unknown".into())
}

fn git_revision(dir: &Path) -> Option<String> {
    let out = std::process::Command::new("git")
        .arg("-C")
        .arg(dir)
        .args(["rev-parse", "--short=12", "HEAD"])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let rev = String::from_utf8(out.stdout).ok()?.trim().to_string();
    let dirty = std::process::Command::new("git")
        .arg("-C")
        .arg(dir)
        .args(["status", "--porcelain", "--untracked-files=no"])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()
        .is_some_and(|o| !o.stdout.is_empty());
    Some(if dirty { format!("{rev}-dirty") } else { rev })
}

/// Whether a process with this pid exists (Linux `/proc`; elsewhere assumed alive).
pub fn process_alive(pid: u32) -> bool {
    if cfg!(target_os = "linux") {
        Path::new(&format!("/proc/{pid}")).exists()
    } else {
        true
    }
}

fn read_manifest(dir: &Path) -> Result<Manifest, StoreError> {
    let path = dir.join(MANIFEST);
    let text = fs::read_to_string(&path).map_err(|e| StoreError::NotARun {
        path: dir.display().to_string(),
        reason: e.to_string(),
    })?;
    serde_json::from_str(&text).map_err(|e| StoreError::NotARun {
        path: dir.display().to_string(),
        reason: e.to_string(),
    })
}

fn lock_pid(dir: &Path) -> Option<u32> {
    fs::read_to_string(dir.join(LOCK))
        .ok()
        .and_then(|s| s.trim().parse().ok())
}

/// The status a reader should show: a `running` run without a live lock holder has crashed.
fn effective_status(dir: &Path, m: &Manifest) -> RunStatus {
    if m.status == RunStatus::Running && !lock_pid(dir).is_some_and(process_alive) {
        RunStatus::Crashed
    } else {
        m.status
    }
}

fn slug(key: &str) -> String {
    let s: String = key
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .take(60)
        .collect();
    format!("{s}-{}", &sha256_hex(key.as_bytes())[..10])
}

impl Run {
    /// Creates `root/<UTC time>-<script stem>-<short id>/` with its manifest and lock.
    pub fn create(root: &Path, spec: RunSpec) -> Result<Run, StoreError> {
        let started = jiff::Timestamp::now();
        let stem = spec
            .script_path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "script".into());
        let stem: String = stem
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        // Not a measurement draw: run ids only need to be unique.
        let nonce = format!(
            "{}-{}-{}",
            started.as_nanosecond(),
            std::process::id(),
            stem
        );
        let short = &sha256_hex(nonce.as_bytes())[..6];
        let run_id = format!("{}-{stem}-{short}", started.strftime("%Y%m%dT%H%M%SZ"));
        let dir = root.join(&run_id);
        fs::create_dir_all(&dir).map_err(|e| StoreError::io(&dir, e))?;
        let script_dir = spec
            .script_path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let manifest = Manifest {
            run_id,
            script: ScriptRecord {
                path: spec.script_path.display().to_string(),
                sha256: sha256_hex(spec.script_text.as_bytes()),
                text: spec.script_text,
            },
            modules: Vec::new(),
            arguments: spec.arguments,
            params: spec.params,
            seed: spec.seed,
            nanompc_version: env!("CARGO_PKG_VERSION").to_string(),
            git_revision: git_revision(script_dir),
            rustc_version: env!("NANOMPC_RUSTC_VERSION").to_string(),
            host: host_name(),
            started_at: started.to_string(),
            ended_at: None,
            status: RunStatus::Running,
            error: None,
            resumes: Vec::new(),
            units_completed: 0,
            shard: None,
            tables: BTreeMap::new(),
        };
        let mut run = Run {
            dir,
            manifest,
            units: HashMap::new(),
            next_unit_index: 0,
        };
        run.take_lock()?;
        run.save_manifest()?;
        Ok(run)
    }

    /// Re-opens an unfinished run for `--resume`: refuses a live or completed run, loads the
    /// completed units of work, and removes unfinished unit folders and stray temporaries.
    pub fn resume(dir: &Path, script_text: &str) -> Result<Run, StoreError> {
        let mut manifest = read_manifest(dir)?;
        if let Some(pid) = lock_pid(dir) {
            if process_alive(pid) && manifest.status == RunStatus::Running {
                return Err(StoreError::Live {
                    path: dir.display().to_string(),
                    pid,
                });
            }
        }
        if manifest.status == RunStatus::Completed {
            return Err(StoreError::AlreadyCompleted {
                path: dir.display().to_string(),
            });
        }
        let mut units = HashMap::new();
        let units_dir = dir.join(UNITS);
        if units_dir.is_dir() {
            for entry in fs::read_dir(&units_dir).map_err(|e| StoreError::io(&units_dir, e))? {
                let entry = entry.map_err(|e| StoreError::io(&units_dir, e))?;
                let udir = entry.path();
                let rec_path = udir.join(UNIT_RECORD);
                match fs::read_to_string(&rec_path)
                    .ok()
                    .and_then(|t| serde_json::from_str::<UnitRecord>(&t).ok())
                {
                    Some(rec) => {
                        units.insert(rec.key.clone(), (udir, rec));
                    }
                    None => {
                        // Not committed: the unit will run again.
                        let _ = fs::remove_dir_all(&udir);
                    }
                }
            }
        }
        remove_temporaries(dir);
        let next_unit_index = units.values().map(|(_, r)| r.index + 1).max().unwrap_or(0);
        manifest.status = RunStatus::Running;
        manifest.error = None;
        manifest.ended_at = None;
        manifest.resumes.push(ResumeRecord {
            at: now(),
            script_sha256: sha256_hex(script_text.as_bytes()),
            reused_units: units.len(),
        });
        let mut run = Run {
            dir: dir.to_path_buf(),
            manifest,
            units,
            next_unit_index,
        };
        run.take_lock()?;
        run.save_manifest()?;
        Ok(run)
    }

    fn take_lock(&mut self) -> Result<(), StoreError> {
        parquet::write_bytes_atomic(
            &self.dir.join(LOCK),
            std::process::id().to_string().as_bytes(),
        )
    }

    fn save_manifest(&self) -> Result<(), StoreError> {
        let text = serde_json::to_string_pretty(&self.manifest).expect("manifest serializes");
        parquet::write_bytes_atomic(&self.dir.join(MANIFEST), text.as_bytes())
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }
    pub fn id(&self) -> &str {
        &self.manifest.run_id
    }
    pub fn seed(&self) -> u64 {
        self.manifest.seed
    }
    /// Makes this run shard `shard` of a sharded run: only the units it owns run, and its unit
    /// records are kept when it completes.
    pub fn set_shard(&mut self, shard: super::shard::ShardSpec) -> Result<(), StoreError> {
        self.manifest.shard = Some(shard);
        self.save_manifest()
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Records an imported module's text (once per path).
    pub fn add_module(&mut self, path: &str, text: &str) -> Result<(), StoreError> {
        if self.manifest.modules.iter().any(|m| m.path == path) {
            return Ok(());
        }
        self.manifest.modules.push(ScriptRecord {
            path: path.to_string(),
            sha256: sha256_hex(text.as_bytes()),
            text: text.to_string(),
        });
        self.save_manifest()
    }

    fn file_metadata(&self, name: &str, kind: &str, df: &DataFrame) -> BTreeMap<String, String> {
        BTreeMap::from([
            (keys::RUN_ID.into(), self.manifest.run_id.clone()),
            (keys::TABLE.into(), name.into()),
            (keys::KIND.into(), kind.into()),
            (keys::SCHEMA_VERSION.into(), SCHEMA_VERSION.into()),
            (
                keys::UNITS.into(),
                serde_json::to_string(&units_of(df)).expect("units serialize"),
            ),
            (keys::VERSION.into(), env!("CARGO_PKG_VERSION").into()),
        ])
    }

    fn record(df: &DataFrame, files: Vec<String>, kind: &str, by: Option<&str>) -> TableRecord {
        TableRecord {
            files,
            rows: df.height(),
            kind: kind.to_string(),
            partition_by: by.map(str::to_string),
            schema: df
                .schema()
                .iter()
                .map(|(n, t)| TableColumn {
                    name: n.to_string(),
                    dtype: t.to_string(),
                    unit: super::table::unit_of(n).to_string(),
                })
                .collect(),
            units: units_of(df),
        }
    }

    /// Writes table `name` as `<run>/<name>.parquet` (replacing an earlier version atomically).
    /// `kind` says what the table is (`trajectory`, `sweep`, `user`, ...).
    pub fn write_table(
        &mut self,
        name: &str,
        kind: &str,
        df: &mut DataFrame,
    ) -> Result<&TableRecord, StoreError> {
        validate_name("table", name)?;
        let file = format!("{name}.parquet");
        let md = self.file_metadata(name, kind, df);
        parquet::write_atomic(df, &self.dir.join(&file), &md)?;
        let rec = Self::record(df, vec![file], kind, None);
        self.manifest.tables.insert(name.to_string(), rec);
        self.save_manifest()?;
        Ok(&self.manifest.tables[name])
    }

    /// Writes table `name` hive-partitioned by column `by`:
    /// `<run>/<name>/<by>=<value>/part-0.parquet`. The partition column lives in the path (as
    /// hive readers expect) and comes back when the folder is scanned.
    pub fn write_partitioned(
        &mut self,
        name: &str,
        kind: &str,
        df: &mut DataFrame,
        by: &str,
    ) -> Result<&TableRecord, StoreError> {
        validate_name("table", name)?;
        let key_col = df.column(by)?.clone();
        if !(key_col.dtype().is_integer() || key_col.dtype() == &DataType::String) {
            return Err(StoreError::Schema {
                table: name.into(),
                expected: format!("partition column `{by}` of integers or strings"),
                got: format!("{by}: {}", key_col.dtype()),
            });
        }
        let root = self.dir.join(name);
        // Old parts of an earlier write of this table are replaced below; remove stale ones.
        let keep: Vec<String> = key_col
            .as_materialized_series()
            .unique_stable()?
            .iter()
            .map(|v| format!("{by}={}", any_to_path(&v)))
            .collect();
        let mut files = Vec::new();
        let md = self.file_metadata(name, kind, df);
        for part in df.partition_by_stable([by], true)? {
            let value = any_to_path(&part.column(by)?.get(0)?);
            let mut data = part.drop(by)?;
            let rel = format!("{name}/{by}={value}/part-0.parquet");
            parquet::write_atomic(&mut data, &self.dir.join(&rel), &md)?;
            files.push(rel);
        }
        if root.is_dir() {
            for entry in fs::read_dir(&root).map_err(|e| StoreError::io(&root, e))? {
                let entry = entry.map_err(|e| StoreError::io(&root, e))?;
                let n = entry.file_name().to_string_lossy().into_owned();
                if !keep.contains(&n) {
                    let _ = fs::remove_dir_all(entry.path());
                }
            }
        }
        let rec = Self::record(df, files, kind, Some(by));
        self.manifest.tables.insert(name.to_string(), rec);
        self.save_manifest()?;
        Ok(&self.manifest.tables[name])
    }

    /// Path of a written table (file or partition folder).
    pub fn table_path(&self, name: &str) -> Option<PathBuf> {
        let rec = self.manifest.tables.get(name)?;
        Some(if rec.partition_by.is_some() {
            self.dir.join(name)
        } else {
            self.dir.join(&rec.files[0])
        })
    }

    /// Reads back a table written in this run.
    pub fn read_table(&self, name: &str) -> Result<DataFrame, StoreError> {
        let path = self
            .table_path(name)
            .ok_or_else(|| StoreError::NoSuchTable(name.to_string()))?;
        parquet::read_table(&path)
    }

    /// The record of a unit of work completed before (in an earlier attempt of this run).
    pub fn completed_unit(&self, key: &str) -> Option<&UnitRecord> {
        self.units.get(key).map(|(_, r)| r)
    }

    /// The rows a completed unit appended, per table, in the unit's order.
    pub fn unit_tables(&self, key: &str) -> Result<Vec<(String, DataFrame)>, StoreError> {
        let (udir, rec) = self.units.get(key).ok_or_else(|| StoreError::Unit {
            key: key.into(),
            reason: "not completed".into(),
        })?;
        rec.tables
            .iter()
            .map(|(t, f)| Ok((t.clone(), parquet::read_file(&udir.join(f))?)))
            .collect()
    }

    /// Commits a unit of work: its appended rows per table and its result, durably. The unit's
    /// `unit.json` is written last; a unit folder without it is ignored on resume.
    pub fn commit_unit(
        &mut self,
        key: &str,
        tables: Vec<(String, DataFrame)>,
        kinds: BTreeMap<String, String>,
        result: serde_json::Value,
    ) -> Result<(), StoreError> {
        if self.units.contains_key(key) {
            return Err(StoreError::Unit {
                key: key.into(),
                reason: "this key was already used by another unit of work in this run".into(),
            });
        }
        let udir = self.dir.join(UNITS).join(slug(key));
        let mut files = BTreeMap::new();
        for (name, mut df) in tables {
            if df.height() == 0 {
                continue;
            }
            let file = format!("{name}.parquet");
            let md = self.file_metadata(&name, "unit-part", &df);
            parquet::write_atomic(&mut df, &udir.join(&file), &md)?;
            files.insert(name, file);
        }
        let rec = UnitRecord {
            key: key.into(),
            index: self.next_unit_index,
            tables: files,
            kinds,
            result,
        };
        self.next_unit_index += 1;
        let text = serde_json::to_string_pretty(&rec).expect("unit record serializes");
        parquet::write_bytes_atomic(&udir.join(UNIT_RECORD), text.as_bytes())?;
        self.units.insert(key.into(), (udir, rec));
        self.manifest.units_completed = self.units.len();
        Ok(())
    }

    /// Number of completed units (this and earlier attempts).
    pub fn units_len(&self) -> usize {
        self.units.len()
    }

    /// Ends the run: status, end time, error; releases the lock. On success the unit parts are
    /// removed (their rows live in the final tables).
    pub fn finish(
        mut self,
        status: RunStatus,
        error: Option<ErrorRecord>,
    ) -> Result<(), StoreError> {
        self.manifest.status = status;
        self.manifest.error = error;
        self.manifest.ended_at = Some(now());
        self.manifest.units_completed = self.units.len();
        self.save_manifest()?;
        // A shard keeps its unit records: the merge gathers them (store/shard.rs).
        if status == RunStatus::Completed && self.manifest.shard.is_none() {
            let _ = fs::remove_dir_all(self.dir.join(UNITS));
        }
        remove_temporaries(&self.dir);
        let _ = fs::remove_file(self.dir.join(LOCK));
        Ok(())
    }
}

fn any_to_path(v: &AnyValue) -> String {
    match v {
        AnyValue::String(s) => s.to_string(),
        AnyValue::StringOwned(s) => s.to_string(),
        other => other.to_string(),
    }
}

fn remove_temporaries(dir: &Path) {
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(rd) = fs::read_dir(&d) else { continue };
        for entry in rd.flatten() {
            let p = entry.path();
            let name = entry.file_name().to_string_lossy().into_owned();
            if p.is_dir() {
                stack.push(p);
            } else if parquet::is_temporary(&name) {
                let _ = fs::remove_file(p);
            }
        }
    }
}

/// Lists the runs under `root`, oldest first, with their effective status (a `running` run whose
/// process is gone shows as `crashed`) and row counts read from the Parquet footers.
pub fn list_runs(root: &Path) -> Result<Vec<RunSummary>, StoreError> {
    let mut out = Vec::new();
    if !root.is_dir() {
        return Ok(out);
    }
    for entry in fs::read_dir(root).map_err(|e| StoreError::io(root, e))? {
        let entry = entry.map_err(|e| StoreError::io(root, e))?;
        let dir = entry.path();
        if !dir.join(MANIFEST).is_file() {
            continue;
        }
        let Ok(m) = read_manifest(&dir) else { continue };
        out.push(summarize(&dir, &m));
    }
    out.sort_by(|a, b| {
        a.started_at
            .cmp(&b.started_at)
            .then(a.run_id.cmp(&b.run_id))
    });
    Ok(out)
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
            let rows = rec
                .files
                .iter()
                .map(|f| parquet::count_rows(&dir.join(f)).unwrap_or(0))
                .sum();
            (name.clone(), rows)
        })
        .collect();
    RunSummary {
        dir: dir.to_path_buf(),
        run_id: m.run_id.clone(),
        script: m.script.path.clone(),
        started_at: m.started_at.clone(),
        duration_s,
        status: effective_status(dir, m),
        tables,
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

    fn spec() -> RunSpec {
        RunSpec {
            script_path: PathBuf::from("scripts/demo.rhai"),
            script_text: "print(1);".into(),
            arguments: vec!["run".into()],
            params: Default::default(),
            seed: 7,
        }
    }

    #[test]
    fn create_write_finish_and_list() {
        let root = tempfile::tempdir().unwrap();
        let mut run = Run::create(root.path(), spec()).unwrap();
        assert!(run.id().contains("-demo-"), "{}", run.id());
        let mut df = df!("t_s" => [0.0, 0.5], "x_um" => [1.0, 2.0]).unwrap();
        let rec = run
            .write_table("trajectory", "trajectory", &mut df)
            .unwrap();
        assert_eq!(rec.rows, 2);
        assert_eq!(rec.units["x_um"], "µm");
        let path = run.table_path("trajectory").unwrap();
        let md = parquet::read_metadata(&path).unwrap();
        assert_eq!(md[keys::RUN_ID], run.id());
        assert_eq!(md[keys::UNITS], r#"{"t_s":"s","x_um":"µm"}"#);
        // While running, listing shows `running` (this process holds the lock).
        let l = list_runs(root.path()).unwrap();
        assert_eq!(l[0].status, RunStatus::Running);
        run.finish(RunStatus::Completed, None).unwrap();
        let l = list_runs(root.path()).unwrap();
        assert_eq!(l[0].status, RunStatus::Completed);
        assert_eq!(l[0].tables, vec![("trajectory".to_string(), 2)]);
    }

    #[test]
    fn partitioned_tables_scan_back_with_partition_column() {
        let root = tempfile::tempdir().unwrap();
        let mut run = Run::create(root.path(), spec()).unwrap();
        let mut df =
            df!("trial" => [0i64, 0, 1], "k" => [0i64, 1, 0], "x_um" => [1.0, 2.0, 3.0]).unwrap();
        let rec = run
            .write_partitioned("steps", "steps", &mut df, "trial")
            .unwrap();
        assert_eq!(
            rec.files,
            vec![
                "steps/trial=0/part-0.parquet".to_string(),
                "steps/trial=1/part-0.parquet".to_string()
            ]
        );
        let back = run
            .read_table("steps")
            .unwrap()
            .sort(["trial", "k"], Default::default())
            .unwrap();
        assert_eq!(back.height(), 3);
        assert!(back.column("trial").is_ok());
        let x: Vec<f64> = back
            .column("x_um")
            .unwrap()
            .f64()
            .unwrap()
            .into_no_null_iter()
            .collect();
        assert_eq!(x, vec![1.0, 2.0, 3.0]);
    }

    #[test]
    fn units_commit_and_resume_reuses_them() {
        let root = tempfile::tempdir().unwrap();
        let mut run = Run::create(root.path(), spec()).unwrap();
        let dir = run.dir().to_path_buf();
        let part = df!("v" => [1.0, 2.0]).unwrap();
        run.commit_unit(
            "a/1",
            vec![("m".into(), part.clone())],
            BTreeMap::new(),
            serde_json::json!(3),
        )
        .unwrap();
        assert!(run
            .commit_unit("a/1", vec![], BTreeMap::new(), serde_json::Value::Null)
            .is_err());
        // Simulate a crash: drop without finish, and a half-written unit folder.
        drop(run);
        fs::write(dir.join(LOCK), "999999999").unwrap(); // a pid above Linux's pid_max: dead
        fs::create_dir_all(dir.join(UNITS).join("half")).unwrap();
        let run = Run::resume(&dir, "print(1);").unwrap();
        assert_eq!(
            run.completed_unit("a/1").unwrap().result,
            serde_json::json!(3)
        );
        assert_eq!(run.unit_tables("a/1").unwrap()[0].1, part);
        assert!(!dir.join(UNITS).join("half").exists());
        assert_eq!(run.manifest().resumes.len(), 1);
        run.finish(RunStatus::Completed, None).unwrap();
        let e = Run::resume(&dir, "").unwrap_err();
        assert!(matches!(e, StoreError::AlreadyCompleted { .. }));
    }
}
