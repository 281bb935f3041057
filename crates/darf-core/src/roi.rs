//! Detection on the DARF region (SPEC §2.3), and the full-frame baseline.
//!
//! Each ROI box is cropped and run through the detector at the pixel scale the full-frame
//! detector would use (long side of the frame to `imgsz`), so a crop costs in proportion to
//! its area. Boxes are mapped back to the frame, merged by NMS across crops, and kept only
//! where their centre lies in the ROI mask.

use image::{imageops, RgbImage};

use crate::darf::Roi;
use crate::detect::{nms, Detection, Detector, InputShape, Thresholds};
use crate::geometry::BBox;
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

/// What detector runs cost, in network input pixels plus a run's fixed cost, at the pixel
/// scale the full frame runs at.
#[derive(Debug, Clone, Copy)]
pub struct CropPricing {
    shape: InputShape,
    scale: f32,
    width: u32,
    height: u32,
}

impl CropPricing {
    pub fn new(shape: InputShape, width: u32, height: u32, imgsz: u32) -> Self {
        CropPricing { shape, scale: shape.frame_scale(width, height, imgsz), width, height }
    }

    /// A run on frame box `b`.
    pub fn crop(&self, b: &BBox) -> u64 {
        self.crop_at(b, 1.0)
    }

    /// A run on frame box `b` at `scale` times the full frame's pixel scale.
    pub fn crop_at(&self, b: &BBox, scale: f32) -> u64 {
        let (x0, y0, x1, y1) = b.pixel_range(self.width, self.height);
        let (w, h) = self.shape.size_for(x1 - x0, y1 - y0, self.scale * scale.clamp(0.05, 1.0));
        w as u64 * h as u64 + RUN_COST_INPUT_PX
    }

    /// The frame's `(width, height)`.
    pub fn frame_size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Network pixels per frame pixel on the full frame.
    pub fn frame_scale(&self) -> f32 {
        self.scale
    }

    /// A run on the whole frame.
    pub fn full(&self) -> u64 {
        let (w, h) = self.shape.size_for(self.width, self.height, self.scale);
        w as u64 * h as u64 + RUN_COST_INPUT_PX
    }
}

/// A box of the frame to run the detector on, at `scale` times the full frame's pixel scale
/// (below 1 for crops of large, near objects, which the detector sees well at fewer pixels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crop {
    pub bbox: BBox,
    pub scale: f32,
}

/// Detection on crops, each at its own scale; boxes merged by NMS and kept where their centre
/// lies in one of the crops.
pub fn detect_in_crops(
    detector: &mut dyn Detector,
    frame: &RgbImage,
    crops: &[Crop],
    imgsz: u32,
    thresholds: &Thresholds,
) -> Result<(Vec<Detection>, DetectCost)> {
    let scale = detector.input_shape().frame_scale(frame.width(), frame.height(), imgsz);
    let (all, cost) = run_crops(detector, frame, crops, scale, thresholds)?;
    let inside = |cx: f32, cy: f32| crops.iter().any(|c| cx >= c.bbox.x1 && cx < c.bbox.x2 && cy >= c.bbox.y1 && cy < c.bbox.y2);
    Ok((merge_inside(all, thresholds, inside), cost))
}

/// The crops' boxes merged by class-aware NMS, those whose centre `inside` accepts, at most
/// `max_detections`.
fn merge_inside(all: Vec<Detection>, thresholds: &Thresholds, inside: impl Fn(f32, f32) -> bool) -> Vec<Detection> {
    let mut merged = nms(all, thresholds.iou);
    merged.retain(|d| {
        let (cx, cy) = d.bbox.centre();
        inside(cx, cy)
    });
    merged.truncate(thresholds.max_detections);
    merged
}

/// Runs the detector on each crop at `frame_scale × crop.scale`; boxes in frame pixels.
fn run_crops(
    detector: &mut dyn Detector,
    frame: &RgbImage,
    crops: &[Crop],
    frame_scale: f32,
    thresholds: &Thresholds,
) -> Result<(Vec<Detection>, DetectCost)> {
    let shape = detector.input_shape();
    let mut all = Vec::new();
    let mut cost = DetectCost::default();
    for c in crops {
        let (x0, y0, x1, y1) = c.bbox.pixel_range(frame.width(), frame.height());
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
        let input = shape.size_for(cw, ch, frame_scale * c.scale.clamp(0.05, 1.0));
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
    Ok((all, cost))
}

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
    // Crops round up to the stride and each run has its fixed cost: where they would cost as
    // much as the whole frame, one full-frame run does it, filtered by the mask all the same.
    let pricing = CropPricing::new(detector.input_shape(), frame.width(), frame.height(), imgsz);
    let crops_px: u64 = roi.boxes.iter().map(|b| pricing.crop(b)).sum();
    let boxes = if crops_px >= pricing.full() {
        vec![BBox::new(0.0, 0.0, frame.width() as f32, frame.height() as f32)]
    } else {
        roi.boxes.clone()
    };
    let crops: Vec<Crop> = boxes.into_iter().map(|bbox| Crop { bbox, scale: 1.0 }).collect();
    let (all, cost) = run_crops(detector, frame, &crops, pricing.frame_scale(), thresholds)?;
    Ok((merge_inside(all, thresholds, |cx, cy| roi.contains(cx, cy)), cost))
}
