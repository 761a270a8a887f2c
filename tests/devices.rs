//! The device layer: platform files, the watchdog and safe stop, the wall-clock loop, and the
//! truth invariant, through the library API (closed loop on test doubles) and the CLI.

mod common;

use common::{floats, root, table};
use nanompc::axis::Axis;
use nanompc::device::testing::{
    sim_device, AnalyticVelocityModel, FaultySensor, FaultyStage, KinematicStage, SensorFault,
    StageFault,
};
use nanompc::device::{Actuator, Clock, ClockKind, Interruptible, Positioner, SimStage};
use nanompc::geometry::Path;
use nanompc::live::LiveHooks;
use nanompc::mpc::{
    run_closed_loop, ClosedLoopConfig, Controller, IdealSensor, MpcConfig, TrialOutcome, TrialRun,
    Watchdog,
};
use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

fn controller(len_um: f64) -> Controller {
    let model = AnalyticVelocityModel::paper_like();
    let path = Arc::new(Path::line([0.0, 0.0], [len_um, 0.0]).unwrap());
    Controller::new(MpcConfig::default(), path, &[], Arc::new(model)).unwrap()
}

fn stage() -> (SimStage, nanompc::device::TruthHandle) {
    sim_device(KinematicStage::new(
        AnalyticVelocityModel::paper_like(),
        [0.0, 0.0],
    ))
}

/// Both axes have a stop requested and no active drive after the trial.
fn all_stopped(st: &dyn Positioner) -> bool {
    [Axis::X, Axis::Y]
        .iter()
        .all(|&a| st.status(a).unwrap().requested.is_none())
}

fn run(
    st: &mut dyn Positioner,
    truth: Option<&dyn nanompc::device::Truth>,
    sensor: &mut dyn nanompc::mpc::PositionSensor,
    wd: Watchdog,
) -> TrialRun {
    run_with(st, truth, sensor, wd, LiveHooks::default()).unwrap()
}

fn run_with(
    st: &mut dyn Positioner,
    truth: Option<&dyn nanompc::device::Truth>,
    sensor: &mut dyn nanompc::mpc::PositionSensor,
    watchdog: Watchdog,
    live: LiveHooks,
) -> Result<TrialRun, nanompc::mpc::MpcError> {
    let mut ctl = controller(200.0);
    let cfg = ClosedLoopConfig {
        watchdog,
        live,
        ..ClosedLoopConfig::default()
    };
    run_closed_loop(st, truth, sensor, &mut ctl, &cfg)
}

/// A 200 µm trial whose sensor raises a flag from `after_s` on; `hooks` says which flag it is.
fn run_raising(
    seed: u64,
    after_s: f64,
    hooks: impl FnOnce(Arc<AtomicBool>) -> LiveHooks,
) -> (SimStage, Result<TrialRun, nanompc::mpc::MpcError>) {
    let (mut st, truth) = stage();
    let flag = Arc::new(AtomicBool::new(false));
    let mut sensor = FaultySensor {
        inner: IdealSensor::new(truth.clone(), 1.3, 0.1, seed).unwrap(),
        after_s,
        fault: SensorFault::Raise(flag.clone()),
    };
    let r = run_with(
        &mut st,
        Some(truth.as_ref()),
        &mut sensor,
        Watchdog::default(),
        hooks(flag),
    );
    (st, r)
}

#[test]
fn stop_request_aborts_with_stop_to_every_axis_and_keeps_steps() {
    let (st, r) = run_raising(1, 6.0, |flag| LiveHooks {
        stop_request: Some(flag),
        ..LiveHooks::default()
    });
    let r = r.unwrap();
    assert_eq!(r.summary.outcome, TrialOutcome::Aborted);
    assert_eq!(r.summary.outcome.as_str(), "aborted");
    assert_eq!(r.summary.reason, "stop requested");
    assert!(r.summary.stop_latency_s.is_finite() && r.summary.stop_latency_s >= 0.0);
    assert!(!r.steps.is_empty() && !r.trace.is_empty());
    // Stopped within one control period of the trigger (t ≥ 6 s at the SEM rate of 1.3 s).
    assert!(r.steps.last().unwrap().t_s < 6.0 + 1.3 + 1e-9);
    assert!(all_stopped(&st));
}

