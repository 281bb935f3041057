//! `GET /v1/stream`: one WebSocket per camera stream.
//!
//! The client sends frames as binary messages, each optionally preceded by a text message
//! `{"id": ..., "timestamp_ms": ...}`; the server answers one message per frame, in order.
//! A stream has one frame at a worker and up to `stream_queue` waiting. When the queue is full,
//! real-time mode drops the oldest waiting frame (reported in a `dropped` message) and lossless
//! mode stops reading, so TCP pushes back on the client.
//!
//! Each stream has its own [`Scheduler`]: what runs on each frame (depth and full-frame
//! detection on a cadence, crops of near and closing tracks in between, `[schedule]`) and the
//! stream's tracker (unless tracking is off), stepped at the client's `timestamp_ms` or else the
//! time the frame arrived: a dropped frame just makes the next prediction step longer.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::body::Bytes;
use axum::extract::rejection::QueryRejection;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{close_code, CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::Extension;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use darf_core::schedule::Scheduler;
use darf_core::{FrameOptions, FrameResult};
use futures_util::{SinkExt, StreamExt};
use serde::{Deserialize, Serialize};
use serde_json::{Number, Value};
use tokio::sync::oneshot;

use crate::error::{ApiError, FrameError};
use crate::http::{parse_query, FrameQuery};
use crate::listen::ConnectionSlot;
use crate::metrics::Queued;
use crate::workers::{Job, JobFrame, SourceHandle, StreamSchedule, SubmitError};
use crate::App;

/// What a stream does when the client sends faster than the workers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Drop the oldest waiting frame: results stay fresh.
    RealTime,
    /// Stop reading until there is room: every frame gets a result.
    Lossless,
}

/// The optional text message before a frame.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FrameMeta {
    id: Option<Value>,
    timestamp_ms: Option<Number>,
}

/// Messages the server sends on a stream.
#[derive(Debug, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
enum Outgoing<'a> {
    /// A frame's result.
    Result { id: &'a Value, timestamp_ms: Option<Number>, result: &'a FrameResult },
    /// A frame that could not be processed, or a message that was not understood (`id` null).
    Error { id: Option<&'a Value>, timestamp_ms: Option<Number>, error: &'static str, detail: String },
    /// Frames that were accepted but will get no result.
    Dropped { ids: &'a [Value], reason: &'static str },
}

/// Handles the upgrade request: query and token were checked before the socket opens.
pub async fn upgrade(
    State(app): State<Arc<App>>,
    slot: Option<Extension<ConnectionSlot>>,
    query: Result<Query<FrameQuery>, QueryRejection>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Response {
    let query = match parse_query(query) {
        Ok(q) => q,
        Err(e) => return e.into_response(),
    };
    let mode = match query.mode.as_deref() {
        None | Some("realtime") | Some("real-time") => Mode::RealTime,
        Some("lossless") => Mode::Lossless,
        Some(other) => {
            return ApiError::bad_request(format!("mode must be realtime or lossless, got {other:?}")).into_response()
        }
    };
    let options = match query.frame_options() {
        Ok(o) => o,
        Err(e) => return e.into_response(),
    };
    let ws = match ws {
        Ok(ws) => ws,
        Err(e) => {
            return ApiError::new(e.status(), "not_websocket", format!("GET /v1/stream needs a WebSocket upgrade: {}", e.body_text()))
                .into_response()
        }
    };
    if app.shutdown.is_cancelled() {
        return ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "shutting_down", "the server is shutting down").into_response();
    }
    let limit = app.settings.max_body_bytes;
    let tracker = app.streams.clone();
    ws.max_message_size(limit)
        .max_frame_size(limit)
        .on_upgrade(move |socket| {
            tracker.track_future(async move {
                // The stream keeps its connection's place among --max-connections.
                let _slot = slot;
                run(app, socket, mode, options).await
            })
        })
}

/// A frame accepted from the client and not yet answered.
struct Pending {
    id: Value,
    timestamp_ms: Option<Number>,
    seq: u64,
    /// Seconds from the stream's start to the frame's arrival: the tracker's clock when the
    /// client sends no timestamp.
    received_s: f64,
    bytes: Bytes,
    queued: Queued,
    /// Why the frame gets an error instead of a result, decided on arrival.
    refused: Option<String>,
}

