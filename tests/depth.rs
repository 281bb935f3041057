//! Depth networks: MiDaS/DPT preprocessing checked numerically on the signature fixtures,
//! RT-MonoDepth's metres, and models that do not fit their preset.

mod common;

use common::{data, models};
use darf_core::depth::{DepthKind, DepthPreset};
use darf_core::runtime::RuntimeConfig;
use darf_core::Error;
use image::{Rgb, RgbImage};

/// The fixtures output `10·row/(S−1) + mean_c(normalised input)`: a top-to-bottom ramp over
/// the padded square plus the input's per-pixel channel mean. Un-padding must keep only the
/// frame's rows of the ramp, right side up, and the offset must be the normalised colour.
fn check_fixture(file: &str, preset: DepthPreset, size: u32, mean: [f32; 3], std: [f32; 3]) {
    let path = models().join("fixtures").join(file);
    let mut net = preset.load(&path, &RuntimeConfig::default()).unwrap();
    assert_eq!(net.kind(), DepthKind::RelativeInverse);
    let colour = [200u8, 100, 50];
    let (w, h) = (512u32, 256u32);
    let frame = RgbImage::from_pixel(w, h, Rgb(colour));
    let depth = net.estimate(&frame).unwrap();
    assert_eq!((depth.width, depth.height), (w, h));

    let offset: f32 = (0..3).map(|c| (colour[c] as f32 / 255.0 - mean[c]) / std[c]).sum::<f32>() / 3.0;
    // The 2:1 frame fills the square's width; its height is centred between padding bands.
    let scale = size as f32 / w as f32;
    let pad_y = (size as f32 - h as f32 * scale) / 2.0;
    for y in [2u32, 64, 128, 200, h - 3] {
        let row_in_input = pad_y + (y as f32 + 0.5) * scale - 0.5;
        let expected = 10.0 * row_in_input / (size - 1) as f32 + offset;
        for x in [0u32, w / 2, w - 1] {
            let got = depth.at(x, y);
            assert!((got - expected).abs() < 2e-3, "{file} ({x},{y}): {got} vs {expected}");
        }
    }
    // Orientation: nearer (larger) at the bottom, and only the frame's part of the ramp.
    assert!(depth.at(0, h - 1) > depth.at(0, 0));
    assert!(depth.at(0, 0) - offset > 2.0 && depth.at(0, h - 1) - offset < 8.0);
}

#[test]
fn midas_small_fixture() {
    check_fixture(
        "midas_small_signature_256.onnx",
        DepthPreset::MidasSmall,
        256,
        [0.485, 0.456, 0.406],
        [0.229, 0.224, 0.225],
    );
}

#[test]
fn dpt_hybrid_fixture() {
    check_fixture("dpt_hybrid_signature_384.onnx", DepthPreset::DptHybrid, 384, [0.5; 3], [0.5; 3]);
}

#[test]
fn midas_pipeline_ranges_with_the_thesis_curve() {
    let mut cfg = common::config().with_depth(
        DepthPreset::DptHybrid,
        Some(models().join("fixtures/dpt_hybrid_signature_384.onnx")),
    );
    cfg.darf.enabled = true;
    let mut pipeline = darf_core::Pipeline::new(&cfg).unwrap();
    let frame = darf_core::input::read_image(&data("street/bus.jpg")).unwrap();
    let result = pipeline.process(&frame, 0, "bus.jpg").unwrap();
    assert_eq!(result.ranging.method, "thesis");
    assert_eq!(result.ranging.model.as_deref(), Some("polynomial"));
    for d in &result.detections {
        let x = d.relative_depth as f64;
        let expected = 11.68 * x * x - 18.80 * x + 9.43;
        assert!((d.distance_m.unwrap() as f64 - expected).abs() < 1e-3, "{d:?}");
    }
}

#[test]
fn rtmonodepth_gives_metres() {
    let mut net = DepthPreset::Rtmonodepth
        .load(&models().join("rtmonodepth_s_640x192.onnx"), &RuntimeConfig::default())
        .unwrap();
    assert_eq!(net.kind(), DepthKind::Metric);
    let frame = darf_core::input::read_image(&data("kitti/image_2/000003.png")).unwrap();
    let depth = net.estimate(&frame).unwrap();
    assert_eq!((depth.width, depth.height), (1242, 375));
    // The road just in front of the car (bottom centre) is a few metres away, the far street tens.
    let road = depth.at(621, 370);
    let far = depth.at(560, 195);
    assert!((2.0..10.0).contains(&road), "road {road} m");
    assert!(far > 3.0 * road, "far {far} m vs road {road} m");
}

