//! Depth inference with the default depth net: preprocessing, the network, and its output back
//! at frame resolution, as `DepthEstimator::estimate` does per frame.

mod common;

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};

fn depth(c: &mut Criterion) {
    let config = common::config();
    let mut estimator = common::load_depth(&config);
    let frames = common::frames();
    let mut group = common::inference_group(c, &format!("depth/{}", estimator.name()));
    for frame in &frames {
        group.bench_function(frame.id, |b| {
            b.iter(|| {
                estimator
                    .estimate(black_box(&frame.image))
                    .unwrap_or_else(|e| panic!("depth of {}: {e}", frame.path.display()))
            })
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = common::criterion();
    targets = depth
}
criterion_main!(benches);
