//! Shared state of the workspace: the live view (idle SEM thread, PNG encoder thread, latest-only
//! frame channel), the step/event broadcast, the controlling client, and the one run at a time
//! (an engine thread per run, its stop flag).
//!
//! Invariants: nothing here blocks the engine thread — the live sink only swaps a slot and sends
//! on a bounded broadcast (lagging receivers lose messages); at most one run is active; a run's
//! stop flag is the only way the server ends a trial, and every end of the server or of the
//! controlling connection sets it.

use super::plan::{Plan, Zone};
use super::{Config, ServeError, RUN_SEED};
use crate::live::LiveSink;
use crate::mpc::{InputLimits, StepRecord};
use crate::plant::{IdealStage, PlatformParams};
use crate::script::{self, RunOptions};
use crate::store::{self, Run, RunSpec};
use crate::vision::{
    detect_obstacles, DetectionConfig, Frame, FrameSource, Localizer, LocalizerConfig, Measurement,
    Particle, SceneConfig, Sem, SemConfig,
};
use serde::Serialize;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;
use tokio::sync::{broadcast, watch};

/// The localized tip as the page overlays it.
#[derive(Debug, Clone, Serialize)]
pub struct TipMeta {
    pub x_px: f64,
    pub y_px: f64,
    pub x_um: f64,
    pub y_um: f64,
    pub score: f64,
    pub status: &'static str,
    pub lost: bool,
}

/// Geometry and localization of a live frame (sent as JSON before its PNG).
#[derive(Debug, Clone, Serialize)]
pub struct FrameMeta {
    #[serde(rename = "type")]
    pub kind: &'static str,
    /// `idle` (the microscope between runs) or `run`.
    pub source: &'static str,
    pub seq: u64,
    pub t_s: f64,
    pub width_px: usize,
    pub height_px: usize,
    pub scale_um_per_px: f64,
    /// Stage-frame position of the centre of pixel (0, 0) [µm].
    pub origin_um: [f64; 2],
    pub tip: Option<TipMeta>,
}

/// A frame ready to send: its metadata as JSON text and its PNG.
#[derive(Debug)]
pub struct LiveFrame {
    pub meta: String,
    pub png: Vec<u8>,
}

/// A frame waiting for the encoder (8-bit grey).
struct RawFrame {
    grey: Vec<u8>,
    meta: FrameMeta,
}

/// Latest-only hand-over from the producers (idle thread, engine thread) to the encoder.
#[derive(Default)]
struct FrameSlot {
    slot: Mutex<Option<RawFrame>>,
    ready: Condvar,
    seq: std::sync::atomic::AtomicU64,
}

impl FrameSlot {
    fn put(&self, frame: &Frame, m: Option<&Measurement>, source: &'static str) {
        let grey = frame
            .pixels()
            .iter()
            .map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect();
        let tip = m.map(|m| TipMeta {
            x_px: m.x_px,
            y_px: m.y_px,
            x_um: m.x_um,
            y_um: m.y_um,
            score: m.score,
            status: m.status.as_str(),
            lost: !m.status.is_valid(),
        });
        let meta = FrameMeta {
            kind: "frame",
            source,
            seq: self.seq.fetch_add(1, Ordering::Relaxed) + 1,
            t_s: frame.t_start_s(),
            width_px: frame.width(),
            height_px: frame.height(),
            scale_um_per_px: frame.scale_um_per_px(),
            origin_um: frame.origin_um(),
            tip,
        };
        *self.slot.lock().unwrap() = Some(RawFrame { grey, meta });
        self.ready.notify_one();
    }
}

fn nan_null(x: f64) -> Value {
    if x.is_finite() {
        json!(x)
    } else {
        Value::Null
    }
}

/// The engine-side sink of a served run: steps as JSON events, frames into the slot.
pub struct RunSink {
    frames: Arc<FrameSlot>,
    events: broadcast::Sender<Arc<str>>,
    zones: Vec<Zone>,
    run_id: String,
}

impl std::fmt::Debug for RunSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunSink")
            .field("run_id", &self.run_id)
            .finish()
    }
}

