//! The state one script run shares with native functions: the open [`Run`], the in-memory tables,
//! seed and parameters, the active unit of work, progress and the interrupt flag. Native modules
//! reach it through a [`SessionRef`] and use the methods here to add tables and check for Ctrl-C.

use crate::store::{Run, StoreError, TableBuf};
use indicatif::{ProgressBar, ProgressStyle};
use polars::prelude::DataFrame;
use std::cell::RefCell;
use std::collections::{BTreeMap, HashSet};
use std::path::PathBuf;
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

pub type SessionRef = Rc<RefCell<Session>>;

/// Kind recorded for tables created by scripts through the generic table API.
pub const USER_KIND: &str = "user";

#[derive(Debug)]
struct TableState {
    buf: TableBuf,
    kind: String,
    partition_by: Option<String>,
    /// Column order declared by the script for rows given as maps.
    order: Option<Vec<String>>,
    /// Rows changed since the table was last written.
    dirty: bool,
}

/// A unit of work in progress: table lengths at its start, for rollback and for its output.
#[derive(Debug)]
struct ActiveUnit {
    key: String,
    start_len: BTreeMap<String, usize>,
}

pub struct Session {
    run: Run,
    tables: BTreeMap<String, TableState>,
    pub seed: u64,
    pub params: rhai::Map,
    /// Folder of the main script: relative paths in scripts resolve against it.
    pub script_dir: PathBuf,
    pub interrupt: Arc<AtomicBool>,
    /// Set by a stop request (the workspace's Stop button): the running trial is aborted.
    pub stop_request: Arc<AtomicBool>,
    /// The run's devices: its platform and the physical stage once opened.
    pub devices: crate::device::Devices,
    active: Option<ActiveUnit>,
    used_keys: HashSet<String>,
    progress: Option<ProgressBar>,
    pub units_run: usize,
    pub units_reused: usize,
}

impl Session {
    pub fn new(
        run: Run,
        params: rhai::Map,
        script_dir: PathBuf,
        interrupt: Arc<AtomicBool>,
        show_progress: bool,
    ) -> Session {
        let progress = show_progress.then(|| {
            let pb = ProgressBar::new_spinner();
            pb.set_style(
                ProgressStyle::with_template(
                    "{spinner} [{elapsed_precise}] {pos}/{len} units ({per_sec}, eta {eta}) {msg}",
                )
                .expect("valid template"),
            );
            pb
        });
        Session {
            seed: run.seed(),
            run,
            tables: BTreeMap::new(),
            params,
            script_dir,
            interrupt,
            stop_request: Arc::new(AtomicBool::new(false)),
            devices: crate::device::Devices::default(),
            active: None,
            used_keys: HashSet::new(),
            progress,
            units_run: 0,
            units_reused: 0,
        }
    }

    pub fn run(&self) -> &Run {
        &self.run
    }
    pub fn run_mut(&mut self) -> &mut Run {
        &mut self.run
    }
    pub fn into_run(self) -> Run {
        if let Some(pb) = &self.progress {
            pb.finish_and_clear();
        }
        self.run
    }

    /// True once Ctrl-C was pressed: long native work should stop at the next safe point.
    pub fn interrupted(&self) -> bool {
        self.interrupt.load(Ordering::Relaxed)
    }

    /// Resolves a path given in a script: absolute, or relative to the script's folder.
    pub fn resolve_path(&self, p: &str) -> PathBuf {
        let path = PathBuf::from(p);
        if path.is_absolute() {
            path
        } else {
            self.script_dir.join(path)
        }
    }

    fn state(&mut self, name: &str, kind: &str) -> Result<&mut TableState, StoreError> {
        if !self.tables.contains_key(name) {
            let buf = TableBuf::new(name)?;
            self.tables.insert(
                name.to_string(),
                TableState {
                    buf,
                    kind: kind.to_string(),
                    partition_by: None,
                    order: None,
                    dirty: false,
                },
            );
        }
        Ok(self.tables.get_mut(name).expect("just inserted"))
    }

    /// The in-memory table `name`, created (with `kind`) if needed.
    pub fn table(&mut self, name: &str, kind: &str) -> Result<&mut TableBuf, StoreError> {
        let st = self.state(name, kind)?;
        st.dirty = true;
        Ok(&mut st.buf)
    }

    /// Declares the column order of table `name` (script rows are maps, which are unordered).
    pub fn declare_columns(
        &mut self,
        name: &str,
        kind: &str,
        order: Vec<String>,
    ) -> Result<(), StoreError> {
        for c in &order {
            crate::store::validate_name("column", c)?;
        }
        self.state(name, kind)?.order = Some(order);
        Ok(())
    }

    /// The declared column order of table `name`, if any.
    pub fn column_order(&self, name: &str) -> Option<Vec<String>> {
        self.tables.get(name).and_then(|s| s.order.clone())
    }

    /// Read-only access to an in-memory table.
    pub fn table_ref(&mut self, name: &str) -> Option<&mut TableBuf> {
        self.tables.get_mut(name).map(|s| &mut s.buf)
    }

    pub fn table_names(&self) -> Vec<String> {
        self.tables.keys().cloned().collect()
    }

