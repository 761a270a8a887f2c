//! Table definitions: a native table's name and its columns (name and type, in table order) in
//! one place beside the row type it stores, shared by the writer that builds the frame and by
//! the readers (the report). The unit of a column is its name's suffix (`unit_of`).

use super::table::{unit_of, Value};
use polars::prelude::*;

/// Type of a column of a native table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    F64,
    I64,
    Bool,
    Str,
}

impl Dtype {
    /// The polars type the writer stores.
    pub fn polars(self) -> DataType {
        match self {
            Dtype::F64 => DataType::Float64,
            Dtype::I64 => DataType::Int64,
            Dtype::Bool => DataType::Boolean,
            Dtype::Str => DataType::String,
        }
    }

    /// The type of a row value.
    pub fn of(value: &Value) -> Dtype {
        match value {
            Value::F64(_) => Dtype::F64,
            Value::I64(_) => Dtype::I64,
            Value::Bool(_) => Dtype::Bool,
            Value::Str(_) => Dtype::Str,
        }
    }
}

/// One column of a table definition.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ColumnDef {
    pub name: &'static str,
    pub dtype: Dtype,
}

impl ColumnDef {
    pub const fn f64(name: &'static str) -> ColumnDef {
        ColumnDef {
            name,
            dtype: Dtype::F64,
        }
    }
    pub const fn i64(name: &'static str) -> ColumnDef {
        ColumnDef {
            name,
            dtype: Dtype::I64,
        }
    }
    pub const fn bool(name: &'static str) -> ColumnDef {
        ColumnDef {
            name,
            dtype: Dtype::Bool,
        }
    }
    pub const fn str(name: &'static str) -> ColumnDef {
        ColumnDef {
            name,
            dtype: Dtype::Str,
        }
    }

    /// Unit of the column, from its name's suffix ("" when it has none).
    pub fn unit(&self) -> &'static str {
        unit_of(self.name)
    }

    /// The column named and typed by this definition, from `values`.
    pub fn column<T: ?Sized, V>(&self, values: V) -> Column
    where
        Series: NamedFrom<V, T>,
    {
        Column::new(self.name.into(), values)
    }
}

/// The join keys of the per-trial tables: the experiment's name and the trial's index.
pub const EXPERIMENT: ColumnDef = ColumnDef::str("experiment");
pub const TRIAL: ColumnDef = ColumnDef::i64("trial");

/// A native table: its name and columns in table order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TableDef {
    pub name: &'static str,
    pub columns: &'static [ColumnDef],
}

impl TableDef {
    /// Column names in table order.
    pub fn column_names(&self) -> Vec<&'static str> {
        self.columns.iter().map(|c| c.name).collect()
    }

    /// The column named `name`, if the table has it.
    pub fn column(&self, name: &str) -> Option<&'static ColumnDef> {
        self.columns.iter().find(|c| c.name == name)
    }

    /// A row of this table for `TableBuf::push_row`: the columns' names with `values`, which
    /// must be one per column in table order and of the columns' types (a writer that differs
    /// from its definition is a bug: this panics naming the table and the column).
    pub fn row(&self, values: Vec<Value>) -> Vec<(String, Value)> {
        assert_eq!(
            values.len(),
            self.columns.len(),
            "table `{}`: {} values for {} columns",
            self.name,
            values.len(),
            self.columns.len()
        );
        self.columns
            .iter()
            .zip(values)
            .map(|(c, v)| {
                assert_eq!(
                    Dtype::of(&v),
                    c.dtype,
                    "table `{}`, column `{}`",
                    self.name,
                    c.name
                );
                (c.name.to_string(), v)
            })
            .collect()
    }

    /// The frame of `columns`, which must be this definition's columns in its order and with
    /// its types (else an error naming the table and the first column that differs).
    pub fn frame(&self, columns: Vec<Column>) -> PolarsResult<DataFrame> {
        let got: Vec<(String, DataType)> = columns
            .iter()
            .map(|c| (c.name().to_string(), c.dtype().clone()))
            .collect();
        let want: Vec<(String, DataType)> = self
            .columns
            .iter()
            .map(|c| (c.name.to_string(), c.dtype.polars()))
            .collect();
        if got != want {
            let k = (0..got.len().max(want.len()))
                .find(|&k| got.get(k) != want.get(k))
                .unwrap_or(0);
            polars_bail!(SchemaMismatch:
                "table `{}`: column {k} is {:?}, its definition says {:?}",
                self.name, got.get(k), want.get(k));
        }
        DataFrame::new_infer_height(columns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: TableDef = TableDef {
        name: "t",
        columns: &[ColumnDef::str("experiment"), ColumnDef::f64("t_s")],
    };

    #[test]
    fn a_frame_has_the_definition_s_columns_or_is_refused_naming_the_column() {
        let ok = T
            .frame(vec![T.columns[0].column(["a"]), T.columns[1].column([1.0])])
            .unwrap();
        assert_eq!(ok.get_column_names(), ["experiment", "t_s"]);
        assert_eq!(T.columns[1].unit(), "s");
        let swapped = T
            .frame(vec![T.columns[1].column([1.0]), T.columns[0].column(["a"])])
            .unwrap_err()
            .to_string();
        assert!(swapped.contains("table `t`: column 0"), "{swapped}");
        let typed = T
            .frame(vec![
                T.columns[0].column(["a"]),
                T.columns[1].column([1i64]),
            ])
            .unwrap_err()
            .to_string();
        assert!(typed.contains("column 1"), "{typed}");
        let short = T.frame(vec![T.columns[0].column(["a"])]).unwrap_err();
        assert!(short.to_string().contains("column 1"), "{short}");
    }

    #[test]
    fn a_row_names_the_definition_s_columns_and_refuses_other_types() {
        let row = T.row(vec![Value::Str("a".into()), Value::F64(1.0)]);
        assert_eq!(row[0], ("experiment".to_string(), Value::Str("a".into())));
        assert_eq!(row[1].0, "t_s");
        assert_eq!(T.column("t_s"), Some(&T.columns[1]));
        assert_eq!(T.column("x_um"), None);
        let typed = std::panic::catch_unwind(|| T.row(vec![Value::Str("a".into()), Value::I64(1)]));
        let e = typed.unwrap_err();
        let msg = e.downcast_ref::<String>().unwrap();
        assert!(msg.contains("table `t`, column `t_s`"), "{msg}");
        assert!(std::panic::catch_unwind(|| T.row(vec![Value::F64(1.0)])).is_err());
    }
}
