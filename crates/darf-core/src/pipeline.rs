//! The whole method on one frame: depth → DARF → detection on the ROI → distances.
//!
//! [`Pipeline`] runs both halves in turn. For throughput they split into a [`DepthStage`] and a
//! [`DetectStage`] that can run on separate threads, one frame apart.

use std::sync::Arc;
use std::time::{Duration, Instant};

use image::RgbImage;

use crate::ranging::camera::{Camera, CameraMode};
use crate::ranging::focal::FocalReading;
use crate::ranging::selfcal::{CameraEstimate, SelfCalConfig, SelfCalibration};

/// Objects self-calibration needs before its camera is used.
const SELFCAL_MIN_OBJECTS: usize = 20;
use crate::config::Config;
use crate::darf::{DarfFilter, Roi};
use crate::depth::{DepthEstimator, DepthMap};
use crate::detect::{self, Detector};
use crate::error::{Error, Result};
use crate::output::{DetectPass, FrameResult, Ran, RangedDetection, RoiSummary, Timings};
use crate::ranging::Ranger;
use crate::roi::{detect_full, detect_in_crops, detect_in_roi, CropPricing};
use crate::schedule::{DetectPlan, Scheduler, Sightings};

/// Per-frame overrides of the configuration, for callers (like a server) that let each
/// request choose.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FrameOptions {
    /// Run DARF (`Some(false)`: the full-frame baseline); `None` keeps the configured choice.
    pub darf: Option<bool>,
    /// Minimum detection confidence; `None` keeps the configured one.
    pub confidence: Option<f32>,
}

/// A frame's result with the maps it was computed from, for drawing and inspection.
pub struct FrameOutput {
    pub result: FrameResult,
    /// The frame's depth, or on video the latest one (`result.ran.depth` says which); `None`
    /// before any depth pass.
    pub depth: Option<Arc<DepthMap>>,
    /// Where the detector looked.
    pub roi: Roi,
}

/// A frame's depth, the output of the first stage.
pub struct FrameDepth {
    pub depth: DepthMap,
    pub elapsed: Duration,
}

/// The depth a scheduled frame gets.
pub enum ScheduledDepth {
    /// None: distances come from the tracks.
    None,
    /// Its own, as [`Scheduler::wants_depth`] asked.
    Own(FrameDepth),
    /// The map of an earlier frame `frame` (whose detections the scheduler kept), computed
    /// beside the frames since: it ranges that frame's tracks and becomes the latest map.
    Earlier { frame: u64, depth: FrameDepth, sightings: Sightings },
}

/// Stage one: the depth network.
pub struct DepthStage {
    estimator: Box<dyn DepthEstimator>,
}

impl DepthStage {
    pub fn new(estimator: Box<dyn DepthEstimator>) -> Self {
        DepthStage { estimator }
    }

    pub fn estimator(&mut self) -> &mut dyn DepthEstimator {
        self.estimator.as_mut()
    }

    /// Estimates the depth of one frame, refusing empty frames.
    pub fn run(&mut self, frame: &RgbImage, source: &str) -> Result<FrameDepth> {
        check_not_empty(frame, source)?;
        let start = Instant::now();
        let depth = self.estimator.estimate(frame)?;
        Ok(FrameDepth { depth, elapsed: start.elapsed() })
    }
}

/// Stage two: DARF, detection on the ROI, ranging.
pub struct DetectStage {
    detector: Box<dyn Detector>,
    filter: DarfFilter,
    ranger: Ranger,
    /// Where the camera is estimated from the frames.
    selfcal: Option<SelfCalibration>,
    config: Config,
}

impl DetectStage {
    pub fn config(&self) -> &Config {
        &self.config
    }

    pub fn detector(&mut self) -> &mut dyn Detector {
        self.detector.as_mut()
    }

    /// Sets the camera ranging uses from the next frame on (a per-frame calibration, as in
    /// KITTI); a camera given so ends self-calibration.
    pub fn set_camera(&mut self, camera: Option<Camera>) -> Result<()> {
        if camera.is_some() {
            self.selfcal = None;
        }
        self.ranger.set_camera(camera)
    }

    /// The ranging in use.
    pub fn ranger(&self) -> &Ranger {
        &self.ranger
    }

    /// Passes what the input's metadata says of the focal length to self-calibration (see
    /// [`crate::ranging::focal`]); without self-calibration there is nothing to do.
    pub fn set_focal(&mut self, reading: FocalReading) {
        if let Some(selfcal) = &mut self.selfcal {
            selfcal.set_focal(reading);
        }
    }

    /// The camera self-calibration has so far; `None` where a camera is given (or before the
    /// first frame).
    pub fn camera_estimate(&self) -> Option<&CameraEstimate> {
        self.selfcal.as_ref().and_then(SelfCalibration::estimate)
    }

