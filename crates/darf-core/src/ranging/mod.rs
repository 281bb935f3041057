//! From a detection and the depth map to a distance in metres (SPEC §2.4, §2.5).

use std::path::PathBuf;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

pub mod calibrate;
pub mod camera;
pub mod focal;
mod model;
pub mod roadscale;
pub mod selfcal;
pub mod size;

use crate::depth::{DepthKind, DepthMap};
use crate::error::{Error, Result};
use crate::geometry::BBox;
use calibrate::Calibration;
use camera::Camera;
pub use model::DistanceModel;
use roadscale::{fit_road_scale, RoadFit, RoadFitConfig};

/// How metres are obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RangingMethod {
    /// `fused` when a camera is configured; otherwise `depth-metric` for metric nets, else `thesis`.
    #[default]
    Auto,
    /// Relative depth (§2.4) through the chosen distance model with the thesis's coefficients (§2.5).
    Thesis,
    /// Relative depth (§2.4) through the model and coefficients of a calibration file.
    Calibrated,
    /// The depth net's metres, read from the object's own pixels.
    DepthMetric,
    /// Geometry only: the road's depth at the bottom edge of the box (needs a camera).
    GroundPlane,
    /// The depth map put in metres by its per-frame fit to the road plane (needs a camera).
    Fused,
    /// The class's real height over the box's, `Z = fy · H / h` (needs the camera's focal length
    /// and a class height prior, `class_heights`; a box cut at the top or bottom has none).
    Size,
}

impl RangingMethod {
    /// Every method that names one way of ranging (all but `auto`).
    pub const CONCRETE: [RangingMethod; 6] = [
        RangingMethod::Thesis,
        RangingMethod::Calibrated,
        RangingMethod::DepthMetric,
        RangingMethod::GroundPlane,
        RangingMethod::Fused,
        RangingMethod::Size,
    ];

    pub fn as_str(&self) -> &'static str {
        match self {
            RangingMethod::Auto => "auto",
            RangingMethod::Thesis => "thesis",
            RangingMethod::Calibrated => "calibrated",
            RangingMethod::DepthMetric => "depth-metric",
            RangingMethod::GroundPlane => "ground-plane",
            RangingMethod::Fused => "fused",
            RangingMethod::Size => "size",
        }
    }
}

impl std::fmt::Display for RangingMethod {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for RangingMethod {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        std::iter::once(RangingMethod::Auto).chain(RangingMethod::CONCRETE).find(|m| m.as_str() == s).ok_or_else(|| {
            Error::Config(format!(
                "unknown ranging method `{s}` (known: auto, thesis, calibrated, depth-metric, ground-plane, fused, size)"
            ))
        })
    }
}

/// Which of an object's depth values make its distance, for the methods that read the depth map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ObjectStatistic {
    /// The median over the box's central columns and lower-middle rows, where the object
    /// itself is and background and road are least.
    #[default]
    ObjectPixels,
    /// The thesis's blend over the whole box: `0.5·mean + 0.2·median + 0.15·min + 0.15·max`.
    BoxBlend,
}

impl ObjectStatistic {
    pub const ALL: [ObjectStatistic; 2] = [ObjectStatistic::ObjectPixels, ObjectStatistic::BoxBlend];

    pub fn as_str(&self) -> &'static str {
        match self {
            ObjectStatistic::ObjectPixels => "object-pixels",
            ObjectStatistic::BoxBlend => "box-blend",
        }
    }
}

