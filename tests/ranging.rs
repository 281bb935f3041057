//! Distances against KITTI ground truth: the label and calibration parsers on the real files,
//! the road-plane geometry, and every ranging method on the shared frames.

mod common;

use common::{config, data, kitti_stems};
use darf_core::ranging::camera::Camera;
use darf_core::ranging::focal::FocalSource;
use darf_core::depth::{DepthKind, DepthMap};
use darf_core::eval::{evaluate_kitti, EvalOptions};
use darf_core::eval::kitti::{read_calib, read_labels, Dataset};
use darf_core::ranging::{Ranger, RangingConfig, RangingMethod};
use darf_core::Pipeline;

#[test]
fn real_label_and_calib_files_parse() {
    let (mut objects, mut dont_care) = (0, 0);
    for stem in kitti_stems() {
        let labels = read_labels(&data(&format!("kitti/label_2/{stem}.txt"))).unwrap();
        for l in &labels {
            if l.is_dont_care() {
                dont_care += 1;
            } else {
                objects += 1;
                assert!((0.5..90.0).contains(&l.z()), "{stem}:{}: z {}", l.line, l.z());
                assert!(l.bbox.width() > 0.0 && l.bbox.height() > 0.0);
            }
        }
        let calib = read_calib(&data(&format!("kitti/calib/{stem}.txt"))).unwrap();
        let [fx, fy, cx, cy] = calib.p2_intrinsics();
        assert!((700.0..=725.0).contains(&fx) && fx == fy, "{stem}: fx {fx} fy {fy}");
        assert!((590.0..=620.0).contains(&cx) && (165.0..=190.0).contains(&cy), "{stem}: ({cx}, {cy})");
    }
    assert_eq!(objects, 194, "the data manifest counts 194 objects");
    assert!(dont_care > 0);
    // 000003's car as the file has it.
    let labels = read_labels(&data("kitti/label_2/000003.txt")).unwrap();
    assert_eq!((labels[0].class.as_str(), labels[0].z(), labels[0].bbox.x1), ("Car", 13.22, 614.24));
}

#[test]
fn ground_plane_distance_of_untruncated_cars_matches_label_z() {
    // Geometry alone, from each label's own box: no network involved.
    let ranging = RangingConfig { method: RangingMethod::GroundPlane, ..RangingConfig::default() };
    let mut rel = Vec::new();
    for stem in kitti_stems() {
        let camera = Camera::from_kitti_calib(&data(&format!("kitti/calib/{stem}.txt")), 1.65).unwrap();
        let ranger = Ranger::new(&ranging, Some(camera), DepthKind::Metric).unwrap();
        let depth = DepthMap { width: 1242, height: 375, data: vec![10.0; 1242 * 375], kind: DepthKind::Metric };
        let labels = read_labels(&data(&format!("kitti/label_2/{stem}.txt"))).unwrap();
        let cars: Vec<_> = labels.iter().filter(|l| l.class == "Car" && l.truncated == 0.0 && l.z() <= 40.0).collect();
        let objects: Vec<(&str, darf_core::BBox)> = cars.iter().map(|l| ("car", l.bbox)).collect();
        let ranged = ranger.range_frame(&depth, &objects);
        assert_eq!(ranged.info.method, "ground-plane");
        for (l, r) in cars.iter().zip(&ranged.ranges) {
            let d = r.distance_m.unwrap_or_else(|| panic!("{stem}:{}: no ground-plane distance", l.line)) as f64;
            rel.push((d - l.z() as f64) / l.z() as f64);
        }
    }
    let n = rel.len();
    let mut abs: Vec<f64> = rel.iter().map(|r| r.abs()).collect();
    abs.sort_by(f64::total_cmp);
    let median = abs[n / 2];
    let within_25 = abs.iter().filter(|&&r| r < 0.25).count() as f64 / n as f64;
    eprintln!("ground-plane on {n} untruncated cars ≤ 40 m: median |d−Z|/Z {:.1} %, {:.0} % within 25 %", median * 100.0, within_25 * 100.0);
    assert!(n >= 80, "{n} cars");
    assert!(median < 0.10, "median {median}");
    assert!(within_25 > 0.85, "{within_25}");
}

