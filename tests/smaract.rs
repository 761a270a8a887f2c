//! The SmarAct MCS driver against the emulator, through real TCP on loopback: step bursts move
//! the emulated physics stage as the physics stage predicts, error replies surface as
//! `Controller` errors, latency and timeouts, the link drop and the reconnect policy, stops on
//! every error path and on drop, the driver's `device::Actuator` role on the wall clock, and the
//! `nanompc emulate smaract` binary with its frames folder and truth log.

use nanompc::axis::{Axis, Direction};
use nanompc::device::{Actuator, Clock, ClockKind, DeviceError};
use nanompc::instrument::emulator::{frame_name, EmulatorConfig, FramesConfig, LoggedCommand};
use nanompc::instrument::mcs::{ChannelStatus, Command, Reply};
use nanompc::instrument::smaract::McsLink;
use nanompc::instrument::{Emulator, SmaractConfig, SmaractStage};
use nanompc::plant::{Drive, PhysicsStage, Stage};
use nanompc::vision::{Frame, Localizer, LocalizerConfig, SceneConfig, Sem, SemConfig};
use std::io::BufRead;
use std::time::{Duration, Instant};

fn wait_until(what: &str, timeout_s: f64, mut ok: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !ok() {
        assert!(
            t0.elapsed().as_secs_f64() < timeout_s,
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn emulator(cfg: EmulatorConfig) -> Emulator {
    Emulator::start("127.0.0.1:0", cfg).expect("emulator starts on loopback")
}

fn config_for(emu: &Emulator) -> SmaractConfig {
    let mut c = SmaractConfig::new(emu.local_addr().to_string());
    c.timeout_ms = 2000;
    c.reconnect_backoff_ms = 10;
    c
}

fn drive(a: f64, f: f64, d: Direction) -> Drive {
    Drive::new(a, f, d, 1000.0).unwrap()
}

/// Commands of one connection received after `from` (index into the log).
fn lines_of(log: &[LoggedCommand], connection: u32) -> Vec<String> {
    log.iter()
        .filter(|c| c.connection == connection)
        .map(|c| c.line.clone())
        .collect()
}

fn stops(emu: &Emulator) -> [u64; 3] {
    [0, 1, 2].map(|c| emu.stop_count(c))
}

/// Displacement of `axis` for `steps` periods of `d` started at emulator time `t_start_s`, as the
/// physics stage computes it (fresh stage, same seed).
fn physics_prediction(seed: u64, axis: Axis, d: Drive, t_start_s: f64, steps: u32) -> f64 {
    let mut s = PhysicsStage::default_platform(seed);
    s.advance(t_start_s).unwrap();
    let p0 = s.true_position_um().unwrap()[axis.index()];
    s.set_drive(axis, d).unwrap();
    s.advance((steps as f64 - 0.5) * d.period_s()).unwrap();
    s.stop(axis).unwrap();
    s.advance(d.period_s()).unwrap();
    s.true_position_um().unwrap()[axis.index()] - p0
}

#[test]
fn step_burst_moves_the_stage_as_the_physics_predicts() {
    let seed = 11;
    let emu = emulator(EmulatorConfig::new(seed));
    let mut stage = SmaractStage::connect(config_for(&emu)).unwrap();
    assert_eq!(stage.controller_channels(), 3);
    assert_eq!(stage.interface_version(), (1, 0, 0));
    let p0 = emu.true_position_um();
    let d = drive(90.0, 20.0, Direction::Forward);
    // (a, f, d, T_h) = (90 V, 20 Hz, forward, 0.5 s) → 10 steps.
    stage.burst(Axis::X, &d, 0.5).unwrap();
    assert_eq!(
        stage.controller_status(Axis::X).unwrap(),
        ChannelStatus::Stepping
    );
    wait_until("the burst to end", 10.0, || {
        stage.controller_status(Axis::X).unwrap().is_idle()
    });
    let p1 = emu.true_position_um();
    let log = emu.commands();
    let mst = log
        .iter()
        .find(|c| c.line.starts_with(":MST"))
        .expect("a step command arrived");
    assert_eq!(mst.line, ":MST0,10,3686,20");
    assert_eq!(mst.reply, ":E0,0");
    // The emulator applied 3686 codes = 90.012 V; predict with that.
    let applied = drive(3686.0 * 100.0 / 4095.0, 20.0, Direction::Forward);
    let want = physics_prediction(seed, Axis::X, applied, mst.t_s, 10);
    let dx = p1[0] - p0[0];
    assert!(want > 5.0, "prediction {want} µm");
    // 1 %: the event-driven integrator's commits depend slightly on when the emulator is
    // queried (≈ 0.1 % seen); a wrong step count or amplitude code is off by ≥ 5 %.
    assert!(
        (dx - want).abs() < 0.01 * want,
        "moved {dx} µm, physics says {want} µm"
    );
    // Other axes did not move.
    assert!((p1[1] - p0[1]).abs() < 0.01 && (p1[2] - p0[2]).abs() < 0.01);
    // Stopped means stopped: no further step (one step ≈ 0.9 µm) after the burst.
    std::thread::sleep(Duration::from_millis(150));
    let rest = emu.true_position_um()[0] - p1[0];
    assert!(rest.abs() < 0.05, "moved {rest} µm after the burst");
}

#[test]
fn backward_drives_and_the_mounting_sign() {
    let emu = emulator(EmulatorConfig::new(4));
    let mut cfg = config_for(&emu);
    cfg.axes.get_mut(&Axis::Y).unwrap().direction_sign = -1;
    let mut stage = SmaractStage::connect(cfg).unwrap();
    let p0 = emu.true_position_um();
    stage
        .burst(Axis::X, &drive(80.0, 20.0, Direction::Backward), 0.3)
        .unwrap();
    // Forward on a positioner mounted the other way round moves the stage to −y.
    stage
        .burst(Axis::Y, &drive(80.0, 20.0, Direction::Forward), 0.3)
        .unwrap();
    wait_until("both bursts to end", 10.0, || {
        stage.controller_status(Axis::X).unwrap().is_idle()
            && stage.controller_status(Axis::Y).unwrap().is_idle()
    });
    let p1 = emu.true_position_um();
    assert!(p1[0] - p0[0] < -2.0, "x moved {}", p1[0] - p0[0]);
    assert!(p1[1] - p0[1] < -2.0, "y moved {}", p1[1] - p0[1]);
    let lines = lines_of(&emu.commands(), 1);
    assert!(lines.contains(&":MST0,-6,3276,20".to_string()), "{lines:?}");
    assert!(lines.contains(&":MST1,-6,3276,20".to_string()), "{lines:?}");
}

#[test]
fn error_replies_are_controller_errors_and_stop_every_channel() {
    let mut cfg = EmulatorConfig::new(2);
    cfg.error_rate = 1.0;
    let emu = emulator(cfg);
    let mut stage = SmaractStage::connect(config_for(&emu)).unwrap();
    let before = stops(&emu);
    let e = stage
        .burst(Axis::Y, &drive(50.0, 10.0, Direction::Forward), 1.0)
        .unwrap_err();
    match &e {
        DeviceError::Controller {
            code,
            text,
            channel,
            command,
            ..
        } => {
            assert_eq!((*code, *channel), (150, 1));
            assert_eq!(text, "command not processable");
            assert_eq!(command, ":MST1,10,2048,10");
        }
        other => panic!("expected a controller error, got {other:?}"),
    }
    assert!(e.to_string().contains("controller error 150"), "{e}");
    let after = stops(&emu);
    for ch in 0..3 {
        assert!(
            after[ch] > before[ch],
            "channel {ch}: stops {before:?} → {after:?}"
        );
    }
    // The link survives a controller error.
    assert!(stage.is_connected());
    assert!(stage.controller_status(Axis::Y).unwrap().is_idle());

    // What the driver refuses to send, the controller refuses too (raw link).
    let mut link = McsLink::open(&emu.local_addr().to_string(), Duration::from_secs(2)).unwrap();
    let bad = Command::MoveStep {
        channel: 0,
        steps: 10,
        amplitude: 5000,
        frequency_hz: 20,
    };
    assert_eq!(
        link.transact(&bad).unwrap(),
        Reply::Error {
            channel: 0,
            code: 7
        }
    );
    // A request the controller cannot represent is refused before sending, and stops too.
    let before = stops(&emu);
    let e = stage
        .burst(Axis::X, &drive(120.0, 10.0, Direction::Forward), 1.0)
        .unwrap_err();
    assert!(
        matches!(
            e,
            DeviceError::OutOfRange {
                field: "amplitude_v",
                ..
            }
        ),
        "{e}"
    );
    let after = stops(&emu);
    assert!((0..3).all(|ch| after[ch] > before[ch]));
}

#[test]
fn latency_within_the_timeout_works_beyond_it_times_out() {
    let mut cfg = EmulatorConfig::new(3);
    cfg.latency = Duration::from_millis(80);
    let emu = emulator(cfg);
    let mut stage = SmaractStage::connect(config_for(&emu)).unwrap();
    assert!(stage.controller_status(Axis::Z).unwrap().is_idle());
    let t0 = Instant::now();
    stage.controller_status(Axis::Z).unwrap();
    assert!(
        t0.elapsed() >= Duration::from_millis(80),
        "the latency was injected"
    );
    drop(stage);

    let mut short = config_for(&emu);
    short.timeout_ms = 20;
    short.reconnect_attempts = 0;
    match SmaractStage::connect(short) {
        Err(DeviceError::Timeout {
            command,
            timeout_ms,
            ..
        }) => {
            assert_eq!(command, ":SCM0");
            assert_eq!(timeout_ms, 20);
        }
        Err(e) => panic!("expected a timeout, got {e}"),
        Ok(_) => panic!("expected a timeout, got a connection"),
    }
}

#[test]
fn link_drop_is_disconnected_then_the_driver_reconnects_and_stops() {
    let mut cfg = EmulatorConfig::new(6);
    cfg.drop_after_s = Some(0.3);
    let emu = emulator(cfg);
    let mut stage = SmaractStage::connect(config_for(&emu)).unwrap();
    Actuator::set_drive(&mut stage, Axis::X, drive(60.0, 20.0, Direction::Forward)).unwrap();
    wait_until("the drop", 10.0, || emu.dropped_connections() == 1);
    let e = stage.controller_status(Axis::X).unwrap_err();
    assert!(matches!(e, DeviceError::Disconnected { .. }), "{e}");
    // The error path reconnected and stopped every channel on the new link; the held drive is
    // forgotten.
    assert_eq!(emu.connections(), 2);
    assert_eq!(stage.reconnects(), 1);
    assert!(stage.status(Axis::X).unwrap().requested.is_none());
    let second = lines_of(&emu.commands(), 2);
    for ch in 0..3 {
        assert!(second.contains(&format!(":S{ch}")), "{second:?}");
    }
    // Later calls work on the new link.
    wait_until("x to rest", 10.0, || {
        stage.controller_status(Axis::X).unwrap().is_idle()
    });
    assert_eq!(emu.connections(), 2);
}

#[test]
fn a_vanished_controller_is_disconnected_after_the_reconnect_policy() {
    let emu = emulator(EmulatorConfig::new(7));
    let mut cfg = config_for(&emu);
    cfg.reconnect_attempts = 2;
    let mut stage = SmaractStage::connect(cfg).unwrap();
    emu.shutdown();
    let e = stage.controller_status(Axis::Y).unwrap_err();
    assert!(matches!(e, DeviceError::Disconnected { .. }), "{e}");
    assert!(!stage.is_connected());
    let e = Actuator::set_drive(&mut stage, Axis::Y, drive(60.0, 20.0, Direction::Forward))
        .unwrap_err();
    assert!(e.to_string().contains("disconnected"), "{e}");
}

#[test]
fn dropping_the_driver_stops_every_channel() {
    let emu = emulator(EmulatorConfig::new(8));
    let mut cfg = config_for(&emu);
    cfg.burst_s = 5.0;
    let mut stage = SmaractStage::connect(cfg).unwrap();
    Actuator::set_drive(&mut stage, Axis::X, drive(70.0, 20.0, Direction::Forward)).unwrap();
    Actuator::set_drive(&mut stage, Axis::Y, drive(70.0, 20.0, Direction::Backward)).unwrap();
    let before = stops(&emu);
    drop(stage);
    let after = stops(&emu);
    for ch in 0..3 {
        assert_eq!(after[ch], before[ch] + 1, "channel {ch}");
    }
    let lines = lines_of(&emu.commands(), 1);
    assert_eq!(&lines[lines.len() - 3..], [":S0", ":S1", ":S2"]);
    // Within a period the axes rest (the 5 s bursts were cut short).
    std::thread::sleep(Duration::from_millis(120));
    let p = emu.true_position_um();
    std::thread::sleep(Duration::from_millis(200));
    let q = emu.true_position_um();
    assert!(
        (p[0] - q[0]).abs() < 0.05 && (p[1] - q[1]).abs() < 0.05,
        "still moving: {p:?} → {q:?}"
    );
    let mut link = McsLink::open(&emu.local_addr().to_string(), Duration::from_secs(2)).unwrap();
    for ch in 0..2 {
        assert_eq!(
            link.transact(&Command::GetStatus { channel: ch }).unwrap(),
            Reply::Status {
                channel: ch as i64,
                code: 0
            }
        );
    }
}

#[test]
fn the_actuator_role_holds_a_drive_by_renewing_bursts_on_the_wall_clock() {
    let seed = 9;
    let emu = emulator(EmulatorConfig::new(seed));
    let mut cfg = config_for(&emu);
    cfg.burst_s = 0.4;
    let mut stage = SmaractStage::connect(cfg).unwrap();
    assert_eq!(stage.kind(), ClockKind::Wall);
    let d = drive(60.0, 20.0, Direction::Forward);
    let p0 = emu.true_position_um();
    Actuator::set_drive(&mut stage, Axis::X, d).unwrap();
    let t0 = stage.now_s();
    stage.advance(1.2).unwrap();
    assert!(stage.now_s() - t0 >= 1.2, "advance waits in real time");
    // The status is what the driver commanded: held and, while its burst runs, active.
    let st = stage.status(Axis::X).unwrap();
    assert_eq!((st.requested, st.active), (Some(d), Some(d)));
    Actuator::stop(&mut stage, Axis::X).unwrap();
    assert_eq!(stage.status(Axis::X).unwrap().requested, None);
    wait_until("x to rest", 10.0, || {
        stage.controller_status(Axis::X).unwrap().is_idle()
    });
    // The stop ends the period being executed: within one period the driver counts it at rest.
    std::thread::sleep(Duration::from_millis(60));
    assert_eq!(stage.status(Axis::X).unwrap().active, None);
    let dx = emu.true_position_um()[0] - p0[0];
    let log = emu.commands();
    let bursts: Vec<&LoggedCommand> = log.iter().filter(|c| c.line.starts_with(":MST0")).collect();
    assert!(
        bursts.len() >= 4,
        "{} bursts in 1.2 s of 0.4 s bursts",
        bursts.len()
    );
    assert!(bursts.iter().all(|c| c.line == ":MST0,8,2457,20"));
    // Continuous motion from the first burst to the stop (ends with that period).
    let t_a = bursts[0].t_s;
    let t_b = log.iter().rfind(|c| c.line == ":S0").unwrap().t_s;
    let periods = ((t_b - t_a) * 20.0).ceil() as u32;
    let applied = drive(2457.0 * 100.0 / 4095.0, 20.0, Direction::Forward);
    let want = physics_prediction(seed, Axis::X, applied, t_a, periods);
    let step = want / periods as f64;
    assert!(
        (dx - want).abs() <= 1.5 * step.abs(),
        "moved {dx} µm, {periods} periods of physics give {want} µm"
    );
}

/// Sidecar time stamp of frame `n`, once its image is there too.
fn frame_time(dir: &std::path::Path, n: u64) -> Option<(f64, f64)> {
    let name = frame_name(n);
    if !dir.join(format!("{name}.png")).exists() {
        return None;
    }
    let text = std::fs::read_to_string(dir.join(format!("{name}.json"))).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    Some((v["t_s"].as_f64()?, v["line_period_s"].as_f64()?))
}

#[test]
fn frames_show_the_probe_where_the_emulated_stage_is() {
    let dir = tempfile::tempdir().unwrap();
    let sem = SemConfig {
        frame_time_s: Some(0.3),
        seed: 5,
        ..SemConfig::default()
    };
    let mut cfg = EmulatorConfig::new(5);
    cfg.frames = Some(FramesConfig {
        dir: dir.path().to_path_buf(),
        sem: sem.clone(),
        scene: SceneConfig::default(),
        keep: 0,
    });
    let emu = emulator(cfg);
    let mut stage = SmaractStage::connect(config_for(&emu)).unwrap();
    // 20 steps at 90 V move x by ≈ 17 µm (17 px).
    stage
        .burst(Axis::X, &drive(90.0, 20.0, Direction::Forward), 1.0)
        .unwrap();
    wait_until("the burst to end", 10.0, || {
        stage.controller_status(Axis::X).unwrap().is_idle()
    });
    let t_rest = emu.time_s();
    let truth = emu.true_position_um();
    assert!(truth[0] > 10.0, "x = {} µm", truth[0]);
    // The first frame scanned entirely after the stage came to rest.
    let mut n = 1;
    let mut found = None;
    wait_until("a frame after the move", 30.0, || {
        while let Some((t, lp)) = frame_time(dir.path(), n) {
            if t > t_rest {
                found = Some((n, t, lp));
                return true;
            }
            n += 1;
        }
        false
    });
    let (n, t, lp) = found.unwrap();
    let path = dir.path().join(format!("{}.png", frame_name(n)));
    let frame = Frame::load(&path, sem.scale_um_per_px, sem.origin_um(), t, lp).unwrap();
    let template = Sem::new(sem.clone(), SceneConfig::default())
        .unwrap()
        .probe_template(40, 40)
        .unwrap();
    let mut localizer = Localizer::new(template, LocalizerConfig::default()).unwrap();
    // Whole-frame search: the measurement does not depend on the truth.
    let m = localizer.localize(&frame, None).unwrap();
    assert!(m.status.is_valid(), "{m:?}");
    assert!(
        (m.x_um - truth[0]).abs() < 1.0 && (m.y_um - truth[1]).abs() < 1.0,
        "localized ({}, {}) µm, true ({}, {}) µm",
        m.x_um,
        m.y_um,
        truth[0],
        truth[1]
    );
    assert!(emu.frames_written() >= n);
}

#[test]
fn binary_emulator_serves_the_protocol_writes_frames_and_its_truth_log() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("frames");
    let truth = dir.path().join("truth.csv");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_nanompc"))
        .args([
            "emulate",
            "smaract",
            "--listen",
            "127.0.0.1:0",
            "--seed",
            "3",
        ])
        .arg("--frames-dir")
        .arg(&frames)
        .args(["--frame-time-s", "0.3", "--frames-keep", "50"])
        .arg("--truth-log")
        .arg(&truth)
        .args(["--truth-period-s", "0.02"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut first = String::new();
    out.read_line(&mut first).unwrap();
    let addr = first
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("unexpected first line {first:?}"))
        .to_string();
    assert!(addr.starts_with("127.0.0.1:"), "{addr}");
    let mut cfg = SmaractConfig::new(addr);
    cfg.timeout_ms = 2000;
    let mut stage = SmaractStage::connect(cfg).unwrap();
    stage
        .burst(Axis::X, &drive(80.0, 20.0, Direction::Forward), 0.3)
        .unwrap();
    assert_eq!(
        stage.controller_status(Axis::X).unwrap(),
        ChannelStatus::Stepping
    );
    wait_until("the burst to end", 10.0, || {
        stage.controller_status(Axis::X).unwrap().is_idle()
    });
    drop(stage);

    wait_until("three frames", 30.0, || {
        frames.join(format!("{}.png", frame_name(3))).exists()
    });
    let mut t_prev = -1.0;
    for n in 1..=3 {
        let name = frame_name(n);
        let sidecar: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(frames.join(format!("{name}.json"))).unwrap(),
        )
        .unwrap();
        let t = sidecar["t_s"].as_f64().unwrap();
        let lp = sidecar["line_period_s"].as_f64().unwrap();
        assert!(t > t_prev, "frame {n}: t_s {t} after {t_prev}");
        assert!((lp * 460.0 - 0.3).abs() < 1e-9, "line period {lp}");
        t_prev = t;
        let f = nanompc::vision::Frame::load(
            &frames.join(format!("{name}.png")),
            1.0,
            [0.0, 0.0],
            t,
            lp,
        )
        .unwrap();
        assert_eq!((f.width(), f.height()), (610, 460));
    }
    // Ctrl-C ends the emulator with exit code 130.
    let pid = child.id().to_string();
    let status = std::process::Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .unwrap();
    assert!(status.success());
    let code = child.wait().unwrap().code();
    assert_eq!(code, Some(130));
    // The truth log: the grid every 0.02 s and a sample at every command, complete lines; the
    // burst moved x forward (≈ 6 steps at 80 V).
    let text = std::fs::read_to_string(&truth).unwrap();
    assert!(text.ends_with('\n'));
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some(nanompc::instrument::emulator::TRUTH_LOG_HEADER)
    );
    let rows: Vec<Vec<String>> = lines
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect();
    let t: Vec<f64> = rows.iter().map(|r| r[0].parse().unwrap()).collect();
    assert!(t.windows(2).all(|w| w[1] >= w[0]), "in time order");
    let grid = rows.iter().filter(|r| r[4] == "period").count();
    assert!(grid as f64 >= t[t.len() - 1] / 0.02, "{grid} grid samples");
    assert!(rows.iter().filter(|r| r[4] == "command").count() >= 6);
    let x_end: f64 = rows[rows.len() - 1][1].parse().unwrap();
    assert!(x_end > 2.0, "x = {x_end} µm");
    // No temporary file is left under a final name; every image has its sidecar.
    for entry in std::fs::read_dir(&frames).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().into_owned();
        if let Some(stem) = name.strip_suffix(".png") {
            assert!(frames.join(format!("{stem}.json")).exists(), "{name}");
        }
    }
}

