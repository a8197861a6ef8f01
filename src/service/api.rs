//! The HTTP API (`openapi.yaml` describes it exactly; a test keeps the two in step).
//!
//! Errors are JSON `{"error": {"code", "message"}}` with a stable `code`. Every write endpoint
//! needs `Authorization: Bearer <token>` when a token is configured. Bodies are read up to the
//! configured limit, then parsed: a syntax error is 400 `malformed_json`, a well-formed body of
//! the wrong shape 422 `invalid_field`. Snapshots may also come as protobuf
//! (`application/x-protobuf`, [`super::proto`]): a body that does not decode is 400
//! `malformed_protobuf`, and the answer is protobuf when `Accept` asks for it.

use super::App;
use super::body::{parse_json, read_limited};
use super::error::{ApiError, ApiResult, ErrorKind};
use super::proto;
use super::shadow_runs;
use super::state::{self, Advice, Snapshot};
use axum::Router;
use axum::body::Body;
use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodFilter, MethodRouter, on};
use serde::Serialize;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Instant;

/// Who may call a route.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    /// Anyone who can reach the service.
    Open,
    /// A write: `Authorization: Bearer <token>` when a token is configured.
    Token,
}

/// One route the router serves.
#[derive(Clone, Copy, Debug)]
pub struct Route {
    pub method: &'static str,
    pub path: &'static str,
    pub access: Access,
}

const fn route(method: &'static str, path: &'static str, access: Access) -> Route {
    Route {
        method,
        path,
        access,
    }
}

/// Every route the router serves, and only these ([`router`] is built from it); openapi.yaml
/// documents exactly these.
pub const ROUTES: [Route; 16] = [
    route("GET", "/ui", Access::Open),
    route("GET", "/v1/map", Access::Open),
    route("GET", "/v1/map/network", Access::Open),
    route("GET", "/healthz", Access::Open),
    route("GET", "/readyz", Access::Open),
    route("GET", "/metrics", Access::Open),
    route("POST", "/v1/snapshots", Access::Token),
    route("POST", "/v1/advice", Access::Token),
    route("GET", "/v1/advice/latest", Access::Open),
    route("POST", "/v1/pause", Access::Token),
    route("POST", "/v1/resume", Access::Token),
    route("GET", "/v1/model", Access::Open),
    route("GET", "/v1/area", Access::Open),
    route("POST", "/v1/model/reload", Access::Token),
    route("POST", "/v1/shadow/runs", Access::Token),
    route("GET", "/v1/shadow/runs/{id}", Access::Open),
];

/// The handler of `r`, on its method only.
///
/// # Panics
/// A route of [`ROUTES`] without a handler here (every service test builds the router).
fn endpoint(r: &Route) -> MethodRouter<Arc<App>> {
    let method = match r.method {
        "GET" => MethodFilter::GET,
        "POST" => MethodFilter::POST,
        other => unreachable!("ROUTES uses GET and POST only, not {other}"),
    };
    match r.path {
        "/ui" => on(method, super::map::get_page),
        "/v1/map" => on(method, super::map::get_state),
        "/v1/map/network" => on(method, super::map::get_network),
        "/healthz" => on(method, healthz),
        "/readyz" => on(method, readyz),
        "/metrics" => on(method, metrics),
        "/v1/snapshots" => on(method, post_snapshot),
        "/v1/advice" => on(method, post_advice),
        "/v1/advice/latest" => on(method, latest_advice),
        "/v1/pause" => on(method, pause),
        "/v1/resume" => on(method, resume),
        "/v1/model" => on(method, get_model),
        "/v1/area" => on(method, get_area),
        "/v1/model/reload" => on(method, reload_model),
        "/v1/shadow/runs" => on(method, shadow_runs::post_run),
        "/v1/shadow/runs/{id}" => on(method, shadow_runs::get_run),
        other => unreachable!("no handler for the route {other}"),
    }
}