#[test]
fn fused_is_the_default_with_a_camera_beats_thesis_and_keeps_up_with_depth_metric() {
    let mut pipeline = Pipeline::new(&config()).unwrap();
    let dataset = Dataset::open(&data("kitti")).unwrap();
    let (report, objects) = evaluate_kitti(&mut pipeline, &dataset, &EvalOptions::default(), |_, _, _| {}).unwrap();
    eprintln!("{}", report.table());
    assert_eq!(report.n_frames, 27);
    assert_eq!(report.default_method, "fused");
    assert_eq!(report.fused_fallbacks, 0, "the road fit held on every KITTI frame");
    let median = |name: &str| report.methods[name].overall.abs_rel_median.unwrap();
    let n = |name: &str| report.methods[name].overall.n;
    // The same objects for all three: every matched object has a distance from each.
    assert!(n("fused") >= 100, "{} objects", n("fused"));
    assert_eq!(n("fused"), objects.len());
    assert_eq!((n("thesis"), n("depth-metric")), (n("fused"), n("fused")));
    assert!(median("fused") <= 0.10, "fused median {}", median("fused"));
    // Which of the two errs less depends on the depth net setup picked for the CPU: on these
    // frames fused beats depth-metric by 0.6 points with the shared int8 net, ties with the
    // fp32 half-resolution one and trails the int8 half-resolution one by 0.3 (see the README).
    assert!(median("fused") < median("depth-metric") + 0.005, "{} vs {}", median("fused"), median("depth-metric"));
    assert!(median("fused") < median("thesis"));
    assert!(report.methods["fused"].overall.delta_1_25.unwrap() > 0.8);
    // Both per-object statistics are reported.
    assert!(report.methods.contains_key("fused/box-blend") && report.methods.contains_key("depth-metric/box-blend"));
    assert!(report.roi_recall >= 0.9 && report.detection_recall >= 0.5, "{report:?}");

    // A frame's own output says how it was ranged.
    let frame = darf_core::input::read_image(&data("kitti/image_2/000003.png")).unwrap();
    let out = pipeline.process(&frame, 0, "000003.png").unwrap();
    assert_eq!(out.ranging.method, "fused");
    let fit = out.ranging.road_fit.expect("the fit is reported");
    assert!(fit.reliable && fit.inliers >= 200, "{fit:?}");
}

#[test]
fn fused_without_road_falls_back_and_says_so() {
    let mut pipeline = Pipeline::new(&config()).unwrap();
    // The camera claims to look far down: no pixel of a KITTI frame is on its road within 40 m.
    let camera = Camera { fx: 721.0, fy: 721.0, cx: 609.0, cy: 1500.0, height_m: 1.65, pitch: 0.0, roll: 0.0 };
    pipeline.set_camera(Some(camera)).unwrap();
    let frame = darf_core::input::read_image(&data("kitti/image_2/000003.png")).unwrap();
    let out = pipeline.process(&frame, 0, "000003.png").unwrap();
    assert_eq!(out.ranging.method, "depth-metric");
    assert_eq!(out.ranging.fallback_from.as_deref(), Some("fused"));
    let fit = out.ranging.road_fit.unwrap();
    assert!(!fit.reliable && fit.reason.is_some(), "{fit:?}");
    assert!(out.detections.iter().any(|d| d.class == "car" && d.distance_m.is_some()));
}

#[test]
fn ground_plane_and_fused_need_a_camera() {
    for method in [RangingMethod::GroundPlane, RangingMethod::Fused] {
        let mut cfg = config();
        cfg.ranging.method = method;
        let e = Pipeline::new(&cfg).err().expect("refused").to_string();
        assert!(e.contains(method.as_str()) && e.contains("camera"), "{e}");
    }
}

#[test]
fn pydnet_relative_depth_is_ranged_in_metres_by_the_road_fit() {
    // A real relative-depth net: the road-plane fit gives its scale and shift per frame.
    let cfg = config().with_depth(darf_core::depth::DepthPreset::Pydnet, None);
    let mut pipeline = Pipeline::new(&cfg).unwrap();
    let dataset = Dataset::open(&data("kitti")).unwrap();
    let (report, _) = evaluate_kitti(&mut pipeline, &dataset, &EvalOptions::default(), |_, _, _| {}).unwrap();
    eprintln!("{}", report.table());
    assert_eq!(report.default_method, "fused");
    let median = |name: &str| report.methods[name].overall.abs_rel_median.unwrap();
    assert!(report.methods["fused"].overall.n >= 80, "{report:?}");
    assert!(median("fused") <= 0.13, "PyDNet + fused median {}", median("fused"));
    // The thesis curve was fitted to DPT's relative depth, not PyDNet's: far off.
    assert!(median("thesis") > 2.0 * median("fused"));

    let frame = darf_core::input::read_image(&data("kitti/image_2/000003.png")).unwrap();
    let calib = Camera::from_kitti_calib(&data("kitti/calib/000003.txt"), 1.65).unwrap();
    pipeline.set_camera(Some(calib)).unwrap();
    let out = pipeline.process(&frame, 0, "000003.png").unwrap();
    assert_eq!(out.ranging.method, "fused");
    assert!(out.ranging.road_fit.as_ref().is_some_and(|f| f.reliable), "{:?}", out.ranging);
    let car = out.detections.iter().filter(|d| d.class == "car").max_by(|a, b| a.confidence.total_cmp(&b.confidence)).expect("the car");
    let z = car.distance_m.unwrap();
    assert!((10.0..=17.0).contains(&z), "the car in 000003 at {z} m");
}

