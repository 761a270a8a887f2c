//! The workspace server's HTTP and WebSocket API without a browser: status codes, the token,
//! loopback/origin checks, path traversal out of the data folder, size limits, malformed
//! messages, control by one client, stop and loss of the controlling connection, and the
//! reproducibility of a served run from its plan script.

mod common;

use common::{assert_plan_reruns_to_same_tables, floats, strings, table};
use futures_util::{SinkExt, StreamExt};
use nanompc::serve::{Config, Server};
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

    let mut ws = connect(a, "").await.unwrap();
    until(&mut ws, "hello", is("hello")).await;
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
    let mut boss = connect(a, "").await.unwrap();
    assert_eq!(
        until(&mut boss, "hello", is("hello")).await["controller"],
        true
    );
    let mut viewer = connect(a, "").await.unwrap();
    assert_eq!(
        until(&mut viewer, "hello", is("hello")).await["controller"],
        false
    );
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
    let mut viewer = connect(a, "").await.unwrap();
    until(&mut viewer, "hello", is("hello")).await; // the viewer controls first ...
    let mut boss = connect(a, "").await.unwrap();
    until(&mut boss, "hello", is("hello")).await;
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
    let mut watcher = connect(a, "").await.unwrap();
    until(&mut watcher, "hello", is("hello")).await;
    send(
        &mut boss,
        json!({"type": "start", "plan": plan("ideal", "x1")}),
    )
    .await;
    let id = until(&mut boss, "started", is("started")).await["run_id"]
        .as_str()
        .unwrap()
        .to_string();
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
    let mut ws = connect(a, "").await.unwrap();
    until(&mut ws, "hello", is("hello")).await;
    send(
        &mut ws,
        json!({"type": "start", "plan": plan("ideal", "max")}),
    )
    .await;
    let id = until(&mut ws, "started", is("started")).await["run_id"]
        .as_str()
        .unwrap()
        .to_string();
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
    // Listed like any run.
    let runs = get(a, "/api/runs").json();
    let listed = runs["runs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["run_id"] == id.as_str())
        .cloned()
        .unwrap();
    assert_eq!(listed["status"], "completed");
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
    let mut cfg = Config::local(0, data.path());
    cfg.platform = Some(plat.clone());
    let s = Server::start(cfg).unwrap();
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
    let mut cfg = Config::local(0, data.path());
    cfg.platform = Some(bad);
    let e = Server::start(cfg).err().expect("refused").to_string();
    assert!(e.contains("warp"), "{e}");
}

/// A platform whose microscope is a recording (`source = "replay"`): between runs the live view
/// plays the recorded frames, localized, at the frame period and from the start again at the
/// end; the status names the source.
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
    let mut cfg = Config::local(0, data.path());
    cfg.platform = Some(plat);
    let s = Server::start(cfg).unwrap();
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
    // A platform whose microscope cannot open is refused at start, naming the problem.
    let bad = dir.path().join("bad.toml");
    std::fs::write(
        &bad,
        "[stage]\ndriver = \"sim\"\n[microscope]\nsource = \"folder\"\npath = \"nowhere\"\n\
         scale_um_per_px = 1.0\n",
    )
    .unwrap();
    let mut cfg = Config::local(0, data.path());
    cfg.platform = Some(bad);
    let e = Server::start(cfg).err().expect("refused").to_string();
    assert!(e.contains("does not exist"), "{e}");
    s.shutdown();
}
