//! Cameras the server pulls itself: `POST /v1/cameras` registers a video file, `rtsp://` or
//! `http(s)://` source, which its own thread decodes with darf-core's FFmpeg reader and hands
//! to the same workers as the streams, with its own schedule and tracker. A source plays at its
//! timestamps' pace (a file looped on request); a source that breaks or cannot be opened is retried with
//! backoff, and its state says why. Frames never pile up: while one waits for a worker, a newer
//! one takes its place (the older is counted as dropped). Each result goes to the camera's
//! subscribers, `GET /v1/cameras/{id}/results` (WebSocket, one JSON message per frame), and
//! its latest picture with its result to the viewer's feed ([`crate::live`]).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use axum::extract::ws::{Message, WebSocketUpgrade};
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use darf_core::output::Timings;
use darf_core::ranging::camera::{Camera as Calibration, CameraConfig, CameraMode};
use darf_core::video::{VideoItem, VideoOptions, VideoReader};
use serde::{Deserialize, Serialize};
use image::RgbImage;
use tokio::sync::{broadcast, mpsc, oneshot, watch};

use crate::error::{ApiError, FrameError};
use crate::live::LiveFrame;
use crate::recording::{RecordTo, Recording};
use darf_core::sink::FailedFrame;
use crate::metrics::Queued;
use crate::workers::{Job, JobFrame};
use crate::App;

/// Retries of a source that cannot be read start at this and double up to [`MAX_BACKOFF`].
const FIRST_BACKOFF: Duration = Duration::from_millis(500);
const MAX_BACKOFF: Duration = Duration::from_secs(10);
/// The longest an uploaded video waits for its first viewer or subscriber before it plays.
const UPLOAD_WAITS_FOR_VIEWER: Duration = Duration::from_secs(10);
/// Results a slow subscriber may fall behind by before it misses some.
const SUBSCRIBER_BACKLOG: usize = 16;

/// A camera as registered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// Letters, digits, `-` and `_`, up to 64.
    pub id: String,
    /// A video file's path, or an `rtsp://`, `http://` or `https://` URL; none for a pushed
    /// camera.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub uri: String,
    /// The camera's frames are pushed to NATS, on `darf.v1.frames.<id>`, by a producer that
    /// cannot be pulled from ([`crate::pushed`]; a cluster only).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub push: bool,
    /// A file starts over when it ends (for demos and tests).
    #[serde(default, rename = "loop")]
    pub looped: bool,
    /// Also write each result as a JSON line to this file on the server.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub jsonl: Option<PathBuf>,
    /// Also record each frame and result to this Foxglove MCAP file on the server.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mcap: Option<PathBuf>,
    /// This camera's own calibration (`[camera]`'s fields with `mode = "given"`), for its frames
    /// in place of the server's; in a cluster it is stored with the camera, so every owner
    /// ranges with it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraConfig>,
}

impl CameraSpec {
    pub(crate) fn check(&self) -> Result<(), String> {
        if !is_valid_id(&self.id) {
            return Err(format!("camera id {:?} must be 1–64 letters, digits, - or _", self.id));
        }
        if let Some(camera) = &self.camera {
            if camera.mode != CameraMode::Given {
                return Err(format!("camera {:?}: its own calibration must be given (mode \"given\"), not {:?}", self.id, camera.mode));
            }
            camera.resolve().map_err(|e| format!("camera {:?}: {e}", self.id))?;
        }
        if self.push {
            return match self.uri.is_empty() {
                true => Ok(()),
                false => Err(format!("camera {:?} is pushed (its frames come on darf.v1.frames.{}): it has no uri", self.id, self.id)),
            };
        }
        match self.uri.split_once("://") {
            Some((scheme, _)) if !["rtsp", "http", "https"].contains(&scheme.to_ascii_lowercase().as_str()) => {
                Err(format!("uri scheme {scheme:?} is not one darf-server pulls (rtsp, http, https or a file path)"))
            }
            _ if self.uri.trim().is_empty() => Err("uri is empty".into()),
            _ => Ok(()),
        }
    }

