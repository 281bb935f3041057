//! Distance accuracy on KITTI ground truth: every ranging method on the same matched objects.
//!
//! Each frame runs through the pipeline once (with the frame's own camera from its `P2` and a
//! given mounting height); detections are matched to labels (IoU ≥ 0.5, COCO→KITTI classes,
//! see [`crate::eval::kitti::kitti_classes_for`]), and every method ranges the same detections on the
//! same depth map, so the figures differ only by the method.

use std::collections::BTreeMap;
use std::time::Instant;

use image::RgbImage;
use serde::{Deserialize, Serialize};

pub mod gap;
pub mod kitti;
pub mod mot;

use crate::error::{Error, Result};
use crate::geometry::BBox;
use crate::input::{read_image, read_image_with_focal};
use crate::output::FrameResult;
use crate::pipeline::{FrameOptions, Pipeline};
use crate::ranging::camera::Camera;
use crate::ranging::selfcal::CameraEstimate;
use crate::ranging::{ObjectStatistic, Ranger, RangingConfig, RangingMethod};
use crate::roi::detect_full;
use kitti::{is_evaluated, match_detections, read_labels, Dataset};
use mot::TrackedFrame;
use crate::schedule::ScheduleCounts;
use crate::stream::StreamPipeline;

/// Error statistics of one method over a set of objects; `None` where the set is empty.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub n: usize,
    pub abs_rel_median: Option<f64>,
    pub abs_rel_mean: Option<f64>,
    pub rmse_m: Option<f64>,
    /// Share of objects with `max(d/Z, Z/d) < 1.25`.
    pub delta_1_25: Option<f64>,
}

impl Metrics {
    /// From `(estimate, truth)` pairs in metres.
    pub fn of(pairs: &[(f64, f64)]) -> Metrics {
        let n = pairs.len();
        if n == 0 {
            return Metrics { n, abs_rel_median: None, abs_rel_mean: None, rmse_m: None, delta_1_25: None };
        }
        let mut rel: Vec<f64> = pairs.iter().map(|(d, z)| (d - z).abs() / z).collect();
        rel.sort_by(f64::total_cmp);
        let median = if n % 2 == 1 { rel[n / 2] } else { 0.5 * (rel[n / 2 - 1] + rel[n / 2]) };
        let mean = rel.iter().sum::<f64>() / n as f64;
        let rmse = (pairs.iter().map(|(d, z)| (d - z).powi(2)).sum::<f64>() / n as f64).sqrt();
        let delta = pairs.iter().filter(|(d, z)| (d / z).max(z / d) < 1.25).count() as f64 / n as f64;
        Metrics { n, abs_rel_median: Some(median), abs_rel_mean: Some(mean), rmse_m: Some(rmse), delta_1_25: Some(delta) }
    }
}

/// One method's figures, overall and per range bin of the true distance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodReport {
    #[serde(flatten)]
    pub overall: Metrics,
    /// `0-10`, `10-20`, `20-40`, `40+` metres.
    pub bins: BTreeMap<String, Metrics>,
}

/// The evaluation's result; serialises to the documented JSON object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub n_frames: usize,
    /// The method the configuration selects (what `darf-cli` reports by default).
    pub default_method: String,
    pub methods: BTreeMap<String, MethodReport>,
    /// Share of the evaluated labels matched by a detection.
    pub detection_recall: f64,
    /// Share of the evaluated labels whose box centre lies in the DARF ROI.
    pub roi_recall: f64,
    /// Evaluated labels (classes with a COCO counterpart, not `DontCare`).
    #[serde(skip)]
    pub n_labels: usize,
    /// Frames on which the road-plane fit was unreliable and `fused` fell back.
    #[serde(skip)]
    pub fused_fallbacks: usize,
    /// Per method, matched objects it gave no distance for.
    #[serde(skip)]
    pub missing: BTreeMap<String, usize>,
    /// With [`EvalOptions::self_calibrate`]: the camera found against the dataset's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraCheck>,
}

/// One labelled object matched to a detection, with every method's distance.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchedObject {
    pub frame: String,
    /// The KITTI class of the label.
    pub class: String,
    pub truncated: f32,
    pub label_bbox: BBox,
    /// The label's forward distance, metres.
    pub z: f64,
    /// SPEC §2.4 relative depth of the detection.
    pub relative_depth: f64,
    /// Method name → metres.
    pub distances: BTreeMap<String, Option<f64>>,
}

