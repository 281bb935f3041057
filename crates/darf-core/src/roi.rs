//! Detection on the DARF region (SPEC §2.3), and the full-frame baseline.
//!
//! Each ROI box is cropped and run through the detector at the pixel scale the full-frame
//! detector would use (long side of the frame to `imgsz`), so a crop costs in proportion to
//! its area. Boxes are mapped back to the frame, merged by NMS across crops, and kept only
//! where their centre lies in the ROI mask.

use image::{imageops, RgbImage};

use crate::darf::Roi;
use crate::detect::{nms, Detection, Detector, Thresholds};
use crate::error::Result;

/// What one detection pass cost, in network input pixels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DetectCost {
    pub runs: usize,
    pub input_pixels: u64,
}

/// A detector run's fixed cost, in network input pixels. YOLOv8n on 2 cores costs about 0.13 ms
/// per thousand input pixels plus 1.5 ms a run measured from a 1280×720 frame (64×64 to 640×384
/// inputs), of which the frame's resize is about 1 ms; a crop's resize is smaller, so about
/// 0.5 ms, 4000 pixels, remains.
const RUN_COST_INPUT_PX: u64 = 4_000;

/// The full-frame baseline: the whole frame, rectangular letterbox with the long side at `imgsz`.
pub fn detect_full(
    detector: &mut dyn Detector,
    frame: &RgbImage,
    imgsz: u32,
    thresholds: &Thresholds,
) -> Result<(Vec<Detection>, DetectCost)> {
    let shape = detector.input_shape();
    let scale = shape.frame_scale(frame.width(), frame.height(), imgsz);
    let input = shape.size_for(frame.width(), frame.height(), scale);
    let dets = detector.detect(frame, input, thresholds)?;
    Ok((dets, DetectCost { runs: 1, input_pixels: input.0 as u64 * input.1 as u64 }))
}

/// Detection on the ROI's boxes only, at the full frame's pixel scale.
pub fn detect_in_roi(
    detector: &mut dyn Detector,
    frame: &RgbImage,
    roi: &Roi,
    imgsz: u32,
    thresholds: &Thresholds,
) -> Result<(Vec<Detection>, DetectCost)> {
    let shape = detector.input_shape();
    let scale = shape.frame_scale(frame.width(), frame.height(), imgsz);
    // Crops round up to the stride and each run has its fixed cost: where they would cost as
    // much as the whole frame, one full-frame run does it, filtered by the mask all the same.
    let full = shape.size_for(frame.width(), frame.height(), scale);
    let full_px = full.0 as u64 * full.1 as u64;
    let crops_px: u64 = roi
        .boxes
        .iter()
        .map(|b| {
            let (x0, y0, x1, y1) = b.pixel_range(frame.width(), frame.height());
            let (w, h) = shape.size_for(x1 - x0, y1 - y0, scale);
            w as u64 * h as u64 + RUN_COST_INPUT_PX
        })
        .sum();
    let boxes = if crops_px >= full_px + RUN_COST_INPUT_PX {
        vec![crate::geometry::BBox::new(0.0, 0.0, frame.width() as f32, frame.height() as f32)]
    } else {
        roi.boxes.clone()
    };
    let mut all = Vec::new();
    let mut cost = DetectCost::default();
    for b in &boxes {
        let (x0, y0, x1, y1) = b.pixel_range(frame.width(), frame.height());
        let (cw, ch) = (x1 - x0, y1 - y0);
        if cw < 2 || ch < 2 {
            continue;
        }
        let whole = (x0, y0, cw, ch) == (0, 0, frame.width(), frame.height());
        let crop_owned;
        let crop = if whole {
            frame
        } else {
            crop_owned = imageops::crop_imm(frame, x0, y0, cw, ch).to_image();
            &crop_owned
        };
        let input = shape.size_for(cw, ch, scale);
        cost.runs += 1;
        cost.input_pixels += input.0 as u64 * input.1 as u64;
        for mut det in detector.detect(crop, input, thresholds)? {
            det.bbox.x1 += x0 as f32;
            det.bbox.x2 += x0 as f32;
            det.bbox.y1 += y0 as f32;
            det.bbox.y2 += y0 as f32;
            all.push(det);
        }
    }
    let mut merged = nms(all, thresholds.iou);
    merged.retain(|d| {
        let (cx, cy) = d.bbox.centre();
        roi.contains(cx, cy)
    });
    merged.truncate(thresholds.max_detections);
    Ok((merged, cost))
}
