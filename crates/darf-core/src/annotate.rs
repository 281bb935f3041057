//! Drawing results for people: boxes, labels, the ROI outline, and a colourised depth map.

use image::{Rgb, RgbImage};
use imageproc::drawing::{draw_filled_rect_mut, draw_hollow_rect_mut};
use imageproc::rect::Rect;

use crate::depth::DepthMap;
use crate::geometry::BBox;
use crate::darf::Roi;
use crate::output::{FrameResult, RangedDetection};

/// Colour of the ROI outline.
pub const ROI_RGB: [u8; 3] = [0, 255, 255];
const ROI_COLOUR: Rgb<u8> = Rgb(ROI_RGB);
const TEXT_COLOUR: Rgb<u8> = Rgb([255, 255, 255]);
/// Label glyphs are the 8×8 font scaled by this.
const TEXT_SCALE: u32 = 2;

/// The depth map in the turbo colour map, near = red, far = blue.
pub fn colourise_depth(depth: &DepthMap) -> RgbImage {
    let nearness = depth.nearness();
    let lut: Vec<[u8; 3]> = (0..256).map(|i| colorous::TURBO.eval_rational(i, 256).as_array()).collect();
    let mut out = RgbImage::new(depth.width, depth.height);
    for (p, &n) in out.pixels_mut().zip(&nearness) {
        *p = Rgb(lut[(n.clamp(0.0, 1.0) * 255.0) as usize]);
    }
    out
}

/// Colour of the box of an object about to be hit.
pub const WARNING_RGB: [u8; 3] = [255, 0, 0];

/// A copy of `frame` with the ROI outlined and every detection boxed and labelled with
/// track id, class, confidence, distance and time to collision; objects whose time to collision
/// is under `ttc_warning_s` get a thick warning box.
pub fn annotate(frame: &RgbImage, result: &FrameResult, ttc_warning_s: f32) -> RgbImage {
    let mut out = frame.clone();
    draw_roi(&mut out, &result.roi.boxes);
    for det in &result.detections {
        let (rgb, thickness) = style(det, ttc_warning_s);
        let colour = Rgb(rgb);
        draw_box(&mut out, &det.bbox, colour, thickness as i32);
        draw_label(&mut out, det.bbox.x1 as i32, det.bbox.y1 as i32, &label(det), colour);
    }
    out
}

/// Whether an object is closing in fast enough to warn about.
pub fn is_warning(det: &RangedDetection, ttc_warning_s: f32) -> bool {
    det.ttc_s.is_some_and(|t| t < ttc_warning_s)
}

/// Box colour and line thickness of a detection: its class's, or the warning's; a box predicted
/// by its track (not detected on this frame) is drawn thinner.
pub fn style(det: &RangedDetection, ttc_warning_s: f32) -> ([u8; 3], u32) {
    match (is_warning(det, ttc_warning_s), det.predicted) {
        (true, _) => (WARNING_RGB, 4),
        (false, false) => (class_rgb(det.class_id), 2),
        (false, true) => (class_rgb(det.class_id), 1),
    }
}

/// Outlines the ROI boxes.
pub fn draw_roi(image: &mut RgbImage, boxes: &[BBox]) {
    for b in boxes {
        draw_box(image, b, ROI_COLOUR, 1);
    }
}

fn draw_box(image: &mut RgbImage, b: &BBox, colour: Rgb<u8>, thickness: i32) {
    for t in 0..thickness {
        let w = (b.width() as i32 - 2 * t).max(1) as u32;
        let h = (b.height() as i32 - 2 * t).max(1) as u32;
        draw_hollow_rect_mut(image, Rect::at(b.x1 as i32 + t, b.y1 as i32 + t).of_size(w, h), colour);
    }
}

