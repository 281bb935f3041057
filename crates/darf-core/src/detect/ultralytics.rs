//! Ultralytics YOLOv5u / v8 / v11 detection heads: output `[1, 4+nc, N]`.

use image::RgbImage;
use ort::session::Session;

use super::{Detection, Detector, InputShape, Thresholds, YoloModel};
use crate::error::{Error, Result};
use crate::geometry::BBox;
use crate::preprocess::{to_chw, Letterbox, Normalization, PadAlign};
use crate::runtime::ModelInfo;

/// An Ultralytics export: RGB `/255`, centred letterbox on grey 114; rows 0..4 of the output
/// are box centre and size in input pixels, the rest sigmoid class scores.
pub struct UltralyticsDetector {
    model: YoloModel,
}

impl UltralyticsDetector {
    pub fn new(session: Session, info: ModelInfo) -> Result<Self> {
        Ok(UltralyticsDetector { model: YoloModel::new(session, info, "ultralytics", 1, 4)? })
    }
}

impl Detector for UltralyticsDetector {
    fn name(&self) -> &str {
        &self.model.name
    }

    fn class_names(&self) -> &[String] {
        &self.model.names
    }

    fn input_shape(&self) -> InputShape {
        self.model.shape
    }

    fn detect(&mut self, image: &RgbImage, input: (u32, u32), thresholds: &Thresholds) -> Result<Vec<Detection>> {
        self.model.check_input(input)?;
        let lb = Letterbox::fit(image.width(), image.height(), input.0, input.1, PadAlign::Centre);
        to_chw(image, &lb, &Normalization::UNIT, 114, &mut self.model.buffer);
        let (shape, out) = self.model.run(input)?;
        let nc = self.model.names.len();
        let n = match shape.as_slice() {
            [1, c, n] if *c as usize == 4 + nc => *n as usize,
            _ => return Err(Error::inference(&self.model.name, format!("output shape {shape:?}, expected [1, {}, N]", 4 + nc))),
        };
        let (iw, ih) = (image.width() as f32, image.height() as f32);
        let mut candidates = Vec::new();
        for j in 0..n {
            let (mut best, mut best_c) = (thresholds.confidence, usize::MAX);
            for c in 0..nc {
                let s = out[(4 + c) * n + j];
                if s >= best {
                    best = s;
                    best_c = c;
                }
            }
            if best_c == usize::MAX {
                continue;
            }
            let (cx, cy, w, h) = (out[j], out[n + j], out[2 * n + j], out[3 * n + j]);
            let (x1, y1) = lb.point_in_source(cx - w / 2.0, cy - h / 2.0);
            let (x2, y2) = lb.point_in_source(cx + w / 2.0, cy + h / 2.0);
            let bbox = BBox::new(x1, y1, x2, y2).clamp(iw, ih);
            if bbox.area() > 0.0 {
                candidates.push((best_c, best, bbox));
            }
        }
        Ok(self.model.finish(candidates, thresholds))
    }
}