/// Ranging settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RangingConfig {
    pub method: RangingMethod,
    /// The distance model the `thesis` method uses.
    pub model: DistanceModel,
    /// Its coefficients; empty means the thesis's.
    pub coefficients: Vec<f64>,
    /// A calibration file written by `darf-cli calibrate`, for the `calibrated` method.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration: Option<PathBuf>,
    /// How `depth-metric` and `fused` read an object's depth.
    pub statistic: ObjectStatistic,
    /// Give the distance of the object's centre (as KITTI labels do), not of its nearest visible
    /// surface, which is what the depth map and the box's bottom edge see: a vehicle seen from
    /// behind is about half its length farther than its rear. Applies to the metric methods.
    pub to_centre: bool,
    /// The `fused` method's road-plane fit.
    pub road_fit: RoadFitConfig,
    /// Real heights of the classes that stand on the road, for self-calibration: a custom
    /// detector's classes (a rickshaw, a CNG) get their own here, beside the defaults
    /// ([`selfcal::default_height_priors`]), which a class named again replaces.
    #[serde(deserialize_with = "selfcal::with_default_priors")]
    pub class_heights: std::collections::BTreeMap<String, selfcal::HeightPrior>,
    /// `fused` also weighs in the `size` distance where the two agree. Off by default: on the
    /// shared KITTI frames (unoccluded labels) it takes the median error from 5.5 to 4.5 %,
    /// but on the KITTI tracking drive, where parked cars hide each other's bottoms and vans
    /// pass for cars, the smoothed distances go from 4.4 to 5.6 %.
    pub fuse_size: bool,
}

impl Default for RangingConfig {
    fn default() -> Self {
        RangingConfig {
            method: RangingMethod::Auto,
            model: DistanceModel::Polynomial,
            coefficients: Vec::new(),
            calibration: None,
            statistic: ObjectStatistic::ObjectPixels,
            to_centre: true,
            road_fit: RoadFitConfig::default(),
            class_heights: selfcal::default_height_priors(),
            fuse_size: false,
        }
    }
}

/// What ranging was done, as reported with each frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RangingInfo {
    /// The method that gave this frame's distances.
    pub method: String,
    /// The distance model, for the `thesis` and `calibrated` methods.
    pub model: Option<String>,
    /// The per-object statistic, for the methods that read the depth map.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub statistic: Option<String>,
    /// The method asked for, when this frame fell back from it (see `road_fit.reason`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fallback_from: Option<String>,
    /// The `fused` method's road-plane fit on this frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub road_fit: Option<RoadFit>,
    /// The camera self-calibration has so far, where it runs (`[camera] mode = "auto"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<selfcal::CameraEstimate>,
}

/// Turns detections into relative depths and metres.
#[derive(Debug, Clone)]
pub struct Ranger {
    requested: RangingMethod,
    method: RangingMethod,
    model: DistanceModel,
    coefficients: Vec<f64>,
    calibration: Option<Calibration>,
    camera: Option<Camera>,
    kind: DepthKind,
    statistic: ObjectStatistic,
    to_centre: bool,
    road_fit: RoadFitConfig,
    class_heights: std::collections::BTreeMap<String, selfcal::HeightPrior>,
    fuse_size: bool,
}

/// The ranging of one object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Range {
    /// SPEC §2.4 on the normalised map (1 = nearest).
    pub relative_depth: f32,
    /// Metres, when they could be computed.
    pub distance_m: Option<f32>,
    /// The part of `distance_m` that steps from the visible surface to the object's centre
    /// (`to_centre`), m.
    pub centre_offset_m: f32,
    /// One sigma of `distance_m`, m, from the method's measured error at that distance
    /// ([`error_rel`]); `None` for the relative-depth methods.
    pub sigma_m: Option<f32>,
}

/// Median relative error `|d − Z| / Z` of a method by true distance (0–10, 10–20, 20–40, 40+ m),
/// measured by `darf-cli eval kitti ../shared/data/kitti` (RT-MonoDepth-S int8, 27 frames, 122
/// objects): each method errs in its own way with distance; they give each distance its sigma,
/// and `fuse_size` weighs the depth map against the box's size by them.
const ERROR_CURVES: [(RangingMethod, [f64; 4]); 4] = [
    (RangingMethod::DepthMetric, [0.081, 0.028, 0.096, 0.221]),
    (RangingMethod::Fused, [0.075, 0.028, 0.085, 0.178]),
    (RangingMethod::GroundPlane, [0.140, 0.050, 0.115, 0.236]),
    (RangingMethod::Size, [0.130, 0.039, 0.073, 0.092]),
];

/// `fused` weighs in the size only where it agrees with the depth map to this many sigmas.
const AGREE_SIGMAS: f64 = 2.0;