/// Text on a filled background just above `(x, y)` (inside the image if there is no room).
fn draw_label(image: &mut RgbImage, x: i32, y: i32, text: &str, background: Rgb<u8>) {
    let glyph = 8 * TEXT_SCALE;
    let (tw, th) = (glyph * text.chars().count() as u32 + 4, glyph + 4);
    let x = x.clamp(0, (image.width() as i32 - tw as i32).max(0));
    let y = if y - th as i32 >= 0 { y - th as i32 } else { y.max(0) };
    draw_filled_rect_mut(image, Rect::at(x, y).of_size(tw, th), background);
    for (i, ch) in text.chars().enumerate() {
        let rows = font8x8::legacy::BASIC_LEGACY.get(ch as usize).copied().unwrap_or([0; 8]);
        let gx = x + 2 + (i as u32 * glyph) as i32;
        for (r, bits) in rows.iter().enumerate() {
            for c in 0..8 {
                if bits & (1 << c) == 0 {
                    continue;
                }
                for dy in 0..TEXT_SCALE {
                    for dx in 0..TEXT_SCALE {
                        let px = gx + (c * TEXT_SCALE + dx) as i32;
                        let py = y + 2 + (r as u32 * TEXT_SCALE + dy) as i32;
                        if px >= 0 && py >= 0 && (px as u32) < image.width() && (py as u32) < image.height() {
                            image.put_pixel(px as u32, py as u32, TEXT_COLOUR);
                        }
                    }
                }
            }
        }
    }
}

/// The label of a detection: track id, class, confidence (`pred` for a box its track
/// predicted), metres, and TTC when closing.
pub fn label(det: &RangedDetection) -> String {
    let distance = det.distance_m.map_or_else(|| "?".to_owned(), |d| format!("{d:.1}m"));
    let confidence = if det.predicted { "pred".to_owned() } else { format!("{:.2}", det.confidence) };
    let mut text = format!("{} {confidence} {}", det.class, distance);
    if let Some(id) = det.track_id {
        text = format!("#{id} {text}");
    }
    if let Some(ttc) = det.ttc_s {
        text.push_str(&format!(" TTC {ttc:.1}s"));
    }
    text
}

/// Darkens the frame outside the ROI, so what the detector did not look at stands out.
pub fn shade_outside(image: &mut RgbImage, roi: &Roi) {
    if roi.width != image.width() || roi.height != image.height() {
        return;
    }
    for (p, &inside) in image.pixels_mut().zip(&roi.mask) {
        if !inside {
            p.0 = p.0.map(|v| v / 2);
        }
    }
}

/// A distinct, stable colour per class id.
pub fn class_rgb(class_id: usize) -> [u8; 3] {
    let c = colorous::CATEGORY10[class_id % colorous::CATEGORY10.len()];
    [c.r, c.g, c.b]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(track_id: Option<u64>, ttc_s: Option<f32>) -> RangedDetection {
        RangedDetection {
            class_id: 2,
            class: "car".into(),
            confidence: 0.875,
            bbox: BBox::new(10.0, 20.0, 60.0, 50.0),
            relative_depth: 0.3,
            distance_m: Some(12.34),
            distance_raw_m: Some(12.5),
            distance_sigma_m: None,
            track_id,
            closing_speed_mps: ttc_s.map(|t| 12.34 / t),
            ttc_s,
            ttc_source: None,
            predicted: false,
            centre_offset_m: 0.0,
        }
    }

    #[test]
    fn labels_show_the_track_and_time_to_collision_when_known() {
        assert_eq!(label(&det(None, None)), "car 0.88 12.3m");
        assert_eq!(label(&det(Some(7), None)), "#7 car 0.88 12.3m");
        assert_eq!(label(&det(Some(7), Some(2.46))), "#7 car 0.88 12.3m TTC 2.5s");
        assert_eq!(label(&RangedDetection { predicted: true, ..det(Some(7), None) }), "#7 car pred 12.3m");
    }

    #[test]
    fn objects_closing_in_under_the_threshold_are_warnings() {
        assert_eq!(style(&det(Some(1), Some(2.9)), 3.0), (WARNING_RGB, 4));
        assert_eq!(style(&det(Some(1), Some(3.1)), 3.0), (class_rgb(2), 2));
        assert_eq!(style(&det(Some(1), None), 3.0), (class_rgb(2), 2));
        // The warning box is drawn in the warning colour on the annotated frame.
        let frame = RgbImage::new(80, 60);
        let result = FrameResult {
            frame: 0,
            source: "test".into(),
            timestamp_ms: Some(0.0),
            width: 80,
            height: 60,
            roi: crate::output::RoiSummary { boxes: vec![], fraction: 0.0 },
            detections: vec![det(Some(1), Some(1.0))],
            ran: Default::default(),
            ranging: crate::ranging::RangingInfo {
                method: "depth-metric".into(),
                model: None,
                statistic: None,
                fallback_from: None,
                road_fit: None,
                camera: None,
            },
            timings_ms: Default::default(),
        };
        let out = annotate(&frame, &result, 3.0);
        assert_eq!(out.get_pixel(35, 49).0, WARNING_RGB, "bottom edge of the box");
    }
}
