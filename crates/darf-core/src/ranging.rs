//! From a detection and the depth map to a distance in metres (SPEC §2.4, §2.5).

use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::depth::{DepthKind, DepthMap};
use crate::error::{Error, Result};
use crate::geometry::BBox;

/// The thesis's five regressions from relative depth `x` to metres.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DistanceModel {
    /// `d = a·x + b`
    Linear,
    /// `d = a·x² + b·x + c`
    Polynomial,
    /// `d = a·e^(b·x)`
    Exponential,
    /// `d = a + b·ln(x)`
    Logarithmic,
    /// `d = a·x^b`
    Power,
}

impl DistanceModel {
    pub const ALL: [DistanceModel; 5] = [
        DistanceModel::Linear,
        DistanceModel::Polynomial,
        DistanceModel::Exponential,
        DistanceModel::Logarithmic,
        DistanceModel::Power,
    ];

    pub fn as_str(&self) -> &'static str {
        match self {
            DistanceModel::Linear => "linear",
            DistanceModel::Polynomial => "polynomial",
            DistanceModel::Exponential => "exponential",
            DistanceModel::Logarithmic => "logarithmic",
            DistanceModel::Power => "power",
        }
    }

    /// The thesis's coefficients (§7.2.3), fitted on its own camera at 2–5 m.
    pub fn thesis_coefficients(&self) -> &'static [f64] {
        match self {
            DistanceModel::Linear => &[-7.18, 6.77],
            DistanceModel::Polynomial => &[11.68, -18.80, 9.43],
            DistanceModel::Exponential => &[9.68, -2.34],
            DistanceModel::Logarithmic => &[0.66, -3.43],
            DistanceModel::Power => &[1.46, -1.01],
        }
    }

    /// Number of coefficients the model takes.
    pub fn arity(&self) -> usize {
        self.thesis_coefficients().len()
    }

    /// Metres at relative depth `x` with coefficients `c`.
    pub fn eval(&self, c: &[f64], x: f64) -> f64 {
        match self {
            DistanceModel::Linear => c[0] * x + c[1],
            DistanceModel::Polynomial => c[0] * x * x + c[1] * x + c[2],
            DistanceModel::Exponential => c[0] * (c[1] * x).exp(),
            DistanceModel::Logarithmic => c[0] + c[1] * x.ln(),
            DistanceModel::Power => c[0] * x.powf(c[1]),
        }
    }
}

impl FromStr for DistanceModel {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        DistanceModel::ALL.into_iter().find(|m| m.as_str() == s).ok_or_else(|| {
            Error::Config(format!("unknown distance model `{s}` (known: linear, polynomial, exponential, logarithmic, power)"))
        })
    }
}

/// How metres are obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RangingMethod {
    /// `depth-metric` when the depth net gives metres, else `thesis`.
    #[default]
    Auto,
    /// Relative depth (§2.4) through the chosen distance model (§2.5).
    Thesis,
    /// The depth net's metres, read from the object's own pixels.
    DepthMetric,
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
}

impl Default for RangingConfig {
    fn default() -> Self {
        RangingConfig { method: RangingMethod::Auto, model: DistanceModel::Polynomial, coefficients: Vec::new() }
    }
}

/// What ranging was done, as reported with each frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RangingInfo {
    /// `thesis` or `depth-metric`.
    pub method: String,
    /// The distance model, for the `thesis` method.
    pub model: Option<String>,
}

/// Turns detections into relative depths and metres.
#[derive(Debug, Clone)]
pub struct Ranger {
    method: RangingMethod,
    model: DistanceModel,
    coefficients: Vec<f64>,
}

/// The ranging of one object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Range {
    /// SPEC §2.4 on the normalised map (1 = nearest).
    pub relative_depth: f32,
    /// Metres, when they could be computed.
    pub distance_m: Option<f32>,
}

impl Ranger {
    /// Resolves `auto` against the depth kind and checks the coefficients.
    pub fn new(config: &RangingConfig, kind: DepthKind) -> Result<Self> {
        let method = match (config.method, kind) {
            (RangingMethod::Auto, DepthKind::Metric) => RangingMethod::DepthMetric,
            (RangingMethod::Auto, DepthKind::RelativeInverse) => RangingMethod::Thesis,
            (RangingMethod::DepthMetric, DepthKind::RelativeInverse) => {
                return Err(Error::Config(
                    "ranging method `depth-metric` needs a metric depth net; this one gives relative inverse depth".into(),
                ))
            }
            (m, _) => m,
        };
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
        Ok(Ranger { method, model: config.model, coefficients })
    }

    pub fn info(&self) -> RangingInfo {
        match self.method {
            RangingMethod::DepthMetric => RangingInfo { method: "depth-metric".into(), model: None },
            _ => RangingInfo { method: "thesis".into(), model: Some(self.model.as_str().into()) },
        }
    }

    /// Ranges one box. `nearness` is `depth.nearness()`, computed once per frame.
    pub fn range(&self, depth: &DepthMap, nearness: &[f32], bbox: &BBox) -> Range {
        let relative_depth = relative_depth(nearness, depth.width, depth.height, bbox);
        let distance_m = match self.method {
            RangingMethod::DepthMetric => object_depth_m(depth, bbox),
            _ => relative_depth.map(|x| self.model.eval(&self.coefficients, x as f64) as f32),
        }
        .filter(|d| d.is_finite() && *d > 0.0);
        Range { relative_depth: relative_depth.unwrap_or(f32::NAN), distance_m }
    }
}

/// SPEC §2.4: `0.5·mean + 0.2·median + 0.15·min + 0.15·max` of the normalised values in the box.
pub fn relative_depth(nearness: &[f32], width: u32, height: u32, bbox: &BBox) -> Option<f32> {
    let mut values = box_values(nearness, width, height, bbox);
    if values.is_empty() {
        return None;
    }
    let n = values.len();
    let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
    let (min, max) = values.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    let median = median_in_place(&mut values);
    Some((0.5 * mean + 0.2 * median as f64 + 0.15 * min as f64 + 0.15 * max as f64) as f32)
}

/// Metres of an object from a metric depth map: the median over the box's central columns
/// and lower-middle rows, where the object itself is and background and road are least.
pub fn object_depth_m(depth: &DepthMap, bbox: &BBox) -> Option<f32> {
    let (w, h) = (bbox.width(), bbox.height());
    let core = BBox::new(bbox.x1 + 0.25 * w, bbox.y1 + 0.4 * h, bbox.x2 - 0.25 * w, bbox.y2 - 0.1 * h);
    let mut values = box_values(&depth.data, depth.width, depth.height, &core);
    if values.is_empty() {
        values = box_values(&depth.data, depth.width, depth.height, bbox);
    }
    (!values.is_empty()).then(|| median_in_place(&mut values))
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
    fn depth_metric_needs_a_metric_net() {
        let cfg = RangingConfig { method: RangingMethod::DepthMetric, ..RangingConfig::default() };
        assert!(Ranger::new(&cfg, DepthKind::RelativeInverse).is_err());
        let cfg = RangingConfig { coefficients: vec![1.0], ..RangingConfig::default() };
        assert!(Ranger::new(&cfg, DepthKind::Metric).is_err());
    }
}
