//! The core script API every script has: tables (append rows, save, load back, read columns),
//! units of work (resumable steps), parameters and the seed, and seeded random streams.

use super::args::{self, fail, lib_err, RhaiResult};
use super::session::{SessionRef, USER_KIND};
use super::ScriptModule;
use crate::store::{self, Value};
use polars::prelude::{AnyValue, DataFrame};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha12Rng;
use rhai::{Array, Dynamic, Engine, FnPtr, ImmutableString, Map, NativeCallContext};
use std::cell::RefCell;
use std::rc::{Rc, Weak};

/// A live table of the current run, as seen from a script.
#[derive(Clone)]
pub struct TableHandle {
    name: String,
    session: Weak<RefCell<super::session::Session>>,
}

/// A read-only table loaded from Parquet (or a snapshot of a live table).
#[derive(Clone)]
pub struct TableSnapshot {
    pub df: Rc<DataFrame>,
    pub source: String,
}

/// A seeded random stream (ChaCha12), derived from the run seed and a stream name.
#[derive(Clone)]
pub struct ScriptRng(ChaCha12Rng);

impl ScriptRng {
    /// The stream `name` of a run with seed `seed` (the same as `rng(name)` in that run).
    pub(crate) fn stream(seed: u64, name: &str) -> ScriptRng {
        ScriptRng(ChaCha12Rng::from_seed(stream_seed(seed, name)))
    }

    /// The generator, for draws defined in other modules.
    pub(crate) fn generator(&mut self) -> &mut ChaCha12Rng {
        &mut self.0
    }
}

/// Seed of the named random stream `name` of a run with seed `seed`: streams are independent of
/// each other and of the order in which they are created (so skipping a unit on resume does not
/// shift any other stream).
pub fn stream_seed(seed: u64, name: &str) -> [u8; 32] {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(seed.to_le_bytes());
    h.update(name.as_bytes());
    h.finalize().into()
}

fn upgrade(h: &TableHandle) -> RhaiResult<SessionRef> {
    match h.session.upgrade() {
        Some(s) => Ok(s),
        None => fail(format!("table `{}` belongs to a finished run", h.name)),
    }
}

fn to_value(v: &Dynamic, table: &str, column: &str) -> RhaiResult<Value> {
    if let Ok(x) = v.as_float() {
        Ok(Value::F64(x))
    } else if let Ok(i) = v.as_int() {
        Ok(Value::I64(i))
    } else if let Ok(b) = v.as_bool() {
        Ok(Value::Bool(b))
    } else if v.is_string() {
        Ok(Value::Str(v.clone().into_string().unwrap_or_default()))
    } else {
        fail(format!(
            "append(): table `{table}`, column `{column}`: values must be int, float, bool or \
             string, got {}",
            v.type_name()
        ))
    }
}

fn any_to_dynamic(v: AnyValue) -> Dynamic {
    match v {
        AnyValue::Null => Dynamic::UNIT,
        AnyValue::Boolean(b) => b.into(),
        AnyValue::String(s) => s.into(),
        AnyValue::StringOwned(s) => s.as_str().into(),
        AnyValue::Float64(x) => x.into(),
        AnyValue::Float32(x) => (x as f64).into(),
        AnyValue::Int64(i) => i.into(),
        AnyValue::Int32(i) => (i as i64).into(),
        AnyValue::Int16(i) => (i as i64).into(),
        AnyValue::Int8(i) => (i as i64).into(),
        AnyValue::UInt64(i) => (i as i64).into(),
        AnyValue::UInt32(i) => (i as i64).into(),
        AnyValue::UInt16(i) => (i as i64).into(),
        AnyValue::UInt8(i) => (i as i64).into(),
        other => other.to_string().into(),
    }
}

/// A column of a frame as a script array.
pub fn column_array(df: &DataFrame, name: &str, func: &str) -> RhaiResult<Array> {
    let col = df.column(name).map_err(|_| {
        let names: Vec<String> = df
            .get_column_names()
            .iter()
            .map(|s| s.to_string())
            .collect();
        Box::<rhai::EvalAltResult>::from(format!(
            "{func}(): no column `{name}` (columns: {})",
            names.join(", ")
        ))
    })?;
    Ok(col
        .as_materialized_series()
        .iter()
        .map(any_to_dynamic)
        .collect())
}

