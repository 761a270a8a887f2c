//! The workspace in a real browser: headless Chromium driven over WebDriver (chromedriver) with
//! fantoccini. An operator's sessions with mouse clicks only:
//!
//! - an obstacle trial: the run fields hold the server's defaults, four path points and one
//!   zone dragged on the live frame, Start on the simulated SEM at full speed, the plots
//!   populated during the bypass; then the run folder's tables are checked, the plan script is
//!   re-run from the command line, the review panel lists the run and shows its report's
//!   figures; then a second trial whose zone comes only from *Propose zones* + accept;
//! - editing and stopping: zoom and pan with a click still landing on its µm, a smooth path
//!   whose preview is the engine's curve, a point dragged and undone; Stop (outcome `aborted`,
//!   the STOPPED state with its reason, the rate bounds plotted), Esc, the warning of a path
//!   that does not begin at the tip (and beginning it there), closing the window mid-run;
//! - the emulated SmarAct platform: folder frames, a clicked trial in real time, Stop.
//!
//! Needs `/usr/bin/chromium` and `/usr/bin/chromedriver` (Debian `chromium`, `chromium-driver`):
//! without them each test writes `skipped: …` to the standard error (past the test harness's
//! capture, so a plain `cargo test` shows it) and passes, unless NANOMPC_REQUIRE_EXTERNAL=1.
//! Screenshots go to `<target>/tmp/serve_browser/`; with NANOMPC_UPDATE_SCREENSHOTS=1 the
//! obstacle trial runs at ×10 (tables do not depend on the pace) so that the tip is caught
//! beside the zone, and that shot is saved as `docs/figures/workspace.png` (README).

mod common;

use common::{assert_plan_reruns_to_same_tables, floats, strings, table};
use fantoccini::actions::{
    InputSource, MouseActions, PointerAction, WheelAction, WheelActions, MOUSE_BUTTON_LEFT,
};
use fantoccini::key::Key;
use fantoccini::{Client, ClientBuilder, Locator};
use nanompc::campaign::exact_clearance;
use nanompc::geometry::Obstacle;
use nanompc::serve::{Config, Server};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";
/// Longest wait for a page state (a hang guard, not a timing assertion).
const WAIT: Duration = Duration::from_secs(900);

/// The path the operator clicks (stage frame, µm) and the zone drawn across it.
const POINTS: [[f64; 2]; 4] = [[0.0, 0.0], [50.0, 0.0], [100.0, 0.0], [150.0, 0.0]];
const ZONE_CENTER: [f64; 2] = [75.0, 0.0];
const ZONE_RC: f64 = 12.0;
/// The page's default r_s − r_c.
const ZONE_MARGIN: f64 = 2.0;
/// A smooth path with uneven chords: there the centripetal curve of `path_points(.., true)`
/// and a uniform Catmull–Rom curve through the same points are 4.5 µm apart.
const SMOOTH_POINTS: [[f64; 2]; 4] = [[0.0, 0.0], [15.0, 25.0], [100.0, -25.0], [120.0, 0.0]];

/// The tests take turns: the emulated-instrument test runs in real time (a control step later
/// than the watchdog's deadline aborts it), so it must not share the two cores with a
/// simulation running as fast as it can.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

fn external_missing(why: &str) -> bool {
    common::skip_missing(why);
    true
}

/// chromedriver: `NANOMPC_CHROMEDRIVER` if set (the tests of the skip notice point it at a
/// missing file), else the Debian path.
fn chromedriver() -> PathBuf {
    std::env::var_os("NANOMPC_CHROMEDRIVER")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(CHROMEDRIVER))
}

fn tools_missing() -> bool {
    for tool in [PathBuf::from(CHROMIUM), chromedriver()] {
        if !tool.exists() {
            return external_missing(&format!(
                "{} is not installed (apt-get install chromium chromium-driver)",
                tool.display()
            ));
        }
    }
    false
}