struct InFlight {
    id: Value,
    timestamp_ms: Option<Number>,
    result: oneshot::Receiver<Result<FrameResult, FrameError>>,
}

/// How the loop ended: with the close frame to send, or with nothing more to send.
enum End {
    /// The client closed, all frames were answered after shutdown began (1000, 1001), or the
    /// client broke the protocol, sent too much or went quiet (1002, 1007, 1009, 1001).
    Close(CloseFrame),
    /// The client vanished or stopped reading: nothing more can be sent.
    Gone,
}

impl End {
    /// Every frame answered: a normal close, or "going away" at shutdown.
    fn done(going_away: bool) -> End {
        End::Close(if going_away {
            CloseFrame { code: close_code::AWAY, reason: Utf8Bytes::from_static("server shutting down") }
        } else {
            CloseFrame { code: close_code::NORMAL, reason: Utf8Bytes::from_static("") }
        })
    }

    /// Closed by the server with `code`; a close frame's reason fits in 123 bytes.
    fn refused(code: u16, reason: &str) -> End {
        let mut cut = reason.len().min(123);
        while !reason.is_char_boundary(cut) {
            cut -= 1;
        }
        End::Close(CloseFrame { code, reason: Utf8Bytes::from(&reason[..cut]) })
    }
}

async fn run(app: Arc<App>, socket: WebSocket, mode: Mode, options: FrameOptions) {
    app.metrics.active_streams.inc();
    let source = app.scheduler.register();
    let name = format!("stream-{}", source.id);
    tracing::debug!(stream = %name, ?mode, "stream opened");
    let (mut sink, mut incoming) = socket.split();
    let capacity = app.settings.stream_queue.max(1);
    let mut pending: VecDeque<Pending> = VecDeque::with_capacity(capacity);
    let mut in_flight: Option<InFlight> = None;
    let mut dropped: Vec<Value> = Vec::new();
    let mut meta: Option<FrameMeta> = None;
    let mut seq = 0u64;
    let mut reading = true;
    let mut going_away = false;
    let started = Instant::now();
    let mut last_message = tokio::time::Instant::now();
    // Whether the stream runs on the client's timestamps (decided by its first frame).
    let mut clock: Option<bool> = None;
    let schedule: StreamSchedule = Arc::new(Mutex::new(Scheduler::new(&app.config.schedule, &app.config.tracker)));

    let end = loop {
        if in_flight.is_none() {
            if let Some(frame) = pending.pop_front() {
                if let Some(detail) = frame.refused {
                    // Answered in its turn, so replies stay in order.
                    app.metrics.frames.with_label_values(&["stream", "error"]).inc();
                    let msg = Outgoing::Error { id: Some(&frame.id), timestamp_ms: frame.timestamp_ms, error: "bad_timestamp", detail };
                    if send(&app, &mut sink, &msg).await.is_err() {
                        break End::Gone;
                    }
                    continue;
                }
                match submit(&app, &source, &name, frame, options, &schedule) {
                    Ok(f) => in_flight = Some(f),
                    Err((id, ts)) => {
                        // Closed: shutdown drained the workers; say so and stop.
                        let msg = Outgoing::Error {
                            id: Some(&id),
                            timestamp_ms: ts,
                            error: "shutting_down",
                            detail: "the server is shutting down".into(),
                        };
                        let _ = send(&app, &mut sink, &msg).await;
                        break End::done(true);
                    }
                }
            }
        }
        if !reading && in_flight.is_none() && pending.is_empty() {
            break End::done(going_away);
        }
        let can_read = reading && (mode == Mode::RealTime || pending.len() < capacity);
        let idle = reading && in_flight.is_none() && pending.is_empty();
        tokio::select! {
            biased;
            _ = app.shutdown.cancelled(), if reading => {
                reading = false;
                going_away = true;
            }
            _ = tokio::time::sleep_until(last_message + app.settings.stream_idle_timeout), if idle => {
                let reason = format!("no message for {} s", app.settings.stream_idle_timeout.as_secs());
                break End::refused(close_code::AWAY, &reason);
            }
            outcome = async {
                match in_flight.as_mut() {
                    Some(f) => (&mut f.result).await,
                    None => std::future::pending().await,
                }
            }, if in_flight.is_some() => {
                let Some(done) = in_flight.take() else { continue };
                let mut outcome = outcome;
                if let Ok(Ok(result)) = &mut outcome {
                    // The output carries the time the tracker used, when the client gave it.
                    if let Some(ms) = done.timestamp_ms.as_ref().and_then(Number::as_f64) {
                        result.timestamp_ms = Some(ms);
                    }
                }
                if !dropped.is_empty() {
                    let ids = std::mem::take(&mut dropped);
                    if send(&app, &mut sink, &Outgoing::Dropped { ids: &ids, reason: "queue_full" }).await.is_err() {
                        break End::Gone;
                    }
                }
                let counter = |o: &str| app.metrics.frames.with_label_values(&["stream", o]).inc();
                let msg = match &outcome {
                    Ok(Ok(result)) => {
                        counter("ok");
                        Outgoing::Result { id: &done.id, timestamp_ms: done.timestamp_ms, result }
                    }
                    Ok(Err(e)) => {
                        counter("error");
                        let body = e.body();
                        Outgoing::Error { id: Some(&done.id), timestamp_ms: done.timestamp_ms, error: body.error, detail: body.detail }
                    }
                    Err(_) => Outgoing::Error {
                        id: Some(&done.id),
                        timestamp_ms: done.timestamp_ms,
                        error: "shutting_down",
                        detail: "the worker stopped before the frame".into(),
                    },
                };
                if send(&app, &mut sink, &msg).await.is_err() {
                    break End::Gone;
                }
            }
            message = incoming.next(), if can_read => match message.inspect(|_| last_message = tokio::time::Instant::now()) {
                None => break End::Gone,
                Some(Err(e)) => break refusal(e).unwrap_or(End::Gone),
                Some(Ok(Message::Close(_))) => {
                    // The client sends no more; it still gets the answers to what it sent.
                    reading = false;
                }
                Some(Ok(Message::Text(text))) => match parse_meta(&text) {
                    Ok(m) => meta = Some(m),
                    Err(detail) => {
                        let msg = Outgoing::Error { id: None, timestamp_ms: None, error: "bad_message", detail };
                        if send(&app, &mut sink, &msg).await.is_err() {
                            break End::Gone;
                        }
                    }
                },
                Some(Ok(Message::Binary(bytes))) => {
                    let m = meta.take();
                    let id = m.as_ref().and_then(|m| m.id.clone()).unwrap_or_else(|| Value::from(seq));
                    let timestamp_ms = m.and_then(|m| m.timestamp_ms);
                    // One clock per stream, set by its first frame: the client's timestamps
                    // and arrival times do not mix.
                    let client_clock = *clock.get_or_insert(timestamp_ms.is_some());
                    let refused = match (client_clock, timestamp_ms.is_some()) {
                        (true, false) => Some("this stream's first frame had a timestamp_ms, this one has none: a stream keeps one clock".to_owned()),
                        (false, true) => Some("this stream's first frame had no timestamp_ms, so it runs on arrival times: a stream keeps one clock".to_owned()),
                        _ => None,
                    };
                    let frame = Pending {
                        id,
                        timestamp_ms,
                        seq,
                        received_s: started.elapsed().as_secs_f64(),
                        bytes,
                        queued: Queued::new(&app.metrics.queue_depth),
                        refused,
                    };
                    seq += 1;
                    if pending.len() >= capacity {
                        // Only real-time mode reads while full.
                        if let Some(oldest) = pending.pop_front() {
                            app.metrics.frames_dropped.inc();
                            dropped.push(oldest.id);
                        }
                    }
                    pending.push_back(frame);
                }
                Some(Ok(Message::Ping(_) | Message::Pong(_))) => {}
            },
        }
    };

    let left: Vec<Value> = dropped.into_iter().chain(pending.drain(..).map(|p| p.id)).collect();
    if let End::Close(close) = end {
        tracing::debug!(stream = %name, code = close.code, reason = %close.reason, "stream closing");
        if !left.is_empty() {
            let _ = send(&app, &mut sink, &Outgoing::Dropped { ids: &left, reason: "closing" }).await;
        }
        let _ = tokio::time::timeout(app.settings.io_timeout, sink.send(Message::Close(Some(close)))).await;
    }
    drop(source);
    app.metrics.active_streams.dec();
    tracing::debug!(stream = %name, frames = seq, "stream closed");
}

