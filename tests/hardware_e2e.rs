//! End to end on an emulated instrument: `nanompc run --platform` with a platform file naming
//! the SmarAct MCS driver (over real TCP to the protocol emulator, backed by the physics stage)
//! and a `folder` microscope fed by the emulator's simulated SEM. The loop under test is
//! driver → TCP → emulator → images on disk → folder source → localizer → controller, on the
//! wall clock, without ground truth; the truth is read from the emulator only to judge the
//! result: from its truth log (`--truth-log`, the true trajectory every 10 ms and at every
//! command), compared with the same trial on the embedded simulation. Faults: the controller
//! vanishing mid-trial, frames that stop arriving, Ctrl-C.
//!
//! These tests run in real time (trials of ≈ 10–30 s, a sweep of ≈ 20 s).

mod common;

use common::emulated::{
    assert_more_stops_on_each_channel, emulator, emulator_with, emulator_with_truth, platform_file,
    stops, wait_for_frames,
};
use common::{bools, floats, position_at, root, strings, table, truth_log};
use nanompc::campaign::exact_clearance;
use nanompc::geometry::{Obstacle, Path as RefPath};
use nanompc::instrument::Emulator;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Starts `nanompc run SCRIPT --platform P --out DIR/runs --quiet`.
fn spawn_run(dir: &Path, script: &str, platform: &Path) -> Child {
    spawn_run_on(dir, script, Some(platform), &[])
}