    /// The camera's own calibration, checked at registration.
    pub(crate) fn calibration(&self) -> Option<Calibration> {
        self.camera.as_ref().and_then(|c| c.resolve().ok())
    }

    fn is_file(&self) -> bool {
        !self.push && !self.uri.contains("://")
    }
}

/// A camera's or a cluster node's name: 1–64 letters, digits, `-` or `_` (it goes into URLs,
/// NATS subjects and key-value keys as it is).
pub(crate) fn is_valid_id(id: &str) -> bool {
    !id.is_empty() && id.len() <= 64 && id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

/// The cameras of a `--cameras` file: `[[camera]]` tables.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraFile {
    #[serde(default)]
    camera: Vec<CameraSpec>,
}

/// Reads a `--cameras` file; every entry is checked as `POST /v1/cameras` would.
pub fn read_camera_file(path: &std::path::Path) -> Result<Vec<CameraSpec>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    let file: CameraFile = toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut seen = std::collections::BTreeSet::new();
    for spec in &file.camera {
        spec.check().map_err(|e| format!("{}: {e}", path.display()))?;
        if !seen.insert(spec.id.clone()) {
            return Err(format!("{}: camera {:?} is given twice", path.display(), spec.id));
        }
    }
    Ok(file.camera)
}

/// What a camera is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraState {
    /// Opening the source for the first time.
    Starting,
    Running,
    /// The source broke off or cannot be opened now; retried with backoff (see `last_error`).
    Reconnecting,
    /// A file that is not looped has played to its end.
    Finished,
    /// The source can never work (not a video FFmpeg can read); not retried.
    Failed,
    /// In a cluster: another node (`node`) owns and runs it.
    Remote,
    /// In a cluster: no node owns it yet (all are at their share, or it was just handed back).
    Unowned,
}

/// `GET /v1/cameras` entries.
#[derive(Debug, Clone, Serialize)]
pub struct CameraStatus {
    #[serde(flatten)]
    pub spec: CameraSpec,
    pub state: CameraState,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub last_error: Option<String>,
    /// Frames with a result.
    pub frames: u64,
    /// Frames that could not be processed (undecodable, or refused by the pipeline).
    pub errors: u64,
    /// Frames a newer one replaced while they waited for a worker.
    pub dropped: u64,
    /// Results per second over the last few seconds.
    pub fps: f64,
    pub reconnects: u64,
    /// The latest result's stage timings.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub timings_ms: Option<Timings>,
    /// In a cluster: the node that owns the camera.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub node: Option<String>,
}

impl CameraStatus {
    /// A camera's status before it has done anything.
    pub fn new(spec: CameraSpec, state: CameraState) -> Self {
        CameraStatus { spec, state, last_error: None, frames: 0, errors: 0, dropped: 0, fps: 0.0, reconnects: 0, timings_ms: None, node: None }
    }
}

pub(crate) struct Camera {
    id: String,
    status: Mutex<CameraStatus>,
    stop: Arc<AtomicBool>,
    results: broadcast::Sender<Arc<str>>,
    /// The latest picture with its result, for the viewer; only the newest is kept.
    pub(crate) live: watch::Sender<Option<Arc<LiveFrame>>>,
    thread: Mutex<Option<JoinHandle<()>>>,
    /// An uploaded file the camera plays, deleted with the camera.
    owned_file: Option<PathBuf>,
}

impl Camera {
    pub(crate) fn stopped(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    /// Stops the camera's thread after its current frame (the workers refuse frames: the
    /// server is shutting down).
    pub(crate) fn stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }

    pub(crate) fn update(&self, f: impl FnOnce(&mut CameraStatus)) {
        let mut status = self.status.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut status);
    }

    pub(crate) fn status(&self) -> CameraStatus {
        self.status.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// The camera's results from now on, one JSON message each.
    pub(crate) fn subscribe(&self) -> broadcast::Receiver<Arc<str>> {
        self.results.subscribe()
    }
}

