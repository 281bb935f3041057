//! The viewer's feed of a camera, `GET /v1/cameras/{id}/live` (WebSocket): per frame shown, a
//! text message with the result and a binary message with the picture as JPEG. Each viewer gets
//! at most `fps` frames a second, always the newest: a slow browser skips frames and never holds
//! the camera or another viewer back. A picture is encoded once, by the first viewer to send it.

use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use axum::extract::ws::{rejection::WebSocketUpgradeRejection, Message, WebSocketUpgrade};
use axum::extract::{Path, Query, State};
use axum::response::{IntoResponse, Response};
use bytes::Bytes;
use darf_core::ranging::camera::CameraMode;
use darf_core::ranging::focal::focal_from_fov;
use image::RgbImage;
use serde::Deserialize;

use crate::error::ApiError;
use crate::App;

/// Frames a second a viewer gets unless it asks for another rate.
const DEFAULT_FPS: f64 = 10.0;
const MAX_FPS: f64 = 30.0;
const JPEG_QUALITY: u8 = 80;

/// A camera's latest picture and the result message of it.
pub struct LiveFrame {
    picture: Arc<RgbImage>,
    message: Arc<str>,
    jpeg: OnceLock<Result<Bytes, String>>,
}

impl LiveFrame {
    pub fn new(picture: Arc<RgbImage>, message: Arc<str>) -> Self {
        LiveFrame { picture, message, jpeg: OnceLock::new() }
    }

    /// The picture as JPEG, encoded on first use.
    fn jpeg(&self) -> Result<Bytes, String> {
        self.jpeg
            .get_or_init(|| {
                darf_core::sink::encode_jpeg(&self.picture, JPEG_QUALITY)
                    .map(Bytes::from)
                    .map_err(|e| format!("cannot encode the picture as JPEG: {e}"))
            })
            .clone()
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LiveQuery {
    /// Most frames a second to send, in (0, 30]; default 10.
    fps: Option<f64>,
    /// The bearer token, for browsers, which cannot set headers on a WebSocket (read by the
    /// token check).
    #[serde(rename = "access_token")]
    _access_token: Option<String>,
}

/// What the viewer needs beside each result to place objects on the ground: the focal length and
/// principal point, from the camera's own calibration, the configured camera, or else the
/// assumed field of view.
fn view(app: &App, own: Option<darf_core::ranging::camera::Camera>, width: u32) -> serde_json::Value {
    let ttc_warning_s = app.config.tracker.ttc_warning_s;
    let configured = app.config.camera.as_ref().filter(|c| c.mode == CameraMode::Given).and_then(|c| c.resolve().ok());
    match own.or(configured) {
        Some(camera) => serde_json::json!({ "fx": camera.fx, "cx": camera.cx, "fx_source": "configured", "ttc_warning_s": ttc_warning_s }),
        None => {
            let hfov = app.config.camera.as_ref().map_or(darf_core::ranging::camera::DEFAULT_HFOV_DEG, |c| c.hfov_deg);
            serde_json::json!({
                "fx": focal_from_fov(hfov, width),
                "cx": f64::from(width) / 2.0,
                "fx_source": "field-of-view",
                "hfov_deg": hfov,
                "ttc_warning_s": ttc_warning_s,
            })
        }
    }
}

pub async fn live(
    State(app): State<Arc<App>>,
    Path(id): Path<String>,
    query: Result<Query<LiveQuery>, axum::extract::rejection::QueryRejection>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Response {
    let Some(camera) = app.cameras.get(&id) else { return crate::cameras::no_camera(&id).into_response() };
    let query = match query {
        Ok(Query(q)) => q,
        Err(e) => return ApiError::bad_request(format!("bad query string: {}", e.body_text())).into_response(),
    };
    let fps = query.fps.unwrap_or(DEFAULT_FPS);
    if !(fps > 0.0 && fps <= MAX_FPS) {
        return ApiError::bad_request(format!("fps must be in (0, {MAX_FPS}], got {fps}")).into_response();
    }
    let ws = match ws {
        Ok(ws) => ws,
        Err(e) => return ApiError::new(e.status(), "not_websocket", format!("the live feed needs a WebSocket upgrade: {}", e.body_text())).into_response(),
    };
    let own = camera.status().spec.calibration();
    let mut frames = camera.live.subscribe();
    // Drop the camera itself: the feed must not keep a removed camera's state alive.
    drop(camera);
    let period = Duration::from_secs_f64(1.0 / fps);
    let (io_timeout, shutdown, tracker) = (app.settings.io_timeout, app.shutdown.clone(), app.streams.clone());
    ws.on_upgrade(move |mut socket| {
        tracker.track_future(async move {
            // The frame already there is shown at once.
            frames.mark_changed();
            let mut view_of: Option<(u32, String)> = None;
            loop {
                tokio::select! {
                    _ = shutdown.cancelled() => break,
                    incoming = socket.recv() => match incoming {
                        Some(Ok(Message::Close(_)) | Err(_)) | None => return,
                        Some(Ok(_)) => continue,
                    },
                    changed = frames.changed() => if changed.is_err() { break },
                }
                let started = Instant::now();
                let Some(frame) = frames.borrow_and_update().clone() else { continue };
                let width = frame.picture.width();
                let encoded = {
                    let frame = Arc::clone(&frame);
                    tokio::task::spawn_blocking(move || frame.jpeg()).await
                };
                let jpeg = match encoded {
                    Ok(Ok(jpeg)) => jpeg,
                    Ok(Err(e)) => {
                        tracing::warn!("live feed: {e}");
                        continue;
                    }
                    Err(_) => break,
                };
                // The camera (a calibration file, maybe) is read once per frame size, not per frame.
                if view_of.as_ref().is_none_or(|(w, _)| *w != width) {
                    view_of = Some((width, view(&app, own, width).to_string()));
                }
                let view_text = view_of.as_ref().map_or("null", |(_, v)| v.as_str());
                let text = format!("{{\"type\":\"frame\",\"view\":{view_text},\"frame\":{}}}", frame.message);
                let send = async {
                    socket.send(Message::Text(text.into())).await?;
                    socket.send(Message::Binary(jpeg)).await
                };
                match tokio::time::timeout(io_timeout, send).await {
                    Ok(Ok(())) => {}
                    _ => return,
                }
                // The rate limit: frames that come meanwhile replace each other.
                let wait = period.saturating_sub(started.elapsed());
                tokio::select! {
                    _ = shutdown.cancelled() => break,
                    _ = tokio::time::sleep(wait) => {}
                }
            }
            let _ = socket.send(Message::Close(None)).await;
        })
    })
}