    /// Finishes one frame given its depth.
    pub fn run(
        &mut self,
        frame: &RgbImage,
        depth: FrameDepth,
        index: u64,
        source: &str,
        options: &FrameOptions,
    ) -> Result<FrameOutput> {
        self.run_frame(frame, ScheduledDepth::Own(depth), index, source, options, None)
    }

    /// Finishes one frame of a stream under its schedule, with the depth it gets; `t` is the
    /// frame's time, seconds.
    pub fn run_scheduled(
        &mut self,
        frame: &RgbImage,
        depth: ScheduledDepth,
        index: u64,
        t: f64,
        source: &str,
        options: &FrameOptions,
        schedule: &mut Scheduler,
    ) -> Result<FrameOutput> {
        let mut out = self.run_frame(frame, depth, index, source, options, Some((t, &mut *schedule)))?;
        let start = Instant::now();
        schedule.finish(&mut out.result, t, &out.roi, self.detector.class_names(), self.ranger.camera(), frame);
        let track_ms = start.elapsed().as_secs_f64() * 1e3;
        out.result.timings_ms.ranging += track_ms;
        out.result.timings_ms.total += track_ms;
        Ok(out)
    }

    fn run_frame(
        &mut self,
        frame: &RgbImage,
        depth: ScheduledDepth,
        index: u64,
        source: &str,
        options: &FrameOptions,
        schedule: Option<(f64, &mut Scheduler)>,
    ) -> Result<FrameOutput> {
        let use_darf = options.darf.unwrap_or(self.config.darf.enabled);
        let mut thresholds = self.config.detector.thresholds();
        if let Some(c) = options.confidence {
            if !(0.0..=1.0).contains(&c) {
                return Err(Error::Config(format!("confidence must be in [0, 1], got {c}")));
            }
            thresholds.confidence = c;
        }
        check_not_empty(frame, source)?;
        let (t_depth, arrived, earlier) = match depth {
            ScheduledDepth::None => (Duration::ZERO, None, None),
            ScheduledDepth::Own(d) => (d.elapsed, Some(d.depth), None),
            ScheduledDepth::Earlier { frame, depth, sightings } => (depth.elapsed, Some(depth.depth), Some((frame, sightings))),
        };
        let arrived = match arrived {
            Some(depth) => {
                if (depth.width, depth.height) != frame.dimensions() {
                    return Err(Error::Image {
                        source_name: source.to_owned(),
                        detail: format!("depth map {}×{} does not match the frame {}×{}", depth.width, depth.height, frame.width(), frame.height()),
                    });
                }
                Some(Arc::new(depth))
            }
            None => None,
        };
        // Only the frame's own map ranges its detections.
        let fresh = if earlier.is_none() { arrived.clone() } else { None };
        let (earlier, sightings) = earlier.unzip();
        let start = Instant::now();
        let darf_roi = match &arrived {
            Some(d) if use_darf => Some(self.filter.apply(d)),
            Some(_) => Some(Roi::full(frame.width(), frame.height())),
            None => None,
        };
        let imgsz = self.config.detector.imgsz;
        let (plan, latest) = match schedule {
            Some((t, schedule)) => {
                if let (Some(d), Some(roi)) = (&arrived, &darf_roi) {
                    schedule.set_depth(d.clone(), roi);
                    if let Some(sightings) = &sightings {
                        self.range_sightings(d, sightings, schedule);
                    }
                }
                let pricing = CropPricing::new(self.detector.input_shape(), frame.width(), frame.height(), imgsz);
                // Before self-calibration is sure of the camera, its focal length serves.
                let fy = self.camera_estimate().map(|e| e.fy);
                let size = self.ranger.size_ranging(fy, self.detector.class_names());
                let plan = schedule.plan_detect(t, &pricing, size);
                (plan, schedule.depth().cloned())
            }
            None => (DetectPlan::Darf, fresh.clone()),
        };
        let t_darf = start.elapsed();

        let (w, h) = frame.dimensions();
        let (detections, searched) = match plan {
            DetectPlan::Darf if use_darf => {
                let roi = darf_roi.unwrap_or_else(|| Roi::full(w, h));
                (detect_in_roi(self.detector.as_mut(), frame, &roi, imgsz, &thresholds)?.0, roi)
            }
            DetectPlan::Darf | DetectPlan::Full => {
                (detect_full(self.detector.as_mut(), frame, imgsz, &thresholds)?.0, Roi::full(w, h))
            }
            DetectPlan::Crops(crops) => {
                let dets = detect_in_crops(self.detector.as_mut(), frame, &crops, imgsz, &thresholds)?.0;
                (dets, Roi::from_boxes(crops.iter().map(|c| c.bbox).collect(), w, h))
            }
            DetectPlan::None => (Vec::new(), Roi::from_boxes(Vec::new(), w, h)),
        };
        let detect_pass = plan_pass(&searched, w, h);
        let t_detect = start.elapsed();

        let objects: Vec<(&str, crate::geometry::BBox)> = detections.iter().map(|d| (d.class.as_str(), d.bbox)).collect();
        // The camera from the objects, on the frames a depth map came in on (on video the same
        // objects come back frame after frame: these are spread out in time).
        let estimate = match (&mut self.selfcal, &arrived) {
            (Some(cal), Some(_)) => {
                let estimate = cal.observe(w, h, detections.iter().map(|d| (d.class.as_str(), d.bbox, d.confidence))).clone();
                if let Some(camera) = estimate.camera() {
                    self.ranger.set_camera(Some(camera))?;
                }
                Some(estimate)
            }
            (Some(cal), None) => cal.estimate().cloned(),
            (None, _) => None,
        };
        // Without this frame's depth, distances come from the tracks (the scheduler's finish).
        let (ranges, mut info) = match &fresh {
            Some(d) => {
                let ranging = self.ranger.range_frame(d, &objects);
                (ranging.ranges.into_iter().map(|r| (r.relative_depth, r.distance_m, r.centre_offset_m, r.sigma_m)).collect(), ranging.info)
            }
            None => (vec![(f32::NAN, None, 0.0, None); detections.len()], self.ranger.info()),
        };
        info.camera = estimate;
        let detections = detections
            .into_iter()
            .zip(ranges)
            .map(|(d, (relative_depth, distance_m, centre_offset_m, distance_sigma_m))| RangedDetection {
                class_id: d.class_id,
                class: d.class,
                confidence: d.confidence,
                bbox: d.bbox,
                relative_depth,
                distance_m,
                distance_raw_m: distance_m,
                distance_sigma_m,
                track_id: None,
                closing_speed_mps: None,
                ttc_s: None,
                ttc_source: None,
                predicted: false,
                centre_offset_m,
            })
            .collect();
        let t_all = start.elapsed();

        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let result = FrameResult {
            frame: index,
            source: source.to_owned(),
            timestamp_ms: None,
            width: w,
            height: h,
            roi: RoiSummary { boxes: searched.boxes.clone(), fraction: searched.fraction },
            detections,
            ranging: info,
            ran: Ran { depth: arrived.is_some(), depth_frame: earlier, detect: detect_pass },
            timings_ms: Timings {
                depth: ms(t_depth),
                darf: ms(t_darf),
                detect: ms(t_detect - t_darf),
                ranging: ms(t_all - t_detect),
                total: ms(t_depth + t_all),
            },
        };
        Ok(FrameOutput { result, depth: latest, roi: searched })
    }
}

