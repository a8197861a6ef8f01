//! The HTTP API (`openapi.yaml` describes it exactly; a test keeps the two in step).
//!
//! Errors are JSON `{"error": {"code", "message"}}` with a stable `code`. Every write endpoint
//! needs `Authorization: Bearer <token>` when a token is configured. Bodies are read up to the
//! configured limit, then parsed: a syntax error is 400 `malformed_json`, a well-formed body of
//! the wrong shape 422 `invalid_field`. Snapshots may also come as protobuf
//! (`application/x-protobuf`, [`super::proto`]): a body that does not decode is 400
//! `malformed_protobuf`, and the answer is protobuf when `Accept` asks for it.

use super::App;
use super::proto;
use super::state::{self, Advice, Snapshot};
use axum::Router;
use axum::body::{Body, Bytes};
use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde::Serialize;
use serde::de::DeserializeOwned;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// An error answer.
#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    /// Answer with `Connection: close` (the request's body was left unread).
    pub close: bool,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        Self {
            status,
            code,
            message: message.into(),
            close: false,
        }
    }

    /// The same error, answered with `Connection: close`.
    pub fn closing(mut self) -> Self {
        self.close = true;
        self
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = serde_json::json!({"error": {"code": self.code, "message": self.message}});
        let mut resp = (self.status, axum::Json(body)).into_response();
        if self.status == StatusCode::UNAUTHORIZED {
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        if self.close {
            resp.headers_mut()
                .insert(header::CONNECTION, HeaderValue::from_static("close"));
        }
        resp
    }
}

impl From<state::Refusal> for ApiError {
    fn from(r: state::Refusal) -> Self {
        let status = match r.code {
            "snapshot_too_large" => StatusCode::PAYLOAD_TOO_LARGE,
            "stale_snapshot" => StatusCode::CONFLICT,
            _ => StatusCode::UNPROCESSABLE_ENTITY,
        };
        ApiError::new(status, r.code, r.message)
    }
}

type ApiResult<T> = Result<T, ApiError>;

/// Every (method, path) the router serves; openapi.yaml documents exactly these.
pub const ROUTES: [(&str, &str); 16] = [
    ("GET", "/ui"),
    ("GET", "/v1/map"),
    ("GET", "/v1/map/network"),
    ("GET", "/healthz"),
    ("GET", "/readyz"),
    ("GET", "/metrics"),
    ("POST", "/v1/snapshots"),
    ("POST", "/v1/advice"),
    ("GET", "/v1/advice/latest"),
    ("POST", "/v1/pause"),
    ("POST", "/v1/resume"),
    ("GET", "/v1/model"),
    ("GET", "/v1/area"),
    ("POST", "/v1/model/reload"),
    ("POST", "/v1/shadow/runs"),
    ("GET", "/v1/shadow/runs/{id}"),
];

/// Every error `code` the API answers with; openapi.yaml lists them.
pub const ERROR_CODES: [&str; 23] = [
    "malformed_json",
    "malformed_protobuf",
    "unauthorized",
    "not_found",
    "method_not_allowed",
    "no_advice",
    "stale_snapshot",
    "body_too_large",
    "snapshot_too_large",
    "unsupported_media_type",
    "invalid_field",
    "invalid_time",
    "invalid_coordinates",
    "duplicate_id",
    "model_rejected",
    "inference_failed",
    "timeout",
    "draining",
    "unknown_scenario",
    "shadow_busy",
    "no_such_run",
    "no_recorded_demand",
    "audit_log_unwritable",
];

