//! HTTP side of the workspace: embedded assets, the JSON API (status, runs, run details, report,
//! obstacle proposals, plan preview), file downloads from run folders, and the security layer.
//!
//! Invariants: every request passes [`guard`] (token when one is set; loopback `Host` and a
//! same-origin `Origin` otherwise, against DNS rebinding and cross-site sockets); a run id is a
//! single plain name of a folder holding a manifest directly under the data folder; a file path
//! is made of plain components only and its canonical form (symlinks resolved) stays inside
//! its run folder; bodies above [`MAX_BODY_BYTES`](super::MAX_BODY_BYTES) are refused (413);
//! disk and image work runs on the blocking pool ([`blocking`]), never on the async workers.

use super::app::App;
use super::plan::Plan;
use axum::body::Body;
use axum::extract::{DefaultBodyLimit, Path as UrlPath, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::{json, Value};
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

const INDEX_HTML: &str = include_str!("../../assets/workspace/index.html");
const WORKSPACE_JS: &str = include_str!("../../assets/workspace/workspace.js");
const WORKSPACE_CSS: &str = include_str!("../../assets/workspace/workspace.css");

/// An API error: status and a message (JSON `{"error": ...}`).
pub struct ApiError(StatusCode, String);

impl ApiError {
    fn new(code: StatusCode, msg: impl Into<String>) -> ApiError {
        ApiError(code, msg.into())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (self.0, Json(json!({ "error": self.1 }))).into_response()
    }
}

type ApiResult<T> = Result<T, ApiError>;

pub fn router(app: Arc<App>) -> Router {
    Router::new()
        .route("/", get(index))
        .route("/workspace.js", get(script))
        .route("/workspace.css", get(style))
        .route("/api/status", get(status))
        .route("/api/detect", get(detect))
        .route("/api/plan", post(plan_preview))
        .route("/api/runs", get(runs))
        .route("/api/runs/{id}", get(run_detail))
        .route("/api/runs/{id}/report", post(report))
        .route("/api/runs/{id}/files/{*path}", get(run_file))
        .route("/ws", get(super::ws::upgrade))
        .fallback(|| async { ApiError::new(StatusCode::NOT_FOUND, "no such page") })
        .layer(DefaultBodyLimit::max(super::MAX_BODY_BYTES))
        .layer(middleware::from_fn_with_state(app.clone(), guard))
        .with_state(app)
}

/// Constant-time comparison of two tokens.
fn same_token(a: &str, b: &str) -> bool {
    a.len() == b.len()
        && a.bytes()
            .zip(b.bytes())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y))
            == 0
}

/// Name of the cookie that carries the token after the first authorized request (so the
/// page's own stylesheet, script and socket requests carry it too).
const TOKEN_COOKIE: &str = "nanompc_token";

/// The token of a request: `Authorization: Bearer`, the `token` query parameter, or the cookie.
fn request_token(req: &Request) -> Option<String> {
    if let Some(v) = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
    {
        return Some(v.trim().to_string());
    }
    let query = req.uri().query().and_then(|q| {
        q.split('&')
            .filter_map(|kv| kv.split_once('='))
            .find(|(k, _)| *k == "token")
            .map(|(_, v)| v.to_string())
    });
    query.or_else(|| {
        req.headers()
            .get_all(header::COOKIE)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(';'))
            .filter_map(|kv| kv.trim().split_once('='))
            .find(|(k, _)| *k == TOKEN_COOKIE)
            .map(|(_, v)| v.to_string())
    })
}

