//! `POST /v1/uploads`: a video sent in the request body becomes a file camera, played once (or
//! looped with `?loop`), whose results and picture reach subscribers and the viewer like any
//! camera's. It starts playing when its first viewer or subscriber connects (or after 10 s), so
//! a short clip is not over before its sender watches. The file lives in the server's upload
//! folder until the camera is removed.

use std::sync::atomic::Ordering;
use std::sync::Arc;

use axum::body::Body;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use darf_core::video::{VideoOptions, VideoReader};
use futures_util::StreamExt;
use serde::Deserialize;
use tokio::io::AsyncWriteExt;

use crate::cameras::CameraSpec;
use crate::error::ApiError;
use crate::App;

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UploadQuery {
    /// The camera's id; default `upload-<n>`.
    id: Option<String>,
    /// Play the video over and over (`?loop`).
    #[serde(default, rename = "loop", deserialize_with = "crate::http::flag")]
    looped: Option<bool>,
}

pub async fn upload(
    State(app): State<Arc<App>>,
    query: Result<Query<UploadQuery>, QueryRejection>,
    headers: HeaderMap,
    body: Body,
) -> Response {
    let admitted = match admit(&app, query, &headers) {
        Ok(admitted) => admitted,
        Err(e) => {
            // Read what the client is still sending (bounded), so it gets to read the refusal.
            let declared = headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok());
            let waits = headers.get(header::EXPECT).is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"100-continue"));
            let most = app.settings.max_upload_bytes.saturating_mul(4);
            if !waits && declared.is_none_or(|n| n <= most) {
                let _ = tokio::time::timeout(app.settings.io_timeout, discard(body.into_data_stream(), most)).await;
            }
            return e.into_response();
        }
    };
    match receive(&app, admitted, body).await {
        Ok(status) => (StatusCode::CREATED, Json(status)).into_response(),
        Err(e) => e.into_response(),
    }
}

/// Reads and drops up to `most` bytes of a body.
async fn discard(mut stream: axum::body::BodyDataStream, most: u64) {
    let mut total = 0u64;
    while let Some(Ok(chunk)) = stream.next().await {
        total += chunk.len() as u64;
        if total > most {
            break;
        }
    }
}

/// What the headers and query let in: the camera to be, and the upload's number.
struct Admitted {
    spec: CameraSpec,
    number: u64,
}

fn admit(app: &App, query: Result<Query<UploadQuery>, QueryRejection>, headers: &HeaderMap) -> Result<Admitted, ApiError> {
    let query = query.map(|Query(q)| q).map_err(|e| ApiError::bad_request(format!("bad query string: {}", e.body_text())))?;
    let essence = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(|v| v.split(';').next().unwrap_or("").trim().to_ascii_lowercase())
        .unwrap_or_default();
    if !(essence.starts_with("video/") || essence == "application/octet-stream") {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!("Content-Type {essence:?} is not a video; send video/* (images go to /v1/detect)"),
        ));
    }
    if app.shutdown.is_cancelled() {
        return Err(ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "shutting_down", "the server is shutting down"));
    }
    let limit = app.settings.max_upload_bytes;
    if headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok()).is_some_and(|n| n > limit) {
        return Err(too_large(limit));
    }
    let number = app.uploads_made.fetch_add(1, Ordering::Relaxed) + 1;
    let id = match query.id {
        Some(id) => id,
        None => (number..).map(|n| format!("upload-{n}")).find(|id| app.cameras.get(id).is_none()).unwrap_or_default(),
    };
    let spec = CameraSpec { id, uri: "upload".into(), looped: query.looped.unwrap_or(false), jsonl: None, mcap: None, push: false, camera: None };
    spec.check().map_err(ApiError::bad_request)?;
    Ok(Admitted { spec, number })
}

async fn receive(app: &Arc<App>, admitted: Admitted, body: Body) -> Result<crate::cameras::CameraStatus, ApiError> {
    let Admitted { spec, number } = admitted;
    let limit = app.settings.max_upload_bytes;
    tokio::fs::create_dir_all(&app.uploads_dir)
        .await
        .map_err(|e| internal(format!("cannot create the upload folder {}: {e}", app.uploads_dir.display())))?;
    // Named by the upload's number, never by the id: a refused id must not touch another's file.
    let path = app.uploads_dir.join(format!("{number}.video"));
    if let Err(e) = write(app, body, &path, limit).await {
        let _ = tokio::fs::remove_file(&path).await;
        return Err(e);
    }
    // Refuse what FFmpeg cannot play now, rather than register a camera that only fails.
    let (probe_path, timeout) = (path.clone(), app.settings.io_timeout);
    let probed = tokio::task::spawn_blocking(move || {
        VideoReader::open(&probe_path.to_string_lossy(), VideoOptions { timeout, ..Default::default() }).map(drop)
    })
    .await;
    let refused = match probed {
        Ok(Ok(())) => None,
        Ok(Err(e)) => Some(ApiError::new(StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type", format!("the upload is not a video darf can play: {e}"))),
        Err(e) => Some(internal(format!("probing the upload failed: {e}"))),
    };
    if let Some(e) = refused {
        let _ = tokio::fs::remove_file(&path).await;
        return Err(e);
    }
    let spec = CameraSpec { uri: path.to_string_lossy().into_owned(), ..spec };
    app.cameras.add_owning(app, spec, Some(path))
}

/// Streams the body to `path`, up to `limit` bytes; each chunk must come within the I/O timeout.
async fn write(app: &App, body: Body, path: &std::path::Path, limit: u64) -> Result<(), ApiError> {
    let mut file = tokio::fs::File::create(path).await.map_err(|e| internal(format!("cannot create {}: {e}", path.display())))?;
    let mut stream = body.into_data_stream();
    let mut total = 0u64;
    loop {
        let chunk = match tokio::time::timeout(app.settings.io_timeout, stream.next()).await {
            Err(_) => return Err(ApiError::new(StatusCode::REQUEST_TIMEOUT, "timeout", "the upload stopped arriving")),
            Ok(None) => break,
            Ok(Some(Err(e))) => return Err(ApiError::bad_request(format!("cannot read the request body: {e}"))),
            Ok(Some(Ok(chunk))) => chunk,
        };
        total += chunk.len() as u64;
        if total > limit {
            // Read on (bounded) so the client gets to read the 413.
            let _ = tokio::time::timeout(app.settings.io_timeout, discard(stream, limit.saturating_mul(4))).await;
            return Err(too_large(limit));
        }
        file.write_all(&chunk).await.map_err(|e| internal(format!("cannot write {}: {e}", path.display())))?;
    }
    if total == 0 {
        return Err(ApiError::bad_request("the request body is empty; send a video file"));
    }
    file.flush().await.map_err(|e| internal(format!("cannot write {}: {e}", path.display())))
}

fn too_large(limit: u64) -> ApiError {
    ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large", format!("the upload is larger than {limit} bytes"))
}

fn internal(detail: String) -> ApiError {
    ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", detail)
}
