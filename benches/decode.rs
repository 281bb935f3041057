//! Image decoding: each frame's file bytes (PNG for KITTI, JPEG for the dashcam frame) to RGB,
//! as `darf-cli` and `darf-server` decode what they read.

mod common;

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use darf_core::input::decode_image;

fn decode(c: &mut Criterion) {
    let mut group = c.benchmark_group("decode");
    for frame in common::frames() {
        group.throughput(Throughput::Bytes(frame.bytes.len() as u64));
        group.bench_function(frame.id, |b| {
            b.iter(|| decode_image(black_box(&frame.bytes), frame.id).expect("the frame decoded once already"))
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = common::criterion();
    targets = decode
}
criterion_main!(benches);
