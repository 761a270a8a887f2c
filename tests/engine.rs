//! End-to-end tests of the engine, the run store and the CLI: scripts run through the real
//! `nanompc` binary (or the library engine), and their tables are read back from Parquet.

mod common;

use common::{bin, stderr, table};
use nanompc::store::{self, parquet, RunStatus};
use polars::prelude::*;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    if let Some(parent) = p.parent() {
        fs::create_dir_all(parent).unwrap();
    }
    fs::write(&p, text).unwrap();
    p
}

fn run_script(dir: &Path, script: &Path, extra: &[&str]) -> Output {
    bin()
        .arg("run")
        .arg(script)
        .arg("--out")
        .arg(dir.join("runs"))
        .arg("--quiet")
        .args(extra)
        .output()
        .unwrap()
}

fn only_run(dir: &Path) -> PathBuf {
    let runs: Vec<PathBuf> = fs::read_dir(dir.join("runs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(runs.len(), 1, "expected one run folder, found {runs:?}");
    runs.into_iter().next().unwrap()
}

fn manifest(run: &Path) -> serde_json::Value {
    serde_json::from_str(&fs::read_to_string(run.join("manifest.json")).unwrap()).unwrap()
}

/// Every Parquet file under `dir` (not temporaries) opens and reads.
fn all_parquet_files_open(dir: &Path) -> usize {
    let mut n = 0;
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            if p.is_dir() {
                stack.push(p);
            } else if name.ends_with(".parquet") {
                parquet::read_file(&p)
                    .unwrap_or_else(|e| panic!("{} unreadable: {e}", p.display()));
                n += 1;
            }
        }
    }
    n
}

