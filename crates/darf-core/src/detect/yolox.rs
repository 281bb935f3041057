//! YOLOX detection heads: output `[1, N, 5+nc]` in grid units, decoded here.

use image::RgbImage;
use ort::session::Session;

use super::{Detection, Detector, InputShape, Thresholds, YoloModel};
use crate::error::{Error, Result};
use crate::geometry::BBox;
use crate::preprocess::{to_chw, Letterbox, Normalization, PadAlign};
use crate::runtime::ModelInfo;

const STRIDES: [u32; 3] = [8, 16, 32];

/// A Megvii YOLOX export: BGR 0..255, top-left letterbox on 114; per anchor
/// `(x, y, log w, log h)` relative to its grid cell, objectness, class scores.
pub struct YoloxDetector {
    model: YoloModel,
}

impl YoloxDetector {
    pub fn new(session: Session, info: ModelInfo) -> Result<Self> {
        Ok(YoloxDetector { model: YoloModel::new(session, info, "yolox", 2, 5)? })
    }
}

impl Detector for YoloxDetector {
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
        let lb = Letterbox::fit(image.width(), image.height(), input.0, input.1, PadAlign::TopLeft);
        to_chw(image, &lb, &Normalization::RAW_BGR, 114, &mut self.model.buffer);
        let (shape, out) = self.model.run(input)?;
        let nc = self.model.names.len();
        let row = 5 + nc;
        let grids: Vec<(u32, u32, u32)> = STRIDES.iter().map(|&s| (s, input.0 / s, input.1 / s)).collect();
        let expected: usize = grids.iter().map(|&(_, gw, gh)| (gw * gh) as usize).sum();
        match shape.as_slice() {
            [1, n, c] if *n as usize == expected && *c as usize == row => {}
            _ => {
                return Err(Error::inference(
                    &self.model.name,
                    format!("output shape {shape:?}, expected [1, {expected}, {row}] for a {}×{} input", input.0, input.1),
                ))
            }
        }
        let (iw, ih) = (image.width() as f32, image.height() as f32);
        let mut candidates = Vec::new();
        let mut anchor = 0usize;
        for (stride, gw, gh) in grids {
            let s = stride as f32;
            for gy in 0..gh {
                for gx in 0..gw {
                    let v = &out[anchor * row..(anchor + 1) * row];
                    anchor += 1;
                    let obj = v[4];
                    if obj < thresholds.confidence {
                        continue;
                    }
                    let (c, cls) = v[5..]
                        .iter()
                        .enumerate()
                        .fold((0, f32::MIN), |best, (i, &p)| if p > best.1 { (i, p) } else { best });
                    let score = obj * cls;
                    if score < thresholds.confidence {
                        continue;
                    }
                    let cx = (v[0] + gx as f32) * s;
                    let cy = (v[1] + gy as f32) * s;
                    let w = v[2].exp() * s;
                    let h = v[3].exp() * s;
                    let (x1, y1) = lb.point_in_source(cx - w / 2.0, cy - h / 2.0);
                    let (x2, y2) = lb.point_in_source(cx + w / 2.0, cy + h / 2.0);
                    let bbox = BBox::new(x1, y1, x2, y2).clamp(iw, ih);
                    if bbox.area() > 0.0 {
                        candidates.push((c, score, bbox));
                    }
                }
            }
        }
        Ok(self.model.finish(candidates, thresholds))
    }
}