/// The cameras of one server.
#[derive(Default)]
pub struct Cameras {
    cameras: Mutex<BTreeMap<String, Arc<Camera>>>,
}

impl Cameras {
    pub(crate) fn get(&self, id: &str) -> Option<Arc<Camera>> {
        self.cameras.lock().unwrap_or_else(|p| p.into_inner()).get(id).cloned()
    }

    /// Starts pulling `spec`; an id already taken is refused.
    pub fn add(&self, app: &Arc<App>, spec: CameraSpec) -> Result<CameraStatus, ApiError> {
        self.add_owning(app, spec, None)
    }

    /// As [`Cameras::add`], for a camera that plays `owned_file` and deletes it when removed
    /// (also when it cannot be added).
    pub(crate) fn add_owning(&self, app: &Arc<App>, spec: CameraSpec, owned_file: Option<PathBuf>) -> Result<CameraStatus, ApiError> {
        self.add_with(app, spec, owned_file, None)
    }

    /// Runs a pushed camera of the cluster on the frames of `feed`.
    pub(crate) fn add_pushed(&self, app: &Arc<App>, spec: CameraSpec, feed: crate::pushed::Feed) -> Result<CameraStatus, ApiError> {
        self.add_with(app, spec, None, Some(feed))
    }

    fn add_with(&self, app: &Arc<App>, spec: CameraSpec, owned_file: Option<PathBuf>, feed: Option<crate::pushed::Feed>) -> Result<CameraStatus, ApiError> {
        let remove_file = |owned_file: &Option<PathBuf>| {
            if let Some(path) = owned_file {
                let _ = std::fs::remove_file(path);
            }
        };
        if let Err(e) = spec.check() {
            remove_file(&owned_file);
            return Err(ApiError::bad_request(e));
        }
        if spec.push && feed.is_none() {
            return Err(ApiError::bad_request(format!(
                "camera {:?} is pushed: its frames come through NATS (darf.v1.frames.{}), so it needs a cluster (darf-server --nats)",
                spec.id, spec.id
            )));
        }
        let mut cameras = self.cameras.lock().unwrap_or_else(|p| p.into_inner());
        if cameras.contains_key(&spec.id) {
            remove_file(&owned_file);
            return Err(ApiError::new(StatusCode::CONFLICT, "conflict", format!("camera {:?} is already registered", spec.id)));
        }
        let status = CameraStatus::new(spec.clone(), CameraState::Starting);
        let camera = Arc::new(Camera {
            id: spec.id.clone(),
            status: Mutex::new(status.clone()),
            stop: Arc::new(AtomicBool::new(false)),
            results: broadcast::channel(SUBSCRIBER_BACKLOG).0,
            live: watch::channel(None).0,
            thread: Mutex::new(None),
            owned_file: owned_file.clone(),
        });
        let record_to = RecordTo { jsonl: spec.jsonl.clone(), mcap: spec.mcap.clone(), ttc_warning_s: app.config.tracker.ttc_warning_s };
        let recording = match Recording::start(&spec.id, &record_to) {
            Ok(recording) => recording,
            Err(e) => {
                remove_file(&owned_file);
                return Err(ApiError::bad_request(format!("camera {:?}: cannot record: {e}", spec.id)));
            }
        };
        let (thread_app, thread_camera) = (Arc::clone(app), Arc::clone(&camera));
        let handle = std::thread::Builder::new()
            .name(format!("camera-{}", spec.id))
            .spawn(move || match feed {
                Some(feed) => {
                    let runtime = thread_app.runtime.clone();
                    runtime.block_on(crate::pushed::run(thread_app, thread_camera, spec, recording, feed))
                }
                None => pull(thread_app, thread_camera, spec, recording),
            })
            .map_err(|e| {
                remove_file(&owned_file);
                ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", format!("cannot start the camera's thread: {e}"))
            })?;
        *camera.thread.lock().unwrap_or_else(|p| p.into_inner()) = Some(handle);
        cameras.insert(status.spec.id.clone(), camera);
        Ok(status)
    }

