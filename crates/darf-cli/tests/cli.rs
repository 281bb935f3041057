//! `darf-cli` as a user runs it: real models, real frames, and bad input.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{darf, darf_sub, jsonl, shared, stderr};

fn kitti(stem: &str) -> PathBuf {
    shared().join("data/kitti/image_2").join(format!("{stem}.png"))
}

fn schema() -> jsonschema::Validator {
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../schema/frame.schema.json")).unwrap();
    jsonschema::validator_for(&serde_json::from_str(&text).unwrap()).expect("schema compiles")
}

/// A 0×0 PNG: valid signature and chunks, zero dimensions.
const EMPTY_PNG: [u8; 65] = [
    0x89, 0x50, 0x4e, 0x47, 0x0d, 0x0a, 0x1a, 0x0a, 0x00, 0x00, 0x00, 0x0d, 0x49, 0x48, 0x44, 0x52, 0x00, 0x00,
    0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x08, 0x02, 0x00, 0x00, 0x00, 0xb4, 0xe9, 0xeb, 0x45, 0x00, 0x00, 0x00,
    0x08, 0x49, 0x44, 0x41, 0x54, 0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01, 0x48, 0x06, 0x89, 0xd2, 0x00,
    0x00, 0x00, 0x00, 0x49, 0x45, 0x4e, 0x44, 0xae, 0x42, 0x60, 0x82,
];

#[test]
fn folder_with_bad_images_processes_the_good_ones() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(kitti("000003"), dir.path().join("a.png")).unwrap();
    std::fs::copy(kitti("000010"), dir.path().join("c.png")).unwrap();
    std::fs::write(dir.path().join("b.png"), b"this is not a PNG").unwrap();
    std::fs::write(dir.path().join("d.png"), EMPTY_PNG).unwrap();
    let bytes = std::fs::read(kitti("000001")).unwrap();
    std::fs::write(dir.path().join("e.png"), &bytes[..bytes.len() / 3]).unwrap();
    let jpeg = std::fs::read(shared().join("data/street/bus.jpg")).unwrap();
    std::fs::write(dir.path().join("f.jpg"), &jpeg[..jpeg.len() / 2]).unwrap();
    std::fs::write(dir.path().join("notes.txt"), b"ignored").unwrap();
    let out_path = dir.path().join("out.jsonl");

    let out = darf(&[dir.path().to_str().unwrap(), "--jsonl", out_path.to_str().unwrap()]);
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    for bad in ["b.png", "d.png", "e.png", "f.jpg"] {
        assert!(err.lines().any(|l| l.starts_with("error:") && l.contains(bad)), "{bad} not reported: {err}");
    }
    assert!(err.contains("not an image"), "{err}");
    assert!(err.contains("d.png: cannot decode: Format error decoding Png: Invalid image dimensions"), "{err}");
    assert!(err.contains("e.png: cannot decode: unexpected end of file"), "{err}");

    assert!(err.contains("f.jpg: truncated JPEG"), "{err}");
    let lines = jsonl(&out_path);
    assert_eq!(lines.len(), 6);
    let validator = schema();
    for line in &lines {
        assert!(validator.is_valid(line), "{line}");
    }
    let ok: Vec<_> = lines.iter().filter(|l| l.get("error").is_none()).collect();
    assert_eq!(ok.len(), 2);
    assert!(ok[0]["source"].as_str().unwrap().ends_with("a.png"));
    let cars = ok[0]["detections"].as_array().unwrap().iter().filter(|d| d["class"] == "car").count();
    assert!(cars >= 1);
}

