//! The workspace in a real browser: headless Chromium driven over WebDriver (chromedriver) with
//! fantoccini. An operator's session with mouse clicks only — wait for a live frame, click four
//! path points, drag one zone, start on the simulated SEM at full speed, wait for the end — then
//! the run folder's tables are checked and the plan script is re-run from the command line; a
//! second session presses Stop mid-run.
//!
//! Needs `/usr/bin/chromium` and `/usr/bin/chromedriver` (Debian `chromium`, `chromium-driver`):
//! without them the tests print `skipped: …` and pass, unless NANOMPC_REQUIRE_EXTERNAL=1.
//! Screenshots go to `<target>/tmp/serve_browser/`; with NANOMPC_UPDATE_SCREENSHOTS=1 the
//! completed obstacle trial is also saved as `docs/figures/workspace.png` (README).

mod common;

use common::{assert_plan_reruns_to_same_tables, floats, strings, table};
use fantoccini::actions::{InputSource, MouseActions, PointerAction, MOUSE_BUTTON_LEFT};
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

/// The tests take turns: the emulated-instrument test runs in real time (a control step later
/// than the watchdog's deadline aborts it), so it must not share the two cores with a
/// simulation running as fast as it can.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

fn external_missing(why: &str) -> bool {
    common::skip_missing(why);
    true
}

