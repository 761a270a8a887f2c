//! An emulated SmarAct MCS controller: serves the protocol subset of [`super::mcs`] over TCP,
//! backed by the physics stage ([`PhysicsStage`]) advanced on the wall clock, with fault
//! injection (reply latency, a link drop, refused step commands) and a simulated SEM that scans
//! the true stage state and writes frames into a folder (`nanompc emulate smaract`).
//!
//! Wiring: channel 0, 1, 2 drive axis x, y, z; positive steps move forward. Amplitude code c is
//! c · 100 V / 4095. A burst of N steps at f Hz starts at once on an idle axis, otherwise at the
//! next period boundary (a new `:MST` replaces the running one there), and ends N/f later at a
//! period boundary; `:S` ends the drive at the end of the current period.
//!
//! Invariants: the emulator clock is seconds since [`Emulator::start`]; the physics stage is only
//! advanced forward, to the time a command is executed or a SEM line is sampled, and always
//! through the scheduled burst ends first, so the trajectory does not depend on when it is
//! queried. Frames are written atomically: the sidecar `<name>.json` first, then `<name>.png`,
//! each to a temporary name, fsynced and renamed. Shutdown stops every axis.
//!
//! Ground truth: with a truth log ([`TruthLogConfig`], `--truth-log FILE`) the emulator appends
//! its true stage position to a CSV (`t_s,x_um,y_um,z_um,event`) on a fixed grid of its clock
//! (`event` = `period`) and at every command it receives (`event` = `command`, the state just
//! before the command acts). The file is append-only and each line is handed to the OS in one
//! write as it is produced, so a killed emulator leaves every line up to the last complete one
//! (a reader drops a last line without `\n`); it is fsynced at shutdown. A temporary file renamed
//! at the end would lose the whole trajectory when the emulator is killed — the usual way it
//! ends — and could not be read while it runs. The driver never sees this file.