#[test]
fn interrupt_flag_stops_every_axis_and_ends_the_trial_as_an_interrupt() {
    let (st, r) = run_raising(2, 4.0, |flag| LiveHooks {
        interrupt: Some(flag),
        ..LiveHooks::default()
    });
    let e = r.unwrap_err();
    assert!(nanompc::interrupt::is_interrupt(&e), "{e}");
    assert!(all_stopped(&st));
}

#[test]
fn lost_frames_and_silence_abort() {
    for (fault, wd, expect) in [
        (
            SensorFault::LoseFrames,
            Watchdog {
                max_lost_frames: Some(3),
                ..Watchdog::default()
            },
            "lost frames: 3 frames in a row",
        ),
        (
            SensorFault::Silence,
            Watchdog {
                max_frame_age_s: Some(4.0),
                ..Watchdog::default()
            },
            "lost frames: the newest frame is",
        ),
    ] {
        let (mut st, truth) = stage();
        let mut sensor = FaultySensor {
            inner: IdealSensor::new(truth.clone(), 1.3, 0.1, 3).unwrap(),
            after_s: 8.0,
            fault,
        };
        let r = run(&mut st, Some(truth.as_ref()), &mut sensor, wd);
        assert_eq!(r.summary.outcome, TrialOutcome::Aborted);
        assert!(r.summary.reason.starts_with(expect), "{}", r.summary.reason);
        assert!(all_stopped(&st));
    }
}

#[test]
fn device_error_aborts_and_stop_goes_to_every_axis() {
    let (sim, truth) = stage();
    let mut st = FaultyStage::new(sim, StageFault::DisconnectAfter { after_s: 7.0 });
    let mut sensor = IdealSensor::new(truth.clone(), 1.3, 0.1, 4).unwrap();
    let r = run(
        &mut st,
        Some(truth.as_ref()),
        &mut sensor,
        Watchdog::default(),
    );
    assert_eq!(r.summary.outcome, TrialOutcome::Aborted);
    assert!(
        r.summary
            .reason
            .starts_with("device error: failing test stage: disconnected"),
        "{}",
        r.summary.reason
    );
    for a in [Axis::X, Axis::Y] {
        assert!(st.stop_count(a) > 0, "no stop sent to {a}");
    }
    assert!(!r.steps.is_empty());
}

/// A deadline overrun (issue 11): on a paced (wall-clock) simulation every `set_drive` takes
/// 50 ms, so the first control step is applied ≥ 50 ms after its instant, beyond `deadline_s` =
/// 20 ms. The watchdog ends the trial `aborted` with the overrun's reason, the last two commands
/// are the safe stop to x and y, and the steps so far are kept.
#[test]
fn a_deadline_overrun_aborts_with_a_stop_to_every_axis() {
    let (sim, truth) = stage();
    let mut st = FaultyStage::new(
        sim.paced_to_wall_clock(),
        StageFault::SlowDrive {
            delay: std::time::Duration::from_millis(50),
        },
    );
    let mut sensor = IdealSensor::new(truth.clone(), 0.2, 0.0, 6).unwrap();
    let r = run(
        &mut st,
        Some(truth.as_ref()),
        &mut sensor,
        Watchdog {
            deadline_s: Some(0.02),
            ..Watchdog::default()
        },
    );
    assert_eq!(r.summary.outcome, TrialOutcome::Aborted);
    assert!(
        r.summary
            .reason
            .starts_with("deadline overrun at step 0: applied"),
        "{}",
        r.summary.reason
    );
    assert!(
        r.summary.reason.ends_with("(deadline_s = 0.02 s)"),
        "{}",
        r.summary.reason
    );
    assert_eq!(r.summary.deadline_misses, 1);
    // The step that overran is in the table, with its measured compute time (≥ one slow call).
    assert_eq!(r.steps.len(), 1);
    let last = &r.steps[0];
    assert!(last.deadline_miss && last.compute_s >= 0.05, "{last:?}");
    // The safe stop: a stop to every axis after the last step's commands.
    let stops = st.stops.lock().unwrap().clone();
    assert!(stops.len() >= 2, "{stops:?}");
    assert_eq!(stops[stops.len() - 2..], [Axis::X, Axis::Y], "{stops:?}");
    for a in [Axis::X, Axis::Y] {
        assert!(st.stop_count(a) >= 1, "no stop to {a}");
    }
    assert!(all_stopped(&st));
    assert!(r.summary.stop_latency_s.is_finite() && r.summary.stop_latency_s >= 0.0);
    println!(
        "deadline overrun: trigger to stop commands {:.3} ms (paced simulation, test double)",
        r.summary.stop_latency_s * 1e3
    );
}

