//! Shared helpers for the integration tests: where the shared models and data are, and the
//! shared KITTI frames' labels.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use darf_core::Config;

/// `../shared` beside the repository (or `DARF_SHARED`).
pub fn shared() -> PathBuf {
    std::env::var_os("DARF_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"))
}

pub fn models() -> PathBuf {
    shared().join("models")
}

pub fn data(rel: &str) -> PathBuf {
    shared().join("data").join(rel)
}

/// The default configuration with the shared models.
pub fn config() -> Config {
    Config::default().with_models_dir(models())
}

pub use darf_core::eval::kitti::Label;

/// The labelled objects (not `DontCare` regions) of a shared KITTI frame.
pub fn read_labels(stem: &str) -> Vec<Label> {
    let path = data("kitti/label_2").join(format!("{stem}.txt"));
    let labels = darf_core::eval::kitti::read_labels(&path).unwrap_or_else(|e| panic!("{e}"));
    labels.into_iter().filter(|l| !l.is_dont_care()).collect()
}

/// The stems of the shared KITTI frames, sorted.
pub fn kitti_stems() -> Vec<String> {
    let mut stems: Vec<String> = std::fs::read_dir(data("kitti/image_2"))
        .expect("shared KITTI frames")
        .filter_map(|e| e.ok())
        .filter_map(|e| e.path().file_stem().map(|s| s.to_string_lossy().into_owned()))
        .collect();
    stems.sort();
    stems
}