// ---- the reconnect policy, through a counting proxy ---------------------------------------

/// A TCP proxy in front of an emulator: it records the instant of every connection attempt,
/// closes the next `refuse` new connections at once (a controller that is not there; `u32::MAX`:
/// all of them) and forwards the others; [`Proxy::cut`] closes the forwarded connections (a
/// link drop). Its accept thread lives until the test process ends.
struct Proxy {
    addr: String,
    attempts: std::sync::Arc<std::sync::Mutex<Vec<Instant>>>,
    refuse: std::sync::Arc<std::sync::atomic::AtomicU32>,
    live: std::sync::Arc<std::sync::Mutex<Vec<std::net::TcpStream>>>,
}

impl Proxy {
    fn start(upstream: std::net::SocketAddr) -> Proxy {
        use std::sync::atomic::Ordering;
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let proxy = Proxy {
            addr: listener.local_addr().unwrap().to_string(),
            attempts: Default::default(),
            refuse: Default::default(),
            live: Default::default(),
        };
        let (attempts, refuse, live) = (
            proxy.attempts.clone(),
            proxy.refuse.clone(),
            proxy.live.clone(),
        );
        std::thread::spawn(move || {
            for client in listener.incoming() {
                let Ok(client) = client else { continue };
                attempts.lock().unwrap().push(Instant::now());
                let r = refuse.load(Ordering::SeqCst);
                if r > 0 {
                    if r != u32::MAX {
                        refuse.store(r - 1, Ordering::SeqCst);
                    }
                    drop(client);
                    continue;
                }
                let server = std::net::TcpStream::connect(upstream).unwrap();
                for (from, to) in [(&client, &server), (&server, &client)] {
                    let (mut from, mut to) = (from.try_clone().unwrap(), to.try_clone().unwrap());
                    std::thread::spawn(move || {
                        let _ = std::io::copy(&mut from, &mut to);
                        let _ = to.shutdown(std::net::Shutdown::Both);
                        let _ = from.shutdown(std::net::Shutdown::Both);
                    });
                }
                live.lock().unwrap().extend([client, server]);
            }
        });
        proxy
    }

