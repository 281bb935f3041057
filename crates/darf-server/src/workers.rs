//! Inference off the async runtime: dedicated threads, each owning a [`Pipeline`], take frames
//! from a round-robin [`Scheduler`] so every stream and the HTTP endpoint get their turn. A
//! stream's frame comes with the stream's own schedule ([`StreamSchedule`]): what runs on it,
//! and its tracker.

use std::collections::{HashMap, VecDeque};
use std::io::Cursor;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Instant;

use axum::body::Bytes;
use darf_core::{Config, FrameOptions, FrameResult, Pipeline};
use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader, RgbImage};
use tokio::sync::oneshot;

use crate::error::{FrameError, ServerError};
use crate::metrics::{Metrics, Queued};

/// A stream's schedule, shared with the worker that has its frame: a stream has one frame at a
/// worker at a time, so the lock is never contended.
pub type StreamSchedule = Arc<Mutex<darf_core::schedule::Scheduler>>;

/// Who a frame is for; each source gets one turn per round.
pub type SourceId = u64;

/// All HTTP requests share one source: together they get the share of one stream.
pub const HTTP_SOURCE: SourceId = 0;

/// A frame as it reaches a worker.
pub enum JobFrame {
    /// JPEG or PNG bytes from a client, decoded by the worker within its limits.
    Encoded(Bytes),
    /// A picture the server decoded itself (a camera it pulls).
    Decoded(Arc<RgbImage>),
}

/// One frame to process, with the channel its result goes back on.
pub struct Job {
    pub frame: JobFrame,
    pub index: u64,
    pub source_name: String,
    pub options: FrameOptions,
    pub reply: oneshot::Sender<Result<FrameResult, FrameError>>,
    /// A stream's schedule (which tracks it) and the frame's time on the stream's clock,
    /// seconds; `None` for a single frame.
    pub schedule: Option<(StreamSchedule, f64)>,
    /// The source's own calibration, for this frame in place of the server's.
    pub camera: Option<darf_core::ranging::camera::Camera>,
    /// Keeps the frame counted as waiting until a worker takes it.
    pub queued: Queued,
    pub enqueued_at: Instant,
}

/// Why a frame was not queued.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SubmitError {
    /// The source already has as many frames waiting as it may.
    Full,
    /// The server is shutting down.
    Closed,
}

#[derive(Default)]
struct Queues {
    waiting: HashMap<SourceId, VecDeque<Job>>,
    /// Sources with a frame waiting, in the order they get their next turn.
    turns: VecDeque<SourceId>,
    closed: bool,
}

/// Per-source queues served in turn; workers block on it.
pub struct Scheduler {
    queues: Mutex<Queues>,
    ready: Condvar,
    next_source: AtomicU64,
}

impl Default for Scheduler {
    fn default() -> Self {
        Scheduler { queues: Mutex::default(), ready: Condvar::new(), next_source: AtomicU64::new(HTTP_SOURCE + 1) }
    }
}

impl Scheduler {
    /// A queue holds plain data, so a worker that panicked while holding the lock left it
    /// consistent: keep serving instead of propagating the poison.
    fn lock(&self) -> MutexGuard<'_, Queues> {
        self.queues.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// A new source (one per stream); its waiting frames are discarded when the handle drops.
    pub fn register(self: &Arc<Self>) -> SourceHandle {
        SourceHandle { id: self.next_source.fetch_add(1, Ordering::Relaxed), scheduler: Arc::clone(self) }
    }

    /// Queues a frame for `source`, refusing it when `capacity` frames already wait.
    pub fn submit(&self, source: SourceId, job: Job, capacity: usize) -> Result<(), (SubmitError, Job)> {
        let mut q = self.lock();
        if q.closed {
            return Err((SubmitError::Closed, job));
        }
        let queue = q.waiting.entry(source).or_default();
        if queue.len() >= capacity {
            return Err((SubmitError::Full, job));
        }
        queue.push_back(job);
        if queue.len() == 1 {
            q.turns.push_back(source);
        }
        drop(q);
        self.ready.notify_one();
        Ok(())
    }

