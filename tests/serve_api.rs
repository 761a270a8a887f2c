//! The workspace server's HTTP and WebSocket API without a browser: status codes, the token,
//! loopback/origin checks, path traversal out of the data folder, size limits (including the
//! socket's close above 1 MiB), malformed messages, control by one client, stop and loss of
//! the controlling connection (closed, or silent past the client timeout), slow and stalled
//! clients that never delay a run, obstacle detection on the idle view, trial outcomes in the
//! runs list, the `nanompc serve` process itself, and the reproducibility of a served run from
//! its plan script (re-run, and resumed after the server was killed).

mod common;

use common::{assert_plan_reruns_to_same_tables, floats, strings, table};
use futures_util::{SinkExt, StreamExt};
use nanompc::serve::{Config, Server, SocketTiming};
use nanompc::store::{Run, RunSpec, RunStatus};
use serde_json::{json, Value};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::time::Duration;
use tokio_tungstenite::tungstenite::Message;

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// Longest a test waits for an expected message (a hang guard, not a timing assertion).
const WAIT: Duration = Duration::from_secs(600);

struct Reply {
    status: u16,
    head: String,
    body: Vec<u8>,
}

impl Reply {
    fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
    fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| panic!("{e}: {}", self.text()))
    }
}

/// A raw HTTP/1.1 request: the path goes out byte for byte (no client-side normalization of
/// `..` or percent escapes).
fn http(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &[u8],
) -> Reply {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(WAIT)).unwrap();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    if !headers.iter().any(|(k, _)| k.eq_ignore_ascii_case("host")) {
        req.push_str(&format!("Host: {addr}\r\n"));
    }
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    s.write_all(req.as_bytes()).unwrap();
    s.write_all(body).unwrap();
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .unwrap_or_else(|| panic!("no HTTP head in {:?}", String::from_utf8_lossy(&raw)));
    let head = String::from_utf8_lossy(&raw[..split]).into_owned();
    let status = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    let mut body = raw[split + 4..].to_vec();
    if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        body = dechunk(&body);
    }
    Reply { status, head, body }
}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let Some(eol) = b.windows(2).position(|w| w == b"\r\n") else {
            return out;
        };
        let n = usize::from_str_radix(String::from_utf8_lossy(&b[..eol]).trim(), 16).unwrap_or(0);
        if n == 0 {
            return out;
        }
        out.extend_from_slice(&b[eol + 2..eol + 2 + n]);
        b = &b[eol + 4 + n..];
    }
}

fn get(addr: SocketAddr, path: &str) -> Reply {
    http(addr, "GET", path, &[], b"")
}

fn server(data: &Path, token: Option<&str>) -> Server {
    let mut cfg = Config::local(0, data);
    cfg.token = token.map(str::to_string);
    Server::start(cfg).unwrap()
}

async fn connect(
    addr: SocketAddr,
    query: &str,
) -> Result<Ws, tokio_tungstenite::tungstenite::Error> {
    tokio_tungstenite::connect_async(format!("ws://{addr}/ws{query}"))
        .await
        .map(|(ws, _)| ws)
}

/// Reads messages until a JSON text message satisfies `pred` (frames and other events are
/// skipped).
async fn until(ws: &mut Ws, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let read = async {
        while let Some(m) = ws.next().await {
            if let Message::Text(t) = m.expect("socket error") {
                let v: Value = serde_json::from_str(t.as_str()).expect("server sends JSON");
                if pred(&v) {
                    return v;
                }
            }
        }
        panic!("socket closed while waiting for {what}");
    };
    tokio::time::timeout(WAIT, read)
        .await
        .unwrap_or_else(|_| panic!("no {what} message"))
}

fn is(kind: &'static str) -> impl Fn(&Value) -> bool {
    move |v| v["type"] == kind
}

async fn send(ws: &mut Ws, v: Value) {
    ws.send(Message::Text(v.to_string().into())).await.unwrap();
}

/// A socket client of the server at `a` and its `hello`.
async fn joined(a: SocketAddr) -> (Ws, Value) {
    let mut ws = connect(a, "").await.unwrap();
    let hello = until(&mut ws, "hello", is("hello")).await;
    (ws, hello)
}

/// Sends `start` with `plan`; returns the run id of the `started` reply.
async fn start(ws: &mut Ws, plan: Value) -> String {
    send(ws, json!({"type": "start", "plan": plan})).await;
    let started = until(ws, "started", is("started")).await;
    started["run_id"].as_str().unwrap().to_string()
}

/// A trial plan: four points along x, one zone on the path (like the paper's obstacle line).
fn plan(sensor: &str, speed: &str) -> Value {
    json!({
        "points_um": [[0, 0], [50, 0], [100, 0], [150, 0]],
        "zones": [{"center_um": [75, 0], "r_c_um": 12, "r_s_um": 14}],
        "desired_speed_um_s": 3.0,
        "sensor": sensor,
        "speed": speed,
    })
}

