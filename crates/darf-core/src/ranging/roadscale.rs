//! The depth map's per-frame metric scale from the road plane (SPEC §3, the `fused` method).
//!
//! A depth net's output is right only up to a scale (metric nets, across cameras and scenes) or
//! a scale and a shift (relative inverse depth). Road pixels below the horizon have a depth the
//! camera's geometry gives (`Camera::ground_depth`), so fitting `1/Z = α·q + β` there — `q` the
//! net's inverse depth, `β = 0` for metric nets — puts the whole map in metres. Pixels that are
//! not road (cars, kerbs, walls, trees) do not follow the plane; a deterministic RANSAC over the
//! samples finds the largest consistent set, then least squares refits on it.

use serde::{Deserialize, Serialize};

use super::camera::Camera;
use crate::depth::{DepthKind, DepthMap};
use crate::geometry::BBox;

/// Settings of the road-plane fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RoadFitConfig {
    /// Sample every `step_px`-th pixel in each direction.
    pub step_px: u32,
    /// Road samples closer than this (ground depth, metres) are used…
    pub max_ground_m: f64,
    /// …and farther than this.
    pub min_ground_m: f64,
    /// A sample fits when the fitted depth is within this relative error of the ground depth.
    pub inlier_tolerance: f64,
    /// Fewer inliers than this: the fit is unreliable.
    pub min_inliers: usize,
    /// A smaller share of inliers among the samples: unreliable.
    pub min_inlier_fraction: f64,
    /// Metric nets only: a scale outside `[1/max_scale_change, max_scale_change]` is unreliable.
    pub max_scale_change: f64,
    /// RANSAC hypotheses.
    pub hypotheses: usize,
}

impl Default for RoadFitConfig {
    fn default() -> Self {
        RoadFitConfig {
            step_px: 4,
            max_ground_m: 40.0,
            min_ground_m: 2.0,
            inlier_tolerance: 0.08,
            min_inliers: 200,
            min_inlier_fraction: 0.2,
            max_scale_change: 2.0,
            hypotheses: 300,
        }
    }
}

/// The fitted map from the net's inverse depth `q` to metric inverse depth: `1/Z = α·q + β`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoadFit {
    pub alpha: f64,
    pub beta: f64,
    /// Road samples considered and how many the fit explains.
    pub samples: usize,
    pub inliers: usize,
    /// RMS relative depth error on the inliers.
    pub rms_residual: f64,
    /// Whether the fit is trusted; when not, `reason` says why.
    pub reliable: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

impl RoadFit {
    /// Metres at a depth map value, through the fit; `None` where the fitted inverse depth is not positive.
    pub fn metres(&self, kind: DepthKind, value: f32) -> Option<f32> {
        let q = inverse_of(kind, value)?;
        let p = self.alpha * q + self.beta;
        (p > 1e-6).then(|| (1.0 / p) as f32)
    }
}

/// The net's inverse depth at a map value (larger = nearer).
fn inverse_of(kind: DepthKind, value: f32) -> Option<f64> {
    if !value.is_finite() {
        return None;
    }
    match kind {
        DepthKind::Metric => (value > 0.0).then(|| 1.0 / value as f64),
        DepthKind::RelativeInverse => Some(value as f64),
    }
}