/// One sigma of `method`'s relative error at `z` metres: the measured median over 0.6745 (a
/// median absolute error is that many sigmas of a normal error); `None` where not measured.
pub fn error_rel(method: RangingMethod, z: f64) -> Option<f64> {
    let (_, curve) = ERROR_CURVES.iter().find(|(m, _)| *m == method)?;
    let bin = match z {
        z if z < 10.0 => 0,
        z if z < 20.0 => 1,
        z if z < 40.0 => 2,
        _ => 3,
    };
    Some(curve[bin] / 0.6745)
}
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRanging {
    /// One per object, in the order given.
    pub ranges: Vec<Range>,
    pub info: RangingInfo,
}

impl Ranger {
    /// Resolves `auto`, checks that the method can run with this camera and depth net, and
    /// loads the calibration file the `calibrated` method needs.
    pub fn new(config: &RangingConfig, camera: Option<Camera>, kind: DepthKind) -> Result<Self> {
        let coefficients =
            if config.coefficients.is_empty() { config.model.thesis_coefficients().to_vec() } else { config.coefficients.clone() };
        if coefficients.len() != config.model.arity() {
            return Err(Error::Config(format!(
                "distance model `{}` takes {} coefficients, {} given",
                config.model.as_str(),
                config.model.arity(),
                coefficients.len()
            )));
        }
        let calibration = match &config.calibration {
            Some(path) => Some(Calibration::from_file(path)?),
            None if config.method == RangingMethod::Calibrated => {
                return Err(Error::Config(
                    "ranging method `calibrated` needs a calibration file (ranging.calibration or --calibration; make one with `darf-cli calibrate`)".into(),
                ))
            }
            None => None,
        };
        let method = Ranger::resolve(config.method, camera.is_some(), kind)?;
        Ok(Ranger {
            requested: config.method,
            method,
            model: config.model,
            coefficients,
            calibration,
            camera,
            kind,
            statistic: config.statistic,
            to_centre: config.to_centre,
            road_fit: config.road_fit.clone(),
            class_heights: config.class_heights.clone(),
            fuse_size: config.fuse_size,
        })
    }

    fn resolve(method: RangingMethod, has_camera: bool, kind: DepthKind) -> Result<RangingMethod> {
        Ok(match (method, kind) {
            (RangingMethod::Auto, _) if has_camera => RangingMethod::Fused,
            (RangingMethod::Auto, DepthKind::Metric) => RangingMethod::DepthMetric,
            (RangingMethod::Auto, DepthKind::RelativeInverse) => RangingMethod::Thesis,
            (RangingMethod::DepthMetric, DepthKind::RelativeInverse) => {
                return Err(Error::Config(
                    "ranging method `depth-metric` needs a metric depth net; this one gives relative inverse depth".into(),
                ))
            }
            (m @ (RangingMethod::GroundPlane | RangingMethod::Fused | RangingMethod::Size), _) if !has_camera => {
                return Err(Error::Config(format!(
                    "ranging method `{m}` needs the camera: set [camera] (fx, fy, cx, cy or kitti_calib, and height_m)"
                )))
            }
            (m, _) => m,
        })
    }

    /// The method in use (never `auto`).
    pub fn method(&self) -> RangingMethod {
        self.method
    }

    /// The camera in use, if any.
    pub fn camera(&self) -> Option<&Camera> {
        self.camera.as_ref()
    }

    /// Size ranging of `class_names` with the camera's focal length, else `fallback_fy`; `None`
    /// without either.
    pub fn size_ranging(&self, fallback_fy: Option<f64>, class_names: &[String]) -> Option<size::SizeRanging> {
        let fy = self.camera.as_ref().map(|c| c.fy).or(fallback_fy)?;
        Some(size::SizeRanging::new(fy, &self.class_heights, class_names))
    }

    /// Changes the camera (per-frame calibration, as KITTI has), resolving `auto` again.
    pub fn set_camera(&mut self, camera: Option<Camera>) -> Result<()> {
        self.method = Ranger::resolve(self.requested, camera.is_some(), self.kind)?;
        self.camera = camera;
        Ok(())
    }

    /// What the next frame falls back to when the road-plane fit fails.
    fn fallback(&self) -> RangingMethod {
        match self.kind {
            DepthKind::Metric => RangingMethod::DepthMetric,
            DepthKind::RelativeInverse => RangingMethod::GroundPlane,
        }
    }