fn loopback_host(host: &str) -> bool {
    let name = match host.rsplit_once(':') {
        Some((n, port)) if port.chars().all(|c| c.is_ascii_digit()) => n,
        _ => host,
    };
    matches!(name, "localhost" | "[::1]")
        || name
            .parse::<std::net::Ipv4Addr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// Security layer of every request (see the module invariants).
async fn guard(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let host = req
        .headers()
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .unwrap_or("")
        .to_string();
    match &app.token {
        Some(token) => {
            let ok = request_token(&req).is_some_and(|t| same_token(&t, token));
            if !ok {
                return ApiError::new(
                    StatusCode::UNAUTHORIZED,
                    "missing or wrong token (add ?token=… as printed by nanompc serve)",
                )
                .into_response();
            }
        }
        None => {
            if !loopback_host(&host) {
                return ApiError::new(
                    StatusCode::FORBIDDEN,
                    format!("host `{host}` is not loopback (the server runs without a token)"),
                )
                .into_response();
            }
        }
    }
    if let Some(origin) = req.headers().get(header::ORIGIN) {
        let origin = origin.to_str().unwrap_or("");
        if origin != format!("http://{host}") {
            return ApiError::new(
                StatusCode::FORBIDDEN,
                format!("cross-origin request from `{origin}` refused"),
            )
            .into_response();
        }
    }
    let mut res = next.run(req).await;
    let h = res.headers_mut();
    if let Some(token) = &app.token {
        let cookie = format!("{TOKEN_COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict");
        if let Ok(v) = HeaderValue::from_str(&cookie) {
            h.insert(header::SET_COOKIE, v);
        }
    }
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    res
}

fn asset(body: &'static str, mime: &'static str) -> Response {
    ([(header::CONTENT_TYPE, mime)], body).into_response()
}

async fn index() -> Response {
    asset(INDEX_HTML, "text/html; charset=utf-8")
}
async fn script() -> Response {
    asset(WORKSPACE_JS, "text/javascript; charset=utf-8")
}
async fn style() -> Response {
    asset(WORKSPACE_CSS, "text/css; charset=utf-8")
}

async fn status(State(app): State<Arc<App>>) -> Json<Value> {
    Json(app.status())
}

/// Blocking work (the disk, image processing) on tokio's blocking pool, not the async workers.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> ApiResult<T> + Send + 'static,
) -> ApiResult<T> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
}

async fn detect(State(app): State<Arc<App>>) -> ApiResult<Json<Value>> {
    blocking(move || {
        app.detect()
            .map(Json)
            .map_err(|e| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, e))
    })
    .await
}

/// Validates a plan and returns the script it becomes (nothing is run).
async fn plan_preview(
    State(app): State<Arc<App>>,
    body: axum::body::Bytes,
) -> ApiResult<Json<Value>> {
    let plan: Plan = serde_json::from_slice(&body)
        .map_err(|e| ApiError::new(StatusCode::BAD_REQUEST, format!("plan: {e}")))?;
    let plan = plan
        .validate()
        .map_err(|e| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, e))?;
    Ok(Json(json!({
        "plan": plan,
        "script": plan.to_rhai(app.platform.as_ref()),
    })))
}

async fn runs(State(app): State<Arc<App>>) -> ApiResult<Json<Value>> {
    blocking(move || {
        let list = crate::store::list_runs(&app.data_dir)
            .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
        Ok(Json(json!({
            "runs": list.iter().rev().map(|r| {
                let trials = super::app::trial_summary(&r.dir);
                json!({
                    "run_id": r.run_id,
                    "script": r.script,
                    "started_at": r.started_at,
                    "duration_s": r.duration_s,
                    "status": r.status.as_str(),
                    "outcomes": trials["outcomes"],
                    "last_trial": trials["last_trial"],
                    "tables": r.tables.iter().map(|t| json!({"name": t.name, "rows": t.rows, "damage": t.damage})).collect::<Vec<_>>(),
                    "problem": r.problem,
                })
            }).collect::<Vec<_>>()
        })))
    })
    .await
}

/// A run id: one plain file name (letters, digits, `-`, `_`, `.`, not starting with `.`).
fn valid_run_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 200
        && !id.starts_with('.')
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

