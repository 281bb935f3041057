//! The whole configuration, as one TOML document.
//!
//! Every section and field has a default, so an empty file is a valid configuration and a
//! file only needs what it changes:
//!
//! ```
//! let config = darf_core::Config::from_toml_str(r#"
//!     [detector]
//!     confidence = 0.4
//!     [darf]
//!     near_range_m = 25.0
//! "#).unwrap();
//! assert_eq!(config.detector.confidence, 0.4);
//! assert_eq!(config.darf.min_component_px, 150);
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::ranging::camera::CameraConfig;
use crate::darf::DarfConfig;
use crate::depth::DepthPreset;
use crate::detect::{DetectorFormat, Thresholds};
use crate::error::{Error, Result};
use crate::ranging::RangingConfig;
use crate::runtime::RuntimeConfig;
use crate::schedule::ScheduleConfig;
use crate::track::TrackerConfig;

/// Everything the pipeline needs to know.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Directory model file names are resolved against.
    pub models_dir: PathBuf,
    pub runtime: RuntimeConfig,
    pub depth: DepthConfig,
    pub detector: DetectorConfig,
    pub darf: DarfConfig,
    pub ranging: RangingConfig,
    /// The camera's intrinsics and mounting, for the `ground-plane` and `fused` ranging methods.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraConfig>,
    /// Tracking across the frames of a video or stream.
    pub tracker: TrackerConfig,
    /// What runs on which frame of a video or stream.
    pub schedule: ScheduleConfig,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            models_dir: PathBuf::from("models"),
            runtime: RuntimeConfig::default(),
            depth: DepthConfig::default(),
            detector: DetectorConfig::default(),
            darf: DarfConfig::default(),
            ranging: RangingConfig::default(),
            camera: None,
            tracker: TrackerConfig::default(),
            schedule: ScheduleConfig::default(),
        }
    }
}

/// Which depth network, and where its file is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthConfig {
    pub preset: DepthPreset,
    /// Model file; empty means the preset's default file name in `models_dir`.
    pub model: Option<PathBuf>,
    /// `[w, h]` for a model with free input dims (multiples of 16); default: the preset's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub input_size: Option<[u32; 2]>,
}

impl Default for DepthConfig {
    fn default() -> Self {
        DepthConfig { preset: DepthPreset::Rtmonodepth, model: None, input_size: None }
    }
}

/// Which detector, where its file is, and how it is run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DetectorConfig {
    pub model: PathBuf,
    pub format: DetectorFormat,
    /// The full frame's long side in network pixels; ROI crops run at the same scale.
    pub imgsz: u32,
    pub confidence: f32,
    pub iou: f32,
    pub max_detections: usize,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        let t = Thresholds::default();
        DetectorConfig {
            model: PathBuf::from("yolov8n_dyn_fp32.onnx"),
            format: DetectorFormat::Auto,
            imgsz: 640,
            confidence: t.confidence,
            iou: t.iou,
            max_detections: t.max_detections,
        }
    }
}

impl DetectorConfig {
    pub fn thresholds(&self) -> Thresholds {
        Thresholds { confidence: self.confidence, iou: self.iou, max_detections: self.max_detections }
    }
}

