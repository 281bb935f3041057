//! Drawing results for people: boxes, labels, the ROI outline, and a colourised depth map.

use image::{Rgb, RgbImage};
use imageproc::drawing::{draw_filled_rect_mut, draw_hollow_rect_mut, draw_line_segment_mut};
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
        draw_box(&mut out, &det.bbox, Rgb(rgb), thickness as i32);
    }
    for placed in place_labels(result, ttc_warning_s) {
        let det = &result.detections[placed.detection];
        let (rgb, _) = style(det, ttc_warning_s);
        if placed.leader {
            let (r, b) = (placed.rect, det.bbox);
            let from = (r.x1 + 2.0, if r.y2 <= b.y1 { r.y2 } else { r.y1 });
            let to = (b.x1, if r.y2 <= b.y1 { b.y1 } else { b.y2 });
            draw_line_segment_mut(&mut out, from, to, Rgb(rgb));
        }
        draw_label(&mut out, &placed, Rgb(rgb));
    }
    out
}

/// A label put where it covers no other: its detection, its text, its rectangle and the scale
/// of its 8×8 glyphs.
#[derive(Debug, Clone, PartialEq)]
pub struct PlacedLabel {
    pub detection: usize,
    pub text: String,
    pub rect: BBox,
    pub scale: u32,
    /// Set away from its box: a line joins the two.
    pub leader: bool,
}

/// Where each detection's label goes so that no two cover each other. Warnings first, then
/// the nearest objects. Each label takes the first free place of: above its box, below it,
/// inside its top, beside it, then rows further above and below; where none is free it is
/// shortened (no confidence, then no class, then only the distance) and tried again, and then
/// in glyphs half the size. A label set rows away from its box gets a leader line to it; one
/// with no free place at all is left out.
pub fn place_labels(result: &FrameResult, ttc_warning_s: f32) -> Vec<PlacedLabel> {
    let (w, h) = (result.width as f32, result.height as f32);
    let mut order: Vec<usize> = (0..result.detections.len()).collect();
    let nearness = |d: &RangedDetection| d.distance_m.unwrap_or(f32::INFINITY);
    order.sort_by(|&a, &b| {
        let (a, b) = (&result.detections[a], &result.detections[b]);
        is_warning(b, ttc_warning_s).cmp(&is_warning(a, ttc_warning_s)).then(nearness(a).total_cmp(&nearness(b)))
    });
    let mut placed: Vec<PlacedLabel> = Vec::new();
    for i in order {
        let det = &result.detections[i];
        let b = det.bbox;
        let free = |rect: &BBox, placed: &[PlacedLabel]| placed.iter().all(|p| p.rect.intersection(rect) <= 0.0);
        // Places beside the box first, with ever shorter texts; then rows further away.
        'found: for scale in [TEXT_SCALE, 1] {
            for row in 0..=3 {
                for text in label_variants(det) {
                    let (tw, th) = label_size(&text, scale);
                    if tw > w || th > h {
                        continue;
                    }
                    let step = row as f32 * th;
                    let candidates: Vec<(f32, f32)> = if row == 0 {
                        vec![(b.x1, b.y1 - th), (b.x1, b.y2), (b.x1, b.y1), (b.x2 - tw, b.y1 - th), (b.x2 - tw, b.y2), (b.x2, b.y1), (b.x1 - tw, b.y1)]
                    } else {
                        vec![(b.x1, b.y1 - th - step), (b.x1, b.y2 + step), (b.x2 - tw, b.y1 - th - step), (b.x2 - tw, b.y2 + step)]
                    };
                    for (x, y) in candidates {
                        let (x, y) = (x.clamp(0.0, w - tw), y.clamp(0.0, h - th));
                        let rect = BBox::new(x, y, x + tw, y + th);
                        if free(&rect, &placed) {
                            placed.push(PlacedLabel { detection: i, text, rect, scale, leader: row > 0 });
                            break 'found;
                        }
                    }
                }
            }
        }
    }
    placed
}

/// A detection's label, then shorter forms of it for crowded places.
fn label_variants(det: &RangedDetection) -> Vec<String> {
    let distance = det.distance_m.map_or_else(|| "?".to_owned(), |d| format!("{d:.1}m"));
    let confidence = if det.predicted { "pred".to_owned() } else { format!("{:.2}", det.confidence) };
    let id = det.track_id.map(|id| format!("#{id} ")).unwrap_or_default();
    let ttc = det.ttc_s.map(|t| format!(" TTC {t:.1}s")).unwrap_or_default();
    let class = &det.class;
    let mut variants = vec![
        format!("{id}{class} {confidence} {distance}{ttc}"),
        format!("{id}{class} {distance}{ttc}"),
        format!("{id}{distance}{ttc}"),
        distance,
    ];
    variants.dedup();
    variants
}

