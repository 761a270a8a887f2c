//! Units of work on disk: `<run>/units/<slug of key>/` holds one Parquet file per table the unit
//! appended to and `unit.json` (key, commit index, files, table layouts, result, checksums).
//!
//! Invariants: `unit.json` is written last (atomically), so a unit folder without it was never
//! committed. A committed unit records the SHA-256 of each of its Parquet files and of its
//! result; a unit is reused only when every checksum matches, otherwise it is rejected (and run
//! again by the caller), never reused silently and never a reason for a resume to fail.

use super::manifest::TableLayout;
use super::parquet;
use super::run::sha256_hex;
use super::StoreError;
use polars::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs;
use std::path::{Component, Path, PathBuf};

pub(crate) const UNITS: &str = "units";
pub(crate) const UNIT_RECORD: &str = "unit.json";

/// Checksums of a committed unit: of its result (compact JSON) and of each of its files.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct UnitChecksums {
    pub result_sha256: String,
    /// Table name → SHA-256 of the unit's Parquet file for that table.
    pub tables_sha256: BTreeMap<String, String>,
}

/// A completed unit of work: its key, order, the rows it appended per table, its result value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UnitRecord {
    pub key: String,
    /// Commit order within the run (for information; rows follow the order units are asked for).
    pub index: usize,
    /// Table name → file (relative to the unit folder) holding the rows the unit appended.
    pub tables: BTreeMap<String, String>,
    /// Table name → layout, so a reused unit recreates its tables with the layout they had.
    #[serde(default)]
    pub layouts: BTreeMap<String, TableLayout>,
    pub result: serde_json::Value,
    /// Absent in records of nanompc versions before checksums: such a unit is re-run.
    #[serde(default)]
    pub checksums: Option<UnitChecksums>,
}

/// Checksum of a unit result: SHA-256 of its compact JSON.
pub(crate) fn result_sha256(result: &serde_json::Value) -> String {
    sha256_hex(
        serde_json::to_string(result)
            .expect("JSON values serialize")
            .as_bytes(),
    )
}

/// The folder name of a unit key: readable prefix plus a hash (keys may hold any character).
pub(crate) fn slug(key: &str) -> String {
    let s: String = key
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .take(60)
        .collect();
    format!("{s}-{}", &sha256_hex(key.as_bytes())[..10])
}

/// What looking for a unit of an earlier attempt found.
#[derive(Debug)]
pub enum UnitReuse {
    /// The unit did not complete before: run it.
    NotDone,
    /// The unit completed, but its stored rows or result fail verification: run it again.
    Rejected { reason: String },
    /// The unit completed and verified: its result, rows per table and their layouts.
    Valid {
        result: serde_json::Value,
        tables: Vec<(String, DataFrame)>,
        layouts: BTreeMap<String, TableLayout>,
    },
}

/// A unit folder found when a run is resumed.
pub(crate) enum Found {
    Committed(UnitRecord),
    /// No `unit.json`: the unit was still running when the process died.
    Uncommitted,
    /// `unit.json` exists but cannot be read.
    Unreadable(String),
}

pub(crate) fn read_record(udir: &Path) -> Found {
    let path = udir.join(UNIT_RECORD);
    match fs::read_to_string(&path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Found::Uncommitted,
        Err(e) => Found::Unreadable(format!("{}: {e}", path.display())),
        Ok(text) => match serde_json::from_str::<UnitRecord>(&text) {
            Ok(rec) => Found::Committed(rec),
            Err(e) => Found::Unreadable(format!("{}: {e}", path.display())),
        },
    }
}

/// Checks a committed unit against its checksums and reads its rows. `Err` is the reason it
/// must not be reused.
pub(crate) fn verify_and_read(
    udir: &Path,
    rec: &UnitRecord,
) -> Result<Vec<(String, DataFrame)>, String> {
    let sums = rec
        .checksums
        .as_ref()
        .ok_or("its record has no checksums (written by an older nanompc)")?;
    if result_sha256(&rec.result) != sums.result_sha256 {
        return Err(format!(
            "its result in {} does not match its checksum",
            udir.join(UNIT_RECORD).display()
        ));
    }
    if sums.tables_sha256.keys().ne(rec.tables.keys()) {
        return Err("its files do not match the tables it records".into());
    }
    let mut out = Vec::with_capacity(rec.tables.len());
    for (table, file) in &rec.tables {
        let rel = Path::new(file);
        if rel.components().count() != 1
            || !matches!(rel.components().next(), Some(Component::Normal(_)))
        {
            return Err(format!("its file `{file}` is not inside the unit folder"));
        }
        let path: PathBuf = udir.join(rel);
        let bytes = fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        if sha256_hex(&bytes) != sums.tables_sha256[table] {
            return Err(format!(
                "{} does not match its checksum (the file was changed or replaced)",
                path.display()
            ));
        }
        let df = ParquetReader::new(std::io::Cursor::new(bytes))
            .finish()
            .map_err(|e| format!("{}: {e}", path.display()))?;
        out.push((table.clone(), df));
    }
    Ok(out)
}

/// Number of committed units (with a readable `unit.json`) under a run folder.
pub fn committed_units(run_dir: &Path) -> usize {
    let Ok(rd) = fs::read_dir(run_dir.join(UNITS)) else {
        return 0;
    };
    rd.flatten()
        .filter(|e| matches!(read_record(&e.path()), Found::Committed(_)))
        .count()
}

/// Writes a unit's files and then its record (last) into `udir`.
pub(crate) fn write_unit(
    udir: &Path,
    key: &str,
    index: usize,
    tables: Vec<(String, DataFrame)>,
    layouts: BTreeMap<String, TableLayout>,
    result: serde_json::Value,
    metadata: impl Fn(&str, &DataFrame) -> BTreeMap<String, String>,
) -> Result<UnitRecord, StoreError> {
    let mut files = BTreeMap::new();
    let mut sums = BTreeMap::new();
    for (name, mut df) in tables {
        if df.height() == 0 {
            continue;
        }
        let file = format!("{name}.parquet");
        let md = metadata(&name, &df);
        let (_, sha) = parquet::write_atomic_hashed(&mut df, &udir.join(&file), &md)?;
        files.insert(name.clone(), file);
        sums.insert(name, sha);
    }
    let layouts = layouts
        .into_iter()
        .filter(|(name, _)| files.contains_key(name))
        .collect();
    let rec = UnitRecord {
        key: key.into(),
        index,
        tables: files,
        layouts,
        checksums: Some(UnitChecksums {
            result_sha256: result_sha256(&result),
            tables_sha256: sums,
        }),
        result,
    };
    let text = serde_json::to_string_pretty(&rec).expect("unit record serializes");
    parquet::write_bytes_atomic(&udir.join(UNIT_RECORD), text.as_bytes())?;
    Ok(rec)
}