/// chromedriver on a free port, killed on drop.
struct Driver {
    child: Child,
    port: u16,
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_driver() -> Driver {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let child = Command::new(chromedriver())
        .arg(format!("--port={port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("chromedriver starts");
    for _ in 0..200 {
        if std::net::TcpStream::connect(("127.0.0.1", port)).is_ok() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Driver { child, port }
}

async fn browser(driver: &Driver) -> Client {
    let mut caps = serde_json::Map::new();
    caps.insert(
        "goog:chromeOptions".into(),
        json!({
            "binary": CHROMIUM,
            "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                     "--window-size=1400,960", "--hide-scrollbars"],
        }),
    );
    ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
        .capabilities(caps)
        .connect(&format!("http://127.0.0.1:{}", driver.port))
        .await
        .expect("a WebDriver session")
}

async fn js(c: &Client, script: &str, args: Vec<Value>) -> Value {
    c.execute(script, args).await.expect("script runs")
}

async fn dataset(c: &Client, key: &str) -> Value {
    js(
        c,
        &format!("return document.body.dataset.{key} ?? null;"),
        vec![],
    )
    .await
}

/// Polls `script` (its return value) until `pred` holds.
async fn wait_js(c: &Client, script: &str, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let t = std::time::Instant::now();
    loop {
        let v = js(c, script, vec![]).await;
        if pred(&v) {
            return v;
        }
        assert!(t.elapsed() < WAIT, "page never reached: {what} (last {v})");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Polls the page until `pred` holds for `document.body.dataset[key]`.
async fn wait_for(c: &Client, key: &str, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let script = format!("return document.body.dataset.{key} ?? null;");
    wait_js(c, &script, what, pred).await
}

fn count(v: &Value) -> u64 {
    v.as_str().and_then(|s| s.parse().ok()).unwrap_or(0)
}

fn xy(v: &Value) -> [f64; 2] {
    [v[0].as_f64().unwrap(), v[1].as_f64().unwrap()]
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Moves the mouse to the CSS-pixel offset `off` from the live canvas's centre.
async fn move_to_offset(c: &Client, off: [f64; 2]) -> PointerAction {
    let canvas = c.find(Locator::Id("live")).await.unwrap();
    PointerAction::MoveToElement {
        element: canvas,
        duration: Some(Duration::from_millis(50)),
        x: off[0].round(),
        y: off[1].round(),
    }
}

/// Moves the mouse to stage point `p` on the live canvas (through the page's calibration).
async fn move_to(c: &Client, p: [f64; 2]) -> PointerAction {
    let off = js(
        c,
        "return window.workspace.umToCanvasOffset(arguments[0], arguments[1]);",
        vec![json!(p[0]), json!(p[1])],
    )
    .await;
    move_to_offset(c, xy(&off)).await
}

async fn press_release(c: &Client, to: PointerAction) {
    let mouse = MouseActions::new("mouse".into())
        .then(to)
        .then(PointerAction::Down {
            button: MOUSE_BUTTON_LEFT,
        })
        .then(PointerAction::Up {
            button: MOUSE_BUTTON_LEFT,
        });
    c.perform_actions(mouse).await.unwrap();
}

async fn click_at(c: &Client, p: [f64; 2]) {
    press_release(c, move_to(c, p).await).await;
}

async fn drag_moves(c: &Client, from: PointerAction, to: PointerAction) {
    let mouse = MouseActions::new("mouse".into())
        .then(from)
        .then(PointerAction::Down {
            button: MOUSE_BUTTON_LEFT,
        })
        .then(to)
        .then(PointerAction::Up {
            button: MOUSE_BUTTON_LEFT,
        });
    c.perform_actions(mouse).await.unwrap();
}

async fn drag(c: &Client, from: [f64; 2], to: [f64; 2]) {
    drag_moves(c, move_to(c, from).await, move_to(c, to).await).await;
}

/// Turns the mouse wheel `notches` times (zoom in) over stage point `p`.
async fn wheel_zoom_at(c: &Client, p: [f64; 2], notches: usize) {
    let at = js(
        c,
        "const c = document.getElementById('live'), r = c.getBoundingClientRect();
         const o = window.workspace.umToCanvasOffset(arguments[0], arguments[1]);
         return [r.left + c.clientLeft + c.clientWidth / 2 + o[0], r.top + c.clientTop + c.clientHeight / 2 + o[1]];",
        vec![json!(p[0]), json!(p[1])],
    )
    .await;
    let at = xy(&at);
    scroll(c, at, notches).await;
}

/// Wheel events (zoom in) at viewport point `at` (CSS pixels).
async fn scroll(c: &Client, at: [f64; 2], notches: usize) {
    let mut wheel = WheelActions::new("wheel".into());
    for _ in 0..notches {
        wheel = wheel.then(WheelAction::Scroll {
            duration: None,
            x: at[0].round() as i64,
            y: at[1].round() as i64,
            delta_x: 0,
            delta_y: -120,
        });
    }
    c.perform_actions(wheel).await.unwrap();
}

fn shots_dir() -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("serve_browser");
    std::fs::create_dir_all(&d).unwrap();
    d
}

async fn screenshot(c: &Client, name: &str) -> Vec<u8> {
    let png = c.screenshot().await.unwrap();
    std::fs::write(shots_dir().join(name), &png).unwrap();
    png
}

/// Opens the page and waits for live frames (the view is fitted to the first; a second one
/// arrives before any click).
async fn open_page(c: &Client, url: &str) {
    c.goto(url).await.unwrap();
    wait_for(c, "frames", "a live frame", |v| count(v) >= 1).await;
    wait_for(c, "frames", "a second live frame", |v| count(v) >= 2).await;
}

/// Clicks the path points and drags one zone (centre, then out to r_c).
async fn draw_plan(c: &Client, points: &[[f64; 2]], zone_center: [f64; 2], r_c: f64) {
    for &p in points {
        click_at(c, p).await;
    }
    assert_eq!(count(&dataset(c, "points").await), points.len() as u64);
    draw_mode(c, "zone").await;
    drag(c, zone_center, [zone_center[0], zone_center[1] + r_c]).await;
    assert_eq!(count(&dataset(c, "zones").await), 1);
}

/// Before the operator touches anything, the page's plan holds the server's defaults
/// (`/api/status`), not numbers of its own.
async fn assert_plan_holds_the_server_defaults(c: &Client) {
    let got = js(
        c,
        "return fetch('/api/status').then((r) => r.json())
           .then((j) => [j.defaults, window.workspace.plan()]);",
        vec![],
    )
    .await;
    let (defaults, plan) = (&got[0], &got[1]);
    let keys = defaults.as_object().expect("status has defaults");
    for key in [
        "desired_speed_um_s",
        "horizon_steps",
        "th_min_s",
        "th_max_s",
        "avoidance_side",
        "bypass_axis_off",
        "sensor",
        "scan_mode",
        "speed",
    ] {
        assert!(keys.contains_key(key), "defaults lack {key}: {defaults}");
    }
    for (key, v) in keys {
        let p = &plan[key.as_str()];
        let same = match (v.as_f64(), p.as_f64()) {
            (Some(a), Some(b)) => a == b,
            _ => v == p,
        };
        assert!(same, "plan {key} = {p}, server default {v}");
    }
}

/// Selects the drawing mode (`path`, `zone` or `pan`).
async fn draw_mode(c: &Client, mode: &str) {
    c.find(Locator::Css(&format!("input[name=mode][value={mode}]")))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
}

/// Clicks the element with id `id`.
async fn click_id(c: &Client, id: &str) {
    c.find(Locator::Id(id))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
}

async fn select(c: &Client, id: &str, value: &str) {
    js(
        c,
        "const s = document.getElementById(arguments[0]); s.value = arguments[1]; s.dispatchEvent(new Event('change'));",
        vec![json!(id), json!(value)],
    )
    .await;
}

async fn run_id(c: &Client) -> String {
    dataset(c, "runId").await.as_str().unwrap().to_string()
}

/// Presses Start and waits for a new run (another id than `previous`) to report `steps`
/// control steps.
async fn start_run(c: &Client, previous: Option<&str>, steps: u64) -> String {
    click_id(c, "start").await;
    let prev = previous.map(str::to_string);
    wait_for(c, "runId", "a new run", |v| {
        v.as_str().is_some() && v.as_str() != prev.as_deref()
    })
    .await;
    wait_for(c, "steps", "control steps", |v| count(v) >= steps).await;
    run_id(c).await
}

/// Waits for the page to show the end of run `id` (its outcome and reason filled in).
async fn wait_end(c: &Client, id: &str) {
    wait_for(c, "ended", "the end of the run", |v| v.as_str() == Some(id)).await;
}

/// Distance from `q` to the polyline through `pl`.
fn to_polyline(q: [f64; 2], pl: &[[f64; 2]]) -> f64 {
    pl.windows(2)
        .map(|w| {
            let (a, b) = (w[0], w[1]);
            let d = [b[0] - a[0], b[1] - a[1]];
            let l2 = d[0] * d[0] + d[1] * d[1];
            let t = if l2 > 0.0 {
                (((q[0] - a[0]) * d[0] + (q[1] - a[1]) * d[1]) / l2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            dist(q, [a[0] + t * d[0], a[1] + t * d[1]])
        })
        .fold(f64::INFINITY, f64::min)
}

fn min_finite(v: &[f64]) -> f64 {
    v.iter()
        .cloned()
        .filter(|v| v.is_finite())
        .fold(f64::INFINITY, f64::min)
}

/// A server on a fresh data folder, chromedriver and a browser on the page.
async fn session() -> (tempfile::TempDir, Server, Driver, Client) {
    let data = tempfile::tempdir().unwrap();
    let server = Server::start(Config::local(0, data.path())).unwrap();
    let driver = start_driver();
    let c = browser(&driver).await;
    open_page(&c, &server.url()).await;
    assert_plan_holds_the_server_defaults(&c).await;
    (data, server, driver, c)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_obstacle_trial_from_mouse_clicks_completes_and_reruns_from_its_plan() {
    if tools_missing() {
        return;
    }
    let _turn = ONE_AT_A_TIME.lock().await;
    let (data, server, _driver, c) = session().await;
    draw_plan(&c, &POINTS, ZONE_CENTER, ZONE_RC).await;
    screenshot(&c, "drawn.png").await;
    let update = std::env::var("NANOMPC_UPDATE_SCREENSHOTS").as_deref() == Ok("1");
    // Full speed; ×10 for the README's picture (the pace never changes a table).
    select(&c, "speed", if update { "x10" } else { "max" }).await;
    select(&c, "sensor", "sem").await;
    click_id(&c, "start").await;
    wait_for(&c, "runState", "the run starts", |v| v != "idle").await;
    let _ = std::fs::remove_file(shots_dir().join("running.png"));
    if update {
        // The README's picture: the run's frames zoomed round the zone.
        wait_js(
            &c,
            "return window.workspace.lastStep();",
            "a control step",
            |v| v.is_object(),
        )
        .await;
        wheel_zoom_at(&c, ZONE_CENTER, 4).await;
    }
    // The tip beside the zone (mid-bypass): the shot of the trial under way.
    let mut mid_shot = false;
    let t = std::time::Instant::now();
    while dataset(&c, "runState").await != "finished" {
        if !mid_shot {
            let k = js(
                &c,
                "const s = window.workspace.lastStep();
                 return s && [s.x_true_um, s.y_true_um, document.body.dataset.frames];",
                vec![],
            )
            .await;
            if k.is_array() && (k[0].as_f64().unwrap_or(0.0) - ZONE_CENTER[0]).abs() < 6.0 {
                screenshot(&c, "running.png").await;
                mid_shot = true;
                println!("mid-run shot: tip at ({}, {}) µm", k[0], k[1]);
            }
        }
        assert!(t.elapsed() < WAIT, "the run never finished");
        tokio::time::sleep(Duration::from_millis(30)).await;
    }
    let id = run_id(&c).await;
    wait_end(&c, &id).await;
    assert_eq!(dataset(&c, "outcome").await, "completed");
    screenshot(&c, "finished.png").await;
    if update {
        assert!(mid_shot, "the tip was never caught beside the zone");
        let png = std::fs::read(shots_dir().join("running.png")).unwrap();
        let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/figures/workspace.png");
        std::fs::write(out, &png).unwrap();
    }
    // The plots were drawn from the run's steps: ρ to the zone, a and f against (15).
    let plots = js(&c, "return window.workspace.plots();", vec![]).await;
    let rho: Vec<f64> = plots["rhoplot"]["series"][0]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    assert!(rho.len() > 20, "ρ plotted at {} steps", rho.len());

    let dir = data.path().join(&id);
    // The plan holds the clicked points and the dragged zone (mouse pixels: within 1.5 µm).
    let plan: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("plan.json")).unwrap()).unwrap();
    let pts = plan["points_um"].as_array().unwrap();
    assert_eq!(pts.len(), 4);
    for (p, q) in pts.iter().zip(POINTS) {
        assert!(dist(xy(p), q) < 1.5, "{p} vs {q:?}");
    }
    let zone = &plan["zones"][0];
    let r_c = zone["r_c_um"].as_f64().unwrap();
    let r_s = zone["r_s_um"].as_f64().unwrap();
    assert!((r_c - ZONE_RC).abs() < 1.5, "r_c {r_c}");
    assert!((r_s - r_c - ZONE_MARGIN).abs() < 1e-6, "r_s {r_s}");
    // The tables: path through the clicked points, the zone, completed, true ρ ≥ r_s.
    let paths = table(&dir, "paths");
    let (xs, ys) = (floats(&paths, "x_um"), floats(&paths, "y_um"));
    let (first, last) = (xy(&pts[0]), xy(&pts[3]));
    assert!(dist([xs[0], ys[0]], first) < 1e-9);
    assert!(dist([xs[xs.len() - 1], ys[ys.len() - 1]], last) < 1e-6);
    let obstacles = table(&dir, "obstacles");
    assert_eq!(floats(&obstacles, "r_c_um"), vec![r_c]);
    assert_eq!(floats(&obstacles, "r_s_um"), vec![r_s]);
    assert_eq!(
        floats(&obstacles, "cx_um")[0],
        zone["center_um"][0].as_f64().unwrap()
    );
    assert_eq!(
        strings(&table(&dir, "trials"), "outcome"),
        vec!["completed"]
    );
    for t in ["steps", "trace"] {
        let min = min_finite(&floats(&table(&dir, t), "rho_true_um"));
        assert!(min >= r_s, "{t}: true ρ {min} < r_s {r_s}");
    }
    assert!(
        table(&dir, "trial_localization").height() > 10,
        "SEM frames localized"
    );
    let out = tempfile::tempdir().unwrap();
    assert_plan_reruns_to_same_tables(&dir, out.path());

    // The review panel lists the run with its status; its report shows figures.
    let row = format!("#runs tr[data-run='{id}']");
    let status = wait_js(
        &c,
        &format!("const r = document.querySelector(\"{row}\"); return r ? r.cells[1].textContent : null;"),
        "the run in the review list",
        |v| v.is_string(),
    )
    .await;
    assert_eq!(status, "completed");
    c.find(Locator::Css(&row))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    wait_js(
        &c,
        "return document.getElementById('detail').dataset.run ?? null;",
        "the run's detail",
        |v| v.as_str() == Some(id.as_str()),
    )
    .await;
    click_id(&c, "report").await;
    let figures = wait_js(
        &c,
        "const d = document.getElementById('detail');
         if (d.dataset.report === undefined) return null;
         const imgs = [...document.querySelectorAll('#figures img')];
         return imgs.every((i) => i.complete) ? imgs.map((i) => [i.alt, i.naturalWidth]) : null;",
        "the report's figures",
        |v| v.is_array(),
    )
    .await;
    let figures = figures.as_array().unwrap();
    assert!(!figures.is_empty(), "the report shows no figure");
    for f in figures {
        let name = f[0].as_str().unwrap();
        assert!(f[1].as_u64().unwrap() > 100, "{name} did not load: {f}");
        assert!(dir.join(name).is_file(), "{name} is not in the run folder");
    }
    screenshot(&c, "review.png").await;

    // A second trial whose zone comes only from obstacle detection: Propose zones, accept the
    // one on the path.
    click_id(&c, "clear").await;
    draw_mode(&c, "path").await;
    for p in POINTS {
        click_at(&c, p).await;
    }
    click_id(&c, "detect").await;
    let proposals = wait_js(
        &c,
        "return document.querySelectorAll('#proposals button.accept').length
           ? window.workspace.proposals() : null;",
        "proposed zones",
        |v| v.is_array(),
    )
    .await;
    let proposals = proposals.as_array().unwrap();
    let (i, on_path) = proposals
        .iter()
        .enumerate()
        .min_by(|a, b| {
            let d = |p: &Value| dist(xy(&p["center_um"]), ZONE_CENTER);
            d(a.1).total_cmp(&d(b.1))
        })
        .unwrap();
    assert!(
        dist(xy(&on_path["center_um"]), ZONE_CENTER) < 3.0,
        "no proposal on the path's object: {proposals:?}"
    );
    c.find_all(Locator::Css("#proposals button.accept"))
        .await
        .unwrap()[i]
        .click()
        .await
        .unwrap();
    assert_eq!(count(&dataset(&c, "zones").await), 1);
    screenshot(&c, "proposed.png").await;
    let second = start_run(&c, Some(&id), 1).await;
    wait_end(&c, &second).await;
    let dir = data.path().join(&second);
    let trials = table(&dir, "trials");
    assert_eq!(
        strings(&trials, "outcome"),
        vec!["completed"],
        "{:?}",
        strings(&trials, "reason")
    );
    let obstacles = table(&dir, "obstacles");
    let (cx, cy) = (
        floats(&obstacles, "cx_um")[0],
        floats(&obstacles, "cy_um")[0],
    );
    let r_c = floats(&obstacles, "r_c_um")[0];
    let r_s = floats(&obstacles, "r_s_um")[0];
    assert!(dist([cx, cy], xy(&on_path["center_um"])) < 1e-3);
    assert!((r_c - on_path["r_c_um"].as_f64().unwrap()).abs() < 1e-3);
    assert!((r_s - r_c - ZONE_MARGIN).abs() < 1e-6);
    for t in ["steps", "trace"] {
        let min = min_finite(&floats(&table(&dir, t), "rho_true_um"));
        assert!(min >= r_s, "{t}: true ρ {min} < r_s {r_s} (proposed zone)");
    }
    println!("proposed zone: c ({cx:.2}, {cy:.2}) r_c {r_c:.2} r_s {r_s:.2} µm");
    c.close().await.unwrap();
    server.shutdown();
}

/// The transform of the view as the page defines it, rebuilt here from the frame's
/// calibration: fitted to the canvas, then zoomed about the cursor, then panned.
struct View {
    zoom: f64,
    pan: [f64; 2],
    /// CSS pixels per canvas pixel.
    css: [f64; 2],
    canvas_px: [f64; 2],
    origin_um: [f64; 2],
    scale_um_per_px: f64,
}

impl View {
    fn um_to_screen(&self, p: [f64; 2]) -> [f64; 2] {
        let img = [0, 1].map(|k| (p[k] - self.origin_um[k]) / self.scale_um_per_px + 0.5);
        [0, 1].map(|k| img[k] * self.zoom + self.pan[k])
    }
    /// CSS offset of a canvas point from the canvas centre.
    fn offset(&self, s: [f64; 2]) -> [f64; 2] {
        [0, 1].map(|k| s[k] * self.css[k] - self.canvas_px[k] * self.css[k] / 2.0)
    }
}

async fn fitted_view(c: &Client) -> View {
    let v = js(
        c,
        "const c = document.getElementById('live');
         return [window.workspace.calibration(), c.width, c.height, c.clientWidth, c.clientHeight];",
        vec![],
    )
    .await;
    let cal = &v[0];
    let canvas_px = [v[1].as_f64().unwrap(), v[2].as_f64().unwrap()];
    let size = [
        cal["width_px"].as_f64().unwrap(),
        cal["height_px"].as_f64().unwrap(),
    ];
    let zoom = (canvas_px[0] / size[0]).min(canvas_px[1] / size[1]);
    View {
        zoom,
        pan: [0, 1].map(|k| (canvas_px[k] - size[k] * zoom) / 2.0),
        css: [
            v[3].as_f64().unwrap() / canvas_px[0],
            v[4].as_f64().unwrap() / canvas_px[1],
        ],
        canvas_px,
        origin_um: xy(&cal["origin_um"]),
        scale_um_per_px: cal["scale_um_per_px"].as_f64().unwrap(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn editing_then_stop_esc_and_closing_the_window_each_abort_a_run() {
    if tools_missing() {
        return;
    }
    let _turn = ONE_AT_A_TIME.lock().await;
    let (data, server, _driver, c) = session().await;

    // Zoom in with the wheel about a point right of the origin, pan with a drag in Pan mode;
    // then a click lands on the µm the calibration gives for that screen point.
    let mut view = fitted_view(&c).await;
    let wheel_at = view.um_to_screen([60.0, 0.0]);
    let rect = js(
        &c,
        "const c = document.getElementById('live'), r = c.getBoundingClientRect();
         return [r.left + c.clientLeft, r.top + c.clientTop];",
        vec![],
    )
    .await;
    let left_top = xy(&rect);
    let wheel_css = [0, 1].map(|k| (left_top[k] + wheel_at[k] * view.css[k]).round());
    scroll(&c, wheel_css, 3).await;
    // The wheel's canvas point as the browser delivered it.
    let wheel_seen = xy(&js(&c, "return window.workspace.wheel();", vec![]).await);
    assert!(
        dist(wheel_seen, wheel_css) <= 1.0,
        "wheel at {wheel_seen:?}"
    );
    let seen = [0, 1].map(|k| (wheel_seen[k] - left_top[k]) / view.css[k]);
    let page = js(&c, "return window.workspace.view();", vec![]).await;
    let zoom = page["zoom"].as_f64().unwrap();
    assert!(zoom > view.zoom * 1.3, "zoomed in: {} → {zoom}", view.zoom);
    view.pan = [0, 1].map(|k| seen[k] - (seen[k] - view.pan[k]) / view.zoom * zoom);
    view.zoom = zoom;
    draw_mode(&c, "pan").await;
    let (from, by) = ([-150.0, 150.0], [-60.0, 40.0]);
    drag_moves(
        &c,
        move_to_offset(&c, from).await,
        move_to_offset(&c, [from[0] + by[0], from[1] + by[1]]).await,
    )
    .await;
    // The drag as the browser delivered it.
    let pointer = js(&c, "return window.workspace.pointer();", vec![]).await;
    let (down, up) = (xy(&pointer["down"]), xy(&pointer["up"]));
    for k in 0..2 {
        assert!((up[k] - down[k] - by[k]).abs() <= 1.0, "{pointer}");
        view.pan[k] += (up[k] - down[k]) / view.css[k];
    }
    draw_mode(&c, "path").await;
    let aim = view
        .offset(view.um_to_screen(SMOOTH_POINTS[0]))
        .map(f64::round);
    press_release(&c, move_to_offset(&c, aim).await).await;
    // The press as the browser delivered it (viewport CSS pixels) → canvas pixel → image
    // point → µm: pixel i of the frame covers [i, i + 1) of the image and `origin_um` is the
    // centre of pixel (0, 0).
    let got = xy(&js(&c, "return window.workspace.drawing().points[0];", vec![]).await);
    let pressed = xy(&js(&c, "return window.workspace.pointer().down;", vec![]).await);
    let want = [0, 1].map(|k| {
        let canvas_px = (pressed[k] - left_top[k]) / view.css[k];
        let img = (canvas_px - view.pan[k]) / view.zoom;
        view.origin_um[k] + (img - 0.5) * view.scale_um_per_px
    });
    println!("zoom {zoom:.3}: clicked µm {got:?}, calibration {want:?}");
    // A tenth of an image pixel (the page keeps 1 nm; the zoom keeps whole pixels of pan).
    assert!(
        dist(got, want) < 0.1 * view.scale_um_per_px,
        "click at {got:?}, calibration {want:?}"
    );
    assert!(dist(got, SMOOTH_POINTS[0]) < 1.0, "{got:?}");

    // A smooth path: its preview is the engine's curve.
    click_id(&c, "smooth").await;
    for &p in &SMOOTH_POINTS[1..] {
        click_at(&c, p).await;
    }
    // Drag P3 away, then undo: the plan changes, then returns.
    let before = js(&c, "return window.workspace.plan().points_um;", vec![]).await;
    drag(&c, SMOOTH_POINTS[2], [90.0, 10.0]).await;
    let dragged = js(&c, "return window.workspace.plan().points_um;", vec![]).await;
    assert!(dist(xy(&dragged[2]), [90.0, 10.0]) < 1.0, "{dragged}");
    assert_eq!(dragged.as_array().unwrap().len(), 4, "a drag adds no point");
    click_id(&c, "undo").await;
    let undone = js(&c, "return window.workspace.plan().points_um;", vec![]).await;
    assert_eq!(undone, before, "undo restores the plan");
    let preview: Vec<[f64; 2]> = js(&c, "return window.workspace.preview();", vec![])
        .await
        .as_array()
        .unwrap()
        .iter()
        .map(xy)
        .collect();
    screenshot(&c, "smooth_drawn.png").await;

    // Start (×10) and press Stop: aborted, the axes stopped, the STOPPED state and its reason.
    select(&c, "speed", "x10").await;
    let id = start_run(&c, None, 3).await;
    screenshot(&c, "before_stop.png").await;
    click_id(&c, "stop").await;
    wait_end(&c, &id).await;
    screenshot(&c, "stopped.png").await;
    assert_eq!(dataset(&c, "outcome").await, "aborted");
    let dir = data.path().join(&id);
    let trials = table(&dir, "trials");
    assert_eq!(strings(&trials, "outcome"), vec!["aborted"]);
    let latency = floats(&trials, "stop_latency_s")[0];
    assert!(
        latency.is_finite() && latency >= 0.0,
        "stop sent to the axes: {latency}"
    );
    let reason = strings(&trials, "reason")[0].clone();
    assert!(!reason.is_empty());
    let info = js(
        &c,
        "return document.getElementById('stepinfo').textContent;",
        vec![],
    )
    .await;
    let info = info.as_str().unwrap();
    assert!(
        info.contains("STOPPED") && info.contains("ABORTED") && info.contains(&reason),
        "{info}"
    );
    assert!(!info.contains(" V f "), "drive values still shown: {info}");
    let steps = table(&dir, "steps");
    let s = floats(&steps, "s_um");
    assert!(s[s.len() - 1] < 100.0, "stopped before the end of the path");
    // The preview is the engine's path: every sample within 0.5 µm of the `paths` table and
    // back.
    let paths = table(&dir, "paths");
    let engine: Vec<[f64; 2]> = floats(&paths, "x_um")
        .into_iter()
        .zip(floats(&paths, "y_um"))
        .map(|(x, y)| [x, y])
        .collect();
    let off = preview
        .iter()
        .map(|&q| to_polyline(q, &engine))
        .chain(engine.iter().map(|&q| to_polyline(q, &preview)))
        .fold(0.0, f64::max);
    println!("smooth preview vs paths table: {off:.4} µm at most");
    assert!(off <= 0.5, "preview {off} µm from the engine's path");
    // The rate bounds of (15) are plotted: Δa, Δf per step as fractions of the bounds the
    // server sent, against ±1.
    let plot = &js(&c, "return window.workspace.plots();", vec![]).await["rateplot"];
    let limits = nanompc::mpc::InputLimits::PAPER;
    let label = plot["label"].as_str().unwrap();
    assert!(
        label.contains(&format!("Δa/{} V", limits.max_amplitude_step_v))
            && label.contains(&format!("Δf/{} Hz", limits.max_frequency_step_hz)),
        "{label}"
    );
    let hlines: Vec<f64> = plot["hlines"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    assert_eq!(hlines, vec![1.0, -1.0]);
    let rates: Vec<f64> = plot["series"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|s| s.as_array().unwrap().iter().filter_map(Value::as_f64))
        .collect();
    assert!(!rates.is_empty(), "no rate plotted");
    let amp = floats(&steps, "amplitude_x_v");
    let stopped = common::bools(&steps, "stopped_x");
    let table_rates: Vec<f64> = (1..amp.len())
        .filter(|&i| !stopped[i] && !stopped[i - 1])
        .map(|i| (amp[i] - amp[i - 1]) / limits.max_amplitude_step_v)
        .collect();
    let plotted_x: Vec<f64> = plot["series"][0]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    // The page saw the run's steps (a broadcast); the plotted Δa_x are the table's.
    for r in &plotted_x {
        assert!(
            table_rates.iter().any(|t| (t - r).abs() < 1e-9),
            "plotted Δa_x {r} not in the steps table {table_rates:?}"
        );
    }
    assert!(rates.iter().all(|r| r.abs() <= 1.0 + 1e-6), "{rates:?}");

    // Start again and press Esc: aborted, the axes stopped.
    let esc = start_run(&c, Some(&id), 3).await;
    c.find(Locator::Id("live"))
        .await
        .unwrap()
        .send_keys(&char::from(Key::Escape).to_string())
        .await
        .unwrap();
    wait_end(&c, &esc).await;
    assert_eq!(dataset(&c, "outcome").await, "aborted");
    let trials = table(&data.path().join(&esc), "trials");
    assert_eq!(strings(&trials, "outcome"), vec!["aborted"]);
    assert!(floats(&trials, "stop_latency_s")[0] >= 0.0);

    // A path that begins 30 µm from the tip: Start warns and starts nothing; "Begin the path
    // at the tip" puts the tip's position first and starts.
    wait_js(
        &c,
        "return window.workspace.idleTip();",
        "an idle frame with the tip",
        |v| v.is_object(),
    )
    .await;
    click_id(&c, "clear").await;
    click_id(&c, "smooth").await;
    for p in [[30.0, 0.0], [80.0, 0.0], [130.0, 0.0]] {
        click_at(&c, p).await;
    }
    click_id(&c, "start").await;
    let warned = wait_for(&c, "startWarning", "the start warning", |v| {
        v.as_str().is_some_and(|s| !s.is_empty())
    })
    .await;
    let gap: f64 = warned.as_str().unwrap().parse().unwrap();
    assert!((gap - 30.0).abs() < 3.0, "warned of {gap} µm");
    assert!(c
        .find(Locator::Id("startwarn"))
        .await
        .unwrap()
        .is_displayed()
        .await
        .unwrap());
    screenshot(&c, "start_warning.png").await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(run_id(&c).await, esc, "a run started despite the warning");
    let tip = xy(&js(
        &c,
        "const t = window.workspace.idleTip(); return [t.x_um, t.y_um];",
        vec![],
    )
    .await);
    click_id(&c, "fromtip").await;
    let third = start_run(&c, Some(&esc), 3).await;
    let plan: Value = serde_json::from_str(
        &std::fs::read_to_string(data.path().join(&third).join("plan.json")).unwrap(),
    )
    .unwrap();
    let pts = plan["points_um"].as_array().unwrap();
    assert_eq!(pts.len(), 4);
    // The tip of the idle frame shown at the click: a newer frame may have arrived since the
    // test read it (localization noise ≈ 0.1 µm between frames of the still probe).
    assert!(dist(xy(&pts[0]), tip) < 0.5, "{} vs tip {tip:?}", pts[0]);
    assert!(dist(xy(&pts[1]), [30.0, 0.0]) < 1.5);

    // Closing the window mid-run: the server loses its controller and stops the run safely.
    let other = c.new_window(true).await.unwrap().handle;
    c.close_window().await.unwrap();
    c.switch_to_window(other).await.unwrap();
    let dir = data.path().join(&third);
    let t = std::time::Instant::now();
    while !dir.join("trials.parquet").is_file() {
        assert!(
            t.elapsed() < WAIT,
            "the run never ended after its page closed"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let trials = table(&dir, "trials");
    assert_eq!(strings(&trials, "outcome"), vec!["aborted"]);
    assert!(floats(&trials, "stop_latency_s")[0] >= 0.0);
    c.close().await.unwrap();
    server.shutdown();
}

/// Without chromedriver a test is skipped with a notice the harness does not swallow; the
/// notice is checked from a child test process (`NANOMPC_CHROMEDRIVER` pointing at nothing).
#[test]
fn without_chromedriver_the_skip_notice_reaches_the_terminal() {
    if std::env::var_os("NANOMPC_CHROMEDRIVER").is_some() {
        return;
    }
    let out = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "an_obstacle_trial_from_mouse_clicks_completes_and_reruns_from_its_plan",
        ])
        .env("NANOMPC_CHROMEDRIVER", "/nonexistent/chromedriver")
        .env_remove("NANOMPC_REQUIRE_EXTERNAL")
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("skipped: ") && stderr.contains(" is not installed"),
        "stderr: {stderr}"
    );
}

/// The path and zone clicked on the emulated instrument (short: it runs in real time).
const HW_POINTS: [[f64; 2]; 4] = [[0.0, 0.0], [20.0, 0.0], [40.0, 0.0], [60.0, 0.0]];
const HW_ZONE_CENTER: [f64; 2] = [30.0, 0.0];
const HW_ZONE_RC: f64 = 6.0;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn on_the_emulated_smaract_platform_folder_frames_show_and_a_clicked_trial_avoids_the_zone() {
    use common::emulated;
    if tools_missing() {
        return;
    }
    let _turn = ONE_AT_A_TIME.lock().await;
    // The instrument: the MCS emulator on loopback, its SEM writing frames into a folder, and
    // the workspace serving the platform file that names both.
    let d = tempfile::tempdir().unwrap();
    let frames = d.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    // Its ground truth goes to a log (every 10 ms and at every command) the run never sees.
    let truth_path = d.path().join("truth.csv");
    let emu = emulated::emulator_with_truth(&frames, 21, Some(&truth_path));
    emulated::wait_for_frames(&emu, 1);
    let plat = emulated::platform_file(d.path(), &emu, &frames);
    let data = d.path().join("data");
    let mut cfg = Config::local(0, &data);
    cfg.platform = Some(plat);
    let server = Server::start(cfg).unwrap();
    let driver = start_driver();
    let c = browser(&driver).await;

    // The live view shows the folder's frames (no simulated SEM), localized.
    open_page(&c, &server.url()).await;
    draw_plan(&c, &HW_POINTS, HW_ZONE_CENTER, HW_ZONE_RC).await;
    assert_eq!(dataset(&c, "microscope").await, "folder");
    let info = js(
        &c,
        "return document.getElementById('frameinfo').textContent;",
        vec![],
    )
    .await;
    assert!(
        info.as_str().unwrap().starts_with("idle (folder) frame"),
        "{info}"
    );
    let tip = js(&c, "return window.workspace.tip();", vec![]).await;
    assert!(
        tip["x_um"].as_f64().unwrap().abs() < 3.0 && tip["y_um"].as_f64().unwrap().abs() < 3.0,
        "the probe is found at the stage origin: {tip}"
    );
    for id in ["sensor", "scan", "speed"] {
        let off = js(
            &c,
            "return document.getElementById(arguments[0]).disabled;",
            vec![json!(id)],
        )
        .await;
        assert_eq!(off, json!(true), "{id} is the platform's, not the page's");
    }
    js(&c, "document.getElementById('vd').value = '4';", vec![]).await;
    screenshot(&c, "emulated_drawn.png").await;

    // Start: the trial runs on the wall clock through the driver and the folder source.
    let stops_before = emulated::stops(&emu);
    click_id(&c, "start").await;
    wait_for(&c, "runState", "the run starts", |v| v != "idle").await;
    wait_for(&c, "steps", "three control steps", |v| count(v) >= 3).await;
    screenshot(&c, "emulated_running.png").await;
    wait_for(&c, "runState", "the run ends", |v| v == "finished").await;
    let truth = common::truth_log(&truth_path);
    screenshot(&c, "emulated_finished.png").await;
    let id = dataset(&c, "runId").await.as_str().unwrap().to_string();
    let dir = data.join(&id);
    let trials = table(&dir, "trials");
    assert_eq!(
        dataset(&c, "outcome").await,
        "completed",
        "{:?}",
        strings(&trials, "reason")
    );
    let plan: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("plan.json")).unwrap()).unwrap();
    let zone = &plan["zones"][0];
    let center = [
        zone["center_um"][0].as_f64().unwrap(),
        zone["center_um"][1].as_f64().unwrap(),
    ];
    let r_s = zone["r_s_um"].as_f64().unwrap();
    let disc = Obstacle::new(center, zone["r_c_um"].as_f64().unwrap(), r_s).unwrap();
    // The emulator's ground truth stayed outside the safety disc (exact between samples).
    assert!(truth.len() > 100, "{} truth samples", truth.len());
    let rho = exact_clearance(&truth, &[disc]).min_rho_um;
    let late = floats(&table(&dir, "steps"), "late_s");
    println!(
        "emulated platform: true min ρ {rho:.2} µm, r_s {r_s:.2} µm, latest step {:.3} s late",
        late.iter().cloned().fold(0.0, f64::max)
    );
    assert!(rho >= r_s, "true ρ {rho} < r_s {r_s}");
    let end = truth[truth.len() - 1].1;
    assert!(
        (end[0] - 60.0).hypot(end[1]) < 6.0,
        "the tip ended at {end:?}, not at the last clicked point"
    );
    // The run's tables: no truth on hardware, frames localized, the axes stopped at the end.
    assert_eq!(strings(&trials, "outcome"), vec!["completed"]);
    let steps = table(&dir, "steps");
    assert!(floats(&steps, "x_true_um").iter().all(|v| v.is_nan()));
    assert!(table(&dir, "trial_localization").height() >= 3);
    assert!(emulated::stops(&emu) > stops_before);

    // A new plan from where the tip stands (the end of the first path) back to the origin,
    // so that the run is under way when Stop is pressed (the first path again would end at
    // once: its end point is reached, its start never).
    click_id(&c, "clear").await;
    draw_mode(&c, "path").await;
    for p in [[60.0, 0.0], [30.0, 0.0], [0.0, 0.0]] {
        click_at(&c, p).await;
    }
    assert_eq!(count(&dataset(&c, "points").await), 3);
    // Start again and press Stop: aborted, and the emulated stage stands still.
    click_id(&c, "start").await;
    wait_for(&c, "runId", "a second run", |v| {
        v.as_str() != Some(id.as_str())
    })
    .await;
    wait_for(&c, "runState", "the second run runs", |v| v == "running").await;
    wait_for(&c, "steps", "two control steps", |v| count(v) >= 2).await;
    let stops_before = emulated::stops(&emu);
    click_id(&c, "stop").await;
    wait_for(&c, "runState", "the run ends", |v| v == "finished").await;
    let second = data.join(dataset(&c, "runId").await.as_str().unwrap());
    assert_eq!(
        dataset(&c, "outcome").await,
        "aborted",
        "{:?}",
        strings(&table(&second, "trials"), "reason")
    );
    assert!(
        emulated::stops(&emu) > stops_before,
        "stops sent to the controller"
    );
    // Every burst ends within the MCS driver's burst limit; after that the tip stands still.
    std::thread::sleep(Duration::from_secs(2));
    let p0 = emu.true_position_um();
    std::thread::sleep(Duration::from_secs(1));
    let p1 = emu.true_position_um();
    assert!(
        (p1[0] - p0[0]).hypot(p1[1] - p0[1]) < 0.05,
        "the stage still moves after Stop: {p0:?} → {p1:?}"
    );
    c.close().await.unwrap();
    server.shutdown();
}
