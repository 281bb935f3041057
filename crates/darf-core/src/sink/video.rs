//! The annotated video: boxes, classes, distances and the ROI over every frame, as H.264 MP4.

use std::path::Path;

use image::RgbImage;

use super::FrameSink;
use crate::annotate;
use crate::error::Result;
use crate::pipeline::FrameOutput;
use crate::video::VideoWriter;

/// Encodes annotated frames at the source's frame rate; the file is created with the first
/// frame, at its size.
pub struct VideoSink {
    path: std::path::PathBuf,
    fps: f64,
    ttc_warning_s: f32,
    writer: Option<VideoWriter>,
}

impl VideoSink {
    pub fn create(path: &Path, fps: f64) -> Result<Self> {
        Ok(VideoSink { path: path.to_owned(), fps, ttc_warning_s: super::DEFAULT_TTC_WARNING_S, writer: None })
    }

    /// Draws objects with a time to collision under `seconds` as warnings.
    pub fn with_ttc_warning(mut self, seconds: f32) -> Self {
        self.ttc_warning_s = seconds;
        self
    }
}

impl FrameSink for VideoSink {
    fn write(&mut self, image: &RgbImage, output: &FrameOutput) -> Result<()> {
        if self.writer.is_none() {
            self.writer = Some(VideoWriter::create(&self.path, image.width(), image.height(), self.fps)?);
        }
        let mut frame = annotate::annotate(image, &output.result, self.ttc_warning_s);
        annotate::shade_outside(&mut frame, &output.roi);
        match self.writer.as_mut() {
            Some(writer) => writer.write(&frame),
            None => Ok(()),
        }
    }

    fn finish(&mut self) -> Result<()> {
        match self.writer.take() {
            Some(writer) => writer.finish(),
            None => Ok(()),
        }
    }
}
