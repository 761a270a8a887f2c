//! Helpers shared by the integration tests: the `nanompc` binary and runs through it, run-folder
//! tables and their columns, the re-run of a served plan from the command line (`serve_api`,
//! `serve_browser`), and the emulator's truth log.
#![allow(dead_code)]

pub mod emulated;

use polars::prelude::DataFrame;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// An external tool a test needs (an OpenCV codec, Chromium + chromedriver, a Slurm cluster) is
/// missing: under `NANOMPC_REQUIRE_EXTERNAL=1` (`.ci/run`) that is a failure; otherwise the test
/// is skipped with `skipped: WHY` written straight to the process's standard error, which the
/// test harness does not capture (a `println!` of a passing test is never shown).
pub fn skip_missing(why: &str) {
    if std::env::var("NANOMPC_REQUIRE_EXTERNAL").as_deref() == Ok("1") {
        panic!("NANOMPC_REQUIRE_EXTERNAL=1 but {why}");
    }
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "skipped: {why}");
}

/// The text of the shipped sim platform (`characterization/platforms/sim.toml`) with its
/// `parameters` file named by absolute path, so that an edited copy works from any folder.
pub fn sim_platform_text() -> String {
    let dir = root().join("characterization/platforms");
    std::fs::read_to_string(dir.join("sim.toml"))
        .unwrap()
        .replace(
            "parameters = \"isir-robotex-sim.toml\"",
            &format!(
                "parameters = {:?}",
                dir.join("isir-robotex-sim.toml").display().to_string()
            ),
        )
}

/// The repository root.
pub fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The `nanompc` binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_nanompc"))
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Runs `nanompc run SCRIPT --out OUT --quiet ARGS…` (on `threads` rayon threads if given);
/// returns the process output and the one run folder under OUT.
pub fn run_in(
    script: &Path,
    out: &Path,
    args: &[&str],
    threads: Option<usize>,
) -> (Output, PathBuf) {
    let mut cmd = bin();
    if let Some(n) = threads {
        cmd.env("RAYON_NUM_THREADS", n.to_string());
    }
    let o = cmd
        .arg("run")
        .arg(script)
        .arg("--out")
        .arg(out)
        .arg("--quiet")
        .args(args)
        .output()
        .unwrap();
    let mut runs: Vec<PathBuf> = std::fs::read_dir(out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(runs.len(), 1, "one run folder under {}", out.display());
    (o, runs.pop().unwrap())
}

/// [`run_in`], asserting exit code 0; returns the run folder.
pub fn run_ok(script: &Path, out: &Path, args: &[&str], threads: Option<usize>) -> PathBuf {
    let (o, run) = run_in(script, out, args, threads);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    run
}

/// Columns that measure the machine (solver wall times), the only ones that differ between runs
/// of the same units.
pub const TIMING_COLUMNS: &[&str] = &["solve_us", "step_us", "mean_solve_us", "max_solve_us"];

/// [`table`] without the [`TIMING_COLUMNS`].
pub fn table_without_timings(dir: &Path, name: &str) -> DataFrame {
    let df = table(dir, name);
    let keep: Vec<String> = df
        .get_column_names()
        .iter()
        .map(|c| c.to_string())
        .filter(|c| !TIMING_COLUMNS.contains(&c.as_str()))
        .collect();
    df.select(keep).unwrap()
}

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
    let mut cols: Vec<_> = df
        .columns()
        .iter()
        .filter(|c| !TIMING_COLUMNS.contains(&c.name().as_str()))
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
    let status = bin()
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
    // The SEM sensor's localizations (no such table with the ideal sensor: then in neither).
    let name = "trial_localization";
    let has = |d: &Path| d.join(name).exists() || d.join(format!("{name}.parquet")).exists();
    assert_eq!(has(run), has(&rerun), "table {name} in one run only");
    if has(run) {
        let (x, y) = (table(run, name), table(&rerun, name));
        assert_eq!(signature(&x), signature(&y), "table {name} differs");
    }
    rerun
}

/// The emulator's truth log (`nanompc emulate smaract --truth-log`, header
/// `t_s,x_um,y_um,z_um,event`) as (t_s, [x_um, y_um]) in file order; a last line without `\n`
/// (an emulator killed while writing) is dropped.
pub fn truth_log(path: &Path) -> Vec<(f64, [f64; 2])> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let complete = &text[..text.rfind('\n').map_or(0, |i| i + 1)];
    let mut lines = complete.lines();
    assert_eq!(
        lines.next(),
        Some(nanompc::instrument::emulator::TRUTH_LOG_HEADER)
    );
    lines
        .map(|l| {
            let c: Vec<f64> = l.split(',').take(3).map(|v| v.parse().unwrap()).collect();
            (c[0], [c[1], c[2]])
        })
        .collect()
}

/// Position at `t_s` on the polyline through time-ordered samples (clamped at the ends).
pub fn position_at(samples: &[(f64, [f64; 2])], t_s: f64) -> [f64; 2] {
    let i = samples.partition_point(|s| s.0 <= t_s);
    if i == 0 {
        return samples[0].1;
    }
    if i == samples.len() {
        return samples[i - 1].1;
    }
    let ((t0, a), (t1, b)) = (samples[i - 1], samples[i]);
    let w = if t1 > t0 { (t_s - t0) / (t1 - t0) } else { 0.0 };
    [a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1])]
}

/// The configuration of every property test in `tests/`: `cases` cases drawn from a fixed seed
/// (the draws, and so the result, are the same on every run and machine), no persistence file
/// (regressions are kept as explicit tests).
pub fn proptest_config(cases: u32) -> proptest::test_runner::Config {
    proptest::test_runner::Config {
        cases,
        rng_seed: proptest::test_runner::RngSeed::Fixed(PROPTEST_SEED),
        failure_persistence: None,
        ..proptest::test_runner::Config::default()
    }
}

/// Seed of the property tests' draws.
pub const PROPTEST_SEED: u64 = 0x6e_616e_6f6d_7063;
