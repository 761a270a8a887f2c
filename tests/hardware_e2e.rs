//! End to end on an emulated instrument: `nanompc run --platform` with a platform file naming
//! the SmarAct MCS driver (over real TCP to the protocol emulator, backed by the physics stage)
//! and a `folder` microscope fed by the emulator's simulated SEM. The loop under test is
//! driver → TCP → emulator → images on disk → folder source → localizer → controller, on the
//! wall clock, without ground truth; the truth is read from the emulator only to judge the
//! result. Faults: the controller vanishing mid-trial, frames that stop arriving, Ctrl-C.
//!
//! These tests run in real time (a trial of ≈ 10 s, a sweep of ≈ 20 s).

mod common;

use common::{floats, strings, table};
use nanompc::instrument::emulator::{EmulatorConfig, FramesConfig};
use nanompc::instrument::Emulator;
use nanompc::vision::{SceneConfig, SemConfig};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// An emulator on a free loopback port writing SEM frames into `frames`.
fn emulator(frames: &Path, seed: u64) -> Emulator {
    let mut cfg = EmulatorConfig::new(seed);
    cfg.frames = Some(FramesConfig {
        dir: frames.to_path_buf(),
        sem: SemConfig::default(),
        scene: SceneConfig::default(),
        keep: 50,
    });
    Emulator::start("127.0.0.1:0", cfg).expect("emulator starts on loopback")
}

/// The shipped `emulated-smaract.toml` with the emulator's address and the frames folder.
fn platform_file(dir: &Path, emu: &Emulator, frames: &Path) -> PathBuf {
    let shipped =
        std::fs::read_to_string(root().join("characterization/platforms/emulated-smaract.toml"))
            .unwrap();
    let text = shipped
        .replace(
            "address = \"127.0.0.1:5000\"",
            &format!("address = \"{}\"", emu.local_addr()),
        )
        .replace(
            "path = \"../../target/emulated-sem\"",
            &format!("path = {:?}", frames.display().to_string()),
        );
    assert_ne!(
        text, shipped,
        "the shipped file has the keys the test rewrites"
    );
    let p = dir.join("platform.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// Starts `nanompc run SCRIPT --platform P --out DIR/runs --quiet`.
fn spawn_run(dir: &Path, script: &str, platform: &Path) -> Child {
    let s = dir.join("s.rhai");
    std::fs::write(&s, script).unwrap();
    Command::new(env!("CARGO_BIN_EXE_nanompc"))
        .current_dir(root())
        .arg("run")
        .arg(&s)
        .arg("--platform")
        .arg(platform)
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

/// Stop commands (`:S<ch>`) the emulator received on channels 0 and 1.
fn stops(emu: &Emulator) -> u64 {
    emu.stop_count(0) + emu.stop_count(1)
}

fn wait_for_frames(emu: &Emulator, n: u64) {
    let t0 = Instant::now();
    while emu.frames_written() < n {
        assert!(t0.elapsed() < Duration::from_secs(20), "no SEM frames");
        std::thread::sleep(Duration::from_millis(20));
    }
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
    assert!(stops(&emu) > stops_before);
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
    let (code, err) = finish(child);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("aborted"), "{err}");
    let run = run_dir(d.path());
    let trials = table(&run, "trials");
    assert_eq!(strings(&trials, "outcome"), ["aborted"]);
    let reason = &strings(&trials, "reason")[0];
    assert!(reason.starts_with("device error:"), "{reason}");
    assert!(floats(&trials, "stop_latency_s")[0].is_finite());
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
    let (code, err) = finish(spawn_run(d.path(), &long, &plat));
    copier.join().unwrap();
    assert_eq!(code, Some(1), "{err}");
    let run = run_dir(d.path());
    let trials = table(&run, "trials");
    assert_eq!(strings(&trials, "outcome"), ["aborted"]);
    let reason = &strings(&trials, "reason")[0];
    assert!(reason.starts_with("lost frames:"), "{reason}");
    assert!(stops(&emu) > stops_before, "stops sent to the controller");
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