/// The close a read error calls for (RFC 6455 §7.4.1); `None` where the connection itself is
/// gone and nothing can be sent.
fn refusal(error: axum::Error) -> Option<End> {
    use tungstenite::error::{CapacityError, Error};
    let error = error.into_inner().downcast::<Error>().ok()?;
    let (code, reason) = match *error {
        Error::Capacity(CapacityError::MessageTooLong { size, max_size }) => {
            (close_code::SIZE, format!("message of {size} bytes, over the {max_size} this server takes"))
        }
        Error::Capacity(e) => (close_code::SIZE, e.to_string()),
        Error::Utf8(_) => (close_code::INVALID, "text message is not valid UTF-8".to_owned()),
        Error::Protocol(e) => (close_code::PROTOCOL, e.to_string()),
        _ => return None,
    };
    Some(End::refused(code, &reason))
}

fn submit(
    app: &App,
    source: &SourceHandle,
    name: &str,
    frame: Pending,
    options: FrameOptions,
    schedule: &StreamSchedule,
) -> Result<InFlight, (Value, Option<Number>)> {
    let Pending { id, timestamp_ms, seq, received_s, bytes, queued, .. } = frame;
    let (reply, result) = oneshot::channel();
    // The stream's clock: the client's timestamps, else the arrival times.
    let t = timestamp_ms.as_ref().and_then(Number::as_f64).map_or(received_s, |ms| ms / 1e3);
    let job = Job {
        frame: JobFrame::Encoded(bytes),
        index: seq,
        source_name: name.to_owned(),
        options,
        reply,
        schedule: Some((schedule.clone(), t)),
        camera: None,
        queued,
        enqueued_at: Instant::now(),
    };
    // One frame per stream at a time keeps results in order and leaves room for per-stream state.
    match app.scheduler.submit(source.id, job, 1) {
        Ok(()) => Ok(InFlight { id, timestamp_ms, result }),
        Err((SubmitError::Closed | SubmitError::Full, _)) => Err((id, timestamp_ms)),
    }
}

