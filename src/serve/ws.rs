//! The workspace socket: live frames (a JSON `frame` message followed by the PNG as a binary
//! message), steps and run events out; `start`, `stop`, `claim`, `ping` in.
//!
//! Invariants: frames come from a latest-only watch channel and events from a bounded
//! broadcast, so a slow socket skips data and never holds up the engine; a message that is not
//! a known JSON command (or is too large, or binary) gets an `error` reply and the connection
//! and any run go on; only the controlling client may start or stop; when the controlling
//! client goes away during a run, the run is stopped safely.

use super::app::App;
use super::plan::Plan;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::response::Response;
use serde::Deserialize;
use serde_json::{json, Value};
use std::sync::Arc;
use tokio::sync::broadcast::error::RecvError;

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

fn handle(app: &Arc<App>, id: u64, text: &str) -> Value {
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
        Command::Start { plan } => match app.start_run(*plan) {
            Ok(_) => json!({ "type": "accepted" }),
            Err(e) => error(e),
        },
    }
}

async fn client(mut socket: WebSocket, app: Arc<App>) {
    let (id, controller) = app.register();
    let mut hello = app.status();
    hello["type"] = json!("hello");
    hello["client"] = json!(id);
    hello["controller"] = json!(controller);
    let mut frames = app.frames.subscribe();
    frames.mark_changed();
    let mut events = app.events.subscribe();
    if socket
        .send(Message::Text(hello.to_string().into()))
        .await
        .is_ok()
    {
        loop {
            let out: Vec<Message> = tokio::select! {
                msg = socket.recv() => match msg {
                    None | Some(Err(_)) | Some(Ok(Message::Close(_))) => break,
                    Some(Ok(Message::Text(t))) if t.as_str().len() > super::MAX_MESSAGE_BYTES => {
                        vec![Message::Text(error(format!(
                            "message of {} bytes refused (at most {} bytes)",
                            t.as_str().len(),
                            super::MAX_MESSAGE_BYTES
                        )).to_string().into())]
                    }
                    Some(Ok(Message::Text(t))) => {
                        vec![Message::Text(handle(&app, id, t.as_str()).to_string().into())]
                    }
                    Some(Ok(Message::Binary(_))) => {
                        vec![Message::Text(error("binary messages are not accepted").to_string().into())]
                    }
                    Some(Ok(_)) => Vec::new(),
                },
                changed = frames.changed() => {
                    if changed.is_err() {
                        break;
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
                    Err(RecvError::Lagged(n)) => {
                        vec![Message::Text(json!({"type": "lagged", "skipped": n}).to_string().into())]
                    }
                    Err(RecvError::Closed) => break,
                },
            };
            let mut failed = false;
            for m in out {
                if socket.send(m).await.is_err() {
                    failed = true;
                    break;
                }
            }
            if failed {
                break;
            }
        }
    }
    app.unregister(id);
}
