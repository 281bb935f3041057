//! A camera's results on disk: darf-core's JSONL and MCAP sinks, fed on a thread of their own so
//! a slow disk never holds the camera up. The files are complete once [`Recording::finish`]
//! returns (the camera's removal waits for it).

use std::path::PathBuf;
use std::sync::mpsc::{self, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;

use darf_core::darf::Roi;
use darf_core::pipeline::FrameOutput;
use darf_core::sink::{FailedFrame, FrameSink, JsonlSink, McapSink};
use darf_core::FrameResult;
use image::RgbImage;

/// Frames the disk may fall behind by before the recording skips some (and says so).
const BACKLOG: usize = 64;

enum Item {
    Frame(Arc<RgbImage>, Box<FrameResult>),
    Failed(FailedFrame),
}

/// Where a camera records, as registered.
#[derive(Debug, Clone, Default)]
pub struct RecordTo {
    pub jsonl: Option<PathBuf>,
    pub mcap: Option<PathBuf>,
    pub ttc_warning_s: f32,
}

pub struct Recording {
    items: SyncSender<Item>,
    thread: JoinHandle<()>,
    skipped: u64,
}

impl Recording {
    /// Opens the files (on the recording's thread, where the sinks live); `None` when there is
    /// nothing to record, an error naming the file that cannot be created.
    pub fn start(camera_id: &str, to: &RecordTo) -> Result<Option<Recording>, String> {
        if to.jsonl.is_none() && to.mcap.is_none() {
            return Ok(None);
        }
        let (items, queue) = mpsc::sync_channel::<Item>(BACKLOG);
        let (opened, opening) = mpsc::channel::<Result<(), String>>();
        let (to, id) = (to.clone(), camera_id.to_owned());
        let thread = std::thread::Builder::new()
            .name(format!("record-{camera_id}"))
            .spawn(move || {
                let open = || -> darf_core::Result<Vec<Box<dyn FrameSink>>> {
                    let mut sinks: Vec<Box<dyn FrameSink>> = Vec::new();
                    if let Some(path) = &to.jsonl {
                        sinks.push(Box::new(JsonlSink::create(&path.to_string_lossy())?));
                    }
                    if let Some(path) = &to.mcap {
                        sinks.push(Box::new(McapSink::create(path)?.with_ttc_warning(to.ttc_warning_s)));
                    }
                    Ok(sinks)
                };
                let mut sinks = match open() {
                    Ok(sinks) => sinks,
                    Err(e) => {
                        let _ = opened.send(Err(e.to_string()));
                        return;
                    }
                };
                let _ = opened.send(Ok(()));
                for item in queue {
                    // One output per frame, whatever the number of sinks.
                    let frame = match item {
                        Item::Frame(picture, result) => {
                            let roi = Roi { boxes: Vec::new(), mask: Vec::new(), width: result.width, height: result.height, fraction: result.roi.fraction };
                            Ok((picture, FrameOutput { result: *result, depth: None, roi }))
                        }
                        Item::Failed(failed) => Err(failed),
                    };
                    for sink in &mut sinks {
                        let written = match &frame {
                            Ok((picture, output)) => sink.write(picture, output),
                            Err(failed) => sink.write_failed(failed),
                        };
                        if let Err(e) = written {
                            tracing::warn!(camera = %id, "recording: {e}");
                        }
                    }
                }
                for sink in &mut sinks {
                    if let Err(e) = sink.finish() {
                        tracing::warn!(camera = %id, "recording: {e}");
                    }
                }
            })
            .map_err(|e| format!("cannot start the recording's thread: {e}"))?;
        match opening.recv() {
            Ok(Ok(())) => Ok(Some(Recording { items, thread, skipped: 0 })),
            Ok(Err(e)) => Err(e),
            Err(_) => Err("the recording's thread stopped before opening its files".into()),
        }
    }

    pub fn frame(&mut self, picture: Arc<RgbImage>, result: &FrameResult) {
        self.send(Item::Frame(picture, Box::new(result.clone())));
    }

    pub fn failed(&mut self, failed: FailedFrame) {
        self.send(Item::Failed(failed));
    }

    fn send(&mut self, item: Item) {
        match self.items.try_send(item) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                self.skipped += 1;
                if self.skipped.is_power_of_two() {
                    tracing::warn!("recording: the disk is {BACKLOG} frames behind; {} frames skipped so far", self.skipped);
                }
            }
            Err(TrySendError::Disconnected(_)) => {}
        }
    }

    /// Writes what is queued, then closes the files.
    pub fn finish(self) {
        drop(self.items);
        let _ = self.thread.join();
    }
}