/// The service's routes ([`ROUTES`]): the writes behind the token check, every request timed
/// and counted, and the stable errors for unknown paths and methods.
pub fn router(app: Arc<App>) -> Router {
    let (mut open, mut writes) = (Router::new(), Router::new());
    for r in &ROUTES {
        match r.access {
            Access::Open => open = open.route(r.path, endpoint(r)),
            Access::Token => writes = writes.route(r.path, endpoint(r)),
        }
    }
    let writes = writes.route_layer(middleware::from_fn_with_state(
        Arc::clone(&app),
        require_token,
    ));
    open.merge(writes)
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
    let timeout = app.cfg.request_timeout;
    let resp = match tokio::time::timeout(timeout, next.run(req)).await {
        Ok(r) => r,
        Err(_) => ApiError::new(
            ErrorKind::Timeout,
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
            return ApiError::new(ErrorKind::Unauthorized, message).into_response();
        }
    }
    next.run(req).await
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// A snapshot body, JSON (the default) or protobuf by its `Content-Type`.
async fn snapshot_body(app: &App, headers: &HeaderMap, body: Body) -> ApiResult<Snapshot> {
    let ct = headers
        .get(header::CONTENT_TYPE)
        .map(|v| v.to_str().unwrap_or("").to_ascii_lowercase());
    match ct.as_deref() {
        None => parse_json(&read_limited(app.cfg.max_body_bytes, body).await?),
        Some(t) if t.starts_with("application/json") => {
            parse_json(&read_limited(app.cfg.max_body_bytes, body).await?)
        }
        Some(t) if t.starts_with(proto::CONTENT_TYPE) => {
            let bytes = read_limited(app.cfg.max_body_bytes, body).await?;
            proto::decode_snapshot(&bytes).map_err(|e| match e {
                proto::Bad::Malformed(e) => ApiError::new(
                    ErrorKind::MalformedProtobuf,
                    format!("not a fleetrl.v1.Snapshot (proto/fleetrl.proto): {e}"),
                ),
                proto::Bad::Refused(r) => r.into(),
            })
        }
        Some(_) => Err(ApiError::new(
            ErrorKind::UnsupportedMediaType,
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

async fn not_found() -> ApiError {
    ApiError::new(ErrorKind::NotFound, "no such endpoint")
}

async fn method_not_allowed() -> ApiError {
    ApiError::new(
        ErrorKind::MethodNotAllowed,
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
        return ApiError::new(ErrorKind::Draining, "shutting down").into_response();
    }
    if !app.audit.writable() {
        return ApiError::new(
            ErrorKind::AuditLogUnwritable,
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
    let clamped = state::clamp_future_requests(&mut snap);
    let (ingested, _, advice) = app.ingest(&snap, super::Source::Operator, clamped)?;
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
    let clamped = state::clamp_future_requests(&mut snap);
    state::validate(&snap, app.limits()).and_then(|()| app.check_clock(snap.time))?;
    app.count_future_requests(clamped);
    let (obs, outside) = state::observe_snapshot(&snap, &app.area, app.cfg.utc_offset_min);
    let n = app.on_demand.fetch_add(1, Ordering::SeqCst);
    let interval = state::interval_index(snap.time, app.cfg.interval_s() as f64);
    let origins = app.area.origins_of(&snap);
    let mut advice = app.compute(&obs, &origins, format!("on-demand-{n}"), interval, true)?;
    if app.cfg.rebalancer == super::config::Rebalancer::RlLookahead {
        app.look_ahead(&mut advice, (&obs, &snap), interval, true);
    }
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
    latest
        .map(axum::Json)
        .ok_or_else(|| ApiError::new(ErrorKind::NoAdvice, "no interval has been advised yet"))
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
    /// With `rebalancer = "auto"`: what serves now and what it was chosen on.
    #[serde(skip_serializing_if = "Option::is_none")]
    auto: Option<super::auto::AutoView>,
    /// With `rebalancer = "rl-lookahead"`: its latest decision's outcome (`null` before one).
    #[serde(skip_serializing_if = "Option::is_none")]
    lookahead: Option<Option<super::lookahead::LookaheadView>>,
}

fn model_view(app: &App) -> axum::Json<ModelView> {
    let (policy, loaded_at) = app.model();
    axum::Json(ModelView {
        info: policy.info().clone(),
        loaded_at,
        rebalance_interval_s: app.cfg.interval_s(),
        rebalancer: app.cfg.rebalancer.name(),
        auto: (app.cfg.rebalancer == super::config::Rebalancer::Auto).then(|| app.auto.view()),
        lookahead: (app.cfg.rebalancer == super::config::Rebalancer::RlLookahead)
            .then(|| *app.lookahead.lock().unwrap_or_else(|p| p.into_inner())),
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
        ErrorKind::ModelRejected,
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
    let bytes = read_limited(app.cfg.max_body_bytes, body).await?;
    let upload = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| {
            v.trim_start()
                .to_ascii_lowercase()
                .starts_with("application/octet-stream")
        });
    let rejected = |message: String| ApiError::new(ErrorKind::ModelRejected, message);
    if upload {
        // The caller's own bytes: the reason can be told in full.
        // A file of its own (created new, under a random name), removed when it drops: a loaded
        // model is held in memory, so its file is not needed either way.
        let loaded = tempfile::Builder::new()
            .prefix("fleetrl-upload-")
            .suffix(".onnx")
            .tempfile()
            .and_then(|mut file| {
                use std::io::Write;
                file.write_all(&bytes)?;
                file.flush()?;
                Ok(file)
            })
            .map_err(|e| format!("storing the upload: {e}"))
            .and_then(|file| app.load_model(file.path()).map_err(|e| format!("{e:#}")));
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
                        ErrorKind::InvalidField,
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
