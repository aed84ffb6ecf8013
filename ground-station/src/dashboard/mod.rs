//! The live web dashboard: what the station sees of each rover, and the
//! operator's stop / resume / goal. Served by `ground-station serve` and by
//! `rover-demo`; the page (`index.html`) is compiled into the binary, so it
//! works offline.
//!
//! Routes:
//! - `GET /`: the page;
//! - `GET /ws`: a websocket of [`Snapshot`](crate::live::Snapshot) JSON
//!   texts at `update_hz`. Each tick sends the newest state; a browser that
//!   falls behind misses ticks rather than queueing them (the send is awaited
//!   and missed ticks are skipped);
//! - `GET /api/snapshot`: the same JSON once;
//! - `POST /api/rovers/{id}/stop`, `/resume`, `/goal` (`{"x":…,"y":…}` in
//!   the odometry frame, or `{"clear":true}`): the operator's requests. A stop
//!   becomes the station's commands to the rover, which checks them like any
//!   other (sequence, expiry, the authenticated connection);
//! - `GET /metrics`: Prometheus text ([`crate::metrics`]).
//!
//! Access: bound to loopback by default. Any other address needs a token
//! (`token_file`): `Authorization: Bearer TOKEN`, or `?token=TOKEN` for the
//! page's websocket. A request from a page of another origin (its `Origin`
//! header names another host) is refused, so a web page the operator visits
//! cannot drive the rover through their browser.

mod config;

pub use config::DashboardConfig;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::json;

use crate::live::{GoalRequest, LiveRovers, OperatorError};

/// The page, embedded at build time.
const INDEX_HTML: &str = include_str!("index.html");

/// Errors starting the dashboard.
#[derive(Debug, thiserror::Error)]
pub enum DashboardError {
    #[error("dashboard: bind {addr}: {detail}")]
    Bind { addr: SocketAddr, detail: String },
}

#[derive(Clone)]
struct AppState {
    live: LiveRovers,
    token: Option<Arc<str>>,
    period: Duration,
    metrics: Option<metrics_exporter_prometheus::PrometheusHandle>,
}

/// A running dashboard.
pub struct Dashboard {
    local_addr: SocketAddr,
    stop: tokio::sync::watch::Sender<bool>,
    task: tokio::task::JoinHandle<()>,
}

impl Dashboard {
    /// Binds and serves (inside a tokio runtime). `token` is the access token
    /// (required by `cfg.validate()` off loopback).
    pub async fn start(cfg: &DashboardConfig, token: Option<String>, live: LiveRovers) -> Result<Dashboard, DashboardError> {
        let metrics = match crate::metrics::install() {
            Ok(h) => Some(h),
            Err(e) => {
                tracing::warn!(error = %e, "no /metrics");
                None
            }
        };
        let state = AppState { live, token: token.map(Arc::from), period: Duration::from_secs_f64(1.0 / cfg.update_hz), metrics };
        let app = router(state);
        let listener = tokio::net::TcpListener::bind(cfg.listen).await.map_err(|e| DashboardError::Bind { addr: cfg.listen, detail: e.to_string() })?;
        let local_addr = listener.local_addr().map_err(|e| DashboardError::Bind { addr: cfg.listen, detail: e.to_string() })?;
        let (stop, mut stop_rx) = tokio::sync::watch::channel(false);
        let task = tokio::spawn(async move {
            let shutdown = async move {
                let _ = stop_rx.wait_for(|s| *s).await;
            };
            if let Err(e) = axum::serve(listener, app).with_graceful_shutdown(shutdown).await {
                tracing::error!(error = %e, "dashboard server ended");
            }
        });
        tracing::info!(url = %format!("http://{local_addr}/"), "dashboard");
        Ok(Dashboard { local_addr, stop, task })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// Stops serving; open websockets are closed.
    pub async fn shutdown(self) {
        let _ = self.stop.send(true);
        // Websockets hold graceful shutdown open: give them a moment, then end.
        if tokio::time::timeout(Duration::from_secs(2), self.task).await.is_err() {
            tracing::debug!("dashboard: websockets still open at shutdown");
        }
    }
}

/// Serves until `shutdown` completes.
pub async fn serve(cfg: &DashboardConfig, token: Option<String>, live: LiveRovers, shutdown: impl Future<Output = ()>) -> Result<(), DashboardError> {
    let d = Dashboard::start(cfg, token, live).await?;
    shutdown.await;
    d.shutdown().await;
    Ok(())
}

fn router(state: AppState) -> Router {
    // Every route but the page (which holds no data) passes the guard first.
    let guarded = Router::new()
        .route("/ws", get(websocket))
        .route("/metrics", get(metrics))
        .route("/api/snapshot", get(snapshot))
        .route("/api/rovers/{id}/stop", post(stop))
        .route("/api/rovers/{id}/resume", post(resume))
        .route("/api/rovers/{id}/goal", post(goal))
        .route_layer(axum::middleware::from_fn_with_state(state.clone(), guard));
    Router::new().route("/", get(index)).merge(guarded).with_state(state)
}

/// The middleware in front of every data route: [`authorize`], before any
/// extractor runs (so a websocket upgrade is refused before it is looked at).
async fn guard(State(state): State<AppState>, req: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let q = Query::<TokenQuery>::try_from_uri(req.uri()).map(|Query(q)| q).unwrap_or_default();
    match authorize(&state, req.headers(), &q) {
        Ok(()) => next.run(req).await,
        Err(r) => r,
    }
}

#[derive(Deserialize, Default)]
struct TokenQuery {
    token: Option<String>,
}

fn refuse(status: StatusCode, error: impl Into<String>) -> Response {
    (status, Json(json!({ "error": error.into() }))).into_response()
}

/// Equal in time whatever the first difference (the token is a secret).
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Checks the token (when one is set) and that the request does not come
/// from another origin's page.
fn authorize(state: &AppState, headers: &HeaderMap, query: &TokenQuery) -> Result<(), Response> {
    if let Some(origin) = headers.get(header::ORIGIN) {
        let host = headers.get(header::HOST).and_then(|h| h.to_str().ok()).unwrap_or("");
        let ok = origin.to_str().ok().and_then(|o| o.strip_prefix("http://").or_else(|| o.strip_prefix("https://"))).is_some_and(|o| o == host);
        if !ok {
            return Err(refuse(StatusCode::FORBIDDEN, "request from another origin's page refused"));
        }
    }
    let Some(token) = &state.token else { return Ok(()) };
    let bearer = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).and_then(|v| v.strip_prefix("Bearer "));
    let given = bearer.or(query.token.as_deref());
    match given {
        Some(g) if same_secret(g.as_bytes(), token.as_bytes()) => Ok(()),
        Some(_) => Err(refuse(StatusCode::UNAUTHORIZED, "wrong token")),
        None => Err(refuse(StatusCode::UNAUTHORIZED, "this dashboard needs a token (Authorization: Bearer, or ?token=)")),
    }
}