#[test]
fn a_model_with_the_wrong_contract_is_refused_naming_both_shapes() {
    // A detector given as a depth network.
    let err = DepthPreset::MidasSmall
        .load(&models().join("yolov8n_dyn_fp32.onnx"), &RuntimeConfig::default())
        .err()
        .expect("refused");
    let msg = err.to_string();
    assert!(matches!(err, Error::Contract { .. }), "{msg}");
    assert!(msg.contains("[1, 84, ?]") && msg.contains("[1, 256, 256]"), "{msg}");

    // A depth network given as a detector.
    let err = darf_core::detect::load(
        &models().join("rtmonodepth_s_640x192.onnx"),
        Default::default(),
        &RuntimeConfig::default(),
    )
    .err()
    .expect("refused");
    let msg = err.to_string();
    assert!(msg.contains("[1, 1, 192, 640]"), "{msg}");
}

#[test]
fn a_missing_model_names_its_path() {
    let err = DepthPreset::Rtmonodepth
        .load(&models().join("nope.onnx"), &RuntimeConfig::default())
        .err()
        .expect("refused");
    assert!(err.to_string().contains("nope.onnx") && err.to_string().contains("not found"), "{err}");
}

/// The median relative error of `net`'s depth over the middle of each moderate labelled
/// object of the shared KITTI frames against its label's distance.
fn labelled_median_error(net: &mut dyn darf_core::depth::DepthEstimator) -> f32 {
    let mut errors = Vec::new();
    for stem in common::kitti_stems() {
        let frame = darf_core::input::read_image(&data(&format!("kitti/image_2/{stem}.png"))).unwrap();
        let depth = net.estimate(&frame).unwrap();
        for label in common::read_labels(&stem).iter().filter(|l| l.is_moderate()) {
            let b = &label.bbox;
            let (w, h) = (b.width(), b.height());
            let mut patch: Vec<f32> = Vec::new();
            for y in (b.y1 + 0.25 * h) as u32..=((b.y2 - 0.25 * h) as u32).min(depth.height - 1) {
                for x in (b.x1 + 0.25 * w) as u32..=((b.x2 - 0.25 * w) as u32).min(depth.width - 1) {
                    patch.push(depth.at(x, y));
                }
            }
            patch.sort_by(f32::total_cmp);
            let z = label.z();
            errors.push((patch[patch.len() / 2] - z).abs() / z);
        }
    }
    errors.sort_by(f32::total_cmp);
    errors[errors.len() / 2]
}

#[test]
fn setups_depth_net_is_the_default_its_fastest_and_ranges_as_the_fp32_net_does() {
    let chosen = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(darf_core::runtime::LOCAL_MODELS_DIR)
        .join(darf_core::runtime::DEPTH_SETUP_FILE);
    assert!(chosen.is_file(), "{}: made by scripts/setup.sh", chosen.display());
    assert_eq!(common::config().depth_model_path(), chosen);

    // What setup measured: the chosen variant is the fastest of those it kept, and it kept
    // exactly those within its tolerance of the fp32 net's error.
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(chosen.with_extension("json")).unwrap()).unwrap();
    let variants = report["variants"].as_array().unwrap();
    let error = |v: &serde_json::Value| v["median_abs_rel"].as_f64().unwrap();
    let fp32 = variants.iter().find(|v| v["name"] == "fp32").unwrap();
    let tolerance = report["tolerance"].as_f64().unwrap();
    let kept: Vec<&serde_json::Value> = variants.iter().filter(|v| v["kept"] == true).collect();
    for v in variants {
        assert_eq!(v["kept"] == true, error(v) <= error(fp32) + tolerance, "{v}");
    }
    let fastest = kept.iter().min_by(|a, b| a["ms"].as_f64().unwrap().total_cmp(&b["ms"].as_f64().unwrap())).unwrap();
    assert_eq!(fastest["name"], report["chosen"]);

    // Through darf's own preprocessing, the chosen file ranges the labelled frames within 1.5
    // points of the fp32 net.
    let runtime = RuntimeConfig::default();
    let mut net = DepthPreset::Rtmonodepth.load(&chosen, &runtime).unwrap();
    let mut reference = DepthPreset::Rtmonodepth.load(&models().join("rtmonodepth_s_dyn.onnx"), &runtime).unwrap();
    let (got, fp32) = (labelled_median_error(net.as_mut()), labelled_median_error(reference.as_mut()));
    assert!(got <= fp32 + 0.015, "{} ({}): {got} against fp32's {fp32}", chosen.display(), report["chosen"]);
}