    fn attempts(&self) -> Vec<Instant> {
        self.attempts.lock().unwrap().clone()
    }

    /// Closes every forwarded connection; the next `refuse` connections are closed at once.
    fn cut(&self, refuse: u32) {
        self.refuse
            .store(refuse, std::sync::atomic::Ordering::SeqCst);
        for s in self.live.lock().unwrap().drain(..) {
            let _ = s.shutdown(std::net::Shutdown::Both);
        }
    }
}

/// A driver through `proxy` with `attempts` reconnect attempts and a first back-off of 100 ms.
fn through(proxy: &Proxy, attempts: u32) -> SmaractStage {
    let mut cfg = SmaractConfig::new(proxy.addr.clone());
    cfg.timeout_ms = 2000;
    cfg.reconnect_attempts = attempts;
    cfg.reconnect_backoff_ms = 100;
    SmaractStage::connect(cfg).unwrap()
}

/// Issue 11 audit: a controller that stays away costs each failing call exactly 1 +
/// `reconnect_attempts` connection attempts (counted by the listener), `reconnect_backoff_ms`
/// apart and doubling (100, 200, 400 ms: lower bounds, with 20 % for scheduling).
#[test]
fn the_reconnect_policy_makes_one_plus_reconnect_attempts_tries_with_doubling_backoff() {
    let emu = emulator(EmulatorConfig::new(12));
    let proxy = Proxy::start(emu.local_addr());
    let mut stage = through(&proxy, 3);
    assert_eq!(proxy.attempts().len(), 1);
    proxy.cut(u32::MAX);
    let e = stage.controller_status(Axis::X).unwrap_err();
    assert!(matches!(e, DeviceError::Disconnected { .. }), "{e}");
    let tries = proxy.attempts();
    assert_eq!(
        tries.len(),
        1 + 4,
        "the failing call's error path: 1 + 3 attempts"
    );
    for (i, w) in tries[1..].windows(2).enumerate() {
        let gap = w[1] - w[0];
        let backoff = Duration::from_millis(100 << i);
        assert!(
            gap >= backoff * 4 / 5,
            "attempt {}: {gap:?} after the previous",
            i + 2
        );
    }
    // Every later call runs the policy once more (and only once: nothing to stop through).
    for call in 1..=2 {
        let e = Actuator::set_drive(&mut stage, Axis::Y, drive(60.0, 20.0, Direction::Forward))
            .unwrap_err();
        assert!(matches!(e, DeviceError::Disconnected { .. }), "{e}");
        assert_eq!(proxy.attempts().len(), 1 + 4 + 4 * call);
    }
    assert!(!stage.is_connected());
    assert_eq!(emu.connections(), 1);
}

