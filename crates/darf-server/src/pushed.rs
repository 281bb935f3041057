//! Cameras whose frames are pushed to the cluster: a producer that cannot be pulled from (an
//! edge box on a vehicle) publishes each frame, JPEG or PNG bytes, on
//! `darf.v1.frames.<camera_id>`, with its capture time in milliseconds in the header
//! `Darf-Timestamp-Ms` (without it, the time the broker stored the frame).
//!
//! The frames wait in the JetStream stream `DARF_FRAMES` until the camera's owner has published
//! their results: the owner reads them through the camera's durable consumer and acknowledges
//! each frame only once JetStream has stored its result. A node that dies leaves its frames
//! unacknowledged; the next owner starts the consumer again after the last acknowledged one, so
//! no pushed frame is lost. A frame processed twice (its result stored, the node gone before its
//! acknowledgement) gets the same message id, `<camera>:push:<frame>` with the frame's stream
//! sequence, and the stream stores its result once.

use std::sync::Arc;
use std::time::{Duration, Instant};

use async_nats::jetstream::{self, consumer};
use darf_core::schedule::Scheduler;
use futures_util::StreamExt;
use tokio::sync::oneshot;

use crate::cameras::{Camera, CameraSpec, CameraState, Delivery};
use crate::cluster::{ClusterMetrics, Tag};
use crate::error::{FrameError, ServerError};
use crate::metrics::Queued;
use crate::recording::Recording;
use crate::workers::{FrameLimits, Job, JobFrame, SubmitError};
use crate::App;

pub const FRAMES_STREAM: &str = "DARF_FRAMES";
/// The header of a frame's capture time, ms.
pub const TIMESTAMP_HEADER: &str = "Darf-Timestamp-Ms";
/// Frames wait this long for an owner.
const FRAMES_MAX_AGE: Duration = Duration::from_secs(600);
/// A frame handed to a node that neither acknowledges it nor dies is sent again after this.
const ACK_WAIT: Duration = Duration::from_secs(30);
/// Frames a node holds unacknowledged at once: one, so that the frames come in order even
/// where one is sent again, and the next owner redoes at most one.
const MAX_IN_FLIGHT: i64 = 1;
/// A camera that has had no frame this long asks whether frames are held back from it.
const IDLE_CHECK: Duration = Duration::from_secs(2);
/// The consumer's heartbeat, by which a broken connection is noticed.
const HEARTBEAT: Duration = Duration::from_secs(2);
/// Results kept after their frame, to publish again rather than redo a frame that comes again
/// (its acknowledgement or its result's publish lost): redone, it would come out of time order.
const KEPT_RESULTS: usize = 64;
/// How long the camera waits for a frame before it checks whether it was stopped.
const FRAME_WAIT: Duration = Duration::from_millis(500);

/// The subject a camera's frames are pushed on.
pub fn subject(camera_id: &str) -> String {
    format!("darf.v1.frames.{camera_id}")
}

/// Creates the frames stream where it is missing.
pub(crate) async fn create_stream(js: &jetstream::Context) -> Result<jetstream::stream::Stream, ServerError> {
    js.get_or_create_stream(jetstream::stream::Config {
        name: FRAMES_STREAM.to_owned(),
        subjects: vec!["darf.v1.frames.>".to_owned()],
        max_age: FRAMES_MAX_AGE,
        storage: jetstream::stream::StorageType::File,
        ..Default::default()
    })
    .await
    .map_err(|e| crate::cluster::nats_error("the frames stream", e))
}

/// What the owner of a pushed camera needs from the cluster.
pub(crate) struct Feed {
    pub js: jetstream::Context,
    pub tag: Tag,
    pub metrics: ClusterMetrics,
}

fn consumer_name(camera_id: &str) -> String {
    format!("darf_frames_{camera_id}")
}

/// Whether the camera's consumer holds frames that have not come: some wait, or one was sent
/// and not acknowledged (a pull or an acknowledgement lost while the broker restarted).
async fn frames_held(js: &jetstream::Context, camera_id: &str) -> bool {
    let Ok(stream) = js.get_stream(FRAMES_STREAM).await else { return false };
    match stream.consumer_info(consumer_name(camera_id)).await {
        Ok(info) => info.num_pending > 0 || info.num_ack_pending > 0,
        Err(_) => true,
    }
}

