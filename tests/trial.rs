//! Closed-loop acceptance on the simulated platform (physics stage, fitted maps, position
//! sensor at the SEM's scan-mode-1 rate), through the paper's scripts and their tables.

use nanompc::store::parquet;
use polars::prelude::*;
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// Runs a paper script into a temporary folder and returns the run folder.
fn run_paper(script: &str, extra: &[&str]) -> (tempfile::TempDir, PathBuf) {
    run_paper_threads(script, extra, None)
}

fn run_paper_threads(
    script: &str,
    extra: &[&str],
    threads: Option<usize>,
) -> (tempfile::TempDir, PathBuf) {
    let d = tempfile::tempdir().unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_nanompc"));
    if let Some(n) = threads {
        cmd.env("RAYON_NUM_THREADS", n.to_string());
    }
    let o = cmd
        .arg("run")
        .arg(root().join("scripts/paper").join(script))
        .arg("--out")
        .arg(d.path())
        .arg("--quiet")
        .args(extra)
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let run = std::fs::read_dir(d.path())
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    (d, run)
}

fn f64s(df: &DataFrame, col: &str) -> Vec<f64> {
    df.column(col)
        .unwrap()
        .cast(&DataType::Float64)
        .unwrap()
        .f64()
        .unwrap()
        .iter()
        .map(|v| v.unwrap_or(f64::NAN))
        .collect()
}

fn strs(df: &DataFrame, col: &str) -> Vec<String> {
    df.column(col)
        .unwrap()
        .str()
        .unwrap()
        .iter()
        .map(|v| v.unwrap_or_default().to_string())
        .collect()
}

fn trials(run: &Path) -> DataFrame {
    parquet::read_file(&run.join("trials.parquet")).unwrap()
}

/// Input bounds (15) with the tolerance the controller uses when checking them.
const LIMIT_TOL: f64 = 1e-6;

/// Every applied (non-stopped) input inside (15): a_x ∈ [34, 80] V, a_y ∈ [30, 80] V,
/// f ∈ [5, 20] Hz; and |Δa| ≤ 1 V, |Δf| ≤ 5 Hz between consecutive control steps (13).
fn assert_inputs_within_bounds(run: &Path, experiment: &str) {
    let steps = parquet::read_table(&run.join("steps"))
        .unwrap()
        .lazy()
        .filter(col("experiment").eq(lit(experiment)))
        .sort(["trial", "k"], Default::default())
        .collect()
        .unwrap();
    assert!(steps.height() > 0);
    let flags = |c: &str| -> Vec<bool> {
        steps
            .column(c)
            .unwrap()
            .bool()
            .unwrap()
            .iter()
            .map(|v| v.unwrap_or(false))
            .collect()
    };
    let trial = f64s(&steps, "trial");
    // An axis that is stopped (safe stop, path end, or switched off) is not driven: exempt.
    for (col_a, col_f, a_min, stopped) in [
        ("amplitude_x_v", "frequency_x_hz", 34.0, flags("stopped_x")),
        ("amplitude_y_v", "frequency_y_hz", 30.0, flags("stopped_y")),
    ] {
        let a = f64s(&steps, col_a);
        let f = f64s(&steps, col_f);
        for i in 0..a.len() {
            if stopped[i] {
                continue;
            }
            assert!(
                a[i] >= a_min - LIMIT_TOL && a[i] <= 80.0 + LIMIT_TOL,
                "{experiment}: {col_a} = {} at row {i}",
                a[i]
            );
            assert!(
                f[i] >= 5.0 - LIMIT_TOL && f[i] <= 20.0 + LIMIT_TOL,
                "{experiment}: {col_f} = {} at row {i}",
                f[i]
            );
            if i > 0 && trial[i] == trial[i - 1] && !stopped[i - 1] {
                assert!(
                    (a[i] - a[i - 1]).abs() <= 1.0 + LIMIT_TOL,
                    "{experiment}: Δa at {i}"
                );
                assert!(
                    (f[i] - f[i - 1]).abs() <= 5.0 + LIMIT_TOL,
                    "{experiment}: Δf at {i}"
                );
            }
        }
    }
}

#[test]
fn eight_shape_tracks_the_path_like_the_paper() {
    let (_d, run) = run_paper("eight.rhai", &["--set", "trials=10"]);
    let t = trials(&run);
    assert_eq!(t.height(), 10);
    assert!(strs(&t, "outcome").iter().all(|o| o == "completed"));
    let mean_err = f64s(&t, "mean_err_um");
    let max_err = f64s(&t, "max_err_um");
    let mean = mean_err.iter().sum::<f64>() / 10.0;
    let worst = max_err.iter().cloned().fold(0.0, f64::max);
    // Paper: mean tracking error 2.5 px (1 px = 1 µm), worst case below 10 µm.
    assert!(mean <= 2.5, "mean tracking error {mean} µm");
    assert!(worst < 10.0, "worst tracking error {worst} µm");
    // Paper Fig. 6b: the speed ‖v‖ fluctuates around V_d = 3 µm/s; accepted 3 ± 0.3 µm/s.
    let speed = f64s(&t, "mean_speed_um_s").iter().sum::<f64>() / 10.0;
    assert!((speed - 3.0).abs() <= 0.3, "mean speed {speed} µm/s");
    assert_eq!(f64s(&t, "violations").iter().sum::<f64>(), 0.0);
    assert_inputs_within_bounds(&run, "eight");
}