/// Issue 11 audit: a controller that comes back between attempts is reconnected by the policy
/// (here the third attempt), every channel is stopped on the new link, and the call that saw the
/// failure still returns its error.
#[test]
fn a_controller_back_between_attempts_is_reconnected_and_stopped() {
    let emu = emulator(EmulatorConfig::new(13));
    let proxy = Proxy::start(emu.local_addr());
    let mut stage = through(&proxy, 3);
    Actuator::set_drive(&mut stage, Axis::X, drive(60.0, 20.0, Direction::Forward)).unwrap();
    proxy.cut(2);
    let e = stage.controller_status(Axis::X).unwrap_err();
    assert!(matches!(e, DeviceError::Disconnected { .. }), "{e}");
    assert_eq!(
        proxy.attempts().len(),
        1 + 3,
        "two refused, the third forwarded"
    );
    assert!(stage.is_connected());
    assert_eq!((stage.reconnects(), emu.connections()), (1, 2));
    let second = lines_of(&emu.commands(), 2);
    for ch in 0..3 {
        assert!(second.contains(&format!(":S{ch}")), "{second:?}");
    }
    assert!(stage.status(Axis::X).unwrap().requested.is_none());
    wait_until("x to rest", 10.0, || {
        stage.controller_status(Axis::X).unwrap().is_idle()
    });
    assert_eq!(proxy.attempts().len(), 4);
}

