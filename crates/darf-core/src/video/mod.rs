//! Video files and streams through FFmpeg's libraries (feature `video`).
//!
//! [`VideoReader`] yields every frame of the best video stream of anything FFmpeg opens — MP4,
//! fragmented MP4, MOV, MKV; H.264, HEVC, VP9, AV1; `rtsp://` and `http://` URLs — as RGB in
//! presentation order, with its timestamp in milliseconds and the container's display rotation
//! applied. [`VideoWriter`] encodes annotated frames to H.264 MP4.

mod reader;
mod writer;

pub use reader::{VideoFrame, VideoInfo, VideoItem, VideoOptions, VideoReader};
pub use writer::VideoWriter;

use crate::error::Error;

/// Whether `input` names a stream URL rather than a file.
pub fn is_url(input: &str) -> bool {
    input.split_once("://").is_some_and(|(scheme, _)| !scheme.is_empty() && scheme.chars().all(|c| c.is_ascii_alphanumeric() || c == '+'))
}

fn init() -> Result<(), Error> {
    static INIT: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    INIT.get_or_init(|| {
        ffmpeg_next::init().map_err(|e| e.to_string())?;
        ffmpeg_next::util::log::set_level(ffmpeg_next::util::log::Level::Fatal);
        Ok(())
    })
    .clone()
    .map_err(|detail| Error::Video { source_name: "FFmpeg".into(), detail })
}