use super::mcs::{self, Command, Reply};
use crate::axis::{Axis, Direction};
use crate::plant::{Drive, PhysicsStage, PlantError, PlatformParams, Stage};
use crate::vision::{BitDepth, FrameSource, SceneConfig, Sem, SemConfig, VisionError};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::{BufRead, BufReader, ErrorKind, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Channels of the emulated controller (x, y, z).
pub const CHANNELS: u32 = 3;
/// Interface version the emulator reports to `:GIV`.
pub const INTERFACE_VERSION: (u32, u32, u32) = (1, 0, 0);
/// How often idle connection threads look at the shutdown flag and the drop time.
const POLL: Duration = Duration::from_millis(10);

/// Errors of the emulator.
#[derive(Debug, thiserror::Error)]
pub enum EmulatorError {
    #[error("cannot listen on {address}: {reason}")]
    Listen { address: String, reason: String },
    #[error("{field} = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        field: &'static str,
        value: f64,
        allowed: String,
    },
    #[error(transparent)]
    Platform(#[from] PlantError),
    #[error(transparent)]
    Vision(#[from] VisionError),
    #[error("frames folder {path}: {reason}")]
    Frames { path: String, reason: String },
    #[error("truth log {path}: {reason}")]
    TruthLog { path: String, reason: String },
}

/// Where and how often the emulator logs its true stage position.
#[derive(Debug, Clone)]
pub struct TruthLogConfig {
    /// CSV file (created or truncated at start).
    pub path: PathBuf,
    /// Sampling period on the emulator clock [s] (besides a sample at every command).
    pub period_s: f64,
}

/// Default sampling period of the truth log [s]: at the speeds of a trial (tens of µm/s) samples
/// are well under 1 µm of travel apart.
pub const TRUTH_PERIOD_S: f64 = 0.01;

/// Header of the truth log.
pub const TRUTH_LOG_HEADER: &str = "t_s,x_um,y_um,z_um,event";

/// The open truth log: the next grid sample k (at k · period) and the file, appended one line
/// per write.
struct TruthLog {
    file: std::fs::File,
    path: PathBuf,
    period_s: f64,
    k: u64,
}

impl TruthLog {
    fn next_s(&self) -> f64 {
        self.k as f64 * self.period_s
    }
}

impl TruthLog {
    fn create(cfg: &TruthLogConfig) -> Result<TruthLog, EmulatorError> {
        let fail = |reason: String| EmulatorError::TruthLog {
            path: cfg.path.display().to_string(),
            reason,
        };
        let mut file = std::fs::File::create(&cfg.path).map_err(|e| fail(e.to_string()))?;
        file.write_all(format!("{TRUTH_LOG_HEADER}\n").as_bytes())
            .map_err(|e| fail(e.to_string()))?;
        Ok(TruthLog {
            file,
            path: cfg.path.clone(),
            period_s: cfg.period_s,
            k: 0,
        })
    }
}

/// Where and how the emulated SEM writes its frames.
#[derive(Debug, Clone)]
pub struct FramesConfig {
    pub dir: PathBuf,
    pub sem: SemConfig,
    pub scene: SceneConfig,
    /// Keep only the newest this many frames (0 = keep all).
    pub keep: usize,
}

/// Settings of an emulator.
#[derive(Debug, Clone)]
pub struct EmulatorConfig {
    /// Physics of the emulated positioners.
    pub platform: PlatformParams,
    /// Seed of the physics stage, the SEM noise and the error injection.
    pub seed: u64,
    /// Delay before each command is executed and answered.
    pub latency: Duration,
    /// Close every connection open at this emulator time [s], once.
    pub drop_after_s: Option<f64>,
    /// Probability that a `:MST` is refused with error 150 instead of executed.
    pub error_rate: f64,
    pub frames: Option<FramesConfig>,
    /// Log the true stage trajectory (the emulator's ground truth) to a CSV.
    pub truth_log: Option<TruthLogConfig>,
}

impl EmulatorConfig {
    /// The default platform, no faults, no frames.
    pub fn new(seed: u64) -> EmulatorConfig {
        EmulatorConfig {
            platform: PlatformParams::default_platform(),
            seed,
            latency: Duration::ZERO,
            drop_after_s: None,
            error_rate: 0.0,
            frames: None,
            truth_log: None,
        }
    }

    fn validate(&self) -> Result<(), EmulatorError> {
        self.platform.validate()?;
        if !(self.error_rate.is_finite() && (0.0..=1.0).contains(&self.error_rate)) {
            return Err(EmulatorError::OutOfRange {
                field: "error_rate",
                value: self.error_rate,
                allowed: "0 to 1".into(),
            });
        }
        if let Some(d) = self.drop_after_s {
            if !(d.is_finite() && d >= 0.0) {
                return Err(EmulatorError::OutOfRange {
                    field: "drop_after_s",
                    value: d,
                    allowed: "at least 0 s".into(),
                });
            }
        }
        if let Some(t) = &self.truth_log {
            if !(t.period_s.is_finite() && t.period_s > 0.0 && t.period_s <= 10.0) {
                return Err(EmulatorError::OutOfRange {
                    field: "truth_period_s",
                    value: t.period_s,
                    allowed: "above 0 s, at most 10 s".into(),
                });
            }
        }
        if self.latency > Duration::from_secs(60) {
            return Err(EmulatorError::OutOfRange {
                field: "latency_ms",
                value: self.latency.as_millis() as f64,
                allowed: "0 to 60000 ms".into(),
            });
        }
        Ok(())
    }
}

/// One command as the emulator received and answered it.
#[derive(Debug, Clone, PartialEq)]
pub struct LoggedCommand {
    /// Emulator time at execution [s].
    pub t_s: f64,
    /// 1 for the first accepted connection, 2 for the next, …
    pub connection: u32,
    /// The received line without `\n`.
    pub line: String,
    /// The reply without `\n`.
    pub reply: String,
}

#[derive(Debug, Default)]
struct Log {
    commands: Vec<LoggedCommand>,
    stops: [u64; CHANNELS as usize],
    connections: u32,
    dropped: u32,
}

/// A burst in progress: the axis is stopped at `stop_at_s`, inside its last period.
#[derive(Debug, Clone, Copy)]
struct Burst {
    stop_at_s: f64,
}

struct World {
    stage: PhysicsStage,
    bursts: [Option<Burst>; CHANNELS as usize],
    rng: ChaCha8Rng,
    error_rate: f64,
    truth: Option<TruthLog>,
}

impl World {
    /// Advances the physics to `t_s`, through the truth log's grid times on the way.
    fn advance_to(&mut self, t_s: f64) {
        while let Some(next) = self
            .truth
            .as_ref()
            .map(|l| l.next_s())
            .filter(|&n| n <= t_s)
        {
            self.advance_stage_to(next);
            self.log_truth("period");
            if let Some(l) = &mut self.truth {
                l.k += 1;
            }
        }
        self.advance_stage_to(t_s);
    }

    fn advance_stage_to(&mut self, t_s: f64) {
        let dt = t_s - self.stage.time_s();
        if dt > 0.0 {
            self.stage.advance(dt).expect("dt is finite and positive");
        }
    }

    /// Appends the true position now to the truth log (one write per line). A failed write is
    /// reported once and ends the log.
    fn log_truth(&mut self, event: &str) {
        let Some(log) = &mut self.truth else {
            return;
        };
        let p = self
            .stage
            .true_position_um()
            .expect("physics stage has truth");
        let line = format!(
            "{},{},{},{},{event}\n",
            self.stage.time_s(),
            p[0],
            p[1],
            p[2]
        );
        if let Err(e) = log.file.write_all(line.as_bytes()) {
            tracing::error!(
                "emulator: truth log {}: {e}; no more samples",
                log.path.display()
            );
            self.truth = None;
        }
    }

    /// Advances to `t_s`, executing the scheduled burst ends on the way, in time order.
    fn catch_up(&mut self, t_s: f64) {
        loop {
            let next = (0..self.bursts.len())
                .filter_map(|i| self.bursts[i].map(|b| (i, b.stop_at_s)))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            match next {
                Some((i, t_stop)) if t_stop <= t_s => {
                    self.advance_to(t_stop);
                    self.stage
                        .stop(Axis::ALL[i])
                        .expect("every axis exists on the physics stage");
                    self.bursts[i] = None;
                }
                _ => break,
            }
        }
        self.advance_to(t_s);
    }

    fn execute(&mut self, cmd: Command, t_s: f64, log: &mut Log) -> Reply {
        let ack = |channel: i64| Reply::Error { channel, code: 0 };
        let refuse = |channel: i64, code: i64| Reply::Error { channel, code };
        let axis_of = |channel: u32| (channel < CHANNELS).then(|| Axis::ALL[channel as usize]);
        match cmd {
            Command::SetCommunicationMode(0) => ack(mcs::SYSTEM_CHANNEL),
            // Only the synchronous mode is emulated.
            Command::SetCommunicationMode(_) => refuse(mcs::SYSTEM_CHANNEL, mcs::INVALID_PARAMETER),
            Command::GetInterfaceVersion => {
                let (a, b, c) = INTERFACE_VERSION;
                Reply::InterfaceVersion(a, b, c)
            }
            Command::GetNumberOfChannels => Reply::NumberOfChannels(CHANNELS),
            Command::MoveStep {
                channel,
                steps,
                amplitude,
                frequency_hz,
            } => {
                let ch = channel as i64;
                let Some(axis) = axis_of(channel) else {
                    return refuse(ch, mcs::INVALID_PARAMETER);
                };
                let f = frequency_hz as f64;
                let valid = steps != 0
                    && steps.abs() <= mcs::MAX_STEPS
                    && amplitude <= mcs::MAX_AMPLITUDE_CODE
                    && (mcs::MIN_FREQUENCY_HZ..=mcs::MAX_FREQUENCY_HZ).contains(&frequency_hz)
                    && f <= self.stage.max_frequency_hz();
                if !valid {
                    return refuse(ch, mcs::INVALID_PARAMETER);
                }
                if self.error_rate > 0.0 && self.rng.random::<f64>() < self.error_rate {
                    return refuse(ch, mcs::COMMAND_NOT_PROCESSABLE);
                }
                let direction = if steps > 0 {
                    Direction::Forward
                } else {
                    Direction::Backward
                };
                let volts = amplitude as f64 * mcs::FULL_SCALE_V / mcs::MAX_AMPLITUDE_CODE as f64;
                let drive = Drive::new(volts, f, direction, self.stage.max_frequency_hz())
                    .expect("amplitude and frequency checked above");
                self.catch_up(t_s);
                let sim = self.stage.axis_simulator(axis);
                let running = sim.active_drive().zip(sim.period_start_s());
                self.stage
                    .set_drive(axis, drive)
                    .expect("frequency checked against the platform");
                // Starts now on an idle axis, else at the end of the period being executed.
                let start = match running {
                    None => t_s,
                    Some((d, p0)) => p0 + d.period_s(),
                };
                let end = start + steps.unsigned_abs() as f64 / f;
                self.bursts[channel as usize] = Some(Burst {
                    stop_at_s: end - 0.5 / f,
                });
                ack(ch)
            }
            Command::Stop { channel } => {
                let Some(axis) = axis_of(channel) else {
                    return refuse(channel as i64, mcs::INVALID_PARAMETER);
                };
                self.catch_up(t_s);
                self.stage.stop(axis).expect("axis exists");
                self.bursts[channel as usize] = None;
                log.stops[channel as usize] += 1;
                ack(channel as i64)
            }
            Command::GetStatus { channel } => {
                let Some(axis) = axis_of(channel) else {
                    return refuse(channel as i64, mcs::INVALID_PARAMETER);
                };
                self.catch_up(t_s);
                let moving =
                    self.stage.drive(axis).is_some() || self.stage.active_drive(axis).is_some();
                Reply::Status {
                    channel: channel as i64,
                    code: if moving { 1 } else { 0 },
                }
            }
        }
    }
}

struct Shared {
    start: Instant,
    shutdown: AtomicBool,
    world: Mutex<World>,
    log: Mutex<Log>,
    latency: Duration,
    drop_after_s: Option<f64>,
    frames_written: AtomicU64,
    max_frequency_hz: f64,
}

impl Shared {
    fn time_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
    fn world(&self) -> MutexGuard<'_, World> {
        self.world.lock().unwrap_or_else(|p| p.into_inner())
    }
    fn log(&self) -> MutexGuard<'_, Log> {
        self.log.lock().unwrap_or_else(|p| p.into_inner())
    }
    fn stopping(&self) -> bool {
        self.shutdown.load(Ordering::SeqCst)
    }
}