fn tools_missing() -> bool {
    for tool in [CHROMIUM, CHROMEDRIVER] {
        if !Path::new(tool).exists() {
            return external_missing(&format!(
                "{tool} is not installed (apt-get install chromium chromium-driver)"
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
    let child = Command::new(CHROMEDRIVER)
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

/// Polls the page until `pred` holds for `document.body.dataset[key]`.
async fn wait_for(c: &Client, key: &str, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let t = std::time::Instant::now();
    loop {
        let v = dataset(c, key).await;
        if pred(&v) {
            return v;
        }
        assert!(
            t.elapsed() < WAIT,
            "page never reached: {what} (last {key} = {v})"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn count(v: &Value) -> u64 {
    v.as_str().and_then(|s| s.parse().ok()).unwrap_or(0)
}

/// Moves the mouse to stage point `p` on the live canvas (through the page's calibration).
async fn move_to(c: &Client, p: [f64; 2]) -> PointerAction {
    let off = js(
        c,
        "return window.workspace.umToCanvasOffset(arguments[0], arguments[1]);",
        vec![json!(p[0]), json!(p[1])],
    )
    .await;
    let canvas = c.find(Locator::Id("live")).await.unwrap();
    PointerAction::MoveToElement {
        element: canvas,
        duration: Some(Duration::from_millis(50)),
        x: off[0].as_f64().unwrap().round(),
        y: off[1].as_f64().unwrap().round(),
    }
}

async fn click_at(c: &Client, p: [f64; 2]) {
    let mouse = MouseActions::new("mouse".into())
        .then(move_to(c, p).await)
        .then(PointerAction::Down {
            button: MOUSE_BUTTON_LEFT,
        })
        .then(PointerAction::Up {
            button: MOUSE_BUTTON_LEFT,
        });
    c.perform_actions(mouse).await.unwrap();
}

async fn drag(c: &Client, from: [f64; 2], to: [f64; 2]) {
    let mouse = MouseActions::new("mouse".into())
        .then(move_to(c, from).await)
        .then(PointerAction::Down {
            button: MOUSE_BUTTON_LEFT,
        })
        .then(move_to(c, to).await)
        .then(PointerAction::Up {
            button: MOUSE_BUTTON_LEFT,
        });
    c.perform_actions(mouse).await.unwrap();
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

/// Opens the page, waits for a live frame, draws the path and the zone with the mouse.
async fn draw_plan(c: &Client, url: &str, points: &[[f64; 2]], zone_center: [f64; 2], r_c: f64) {
    c.goto(url).await.unwrap();
    wait_for(c, "frames", "a live frame", |v| count(v) >= 1).await;
    // The view is fitted to the first frame; let a second one arrive before clicking.
    wait_for(c, "frames", "a second live frame", |v| count(v) >= 2).await;
    for &p in points {
        click_at(c, p).await;
    }
    assert_eq!(count(&dataset(c, "points").await), points.len() as u64);
    draw_mode(c, "zone").await;
    drag(c, zone_center, [zone_center[0], zone_center[1] + r_c]).await;
    assert_eq!(count(&dataset(c, "zones").await), 1);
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

/// A server on a fresh data folder, chromedriver, a browser on the page with the plan drawn.
async fn session() -> (tempfile::TempDir, Server, Driver, Client) {
    let data = tempfile::tempdir().unwrap();
    let server = Server::start(Config::local(0, data.path())).unwrap();
    let driver = start_driver();
    let c = browser(&driver).await;
    draw_plan(&c, &server.url(), &POINTS, ZONE_CENTER, ZONE_RC).await;
    (data, server, driver, c)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_obstacle_trial_from_mouse_clicks_completes_and_reruns_from_its_plan() {
    if tools_missing() {
        return;
    }
    let _turn = ONE_AT_A_TIME.lock().await;
    let (data, server, _driver, c) = session().await;
    screenshot(&c, "drawn.png").await;
    select(&c, "speed", "max").await;
    select(&c, "sensor", "sem").await;
    click_id(&c, "start").await;
    wait_for(&c, "runState", "the run starts", |v| v != "idle").await;
    let _ = std::fs::remove_file(shots_dir().join("running.png"));
    let mut mid_shot = false;
    let t = std::time::Instant::now();
    while dataset(&c, "runState").await != "finished" {
        if !mid_shot && count(&dataset(&c, "steps").await) >= 12 {
            screenshot(&c, "running.png").await;
            mid_shot = true;
        }
        assert!(t.elapsed() < WAIT, "the run never finished");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(dataset(&c, "outcome").await, "completed");
    let id = dataset(&c, "runId").await.as_str().unwrap().to_string();
    // The review panel lists the run; its report draws figures.
    wait_for(&c, "runState", "finished", |v| v == "finished").await;
    let finished = screenshot(&c, "finished.png").await;
    if std::env::var("NANOMPC_UPDATE_SCREENSHOTS").as_deref() == Ok("1") {
        // The README's picture: the trial under way if it was caught, else its end.
        let png = std::fs::read(shots_dir().join("running.png")).unwrap_or(finished);
        let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/figures/workspace.png");
        std::fs::write(out, &png).unwrap();
    }
    c.close().await.unwrap();

    let dir = data.path().join(&id);
    // The plan holds the clicked points and the dragged zone (mouse pixels: within 1.5 µm).
    let plan: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("plan.json")).unwrap()).unwrap();
    let pts = plan["points_um"].as_array().unwrap();
    assert_eq!(pts.len(), 4);
    for (p, q) in pts.iter().zip(POINTS) {
        for k in 0..2 {
            assert!((p[k].as_f64().unwrap() - q[k]).abs() < 1.5, "{p} vs {q:?}");
        }
    }
    let zone = &plan["zones"][0];
    let r_c = zone["r_c_um"].as_f64().unwrap();
    let r_s = zone["r_s_um"].as_f64().unwrap();
    assert!((r_c - ZONE_RC).abs() < 1.5, "r_c {r_c}");
    assert!((r_s - r_c - ZONE_MARGIN).abs() < 1e-6, "r_s {r_s}");
    // The tables: path through the clicked points, the zone, completed, true ρ ≥ r_s.
    let paths = table(&dir, "paths");
    let (xs, ys) = (floats(&paths, "x_um"), floats(&paths, "y_um"));
    let (first, last) = (&pts[0], &pts[3]);
    assert!((xs[0] - first[0].as_f64().unwrap()).abs() < 1e-9);
    assert!((ys[0] - first[1].as_f64().unwrap()).abs() < 1e-9);
    assert!((xs[xs.len() - 1] - last[0].as_f64().unwrap()).abs() < 1e-6);
    assert!((ys[ys.len() - 1] - last[1].as_f64().unwrap()).abs() < 1e-6);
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
        let rho = floats(&table(&dir, t), "rho_true_um");
        let min = rho
            .iter()
            .cloned()
            .filter(|v| v.is_finite())
            .fold(f64::INFINITY, f64::min);
        assert!(min >= r_s, "{t}: true ρ {min} < r_s {r_s}");
    }
    assert!(
        table(&dir, "trial_localization").height() > 10,
        "SEM frames localized"
    );
    let out = tempfile::tempdir().unwrap();
    assert_plan_reruns_to_same_tables(&dir, out.path());
    server.shutdown();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stop_mid_run_aborts_with_the_axes_stopped() {
    if tools_missing() {
        return;
    }
    let _turn = ONE_AT_A_TIME.lock().await;
    let (data, server, _driver, c) = session().await;
    select(&c, "speed", "x10").await;
    click_id(&c, "start").await;
    wait_for(&c, "steps", "three control steps", |v| count(v) >= 3).await;
    screenshot(&c, "before_stop.png").await;
    click_id(&c, "stop").await;
    wait_for(&c, "runState", "the run ends", |v| v == "finished").await;
    screenshot(&c, "stopped.png").await;
    assert_eq!(dataset(&c, "outcome").await, "aborted");
    let id = dataset(&c, "runId").await.as_str().unwrap().to_string();
    c.close().await.unwrap();
    let dir = data.path().join(&id);
    let trials = table(&dir, "trials");
    assert_eq!(strings(&trials, "outcome"), vec!["aborted"]);
    let latency = floats(&trials, "stop_latency_s")[0];
    assert!(
        latency.is_finite() && latency >= 0.0,
        "stop sent to the axes: {latency}"
    );
    let steps = table(&dir, "steps");
    let s = floats(&steps, "s_um");
    assert!(s[s.len() - 1] < 140.0, "stopped before the end of the path");
    server.shutdown();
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
    draw_plan(&c, &server.url(), &HW_POINTS, HW_ZONE_CENTER, HW_ZONE_RC).await;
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