/// Starts `nanompc run SCRIPT [--platform P] ARGS… --out DIR/runs --quiet` (no platform: the
/// embedded simulation).
fn spawn_run_on(dir: &Path, script: &str, platform: Option<&Path>, args: &[&str]) -> Child {
    let s = dir.join("s.rhai");
    std::fs::write(&s, script).unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_nanompc"));
    cmd.current_dir(root()).arg("run").arg(&s);
    if let Some(p) = platform {
        cmd.arg("--platform").arg(p);
    }
    cmd.args(args)
        .arg("--out")
        .arg(dir.join("runs"))
        .arg("--quiet")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn finish(child: Child) -> (Option<i32>, String) {
    let o = child.wait_with_output().unwrap();
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn run_dir(dir: &Path) -> PathBuf {
    std::fs::read_dir(dir.join("runs"))
        .unwrap()
        .next()
        .expect("a run folder")
        .unwrap()
        .path()
}

/// An aborted trial's run in `dir`: exit code 1, outcome `aborted`, the reason starting with
/// `prefix`, a finite `stop_latency_s` (printed as `what`'s, not asserted). Returns the run
/// folder and the reason.
fn assert_aborted(
    dir: &Path,
    (code, err): (Option<i32>, String),
    prefix: &str,
    what: &str,
) -> (PathBuf, String) {
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("aborted"), "{err}");
    let run = run_dir(dir);
    let trials = table(&run, "trials");
    assert_eq!(strings(&trials, "outcome"), ["aborted"]);
    let reason = strings(&trials, "reason")[0].clone();
    assert!(reason.starts_with(prefix), "{reason}");
    let latency_s = floats(&trials, "stop_latency_s")[0];
    assert!(latency_s.is_finite() && latency_s >= 0.0, "{latency_s}");
    println!(
        "{what}: trigger to the return of the stops {:.2} ms (emulator)",
        latency_s * 1e3
    );
    (run, reason)
}

/// Waits until the controller received a few step bursts (the trial is moving).
fn wait_until_moving(emu: &Emulator) {
    let t0 = Instant::now();
    while emu
        .commands()
        .iter()
        .filter(|c| c.line.starts_with(":MST"))
        .count()
        < 3
    {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the trial never moved"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

const TRIAL: &str = r#"
let p = path(#{ kind: "line", start_um: [0.0, 0.0], end_um: [20.0, 0.0] });
let r = trial(#{ path: p, sensor: "sem", obstacles: [obstacle([10.0, 24.0], 12.0, 16.0)],
                 max_duration_s: 60.0 });
print(`trial: ${r.outcome} ${r.reason}`);
"#;

#[test]
fn a_trial_and_a_sweep_run_through_the_driver_the_emulator_and_a_folder_source() {
    let d = tempfile::tempdir().unwrap();
    let frames = d.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let emu = emulator(&frames, 3);
    wait_for_frames(&emu, 1);
    let plat = platform_file(d.path(), &emu, &frames);
    let script = format!(
        "{TRIAL}\nlet n = sweep(#{{ axes: [\"x\"], frequencies_hz: [15.0, 25.0], \
         amplitudes_v: [90.0], settle_s: 0.5, window_s: 4.0 }}, #{{ source: \"sem\" }});\n\
         print(`sweep: ${{n}}`);\n"
    );
    let stops_before = stops(&emu);
    let (code, err) = finish(spawn_run(d.path(), &script, &plat));
    assert_eq!(code, Some(0), "{err}");
    let run = run_dir(d.path());
    let trials = table(&run, "trials");
    assert_eq!(strings(&trials, "outcome"), ["completed"], "{trials}");
    // No truth on hardware: the true columns are NaN; the emulator knows where the tip is.
    let steps = table(&run, "steps");
    assert!(floats(&steps, "x_true_um").iter().all(|v| v.is_nan()));
    // (T_h up to ≈ 7 s: a 20 µm line at 3 µm/s takes two or three control steps.)
    assert!(steps.height() >= 2, "{steps}");
    // The loop ran on the wall clock: lateness is measured and no deadline was missed.
    assert!(floats(&steps, "late_s")
        .iter()
        .all(|v| v.is_finite() && *v >= 0.0));
    assert_eq!(floats(&trials, "deadline_misses"), [0.0]);
    let loc = table(&run, "trial_localization");
    assert!(loc.height() >= 3, "{loc}");
    // The trial's end point is where the emulator's physics put the tip (the sweep moved it on
    // afterwards, so the last step's estimate is compared with the localizations instead).
    let x_est = floats(&steps, "x_um");
    assert!(
        (x_est[x_est.len() - 1] - 20.0).abs() <= 5.0,
        "the estimate ended at x = {} µm",
        x_est[x_est.len() - 1]
    );
    // Sweep: 2 directions × 2 frequencies, each with a velocity of the right sign.
    let sweep = table(&run, "sweep");
    assert_eq!(sweep.height(), 4, "{sweep}");
    let v = floats(&sweep, "velocity_um_s");
    let dirs = strings(&sweep, "direction");
    for (v, d) in v.iter().zip(&dirs) {
        assert!(v.is_finite(), "{sweep}");
        let sign = if d == "forward" { 1.0 } else { -1.0 };
        assert!(v * sign > 0.0, "{d} moved at {v} µm/s:\n{sweep}");
    }
    // Every axis got a stop at the end (the run's devices are closed with a stop).
    assert_more_stops_on_each_channel(&emu, stops_before);
    let p = emu.true_position_um();
    assert!(p.iter().all(|c| c.is_finite()));
    emu.shutdown();
}

#[test]
fn the_controller_vanishing_mid_trial_aborts_with_the_device_error() {
    let d = tempfile::tempdir().unwrap();
    let frames = d.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let emu = emulator(&frames, 4);
    wait_for_frames(&emu, 1);
    let plat = platform_file(d.path(), &emu, &frames);
    let long = TRIAL.replace("end_um: [20.0, 0.0]", "end_um: [200.0, 0.0]");
    let child = spawn_run(d.path(), &long, &plat);
    // Kill the controller once the trial has started moving.
    wait_until_moving(&emu);
    emu.shutdown();
    // Nothing listens any more: the safe stop runs the reconnect policy (3 refused retries,
    // 100 + 200 + 400 ms of back-off) before it gives up, so its latency is that policy's length.
    assert_aborted(
        d.path(),
        finish(child),
        "device error:",
        "controller vanished",
    );
}

/// Issue 11 audit: the link drops mid-trial (`drop_after_s`; later connections are served, so
/// the driver reconnects): the trial ends `aborted` with the device error, both channels get
/// stops on the new link after the drop, the tables are readable, exit code 1.
#[test]
fn a_link_drop_mid_trial_aborts_and_stops_both_channels_after_reconnecting() {
    const DROP_S: f64 = 12.0;
    let d = tempfile::tempdir().unwrap();
    let frames = d.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let emu = emulator_with(&frames, 7, None, |c| c.drop_after_s = Some(DROP_S));
    wait_for_frames(&emu, 1);
    let plat = platform_file(d.path(), &emu, &frames);
    let long = TRIAL.replace("end_um: [20.0, 0.0]", "end_um: [200.0, 0.0]");
    let (run, reason) = assert_aborted(
        d.path(),
        finish(spawn_run(d.path(), &long, &plat)),
        "device error:",
        "link drop",
    );
    assert!(reason.contains("disconnected"), "{reason}");
    assert_eq!(emu.dropped_connections(), 1, "the run's link was dropped");
    let log = emu.commands();
    let moving = log
        .iter()
        .filter(|c| c.connection == 1 && c.line.starts_with(":MST"))
        .count();
    assert!(
        moving >= 3,
        "the trial was moving before the drop ({moving} bursts)"
    );
    // Stops after the drop, per channel, all on a later connection (the reconnection).
    let after: Vec<_> = log.iter().filter(|c| c.t_s >= DROP_S).collect();
    for ch in 0..2 {
        let s: Vec<_> = after
            .iter()
            .filter(|c| c.line == format!(":S{ch}"))
            .collect();
        assert!(s.len() >= 2, "channel {ch}: {s:?}");
        assert!(s
            .iter()
            .all(|c| c.connection >= 2 && c.reply == format!(":E{ch},0")));
        println!(
            "link drop: first stop on channel {ch} {:.1} ms after the drop (emulator clock)",
            (s[0].t_s - DROP_S) * 1e3
        );
    }
    // The tables up to the abort are kept.
    let steps = table(&run, "steps");
    assert!(steps.height() >= 1, "{steps}");
    assert!(floats(&steps, "t_s").iter().all(|t| t.is_finite()));
    assert!(table(&run, "trace").height() >= 1);
}

/// Issue 11 audit: a deadline overrun on the emulated platform. Every command takes ≥ 150 ms
/// (`latency`), so the first control step's two commands are applied ≥ 300 ms after its instant,
/// beyond `deadline_s` = 0.2 s: `aborted` with the overrun, a stop on both channels.
#[test]
fn a_deadline_overrun_on_the_emulated_platform_aborts_with_both_channels_stopped() {
    let d = tempfile::tempdir().unwrap();
    let frames = d.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let emu = emulator_with(&frames, 8, None, |c| c.latency = Duration::from_millis(150));
    wait_for_frames(&emu, 1);
    let plat = platform_file(d.path(), &emu, &frames);
    let script = TRIAL.replace(
        "max_duration_s: 60.0",
        "max_duration_s: 60.0, deadline_s: 0.2",
    );
    let before = stops(&emu);
    let (run, _) = assert_aborted(
        d.path(),
        finish(spawn_run(d.path(), &script, &plat)),
        "deadline overrun at step 0",
        "deadline overrun, 150 ms per command",
    );
    assert_more_stops_on_each_channel(&emu, before);
    let steps = table(&run, "steps");
    assert_eq!(bools(&steps, "deadline_miss"), [true]);
    assert!(floats(&steps, "compute_s")[0] >= 0.3);
}

#[test]
fn frames_that_stop_arriving_abort_the_trial_with_every_axis_stopped() {
    let d = tempfile::tempdir().unwrap();
    let written = d.path().join("sem-out");
    let frames = d.path().join("frames");
    std::fs::create_dir_all(&written).unwrap();
    std::fs::create_dir_all(&frames).unwrap();
    let emu = emulator(&written, 5);
    let plat = platform_file(d.path(), &emu, &frames);
    // Frames reach the folder for 6 s (sidecar first, then the image, as SEM software would
    // write them), then no more.
    let copier = {
        let (from, to) = (written.clone(), frames.clone());
        std::thread::spawn(move || {
            let t0 = Instant::now();
            let mut copied = std::collections::BTreeSet::new();
            while t0.elapsed() < Duration::from_secs(6) {
                let mut names: Vec<String> = std::fs::read_dir(&from)
                    .unwrap()
                    .filter_map(|e| e.ok()?.file_name().into_string().ok())
                    .filter(|n| n.ends_with(".png"))
                    .collect();
                names.sort();
                for n in names {
                    if copied.insert(n.clone()) {
                        let stem = n.trim_end_matches(".png");
                        let json = format!("{stem}.json");
                        let _ = std::fs::copy(from.join(&json), to.join(&json));
                        let tmp = to.join(format!(".{n}.tmp"));
                        if std::fs::copy(from.join(&n), &tmp).is_ok() {
                            let _ = std::fs::rename(&tmp, to.join(&n));
                        }
                    }
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        })
    };
    let long = TRIAL.replace("end_um: [20.0, 0.0]", "end_um: [200.0, 0.0]");
    let stops_before = stops(&emu);
    let result = finish(spawn_run(d.path(), &long, &plat));
    copier.join().unwrap();
    assert_aborted(d.path(), result, "lost frames:", "lost frames");
    assert_more_stops_on_each_channel(&emu, stops_before);
    emu.shutdown();
}

#[test]
fn ctrl_c_mid_trial_stops_every_axis_and_exits_130() {
    let d = tempfile::tempdir().unwrap();
    let frames = d.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let emu = emulator(&frames, 6);
    wait_for_frames(&emu, 1);
    let plat = platform_file(d.path(), &emu, &frames);
    let long = TRIAL.replace("end_um: [20.0, 0.0]", "end_um: [200.0, 0.0]");
    let child = spawn_run(d.path(), &long, &plat);
    wait_until_moving(&emu);
    let n_before = emu.commands().len();
    let sent_at_s = emu.time_s();
    // SIGINT, as Ctrl-C in a terminal.
    let ok = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
    let (code, err) = finish(child);
    assert_eq!(code, Some(130), "{err}");
    // After the signal the controller got a stop on both channels, before the process ended.
    let after: Vec<_> = emu.commands().into_iter().skip(n_before).collect();
    let first_stop = |ch: u32| {
        after
            .iter()
            .find(|c| c.line == format!(":S{ch}"))
            .map(|c| c.t_s)
    };
    let (sx, sy) = (first_stop(0), first_stop(1));
    assert!(sx.is_some() && sy.is_some(), "{after:?}");
    let latency_s = sx.unwrap().max(sy.unwrap()) - sent_at_s;
    println!(
        "stop on both channels {:.1} ms after SIGINT",
        latency_s * 1e3
    );
    emu.shutdown();
}

/// The accuracy trial: a short line whose path crosses an obstacle's safety disc (the path
/// passes 1 µm from the centre, r_s = 7 µm), so the tip must detour.
const AVOID: &str = r#"
let p = path(#{ kind: "line", start_um: [0.0, 0.0], end_um: [30.0, 0.0] });
let r = trial(#{ experiment: "avoid", path: p, sensor: "sem",
                 obstacles: [obstacle([15.0, 1.0], 5.0, 7.0)], max_duration_s: 120.0 });
print(`trial: ${r.outcome} ${r.reason}`);
"#;
const AVOID_CENTRE_UM: [f64; 2] = [15.0, 1.0];
const AVOID_R_C_UM: f64 = 5.0;
const AVOID_R_S_UM: f64 = 7.0;

/// What the accuracy comparison measures of one trial, from the truth alone.
#[derive(Debug)]
struct Accuracy {
    outcome: String,
    duration_s: f64,
    /// Exact min ρ along the polyline through the true samples [µm].
    min_rho_um: f64,
    collision: bool,
    /// Mean distance of the true tip to the path every 0.1 s over the trial (the evaluator's
    /// `mean_err_um`) [µm].
    mean_err_um: f64,
}

fn avoid_obstacle() -> Obstacle {
    Obstacle::new(AVOID_CENTRE_UM, AVOID_R_C_UM, AVOID_R_S_UM).unwrap()
}

/// Mean distance to the path of `truth` sampled every 0.1 s over [t_begin, t_begin + duration).
fn mean_err_um(truth: &[(f64, [f64; 2])], t_begin_s: f64, duration_s: f64) -> f64 {
    let path = RefPath::line([0.0, 0.0], [30.0, 0.0]).unwrap();
    let n = (duration_s / 0.1).ceil() as usize;
    let sum: f64 = (0..n)
        .map(|k| path.distance_um(position_at(truth, t_begin_s + 0.1 * k as f64)))
        .sum();
    sum / n as f64
}

/// The accuracy trial on the emulated platform (physics and SEM seeded by `seed`), judged from
/// the emulator's truth log.
fn emulated_accuracy(seed: u64) -> Accuracy {
    let d = tempfile::tempdir().unwrap();
    let frames = d.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let truth_file = d.path().join("truth.csv");
    let emu = emulator_with_truth(&frames, seed, Some(&truth_file));
    wait_for_frames(&emu, 1);
    let plat = platform_file(d.path(), &emu, &frames);
    let (code, err) = finish(spawn_run(d.path(), AVOID, &plat));
    assert_eq!(code, Some(0), "{err}");
    // The driver's clock starts at its connection: its first command on the emulator's clock.
    let connected_s = emu
        .commands()
        .iter()
        .find(|c| c.line == ":SCM0")
        .expect("the driver connected")
        .t_s;
    emu.shutdown();
    let run = run_dir(d.path());
    let trials = table(&run, "trials");
    let steps = table(&run, "steps");
    // No truth on hardware: the run's own true columns are NaN.
    assert!(floats(&steps, "x_true_um").iter().all(|v| v.is_nan()));
    let truth = truth_log(&truth_file);
    assert!(
        truth
            .windows(2)
            .all(|w| w[1].0 >= w[0].0 && w[1].0 - w[0].0 <= 0.0101),
        "the truth log is in time order, at most one period between samples"
    );
    let duration_s = floats(&trials, "duration_s")[0];
    let t_begin_s = floats(&steps, "t_s")[0] + connected_s;
    assert!(truth.last().unwrap().0 >= t_begin_s + duration_s);
    let c = exact_clearance(&truth, &[avoid_obstacle()]);
    Accuracy {
        outcome: strings(&trials, "outcome")[0].clone(),
        duration_s,
        min_rho_um: c.min_rho_um,
        collision: c.collision,
        mean_err_um: mean_err_um(&truth, t_begin_s, duration_s),
    }
}

/// The same trial on the embedded simulation (simulated time, run seed `seed`), judged the same
/// way from its `trace` and `steps` true columns.
fn embedded_accuracy(seed: u64) -> Accuracy {
    let d = tempfile::tempdir().unwrap();
    let seed = seed.to_string();
    let (code, err) = finish(spawn_run_on(d.path(), AVOID, None, &["--seed", &seed]));
    assert_eq!(code, Some(0), "{err}");
    let run = run_dir(d.path());
    let trials = table(&run, "trials");
    let trace = table(&run, "trace");
    let steps = table(&run, "steps");
    let mut truth: Vec<(f64, [f64; 2])> = Vec::new();
    for df in [&trace, &steps] {
        let (t, x, y) = (
            floats(df, "t_s"),
            floats(df, "x_true_um"),
            floats(df, "y_true_um"),
        );
        truth.extend((0..t.len()).map(|i| (t[i], [x[i], y[i]])));
    }
    truth.sort_by(|a, b| a.0.total_cmp(&b.0));
    let c = exact_clearance(&truth, &[avoid_obstacle()]);
    Accuracy {
        outcome: strings(&trials, "outcome")[0].clone(),
        duration_s: floats(&trials, "duration_s")[0],
        min_rho_um: c.min_rho_um,
        collision: c.collision,
        mean_err_um: floats(&trials, "mean_err_um")[0],
    }
}

/// Emulated results are checked against the band [min − margin, max + margin] of the same trial
/// on the embedded sim over `SIM_SEEDS`. The emulated and simulated trials are different random
/// draws (emulator physics and SEM noise seeded apart from the sim's unit seeds) and the wall
/// clock moves every control instant by milliseconds, so a tolerance is a spread, not a
/// rounding error. Measured (table in docs/hardware.md): 11 emulated runs gave duration
/// 12.9–19.0 s, min ρ 9.79–10.57 µm, mean error 7.4–9.2 µm (6 runs); the sim over 17 seeds
/// 12.7–19.3 s, 9.78–10.91 µm, 7.2–9.0 µm. The margins cover the emulated values seen outside
/// the band of `SIM_SEEDS` with room to spare.
const SIM_SEEDS: std::ops::RangeInclusive<u64> = 1..=6;
const DURATION_MARGIN_S: f64 = 4.0;
const MIN_RHO_MARGIN_UM: f64 = 0.75;
const MEAN_ERR_MARGIN_UM: f64 = 1.5;

/// `value` inside [min − margin, max + margin] of `band`.
fn assert_in_band(what: &str, value: f64, band: &[f64], margin: f64) {
    let lo = band.iter().copied().fold(f64::INFINITY, f64::min) - margin;
    let hi = band.iter().copied().fold(f64::NEG_INFINITY, f64::max) + margin;
    assert!(
        (lo..=hi).contains(&value),
        "{what} = {value} outside [{lo}, {hi}] (the embedded sim's {band:?} ± {margin})"
    );
}

#[test]
fn an_obstacle_trial_on_the_emulated_platform_keeps_the_true_clearance_like_the_embedded_sim() {
    let emu = emulated_accuracy(21);
    println!("emulated: {emu:?}");
    assert_eq!(emu.outcome, "completed", "{emu:?}");
    assert!(!emu.collision, "{emu:?}");
    // The path passes 1 µm from the centre: the tip detoured outside the safety disc.
    assert!(
        emu.min_rho_um >= AVOID_R_S_UM,
        "true min ρ = {} µm inside r_s = {AVOID_R_S_UM} µm",
        emu.min_rho_um
    );
    let sims: Vec<Accuracy> = SIM_SEEDS.map(embedded_accuracy).collect();
    println!("embedded: {sims:?}");
    for sim in &sims {
        assert_eq!(emu.outcome, sim.outcome, "{sim:?}");
    }
    let band = |f: fn(&Accuracy) -> f64| sims.iter().map(f).collect::<Vec<f64>>();
    assert_in_band(
        "duration_s",
        emu.duration_s,
        &band(|a| a.duration_s),
        DURATION_MARGIN_S,
    );
    assert_in_band(
        "min_rho_um",
        emu.min_rho_um,
        &band(|a| a.min_rho_um),
        MIN_RHO_MARGIN_UM,
    );
    assert_in_band(
        "mean_err_um",
        emu.mean_err_um,
        &band(|a| a.mean_err_um),
        MEAN_ERR_MARGIN_UM,
    );
}