/// Fits the scale (and, for relative inverse depth, the shift) of `depth` on road pixels outside `exclude`.
pub fn fit_road_scale(depth: &DepthMap, camera: &Camera, exclude: &[BBox], config: &RoadFitConfig) -> RoadFit {
    let step = config.step_px.max(1);
    let ground = camera.ground();
    let mut samples: Vec<(f64, f64)> = Vec::new(); // (q, ground depth)
    for y in (0..depth.height).step_by(step as usize) {
        for x in (0..depth.width).step_by(step as usize) {
            let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
            if exclude.iter().any(|b| px >= b.x1 - 2.0 && px <= b.x2 + 2.0 && py >= b.y1 - 2.0 && py <= b.y2 + 2.0) {
                continue;
            }
            let Some(g) = ground.depth(px as f64, py as f64) else { continue };
            if g < config.min_ground_m || g > config.max_ground_m {
                continue;
            }
            if let Some(q) = inverse_of(depth.kind, depth.at(x, y)) {
                samples.push((q, g));
            }
        }
    }
    let with_shift = depth.kind == DepthKind::RelativeInverse;
    let unreliable = |samples: usize, reason: String| RoadFit {
        alpha: f64::NAN,
        beta: 0.0,
        samples,
        inliers: 0,
        rms_residual: f64::NAN,
        reliable: false,
        reason: Some(reason),
    };
    let n = samples.len();
    if n < config.min_inliers {
        return unreliable(n, format!("{n} road samples, fewer than {}", config.min_inliers));
    }
    let tol = config.inlier_tolerance;
    let residual = |(a, b): (f64, f64), (q, g): (f64, f64)| (a * q + b) * g - 1.0;
    let exact_count = |model: (f64, f64)| samples.iter().filter(|&&s| residual(model, s).abs() <= tol).count();
    let scale_only = (!with_shift && tol < 1.0).then(|| ScaleInliers::new(&samples));
    let count = |model: (f64, f64)| match &scale_only {
        Some(inliers) => inliers.count(model.0, tol, |s| residual(model, s).abs() <= tol),
        None => exact_count(model),
    };

    // Deterministic hypotheses: a fixed-seed generator picks the samples.
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state % n as u64) as usize
    };
    let mut best: Option<((f64, f64), usize)> = None;
    for _ in 0..config.hypotheses {
        let model = if with_shift {
            let ((q1, g1), (q2, g2)) = (samples[next()], samples[next()]);
            if (q1 - q2).abs() < 1e-9 {
                continue;
            }
            let a = (1.0 / g1 - 1.0 / g2) / (q1 - q2);
            (a, 1.0 / g1 - a * q1)
        } else {
            let (q, g) = samples[next()];
            (1.0 / (q * g), 0.0)
        };
        if !(model.0 > 0.0 && model.0.is_finite() && model.1.is_finite()) {
            continue;
        }
        let c = count(model);
        if best.is_none_or(|(_, bc)| c > bc) {
            best = Some((model, c));
        }
    }
    let Some((mut model, _)) = best else {
        return unreliable(n, "no consistent road plane".into());
    };
    // Refit on the inliers twice: least squares of the relative error `(α·q + β)·g − 1`.
    for _ in 0..2 {
        let inliers: Vec<(f64, f64)> = samples.iter().copied().filter(|&s| residual(model, s).abs() <= tol).collect();
        if let Some(refit) = least_squares(&inliers, with_shift) {
            model = refit;
        }
    }
    let inliers: Vec<f64> = samples.iter().map(|&s| residual(model, s)).filter(|r| r.abs() <= tol).collect();
    let k = inliers.len();
    let rms = (inliers.iter().map(|r| r * r).sum::<f64>() / k.max(1) as f64).sqrt();
    let mut fit = RoadFit { alpha: model.0, beta: model.1, samples: n, inliers: k, rms_residual: rms, reliable: true, reason: None };
    let fraction = k as f64 / n as f64;
    let reason = if k < config.min_inliers {
        Some(format!("{k} road pixels fit the plane, fewer than {}", config.min_inliers))
    } else if fraction < config.min_inlier_fraction {
        Some(format!("only {:.0} % of the road samples fit the plane", fraction * 100.0))
    } else if model.0.is_nan() || model.0 <= 0.0 {
        Some("the fitted scale is not positive".into())
    } else if !with_shift && !(1.0 / config.max_scale_change..=config.max_scale_change).contains(&(1.0 / model.0)) {
        Some(format!("scale {:.2} is implausible for a metric net", 1.0 / model.0))
    } else {
        None
    };
    if reason.is_some() {
        fit.reliable = false;
        fit.reason = reason;
    }
    fit
}

/// Least squares of `(α·q + β)·g = 1` (β fixed at 0 without shift).
/// The samples ordered by `q·g`, to count a scale hypothesis's inliers without a pass over
/// all of them: with no shift, `|α·q·g − 1| ≤ tol` holds where `q·g` lies in
/// `[(1 − tol) / α, (1 + tol) / α]`. Only the samples within rounding of that interval's ends
/// are checked one by one, so the count is the one a pass over all would give.
struct ScaleInliers {
    /// `(q·g, sample)`, by `q·g`.
    sorted: Vec<(f64, (f64, f64))>,
}

impl ScaleInliers {
    /// Far more than the rounding of `(α·q)·g` against `α·(q·g)` (a few ulps).
    const MARGIN: f64 = 1e-9;

    fn new(samples: &[(f64, f64)]) -> Self {
        let mut sorted: Vec<(f64, (f64, f64))> = samples.iter().map(|&(q, g)| (q * g, (q, g))).collect();
        sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
        ScaleInliers { sorted }
    }

    /// How many samples `is_inlier` (the exact test for scale `alpha`, tolerance `tol < 1`) accepts.
    fn count(&self, alpha: f64, tol: f64, is_inlier: impl Fn((f64, f64)) -> bool) -> usize {
        let first_at_least = |r: f64| self.sorted.partition_point(|s| s.0 < r);
        let first_above = |r: f64| self.sorted.partition_point(|s| s.0 <= r);
        let (lo, hi) = ((1.0 - tol) / alpha, (1.0 + tol) / alpha);
        let (a, b) = (first_at_least(lo * (1.0 - Self::MARGIN)), first_above(lo * (1.0 + Self::MARGIN)));
        let (c, d) = (first_at_least(hi * (1.0 - Self::MARGIN)), first_above(hi * (1.0 + Self::MARGIN)));
        if !(a <= b && b <= c && c <= d) {
            return self.sorted.iter().filter(|s| is_inlier(s.1)).count();
        }
        let edge = |range: std::ops::Range<usize>| self.sorted[range].iter().filter(|s| is_inlier(s.1)).count();
        edge(a..b) + (c - b) + edge(c..d)
    }
}