    /// Stops a camera and frees what it held; `false` if there was none.
    pub fn remove(&self, id: &str) -> bool {
        let camera = self.cameras.lock().unwrap_or_else(|p| p.into_inner()).remove(id);
        let Some(camera) = camera else { return false };
        camera.stop.store(true, Ordering::SeqCst);
        if let Some(handle) = camera.thread.lock().unwrap_or_else(|p| p.into_inner()).take() {
            let _ = handle.join();
        }
        if let Some(path) = &camera.owned_file {
            if let Err(e) = std::fs::remove_file(path) {
                tracing::warn!(camera = id, "cannot delete the uploaded file {}: {e}", path.display());
            }
        }
        true
    }

    pub fn list(&self) -> Vec<CameraStatus> {
        self.cameras.lock().unwrap_or_else(|p| p.into_inner()).values().map(|c| c.status()).collect()
    }

    /// Stops every camera (at shutdown).
    pub fn stop_all(&self) {
        let ids: Vec<String> = self.cameras.lock().unwrap_or_else(|p| p.into_inner()).keys().cloned().collect();
        for id in ids {
            self.remove(&id);
        }
    }
}

/// The camera's thread: open, read, hand frames over, reopen, until stopped.
fn pull(app: Arc<App>, camera: Arc<Camera>, spec: CameraSpec, recording: Option<Recording>) {
    let source = app.scheduler.register();
    let schedule = Arc::new(Mutex::new(darf_core::schedule::Scheduler::new(&app.config.schedule, &app.config.tracker)));
    let name = format!("camera-{}", spec.id);
    // Results come back in order on a task of the runtime, which publishes them at once.
    type Reply = (u64, Arc<RgbImage>, oneshot::Receiver<Result<darf_core::FrameResult, FrameError>>);
    let (replies, mut in_order) = mpsc::unbounded_channel::<Reply>();
    let publisher = {
        let mut delivery = Delivery::new(Arc::clone(&camera), recording);
        app.runtime.spawn(async move {
            while let Some((index, picture, reply)) = in_order.recv().await {
                // Replaced by a newer frame while it waited: counted when it was dropped.
                let Ok(outcome) = reply.await else { continue };
                delivery.deliver(index, Some(picture), outcome);
            }
            delivery.finish().await;
        })
    };
    let calibration = spec.calibration();
    let epoch = Instant::now();
    let mut index = 0u64;
    let mut backoff = FIRST_BACKOFF;
    let stopped = || camera.stop.load(Ordering::SeqCst);
    // An upload is a recording, not a live camera: every frame is processed, as fast as the
    // workers go, on the video's own clock.
    let every_frame = camera.owned_file.is_some();
    // The video clock where the current play started, and the latest frame's time on it.
    let (mut clock_base, mut clock) = (0.0f64, 0.0f64);
    let mut finished = false;
    // An upload plays for whoever sent it: it starts once someone watches, or after a while.
    if every_frame {
        let deadline = Instant::now() + UPLOAD_WAITS_FOR_VIEWER;
        while !stopped() && Instant::now() < deadline && camera.live.receiver_count() == 0 && camera.results.receiver_count() == 0 {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    while !stopped() {
        let options = VideoOptions { timeout: app.settings.io_timeout, stop: Arc::clone(&camera.stop) };
        let reader = match VideoReader::open(&spec.uri, options) {
            Ok(reader) => reader,
            Err(e) => {
                let detail = e.to_string();
                // Bytes FFmpeg cannot read will not become readable: give up on them.
                let permanent = detail.contains("not a video") || detail.contains("no video stream") || detail.contains("no decoder");
                camera.update(|s| {
                    s.state = if permanent { CameraState::Failed } else { CameraState::Reconnecting };
                    s.last_error = Some(detail);
                });
                if permanent {
                    break;
                }
                sleep_unless_stopped(&camera.stop, backoff);
                backoff = (backoff * 2).min(MAX_BACKOFF);
                camera.update(|s| s.reconnects += 1);
                continue;
            }
        };
        camera.update(|s| s.state = CameraState::Running);
        backoff = FIRST_BACKOFF;
        let opened = Instant::now();
        let mut broke_off = None;
        for item in reader {
            if stopped() {
                break;
            }
            let frame = match item {
                Ok(VideoItem::Frame(frame)) => frame,
                Ok(VideoItem::Failed { error, .. }) => {
                    camera.update(|s| s.errors += 1);
                    tracing::debug!(camera = %spec.id, "frame skipped: {error}");
                    continue;
                }
                Err(e) => {
                    broke_off = Some(e.to_string());
                    break;
                }
            };
            // A source plays at its own pace, as a camera sends it: a file (or a recording over
            // HTTP) is held back to its timestamps; a live stream's frames are due as they come.
            let video_s = frame.timestamp_ms.max(0.0) / 1e3;
            if !every_frame {
                sleep_unless_stopped(&camera.stop, (opened + Duration::from_secs_f64(video_s)).saturating_duration_since(Instant::now()));
            }
            clock = if every_frame { clock_base + video_s } else { epoch.elapsed().as_secs_f64() };
            let (reply, result) = oneshot::channel();
            let picture = Arc::new(frame.image);
            let job = Job {
                frame: JobFrame::Decoded(Arc::clone(&picture)),
                index,
                source_name: name.clone(),
                options: Default::default(),
                reply,
                // The camera's clock runs on across reconnects and loops.
                schedule: Some((Arc::clone(&schedule), clock)),
                camera: calibration,
                queued: Queued::new(&app.metrics.queue_depth),
                enqueued_at: Instant::now(),
            };
            let frame_index = index;
            index += 1;
            if every_frame {
                if submit_waiting(&app, source.id, job, &camera.stop).is_err() {
                    break;
                }
                let _ = replies.send((frame_index, picture, result));
                continue;
            }
            match app.scheduler.submit_replacing(source.id, job, 1) {
                Ok(Some(_older)) => {
                    camera.update(|s| s.dropped += 1);
                    app.metrics.frames_dropped.inc();
                }
                Ok(None) => {}
                Err(_) => {
                    camera.stop();
                    break;
                }
            }
            let _ = replies.send((frame_index, picture, result));
        }
        if stopped() {
            break;
        }
        // A loop starts a frame's time after the last frame.
        clock_base = clock + 1.0 / 30.0;
        match broke_off {
            Some(e) => {
                camera.update(|s| {
                    s.state = CameraState::Reconnecting;
                    s.last_error = Some(e);
                    s.reconnects += 1;
                });
                sleep_unless_stopped(&camera.stop, backoff);
                backoff = (backoff * 2).min(MAX_BACKOFF);
            }
            None if spec.is_file() && spec.looped => {}
            None if spec.is_file() => {
                finished = true;
                break;
            }
            // A stream that ended is reopened.
            None => {
                camera.update(|s| {
                    s.state = CameraState::Reconnecting;
                    s.last_error = Some("the stream ended".into());
                    s.reconnects += 1;
                });
                sleep_unless_stopped(&camera.stop, backoff);
            }
        }
    }
    drop(replies);
    // The publisher ends once the last result is out; the source's place in the scheduler is
    // kept until then, as giving it up drops the frames still waiting.
    let _ = app.runtime.block_on(publisher);
    drop(source);
    // Finished once its last result is out (and recorded).
    if finished {
        camera.update(|s| s.state = CameraState::Finished);
    }
}

/// What a camera does with each frame's outcome, in frame order: counts it, records it, shows
/// its picture to the viewer and sends its message to the subscribers.
pub(crate) struct Delivery {
    camera: Arc<Camera>,
    recording: Option<Recording>,
    /// When the last few results came, for the camera's frames per second.
    recent: std::collections::VecDeque<Instant>,
}

impl Delivery {
    pub(crate) fn new(camera: Arc<Camera>, recording: Option<Recording>) -> Self {
        Delivery { camera, recording, recent: Default::default() }
    }

    /// The frame's message (a result, or an error naming frame `index`), as the subscribers get it.
    pub(crate) fn deliver(&mut self, index: u64, picture: Option<Arc<RgbImage>>, outcome: Result<darf_core::FrameResult, FrameError>) -> serde_json::Value {
        let (camera, id) = (&self.camera, &self.camera.id);
        let mut shown = None;
        let message = match outcome {
            Ok(result) => {
                let now = Instant::now();
                self.recent.push_back(now);
                while self.recent.front().is_some_and(|t| now.duration_since(*t) > Duration::from_secs(3)) {
                    self.recent.pop_front();
                }
                let span = self.recent.front().map_or(0.0, |t| now.duration_since(*t).as_secs_f64());
                let fps = if self.recent.len() > 1 && span > 0.0 { (self.recent.len() - 1) as f64 / span } else { 0.0 };
                let timings = result.timings_ms;
                camera.update(|s| {
                    s.frames += 1;
                    s.fps = fps;
                    s.timings_ms = Some(timings);
                });
                if let (Some(recording), Some(picture)) = (&mut self.recording, &picture) {
                    recording.frame(Arc::clone(picture), &result);
                }
                shown = picture;
                serde_json::json!({ "type": "result", "camera_id": id, "result": result })
            }
            Err(e) => {
                camera.update(|s| s.errors += 1);
                let body = e.body();
                if let Some(recording) = &mut self.recording {
                    recording.failed(FailedFrame { index, timestamp_ms: None, source: id.clone(), error: body.detail.clone() });
                }
                serde_json::json!({ "type": "error", "camera_id": id, "frame": index, "error": body.error, "detail": body.detail })
            }
        };
        let text: Arc<str> = Arc::from(message.to_string());
        if let Some(picture) = shown {
            camera.live.send_replace(Some(Arc::new(LiveFrame::new(picture, Arc::clone(&text)))));
        }
        let _ = camera.results.send(text);
        message
    }

    /// Closes the recording, once the last result is in it.
    pub(crate) async fn finish(self) {
        if let Some(recording) = self.recording {
            let _ = tokio::task::spawn_blocking(move || recording.finish()).await;
        }
    }
}

/// Hands `job` over, waiting while the camera's queue is full; an error once the workers
/// have stopped or the camera is removed.
fn submit_waiting(app: &App, source: crate::workers::SourceId, mut job: Job, stop: &AtomicBool) -> Result<(), ()> {
    loop {
        match app.scheduler.submit(source, job, 2) {
            Ok(()) => return Ok(()),
            Err((crate::workers::SubmitError::Full, back)) if !stop.load(Ordering::SeqCst) => {
                job = back;
                std::thread::sleep(Duration::from_millis(5));
            }
            Err(_) => {
                stop.store(true, Ordering::SeqCst);
                return Err(());
            }
        }
    }
}

fn sleep_unless_stopped(stop: &AtomicBool, total: Duration) {
    let end = Instant::now() + total;
    while !stop.load(Ordering::SeqCst) {
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break;
        }
        std::thread::sleep(left.min(Duration::from_millis(50)));
    }
}

pub async fn create(State(app): State<Arc<App>>, body: Result<Json<CameraSpec>, axum::extract::rejection::JsonRejection>) -> Response {
    let spec = match body {
        Ok(Json(spec)) => spec,
        Err(e) => return ApiError::bad_request(format!("expected {{\"id\", \"uri\", \"loop\"}}: {}", e.body_text())).into_response(),
    };
    if app.shutdown.is_cancelled() {
        return ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "shutting_down", "the server is shutting down").into_response();
    }
    // In a cluster the camera is stored for all nodes; one of them claims it.
    if let Some(cluster) = app.cluster.get() {
        return match cluster.register(&spec).await {
            Ok(()) => (StatusCode::CREATED, Json(CameraStatus::new(spec, CameraState::Unowned))).into_response(),
            Err(e) => e.into_response(),
        };
    }
    match app.cameras.add(&app, spec) {
        Ok(status) => (StatusCode::CREATED, Json(status)).into_response(),
        Err(e) => e.into_response(),
    }
}

