//! Closed-loop acceptance on the simulated platform (physics stage, fitted maps, position
//! sensor at the SEM's scan-mode-1 rate), through the paper's scripts and their tables.

mod common;

use common::{floats, root, run_ok, strings};
use polars::prelude::*;
use std::path::{Path, PathBuf};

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
    let run = run_ok(
        &root().join("scripts/paper").join(script),
        d.path(),
        extra,
        threads,
    );
    (d, run)
}

fn trials(run: &Path) -> DataFrame {
    common::table(run, "trials")
}

/// Input bounds (15) with the tolerance the controller uses when checking them.
const LIMIT_TOL: f64 = 1e-6;

/// Every applied (non-stopped) input inside (15): a_x ∈ [34, 80] V, a_y ∈ [30, 80] V,
/// f ∈ [5, 20] Hz; and |Δa| ≤ 1 V, |Δf| ≤ 5 Hz between consecutive control steps (13).
fn assert_inputs_within_bounds(run: &Path, experiment: &str) {
    let steps = common::table(run, "steps")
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
    let trial = floats(&steps, "trial");
    // An axis that is stopped (safe stop, path end, or switched off) is not driven: exempt.
    for (col_a, col_f, a_min, stopped) in [
        ("amplitude_x_v", "frequency_x_hz", 34.0, flags("stopped_x")),
        ("amplitude_y_v", "frequency_y_hz", 30.0, flags("stopped_y")),
    ] {
        let a = floats(&steps, col_a);
        let f = floats(&steps, col_f);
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
    assert!(strings(&t, "outcome").iter().all(|o| o == "completed"));
    let mean_err = floats(&t, "mean_err_um");
    let max_err = floats(&t, "max_err_um");
    let mean = mean_err.iter().sum::<f64>() / 10.0;
    let worst = max_err.iter().cloned().fold(0.0, f64::max);
    // Paper: mean tracking error 2.5 px (1 px = 1 µm), worst case below 10 µm.
    assert!(mean <= 2.5, "mean tracking error {mean} µm");
    assert!(worst < 10.0, "worst tracking error {worst} µm");
    // Paper Fig. 6b: the speed ‖v‖ fluctuates around V_d = 3 µm/s; accepted 3 ± 0.3 µm/s.
    let speed = floats(&t, "mean_speed_um_s").iter().sum::<f64>() / 10.0;
    assert!((speed - 3.0).abs() <= 0.3, "mean speed {speed} µm/s");
    assert_eq!(floats(&t, "violations").iter().sum::<f64>(), 0.0);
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
            strings(&t, "outcome").iter().all(|o| o == "completed"),
            "{experiment}: {:?}",
            strings(&t, "outcome")
        );
        // True ρ at every logged instant: the 0.1 s trace and the control steps.
        let trace = common::table(&run, "trace");
        let rho = floats(&trace, "rho_true_um");
        let min_trace = rho.iter().cloned().fold(f64::INFINITY, f64::min);
        assert!(min_trace >= 20.0, "{experiment}: min true ρ {min_trace} µm");
        let steps = common::table(&run, "steps");
        let min_steps = floats(&steps, "rho_true_um")
            .into_iter()
            .fold(f64::INFINITY, f64::min);
        assert!(
            min_steps >= 20.0,
            "{experiment}: min ρ at steps {min_steps} µm"
        );
        assert_eq!(floats(&t, "clearance_violations").iter().sum::<f64>(), 0.0);
        assert_inputs_within_bounds(&run, experiment);
        // Obstacles and paths are recorded for the figures.
        let ob = common::table(&run, "obstacles");
        assert!(ob.height() >= 1);
        assert_eq!(floats(&ob, "r_s_um")[0], 20.0);
    }
}

#[test]
fn a_100_um_step_at_3_um_s_takes_about_33_s() {
    let (_d, run) = run_paper("step.rhai", &[]);
    let t = trials(&run);
    assert_eq!(strings(&t, "outcome"), ["completed"]);
    let dur = floats(&t, "duration_s")[0];
    // Paper: 100 µm / 3 µm/s ≈ 33 s; accepted 33 ± 5 s.
    assert!((dur - 33.0).abs() <= 5.0, "step took {dur} s");
}