fn parse_meta(text: &str) -> Result<FrameMeta, String> {
    let meta: FrameMeta = serde_json::from_str(text)
        .map_err(|e| format!("expected {{\"id\": string or number, \"timestamp_ms\": number}} before a frame: {e}"))?;
    if let Some(id) = &meta.id {
        if !(id.is_string() || id.is_number()) {
            return Err(format!("id must be a string or a number, got {id}"));
        }
    }
    Ok(meta)
}

async fn send(app: &App, sink: &mut futures_util::stream::SplitSink<WebSocket, Message>, msg: &Outgoing<'_>) -> Result<(), ()> {
    let text = serde_json::to_string(msg).map_err(|_| ())?;
    // A client that stops reading must not hold a stream forever.
    match tokio::time::timeout(app.settings.io_timeout, sink.send(Message::Text(text.into()))).await {
        Ok(Ok(())) => Ok(()),
        _ => Err(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn cases() -> u32 {
        std::env::var("DARF_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(256)
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: cases(), failure_persistence: None, ..ProptestConfig::default() })]

        /// Any text message is a frame's metadata or a clear error, never a panic.
        #[test]
        fn text_messages(text in "\\PC{0,120}", id in any::<i64>(), ms in any::<f64>()) {
            if let Ok(meta) = parse_meta(&text) {
                prop_assert!(meta.id.as_ref().is_none_or(|id| id.is_string() || id.is_number()));
            }
            let json = format!(r#"{{"id": {id}, "timestamp_ms": {ms}}}"#);
            let _ = parse_meta(&json);
        }

        /// Any query string is options or a 400 naming what is wrong.
        #[test]
        fn query_strings(query in "[a-z_=&%0-9.\\-]{0,60}", raw in "\\PC{0,60}") {
            for q in [query, raw] {
                let Ok(uri) = format!("/v1/detect?{q}").parse::<axum::http::Uri>() else { continue };
                let parsed = Query::<FrameQuery>::try_from_uri(&uri).map_err(|e| e.body_text());
                if let Ok(Query(options)) = parsed {
                    if let Ok(o) = options.frame_options() {
                        prop_assert!(o.confidence.is_none_or(|c| (0.0..=1.0).contains(&c)));
                    }
                }
            }
        }
    }
}