pub async fn list(State(app): State<Arc<App>>) -> Response {
    match app.cluster.get() {
        Some(cluster) => match cluster.list(&app).await {
            Ok(list) => Json(list).into_response(),
            Err(e) => e.into_response(),
        },
        None => Json(app.cameras.list()).into_response(),
    }
}

pub async fn show(State(app): State<Arc<App>>, Path(id): Path<String>) -> Response {
    if let Some(cluster) = app.cluster.get() {
        return match cluster.show(&app, &id).await {
            Ok(Some(status)) => Json(status).into_response(),
            Ok(None) => no_camera(&id).into_response(),
            Err(e) => e.into_response(),
        };
    }
    match app.cameras.get(&id) {
        Some(camera) => Json(camera.status()).into_response(),
        None => no_camera(&id).into_response(),
    }
}

pub async fn delete(State(app): State<Arc<App>>, Path(id): Path<String>) -> Response {
    if let Some(cluster) = app.cluster.get() {
        return match cluster.unregister(&id).await {
            Ok(true) => StatusCode::NO_CONTENT.into_response(),
            Ok(false) => no_camera(&id).into_response(),
            Err(e) => e.into_response(),
        };
    }
    let removed = tokio::task::spawn_blocking(move || app.cameras.remove(&id).then_some(()).ok_or(id)).await;
    match removed {
        Ok(Ok(())) => StatusCode::NO_CONTENT.into_response(),
        Ok(Err(id)) => no_camera(&id).into_response(),
        Err(e) => ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", format!("removing the camera failed: {e}")).into_response(),
    }
}