/// How to evaluate.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Camera height above the road (KITTI: 1.65 m); the intrinsics come from each frame's `P2`.
    pub camera_height_m: f64,
    pub min_iou: f32,
    /// Evaluate only the first this many frames.
    pub max_frames: Option<usize>,
    /// Hide the calibration files from the pipeline: a first pass over the frames
    /// self-calibrates the camera (no labels used), the second ranges with that camera.
    pub self_calibrate: bool,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions { camera_height_m: 1.65, min_iou: 0.5, max_frames: None, self_calibrate: false }
    }
}

/// The self-calibrated camera against the dataset's own.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraCheck {
    pub estimate: CameraEstimate,
    /// The first frame's `P2` focal length and principal point, and the rig's height.
    pub true_fx: f64,
    pub true_cy: f64,
    pub true_height_m: f64,
    /// `|estimate − truth| / truth` of the height.
    pub height_error_rel: f64,
    /// The horizon's error as a pitch angle, degrees: KITTI's rectified camera is level, so its
    /// horizon is the row `cy`; the estimate's horizon row against it, over the focal length.
    pub horizon_error_deg: f64,
}

/// A method as named in reports: `fused`, or `fused/box-blend` for the thesis's box statistic.
pub fn method_name(method: RangingMethod, statistic: ObjectStatistic) -> String {
    let reads_map = matches!(method, RangingMethod::DepthMetric | RangingMethod::Fused);
    if reads_map && statistic != ObjectStatistic::ObjectPixels {
        format!("{method}/{}", statistic.as_str())
    } else {
        method.as_str().to_owned()
    }
}

/// The methods that can run with this pipeline's depth net and configuration.
fn methods(pipeline: &mut Pipeline) -> Vec<(String, RangingConfig)> {
    let base = pipeline.config().ranging.clone();
    let kind = pipeline.depth_estimator().kind();
    let mut out = Vec::new();
    for method in RangingMethod::CONCRETE {
        if method == RangingMethod::Calibrated && base.calibration.is_none() {
            continue;
        }
        if method == RangingMethod::DepthMetric && kind != crate::depth::DepthKind::Metric {
            continue;
        }
        let statistics: &[ObjectStatistic] =
            if matches!(method, RangingMethod::DepthMetric | RangingMethod::Fused) { &ObjectStatistic::ALL } else { &[ObjectStatistic::ObjectPixels] };
        for &statistic in statistics {
            let config = RangingConfig { method, statistic, ..base.clone() };
            out.push((method_name(method, statistic), config));
        }
    }
    out
}