pub fn router(app: Arc<App>) -> Router {
    let writes = Router::new()
        .route("/v1/snapshots", post(post_snapshot))
        .route("/v1/advice", post(post_advice))
        .route("/v1/pause", post(pause))
        .route("/v1/resume", post(resume))
        .route("/v1/model/reload", post(reload_model))
        .route("/v1/shadow/runs", post(super::shadow_runs::post_run))
        .route_layer(middleware::from_fn_with_state(
            Arc::clone(&app),
            require_token,
        ));
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/v1/advice/latest", get(latest_advice))
        .route("/v1/model", get(get_model))
        .route("/v1/area", get(get_area))
        .route("/v1/shadow/runs/{id}", get(super::shadow_runs::get_run))
        .route("/ui", get(super::map::get_page))
        .route("/v1/map", get(super::map::get_state))
        .route("/v1/map/network", get(super::map::get_network))
        .merge(writes)
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(Arc::clone(&app), observe))
        .with_state(app)
}

/// Times every request, counts it by route and status, and answers 503 `timeout` past the
/// configured request timeout.
async fn observe(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let start = Instant::now();
    let timeout = Duration::from_secs_f64(app.cfg.request_timeout_s);
    let resp = match tokio::time::timeout(timeout, next.run(req)).await {
        Ok(r) => r,
        Err(_) => ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "timeout",
            format!("the request took longer than {:?}", timeout),
        )
        .into_response(),
    };
    app.metrics
        .http_requests
        .with_label_values(&[route.as_str(), resp.status().as_str()])
        .inc();
    app.metrics
        .http_seconds
        .with_label_values(&[route.as_str()])
        .observe(start.elapsed().as_secs_f64());
    resp
}

async fn require_token(
    State(app): State<Arc<App>>,
    headers: HeaderMap,
    req: Request,
    next: Next,
) -> Response {
    if let Some(token) = &app.cfg.token {
        // The scheme is case-insensitive (RFC 9110, 11.1).
        let given = headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.split_once(' '))
            .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
            .map(|(_, token)| token.trim_start());
        let ok = given.is_some_and(|g| constant_time_eq(g.as_bytes(), token.as_bytes()));
        if !ok {
            let message = if given.is_none() {
                "this endpoint needs `Authorization: Bearer <token>`"
            } else {
                "the bearer token is not valid"
            };
            return ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", message)
                .into_response();
        }
    }
    next.run(req).await
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Reads the body up to the limit and parses it as JSON `T`.
pub(super) async fn json_body<T: DeserializeOwned>(
    app: &App,
    headers: &HeaderMap,
    body: Body,
) -> ApiResult<T> {
    if let Some(ct) = headers.get(header::CONTENT_TYPE)
        && !ct
            .to_str()
            .unwrap_or("")
            .to_ascii_lowercase()
            .starts_with("application/json")
    {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "send the body as application/json",
        ));
    }
    let bytes = read_limited(app, body).await?;
    parse_json(&bytes)
}

/// A snapshot body, JSON (the default) or protobuf by its `Content-Type`.
async fn snapshot_body(app: &App, headers: &HeaderMap, body: Body) -> ApiResult<Snapshot> {
    let ct = headers
        .get(header::CONTENT_TYPE)
        .map(|v| v.to_str().unwrap_or("").to_ascii_lowercase());
    match ct.as_deref() {
        None => parse_json(&read_limited(app, body).await?),
        Some(t) if t.starts_with("application/json") => parse_json(&read_limited(app, body).await?),
        Some(t) if t.starts_with(proto::CONTENT_TYPE) => {
            let bytes = read_limited(app, body).await?;
            proto::decode_snapshot(&bytes).map_err(|e| match e {
                proto::Bad::Malformed(e) => ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "malformed_protobuf",
                    format!("not a fleetrl.v1.Snapshot (proto/fleetrl.proto): {e}"),
                ),
                proto::Bad::Refused(r) => r.into(),
            })
        }
        Some(_) => Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "send the snapshot as application/json or application/x-protobuf",
        )),
    }
}

/// Whether the client asks for protobuf answers (`Accept: application/x-protobuf`).
fn wants_protobuf(headers: &HeaderMap) -> bool {
    headers
        .get_all(header::ACCEPT)
        .iter()
        .any(|v| v.to_str().unwrap_or("").contains(proto::CONTENT_TYPE))
}