impl DetectStage {
    /// Ranges what the scheduler saw on an earlier frame against that frame's depth, and gives
    /// the tracks their distances then.
    fn range_sightings(&self, depth: &DepthMap, sightings: &Sightings, schedule: &mut Scheduler) {
        let objects: Vec<(&str, crate::geometry::BBox)> = sightings.objects.iter().map(|(c, b)| (c.as_str(), *b)).collect();
        let ranging = self.ranger.range_frame(depth, &objects);
        for track in &sightings.tracks {
            let Some(i) = objects.iter().position(|(_, b)| *b == track.bbox) else { continue };
            let range = &ranging.ranges[i];
            if let Some(z) = range.distance_m {
                let cut = crate::track::Cut::among(objects[i].0, &track.bbox, &objects, depth.width, depth.height);
                schedule.add_sighting_distance(track, z, range.centre_offset_m, cut);
            }
        }
    }
}

fn check_not_empty(frame: &RgbImage, source: &str) -> Result<()> {
    if frame.width() == 0 || frame.height() == 0 {
        return Err(Error::Image {
            source_name: source.to_owned(),
            detail: format!("frame is {}×{}, nothing to process", frame.width(), frame.height()),
        });
    }
    Ok(())
}

/// What a searched region amounts to: the whole frame, part of it, or nothing.
fn plan_pass(searched: &Roi, w: u32, h: u32) -> DetectPass {
    let whole = searched.boxes.iter().any(|b| b.x1 <= 0.0 && b.y1 <= 0.0 && b.x2 >= w as f32 && b.y2 >= h as f32);
    match () {
        _ if whole => DetectPass::Full,
        _ if searched.boxes.is_empty() => DetectPass::None,
        _ => DetectPass::Roi,
    }
}

/// The models and settings, loaded once, applied frame after frame.
pub struct Pipeline {
    depth: DepthStage,
    detect: DetectStage,
}

