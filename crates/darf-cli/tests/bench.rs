//! `darf-cli bench`: the side-by-side timing report on real frames and video.

mod common;

use common::{darf_sub, shared, stderr};

const KEYS: [&str; 13] = [
    "frames",
    "runs",
    "roi_fraction",
    "detect_full_ms",
    "detect_roi_ms",
    "detect_ratio",
    "pipeline_ms",
    "yolo_full_ms",
    "pipeline_ratio",
    "nodarf_ms",
    "darf_gain",
    "threads",
    "cpu",
];

fn bench_json(input: &str, args: &[&str]) -> serde_json::Value {
    let mut all = vec![input, "--json"];
    all.extend_from_slice(args);
    let out = darf_sub(&["bench"], &all);
    assert!(out.status.success(), "{}", stderr(&out));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

fn f(v: &serde_json::Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("{key} is not a number: {v}"))
}

#[test]
fn bench_on_kitti_frames_reports_every_figure_consistently() {
    let dir = shared().join("data/kitti/image_2");
    let v = bench_json(dir.to_str().unwrap(), &["--runs", "2", "--max-frames", "3"]);
    for key in KEYS {
        assert!(v.get(key).is_some(), "{key} missing: {v}");
    }
    assert_eq!(v["frames"], 3);
    assert_eq!(v["runs"], 2);
    let roi = f(&v, "roi_fraction");
    assert!(roi > 0.0 && roi <= 1.0, "{roi}");
    assert!((f(&v, "detect_ratio") - f(&v, "detect_roi_ms") / f(&v, "detect_full_ms")).abs() < 1e-9);
    assert!((f(&v, "pipeline_ratio") - f(&v, "pipeline_ms") / f(&v, "yolo_full_ms")).abs() < 1e-9);
    assert!((f(&v, "darf_gain") - f(&v, "pipeline_ms") / f(&v, "nodarf_ms")).abs() < 1e-9);
    // The pipeline runs the depth net and a detector: it cannot be cheaper than its detection.
    assert!(f(&v, "pipeline_ms") > f(&v, "detect_roi_ms"), "{v}");
    assert!(f(&v, "nodarf_ms") > f(&v, "detect_full_ms"), "{v}");
    assert!(!v["cpu"].as_str().unwrap().is_empty());
}

#[test]
fn bench_on_a_video_takes_its_first_frames() {
    let video = shared().join("data/video/test_video.mp4");
    let v = bench_json(video.to_str().unwrap(), &["--runs", "1", "--max-frames", "4", "--threads", "1"]);
    assert_eq!(v["frames"], 4);
    assert_eq!(v["threads"], 1);
    // Highway frames: the far road and the sky are left out.
    assert!(f(&v, "roi_fraction") < 0.95, "{v}");
}

#[test]
fn bench_refuses_what_it_cannot_time() {
    let dir = tempfile::tempdir().unwrap();
    let out = darf_sub(&["bench"], &[dir.path().to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("no images"), "{}", stderr(&out));
    let out = darf_sub(&["bench"], &[shared().join("data/kitti/image_2").to_str().unwrap(), "--runs", "0"]);
    assert!(!out.status.success() && stderr(&out).contains("--runs"), "{}", stderr(&out));
}