    /// Queues a frame for a real-time `source` that may have `capacity` waiting: where it is
    /// full, the oldest waiting frame makes room and is returned (its requester sees it dropped).
    pub fn submit_replacing(&self, source: SourceId, job: Job, capacity: usize) -> Result<Option<Job>, (SubmitError, Job)> {
        let mut q = self.lock();
        if q.closed {
            return Err((SubmitError::Closed, job));
        }
        let queue = q.waiting.entry(source).or_default();
        let dropped = if queue.len() >= capacity.max(1) { queue.pop_front() } else { None };
        queue.push_back(job);
        if queue.len() == 1 && dropped.is_none() {
            q.turns.push_back(source);
        }
        drop(q);
        self.ready.notify_one();
        Ok(dropped)
    }

    /// The next frame in round-robin order, skipping those whose requester has gone; `None`
    /// once the scheduler is closed and drained.
    pub fn next(&self) -> Option<Job> {
        let mut q = self.lock();
        loop {
            while let Some(source) = q.turns.pop_front() {
                let Some(queue) = q.waiting.get_mut(&source) else { continue };
                let Some(job) = queue.pop_front() else { continue };
                if !queue.is_empty() {
                    q.turns.push_back(source);
                } else if source != HTTP_SOURCE {
                    q.waiting.remove(&source);
                }
                if job.reply.is_closed() {
                    continue;
                }
                return Some(job);
            }
            if q.closed {
                return None;
            }
            q = self.ready.wait(q).unwrap_or_else(|poisoned| poisoned.into_inner());
        }
    }

    /// Stops accepting frames; workers finish what is queued, then exit.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    fn forget(&self, source: SourceId) {
        let mut q = self.lock();
        q.waiting.remove(&source);
        q.turns.retain(|s| *s != source);
    }
}

/// A stream's place in the scheduler.
pub struct SourceHandle {
    pub id: SourceId,
    scheduler: Arc<Scheduler>,
}

impl Drop for SourceHandle {
    fn drop(&mut self) {
        self.scheduler.forget(self.id);
    }
}

/// Limits a worker checks before decoding.
#[derive(Debug, Clone, Copy)]
pub struct FrameLimits {
    pub max_pixels: u64,
    /// Memory decoding one frame may take, bytes (see [`decode_frame`]).
    pub max_decode_bytes: u64,
}

/// Decodes a JPEG or PNG frame within `limits`, judged from its header before any pixel is
/// decoded: a small file can claim a huge or deep picture (an 8000×8000 PNG compresses to
/// 186 kB). The cost counted is the decoded buffer at the file's own bytes per pixel, once more
/// for the decoder's working copy, and the RGB copy the pipeline takes; the decoder's own
/// allocations are capped at the same budget.
pub(crate) fn decode_frame(bytes: &[u8], source_name: &str, limits: FrameLimits) -> Result<RgbImage, FrameError> {
    let bad = |detail: String| FrameError::BadImage(format!("{source_name}: {detail}"));
    let format = image::guess_format(bytes).map_err(|_| bad("not an image (unrecognised bytes; send JPEG or PNG)".into()))?;
    if !matches!(format, ImageFormat::Jpeg | ImageFormat::Png) {
        return Err(bad(format!("only JPEG and PNG frames are accepted, not {format:?}")));
    }
    if format == ImageFormat::Jpeg && !darf_core::input::jpeg_is_complete(bytes) {
        return Err(bad(format!("truncated JPEG ({} bytes, no end-of-image marker)", bytes.len())));
    }
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    let mut decode_limits = image::Limits::default();
    decode_limits.max_alloc = Some(limits.max_decode_bytes);
    reader.limits(decode_limits);
    let too_large = |what: String| {
        FrameError::TooLarge(format!("{what}, more than the {} bytes this server decodes a frame in (--max-decode-bytes)", limits.max_decode_bytes))
    };
    let decoder = reader.into_decoder().map_err(|e| match e {
        image::ImageError::Limits(_) => too_large("its header alone".into()),
        e => bad(format!("cannot decode: {e}")),
    })?;
    let (w, h) = decoder.dimensions();
    let pixels = u64::from(w) * u64::from(h);
    if pixels > limits.max_pixels {
        return Err(FrameError::TooLarge(format!(
            "image is {w}×{h} = {pixels} pixels, more than the {} this server accepts (--max-pixels)",
            limits.max_pixels
        )));
    }
    let color = decoder.color_type();
    let rgb_copy = if color == image::ColorType::Rgb8 { 0 } else { pixels * 3 };
    let cost = decoder.total_bytes().saturating_mul(2).saturating_add(rgb_copy);
    if cost > limits.max_decode_bytes {
        return Err(too_large(format!("a {w}×{h} {color:?} image takes {cost} bytes to decode")));
    }
    let image = DynamicImage::from_decoder(decoder).map_err(|e| match e {
        image::ImageError::Limits(_) => too_large(format!("decoding the {w}×{h} {color:?} image took")),
        e => bad(format!("cannot decode: {e}")),
    })?;
    if image.width() == 0 || image.height() == 0 {
        return Err(bad(format!("image is {}×{}", image.width(), image.height())));
    }
    Ok(image.into_rgb8())
}