    /// Ranges one frame's objects, given as `(class, box)`.
    pub fn range_frame(&self, depth: &DepthMap, objects: &[(&str, BBox)]) -> FrameRanging {
        // Only the boxes' pixels are normalised, not the whole map.
        let scale = depth.nearness_scale();
        let (mut method, mut fit, mut fallback_from) = (self.method, None, None);
        if method == RangingMethod::Fused {
            if let Some(camera) = &self.camera {
                let boxes: Vec<BBox> = objects.iter().map(|o| o.1).collect();
                let f = fit_road_scale(depth, camera, &boxes, &self.road_fit);
                if !f.reliable {
                    tracing::debug!(reason = f.reason.as_deref().unwrap_or(""), "road-plane fit unreliable, falling back");
                    method = self.fallback();
                    fallback_from = Some(RangingMethod::Fused.as_str().to_owned());
                }
                fit = Some(f);
            }
        }
        let ranges = objects
            .iter()
            .map(|&(class, bbox)| {
                let mut values = box_values(&depth.data, depth.width, depth.height, &bbox);
                values.iter_mut().for_each(|v| *v = scale.apply(*v));
                let relative = blend(values);
                let usable = |r: Option<(f32, f32)>| r.filter(|(d, _)| d.is_finite() && *d > 0.0);
                let in_front: Vec<BBox> = in_front_of(class, &bbox, objects).copied().collect();
                let own = usable(self.distance(method, depth, relative, class, &bbox, fit.as_ref(), &in_front));
                let sigma = |m: RangingMethod, d: f32| error_rel(m, f64::from(d)).map(|s| s * f64::from(d));
                // `fused` also weighs the box's size where the class has a height prior: the
                // depth map errs less near, the size far.
                let size = if method == RangingMethod::Fused && self.fuse_size { usable(self.distance(RangingMethod::Size, depth, None, class, &bbox, None, &[])) } else { None };
                let (distance_m, centre_offset_m, sigma_m) = match (own, size) {
                    (Some((d, o)), Some((ds, _))) => match (sigma(method, d), sigma(RangingMethod::Size, ds)) {
                        // Readings that disagree beyond their errors are not of one object
                        // (a van read as a car, a box cut by an occluder): the depth map's stands.
                        (Some(s), Some(ss)) if (f64::from(d) - f64::from(ds)).abs() <= AGREE_SIGMAS * s.hypot(ss) => {
                            let (w, ws) = (1.0 / (s * s), 1.0 / (ss * ss));
                            let z = (f64::from(d) * w + f64::from(ds) * ws) / (w + ws);
                            (Some(z as f32), o, Some((1.0 / (w + ws)).sqrt() as f32))
                        }
                        (s, _) => (Some(d), o, s.map(|s| s as f32)),
                    },
                    (Some((d, o)), None) => (Some(d), o, sigma(method, d).map(|s| s as f32)),
                    (None, _) => (None, 0.0, None),
                };
                Range { relative_depth: relative.unwrap_or(f32::NAN), distance_m, centre_offset_m, sigma_m }
            })
            .collect();
        let (model, statistic) = match method {
            RangingMethod::Thesis => (Some(self.model.as_str().to_owned()), None),
            RangingMethod::Calibrated => (self.calibration.as_ref().map(|c| c.model.as_str().to_owned()), None),
            RangingMethod::DepthMetric | RangingMethod::Fused => (None, Some(self.statistic.as_str().to_owned())),
            _ => (None, None),
        };
        FrameRanging {
            ranges,
            info: RangingInfo { method: method.as_str().to_owned(), model, statistic, fallback_from, road_fit: fit, camera: None },
        }
    }

    /// The ranging info without a frame, for reports.
    pub fn info(&self) -> RangingInfo {
        let model = match self.method {
            RangingMethod::Thesis => Some(self.model.as_str().to_owned()),
            RangingMethod::Calibrated => self.calibration.as_ref().map(|c| c.model.as_str().to_owned()),
            _ => None,
        };
        RangingInfo { method: self.method.as_str().to_owned(), model, statistic: None, fallback_from: None, road_fit: None, camera: None }
    }

