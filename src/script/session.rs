//! The state one script run shares with native functions: the open [`Run`], the in-memory tables,
//! seed and parameters, the active unit of work, progress and the interrupt flag. Native modules
//! reach it through a [`SessionRef`] and use the methods here to add tables and check for Ctrl-C.
//!
//! Invariants of units of work: every unit key gets a slot when it is first asked for
//! ([`Session::reuse_unit`] or [`Session::begin_unit`]), and the rows of units enter the tables in
//! slot order, whether a unit ran now or was reused from an earlier attempt — a reused unit's rows
//! wait until every unit asked for before it is done — so a resumed run's tables equal an
//! uninterrupted run's row for row. A table's layout (kind, partition column) is declared once and
//! travels with the rows: in the manifest and in each unit record, so reused rows are saved with
//! the layout they were produced with.

use super::progress::Progress;
use crate::store::{Run, StoreError, TableBuf, TableLayout, UnitReuse};
use polars::prelude::DataFrame;
use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap, HashSet};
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

/// Rows of one unit per table, with the table kinds.
type UnitRows = Vec<(String, String, DataFrame)>;

/// Where a unit of work stands, by its slot (the order in which units were first asked for).
#[derive(Debug)]
enum Slot {
    /// Asked for, not done yet.
    Pending,
    /// Done, but its rows wait for an earlier unit that is still pending.
    Held(UnitRows),
    /// Done and its rows are in the tables (or it was abandoned).
    Done,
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
    /// Unit key → slot; slots in the order units were first asked for.
    slot_of: HashMap<String, usize>,
    slots: Vec<Slot>,
    /// Number of leading slots that are done with their rows in the tables.
    released: usize,
    progress: Progress,
    /// Live sink, stop request and pacing handed to every trial.
    pub live: crate::live::LiveHooks,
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
        let progress = Progress::new(show_progress);
        for (dir, reason) in run.rejected_units() {
            tracing::warn!(
                "a unit of work of the earlier attempt is set aside and runs again ({}): {reason}",
                dir.display()
            );
        }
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
            slot_of: HashMap::new(),
            slots: Vec::new(),
            released: 0,
            progress,
            live: Default::default(),
            units_run: 0,
            units_reused: 0,
        }
    }

    /// Records the files the run's devices are read from in the manifest (checked unchanged on
    /// resume): `p`'s own file when a script opened it (`opened_by_script`, `platform(path)`; a
    /// `--platform` file is the manifest's `platform`), and every file it names.
    pub fn record_platform(
        &mut self,
        p: &crate::device::Platform,
        opened_by_script: bool,
    ) -> Result<(), StoreError> {
        let Some(file) = &p.path else {
            return Ok(());
        };
        if opened_by_script {
            self.run.record_platform_file(file, "platform()")?;
        }
        for (key, named) in &p.files {
            let by = format!("{} {key}", file.display());
            self.run.record_platform_file(named, &by)?;
        }
        Ok(())
    }

    pub fn run(&self) -> &Run {
        &self.run
    }
    pub fn run_mut(&mut self) -> &mut Run {
        &mut self.run
    }
    pub fn into_run(self) -> Run {
        self.progress.finish();
        self.run
    }

    /// Progress lines on stderr too (no terminal attached and not quiet).
    pub fn set_progress_lines(&mut self, on: bool) {
        self.progress.set_stderr_lines(on);
    }

    /// A batch of units ended: logs a progress line (done/total, rate, ETA) when due.
    pub fn progress_batch(&mut self) {
        self.progress.batch_done();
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
            // A table written in an earlier attempt of this run keeps the layout it had.
            let partition_by = self
                .run
                .manifest()
                .tables
                .get(name)
                .and_then(|r| r.partition_by.clone());
            self.tables.insert(
                name.to_string(),
                TableState {
                    buf,
                    kind: kind.to_string(),
                    partition_by,
                    order: None,
                    dirty: false,
                },
            );
        }
        Ok(self.tables.get_mut(name).expect("just inserted"))
    }

    /// The in-memory table `name`, created (with `kind`) if needed.
    pub fn table(&mut self, name: &str, kind: &str) -> Result<&mut TableBuf, StoreError> {
        self.settle()?;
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
        if let Err(e) = self.settle() {
            // Only a schema clash of stored rows can fail here; the save reports it again.
            tracing::warn!("rows of reused units could not be added: {e}");
        }
        self.tables.get_mut(name).map(|s| &mut s.buf)
    }

    pub fn table_names(&mut self) -> Vec<String> {
        if let Err(e) = self.settle() {
            tracing::warn!("rows of reused units could not be added: {e}");
        }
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
        self.settle()?;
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
        self.settle()?;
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
        self.settle()?;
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
        self.progress.set_expected(n);
    }

    /// Writes a line above the progress bar (or plainly when there is none); a closed stdout
    /// is ignored.
    pub fn println(&self, line: &str) {
        self.progress.println(line);
    }

    /// Whether a unit of work is being executed.
    pub fn in_unit(&self) -> bool {
        self.active.is_some()
    }

    fn not_nested(&self, key: &str) -> Result<(), StoreError> {
        match self.active {
            Some(_) => Err(StoreError::Unit {
                key: key.into(),
                reason: "units of work cannot be nested".into(),
            }),
            None => Ok(()),
        }
    }

    fn claim_key(&mut self, key: &str) -> Result<(), StoreError> {
        self.not_nested(key)?;
        if !self.used_keys.insert(key.to_string()) {
            return Err(StoreError::Unit {
                key: key.into(),
                reason: "this key was already used by another unit of work in this run".into(),
            });
        }
        Ok(())
    }

    /// The slot of unit `key`, given when the unit is first asked for.
    fn slot(&mut self, key: &str) -> usize {
        if let Some(&s) = self.slot_of.get(key) {
            return s;
        }
        self.slots.push(Slot::Pending);
        self.slot_of.insert(key.to_string(), self.slots.len() - 1);
        self.slots.len() - 1
    }

    fn append_unit_rows(&mut self, rows: UnitRows) -> Result<(), StoreError> {
        for (name, kind, df) in rows {
            let st = self.state(&name, &kind)?;
            st.buf.append_frame(df)?;
            st.dirty = true;
        }
        Ok(())
    }

    /// Adds the rows of held units whose earlier units are all done, in slot order.
    fn release(&mut self) -> Result<(), StoreError> {
        while self.released < self.slots.len() {
            match std::mem::replace(&mut self.slots[self.released], Slot::Done) {
                Slot::Pending => {
                    self.slots[self.released] = Slot::Pending;
                    break;
                }
                Slot::Done => {}
                Slot::Held(rows) => self.append_unit_rows(rows)?,
            }
            self.released += 1;
        }
        Ok(())
    }

    /// Before tables are read, saved or extended outside a unit: adds every held unit's rows
    /// (in slot order), even past units still pending — those add theirs when they complete.
    fn settle(&mut self) -> Result<(), StoreError> {
        if self.active.is_some() {
            return Ok(());
        }
        for i in self.released..self.slots.len() {
            if matches!(self.slots[i], Slot::Held(_)) {
                let Slot::Held(rows) = std::mem::replace(&mut self.slots[i], Slot::Done) else {
                    unreachable!("matched above")
                };
                self.append_unit_rows(rows)?;
            }
        }
        self.release()
    }

    /// If `key` completed in an earlier attempt and its stored rows and result verify, adds its
    /// rows (in unit order, with the layouts they were stored with) and returns its result. A
    /// unit that fails verification is logged as a warning and returns `None`: it runs again.
    ///
    /// In shard I/N, a unit of another shard is skipped: no rows, result `null` (`()`).
    pub fn reuse_unit(&mut self, key: &str) -> Result<Option<serde_json::Value>, StoreError> {
        self.not_nested(key)?;
        if self.run.manifest().shard.is_some_and(|s| !s.owns(key)) {
            let slot = self.slot(key);
            self.slots[slot] = Slot::Done;
            self.claim_key(key)?;
            self.release()?;
            return Ok(Some(serde_json::Value::Null));
        }
        let slot = self.slot(key);
        let (result, tables, layouts) = match self.run.reuse_unit(key) {
            UnitReuse::NotDone => return Ok(None),
            UnitReuse::Rejected { reason } => {
                tracing::warn!("unit of work `{key}` runs again: {reason}");
                return Ok(None);
            }
            UnitReuse::Valid {
                result,
                tables,
                layouts,
            } => (result, tables, layouts),
        };
        self.claim_key(key)?;
        let mut rows = Vec::with_capacity(tables.len());
        for (name, df) in tables {
            let layout = layouts.get(&name).cloned().unwrap_or_else(|| TableLayout {
                kind: USER_KIND.into(),
                partition_by: None,
            });
            let st = self.state(&name, &layout.kind)?;
            if layout.partition_by.is_some() {
                st.partition_by = layout.partition_by;
            }
            rows.push((name, layout.kind, df));
        }
        self.slots[slot] = Slot::Held(rows);
        self.release()?;
        self.units_reused += 1;
        self.progress.unit_done(key, true);
        tracing::debug!(unit = key, "unit of work reused");
        Ok(Some(result))
    }

    /// Starts unit `key` (after [`Session::reuse_unit`] returned `None`).
    pub fn begin_unit(&mut self, key: &str) -> Result<(), StoreError> {
        self.claim_key(key)?;
        self.slot(key);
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

    /// Commits the active unit: the rows it appended (with their tables' layouts) and its
    /// result are stored durably. Its rows stay in the tables when every unit asked for before
    /// it is done, else they wait for those.
    pub fn commit_unit(&mut self, result: serde_json::Value) -> Result<(), StoreError> {
        let unit = self.active.take().expect("commit without begin");
        let mut parts = Vec::new();
        let mut layouts = BTreeMap::new();
        for (name, st) in self.tables.iter_mut() {
            let start = unit.start_len.get(name).copied().unwrap_or(0);
            if st.buf.len() > start {
                parts.push((name.clone(), st.buf.rows_from(start)?));
                layouts.insert(
                    name.clone(),
                    TableLayout {
                        kind: st.kind.clone(),
                        partition_by: st.partition_by.clone(),
                    },
                );
            }
        }
        if let Err(e) = self
            .run
            .commit_unit(&unit.key, parts.clone(), layouts.clone(), result)
        {
            // Not stored: the unit is abandoned as if it had failed.
            self.active = Some(unit);
            self.rollback_unit()?;
            return Err(e);
        }
        let slot = self.slot_of[&unit.key];
        if self.released < slot {
            let mut held = Vec::with_capacity(parts.len());
            for (name, df) in parts {
                let start = unit.start_len.get(&name).copied().unwrap_or(0);
                self.tables
                    .get_mut(&name)
                    .expect("the unit appended to it")
                    .buf
                    .truncate(start)?;
                held.push((name.clone(), layouts[&name].kind.clone(), df));
            }
            self.slots[slot] = Slot::Held(held);
        } else {
            self.slots[slot] = Slot::Done;
        }
        self.release()?;
        self.units_run += 1;
        self.progress.unit_done(&unit.key, false);
        tracing::debug!(unit = %unit.key, "unit of work done");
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
            if let Some(&slot) = self.slot_of.get(&unit.key) {
                self.slots[slot] = Slot::Done;
            }
            self.release()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::{RunSpec, RunStatus};
    use polars::prelude::*;

    fn session(run: Run) -> Session {
        Session::new(
            run,
            rhai::Map::new(),
            PathBuf::from("."),
            Arc::new(AtomicBool::new(false)),
            false,
        )
    }

    fn values(s: &mut Session, table: &str) -> Vec<i64> {
        s.table_ref(table)
            .unwrap()
            .frame()
            .unwrap()
            .column("i")
            .unwrap()
            .i64()
            .unwrap()
            .into_no_null_iter()
            .collect()
    }

    /// The batch pattern of `trials()`/`sweep()`: ask for every unit, then run the missing ones.
    fn batch(s: &mut Session, keys: &[i64]) {
        let pending: Vec<i64> = keys
            .iter()
            .copied()
            .filter(|&i| s.reuse_unit(&format!("u/{i}")).unwrap().is_none())
            .collect();
        for i in pending {
            s.begin_unit(&format!("u/{i}")).unwrap();
            let df = df!("g" => ["a"], "i" => [i]).unwrap();
            s.append_frame("rows", "rows", df).unwrap();
            s.set_partition("rows", "rows", "g").unwrap();
            s.commit_unit(serde_json::json!(i)).unwrap();
        }
    }

    #[test]
    fn rows_come_out_in_unit_order_whatever_was_reused() {
        let root = tempfile::tempdir().unwrap();
        let run = Run::create(root.path(), RunSpec::for_test()).unwrap();
        let dir = run.dir().to_path_buf();
        let mut s = session(run);
        batch(&mut s, &[0, 1, 2, 3, 4]);
        assert_eq!(values(&mut s, "rows"), vec![0, 1, 2, 3, 4]);
        drop(s); // crash: nothing saved, the lock goes with the process
                 // Units 1 and 3 are lost.
        for k in ["u/1", "u/3"] {
            let udir = fs_unit_dir(&dir, k);
            std::fs::remove_dir_all(udir).unwrap();
        }
        let mut s = session(Run::resume(&dir, "").unwrap());
        batch(&mut s, &[0, 1, 2, 3, 4]);
        assert_eq!((s.units_reused, s.units_run), (3, 2));
        assert_eq!(values(&mut s, "rows"), vec![0, 1, 2, 3, 4]);
        // Every unit reused: the table keeps its partitioned layout.
        drop(s);
        let mut s = session(Run::resume(&dir, "").unwrap());
        batch(&mut s, &[0, 1, 2, 3, 4]);
        assert_eq!(s.units_reused, 5);
        s.save_dirty().unwrap();
        let run = s.into_run();
        assert_eq!(
            run.manifest().tables["rows"].partition_by.as_deref(),
            Some("g")
        );
        assert!(dir.join("rows/g=a/part-0.parquet").is_file());
        assert!(!dir.join("rows.parquet").exists());
        run.finish(RunStatus::Completed, None).unwrap();
    }

    #[test]
    fn a_failed_unit_does_not_hold_back_later_rows() {
        let root = tempfile::tempdir().unwrap();
        let run = Run::create(root.path(), RunSpec::for_test()).unwrap();
        let mut s = session(run);
        for i in 0..3i64 {
            let key = format!("u/{i}");
            assert!(s.reuse_unit(&key).unwrap().is_none());
            s.begin_unit(&key).unwrap();
            s.append_frame("rows", "rows", df!("i" => [i]).unwrap())
                .unwrap();
            if i == 1 {
                s.rollback_unit().unwrap();
            } else {
                s.commit_unit(serde_json::Value::Null).unwrap();
            }
        }
        assert_eq!(values(&mut s, "rows"), vec![0, 2]);
    }

    fn fs_unit_dir(run: &std::path::Path, key: &str) -> PathBuf {
        std::fs::read_dir(run.join("units"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|d| {
                std::fs::read_to_string(d.join("unit.json"))
                    .unwrap()
                    .contains(&format!("\"key\": \"{key}\""))
            })
            .unwrap()
    }
}