/// The camera's consumer, started after the last frame an owner acknowledged: what a node that
/// died had taken and not finished comes again at once, in order.
async fn consumer_from_last_ack(js: &jetstream::Context, camera_id: &str) -> Result<consumer::Consumer<consumer::pull::Config>, ServerError> {
    let stream = create_stream(js).await?;
    let name = consumer_name(camera_id);
    let start = match stream.consumer_info(&name).await {
        Ok(info) => {
            let next = info.ack_floor.stream_sequence + 1;
            stream.delete_consumer(&name).await.map_err(|e| crate::cluster::nats_error("the frames consumer", e))?;
            Some(next)
        }
        Err(_) => None,
    };
    stream
        .create_consumer(consumer::pull::Config {
            durable_name: Some(name),
            filter_subject: subject(camera_id),
            deliver_policy: match start {
                Some(start_sequence) => consumer::DeliverPolicy::ByStartSequence { start_sequence },
                None => consumer::DeliverPolicy::All,
            },
            ack_policy: consumer::AckPolicy::Explicit,
            ack_wait: ACK_WAIT,
            max_ack_pending: MAX_IN_FLIGHT,
            ..Default::default()
        })
        .await
        .map_err(|e| crate::cluster::nats_error("the frames consumer", e))
}

/// The camera's thread, on the runtime: frames from the consumer, one at a time through the
/// workers, each result stored before its frame is acknowledged.
pub(crate) async fn run(app: Arc<App>, camera: Arc<Camera>, spec: CameraSpec, recording: Option<Recording>, feed: Feed) {
    let id = spec.id.clone();
    let source = app.scheduler.register();
    let schedule = Arc::new(std::sync::Mutex::new(Scheduler::new(&app.config.schedule, &app.config.tracker)));
    let limits = FrameLimits { max_pixels: app.settings.max_pixels, max_decode_bytes: app.settings.max_decode_bytes };
    let name = format!("camera-{id}");
    let mut delivery = Delivery::new(Arc::clone(&camera), recording);
    let calibration = spec.calibration();
    let results = crate::cluster::results_subject(&id);
    let mut consumer = None;
    let mut kept: std::collections::BTreeMap<u64, serde_json::Value> = Default::default();
    while !camera.stopped() {
        let frames = match &consumer {
            Some(c) => c,
            None => match consumer_from_last_ack(&feed.js, &id).await {
                Ok(c) => {
                    camera.update(|s| s.state = CameraState::Running);
                    consumer.insert(c)
                }
                Err(e) => {
                    camera.update(|s| {
                        s.state = CameraState::Reconnecting;
                        s.last_error = Some(e.to_string());
                    });
                    tokio::time::sleep(FRAME_WAIT).await;
                    continue;
                }
            },
        };
        let mut messages = match frames.stream().max_messages_per_batch(1).heartbeat(HEARTBEAT).messages().await {
            Ok(messages) => messages,
            Err(e) => {
                tracing::warn!(camera = id, "cannot read pushed frames: {e}");
                consumer = None;
                tokio::time::sleep(FRAME_WAIT).await;
                continue;
            }
        };
        let mut idle_since = Instant::now();
        while !camera.stopped() {
            let message = match tokio::time::timeout(FRAME_WAIT, messages.next()).await {
                // Nothing new: look whether the camera was stopped, and whether frames are held
                // back from it.
                Err(_) if idle_since.elapsed() >= IDLE_CHECK => {
                    if frames_held(&feed.js, &id).await {
                        tracing::info!(camera = id, "pushed frames are held back: reading them afresh");
                        break;
                    }
                    idle_since = Instant::now();
                    continue;
                }
                Err(_) => continue,
                Ok(Some(Ok(m))) => m,
                Ok(Some(Err(e))) => {
                    tracing::warn!(camera = id, "reading pushed frames broke off: {e}");
                    break;
                }
                Ok(None) => break,
            };
            idle_since = Instant::now();
            let Ok(info) = message.info() else { continue };
            let (seq, stored_s) = (info.stream_sequence, info.published.unix_timestamp_nanos() as f64 / 1e9);
            let header = message.headers.as_ref().and_then(|h| h.get(TIMESTAMP_HEADER)).map(|v| v.as_str().to_owned());
            let result = match kept.get(&seq) {
                Some(result) => result.clone(),
                None => {
                    let outcome = process(&app, &schedule, source.id, &name, limits, message.payload.clone(), seq, header, stored_s, calibration).await;
                    let (picture, outcome) = match outcome {
                        Ok(Some((picture, result))) => (Some(picture), Ok(result)),
                        // Not processed: the frame stays unacknowledged, and the camera's next
                        // owner does it.
                        Ok(None) => {
                            if let Err(e) = message.ack_with(jetstream::AckKind::Nak(None)).await {
                                tracing::debug!(camera = id, frame = seq, "cannot hand a pushed frame back: {e}");
                            }
                            camera.stop();
                            break;
                        }
                        Err(e) => (None, Err(e)),
                    };
                    let result = delivery.deliver(seq, picture, outcome);
                    kept.insert(seq, result.clone());
                    while kept.len() > KEPT_RESULTS {
                        kept.pop_first();
                    }
                    result
                }
            };
            // The frame is done once its result is stored; until then it stays the cluster's.
            if feed.publish(&results, &format!("{id}:push:{seq}"), result).await {
                if let Err(e) = message.ack().await {
                    tracing::warn!(camera = id, frame = seq, "cannot acknowledge a pushed frame (it comes again): {e}");
                }
            } else {
                break;
            }
        }
        // Started afresh after the last frame acknowledged, so none is skipped.
        consumer = None;
    }
    delivery.finish().await;
    drop(source);
}