#[test]
fn paced_simulation_runs_the_wall_clock_loop_with_the_same_trajectory() {
    let run_paced = |paced: bool| {
        let (mut st, truth) = stage();
        if paced {
            st = st.paced_to_wall_clock();
        }
        let mut sensor = IdealSensor::new(truth.clone(), 0.2, 0.0, 5).unwrap();
        let mut ctl = controller(4.0);
        let cfg = ClosedLoopConfig {
            max_duration_s: Some(3.0),
            watchdog: Watchdog {
                deadline_s: Some(10.0),
                ..Watchdog::default()
            },
            ..ClosedLoopConfig::default()
        };
        let kind = st.kind();
        (
            kind,
            run_closed_loop(&mut st, Some(truth.as_ref()), &mut sensor, &mut ctl, &cfg).unwrap(),
        )
    };
    let (k_fast, fast) = run_paced(false);
    let (k_wall, wall) = run_paced(true);
    assert_eq!((k_fast, k_wall), (ClockKind::Simulated, ClockKind::Wall));
    // The same trajectory; the wall-clock loop waits in chunks of at most 10 ms, so positions
    // agree to rounding.
    assert_eq!(fast.trace.len(), wall.trace.len());
    for (a, b) in fast.trace.iter().zip(&wall.trace) {
        assert!((a.t_s - b.t_s).abs() < 1e-9 && (a.x_true_um - b.x_true_um).abs() < 1e-9);
    }
    assert_eq!(fast.steps.len(), wall.steps.len());
    for s in &wall.steps {
        assert!(
            s.compute_s > 0.0 && s.late_s >= 0.0 && s.frame_age_s >= 0.0,
            "{s:?}"
        );
        assert!(!s.deadline_miss);
    }
    assert!(fast
        .steps
        .iter()
        .all(|s| s.late_s == 0.0 && !s.deadline_miss));
}

#[test]
fn interruptible_positioner_stops_native_loops() {
    let (mut st, _) = stage();
    let d = nanompc::plant::Drive::new(60.0, 10.0, nanompc::axis::Direction::Forward, 1e3).unwrap();
    st.set_drive(Axis::X, d).unwrap();
    let (int, stop) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicBool::new(false)),
    );
    let mut g = Interruptible::new(&mut st, int.clone(), stop);
    g.advance(0.5).unwrap();
    int.store(true, Ordering::SeqCst);
    let e = g.advance(0.5).unwrap_err().to_string();
    assert_eq!(e, "stopped: interrupted (Ctrl-C)");
    assert!((st.now_s() - 0.5).abs() < 1e-12);
    assert!(all_stopped(&st));
}

// ---- CLI: platform files -------------------------------------------------------------------

/// Runs `script` (text) with extra arguments; returns (exit code, stderr, run folder).
fn run_script(text: &str, extra: &[&str]) -> (Option<i32>, String, tempfile::TempDir, PathBuf) {
    let d = tempfile::tempdir().unwrap();
    let script = d.path().join("s.rhai");
    std::fs::write(&script, text).unwrap();
    let out = d.path().join("runs");
    let o = Command::new(env!("CARGO_BIN_EXE_nanompc"))
        .current_dir(root())
        .arg("run")
        .arg(&script)
        .arg("--out")
        .arg(&out)
        .arg("--quiet")
        .args(extra)
        .output()
        .unwrap();
    let run = std::fs::read_dir(&out)
        .ok()
        .and_then(|mut r| r.next())
        .map(|e| e.unwrap().path())
        .unwrap_or_default();
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
        d,
        run,
    )
}

