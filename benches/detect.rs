//! Detection with the default detector: on the whole frame (the baseline, `roi::detect_full`)
//! and on the frame's real DARF region (`roi::detect_in_roi`, crops at the full frame's scale),
//! preprocessing, network, decoding and NMS included.

mod common;

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use darf_core::darf::{DarfFilter, Roi};
use darf_core::roi::{detect_full, detect_in_roi};

fn detect(c: &mut Criterion) {
    let config = common::config();
    let frames = common::frames();
    let filter = DarfFilter::new(config.darf.clone());
    let rois: Vec<Roi> = common::depth_maps(&config, &frames).iter().map(|d| filter.apply(d)).collect();
    let mut detector = common::load_detector(&config);
    let (imgsz, thresholds) = (config.detector.imgsz, config.detector.thresholds());

    for (frame, roi) in frames.iter().zip(&rois) {
        let (full, full_cost) = detect_full(detector.as_mut(), &frame.image, imgsz, &thresholds).expect("full-frame detection");
        let (in_roi, roi_cost) = detect_in_roi(detector.as_mut(), &frame.image, roi, imgsz, &thresholds).expect("ROI detection");
        eprintln!(
            "{}: full frame {} detections, {} input px; ROI ({:.0} % of the frame, {} boxes) {} detections, {} runs, {} input px",
            frame.id,
            full.len(),
            full_cost.input_pixels,
            roi.fraction * 100.0,
            roi.boxes.len(),
            in_roi.len(),
            roi_cost.runs,
            roi_cost.input_pixels
        );
    }

    let mut group = common::inference_group(c, "detect/full");
    for frame in &frames {
        group.bench_function(frame.id, |b| {
            b.iter(|| detect_full(detector.as_mut(), black_box(&frame.image), imgsz, &thresholds).expect("full-frame detection"))
        });
    }
    group.finish();

    let mut group = common::inference_group(c, "detect/roi");
    for (frame, roi) in frames.iter().zip(&rois) {
        group.bench_function(frame.id, |b| {
            b.iter(|| detect_in_roi(detector.as_mut(), black_box(&frame.image), roi, imgsz, &thresholds).expect("ROI detection"))
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = common::criterion();
    targets = detect
}
criterion_main!(benches);
