//! Self-calibration: the camera's horizon, roll and height from the objects it sees.
//!
//! An object of real height `H_obj` standing on a flat road at depth `Z` is `h = fy·H_obj / Z`
//! pixels tall, and its bottom is `fy·H_cam / Z` below the horizon. So across objects
//!
//! ```text
//! y_bottom = y_horizon + tan(roll)·(x − cx) + H_cam · (h / H_obj)
//! ```
//!
//! is linear in `h / H_obj` with the camera's height as the slope and the horizon as the
//! intercept, whatever the focal length (it cancels). A robust weighted fit over the objects of
//! the classes with a height prior ([`HeightPrior`], configurable per class) gives the height,
//! the horizon (so the pitch) and the roll, with their uncertainties; each object errs by its
//! class's spread of heights, and the odd one (a van among cars, an occluded bottom, a person
//! on a balcony) is weighted out. The focal length is the one thing the pixels cannot give: all
//! monocular cues (object sizes, the road's slope, a metric depth net's metres) scale with it,
//! so it comes from the configuration, the file's metadata ([`super::focal`]) or a stated field
//! of view, in that order.

use std::collections::{BTreeMap, VecDeque};

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use super::camera::Camera;
use super::focal::{focal_from_fov, FocalReading, FocalSource};
use crate::geometry::BBox;

/// Objects kept for the fit, the latest.
const MAX_SAMPLES: usize = 2000;
/// Pixel scatter of a box's bottom edge, px.
const EDGE_SIGMA_PX: f64 = 2.0;
/// Objects with a box shorter than this are too small to say much.
const MIN_BOX_PX: f32 = 20.0;
/// Detections under this confidence are not used.
const MIN_CONFIDENCE: f32 = 0.5;

/// A class's typical real height and its spread, m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeightPrior {
    pub height_m: f64,
    pub sigma_m: f64,
}

/// Heights of the COCO classes that stand on the road. Car and person are KITTI's label means
/// (cars 1.49 ± 0.08 m over 382 labels, pedestrians 1.72 ± 0.07 m) with the spread widened for
/// SUVs and children; the rest are wide.
pub fn default_height_priors() -> BTreeMap<String, HeightPrior> {
    [("car", 1.5, 0.12), ("person", 1.7, 0.12), ("bus", 3.2, 0.4), ("truck", 3.0, 0.6)]
        .into_iter()
        .map(|(c, h, s)| (c.to_owned(), HeightPrior { height_m: h, sigma_m: s }))
        .collect()
}

/// Deserialises a table of priors on top of the defaults.
pub fn with_default_priors<'de, D: serde::Deserializer<'de>>(d: D) -> Result<BTreeMap<String, HeightPrior>, D::Error> {
    let mut priors = default_height_priors();
    priors.extend(BTreeMap::<String, HeightPrior>::deserialize(d)?);
    Ok(priors)
}

/// Settings of the self-calibration (`[camera] mode = "auto"`).
#[derive(Debug, Clone, PartialEq)]
pub struct SelfCalConfig {
    /// The focal length in pixels, where known (the configuration, image metadata).
    pub fx: Option<f64>,
    /// Otherwise the horizontal field of view, degrees.
    pub hfov_deg: f64,
    pub priors: BTreeMap<String, HeightPrior>,
    /// Objects the fit needs before its camera is used.
    pub min_objects: usize,
}

/// The camera as self-calibration has it so far, reported with each frame's ranging.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraEstimate {
    /// `self-calibration`.
    pub source: String,
    /// Whether the estimate is sure enough to range with (see `reason` when not).
    pub converged: bool,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Where fx comes from: `configured`, `exif`, `container` or `field-of-view`.
    pub fx_source: FocalSource,
    /// Why the file's focal length was not used, where it had a broken one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fx_note: Option<String>,
    pub height_m: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
    /// The horizon's row at the image centre, px.
    pub horizon_y: f64,
    /// One sigma of the height and of the horizon.
    pub height_sigma_m: f64,
    pub horizon_sigma_px: f64,
    /// Objects the fit kept, of those seen.
    pub objects: usize,
    pub objects_seen: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

