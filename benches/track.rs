//! Tracking: one tracker update per frame, for scenes of 5, 20 and 50 objects moving and
//! changing distance, with detector-like jitter, a low-confidence tail and objects appearing
//! and leaving. The target is well under 1 ms per frame.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use darf_core::track::{TrackInput, Tracker, TrackerConfig};
use darf_core::BBox;

const FRAMES: usize = 60;
const FPS: f64 = 10.0;

/// A deterministic scene: object `i` drifts sideways and approaches or recedes; every seventh
/// frame of every fifth object is missed, and a third of the objects score under 0.5.
fn scene(objects: usize) -> Vec<Vec<TrackInput>> {
    let mut noise = 0x2545_f491_u32;
    let mut jitter = move || {
        noise ^= noise << 13;
        noise ^= noise >> 17;
        noise ^= noise << 5;
        (noise % 1000) as f32 / 1000.0 - 0.5
    };
    (0..FRAMES)
        .map(|f| {
            let t = f as f32 / FPS as f32;
            (0..objects)
                .filter(|i| !(i % 5 == 0 && f % 7 == 3))
                .map(|i| {
                    let z = 8.0 + (i % 10) as f32 * 4.0 + (i as f32 - objects as f32 / 2.0).signum() * t;
                    let h = 900.0 / z;
                    let cx = 60.0 + (i as f32 * 1180.0 / objects as f32) + 15.0 * t + jitter() * 2.0;
                    let cy = 180.0 + (i % 3) as f32 * 20.0;
                    TrackInput {
                        bbox: BBox::new(cx - 0.8 * h, cy - h / 2.0, cx + 0.8 * h, cy + h / 2.0),
                        confidence: if i % 3 == 0 { 0.35 } else { 0.8 } + jitter() * 0.1,
                        class_id: i % 2 * 2,
                        distance_m: Some(z * (1.0 + jitter() * 0.1)),
                        centre_offset_m: 0.0,
                        cut: Default::default(),
                        horizon: None,
                        prior: None,
                        articulated: i % 2 == 0,
                    }
                })
                .collect()
        })
        .collect()
}

fn track(c: &mut Criterion) {
    let mut group = c.benchmark_group("track/update");
    for objects in [5, 20, 50] {
        let frames = scene(objects);
        group.throughput(Throughput::Elements(FRAMES as u64));
        group.bench_with_input(BenchmarkId::from_parameter(format!("{objects}_objects")), &frames, |b, frames| {
            b.iter(|| {
                let mut tracker = Tracker::new(TrackerConfig::default());
                for (f, dets) in frames.iter().enumerate() {
                    black_box(tracker.update(f as f64 / FPS, black_box(dets)));
                }
            })
        });
    }
    group.finish();
}

criterion_group!(benches, track);
criterion_main!(benches);
