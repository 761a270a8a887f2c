//! The workspace socket: live frames (a JSON `frame` message followed by the PNG as a binary
//! message), steps and run events out; `start`, `stop`, `claim`, `ping` in; a WebSocket ping
//! every [`PING_INTERVAL`](super::PING_INTERVAL).
//!
//! Invariants: frames come from a latest-only watch channel and events from a bounded
//! broadcast, so a slow socket skips data and never holds up the engine; a message that is not
//! a known JSON command (or is too large, or binary) gets an `error` reply and the connection
//! and any run go on; only the controlling client may start or stop; a client from which
//! nothing (no message, no pong) has arrived for [`CLIENT_TIMEOUT`](super::CLIENT_TIMEOUT) is
//! dropped — also while a send to it is stuck — so a vanished network (no FIN) is noticed in
//! seconds, not at the TCP retransmission timeout; when the controlling client goes away
//! during a run, the run is stopped safely. Blocking work (the run folder) runs off the async
//! workers.

use super::app::App;
use super::plan::Plan;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::response::Response;
use serde::Deserialize;
use serde_json::{json, Value};
use std::sync::Arc;
use tokio::sync::broadcast::error::RecvError;
use tokio::time::Instant;

/// Commands a client may send.
#[derive(Debug, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
enum Command {
    Start { plan: Box<Plan> },
    Stop,
    Claim,
    Ping,
}

pub async fn upgrade(State(app): State<Arc<App>>, ws: WebSocketUpgrade) -> Response {
    // Up to the protocol limit a message is read and answered (an error above
    // MAX_MESSAGE_BYTES); beyond it the socket closes.
    ws.max_message_size(super::PROTOCOL_MAX_MESSAGE_BYTES)
        .max_frame_size(super::PROTOCOL_MAX_MESSAGE_BYTES)
        .on_upgrade(move |socket| client(socket, app))
}

fn error(msg: impl std::fmt::Display) -> Value {
    json!({ "type": "error", "message": msg.to_string() })
}

async fn handle(app: &Arc<App>, id: u64, text: &str) -> Value {
    let cmd: Command = match serde_json::from_str(text) {
        Ok(c) => c,
        Err(e) => {
            return error(format!(
                "malformed message ({e}); expected JSON {{\"type\": \"start\"|\"stop\"|\"claim\"|\"ping\", ...}}"
            ))
        }
    };
    match cmd {
        Command::Ping => json!({ "type": "pong" }),
        Command::Claim => json!({ "type": "control", "controller": app.claim(id) }),
        Command::Stop | Command::Start { .. } if !app.is_controller(id) => {
            error("this page is view-only: another page controls the workspace")
        }
        Command::Stop => match app.request_stop() {
            Some(run_id) => json!({ "type": "stopping", "run_id": run_id }),
            None => error("no run in progress"),
        },
        // Creating the run folder and writing the plan touch the disk: off the async workers.
        Command::Start { plan } => {
            let app = app.clone();
            match tokio::task::spawn_blocking(move || app.start_run(*plan)).await {
                Ok(Ok(_)) => json!({ "type": "accepted" }),
                Ok(Err(e)) => error(e),
                Err(e) => error(format!("starting the run: {e}")),
            }
        }
    }
}

fn text(v: Value) -> Message {
    Message::Text(v.to_string().into())
}

/// Why a client's loop ended.
enum Gone {
    /// Closed the socket, or a read or write failed (a reset, a message above the protocol
    /// limit).
    Closed,
    /// Nothing arrived for the client timeout.
    Silent,
}

async fn client(mut socket: WebSocket, app: Arc<App>) {
    let (id, controller) = app.register();
    let timing = app.socket_timing();
    let mut hello = app.status();
    hello["type"] = json!("hello");
    hello["client"] = json!(id);
    hello["controller"] = json!(controller);
    let mut frames = app.frames.subscribe();
    frames.mark_changed();
    let mut events = app.events.subscribe();
    let mut ping =
        tokio::time::interval_at(Instant::now() + timing.ping_interval, timing.ping_interval);
    ping.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last_heard = Instant::now();
    let gone = 'serve: {
        if socket.send(text(hello)).await.is_err() {
            break 'serve Gone::Closed;
        }
        loop {
            let deadline = last_heard + timing.client_timeout;
            let out: Vec<Message> = tokio::select! {
                msg = socket.recv() => {
                    last_heard = Instant::now();
                    match msg {
                        None | Some(Err(_)) | Some(Ok(Message::Close(_))) => break 'serve Gone::Closed,
                        Some(Ok(Message::Text(t))) if t.as_str().len() > super::MAX_MESSAGE_BYTES => {
                            vec![text(error(format!(
                                "message of {} bytes refused (at most {} bytes)",
                                t.as_str().len(),
                                super::MAX_MESSAGE_BYTES
                            )))]
                        }
                        Some(Ok(Message::Text(t))) => vec![text(handle(&app, id, t.as_str()).await)],
                        Some(Ok(Message::Binary(_))) => {
                            vec![text(error("binary messages are not accepted"))]
                        }
                        // Pongs (and the client's pings, answered by the socket itself).
                        Some(Ok(_)) => Vec::new(),
                    }
                },
                _ = tokio::time::sleep_until(deadline) => break 'serve Gone::Silent,
                _ = ping.tick() => vec![Message::Ping(Default::default())],
                changed = frames.changed() => {
                    if changed.is_err() {
                        break 'serve Gone::Closed;
                    }
                    let frame = frames.borrow_and_update().clone();
                    match frame {
                        Some(f) => vec![
                            Message::Text(f.meta.clone().into()),
                            Message::Binary(f.png.clone().into()),
                        ],
                        None => Vec::new(),
                    }
                },
                ev = events.recv() => match ev {
                    Ok(text) => vec![Message::Text(text.to_string().into())],
                    // This client fell behind: the oldest events are gone, carry on.
                    Err(RecvError::Lagged(n)) => vec![text(json!({"type": "lagged", "skipped": n}))],
                    Err(RecvError::Closed) => break 'serve Gone::Closed,
                },
            };
            // A send stuck on a full socket (a client that stopped reading, a network gone
            // without FIN) ends at the same deadline.
            let deadline = last_heard + timing.client_timeout;
            for m in out {
                match tokio::time::timeout_at(deadline, socket.send(m)).await {
                    Ok(Ok(())) => {}
                    Ok(Err(_)) => break 'serve Gone::Closed,
                    Err(_) => break 'serve Gone::Silent,
                }
            }
        }
    };
    let why = match gone {
        Gone::Closed => "closed the connection".to_string(),
        Gone::Silent => format!(
            "sent nothing (no message, no pong) for {:.1} s",
            timing.client_timeout.as_secs_f64()
        ),
    };
    app.unregister(id, &why);
}
