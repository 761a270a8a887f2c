//! One run folder: creation with a unique id, the run lock (an OS advisory lock held for the
//! run's lifetime, see `lock.rs`), table writing with one layout per table, units of work (for
//! resume) and the final status. Every file is written atomically, and the manifest is rewritten
//! after each change, so a killed process leaves a folder that readers understand.
//!
//! Invariants: a run is owned by one process at a time (the lock is taken before the manifest is
//! read for resume, so a completed run is never resumed or overwritten); a table has one layout
//! (single file or hive partitions), recorded in the manifest and in the units that wrote it, and
//! the other layout's files are removed only after the new one is written and recorded.

use super::lock::RunLock;
use super::manifest::*;
use super::parquet::{self, keys, SCHEMA_VERSION};
use super::table::{units_of, validate_name};
use super::unit::{self, Found, UnitRecord, UnitReuse, UNITS};
use super::StoreError;
use polars::prelude::*;
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::path::{Path, PathBuf};

/// Where `nanompc run` puts runs unless `--out` says otherwise.
pub const DEFAULT_RUNS_DIR: &str = "data/runs";
pub(crate) const MANIFEST: &str = "manifest.json";

/// An open run folder owned by this process (it holds the run's lock).
#[derive(Debug)]
pub struct Run {
    dir: PathBuf,
    manifest: Manifest,
    units: HashMap<String, (PathBuf, UnitRecord)>,
    /// Unit folders of an earlier attempt that could not be read: (folder, reason).
    rejected: Vec<(PathBuf, String)>,
    next_unit_index: usize,
    lock: Option<RunLock>,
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

pub(crate) fn host_name() -> String {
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

pub(crate) fn read_manifest(dir: &Path) -> Result<Manifest, StoreError> {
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
        fs::create_dir_all(root).map_err(|e| StoreError::io(root, e))?;
        // Exclusive: a folder that exists already belongs to another run.
        fs::create_dir(&dir).map_err(|e| StoreError::io(&dir, e))?;
        let lock = RunLock::acquire(&dir)?;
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
            platform: None,
            platform_files: Vec::new(),
            tables: BTreeMap::new(),
        };
        let run = Run {
            dir,
            manifest,
            units: HashMap::new(),
            rejected: Vec::new(),
            next_unit_index: 0,
            lock: Some(lock),
        };
        run.save_manifest()?;
        Ok(run)
    }

    /// Re-opens an unfinished run for `--resume`: takes its lock (refusing a live run), then
    /// refuses a completed run, loads the committed units of work (a unit folder whose record
    /// cannot be read is set aside, see [`Run::rejected_units`]), and removes unfinished unit
    /// folders, stray temporaries and files of a table's stale layout.
    pub fn resume(dir: &Path, script_text: &str) -> Result<Run, StoreError> {
        // A folder without a manifest is not a run: check before creating a lock file in it.
        read_manifest(dir)?;
        let lock = RunLock::acquire(dir)?;
        // Read again under the lock: the state another process left when it let go.
        let mut manifest = read_manifest(dir)?;
        if manifest.status == RunStatus::Completed {
            return Err(StoreError::AlreadyCompleted {
                path: dir.display().to_string(),
            });
        }
        let mut units = HashMap::new();
        let mut rejected = Vec::new();
        let units_dir = dir.join(UNITS);
        if units_dir.is_dir() {
            for entry in fs::read_dir(&units_dir).map_err(|e| StoreError::io(&units_dir, e))? {
                let entry = entry.map_err(|e| StoreError::io(&units_dir, e))?;
                let udir = entry.path();
                match unit::read_record(&udir) {
                    Found::Committed(rec) => {
                        units.insert(rec.key.clone(), (udir, rec));
                    }
                    Found::Uncommitted => {
                        // Still running when the process died: the unit runs again.
                        let _ = fs::remove_dir_all(&udir);
                    }
                    Found::Unreadable(reason) => {
                        let _ = fs::remove_dir_all(&udir);
                        rejected.push((udir, reason));
                    }
                }
            }
        }
        remove_temporaries(dir);
        for (name, rec) in &manifest.tables {
            remove_stale_layout(dir, name, rec);
        }
        let next_unit_index = units.values().map(|(_, r)| r.index + 1).max().unwrap_or(0);
        manifest.status = RunStatus::Running;
        manifest.error = None;
        manifest.ended_at = None;
        manifest.resumes.push(ResumeRecord {
            at: now(),
            script_sha256: sha256_hex(script_text.as_bytes()),
            reused_units: units.len(),
        });
        let run = Run {
            dir: dir.to_path_buf(),
            manifest,
            units,
            rejected,
            next_unit_index,
            lock: Some(lock),
        };
        run.save_manifest()?;
        Ok(run)
    }

