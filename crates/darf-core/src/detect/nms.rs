//! Class-aware non-maximum suppression.

use super::Detection;

/// Keeps the best-scoring box among those of the same class overlapping by more than `iou`.
/// The result is sorted by confidence, highest first.
pub fn nms(mut dets: Vec<Detection>, iou: f32) -> Vec<Detection> {
    dets.sort_by(|a, b| b.confidence.total_cmp(&a.confidence));
    let mut kept: Vec<Detection> = Vec::with_capacity(dets.len().min(64));
    for det in dets {
        let suppressed = kept.iter().any(|k| k.class_id == det.class_id && k.bbox.iou(&det.bbox) > iou);
        if !suppressed {
            kept.push(det);
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::BBox;

    fn det(class_id: usize, confidence: f32, x: f32) -> Detection {
        Detection { class_id, class: String::new(), confidence, bbox: BBox::new(x, 0.0, x + 10.0, 10.0) }
    }

    #[test]
    fn suppresses_same_class_only() {
        let out = nms(vec![det(0, 0.5, 1.0), det(0, 0.9, 0.0), det(1, 0.4, 0.0), det(0, 0.3, 50.0)], 0.45);
        let kept: Vec<_> = out.iter().map(|d| (d.class_id, d.confidence)).collect();
        assert_eq!(kept, [(0, 0.9), (1, 0.4), (0, 0.3)]);
    }
}
