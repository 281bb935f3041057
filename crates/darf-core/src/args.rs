//! Command-line options for choosing models and configuration (feature `clap`), shared by
//! `darf-cli` and `darf-server` so both read the same flags the same way.

use std::path::PathBuf;

use clap::Args;
use crate::ranging::camera::CameraConfig;
use crate::depth::DepthPreset;
use crate::ranging::RangingMethod;
use crate::schedule::ScheduleMode;
use crate::config::Config;
use crate::error::Result;

/// Where the models are and how the pipeline is configured.
#[derive(Debug, Clone, Args)]
pub struct ModelArgs {
    /// Directory holding the models.
    #[arg(long, env = "DARF_MODELS", value_name = "DIR")]
    pub models: Option<PathBuf>,

    /// Depth network preset: midas-small, dpt-hybrid, dpt-large, rtmonodepth, pydnet.
    #[arg(long, value_name = "PRESET")]
    pub depth: Option<DepthPreset>,

    /// Depth model file (default: the preset's file in the models directory).
    #[arg(long, value_name = "PATH")]
    pub depth_model: Option<PathBuf>,

    /// Detector model file (Ultralytics or YOLOX ONNX export).
    #[arg(long, value_name = "PATH")]
    pub detector: Option<PathBuf>,

    /// Configuration file (TOML); command-line options override it.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,

    /// Skip DARF: run the detector on the full frame (the baseline).
    #[arg(long)]
    pub no_darf: bool,

    /// Minimum detection confidence.
    #[arg(long, value_name = "P")]
    pub conf: Option<f32>,

    /// Ranging method: auto, thesis, calibrated, depth-metric, ground-plane, fused, size.
    #[arg(long, value_name = "METHOD")]
    pub ranging: Option<RangingMethod>,

    /// Calibration file from `darf-cli calibrate`; selects the `calibrated` method unless
    /// --ranging names another.
    #[arg(long, value_name = "FILE")]
    pub calibration: Option<PathBuf>,

    /// Camera intrinsics from a KITTI calibration file's P2 (for ground-plane and fused ranging).
    #[arg(long, value_name = "FILE")]
    pub kitti_calib: Option<PathBuf>,

    /// Camera height above the road in metres (with --kitti-calib or the configured camera).
    #[arg(long, value_name = "M")]
    pub camera_height: Option<f64>,

    /// Do not track objects across frames (no ids, smoothed distances, speeds or TTC).
    #[arg(long)]
    pub no_track: bool,

    /// What runs on each frame of a video or stream: adaptive (depth and full-frame detection
    /// on a cadence, crops of near and closing tracks in between), every-frame (depth and DARF
    /// on every frame), or interval (the full-frame detector on a cadence, no depth).
    #[arg(long, value_name = "MODE")]
    pub schedule: Option<ScheduleMode>,

    /// ONNX Runtime intra-op threads (0: one per core).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
}

impl ModelArgs {
    /// Defaults, then the config file, then `DARF_MODELS`/`--models` and the other options.
    pub fn config(&self) -> Result<Config> {
        let mut config = match &self.config {
            Some(path) => Config::from_file(path)?,
            None => Config::default(),
        };
        if let Some(dir) = &self.models {
            config.models_dir = dir.clone();
        }
        if let Some(preset) = self.depth {
            config.depth.preset = preset;
            config.depth.model = None;
        }
        if let Some(path) = &self.depth_model {
            config.depth.model = Some(path.clone());
        }
        if let Some(path) = &self.detector {
            config.detector.model = path.clone();
        }
        if self.no_darf {
            config.darf.enabled = false;
        }
        if self.no_track {
            config.tracker.enabled = false;
        }
        if let Some(conf) = self.conf {
            config.detector.confidence = conf;
        }
        if let Some(mode) = self.schedule {
            config.schedule.mode = mode;
        }
        if let Some(threads) = self.threads {
            config.runtime.intra_threads = threads;
        }
        if let Some(path) = &self.calibration {
            config.ranging.calibration = Some(path.clone());
            config.ranging.method = RangingMethod::Calibrated;
        }
        if let Some(method) = self.ranging {
            config.ranging.method = method;
        }
        if let Some(path) = &self.kitti_calib {
            let camera = config.camera.get_or_insert_with(CameraConfig::default);
            camera.kitti_calib = Some(path.clone());
            (camera.fx, camera.fy, camera.cx, camera.cy) = (None, None, None, None);
        }
        if let Some(height) = self.camera_height {
            config.camera.get_or_insert_with(CameraConfig::default).height_m = height;
        }
        config.validate()?;
        Ok(config)
    }
}
