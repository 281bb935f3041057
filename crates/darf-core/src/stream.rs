//! One stream's frames through the pipeline under its schedule, the depth net on its own thread.
//!
//! A depth pass costs more than a frame's detection, so run inline it holds up the frame it
//! falls on and every frame queued behind it. [`StreamPipeline`] runs it beside the frames
//! instead (`schedule.depth_async`): the pass of frame `k` is sent to a depth thread, frames
//! `k`, `k+1`, … go on with the distances their tracks carry, and the map comes in on the first
//! frame `j` whose time is at least `k`'s plus the pass's duration, the frame a camera would be
//! delivering when the pass ended ([`ScheduledDepth::Earlier`]). There it ranges the tracks
//! frame `k` matched (their boxes then, against the map of then), which refreshes each track's
//! size constant and so the distances from `j` on, and it becomes the latest near region.
//!
//! The rule is in stream time, not wall time: a file read faster than real time waits for the
//! pass where a camera would have, so a run gives the same results at any speed as long as a
//! pass takes less than a frame interval.
//!
//! ```no_run
//! use darf_core::{Config, FrameOptions, Pipeline, StreamPipeline};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let config = Config::default().with_models_dir("../shared/models");
//! let mut stream = StreamPipeline::new(Pipeline::new(&config)?);
//! for (index, t) in [(0u64, 0.0), (1, 0.1), (2, 0.2)] {
//!     let frame = image::open("../shared/data/kitti/image_2/000003.png")?.to_rgb8();
//!     let out = stream.process(&frame, index, t, "camera", &FrameOptions::default())?;
//!     println!("frame {index}: {} objects, depth in: {}", out.result.detections.len(), out.result.ran.depth);
//! }
//! # Ok(())
//! # }
//! ```

use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use image::RgbImage;

use crate::detect::Detector;
use crate::error::{Error, Result};
use crate::pipeline::{DepthStage, DetectStage, FrameDepth, FrameOptions, FrameOutput, Pipeline, ScheduledDepth};
use crate::schedule::{ScheduleMode, Scheduler, Sightings};

/// A stream's pipeline: detection, tracking and the schedule on the caller's thread, depth
/// inline or on its own thread.
pub struct StreamPipeline {
    detect: DetectStage,
    depth: Depth,
    schedule: Scheduler,
}

enum Depth {
    Inline(DepthStage),
    Beside(DepthThread),
}

/// The depth stage on its own thread, one pass at a time.
struct DepthThread {
    to: Option<SyncSender<(RgbImage, String)>>,
    from: Receiver<Result<FrameDepth>>,
    thread: Option<JoinHandle<()>>,
    /// The pass on its way: its frame, the frame's time, when it was sent, and its map once in.
    pending: Option<Pending>,
}

struct Pending {
    frame: u64,
    t: f64,
    sent: Instant,
    reply: Option<Result<FrameDepth>>,
}

impl StreamPipeline {
    /// A new stream over `pipeline`'s models and settings: depth beside the frames where the
    /// schedule is adaptive and `schedule.depth_async` is on, else inline.
    pub fn new(pipeline: Pipeline) -> Self {
        let beside = pipeline.config().schedule.depth_async;
        Self::with_depth_beside(pipeline, beside)
    }

    /// As [`new`](Self::new), with depth beside the frames or inline as `beside` says (inline
    /// keeps everything on the caller's thread, e.g. for a serial run). Only an adaptive
    /// schedule (with tracking: without, the scheduler runs every frame) can take it beside.
    pub fn with_depth_beside(pipeline: Pipeline, beside: bool) -> Self {
        let schedule = pipeline.scheduler();
        let (depth, detect) = pipeline.into_stages();
        let depth = if beside && schedule.mode() == ScheduleMode::Adaptive {
            match DepthThread::spawn(depth) {
                Ok(thread) => Depth::Beside(thread),
                Err((depth, e)) => {
                    tracing::warn!("cannot start the depth thread, depth runs inline: {e}");
                    Depth::Inline(depth)
                }
            }
        } else {
            Depth::Inline(depth)
        };
        StreamPipeline { detect, depth, schedule }
    }

    /// The stream's schedule (what ran so far, its tracks).
    pub fn scheduler(&self) -> &Scheduler {
        &self.schedule
    }

    /// Whether depth runs beside the frames.
    pub fn depth_beside(&self) -> bool {
        matches!(self.depth, Depth::Beside(_))
    }

    pub fn detector(&mut self) -> &mut dyn Detector {
        self.detect.detector()
    }

    pub fn config(&self) -> &crate::Config {
        self.detect.config()
    }

    /// The camera self-calibration has so far, where it runs.
    pub fn camera_estimate(&self) -> Option<&crate::ranging::selfcal::CameraEstimate> {
        self.detect.camera_estimate()
    }