// ---- the binary's fault injection ----------------------------------------------------------

/// `nanompc emulate smaract --listen 127.0.0.1:0 ARGS…`, killed when dropped.
struct EmulatorProcess {
    child: std::process::Child,
    addr: String,
}

impl EmulatorProcess {
    fn spawn(args: &[&str]) -> EmulatorProcess {
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_nanompc"))
            .current_dir(common_root())
            .args(["emulate", "smaract", "--listen", "127.0.0.1:0"])
            .args(args)
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let mut first = String::new();
        std::io::BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut first)
            .unwrap();
        let addr = first
            .trim()
            .strip_prefix("listening on ")
            .unwrap_or_else(|| panic!("unexpected first line {first:?}"))
            .to_string();
        EmulatorProcess { child, addr }
    }

    fn driver(&self) -> SmaractStage {
        let mut cfg = SmaractConfig::new(self.addr.clone());
        cfg.timeout_ms = 2000;
        cfg.reconnect_backoff_ms = 10;
        SmaractStage::connect(cfg).unwrap()
    }
}

impl Drop for EmulatorProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn common_root() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn binary_latency_delays_every_reply() {
    let emu = EmulatorProcess::spawn(&["--latency-ms", "60"]);
    let mut stage = emu.driver();
    let mut took = Vec::new();
    for _ in 0..5 {
        let t0 = Instant::now();
        assert!(stage.controller_status(Axis::Y).unwrap().is_idle());
        took.push(t0.elapsed());
    }
    println!("replies with --latency-ms 60: {took:?}");
    assert!(
        took.iter().all(|t| *t >= Duration::from_millis(60)),
        "{took:?}"
    );
}

