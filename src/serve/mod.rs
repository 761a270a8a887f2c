//! `nanompc serve`: the operator workspace — a local web page (assets embedded in the binary)
//! with the live SEM view, path and restricted-zone drawing, run/stop and review of runs.
//!
//! Invariants: the engine never runs on the async runtime — a run is an ordinary
//! [`script::execute`](crate::script::execute) of the plan script written into a new run folder,
//! on its own thread; frames and steps reach browsers through latest-only channels (a slow
//! client drops frames and steps, never delays control); the server binds loopback unless told
//! otherwise and then requires a token on every request and on the socket; one client controls,
//! the others view; file access never leaves the data folder; a malformed request or message
//! gets an error reply and never stops a run. Losing the controlling client during a run stops
//! the run safely (outcome `aborted`).

mod app;
mod http;
pub mod plan;
mod ws;

pub use app::idle_particles;
pub use plan::{Plan, SensorKind, Speed, Zone};

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// Largest accepted HTTP request body [bytes].
pub const MAX_BODY_BYTES: usize = 64 * 1024;
/// Largest accepted WebSocket message [bytes]; larger ones get an error reply.
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024;
/// Largest WebSocket message read at all [bytes]; a larger one closes the socket (and, from
/// the controlling client during a run, stops the run like any lost connection).
pub const PROTOCOL_MAX_MESSAGE_BYTES: usize = 1024 * 1024;
/// Interval of the server's WebSocket pings (a browser answers each with a pong by itself).
pub const PING_INTERVAL: Duration = Duration::from_secs(2);
/// A client from which nothing (no message, no pong) has arrived for this long is dropped; the
/// controlling client's drop stops a run in progress safely.
pub const CLIENT_TIMEOUT: Duration = Duration::from_secs(10);
/// Events (steps, run messages) kept per client before a slow one lags and loses the oldest
/// (it then gets a `lagged` message).
pub const EVENT_BUFFER: usize = 512;
/// Seed of served runs: the default seed of `nanompc run`, so that `nanompc run plan.rhai`
/// reproduces a served run's tables.
pub const RUN_SEED: u64 = 20_240_601;

/// Errors of the workspace server.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("--listen {addr}: {reason}")]
    Listen { addr: String, reason: String },
    #[error("--data {path}: {reason}")]
    Data { path: String, reason: String },
    #[error("--platform {path}: {reason}")]
    Platform { path: String, reason: String },
    #[error("a non-loopback --listen address ({0}) requires a token")]
    TokenRequired(SocketAddr),
    #[error("simulated SEM of the live view: {0}")]
    Vision(#[from] crate::vision::VisionError),
    #[error("server runtime: {0}")]
    Runtime(String),
    #[error("workspace settings: {0}")]
    Settings(String),
}

/// Settings of [`Server::start`].
#[derive(Debug, Clone)]
pub struct Config {
    /// Address to bind (port 0: any free port).
    pub listen: SocketAddr,
    /// Folder of the run folders (created if missing).
    pub data_dir: PathBuf,
    /// `--platform`: a platform file with a `[stage]` table (the devices every plan runs on,
    /// docs/hardware.md) or a simulated stage's physics parameter file (default: embedded).
    pub platform: Option<PathBuf>,
    /// Token required on every request; must be set for a non-loopback `listen`.
    pub token: Option<String>,
    /// Scan mode of the idle live view (1–9).
    pub idle_scan_mode: u8,
    /// Pings and the silence after which a client is dropped (default [`PING_INTERVAL`],
    /// [`CLIENT_TIMEOUT`]).
    pub socket: SocketTiming,
    /// Events kept per client before it lags (default [`EVENT_BUFFER`]; ≥ 1).
    pub event_buffer: usize,
}

/// Liveness of the socket's clients.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SocketTiming {
    /// Interval of the server's pings.
    pub ping_interval: Duration,
    /// Silence (no message, no pong) after which a client is dropped.
    pub client_timeout: Duration,
}