const SHORT_TRIAL: &str = r#"
let p = path(#{ kind: "line", start_um: [0.0, 0.0], end_um: [15.0, 0.0] });
let r = trial(#{ path: p, max_duration_s: 30.0 });
print(r.outcome);
"#;

#[test]
fn sim_platform_file_gives_the_embedded_platform_tables() {
    let (c0, e0, _d0, run0) = run_script(SHORT_TRIAL, &[]);
    assert_eq!(c0, Some(0), "{e0}");
    let plat = root().join("characterization/platforms/sim.toml");
    let (c1, e1, _d1, run1) = run_script(SHORT_TRIAL, &["--platform", plat.to_str().unwrap()]);
    assert_eq!(c1, Some(0), "{e1}");
    let (a, b) = (table(&run0, "trials"), table(&run1, "trials"));
    // Every simulated quantity is equal (solver timings are wall-clock measurements).
    for c in [
        "outcome",
        "mean_err_um",
        "max_err_um",
        "duration_s",
        "steps",
        "reason",
    ] {
        let (x, y) = (a.column(c).unwrap(), b.column(c).unwrap());
        assert_eq!(format!("{x:?}"), format!("{y:?}"), "{c}");
    }
    assert!(a.column("reason").is_ok() && a.column("stop_latency_s").is_ok());
    let steps = table(&run0, "steps");
    for c in ["compute_s", "frame_age_s", "late_s", "deadline_miss"] {
        assert!(steps.column(c).is_ok(), "steps has no {c}");
    }
}

/// The shipped sim platform with its `[microscope]` table replaced by `microscope` (TOML), in
/// `dir`.
fn sim_platform_with(dir: &std::path::Path, microscope: &str) -> PathBuf {
    let shipped = common::sim_platform_text();
    let i = shipped.find("[microscope]").expect("a [microscope] table");
    let text = format!("{}{microscope}", &shipped[..i]);
    let p = dir.join("platform.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// Median spacing of the frames a trial's SEM localized [s].
fn frame_period_s(run: &std::path::Path) -> f64 {
    let t = floats(&table(run, "trial_localization"), "t_s");
    assert!(t.len() >= 3, "{t:?}");
    let mut d: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    d.sort_by(f64::total_cmp);
    d[d.len() / 2]
}

const SEM_TRIAL: &str = r#"
let p = path(#{ kind: "line", start_um: [0.0, 0.0], end_um: [15.0, 0.0] });
let r = trial(#{ path: p, sensor: "sem", max_duration_s: 60.0 OPTS });
print(r.outcome);
"#;

/// Issue 11 audit: a sim platform's `[microscope] scan_mode` is the default of `trial()`'s
/// simulated SEM (mode 2: 2.40 s per frame); the script's `scan_mode` still wins (mode 1: 1.3 s).
#[test]
fn a_sim_platform_scan_mode_sets_the_frame_period_of_trials() {
    let d = tempfile::tempdir().unwrap();
    let plat = sim_platform_with(d.path(), "[microscope]\nsource = \"sim\"\nscan_mode = 2\n");
    let p = plat.to_str().unwrap();
    let mode2 = nanompc::vision::SemConfig {
        scan_mode: 2,
        ..Default::default()
    }
    .effective_frame_time_s();
    assert!((mode2 - 2.40).abs() < 0.01, "{mode2}");
    for (opts, want) in [("", mode2), (", scan_mode: 1", 1.3)] {
        let (c, e, _d, run) = run_script(&SEM_TRIAL.replace(" OPTS", opts), &["--platform", p]);
        assert_eq!(c, Some(0), "{e}");
        let got = frame_period_s(&run);
        assert!(
            (got - want).abs() < 0.05,
            "options `{opts}`: frames every {got} s, want {want} s"
        );
    }
}

/// A recorded or live microscope cannot image a simulated stage: `trial()` with the SEM and
/// `sweep()` with source "sem" on such a platform's sim stage are refused, naming the platform
/// file, the key and the allowed value (the ideal sensor, which uses no microscope, still runs).
#[test]
fn a_live_microscope_on_a_sim_stage_is_refused_for_the_sem() {
    let d = tempfile::tempdir().unwrap();
    let plat = sim_platform_with(
        d.path(),
        "[microscope]\nsource = \"replay\"\npath = \"frames\"\n",
    );
    let p = plat.to_str().unwrap();
    let sweep = "sweep(#{ axes: [\"x\"], directions: [\"forward\"], frequencies_hz: [10.0], \
                 amplitudes_v: [60.0] }, #{ source: \"sem\" });";
    for (what, script) in [
        ("trial", SEM_TRIAL.replace(" OPTS", "")),
        ("sweep", sweep.into()),
    ] {
        let (c, e, _d, _) = run_script(&script, &["--platform", p]);
        assert_ne!(c, Some(0), "{what}: {e}");
        for part in [
            format!("{what}(): platform file {p}: [microscope] source:"),
            "`replay` cannot image the simulated stage".into(),
            "the allowed value is \"sim\"".into(),
        ] {
            assert!(e.contains(&part), "{what}: no `{part}` in {e}");
        }
    }
    // The ideal sensor does not use the microscope.
    let (c, e, _d, _) = run_script(SHORT_TRIAL, &["--platform", p]);
    assert_eq!(c, Some(0), "{e}");
}

#[test]
fn physical_platform_refuses_truth_and_names_an_unreachable_controller() {
    let d = tempfile::tempdir().unwrap();
    let plat = d.path().join("lab.toml");
    std::fs::write(
        &plat,
        "name = \"lab\"\n[stage]\ndriver = \"smaract-mcs\"\naddress = \"127.0.0.1:9\"\n\
         timeout_ms = 200\nreconnect_attempts = 0\n[stage.axes.x]\nchannel = 0\n\
         [stage.axes.y]\nchannel = 1\n[microscope]\nsource = \"replay\"\npath = \"frames\"\n",
    )
    .unwrap();
    let p = plat.to_str().unwrap();
    // An ideal sensor needs ground truth.
    let (c, e, _d1, _) = run_script(SHORT_TRIAL, &["--platform", p]);
    assert_ne!(c, Some(0));
    assert!(e.contains("sensor `ideal` reads the true position"), "{e}");
    assert!(e.contains("stage driver `smaract-mcs`"), "{e}");
    // A truth sweep too.
    let sweep = "sweep(#{ axes: [\"x\"], frequencies_hz: [10.0], amplitudes_v: [60.0] }, #{});";
    let (c, e, _d2, _) = run_script(sweep, &["--platform", p]);
    assert_ne!(c, Some(0));
    assert!(e.contains("source `truth` reads the true position"), "{e}");
    // platform() in a script selects the same; nothing listens at the address: the stage
    // cannot be opened, and the error names the device.
    let script = format!(
        "let p = platform({p:?});\nprint(p.stage);\nlet q = path(#{{ kind: \"line\", start_um: \
         [0.0, 0.0], end_um: [15.0, 0.0] }});\ntrial(#{{ path: q, sensor: \"sem\" }});\n"
    );
    let (c, e, _d3, _) = run_script(&script, &[]);
    assert_ne!(c, Some(0));
    assert!(e.contains("127.0.0.1:9"), "{e}");
}

/// On a physical stage, what only a simulation has is refused before anything moves, with the
/// platform and what to do: `stage()` without a kind (there is no simulated stage to give) and
/// a `[microscope] source = "sim"` (the simulated SEM draws the probe at the true position).
#[test]
fn physical_platform_refuses_a_simulated_stage_or_microscope() {
    let d = tempfile::tempdir().unwrap();
    let lab = "name = \"lab\"\n[stage]\ndriver = \"smaract-mcs\"\naddress = \"127.0.0.1:9\"\n\
               timeout_ms = 200\nreconnect_attempts = 0\n[stage.axes.x]\nchannel = 0\n\
               [stage.axes.y]\nchannel = 1\n[microscope]\n";
    let replay = d.path().join("replay.toml");
    std::fs::write(
        &replay,
        format!("{lab}source = \"replay\"\npath = \"frames\"\n"),
    )
    .unwrap();
    let (c, e, _d1, _) = run_script(
        "let s = stage();",
        &["--platform", replay.to_str().unwrap()],
    );
    assert_eq!(c, Some(1), "{e}");
    assert!(e.contains("physical `smaract-mcs` stage"), "{e}");
    assert!(e.contains("kind: \"physics\" or \"ideal\""), "{e}");
    // A simulated stage named explicitly is still available (a side simulation).
    let (c, e, _d2, _) = run_script(
        "let s = stage(#{ kind: \"physics\" });",
        &["--platform", replay.to_str().unwrap()],
    );
    assert_eq!(c, Some(0), "{e}");
    let sim_sem = d.path().join("sim_sem.toml");
    std::fs::write(&sim_sem, format!("{lab}source = \"sim\"\n")).unwrap();
    let trial = "let q = path(#{ kind: \"line\", start_um: [0.0, 0.0], end_um: [15.0, 0.0] });\n\
                 trial(#{ path: q, sensor: \"sem\" });";
    let (c, e, _d3, _) = run_script(trial, &["--platform", sim_sem.to_str().unwrap()]);
    assert_eq!(c, Some(1), "{e}");
    assert!(e.contains("physical stage does not have"), "{e}");
    assert!(e.contains("replay, folder or capture"), "{e}");
}

/// `realtime = true` in a platform file paces every trial of a sim platform to the wall clock
/// (the script's `realtime` option says the same per trial): the loop measures its timing
/// columns instead of writing simulated zeros, and the trajectory is the unpaced one.
#[test]
fn a_realtime_platform_paces_its_trials_to_the_wall_clock() {
    let d = tempfile::tempdir().unwrap();
    let plat = d.path().join("paced.toml");
    let text =
        common::sim_platform_text().replace("name = \"sim\"", "name = \"paced\"\nrealtime = true");
    std::fs::write(&plat, text).unwrap();
    let short = "let p = path(#{ kind: \"line\", start_um: [0.0, 0.0], end_um: [3.0, 0.0] });\n\
                 let r = trial(#{ path: p, max_duration_s: 10.0 });\nprint(r.outcome);";
    let (c0, e0, _d0, run0) = run_script(short, &[]);
    assert_eq!(c0, Some(0), "{e0}");
    let (c1, e1, _d1, run1) = run_script(short, &["--platform", plat.to_str().unwrap()]);
    assert_eq!(c1, Some(0), "{e1}");
    let (free, paced) = (table(&run0, "steps"), table(&run1, "steps"));
    let compute =
        |t: &polars::prelude::DataFrame| -> f64 { common::floats(t, "compute_s").iter().sum() };
    assert_eq!(compute(&free), 0.0, "simulated time writes no compute time");
    assert!(
        compute(&paced) > 0.0,
        "a paced loop measures its compute time"
    );
    // The same trajectory (the paced loop waits in chunks of ≤ 10 ms: equal to rounding).
    assert_eq!(free.height(), paced.height());
    for c in ["x_um", "y_um"] {
        let col = |t: &polars::prelude::DataFrame| common::floats(t, c);
        for (a, b) in col(&free).iter().zip(col(&paced)) {
            assert!((a - b).abs() < 1e-6, "{c}: {a} vs {b}");
        }
    }
}

/// Issue 10 item 20 for sweeps: Ctrl-C stops a sweep inside a unit (at the next clock advance),
/// not only between units. One unit measures for 10⁶ simulated seconds — many minutes of CPU —
/// so the run can only end promptly with exit 130 if the unit itself sees the interrupt.
#[test]
fn ctrl_c_stops_a_sweep_inside_its_unit() {
    let d = tempfile::tempdir().unwrap();
    let script = d.path().join("s.rhai");
    std::fs::write(
        &script,
        "sweep(#{ axes: [\"x\"], directions: [\"forward\"], frequencies_hz: [20.0], \
         amplitudes_v: [90.0], window_s: 1000000.0, max_speed_um_s: 0.0001 }, #{});\n",
    )
    .unwrap();
    let out = d.path().join("runs");
    let mut child = Command::new(env!("CARGO_BIN_EXE_nanompc"))
        .current_dir(root())
        .arg("run")
        .arg(&script)
        .arg("--out")
        .arg(&out)
        .arg("--quiet")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait until the run folder exists (the unit is running), then send SIGINT.
    let t0 = std::time::Instant::now();
    while std::fs::read_dir(&out).map_or(true, |mut r| r.next().is_none()) {
        assert!(t0.elapsed().as_secs() < 60, "the run never started");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(500));
    let ok = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
    let status = child.wait().unwrap();
    let mut err = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
    assert_eq!(status.code(), Some(130), "{err}");
    let runs = nanompc::store::list_runs(&out).unwrap();
    assert_eq!(runs[0].status.as_str(), "interrupted");
}