/// Width and height of a label's rectangle at glyph `scale`, px.
fn label_size(text: &str, scale: u32) -> (f32, f32) {
    let glyph = (8 * scale) as f32;
    (glyph * text.chars().count() as f32 + 4.0, glyph + 4.0)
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

/// A label's text on its filled rectangle.
fn draw_label(image: &mut RgbImage, placed: &PlacedLabel, background: Rgb<u8>) {
    let (scale, glyph) = (placed.scale, 8 * placed.scale);
    let (text, r) = (&placed.text, &placed.rect);
    let (x, y) = (r.x1 as i32, r.y1 as i32);
    draw_filled_rect_mut(image, Rect::at(x, y).of_size(r.width() as u32, r.height() as u32), background);
    for (i, ch) in text.chars().enumerate() {
        let rows = font8x8::legacy::BASIC_LEGACY.get(ch as usize).copied().unwrap_or([0; 8]);
        let gx = x + 2 + (i as u32 * glyph) as i32;
        for (r, bits) in rows.iter().enumerate() {
            for c in 0..8 {
                if bits & (1 << c) == 0 {
                    continue;
                }
                for dy in 0..scale {
                    for dx in 0..scale {
                        let px = gx + (c * scale + dx) as i32;
                        let py = y + 2 + (r as u32 * scale + dy) as i32;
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
    label_variants(det).swap_remove(0)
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
    fn crowded_labels_never_cover_each_other() {
        // Five cars side by side and one in front of them, as in a queue at a junction.
        let mut dets: Vec<RangedDetection> = (0..5)
            .map(|i| RangedDetection {
                bbox: BBox::new(100.0 + 60.0 * i as f32, 200.0, 170.0 + 60.0 * i as f32, 260.0),
                distance_m: Some(20.0 + i as f32),
                track_id: Some(i as u64 + 1),
                ..det(None, None)
            })
            .collect();
        dets.push(RangedDetection { bbox: BBox::new(150.0, 230.0, 400.0, 360.0), distance_m: Some(8.0), ttc_s: Some(1.2), ..det(Some(9), None) });
        let result = FrameResult::with_detections(640, 360, 0.0, dets);
        let placed = place_labels(&result, 3.0);
        for (i, a) in placed.iter().enumerate() {
            assert!(a.rect.x1 >= 0.0 && a.rect.y1 >= 0.0 && a.rect.x2 <= 640.0 && a.rect.y2 <= 360.0, "{a:?}");
            for b in &placed[i + 1..] {
                assert!(a.rect.intersection(&b.rect) <= 0.0, "{a:?} covers {b:?}");
            }
        }
        // The warning is placed first, whole; none is dropped.
        assert_eq!(placed[0].detection, 5);
        assert!(placed[0].text.contains("TTC 1.2s"), "{placed:?}");
        assert_eq!(placed.len(), 6, "{placed:?}");
        // Each stays near its box: beside it, or a few rows away with a leader line.
        for p in &placed {
            let b = result.detections[p.detection].bbox;
            let gap = (b.y1 - p.rect.y2).max(p.rect.y1 - b.y2).max(0.0);
            assert!(gap <= 3.0 * p.rect.height(), "{p:?}");
            assert_eq!(p.leader, gap > 0.0, "{p:?}");
        }
    }

    #[test]
    fn objects_closing_in_under_the_threshold_are_warnings() {
        assert_eq!(style(&det(Some(1), Some(2.9)), 3.0), (WARNING_RGB, 4));
        assert_eq!(style(&det(Some(1), Some(3.1)), 3.0), (class_rgb(2), 2));
        assert_eq!(style(&det(Some(1), None), 3.0), (class_rgb(2), 2));
        // The warning box is drawn in the warning colour on the annotated frame.
        let frame = RgbImage::new(80, 60);
        let result = FrameResult::with_detections(80, 60, 0.0, vec![det(Some(1), Some(1.0))]);
        let out = annotate(&frame, &result, 3.0);
        assert_eq!(out.get_pixel(35, 49).0, WARNING_RGB, "bottom edge of the box");
    }
}