/// A running emulator (threads: acceptor, one per connection, the SEM). Dropping it shuts it
/// down.
pub struct Emulator {
    addr: SocketAddr,
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
}

impl Emulator {
    /// Binds `listen` (e.g. `127.0.0.1:0`) and starts serving.
    pub fn start(listen: &str, cfg: EmulatorConfig) -> Result<Emulator, EmulatorError> {
        cfg.validate()?;
        let sem = match &cfg.frames {
            Some(f) => {
                std::fs::create_dir_all(&f.dir).map_err(|e| EmulatorError::Frames {
                    path: f.dir.display().to_string(),
                    reason: e.to_string(),
                })?;
                Some((Sem::new(f.sem.clone(), f.scene.clone())?, f.clone()))
            }
            None => None,
        };
        let listen_err = |reason: String| EmulatorError::Listen {
            address: listen.to_string(),
            reason,
        };
        let listener = TcpListener::bind(listen).map_err(|e| listen_err(e.to_string()))?;
        listener
            .set_nonblocking(true)
            .map_err(|e| listen_err(e.to_string()))?;
        let addr = listener
            .local_addr()
            .map_err(|e| listen_err(e.to_string()))?;
        let stage = PhysicsStage::new(cfg.platform.clone(), cfg.seed)?;
        let truth = cfg.truth_log.as_ref().map(TruthLog::create).transpose()?;
        let truth_period_s = truth.as_ref().map(|l| l.period_s);
        let shared = Arc::new(Shared {
            start: Instant::now(),
            shutdown: AtomicBool::new(false),
            max_frequency_hz: stage.max_frequency_hz(),
            world: Mutex::new(World {
                stage,
                bursts: [None; CHANNELS as usize],
                rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x4d43_5345_5252_4f52),
                error_rate: cfg.error_rate,
                truth,
            }),
            log: Mutex::new(Log::default()),
            latency: cfg.latency,
            drop_after_s: cfg.drop_after_s,
            frames_written: AtomicU64::new(0),
        });
        let mut threads = Vec::new();
        let s = shared.clone();
        threads.push(std::thread::spawn(move || accept_loop(s, listener)));
        if let Some((sem, fc)) = sem {
            let s = shared.clone();
            threads.push(std::thread::spawn(move || frames_loop(s, sem, fc)));
        }
        if let Some(period_s) = truth_period_s {
            let s = shared.clone();
            threads.push(std::thread::spawn(move || truth_loop(s, period_s)));
        }
        Ok(Emulator {
            addr,
            shared,
            threads,
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }
    /// Emulator clock [s].
    pub fn time_s(&self) -> f64 {
        self.shared.time_s()
    }
    /// True position [µm] of x, y, z now (tests and evaluation only).
    pub fn true_position_um(&self) -> [f64; 3] {
        let t = self.time_s();
        let mut w = self.shared.world();
        w.catch_up(t);
        w.stage.true_position_um().expect("physics stage has truth")
    }
    /// `:S` commands executed on `channel`.
    pub fn stop_count(&self, channel: u32) -> u64 {
        self.shared
            .log()
            .stops
            .get(channel as usize)
            .copied()
            .unwrap_or(0)
    }
    /// Every command received so far, in order.
    pub fn commands(&self) -> Vec<LoggedCommand> {
        self.shared.log().commands.clone()
    }
    /// Connections accepted so far.
    pub fn connections(&self) -> u32 {
        self.shared.log().connections
    }
    /// Connections closed by `drop_after_s`.
    pub fn dropped_connections(&self) -> u32 {
        self.shared.log().dropped
    }
    pub fn frames_written(&self) -> u64 {
        self.shared.frames_written.load(Ordering::SeqCst)
    }

    /// Stops serving, joins the threads and stops every axis.
    pub fn shutdown(mut self) {
        self.stop_threads();
    }

    fn stop_threads(&mut self) {
        self.shared.shutdown.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        let mut w = self.shared.world();
        let t = self.shared.time_s().max(w.stage.time_s());
        w.catch_up(t);
        w.bursts = [None; CHANNELS as usize];
        for a in Axis::ALL {
            let _ = w.stage.stop(a);
        }
        if let Some(log) = &w.truth {
            if let Err(e) = log.file.sync_all() {
                tracing::error!("emulator: truth log {}: {e}", log.path.display());
            }
        }
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        self.stop_threads();
    }
}

fn accept_loop(shared: Arc<Shared>, listener: TcpListener) {
    let mut conns = Vec::new();
    while !shared.stopping() {
        match listener.accept() {
            Ok((stream, _)) => {
                let id = {
                    let mut log = shared.log();
                    log.connections += 1;
                    log.connections
                };
                let s = shared.clone();
                let accepted_at_s = shared.time_s();
                conns.push(std::thread::spawn(move || {
                    serve_connection(s, stream, id, accepted_at_s)
                }));
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => std::thread::sleep(POLL),
            Err(e) => {
                tracing::warn!("emulator: accept failed: {e}");
                std::thread::sleep(POLL);
            }
        }
    }
    for c in conns {
        let _ = c.join();
    }
}

fn serve_connection(shared: Arc<Shared>, stream: TcpStream, id: u32, accepted_at_s: f64) {
    let setup = stream
        .set_nonblocking(false)
        .and_then(|_| stream.set_nodelay(true))
        .and_then(|_| stream.set_read_timeout(Some(POLL)))
        .and_then(|_| stream.try_clone());
    let Ok(read_half) = setup else {
        return;
    };
    let mut reader = BufReader::new(read_half);
    let mut writer = stream;
    let mut line = Vec::new();
    // The link drop hits connections that were open at the drop time.
    let drop_at = shared.drop_after_s.filter(|&d| accepted_at_s < d);
    loop {
        if shared.stopping() {
            break;
        }
        if drop_at.is_some_and(|d| shared.time_s() >= d) {
            shared.log().dropped += 1;
            break;
        }
        match reader.read_until(b'\n', &mut line) {
            Ok(0) => break,
            Ok(_) if line.last() == Some(&b'\n') => {
                let text = String::from_utf8_lossy(&line).trim_end().to_string();
                line.clear();
                if !shared.latency.is_zero() {
                    std::thread::sleep(shared.latency);
                }
                let (t_s, reply) = match Command::parse(&text) {
                    Ok(cmd) => {
                        let mut log = shared.log();
                        let mut world = shared.world();
                        // Read the clock under the lock: the stage never runs backwards.
                        let t_s = shared.time_s().max(world.stage.time_s());
                        if world.truth.is_some() {
                            world.catch_up(t_s);
                            world.log_truth("command");
                        }
                        (t_s, world.execute(cmd, t_s, &mut log))
                    }
                    Err((channel, code)) => (shared.time_s(), Reply::Error { channel, code }),
                };
                let wire = reply.encode();
                shared.log().commands.push(LoggedCommand {
                    t_s,
                    connection: id,
                    line: text,
                    reply: wire.trim_end().to_string(),
                });
                if writer.write_all(wire.as_bytes()).is_err() {
                    break;
                }
            }
            Ok(_) => break, // end of stream in the middle of a line
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                if line.len() > mcs::MAX_LINE_BYTES {
                    break;
                }
            }
            Err(_) => break,
        }
    }
    let _ = writer.shutdown(Shutdown::Both);
}

/// The SEM's view of the emulated world: a read-only stage whose clock follows the wall clock.
struct WorldView {
    shared: Arc<Shared>,
    t_s: f64,
}

impl Stage for WorldView {
    fn axes(&self) -> &[Axis] {
        &Axis::ALL
    }
    fn set_drive(&mut self, _: Axis, _: Drive) -> Result<(), PlantError> {
        Err(PlantError::InvalidParameter {
            field: "set_drive".into(),
            reason: "the emulated SEM only observes the stage".into(),
        })
    }
    fn stop(&mut self, _: Axis) -> Result<(), PlantError> {
        Ok(())
    }
    fn drive(&self, _: Axis) -> Option<Drive> {
        None
    }
    /// Waits until the emulator clock reaches the new time (returns at once on shutdown).
    fn advance(&mut self, dt_s: f64) -> Result<(), PlantError> {
        self.t_s += dt_s.max(0.0);
        loop {
            let wait = self.t_s - self.shared.time_s();
            if wait <= 0.0 || self.shared.stopping() {
                return Ok(());
            }
            std::thread::sleep(Duration::from_secs_f64(wait.min(0.05)));
        }
    }
    fn time_s(&self) -> f64 {
        self.t_s
    }
    fn true_position_um(&self) -> Option<[f64; 3]> {
        let mut w = self.shared.world();
        let t = self.t_s.max(w.stage.time_s());
        w.catch_up(t);
        w.stage.true_position_um()
    }
    fn max_frequency_hz(&self) -> f64 {
        self.shared.max_frequency_hz
    }
}

/// Keeps the truth log up to date while no command or SEM line advances the world.
fn truth_loop(shared: Arc<Shared>, period_s: f64) {
    while !shared.stopping() {
        std::thread::sleep(Duration::from_secs_f64(period_s.min(0.05)));
        let mut w = shared.world();
        let t = shared.time_s().max(w.stage.time_s());
        w.catch_up(t);
    }
}

/// Name of frame `n` (without extension).
pub fn frame_name(n: u64) -> String {
    format!("frame_{n:06}")
}

fn frames_loop(shared: Arc<Shared>, mut sem: Sem, fc: FramesConfig) {
    let mut n = 0u64;
    while !shared.stopping() {
        let mut view = WorldView {
            t_s: shared.time_s(),
            shared: shared.clone(),
        };
        let frame = match sem.acquire(&mut view) {
            Ok(f) => f,
            Err(e) => {
                tracing::error!("emulator SEM: {e}");
                return;
            }
        };
        if shared.stopping() {
            return;
        }
        n += 1;
        match write_frame(&fc.dir, &frame_name(n), &frame) {
            Ok(()) => {
                shared.frames_written.fetch_add(1, Ordering::SeqCst);
            }
            Err(e) => tracing::error!("emulator SEM: {e}"),
        }
        if fc.keep > 0 && n > fc.keep as u64 {
            let old = frame_name(n - fc.keep as u64);
            let _ = std::fs::remove_file(fc.dir.join(format!("{old}.png")));
            let _ = std::fs::remove_file(fc.dir.join(format!("{old}.json")));
        }
    }
}

/// Writes `<name>.json` (`{"t_s": …, "line_period_s": …}`) and then `<name>.png` (8 bit grey),
/// each atomically.
fn write_frame(dir: &Path, name: &str, frame: &crate::vision::Frame) -> Result<(), EmulatorError> {
    let sidecar = serde_json::json!({
        "t_s": frame.t_start_s(),
        "line_period_s": frame.line_period_s(),
    });
    let json = dir.join(format!("{name}.json"));
    crate::store::parquet::write_bytes_atomic(&json, sidecar.to_string().as_bytes()).map_err(
        |e| EmulatorError::Frames {
            path: json.display().to_string(),
            reason: e.to_string(),
        },
    )?;
    let png = dir.join(format!("{name}.png"));
    let tmp = dir.join(format!(".{name}.png.{}.tmp", std::process::id()));
    let fail = |p: &Path, reason: String| EmulatorError::Frames {
        path: p.display().to_string(),
        reason,
    };
    let result = frame
        .save_png(&tmp, BitDepth::Eight)
        .map_err(|e| fail(&tmp, e.to_string()))
        .and_then(|_| {
            std::fs::File::open(&tmp)
                .and_then(|f| f.sync_all())
                .map_err(|e| fail(&tmp, e.to_string()))
        })
        .and_then(|_| std::fs::rename(&tmp, &png).map_err(|e| fail(&png, e.to_string())))
        .and_then(|_| {
            std::fs::File::open(dir)
                .and_then(|d| d.sync_all())
                .map_err(|e| fail(dir, e.to_string()))
        });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// `nanompc emulate …` targets.
#[derive(Debug, clap::Subcommand)]
pub enum EmulateCommand {
    /// Emulate a SmarAct MCS controller (ASCII interface over TCP) on the physics stage, with
    /// fault injection and a simulated SEM writing frames into a folder.
    #[command(
        after_help = "Example:\n  nanompc emulate smaract --listen 127.0.0.1:5000 \
        --frames-dir /tmp/sem --latency-ms 5"
    )]
    Smaract(SmaractEmulateArgs),
}