/// The worker threads, started with their models loaded.
pub struct Workers {
    handles: Vec<JoinHandle<()>>,
}

impl Workers {
    /// Starts `count` workers, each loading its own pipeline, and waits until all have loaded.
    pub fn start(
        count: usize,
        config: &Config,
        scheduler: Arc<Scheduler>,
        metrics: Metrics,
        limits: FrameLimits,
    ) -> Result<Workers, ServerError> {
        let (loaded_tx, loaded_rx) = std::sync::mpsc::channel();
        let mut handles = Vec::with_capacity(count);
        for index in 0..count {
            let config = config.clone();
            let scheduler = Arc::clone(&scheduler);
            let metrics = metrics.clone();
            let loaded_tx = loaded_tx.clone();
            let handle = std::thread::Builder::new()
                .name(format!("darf-worker-{index}"))
                .spawn(move || {
                    let pipeline = match Pipeline::new(&config) {
                        Ok(p) => p,
                        Err(e) => {
                            let _ = loaded_tx.send(Err(ServerError::Worker { index, detail: e.to_string() }));
                            return;
                        }
                    };
                    metrics.workers_up.inc();
                    let _ = loaded_tx.send(Ok(()));
                    drop(loaded_tx);
                    work(pipeline, &scheduler, &metrics, limits);
                    metrics.workers_up.dec();
                })
                .map_err(|source| ServerError::Io { context: format!("cannot start worker {index}"), source })?;
            handles.push(handle);
        }
        drop(loaded_tx);
        let workers = Workers { handles };
        for _ in 0..count {
            match loaded_rx.recv() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => {
                    scheduler.close();
                    workers.join();
                    return Err(e);
                }
                Err(_) => {
                    scheduler.close();
                    workers.join();
                    return Err(ServerError::Worker { index: 0, detail: "exited while loading its models".into() });
                }
            }
        }
        Ok(workers)
    }

    /// Waits for every worker to exit (after [`Scheduler::close`]).
    pub fn join(self) {
        for handle in self.handles {
            let _ = handle.join();
        }
    }
}

fn work(mut pipeline: Pipeline, scheduler: &Scheduler, metrics: &Metrics, limits: FrameLimits) {
    while let Some(job) = scheduler.next() {
        let Job { frame, index, source_name, options, reply, queued, enqueued_at, schedule, camera } = job;
        drop(queued);
        metrics.observe_stage("queue", enqueued_at.elapsed().as_secs_f64());
        // A source with its own calibration ranges with it; the server's comes back after.
        let server_camera = camera.map(|own| (pipeline.ranger().camera().cloned(), pipeline.set_camera(Some(own))));
        // A panic inside the pipeline must cost one frame, not the worker.
        let outcome = match &server_camera {
            Some((_, Err(e))) => Err(FrameError::BadOptions(format!("{source_name}: its calibration: {e}"))),
            _ => std::panic::catch_unwind(AssertUnwindSafe(|| {
                process(&mut pipeline, &frame, index, &source_name, &options, schedule.as_ref(), limits, metrics)
            }))
            .unwrap_or_else(|_| Err(FrameError::Internal(format!("the pipeline panicked on {source_name}")))),
        };
        if let Some((saved, _)) = server_camera {
            if let Err(e) = pipeline.set_camera(saved) {
                tracing::error!("cannot restore the server's camera after {source_name}: {e}");
            }
        }
        let _ = reply.send(outcome);
    }
}