    fn distance(
        &self,
        method: RangingMethod,
        depth: &DepthMap,
        relative: Option<f32>,
        class: &str,
        bbox: &BBox,
        fit: Option<&RoadFit>,
        in_front: &[BBox],
    ) -> Option<(f32, f32)> {
        let surface = match method {
            RangingMethod::Thesis | RangingMethod::Auto => {
                return relative.map(|x| (self.model.eval(&self.coefficients, x as f64) as f32, 0.0))
            }
            RangingMethod::Calibrated => {
                let c = self.calibration.as_ref()?;
                return relative.map(|x| (c.model.eval(&c.coefficients, x as f64) as f32, 0.0));
            }
            RangingMethod::DepthMetric => object_statistic(depth, bbox, in_front, self.statistic, Some)?,
            RangingMethod::Fused => {
                let fit = fit?;
                object_statistic(depth, bbox, in_front, self.statistic, |v| fit.metres(depth.kind, v))?
            }
            RangingMethod::Size => {
                let prior = self.class_heights.get(class)?;
                size::distance_m(self.camera.as_ref()?.fy, prior.height_m, bbox, depth.height)?
            }
            RangingMethod::GroundPlane => {
                // A box cut by the frame's bottom edge does not show where the object meets the road.
                if bbox.y2 >= depth.height as f32 - 2.0 {
                    return None;
                }
                let (cx, _) = bbox.centre();
                self.camera.as_ref()?.ground_depth(cx as f64, bbox.y2 as f64)? as f32
            }
        };
        // A box cut by the frame's side shows an unknown part of the object (often the far end of
        // a car alongside), so where its centre lies cannot be told: the visible surface stands.
        let cut = bbox.x1 <= 1.0 || bbox.x2 >= depth.width as f32 - 1.0;
        if !self.to_centre || cut {
            return Some((surface, 0.0));
        }
        let fx = self.camera.as_ref().map(|c| c.fx);
        let offset = centre_offset_m(class, bbox.width() as f64, surface as f64, fx) as f32;
        Some((surface + offset, offset))
    }

    /// Ranges one box with the configured method (no road-plane fit: `fused` is per frame, use
    /// [`Ranger::range_frame`]). `nearness` is `depth.nearness()`.
    pub fn range(&self, depth: &DepthMap, nearness: &[f32], bbox: &BBox) -> Range {
        let relative = relative_depth(nearness, depth.width, depth.height, bbox);
        let method = if self.method == RangingMethod::Fused { self.fallback() } else { self.method };
        let (distance_m, centre_offset_m) = self.distance(method, depth, relative, "", bbox, None, &[]).map_or((None, 0.0), |(d, o)| (Some(d), o));
        let distance_m = distance_m.filter(|d| d.is_finite() && *d > 0.0);
        let sigma_m = distance_m.and_then(|d| error_rel(method, f64::from(d)).map(|s| (s * f64::from(d)) as f32));
        Range { relative_depth: relative.unwrap_or(f32::NAN), distance_m, centre_offset_m, sigma_m }
    }
}

/// Typical ground footprint `(length, width)` in metres of a COCO class that stands on the
/// road (KITTI's average car is 3.9 × 1.6 m); `None` for other classes.
pub fn footprint(class: &str) -> Option<(f64, f64)> {
    Some(match class {
        "car" => (3.9, 1.6),
        "truck" => (8.0, 2.5),
        "bus" => (11.0, 2.5),
        "person" => (0.8, 0.6),
        "bicycle" | "motorcycle" => (1.8, 0.6),
        _ => return None,
    })
}

