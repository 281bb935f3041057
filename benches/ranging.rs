//! Ranging each frame's real detections on its real depth map, with `Ranger::range_frame` as
//! the pipeline calls it: the default method without a camera (`depth-metric` with the default
//! metric depth net), and on the KITTI frame with its calibration (`fused`, the road-plane fit
//! included), as `darf-cli eval kitti` runs. The dashcam frame's intrinsics are unknown.

mod common;

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use darf_core::ranging::camera::Camera;
use darf_core::ranging::Ranger;
use darf_core::{BBox, FrameOutput};

/// KITTI's camera height above the road, as the evaluation uses.
const KITTI_CAMERA_HEIGHT_M: f64 = 1.65;

fn ranging(c: &mut Criterion) {
    let config = common::config();
    let frames = common::frames();
    let mut pipeline = common::load_pipeline(&config);
    let outputs: Vec<FrameOutput> = frames
        .iter()
        .map(|f| pipeline.process_with_maps(&f.image, 0, f.id).unwrap_or_else(|e| panic!("{}: {e}", f.path.display())))
        .collect();
    let objects = |out: &FrameOutput| -> Vec<(String, BBox)> {
        out.result.detections.iter().map(|d| (d.class.clone(), d.bbox)).collect()
    };
    let kind = pipeline.depth_estimator().kind();

    // (group, frame index, ranger)
    let mut runs: Vec<(String, usize, Ranger)> = Vec::new();
    let default_ranger = pipeline.ranger().clone();
    for i in 0..frames.len() {
        runs.push((format!("ranging/{}", default_ranger.method()), i, default_ranger.clone()));
    }
    let kitti = frames.iter().position(|f| f.id.starts_with("kitti")).expect("a KITTI frame");
    let calib = common::data("kitti/calib/000003.txt");
    let camera = Camera::from_kitti_calib(&calib, KITTI_CAMERA_HEIGHT_M).unwrap_or_else(|e| panic!("{}: {e}", calib.display()));
    let fused = Ranger::new(&config.ranging, Some(camera), kind).unwrap_or_else(|e| panic!("ranging with a camera: {e}"));
    runs.push((format!("ranging/{}", fused.method()), kitti, fused));

    for (name, i, ranger) in &runs {
        let owned = objects(&outputs[*i]);
        let objects: Vec<(&str, BBox)> = owned.iter().map(|(c, b)| (c.as_str(), *b)).collect();
        let depth = outputs[*i].depth.as_deref().expect("a still image has its depth");
        let ranged = ranger.range_frame(depth, &objects);
        let found = ranged.ranges.iter().filter(|r| r.distance_m.is_some()).count();
        eprintln!(
            "{name}/{}: {} objects, {found} with metres, method used {}",
            frames[*i].id,
            objects.len(),
            ranged.info.method
        );
        c.benchmark_group(name.as_str())
            .bench_function(frames[*i].id, |b| b.iter(|| ranger.range_frame(black_box(depth), black_box(&objects))));
    }
}

criterion_group! {
    name = benches;
    config = common::criterion();
    targets = ranging
}
criterion_main!(benches);
