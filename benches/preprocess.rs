//! Preprocessing: the frame to the networks' input tensors, as the default detector and depth
//! net do it, and the depth net's output back to frame resolution.
//!
//! - detector (Ultralytics, dynamic input): the frame's long side to `imgsz`, sides rounded up
//!   to the stride, centred letterbox on grey 114, RGB `/255`;
//! - depth (RT-MonoDepth-S): the frame stretched to 640×192, RGB `/255`; its 640×192 output
//!   resampled bilinearly to the frame.
//!
//! `resize` is the resampling alone, `normalise` the tensor from an image already at size
//! (padding, scaling, channel planes), `letterbox` and `input` the whole of it as the models
//! call it.

mod common;

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use darf_core::depth::DepthPreset;
use darf_core::preprocess::{resample_plane, resize_rgb, to_chw, Letterbox, Normalization, PadAlign};
use image::RgbImage;

/// RT-MonoDepth-S's fixed input size (the default depth preset).
const DEPTH_INPUT: (u32, u32) = (640, 192);

/// One frame and what each step starts from.
struct Case {
    frame: common::Frame,
    /// The detector's input size for the whole frame.
    detector_input: (u32, u32),
    /// The frame resized into the detector's letterbox, and into the depth input.
    detector_resized: RgbImage,
    depth_resized: RgbImage,
    /// A depth-net-sized output plane.
    depth_output: Vec<f32>,
}

fn preprocess(c: &mut Criterion) {
    let config = common::config();
    assert_eq!(
        config.depth.preset,
        DepthPreset::Rtmonodepth,
        "the depth preprocessing here is RT-MonoDepth's; the default preset changed"
    );
    let shape = common::load_detector(&config).input_shape();
    let (dw, dh) = DEPTH_INPUT;
    let cases: Vec<Case> = common::frames()
        .into_iter()
        .map(|frame| {
            let (w, h) = frame.image.dimensions();
            let input = shape.size_for(w, h, shape.frame_scale(w, h, config.detector.imgsz));
            let lb = Letterbox::fit(w, h, input.0, input.1, PadAlign::Centre);
            eprintln!("{}: detector input {}×{} (image {}×{} inside)", frame.id, input.0, input.1, lb.inner_w, lb.inner_h);
            Case {
                detector_input: input,
                detector_resized: resized(&frame.image, lb.inner_w, lb.inner_h),
                depth_resized: resized(&frame.image, dw, dh),
                // Values do not change the cost of bilinear resampling: a ramp stands in for disparity.
                depth_output: (0..(dw * dh) as usize).map(|i| (i % dw as usize) as f32 / dw as f32).collect(),
                frame,
            }
        })
        .collect();
    let letterbox = |case: &Case| {
        let (w, h) = case.frame.image.dimensions();
        Letterbox::fit(w, h, case.detector_input.0, case.detector_input.1, PadAlign::Centre)
    };
    let mut tensor = Vec::new();

    let mut group = c.benchmark_group("preprocess/detector_resize");
    for case in &cases {
        let lb = letterbox(case);
        group.bench_function(case.frame.id, |b| {
            b.iter(|| resize_rgb(black_box(&case.frame.image), lb.inner_w, lb.inner_h))
        });
    }
    group.finish();

    let mut group = c.benchmark_group("preprocess/detector_normalise");
    for case in &cases {
        let lb = letterbox(case);
        group.bench_function(case.frame.id, |b| {
            b.iter(|| to_chw(black_box(&case.detector_resized), &lb, &Normalization::UNIT, 114, &mut tensor))
        });
    }
    group.finish();

    let mut group = c.benchmark_group("preprocess/detector_letterbox");
    for case in &cases {
        group.bench_function(case.frame.id, |b| {
            b.iter(|| to_chw(black_box(&case.frame.image), &letterbox(case), &Normalization::UNIT, 114, &mut tensor))
        });
    }
    group.finish();

    let mut group = c.benchmark_group("preprocess/depth_resize");
    for case in &cases {
        group.bench_function(case.frame.id, |b| {
            b.iter(|| resize_rgb(black_box(&case.frame.image), dw, dh))
        });
    }
    group.finish();

    let mut group = c.benchmark_group("preprocess/depth_normalise");
    for case in &cases {
        let (w, h) = case.frame.image.dimensions();
        let lb = Letterbox::stretch(w, h, dw, dh);
        group.bench_function(case.frame.id, |b| {
            b.iter(|| to_chw(black_box(&case.depth_resized), &lb, &Normalization::UNIT, 0, &mut tensor))
        });
    }
    group.finish();

    let mut group = c.benchmark_group("preprocess/depth_input");
    for case in &cases {
        let (w, h) = case.frame.image.dimensions();
        group.bench_function(case.frame.id, |b| {
            b.iter(|| to_chw(black_box(&case.frame.image), &Letterbox::stretch(w, h, dw, dh), &Normalization::UNIT, 0, &mut tensor))
        });
    }
    group.finish();

    let mut group = c.benchmark_group("preprocess/depth_resample");
    for case in &cases {
        let (w, h) = case.frame.image.dimensions();
        group.bench_function(case.frame.id, |b| {
            b.iter(|| {
                resample_plane(black_box(&case.depth_output), dw as usize, (0.0, 0.0, dw as f32, dh as f32), w as usize, h as usize)
            })
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = common::criterion();
    targets = preprocess
}
criterion_main!(benches);

/// The frame at `width × height`, resized as the pipeline resizes it.
fn resized(image: &RgbImage, width: u32, height: u32) -> RgbImage {
    RgbImage::from_raw(width, height, resize_rgb(image, width, height)).expect("resize_rgb returns width × height RGB pixels")
}