fn numeric(df: &DataFrame, name: &str, func: &str) -> RhaiResult<Vec<f64>> {
    column_array(df, name, func)?
        .iter()
        .filter(|v| !v.is_unit())
        .map(|v| args::num(v, func, name))
        .collect()
}

fn frame_row(df: &DataFrame, i: i64) -> RhaiResult<Map> {
    if i < 0 || i as usize >= df.height() {
        return fail(format!(
            "row(): index {i} is out of range: allowed 0 to {}",
            df.height() as i64 - 1
        ));
    }
    let mut m = Map::new();
    for c in df.columns() {
        let v = c.get(i as usize).map_err(lib_err("row"))?;
        m.insert(c.name().as_str().into(), any_to_dynamic(v));
    }
    Ok(m)
}

fn names_array(df: &DataFrame) -> Array {
    df.get_column_names()
        .iter()
        .map(|s| Dynamic::from(s.to_string()))
        .collect()
}

/// JSON tag of an exactly encoded float in unit results.
const F64_TAG: &str = "$f64";

/// A unit result as JSON, floats encoded exactly (`{"$f64": "0.1"}`, Rust's shortest round-trip
/// form) so that a resumed run returns bit-identical values. Errors with the offending type.
pub fn to_json_exact(v: &Dynamic) -> Result<serde_json::Value, String> {
    to_json(v, true)
}

/// A script value as plain JSON (floats as JSON numbers), e.g. to deserialize settings structs
/// with serde (JSON accepts an int where a float is expected, as scripts do).
pub fn to_json_plain(v: &Dynamic) -> Result<serde_json::Value, String> {
    to_json(v, false)
}

fn to_json(v: &Dynamic, exact: bool) -> Result<serde_json::Value, String> {
    use serde_json::Value as J;
    Ok(if v.is_unit() {
        J::Null
    } else if let Ok(b) = v.as_bool() {
        J::Bool(b)
    } else if let Ok(i) = v.as_int() {
        J::from(i)
    } else if let (Ok(x), false) = (v.as_float(), exact) {
        serde_json::Number::from_f64(x)
            .map(J::Number)
            .ok_or_else(|| format!("non-finite float {x}"))?
    } else if let Ok(x) = v.as_float() {
        J::Object(serde_json::Map::from_iter([(
            F64_TAG.to_string(),
            J::String(format!("{x:?}")),
        )]))
    } else if v.is_string() || v.is_char() {
        J::String(v.to_string())
    } else if v.is_array() {
        let a = v.clone().into_array().expect("is array");
        J::Array(
            a.iter()
                .map(|x| to_json(x, exact))
                .collect::<Result<_, _>>()?,
        )
    } else if v.is_map() {
        let m = v.clone().cast::<Map>();
        J::Object(
            m.iter()
                .map(|(k, x)| Ok((k.to_string(), to_json(x, exact)?)))
                .collect::<Result<_, String>>()?,
        )
    } else {
        return Err(v.type_name().to_string());
    })
}

/// Inverse of [`to_json_exact`].
pub fn from_json_exact(j: &serde_json::Value) -> Dynamic {
    use serde_json::Value as J;
    match j {
        J::Null => Dynamic::UNIT,
        J::Bool(b) => (*b).into(),
        J::Number(n) => match n.as_i64() {
            Some(i) => i.into(),
            None => n.as_f64().unwrap_or(f64::NAN).into(),
        },
        J::String(s) => s.as_str().into(),
        J::Array(a) => Dynamic::from_array(a.iter().map(from_json_exact).collect()),
        J::Object(o) => {
            if let (1, Some(J::String(x))) = (o.len(), o.get(F64_TAG)) {
                return x.parse::<f64>().unwrap_or(f64::NAN).into();
            }
            Dynamic::from_map(
                o.iter()
                    .map(|(k, v)| (k.as_str().into(), from_json_exact(v)))
                    .collect(),
            )
        }
    }
}

