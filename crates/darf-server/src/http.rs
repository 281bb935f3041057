//! The HTTP routes, the request-count and token middleware, and the query options.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::{Body, Bytes};
use axum::extract::rejection::QueryRejection;
use axum::extract::{MatchedPath, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use bytes::BytesMut;
use darf_core::{FrameOptions, FrameResult};
use futures_util::StreamExt;
use serde::{Deserialize, Deserializer};
use tokio::sync::oneshot;

use crate::error::ApiError;
use crate::metrics::Queued;
use crate::cameras;
use crate::workers::{Job, JobFrame, SubmitError, HTTP_SOURCE};
use crate::{live, stream, uploads, viewer, App};

/// Every route; `/v1` ones sit behind the token check when a token is set.
pub fn router(app: Arc<App>) -> Router {
    let v1 = Router::new()
        .route("/v1/detect", post(detect))
        .route("/v1/stream", get(stream::upgrade))
        .route("/v1/config", get(config))
        .route("/v1/cameras", post(cameras::create).get(cameras::list))
        .route("/v1/cameras/{id}", get(cameras::show).delete(cameras::delete))
        .route("/v1/cameras/{id}/results", get(cameras::results))
        .route("/v1/cameras/{id}/live", get(live::live))
        .route("/v1/uploads", post(uploads::upload))
        .route_layer(middleware::from_fn_with_state(Arc::clone(&app), require_token));
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .merge(viewer::routes())
        .merge(v1)
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(Arc::clone(&app), count_requests))
        .with_state(app)
}

/// Per-request knobs, shared by `/v1/detect` and `/v1/stream`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameQuery {
    /// Skip DARF for this request (`?no_darf`, `?no_darf=true`; `false` runs DARF).
    #[serde(default, deserialize_with = "flag")]
    pub no_darf: Option<bool>,
    /// Minimum detection confidence in [0, 1].
    #[serde(default)]
    pub conf: Option<f32>,
    /// Stream only: `realtime` (default) or `lossless`.
    #[serde(default)]
    pub mode: Option<String>,
    /// Stream only: the bearer token from a browser (read by the token check).
    #[serde(default, rename = "access_token")]
    pub _access_token: Option<String>,
}

impl FrameQuery {
    pub fn frame_options(&self) -> Result<FrameOptions, ApiError> {
        if let Some(c) = self.conf {
            if !(0.0..=1.0).contains(&c) {
                return Err(ApiError::bad_request(format!("conf must be in [0, 1], got {c}")));
            }
        }
        Ok(FrameOptions { darf: self.no_darf.map(|skip| !skip), confidence: self.conf })
    }
}

/// A bare `?flag` means true.
pub(crate) fn flag<'de, D: Deserializer<'de>>(d: D) -> Result<Option<bool>, D::Error> {
    let text = String::deserialize(d)?;
    match text.as_str() {
        "" | "true" | "1" | "yes" => Ok(Some(true)),
        "false" | "0" | "no" => Ok(Some(false)),
        other => Err(serde::de::Error::custom(format!("expected true or false, got {other:?}"))),
    }
}

/// The query, or a JSON 400 naming what is wrong with it.
pub fn parse_query(query: Result<Query<FrameQuery>, QueryRejection>) -> Result<FrameQuery, ApiError> {
    query.map(|Query(q)| q).map_err(|e| ApiError::bad_request(format!("bad query string: {}", e.body_text())))
}

