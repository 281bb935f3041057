//! Shared helpers for the integration tests: where the shared models and data are, and a
//! minimal reader of KITTI object labels.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use darf_core::{BBox, Config};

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

/// One labelled object of a KITTI `label_2` file.
#[derive(Debug, Clone)]
pub struct Label {
    pub class: String,
    pub truncated: f32,
    pub occluded: i32,
    pub bbox: BBox,
    /// Forward distance of the object's bottom centre, metres.
    pub z: f32,
}

impl Label {
    /// KITTI's "moderate" objects: at least 25 px tall, at most partly occluded, ≤ 30 % truncated.
    pub fn is_moderate(&self) -> bool {
        self.bbox.height() >= 25.0 && self.occluded <= 1 && self.truncated <= 0.3
    }
}

pub fn read_labels(stem: &str) -> Vec<Label> {
    let path = data("kitti/label_2").join(format!("{stem}.txt"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|line| {
            let f: Vec<&str> = line.split_whitespace().collect();
            let num = |i: usize| f[i].parse::<f32>().unwrap_or_else(|_| panic!("{}: bad field {i} in `{line}`", path.display()));
            Label {
                class: f[0].to_owned(),
                truncated: num(1),
                occluded: f[2].parse().unwrap_or(3),
                bbox: BBox::new(num(4), num(5), num(6), num(7)),
                z: num(13),
            }
        })
        .filter(|l| l.class != "DontCare")
        .collect()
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