impl CameraEstimate {
    /// The camera to range with, once converged.
    pub fn camera(&self) -> Option<Camera> {
        self.converged.then_some(Camera {
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
            height_m: self.height_m,
            pitch: self.pitch_deg.to_radians(),
            roll: self.roll_deg.to_radians(),
        })
    }
}

#[derive(Debug, Clone, Copy)]
struct Sample {
    /// Box centre column from the image centre, px.
    dx: f64,
    /// Bottom row, px.
    bottom: f64,
    /// Box height over the class's real height, px/m.
    u: f64,
    /// The class's relative spread of heights.
    spread: f64,
}

/// The self-calibration of one camera, fed frame after frame.
#[derive(Debug, Clone)]
pub struct SelfCalibration {
    config: SelfCalConfig,
    size: Option<(u32, u32)>,
    samples: VecDeque<Sample>,
    focal: Option<FocalReading>,
    estimate: Option<CameraEstimate>,
}

impl SelfCalibration {
    pub fn new(config: SelfCalConfig) -> Self {
        SelfCalibration { config, size: None, samples: VecDeque::new(), focal: None, estimate: None }
    }

    /// What the file's metadata says of the focal length, for frames of the size it was read
    /// at: used unless fx is configured; a broken one is reported and the field of view used.
    pub fn set_focal(&mut self, reading: FocalReading) {
        self.focal = Some(reading);
    }

    /// Takes one frame's detections, `(class, box, confidence)`, and refits. A frame of another
    /// size is another camera: the fit starts over.
    pub fn observe<'a>(&mut self, width: u32, height: u32, objects: impl IntoIterator<Item = (&'a str, BBox, f32)>) -> &CameraEstimate {
        if self.size != Some((width, height)) {
            self.size = Some((width, height));
            self.samples.clear();
        }
        const EDGE_PX: f32 = 2.0;
        for (class, b, confidence) in objects {
            let Some(prior) = self.config.priors.get(class) else { continue };
            let cut = b.x1 <= EDGE_PX || b.y1 <= EDGE_PX || b.x2 >= width as f32 - EDGE_PX || b.y2 >= height as f32 - EDGE_PX;
            if cut || confidence < MIN_CONFIDENCE || b.height() < MIN_BOX_PX || prior.height_m <= 0.0 {
                continue;
            }
            if self.samples.len() == MAX_SAMPLES {
                self.samples.pop_front();
            }
            self.samples.push_back(Sample {
                dx: f64::from(b.centre().0) - f64::from(width) / 2.0,
                bottom: f64::from(b.y2),
                u: f64::from(b.height()) / prior.height_m,
                spread: prior.sigma_m / prior.height_m,
            });
        }
        let estimate = self.fit(width, height);
        self.estimate.insert(estimate)
    }

    /// The latest estimate; `None` before any frame.
    pub fn estimate(&self) -> Option<&CameraEstimate> {
        self.estimate.as_ref()
    }

    fn fit(&self, width: u32, height: u32) -> CameraEstimate {
        let (w, h) = (f64::from(width), f64::from(height));
        let (fx, fx_source, fx_note) = match (self.config.fx, &self.focal) {
            (Some(fx), _) => (fx, FocalSource::Configured, None),
            (None, Some(Ok(hint))) => (hint.fx_px, hint.source, None),
            (None, Some(Err(why))) => (focal_from_fov(self.config.hfov_deg, width), FocalSource::FieldOfView, Some(why.clone())),
            (None, None) => (focal_from_fov(self.config.hfov_deg, width), FocalSource::FieldOfView, None),
        };
        let mut est = CameraEstimate {
            source: "self-calibration".into(),
            converged: false,
            fx,
            fy: fx,
            cx: w / 2.0,
            cy: h / 2.0,
            fx_source,
            fx_note,
            height_m: 1.5,
            pitch_deg: 0.0,
            roll_deg: 0.0,
            horizon_y: h / 2.0,
            height_sigma_m: f64::INFINITY,
            horizon_sigma_px: f64::INFINITY,
            objects: 0,
            objects_seen: self.samples.len(),
            reason: None,
        };
        let n = self.samples.len();
        if n < self.config.min_objects {
            est.reason = Some(format!("{n} object(s) of a class with a height prior seen so far, {} needed", self.config.min_objects));
            return finite(est);
        }
        let Some(fit) = robust_fit(&self.samples) else {
            est.reason = Some("the objects do not fix the horizon and height (all at one distance?)".into());
            return finite(est);
        };
        let [a, b, cam_h] = fit.params;
        let roll = (b * est.fx / est.fy).atan();
        let pitch = ((est.cy - a) * roll.cos() / est.fy).atan();
        est.height_m = cam_h;
        est.roll_deg = roll.to_degrees();
        est.pitch_deg = pitch.to_degrees();
        est.horizon_y = a;
        est.horizon_sigma_px = fit.sigmas[0];
        est.height_sigma_m = fit.sigmas[2];
        est.objects = fit.inliers;
        let one_degree_px = est.fy * 1f64.to_radians().tan();
        est.reason = if fit.inliers < self.config.min_objects {
            Some(format!("only {} of {n} objects agree on one road plane", fit.inliers))
        } else if !(0.3..=5.0).contains(&cam_h) {
            Some(format!("a camera {cam_h:.2} m above the road is not one on a vehicle"))
        } else if pitch.abs() > 30f64.to_radians() || roll.abs() > 15f64.to_radians() {
            Some(format!("pitch {:.1}° or roll {:.1}° is not a road camera's", est.pitch_deg, est.roll_deg))
        } else if est.height_sigma_m > 0.1 * cam_h || est.horizon_sigma_px > one_degree_px {
            Some(format!("not sure yet: height ±{:.2} m, horizon ±{:.1} px", est.height_sigma_m, est.horizon_sigma_px))
        } else {
            None
        };
        est.converged = est.reason.is_none();
        finite(est)
    }
}