fn protobuf(status: StatusCode, message: &impl prost::Message) -> Response {
    (
        status,
        [(header::CONTENT_TYPE, proto::CONTENT_TYPE)],
        message.encode_to_vec(),
    )
        .into_response()
}

/// Reads the body up to `max_body_bytes`. A larger body is still read to its end, up to
/// [`drain_limit`] more bytes and thrown away, before the 413 is answered: a client that
/// writes its whole body before it reads then gets the 413 instead of a reset connection
/// (closing with unread bytes makes the kernel send a reset). Past that bound the connection is
/// closed after the answer.
async fn read_limited(app: &App, body: Body) -> ApiResult<Bytes> {
    use http_body_util::BodyExt;
    let limit = app.cfg.max_body_bytes;
    let too_large = || {
        ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "body_too_large",
            format!("the body is larger than {limit} bytes"),
        )
    };
    let mut body = body;
    let mut kept = Vec::new();
    let mut read = 0usize;
    let bound = limit.saturating_add(drain_limit(limit));
    while let Some(frame) = body.frame().await {
        let Ok(frame) = frame else {
            // The client went away or sent a broken chunk: the body is not whole.
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                "malformed_json",
                "the body ended before it was complete",
            ));
        };
        let Ok(data) = frame.into_data() else {
            continue;
        };
        read = read.saturating_add(data.len());
        if read <= limit {
            kept.extend_from_slice(&data);
        } else if read > bound {
            return Err(too_large().closing());
        }
    }
    if read > limit {
        return Err(too_large());
    }
    Ok(Bytes::from(kept))
}

/// How much of a body over the limit is read and discarded before a 413: as much again as the
/// limit, at least 8 MiB.
pub fn drain_limit(limit: usize) -> usize {
    limit.max(8 << 20)
}

/// Parses a body that must be a JSON object into `T`: malformed JSON is 400, well-formed JSON
/// of the wrong shape (an array, a number out of `f64`'s range, a bad field) 422. serde would
/// take a JSON array for a struct (its fields in order); the API's bodies are objects only.
fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> ApiResult<T> {
    let first = bytes.iter().find(|b| !b.is_ascii_whitespace());
    let value = serde_json::from_slice::<serde::de::IgnoredAny>(bytes);
    if value.is_ok() && first != Some(&b'{') {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_field",
            "the body must be a JSON object",
        ));
    }
    serde_json::from_slice(bytes).map_err(|e| {
        use serde_json::error::Category;
        let out_of_range = e.to_string().starts_with("number out of range");
        match e.classify() {
            Category::Data => ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid_field",
                e.to_string(),
            ),
            Category::Syntax if out_of_range => ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid_field",
                e.to_string(),
            ),
            Category::Syntax | Category::Eof | Category::Io => {
                ApiError::new(StatusCode::BAD_REQUEST, "malformed_json", e.to_string())
            }
        }
    })
}

async fn not_found() -> ApiError {
    ApiError::new(StatusCode::NOT_FOUND, "not_found", "no such endpoint")
}

async fn method_not_allowed() -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        "this endpoint does not take that method",
    )
}

#[derive(Serialize)]
struct Status {
    status: &'static str,
}

async fn healthz() -> axum::Json<Status> {
    axum::Json(Status { status: "ok" })
}

async fn readyz(State(app): State<Arc<App>>) -> Response {
    if app.draining.load(Ordering::SeqCst) {
        return ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "draining", "shutting down")
            .into_response();
    }
    if !app.audit.writable() {
        return ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "audit_log_unwritable",
            "the audit log cannot be written (a full disk?): no advice is issued until it can",
        )
        .into_response();
    }
    axum::Json(Status { status: "ready" }).into_response()
}

async fn metrics(State(app): State<Arc<App>>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        app.metrics.render(),
    )
        .into_response()
}

#[derive(Serialize)]
struct SnapshotAccepted {
    accepted: bool,
    #[serde(flatten)]
    ingested: state::Ingested,
    /// The advice this snapshot triggered (it opened a new interval), if any.
    advice_id: Option<String>,
}