/// From an object's nearest visible surface to its centre: half its extent along the line of
/// sight. The footprint's orientation comes from the box's apparent width at that distance
/// (`W` seen end-on, `L` side-on); without the focal length, the mean of both orientations.
pub fn centre_offset_m(class: &str, box_width_px: f64, surface_m: f64, fx: Option<f64>) -> f64 {
    let Some((l, w)) = footprint(class) else { return 0.0 };
    let Some(fx) = fx.filter(|f| *f > 0.0) else { return (l + w) / 4.0 };
    let apparent = box_width_px * surface_m / fx;
    // Apparent width L·sin α + W·cos α grows with α up to atan(L/W); find α by bisection.
    let (mut lo, mut hi) = (0.0f64, l.atan2(w));
    let width_at = |a: f64| l * a.sin() + w * a.cos();
    let alpha = if apparent <= w {
        0.0
    } else if apparent >= width_at(hi) {
        hi
    } else {
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if width_at(mid) < apparent {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        lo
    };
    0.5 * (l * alpha.cos() + w * alpha.sin())
}

/// SPEC §2.4: `0.5·mean + 0.2·median + 0.15·min + 0.15·max` of the normalised values in the box.
pub fn relative_depth(nearness: &[f32], width: u32, height: u32, bbox: &BBox) -> Option<f32> {
    blend(box_values(nearness, width, height, bbox))
}

/// Metres of an object from a metric depth map: the median over the box's central columns
/// and lower-middle rows, where the object itself is and background and road are least.
pub fn object_depth_m(depth: &DepthMap, bbox: &BBox) -> Option<f32> {
    object_statistic(depth, bbox, &[], ObjectStatistic::ObjectPixels, Some)
}

/// A box's bottom this far below another's, as a fraction of the other's height, stands it
/// in front: cars and people are about as tall as a car's camera is high, so a box's height is
/// about its bottom's drop below the horizon, and 10 % of it puts the two about 10 % apart in
/// distance, beyond the boxes' edge jitter.
const IN_FRONT_DROP: f32 = 0.1;

/// Whether `other`'s object stands in front of `bbox`'s and hides part of it: their boxes
/// overlap and `other` meets the road lower in the picture.
pub fn stands_in_front(other: &BBox, bbox: &BBox) -> bool {
    other.intersection(bbox) > 0.0 && other.y2 > bbox.y2 + IN_FRONT_DROP * bbox.height()
}

/// Whether a `class` object over an `other` one is its rider: a detector boxes a cyclist as a
/// person above a bicycle, whose wheels meet the road below the person's feet.
fn rides(class: &str, other: &str) -> bool {
    class == "person" && matches!(other, "bicycle" | "motorcycle")
}

/// The boxes of a frame's `objects` that stand in front of `bbox`, a `class` object's (a
/// rider's bicycle aside).
fn in_front_of<'a>(class: &'a str, bbox: &'a BBox, objects: &'a [(&'a str, BBox)]) -> impl Iterator<Item = &'a BBox> + 'a {
    objects.iter().filter(move |(c, o)| !rides(class, c) && stands_in_front(o, bbox)).map(|o| &o.1)
}

/// The share of `bbox` (a `class` object among a frame's `objects`) that no object standing
/// in front of it covers, sampled on a 16 × 16 grid over the box.
pub fn share_in_view(class: &str, bbox: &BBox, objects: &[(&str, BBox)]) -> f32 {
    let in_front: Vec<&BBox> = in_front_of(class, bbox, objects).collect();
    if in_front.is_empty() {
        return 1.0;
    }
    const N: usize = 16;
    let (w, h) = (bbox.width(), bbox.height());
    let seen = (0..N * N)
        .filter(|i| {
            let (x, y) = (bbox.x1 + w * ((i % N) as f32 + 0.5) / N as f32, bbox.y1 + h * ((i / N) as f32 + 0.5) / N as f32);
            !in_front.iter().any(|o| x >= o.x1 && x < o.x2 && y >= o.y1 && y < o.y2)
        })
        .count();
    seen as f32 / (N * N) as f32
}

/// Least share of a box's (or its core's) pixels that must be in view for the depth map to
/// read the object there rather than its occluder's edge.
const MIN_VISIBLE: f32 = 0.25;

/// An object's depth in metres by `statistic`, with `to_metres` mapping each depth map value.
/// For the object's own pixels, those inside `in_front` (the boxes of objects in front of it,
/// [`stands_in_front`]) are the occluders', not the object's, and are left out where enough
/// of the box stays in view ([`MIN_VISIBLE`]).
pub fn object_statistic(
    depth: &DepthMap,
    bbox: &BBox,
    in_front: &[BBox],
    statistic: ObjectStatistic,
    to_metres: impl Fn(f32) -> Option<f32>,
) -> Option<f32> {
    let metres = |b: &BBox, hidden: &[BBox]| -> Option<Vec<f32>> {
        let (values, visible) = visible_values(&depth.data, depth.width, depth.height, b, hidden);
        (visible >= MIN_VISIBLE)
            .then(|| values.into_iter().filter_map(&to_metres).filter(|v| v.is_finite()).collect::<Vec<f32>>())
            .filter(|v| !v.is_empty())
    };
    match statistic {
        ObjectStatistic::ObjectPixels => {
            let (w, h) = (bbox.width(), bbox.height());
            let core = BBox::new(bbox.x1 + 0.25 * w, bbox.y1 + 0.4 * h, bbox.x2 - 0.25 * w, bbox.y2 - 0.1 * h);
            // Hidden but for a sliver, the box reads as a whole: the object is no nearer than
            // that, and a tracker takes such a reading as provisional (`track::Cut::hidden`).
            let mut values = metres(&core, in_front)
                .or_else(|| metres(bbox, in_front))
                .or_else(|| metres(&core, &[]))
                .or_else(|| metres(bbox, &[]))?;
            Some(median_in_place(&mut values))
        }
        // SPEC §2.4's blend is of the whole box, background and occluders included.
        ObjectStatistic::BoxBlend => blend(metres(bbox, &[])?),
    }
}

/// The finite values of `plane` in `bbox` outside every box of `hidden`, and the share of
/// the box's pixels those boxes leave in view.
fn visible_values(plane: &[f32], width: u32, height: u32, bbox: &BBox, hidden: &[BBox]) -> (Vec<f32>, f32) {
    if hidden.is_empty() {
        return (box_values(plane, width, height, bbox), 1.0);
    }
    let (x0, y0, x1, y1) = bbox.pixel_range(width, height);
    let hidden: Vec<(u32, u32, u32, u32)> = hidden.iter().map(|b| b.pixel_range(width, height)).collect();
    let (mut values, mut seen) = (Vec::new(), 0usize);
    for y in y0..y1 {
        let row = &plane[(y * width) as usize..((y + 1) * width) as usize];
        for x in x0..x1 {
            if hidden.iter().any(|&(hx0, hy0, hx1, hy1)| (hx0..hx1).contains(&x) && (hy0..hy1).contains(&y)) {
                continue;
            }
            seen += 1;
            if row[x as usize].is_finite() {
                values.push(row[x as usize]);
            }
        }
    }
    let all = ((x1 - x0) * (y1 - y0)) as usize;
    (values, if all > 0 { seen as f32 / all as f32 } else { 0.0 })
}

/// SPEC §2.4's blend of a set of values.
fn blend(mut values: Vec<f32>) -> Option<f32> {
    if values.is_empty() {
        return None;
    }
    let n = values.len();
    let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
    let (min, max) = values.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    let median = median_in_place(&mut values);
    Some((0.5 * mean + 0.2 * median as f64 + 0.15 * min as f64 + 0.15 * max as f64) as f32)
}

fn box_values(plane: &[f32], width: u32, height: u32, bbox: &BBox) -> Vec<f32> {
    let (x0, y0, x1, y1) = bbox.pixel_range(width, height);
    let mut values = Vec::with_capacity(((x1 - x0) * (y1 - y0)) as usize);
    for y in y0..y1 {
        let row = &plane[(y * width) as usize..((y + 1) * width) as usize];
        values.extend(row[x0 as usize..x1 as usize].iter().copied().filter(|v| v.is_finite()));
    }
    values
}

/// Median (the upper one for even counts) by selection; reorders `values`.
fn median_in_place(values: &mut [f32]) -> f32 {
    let mid = values.len() / 2;
    *values.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thesis_curves_at_their_best_point() {
        // The polynomial, the thesis's best, reads about 3 m at x = 0.5 (11.68/4 − 9.4 + 9.43).
        let d = DistanceModel::Polynomial.eval(DistanceModel::Polynomial.thesis_coefficients(), 0.5);
        assert!((d - 2.95).abs() < 1e-9);
        let p = DistanceModel::Power.eval(DistanceModel::Power.thesis_coefficients(), 0.5);
        assert!((p - 1.46 * 0.5f64.powf(-1.01)).abs() < 1e-12);
    }

    #[test]
    fn relative_depth_blend_is_exact() {
        // Box over values 0, 1, 2, 3 (2×2): mean 1.5, upper median 2, min 0, max 3.
        let plane = vec![0.0, 1.0, 2.0, 3.0];
        let r = relative_depth(&plane, 2, 2, &BBox::new(0.0, 0.0, 2.0, 2.0)).unwrap();
        assert!((r - (0.75 + 0.4 + 0.0 + 0.45)).abs() < 1e-6);
    }

    #[test]
    fn a_box_reads_its_own_pixels_not_those_of_an_object_in_front() {
        // A van at 25 m (x 40–80, bottom row 50) with a car at 10 m in front of its right part
        // (x 55–100, bottom row 80): the van's core columns lie mostly behind the car.
        let (w, h) = (120u32, 90u32);
        let (van, car) = (BBox::new(40.0, 20.0, 80.0, 50.0), BBox::new(55.0, 30.0, 100.0, 80.0));
        let mut data = vec![60.0; (w * h) as usize];
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f32 + 0.5, y as f32 + 0.5);
                let inside = |b: &BBox| xf >= b.x1 && xf < b.x2 && yf >= b.y1 && yf < b.y2;
                if inside(&car) {
                    data[(y * w + x) as usize] = 10.0;
                } else if inside(&van) {
                    data[(y * w + x) as usize] = 25.0;
                }
            }
        }
        let depth = DepthMap { width: w, height: h, data, kind: DepthKind::Metric };
        assert!(stands_in_front(&car, &van) && !stands_in_front(&van, &car));
        // Without the car's box, its pixels rule the van's core.
        assert_eq!(object_statistic(&depth, &van, &[], ObjectStatistic::ObjectPixels, Some), Some(10.0));
        assert_eq!(object_statistic(&depth, &van, &[car], ObjectStatistic::ObjectPixels, Some), Some(25.0));
        // A van hidden but for a sliver reads as a whole box: no nearer than its occluder.
        let hiding = BBox::new(42.0, 10.0, 100.0, 80.0);
        assert_eq!(object_statistic(&depth, &van, &[hiding], ObjectStatistic::ObjectPixels, Some), Some(10.0));
        // A box beside the van at its own distance (bottoms level) hides nothing.
        assert!(!stands_in_front(&BBox::new(70.0, 22.0, 110.0, 51.0), &van));
        let ranger = Ranger::new(&RangingConfig { method: RangingMethod::DepthMetric, to_centre: false, ..RangingConfig::default() }, None, DepthKind::Metric).unwrap();
        let ranged = ranger.range_frame(&depth, &[("truck", van), ("car", car)]);
        assert_eq!(ranged.ranges[0].distance_m, Some(25.0));
        assert_eq!(ranged.ranges[1].distance_m, Some(10.0));
    }

    #[test]
    fn a_van_behind_a_car_is_mostly_hidden_but_a_rider_is_not_hidden_by_the_bicycle() {
        // KITTI 0000 frame 87: a van at 22.7 m behind one at 10.6 m cut by the frame's edge.
        let (far, near) = (BBox::new(1052.0, 166.0, 1156.0, 236.0), BBox::new(1071.0, 127.0, 1241.0, 323.0));
        let objects = [("truck", far), ("truck", near)];
        let share = share_in_view("truck", &far, &objects);
        assert!((share - 19.0 / 104.0).abs() < 0.05, "{share}");
        assert_eq!(share_in_view("truck", &near, &objects), 1.0);
        let (rider, bicycle) = (BBox::new(970.0, 164.0, 1059.0, 300.0), BBox::new(960.0, 230.0, 1065.0, 327.0));
        assert!(stands_in_front(&bicycle, &rider));
        assert_eq!(share_in_view("person", &rider, &[("person", rider), ("bicycle", bicycle)]), 1.0);
        assert!(share_in_view("car", &rider, &[("car", rider), ("bicycle", bicycle)]) < 0.7);
    }

    #[test]
    fn depth_metric_needs_a_metric_net() {
        let cfg = RangingConfig { method: RangingMethod::DepthMetric, ..RangingConfig::default() };
        assert!(Ranger::new(&cfg, None, DepthKind::RelativeInverse).is_err());
        let cfg = RangingConfig { coefficients: vec![1.0], ..RangingConfig::default() };
        assert!(Ranger::new(&cfg, None, DepthKind::Metric).is_err());
    }
}