/// Runs the evaluation over a KITTI-layout folder; `progress` hears of each frame.
pub fn evaluate_kitti(
    pipeline: &mut Pipeline,
    dataset: &Dataset,
    options: &EvalOptions,
    mut progress: impl FnMut(usize, usize, &str),
) -> Result<(EvalReport, Vec<MatchedObject>)> {
    let kind = pipeline.depth_estimator().kind();
    let specs = methods(pipeline);
    let mut rangers: Vec<(String, Ranger)> = Vec::new();
    for (name, config) in &specs {
        // Any camera will do here: each frame sets its own.
        let placeholder = Camera { fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0, height_m: options.camera_height_m, pitch: 0.0, roll: 0.0 };
        rangers.push((name.clone(), Ranger::new(config, Some(placeholder), kind)?));
    }
    let stems: Vec<&String> = dataset.stems.iter().take(options.max_frames.unwrap_or(usize::MAX)).collect();
    let camera_check = if options.self_calibrate { Some(self_calibrate(pipeline, dataset, &stems, options, &mut progress)?) } else { None };
    let fixed_camera = camera_check.as_ref().and_then(|c| c.estimate.camera());
    if options.self_calibrate {
        pipeline.set_camera(fixed_camera)?;
    }
    let (mut n_labels, mut n_matched, mut in_roi, mut fallbacks) = (0usize, 0usize, 0usize, 0usize);
    let mut objects = Vec::new();
    let mut default_method = String::new();
    for (i, stem) in stems.iter().enumerate() {
        progress(i, stems.len(), stem);
        let camera = match (options.self_calibrate, fixed_camera) {
            (false, _) => {
                let camera = Camera::from_kitti_calib(&dataset.calib_path(stem), options.camera_height_m)?;
                pipeline.set_camera(Some(camera))?;
                Some(camera)
            }
            (true, camera) => camera,
        };
        let frame = read_image(&dataset.image_path(stem))?;
        let out = pipeline.process_with_maps(&frame, i as u64, stem)?;
        let depth = out.depth.clone().ok_or_else(|| Error::Config(format!("{stem}: the pipeline gave no depth map")))?;
        if default_method.is_empty() {
            let r = &pipeline.config().ranging;
            default_method = method_name(pipeline.ranger().method(), r.statistic);
        }
        let labels = read_labels(&dataset.label_path(stem))?;
        let dets = &out.result.detections;
        let boxes: Vec<(&str, BBox)> = dets.iter().map(|d| (d.class.as_str(), d.bbox)).collect();
        let matches = match_detections(&labels, boxes.iter().copied(), options.min_iou);
        for l in labels.iter().filter(|l| is_evaluated(l)) {
            n_labels += 1;
            let (cx, cy) = l.bbox.centre();
            if out.roi.contains(cx, cy) {
                in_roi += 1;
            }
        }
        n_matched += matches.len();
        let mut per_method = Vec::new();
        for (name, ranger) in &mut rangers {
            // Without a camera (self-calibration did not converge) the road-plane methods have
            // no distances.
            let Some(camera) = camera else {
                per_method.push((name.clone(), vec![crate::ranging::Range { relative_depth: f32::NAN, distance_m: None, centre_offset_m: 0.0, sigma_m: None }; boxes.len()]));
                continue;
            };
            ranger.set_camera(Some(camera))?;
            let ranged = ranger.range_frame(&depth, &boxes);
            if name == "fused" && ranged.info.fallback_from.is_some() {
                fallbacks += 1;
            }
            per_method.push((name.clone(), ranged.ranges));
        }
        for &(li, di) in &matches {
            let label = &labels[li];
            let distances = per_method
                .iter()
                .map(|(name, ranges)| (name.clone(), ranges[di].distance_m.map(f64::from)))
                .collect();
            objects.push(MatchedObject {
                frame: (*stem).clone(),
                class: label.class.clone(),
                truncated: label.truncated,
                label_bbox: label.bbox,
                z: label.z() as f64,
                relative_depth: dets[di].relative_depth as f64,
                distances,
            });
        }
    }
    let mut methods = BTreeMap::new();
    let mut missing = BTreeMap::new();
    for (name, _) in &specs {
        let pairs: Vec<(f64, f64)> =
            objects.iter().filter_map(|o| o.distances.get(name).copied().flatten().map(|d| (d, o.z))).collect();
        missing.insert(name.clone(), objects.len() - pairs.len());
        let bins = crate::ranging::calibrate::RANGE_BINS
            .iter()
            .map(|&(lo, hi, label)| {
                let in_bin: Vec<(f64, f64)> = pairs.iter().copied().filter(|&(_, z)| z >= lo && z < hi).collect();
                (label.to_owned(), Metrics::of(&in_bin))
            })
            .collect();
        methods.insert(name.clone(), MethodReport { overall: Metrics::of(&pairs), bins });
    }
    let share = |k: usize| if n_labels == 0 { 0.0 } else { k as f64 / n_labels as f64 };
    let report = EvalReport {
        n_frames: stems.len(),
        default_method,
        methods,
        detection_recall: share(n_matched),
        roi_recall: share(in_roi),
        n_labels,
        fused_fallbacks: fallbacks,
        missing,
        camera: camera_check,
    };
    Ok((report, objects))
}

/// The first pass of a self-calibrated evaluation: every frame through the pipeline without a
/// camera; the estimate it ends with, against the first frame's `P2`.
fn self_calibrate(
    pipeline: &mut Pipeline,
    dataset: &Dataset,
    stems: &[&String],
    options: &EvalOptions,
    progress: &mut impl FnMut(usize, usize, &str),
) -> Result<CameraCheck> {
    for (i, stem) in stems.iter().enumerate() {
        progress(i, stems.len(), stem);
        let (frame, focal) = read_image_with_focal(&dataset.image_path(stem))?;
        if let Some(focal) = focal {
            pipeline.set_focal(focal);
        }
        pipeline.process(&frame, i as u64, stem)?;
    }
    let estimate = pipeline.camera_estimate().cloned().ok_or_else(|| {
        Error::Config("self-calibration needs the pipeline without a configured camera ([camera] mode = \"auto\")".into())
    })?;
    let first = stems.first().ok_or_else(|| Error::Config("no frames to evaluate".into()))?;
    let [fx, fy, cx, cy] = kitti::read_calib(&dataset.calib_path(first))?.p2_intrinsics();
    let truth = Camera { fx, fy, cx, cy, height_m: options.camera_height_m, pitch: 0.0, roll: 0.0 };
    Ok(CameraCheck::new(estimate, &truth))
}