fn least_squares(samples: &[(f64, f64)], with_shift: bool) -> Option<(f64, f64)> {
    if samples.len() < 2 {
        return None;
    }
    if !with_shift {
        let (num, den) = samples.iter().fold((0.0, 0.0), |(n, d), &(q, g)| (n + q * g, d + (q * g) * (q * g)));
        return (den > 0.0).then(|| (num / den, 0.0));
    }
    let a = nalgebra::DMatrix::from_fn(samples.len(), 2, |i, j| if j == 0 { samples[i].0 * samples[i].1 } else { samples[i].1 });
    let b = nalgebra::DVector::from_element(samples.len(), 1.0);
    let x = a.svd(true, true).solve(&b, 1e-12).ok()?;
    (x[0].is_finite() && x[1].is_finite()).then(|| (x[0], x[1]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scale_inliers_count_as_a_pass_over_every_sample_would() {
        // Samples spread over three decades, some exactly on an interval's end.
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let mut uniform = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut samples: Vec<(f64, f64)> = (0..5000).map(|_| (0.01 + uniform(), 1.0 + 60.0 * uniform())).collect();
        samples.push((0.0, 5.0));
        let tol = 0.08;
        let inliers = ScaleInliers::new(&samples);
        for k in (0..samples.len()).step_by(37).chain([samples.len() - 1]) {
            let (q, g) = samples[k];
            for alpha in [1.0 / (q * g).max(1e-6), (1.0 + tol) / (q * g).max(1e-6), 0.37, 1e-9, 1e9] {
                let exact = |(q, g): (f64, f64)| ((alpha * q + 0.0) * g - 1.0).abs() <= tol;
                assert_eq!(inliers.count(alpha, tol, exact), samples.iter().filter(|&&s| exact(s)).count(), "alpha {alpha}");
            }
        }
    }

    fn camera() -> Camera {
        Camera { fx: 720.0, fy: 720.0, cx: 620.0, cy: 180.0, height_m: 1.65, pitch: 0.0, roll: 0.0 }
    }

    /// A synthetic frame: road below the horizon, the left third an obstacle 1 m away (never road-like).
    fn frame(kind: DepthKind, to_value: impl Fn(f64) -> f32) -> DepthMap {
        let (w, h) = (1240u32, 376u32);
        let c = camera();
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
                let z = if x < 400.0 { 1.0 } else { c.ground_depth(x, y).unwrap_or(80.0).min(80.0) };
                to_value(z)
            })
            .collect();
        DepthMap { width: w, height: h, data, kind }
    }

    #[test]
    fn recovers_the_scale_of_a_metric_map() {
        let depth = frame(DepthKind::Metric, |z| (z / 1.3) as f32);
        let fit = fit_road_scale(&depth, &camera(), &[], &RoadFitConfig::default());
        assert!(fit.reliable, "{fit:?}");
        assert!((1.0 / fit.alpha - 1.3).abs() < 1e-3, "{fit:?}");
        assert!((fit.metres(DepthKind::Metric, 10.0).unwrap() - 13.0).abs() < 0.02);
    }

    #[test]
    fn recovers_scale_and_shift_of_relative_inverse_depth() {
        // The net's inverse depth q = 3·(1/Z) + 0.2, so 1/Z = q/3 − 0.2/3.
        let depth = frame(DepthKind::RelativeInverse, |z| (3.0 / z + 0.2) as f32);
        let fit = fit_road_scale(&depth, &camera(), &[], &RoadFitConfig::default());
        assert!(fit.reliable, "{fit:?}");
        assert!((fit.alpha - 1.0 / 3.0).abs() < 1e-3 && (fit.beta + 0.2 / 3.0).abs() < 1e-3, "{fit:?}");
        let q = (3.0 / 20.0 + 0.2) as f32;
        assert!((fit.metres(DepthKind::RelativeInverse, q).unwrap() - 20.0).abs() < 0.1);
    }

    #[test]
    fn a_frame_without_road_is_unreliable() {
        let depth = DepthMap { width: 1240, height: 376, data: vec![5.0; 1240 * 376], kind: DepthKind::Metric };
        let everything = [BBox::new(0.0, 0.0, 1240.0, 376.0)];
        let fit = fit_road_scale(&depth, &camera(), &everything, &RoadFitConfig::default());
        assert!(!fit.reliable && fit.reason.as_deref().unwrap().contains("road samples"), "{fit:?}");
        let fit = fit_road_scale(&depth, &camera(), &[], &RoadFitConfig::default());
        assert!(!fit.reliable, "a constant map fits no plane: {fit:?}");
    }
}