    /// Appends a native frame to table `name` (the way capabilities such as sweeps and trials
    /// record their measurements).
    pub fn append_frame(
        &mut self,
        name: &str,
        kind: &str,
        df: DataFrame,
    ) -> Result<(), StoreError> {
        let st = self.state(name, kind)?;
        st.buf.append_frame(df)?;
        st.dirty = true;
        Ok(())
    }

    /// Declares that table `name` is written hive-partitioned by column `by`.
    pub fn set_partition(&mut self, name: &str, kind: &str, by: &str) -> Result<(), StoreError> {
        self.state(name, kind)?.partition_by = Some(by.to_string());
        Ok(())
    }

    /// Writes table `name` to the run folder now (atomic), returning its row count.
    pub fn save_table(&mut self, name: &str) -> Result<usize, StoreError> {
        let st = self
            .tables
            .get_mut(name)
            .ok_or_else(|| StoreError::NoSuchTable(name.to_string()))?;
        let mut df = st.buf.frame()?;
        let rows = df.height();
        match &st.partition_by {
            Some(by) => self.run.write_partitioned(name, &st.kind, &mut df, by)?,
            None => self.run.write_table(name, &st.kind, &mut df)?,
        };
        st.dirty = false;
        Ok(rows)
    }

    /// Writes every table changed since it was last written.
    pub fn save_dirty(&mut self) -> Result<Vec<String>, StoreError> {
        let names: Vec<String> = self
            .tables
            .iter()
            .filter(|(_, s)| s.dirty && !s.buf.is_empty())
            .map(|(n, _)| n.clone())
            .collect();
        for n in &names {
            self.save_table(n)?;
        }
        Ok(names)
    }

    pub fn set_expected_units(&mut self, n: u64) {
        if let Some(pb) = &self.progress {
            pb.set_length(n);
        }
    }

    /// Writes a line above the progress bar (or plainly when there is none).
    pub fn println(&self, line: &str) {
        match &self.progress {
            Some(pb) => pb.println(line),
            None => println!("{line}"),
        }
    }

    /// Whether a unit of work is being executed.
    pub fn in_unit(&self) -> bool {
        self.active.is_some()
    }

    fn claim_key(&mut self, key: &str) -> Result<(), StoreError> {
        if self.active.is_some() {
            return Err(StoreError::Unit {
                key: key.into(),
                reason: "units of work cannot be nested".into(),
            });
        }
        if !self.used_keys.insert(key.to_string()) {
            return Err(StoreError::Unit {
                key: key.into(),
                reason: "this key was already used by another unit of work in this run".into(),
            });
        }
        Ok(())
    }

    /// If `key` completed in an earlier attempt, re-appends its rows and returns its result.
    pub fn reuse_unit(&mut self, key: &str) -> Result<Option<serde_json::Value>, StoreError> {
        let Some(rec) = self.run.completed_unit(key) else {
            return Ok(None);
        };
        let result = rec.result.clone();
        let kinds = rec.kinds.clone();
        self.claim_key(key)?;
        for (name, df) in self.run.unit_tables(key)? {
            let kind = kinds.get(&name).map(String::as_str).unwrap_or(USER_KIND);
            self.append_frame(&name, kind, df)?;
        }
        self.units_reused += 1;
        self.tick(key);
        Ok(Some(result))
    }

    /// Starts unit `key` (after [`Session::reuse_unit`] returned `None`).
    pub fn begin_unit(&mut self, key: &str) -> Result<(), StoreError> {
        self.claim_key(key)?;
        let start_len = self
            .tables
            .iter()
            .map(|(n, s)| (n.clone(), s.buf.len()))
            .collect();
        self.active = Some(ActiveUnit {
            key: key.to_string(),
            start_len,
        });
        Ok(())
    }

    /// Commits the active unit: the rows it appended and its result are stored durably.
    pub fn commit_unit(&mut self, result: serde_json::Value) -> Result<(), StoreError> {
        let unit = self.active.take().expect("commit without begin");
        let mut parts = Vec::new();
        let mut kinds = BTreeMap::new();
        for (name, st) in self.tables.iter_mut() {
            let start = unit.start_len.get(name).copied().unwrap_or(0);
            if st.buf.len() > start {
                parts.push((name.clone(), st.buf.rows_from(start)?));
                kinds.insert(name.clone(), st.kind.clone());
            }
        }
        self.run.commit_unit(&unit.key, parts, kinds, result)?;
        self.units_run += 1;
        self.tick(&unit.key);
        Ok(())
    }

    /// Abandons the active unit: rows it appended are removed, so tables hold only completed
    /// units' rows.
    pub fn rollback_unit(&mut self) -> Result<(), StoreError> {
        if let Some(unit) = self.active.take() {
            for (name, st) in self.tables.iter_mut() {
                let start = unit.start_len.get(name).copied().unwrap_or(0);
                st.buf.truncate(start)?;
            }
        }
        Ok(())
    }

    fn tick(&self, key: &str) {
        if let Some(pb) = &self.progress {
            pb.inc(1);
            pb.set_message(key.to_string());
        }
        tracing::debug!(unit = key, "unit of work done");
    }
}