async fn detect(
    State(app): State<Arc<App>>,
    query: Result<Query<FrameQuery>, QueryRejection>,
    headers: HeaderMap,
    body: Body,
) -> Result<Json<FrameResult>, ApiError> {
    // Read the body before refusing anything else, so a client still sending never sees a
    // broken pipe instead of the answer.
    let bytes = read_body(body, &headers, app.settings.max_body_bytes, app.settings.io_timeout).await?;
    let query = parse_query(query)?;
    if query.mode.is_some() {
        return Err(ApiError::bad_request("mode applies to /v1/stream only"));
    }
    let options = query.frame_options()?;
    let declared = check_content_type(&headers)?;
    if bytes.is_empty() {
        return Err(ApiError::bad_request("the request body is empty; send a JPEG or PNG image"));
    }
    // The bytes must be what the header says: a decoder picked by sniffing would take any
    // format it knows, whatever the client declared.
    if let Ok(found) = image::guess_format(&bytes) {
        if found != declared {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                format!("Content-Type says {} but the body is {}", declared.to_mime_type(), found.to_mime_type()),
            ));
        }
    }
    let index = app.http_frames.fetch_add(1, Ordering::Relaxed);
    let (reply, result) = oneshot::channel();
    let job = Job {
        frame: JobFrame::Encoded(bytes),
        index,
        source_name: "http".into(),
        options,
        reply,
        schedule: None,
        camera: None,
        queued: Queued::new(&app.metrics.queue_depth),
        enqueued_at: Instant::now(),
    };
    if let Err((e, _job)) = app.scheduler.submit(HTTP_SOURCE, job, app.settings.http_queue) {
        return Err(match e {
            SubmitError::Full => ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "busy",
                format!("{} frames are already waiting for a worker; retry later", app.settings.http_queue),
            ),
            SubmitError::Closed => ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "shutting_down", "the server is shutting down"),
        });
    }
    let outcome = result
        .await
        .map_err(|_| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "shutting_down", "the worker stopped before the frame"))?;
    let counter = |o: &str| app.metrics.frames.with_label_values(&["http", o]).inc();
    match outcome {
        Ok(result) => {
            counter("ok");
            Ok(Json(result))
        }
        Err(e) => {
            counter("error");
            Err(e.into())
        }
    }
}

/// The body, up to `limit` bytes. Past the limit it is read on and discarded (up to four times
/// the limit) before the 413, so the client gets to read the answer; a declared length past
/// that, or past the limit with `Expect: 100-continue`, gets the 413 at once.
async fn read_body(body: Body, headers: &HeaderMap, limit: usize, timeout: Duration) -> Result<Bytes, ApiError> {
    let declared = headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok());
    // Refused before a byte is read (so before `100 Continue`) where the client waits to be
    // told, or declares more than would be read and discarded anyway.
    let waits = headers.get(header::EXPECT).is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"100-continue"));
    if declared.is_some_and(|n| n > limit as u64 && (waits || n > (limit as u64).saturating_mul(4))) {
        return Err(too_large(limit));
    }
    let mut keep = declared.is_none_or(|n| n <= limit as u64);
    let mut data = BytesMut::with_capacity(if keep { declared.unwrap_or(0) as usize } else { 0 });
    let mut total = 0usize;
    let mut stream = body.into_data_stream();
    let read = async {
        while let Some(chunk) = stream.next().await {
            let chunk = chunk.map_err(|e| ApiError::bad_request(format!("cannot read the request body: {e}")))?;
            total = total.saturating_add(chunk.len());
            if total > limit {
                keep = false;
                data = BytesMut::new();
                if total > limit.saturating_mul(4) {
                    break;
                }
            } else if keep {
                data.extend_from_slice(&chunk);
            }
        }
        Ok::<(), ApiError>(())
    };
    match tokio::time::timeout(timeout, read).await {
        Err(_) => return Err(ApiError::new(StatusCode::REQUEST_TIMEOUT, "timeout", "the request body did not arrive in time")),
        Ok(Err(e)) => return Err(e),
        Ok(Ok(())) => {}
    }
    if !keep || total > limit {
        return Err(too_large(limit));
    }
    Ok(data.freeze())
}

fn too_large(limit: usize) -> ApiError {
    ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large", format!("the body is larger than {limit} bytes"))
}

/// Only JPEG and PNG bodies are accepted, and they must say so: the format declared.
fn check_content_type(headers: &HeaderMap) -> Result<image::ImageFormat, ApiError> {
    let Some(value) = headers.get(header::CONTENT_TYPE) else {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "missing Content-Type; send image/jpeg or image/png",
        ));
    };
    let essence = value.to_str().unwrap_or("").split(';').next().unwrap_or("").trim().to_ascii_lowercase();
    match essence.as_str() {
        "image/jpeg" | "image/jpg" => Ok(image::ImageFormat::Jpeg),
        "image/png" => Ok(image::ImageFormat::Png),
        _ => Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!("Content-Type {value:?} is not accepted; send image/jpeg or image/png"),
        )),
    }
}