impl LiveSink for RunSink {
    fn on_step(&self, r: &StepRecord) {
        let rho = |x: f64, y: f64| -> Vec<Value> {
            self.zones
                .iter()
                .map(|z| nan_null((x - z.center_um[0]).hypot(y - z.center_um[1])))
                .collect()
        };
        let msg = json!({
            "type": "step",
            "run_id": self.run_id,
            "trial": r.trial,
            "k": r.k,
            "t_s": r.t_s,
            "x_um": nan_null(r.x_um),
            "y_um": nan_null(r.y_um),
            "x_true_um": nan_null(r.x_true_um),
            "y_true_um": nan_null(r.y_true_um),
            "s_um": nan_null(r.s_um),
            "err_um": nan_null(r.err_um),
            "amplitude_v": [r.amplitude_x_v, r.amplitude_y_v],
            "frequency_hz": [r.frequency_x_hz, r.frequency_y_hz],
            "stopped": [r.stopped_x, r.stopped_y],
            "case": r.case,
            "th_s": r.th_s,
            "rho_um": rho(r.x_um, r.y_um),
            "rho_true_um": rho(r.x_true_um, r.y_true_um),
            "qp_status": r.qp_status.as_str(),
        });
        let _ = self.events.send(msg.to_string().into());
    }

    fn on_frame(&self, frame: &Frame, m: Option<&Measurement>) {
        self.frames.put(frame, m, "run");
    }
}

