//! Helpers shared by the integration tests: run-folder tables and their columns, and the re-run
//! of a served plan from the command line (`serve_api`, `serve_browser`).
#![allow(dead_code)]

pub mod emulated;

use polars::prelude::DataFrame;
use std::path::{Path, PathBuf};

/// A table of a run folder (single file or partitioned folder).
pub fn table(dir: &Path, name: &str) -> DataFrame {
    let file = dir.join(format!("{name}.parquet"));
    let path = if file.is_file() { file } else { dir.join(name) };
    nanompc::store::parquet::read_table(&path).unwrap_or_else(|e| panic!("{name}: {e}"))
}

pub fn strings(df: &DataFrame, col: &str) -> Vec<String> {
    let c = df.column(col).unwrap();
    (0..df.height())
        .map(|i| c.get(i).unwrap().to_string().trim_matches('"').to_string())
        .collect()
}

/// A numeric column as f64 (integers cast; nulls as NaN).
pub fn floats(df: &DataFrame, col: &str) -> Vec<f64> {
    df.column(col)
        .unwrap()
        .cast(&polars::prelude::DataType::Float64)
        .unwrap()
        .f64()
        .unwrap()
        .iter()
        .map(|v| v.unwrap_or(f64::NAN))
        .collect()
}

pub fn bools(df: &DataFrame, col: &str) -> Vec<bool> {
    df.column(col)
        .unwrap()
        .bool()
        .unwrap()
        .iter()
        .map(|b| b.unwrap())
        .collect()
}

/// Every value of every column except wall-clock timings, as text (NaN-safe comparison).
fn signature(df: &DataFrame) -> Vec<(String, Vec<String>)> {
    const TIMING: &[&str] = &["solve_us", "step_us", "mean_solve_us", "max_solve_us"];
    let mut cols: Vec<_> = df
        .columns()
        .iter()
        .filter(|c| !TIMING.contains(&c.name().as_str()))
        .map(|c| {
            let v = (0..df.height())
                .map(|i| format!("{:?}", c.get(i).unwrap()))
                .collect();
            (c.name().to_string(), v)
        })
        .collect();
    cols.sort();
    cols
}

/// Runs `<run>/plan.rhai` with `nanompc run` into a fresh folder and asserts that the trial
/// tables equal the served run's (timings aside). Returns the re-run's folder.
pub fn assert_plan_reruns_to_same_tables(run: &Path, out: &Path) -> PathBuf {
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_nanompc"))
        .args(["run", "-q", "--out"])
        .arg(out)
        .arg(run.join("plan.rhai"))
        .status()
        .unwrap();
    assert!(status.success(), "nanompc run plan.rhai failed");
    let rerun = std::fs::read_dir(out)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    for name in ["paths", "obstacles", "trials", "steps", "trace"] {
        let (x, y) = (table(run, name), table(&rerun, name));
        assert!(x.height() > 0, "{name} is empty");
        assert_eq!(signature(&x), signature(&y), "table {name} differs");
    }
    rerun
}