async fn post_snapshot(
    State(app): State<Arc<App>>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    let mut snap = match snapshot_body(&app, &headers, body).await {
        Ok(s) => s,
        Err(e) => {
            app.metrics.snapshots.with_label_values(&["rejected"]).inc();
            return Err(e);
        }
    };
    app.clamp_future_requests(&mut snap);
    let (ingested, _, advice) = app.ingest(&snap, super::Source::Operator)?;
    let advice_id = advice.map(|a| a.advice_id);
    if wants_protobuf(&headers) {
        return Ok(protobuf(
            StatusCode::ACCEPTED,
            &proto::accepted(&ingested, advice_id),
        ));
    }
    Ok((
        StatusCode::ACCEPTED,
        axum::Json(SnapshotAccepted {
            accepted: true,
            ingested,
            advice_id,
        }),
    )
        .into_response())
}

#[derive(Serialize)]
struct OnDemand {
    #[serde(flatten)]
    advice: Advice,
    outside_area: usize,
    paused: bool,
}

async fn post_advice(
    State(app): State<Arc<App>>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    let mut snap = snapshot_body(&app, &headers, body).await?;
    app.clamp_future_requests(&mut snap);
    state::validate(&snap, app.limits())?;
    let (obs, outside) = state::observe_snapshot(&snap, &app.area, app.cfg.utc_offset_min);
    let n = app.on_demand.fetch_add(1, Ordering::SeqCst);
    let interval = state::interval_index(snap.time, app.cfg.interval_s() as f64);
    let origins = app.area.origins_of(&snap);
    let advice = app.compute(&obs, &origins, format!("on-demand-{n}"), interval)?;
    app.metrics.advice.with_label_values(&["on_demand"]).inc();
    let paused = app.paused.load(Ordering::SeqCst);
    if wants_protobuf(&headers) {
        let answer = proto::pb::OnDemandAdvice {
            advice: Some(proto::advice(&advice)),
            outside_area: outside as u64,
            paused,
        };
        return Ok(protobuf(StatusCode::OK, &answer));
    }
    Ok(axum::Json(OnDemand {
        advice,
        outside_area: outside,
        paused,
    })
    .into_response())
}

async fn latest_advice(State(app): State<Arc<App>>) -> ApiResult<axum::Json<Advice>> {
    let latest = app.latest.lock().unwrap_or_else(|p| p.into_inner()).clone();
    latest.map(axum::Json).ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            "no_advice",
            "no interval has been advised yet",
        )
    })
}

#[derive(Serialize)]
struct Paused {
    paused: bool,
}

fn set_paused(app: &App, paused: bool) -> axum::Json<Paused> {
    app.paused.store(paused, Ordering::SeqCst);
    app.metrics.paused.set(paused as i64);
    if paused {
        tracing::warn!("kill switch on: no advice will be issued");
    } else {
        tracing::info!("kill switch off");
    }
    axum::Json(Paused { paused })
}

async fn pause(State(app): State<Arc<App>>) -> axum::Json<Paused> {
    set_paused(&app, true)
}

async fn resume(State(app): State<Arc<App>>) -> axum::Json<Paused> {
    set_paused(&app, false)
}

#[derive(Serialize)]
struct ModelView {
    #[serde(flatten)]
    info: crate::policy::onnx::ModelInfo,
    loaded_at: f64,
    /// The interval in effect: the config's, else the model's at start.
    rebalance_interval_s: u64,
    /// What decides the advice (`rebalancer`): `rl` is this model.
    rebalancer: &'static str,
}

fn model_view(app: &App) -> axum::Json<ModelView> {
    let (policy, loaded_at) = app.model();
    axum::Json(ModelView {
        info: policy.info().clone(),
        loaded_at,
        rebalance_interval_s: app.cfg.interval_s(),
        rebalancer: app.cfg.rebalancer.name(),
    })
}

