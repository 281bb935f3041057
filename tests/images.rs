//! The whole pipeline on real frames with the real models.

mod common;

use common::{config, data, kitti_stems, read_labels};
use darf_core::input::read_image;
use darf_core::output::RangedDetection;
use darf_core::{Config, Pipeline};

fn count(dets: &[RangedDetection], class: &str) -> usize {
    dets.iter().filter(|d| d.class == class).count()
}

fn bus_detections(config: &Config) -> Vec<RangedDetection> {
    let mut pipeline = Pipeline::new(config).expect("models load");
    let frame = read_image(&data("street/bus.jpg")).unwrap();
    pipeline.process(&frame, 0, "bus.jpg").unwrap().detections
}

#[test]
fn bus_and_people_with_ultralytics() {
    let dets = bus_detections(&config());
    assert!(count(&dets, "bus") >= 1, "{dets:#?}");
    assert!(count(&dets, "person") >= 3, "{dets:#?}");
    assert!(dets.iter().all(|d| d.distance_m.is_some_and(|m| m > 0.0)));
}

#[test]
fn bus_and_people_with_yolox() {
    let dets = bus_detections(&config().with_detector_model("yolox_nano_dyn.onnx"));
    assert!(count(&dets, "bus") >= 1, "{dets:#?}");
    assert!(count(&dets, "person") >= 3, "{dets:#?}");
}

#[test]
fn fixed_size_int8_models_still_work() {
    for model in ["yolo11n_int8_320.onnx", "yolov8n_int8_640.onnx"] {
        let dets = bus_detections(&config().with_detector_model(model));
        assert!(count(&dets, "bus") >= 1 && count(&dets, "person") >= 3, "{model}: {dets:#?}");
    }
}

#[test]
fn class_names_come_from_the_model() {
    let mut pipeline = Pipeline::new(&config()).unwrap();
    let names = pipeline.detector().class_names().to_vec();
    assert_eq!(names.len(), 80);
    assert_eq!((names[0].as_str(), names[2].as_str(), names[79].as_str()), ("person", "car", "toothbrush"));
}

#[test]
fn kitti_000003_car_at_its_distance() {
    let mut pipeline = Pipeline::new(&config()).unwrap();
    let frame = read_image(&data("kitti/image_2/000003.png")).unwrap();
    let result = pipeline.process(&frame, 0, "000003.png").unwrap();
    let label = &read_labels("000003")[0];
    let car = result
        .detections
        .iter()
        .filter(|d| d.class == "car")
        .max_by(|a, b| a.bbox.iou(&label.bbox).total_cmp(&b.bbox.iou(&label.bbox)))
        .expect("a car");
    assert!(car.bbox.iou(&label.bbox) >= 0.5, "{car:?} vs {label:?}");
    let d = car.distance_m.unwrap();
    assert!((10.0..=17.0).contains(&d), "car at {d} m, label {} m", label.z());
    assert_eq!(result.ranging.method, "depth-metric");
}

/// Each labelled car with at most one `car` detection (IoU ≥ 0.5, best first), by the
/// evaluation's own matching restricted to cars.
fn match_cars<'a>(labels: &[common::Label], dets: &'a [RangedDetection]) -> Vec<(common::Label, &'a RangedDetection)> {
    let cars: Vec<common::Label> = labels.iter().filter(|l| l.class == "Car" || l.class == "Van").cloned().collect();
    let car_dets: Vec<&RangedDetection> = dets.iter().filter(|d| d.class == "car").collect();
    darf_core::eval::kitti::match_detections(&cars, car_dets.iter().map(|d| (d.class.as_str(), d.bbox)), 0.5)
        .into_iter()
        .map(|(i, j)| (cars[i].clone(), car_dets[j]))
        .collect()
}