#[test]
fn binary_error_rate_one_refuses_every_step_command() {
    let emu = EmulatorProcess::spawn(&["--error-rate", "1"]);
    let mut stage = emu.driver();
    for axis in [Axis::X, Axis::Y] {
        match stage.burst(axis, &drive(50.0, 10.0, Direction::Forward), 1.0) {
            Err(DeviceError::Controller {
                code,
                text,
                channel,
                command,
                ..
            }) => {
                assert_eq!((code, channel), (150, axis.index() as i64));
                assert_eq!(text, "command not processable");
                assert_eq!(command, format!(":MST{},10,2048,10", axis.index()));
            }
            other => panic!("expected controller error 150, got {other:?}"),
        }
    }
    // Other commands are served; the link survives.
    assert!(stage.controller_status(Axis::X).unwrap().is_idle());
}

#[test]
fn binary_drop_after_disconnects_once_then_the_driver_reconnects() {
    let emu = EmulatorProcess::spawn(&["--drop-after-s", "2"]);
    let mut stage = emu.driver();
    let t0 = Instant::now();
    let e = loop {
        match stage.controller_status(Axis::X) {
            Ok(s) => assert!(s.is_idle()),
            Err(e) => break e,
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "no drop (was the driver connected 2 s after the emulator started?)"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(matches!(e, DeviceError::Disconnected { .. }), "{e}");
    // The error path reconnected (the drop is once: later connections are served).
    assert!(stage.is_connected());
    assert_eq!(stage.reconnects(), 1);
    for _ in 0..3 {
        assert!(stage.controller_status(Axis::Y).unwrap().is_idle());
    }
    assert_eq!(stage.reconnects(), 1);
}

#[test]
fn binary_platform_file_sets_the_emulated_physics() {
    let d = tempfile::tempdir().unwrap();
    let shipped = common_root().join("characterization/platforms/isir-robotex-sim.toml");
    let text = std::fs::read_to_string(&shipped).unwrap();
    let slow = d.path().join("slow.toml");
    let changed = text.replace("max_frequency_hz = 1000.0", "max_frequency_hz = 100.0");
    assert_ne!(changed, text, "the shipped file sets max_frequency_hz");
    std::fs::write(&slow, changed).unwrap();
    let fast = drive(50.0, 200.0, Direction::Forward);
    // The shipped file (as the embedded default) accepts 200 Hz …
    for args in [vec![], vec!["--platform", shipped.to_str().unwrap()]] {
        let emu = EmulatorProcess::spawn(&args);
        let mut stage = emu.driver();
        let c = stage.burst(Axis::X, &fast, 0.05).unwrap();
        assert_eq!(c.frequency_hz, 200);
    }
    // … a platform with max_frequency_hz = 100 refuses it with error 7.
    let emu = EmulatorProcess::spawn(&["--platform", slow.to_str().unwrap()]);
    let mut stage = emu.driver();
    match stage.burst(Axis::X, &fast, 0.05) {
        Err(DeviceError::Controller { code, text, .. }) => {
            assert_eq!((code, text.as_str()), (7, "invalid parameter"));
        }
        other => panic!("expected controller error 7, got {other:?}"),
    }
    stage
        .burst(Axis::X, &drive(50.0, 100.0, Direction::Forward), 0.05)
        .unwrap();
    // A file that cannot be read ends the emulator with an error naming it.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_nanompc"))
        .args([
            "emulate",
            "smaract",
            "--listen",
            "127.0.0.1:0",
            "--platform",
        ])
        .arg(d.path().join("missing.toml"))
        .output()
        .unwrap();
    assert_ne!(o.status.code(), Some(0));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("missing.toml"), "{err}");
}

/// `--error-rate 0.5`: which step commands are refused is drawn from `--seed`: the same seed
/// gives the same sequence, another seed another one, and the count of refusals over 200
/// commands lies within 5 σ of the binomial mean (100 ± 35).
#[test]
fn binary_error_rate_is_a_seeded_draw_per_step_command() {
    const N: usize = 200;
    let refusals = |seed: &str| -> Vec<bool> {
        let emu = EmulatorProcess::spawn(&["--error-rate", "0.5", "--seed", seed]);
        let mut stage = emu.driver();
        let d = drive(50.0, 1000.0, Direction::Forward);
        (0..N)
            .map(|_| match stage.burst(Axis::X, &d, 0.001) {
                Ok(_) => false,
                Err(DeviceError::Controller { code: 150, .. }) => true,
                Err(e) => panic!("{e}"),
            })
            .collect()
    };
    let a = refusals("7");
    let k = a.iter().filter(|&&r| r).count();
    println!("--error-rate 0.5 --seed 7: {k} of {N} step commands refused");
    let sigma = (N as f64 * 0.25).sqrt();
    assert!(
        (k as f64 - N as f64 / 2.0).abs() <= 5.0 * sigma,
        "{k} refusals of {N}"
    );
    assert_eq!(refusals("7"), a, "the same seed, the same refusals");
    assert_ne!(refusals("8"), a, "another seed, other refusals");
}
