//! In-memory tables: named, append-only collections of rows that become one Parquet file (or a
//! hive-partitioned folder) in a run. Script rows arrive one at a time as `(column, value)` pairs;
//! native capabilities append whole polars `DataFrame`s. Units of columns come from their names
//! (`x_um` → µm, see [`unit_of`]).

use super::StoreError;
use polars::prelude::*;
use std::collections::BTreeMap;

/// One cell value of a script-appended row.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    F64(f64),
    I64(i64),
    Bool(bool),
    Str(String),
}

impl Value {
    fn type_name(&self) -> &'static str {
        match self {
            Value::F64(_) => "float",
            Value::I64(_) => "int",
            Value::Bool(_) => "bool",
            Value::Str(_) => "string",
        }
    }
}

/// Column suffix → unit, longest suffix first. Column names carry units (DESIGN §6).
const UNIT_SUFFIXES: &[(&str, &str)] = &[
    ("_um_s", "µm/s"),
    ("_px_s", "px/s"),
    ("_v_per_s", "V/s"),
    ("_hz_per_s", "Hz/s"),
    ("_nm", "nm"),
    ("_um", "µm"),
    ("_mm", "mm"),
    ("_px", "px"),
    ("_us", "µs"),
    ("_ms", "ms"),
    ("_s", "s"),
    ("_mv", "mV"),
    ("_v", "V"),
    ("_hz", "Hz"),
    ("_rad", "rad"),
    ("_deg", "°"),
    ("_n", "N"),
    ("_kg", "kg"),
    ("_pct", "%"),
];

/// The unit a column name declares by its suffix (`t_s` → `s`, `velocity_um_s` → `µm/s`);
/// empty for labels, counts and dimensionless values.
pub fn unit_of(column: &str) -> &'static str {
    UNIT_SUFFIXES
        .iter()
        .find(|(suffix, _)| column.len() > suffix.len() && column.ends_with(suffix))
        .map(|(_, unit)| *unit)
        .unwrap_or("")
}

/// Units map of a frame's columns (only columns with a unit).
pub fn units_of(df: &DataFrame) -> BTreeMap<String, String> {
    df.get_column_names()
        .iter()
        .filter_map(|name| {
            let u = unit_of(name.as_str());
            (!u.is_empty()).then(|| (name.to_string(), u.to_string()))
        })
        .collect()
}

#[derive(Debug, Clone)]
enum ColumnBuf {
    F64(Vec<f64>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
    Str(Vec<String>),
}

impl ColumnBuf {
    fn for_value(v: &Value) -> ColumnBuf {
        match v {
            Value::F64(_) => ColumnBuf::F64(Vec::new()),
            Value::I64(_) => ColumnBuf::I64(Vec::new()),
            Value::Bool(_) => ColumnBuf::Bool(Vec::new()),
            Value::Str(_) => ColumnBuf::Str(Vec::new()),
        }
    }

    fn type_name(&self) -> &'static str {
        match self {
            ColumnBuf::F64(_) => "float",
            ColumnBuf::I64(_) => "int",
            ColumnBuf::Bool(_) => "bool",
            ColumnBuf::Str(_) => "string",
        }
    }

    /// Whether `v` can be stored here (ints widen into float columns).
    fn accepts(&self, v: &Value) -> bool {
        matches!(
            (self, v),
            (ColumnBuf::F64(_), Value::F64(_) | Value::I64(_))
                | (ColumnBuf::I64(_), Value::I64(_))
                | (ColumnBuf::Bool(_), Value::Bool(_))
                | (ColumnBuf::Str(_), Value::Str(_))
        )
    }

    fn push(&mut self, v: Value) {
        match (self, v) {
            (ColumnBuf::F64(c), Value::F64(x)) => c.push(x),
            (ColumnBuf::F64(c), Value::I64(x)) => c.push(x as f64),
            (ColumnBuf::I64(c), Value::I64(x)) => c.push(x),
            (ColumnBuf::Bool(c), Value::Bool(x)) => c.push(x),
            (ColumnBuf::Str(c), Value::Str(x)) => c.push(x),
            _ => unreachable!("checked by accepts()"),
        }
    }