/// Options of `nanompc emulate smaract`.
#[derive(Debug, clap::Args)]
pub struct SmaractEmulateArgs {
    /// Address to listen on (port 0 = any free port; the chosen address is printed).
    #[arg(long)]
    pub listen: String,
    /// Physics platform file (characterization/platforms/*.toml); default: the embedded one.
    #[arg(long, value_name = "FILE")]
    pub platform: Option<PathBuf>,
    /// Delay before each command is executed and answered [ms].
    #[arg(long, default_value_t = 0)]
    pub latency_ms: u64,
    /// Close the connections open at this time after start [s] (once).
    #[arg(long, value_name = "S")]
    pub drop_after_s: Option<f64>,
    /// Probability that a step command is refused with error 150.
    #[arg(long, default_value_t = 0.0, value_name = "P")]
    pub error_rate: f64,
    /// Seed of the physics, the SEM noise and the error injection.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Write simulated SEM frames (PNG + JSON sidecar) into this folder.
    #[arg(long, value_name = "DIR")]
    pub frames_dir: Option<PathBuf>,
    /// SEM frame time [s] (default: the scan mode's).
    #[arg(long)]
    pub frame_time_s: Option<f64>,
    /// SEM scan mode 1–9.
    #[arg(long, default_value_t = 1)]
    pub scan_mode: u8,
    /// Keep only the newest N frames (0 = all).
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub frames_keep: usize,
    /// Append the true stage trajectory (the emulator's ground truth) to this CSV:
    /// `t_s,x_um,y_um,z_um,event`, every `--truth-period-s` and at every command.
    #[arg(long, value_name = "FILE")]
    pub truth_log: Option<PathBuf>,
    /// Sampling period of the truth log [s].
    #[arg(long, default_value_t = TRUTH_PERIOD_S, value_name = "S")]
    pub truth_period_s: f64,
}