/// The run in progress.
struct ActiveRun {
    id: String,
    stop: Arc<AtomicBool>,
    info: Value,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// Who controls.
#[derive(Default)]
struct Control {
    controller: Option<u64>,
    next_client: u64,
}

/// Shared state of the server.
pub struct App {
    pub data_dir: PathBuf,
    pub platform: Option<super::plan::ServePlatform>,
    pub token: Option<String>,
    pub frames: watch::Sender<Option<Arc<LiveFrame>>>,
    pub events: broadcast::Sender<Arc<str>>,
    slot: Arc<FrameSlot>,
    control: Mutex<Control>,
    run: Mutex<Option<ActiveRun>>,
    last_run: Mutex<Option<Value>>,
    idle_frame: Mutex<Option<(Frame, Option<Measurement>)>>,
    idle_scan_mode: u8,
    /// The platform's stage driver (`sim` without a platform file or with a physics file).
    stage_driver: &'static str,
    /// The microscope of the idle view (`sim`, `replay`, `folder`, `capture`) and its last
    /// error (cleared by the next frame).
    idle_source: String,
    idle_error: Mutex<Option<String>>,
    socket: super::SocketTiming,
    shutting_down: AtomicBool,
}

/// The microscope between runs: the simulated SEM scanning a still probe, or the platform's
/// recorded or live frames (`[microscope]` source `replay`, `folder`, `capture`).
#[allow(clippy::large_enum_variant)] // one per server
enum IdleMicroscope {
    Sim(Sem, Localizer),
    Live {
        config: crate::device::MicroscopeConfig,
        opened: Option<(crate::feedback::BoxedFrameSource, Localizer)>,
    },
}

/// The objects of the idle scene (stage frame, µm): obstacles for the operator to draw zones
/// around or to accept from detection.
pub fn idle_particles() -> Vec<Particle> {
    vec![
        // On the straight path of the docs' example, like a trial's particle for r_c = 12 µm.
        Particle::new([75.0, 0.0], 9.6),
        Particle::new([200.0, -90.0], 18.0),
        Particle::new([-150.0, 110.0], 12.0),
    ]
}

impl App {
    pub fn new(cfg: &Config) -> Result<Arc<App>, ServeError> {
        std::fs::create_dir_all(&cfg.data_dir).map_err(|e| ServeError::Data {
            path: cfg.data_dir.display().to_string(),
            reason: e.to_string(),
        })?;
        let data_dir = cfg.data_dir.canonicalize().map_err(|e| ServeError::Data {
            path: cfg.data_dir.display().to_string(),
            reason: e.to_string(),
        })?;
        let platform = match &cfg.platform {
            Some(p) => {
                let abs = p.canonicalize().map_err(|e| ServeError::Platform {
                    path: p.display().to_string(),
                    reason: e.to_string(),
                })?;
                let bad = |reason: String| ServeError::Platform {
                    path: p.display().to_string(),
                    reason,
                };
                // A file with a `[stage]` table names devices; otherwise it is a simulated
                // stage's physics parameters.
                let is_devices = std::fs::read_to_string(&abs)
                    .ok()
                    .and_then(|t| t.parse::<toml::Table>().ok())
                    .is_some_and(|t| t.contains_key("stage"));
                if is_devices {
                    let devices =
                        crate::device::Platform::from_file(&abs).map_err(|e| bad(e.to_string()))?;
                    Some((super::plan::ServePlatform::Devices(abs), Some(devices)))
                } else {
                    PlatformParams::from_file(&abs).map_err(|e| bad(e.to_string()))?;
                    Some((super::plan::ServePlatform::Params(abs), None))
                }
            }
            None => None,
        };
        let (platform, devices) = match platform {
            Some((p, d)) => (Some(p), d),
            None => (None, None),
        };
        // The idle view shows the platform's microscope: its own frames when it has a live or
        // recorded source (opened now, so a wrong `[microscope]` table fails at start), else
        // the simulated SEM at the platform's (or the configured) scan mode.
        let stage_driver = devices.as_ref().map_or("sim", |d| d.stage_driver());
        let (idle, idle_scan_mode) = match devices.map(|d| d.microscope) {
            Some(config @ crate::device::MicroscopeConfig::Live { .. }) => {
                let (source, localizer, _) =
                    crate::feedback::live_source(&config).map_err(|reason| {
                        ServeError::Platform {
                            path: cfg.platform.as_ref().unwrap().display().to_string(),
                            reason,
                        }
                    })?;
                let opened = Some((source, localizer));
                (IdleMicroscope::Live { config, opened }, cfg.idle_scan_mode)
            }
            Some(crate::device::MicroscopeConfig::Sim { scan_mode }) => {
                let (sem, loc) = idle_sem(scan_mode)?;
                (IdleMicroscope::Sim(sem, loc), scan_mode)
            }
            None => {
                let (sem, loc) = idle_sem(cfg.idle_scan_mode)?;
                (IdleMicroscope::Sim(sem, loc), cfg.idle_scan_mode)
            }
        };
        let idle_source = match &idle {
            IdleMicroscope::Sim(..) => "sim".to_string(),
            IdleMicroscope::Live { config, .. } => config.source().to_string(),
        };
        let (frames, _) = watch::channel(None);
        let (events, _) = broadcast::channel(cfg.event_buffer);
        let app = Arc::new(App {
            data_dir,
            platform,
            token: cfg.token.clone(),
            frames,
            events,
            slot: Arc::new(FrameSlot::default()),
            control: Mutex::new(Control::default()),
            run: Mutex::new(None),
            last_run: Mutex::new(None),
            idle_frame: Mutex::new(None),
            idle_scan_mode,
            stage_driver,
            idle_source,
            idle_error: Mutex::new(None),
            socket: cfg.socket,
            shutting_down: AtomicBool::new(false),
        });
        let a = app.clone();
        std::thread::Builder::new()
            .name("nanompc-idle-view".into())
            .spawn(move || match idle {
                IdleMicroscope::Sim(sem, localizer) => a.idle_loop(sem, localizer),
                IdleMicroscope::Live { config, opened } => a.idle_live_loop(config, opened),
            })
            .map_err(|e| ServeError::Runtime(e.to_string()))?;
        let a = app.clone();
        std::thread::Builder::new()
            .name("nanompc-png".into())
            .spawn(move || a.encode_loop())
            .map_err(|e| ServeError::Runtime(e.to_string()))?;
        Ok(app)
    }

    fn shutting_down(&self) -> bool {
        self.shutting_down.load(Ordering::Relaxed)
    }

    /// Stops the active run (waiting for its tables) and the live view threads.
    pub fn shut_down(&self) {
        self.shutting_down.store(true, Ordering::Relaxed);
        self.slot.ready.notify_all();
        let thread = {
            let mut run = self.run.lock().unwrap();
            run.as_mut().and_then(|r| {
                r.stop.store(true, Ordering::Relaxed);
                r.thread.take()
            })
        };
        if let Some(t) = thread {
            let _ = t.join();
        }
    }

    fn run_active(&self) -> bool {
        self.run.lock().unwrap().is_some()
    }

