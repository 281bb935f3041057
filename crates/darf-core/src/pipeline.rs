//! The whole method on one frame: depth → DARF → detection on the ROI → distances.
//!
//! [`Pipeline`] runs both halves in turn. For throughput they split into a [`DepthStage`] and a
//! [`DetectStage`] that can run on separate threads, one frame apart.

use std::time::{Duration, Instant};

use image::RgbImage;

use crate::camera::Camera;
use crate::config::Config;
use crate::darf::{DarfFilter, Roi};
use crate::depth::{DepthEstimator, DepthMap};
use crate::detect::{self, Detector};
use crate::error::{Error, Result};
use crate::output::{FrameResult, RangedDetection, RoiSummary, Timings};
use crate::ranging::Ranger;
use crate::roi::{detect_full, detect_in_roi};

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
    pub depth: DepthMap,
    pub roi: Roi,
}

/// A frame's depth, the output of the first stage.
pub struct FrameDepth {
    pub depth: DepthMap,
    pub elapsed: Duration,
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
        if frame.width() == 0 || frame.height() == 0 {
            return Err(Error::Image {
                source_name: source.to_owned(),
                detail: format!("frame is {}×{}, nothing to process", frame.width(), frame.height()),
            });
        }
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
    config: Config,
}

impl DetectStage {
    pub fn detector(&mut self) -> &mut dyn Detector {
        self.detector.as_mut()
    }

    /// Sets the camera ranging uses from the next frame on (a per-frame calibration, as in KITTI).
    pub fn set_camera(&mut self, camera: Option<Camera>) -> Result<()> {
        self.ranger.set_camera(camera)
    }

    /// The ranging in use.
    pub fn ranger(&self) -> &Ranger {
        &self.ranger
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
        let use_darf = options.darf.unwrap_or(self.config.darf.enabled);
        let mut thresholds = self.config.detector.thresholds();
        if let Some(c) = options.confidence {
            if !(0.0..=1.0).contains(&c) {
                return Err(Error::Config(format!("confidence must be in [0, 1], got {c}")));
            }
            thresholds.confidence = c;
        }
        let FrameDepth { depth, elapsed: t_depth } = depth;
        if (depth.width, depth.height) != frame.dimensions() {
            return Err(Error::Image {
                source_name: source.to_owned(),
                detail: format!("depth map {}×{} does not match the frame {}×{}", depth.width, depth.height, frame.width(), frame.height()),
            });
        }
        let start = Instant::now();
        let roi = if use_darf { self.filter.apply(&depth) } else { Roi::full(frame.width(), frame.height()) };
        let t_darf = start.elapsed();

        let imgsz = self.config.detector.imgsz;
        let (detections, _) = if use_darf {
            detect_in_roi(self.detector.as_mut(), frame, &roi, imgsz, &thresholds)?
        } else {
            detect_full(self.detector.as_mut(), frame, imgsz, &thresholds)?
        };
        let t_detect = start.elapsed();

        let objects: Vec<(&str, crate::geometry::BBox)> = detections.iter().map(|d| (d.class.as_str(), d.bbox)).collect();
        let ranging = self.ranger.range_frame(&depth, &objects);
        let detections = detections
            .into_iter()
            .zip(ranging.ranges)
            .map(|(d, range)| {
                RangedDetection {
                    class_id: d.class_id,
                    class: d.class,
                    confidence: d.confidence,
                    bbox: d.bbox,
                    relative_depth: range.relative_depth,
                    distance_m: range.distance_m,
                    distance_raw_m: range.distance_m,
                    track_id: None,
                    closing_speed_mps: None,
                    ttc_s: None,
                    ttc_source: None,
                }
            })
            .collect();
        let t_all = start.elapsed();

        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let result = FrameResult {
            frame: index,
            source: source.to_owned(),
            timestamp_ms: None,
            width: frame.width(),
            height: frame.height(),
            roi: RoiSummary { boxes: roi.boxes.clone(), fraction: roi.fraction },
            detections,
            ranging: ranging.info,
            timings_ms: Timings {
                depth: ms(t_depth),
                darf: ms(t_darf),
                detect: ms(t_detect - t_darf),
                ranging: ms(t_all - t_detect),
                total: ms(t_depth + t_all),
            },
        };
        Ok(FrameOutput { result, depth, roi })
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
        let depth = config.depth.preset.load(&config.depth_model_path(), &config.runtime)?;
        let detector = detect::load(&config.detector_model_path(), config.detector.format, &config.runtime)?;
        Pipeline::from_parts(config, depth, detector)
    }

    /// Builds a pipeline around already loaded stages (a custom depth net or detector).
    pub fn from_parts(config: &Config, depth: Box<dyn DepthEstimator>, detector: Box<dyn Detector>) -> Result<Self> {
        let camera = config.camera.as_ref().map(|c| c.resolve()).transpose()?;
        let ranger = Ranger::new(&config.ranging, camera, depth.kind())?;
        if config.darf.enabled && !detector.input_shape().is_dynamic() {
            tracing::warn!(
                detector = detector.name(),
                "the detector has a fixed input size: each ROI crop is letterboxed up to it, so DARF cannot save detection time; export it with dynamic=True"
            );
        }
        Ok(Pipeline {
            depth: DepthStage::new(depth),
            detect: DetectStage { detector, filter: DarfFilter::new(config.darf.clone()), ranger, config: config.clone() },
        })
    }

    pub fn config(&self) -> &Config {
        &self.detect.config
    }

    /// Sets the camera ranging uses from the next frame on.
    pub fn set_camera(&mut self, camera: Option<Camera>) -> Result<()> {
        self.detect.set_camera(camera)
    }

    pub fn ranger(&self) -> &Ranger {
        self.detect.ranger()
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