impl SmaractEmulateArgs {
    /// The emulator configuration these options describe.
    pub fn config(&self) -> Result<EmulatorConfig, EmulatorError> {
        let mut cfg = EmulatorConfig::new(self.seed);
        if let Some(p) = &self.platform {
            cfg.platform = PlatformParams::from_file(p)?;
        }
        cfg.latency = Duration::from_millis(self.latency_ms);
        cfg.drop_after_s = self.drop_after_s;
        cfg.error_rate = self.error_rate;
        cfg.frames = self.frames_dir.as_ref().map(|dir| FramesConfig {
            dir: dir.clone(),
            sem: SemConfig {
                scan_mode: self.scan_mode,
                frame_time_s: self.frame_time_s,
                seed: self.seed,
                ..SemConfig::default()
            },
            scene: SceneConfig::default(),
            keep: self.frames_keep,
        });
        cfg.truth_log = self.truth_log.as_ref().map(|path| TruthLogConfig {
            path: path.clone(),
            period_s: self.truth_period_s,
        });
        Ok(cfg)
    }
}

/// Runs an emulator until `stop` is set; `on_ready` receives the bound address.
pub fn serve(
    cmd: &EmulateCommand,
    stop: &AtomicBool,
    on_ready: impl FnOnce(SocketAddr),
) -> Result<(), EmulatorError> {
    let EmulateCommand::Smaract(args) = cmd;
    let emulator = Emulator::start(&args.listen, args.config()?)?;
    on_ready(emulator.local_addr());
    while !stop.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(20));
    }
    emulator.shutdown();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn world() -> World {
        World {
            stage: PhysicsStage::default_platform(5),
            bursts: [None; 3],
            rng: ChaCha8Rng::seed_from_u64(1),
            error_rate: 0.0,
            truth: None,
        }
    }

    #[test]
    fn a_burst_runs_whole_periods_and_stops_by_itself() {
        let mut w = world();
        let mut log = Log::default();
        let mst = Command::parse(":MST1,10,3686,20").unwrap();
        assert_eq!(
            w.execute(mst, 0.1, &mut log),
            Reply::Error {
                channel: 1,
                code: 0
            }
        );
        let status = |w: &mut World, t: f64, log: &mut Log| {
            w.execute(Command::GetStatus { channel: 1 }, t, log)
        };
        assert_eq!(
            status(&mut w, 0.55, &mut log),
            Reply::Status {
                channel: 1,
                code: 1
            }
        );
        // 10 steps at 20 Hz from t = 0.1 s end at 0.6 s.
        assert_eq!(
            status(&mut w, 0.61, &mut log),
            Reply::Status {
                channel: 1,
                code: 0
            }
        );
        let y = w.stage.true_position_um().unwrap()[1];
        // Reference: the same drive on a fresh stage for exactly 10 periods.
        let mut r = PhysicsStage::default_platform(5);
        r.advance(0.1).unwrap();
        let d = Drive::new(3686.0 * 100.0 / 4095.0, 20.0, Direction::Forward, 1000.0).unwrap();
        r.set_drive(Axis::Y, d).unwrap();
        r.advance(0.475).unwrap();
        r.stop(Axis::Y).unwrap();
        r.advance(0.61 - r.time_s()).unwrap();
        let y_ref = r.true_position_um().unwrap()[1];
        assert!(y > 5.0, "moved {y} µm");
        assert!((y - y_ref).abs() < 1e-9, "{y} vs {y_ref}");
        assert_eq!(log.stops, [0, 0, 0]);
    }

    #[test]
    fn the_truth_log_samples_the_physics_on_its_grid_and_at_commands() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("truth.csv");
        let mut w = world();
        w.truth = Some(
            TruthLog::create(&TruthLogConfig {
                path: path.clone(),
                period_s: 0.05,
            })
            .unwrap(),
        );
        let mut log = Log::default();
        w.execute(Command::parse(":MST0,10,3686,20").unwrap(), 0.02, &mut log);
        w.catch_up(0.3);
        w.log_truth("command");
        w.catch_up(0.61);
        let text = std::fs::read_to_string(&path).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some(TRUTH_LOG_HEADER));
        let rows: Vec<(f64, f64, String)> = lines
            .map(|l| {
                let c: Vec<&str> = l.split(',').collect();
                (
                    c[0].parse().unwrap(),
                    c[1].parse().unwrap(),
                    c[4].to_string(),
                )
            })
            .collect();
        // Grid 0, 0.05, …, 0.60 (13 samples) and the one command sample at 0.3 s.
        let grid: Vec<f64> = rows
            .iter()
            .filter(|r| r.2 == "period")
            .map(|r| r.0)
            .collect();
        assert_eq!(grid.len(), 13, "{text}");
        assert!(grid.windows(2).all(|w| (w[1] - w[0] - 0.05).abs() < 1e-12));
        assert_eq!(rows.iter().filter(|r| r.2 == "command").count(), 1);
        assert!(rows.windows(2).all(|w| w[1].0 >= w[0].0), "in time order");
        // Each sample is the physics stage's position at its time, whatever the query times.
        let mut r = PhysicsStage::default_platform(5);
        r.advance(0.02).unwrap();
        let d = Drive::new(3686.0 * 100.0 / 4095.0, 20.0, Direction::Forward, 1000.0).unwrap();
        r.set_drive(Axis::X, d).unwrap();
        r.advance(0.5 - 0.025 + 0.02 - r.time_s()).unwrap();
        r.stop(Axis::X).unwrap();
        r.advance(0.6 - r.time_s()).unwrap();
        let (t_last, x_last, _) = rows.iter().rfind(|r| r.2 == "period").unwrap();
        assert!((t_last - 0.6).abs() < 1e-12);
        let x_ref = r.true_position_um().unwrap()[0];
        assert!(
            *x_last > 5.0 && (x_last - x_ref).abs() < 1e-9,
            "{x_last} vs {x_ref}"
        );
    }

    #[test]
    fn invalid_and_injected_errors() {
        let mut w = world();
        let mut log = Log::default();
        for (line, want) in [
            (":MST3,10,100,20", (3, 7)),
            (":MST0,0,100,20", (0, 7)),
            (":MST0,10,4096,20", (0, 7)),
            (":MST0,10,100,2000", (0, 7)), // above the platform's 1000 Hz
            (":S7", (7, 7)),
            (":SCM1", (-1, 7)),
        ] {
            let r = w.execute(Command::parse(line).unwrap(), 0.0, &mut log);
            assert_eq!(
                r,
                Reply::Error {
                    channel: want.0,
                    code: want.1
                },
                "{line}"
            );
        }
        w.error_rate = 1.0;
        let r = w.execute(Command::parse(":MST2,10,100,20").unwrap(), 0.0, &mut log);
        assert_eq!(
            r,
            Reply::Error {
                channel: 2,
                code: 150
            }
        );
        assert!(w.stage.drive(Axis::Z).is_none());
    }
}
