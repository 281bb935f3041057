//! JSON serialisation: each frame's real result (the default pipeline on it) as the JSON line
//! `--jsonl` and the server write.

mod common;

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use darf_core::FrameResult;

fn output(c: &mut Criterion) {
    let config = common::config();
    let frames = common::frames();
    let mut pipeline = common::load_pipeline(&config);
    let results: Vec<FrameResult> = frames
        .iter()
        .map(|f| {
            let source = f.path.display().to_string();
            pipeline.process(&f.image, 0, &source).unwrap_or_else(|e| panic!("{source}: {e}"))
        })
        .collect();

    let mut group = c.benchmark_group("output/json_line");
    for (frame, result) in frames.iter().zip(&results) {
        let line = result.to_json_line();
        eprintln!("{}: {} detections, {} bytes of JSON", frame.id, result.detections.len(), line.len());
        group.throughput(Throughput::Bytes(line.len() as u64));
        group.bench_function(frame.id, |b| b.iter(|| black_box(result).to_json_line()));
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = common::criterion();
    targets = output
}
criterion_main!(benches);