#[test]
fn jsonl_to_stdout_has_the_documented_fields() {
    let out = darf(&[kitti("000003").to_str().unwrap(), "--jsonl", "-", "--quiet"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 1);
    let r = &lines[0];
    assert!(schema().is_valid(r), "{r}");
    assert_eq!((r["frame"].as_u64(), r["width"].as_u64(), r["height"].as_u64()), (Some(0), Some(1242), Some(375)));
    for key in ["depth", "darf", "detect", "ranging", "total"] {
        assert!(r["timings_ms"][key].as_f64().unwrap() >= 0.0);
    }
    let det = &r["detections"][0];
    for key in ["class_id", "class", "confidence", "bbox", "relative_depth", "distance_m"] {
        assert!(det.get(key).is_some(), "missing {key} in {det}");
    }
}

#[test]
fn save_dir_writes_annotated_frames_and_depth() {
    let dir = tempfile::tempdir().unwrap();
    let out = darf(&[kitti("000003").to_str().unwrap(), "--save-dir", dir.path().to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let annotated = image::open(dir.path().join("000003.darf.png")).unwrap().to_rgb8();
    let depth = image::open(dir.path().join("000003.depth.png")).unwrap().to_rgb8();
    assert_eq!(annotated.dimensions(), (1242, 375));
    assert_eq!(depth.dimensions(), (1242, 375));
    // Something was drawn: the annotated frame differs from the source.
    let source = image::open(kitti("000003")).unwrap().to_rgb8();
    let changed = annotated.pixels().zip(source.pixels()).filter(|(a, b)| a != b).count();
    assert!(changed > 1000, "{changed} pixels changed");
    assert!(stderr(&out).contains("car"), "{}", stderr(&out));
}

#[test]
fn a_non_image_file_is_refused_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("video.txt");
    std::fs::write(&path, b"plain text").unwrap();
    let out = darf(&[path.to_str().unwrap()]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(err.contains("video.txt") && err.contains("not a video FFmpeg can read"), "{err}");
}

#[test]
fn a_missing_input_or_model_is_an_error_not_a_panic() {
    let out = darf(&["/nonexistent/frames"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("/nonexistent/frames"), "{}", stderr(&out));

    let out = darf(&[kitti("000003").to_str().unwrap(), "--detector", "missing_detector.onnx"]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(err.contains("missing_detector.onnx") && err.contains("not found"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn a_model_with_the_wrong_contract_is_refused() {
    let detector = shared().join("models/yolov8n_dyn_fp32.onnx");
    let out = darf(&[kitti("000003").to_str().unwrap(), "--depth-model", detector.to_str().unwrap()]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(err.contains("rtmonodepth contract") && err.contains("[1, 84, ?]"), "{err}");
}

#[test]
fn a_missing_onnx_runtime_names_the_setup_command() {
    let out = Command::new(env!("CARGO_BIN_EXE_darf-cli"))
        .args(["--models", shared().join("models").to_str().unwrap(), kitti("000003").to_str().unwrap()])
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")
        .output()
        .unwrap();
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(err.contains("scripts/setup.sh") && err.contains("1.31"), "{err}");
}

#[test]
fn print_config_round_trips_and_options_override_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("darf.toml");
    std::fs::write(&cfg, "[detector]\nconfidence = 0.5\n[darf]\nnear_range_m = 20.0\n").unwrap();
    let out = darf(&["--config", cfg.to_str().unwrap(), "--conf", "0.3", "--no-darf", "--print-config"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8(out.stdout).unwrap();
    let printed = darf_core::Config::from_toml_str(&text).expect("printed config parses");
    assert_eq!(printed.detector.confidence, 0.3);
    assert_eq!(printed.darf.near_range_m, 20.0);
    assert!(!printed.darf.enabled);

    std::fs::write(&cfg, "[darf]\nnear_treshold = 0.5\n").unwrap();
    let out = darf(&["--config", cfg.to_str().unwrap(), "--print-config"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("near_treshold"), "{}", stderr(&out));
}

#[test]
fn no_darf_runs_the_full_frame() {
    let out = darf(&[kitti("000003").to_str().unwrap(), "--no-darf", "--jsonl", "-", "-q"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["roi"]["fraction"], 1.0);
}

fn kitti_dir() -> PathBuf {
    shared().join("data/kitti")
}

/// Samples on the thesis's polynomial at 2–5 m, with a little deterministic spread.
fn thesis_like_samples(path: &Path) {
    let mut text = String::from("relative_depth,distance_m,class\n");
    for (i, x) in (0..40).map(|i| (i, 0.3 + 0.5 * i as f64 / 39.0)) {
        let d = 11.68 * x * x - 18.80 * x + 9.43;
        let wobble = if i % 2 == 0 { 1.02 } else { 0.98 };
        text.push_str(&format!("{x:.4},{:.3},person\n", d * wobble));
    }
    std::fs::write(path, text).unwrap();
}

#[test]
fn calibrate_fits_all_five_and_its_file_drives_the_calibrated_method() {
    let dir = tempfile::tempdir().unwrap();
    let samples = dir.path().join("samples.csv");
    thesis_like_samples(&samples);
    let cal = dir.path().join("cal.toml");
    let out = darf_sub(&["calibrate"], &[samples.to_str().unwrap(), "-o", cal.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let table = String::from_utf8(out.stdout).unwrap();
    for model in ["linear", "polynomial", "exponential", "logarithmic", "power"] {
        assert!(table.lines().any(|l| l.starts_with(model)), "{model} missing:\n{table}");
    }
    let best = table.lines().find(|l| l.contains("← best")).expect("a best model");
    assert!(best.starts_with("polynomial"), "samples from the polynomial: {table}");
    let calibration = darf_core::ranging::calibrate::Calibration::from_file(&cal).unwrap();
    assert_eq!(calibration.model, darf_core::ranging::DistanceModel::Polynomial);
    assert!((calibration.coefficients[0] - 11.68).abs() < 1.0, "{:?}", calibration.coefficients);
    assert_eq!(calibration.fits.len(), 5);

    let out = darf(&[kitti("000003").to_str().unwrap(), "--calibration", cal.to_str().unwrap(), "--jsonl", "-", "-q"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(schema().is_valid(&r), "{r}");
    assert_eq!((r["ranging"]["method"].as_str(), r["ranging"]["model"].as_str()), (Some("calibrated"), Some("polynomial")));
}

#[test]
fn calibrate_names_the_bad_line() {
    let dir = tempfile::tempdir().unwrap();
    let samples = dir.path().join("s.csv");
    std::fs::write(&samples, "relative_depth,distance_m\n0.5,3.0\n0.4,n/a\n").unwrap();
    let out = darf_sub(&["calibrate"], &[samples.to_str().unwrap()]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(err.contains("s.csv:3:") && err.contains("`n/a`"), "{err}");
    std::fs::write(&samples, "relative_depth,distance_m\n0.5,3.0\n0.4,4.0\n").unwrap();
    let out = darf_sub(&["calibrate"], &[samples.to_str().unwrap()]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(err.contains("s.csv:3:") && err.contains("polynomial model needs at least 3"), "{err}");
    let out = darf(&["--calibration", dir.path().join("missing.toml").to_str().unwrap(), kitti("000003").to_str().unwrap()]);
    assert!(!out.status.success() && stderr(&out).contains("missing.toml"), "{}", stderr(&out));
}

#[test]
fn eval_kitti_json_has_the_documented_shape() {
    let out = darf_sub(&["eval", "kitti"], &[kitti_dir().to_str().unwrap(), "--json", "--max-frames", "4", "-q"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
    keys.sort();
    assert_eq!(keys, ["default_method", "detection_recall", "methods", "n_frames", "roi_recall"]);
    assert_eq!(v["n_frames"], 4);
    assert_eq!(v["default_method"], "fused");
    for name in ["thesis", "depth-metric", "ground-plane", "fused", "fused/box-blend"] {
        let m = &v["methods"][name];
        for key in ["n", "abs_rel_median", "abs_rel_mean", "rmse_m", "delta_1_25"] {
            assert!(m.get(key).is_some(), "{name}.{key} missing: {m}");
        }
        let bins: Vec<&str> = m["bins"].as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(bins.len(), 4, "{bins:?}");
        assert!(m["n"].as_u64().unwrap() >= 3, "{name}: {m}");
    }
    assert_eq!(v["methods"]["fused"]["n"], v["methods"]["thesis"]["n"], "the same objects for every method");
    assert!(v["methods"].get("calibrated").is_none(), "no calibration file, no calibrated method");
    let recall = v["detection_recall"].as_f64().unwrap();
    assert!(recall > 0.3 && recall <= 1.0, "{recall}");
}

#[test]
fn collect_writes_samples_from_labelled_frames() {
    let dir = tempfile::tempdir().unwrap();
    for sub in ["image_2", "label_2", "calib"] {
        std::fs::create_dir(dir.path().join(sub)).unwrap();
    }
    for stem in ["000003", "000010", "006291"] {
        std::fs::copy(kitti(stem), dir.path().join(format!("image_2/{stem}.png"))).unwrap();
        for sub in ["label_2", "calib"] {
            std::fs::copy(kitti_dir().join(format!("{sub}/{stem}.txt")), dir.path().join(format!("{sub}/{stem}.txt"))).unwrap();
        }
    }
    let csv = dir.path().join("samples.csv");
    let out = darf_sub(&["calibrate"], &["--collect", dir.path().to_str().unwrap(), "-o", csv.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let samples = darf_core::ranging::calibrate::read_samples(&csv).unwrap();
    assert!(samples.len() >= 8, "{} samples", samples.len());
    // 000003's one car is among them, at its label's distance.
    assert!(samples.iter().any(|s| s.class.as_deref() == Some("Car") && s.distance_m == 13.22), "{samples:?}");
    assert!(samples.iter().all(|s| s.relative_depth > 0.0 && s.relative_depth <= 1.0));

    // A frame without its label is refused by name.
    std::fs::remove_file(dir.path().join("label_2/000010.txt")).unwrap();
    let out = darf_sub(&["calibrate"], &["--collect", dir.path().to_str().unwrap()]);
    assert!(!out.status.success() && stderr(&out).contains("000010.txt"), "{}", stderr(&out));
}

#[test]
fn fused_ranging_from_a_kitti_calib_file() {
    let calib = kitti_dir().join("calib/000003.txt");
    let out = darf(&[kitti("000003").to_str().unwrap(), "--kitti-calib", calib.to_str().unwrap(), "--jsonl", "-", "-q"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(schema().is_valid(&r), "{r}");
    assert_eq!(r["ranging"]["method"], "fused", "a camera makes fused the default");
    assert_eq!(r["ranging"]["road_fit"]["reliable"], true);
    let car = r["detections"].as_array().unwrap().iter().find(|d| d["class"] == "car").expect("a car");
    let d = car["distance_m"].as_f64().unwrap();
    assert!((d - 13.22).abs() / 13.22 < 0.1, "car at {d} m, label 13.22 m");

    let out = darf(&[kitti("000003").to_str().unwrap(), "--ranging", "ground-plane"]);
    assert!(!out.status.success() && stderr(&out).contains("camera"), "{}", stderr(&out));
}
