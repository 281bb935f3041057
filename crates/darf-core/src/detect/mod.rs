//! Object detection behind one trait, with the Ultralytics and YOLOX output formats.
//!
//! A detector takes an image (a whole frame or a crop of it) and the network input size to
//! run it at, and returns boxes in that image's pixels. Choosing the input size is the
//! caller's: the ROI stage runs crops at the full frame's pixel scale (SPEC §2.3).

mod names;
mod nms;
mod ultralytics;
mod yolox;

use std::path::Path;

use image::RgbImage;
use serde::{Deserialize, Serialize};

pub use names::parse_names;
pub use nms::nms;
pub use ultralytics::UltralyticsDetector;
pub use yolox::YoloxDetector;

use crate::error::{Error, Result};
use crate::geometry::BBox;
use crate::runtime::{load_session, ModelInfo, RuntimeConfig};

/// One detected object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    pub class_id: usize,
    pub class: String,
    pub confidence: f32,
    /// In the pixels of the image given to the detector.
    pub bbox: BBox,
}

/// The input sizes a detector accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputShape {
    /// Exactly this `width × height`; anything else is letterboxed into it.
    Fixed { width: u32, height: u32 },
    /// Any size whose sides are multiples of `stride`.
    Dynamic { stride: u32 },
}

impl InputShape {
    /// The input size for an image of `w × h` seen at `scale` network pixels per image pixel:
    /// each side scaled and rounded up to the stride (minimal padding). Fixed models ignore
    /// the scale.
    pub fn size_for(&self, w: u32, h: u32, scale: f32) -> (u32, u32) {
        match *self {
            InputShape::Fixed { width, height } => (width, height),
            InputShape::Dynamic { stride } => {
                let side = |v: u32| {
                    let scaled = (v as f32 * scale).max(1.0);
                    (((scaled / stride as f32).ceil() as u32).max(1)) * stride
                };
                (side(w), side(h))
            }
        }
    }

    /// The scale that fits the long side of `w × h` to `imgsz`, as the full-frame baseline uses.
    pub fn frame_scale(&self, w: u32, h: u32, imgsz: u32) -> f32 {
        match *self {
            InputShape::Fixed { width, height } => (width as f32 / w as f32).min(height as f32 / h as f32),
            InputShape::Dynamic { .. } => imgsz as f32 / w.max(h) as f32,
        }
    }

    pub fn is_dynamic(&self) -> bool {
        matches!(self, InputShape::Dynamic { .. })
    }
}

/// Confidence and overlap thresholds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Thresholds {
    /// Minimum class confidence kept.
    pub confidence: f32,
    /// IoU above which a lower-scoring box of the same class is suppressed.
    pub iou: f32,
    /// At most this many detections per image.
    pub max_detections: usize,
}

impl Default for Thresholds {
    fn default() -> Self {
        Thresholds { confidence: 0.25, iou: 0.45, max_detections: 300 }
    }
}

/// An object detector.
///
/// Implement this to plug in a new detector: run the network on `image` at `input` size and
/// return boxes in `image` pixels, thresholded and non-maximum-suppressed.
pub trait Detector: Send {
    /// Short name for logs, e.g. the model's file name.
    fn name(&self) -> &str;
    /// Class names by class id, from the model.
    fn class_names(&self) -> &[String];
    /// Which input sizes the network takes.
    fn input_shape(&self) -> InputShape;
    /// Detects objects in `image`, run at `input = (width, height)`.
    fn detect(&mut self, image: &RgbImage, input: (u32, u32), thresholds: &Thresholds) -> Result<Vec<Detection>>;
}

/// Which output layout a detector model has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum DetectorFormat {
    /// Decide from the output shape.
    #[default]
    Auto,
    /// Ultralytics YOLOv5u/v8/v11: `[1, 4+nc, N]`.
    Ultralytics,
    /// YOLOX: `[1, N, 5+nc]` in grid units.
    Yolox,
}

/// Loads a detector, choosing the implementation by `format` (or by the output shape).
pub fn load(path: &Path, format: DetectorFormat, runtime: &RuntimeConfig) -> Result<Box<dyn Detector>> {
    let session = load_session(path, runtime)?;
    let info = ModelInfo::of(&session, path);
    let format = match format {
        DetectorFormat::Auto => guess_format(&info)?,
        other => other,
    };
    Ok(match format {
        DetectorFormat::Yolox => Box::new(YoloxDetector::new(session, info)?),
        _ => Box::new(UltralyticsDetector::new(session, info)?),
    })
}

/// `[1, C, N]` with C < N (or N dynamic) is Ultralytics; `[1, N, C]` the other way is YOLOX.
fn guess_format(info: &ModelInfo) -> Result<DetectorFormat> {
    let shape = info.outputs.first().map(|o| o.shape.clone()).unwrap_or_default();
    let refuse = || Error::Contract {
        path: info.path.clone(),
        preset: "detector".into(),
        detail: format!(
            "output {} is neither Ultralytics [1, 4+nc, N] nor YOLOX [1, N, 5+nc]",
            info.outputs.first().map_or_else(|| "(none)".to_owned(), |o| o.shape_string())
        ),
    };
    if shape.len() != 3 {
        return Err(refuse());
    }
    match (shape[1], shape[2]) {
        (Some(c), None) if c > 4 => Ok(DetectorFormat::Ultralytics),
        (None, Some(c)) if c > 5 => Ok(DetectorFormat::Yolox),
        (Some(a), Some(b)) if a > 4 && a < b => Ok(DetectorFormat::Ultralytics),
        (Some(a), Some(b)) if b > 5 && b < a => Ok(DetectorFormat::Yolox),
        _ => Err(refuse()),
    }
}