#[test]
fn self_calibration_finds_the_camera_from_the_frames_alone() {
    // No calibration file reaches the pipeline: the camera comes from the objects' boxes.
    let mut pipeline = Pipeline::new(&config()).unwrap();
    let options = EvalOptions { self_calibrate: true, ..EvalOptions::default() };
    let (report, _) = evaluate_kitti(&mut pipeline, &Dataset::open(&data("kitti")).unwrap(), &options, |_, _, _| {}).unwrap();
    eprintln!("{}", report.table());
    let check = report.camera.as_ref().expect("the camera found");
    assert!(check.estimate.converged, "{check:?}");
    assert!(check.height_error_rel < 0.10, "height {} against {}", check.estimate.height_m, check.true_height_m);
    assert!(check.horizon_error_deg < 1.0, "horizon {} against {}", check.estimate.horizon_y, check.true_cy);
    assert_eq!(report.default_method, "fused");
    let median = report.methods["fused"].overall.abs_rel_median.unwrap();
    assert!(median <= 0.08, "uncalibrated fused median {median}");
}

#[test]
fn through_another_lens_the_height_and_horizon_hold_and_the_files_focal_ranges_it() {
    let dir = tempfile::tempdir().unwrap();
    let true_fx = 721.5377 * 1.5;
    let options = EvalOptions { self_calibrate: true, ..EvalOptions::default() };

    // Files whose EXIF says "0 mm" (unknown): the stated field of view, the wrong one here, is
    // used and the reason reported; height and horizon still come out right.
    common::recamera(dir.path(), 2.0 / 3.0, Some(0));
    let dataset = Dataset::open(dir.path()).unwrap();
    assert!((read_calib(&dir.path().join("calib/000003.txt")).unwrap().p2_intrinsics()[0] - true_fx).abs() < 1.0);
    let mut pipeline = Pipeline::new(&config()).unwrap();
    let (report, _) = evaluate_kitti(&mut pipeline, &dataset, &options, |_, _, _| {}).unwrap();
    let check = report.camera.as_ref().expect("the camera found");
    eprintln!("EXIF focal 0: {}", report.table());
    assert!(check.estimate.converged && check.height_error_rel < 0.10 && check.horizon_error_deg < 1.0, "{check:?}");
    assert_eq!(check.estimate.fx_source, FocalSource::FieldOfView);
    assert!(check.estimate.fx_note.as_deref().is_some_and(|n| n.contains("unknown")), "{check:?}");

    // Files that carry the lens's 35 mm-equivalent focal length, as a camera writes it: the
    // focal length comes from them and the distances are right again.
    common::recamera(dir.path(), 2.0 / 3.0, Some(36));
    let mut pipeline = Pipeline::new(&config()).unwrap();
    let (report, _) = evaluate_kitti(&mut pipeline, &dataset, &options, |_, _, _| {}).unwrap();
    eprintln!("EXIF focal 36 mm: {}", report.table());
    let check = report.camera.as_ref().unwrap();
    assert_eq!(check.estimate.fx_source, FocalSource::Exif);
    assert!((check.estimate.fx - true_fx).abs() / true_fx < 0.01, "{check:?}");
    let median = report.methods["fused"].overall.abs_rel_median.unwrap();
    assert!(median <= 0.10, "fused median {median} through the longer lens");
}

#[test]
fn the_box_size_is_a_third_cue_and_fused_weighs_it_by_measured_errors() {
    let mut cfg = config();
    cfg.ranging.fuse_size = true;
    let mut pipeline = Pipeline::new(&cfg).unwrap();
    let (report, _) = evaluate_kitti(&mut pipeline, &Dataset::open(&data("kitti")).unwrap(), &EvalOptions::default(), |_, _, _| {}).unwrap();
    let median = |name: &str| report.methods[name].overall.abs_rel_median.unwrap();
    let bin = |name: &str, b: &str| report.methods[name].bins[b].abs_rel_median.unwrap();
    // Size alone: fy·H/h with the class's height.
    assert!(report.methods["size"].overall.n >= 100 && median("size") <= 0.10, "size median {}", median("size"));
    // It errs least far away, where the depth net errs most: fused, weighing both, beats either.
    assert!(bin("size", "40+") < bin("depth-metric", "40+"), "{report:?}");
    assert!(median("fused") < median("depth-metric") && median("fused") < median("size"), "{} {} {}", median("fused"), median("depth-metric"), median("size"));

    // Each detection says how sure its distance is.
    let frame = darf_core::input::read_image(&data("kitti/image_2/000003.png")).unwrap();
    pipeline.set_camera(Some(Camera::from_kitti_calib(&data("kitti/calib/000003.txt"), 1.65).unwrap())).unwrap();
    let out = pipeline.process(&frame, 0, "000003.png").unwrap();
    for d in out.detections.iter().filter(|d| d.distance_m.is_some()) {
        let (z, s) = (d.distance_m.unwrap(), d.distance_sigma_m.expect("a sigma with every metric distance"));
        assert!(s > 0.0 && s < 0.5 * z, "{} at {z} ± {s} m", d.class);
    }
}