    /// See [`crate::Pipeline::set_focal`].
    pub fn set_focal(&mut self, reading: crate::ranging::focal::FocalReading) {
        self.detect.set_focal(reading)
    }

    /// Sets the camera ranging uses from the next frame on.
    pub fn set_camera(&mut self, camera: Option<crate::ranging::camera::Camera>) -> Result<()> {
        self.detect.set_camera(camera)
    }

    /// Processes the stream's next frame, at `t` seconds.
    pub fn process(&mut self, frame: &RgbImage, index: u64, t: f64, source: &str, options: &FrameOptions) -> Result<FrameOutput> {
        let earlier = match &mut self.depth {
            Depth::Beside(thread) => thread.arrived(t, &mut self.schedule),
            Depth::Inline(_) => None,
        };
        let mut depth = match earlier {
            Some((frame, depth, sightings)) => ScheduledDepth::Earlier { frame, depth, sightings },
            None => ScheduledDepth::None,
        };
        if self.schedule.wants_depth(t, frame, source)? {
            match &mut self.depth {
                Depth::Inline(stage) => depth = ScheduledDepth::Own(stage.run(frame, source)?),
                Depth::Beside(thread) => {
                    thread.send(frame, index, t, source)?;
                    self.schedule.depth_sent(t);
                }
            }
        }
        self.detect.run_scheduled(frame, depth, index, t, source, options, &mut self.schedule)
    }
}

impl DepthThread {
    /// Starts the thread; where the system refuses one, the stage comes back to run inline.
    fn spawn(stage: DepthStage) -> std::result::Result<Self, (DepthStage, std::io::Error)> {
        let (to, requests) = mpsc::sync_channel::<(RgbImage, String)>(1);
        let (replies, from) = mpsc::sync_channel(1);
        // The stage waits here until the thread takes it, so a thread that never started
        // leaves it to the caller.
        let slot = Arc::new(Mutex::new(Some(stage)));
        let taken = Arc::clone(&slot);
        let spawned = std::thread::Builder::new().name("darf-depth".into()).spawn(move || {
            let Some(mut stage) = taken.lock().ok().and_then(|mut s| s.take()) else { return };
            for (frame, source) in requests {
                if replies.send(stage.run(&frame, &source)).is_err() {
                    break;
                }
            }
        });
        match spawned {
            Ok(thread) => Ok(DepthThread { to: Some(to), from, thread: Some(thread), pending: None }),
            Err(e) => match slot.lock().ok().and_then(|mut s| s.take()) {
                Some(stage) => Err((stage, e)),
                None => unreachable!("a thread that failed to start took the depth stage"),
            },
        }
    }

    fn send(&mut self, frame: &RgbImage, index: u64, t: f64, source: &str) -> Result<()> {
        let gone = || Error::Config("the depth thread has stopped".into());
        let to = self.to.as_ref().ok_or_else(gone)?;
        to.send((frame.clone(), source.to_owned())).map_err(|_| gone())?;
        self.pending = Some(Pending { frame: index, t, sent: Instant::now(), reply: None });
        Ok(())
    }

    /// The map due at a frame at `t`, with the sightings of its own frame: the pending pass's,
    /// once it has taken no longer than the stream time since it was sent.
    fn arrived(&mut self, t: f64, schedule: &mut Scheduler) -> Option<(u64, FrameDepth, Sightings)> {
        let pending = self.pending.as_mut()?;
        // A clock that went backwards has no "since": take the map whenever it is in.
        let since_s = if t >= pending.t { t - pending.t } else { f64::INFINITY };
        if pending.reply.is_none() {
            let waited = pending.sent.elapsed();
            let left = Duration::try_from_secs_f64(since_s).map_or(Duration::ZERO, |s| s.saturating_sub(waited));
            let reply = if since_s.is_infinite() {
                self.from.try_recv().ok()
            } else {
                match self.from.recv_timeout(left) {
                    Ok(reply) => Some(reply),
                    Err(RecvTimeoutError::Timeout) => None,
                    Err(RecvTimeoutError::Disconnected) => Some(Err(Error::Config("the depth thread has stopped".into()))),
                }
            };
            pending.reply = reply;
        }
        let due = match pending.reply.as_ref()? {
            Ok(d) => d.elapsed.as_secs_f64() <= since_s,
            Err(_) => true,
        };
        if !due {
            return None;
        }
        let Pending { frame, t: sent_t, reply, .. } = self.pending.take()?;
        let sightings = schedule.depth_arrived(sent_t);
        match reply? {
            Ok(depth) => sightings.map(|s| (frame, depth, s)),
            Err(e) => {
                tracing::warn!(frame, "depth pass failed, the tracks carry the distances on: {e}");
                None
            }
        }
    }
}

impl Drop for DepthThread {
    fn drop(&mut self) {
        // Closing the channel ends the thread's loop.
        self.to = None;
        while self.from.try_recv().is_ok() {}
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}
