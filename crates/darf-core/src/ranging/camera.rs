//! The camera: pinhole intrinsics and how it is mounted above a flat road (SPEC §3).
//!
//! With the intrinsics, the mounting height `H` and the pitch (and roll) of the camera, a pixel
//! below the horizon that shows the road has a known depth: `Z = fy·H / (cos θ·(y − y_horizon))`
//! for pitch θ and no roll. That is what the `ground-plane` and `fused` ranging methods use.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The camera as configured: explicit intrinsics, or a KITTI calibration file's `P2`
/// (explicit values override the file's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// `given`: the values below; `auto`: estimated from the video itself (the default without
    /// a `[camera]` section; fx or fy given here are kept, see [`super::selfcal`]); `off`: no
    /// camera, so no road-plane ranging.
    pub mode: CameraMode,
    /// For `auto` without fx: the horizontal field of view, degrees. 81.4° is the camera the
    /// shipped depth nets were trained on (KITTI's, 721 px over 1242), so their metres agree.
    pub hfov_deg: f64,
    /// A KITTI object calibration file; its `P2` gives fx, fy, cx, cy.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kitti_calib: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fx: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fy: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cx: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cy: Option<f64>,
    /// Height of the optical centre above the road, metres (KITTI: 1.65).
    pub height_m: f64,
    /// Downward tilt of the optical axis, degrees (positive: looking down at the road).
    pub pitch_deg: f64,
    /// Rotation about the optical axis, degrees (positive: the image's horizon runs down to the right).
    pub roll_deg: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            mode: CameraMode::Given,
            hfov_deg: DEFAULT_HFOV_DEG,
            kitti_calib: None,
            fx: None,
            fy: None,
            cx: None,
            cy: None,
            height_m: 1.65,
            pitch_deg: 0.0,
            roll_deg: 0.0,
        }
    }
}

/// The field of view self-calibration assumes without a focal length, degrees.
pub const DEFAULT_HFOV_DEG: f64 = 81.4;

/// Where the camera comes from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CameraMode {
    /// The configured values.
    #[default]
    Given,
    /// Estimated from the frames ([`super::selfcal`]).
    Auto,
    /// None.
    Off,
}

impl CameraConfig {
    /// The camera these settings describe; a missing intrinsic or an impossible value is an error.
    pub fn resolve(&self) -> Result<Camera> {
        let from_file = match &self.kitti_calib {
            Some(path) => Some(crate::eval::kitti::read_calib(path)?.p2_intrinsics()),
            None => None,
        };
        let pick = |explicit: Option<f64>, i: usize, name: &str| {
            explicit.or(from_file.map(|f| f[i])).ok_or_else(|| {
                Error::Config(format!("camera.{name} is missing: give fx, fy, cx, cy or camera.kitti_calib"))
            })
        };
        let camera = Camera {
            fx: pick(self.fx, 0, "fx")?,
            fy: pick(self.fy, 1, "fy")?,
            cx: pick(self.cx, 2, "cx")?,
            cy: pick(self.cy, 3, "cy")?,
            height_m: self.height_m,
            pitch: self.pitch_deg.to_radians(),
            roll: self.roll_deg.to_radians(),
        };
        camera.validate()?;
        Ok(camera)
    }
}

/// A pinhole camera at a known height above a flat road.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Metres above the road.
    pub height_m: f64,
    /// Radians, positive looking down.
    pub pitch: f64,
    /// Radians about the optical axis.
    pub roll: f64,
}

impl Camera {
    /// A level camera (no pitch or roll) from a KITTI calibration file's `P2`.
    pub fn from_kitti_calib(path: &Path, height_m: f64) -> Result<Self> {
        let [fx, fy, cx, cy] = crate::eval::kitti::read_calib(path)?.p2_intrinsics();
        let camera = Camera { fx, fy, cx, cy, height_m, pitch: 0.0, roll: 0.0 };
        camera.validate()?;
        Ok(camera)
    }

    fn validate(&self) -> Result<()> {
        let ok = |v: f64| v.is_finite();
        if !(self.fx > 0.0 && self.fy > 0.0 && ok(self.fx) && ok(self.fy)) {
            return Err(Error::Config(format!("camera focal lengths must be positive, got fx {} fy {}", self.fx, self.fy)));
        }
        if !(ok(self.cx) && ok(self.cy)) {
            return Err(Error::Config("camera principal point must be finite".into()));
        }
        if !(self.height_m > 0.0 && ok(self.height_m)) {
            return Err(Error::Config(format!("camera.height_m must be positive, got {}", self.height_m)));
        }
        if self.pitch.abs() >= std::f64::consts::FRAC_PI_4 || self.roll.abs() >= std::f64::consts::FRAC_PI_4 {
            return Err(Error::Config("camera pitch and roll must be within ±45°".into()));
        }
        Ok(())
    }