impl Pipeline {
    /// Loads the depth net and the detector named in `config`.
    pub fn new(config: &Config) -> Result<Self> {
        config.validate()?;
        let depth_path = config.depth_model_path();
        if crate::runtime::int8_saturates() && depth_path.file_name().is_some_and(|n| n.to_string_lossy().contains("int8")) {
            tracing::warn!(
                "{}: this CPU has no VNNI, so ONNX Runtime's int8 kernels may saturate and the depth net's metres drift; the default here is the variant setup picked (checked for this), else the fp32 net",
                depth_path.display()
            );
        }
        let depth = config.depth.preset.load_sized(&depth_path, &config.runtime.for_depth(), config.depth.input_size)?;
        let detector = detect::load(&config.detector_model_path(), config.detector.format, &config.runtime.for_detector())?;
        Pipeline::from_parts(config, depth, detector)
    }

    /// Builds a pipeline around already loaded stages (a custom depth net or detector).
    pub fn from_parts(config: &Config, depth: Box<dyn DepthEstimator>, detector: Box<dyn Detector>) -> Result<Self> {
        let mode = config.camera.as_ref().map_or(CameraMode::Auto, |c| c.mode);
        let camera = match (&config.camera, mode) {
            (Some(c), CameraMode::Given) => Some(c.resolve()?),
            _ => None,
        };
        let selfcal = (mode == CameraMode::Auto).then(|| {
            let c = config.camera.clone().unwrap_or_default();
            SelfCalibration::new(SelfCalConfig {
                fx: c.fx.or(c.fy),
                hfov_deg: c.hfov_deg,
                priors: config.ranging.class_heights.clone(),
                min_objects: SELFCAL_MIN_OBJECTS,
            })
        });
        let ranger = Ranger::new(&config.ranging, camera, depth.kind())?;
        if config.darf.enabled && !detector.input_shape().is_dynamic() {
            tracing::warn!(
                detector = detector.name(),
                "the detector has a fixed input size: each ROI crop is letterboxed up to it, so DARF cannot save detection time; export it with dynamic=True"
            );
        }
        Ok(Pipeline {
            depth: DepthStage::new(depth),
            detect: DetectStage { detector, filter: DarfFilter::new(config.darf.clone()), ranger, selfcal, config: config.clone() },
        })
    }

    pub fn config(&self) -> &Config {
        &self.detect.config
    }

    /// Sets the camera ranging uses from the next frame on.
    pub fn set_camera(&mut self, camera: Option<Camera>) -> Result<()> {
        self.detect.set_camera(camera)
    }

    /// See [`DetectStage::set_focal`].
    pub fn set_focal(&mut self, reading: FocalReading) {
        self.detect.set_focal(reading)
    }

    pub fn ranger(&self) -> &Ranger {
        self.detect.ranger()
    }

    /// See [`DetectStage::camera_estimate`].
    pub fn camera_estimate(&self) -> Option<&CameraEstimate> {
        self.detect.camera_estimate()
    }

    pub fn detector(&mut self) -> &mut dyn Detector {
        self.detect.detector()
    }

    pub fn depth_estimator(&mut self) -> &mut dyn DepthEstimator {
        self.depth.estimator()
    }

    /// The two stages, to run on separate threads.
    pub fn into_stages(self) -> (DepthStage, DetectStage) {
        (self.depth, self.detect)
    }

    /// Processes one frame.
    pub fn process(&mut self, frame: &RgbImage, index: u64, source: &str) -> Result<FrameResult> {
        Ok(self.process_with_maps(frame, index, source)?.result)
    }

    /// Processes one frame and keeps its depth map and ROI.
    pub fn process_with_maps(&mut self, frame: &RgbImage, index: u64, source: &str) -> Result<FrameOutput> {
        self.process_with(frame, index, source, &FrameOptions::default())
    }

    /// Processes one frame of a stream at `t` seconds under its schedule, which tracks it.
    pub fn process_scheduled(
        &mut self,
        frame: &RgbImage,
        index: u64,
        t: f64,
        source: &str,
        options: &FrameOptions,
        schedule: &mut Scheduler,
    ) -> Result<FrameOutput> {
        let depth = if schedule.wants_depth(t, frame, source)? { ScheduledDepth::Own(self.depth.run(frame, source)?) } else { ScheduledDepth::None };
        self.detect.run_scheduled(frame, depth, index, t, source, options, schedule)
    }

    /// A schedule for a new stream, from this pipeline's configuration.
    pub fn scheduler(&self) -> Scheduler {
        let config = self.config();
        Scheduler::new(&config.schedule, &config.tracker)
    }

    /// Processes one frame with per-frame overrides, keeping its depth map and ROI.
    pub fn process_with(
        &mut self,
        frame: &RgbImage,
        index: u64,
        source: &str,
        options: &FrameOptions,
    ) -> Result<FrameOutput> {
        let depth = self.depth.run(frame, source)?;
        self.detect.run(frame, depth, index, source, options)
    }
}