async fn index() -> impl IntoResponse {
    ([(header::CACHE_CONTROL, "no-store")], Html(INDEX_HTML))
}

async fn snapshot(State(state): State<AppState>) -> Response {
    Json(state.live.snapshot()).into_response()
}

async fn metrics(State(state): State<AppState>) -> Response {
    match &state.metrics {
        Some(h) => ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], h.render()).into_response(),
        None => refuse(StatusCode::SERVICE_UNAVAILABLE, "metrics recorder not installed in this process"),
    }
}

async fn websocket(State(state): State<AppState>, ws: WebSocketUpgrade) -> Response {
    ws.on_upgrade(move |socket| stream_snapshots(socket, state))
}

/// Sends the newest snapshot every period until the browser goes.
async fn stream_snapshots(mut socket: WebSocket, state: AppState) {
    let mut tick = tokio::time::interval(state.period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = tick.tick() => {
                let text = match serde_json::to_string(&state.live.snapshot()) {
                    Ok(t) => t,
                    Err(e) => {
                        tracing::error!(error = %e, "dashboard snapshot not serialisable");
                        return;
                    }
                };
                // Awaited: while a slow browser takes this one, ticks pass unsent.
                if socket.send(Message::Text(text.into())).await.is_err() {
                    return;
                }
            }
            m = socket.recv() => match m {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                Some(Ok(_)) => {}
            },
        }
    }
}

fn operator_reply(r: Result<(), OperatorError>) -> Response {
    match r {
        Ok(()) => Json(json!({ "ok": true })).into_response(),
        Err(e @ OperatorError::UnknownRover(_)) => refuse(StatusCode::NOT_FOUND, e.to_string()),
        Err(e) => refuse(StatusCode::BAD_REQUEST, e.to_string()),
    }
}

async fn stop(State(state): State<AppState>, Path(id): Path<String>) -> Response {
    operator_reply(state.live.set_stop(&id, true))
}

async fn resume(State(state): State<AppState>, Path(id): Path<String>) -> Response {
    operator_reply(state.live.set_stop(&id, false))
}

/// `{"x":…,"y":…}` or `{"clear":true}`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct GoalBody {
    x: Option<f32>,
    y: Option<f32>,
    #[serde(default)]
    clear: bool,
}

async fn goal(State(state): State<AppState>, Path(id): Path<String>, body: String) -> Response {
    let b: GoalBody = match serde_json::from_str(&body) {
        Ok(b) => b,
        Err(e) => return refuse(StatusCode::BAD_REQUEST, format!("goal body: {e} (expected {{\"x\":…,\"y\":…}} or {{\"clear\":true}})")),
    };
    let req = match (b.clear, b.x, b.y) {
        (true, None, None) => GoalRequest::Cleared,
        (false, Some(x), Some(y)) => GoalRequest::At([x, y]),
        _ => return refuse(StatusCode::BAD_REQUEST, "goal body: give both x and y, or clear alone"),
    };
    operator_reply(state.live.set_goal(&id, req))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn secrets_compare_whole() {
        assert!(same_secret(b"abc", b"abc"));
        assert!(!same_secret(b"abc", b"abd"));
        assert!(!same_secret(b"abc", b"abcd"));
        assert!(!same_secret(b"", b"a"));
    }
}