/// What the Ultralytics and YOLOX detectors share: the session, its tensor names, input
/// shape and class names, checked against the model on load.
pub(crate) struct YoloModel {
    pub session: ort::session::Session,
    pub name: String,
    pub input: String,
    pub output: String,
    pub shape: InputShape,
    pub names: Vec<String>,
    pub buffer: Vec<f32>,
}

impl YoloModel {
    /// Checks one `[1, 3, H, W]` input and one rank-3 output with `channels_axis` holding
    /// `extra + nc` values, and reads class names from the `names` metadata.
    pub fn new(
        session: ort::session::Session,
        info: ModelInfo,
        preset: &str,
        channels_axis: usize,
        extra: usize,
    ) -> Result<Self> {
        let refuse = |detail: String| Error::Contract { path: info.path.clone(), preset: preset.into(), detail };
        let (input, output) = match (info.inputs.as_slice(), info.outputs.first()) {
            ([i], Some(o)) => (i, o),
            _ => return Err(refuse(format!("expected one image input, the model has {}", info.inputs.len()))),
        };
        let d = &input.shape;
        if d.len() != 4 || d[1] != Some(3) || !matches!(d[0], None | Some(1)) {
            return Err(refuse(format!("input `{}` is {}, expected [1, 3, H, W]", input.name, input.shape_string())));
        }
        let stride = info.metadata.get("stride").and_then(|s| s.trim().parse().ok()).unwrap_or(32);
        let shape = match (d[3], d[2]) {
            (Some(w), Some(h)) => InputShape::Fixed { width: w as u32, height: h as u32 },
            _ => InputShape::Dynamic { stride },
        };
        let channels = output.shape.get(channels_axis).copied().flatten();
        let Some(channels) = channels.filter(|&c| c as usize > extra && output.shape.len() == 3) else {
            return Err(refuse(format!(
                "output `{}` is {}, expected {}",
                output.name,
                output.shape_string(),
                if channels_axis == 1 { "[1, 4+nc, N]" } else { "[1, N, 5+nc]" }
            )));
        };
        let nc = channels as usize - extra;
        let names = match info.metadata.get("names") {
            Some(text) => parse_names(text, nc).map_err(|e| refuse(format!("metadata `names`: {e}")))?,
            None => (0..nc).map(|i| format!("class_{i}")).collect(),
        };
        Ok(YoloModel {
            session,
            name: info.display_name(),
            input: input.name.clone(),
            output: output.name.clone(),
            shape,
            names,
            buffer: Vec::new(),
        })
    }

    /// Validates the requested input size against the model's shape.
    pub fn check_input(&self, input: (u32, u32)) -> Result<()> {
        let ok = match self.shape {
            InputShape::Fixed { width, height } => input == (width, height),
            InputShape::Dynamic { stride } => input.0.is_multiple_of(stride) && input.1.is_multiple_of(stride) && input.0 > 0 && input.1 > 0,
        };
        if ok {
            Ok(())
        } else {
            Err(Error::inference(&self.name, format!("input size {}×{} does not fit {:?}", input.0, input.1, self.shape)))
        }
    }

    /// Runs the network on the prepared buffer; returns the output shape and values.
    pub fn run(&mut self, input: (u32, u32)) -> Result<(Vec<i64>, Vec<f32>)> {
        crate::runtime::run_image_model(
            &mut self.session,
            &self.name,
            &self.input,
            [1, 3, input.1 as usize, input.0 as usize],
            &self.buffer,
            &self.output,
        )
    }

    /// Turns per-class candidates into final detections: NMS, cap, names.
    pub fn finish(&self, candidates: Vec<(usize, f32, BBox)>, thresholds: &Thresholds) -> Vec<Detection> {
        let mut dets: Vec<Detection> = candidates
            .into_iter()
            .map(|(class_id, confidence, bbox)| Detection {
                class_id,
                class: self.names.get(class_id).cloned().unwrap_or_else(|| format!("class_{class_id}")),
                confidence,
                bbox,
            })
            .collect();
        dets = nms(dets, thresholds.iou);
        dets.truncate(thresholds.max_detections);
        dets
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kitti_frame_gets_a_rectangular_input() {
        let shape = InputShape::Dynamic { stride: 32 };
        let scale = shape.frame_scale(1242, 375, 640);
        assert_eq!(shape.size_for(1242, 375, scale), (640, 224));
        // A 300×200 crop at the same scale needs far fewer pixels.
        assert_eq!(shape.size_for(300, 200, scale), (160, 128));
    }

    #[test]
    fn fixed_models_ignore_scale() {
        let shape = InputShape::Fixed { width: 320, height: 320 };
        assert_eq!(shape.size_for(100, 50, 0.5), (320, 320));
    }
}