/// The canonical folder of run `id` inside the data folder.
fn run_dir(app: &App, id: &str) -> ApiResult<PathBuf> {
    if !valid_run_id(id) {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("`{id}` is not a run id (letters, digits, - _ . only)"),
        ));
    }
    let dir = app.data_dir.join(id);
    let canon = dir
        .canonicalize()
        .map_err(|_| ApiError::new(StatusCode::NOT_FOUND, format!("no run `{id}`")))?;
    if canon.parent() != Some(app.data_dir.as_path()) {
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            format!("run `{id}` leads outside the data folder"),
        ));
    }
    if !canon.join("manifest.json").is_file() {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            format!("`{id}` is not a run folder"),
        ));
    }
    Ok(canon)
}

/// The canonical path of `rel` inside run folder `dir`.
fn file_in(dir: &Path, rel: &str) -> ApiResult<PathBuf> {
    let bad = |why: &str| ApiError::new(StatusCode::BAD_REQUEST, format!("path `{rel}`: {why}"));
    if rel.is_empty() || rel.len() > 1000 {
        return Err(bad("empty or too long"));
    }
    if rel.contains('\\') || rel.contains('\0') {
        return Err(bad("backslashes and NUL are not allowed"));
    }
    let p = Path::new(rel);
    for c in p.components() {
        match c {
            Component::Normal(_) => {}
            Component::ParentDir => return Err(bad("`..` is not allowed")),
            Component::RootDir | Component::Prefix(_) => {
                return Err(bad("absolute paths are not allowed"))
            }
            Component::CurDir => return Err(bad("`.` is not allowed")),
        }
    }
    let canon = dir
        .join(p)
        .canonicalize()
        .map_err(|_| ApiError::new(StatusCode::NOT_FOUND, format!("no file `{rel}` in the run")))?;
    if !canon.starts_with(dir) {
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            format!("`{rel}` leads outside the run folder"),
        ));
    }
    if !canon.is_file() {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            format!("`{rel}` is not a file"),
        ));
    }
    Ok(canon)
}

/// Rows of a small table as JSON objects (trials, obstacles).
fn rows_json(df: &polars::prelude::DataFrame) -> Vec<Value> {
    use polars::prelude::AnyValue;
    let cols = df.columns();
    (0..df.height())
        .map(|i| {
            let mut o = serde_json::Map::new();
            for c in cols {
                let v = match c.get(i) {
                    Ok(AnyValue::Float64(x)) if x.is_finite() => json!(x),
                    Ok(AnyValue::Float32(x)) if x.is_finite() => json!(x),
                    Ok(AnyValue::Int64(x)) => json!(x),
                    Ok(AnyValue::Int32(x)) => json!(x),
                    Ok(AnyValue::UInt64(x)) => json!(x),
                    Ok(AnyValue::UInt32(x)) => json!(x),
                    Ok(AnyValue::Boolean(x)) => json!(x),
                    Ok(AnyValue::String(s)) => json!(s),
                    Ok(AnyValue::StringOwned(s)) => json!(s.as_str()),
                    Ok(AnyValue::Null) | Ok(AnyValue::Float64(_)) | Ok(AnyValue::Float32(_)) => {
                        Value::Null
                    }
                    Ok(other) => json!(other.to_string()),
                    Err(_) => Value::Null,
                };
                o.insert(c.name().to_string(), v);
            }
            Value::Object(o)
        })
        .collect()
}