#[test]
fn syntax_error_reports_position_in_check_and_run() {
    let d = tempfile::tempdir().unwrap();
    let s = write(
        d.path(),
        "bad.rhai",
        "let a = 1;\nlet b = (a + ;\nlet c = 2;\nlet = 5;\n",
    );
    let o = bin().arg("check").arg(&s).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(e.contains("bad.rhai:2:"), "{e}");
    assert!(e.contains("2 | let b = (a + ;"), "source line quoted: {e}");
    assert!(e.contains("bad.rhai:4:"), "second error also reported: {e}");
    assert!(e.contains("2 syntax error(s)"), "{e}");

    let o = run_script(d.path(), &s, &[]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(e.contains("bad.rhai:2:"), "{e}");
    let m = manifest(&only_run(d.path()));
    assert_eq!(m["status"], "failed");
    assert_eq!(m["error"]["line"], 2);

    let ok = write(d.path(), "ok.rhai", "let x = 1;\n");
    let o = bin().arg("check").arg(&ok).output().unwrap();
    assert_eq!(o.status.code(), Some(0));
}

#[test]
fn native_argument_errors_say_what_was_expected() {
    let d = tempfile::tempdir().unwrap();
    let s = write(
        d.path(),
        "range.rhai",
        "let r = rng(\"a\");\nlet x = r.normal(0.0, -1.0);\n",
    );
    let o = run_script(d.path(), &s, &[]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("normal(): argument `sd` = -1 is out of range: allowed 0 to"),
        "{e}"
    );
    assert!(e.contains("range.rhai:2:"), "{e}");

    let d = tempfile::tempdir().unwrap();
    let s = write(d.path(), "types.rhai", "let t = table(3);\n");
    let o = run_script(d.path(), &s, &[]);
    let e = stderr(&o);
    assert!(e.contains("no `table` takes these argument types"), "{e}");
    assert!(e.contains("expected: table(name: string) -> Table"), "{e}");
    assert!(e.contains("types.rhai:1:9"), "{e}");

    let d = tempfile::tempdir().unwrap();
    let s = write(
        d.path(),
        "row.rhai",
        "let t = table(\"m\");\nt.append(#{x_um: 1.0});\nt.append(#{x_um: \"far\"});\n",
    );
    let e = stderr(&run_script(d.path(), &s, &[]));
    assert!(
        e.contains("table `m`, row 1: column `x_um` holds float values, got a string"),
        "{e}"
    );
    assert!(e.contains("row.rhai:3:"), "{e}");
}

#[test]
fn errors_in_imported_modules_name_the_module_file() {
    let d = tempfile::tempdir().unwrap();
    write(
        d.path(),
        "lib/helpers.rhai",
        "fn twice(x) { x * 2 }\nfn broken() { let t = table(\"m\"); t.append(#{}); }\n",
    );
    let s = write(
        d.path(),
        "main.rhai",
        "import \"lib/helpers\" as h;\nlet y = h::twice(21);\nprint(y);\nh::broken();\n",
    );
    let o = run_script(d.path(), &s, &[]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(e.contains("lib/helpers.rhai:2:"), "{e}");
    assert!(e.contains("a row needs at least one column"), "{e}");
    let m = manifest(&only_run(d.path()));
    let modules = m["modules"].as_array().unwrap();
    assert_eq!(modules.len(), 1);
    assert!(modules[0]["path"]
        .as_str()
        .unwrap()
        .ends_with("lib/helpers.rhai"));
    assert!(modules[0]["text"].as_str().unwrap().contains("fn twice"));

    // A syntax error inside a module names the module file too, in `check` and `run`.
    let d = tempfile::tempdir().unwrap();
    write(d.path(), "lib/bad.rhai", "fn f( { 1 }\n");
    let s = write(d.path(), "main.rhai", "import \"lib/bad\" as b;\n");
    let e = stderr(&bin().arg("check").arg(&s).output().unwrap());
    assert!(e.contains("lib/bad.rhai:1:"), "{e}");
    let e = stderr(&run_script(d.path(), &s, &[]));
    assert!(e.contains("lib/bad.rhai:1:"), "{e}");
}

#[test]
fn runaway_loop_is_stopped_and_saved_tables_are_kept() {
    let d = tempfile::tempdir().unwrap();
    let s = write(
        d.path(),
        "loop.rhai",
        "let t = table(\"before\");\nt.append(#{i: 1});\nt.save();\nloop { }\n",
    );
    let o = run_script(d.path(), &s, &["--max-ops", "100000"]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(e.contains("operation limit"), "{e}");
    assert!(e.contains("loop.rhai:4:"), "{e}");
    let run = only_run(d.path());
    let df = parquet::read_file(&run.join("before.parquet")).unwrap();
    assert_eq!(df.height(), 1);
    assert_eq!(manifest(&run)["status"], "failed");
}

#[test]
fn set_values_are_typed() {
    let d = tempfile::tempdir().unwrap();
    let s = write(
        d.path(),
        "params.rhai",
        r#"
let t = table("p", ["kind_n", "kind_f", "kind_b", "kind_s", "quoted", "via_param"]);
t.append(#{
    kind_n: type_of(params.n), kind_f: type_of(params.f), kind_b: type_of(params.b),
    kind_s: type_of(params.s), quoted: type_of(params.q),
    via_param: param("f", 1.0) + param("missing", 0.5),
});
"#,
    );
    let o = run_script(
        d.path(),
        &s,
        &[
            "--set", "n=3", "--set", "f=2.5", "--set", "b=true", "--set", "s=hello", "--set",
            "q=\"42\"",
        ],
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let run = only_run(d.path());
    let df = parquet::read_file(&run.join("p.parquet")).unwrap();
    let get = |c: &str| df.column(c).unwrap().get(0).unwrap().to_string();
    assert_eq!(get("kind_n"), "\"i64\"");
    assert_eq!(get("kind_f"), "\"f64\"");
    assert_eq!(get("kind_b"), "\"bool\"");
    assert_eq!(get("kind_s"), "\"string\"");
    assert_eq!(get("quoted"), "\"string\"");
    assert_eq!(get("via_param"), "3.0");
    let m = manifest(&run);
    assert_eq!(m["params"]["n"], 3);
    assert_eq!(m["params"]["f"], 2.5);
    assert_eq!(m["params"]["b"], true);
    assert_eq!(m["params"]["q"], "42");

    // A param of the wrong type for its default is an error naming it.
    let d = tempfile::tempdir().unwrap();
    let s = write(d.path(), "p.rhai", "let n = param(\"trials\", 10);\n");
    let e = stderr(&run_script(d.path(), &s, &["--set", "trials=many"]));
    assert!(e.contains("parameter `trials` = many is a string"), "{e}");
    let o = run_script(d.path(), &s, &["--set", "=3"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn manifest_records_provenance_and_tables() {
    let d = tempfile::tempdir().unwrap();
    let s = write(
        d.path(),
        "prov.rhai",
        "let t = table(\"trajectory\", [\"t_s\", \"x_um\"]);\nfor i in 0..3 { t.append(#{t_s: i * 0.1, x_um: i * 2.0}); }\n",
    );
    let o = run_script(d.path(), &s, &["--seed", "42"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let run = only_run(d.path());
    let name = run.file_name().unwrap().to_string_lossy().into_owned();
    assert!(name.contains("-prov-"), "{name}");
    assert!(name.starts_with("20"), "starts with the UTC time: {name}");
    let m = manifest(&run);
    assert_eq!(m["run_id"], name.as_str());
    assert_eq!(m["seed"], 42);
    assert_eq!(m["status"], "completed");
    assert_eq!(m["script"]["sha256"].as_str().unwrap().len(), 64);
    assert!(m["script"]["text"].as_str().unwrap().contains("trajectory"));
    assert_eq!(m["nanompc_version"], env!("CARGO_PKG_VERSION"));
    assert!(m["rustc_version"].as_str().unwrap().starts_with("rustc "));
    assert!(!m["host"].as_str().unwrap().is_empty());
    assert!(m["ended_at"].is_string());
    assert!(m["arguments"]
        .as_array()
        .unwrap()
        .iter()
        .any(|a| a == "--seed"));
    let t = &m["tables"]["trajectory"];
    assert_eq!(t["rows"], 3);
    assert_eq!(t["files"][0], "trajectory.parquet");
    assert_eq!(t["units"]["x_um"], "µm");
    assert_eq!(t["schema"][0]["name"], "t_s");
    assert_eq!(t["schema"][0]["unit"], "s");
    assert!(run.join("run.log").is_file());
    assert!(!run.join(".lock").exists(), "lock released at the end");

    // `runs` and `show` present it.
    let o = bin()
        .arg("runs")
        .arg(d.path().join("runs"))
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains(&name) && out.contains("completed") && out.contains("trajectory(3)"),
        "{out}"
    );
    let o = bin().arg("show").arg(&run).output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("seed       42"), "{out}");
    assert!(out.contains("x_um") && out.contains("[µm]"), "{out}");
    assert!(out.contains("3 rows"), "{out}");
}

#[test]
fn table_round_trip_with_key_value_metadata_and_partitions() {
    let d = tempfile::tempdir().unwrap();
    let s = write(
        d.path(),
        "rt.rhai",
        r#"
let t = table("steps", ["trial", "k", "t_s", "x_um", "ok", "label"]);
for trial in 0..3 {
    for k in 0..4 {
        t.append(#{trial: trial, k: k, t_s: k * 1.5, x_um: trial * 10.0 + k, ok: k % 2 == 0, label: `s${k}`});
    }
}
t.partition_by("trial");
t.save();
let back = load_table("steps");
if back.len() != 12 { throw "partitioned table did not read back whole"; }
let m = table("m");
m.append(#{ value_um: 1.25 });
m.save();
let f = load_table("m");
if f.column("value_um")[0] != 1.25 { throw "value changed in the round trip"; }
"#,
    );
    let o = run_script(d.path(), &s, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let run = only_run(d.path());
    let part = run.join("steps/trial=1/part-0.parquet");
    assert!(part.is_file());
    let md = parquet::read_metadata(&part).unwrap();
    let m = manifest(&run);
    assert_eq!(md["nanompc.run_id"], m["run_id"].as_str().unwrap());
    assert_eq!(md["nanompc.table"], "steps");
    assert_eq!(md["nanompc.schema_version"], "1");
    let units: serde_json::Value = serde_json::from_str(&md["nanompc.units"]).unwrap();
    assert_eq!(units["t_s"], "s");
    assert_eq!(units["x_um"], "µm");
    // Hive scan restores the partition column.
    let all = parquet::read_table(&run.join("steps"))
        .unwrap()
        .sort(["trial", "k"], Default::default())
        .unwrap();
    assert_eq!(all.height(), 12);
    let x: Vec<f64> = all
        .column("x_um")
        .unwrap()
        .f64()
        .unwrap()
        .into_no_null_iter()
        .collect();
    assert_eq!(x[4..8], [10.0, 11.0, 12.0, 13.0]);
    let trial = all.column("trial").unwrap().cast(&DataType::Int64).unwrap();
    assert_eq!(trial.i64().unwrap().get(11), Some(2));
    let label = all.column("label").unwrap();
    assert_eq!(label.get(1).unwrap().to_string(), "\"s1\"");
    assert_eq!(m["tables"]["steps"]["partition_by"], "trial");
    assert_eq!(m["tables"]["steps"]["files"].as_array().unwrap().len(), 3);
}

/// A script of many units of work with seeded random rows; slow enough to be killed midway.
const UNITS_SCRIPT: &str = r#"
let n = param("units", 40);
units_expected(n);
let t = table("samples", ["unit", "j", "value_um"]);
let total = 0.0;
for i in 0..n {
    let s = unit(`sample/${i}`, || {
        let r = rng(`sample/${i}`);
        let acc = 0.0;
        for j in 0..5 {
            let v = r.normal(0.0, 1.0);
            t.append(#{unit: i, j: j, value_um: v});
            acc += v;
        }
        let spin = 0;
        for w in 0..param("spin", 0) { spin += 1; }
        acc
    });
    total += s;
}
let summary = table("summary");
summary.append(#{ total_um: total, units: n });
"#;

fn wait_for_units(run_root: &Path, n: usize, child: &mut std::process::Child) -> PathBuf {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        assert!(Instant::now() < deadline, "the run never reached {n} units");
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the run ended early: {status}");
        }
        if let Some(Ok(e)) = fs::read_dir(run_root).ok().and_then(|mut r| r.next()) {
            let units = e.path().join("units");
            let done = fs::read_dir(&units)
                .map(|r| {
                    r.filter(|u| u.as_ref().unwrap().path().join("unit.json").is_file())
                        .count()
                })
                .unwrap_or(0);
            if done >= n {
                return e.path();
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn kill_9_then_resume_gives_the_tables_of_an_uninterrupted_run() {
    let d = tempfile::tempdir().unwrap();
    let s = write(d.path(), "units.rhai", UNITS_SCRIPT);
    // Reference: uninterrupted.
    let ref_dir = d.path().join("ref");
    let o = bin()
        .args(["run", s.to_str().unwrap(), "--quiet", "--seed", "5"])
        .args(["--set", "spin=20000", "--out"])
        .arg(&ref_dir)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let reference = fs::read_dir(&ref_dir)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();

    // Interrupted by SIGKILL after some units.
    let kill_dir = d.path().join("killed");
    let mut child = bin()
        .args(["run", s.to_str().unwrap(), "--quiet", "--seed", "5"])
        .args(["--set", "spin=20000", "--out"])
        .arg(&kill_dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let run = wait_for_units(&kill_dir, 8, &mut child);
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(all_parquet_files_open(&run) >= 8);
    let listed = store::list_runs(&kill_dir).unwrap();
    assert_eq!(listed[0].status, RunStatus::Crashed);
    let o = bin().arg("runs").arg(&kill_dir).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stdout).contains("crashed"));

    // Resume: same seed and params from the manifest, completed units reused.
    let o = bin()
        .args(["run", s.to_str().unwrap(), "--quiet", "--resume"])
        .arg(&run)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let m = manifest(&run);
    assert_eq!(m["status"], "completed");
    let reused = m["resumes"][0]["reused_units"].as_u64().unwrap();
    assert!((8..40).contains(&reused), "reused {reused}");
    assert_eq!(table(&run, "samples"), table(&reference, "samples"));
    assert_eq!(table(&run, "summary"), table(&reference, "summary"));
    assert_eq!(table(&run, "samples").height(), 200);

    // A completed run cannot be resumed.
    let o = bin()
        .args(["run", s.to_str().unwrap(), "--quiet", "--resume"])
        .arg(&run)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("already completed"));
}

#[test]
fn sigint_marks_the_run_interrupted_and_keeps_tables() {
    let d = tempfile::tempdir().unwrap();
    let s = write(d.path(), "units.rhai", UNITS_SCRIPT);
    let out = d.path().join("runs");
    let mut child = bin()
        .args(["run", s.to_str().unwrap(), "--quiet", "--seed", "9"])
        .args(["--set", "spin=20000", "--set", "units=100000", "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let run = wait_for_units(&out, 5, &mut child);
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(130), "{}", stderr(&o));
    assert!(stderr(&o).contains("interrupted"), "{}", stderr(&o));
    let m = manifest(&run);
    assert_eq!(m["status"], "interrupted");
    // Tables hold exactly the completed units' rows (5 per unit), saved under final names.
    let samples = table(&run, "samples");
    let units = m["units_completed"].as_u64().unwrap() as usize;
    assert!(units >= 5);
    assert_eq!(samples.height(), units * 5);
    assert!(all_parquet_files_open(&run) >= 1);
    assert!(!run.join(".lock").exists());
    // ... and the interrupted run can be resumed.
    assert_eq!(
        store::list_runs(&out).unwrap()[0].status,
        RunStatus::Interrupted
    );
}

#[test]
fn units_are_not_nested_and_keys_are_unique() {
    let d = tempfile::tempdir().unwrap();
    let s = write(
        d.path(),
        "dup.rhai",
        "unit(\"a\", || 1);\nunit(\"a\", || 2);\n",
    );
    let e = stderr(&run_script(d.path(), &s, &[]));
    assert!(
        e.contains("unit of work `a`: this key was already used"),
        "{e}"
    );
    assert!(e.contains("dup.rhai:2:"), "{e}");
    let d = tempfile::tempdir().unwrap();
    let s = write(
        d.path(),
        "nest.rhai",
        "unit(\"a\", || { unit(\"b\", || 2) });\n",
    );
    let e = stderr(&run_script(d.path(), &s, &[]));
    assert!(e.contains("units of work cannot be nested"), "{e}");
}

#[test]
fn same_seed_same_tables() {
    let d = tempfile::tempdir().unwrap();
    let s = write(d.path(), "units.rhai", UNITS_SCRIPT);
    let mut frames = Vec::new();
    for (i, seed) in ["3", "3", "4"].iter().enumerate() {
        let out = d.path().join(format!("r{i}"));
        let o = bin()
            .args([
                "run",
                s.to_str().unwrap(),
                "--quiet",
                "--seed",
                seed,
                "--set",
                "units=6",
                "--out",
            ])
            .arg(&out)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        let run = fs::read_dir(&out).unwrap().next().unwrap().unwrap().path();
        frames.push(table(&run, "samples"));
    }
    assert_eq!(frames[0], frames[1]);
    assert_ne!(frames[0], frames[2]);
}

#[test]
fn help_has_examples_and_usage_errors_exit_2() {
    for sub in ["run", "check", "runs", "show"] {
        let o = bin().args([sub, "--help"]).output().unwrap();
        assert_eq!(o.status.code(), Some(0));
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(out.contains("Example"), "{sub} --help: {out}");
    }
    let o = bin().args(["run"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    let o = bin()
        .args(["run", "/no/such/script.rhai"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let o = bin().args(["frobnicate"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn example_script_drives_each_axis_both_ways() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let d = tempfile::tempdir().unwrap();
    let o = run_script(d.path(), &root.join("scripts/example.rhai"), &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let run = only_run(d.path());
    let v = table(&run, "velocities");
    assert_eq!(v.height(), 4);
    let vel: Vec<f64> = v
        .column("velocity_um_s")
        .unwrap()
        .f64()
        .unwrap()
        .into_no_null_iter()
        .collect();
    // Order: x forward, x backward, y forward, y backward. The paper's Y maxima at 90 V / 20 Hz
    // are +17.23 / −22.96 µm/s; the simulator is calibrated to ±0.5 µm/s of them.
    assert!(vel[0] > 10.0 && vel[1] < -10.0, "{vel:?}");
    assert!((vel[2] - 17.2).abs() < 0.5, "{vel:?}");
    assert!((vel[3] + 23.0).abs() < 0.5, "{vel:?}");
    let traj = table(&run, "trajectory");
    let names: Vec<String> = traj
        .get_column_names()
        .iter()
        .map(|s| s.to_string())
        .collect();
    assert_eq!(
        names,
        [
            "t_s",
            "axis",
            "x_um",
            "amplitude_v",
            "frequency_hz",
            "direction"
        ]
    );
    assert_eq!(traj.height(), 4 * 201);
}

#[test]
fn stage_functions_check_their_arguments() {
    let cases = [
        (
            "let s = stage();\ns.drive(\"y\", #{amplitude_v: 160, frequency_hz: 20});\n",
            "drive(): argument `amplitude_v` = 160 is out of range: allowed 0 to 150 V",
        ),
        (
            "let s = stage();\ns.drive(\"w\", #{amplitude_v: 60, frequency_hz: 20});\n",
            "drive(): unknown axis `w` (expected one of: x, y, z)",
        ),
        (
            "let s = stage();\ns.drive(\"x\", #{amplitude_v: 60, frequncy_hz: 20});\n",
            "drive(): unknown option `frequncy_hz`",
        ),
        (
            "let s = stage();\ns.drive(\"x\", #{amplitude_v: 60, frequency_hz: 20, direction: \"up\"});\n",
            "drive(): unknown direction `up`",
        ),
        (
            "let s = stage(#{platform: \"missing.toml\"});\n",
            "stage(): cannot read platform file",
        ),
    ];
    for (script, expected) in cases {
        let d = tempfile::tempdir().unwrap();
        let s = write(d.path(), "s.rhai", script);
        let o = run_script(d.path(), &s, &[]);
        assert_eq!(o.status.code(), Some(1));
        let e = stderr(&o);
        assert!(e.contains(expected), "expected `{expected}` in:\n{e}");
        assert!(e.contains("s.rhai:"), "{e}");
    }
}

#[cfg(not(feature = "opencv"))]
#[test]
fn the_opencv_backend_without_the_feature_says_how_to_get_it() {
    let d = tempfile::tempdir().unwrap();
    let s = write(
        d.path(),
        "cv.rhai",
        "let m = sem(#{});\nlet l = m.localizer(#{backend: \"opencv\"});\n",
    );
    let e = stderr(&run_script(d.path(), &s, &[]));
    assert!(
        e.contains("built without OpenCV") && e.contains("--features opencv"),
        "{e}"
    );
    assert!(e.contains("cv.rhai:2:"), "{e}");
}

// ---- interrupts, signals, write errors, broken pipes, call checks, progress, CSV fits ----

/// Asserts that `text` contains every one of `parts`.
fn contains_all(text: &str, parts: &[&str]) {
    for p in parts {
        assert!(text.contains(p), "missing `{p}` in:\n{text}");
    }
}

/// Whether an external tool a test needs is there; without it the test is skipped, unless
/// `NANOMPC_REQUIRE_EXTERNAL=1` makes its absence a failure.
fn external_available(ok: bool, why: &str) -> bool {
    if ok {
        return true;
    }
    common::skip_missing(why);
    false
}

/// Runs `script` until `units` units are committed, sends `signal` (`INT`, `TERM`) and checks
/// the run ended interrupted with exit `code`, naming the signal; returns the run folder and
/// its manifest.
fn interrupt_run(
    d: &Path,
    script: &Path,
    units: usize,
    signal: &str,
    code: i32,
) -> (PathBuf, serde_json::Value) {
    let out = d.join("runs");
    let mut child = bin()
        .args(["run", script.to_str().unwrap(), "--quiet", "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let run = wait_for_units(&out, units, &mut child);
    let status = Command::new("kill")
        .args([&format!("-{signal}"), &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(code), "{}", stderr(&o));
    let by = format!("interrupted by SIG{signal}");
    assert!(stderr(&o).contains(&by), "{}", stderr(&o));
    let m = manifest(&run);
    assert_eq!(m["status"], "interrupted", "{m}");
    assert!(m["error"]["message"].as_str().unwrap().contains(&by), "{m}");
    assert!(!run.join(".lock").exists());
    assert_eq!(
        store::list_runs(&out).unwrap()[0].status,
        RunStatus::Interrupted
    );
    (run, m)
}

fn units_committed(m: &serde_json::Value) -> usize {
    m["units_completed"].as_u64().unwrap() as usize
}

#[test]
fn sigint_during_a_sweep_is_an_interrupt_that_try_catch_cannot_swallow() {
    let d = tempfile::tempdir().unwrap();
    // `try`/`catch` around the sweep: an interrupt must still end the run as interrupted.
    let s = write(
        d.path(),
        "sweep.rhai",
        r#"
try {
    sweep(#{ axes: ["x", "y"], directions: ["forward", "backward"],
             frequencies_hz: [4, 6, 8, 10, 12, 14, 16, 18, 19, 20],
             amplitudes_v: [40, 60, 80, 90], settle_s: 0.2, window_s: 1 }, #{ rate_hz: 20 });
} catch (e) {
    table("caught").append(#{ message: `${e}` });
}
table("after").append(#{ x_um: 1.0 });
"#,
    );
    let (run, m) = interrupt_run(d.path(), &s, 4, "INT", 130);
    assert!(
        !run.join("caught.parquet").exists(),
        "the script caught the interrupt"
    );
    assert!(
        !run.join("after.parquet").exists(),
        "the script went on after the interrupt"
    );
    // The completed points are saved, exactly one row each.
    let units = units_committed(&m);
    assert!((4..160).contains(&units), "{units} units");
    assert_eq!(table(&run, "sweep").height(), units);
    // One progress line per batch in the run log, even without a terminal and with --quiet.
    let log = fs::read_to_string(run.join("run.log")).unwrap();
    assert!(
        log.contains("progress: ") && log.contains("/160 units"),
        "{log}"
    );
}

#[test]
fn sigterm_during_trials_saves_the_completed_trials_and_exits_143() {
    let d = tempfile::tempdir().unwrap();
    let s = write(
        d.path(),
        "trials.rhai",
        r#"
let p = path(#{ kind: "line", start_um: [0, 0], end_um: [30, 0] });
trials(400, #{ experiment: "term", path: p });
"#,
    );
    let (run, m) = interrupt_run(d.path(), &s, 2, "TERM", 143);
    let units = units_committed(&m);
    assert!((2..400).contains(&units), "{units} units");
    assert_eq!(table(&run, "trials").height(), units);
    assert!(all_parquet_files_open(&run) >= 2);
}

/// A table of `rows` seeded random values (incompressible: the file is ≈ 8 bytes a row).
fn big_table_script(rows: usize) -> String {
    format!(
        r#"
let r = rng("big");
let t = table("big", ["i", "value_um"]);
for i in 0..{rows} {{ t.append(#{{ i: i, value_um: r.normal(0.0, 1.0) }}); }}
"#
    )
}

/// Every line of `text` names the OS error `os_error` at most once.
fn each_os_error_once(text: &str, os_error: &str) {
    for line in text.lines() {
        assert!(
            line.matches(os_error).count() <= 1,
            "the OS error is repeated: {line}"
        );
    }
}

#[test]
fn a_file_size_limit_fails_the_run_with_efbig_instead_of_killing_it() {
    let d = tempfile::tempdir().unwrap();
    let has_prlimit = Command::new("prlimit").arg("--version").output().is_ok();
    if !external_available(has_prlimit, "prlimit (util-linux) is not installed") {
        return;
    }
    let s = write(d.path(), "big.rhai", &big_table_script(40_000));
    let out = d.path().join("runs");
    // 160 kB per file: the manifest and log fit, the 320 kB table does not.
    let o = Command::new("prlimit")
        .arg("--fsize=160000")
        .arg("--")
        .arg(env!("CARGO_BIN_EXE_nanompc"))
        .args(["run", s.to_str().unwrap(), "--quiet", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let e = stderr(&o);
    assert_eq!(
        o.status.code(),
        Some(1),
        "killed or wrong exit: {:?} {e}",
        o.status
    );
    assert!(e.contains("saving tables failed"), "{e}");
    assert_eq!(e.matches("File too large (os error 27)").count(), 1, "{e}");
    let run = only_run(d.path());
    let m = manifest(&run);
    assert_eq!(m["status"], "failed", "{m}");
    assert!(m["error"]["message"]
        .as_str()
        .unwrap()
        .contains("File too large"));
    assert!(!run.join("big.parquet").exists());
    assert_eq!(store::list_runs(&out).unwrap()[0].status, RunStatus::Failed);
}

#[test]
fn a_full_disk_prints_every_error_once_from_the_first() {
    let d = tempfile::tempdir().unwrap();
    let mnt = d.path().join("disk");
    fs::create_dir_all(&mnt).unwrap();
    let probe = Command::new("unshare")
        .args(["-rm", "sh", "-c"])
        .arg(format!("mount -t tmpfs -o size=1m tmpfs {}", mnt.display()))
        .output();
    let ok = probe.as_ref().is_ok_and(|o| o.status.success());
    if !external_available(ok, "unshare -rm with a tmpfs mount is not permitted here") {
        return;
    }
    // Units until the file system has no inode left: a unit's commit fails, then saving the
    // tables, then even writing the manifest.
    let s = write(
        d.path(),
        "fill.rhai",
        r#"
let t = table("rows", ["i", "x_um"]);
for i in 0..10000 {
    unit(`u/${i}`, || { t.append(#{ i: i, x_um: 0.5 * i }); i });
}
"#,
    );
    let copy = d.path().join("copy");
    let o = Command::new("unshare")
        .args(["-rm", "sh", "-c"])
        .arg(
            "mount -t tmpfs -o size=4m,nr_inodes=48 tmpfs \"$1\" && \
             \"$2\" run \"$3\" --quiet --out \"$1/runs\"; code=$?; cp -r \"$1/runs\" \"$4\"; \
             exit $code",
        )
        .arg("sh")
        .arg(&mnt)
        .arg(env!("CARGO_BIN_EXE_nanompc"))
        .arg(&s)
        .arg(&copy)
        .output()
        .unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    // The first error (the unit whose commit failed, where the script called it) comes first,
    // then what failed after it; each names the OS error once.
    assert!(e.starts_with("error: unit(): "), "{e}");
    contains_all(
        &e,
        &[
            "fill.rhai:4:",
            "then saving tables failed",
            "No space left on device (os error 28)",
        ],
    );
    each_os_error_once(&e, "No space left on device (os error 28)");
    assert!(!e.contains("panicked"), "{e}");
    // Completed units are on disk for a resume.
    let runs: Vec<_> = fs::read_dir(&copy).unwrap().collect();
    assert_eq!(runs.len(), 1);
}

#[test]
fn a_closed_stdout_neither_panics_the_cli_nor_ends_a_run() {
    use std::os::unix::process::ExitStatusExt;
    let d = tempfile::tempdir().unwrap();
    let s = write(
        d.path(),
        "printer.rhai",
        "for i in 0..2000 { print(`line ${i}`); }\ntable(\"done\").append(#{ n: 2000 });\n",
    );
    // A run whose stdout is closed from the start (`nanompc run … | head -0`): it completes, and
    // the run log has what was printed.
    let out = d.path().join("runs");
    let mut child = bin()
        .args(["run", s.to_str().unwrap(), "--out"])
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{:?} {}", o.status, stderr(&o));
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
    let run = only_run(d.path());
    assert_eq!(manifest(&run)["status"], "completed");
    let log = fs::read_to_string(run.join("run.log")).unwrap();
    assert!(log.contains("line 1999"));

    // `nanompc runs | head -1` (and the other listing commands) end quietly, as `ls` does.
    for args in [
        vec!["runs".to_string(), out.display().to_string()],
        vec!["show".to_string(), run.display().to_string()],
    ] {
        let mut child = bin()
            .args(&args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take());
        let o = child.wait_with_output().unwrap();
        assert!(
            o.status.code() == Some(0) || o.status.signal() == Some(13),
            "{args:?}: {:?} {}",
            o.status,
            stderr(&o)
        );
        assert!(o.stderr.is_empty(), "{args:?}: {}", stderr(&o));
    }
}

const TYPO_MODULE: &str = "fn twice(x) { x * 2 }\nprivate fn hidden(x) { x }\n";

const TYPO_SCRIPT: &str = r#"import "lib/util" as u;
fn helper(a, b) { a + b }
let t = table("t");
let p = pathh(#{ kind: "line", start_um: [0, 0], end_um: [10, 0] });
let q = path(#{ kind: "line", start_um: [0, 0], end_um: [10, 0] }, 2);
t.apend(#{ x_um: 1.0 });
let f = |x| x + 1;
let obj = #{ action: |x| x * 3 };
let ok = helper(1, 2) + u::twice(3) + f(1) + obj.action(2) + "abc".len() + t.len();
let bad = u::twise(3);
"#;

#[test]
fn check_and_run_report_unknown_functions_and_wrong_arities_with_suggestions() {
    let d = tempfile::tempdir().unwrap();
    write(d.path(), "lib/util.rhai", TYPO_MODULE);
    let s = write(d.path(), "typo.rhai", TYPO_SCRIPT);
    let o = bin().arg("check").arg(&s).output().unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    contains_all(
        &e,
        &[
            "error: unknown function `pathh`",
            "typo.rhai:4:9",
            "did you mean `path`?",
            "expected: path(spec: map) -> Path",
        ],
    );
    assert!(
        e.contains("`path` called with 2 arguments, which no `path` takes"),
        "{e}"
    );
    contains_all(
        &e,
        &[
            "typo.rhai:5:9",
            "unknown method `apend`",
            "did you mean `append`?",
            "unknown function `u::twise`",
            "did you mean `twice`?",
        ],
    );
    // Script functions, module functions, closures in variables and maps, std and native
    // methods are known: exactly the four problems above.
    assert_eq!(e.matches("error: ").count(), 4, "{e}");

    // A run refuses the script before anything runs, with the same report.
    let o = run_script(d.path(), &s, &[]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    contains_all(
        &e,
        &[
            "unknown function `pathh`",
            "did you mean `path`?",
            "also at ",
            "unknown method `apend`",
        ],
    );
    let run = only_run(d.path());
    assert_eq!(manifest(&run)["status"], "failed");
    assert!(manifest(&run)["tables"].as_object().unwrap().is_empty());

    // A call only known at run time (a name built by the script) gets the suggestion then.
    let s2 = write(
        d.path(),
        "late.rhai",
        "let name = \"pathh\";\ncall(Fn(name), #{ kind: \"line\" });\n",
    );
    let o = run_script(d.path(), &s2, &[]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    contains_all(&e, &["unknown function `pathh", "did you mean `path`?"]);
    // A clean script still checks clean.
    let ok = write(d.path(), "fine.rhai", UNITS_SCRIPT);
    let o = bin().arg("check").arg(&ok).output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

const PROGRESS_SCRIPT: &str = r#"
units_expected(6);
for i in 0..6 {
    unit(`p/${i}`, || { let s = 0; for w in 0..200000 { s += 1; } s });
}
"#;

#[test]
fn progress_lines_without_a_terminal_go_to_stderr_and_the_run_log() {
    let d = tempfile::tempdir().unwrap();
    let s = write(d.path(), "progress.rhai", PROGRESS_SCRIPT);
    // Not quiet, stdout and stderr piped (no terminal): progress lines on stderr.
    let o = bin()
        .args(["run", s.to_str().unwrap(), "--out"])
        .arg(d.path().join("runs"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let e = stderr(&o);
    contains_all(&e, &["progress: 1/6 units, ", " units/s, eta "]);
    let run = only_run(d.path());
    let log = fs::read_to_string(run.join("run.log")).unwrap();
    assert!(log.contains("progress: 6/6 units"), "{log}");

    // --quiet: nothing on stderr, the run log keeps the lines.
    let d = tempfile::tempdir().unwrap();
    let s = write(d.path(), "progress.rhai", PROGRESS_SCRIPT);
    let o = run_script(d.path(), &s, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(!stderr(&o).contains("progress"), "{}", stderr(&o));
    let log = fs::read_to_string(only_run(d.path()).join("run.log")).unwrap();
    assert!(log.contains("progress: 6/6 units"), "{log}");
}

#[test]
fn fit_reads_csv_sweeps_and_says_what_it_expected() {
    let d = tempfile::tempdir().unwrap();
    let s = write(
        d.path(),
        "sweep.rhai",
        r#"sweep(#{ axes: ["x"], directions: ["forward"], frequencies_hz: [5, 10, 20],
         amplitudes_v: [40, 60, 90], settle_s: 0.5, window_s: 2 }, #{ rate_hz: 20 });"#,
    );
    let o = run_script(d.path(), &s, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let parquet_file = only_run(d.path()).join("sweep.parquet");
    // The same rows as a lab tool's CSV: columns in another order, floats in shortest form.
    let df = parquet::read_file(&parquet_file).unwrap();
    let csv_file = d.path().join("lab-sweep.csv");
    let mut names: Vec<String> = df
        .get_column_names()
        .iter()
        .map(|s| s.to_string())
        .collect();
    names.reverse();
    let mut text = names.join(",") + "\n";
    for i in 0..df.height() {
        let row: Vec<String> = names
            .iter()
            .map(|n| match df.column(n).unwrap().get(i).unwrap() {
                AnyValue::String(s) => s.to_string(),
                AnyValue::StringOwned(s) => s.to_string(),
                AnyValue::Float64(x) => format!("{x:?}"),
                other => other.to_string(),
            })
            .collect();
        text += &(row.join(",") + "\n");
    }
    fs::write(&csv_file, text).unwrap();
    let coefficients = |sweep: &Path, out: &str| -> serde_json::Value {
        let out = d.path().join(out);
        let o = bin()
            .arg("fit")
            .arg(sweep)
            .args(["--degree", "1,1", "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_str(&fs::read_to_string(out).unwrap()).unwrap();
        v["maps"].clone()
    };
    let from_parquet = coefficients(&parquet_file, "p.json");
    let from_csv = coefficients(&csv_file, "c.json");
    assert!(
        from_parquet.is_array() || from_parquet.is_object(),
        "{from_parquet}"
    );
    assert_eq!(from_csv, from_parquet);

    // Neither Parquet nor a CSV with the sweep's columns: the error says what was expected.
    let junk = write(d.path(), "notes.txt", "just some notes\n");
    let o = bin().arg("fit").arg(&junk).output().unwrap();
    let e = stderr(&o);
    assert_ne!(o.status.code(), Some(0));
    assert!(!e.contains("out of specification"), "{e}");
    contains_all(
        &e,
        &[
            "expected a Parquet sweep table, or a CSV file",
            "no `axis` column",
        ],
    );
}