#[test]
fn trials_are_deterministic_and_independent_of_parallelism() {
    let args = ["--seed", "11", "--set", "step_trials=3"];
    let (_a, run_a) = run_paper_threads("step.rhai", &args, Some(2));
    let (_b, run_b) = run_paper_threads("step.rhai", &args, Some(1)); // sequential
    let steps = |r: &Path| common::table(r, "steps").drop_many(["step_us", "solve_us"]);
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
    let loc = common::table(&run, "trial_localization");
    // 34 s of scan mode 1 (1.3 s per frame) gives 26 frames or so.
    assert!(loc.height() >= 20, "{} frames", loc.height());
    let status = strings(&loc, "status");
    assert!(status.iter().all(|s| s != "lost"), "{status:?}");
    let (x, xt) = (floats(&loc, "x_um"), floats(&loc, "x_true_um"));
    let (y, yt) = (floats(&loc, "y_um"), floats(&loc, "y_true_um"));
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
    assert_eq!(strings(&loc, "experiment")[0], "step");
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
    let o = common::bin()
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

/// Runs a script text with `nanompc run --out <tmp>` (not quiet); returns (exit code, stdout,
/// stderr, run folder).
fn run_script(text: &str) -> (tempfile::TempDir, i32, String, String, PathBuf) {
    let d = tempfile::tempdir().unwrap();
    let script = d.path().join("s.rhai");
    std::fs::write(&script, text).unwrap();
    let o = common::bin()
        .arg("run")
        .arg(&script)
        .arg("--out")
        .arg(d.path().join("runs"))
        .output()
        .unwrap();
    let run = std::fs::read_dir(d.path().join("runs"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    (
        d,
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
        run,
    )
}

/// Issue 10 item 1, the reported case: a user polyline zig-zag of four points with two
/// obstacles near it (one below the first corner, one on the last segment ≈ 21 µm before the
/// end). Before, every trial was `completed` while the tip ended 14–17 µm from the end point
/// (a tip beside the last segment projects onto its end). Now a `completed` trial has its true
/// tip within 5 µm of the end point (summary and last control step) and visited the whole
/// path; any other trial says why in `reason`.
#[test]
fn zigzag_with_obstacles_completes_only_at_the_end_point() {
    let (_d, code, _out, err, run) = run_script(
        "let p = path_points([[0, 0], [60, 60], [120, 0], [180, 60]], false);\n\
         let obs = [obstacle([60, 40], 18, 20), obstacle([170, 40], 18, 20)];\n\
         let rs = trials(4, #{ experiment: \"zig\", path: p, obstacles: obs });\n",
    );
    assert_eq!(code, 0, "{err}");
    let t = trials(&run);
    let outcome = strings(&t, "outcome");
    let end = floats(&t, "end_distance_um");
    let reason = strings(&t, "reason");
    let steps = common::table(&run, "steps")
        .sort(["trial", "k"], Default::default())
        .unwrap();
    let (tr, x, y) = (
        floats(&steps, "trial"),
        floats(&steps, "x_true_um"),
        floats(&steps, "y_true_um"),
    );
    let mut completed = 0;
    for i in 0..t.height() {
        if outcome[i] == "completed" {
            completed += 1;
            assert!(end[i] <= 5.0, "trial {i}: {} µm from the end", end[i]);
            assert!(reason[i].is_empty());
            // The last control step's true tip is at the end point too.
            let last = (0..tr.len()).rfind(|&k| tr[k] == i as f64).unwrap();
            let d = (x[last] - 180.0).hypot(y[last] - 60.0);
            assert!(d <= 5.0, "trial {i}: last step {d} µm from the end");
        } else {
            assert!(
                !reason[i].is_empty(),
                "trial {i}: {} without reason",
                outcome[i]
            );
            assert!(
                err.contains(&format!("experiment zig trial {i}: {}", outcome[i])),
                "no warning for trial {i}: {err}"
            );
        }
    }
    assert!(
        err.contains(&format!("experiment zig: {completed}/4 completed")),
        "{err}"
    );
    // The controller rejoins the path after each bypass (issue 10 item 1): every trial
    // completes in order, and the true tip never comes inside r_s = 20 µm (trace and steps).
    assert_eq!(completed, 4, "outcomes {outcome:?}, reasons {reason:?}");
    let trace = common::table(&run, "trace");
    let rho = floats(&trace, "rho_true_um");
    let min_trace = rho.iter().cloned().fold(f64::INFINITY, f64::min);
    assert!(min_trace >= 20.0, "min true ρ {min_trace} µm");
    let min_steps = floats(&steps, "rho_true_um")
        .into_iter()
        .fold(f64::INFINITY, f64::min);
    assert!(min_steps >= 20.0, "min ρ at steps {min_steps} µm");
}

/// A map set fitted on 40–100 V × 2–18 Hz (narrower than the controller's box 35–80 V ×
/// 5–20 Hz) and an x-only set, from a quick truth-probed sweep.
const NARROW_MAPS: &str = "\
sweep(#{ frequencies_hz: [2, 6, 10, 14, 18], amplitudes_v: [40, 60, 80, 100], settle_s: 0.5, \
         window_s: 2 }, #{ source: \"truth\", rate_hz: 20 });\n\
let narrow = fit_map(\"sweep\", #{ degree: [2, 2] });\n\
sweep(#{ axes: [\"x\"], settle_s: 0.5, window_s: 2 }, #{ source: \"truth\", rate_hz: 20, table: \"sweep_x\" });\n\
let x_only = fit_map(\"sweep_x\", #{});\n\
let line = path(#{ kind: \"line\", start_um: [0, 0], end_um: [120, 0] });\n";

/// Issue 10 item 3: maps that do not cover the controller's input box (15) are refused with
/// the axis, direction, the map's box and the needed box; an x-only map set is refused.
#[test]
fn maps_not_covering_the_input_box_are_refused() {
    for (maps, expect) in [
        (
            "narrow",
            [
                "x forward map is fitted on a 40–100 V × f 2–18 Hz",
                "a 35–80 V × f 5–20 Hz",
                "fit_bounds_to_map",
            ],
        ),
        (
            "x_only",
            [
                "no velocity map for y forward",
                "a 35–80 V × f 5–20 Hz",
                "trial()",
            ],
        ),
    ] {
        let (_d, code, _out, err, _run) = run_script(&format!(
            "{NARROW_MAPS}trial(#{{ experiment: \"m\", path: line, maps: {maps} }});\n"
        ));
        assert_ne!(code, 0, "{maps}: accepted");
        for e in expect {
            assert!(err.contains(e), "{maps}: `{e}` missing in: {err}");
        }
    }
}

/// Issue 10 item 3: with `fit_bounds_to_map: true` the controller's bounds shrink to the maps'
/// box (logged), every applied input stays inside that box, and the obstacle trials complete.
#[test]
fn fit_bounds_to_map_shrinks_the_controller_bounds() {
    let (_d, code, _out, err, run) = run_script(&format!(
        "{NARROW_MAPS}let rs = trials(3, #{{ experiment: \"fit\", path: line, maps: narrow, \
         obstacles: [obstacle([60, 0], 18, 20)], controller: #{{ fit_bounds_to_map: true }} }});\n"
    ));
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("controller bounds of x shrunk to the maps' box: a 40–80 V × f 5–18 Hz"),
        "{err}"
    );
    let log = std::fs::read_to_string(run.join("run.log")).unwrap();
    assert!(log.contains("shrunk to the maps' box"), "{log}");
    let t = trials(&run);
    assert_eq!(
        strings(&t, "outcome"),
        ["completed"; 3],
        "{:?}",
        strings(&t, "reason")
    );
    let steps = common::table(&run, "steps");
    for (a, f, stopped) in [
        ("amplitude_x_v", "frequency_x_hz", "stopped_x"),
        ("amplitude_y_v", "frequency_y_hz", "stopped_y"),
    ] {
        let (a, f) = (floats(&steps, a), floats(&steps, f));
        let st: Vec<bool> = steps
            .column(stopped)
            .unwrap()
            .bool()
            .unwrap()
            .iter()
            .map(|v| v.unwrap_or(false))
            .collect();
        for i in 0..a.len() {
            if !st[i] {
                assert!(
                    (40.0 - LIMIT_TOL..=80.0 + LIMIT_TOL).contains(&a[i]),
                    "a {}",
                    a[i]
                );
                assert!(
                    (5.0 - LIMIT_TOL..=18.0 + LIMIT_TOL).contains(&f[i]),
                    "f {}",
                    f[i]
                );
            }
        }
    }
}

/// Issue 10 items 3 and 10: a stall is visible (a warning line with its reason, the count in
/// the summary `trials` logs), and summaries print rounded numbers and "–" for a missing min ρ.
#[test]
fn stalls_are_warned_and_counted_and_summaries_are_rounded() {
    let (_d, code, out, err, run) = run_script(
        "let line = path(#{ kind: \"line\", start_um: [0, 0], end_um: [300, 0] });\n\
         let rs = trials(1, #{ experiment: \"stall\", path: line, obstacles: [obstacle([150, 0], 18, 20)],\n\
                               controller: #{ avoidance_side: \"paper_toward_path\",\n\
                                             infeasible_recovery: false, deadlock_window_s: 0.0 } });\n\
         let free = trials(1, #{ experiment: \"free\", path: path(#{ kind: \"line\", start_um: [0, 0], end_um: [30, 0] }) });\n\
         print(`free: ${trials_summary(free)}`);\n",
    );
    assert_eq!(code, 0, "{err}");
    let t = trials(&run);
    assert_eq!(strings(&t, "outcome"), ["stalled", "completed"]);
    let reason = &strings(&t, "reason")[0];
    assert!(reason.starts_with("no progress"), "{reason}");
    let log = std::fs::read_to_string(run.join("run.log")).unwrap();
    for text in [&err, &log] {
        assert!(
            text.contains("experiment stall trial 0: stalled: no progress"),
            "warning missing: {text}"
        );
        assert!(
            text.contains("experiment stall: 0/1 completed (1 stalled)"),
            "summary missing: {text}"
        );
    }
    let line = out
        .lines()
        .find(|l| l.starts_with("free: "))
        .unwrap_or_else(|| panic!("{out}"));
    assert!(line.contains("1/1 completed, mean error "), "{line}");
    assert!(line.contains("min ρ – µm"), "{line}");
    // Two decimals at most: no raw float like 2.1811927887417863.
    for word in line.split_whitespace() {
        if let Some((_, frac)) = word.trim_end_matches(',').split_once('.') {
            assert!(frac.len() <= 2, "{word} in {line}");
        }
    }
}
