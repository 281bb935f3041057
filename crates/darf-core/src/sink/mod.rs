//! Where results go: each output format is one [`FrameSink`].
//!
//! A run feeds every sink each frame in order (or the frame's failure), then calls
//! [`FrameSink::finish`], after which the output is complete and valid. Sinks also finish
//! when dropped, so an interrupted run still leaves valid files.

mod images;
mod jsonl;
mod mcap;
#[cfg(feature = "video")]
mod video;

use image::RgbImage;

pub use self::images::ImageDirSink;
pub use self::jsonl::JsonlSink;
pub use self::mcap::{McapSink, CHANNELS as MCAP_CHANNELS};
#[cfg(feature = "video")]
pub use self::video::VideoSink;

use crate::error::Result;
use crate::pipeline::FrameOutput;

/// Time to collision under which sinks draw an object as a warning, unless told otherwise.
pub const DEFAULT_TTC_WARNING_S: f32 = 3.0;

/// A frame that could not be processed, as outputs record it.
#[derive(Debug, Clone, PartialEq)]
pub struct FailedFrame {
    pub index: u64,
    pub timestamp_ms: Option<f64>,
    pub source: String,
    pub error: String,
}

/// An output for per-frame results.
pub trait FrameSink {
    /// Records one processed frame: the image it was computed on and the result with its maps.
    fn write(&mut self, image: &RgbImage, output: &FrameOutput) -> Result<()>;
    /// Records a frame that failed; the default ignores it.
    fn write_failed(&mut self, _failed: &FailedFrame) -> Result<()> {
        Ok(())
    }
    /// Flushes and closes the output. Calling it twice is harmless.
    fn finish(&mut self) -> Result<()>;
}

/// JPEG bytes of an image.
pub fn encode_jpeg(image: &RgbImage, quality: u8) -> std::result::Result<Vec<u8>, image::ImageError> {
    let mut bytes = Vec::with_capacity(image.as_raw().len() / 8);
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality).encode_image(image)?;
    Ok(bytes)
}