pub struct CoreModule;

impl ScriptModule for CoreModule {
    fn name(&self) -> &'static str {
        "core"
    }

    fn register(&self, engine: &mut Engine, session: &SessionRef) {
        engine
            .register_type_with_name::<TableHandle>("Table")
            .register_type_with_name::<TableSnapshot>("TableSnapshot")
            .register_type_with_name::<ScriptRng>("Rng");

        // ---- tables ------------------------------------------------------------------
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "table",
            ["name: string", "Table"],
            move |name: &str| -> RhaiResult<TableHandle> {
                let sess = s.upgrade().expect("session outlives the engine");
                sess.borrow_mut()
                    .table(name, USER_KIND)
                    .map_err(lib_err("table"))?;
                Ok(TableHandle {
                    name: name.to_string(),
                    session: s.clone(),
                })
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "table",
            ["name: string", "columns: array", "Table"],
            move |name: &str, columns: Array| -> RhaiResult<TableHandle> {
                let sess = s.upgrade().expect("session outlives the engine");
                let order: Vec<String> = columns
                    .iter()
                    .enumerate()
                    .map(|(i, c)| args::text(c, "table", &format!("columns[{i}]")))
                    .collect::<RhaiResult<_>>()?;
                sess.borrow_mut()
                    .declare_columns(name, USER_KIND, order)
                    .map_err(lib_err("table"))?;
                Ok(TableHandle {
                    name: name.to_string(),
                    session: s.clone(),
                })
            },
        );
        reg!(
            engine,
            "append",
            ["table: Table", "row: map", "()"],
            |t: &mut TableHandle, row: Map| -> RhaiResult<()> {
                let sess = upgrade(t)?;
                let mut sess = sess.borrow_mut();
                let order = sess.column_order(&t.name);
                let mut cells = Vec::with_capacity(row.len());
                match order {
                    Some(order) => {
                        for c in &order {
                            if let Some(v) = row.get(c.as_str()) {
                                cells.push((c.clone(), to_value(v, &t.name, c)?));
                            }
                        }
                        for (k, v) in &row {
                            if !order.iter().any(|c| c == k.as_str()) {
                                cells.push((k.to_string(), to_value(v, &t.name, k)?));
                            }
                        }
                    }
                    None => {
                        for (k, v) in &row {
                            cells.push((k.to_string(), to_value(v, &t.name, k)?));
                        }
                    }
                }
                sess.table(&t.name, USER_KIND)
                    .and_then(|tb| tb.push_row(cells))
                    .map_err(lib_err("append"))
            }
        );
        reg!(
            engine,
            "len",
            ["table: Table", "int"],
            |t: &mut TableHandle| -> RhaiResult<i64> {
                let sess = upgrade(t)?;
                let mut sess = sess.borrow_mut();
                Ok(sess.table_ref(&t.name).map_or(0, |b| b.len() as i64))
            }
        );
        engine.register_get("name", |t: &mut TableHandle| t.name.clone());
        reg!(
            engine,
            "columns",
            ["table: Table", "array"],
            |t: &mut TableHandle| -> RhaiResult<Array> {
                let sess = upgrade(t)?;
                let mut sess = sess.borrow_mut();
                Ok(sess
                    .table_ref(&t.name)
                    .map(|b| b.column_names().into_iter().map(Dynamic::from).collect())
                    .unwrap_or_default())
            }
        );
        reg!(
            engine,
            "frame",
            ["table: Table", "TableSnapshot"],
            |t: &mut TableHandle| -> RhaiResult<TableSnapshot> {
                let sess = upgrade(t)?;
                let mut sess = sess.borrow_mut();
                let df = match sess.table_ref(&t.name) {
                    Some(b) => b.frame().map_err(lib_err("frame"))?,
                    None => DataFrame::empty(),
                };
                Ok(TableSnapshot {
                    df: Rc::new(df),
                    source: t.name.clone(),
                })
            }
        );
        reg!(
            engine,
            "column",
            ["table: Table", "name: string", "array"],
            |t: &mut TableHandle, name: &str| -> RhaiResult<Array> {
                let sess = upgrade(t)?;
                let mut sess = sess.borrow_mut();
                let df = match sess.table_ref(&t.name) {
                    Some(b) => b.frame().map_err(lib_err("column"))?,
                    None => DataFrame::empty(),
                };
                column_array(&df, name, "column")
            },
        );
        reg!(
            engine,
            "save",
            ["table: Table", "int"],
            |t: &mut TableHandle| -> RhaiResult<i64> {
                let sess = upgrade(t)?;
                let rows = sess
                    .borrow_mut()
                    .save_table(&t.name)
                    .map_err(lib_err("save"))?;
                Ok(rows as i64)
            }
        );
        reg!(
            engine,
            "partition_by",
            ["table: Table", "column: string", "()"],
            |t: &mut TableHandle, column: &str| -> RhaiResult<()> {
                let sess = upgrade(t)?;
                store::validate_name("column", column).map_err(lib_err("partition_by"))?;
                let result = sess
                    .borrow_mut()
                    .set_partition(&t.name, USER_KIND, column)
                    .map_err(lib_err("partition_by"));
                result
            },
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "save_table",
            ["name: string", "int"],
            move |name: &str| -> RhaiResult<i64> {
                let sess = s.upgrade().expect("session outlives the engine");
                let rows = sess
                    .borrow_mut()
                    .save_table(name)
                    .map_err(lib_err("save_table"))?;
                Ok(rows as i64)
            }
        );
        let s = Rc::downgrade(session);
        reg!(engine, "tables", ["array"], move || -> Array {
            let sess = s.upgrade().expect("session outlives the engine");
            let names = sess.borrow_mut().table_names();
            names.into_iter().map(Dynamic::from).collect()
        });
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "load_table",
            ["name_or_path: string", "TableSnapshot"],
            move |what: &str| -> RhaiResult<TableSnapshot> {
                let sess = s.upgrade().expect("session outlives the engine");
                let sess = sess.borrow();
                // A table of this run by name, else a path (file or partitioned folder).
                let df = if let Some(p) = sess.run().table_path(what) {
                    store::parquet::read_table(&p).map_err(lib_err("load_table"))?
                } else {
                    let p = sess.resolve_path(what);
                    if !p.exists() {
                        return fail(format!(
                        "load_table(): `{what}` is neither a saved table of this run nor a file \
                         ({} does not exist)",
                        p.display()
                    ));
                    }
                    store::parquet::read_table(&p).map_err(lib_err("load_table"))?
                };
                Ok(TableSnapshot {
                    df: Rc::new(df),
                    source: what.to_string(),
                })
            }
        );

        // ---- frames ------------------------------------------------------------------
        reg!(
            engine,
            "len",
            ["snapshot: TableSnapshot", "int"],
            |f: &mut TableSnapshot| f.df.height() as i64
        );
        reg!(
            engine,
            "columns",
            ["snapshot: TableSnapshot", "array"],
            |f: &mut TableSnapshot| names_array(&f.df)
        );
        reg!(
            engine,
            "column",
            ["snapshot: TableSnapshot", "name: string", "array"],
            |f: &mut TableSnapshot, name: &str| { column_array(&f.df, name, "column") }
        );
        reg!(
            engine,
            "row",
            ["snapshot: TableSnapshot", "index: int", "map"],
            |f: &mut TableSnapshot, i: i64| frame_row(&f.df, i)
        );
        reg!(
            engine,
            "mean",
            ["snapshot: TableSnapshot", "column: string", "float"],
            |f: &mut TableSnapshot, name: &str| -> RhaiResult<f64> {
                let v = numeric(&f.df, name, "mean")?;
                if v.is_empty() {
                    return fail(format!("mean(): column `{name}` has no values"));
                }
                Ok(v.iter().sum::<f64>() / v.len() as f64)
            }
        );
        reg!(
            engine,
            "sum",
            ["snapshot: TableSnapshot", "column: string", "float"],
            |f: &mut TableSnapshot, name: &str| -> RhaiResult<f64> {
                Ok(numeric(&f.df, name, "sum")?.iter().sum())
            }
        );
        reg!(
            engine,
            "min",
            ["snapshot: TableSnapshot", "column: string", "float"],
            |f: &mut TableSnapshot, name: &str| -> RhaiResult<f64> {
                let v = numeric(&f.df, name, "min")?;
                v.into_iter()
                    .reduce(f64::min)
                    .ok_or_else(|| format!("min(): column `{name}` has no values").into())
            }
        );
        reg!(
            engine,
            "max",
            ["snapshot: TableSnapshot", "column: string", "float"],
            |f: &mut TableSnapshot, name: &str| -> RhaiResult<f64> {
                let v = numeric(&f.df, name, "max")?;
                v.into_iter()
                    .reduce(f64::max)
                    .ok_or_else(|| format!("max(): column `{name}` has no values").into())
            }
        );
        reg!(
            engine,
            "to_string",
            ["snapshot: TableSnapshot", "string"],
            |f: &mut TableSnapshot| format!("{}", f.df)
        );
        reg!(
            engine,
            "to_debug",
            ["snapshot: TableSnapshot", "string"],
            |f: &mut TableSnapshot| format!("{}", f.df)
        );

        // ---- units of work -----------------------------------------------------------
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "unit",
            ["key: string", "body: Fn", "?"],
            move |ctx: NativeCallContext, key: &str, body: FnPtr| -> RhaiResult<Dynamic> {
                let sess = s.upgrade().expect("session outlives the engine");
                if key.is_empty() {
                    return fail("unit(): argument `key` must not be empty");
                }
                let reused = sess.borrow_mut().reuse_unit(key).map_err(lib_err("unit"))?;
                if let Some(json) = reused {
                    sess.borrow_mut().progress_batch();
                    return Ok(from_json_exact(&json));
                }
                sess.borrow_mut().begin_unit(key).map_err(lib_err("unit"))?;
                let out: RhaiResult<Dynamic> = body.call_within_context(&ctx, ());
                let value = out.and_then(|v| {
                    to_json_exact(&v).map_err(|t| {
                        format!(
                            "unit(): the result of unit `{key}` must be a plain value \
                             (number, string, bool, array or map), not a {t}"
                        )
                        .into()
                    })
                });
                match value {
                    Ok(json) => {
                        let mut s = sess.borrow_mut();
                        s.commit_unit(json.clone()).map_err(lib_err("unit"))?;
                        s.progress_batch();
                        Ok(from_json_exact(&json))
                    }
                    Err(e) => {
                        sess.borrow_mut().rollback_unit().map_err(lib_err("unit"))?;
                        Err(e)
                    }
                }
            },
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "units_expected",
            ["n: int", "()"],
            move |n: i64| -> RhaiResult<()> {
                let sess = s.upgrade().expect("session outlives the engine");
                if n < 0 {
                    return fail(format!(
                        "units_expected(): argument `n` = {n} is out of range: allowed 0 or more"
                    ));
                }
                sess.borrow_mut().set_expected_units(n as u64);
                Ok(())
            }
        );

        // ---- parameters, seed, random streams ----------------------------------------
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "param",
            ["name: string", "default: ?", "?"],
            move |name: &str, default: Dynamic| -> RhaiResult<Dynamic> {
                let sess = s.upgrade().expect("session outlives the engine");
                let sess = sess.borrow();
                let Some(v) = sess.params.get(name) else {
                    return Ok(default);
                };
                // The default's type is the expected type; ints are accepted for floats.
                if default.is_float() {
                    return args::num(v, "param", name).map(Dynamic::from);
                }
                if !default.is_unit() && v.type_id() != default.type_id() {
                    return fail(format!(
                        "param(): parameter `{name}` = {v} is a {}, expected a {} like its \
                         default `{default}`",
                        v.type_name(),
                        default.type_name()
                    ));
                }
                Ok(v.clone())
            },
        );
        let s = Rc::downgrade(session);
        reg!(engine, "seed", ["int"], move || -> i64 {
            let sess = s.upgrade().expect("session outlives the engine");
            let seed = sess.borrow().seed;
            seed as i64
        });
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "rng",
            ["stream: string", "Rng"],
            move |stream: &str| -> ScriptRng {
                let sess = s.upgrade().expect("session outlives the engine");
                let seed = sess.borrow().seed;
                ScriptRng::stream(seed, stream)
            }
        );
        reg!(
            engine,
            "uniform",
            ["rng: Rng", "lo: number", "hi: number", "float"],
            |r: &mut ScriptRng, lo: Dynamic, hi: Dynamic| -> RhaiResult<f64> {
                let lo = args::num(&lo, "uniform", "lo")?;
                let hi = args::num(&hi, "uniform", "hi")?;
                if !(lo < hi) {
                    return fail(format!(
                        "uniform(): needs lo < hi, got lo = {lo}, hi = {hi}"
                    ));
                }
                Ok(lo + (hi - lo) * r.0.random::<f64>())
            },
        );
        reg!(
            engine,
            "normal",
            ["rng: Rng", "mean: number", "sd: number", "float"],
            |r: &mut ScriptRng, mean: Dynamic, sd: Dynamic| -> RhaiResult<f64> {
                let mean = args::num(&mean, "normal", "mean")?;
                let sd = args::num(&sd, "normal", "sd")?;
                let sd = args::check_range(sd, "normal", "sd", 0.0, f64::MAX, "")?;
                // Box–Muller on two uniform draws in (0, 1].
                let u1 = 1.0 - r.0.random::<f64>();
                let u2 = r.0.random::<f64>();
                Ok(mean + sd * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos())
            },
        );
        reg!(
            engine,
            "int",
            ["rng: Rng", "lo: int", "hi: int", "int"],
            |r: &mut ScriptRng, lo: i64, hi: i64| -> RhaiResult<i64> {
                if lo > hi {
                    return fail(format!("int(): needs lo <= hi, got lo = {lo}, hi = {hi}"));
                }
                Ok(r.0.random_range(lo..=hi))
            }
        );

        let s = Rc::downgrade(session);
        reg!(
            engine,
            "file_exists",
            ["path: string", "bool"],
            move |path: &str| -> bool {
                let sess = s.upgrade().expect("session outlives the engine");
                let p = sess.borrow().resolve_path(path);
                p.exists()
            }
        );

        // ---- run information ---------------------------------------------------------
        let s = Rc::downgrade(session);
        reg!(engine, "run_dir", ["string"], move || -> ImmutableString {
            let sess = s.upgrade().expect("session outlives the engine");
            let d = sess.borrow().run().dir().display().to_string();
            d.into()
        });
        let s = Rc::downgrade(session);
        reg!(engine, "run_id", ["string"], move || -> ImmutableString {
            let sess = s.upgrade().expect("session outlives the engine");
            let id = sess.borrow().run().id().to_string();
            id.into()
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_results_round_trip_exactly() {
        let mut m = Map::new();
        m.insert("v".into(), Dynamic::from(0.1_f64 + 0.2));
        m.insert("n".into(), Dynamic::from(3_i64));
        let arr: Array = vec![
            Dynamic::from(1.0 / 3.0),
            Dynamic::from("s"),
            Dynamic::UNIT,
            m.into(),
        ];
        let d = Dynamic::from_array(arr);
        let text = serde_json::to_string(&to_json_exact(&d).unwrap()).unwrap();
        let back = from_json_exact(&serde_json::from_str(&text).unwrap());
        assert_eq!(back.to_string(), d.to_string());
        let a = back.into_array().unwrap();
        assert_eq!(
            a[0].as_float().unwrap().to_bits(),
            (1.0_f64 / 3.0).to_bits()
        );
        let m = a[3].clone().cast::<Map>();
        assert_eq!(
            m["v"].as_float().unwrap().to_bits(),
            (0.1_f64 + 0.2).to_bits()
        );
        assert_eq!(m["n"].as_int().unwrap(), 3);
    }
}