impl CameraCheck {
    /// `estimate` against `truth`, a level camera (KITTI's rectified one).
    pub fn new(estimate: CameraEstimate, truth: &Camera) -> Self {
        CameraCheck {
            true_fx: truth.fx,
            true_cy: truth.cy,
            true_height_m: truth.height_m,
            height_error_rel: (estimate.height_m - truth.height_m).abs() / truth.height_m,
            horizon_error_deg: ((estimate.horizon_y - truth.cy) / truth.fx).atan().to_degrees().abs(),
            estimate,
        }
    }
}

/// A sequence run through the pipeline under its schedule, with what it cost.
#[derive(Debug, Clone)]
pub struct TrackRun {
    /// One per frame given, in order.
    pub frames: Vec<TrackedFrame>,
    /// Mean compute time of the whole pipeline per frame (every stage, tracking included, each
    /// depth pass once, whichever thread ran it), ms.
    pub ms_per_frame: f64,
    /// Mean wall time of the same detector alone on each full frame, timed right after the
    /// pipeline on the same frame, ms; `None` when not timed.
    pub detector_ms_per_frame: Option<f64>,
    /// The depth pass's mean cost per frame, ms (zero on frames without depth).
    pub depth_ms_per_frame: f64,
    /// How long the caller waited for a frame's result, ms: the 95th percentile and the
    /// longest (a depth pass inline holds up its frame).
    pub p95_frame_wall_ms: f64,
    pub max_frame_wall_ms: f64,
    /// What ran on how many frames.
    pub counts: ScheduleCounts,
}

/// Runs a sequence's frames, `(index, timestamp_ms, image)` in order, through `stream` (which
/// schedules and tracks them), for [`crate::eval::mot::evaluate_tracking`] (`source` names them in
/// errors): one [`TrackedFrame`] per frame given (its tracked detections only, at the frame's own
/// timestamp), in the same order. With `time_detector`, the full-frame detector alone is timed on
/// every frame too, interleaved, for the cost ratio. Frames before index `scored_from` warm the
/// stream up: they run, but are neither returned nor counted in the costs. `progress` sees each
/// frame's result. A frame left out (one that could not be decoded) is simply a longer step for
/// the tracker and a frame the evaluation does not score.
pub fn track_frames(
    stream: &mut StreamPipeline,
    source: &str,
    frames: impl IntoIterator<Item = (u64, f64, RgbImage)>,
    time_detector: bool,
    scored_from: u64,
    mut progress: impl FnMut(&FrameResult),
) -> Result<TrackRun> {
    let mut out = Vec::new();
    let (mut pipeline_ms, mut detector_ms, mut depth_ms) = (0.0, 0.0, 0.0);
    let mut wall = Vec::new();
    let thresholds = stream.config().detector.thresholds();
    let imgsz = stream.config().detector.imgsz;
    let options = FrameOptions::default();
    // What ran on the warm-up frames, left out of the counts.
    let mut counts_before = None;
    for (index, timestamp_ms, image) in frames {
        let t = timestamp_ms / 1e3;
        let scored = index >= scored_from;
        if scored {
            counts_before.get_or_insert_with(|| stream.scheduler().counts());
        }
        let start = Instant::now();
        let mut output = stream.process(&image, index, t, source, &options)?;
        let wall_ms = start.elapsed().as_secs_f64() * 1e3;
        output.result.timestamp_ms = Some(timestamp_ms);
        progress(&output.result);
        if !scored {
            continue;
        }
        wall.push(wall_ms);
        pipeline_ms += output.result.timings_ms.total;
        depth_ms += output.result.timings_ms.depth;
        if time_detector {
            let start = Instant::now();
            detect_full(stream.detector(), &image, imgsz, &thresholds)?;
            detector_ms += start.elapsed().as_secs_f64() * 1e3;
        }
        out.push(TrackedFrame::from_result(&output.result, t));
    }
    let n = out.len().max(1) as f64;
    wall.sort_by(f64::total_cmp);
    let p95 = wall.get(((wall.len() as f64 * 0.95) as usize).min(wall.len().saturating_sub(1))).copied().unwrap_or(0.0);
    Ok(TrackRun {
        frames: out,
        ms_per_frame: pipeline_ms / n,
        detector_ms_per_frame: time_detector.then_some(detector_ms / n),
        depth_ms_per_frame: depth_ms / n,
        p95_frame_wall_ms: p95,
        max_frame_wall_ms: wall.last().copied().unwrap_or(0.0),
        counts: stream.scheduler().counts().since(counts_before.unwrap_or_default()),
    })
}