async fn get_model(State(app): State<Arc<App>>) -> axum::Json<ModelView> {
    model_view(&app)
}

/// `GET /v1/area`: the service area in use, its grid, and the cells as GeoJSON.
async fn get_area(State(app): State<Arc<App>>) -> axum::Json<serde_json::Value> {
    let (policy, _) = app.model();
    let a = &app.area;
    axum::Json(serde_json::json!({
        "bbox": a.bbox,
        "nx": a.grid.nx(),
        "ny": a.grid.ny(),
        "model_bbox": policy.info().bbox_latlon,
        "transfer": !super::trained_here(&policy, a),
        "network": app.cfg.network.as_ref().zip(a.network.as_ref()).map(|(path, net)| {
            serde_json::json!({"path": path.display().to_string(), "nodes": net.node_count()})
        }),
        "cells": a.cells_geojson(),
    }))
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct ReloadBody {
    /// A file name in the models folder; `None`: the configured model again.
    file: Option<String>,
}

/// The one answer for a model asked for by name that did not load, whether it is missing,
/// unreadable or refused: the answer must not tell a token holder which files exist.
fn not_loadable(name: &str) -> ApiError {
    ApiError::new(
        StatusCode::UNPROCESSABLE_ENTITY,
        "model_rejected",
        format!(
            "{name:?} is not a model this service can load from its models folder (missing, \
             unreadable or refused; the service log has the reason); the previous model keeps \
             serving"
        ),
    )
}

fn refused(app: &App, e: &dyn std::fmt::Display) {
    app.metrics
        .model_reloads
        .with_label_values(&["refused"])
        .inc();
    tracing::error!(error = %e, "model reload refused; the old model keeps serving");
}

/// `POST /v1/model/reload`: the configured model again (no body), a file of the models folder
/// by name (`{"file": "x.onnx"}`), or an uploaded file (`Content-Type:
/// application/octet-stream`, the ONNX bytes). Nothing else on the server's disk is reachable.
async fn reload_model(
    State(app): State<Arc<App>>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<axum::Json<ModelView>> {
    let bytes = read_limited(&app, body).await?;
    let upload = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/octet-stream"));
    let rejected = |message: String| {
        ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "model_rejected", message)
    };
    if upload {
        // The caller's own bytes: the reason can be told in full.
        let path = app.upload_path();
        let loaded = std::fs::write(&path, &bytes)
            .map_err(|e| format!("storing the upload: {e}"))
            .and_then(|()| app.load_model(&path).map_err(|e| format!("{e:#}")));
        // A loaded model is held in memory: its file is not needed either way.
        let _ = std::fs::remove_file(&path);
        if let Err(e) = loaded {
            refused(&app, &e);
            return Err(rejected(format!(
                "the uploaded model: {e}; the previous model keeps serving"
            )));
        }
    } else {
        // No body at all is the configured model; anything else must be the JSON object (a
        // body of only whitespace is not JSON, and is refused as such).
        let req: ReloadBody = if bytes.is_empty() {
            ReloadBody { file: None }
        } else {
            parse_json(&bytes)?
        };
        match req.file {
            None => {
                if let Err(e) = app.load_model(&app.cfg.model) {
                    refused(&app, &e);
                    return Err(rejected(format!("{e:#}; the previous model keeps serving")));
                }
            }
            Some(name) => {
                let path = app.models_file(&name).ok_or_else(|| {
                    ApiError::new(
                        StatusCode::UNPROCESSABLE_ENTITY,
                        "invalid_field",
                        format!(
                            "file {name:?} must be a plain file name in the models folder (no \
                             path separators, not hidden)"
                        ),
                    )
                })?;
                if let Err(e) = app.load_model(&path) {
                    refused(&app, &e);
                    return Err(not_loadable(&name));
                }
            }
        }
    }
    app.metrics.model_reloads.with_label_values(&["ok"]).inc();
    Ok(model_view(&app))
}