/// One pushed frame: decoded within the server's limits, timed by its header (or by when it was
/// stored), run through the workers on the camera's schedule. `None` where the workers no longer
/// take frames (the server is shutting down): the frame is the next owner's, not an error.
#[allow(clippy::too_many_arguments)]
async fn process(
    app: &Arc<App>,
    schedule: &crate::workers::StreamSchedule,
    source: crate::workers::SourceId,
    name: &str,
    limits: FrameLimits,
    bytes: bytes::Bytes,
    seq: u64,
    header: Option<String>,
    stored_s: f64,
    camera: Option<darf_core::ranging::camera::Camera>,
) -> Result<Option<(Arc<image::RgbImage>, darf_core::FrameResult)>, FrameError> {
    let t = match header {
        None => stored_s,
        Some(text) => match text.trim().parse::<f64>() {
            Ok(ms) if ms.is_finite() => ms / 1e3,
            _ => return Err(FrameError::BadTimestamp(format!("{name}: frame {seq}: {TIMESTAMP_HEADER} {text:?} is not a number of milliseconds"))),
        },
    };
    let decode_name = name.to_owned();
    let picture = tokio::task::spawn_blocking(move || crate::workers::decode_frame(&bytes, &decode_name, limits))
        .await
        .map_err(|e| FrameError::Internal(format!("{name}: decoding failed: {e}")))??;
    let picture = Arc::new(picture);
    loop {
        let (reply, result) = oneshot::channel();
        let job = Job {
            frame: JobFrame::Decoded(Arc::clone(&picture)),
            index: seq,
            source_name: name.to_owned(),
            options: Default::default(),
            reply,
            schedule: Some((Arc::clone(schedule), t)),
            camera,
            queued: Queued::new(&app.metrics.queue_depth),
            enqueued_at: Instant::now(),
        };
        match app.scheduler.submit(source, job, 2) {
            Ok(()) => {
                let result = result.await.map_err(|_| FrameError::Internal(format!("{name}: frame {seq}: the workers stopped")))??;
                return Ok(Some((picture, result)));
            }
            Err((SubmitError::Full, _)) => tokio::time::sleep(Duration::from_millis(5)).await,
            Err((SubmitError::Closed, _)) => return Ok(None),
        }
    }
}