fn process(
    pipeline: &mut Pipeline,
    frame: &JobFrame,
    index: u64,
    source_name: &str,
    options: &FrameOptions,
    schedule: Option<&(StreamSchedule, f64)>,
    limits: FrameLimits,
    metrics: &Metrics,
) -> Result<FrameResult, FrameError> {
    let start = Instant::now();
    let decoded;
    let frame = match frame {
        JobFrame::Encoded(bytes) => {
            decoded = decode_frame(bytes, source_name, limits)?;
            &decoded
        }
        JobFrame::Decoded(image) => image.as_ref(),
    };
    metrics.observe_stage("decode", start.elapsed().as_secs_f64());
    let output = match schedule {
        Some((schedule, t)) => {
            // A panic mid-frame leaves a schedule that is still consistent enough to go on with.
            let mut schedule = schedule.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
            pipeline.process_scheduled(frame, index, *t, source_name, options, &mut schedule)
        }
        None => pipeline.process_with(frame, index, source_name, options),
    };
    let output = output.map_err(|e| match e {
        darf_core::Error::Image { .. } => FrameError::BadImage(e.to_string()),
        darf_core::Error::Config(_) => FrameError::BadOptions(e.to_string()),
        darf_core::Error::Timestamp { .. } => FrameError::BadTimestamp(e.to_string()),
        other => FrameError::Internal(other.to_string()),
    })?;
    let t = &output.result.timings_ms;
    for (stage, ms) in
        [("depth", t.depth), ("darf", t.darf), ("detect", t.detect), ("ranging", t.ranging), ("total", t.total)]
    {
        metrics.observe_stage(stage, ms / 1e3);
    }
    Ok(output.result)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(index: u64, gauge: &prometheus::IntGauge) -> (Job, oneshot::Receiver<Result<FrameResult, FrameError>>) {
        let (reply, rx) = oneshot::channel();
        let job = Job {
            frame: JobFrame::Encoded(Bytes::new()),
            index,
            source_name: String::new(),
            options: FrameOptions::default(),
            reply,
            schedule: None,
            camera: None,
            queued: Queued::new(gauge),
            enqueued_at: Instant::now(),
        };
        (job, rx)
    }

    #[test]
    fn sources_take_turns_and_abandoned_frames_are_skipped() {
        let scheduler = Arc::new(Scheduler::default());
        let gauge = prometheus::IntGauge::new("g", "g").unwrap();
        let (a, b) = (scheduler.register(), scheduler.register());
        let mut keep = Vec::new();
        for (source, index) in [(a.id, 1), (a.id, 2), (a.id, 3), (b.id, 10), (HTTP_SOURCE, 20), (HTTP_SOURCE, 21)] {
            let (j, rx) = job(index, &gauge);
            assert!(scheduler.submit(source, j, 8).is_ok());
            keep.push((index, rx));
        }
        assert_eq!(gauge.get(), 6);
        let (j, _) = job(99, &gauge);
        assert_eq!(scheduler.submit(b.id, j, 1).err().map(|(e, _)| e), Some(SubmitError::Full));
        // The requester of frame 21 goes away before a worker gets to it.
        keep.retain(|(i, _)| *i != 21);
        let order: Vec<u64> = std::iter::from_fn(|| {
            if gauge.get() == 0 {
                return None;
            }
            scheduler.next().map(|j| j.index)
        })
        .collect();
        assert_eq!(order, vec![1, 10, 20, 2, 3]);
        assert_eq!(gauge.get(), 0, "every frame left the queue count");
        scheduler.close();
        assert!(scheduler.next().is_none());
        let (j, _) = job(5, &gauge);
        assert_eq!(scheduler.submit(a.id, j, 8).err().map(|(e, _)| e), Some(SubmitError::Closed));
    }
}