impl EvalReport {
    /// The comparison as a text table, one method a line, the default marked.
    pub fn table(&self) -> String {
        let pct = |v: Option<f64>| v.map_or("–".to_owned(), |v| format!("{:.1}%", v * 100.0));
        let mut out = format!(
            "{} frames, {} labelled objects: detection recall {:.1} %, in the DARF ROI {:.1} %; fused fell back on {} frame(s)\n",
            self.n_frames,
            self.n_labels,
            self.detection_recall * 100.0,
            self.roi_recall * 100.0,
            self.fused_fallbacks
        );
        out.push_str(&format!(
            "{:<22} {:>4} {:>8} {:>8} {:>8} {:>7} | median abs rel by range: {:>7} {:>7} {:>7} {:>7}\n",
            "method", "n", "med rel", "mean rel", "RMSE m", "δ<1.25", "0-10", "10-20", "20-40", "40+"
        ));
        for (name, m) in &self.methods {
            let o = &m.overall;
            let marker = if *name == self.default_method { " *" } else { "" };
            out.push_str(&format!(
                "{:<22} {:>4} {:>8} {:>8} {:>8} {:>7} |",
                format!("{name}{marker}"),
                o.n,
                pct(o.abs_rel_median),
                pct(o.abs_rel_mean),
                o.rmse_m.map_or("–".into(), |v| format!("{v:.2}")),
                pct(o.delta_1_25),
            ));
            out.push_str(&" ".repeat(25));
            for bin in ["0-10", "10-20", "20-40", "40+"] {
                let b = &m.bins[bin];
                out.push_str(&format!(" {:>7}", format!("{}({})", pct(b.abs_rel_median), b.n)));
            }
            if let Some(&k) = self.missing.get(name).filter(|k| **k > 0) {
                out.push_str(&format!("  [{k} without a distance]"));
            }
            out.push('\n');
        }
        out.push_str("* the default method. The thesis's own figure, for context: 12.65 % at 2–5 m on its data.\n");
        if let Some(c) = &self.camera {
            let e = &c.estimate;
            out.push_str(&format!(
                "self-calibrated camera ({}, {} of {} objects): height {:.2} ± {:.2} m (true {:.2}: {:.1} % off), horizon row {:.1} ± {:.1} (true {:.1}: {:.2}° off), pitch {:.2}°, roll {:.2}°, fx {:.0} (true {:.0}){}\n",
                if e.converged { "converged" } else { "not converged" },
                e.objects,
                e.objects_seen,
                e.height_m,
                e.height_sigma_m,
                c.true_height_m,
                c.height_error_rel * 100.0,
                e.horizon_y,
                e.horizon_sigma_px,
                c.true_cy,
                c.horizon_error_deg,
                e.pitch_deg,
                e.roll_deg,
                e.fx,
                c.true_fx,
                e.reason.as_deref().map(|r| format!(": {r}")).unwrap_or_default(),
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_of_known_pairs() {
        let m = Metrics::of(&[(11.0, 10.0), (9.0, 10.0), (30.0, 20.0)]);
        assert_eq!(m.n, 3);
        assert!((m.abs_rel_median.unwrap() - 0.1).abs() < 1e-12);
        assert!((m.abs_rel_mean.unwrap() - (0.1 + 0.1 + 0.5) / 3.0).abs() < 1e-12);
        assert!((m.rmse_m.unwrap() - (102.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert!((m.delta_1_25.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(Metrics::of(&[]).abs_rel_median, None);
    }

    #[test]
    fn report_serialises_to_the_documented_shape() {
        let bins = ["0-10", "10-20", "20-40", "40+"].iter().map(|b| (b.to_string(), Metrics::of(&[]))).collect();
        let report = EvalReport {
            n_frames: 1,
            default_method: "fused".into(),
            methods: [("fused".to_string(), MethodReport { overall: Metrics::of(&[(10.0, 10.0)]), bins })].into(),
            detection_recall: 0.5,
            roi_recall: 1.0,
            n_labels: 2,
            fused_fallbacks: 0,
            missing: BTreeMap::new(),
            camera: None,
        };
        let v = serde_json::to_value(&report).unwrap();
        let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        keys.sort();
        assert_eq!(keys, ["default_method", "detection_recall", "methods", "n_frames", "roi_recall"]);
        let fused = &v["methods"]["fused"];
        for key in ["n", "abs_rel_median", "abs_rel_mean", "rmse_m", "delta_1_25", "bins"] {
            assert!(fused.get(key).is_some(), "{key} missing in {fused}");
        }
        assert_eq!(fused["bins"]["40+"]["n"], 0);
    }
}