impl Default for SocketTiming {
    fn default() -> Self {
        SocketTiming {
            ping_interval: PING_INTERVAL,
            client_timeout: CLIENT_TIMEOUT,
        }
    }
}

impl Config {
    /// Loopback on `port` with `data_dir`, no token.
    pub fn local(port: u16, data_dir: impl Into<PathBuf>) -> Config {
        Config {
            listen: SocketAddr::from(([127, 0, 0, 1], port)),
            data_dir: data_dir.into(),
            platform: None,
            token: None,
            idle_scan_mode: 1,
            socket: SocketTiming::default(),
            event_buffer: EVENT_BUFFER,
        }
    }
}

/// A random token (128 bits from the operating system's entropy via `rand::rng()`; not a
/// measurement draw, so deliberately unseeded).
pub fn random_token() -> String {
    let mut rng = rand::rng();
    let (a, b) = (rand::Rng::next_u64(&mut rng), rand::Rng::next_u64(&mut rng));
    format!("{a:016x}{b:016x}")
}

/// A running workspace server.
pub struct Server {
    addr: SocketAddr,
    token: Option<String>,
    app: Arc<app::App>,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Server {
    /// Binds, starts the live view and serves on a runtime of its own thread.
    pub fn start(cfg: Config) -> Result<Server, ServeError> {
        if !cfg.listen.ip().is_loopback() && cfg.token.is_none() {
            return Err(ServeError::TokenRequired(cfg.listen));
        }
        if cfg.event_buffer == 0 {
            return Err(ServeError::Settings(
                "the event buffer must hold at least 1 event".into(),
            ));
        }
        let t = cfg.socket;
        if t.ping_interval.is_zero() || t.client_timeout <= t.ping_interval {
            return Err(ServeError::Settings(format!(
                "the client timeout ({:?}) must exceed the ping interval ({:?}), which must be > 0",
                t.client_timeout, t.ping_interval
            )));
        }
        let app = app::App::new(&cfg)?;
        let listener = std::net::TcpListener::bind(cfg.listen).map_err(|e| ServeError::Listen {
            addr: cfg.listen.to_string(),
            reason: e.to_string(),
        })?;
        let addr = listener.local_addr().map_err(|e| ServeError::Listen {
            addr: cfg.listen.to_string(),
            reason: e.to_string(),
        })?;
        listener
            .set_nonblocking(true)
            .map_err(|e| ServeError::Runtime(e.to_string()))?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .map_err(|e| ServeError::Runtime(e.to_string()))?;
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let router = http::router(app.clone());
        let thread = std::thread::Builder::new()
            .name("nanompc-serve".into())
            .spawn(move || {
                runtime.block_on(async move {
                    let listener = match tokio::net::TcpListener::from_std(listener) {
                        Ok(l) => l,
                        Err(e) => {
                            tracing::error!("workspace listener: {e}");
                            return;
                        }
                    };
                    // Not a graceful shutdown: open sockets would hold it forever. The run
                    // was stopped and saved before (App::shut_down).
                    tokio::select! {
                        served = axum::serve(listener, router) => {
                            if let Err(e) = served {
                                tracing::error!("workspace server: {e}");
                            }
                        }
                        _ = rx => {}
                    }
                });
                runtime.shutdown_background();
            })
            .map_err(|e| ServeError::Runtime(e.to_string()))?;
        Ok(Server {
            addr,
            token: cfg.token,
            app,
            shutdown: Some(tx),
            thread: Some(thread),
        })
    }

    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The URL to open (with the token when one is required).
    pub fn url(&self) -> String {
        match &self.token {
            Some(t) => format!("http://{}/?token={t}", self.addr),
            None => format!("http://{}/", self.addr),
        }
    }

    /// Stops the running trial safely (if any), waits for its run to end, then stops serving.
    pub fn shutdown(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        self.app.shut_down();
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop();
    }
}