    /// The microscope between runs: scans a still probe at the scan rate.
    fn idle_loop(self: Arc<App>, mut sem: Sem, mut localizer: Localizer) {
        // Never driven: the probe rests at the stage origin, where a trial starts.
        let model: Arc<dyn crate::axis::VelocityModel> = crate::script::trial::default_maps();
        let Ok(mut stage) = IdealStage::new(model, 1.0e3) else {
            return;
        };
        let period = sem.config().effective_frame_time_s();
        while !self.shutting_down() {
            if self.run_active() {
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
            match sem.acquire(&mut stage) {
                Ok(frame) => self.show_idle(frame, &mut localizer),
                Err(e) => self.idle_failed(format!("idle SEM frame: {e}")),
            }
            // Wait one frame time (the scan itself is simulated instantly).
            self.idle_wait(period);
        }
    }

    /// The platform's own microscope between runs: waits for its frames (a folder or a
    /// camera) or plays its recording at the frame period (a replay, from the start again at
    /// its end). The source is closed while a run is active — the run opens the microscope
    /// itself, and a camera cannot be opened twice — and reopened after it; a source that
    /// fails is reported (status `microscope.error`, an `error` event) and reopened every
    /// second.
    fn idle_live_loop(
        self: Arc<App>,
        config: crate::device::MicroscopeConfig,
        mut opened: Option<(crate::feedback::BoxedFrameSource, Localizer)>,
    ) {
        while !self.shutting_down() {
            if self.run_active() {
                opened = None;
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
            if opened.is_none() {
                match crate::feedback::live_source(&config) {
                    Ok((source, localizer, _)) => opened = Some((source, localizer)),
                    Err(e) => {
                        self.idle_failed(format!("microscope: {e}"));
                        self.idle_wait(1.0);
                        continue;
                    }
                }
            }
            let (source, localizer) = opened.as_mut().expect("opened above");
            match source.wait_frame(Duration::from_millis(200)) {
                Ok(Some(frame)) => {
                    self.show_idle(frame, localizer);
                    if !source.is_live() {
                        self.idle_wait(source.frame_period_s().unwrap_or(1.0));
                    }
                }
                Ok(None) => {}
                // A recording at its end starts again from its first frame: not a failure.
                Err(crate::vision::VisionError::EndOfReplay(_)) => opened = None,
                Err(e) => {
                    self.idle_failed(format!("microscope: {e}"));
                    opened = None;
                    self.idle_wait(1.0);
                }
            }
        }
    }

    /// Localizes an idle frame (without a prediction) and publishes it.
    fn show_idle(&self, frame: Frame, localizer: &mut Localizer) {
        let m = localizer.localize(&frame, None).ok();
        self.slot.put(&frame, m.as_ref(), "idle");
        *self.idle_frame.lock().unwrap() = Some((frame, m));
        *self.idle_error.lock().unwrap() = None;
    }

    /// Reports an idle-view failure once per distinct message (log, `error` event, status).
    fn idle_failed(&self, message: String) {
        let mut last = self.idle_error.lock().unwrap();
        if last.as_deref() != Some(message.as_str()) {
            tracing::warn!("{message}");
            let _ = self.events.send(
                json!({"type": "error", "message": message})
                    .to_string()
                    .into(),
            );
            *last = Some(message);
        }
    }

    /// Sleeps up to `period_s`, ending early when a run starts or the server shuts down.
    fn idle_wait(&self, period_s: f64) {
        let t = std::time::Instant::now();
        while t.elapsed().as_secs_f64() < period_s && !self.shutting_down() && !self.run_active() {
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Encodes the latest raw frame as PNG and publishes it (older ones are dropped).
    fn encode_loop(self: Arc<App>) {
        loop {
            let raw = {
                let mut slot = self.slot.slot.lock().unwrap();
                loop {
                    if self.shutting_down() {
                        return;
                    }
                    if let Some(r) = slot.take() {
                        break r;
                    }
                    slot = self.slot.ready.wait(slot).unwrap();
                }
            };
            match encode_png(&raw.grey, raw.meta.width_px, raw.meta.height_px) {
                Ok(png) => {
                    let meta = serde_json::to_string(&raw.meta).expect("frame meta serializes");
                    self.frames
                        .send_replace(Some(Arc::new(LiveFrame { meta, png })));
                }
                Err(e) => tracing::warn!("live frame PNG: {e}"),
            }
        }
    }

    /// Registers a client; the first one (or any while nobody controls) becomes the controller.
    pub fn register(&self) -> (u64, bool) {
        let mut c = self.control.lock().unwrap();
        c.next_client += 1;
        let id = c.next_client;
        if c.controller.is_none() {
            c.controller = Some(id);
        }
        (id, c.controller == Some(id))
    }

    /// Pings and client timeout of the socket.
    pub fn socket_timing(&self) -> super::SocketTiming {
        self.socket
    }

    pub fn is_controller(&self, id: u64) -> bool {
        self.control.lock().unwrap().controller == Some(id)
    }

    /// Takes control if nobody has it.
    pub fn claim(&self, id: u64) -> bool {
        let mut c = self.control.lock().unwrap();
        if c.controller.is_none() {
            c.controller = Some(id);
        }
        c.controller == Some(id)
    }

    /// A client left (`why`: how, for the log and the other pages): if it controlled, control
    /// is free and a run in progress stops safely.
    pub fn unregister(&self, id: u64, why: &str) {
        let was = {
            let mut c = self.control.lock().unwrap();
            let was = c.controller == Some(id);
            if was {
                c.controller = None;
            }
            was
        };
        if !was {
            return;
        }
        if let Some(run_id) = self.request_stop() {
            let message = format!("the controlling page {why}: run {run_id} stopped safely");
            tracing::warn!("{message}");
            let _ = self.events.send(
                json!({"type": "error", "message": message})
                    .to_string()
                    .into(),
            );
        }
    }

    /// Sets the active run's stop flag; returns its id.
    pub fn request_stop(&self) -> Option<String> {
        let run = self.run.lock().unwrap();
        run.as_ref().map(|r| {
            r.stop.store(true, Ordering::Relaxed);
            r.id.clone()
        })
    }

    /// What the page shows at load and after every change.
    pub fn status(&self) -> Value {
        let run = self.run.lock().unwrap();
        let limits = InputLimits::PAPER;
        json!({
            "type": "status",
            "running": run.as_ref().map(|r| r.info.clone()),
            "last_run": self.last_run.lock().unwrap().clone(),
            "token_required": self.token.is_some(),
            "idle_scan_mode": self.idle_scan_mode,
            "stage": self.stage_driver,
            "microscope": {
                "source": self.idle_source,
                "error": self.idle_error.lock().unwrap().clone(),
            },
            "platform": self.platform.as_ref().map(|p| p.path().display().to_string()),
            "data_dir": self.data_dir.display().to_string(),
            "defaults": self.plan_defaults(),
            "limits": limits_json(&limits),
        })
    }

    /// Zones proposed by obstacle detection on the latest idle frame.
    pub fn detect(&self) -> Result<Value, String> {
        let idle = self.idle_frame.lock().unwrap().clone();
        let Some((frame, m)) = idle else {
            return Err(format!(
                "no image to detect obstacles on yet: the microscope ({}) has not delivered a \
                 frame since the server started{}",
                self.idle_source,
                match self.idle_error.lock().unwrap().as_deref() {
                    Some(e) => format!(" (last error: {e})"),
                    None => String::new(),
                }
            ));
        };
        // The probe is bright too: keep its tip region out of the proposals (where the
        // localizer found it, else at the stage origin where a trial starts).
        let tip = match m.filter(|m| m.status.is_valid()) {
            Some(m) => [m.x_px, m.y_px],
            None => frame.um_to_px([0.0, 0.0]),
        };
        let cfg = DetectionConfig {
            exclude_px: vec![[tip[0] - 30.0, tip[1] - 30.0, tip[0] + 30.0, tip[1] + 30.0]],
            ..Default::default()
        };
        let found = detect_obstacles(&frame, &cfg).map_err(|e| e.to_string())?;
        Ok(json!({
            "zones": found.iter().map(|d| json!({
                "center_um": d.disc.center_um,
                "r_c_um": d.disc.radius_um,
            })).collect::<Vec<_>>()
        }))
    }

    /// Writes the plan into a new run folder and runs it on an engine thread.
    pub fn start_run(self: &Arc<App>, plan: Plan) -> Result<Value, String> {
        let plan = plan.validate()?;
        match self.required_sensor() {
            Some(required) if required != plan.sensor => {
                return Err(format!(
                    "sensor `{}` cannot run on this platform (stage `{}`, microscope `{}`): the \
                     allowed sensor is `{}` — {}",
                    plan.sensor.name(),
                    self.stage_driver,
                    self.idle_source,
                    required.name(),
                    if self.stage_driver != "sim" {
                        "a physical stage has no true position for `ideal`"
                    } else {
                        "the platform's microscope cannot image the simulated stage"
                    }
                ))
            }
            _ => {}
        }
        let mut slot = self.run.lock().unwrap();
        if slot.is_some() {
            return Err("a run is in progress: stop it or wait for it to end".into());
        }
        if self.shutting_down() {
            return Err("the server is shutting down".into());
        }
        let script = plan.to_rhai(self.platform.as_ref());
        let run = Run::create(
            &self.data_dir,
            RunSpec {
                script_path: PathBuf::from("plan.rhai"),
                script_text: script.clone(),
                arguments: vec!["serve".into()],
                params: Default::default(),
                seed: RUN_SEED,
            },
        )
        .map_err(|e| format!("creating the run folder: {e}"))?;
        let id = run.id().to_string();
        let dir = run.dir().to_path_buf();
        let script_path = dir.join("plan.rhai");
        let plan_json = serde_json::to_string_pretty(&plan).expect("plan serializes");
        store::parquet::write_bytes_atomic(&script_path, script.as_bytes())
            .and_then(|_| {
                store::parquet::write_bytes_atomic(&dir.join("plan.json"), plan_json.as_bytes())
            })
            .map_err(|e| format!("writing the plan: {e}"))?;
        let stop = Arc::new(AtomicBool::new(false));
        let sink = Arc::new(RunSink {
            frames: self.slot.clone(),
            events: self.events.clone(),
            zones: plan.zones.clone(),
            run_id: id.clone(),
        });
        let options = RunOptions {
            quiet: true,
            progress: false,
            stop_request: stop.clone(),
            live: Some(sink),
            pace: plan.speed.pace(),
            ..RunOptions::default()
        };
        let mpc = plan.mpc_config();
        let info = json!({
            "type": "started",
            "run_id": id,
            "plan": plan,
            "limits": limits_json(&mpc.limits),
            "th_bounds_s": [mpc.th_min_s, mpc.th_max_s],
        });
        let app = self.clone();
        let thread_id = id.clone();
        let thread = std::thread::Builder::new()
            .name(format!("nanompc-run-{id}"))
            .spawn(move || {
                let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    script::execute(&script_path, &script, run, rhai::Map::new(), &options)
                }));
                let result = match result {
                    Ok(Ok(r)) => Ok(r),
                    Ok(Err(e)) => Err(e.to_string()),
                    Err(_) => Err("the engine panicked".to_string()),
                };
                app.finish_run(&thread_id, &dir, result);
            })
            .map_err(|e| format!("starting the engine thread: {e}"))?;
        *slot = Some(ActiveRun {
            id,
            stop,
            info: info.clone(),
            thread: Some(thread),
        });
        // Sent under the lock: `finished` (sent by the engine thread after taking the lock)
        // always comes after `started`.
        let _ = self.events.send(info.to_string().into());
        drop(slot);
        Ok(info)
    }

    fn finish_run(&self, id: &str, dir: &Path, result: Result<script::RunReport, String>) {
        let (status, error) = match &result {
            Ok(r) => (
                r.outcome.status().as_str().to_string(),
                r.outcome.error().map(|e| e.to_string()),
            ),
            Err(e) => ("failed".to_string(), Some(e.clone())),
        };
        let outcomes = trial_outcomes(dir);
        let msg = json!({
            "type": "finished",
            "run_id": id,
            "status": status,
            "error": error,
            "outcomes": outcomes,
        });
        *self.last_run.lock().unwrap() = Some(msg.clone());
        // Taking the run out of the slot frees the way for the next one (the thread handle is
        // dropped: the thread is about to end).
        self.run.lock().unwrap().take();
        let _ = self.events.send(msg.to_string().into());
    }
}

/// A text column of a run's `trials` table (null as empty), empty when
/// the run has no trials.
fn trials_column(dir: &Path, column: &str) -> Vec<String> {
    let name = crate::mpc::tables::TRIALS_TABLE.name;
    let file = dir.join(format!("{name}.parquet"));
    let path = if file.is_file() { file } else { dir.join(name) };
    let Ok(df) = store::parquet::read_table(&path) else {
        return Vec::new();
    };
    df.column(column)
        .ok()
        .and_then(|c| {
            c.str().ok().map(|s| {
                s.iter()
                    .map(|v| v.unwrap_or_default().to_string())
                    .collect()
            })
        })
        .unwrap_or_default()
}

/// Outcomes of a run's trials (table `trials`), empty when it has none.
pub fn trial_outcomes(dir: &Path) -> Vec<String> {
    trials_column(dir, crate::mpc::tables::col::OUTCOME.name)
}

/// What the runs list shows of a run's trials: `outcomes` (trials per outcome) and
/// `last_trial` (`outcome`, `reason`; null without trials) — a run whose status is
/// `completed` may hold an `aborted` trial.
pub fn trial_summary(dir: &Path) -> Value {
    let outcomes = trial_outcomes(dir);
    let reasons = trials_column(dir, crate::mpc::tables::col::REASON.name);
    let mut counts = std::collections::BTreeMap::<&str, usize>::new();
    for o in &outcomes {
        *counts.entry(o.as_str()).or_default() += 1;
    }
    let last = outcomes.last().map(|o| {
        let reason = reasons.last().filter(|r| !r.is_empty());
        json!({ "outcome": o, "reason": reason })
    });
    json!({ "outcomes": counts, "last_trial": last })
}

fn idle_sem(scan_mode: u8) -> Result<(Sem, Localizer), ServeError> {
    let cfg = SemConfig {
        scan_mode,
        seed: 7,
        ..Default::default()
    };
    let scene = SceneConfig {
        seed: 7,
        particles: idle_particles(),
        ..Default::default()
    };
    let mut sem = Sem::new(cfg, scene)?;
    let template = sem.probe_template(
        crate::feedback::TEMPLATE_SIZE_PX,
        crate::feedback::TEMPLATE_SIZE_PX,
    )?;
    let localizer = Localizer::new(template, LocalizerConfig::default())?;
    Ok((sem, localizer))
}

fn encode_png(grey: &[u8], w: usize, h: usize) -> Result<Vec<u8>, image::ImageError> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    use image::ImageEncoder;
    let mut out = Vec::with_capacity(grey.len() / 2);
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Sub).write_image(
        grey,
        w as u32,
        h as u32,
        image::ExtendedColorType::L8,
    )?;
    Ok(out)
}