/// Infinite sigmas (nothing known yet) are reported as large finite ones: JSON has no infinity.
fn finite(mut est: CameraEstimate) -> CameraEstimate {
    for v in [&mut est.height_sigma_m, &mut est.horizon_sigma_px] {
        if !v.is_finite() {
            *v = 1e6;
        }
    }
    est
}

struct Fit {
    /// `[horizon at the centre column, tan(roll)·fy/fx…, camera height]` as in the module docs.
    params: [f64; 3],
    sigmas: [f64; 3],
    inliers: usize,
}

/// `bottom = a + b·dx + H·u` by iteratively reweighted least squares: each object weighted by
/// its expected scatter (its class's height spread at the current `H`, and the edge's), Huber
/// weights first, then Tukey's biweight to drop the objects that are not on the road plane.
fn robust_fit(samples: &VecDeque<Sample>) -> Option<Fit> {
    let mut params = Vector3::new(0.0, 0.0, 1.5);
    let mut weights = vec![1.0; samples.len()];
    let mut scale = 1.0;
    let mut covariance = Matrix3::zeros();
    for iteration in 0..20 {
        let cam_h = params[2];
        let sigma = |s: &Sample| (cam_h * s.u * s.spread).hypot(EDGE_SIGMA_PX);
        let (mut ata, mut atb) = (Matrix3::zeros(), Vector3::zeros());
        for (s, w) in samples.iter().zip(&weights) {
            let row = Vector3::new(1.0, s.dx, s.u);
            let w = w / sigma(s).powi(2);
            ata += row * row.transpose() * w;
            atb += row * (w * s.bottom);
        }
        let inverse = ata.try_inverse()?;
        params = inverse * atb;
        let normalised: Vec<f64> =
            samples.iter().map(|s| (s.bottom - (params[0] + params[1] * s.dx + params[2] * s.u)) / sigma(s)).collect();
        let mut abs: Vec<f64> = normalised.iter().map(|r| r.abs()).collect();
        abs.sort_by(f64::total_cmp);
        scale = (1.4826 * abs[abs.len() / 2]).max(0.5);
        let tukey = iteration >= 5;
        for (w, r) in weights.iter_mut().zip(&normalised) {
            let t = r / scale;
            *w = if tukey {
                let c = 4.685;
                if t.abs() < c { (1.0 - (t / c).powi(2)).powi(2) } else { 0.0 }
            } else {
                let k = 1.345;
                if t.abs() <= k { 1.0 } else { k / t.abs() }
            };
        }
        covariance = inverse;
    }
    let inliers = weights.iter().filter(|w| **w > 0.5).count();
    let sigmas = [0, 1, 2].map(|i| scale * covariance[(i, i)].max(0.0).sqrt());
    params.iter().all(|v| v.is_finite()).then_some(Fit { params: [params[0], params[1], params[2]], sigmas, inliers })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Objects on a flat road seen by `camera`: cars and people at 6 to 40 m.
    fn scene(camera: &Camera, objects: usize) -> Vec<(&'static str, BBox, f32)> {
        (0..objects)
            .map(|i| {
                let z = 6.0 + (i * 37 % 34) as f64;
                let x = -6.0 + (i * 13 % 12) as f64;
                let (class, real_h, real_w) = if i % 4 == 0 { ("person", 1.7, 0.6) } else { ("car", 1.5, 1.7) };
                // Project the object's bottom centre and top centre.
                let project = |y: f64| {
                    let (sp, cp) = camera.pitch.sin_cos();
                    // Level camera coordinates, then pitched down by `pitch`.
                    let (yc, zc) = (y * cp - z * sp, y * sp + z * cp);
                    (camera.cx + camera.fx * x / zc, camera.cy + camera.fy * yc / zc)
                };
                let (u, bottom) = project(camera.height_m);
                let (_, top) = project(camera.height_m - real_h);
                let half_w = camera.fx * real_w / z / 2.0;
                (class, BBox::new((u - half_w) as f32, top as f32, (u + half_w) as f32, bottom as f32), 0.9)
            })
            .collect()
    }

    fn config() -> SelfCalConfig {
        SelfCalConfig { fx: None, hfov_deg: 81.4, priors: default_height_priors(), min_objects: 15 }
    }

    #[test]
    fn recovers_height_and_pitch_of_a_road_camera() {
        let camera = Camera { fx: 720.0, fy: 720.0, cx: 621.0, cy: 187.5, height_m: 1.3, pitch: 2f64.to_radians(), roll: 0.0 };
        let mut cal = SelfCalibration::new(config());
        let est = cal.observe(1242, 375, scene(&camera, 40)).clone();
        assert!(est.converged, "{est:?}");
        assert!((est.height_m / 1.3 - 1.0).abs() < 0.05, "{est:?}");
        assert!((est.pitch_deg - 2.0).abs() < 0.5, "{est:?}");
        assert!(est.roll_deg.abs() < 0.5, "{est:?}");
        // The focal length is the stated field of view's (81.4° over 1242 px is KITTI's 721).
        assert!((est.fx - 721.5).abs() < 1.0, "{}", est.fx);
    }

    #[test]
    fn too_few_or_degenerate_objects_do_not_converge_and_say_why() {
        let camera = Camera { fx: 720.0, fy: 720.0, cx: 621.0, cy: 187.5, height_m: 1.65, pitch: 0.0, roll: 0.0 };
        let mut cal = SelfCalibration::new(config());
        let est = cal.observe(1242, 375, scene(&camera, 5)).clone();
        assert!(!est.converged && est.reason.as_deref().is_some_and(|r| r.contains("needed")), "{est:?}");
        assert!(est.camera().is_none());
        // The sky: nothing with a height prior.
        let mut cal = SelfCalibration::new(config());
        let est = cal.observe(640, 480, [("kite", BBox::new(10.0, 10.0, 60.0, 60.0), 0.9)]).clone();
        assert!(!est.converged);
        let json = serde_json::to_string(&est).unwrap();
        assert!(!json.contains("null") || json.contains("reason"), "{json}");
        assert!(est.height_sigma_m.is_finite() && est.horizon_sigma_px.is_finite());
        // Every object at one distance: the horizon and the height trade off.
        let same: Vec<_> = (0..30).map(|i| ("car", BBox::new(100.0 + 30.0 * i as f32, 200.0, 150.0 + 30.0 * i as f32, 250.0), 0.9)).collect();
        let mut cal = SelfCalibration::new(config());
        assert!(!cal.observe(1242, 375, same).converged);
    }
}