/// Run `id` in `GET /api/runs`.
fn listed_run(a: SocketAddr, id: &str) -> Value {
    let runs = get(a, "/api/runs").json();
    runs["runs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["run_id"] == id)
        .cloned()
        .unwrap_or_else(|| panic!("{id} not in {runs}"))
}

fn run_dir_of(data: &Path, id: &str) -> PathBuf {
    data.join(id)
}

#[test]
fn pages_and_api_answer_with_status_codes() {
    let data = tempfile::tempdir().unwrap();
    let s = server(data.path(), None);
    let a = s.addr();
    let r = get(a, "/");
    assert_eq!(r.status, 200);
    assert!(r.text().contains("nanompc workspace"));
    assert!(r.head.to_ascii_lowercase().contains("text/html"));
    assert_eq!(get(a, "/workspace.js").status, 200);
    assert_eq!(get(a, "/workspace.css").status, 200);
    let st = get(a, "/api/status");
    assert_eq!(st.status, 200);
    assert_eq!(st.json()["running"], Value::Null);
    assert_eq!(st.json()["token_required"], false);
    assert_eq!(get(a, "/api/runs").json()["runs"], json!([]));
    assert_eq!(get(a, "/no/such/page").status, 404);
    assert_eq!(get(a, "/api/runs/20260101T000000Z-none-abcdef").status, 404);
    assert_eq!(http(a, "POST", "/api/status", &[], b"").status, 405);
}

#[test]
fn a_non_loopback_address_needs_a_token() {
    let data = tempfile::tempdir().unwrap();
    let mut cfg = Config::local(0, data.path());
    cfg.listen = "0.0.0.0:0".parse().unwrap();
    let err = Server::start(cfg).err().expect("refused without a token");
    assert!(err.to_string().contains("requires a token"), "{err}");
    assert_eq!(nanompc::serve::random_token().len(), 32);
    assert_ne!(
        nanompc::serve::random_token(),
        nanompc::serve::random_token()
    );
}

#[test]
fn socket_settings_are_checked() {
    let data = tempfile::tempdir().unwrap();
    let bad = |ping_ms: u64, timeout_ms: u64, buffer: usize| {
        let mut cfg = Config::local(0, data.path());
        cfg.socket = SocketTiming {
            ping_interval: Duration::from_millis(ping_ms),
            client_timeout: Duration::from_millis(timeout_ms),
        };
        cfg.event_buffer = buffer;
        Server::start(cfg).err().map(|e| e.to_string())
    };
    for (ping, timeout, buffer, what) in [
        (0, 1000, 4, "ping interval"),
        (2000, 2000, 4, "client timeout"),
        (200, 1000, 0, "event buffer"),
    ] {
        let e = bad(ping, timeout, buffer).expect("refused");
        assert!(e.contains(what), "{e}");
    }
    assert_eq!(bad(200, 1000, 1), None);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_token_is_checked_on_every_request_and_on_the_socket() {
    let data = tempfile::tempdir().unwrap();
    let s = server(data.path(), Some("s3cret-token"));
    let a = s.addr();
    for path in ["/", "/workspace.js", "/api/status", "/api/runs", "/ws"] {
        assert_eq!(get(a, path).status, 401, "{path} without token");
        assert_eq!(
            get(a, &format!("{path}?token=wrong")).status,
            401,
            "{path} wrong token"
        );
    }
    let ok = get(a, "/?token=s3cret-token");
    assert_eq!(ok.status, 200);
    assert!(
        ok.head.contains("nanompc_token=s3cret-token"),
        "{}",
        ok.head
    );
    let cookie = http(
        a,
        "GET",
        "/workspace.css",
        &[("Cookie", "nanompc_token=s3cret-token")],
        b"",
    );
    assert_eq!(cookie.status, 200);
    let bearer = http(
        a,
        "GET",
        "/api/runs",
        &[("Authorization", "Bearer s3cret-token")],
        b"",
    );
    assert_eq!(bearer.status, 200);
    // The socket: refused without the token, a hello with it.
    match connect(a, "").await {
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status(), 401),
        other => panic!("socket without token: {:?}", other.map(|_| ())),
    }
    assert!(connect(a, "?token=nope").await.is_err());
    let mut ws = connect(a, "?token=s3cret-token").await.unwrap();
    let hello = until(&mut ws, "hello", is("hello")).await;
    assert_eq!(hello["token_required"], true);
    assert_eq!(hello["controller"], true);
}

#[test]
fn foreign_hosts_and_origins_are_refused() {
    let data = tempfile::tempdir().unwrap();
    let s = server(data.path(), None);
    let a = s.addr();
    // DNS rebinding: a page of another site resolved to 127.0.0.1.
    let r = http(a, "GET", "/api/runs", &[("Host", "evil.example:8080")], b"");
    assert_eq!(r.status, 403);
    let r = http(a, "GET", "/", &[("Host", "127.0.0.1.evil.example")], b"");
    assert_eq!(r.status, 403);
    // Cross-site requests and sockets carry the other site's Origin.
    let host = a.to_string();
    let r = http(
        a,
        "GET",
        "/api/status",
        &[("Origin", "http://evil.example")],
        b"",
    );
    assert_eq!(r.status, 403);
    let same = format!("http://{host}");
    let r = http(a, "GET", "/api/status", &[("Origin", same.as_str())], b"");
    assert_eq!(r.status, 200);
    let r = http(a, "GET", "/", &[("Host", "localhost")], b"");
    assert_eq!(r.status, 200);
}

/// A finished run folder made with the store (no engine), plus a file.
fn fake_run(data: &Path) -> String {
    let run = Run::create(
        data,
        RunSpec {
            script_path: PathBuf::from("demo.rhai"),
            script_text: "print(1);".into(),
            arguments: vec![],
            params: Default::default(),
            seed: 1,
        },
    )
    .unwrap();
    let id = run.id().to_string();
    std::fs::write(run.dir().join("notes.txt"), "inside the run").unwrap();
    std::fs::create_dir_all(run.dir().join("sub")).unwrap();
    std::fs::write(run.dir().join("sub/deep.txt"), "deeper").unwrap();
    run.finish(RunStatus::Completed, None).unwrap();
    id
}

#[test]
fn files_cannot_leave_the_data_folder() {
    let root = tempfile::tempdir().unwrap();
    let data = root.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    std::fs::write(root.path().join("secret.txt"), "TOP-SECRET").unwrap();
    let s = server(&data, None);
    let a = s.addr();
    let id = fake_run(&data);
    let dir = data.join(&id);
    // A symlink inside the run folder pointing out of it, and a "run" that is a symlink to a
    // folder outside the data folder.
    std::os::unix::fs::symlink(root.path().join("secret.txt"), dir.join("link.txt")).unwrap();
    let outside = root.path().join("outside-run");
    std::fs::create_dir_all(&outside).unwrap();
    std::fs::copy(dir.join("manifest.json"), outside.join("manifest.json")).unwrap();
    std::fs::write(outside.join("secret.txt"), "TOP-SECRET").unwrap();
    std::os::unix::fs::symlink(&outside, data.join("linkrun")).unwrap();

    let base = format!("/api/runs/{id}/files");
    let ok = get(a, &format!("{base}/notes.txt"));
    assert_eq!(ok.status, 200);
    assert_eq!(ok.text(), "inside the run");
    assert_eq!(get(a, &format!("{base}/sub/deep.txt")).status, 200);
    assert_eq!(get(a, &format!("{base}/manifest.json")).status, 200);
    assert_eq!(get(a, &format!("{base}/missing.txt")).status, 404);
    let cases: &[(&str, &[u16])] = &[
        ("/../../secret.txt", &[400]),
        ("/sub/../../../secret.txt", &[400]),
        ("/sub/../notes.txt", &[400]),
        ("/%2e%2e/%2e%2e/secret.txt", &[400]),
        ("/..%2F..%2Fsecret.txt", &[400]),
        ("/%2E%2E%5C..%5Csecret.txt", &[400]),
        ("/%2Fetc%2Fpasswd", &[400]),
        ("//etc/passwd", &[400, 404]),
        ("/./notes.txt", &[400]),
        ("/link.txt", &[403]),
        ("/sub", &[404]),
    ];
    for (tail, codes) in cases {
        let r = get(a, &format!("{base}{tail}"));
        assert!(
            codes.contains(&r.status),
            "{tail}: {} {}",
            r.status,
            r.text()
        );
        assert!(
            !r.text().contains("TOP-SECRET") && !r.text().contains("root:"),
            "{tail}"
        );
    }
    for run in [
        "..",
        "%2e%2e",
        "..%2F..%2Foutside-run",
        "%2Ftmp",
        ".hidden",
        "linkrun",
    ] {
        let r = get(a, &format!("/api/runs/{run}/files/secret.txt"));
        assert!([400, 403, 404].contains(&r.status), "{run}: {}", r.status);
        assert!(!r.text().contains("TOP-SECRET"), "{run}");
        let r = get(a, &format!("/api/runs/{run}"));
        assert!([400, 403, 404].contains(&r.status), "{run}: {}", r.status);
    }
    assert_eq!(get(a, "/api/runs/linkrun").status, 403);
    // The runs list and a run's details.
    let runs = get(a, "/api/runs").json();
    assert!(runs["runs"]
        .as_array()
        .unwrap()
        .iter()
        .any(|r| r["run_id"] == id.as_str()));
    let d = get(a, &format!("/api/runs/{id}")).json();
    assert_eq!(d["status"], "completed");
    // A run without trials lists no outcomes.
    let listed = listed_run(a, &id);
    assert_eq!(listed["outcomes"], json!({}));
    assert_eq!(listed["last_trial"], Value::Null);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn size_limits_and_malformed_input_get_errors() {
    let data = tempfile::tempdir().unwrap();
    let s = server(data.path(), None);
    let a = s.addr();
    let big = vec![b' '; 200 * 1024];
    assert_eq!(
        http(
            a,
            "POST",
            "/api/plan",
            &[("Content-Type", "application/json")],
            &big
        )
        .status,
        413
    );
    assert_eq!(http(a, "POST", "/api/plan", &[], b"{not json").status, 400);
    let bad = json!({"points_um": [[0, 0], [1e9, 0]]}).to_string();
    let r = http(a, "POST", "/api/plan", &[], bad.as_bytes());
    assert_eq!(r.status, 422);
    assert!(
        r.json()["error"]
            .as_str()
            .unwrap()
            .contains("points_um[1].x"),
        "{}",
        r.text()
    );
    let good = plan("sem", "max").to_string();
    let r = http(a, "POST", "/api/plan", &[], good.as_bytes());
    assert_eq!(r.status, 200, "{}", r.text());
    let script = r.json()["script"].as_str().unwrap().to_string();
    assert!(
        script
            .contains("path_points([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0], [150.0, 0.0]], false)"),
        "{script}"
    );
    assert!(
        script.contains("obstacle([75.0, 0.0], 12.0, 14.0)"),
        "{script}"
    );

    let (mut ws, _) = joined(a).await;
    for msg in [
        "not json".to_string(),
        "{\"type\": \"launch\"}".into(),
        "{\"type\": \"start\"}".into(),
        json!({"type": "start", "plan": {"points_um": [[0, 0]]}}).to_string(),
        json!({"type": "start", "plan": {"points_um": [[0, 0], [10, 0]], "zones": [{"center_um": [5, 0], "r_c_um": 5, "r_s_um": 2}]}}).to_string(),
        json!({"type": "start", "plan": {"points_um": [[0, 0], [10, 0]], "speed": "x1000"}}).to_string(),
        json!({"type": "stop"}).to_string(),
        " ".repeat(100 * 1024),
    ] {
        ws.send(Message::Text(msg.clone().into())).await.unwrap();
        let e = until(&mut ws, "error", is("error")).await;
        assert!(!e["message"].as_str().unwrap().is_empty(), "{msg:.60}");
    }
    ws.send(Message::Binary(vec![1, 2, 3].into()))
        .await
        .unwrap();
    until(&mut ws, "error for binary", is("error")).await;
    send(&mut ws, json!({"type": "ping"})).await;
    until(&mut ws, "pong", is("pong")).await;
    assert!(
        std::fs::read_dir(data.path()).unwrap().next().is_none(),
        "no run folder was made"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_client_controls_stop_ends_the_run_aborted_and_garbage_never_stops_it() {
    let data = tempfile::tempdir().unwrap();
    let s = server(data.path(), None);
    let a = s.addr();
    let (mut boss, hello) = joined(a).await;
    assert_eq!(hello["controller"], true);
    let (mut viewer, hello) = joined(a).await;
    assert_eq!(hello["controller"], false);
    send(&mut viewer, json!({"type": "claim"})).await;
    assert_eq!(
        until(&mut viewer, "control", is("control")).await["controller"],
        false
    );
    send(
        &mut viewer,
        json!({"type": "start", "plan": plan("ideal", "x1")}),
    )
    .await;
    let e = until(&mut viewer, "error", is("error")).await;
    assert!(e["message"].as_str().unwrap().contains("view-only"));

    send(
        &mut boss,
        json!({"type": "start", "plan": plan("ideal", "x1")}),
    )
    .await;
    let started = until(&mut boss, "started", is("started")).await;
    let id = started["run_id"].as_str().unwrap().to_string();
    until(&mut viewer, "started (viewer)", is("started")).await;
    let first = until(&mut viewer, "a step", is("step")).await;
    assert_eq!(first["run_id"], id.as_str());
    assert_eq!(first["rho_true_um"].as_array().unwrap().len(), 1);
    // A second start, garbage and the viewer's stop: errors, the run goes on.
    send(
        &mut boss,
        json!({"type": "start", "plan": plan("ideal", "x1")}),
    )
    .await;
    assert!(until(&mut boss, "error", is("error")).await["message"]
        .as_str()
        .unwrap()
        .contains("in progress"));
    boss.send(Message::Text("{{{".into())).await.unwrap();
    until(&mut boss, "error", is("error")).await;
    send(&mut viewer, json!({"type": "stop"})).await;
    until(&mut viewer, "error", is("error")).await;
    let k0 = first["k"].as_u64().unwrap();
    until(&mut viewer, "a later step", |v| {
        v["type"] == "step" && v["k"].as_u64() > Some(k0)
    })
    .await;
    assert_eq!(
        get(a, "/api/status").json()["running"]["run_id"],
        id.as_str()
    );

    send(&mut boss, json!({"type": "stop"})).await;
    let fin = until(&mut viewer, "finished", is("finished")).await;
    assert_eq!(fin["outcomes"], json!(["aborted"]));
    assert_eq!(fin["status"], "completed");
    let dir = run_dir_of(data.path(), &id);
    let trials = table(&dir, "trials");
    assert_eq!(strings(&trials, "outcome"), vec!["aborted"]);
    // The stop went to every axis (its latency from the request is recorded).
    let latency = floats(&trials, "stop_latency_s")[0];
    assert!(
        latency.is_finite() && latency >= 0.0,
        "stop sent: {latency}"
    );
    assert_eq!(strings(&trials, "reason"), vec!["stop requested"]);
    assert!(dir.join("plan.rhai").is_file() && dir.join("plan.json").is_file());
    // The runs list tells the aborted trial from the completed run.
    let listed = listed_run(a, &id);
    assert_eq!(listed["status"], "completed");
    assert_eq!(listed["outcomes"], json!({"aborted": 1}), "{listed}");
    assert_eq!(
        listed["last_trial"],
        json!({"outcome": "aborted", "reason": "stop requested"})
    );
    // Details and the same report as `nanompc report`.
    let d = get(a, &format!("/api/runs/{id}")).json();
    assert_eq!(d["trials"][0]["outcome"], "aborted");
    let r = http(a, "POST", &format!("/api/runs/{id}/report"), &[], b"");
    assert_eq!(r.status, 200, "{}", r.text());
    let rep = r.json();
    assert!(dir.join("report.md").is_file());
    let fig = rep["figures"][0].as_str().expect("a figure");
    let png = get(a, &format!("/api/runs/{id}/files/{fig}"));
    assert_eq!(png.status, 200);
    assert!(png.body.starts_with(b"\x89PNG"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn losing_the_controlling_connection_stops_the_run() {
    let data = tempfile::tempdir().unwrap();
    let s = server(data.path(), None);
    let a = s.addr();
    let (viewer, _) = joined(a).await; // the viewer controls first ...
    let (mut boss, _) = joined(a).await;
    drop(viewer); // ... and leaves; the second page takes control.
    let mut got = false;
    for _ in 0..100 {
        send(&mut boss, json!({"type": "claim"})).await;
        if until(&mut boss, "control", is("control")).await["controller"] == true {
            got = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(got, "control passes on when the controller leaves");
    let (mut watcher, _) = joined(a).await;
    let id = start(&mut boss, plan("ideal", "x1")).await;
    until(&mut boss, "a step", is("step")).await;
    drop(boss);
    let fin = until(&mut watcher, "finished", is("finished")).await;
    assert_eq!(fin["run_id"], id.as_str());
    assert_eq!(fin["outcomes"], json!(["aborted"]));
    assert_eq!(
        strings(&table(&data.path().join(&id), "trials"), "outcome"),
        vec!["aborted"]
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_served_run_completes_and_its_plan_reruns_to_the_same_tables() {
    let data = tempfile::tempdir().unwrap();
    let s = server(data.path(), None);
    let a = s.addr();
    let (mut ws, _) = joined(a).await;
    let id = start(&mut ws, plan("ideal", "max")).await;
    let fin = until(&mut ws, "finished", is("finished")).await;
    assert_eq!(fin["outcomes"], json!(["completed"]), "{fin}");
    let dir = data.path().join(&id);
    let trials = table(&dir, "trials");
    let min_rho: f64 = trials
        .column("min_rho_um")
        .unwrap()
        .f64()
        .unwrap()
        .get(0)
        .unwrap();
    assert!(min_rho >= 14.0, "min rho {min_rho} below r_s");
    // Listed like any run, with its trial's outcome.
    let listed = listed_run(a, &id);
    assert_eq!(listed["status"], "completed");
    assert_eq!(listed["outcomes"], json!({"completed": 1}), "{listed}");
    assert_eq!(listed["last_trial"]["outcome"], "completed", "{listed}");
    // `nanompc run <run>/plan.rhai` gives the same tables.
    let out = tempfile::tempdir().unwrap();
    assert_plan_reruns_to_same_tables(&dir, out.path());
}

/// `--platform` with a platform file (a `[stage]` table): the plans select its devices with
/// `platform(…)`, so `plan.rhai` reruns on the same devices; the status names the file.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_platform_file_selects_the_devices_of_every_plan() {
    let data = tempfile::tempdir().unwrap();
    let plat = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("characterization/platforms/sim.toml");
    let s = start_on(data.path(), plat.clone()).unwrap();
    let a = s.addr();
    let status = get(a, "/api/status").json();
    assert_eq!(
        status["platform"],
        plat.canonicalize().unwrap().display().to_string()
    );
    let good = plan("ideal", "x1").to_string();
    let r = http(a, "POST", "/api/plan", &[], good.as_bytes());
    assert_eq!(r.status, 200, "{}", r.text());
    let script = r.json()["script"].as_str().unwrap().to_string();
    assert!(script.contains("platform(\""), "{script}");
    assert!(script.contains("sim.toml\");"), "{script}");
    // A file that is neither a platform nor physics parameters is refused at start.
    let bad = data.path().join("bad.toml");
    std::fs::write(&bad, "[stage]\ndriver = \"warp\"\n").unwrap();
    let e = start_on(data.path(), bad)
        .err()
        .expect("refused")
        .to_string();
    assert!(e.contains("warp"), "{e}");
}

/// `Server::start` with `--platform plat`.
fn start_on(data: &Path, plat: PathBuf) -> Result<Server, nanompc::serve::ServeError> {
    let mut cfg = Config::local(0, data);
    cfg.platform = Some(plat);
    Server::start(cfg)
}

/// Writes platform file `plat`: the simulated stage, the microscope a frame folder `folder`
/// (relative to the file) at 1 µm/px.
fn folder_platform(plat: &Path, folder: &str) {
    std::fs::write(
        plat,
        format!(
            "[stage]\ndriver = \"sim\"\n[microscope]\nsource = \"folder\"\npath = \"{folder}\"\n\
             scale_um_per_px = 1.0\n"
        ),
    )
    .unwrap();
}

/// A platform whose microscope is a recording (`source = "replay"`): between runs the live view
/// plays the recorded frames, localized, at the frame period and from the start again at the
/// end; the status names the source.
/// A sim platform's `[microscope] scan_mode` is the idle view's and the plans' default (a plan
/// writes its scan mode into the script, so the page must offer the platform's).
#[test]
fn a_sim_platform_scan_mode_is_the_plans_default() {
    let data = tempfile::tempdir().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let text = common::sim_platform_text().replace("scan_mode = 1", "scan_mode = 2");
    assert!(text.contains("scan_mode = 2"), "{text}");
    let plat = dir.path().join("mode2.toml");
    std::fs::write(&plat, text).unwrap();
    let s = start_on(data.path(), plat).unwrap();
    let status = get(s.addr(), "/api/status").json();
    assert_eq!(status["idle_scan_mode"], 2, "{status}");
    assert_eq!(status["defaults"]["scan_mode"], 2, "{status}");
    assert_eq!(status["defaults"]["sensor"], "sem", "{status}");
    assert_eq!(status["stage"], "sim", "{status}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_idle_view_shows_the_platform_microscope() {
    use nanompc::vision::{BitDepth, FrameRecorder, SceneConfig, Sem, SemConfig};
    let data = tempfile::tempdir().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut sem = Sem::new(SemConfig::default(), SceneConfig::default()).unwrap();
    let mut rec = FrameRecorder::create(&dir.path().join("rec"), BitDepth::Eight).unwrap();
    for (i, p) in [[0.0, 0.0], [20.0, -10.0]].into_iter().enumerate() {
        rec.record(&sem.render_static(p, i as f64).unwrap())
            .unwrap();
    }
    let plat = dir.path().join("replay.toml");
    std::fs::write(
        &plat,
        "name = \"replay\"\n[stage]\ndriver = \"sim\"\n[microscope]\nsource = \"replay\"\n\
         path = \"rec\"\nscale_um_per_px = 1.0\norigin_um = [-305.0, -230.0]\n",
    )
    .unwrap();
    let s = start_on(data.path(), plat).unwrap();
    let status = get(s.addr(), "/api/status").json();
    assert_eq!(status["microscope"]["source"], "replay", "{status}");
    let mut ws = connect(s.addr(), "").await.unwrap();
    let hello = until(&mut ws, "hello", is("hello")).await;
    assert_eq!(hello["microscope"]["source"], "replay");
    // Three frames of a two-frame recording: it starts again at its end.
    let mut tips = Vec::new();
    while tips.len() < 3 {
        let m = until(&mut ws, "an idle frame", is("frame")).await;
        assert_eq!(m["source"], "idle");
        assert_eq!(m["scale_um_per_px"], 1.0);
        let tip = &m["tip"];
        tips.push([tip["x_um"].as_f64().unwrap(), tip["y_um"].as_f64().unwrap()]);
    }
    // Every frame is localized where the recording has the probe (the replay may start with
    // either frame, as the view comes up while the first is being shown).
    for t in &tips {
        let near = |p: [f64; 2]| (t[0] - p[0]).hypot(t[1] - p[1]) < 2.0;
        assert!(near([0.0, 0.0]) || near([20.0, -10.0]), "tip at {t:?}");
    }
    assert!(
        tips.windows(2).any(|w| w[0] != w[1]),
        "both recorded frames shown: {tips:?}"
    );
    let status = get(s.addr(), "/api/status").json();
    assert!(status["microscope"]["error"].is_null(), "{status}");
    // Its stage is simulated and the replay cannot image it: the page's default sensor is the
    // true position, a plan with the SEM sensor is refused before a run folder is made, and
    // one with the default sensor runs.
    assert_eq!(status["stage"], "sim", "{status}");
    assert_eq!(status["defaults"]["sensor"], "ideal", "{status}");
    let runs_before = std::fs::read_dir(data.path()).unwrap().count();
    send(
        &mut ws,
        json!({"type": "start", "plan": plan("sem", "max")}),
    )
    .await;
    let e = until(&mut ws, "error", is("error")).await;
    let msg = e["message"].as_str().unwrap();
    assert!(
        msg.contains("sensor `sem`") && msg.contains("allowed sensor is `ideal`"),
        "{e}"
    );
    assert_eq!(std::fs::read_dir(data.path()).unwrap().count(), runs_before);
    let mut p = plan("ideal", "max");
    p["points_um"] = json!([[0, 0], [10, 0], [20, 0]]);
    p["zones"] = json!([]);
    start(&mut ws, p).await;
    let fin = until(&mut ws, "finished", is("finished")).await;
    assert_eq!(fin["outcomes"], json!(["completed"]), "{fin}");
    // A platform whose microscope cannot open is refused at start, naming the problem.
    let bad = dir.path().join("bad.toml");
    folder_platform(&bad, "nowhere");
    let e = start_on(data.path(), bad)
        .err()
        .expect("refused")
        .to_string();
    assert!(e.contains("does not exist"), "{e}");
    s.shutdown();
}

/// A server with its own socket timing (pings, client timeout).
fn server_timed(data: &Path, ping: Duration, timeout: Duration) -> Server {
    let mut cfg = Config::local(0, data);
    cfg.socket = SocketTiming {
        ping_interval: ping,
        client_timeout: timeout,
    };
    Server::start(cfg).unwrap()
}

/// A socket client whose receive buffer is small (4 KiB asked), so that a client that reads
/// slowly or not at all pushes back on the server after a few messages, not megabytes.
async fn connect_small_buffer(addr: SocketAddr) -> Ws {
    let sock = tokio::net::TcpSocket::new_v4().unwrap();
    sock.set_recv_buffer_size(4096).unwrap();
    let tcp = sock.connect(addr).await.unwrap();
    let (ws, _) = tokio_tungstenite::client_async(
        format!("ws://{addr}/ws"),
        tokio_tungstenite::MaybeTlsStream::Plain(tcp),
    )
    .await
    .unwrap();
    ws
}

/// The id of a `started` message.
fn run_id(started: &Value) -> String {
    started["run_id"].as_str().unwrap().to_string()
}

/// Reads until `finished` (sleeping `delay` after each message): (lagged messages, events
/// they skipped, steps received).
async fn read_to_finished(ws: &mut Ws, delay: Duration) -> (u64, u64, u64) {
    let (mut lagged, mut skipped, mut steps) = (0, 0, 0);
    loop {
        let m = tokio::time::timeout(WAIT, ws.next())
            .await
            .expect("messages keep coming")
            .expect("still connected")
            .expect("socket error");
        if let Message::Text(t) = m {
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            match v["type"].as_str() {
                Some("lagged") => {
                    lagged += 1;
                    skipped += v["skipped"].as_u64().unwrap();
                }
                Some("step") => steps += 1,
                Some("finished") => return (lagged, skipped, steps),
                _ => {}
            }
        }
        tokio::time::sleep(delay).await;
    }
}

/// The "a slow browser drops frames, never delays control": during a simulated-SEM run
/// at full speed (≈ 110 frames of ≈ 280 KB PNG) one client reads nothing until the run has
/// ended and another reads one message per 50 ms, both with a 4 KiB receive buffer and an
/// event buffer of 4 per client. The run completes, the reading controller gets every step and
/// frames, the API answers during the run; the stalled client (whose sends blocked once the
/// socket buffers, ≤ 4 MiB, were full) is told it `lagged`, every step either reaching a slow
/// client or counted as skipped; and the run's tables equal those of the same plan run from
/// the command line without any client (simulated time: a delayed control step would change
/// them).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_and_slow_clients_drop_data_and_never_delay_the_run() {
    let data = tempfile::tempdir().unwrap();
    let mut cfg = Config::local(0, data.path());
    // A long client timeout: the stalled client stays connected for the whole run.
    cfg.socket = SocketTiming {
        ping_interval: Duration::from_secs(1),
        client_timeout: WAIT,
    };
    cfg.event_buffer = 4;
    let s = Server::start(cfg).unwrap();
    let a = s.addr();
    let (mut boss, hello) = joined(a).await;
    assert_eq!(hello["controller"], true);
    let mut stalled = connect_small_buffer(a).await;
    let mut slow = connect_small_buffer(a).await;
    // A 400 µm path (≈ 110 frames, ≈ 30 MB of PNG): even when a busy machine's encoder skips
    // frames, more than the socket buffers hold reaches the stalled client.
    let mut long = plan("sem", "max");
    long["points_um"] = json!([
        [0, 0],
        [50, 0],
        [100, 0],
        [150, 0],
        [250, 0],
        [350, 0],
        [400, 0]
    ]);
    let id = start(&mut boss, long).await;
    let slow_reader =
        tokio::spawn(async move { read_to_finished(&mut slow, Duration::from_millis(50)).await });
    // While the run goes: the API answers, the reading client gets steps and run frames.
    let (mut steps, mut run_frames, mut frame_bytes, mut ks) = (0u64, 0u64, 0usize, Vec::new());
    let mut status_during_run = None;
    let fin = loop {
        let m = tokio::time::timeout(WAIT, boss.next())
            .await
            .expect("the controller gets messages")
            .unwrap()
            .unwrap();
        let t = match m {
            Message::Text(t) => t,
            Message::Binary(b) => {
                frame_bytes += b.len();
                continue;
            }
            _ => continue,
        };
        let v: Value = serde_json::from_str(t.as_str()).unwrap();
        match v["type"].as_str() {
            Some("step") => {
                steps += 1;
                ks.push(v["k"].as_u64().unwrap());
                if steps == 1 {
                    status_during_run = Some(
                        tokio::task::spawn_blocking(move || get(a, "/api/status").json())
                            .await
                            .unwrap(),
                    );
                }
            }
            Some("frame") if v["source"] == "run" => run_frames += 1,
            Some("lagged") => panic!("the reading controller lagged: {v}"),
            Some("finished") => break v,
            _ => {}
        }
    };
    assert_eq!(fin["outcomes"], json!(["completed"]), "{fin}");
    let status = status_during_run.expect("a step");
    assert_eq!(status["running"]["run_id"], id.as_str(), "{status}");
    let stalled_counts = read_to_finished(&mut stalled, Duration::ZERO).await;
    let slow_counts = slow_reader.await.unwrap();
    let dir = data.path().join(&id);
    let table_steps = table(&dir, "steps").height() as u64;
    println!(
        "steps: {table_steps} in the table, {steps} to the controller; (lagged messages, \
         events skipped, steps received): stalled client {stalled_counts:?}, slow client \
         {slow_counts:?}; {run_frames} run frames ({frame_bytes} bytes of PNG) to the controller"
    );
    assert_eq!(steps, table_steps, "the reading client sees every step");
    assert!(ks.windows(2).all(|w| w[1] > w[0]), "steps in order");
    assert!(run_frames > 0, "run frames reach the reading client");
    // More PNG than the socket buffers hold (≤ 4 MiB on Linux): the stalled client's sends blocked.
    assert!(frame_bytes > 8 << 20, "{frame_bytes} bytes of frames");
    let (lagged, skipped, _) = stalled_counts;
    assert!(
        lagged > 0 && skipped > 0,
        "the stalled client is told it lagged"
    );
    for (lagged, skipped, got) in [stalled_counts, slow_counts] {
        assert_eq!(lagged > 0, skipped > 0);
        // Skipped events are steps and at most the `started` message.
        assert!(
            got + skipped >= table_steps && got + skipped <= table_steps + 1,
            "{got} steps + {skipped} skipped of {table_steps}"
        );
    }
    let out = tempfile::tempdir().unwrap();
    assert_plan_reruns_to_same_tables(&dir, out.path());
}

/// The WebSocket handshake over a raw TCP socket, as the first (controlling) client; returns
/// the socket after the server's `hello`.
fn raw_ws(addr: SocketAddr) -> TcpStream {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(WAIT)).unwrap();
    write!(
        s,
        "GET /ws HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    .unwrap();
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    // The hello follows the registration: once it is here, this client controls.
    while !String::from_utf8_lossy(&got).contains("\"hello\"") {
        let n = s.read(&mut buf).unwrap();
        assert!(n > 0, "closed during the handshake");
        got.extend_from_slice(&buf[..n]);
    }
    let text = String::from_utf8_lossy(&got);
    assert!(text.starts_with("HTTP/1.1 101"), "{text:.200}");
    assert!(text.contains("\"controller\":true"), "{text:.400}");
    s
}

/// A masked client text frame (RFC 6455 §5.2).
fn ws_text_frame(payload: &[u8]) -> Vec<u8> {
    let mask = [0x37u8, 0xfa, 0x21, 0x3d];
    let mut f = vec![0x81];
    match payload.len() {
        n if n < 126 => f.push(0x80 | n as u8),
        n if n <= 0xffff => {
            f.push(0x80 | 126);
            f.extend_from_slice(&(n as u16).to_be_bytes());
        }
        n => {
            f.push(0x80 | 127);
            f.extend_from_slice(&(n as u64).to_be_bytes());
        }
    }
    f.extend_from_slice(&mask);
    f.extend(payload.iter().enumerate().map(|(i, b)| b ^ mask[i % 4]));
    f
}

/// A controlling client whose network vanished without a FIN: it starts a run, then neither
/// reads nor answers pings. The server drops it after the client timeout (1 s here, pings every
/// 0.2 s) and the run ends `aborted` by the stop path, while a client that keeps reading (and
/// so answers pings) stays connected well past the timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_controlling_connection_is_dropped_and_its_run_stops() {
    let data = tempfile::tempdir().unwrap();
    let timeout = Duration::from_secs(1);
    let s = server_timed(data.path(), Duration::from_millis(200), timeout);
    let a = s.addr();
    let mut raw = raw_ws(a);
    let (mut watcher, hello) = joined(a).await;
    assert_eq!(hello["controller"], false);
    let start = json!({"type": "start", "plan": plan("ideal", "x1")}).to_string();
    // Before the server hears the start (a lower bound of the drop time).
    let t0 = std::time::Instant::now();
    raw.write_all(&ws_text_frame(start.as_bytes())).unwrap();
    // From here the raw client is silent: no reads, no pongs, no FIN.
    let id = run_id(&until(&mut watcher, "started", is("started")).await);
    let lost = until(&mut watcher, "the controller's loss", is("error")).await;
    let message = lost["message"].as_str().unwrap();
    assert!(
        message.contains("sent nothing") && message.contains(&id),
        "{message}"
    );
    let fin = until(&mut watcher, "finished", is("finished")).await;
    let silent_s = t0.elapsed().as_secs_f64();
    println!("silent controller dropped, run finished {silent_s:.2} s after the start");
    assert!(
        silent_s >= timeout.as_secs_f64(),
        "dropped before the timeout"
    );
    assert_eq!(fin["run_id"], id.as_str());
    assert_eq!(fin["outcomes"], json!(["aborted"]));
    let trials = table(&data.path().join(&id), "trials");
    assert_eq!(strings(&trials, "outcome"), vec!["aborted"]);
    assert_eq!(strings(&trials, "reason"), vec!["stop requested"]);
    // The watcher answered every ping while reading: still connected, it may now take control.
    send(&mut watcher, json!({"type": "claim"})).await;
    assert_eq!(
        until(&mut watcher, "control", is("control")).await["controller"],
        true
    );
    drop(raw);
}

/// A socket message above the protocol limit (1 MiB) closes that socket without a reply; from
/// the controlling client during a run it is a lost connection, so the run stops `aborted`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_message_above_the_protocol_limit_closes_the_socket_and_stops_the_run() {
    let data = tempfile::tempdir().unwrap();
    let s = server(data.path(), None);
    let a = s.addr();
    let (mut boss, _) = joined(a).await;
    let (mut watcher, _) = joined(a).await;
    let id = start(&mut boss, plan("ideal", "x1")).await;
    until(&mut boss, "a step", is("step")).await;
    let huge = " ".repeat(nanompc::serve::PROTOCOL_MAX_MESSAGE_BYTES + 512 * 1024);
    // The server may close while the client is still writing.
    let _ = boss.send(Message::Text(huge.into())).await;
    let closed = tokio::time::timeout(WAIT, async {
        loop {
            match boss.next().await {
                None | Some(Err(_)) | Some(Ok(Message::Close(_))) => return,
                Some(Ok(Message::Text(t))) => {
                    let v: Value = serde_json::from_str(t.as_str()).unwrap();
                    assert_ne!(v["type"], "error", "no reply above the limit: {v}");
                }
                Some(Ok(_)) => {}
            }
        }
    })
    .await;
    assert!(closed.is_ok(), "the socket closes");
    let lost = until(&mut watcher, "the controller's loss", is("error")).await;
    assert!(
        lost["message"]
            .as_str()
            .unwrap()
            .contains("closed the connection"),
        "{lost}"
    );
    let fin = until(&mut watcher, "finished", is("finished")).await;
    assert_eq!(fin["run_id"], id.as_str());
    assert_eq!(fin["outcomes"], json!(["aborted"]));
}

/// "Propose zones" on the idle simulated SEM finds the idle scene's particles (the objects the
/// simulated microscope draws) at their true centres, covering their radii, and not the probe
/// at the stage origin.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn detection_proposes_the_idle_particles_and_not_the_probe() {
    let data = tempfile::tempdir().unwrap();
    let s = server(data.path(), None);
    let a = s.addr();
    let mut ws = connect(a, "").await.unwrap();
    until(&mut ws, "an idle frame", |v| {
        v["type"] == "frame" && v["source"] == "idle"
    })
    .await;
    let r = tokio::task::spawn_blocking(move || get(a, "/api/detect"))
        .await
        .unwrap();
    assert_eq!(r.status, 200, "{}", r.text());
    let zones = r.json()["zones"].as_array().unwrap().clone();
    let truth = nanompc::serve::idle_particles();
    assert_eq!(zones.len(), truth.len(), "{zones:?}");
    // The probe's tip rests at the stage origin.
    for z in &zones {
        let c = &z["center_um"];
        let d = c[0].as_f64().unwrap().hypot(c[1].as_f64().unwrap());
        assert!(d > 30.0, "a zone on the probe: {z}");
    }
    for p in &truth {
        let (d_um, r_c_um) = zones
            .iter()
            .map(|z| {
                let c = &z["center_um"];
                let d = (c[0].as_f64().unwrap() - p.center_um[0])
                    .hypot(c[1].as_f64().unwrap() - p.center_um[1]);
                (d, z["r_c_um"].as_f64().unwrap())
            })
            .min_by(|x, y| x.0.total_cmp(&y.0))
            .unwrap();
        println!(
            "particle at {:?} (radius {} µm): zone {d_um:.2} µm away, r_c {r_c_um:.2} µm",
            p.center_um, p.radius_um
        );
        assert!(d_um < 1.0, "particle {:?}: zone {d_um} µm off", p.center_um);
        assert!(
            r_c_um >= p.radius_um - 1.0 && r_c_um <= p.radius_um + 3.0,
            "particle {:?} of radius {}: r_c {r_c_um}",
            p.center_um,
            p.radius_um
        );
    }
}

/// Without a frame from the microscope (a platform whose folder stays empty) detection answers
/// 503 and says why.
#[test]
fn detection_without_a_frame_says_so() {
    let data = tempfile::tempdir().unwrap();
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("frames")).unwrap();
    let plat = dir.path().join("folder.toml");
    folder_platform(&plat, "frames");
    let s = start_on(data.path(), plat).unwrap();
    let r = get(s.addr(), "/api/detect");
    assert_eq!(r.status, 503, "{}", r.text());
    let e = r.json()["error"].as_str().unwrap().to_string();
    assert!(
        e.contains("no image") && e.contains("folder") && e.contains("not delivered a frame"),
        "{e}"
    );
}

/// `nanompc serve` as a process: its printed URL, stdout read line by line on a thread.
struct Served {
    child: std::process::Child,
    url: String,
    addr: SocketAddr,
    /// The lines it printed after the URL.
    rest: std::sync::mpsc::Receiver<String>,
}

impl Served {
    fn spawn(args: &[&str]) -> Served {
        use std::io::BufRead;
        let mut child = common::bin()
            .arg("serve")
            .args(args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stdout)
                .lines()
                .map_while(Result::ok)
            {
                let _ = tx.send(line);
            }
        });
        let line = rx.recv_timeout(WAIT).expect("nanompc serve prints its URL");
        let url = line
            .strip_prefix("nanompc workspace: ")
            .unwrap_or_else(|| panic!("first line: {line}"))
            .to_string();
        let port: u16 = url
            .trim_start_matches("http://")
            .split(['/', '?'])
            .next()
            .and_then(|hp| hp.rsplit_once(':'))
            .and_then(|(_, p)| p.parse().ok())
            .unwrap_or_else(|| panic!("no port in {url}"));
        assert_ne!(port, 0, "the bound port is printed, not 0: {url}");
        let addr = SocketAddr::from(([127, 0, 0, 1], port));
        Served {
            child,
            url,
            addr,
            rest: rx,
        }
    }

    /// Ctrl-C; returns the exit code and stderr.
    fn interrupt(mut self) -> (Option<i32>, String) {
        let st = std::process::Command::new("kill")
            .args(["-INT", &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(st.success());
        let mut err = String::new();
        self.child
            .stderr
            .take()
            .unwrap()
            .read_to_string(&mut err)
            .unwrap();
        let code = self.child.wait().unwrap().code();
        (code, err)
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The command itself: loopback by default; port 0 binds a free port and prints it; a
/// non-loopback address prints a token and refuses requests without it; a port in use is an
/// error naming it; Ctrl-C exits 130.
#[test]
fn nanompc_serve_prints_its_url_and_needs_a_token_off_loopback() {
    let help = common::bin().args(["serve", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&help.stdout).into_owned();
    assert!(help.contains("[default: 127.0.0.1:8080]"), "{help}");

    let data = tempfile::tempdir().unwrap();
    let d = data.path().to_str().unwrap();
    let local = Served::spawn(&["--listen", "127.0.0.1:0", "--data", d]);
    assert_eq!(
        local.url,
        format!("http://{}/", local.addr),
        "no token on loopback"
    );
    assert_eq!(get(local.addr, "/").status, 200);
    assert_eq!(
        get(local.addr, "/api/status").json()["token_required"],
        false
    );
    // The same port again: refused, naming the address.
    let port = local.addr.port().to_string();
    let busy = common::bin()
        .args(["serve", "--data", d, "--listen"])
        .arg(format!("127.0.0.1:{port}"))
        .output()
        .unwrap();
    assert!(!busy.status.success());
    let e = common::stderr(&busy);
    assert!(e.contains(&format!("--listen 127.0.0.1:{port}")), "{e}");
    let (code, err) = local.interrupt();
    assert_eq!(code, Some(130), "{err}");

    let open = Served::spawn(&["--listen", "0.0.0.0:0", "--data", d]);
    let token = open
        .url
        .split_once("?token=")
        .map(|(_, t)| t.to_string())
        .unwrap_or_else(|| panic!("no token in {}", open.url));
    assert_eq!(token.len(), 32, "{}", open.url);
    let hint = open.rest.recv_timeout(WAIT).expect("a second line");
    assert!(
        hint.contains("every interface") && hint.contains("0.0.0.0"),
        "{hint}"
    );
    assert_eq!(get(open.addr, "/").status, 401);
    assert_eq!(get(open.addr, "/api/status").status, 401);
    assert_eq!(get(open.addr, "/api/status?token=0123").status, 401);
    let ok = get(open.addr, &format!("/api/status?token={token}"));
    assert_eq!(ok.status, 200);
    assert_eq!(ok.json()["token_required"], true);
}

/// A served run whose server dies mid-run (SIGKILL: no stop, no tables written) is an
/// ordinary unfinished run: `nanompc run plan.rhai --resume RUN` completes it to the same
/// tables as the plan run from the command line without interruption.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_served_run_killed_mid_run_resumes_from_the_command_line() {
    let data = tempfile::tempdir().unwrap();
    let served = Served::spawn(&[
        "--listen",
        "127.0.0.1:0",
        "--data",
        data.path().to_str().unwrap(),
    ]);
    let (mut ws, _) = joined(served.addr).await;
    let id = start(&mut ws, plan("sem", "x10")).await;
    until(&mut ws, "a few steps", |v| {
        v["type"] == "step" && v["k"].as_u64() >= Some(5)
    })
    .await;
    drop(served); // SIGKILL
    let dir = data.path().join(&id);
    let (_, status) = nanompc::store::open_manifest(&dir).unwrap();
    assert_ne!(status, RunStatus::Completed, "killed before the end");
    assert!(
        !dir.join("trials.parquet").exists(),
        "no trial recorded yet"
    );
    let o = common::bin()
        .args(["run", "-q"])
        .arg(dir.join("plan.rhai"))
        .arg("--resume")
        .arg(&dir)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", common::stderr(&o));
    let (m, status) = nanompc::store::open_manifest(&dir).unwrap();
    assert_eq!(status, RunStatus::Completed);
    assert_eq!(m.resumes.len(), 1);
    assert_eq!(
        strings(&table(&dir, "trials"), "outcome"),
        vec!["completed"]
    );
    let out = tempfile::tempdir().unwrap();
    assert_plan_reruns_to_same_tables(&dir, out.path());
}