fn limits_json(l: &InputLimits) -> Value {
    json!({
        "amplitude_min_v": l.amplitude_min_v,
        "amplitude_max_v": l.amplitude_max_v,
        "frequency_min_hz": l.frequency_min_hz,
        "frequency_max_hz": l.frequency_max_hz,
        "max_amplitude_step_v": l.max_amplitude_step_v,
        "max_frequency_step_hz": l.max_frequency_step_hz,
    })
}

/// The run settings a plan gets when it leaves them out (the page fills its fields with them).
impl App {
    /// The plan's defaults on this server's platform: the sensor the platform can use (`sem` on
    /// a physical stage; `ideal` on a simulated stage whose microscope is `replay`, `folder` or
    /// `capture`, which cannot image it), the platform's scan mode, the controller's defaults.
    fn plan_defaults(&self) -> Value {
        let m = crate::mpc::MpcConfig::default();
        // The plan's own serde defaults (sensor, scan mode, speed), from the smallest plan.
        let p: Plan =
            serde_json::from_value(json!({ "points_um": [] })).expect("a plan with defaults");
        let sensor = match self.required_sensor() {
            Some(s) => s,
            None => p.sensor,
        };
        json!({
            "sensor": sensor,
            "scan_mode": self.idle_scan_mode,
            "speed": p.speed,
            "desired_speed_um_s": p.desired_speed_um_s,
            "horizon_steps": m.horizon_steps,
            "th_min_s": m.th_min_s,
            "th_max_s": m.th_max_s,
            "avoidance_side": m.avoidance_side,
            "bypass_axis_off": m.bypass_axis_off,
        })
    }

    /// The only sensor this platform's trials can use, if it allows one only: the platform's
    /// microscope (`sem`) on a physical stage, which has no true position for `ideal`; the
    /// true position (`ideal`) on a simulated stage whose microscope shows other frames.
    fn required_sensor(&self) -> Option<super::plan::SensorKind> {
        use super::plan::SensorKind;
        if self.stage_driver != "sim" {
            Some(SensorKind::Sem)
        } else if self.idle_source != "sim" {
            Some(SensorKind::Ideal)
        } else {
            None
        }
    }
}
