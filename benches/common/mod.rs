//! What the benches share: the two input frames, the models (loaded once per bench binary), and
//! the measurement settings.
//!
//! A new bench is one file in `benches/` with `mod common;`, a `[[bench]]` entry with
//! `harness = false` in the root `Cargo.toml`, and groups named `stage/step` with one
//! benchmark per frame (`frame.id`), so ids read `stage/step/kitti_1242x375`.
#![allow(dead_code)]

use std::path::PathBuf;
use std::time::Duration;

use criterion::measurement::WallTime;
use criterion::{BenchmarkGroup, Criterion, SamplingMode};
use darf_core::depth::{DepthEstimator, DepthMap};
use darf_core::detect::{self, Detector};
use darf_core::input::decode_image;
use darf_core::{Config, Pipeline};
use image::RgbImage;

// Where the shared models and data are: the integration tests' rules (`../shared` beside the
// repository, or `DARF_SHARED`).
#[path = "../../tests/common/mod.rs"]
mod shared;

/// The default configuration with the shared models.
pub fn config() -> Config {
    shared::config()
}

/// A file of the shared data.
pub fn data(rel: &str) -> PathBuf {
    shared::data(rel)
}

/// One input frame, encoded and decoded.
pub struct Frame {
    /// The benchmark id: where the frame is from and its size.
    pub id: &'static str,
    pub path: PathBuf,
    /// The file's bytes, as a decoder gets them.
    pub bytes: Vec<u8>,
    pub image: RgbImage,
}

/// The frames every stage is measured on: a KITTI frame (PNG) and a 720p dashcam frame (JPEG).
///
/// DARF keeps the whole of every shared KITTI frame (narrow streets, everything within the near
/// range), so the dashcam frame is one where it keeps part (about 60 %, two boxes): there
/// detection on the ROI runs on crops, as it does on open roads.
pub const FRAMES: [(&str, &str, (u32, u32)); 2] = [
    ("kitti_1242x375", "kitti/image_2/000003.png", (1242, 375)),
    ("street_1280x720", "street/test3.jpg", (1280, 720)),
];

/// Reads and decodes [`FRAMES`]; a missing or changed file stops the bench naming it.
pub fn frames() -> Vec<Frame> {
    FRAMES
        .iter()
        .map(|&(id, rel, size)| {
            let path = data(rel);
            let bytes = std::fs::read(&path).unwrap_or_else(|e| {
                panic!("cannot read the shared frame {}: {e} (the shared data sits in ../shared beside the repository, or set DARF_SHARED)", path.display())
            });
            let image = decode_image(&bytes, &path.display().to_string()).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(image.dimensions(), size, "{} is not the {id} frame", path.display());
            Frame { id, path, bytes, image }
        })
        .collect()
}

/// The default depth network, from the shared models.
pub fn load_depth(config: &Config) -> Box<dyn DepthEstimator> {
    let path = config.depth_model_path();
    config
        .depth
        .preset
        .load(&path, &config.runtime)
        .unwrap_or_else(|e| panic!("cannot load the depth model {}: {e}", path.display()))
}

/// The default detector, from the shared models.
pub fn load_detector(config: &Config) -> Box<dyn Detector> {
    let path = config.detector_model_path();
    detect::load(&path, config.detector.format, &config.runtime)
        .unwrap_or_else(|e| panic!("cannot load the detector {}: {e}", path.display()))
}

/// The whole pipeline with the default models.
pub fn load_pipeline(config: &Config) -> Pipeline {
    Pipeline::new(config).unwrap_or_else(|e| {
        panic!("cannot load the pipeline (models in {}): {e}", config.models_dir.display())
    })
}

/// The real depth map of each frame.
pub fn depth_maps(config: &Config, frames: &[Frame]) -> Vec<DepthMap> {
    let mut estimator = load_depth(config);
    frames
        .iter()
        .map(|f| estimator.estimate(&f.image).unwrap_or_else(|e| panic!("depth of {}: {e}", f.path.display())))
        .collect()
}

/// Settings for the CPU stages (microseconds to milliseconds): short warm-up and measurement,
/// so that the whole `cargo bench` stays within minutes on a small machine.
pub fn criterion() -> Criterion {
    Criterion::default().warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(3))
}

/// A group for network inference (tens of milliseconds a run): ten samples of equal size.
pub fn inference_group<'a>(c: &'a mut Criterion, name: &str) -> BenchmarkGroup<'a, WallTime> {
    let mut group = c.benchmark_group(name);
    group
        .sample_size(10)
        .sampling_mode(SamplingMode::Flat)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(5));
    group
}
