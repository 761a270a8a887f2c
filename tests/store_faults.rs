//! The run store under faults, end to end through the real `nanompc` binary: crashed, failed and
//! concurrently resumed runs, damaged and edited files, locks left by dead processes. Every test
//! compares the tables read back from Parquet with an uninterrupted run's.

mod common;

use common::{bin, stderr, table_without_timings};
use nanompc::store::parquet;
use polars::prelude::*;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Output, Stdio};
use std::time::{Duration, Instant};

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn run(script: &Path, out: &Path, extra: &[&str]) -> Output {
    bin()
        .arg("run")
        .arg(script)
        .arg("--quiet")
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn resume(script: &Path, run_dir: &Path) -> Output {
    bin()
        .arg("run")
        .arg(script)
        .arg("--quiet")
        .arg("--resume")
        .arg(run_dir)
        .output()
        .unwrap()
}

fn only_run(root: &Path) -> PathBuf {
    let runs: Vec<PathBuf> = fs::read_dir(root)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(runs.len(), 1, "{runs:?}");
    runs.into_iter().next().unwrap()
}

fn manifest(run: &Path) -> serde_json::Value {
    serde_json::from_str(&fs::read_to_string(run.join("manifest.json")).unwrap()).unwrap()
}

/// Trials on a short line, then a failure while `fail.flag` exists next to the script.
const TRIALS_SCRIPT: &str = r#"
let p = path(#{ kind: "line", start_um: [0, 0], end_um: [12, 0] });
let rs = trials(param("n", 4), #{ experiment: "short", path: p });
if file_exists("fail.flag") { throw "failing after the trials"; }
"#;

fn trial_column(df: &DataFrame) -> Vec<i64> {
    df.column("trial")
        .unwrap()
        .cast(&DataType::Int64)
        .unwrap()
        .i64()
        .unwrap()
        .into_no_null_iter()
        .collect()
}

struct Trials {
    _dir: tempfile::TempDir,
    script: PathBuf,
    flag: PathBuf,
    reference: PathBuf,
    root: PathBuf,
}

/// An uninterrupted reference run, and a failed run (its trials committed) to resume.
fn failed_trials_run() -> Trials {
    let dir = tempfile::tempdir().unwrap();
    let script = dir.path().join("trials.rhai");
    fs::write(&script, TRIALS_SCRIPT).unwrap();
    let o = run(&script, &dir.path().join("ref"), &["--seed", "3"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let reference = only_run(&dir.path().join("ref"));
    let flag = dir.path().join("fail.flag");
    fs::write(&flag, "").unwrap();
    let root = dir.path().join("runs");
    let o = run(&script, &root, &["--seed", "3"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("failing after the trials"),
        "{}",
        stderr(&o)
    );
    fs::remove_file(&flag).unwrap();
    Trials {
        _dir: dir,
        script,
        flag,
        reference,
        root,
    }
}

fn assert_same_tables(a: &Path, b: &Path) {
    for name in ["steps", "trace", "trials", "paths"] {
        assert_eq!(
            table_without_timings(a, name),
            table_without_timings(b, name),
            "table {name}"
        );
    }
}

/// The unit folder of a key.
fn unit_dir(run: &Path, key: &str) -> PathBuf {
    fs::read_dir(run.join("units"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|d| {
            fs::read_to_string(d.join("unit.json"))
                .map(|t| t.contains(&format!("\"key\": \"{key}\"")))
                .unwrap_or(false)
        })
        .unwrap_or_else(|| panic!("no unit {key}"))
}

#[test]
fn a_resume_that_reuses_every_trial_keeps_the_partitioned_layout() {
    let t = failed_trials_run();
    let run_dir = only_run(&t.root);
    assert!(run_dir
        .join("steps/experiment=short/part-0.parquet")
        .is_file());
    let o = resume(&t.script, &run_dir);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let m = manifest(&run_dir);
    assert_eq!(m["status"], "completed");
    assert_eq!(m["resumes"][0]["reused_units"], 4);
    for name in ["steps", "trace"] {
        assert_eq!(m["tables"][name]["partition_by"], "experiment", "{name}");
        assert_eq!(
            m["tables"][name]["files"],
            serde_json::json!([format!("{name}/experiment=short/part-0.parquet")])
        );
        assert!(
            !run_dir.join(format!("{name}.parquet")).exists(),
            "{name}: a single-file copy beside the partitions"
        );
    }
    // The docs' reading recipe (a glob over the partition folder) reads exactly the table.
    let steps = LazyFrame::scan_parquet(
        PlRefPath::new(format!("{}/steps/**/*.parquet", run_dir.display()).as_str()),
        ScanArgsParquet {
            hive_options: HiveOptions::new_enabled(),
            glob: true,
            ..Default::default()
        },
    )
    .unwrap()
    .collect()
    .unwrap();
    assert_eq!(
        steps.height(),
        table_without_timings(&t.reference, "steps").height()
    );
    assert_same_tables(&run_dir, &t.reference);
}

#[test]
fn a_missing_or_edited_unit_in_the_middle_keeps_rows_in_unit_order() {
    let t = failed_trials_run();
    let run_dir = only_run(&t.root);
    // Trial 1 is gone (as if killed while it ran), trial 2's result was edited.
    fs::remove_dir_all(unit_dir(&run_dir, "trial/short/1")).unwrap();
    let rec = unit_dir(&run_dir, "trial/short/2").join("unit.json");
    let text = fs::read_to_string(&rec).unwrap();
    let edited = text.replacen("\"outcome\": \"", "\"outcome\": \"x", 1);
    assert_ne!(text, edited);
    fs::write(&rec, edited).unwrap();
    let o = resume(&t.script, &run_dir);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let log = fs::read_to_string(run_dir.join("run.log")).unwrap();
    assert!(
        log.contains("unit of work `trial/short/2` runs again") && log.contains("checksum"),
        "{log}"
    );
    assert_eq!(manifest(&run_dir)["resumes"][0]["reused_units"], 3);
    assert_eq!(
        trial_column(&table_without_timings(&run_dir, "trials")),
        vec![0, 1, 2, 3]
    );
    assert_same_tables(&run_dir, &t.reference);
}

#[test]
fn a_replaced_unit_file_is_detected_and_the_unit_runs_again() {
    let t = failed_trials_run();
    let run_dir = only_run(&t.root);
    // Trial 3's steps replaced by trial 0's: a valid Parquet file with the wrong rows.
    fs::copy(
        unit_dir(&run_dir, "trial/short/0").join("steps.parquet"),
        unit_dir(&run_dir, "trial/short/3").join("steps.parquet"),
    )
    .unwrap();
    let o = resume(&t.script, &run_dir);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let log = fs::read_to_string(run_dir.join("run.log")).unwrap();
    assert!(
        log.contains("unit of work `trial/short/3` runs again"),
        "{log}"
    );
    assert_same_tables(&run_dir, &t.reference);
    assert!(!t.flag.exists());
}

/// Many quick units of work; `spin` slows each down so that a run can be killed midway.
const UNITS_SCRIPT: &str = r#"
let n = param("units", 40);
let t = table("samples", ["unit", "j", "value_um"]);
for i in 0..n {
    unit(`sample/${i}`, || {
        let r = rng(`sample/${i}`);
        for j in 0..5 { t.append(#{unit: i, j: j, value_um: r.normal(0.0, 1.0)}); }
        let spin = 0;
        for w in 0..param("spin", 0) { spin += 1; }
        i
    });
}
"#;

fn committed(run_root: &Path) -> Option<(PathBuf, usize)> {
    let run = fs::read_dir(run_root).ok()?.next()?.ok()?.path();
    let n = fs::read_dir(run.join("units"))
        .map(|r| {
            r.filter(|u| u.as_ref().unwrap().path().join("unit.json").is_file())
                .count()
        })
        .unwrap_or(0);
    Some((run, n))
}

/// Starts the units script and kills it with SIGKILL after `n` committed units.
fn crashed_units_run(dir: &Path, script: &Path, n: usize) -> PathBuf {
    let root = dir.join("runs");
    let mut child = bin()
        .arg("run")
        .arg(script)
        .args(["--quiet", "--seed", "5", "--set", "spin=20000", "--out"])
        .arg(&root)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    let run = loop {
        assert!(Instant::now() < deadline, "the run never reached {n} units");
        assert!(child.try_wait().unwrap().is_none(), "the run ended early");
        if let Some((run, k)) = committed(&root) {
            if k >= n {
                break run;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    child.kill().unwrap();
    child.wait().unwrap();
    run
}

fn samples(run: &Path) -> DataFrame {
    parquet::read_file(&run.join("samples.parquet")).unwrap()
}

#[test]
fn concurrent_resumes_let_exactly_one_run_and_never_overwrite_a_completed_run() {
    let d = tempfile::tempdir().unwrap();
    let script = d.path().join("units.rhai");
    fs::write(&script, UNITS_SCRIPT).unwrap();
    let o = run(
        &script,
        &d.path().join("ref"),
        &["--seed", "5", "--set", "spin=20000"],
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let reference = only_run(&d.path().join("ref"));
    let run_dir = crashed_units_run(d.path(), &script, 4);
    // `show` counts the units committed on disk of the crashed run.
    let o = bin().arg("show").arg(&run_dir).output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stdout(&o).contains("status     crashed"), "{}", stdout(&o));
    let line = stdout(&o)
        .lines()
        .find(|l| l.starts_with("units"))
        .unwrap()
        .to_string();
    let n: usize = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    assert!(n >= 4, "{line}");

    for round in 0..3 {
        let spawn = || {
            bin()
                .arg("run")
                .arg(&script)
                .arg("--quiet")
                .arg("--resume")
                .arg(&run_dir)
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        };
        let (a, b) = (spawn(), spawn());
        let outs = [a.wait_with_output().unwrap(), b.wait_with_output().unwrap()];
        let codes: Vec<Option<i32>> = outs.iter().map(|o| o.status.code()).collect();
        if round == 0 {
            assert!(codes.contains(&Some(0)), "{codes:?}");
        }
        for o in &outs {
            if o.status.code() != Some(0) {
                assert_eq!(o.status.code(), Some(2), "{}", stderr(o));
                let e = stderr(o);
                assert!(
                    e.contains("is still running") || e.contains("already completed"),
                    "{e}"
                );
            }
        }
        assert_eq!(
            codes.iter().filter(|c| **c == Some(0)).count(),
            usize::from(round == 0),
            "{codes:?}"
        );
        let m = manifest(&run_dir);
        assert_eq!(m["status"], "completed");
        assert_eq!(samples(&run_dir), samples(&reference));
        assert_eq!(samples(&run_dir).height(), 200);
    }
}

#[test]
fn a_lock_naming_a_live_pid_does_not_keep_a_dead_run_running() {
    let d = tempfile::tempdir().unwrap();
    let script = d.path().join("units.rhai");
    fs::write(&script, UNITS_SCRIPT).unwrap();
    let run_dir = crashed_units_run(d.path(), &script, 2);
    // pid 1 always exists (init; in a container, nanompc itself).
    fs::write(run_dir.join(".lock"), "1").unwrap();
    let o = bin()
        .arg("runs")
        .arg(d.path().join("runs"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stdout(&o).contains("crashed"), "{}", stdout(&o));
    let o = resume(&script, &run_dir);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(manifest(&run_dir)["status"], "completed");
    assert_eq!(samples(&run_dir).height(), 200);
}

#[test]
fn runs_lists_unreadable_runs_and_a_missing_folder_is_a_usage_error() {
    let d = tempfile::tempdir().unwrap();
    let script = d.path().join("units.rhai");
    fs::write(&script, UNITS_SCRIPT).unwrap();
    let root = d.path().join("runs");
    let o = run(&script, &root, &["--set", "units=2"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let good = only_run(&root);
    let broken = root.join("20261213T000000Z-broken-abcdef");
    fs::create_dir(&broken).unwrap();
    fs::write(broken.join("manifest.json"), "{\"run_id\": ").unwrap();
    let o = bin().arg("runs").arg(&root).output().unwrap();
    let out = stdout(&o);
    assert!(
        out.contains(good.file_name().unwrap().to_str().unwrap()),
        "{out}"
    );
    let line = out
        .lines()
        .find(|l| l.starts_with("20261213T000000Z-broken-abcdef"))
        .unwrap_or_else(|| panic!("the broken run is not listed: {out}"));
    assert!(
        line.contains("unreadable") && line.contains("manifest.json"),
        "{line}"
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("unreadable"), "{}", stderr(&o));

    let o = bin()
        .arg("runs")
        .arg(d.path().join("no-such-folder"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stdout(&o));
    assert!(stderr(&o).contains("no-such-folder"), "{}", stderr(&o));
}

#[test]
fn a_damaged_table_is_named_by_show_runs_and_report_with_a_failing_exit() {
    let t = failed_trials_run();
    let run_dir = only_run(&t.root);
    let o = resume(&t.script, &run_dir);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let part = "steps/experiment=short/part-0.parquet";
    let bytes = fs::read(run_dir.join(part)).unwrap();
    fs::write(run_dir.join(part), &bytes[..bytes.len() / 3]).unwrap();

    let o = bin().arg("show").arg(&run_dir).output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    assert!(stderr(&o).contains(part), "{}", stderr(&o));
    assert!(
        !stdout(&o).contains("steps (steps) — 0 rows"),
        "{}",
        stdout(&o)
    );

    let o = bin().arg("runs").arg(&t.root).output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    assert!(stdout(&o).contains("steps(damaged)"), "{}", stdout(&o));
    assert!(stderr(&o).contains(part), "{}", stderr(&o));

    let o = bin().arg("report").arg(&run_dir).output().unwrap();
    assert_ne!(o.status.code(), Some(0), "{}", stdout(&o));
    assert!(stderr(&o).contains(part), "{}", stderr(&o));
}