impl Config {
    /// Parses a TOML document; unknown keys are errors, so typos do not pass silently.
    pub fn from_toml_str(text: &str) -> Result<Self> {
        let config: Config = toml::from_str(text).map_err(|e| Error::Config(e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// Reads a TOML file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.to_owned(), error: source })?;
        Config::from_toml_str(&text).map_err(|e| Error::Config(format!("{}: {e}", path.display())))
    }

    /// The configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# cannot serialise configuration: {e}\n"))
    }

    pub fn with_models_dir(mut self, dir: impl Into<PathBuf>) -> Self {
        self.models_dir = dir.into();
        self
    }

    pub fn with_depth(mut self, preset: DepthPreset, model: Option<PathBuf>) -> Self {
        self.depth = DepthConfig { preset, model, input_size: None };
        self
    }

    pub fn with_detector_model(mut self, model: impl Into<PathBuf>) -> Self {
        self.detector.model = model.into();
        self
    }

    pub fn with_darf(mut self, enabled: bool) -> Self {
        self.darf.enabled = enabled;
        self
    }

    /// The depth model's path: as given if it exists, else under `models_dir`. Without a model
    /// given, RT-MonoDepth-S is the variant setup picked for this CPU where it did
    /// ([`crate::runtime::DEPTH_SETUP_FILE`]), else the preset's file.
    pub fn depth_model_path(&self) -> PathBuf {
        if self.depth.model.is_none() && self.depth.preset == DepthPreset::Rtmonodepth {
            let local = Path::new(crate::runtime::LOCAL_MODELS_DIR).join(crate::runtime::DEPTH_SETUP_FILE);
            if let Some(path) = crate::runtime::find_local(&local) {
                return path;
            }
        }
        let file = self.depth.model.clone().unwrap_or_else(|| PathBuf::from(self.depth.preset.default_file()));
        self.resolve(&file)
    }

    pub fn detector_model_path(&self) -> PathBuf {
        self.resolve(&self.detector.model)
    }

    fn resolve(&self, file: &Path) -> PathBuf {
        if file.is_absolute() || file.exists() {
            file.to_owned()
        } else {
            self.models_dir.join(file)
        }
    }

    /// Checks values serde cannot: ranges and sizes.
    pub fn validate(&self) -> Result<()> {
        self.tracker.validate()?;
        self.schedule.validate(&self.tracker)?;
        let d = &self.detector;
        let err = |m: String| Err(Error::Config(m));
        if !(0.0..=1.0).contains(&d.confidence) {
            return err(format!("detector.confidence must be in [0, 1], got {}", d.confidence));
        }
        if !(0.0..=1.0).contains(&d.iou) {
            return err(format!("detector.iou must be in [0, 1], got {}", d.iou));
        }
        if d.imgsz < 32 {
            return err(format!("detector.imgsz must be at least 32, got {}", d.imgsz));
        }
        let f = &self.darf;
        if !(f.work_scale > 0.0 && f.work_scale <= 1.0) {
            return err(format!("darf.work_scale must be in (0, 1], got {}", f.work_scale));
        }
        if f.smooth_sigma_space <= 0.0 || f.smooth_sigma_range <= 0.0 {
            return err("darf.smooth_sigma_space and darf.smooth_sigma_range must be positive".into());
        }
        if f.near_range_m <= 0.0 {
            return err(format!("darf.near_range_m must be positive, got {}", f.near_range_m));
        }
        if let Some(c) = &self.camera {
            if c.height_m.is_nan() || c.height_m <= 0.0 {
                return err(format!("camera.height_m must be positive, got {}", c.height_m));
            }
            if !(c.hfov_deg > 1.0 && c.hfov_deg < 179.0) {
                return err(format!("camera.hfov_deg must be between 1 and 179 degrees, got {}", c.hfov_deg));
            }
            for (name, v) in [("fx", c.fx), ("fy", c.fy)] {
                if let Some(v) = v.filter(|v| !(v.is_finite() && *v > 0.0)) {
                    return err(format!("camera.{name} must be a positive focal length in pixels, got {v}"));
                }
            }
        }
        for (class, prior) in &self.ranging.class_heights {
            if !(prior.height_m > 0.0 && prior.height_m.is_finite() && prior.sigma_m > 0.0 && prior.sigma_m.is_finite()) {
                return err(format!("ranging.class_heights.{class}: height_m and sigma_m must be positive, got {prior:?}"));
            }
        }
        let r = &self.ranging.road_fit;
        if !(r.inlier_tolerance > 0.0 && r.min_ground_m > 0.0 && r.max_ground_m > r.min_ground_m && r.step_px > 0) {
            return err("ranging.road_fit: inlier_tolerance, min_ground_m and step_px must be positive, max_ground_m above min_ground_m".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_through_toml() {
        let config = Config::default();
        assert_eq!(Config::from_toml_str(&config.to_toml()).unwrap(), config);
    }

    #[test]
    fn camera_and_ranging_method_from_toml() {
        let config = Config::from_toml_str(
            "[ranging]\nmethod = \"ground-plane\"\n[camera]\nfx = 700.0\nfy = 700.0\ncx = 600.0\ncy = 180.0\nheight_m = 1.5\npitch_deg = 1.0\n",
        )
        .unwrap();
        assert_eq!(config.ranging.method, crate::ranging::RangingMethod::GroundPlane);
        let camera = config.camera.as_ref().unwrap().resolve().unwrap();
        assert_eq!((camera.fy, camera.height_m), (700.0, 1.5));
        assert!((camera.pitch - 1f64.to_radians()).abs() < 1e-12);
        assert_eq!(Config::from_toml_str(&config.to_toml()).unwrap(), config);
        assert!(Config::from_toml_str("[camera]\nheight_m = -1.0").is_err());
        // Self-calibration's settings: a zero focal length or field of view is refused by name.
        let err = Config::from_toml_str("[camera]\nmode = \"auto\"\nfx = 0.0").unwrap_err().to_string();
        assert!(err.contains("camera.fx"), "{err}");
        assert!(Config::from_toml_str("[camera]\nmode = \"auto\"\nhfov_deg = 0.0").unwrap_err().to_string().contains("hfov_deg"));
        let c = Config::from_toml_str("[ranging.class_heights]\nrickshaw = { height_m = 1.9, sigma_m = 0.15 }").unwrap();
        assert_eq!(c.ranging.class_heights["rickshaw"].height_m, 1.9);
        assert_eq!(c.ranging.class_heights["car"].height_m, 1.5, "the defaults stay");
        assert!(Config::from_toml_str("[ranging.class_heights]\ncng = { height_m = 0.0, sigma_m = 0.1 }").is_err());
        assert!(Config::from_toml_str("[ranging]\nmethod = \"sonar\"").is_err());
    }

    #[test]
    fn unknown_keys_and_bad_values_are_refused() {
        let e = Config::from_toml_str("[darf]\nnear_treshold = 0.3").unwrap_err().to_string();
        assert!(e.contains("near_treshold"), "{e}");
        assert!(Config::from_toml_str("[detector]\nconfidence = 2.0").is_err());
        assert!(Config::from_toml_str("[depth]\npreset = \"midas-huge\"").is_err());
    }
}