    /// The road's unit normal (pointing down, towards the road) in camera coordinates
    /// (x right, y down, z forward): the camera's tilt applied to the level camera's `(0, 1, 0)`.
    fn road_normal(&self) -> [f64; 3] {
        let (sp, cp) = self.pitch.sin_cos();
        let (sr, cr) = self.roll.sin_cos();
        [-sr * cp, cr * cp, sp]
    }

    /// Depth along the optical axis of the road at pixel `(x, y)`; `None` at or above the horizon.
    pub fn ground_depth(&self, x: f64, y: f64) -> Option<f64> {
        self.ground().depth(x, y)
    }

    /// The road as this camera sees it, for the depth of many pixels: the road's normal is
    /// computed once, not per pixel (a road-plane fit asks for about 30 000).
    pub fn ground(&self) -> Ground {
        Ground { normal: self.road_normal(), fx: self.fx, fy: self.fy, cx: self.cx, cy: self.cy, height_m: self.height_m }
    }

    /// Image row of the horizon in column `x`.
    pub fn horizon_y(&self, x: f64) -> f64 {
        let n = self.road_normal();
        // n·((x−cx)/fx, (y−cy)/fy, 1) = 0, solved for y.
        self.cy - self.fy * (n[2] + n[0] * (x - self.cx) / self.fx) / n[1]
    }
}

/// The road plane in one camera's pixels ([`Camera::ground`]).
#[derive(Debug, Clone, Copy)]
pub struct Ground {
    normal: [f64; 3],
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    height_m: f64,
}

impl Ground {
    /// Depth along the optical axis of the road at pixel `(x, y)`; `None` at or above the horizon.
    pub fn depth(&self, x: f64, y: f64) -> Option<f64> {
        let n = self.normal;
        let ray = [(x - self.cx) / self.fx, (y - self.cy) / self.fy, 1.0];
        let along = n[0] * ray[0] + n[1] * ray[1] + n[2] * ray[2];
        (along > 1e-9).then(|| self.height_m / along).filter(|z| z.is_finite())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kitti_like() -> Camera {
        Camera { fx: 721.5, fy: 721.5, cx: 609.6, cy: 172.9, height_m: 1.65, pitch: 0.0, roll: 0.0 }
    }

    #[test]
    fn level_camera_is_the_flat_ground_formula() {
        let c = kitti_like();
        let z = c.ground_depth(300.0, 172.9 + 72.15).unwrap();
        assert!((z - 721.5 * 1.65 / 72.15).abs() < 1e-9, "{z}");
        assert!(c.ground_depth(600.0, 172.0).is_none());
        assert!((c.horizon_y(0.0) - 172.9).abs() < 1e-9);
    }

    #[test]
    fn pitch_moves_the_horizon_up_and_matches_the_closed_form() {
        let c = Camera { pitch: 2f64.to_radians(), ..kitti_like() };
        let th = c.pitch;
        let yh = c.cy - c.fy * th.tan();
        assert!((c.horizon_y(c.cx) - yh).abs() < 1e-6);
        let y = 300.0;
        let expected = c.fy * c.height_m / (th.cos() * (y - yh));
        assert!((c.ground_depth(c.cx, y).unwrap() - expected).abs() < 1e-6);
    }

    #[test]
    fn roll_tilts_the_horizon() {
        let c = Camera { roll: 3f64.to_radians(), ..kitti_like() };
        let (left, right) = (c.horizon_y(0.0), c.horizon_y(1242.0));
        assert!(right > left, "{left} {right}");
        // On the horizon the road is infinitely far; just below it, far away.
        assert!(c.ground_depth(1000.0, c.horizon_y(1000.0) + 0.5).unwrap() > 1000.0);
    }

    #[test]
    fn missing_intrinsics_and_bad_height_are_refused() {
        let e = CameraConfig { fx: Some(700.0), ..Default::default() }.resolve().unwrap_err().to_string();
        assert!(e.contains("camera.fy"), "{e}");
        let cfg = CameraConfig { fx: Some(700.0), fy: Some(700.0), cx: Some(600.0), cy: Some(180.0), height_m: 0.0, ..Default::default() };
        assert!(cfg.resolve().unwrap_err().to_string().contains("height_m"));
    }
}