/// `GET /healthz`: the process is alive (also while the models load).
pub(crate) async fn healthz() -> Json<serde_json::Value> {
    Json(serde_json::json!({ "status": "ok" }))
}

async fn readyz(State(app): State<Arc<App>>) -> Response {
    let up = app.metrics.workers_up.get();
    let wanted = app.settings.workers as i64;
    if app.shutting_down.load(Ordering::SeqCst) {
        return ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "shutting_down", "the server is shutting down").into_response();
    }
    if up < wanted {
        return ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "not_ready", format!("{up} of {wanted} workers are up"))
            .into_response();
    }
    Json(serde_json::json!({ "status": "ready", "workers": up })).into_response()
}

async fn metrics(State(app): State<Arc<App>>) -> Response {
    match app.metrics.render() {
        Ok(text) => {
            ([(header::CONTENT_TYPE, HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"))], text).into_response()
        }
        Err(e) => ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", e.to_string()).into_response(),
    }
}

/// The pipeline configuration in effect and the server's settings.
async fn config(State(app): State<Arc<App>>) -> Json<serde_json::Value> {
    Json(serde_json::json!({ "pipeline": app.config, "server": app.settings }))
}

async fn not_found() -> ApiError {
    ApiError::new(StatusCode::NOT_FOUND, "not_found", "no such route")
}

async fn method_not_allowed() -> ApiError {
    ApiError::new(StatusCode::METHOD_NOT_ALLOWED, "method_not_allowed", "this route does not take that method")
}

/// Counts every response by route template (not raw path, so labels stay bounded) and status.
async fn count_requests(State(app): State<Arc<App>>, request: Request, next: Next) -> Response {
    let route = request.extensions().get::<MatchedPath>().map(|p| p.as_str().to_owned()).unwrap_or_else(|| "unmatched".into());
    let has_body = request.headers().get(header::CONTENT_LENGTH).is_some_and(|v| v != "0")
        || request.headers().contains_key(header::TRANSFER_ENCODING);
    let mut response = next.run(request).await;
    let status = response.status();
    // A refused request's body may be unread, so the connection cannot carry another request:
    // say so, or a client reusing it sees its next request fail.
    if has_body && (status.is_client_error() || status.is_server_error()) {
        response.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    app.metrics.requests.with_label_values(&[route.as_str(), status.as_str()]).inc();
    response
}

async fn require_token(State(app): State<Arc<App>>, request: Request, next: Next) -> Response {
    if let Some(token) = &app.settings.token {
        let given = request
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.trim().split_once(' '))
            // The scheme is case-insensitive (RFC 7235 §2.1).
            .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
            .map(|(_, token)| token.trim().to_owned())
            .or_else(|| websocket_token(&request));
        if !given.as_ref().is_some_and(|g| constant_time_eq(g.as_bytes(), token.as_bytes())) {
            let detail = if given.is_some() { "the bearer token is wrong" } else { "send Authorization: Bearer <token>" };
            // Read what the client is sending (bounded) so it can read the 401.
            let (parts, body) = request.into_parts();
            let _ = read_body(body, &parts.headers, app.settings.max_body_bytes, Duration::from_secs(5)).await;
            return ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", detail).into_response();
        }
    }
    next.run(request).await
}

/// `?access_token=` on a WebSocket upgrade: a browser cannot set headers on one.
fn websocket_token(request: &Request) -> Option<String> {
    let upgrade = request.headers().get(header::UPGRADE).is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"websocket"));
    if !upgrade {
        return None;
    }
    let Query(mut pairs) = Query::<std::collections::HashMap<String, String>>::try_from_uri(request.uri()).ok()?;
    pairs.remove("access_token")
}

/// Compares without stopping at the first difference, so timing does not reveal the token.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}