    fn into_column(self, name: &str) -> Column {
        let name = PlSmallStr::from(name);
        match self {
            ColumnBuf::F64(v) => Column::new(name, v),
            ColumnBuf::I64(v) => Column::new(name, v),
            ColumnBuf::Bool(v) => Column::new(name, v),
            ColumnBuf::Str(v) => Column::new(name, v),
        }
    }
}

/// A named table being built during a run.
#[derive(Debug, Clone)]
pub struct TableBuf {
    name: String,
    /// Rows already converted to a frame.
    frame: Option<DataFrame>,
    /// Script rows not yet converted, column-wise, in first-seen column order.
    pending: Vec<(String, ColumnBuf)>,
    pending_rows: usize,
}

impl TableBuf {
    pub fn new(name: &str) -> Result<TableBuf, StoreError> {
        validate_name("table", name)?;
        Ok(TableBuf {
            name: name.to_string(),
            frame: None,
            pending: Vec::new(),
            pending_rows: 0,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn len(&self) -> usize {
        self.frame.as_ref().map_or(0, |f| f.height()) + self.pending_rows
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Column names in order (of the first row or frame).
    pub fn column_names(&self) -> Vec<String> {
        match (&self.frame, self.pending.is_empty()) {
            (Some(f), _) => f.get_column_names().iter().map(|s| s.to_string()).collect(),
            (None, false) => self.pending.iter().map(|(n, _)| n.clone()).collect(),
            (None, true) => Vec::new(),
        }
    }

    /// Appends one row. The first row fixes the columns and their types; later rows must have
    /// the same columns (ints are accepted in float columns).
    pub fn push_row(&mut self, row: Vec<(String, Value)>) -> Result<(), StoreError> {
        let row_index = self.len();
        let err = |reason: String| StoreError::Row {
            table: self.name.clone(),
            row: row_index,
            reason,
        };
        if row.is_empty() {
            return Err(err("a row needs at least one column".into()));
        }
        let expected = self.column_names();
        if expected.is_empty() {
            for (name, v) in &row {
                validate_name("column", name).map_err(|e| err(e.to_string()))?;
                if row.iter().filter(|(n, _)| n == name).count() > 1 {
                    return Err(err(format!("column `{name}` appears twice")));
                }
                self.pending.push((name.clone(), ColumnBuf::for_value(v)));
            }
        } else {
            if let Some((extra, _)) = row.iter().find(|(n, _)| !expected.contains(n)) {
                return Err(err(format!(
                    "column `{extra}` is not in the table (columns: {})",
                    expected.join(", ")
                )));
            }
            if let Some(missing) = expected.iter().find(|c| !row.iter().any(|(n, _)| n == *c)) {
                return Err(err(format!("column `{missing}` is missing")));
            }
            if self.pending.is_empty() {
                // Start a pending batch typed like the frame.
                let frame = self.frame.as_ref().expect("columns come from the frame");
                for c in frame.columns() {
                    let buf = match c.dtype() {
                        DataType::Float64 | DataType::Float32 => ColumnBuf::F64(Vec::new()),
                        DataType::Boolean => ColumnBuf::Bool(Vec::new()),
                        DataType::String => ColumnBuf::Str(Vec::new()),
                        dt if dt.is_integer() => ColumnBuf::I64(Vec::new()),
                        dt => {
                            return Err(err(format!(
                                "column `{}` has type {dt}, which script rows cannot extend",
                                c.name()
                            )))
                        }
                    };
                    self.pending.push((c.name().to_string(), buf));
                }
            }
        }
        // Type check every cell before mutating anything.
        for (name, v) in &row {
            let (_, buf) = self.pending.iter_mut().find(|(n, _)| n == name).unwrap();
            if !buf.accepts(v) {
                if let (ColumnBuf::I64(ints), Value::F64(_)) = (&*buf, v) {
                    if self.frame.is_none() {
                        // An int column that receives a float becomes a float column.
                        *buf = ColumnBuf::F64(ints.iter().map(|&i| i as f64).collect());
                        continue;
                    }
                }
                return Err(err(format!(
                    "column `{name}` holds {} values, got a {}",
                    buf.type_name(),
                    v.type_name()
                )));
            }
        }
        for (name, v) in row {
            let (_, buf) = self.pending.iter_mut().find(|(n, _)| *n == name).unwrap();
            buf.push(v);
        }
        self.pending_rows += 1;
        Ok(())
    }

    fn flush(&mut self) -> Result<(), StoreError> {
        if self.pending_rows == 0 {
            self.pending.clear();
            return Ok(());
        }
        let height = self.pending_rows;
        let columns: Vec<Column> = std::mem::take(&mut self.pending)
            .into_iter()
            .map(|(n, b)| b.into_column(&n))
            .collect();
        self.pending_rows = 0;
        let df = DataFrame::new(height, columns)?;
        self.append_frame(df)
    }

    /// Appends a frame; its schema must match the table's (columns, order and types).
    pub fn append_frame(&mut self, df: DataFrame) -> Result<(), StoreError> {
        if self.pending_rows > 0 {
            self.flush()?;
        }
        match &mut self.frame {
            None => {
                for name in df.get_column_names() {
                    validate_name("column", name.as_str())?;
                }
                self.frame = Some(df);
            }
            Some(f) => {
                if f.schema() != df.schema() {
                    // Allow int → float widening of the incoming frame when names match.
                    let cast = cast_like(&df, f.schema()).ok_or_else(|| StoreError::Schema {
                        table: self.name.clone(),
                        expected: schema_text(f.schema()),
                        got: schema_text(df.schema()),
                    })?;
                    f.vstack_mut_owned(cast)?;
                } else {
                    f.vstack_mut_owned(df)?;
                }
            }
        }
        Ok(())
    }

    /// The table as a frame (rechunked); empty frame when no rows were appended.
    pub fn frame(&mut self) -> Result<DataFrame, StoreError> {
        self.flush()?;
        Ok(match &mut self.frame {
            Some(f) => {
                f.rechunk_mut();
                f.clone()
            }
            None => DataFrame::empty(),
        })
    }

    /// Drops rows beyond `len` (used to roll back a unit of work that did not complete).
    pub fn truncate(&mut self, len: usize) -> Result<(), StoreError> {
        self.flush()?;
        if let Some(f) = &mut self.frame {
            if f.height() > len {
                *f = f.slice(0, len);
            }
        }
        Ok(())
    }

    /// Rows from `start` to the end, as a frame (the output of a unit of work).
    pub fn rows_from(&mut self, start: usize) -> Result<DataFrame, StoreError> {
        self.flush()?;
        Ok(match &self.frame {
            Some(f) if f.height() > start => f.slice(start as i64, f.height() - start),
            Some(f) => f.clear(),
            None => DataFrame::empty(),
        })
    }
}

fn cast_like(df: &DataFrame, schema: &Schema) -> Option<DataFrame> {
    if df.width() != schema.len() {
        return None;
    }
    let mut cols = Vec::with_capacity(df.width());
    for (c, (name, dtype)) in df.columns().iter().zip(schema.iter()) {
        if c.name() != name {
            return None;
        }
        if c.dtype() == dtype {
            cols.push(c.clone());
        } else if c.dtype().is_integer() && dtype.is_float() {
            cols.push(c.cast(dtype).ok()?);
        } else {
            return None;
        }
    }
    DataFrame::new(df.height(), cols).ok()
}

pub(crate) fn schema_text(schema: &Schema) -> String {
    schema
        .iter()
        .map(|(n, t)| format!("{n}: {t}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Folder names of a run folder that no table may take (`units/` of units of work, `figures/`
/// of the report): a table's files and stale layouts live at `<name>.parquet` and `<name>/`.
pub const RESERVED_TABLE_NAMES: &[&str] = &["units", "figures"];

/// Table and column names: letters, digits, `_`, `-` (not starting with `-`); table names
/// other than [`RESERVED_TABLE_NAMES`].
pub fn validate_name(kind: &'static str, name: &str) -> Result<(), StoreError> {
    if kind == "table" && RESERVED_TABLE_NAMES.contains(&name) {
        return Err(StoreError::ReservedName(name.to_string()));
    }
    let ok = !name.is_empty()
        && name.len() <= 128
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        && !name.starts_with('-');
    if ok {
        Ok(())
    } else {
        Err(StoreError::InvalidName {
            kind,
            name: name.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(items: &[(&str, Value)]) -> Vec<(String, Value)> {
        items
            .iter()
            .map(|(n, v)| (n.to_string(), v.clone()))
            .collect()
    }

    #[test]
    fn units_from_suffixes() {
        assert_eq!(unit_of("t_s"), "s");
        assert_eq!(unit_of("velocity_um_s"), "µm/s");
        assert_eq!(unit_of("x_um"), "µm");
        assert_eq!(unit_of("amplitude_v"), "V");
        assert_eq!(unit_of("frequency_hz"), "Hz");
        assert_eq!(unit_of("axis"), "");
        assert_eq!(unit_of("_s"), "", "a bare suffix is not a unit");
    }

    #[test]
    fn rows_build_typed_columns_and_ints_widen() {
        let mut t = TableBuf::new("m").unwrap();
        t.push_row(row(&[("k", Value::I64(0)), ("x_um", Value::I64(1))]))
            .unwrap();
        t.push_row(row(&[("x_um", Value::F64(2.5)), ("k", Value::I64(1))]))
            .unwrap();
        let df = t.frame().unwrap();
        assert_eq!(df.height(), 2);
        assert_eq!(df.column("k").unwrap().dtype(), &DataType::Int64);
        assert_eq!(df.column("x_um").unwrap().dtype(), &DataType::Float64);
        // After the frame exists, an int into a float column still widens.
        t.push_row(row(&[("k", Value::I64(2)), ("x_um", Value::I64(3))]))
            .unwrap();
        let df = t.frame().unwrap();
        let x: Vec<f64> = df
            .column("x_um")
            .unwrap()
            .f64()
            .unwrap()
            .into_no_null_iter()
            .collect();
        assert_eq!(x, vec![1.0, 2.5, 3.0]);
    }

    #[test]
    fn bad_rows_name_table_row_and_column() {
        let mut t = TableBuf::new("m").unwrap();
        t.push_row(row(&[("a", Value::F64(1.0))])).unwrap();
        let e = t
            .push_row(row(&[("a", Value::Str("x".into()))]))
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "table `m`, row 1: column `a` holds float values, got a string"
        );
        let e = t
            .push_row(row(&[("a", Value::F64(1.0)), ("b", Value::F64(1.0))]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("column `b` is not in the table"), "{e}");
        let e = t.push_row(row(&[("c", Value::F64(1.0))])).unwrap_err();
        assert!(e.to_string().contains("`c`"), "{e}");
        assert_eq!(t.len(), 1, "failed rows are not appended");
        assert!(TableBuf::new("../etc").is_err());
        let e = TableBuf::new("units").unwrap_err();
        assert!(matches!(e, StoreError::ReservedName(_)), "{e}");
    }

    #[test]
    fn truncate_and_rows_from() {
        let mut t = TableBuf::new("m").unwrap();
        for i in 0..5 {
            t.push_row(row(&[("i", Value::I64(i))])).unwrap();
        }
        assert_eq!(t.rows_from(3).unwrap().height(), 2);
        t.truncate(2).unwrap();
        assert_eq!(t.len(), 2);
        t.push_row(row(&[("i", Value::I64(9))])).unwrap();
        let df = t.frame().unwrap();
        let i: Vec<i64> = df
            .column("i")
            .unwrap()
            .i64()
            .unwrap()
            .into_no_null_iter()
            .collect();
        assert_eq!(i, vec![0, 1, 9]);
    }
}