#[test]
fn kitti_cars_detected_and_ranged() {
    let mut pipeline = Pipeline::new(&config()).unwrap();
    let (mut moderate, mut found) = (0, 0);
    let mut errors: Vec<(String, f32, f32)> = Vec::new();
    let mut roi_misses = Vec::new();
    for stem in kitti_stems() {
        let frame = read_image(&data(&format!("kitti/image_2/{stem}.png"))).unwrap();
        let out = pipeline.process_with_maps(&frame, 0, &stem).unwrap();
        let labels = read_labels(&stem);
        let matched = match_cars(&labels, &out.result.detections);
        for l in labels.iter().filter(|l| (l.class == "Car" || l.class == "Van") && l.is_moderate()) {
            moderate += 1;
            if matched.iter().any(|(m, _)| m.bbox == l.bbox) {
                found += 1;
            }
        }
        for (l, d) in &matched {
            if l.z() <= 40.0 {
                errors.push((stem.clone(), l.z(), d.distance_m.expect("every matched car has a distance")));
            }
        }
        // The nearest labelled object lies inside the ROI.
        if let Some(nearest) = labels.iter().min_by(|a, b| a.z().total_cmp(&b.z())) {
            let (cx, cy) = nearest.bbox.centre();
            if !out.roi.contains(cx, cy) {
                roi_misses.push((stem.clone(), nearest.clone()));
            }
        }
    }
    let recall = found as f32 / moderate as f32;
    let mut rel: Vec<f32> = errors.iter().map(|(_, z, d)| (d - z).abs() / z).collect();
    rel.sort_by(f32::total_cmp);
    let median = rel[rel.len() / 2];
    let worst = errors.iter().map(|(_, z, d)| (d / z).max(z / d)).fold(0.0f32, f32::max);
    eprintln!(
        "KITTI: {found}/{moderate} moderate cars detected ({:.0} %), {} matched within 40 m: median |d−Z|/Z {:.1} %, worst ratio {worst:.2}",
        recall * 100.0,
        errors.len(),
        median * 100.0
    );
    assert!(recall >= 0.85, "recall {recall}");
    assert!(errors.len() >= 60, "{} matched cars", errors.len());
    assert!(median <= 0.10, "median relative error {median}");
    assert!(worst < 2.0, "an object is off by a factor {worst}: {errors:?}");
    assert!(roi_misses.is_empty(), "nearest labelled object outside the ROI: {roi_misses:?}");
}

#[test]
fn no_darf_is_the_full_frame_baseline() {
    let mut pipeline = Pipeline::new(&config().with_darf(false)).unwrap();
    let frame = read_image(&data("kitti/image_2/000003.png")).unwrap();
    let result = pipeline.process(&frame, 0, "000003.png").unwrap();
    assert_eq!(result.roi.fraction, 1.0);
    assert_eq!(result.roi.boxes.len(), 1);
    assert!(count(&result.detections, "car") >= 1);
}

#[test]
fn intra_op_threads_are_configurable() {
    let mut cfg = config();
    cfg.runtime.intra_threads = 1;
    let dets = bus_detections(&cfg);
    assert!(count(&dets, "bus") >= 1);
}

#[test]
fn per_frame_options_override_the_configuration() {
    let mut pipeline = Pipeline::new(&config()).unwrap();
    let frame = read_image(&data("street/bus.jpg")).unwrap();
    let options = darf_core::FrameOptions { darf: Some(false), confidence: Some(0.8) };
    let out = pipeline.process_with(&frame, 0, "bus.jpg", &options).unwrap();
    assert_eq!(out.result.roi.fraction, 1.0);
    assert!(out.result.detections.iter().all(|d| d.confidence >= 0.8));
    let all = pipeline.process(&frame, 0, "bus.jpg").unwrap();
    assert!(all.detections.len() > out.result.detections.len());
    let bad = darf_core::FrameOptions { confidence: Some(1.5), ..Default::default() };
    assert!(pipeline.process_with(&frame, 0, "bus.jpg", &bad).is_err());
}

#[test]
fn labels_on_crowded_frames_never_cover_each_other() {
    // Street scenes with many objects: the Dhaka pictures, a crowded bus stop, KITTI's city.
    let mut pipeline = Pipeline::new(&config()).unwrap();
    let mut labelled = 0;
    for path in ["south_asia/pic1.jpg", "south_asia/pic2.jpg", "south_asia/pic3.jpg", "street/bus.jpg", "kitti/image_2/000010.png"] {
        let frame = read_image(&data(path)).unwrap();
        let result = pipeline.process(&frame, 0, path).unwrap();
        let placed = darf_core::annotate::place_labels(&result, 3.0);
        for (i, a) in placed.iter().enumerate() {
            for b in &placed[i + 1..] {
                assert!(a.rect.intersection(&b.rect) <= 0.0, "{path}: {a:?} covers {b:?}");
            }
        }
        assert_eq!(placed.len(), result.detections.len(), "{path}: a label was left out");
        labelled += placed.len();
    }
    assert!(labelled >= 20, "only {labelled} labels on crowded frames");
}