    /// Unit folders of an earlier attempt that were set aside when the run was resumed
    /// (unreadable record): (folder, reason). Their units run again.
    pub fn rejected_units(&self) -> &[(PathBuf, String)] {
        &self.rejected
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

    /// Records the platform file the run is started with (`--platform`).
    pub fn set_platform(&mut self, path: &Path, text: &str) -> Result<(), StoreError> {
        self.manifest.platform = Some(ScriptRecord {
            path: std::path::absolute(path)
                .unwrap_or_else(|_| path.to_path_buf())
                .display()
                .to_string(),
            sha256: sha256_hex(text.as_bytes()),
            text: text.to_string(),
        });
        self.save_manifest()
    }

    /// The platform file a resumed run continues on: the recorded one (checked unchanged) when
    /// `given` is `None`; else `given`, which must have the recorded contents. A run started on
    /// the embedded platform resumes only without `--platform`.
    /// Every file in `platform_files` must be unchanged too (else the error names it).
    pub fn platform_for_resume(&self, given: Option<&Path>) -> Result<Option<PathBuf>, StoreError> {
        verify_platform_files(&self.manifest)?;
        let recorded = self.manifest.platform.as_ref();
        match (recorded, given) {
            (None, None) => Ok(None),
            (Some(r), None) => {
                verify_platform(r)?;
                Ok(Some(PathBuf::from(&r.path)))
            }
            (r, Some(g)) => {
                let same =
                    r.is_some_and(|r| std::fs::read(g).is_ok_and(|t| sha256_hex(&t) == r.sha256));
                if !same {
                    return Err(StoreError::PlatformMismatch {
                        given: g.display().to_string(),
                        recorded: r
                            .map_or("none: the embedded platform".into(), |r| r.path.clone()),
                    });
                }
                Ok(Some(g.to_path_buf()))
            }
        }
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Records `path`, a file the run's devices are read from (opened by `platform(path)`, or
    /// named by a platform file: `named_by`), with its SHA-256, once per path. A file recorded
    /// before with other contents (changed while the run ran, or since it was started) is
    /// refused, naming it.
    pub fn record_platform_file(&mut self, path: &Path, named_by: &str) -> Result<(), StoreError> {
        let path = std::path::absolute(path)
            .unwrap_or_else(|_| path.to_path_buf())
            .display()
            .to_string();
        if let Some(r) = self.manifest.platform_files.iter().find(|r| r.path == path) {
            return verify_file(&r.path, &r.sha256);
        }
        let bytes = std::fs::read(&path).map_err(|e| StoreError::PlatformChanged {
            path: path.clone(),
            reason: format!("cannot be read ({e})"),
            sha256: "none".into(),
        })?;
        self.manifest.platform_files.push(super::PlatformFile {
            path,
            sha256: sha256_hex(&bytes),
            named_by: named_by.to_string(),
        });
        self.save_manifest()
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
        remove_stale_layout(&self.dir, name, &self.manifest.tables[name]);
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
        let mut files = Vec::new();
        let md = self.file_metadata(name, kind, df);
        for part in df.partition_by_stable([by], true)? {
            let value = any_to_path(&part.column(by)?.get(0)?);
            let mut data = part.drop(by)?;
            let rel = format!("{name}/{by}={value}/part-0.parquet");
            parquet::write_atomic(&mut data, &self.dir.join(&rel), &md)?;
            files.push(rel);
        }
        let rec = Self::record(df, files, kind, Some(by));
        self.manifest.tables.insert(name.to_string(), rec);
        self.save_manifest()?;
        // Parts of an earlier write that this one did not replace, and a single-file copy.
        remove_stale_layout(&self.dir, name, &self.manifest.tables[name]);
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

    /// Looks for unit `key` among the units of earlier attempts and verifies it against its
    /// checksums. A unit that fails verification is forgotten (its folder removed), so it can
    /// be run and committed again under the same key.
    pub fn reuse_unit(&mut self, key: &str) -> UnitReuse {
        let Some((udir, rec)) = self.units.get(key) else {
            return UnitReuse::NotDone;
        };
        match unit::verify_and_read(udir, rec) {
            Ok(tables) => UnitReuse::Valid {
                result: rec.result.clone(),
                tables,
                layouts: rec.layouts.clone(),
            },
            Err(reason) => {
                let (udir, _) = self.units.remove(key).expect("looked up above");
                let _ = fs::remove_dir_all(&udir);
                UnitReuse::Rejected { reason }
            }
        }
    }

    /// Commits a unit of work: its appended rows per table (with each table's layout) and its
    /// result, durably and with checksums. The unit's `unit.json` is written last; a unit folder
    /// without it is ignored on resume.
    pub fn commit_unit(
        &mut self,
        key: &str,
        tables: Vec<(String, DataFrame)>,
        layouts: BTreeMap<String, TableLayout>,
        result: serde_json::Value,
    ) -> Result<(), StoreError> {
        if self.units.contains_key(key) {
            return Err(StoreError::Unit {
                key: key.into(),
                reason: "this key was already used by another unit of work in this run".into(),
            });
        }
        let udir = self.dir.join(UNITS).join(unit::slug(key));
        let rec = unit::write_unit(
            &udir,
            key,
            self.next_unit_index,
            tables,
            layouts,
            result,
            |name, df| self.file_metadata(name, "unit-part", df),
        )?;
        self.next_unit_index += 1;
        self.units.insert(key.into(), (udir, rec));
        self.manifest.units_completed = self.units.len();
        Ok(())
    }

    /// Number of completed units (this and earlier attempts).
    pub fn units_len(&self) -> usize {
        self.units.len()
    }

    /// Ends the run: status, end time, error; releases the lock (last, so no other process
    /// takes the run before its final state is on disk). On success the unit parts are removed
    /// (their rows live in the final tables).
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
        if let Some(lock) = self.lock.take() {
            lock.release();
        }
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

/// Removes the files of the layout table `name` does not have (a single `<name>.parquet`
/// beside a partitioned `<name>/`, or the reverse) and partition parts not in its record. Called
/// only after the record of the current layout is in the manifest.
fn remove_stale_layout(dir: &Path, name: &str, rec: &TableRecord) {
    let folder = dir.join(name);
    if rec.partition_by.is_some() {
        let _ = fs::remove_file(dir.join(format!("{name}.parquet")));
        let Ok(rd) = fs::read_dir(&folder) else {
            return;
        };
        for entry in rd.flatten() {
            let part = format!(
                "{name}/{}/part-0.parquet",
                entry.file_name().to_string_lossy()
            );
            if !rec.files.contains(&part) {
                let _ = fs::remove_dir_all(entry.path());
            }
        }
    } else if folder.is_dir() {
        let _ = fs::remove_dir_all(&folder);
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

impl RunSpec {
    /// A small spec for tests: script `scripts/demo.rhai`, seed 7.
    #[cfg(test)]
    pub(crate) fn for_test() -> RunSpec {
        RunSpec {
            script_path: PathBuf::from("scripts/demo.rhai"),
            script_text: "print(1);".into(),
            arguments: vec!["run".into()],
            params: Default::default(),
            seed: 7,
        }
    }
}

/// Checks that the recorded platform file `r` is still there with the recorded contents.
pub fn verify_platform(r: &ScriptRecord) -> Result<(), StoreError> {
    verify_file(&r.path, &r.sha256)
}

/// Checks every file of `m.platform_files` (opened by `platform()`, named by a platform file)
/// like [`verify_platform`].
pub fn verify_platform_files(m: &Manifest) -> Result<(), StoreError> {
    m.platform_files
        .iter()
        .try_for_each(|r| verify_file(&r.path, &r.sha256))
}

/// The file at `path` must have SHA-256 `sha256`; else [`StoreError::PlatformChanged`].
fn verify_file(path: &str, sha256: &str) -> Result<(), StoreError> {
    let changed = |reason: String| StoreError::PlatformChanged {
        path: path.to_string(),
        reason,
        sha256: sha256.to_string(),
    };
    let text = std::fs::read(path).map_err(|e| changed(format!("cannot be read ({e})")))?;
    if sha256_hex(&text) != sha256 {
        return Err(changed(format!(
            "changed since (sha256 now {})",
            sha256_hex(&text)
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::list_runs;

    fn spec() -> RunSpec {
        RunSpec::for_test()
    }

    #[test]
    fn a_resume_continues_on_the_recorded_platform_file_or_refuses() {
        let root = tempfile::tempdir().unwrap();
        let plat = root.path().join("p.toml");
        let other = root.path().join("q.toml");
        std::fs::write(&plat, "name = \"p\"\n").unwrap();
        std::fs::write(&other, "name = \"q\"\n").unwrap();
        let mut run = Run::create(&root.path().join("runs"), spec()).unwrap();
        assert_eq!(run.platform_for_resume(None).unwrap(), None);
        let e = run
            .platform_for_resume(Some(&plat))
            .unwrap_err()
            .to_string();
        assert!(e.contains("none: the embedded platform"), "{e}");
        run.set_platform(&plat, "name = \"p\"\n").unwrap();
        assert_eq!(run.platform_for_resume(None).unwrap(), Some(plat.clone()));
        assert_eq!(
            run.platform_for_resume(Some(&plat)).unwrap(),
            Some(plat.clone())
        );
        let e = run
            .platform_for_resume(Some(&other))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&format!(
                "--platform {} is not the platform",
                other.display()
            )),
            "{e}"
        );
        std::fs::write(&plat, "name = \"changed\"\n").unwrap();
        let e = run.platform_for_resume(None).unwrap_err().to_string();
        assert!(
            e.contains(&format!("platform file {} changed since", plat.display())),
            "{e}"
        );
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
        assert_eq!(l[0].tables.len(), 1);
        assert_eq!(
            (l[0].tables[0].name.as_str(), l[0].tables[0].rows),
            ("trajectory", 2)
        );
        assert!(!l[0].is_damaged());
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

    /// Names of the entries of a folder, sorted.
    fn entries(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn a_table_has_one_layout_on_disk_whatever_was_written_before() {
        let root = tempfile::tempdir().unwrap();
        let mut run = Run::create(root.path(), spec()).unwrap();
        let dir = run.dir().to_path_buf();
        let mut df = df!("experiment" => ["a", "b"], "x_um" => [1.0, 2.0]).unwrap();
        run.write_partitioned("steps", "steps", &mut df, "experiment")
            .unwrap();
        // Written again as one file: the partition folder goes.
        run.write_table("steps", "steps", &mut df).unwrap();
        assert!(dir.join("steps.parquet").is_file());
        assert!(!dir.join("steps").exists());
        // And back: the single file goes, and so does a partition no longer present.
        run.write_partitioned("steps", "steps", &mut df, "experiment")
            .unwrap();
        let mut only_a = df!("experiment" => ["a"], "x_um" => [1.0]).unwrap();
        run.write_partitioned("steps", "steps", &mut only_a, "experiment")
            .unwrap();
        assert!(!dir.join("steps.parquet").exists());
        assert_eq!(entries(&dir.join("steps")), vec!["experiment=a"]);
        // A resume also removes a stale layout left by a crash between write and cleanup.
        fs::write(dir.join("steps.parquet"), b"stale").unwrap();
        drop(run);
        let run = Run::resume(&dir, "").unwrap();
        assert!(!dir.join("steps.parquet").exists());
        assert_eq!(
            run.manifest().tables["steps"].layout(),
            TableLayout {
                kind: "steps".into(),
                partition_by: Some("experiment".into())
            }
        );
    }

    fn commit(run: &mut Run, key: &str, v: f64) {
        let layout = TableLayout {
            kind: "m".into(),
            partition_by: Some("e".into()),
        };
        run.commit_unit(
            key,
            vec![("m".into(), df!("e" => ["x"], "v" => [v]).unwrap())],
            BTreeMap::from([("m".to_string(), layout)]),
            serde_json::json!({ "v": v }),
        )
        .unwrap();
    }

    #[test]
    fn units_commit_and_resume_reuses_them() {
        let root = tempfile::tempdir().unwrap();
        let mut run = Run::create(root.path(), spec()).unwrap();
        let dir = run.dir().to_path_buf();
        commit(&mut run, "a/1", 3.0);
        let e = run
            .commit_unit("a/1", vec![], BTreeMap::new(), serde_json::Value::Null)
            .unwrap_err();
        assert!(e.to_string().contains("already used"), "{e}");
        // Simulate a crash: drop without finish (the OS lock goes), and a half-written unit.
        drop(run);
        fs::create_dir_all(dir.join(UNITS).join("half")).unwrap();
        let mut run = Run::resume(&dir, "print(1);").unwrap();
        assert!(!dir.join(UNITS).join("half").exists());
        assert!(run.rejected_units().is_empty());
        match run.reuse_unit("a/1") {
            UnitReuse::Valid {
                result,
                tables,
                layouts,
            } => {
                assert_eq!(result, serde_json::json!({ "v": 3.0 }));
                assert_eq!(tables[0].1, df!("e" => ["x"], "v" => [3.0]).unwrap());
                assert_eq!(layouts["m"].partition_by.as_deref(), Some("e"));
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(run.reuse_unit("a/2"), UnitReuse::NotDone));
        assert_eq!(run.manifest().resumes.len(), 1);
        run.finish(RunStatus::Completed, None).unwrap();
        let e = Run::resume(&dir, "").unwrap_err();
        assert!(matches!(e, StoreError::AlreadyCompleted { .. }));
    }

    #[test]
    fn units_failing_their_checksums_are_rejected_and_can_run_again() {
        let root = tempfile::tempdir().unwrap();
        let mut run = Run::create(root.path(), spec()).unwrap();
        let dir = run.dir().to_path_buf();
        for (i, key) in ["edited", "replaced", "old", "ok"].iter().enumerate() {
            commit(&mut run, key, i as f64);
        }
        drop(run);
        let udir = |key: &str| dir.join(UNITS).join(unit::slug(key));
        // An edited result.
        let rec = udir("edited").join("unit.json");
        let text = fs::read_to_string(&rec).unwrap();
        fs::write(&rec, text.replace("\"v\": 0.0", "\"v\": 9.0")).unwrap();
        // A unit file replaced by another valid Parquet file (another unit's rows).
        fs::copy(
            udir("ok").join("m.parquet"),
            udir("replaced").join("m.parquet"),
        )
        .unwrap();
        // A record of a version before checksums.
        let rec = udir("old").join("unit.json");
        let mut v: serde_json::Value =
            serde_json::from_str(&fs::read_to_string(&rec).unwrap()).unwrap();
        v.as_object_mut().unwrap().remove("checksums");
        fs::write(&rec, v.to_string()).unwrap();
        // An unreadable record.
        fs::create_dir_all(dir.join(UNITS).join("broken")).unwrap();
        fs::write(dir.join(UNITS).join("broken/unit.json"), "{").unwrap();

        let mut run = Run::resume(&dir, "").unwrap();
        assert_eq!(run.rejected_units().len(), 1);
        assert!(run.rejected_units()[0].1.contains("unit.json"));
        let reason = |r: UnitReuse| match r {
            UnitReuse::Rejected { reason } => reason,
            other => panic!("{other:?}"),
        };
        assert!(reason(run.reuse_unit("edited")).contains("result"));
        assert!(reason(run.reuse_unit("replaced")).contains("m.parquet does not match"));
        assert!(reason(run.reuse_unit("old")).contains("no checksums"));
        assert!(matches!(run.reuse_unit("ok"), UnitReuse::Valid { .. }));
        // Rejected units are forgotten: they run and commit again under their key.
        assert!(matches!(run.reuse_unit("edited"), UnitReuse::NotDone));
        commit(&mut run, "edited", 0.0);
        drop(run);
        let mut run = Run::resume(&dir, "").unwrap();
        assert!(matches!(run.reuse_unit("edited"), UnitReuse::Valid { .. }));
    }

    #[test]
    fn a_live_run_cannot_be_resumed_and_concurrent_resumes_let_one_through() {
        let root = tempfile::tempdir().unwrap();
        let run = Run::create(root.path(), spec()).unwrap();
        let dir = run.dir().to_path_buf();
        let e = Run::resume(&dir, "").unwrap_err();
        assert!(matches!(e, StoreError::Live { .. }), "{e}");
        assert!(e
            .to_string()
            .contains(&format!("process {}", std::process::id())));
        drop(run); // crashed
        let barrier = std::sync::Arc::new(std::sync::Barrier::new(6));
        let handles: Vec<_> = (0..6)
            .map(|_| {
                let (dir, barrier) = (dir.clone(), barrier.clone());
                std::thread::spawn(move || {
                    barrier.wait();
                    let run = Run::resume(&dir, "")?;
                    std::thread::sleep(std::time::Duration::from_millis(800));
                    run.finish(RunStatus::Completed, None)
                })
            })
            .collect();
        let results: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
        assert_eq!(
            results.iter().filter(|r| r.is_ok()).count(),
            1,
            "{results:?}"
        );
        assert!(results
            .iter()
            .filter_map(|r| r.as_ref().err())
            .all(|e| matches!(e, StoreError::Live { .. })));
        // After the winner completed, a late resume never reopens (or overwrites) the run.
        let e = Run::resume(&dir, "").unwrap_err();
        assert!(matches!(e, StoreError::AlreadyCompleted { .. }), "{e}");
        assert_eq!(read_manifest(&dir).unwrap().status, RunStatus::Completed);
    }
}