#[test]
fn obstacles_are_bypassed_with_the_safety_distance() {
    for (script, experiment) in [
        ("obstacle_line.rhai", "obstacle_line"),
        ("obstacle_sine.rhai", "obstacle_sine"),
        ("overlapping.rhai", "overlapping"),
    ] {
        let (_d, run) = run_paper(script, &["--set", "trials=10"]);
        let t = trials(&run);
        assert_eq!(t.height(), 10, "{experiment}");
        assert!(
            strs(&t, "outcome").iter().all(|o| o == "completed"),
            "{experiment}: {:?}",
            strs(&t, "outcome")
        );
        // True ρ at every logged instant: the 0.1 s trace and the control steps.
        let trace = parquet::read_table(&run.join("trace")).unwrap();
        let rho = f64s(&trace, "rho_true_um");
        let min_trace = rho.iter().cloned().fold(f64::INFINITY, f64::min);
        assert!(min_trace >= 20.0, "{experiment}: min true ρ {min_trace} µm");
        let steps = parquet::read_table(&run.join("steps")).unwrap();
        let min_steps = f64s(&steps, "rho_true_um")
            .into_iter()
            .fold(f64::INFINITY, f64::min);
        assert!(
            min_steps >= 20.0,
            "{experiment}: min ρ at steps {min_steps} µm"
        );
        assert_eq!(f64s(&t, "clearance_violations").iter().sum::<f64>(), 0.0);
        assert_inputs_within_bounds(&run, experiment);
        // Obstacles and paths are recorded for the figures.
        let ob = parquet::read_file(&run.join("obstacles.parquet")).unwrap();
        assert!(ob.height() >= 1);
        assert_eq!(f64s(&ob, "r_s_um")[0], 20.0);
    }
}

#[test]
fn a_100_um_step_at_3_um_s_takes_about_33_s() {
    let (_d, run) = run_paper("step.rhai", &[]);
    let t = trials(&run);
    assert_eq!(strs(&t, "outcome"), ["completed"]);
    let dur = f64s(&t, "duration_s")[0];
    // Paper: 100 µm / 3 µm/s ≈ 33 s; accepted 33 ± 5 s.
    assert!((dur - 33.0).abs() <= 5.0, "step took {dur} s");
}

#[test]
fn trials_are_deterministic_and_independent_of_parallelism() {
    let args = ["--seed", "11", "--set", "step_trials=3"];
    let (_a, run_a) = run_paper_threads("step.rhai", &args, Some(2));
    let (_b, run_b) = run_paper_threads("step.rhai", &args, Some(1)); // sequential
    let steps = |r: &Path| {
        parquet::read_table(&r.join("steps"))
            .unwrap()
            .drop_many(["step_us", "solve_us"])
    };
    // Solver wall times differ between runs; every other column is identical.
    assert_eq!(steps(&run_a), steps(&run_b));
    let ta = trials(&run_a).drop_many(["mean_solve_us", "max_solve_us"]);
    let tb = trials(&run_b).drop_many(["mean_solve_us", "max_solve_us"]);
    assert_eq!(ta, tb);
    assert_eq!(ta.height(), 3);
}

/// SEM localization error of a probe moving at ≈ 3 µm/s: the match averages lines scanned
/// around the tip's line (≈ 0.14 µm lag bias, docs/vision.md) plus noise; 0.5 µm RMS bounds it.
const MOVING_PROBE_RMS_UM: f64 = 0.5;

#[test]
fn sem_trials_record_every_frame_localization() {
    let (_d, run) = run_paper("step.rhai", &[]);
    let loc = parquet::read_table(&run.join("trial_localization")).unwrap();
    // 34 s of scan mode 1 (1.3 s per frame) gives 26 frames or so.
    assert!(loc.height() >= 20, "{} frames", loc.height());
    let status = strs(&loc, "status");
    assert!(status.iter().all(|s| s != "lost"), "{status:?}");
    let (x, xt) = (f64s(&loc, "x_um"), f64s(&loc, "x_true_um"));
    let (y, yt) = (f64s(&loc, "y_um"), f64s(&loc, "y_true_um"));
    let n = x.len() as f64;
    let rms = (x
        .iter()
        .zip(&xt)
        .zip(y.iter().zip(&yt))
        .map(|((a, b), (c, d))| (a - b).powi(2) + (c - d).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    assert!(rms < MOVING_PROBE_RMS_UM, "localization RMS {rms} µm");
    assert_eq!(strs(&loc, "experiment")[0], "step");
}

#[test]
fn chosen_qps_are_exported_as_clarabel_json() {
    let d = tempfile::tempdir().unwrap();
    let script = d.path().join("qp.rhai");
    std::fs::write(
        &script,
        "let p = path(#{ kind: \"line\", start_um: [0, 0], end_um: [20, 0] });\n\
         trial(#{ experiment: \"qp\", path: p, sensor: \"ideal\", export_qp_steps: [0, 2] });\n",
    )
    .unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_nanompc"))
        .arg("run")
        .arg(&script)
        .arg("--out")
        .arg(d.path().join("runs"))
        .arg("--quiet")
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let run = std::fs::read_dir(d.path().join("runs"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    for k in [0, 2] {
        let f = run.join(format!("qp/qp/qp_trial0_k{k}.json"));
        let text = std::fs::read_to_string(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        let json: serde_json::Value = serde_json::from_str(&text).unwrap();
        // Clarabel's problem file: the QP data P, q, A, b and the cones.
        for key in ["P", "q", "A", "b", "cones"] {
            assert!(json.get(key).is_some(), "{key} missing in {}", f.display());
        }
    }
    assert!(!run.join("qp/qp/qp_trial0_k1.json").exists());
}
