//! The Depth-Aware ROI Filter on each frame's real depth map: each step on what it gets inside
//! `DarfFilter::apply` (the working-resolution nearness and the maps of the steps before), and
//! the whole filter.
//!
//! Setup runs the steps once and checks them against `DarfFilter::apply_debug`, so these stay
//! the filter's own steps with its own parameters.

mod common;

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use darf_core::darf::regions::{self, Component};
use darf_core::darf::{edges, smooth, DarfFilter, Roi, WorkingNearness};
use darf_core::depth::DepthMap;
use darf_core::BBox;

/// One frame's depth and every intermediate result of the filter on it.
struct Case {
    id: &'static str,
    depth: DepthMap,
    work: WorkingNearness,
    smoothed: Vec<f32>,
    edges: Vec<bool>,
    near: Vec<bool>,
    components: Vec<Component>,
    kept: Vec<bool>,
    boxes: Vec<BBox>,
    merged: Vec<BBox>,
}

fn case(filter: &DarfFilter, id: &'static str, depth: DepthMap) -> Case {
    let cfg = &filter.config;
    let work = filter.nearness(&depth);
    let p = work.step_params(&filter.config);
    let smoothed = smooth::bilateral(&work.data, work.width, cfg.smooth_radius, cfg.smooth_sigma_space, cfg.smooth_sigma_range);
    let edges = edges::sobel_edges(&smoothed, work.width, p.edge_threshold, cfg.edge_floor);
    let mut near: Vec<bool> = smoothed.iter().map(|&n| n >= work.near_min).collect();
    if cfg.exclude_ground {
        let ground = edges::ground(&smoothed, work.width, p.ground_min_slope, cfg.edge_floor);
        near.iter_mut().zip(&ground).for_each(|(n, g)| *n &= !g);
    }
    let (components, kept) = regions::label(&near, &edges, work.width, work.height, p.min_component_px);
    let boxes = filter.component_boxes(&work, &components, &kept);
    let merged = regions::merge_boxes(boxes.clone(), cfg.box_cost_px);

    let (roi, debug) = filter.apply_debug(&depth);
    let what = "differs from DarfFilter::apply_debug: the bench's steps no longer match the filter";
    assert!(debug.smoothed == smoothed, "{id}: smoothed map {what}");
    assert!(debug.edges == edges, "{id}: edges {what}");
    assert!(debug.near == near, "{id}: near mask {what}");
    assert!(debug.components == components, "{id}: components {what}");
    assert!(roi.boxes == merged, "{id}: ROI boxes {what}");
    eprintln!(
        "{id}: working resolution {}×{}, {} components, {} ROI boxes covering {:.0} % of the frame",
        work.width,
        work.height,
        components.len(),
        merged.len(),
        roi.fraction * 100.0
    );
    Case { id, depth, work, smoothed, edges, near, components, kept, boxes, merged }
}

fn darf(c: &mut Criterion) {
    let config = common::config();
    let frames = common::frames();
    let filter = DarfFilter::new(config.darf.clone());
    let cases: Vec<Case> = frames
        .iter()
        .zip(common::depth_maps(&config, &frames))
        .map(|(frame, depth)| case(&filter, frame.id, depth))
        .collect();
    let cfg = &filter.config;

    let mut group = c.benchmark_group("darf/nearness");
    for k in &cases {
        group.bench_function(k.id, |b| b.iter(|| filter.nearness(black_box(&k.depth))));
    }
    group.finish();

    let mut group = c.benchmark_group("darf/smooth");
    for k in &cases {
        group.bench_function(k.id, |b| {
            b.iter(|| {
                smooth::bilateral(black_box(&k.work.data), k.work.width, cfg.smooth_radius, cfg.smooth_sigma_space, cfg.smooth_sigma_range)
            })
        });
    }
    group.finish();

    let mut group = c.benchmark_group("darf/edges");
    for k in &cases {
        let p = k.work.step_params(&filter.config);
        group.bench_function(k.id, |b| {
            b.iter(|| edges::sobel_edges(black_box(&k.smoothed), k.work.width, p.edge_threshold, cfg.edge_floor))
        });
    }
    group.finish();

    // Off by default (`exclude_ground`), measured all the same.
    let mut group = c.benchmark_group("darf/ground");
    for k in &cases {
        let p = k.work.step_params(&filter.config);
        group.bench_function(k.id, |b| {
            b.iter(|| edges::ground(black_box(&k.smoothed), k.work.width, p.ground_min_slope, cfg.edge_floor))
        });
    }
    group.finish();

    let mut group = c.benchmark_group("darf/components");
    for k in &cases {
        let p = k.work.step_params(&filter.config);
        group.bench_function(k.id, |b| {
            b.iter(|| regions::label(black_box(&k.near), &k.edges, k.work.width, k.work.height, p.min_component_px))
        });
    }
    group.finish();

    let mut group = c.benchmark_group("darf/boxes");
    for k in &cases {
        group.bench_function(k.id, |b| b.iter(|| filter.component_boxes(&k.work, black_box(&k.components), &k.kept)));
    }
    group.finish();

    let mut group = c.benchmark_group("darf/merge");
    for k in &cases {
        group.bench_function(k.id, |b| b.iter_batched(|| k.boxes.clone(), |boxes| regions::merge_boxes(boxes, cfg.box_cost_px), BatchSize::SmallInput));
    }
    group.finish();

    let mut group = c.benchmark_group("darf/roi_mask");
    for k in &cases {
        let (w, h) = (k.depth.width, k.depth.height);
        group.bench_function(k.id, |b| {
            b.iter_batched(|| k.merged.clone(), |boxes| Roi::from_boxes(boxes, w, h), BatchSize::SmallInput)
        });
    }
    group.finish();

    let mut group = c.benchmark_group("darf/filter");
    for k in &cases {
        group.bench_function(k.id, |b| b.iter(|| filter.apply(black_box(&k.depth))));
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = common::criterion();
    targets = darf
}
criterion_main!(benches);