/// `GET /v1/cameras/{id}/results`: the camera's results as they come, one JSON text message
/// each; a subscriber too slow for the camera misses results rather than holding it up.
pub async fn results(State(app): State<Arc<App>>, Path(id): Path<String>, ws: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>) -> Response {
    let Some(camera) = app.cameras.get(&id) else { return no_camera(&id).into_response() };
    let ws = match ws {
        Ok(ws) => ws,
        Err(e) => return ApiError::new(e.status(), "not_websocket", format!("results need a WebSocket upgrade: {}", e.body_text())).into_response(),
    };
    let mut results = camera.results.subscribe();
    let (io_timeout, shutdown, tracker) = (app.settings.io_timeout, app.shutdown.clone(), app.streams.clone());
    ws.on_upgrade(move |mut socket| {
        tracker.track_future(async move {
            loop {
                let message = tokio::select! {
                    _ = shutdown.cancelled() => break,
                    m = results.recv() => m,
                };
                let text = match message {
                    Ok(text) => text.to_string(),
                    Err(broadcast::error::RecvError::Lagged(n)) => serde_json::json!({ "type": "missed", "results": n }).to_string(),
                    Err(broadcast::error::RecvError::Closed) => break,
                };
                match tokio::time::timeout(io_timeout, socket.send(Message::Text(text.into()))).await {
                    Ok(Ok(())) => {}
                    _ => return,
                }
            }
            let _ = socket.send(Message::Close(None)).await;
        })
    })
}

pub(crate) fn no_camera(id: &str) -> ApiError {
    ApiError::new(StatusCode::NOT_FOUND, "not_found", format!("no camera {id:?}"))
}
