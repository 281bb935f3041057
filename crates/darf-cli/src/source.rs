//! Where frames come from: an image, a folder of images, or (feature `video`) a video file or
//! stream URL, chosen by what the input is.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Result};
use darf_core::input;
use darf_core::ranging::focal::FocalReading;
use darf_core::sink::FailedFrame;
use image::RgbImage;

/// One frame to process, or one that could not be read.
pub enum Item {
    /// `focal`: what the file's metadata says of the camera's focal length.
    Frame { index: u64, timestamp_ms: Option<f64>, source: String, image: RgbImage, focal: Option<FocalReading> },
    Failed(FailedFrame),
}

impl Item {
    pub fn index(&self) -> u64 {
        match self {
            Item::Frame { index, .. } => *index,
            Item::Failed(f) => f.index,
        }
    }
}

/// What is known about a source before reading it.
#[derive(Debug, Clone)]
pub struct SourceInfo {
    /// Frames the source has, when known.
    pub frames: Option<u64>,
    /// Frame rate of a video.
    pub fps: Option<f64>,
    pub is_video: bool,
}

/// Which frames to take: from `start`, every `every`-th, at most `max` of them.
#[derive(Debug, Clone, Copy)]
pub struct Selection {
    pub start: u64,
    pub every: u64,
    pub max: Option<u64>,
}

impl Selection {
    fn keeps(&self, index: u64) -> bool {
        index >= self.start && (index - self.start) % self.every.max(1) == 0
    }

    /// How many frames of a source of `total` will be taken.
    pub fn count(&self, total: u64) -> u64 {
        let n = total.saturating_sub(self.start).div_ceil(self.every.max(1));
        self.max.map_or(n, |m| n.min(m))
    }
}

/// Items, ending with `Err` if the source breaks off.
pub type Items = Box<dyn Iterator<Item = Result<Item>>>;

/// Opens `input` and returns what it is and its selected frames.
pub fn open(input: &str, selection: Selection, timeout: Duration, stop: Arc<AtomicBool>) -> Result<(SourceInfo, Items)> {
    let path = Path::new(input);
    let (info, items): (SourceInfo, Items) = if path.is_dir() || (path.is_file() && input::has_image_extension(path)) {
        open_images(path)?
    } else {
        open_video(input, timeout, stop.clone())?
    };
    let mut taken = 0u64;
    let items = items
        .take_while(move |_| !stop.load(Ordering::Relaxed))
        .filter(move |item| item.as_ref().map_or(true, |i| selection.keeps(i.index())))
        .take_while(move |_| {
            taken += 1;
            selection.max.is_none_or(|m| taken <= m)
        });
    Ok((info, Box::new(items)))
}

fn open_images(path: &Path) -> Result<(SourceInfo, Items)> {
    let files = input::list_images(path)?;
    if files.is_empty() {
        bail!("{}: no images (looked for {})", path.display(), input::IMAGE_EXTENSIONS.join(", "));
    }
    let info = SourceInfo { frames: Some(files.len() as u64), fps: None, is_video: false };
    let items = files.into_iter().enumerate().map(|(i, file)| {
        let source = file.display().to_string();
        Ok(match input::read_image_with_focal(&file) {
            Ok((image, focal)) => Item::Frame { index: i as u64, timestamp_ms: None, source, image, focal },
            Err(e) => Item::Failed(FailedFrame { index: i as u64, timestamp_ms: None, source, error: e.to_string() }),
        })
    });
    Ok((info, Box::new(items)))
}

#[cfg(feature = "video")]
fn open_video(input: &str, timeout: Duration, stop: Arc<AtomicBool>) -> Result<(SourceInfo, Items)> {
    use darf_core::video::{VideoItem, VideoOptions, VideoReader};
    let reader = VideoReader::open(input, VideoOptions { timeout, stop })?;
    let meta = reader.info().clone();
    let info = SourceInfo { frames: meta.frames, fps: (meta.fps > 0.0).then_some(meta.fps), is_video: true };
    let source = input.to_owned();
    let focal = meta.focal;
    let items = reader.map(move |item| {
        Ok(match item? {
            VideoItem::Frame(f) => Item::Frame {
                index: f.index,
                timestamp_ms: Some(f.timestamp_ms),
                source: source.clone(),
                image: f.image,
                focal: focal.clone(),
            },
            VideoItem::Failed { index, timestamp_ms, error } => {
                Item::Failed(FailedFrame { index, timestamp_ms, source: source.clone(), error })
            }
        })
    });
    Ok((info, Box::new(items)))
}

#[cfg(not(feature = "video"))]
fn open_video(input: &str, _timeout: Duration, _stop: Arc<AtomicBool>) -> Result<(SourceInfo, Items)> {
    if !Path::new(input).exists() && !input.contains("://") {
        bail!("{input}: no such file or folder");
    }
    bail!("{input}: not an image or a folder of images, and this darf-cli was built without the `video` feature")
}