async fn run_detail(
    State(app): State<Arc<App>>,
    UrlPath(id): UrlPath<String>,
) -> ApiResult<Json<Value>> {
    blocking(move || {
        let dir = run_dir(&app, &id)?;
        let (m, status) = crate::store::open_manifest(&dir)
            .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
        let small = |name: &str| {
            crate::store::parquet::read_table(&dir.join(format!("{name}.parquet")))
                .map(|df| rows_json(&df))
                .unwrap_or_default()
        };
        let files: Vec<Value> = m
            .tables
            .iter()
            .map(|(name, rec)| json!({ "table": name, "files": rec.files, "rows": rec.rows }))
            .collect();
        let figures: Vec<String> = std::fs::read_dir(dir.join(crate::report::FIGURES_DIR))
            .map(|rd| {
                let mut v: Vec<String> = rd
                    .filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.ends_with(".png"))
                    .map(|n| format!("{}/{n}", crate::report::FIGURES_DIR))
                    .collect();
                v.sort();
                v
            })
            .unwrap_or_default();
        Ok(Json(json!({
            "run_id": m.run_id,
            "status": status.as_str(),
            "script": m.script.path,
            "seed": m.seed,
            "started_at": m.started_at,
            "ended_at": m.ended_at,
            "error": m.error.map(|e| e.message),
            "has_plan": dir.join("plan.rhai").is_file(),
            "trials": small(crate::mpc::tables::TRIALS_TABLE.name),
            "obstacles": small(crate::geometry::tables::OBSTACLES_TABLE.name),
            "tables": files,
            "figures": figures,
            "has_report": dir.join(crate::report::REPORT_FILE).is_file(),
        })))
    })
    .await
}

/// `nanompc report` for one run: metrics, figures and report.md, written into the run folder.
async fn report(
    State(app): State<Arc<App>>,
    UrlPath(id): UrlPath<String>,
) -> ApiResult<Json<Value>> {
    blocking(move || {
        let dir = run_dir(&app, &id)?;
        let r = crate::report::build_report(&dir)
            .map_err(|e| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, e.to_string()))?;
        let rel = |p: &Path| {
            p.strip_prefix(&dir)
                .unwrap_or(p)
                .to_string_lossy()
                .into_owned()
        };
        Ok(Json(json!({
            "summary": r.summary_table(),
            "figures": r.figures.iter().map(|f| rel(&f.png)).collect::<Vec<_>>(),
            "notes": r.notes,
            "markdown": rel(&r.markdown),
        })))
    })
    .await
}

fn mime_of(path: &Path) -> &'static str {
    match path.extension().and_then(|e| e.to_str()).unwrap_or("") {
        "png" => "image/png",
        "svg" => "image/svg+xml",
        "json" => "application/json",
        "md" | "rhai" | "log" | "txt" | "toml" => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    }
}

async fn run_file(
    State(app): State<Arc<App>>,
    UrlPath((id, rel)): UrlPath<(String, String)>,
) -> ApiResult<Response> {
    let id2 = id.clone();
    let (path, bytes) = blocking(move || {
        let path = file_in(&run_dir(&app, &id2)?, &rel)?;
        let bytes = std::fs::read(&path)
            .map_err(|e| ApiError::new(StatusCode::NOT_FOUND, e.to_string()))?;
        Ok((path, bytes))
    })
    .await?;
    let mut headers = HeaderMap::new();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(mime_of(&path)),
    );
    if mime_of(&path) == "application/octet-stream" {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().replace('"', ""))
            .unwrap_or_default();
        if let Ok(v) = HeaderValue::from_str(&format!("attachment; filename=\"{id}-{name}\"")) {
            headers.insert(header::CONTENT_DISPOSITION, v);
        }
    }
    Ok((headers, Body::from(bytes)).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hosts_and_tokens() {
        assert!(loopback_host("127.0.0.1:8080"));
        assert!(loopback_host("localhost:1"));
        assert!(loopback_host("[::1]:80"));
        assert!(!loopback_host("evil.example:8080"));
        assert!(!loopback_host("127.0.0.1.evil.example"));
        assert!(same_token("abc", "abc"));
        assert!(!same_token("abc", "abd"));
        assert!(!same_token("abc", "abcd"));
        assert!(valid_run_id("20261216T101010Z-plan-abc123"));
        assert!(!valid_run_id(".."));
        assert!(!valid_run_id("a/b"));
    }
}
