//! Annotated frames and colourised depth maps as image files.

use std::path::{Path, PathBuf};

use image::RgbImage;

use super::FrameSink;
use crate::annotate;
use crate::error::{Error, Result};
use crate::pipeline::FrameOutput;

/// Saves `<stem>.darf.png` (boxes, labels, ROI) and `<stem>.depth.png` (colourised depth with
/// the ROI outline) per frame into a folder. The stem is the source file's, or the frame
/// number for video.
pub struct ImageDirSink {
    dir: PathBuf,
    ttc_warning_s: f32,
}

impl ImageDirSink {
    pub fn create(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|source| Error::Io { path: dir.to_owned(), error: source })?;
        Ok(ImageDirSink { dir: dir.to_owned(), ttc_warning_s: super::DEFAULT_TTC_WARNING_S })
    }

    /// Draws objects with a time to collision under `seconds` as warnings.
    pub fn with_ttc_warning(mut self, seconds: f32) -> Self {
        self.ttc_warning_s = seconds;
        self
    }

    fn save(&self, image: &RgbImage, name: String) -> Result<()> {
        let path = self.dir.join(name);
        image.save(&path).map_err(|e| Error::Image { source_name: path.display().to_string(), detail: format!("cannot write: {e}") })
    }
}

impl FrameSink for ImageDirSink {
    fn write(&mut self, image: &RgbImage, output: &FrameOutput) -> Result<()> {
        let result = &output.result;
        let stem = match result.timestamp_ms {
            Some(_) => format!("frame_{:06}", result.frame),
            None => Path::new(&result.source)
                .file_stem()
                .map_or_else(|| format!("frame_{:06}", result.frame), |s| s.to_string_lossy().into_owned()),
        };
        self.save(&annotate::annotate(image, result, self.ttc_warning_s), format!("{stem}.darf.png"))?;
        // Video frames between depth passes show the latest depth map.
        let Some(depth) = &output.depth else { return Ok(()) };
        let mut depth = annotate::colourise_depth(depth);
        annotate::draw_roi(&mut depth, &output.roi.boxes);
        self.save(&depth, format!("{stem}.depth.png"))
    }

    fn finish(&mut self) -> Result<()> {
        Ok(())
    }
}
