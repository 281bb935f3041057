//! The Depth-Aware ROI Filter (SPEC §2.2): from a depth map to the near region worth detecting in.
//!
//! Four steps on the per-frame normalised nearness map (1 = nearest), at a working
//! resolution of `work_scale` × the frame:
//! 1. [`smooth`]: edge-preserving bilateral smoothing,
//! 2. [`edges`]: depth edges from the Sobel gradient magnitude,
//! 3. [`regions`]: near pixels, cut along the edges into components, dropping components
//!    smaller than `min_component_px` frame pixels,
//! 4. padding of components the near threshold cuts off (objects only partly near).
//!
//! ```
//! use darf_core::darf::{DarfConfig, DarfFilter};
//! use darf_core::depth::{DepthKind, DepthMap};
//!
//! // A far background (nearness 0) with one near 40×40 square.
//! let (w, h) = (200u32, 100u32);
//! let data = (0..w * h)
//!     .map(|i| if (i % w) >= 50 && (i % w) < 90 && (i / w) >= 30 && (i / w) < 70 { 1.0 } else { 0.0 })
//!     .collect();
//! let depth = DepthMap { width: w, height: h, data, kind: DepthKind::RelativeInverse };
//! let roi = DarfFilter::new(DarfConfig::default()).apply(&depth);
//! assert_eq!(roi.boxes.len(), 1);
//! assert!(roi.fraction > 0.05 && roi.fraction < 0.2);
//! ```

pub mod edges;
pub mod regions;
pub mod smooth;

use serde::{Deserialize, Serialize};

use crate::depth::{DepthKind, DepthMap};
use crate::geometry::BBox;
use crate::preprocess::resample_plane;

/// Every parameter of the filter; the thesis gives only the 150-pixel minimum.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DarfConfig {
    /// Run the filter; off, the detector sees the whole frame (the baseline).
    pub enabled: bool,
    /// Resolution the filter works at, as a fraction of the frame's (1 = full resolution).
    pub work_scale: f32,
    /// Bilateral window radius, in working pixels.
    pub smooth_radius: u32,
    /// Spatial Gaussian sigma, in working pixels.
    pub smooth_sigma_space: f32,
    /// Range Gaussian sigma, in nearness units: differences well above it are edges and are
    /// not smoothed across, differences well below it are noise and are averaged away.
    pub smooth_sigma_range: f32,
    /// Depth-edge threshold on the relative gradient `|∇n| / (n + edge_floor)`, per frame pixel.
    pub edge_threshold: f32,
    /// Nearness added to the denominator of the relative gradient.
    pub edge_floor: f32,
    /// Near pixels for relative depth: nearness `n ≥ near_threshold` (1 = the frame's nearest).
    pub near_threshold: f32,
    /// Near pixels for metric depth: closer than this many metres.
    pub near_range_m: f32,
    /// Components smaller than this many frame pixels are depth noise (thesis: 150).
    pub min_component_px: u32,
    /// Padding of a component cut by the near threshold, as a fraction of its box's size.
    pub pad_ratio: f32,
    /// Minimum padding, in frame pixels.
    pub pad_min_px: f32,
    /// A component counts as cut when at least this many of its border pixels (working
    /// resolution) continue smoothly into non-near depth.
    pub cut_min_px: u32,
}

impl Default for DarfConfig {
    fn default() -> Self {
        DarfConfig {
            enabled: true,
            work_scale: 0.5,
            smooth_radius: 2,
            smooth_sigma_space: 1.5,
            smooth_sigma_range: 0.05,
            edge_threshold: 0.04,
            edge_floor: 0.05,
            near_threshold: 0.35,
            near_range_m: 30.0,
            min_component_px: 150,
            pad_ratio: 0.15,
            pad_min_px: 8.0,
            cut_min_px: 3,
        }
    }
}

/// The near region of one frame, in frame coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct Roi {
    /// Boxes to run the detector on, merged where they overlapped.
    pub boxes: Vec<BBox>,
    /// Frame-sized mask, row-major, `true` inside the ROI (the union of `boxes`).
    pub mask: Vec<bool>,
    pub width: u32,
    pub height: u32,
    /// Fraction of the frame the mask covers.
    pub fraction: f32,
}

impl Roi {
    /// An ROI covering the whole frame: what running without DARF means.
    pub fn full(width: u32, height: u32) -> Self {
        Roi {
            boxes: vec![BBox::new(0.0, 0.0, width as f32, height as f32)],
            mask: vec![true; (width * height) as usize],
            width,
            height,
            fraction: 1.0,
        }
    }

    /// An ROI made of `boxes`, with its mask and fraction.
    pub fn from_boxes(boxes: Vec<BBox>, width: u32, height: u32) -> Self {
        let mut mask = vec![false; (width * height) as usize];
        for b in &boxes {
            let (x0, y0, x1, y1) = b.pixel_range(width, height);
            for y in y0..y1 {
                let row = (y * width) as usize;
                mask[row + x0 as usize..row + x1 as usize].fill(true);
            }
        }
        let covered = mask.iter().filter(|&&m| m).count();
        let fraction = if mask.is_empty() { 0.0 } else { covered as f32 / mask.len() as f32 };
        Roi { boxes, mask, width, height, fraction }
    }

    /// Whether frame point `(x, y)` is inside the mask.
    pub fn contains(&self, x: f32, y: f32) -> bool {
        if !(x >= 0.0 && y >= 0.0 && x < self.width as f32 && y < self.height as f32) {
            return false;
        }
        self.mask[y as usize * self.width as usize + x as usize]
    }
}

/// Intermediate maps of one run, kept for inspection and tests.
#[derive(Debug, Clone)]
pub struct DarfDebug {
    pub work_width: usize,
    pub work_height: usize,
    pub smoothed: Vec<f32>,
    pub edges: Vec<bool>,
    pub near: Vec<bool>,
    pub components: Vec<regions::Component>,
}

/// The filter, configured once and applied per frame.
#[derive(Debug, Clone, Default)]
pub struct DarfFilter {
    pub config: DarfConfig,
}

impl DarfFilter {
    pub fn new(config: DarfConfig) -> Self {
        DarfFilter { config }
    }

    /// The ROI of one depth map.
    pub fn apply(&self, depth: &DepthMap) -> Roi {
        self.apply_debug(depth).0
    }

    /// The ROI and the intermediate maps.
    pub fn apply_debug(&self, depth: &DepthMap) -> (Roi, DarfDebug) {
        let cfg = &self.config;
        let (fw, fh) = (depth.width as usize, depth.height as usize);
        let scale = cfg.work_scale.clamp(0.05, 1.0);
        let ww = ((fw as f32 * scale).round() as usize).max(1);
        let wh = ((fh as f32 * scale).round() as usize).max(1);
        let (sx, sy) = (fw as f32 / ww as f32, fh as f32 / wh as f32);

        // Normalise, and the near test in the same units: metric depth's range becomes a nearness.
        let (nearness, near_min) = nearness_and_threshold(depth, cfg);
        let work = if (ww, wh) == (fw, fh) {
            nearness
        } else {
            resample_plane(&nearness, fw, (0.0, 0.0, fw as f32, fh as f32), ww, wh)
        };

        let smoothed = smooth::bilateral(&work, ww, cfg.smooth_radius, cfg.smooth_sigma_space, cfg.smooth_sigma_range);
        // Gradient per working pixel; the threshold is per frame pixel.
        let edges = edges::sobel_edges(&smoothed, ww, cfg.edge_threshold * (sx + sy) * 0.5, cfg.edge_floor);
        let near: Vec<bool> = smoothed.iter().map(|&n| n >= near_min).collect();

        let min_px = ((cfg.min_component_px as f32) / (sx * sy)).ceil().max(1.0) as usize;
        let components = regions::components(&near, &edges, ww, wh, min_px);

        let mut boxes = Vec::with_capacity(components.len());
        for c in &components {
            let mut b = BBox::new(c.x0 as f32 * sx, c.y0 as f32 * sy, (c.x1 + 1) as f32 * sx, (c.y1 + 1) as f32 * sy);
            if c.cut_px >= cfg.cut_min_px as usize {
                let px = (b.width() * cfg.pad_ratio).max(cfg.pad_min_px);
                let py = (b.height() * cfg.pad_ratio).max(cfg.pad_min_px);
                b = BBox::new(b.x1 - px, b.y1 - py, b.x2 + px, b.y2 + py);
            }
            boxes.push(b.clamp(fw as f32, fh as f32));
        }
        let boxes = regions::merge_overlapping(boxes);
        let roi = Roi::from_boxes(boxes, depth.width, depth.height);
        (roi, DarfDebug { work_width: ww, work_height: wh, smoothed, edges, near, components })
    }
}

/// The nearness map and the nearness at or above which a pixel is near.
fn nearness_and_threshold(depth: &DepthMap, cfg: &DarfConfig) -> (Vec<f32>, f32) {
    let nearness = depth.nearness();
    let threshold = match depth.kind {
        DepthKind::RelativeInverse => cfg.near_threshold,
        DepthKind::Metric => {
            // n = (1/z − 1/z_max) / (1/z_min − 1/z_max), the same map `nearness` computes.
            let (lo, hi) = depth
                .data
                .iter()
                .filter(|z| z.is_finite())
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &z| (lo.min(z.max(1e-3)), hi.max(z.max(1e-3))));
            let (inv_near, inv_far) = (1.0 / lo, 1.0 / hi);
            if inv_near - inv_far <= 0.0 {
                f32::INFINITY
            } else {
                ((1.0 / cfg.near_range_m.max(1e-3) - inv_far) / (inv_near - inv_far)).max(0.0)
            }
        }
    };
    (nearness, threshold)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame-sized relative depth map: far background with near squares `(x, y, side, value)`.
    fn map_with(width: u32, height: u32, blobs: &[(u32, u32, u32, f32)]) -> DepthMap {
        let mut data = vec![0.0f32; (width * height) as usize];
        for &(bx, by, side, v) in blobs {
            for y in by..by + side {
                for x in bx..bx + side {
                    data[(y * width + x) as usize] = v;
                }
            }
        }
        DepthMap { width, height, data, kind: DepthKind::RelativeInverse }
    }

    #[test]
    fn small_blob_dropped_large_blob_kept() {
        // 10×10 = 100 px and 20×20 = 400 px blobs, equally near.
        let depth = map_with(320, 160, &[(30, 40, 10, 1.0), (200, 60, 20, 1.0)]);
        let roi = DarfFilter::default().apply(&depth);
        assert_eq!(roi.boxes.len(), 1, "{:?}", roi.boxes);
        let b = roi.boxes[0];
        assert!(b.x1 <= 200.0 && b.x2 >= 220.0 && b.y1 <= 60.0 && b.y2 >= 80.0, "{b:?}");
        assert!(b.x1 >= 190.0 && b.x2 <= 230.0, "an uncut blob is not padded: {b:?}");
        assert!(!roi.contains(35.0, 45.0));
        assert!(roi.contains(210.0, 70.0));
    }

    #[test]
    fn the_150_pixel_minimum_holds_at_any_work_scale() {
        for scale in [1.0, 0.5] {
            let cfg = DarfConfig { work_scale: scale, ..DarfConfig::default() };
            let filter = DarfFilter::new(cfg);
            // 11×11 = 121 px is dropped, 14×14 = 196 px kept.
            assert!(filter.apply(&map_with(200, 100, &[(50, 40, 11, 1.0)])).boxes.is_empty(), "scale {scale}");
            assert_eq!(filter.apply(&map_with(200, 100, &[(50, 40, 14, 1.0)])).boxes.len(), 1, "scale {scale}");
        }
    }

    #[test]
    fn component_cut_by_the_near_threshold_is_padded() {
        // A vertical ramp: nearness rises smoothly from 0 at the top to 1 at the bottom, so the
        // near region (n ≥ 0.35) ends without any depth edge — the object continues beyond it.
        let (w, h) = (200u32, 200u32);
        let mut depth = map_with(w, h, &[]);
        for y in 0..h {
            for x in 60..140 {
                depth.data[(y * w + x) as usize] = y as f32 / (h - 1) as f32;
            }
        }
        let filter = DarfFilter::default();
        let (roi, debug) = filter.apply_debug(&depth);
        assert_eq!(debug.components.len(), 1);
        assert!(debug.components[0].cut_px >= filter.config.cut_min_px as usize);
        assert_eq!(roi.boxes.len(), 1);
        let b = roi.boxes[0];
        // Unpadded the box would start at y ≈ 0.35·h = 70; padding moves it up by ≥ 15 % of its height.
        let unpadded_top = 0.35 * h as f32;
        assert!(b.y1 < unpadded_top - 0.15 * (h as f32 - unpadded_top) + 2.0, "{b:?}");
        assert!(b.x1 < 60.0 - 8.0 && b.x2 > 140.0 + 8.0, "{b:?}");
    }

    #[test]
    fn objects_separated_by_a_depth_edge_are_separate() {
        // Two near squares side by side at different depths, touching: the edge cuts them apart.
        let depth = map_with(300, 150, &[(50, 50, 40, 1.0), (90, 50, 40, 0.6)]);
        let (_, debug) = DarfFilter::default().apply_debug(&depth);
        assert_eq!(debug.components.len(), 2, "{:?}", debug.components);
    }

    #[test]
    fn metric_depth_uses_the_range_in_metres() {
        // Background at 80 m, a box at 10 m and one at 50 m: only the 10 m one is within 30 m.
        let (w, h) = (300u32, 150u32);
        let mut data = vec![80.0f32; (w * h) as usize];
        for y in 50..90 {
            for x in 20..60 {
                data[(y * w + x) as usize] = 10.0;
            }
            for x in 200..240 {
                data[(y * w + x) as usize] = 50.0;
            }
        }
        let depth = DepthMap { width: w, height: h, data, kind: DepthKind::Metric };
        let roi = DarfFilter::default().apply(&depth);
        assert_eq!(roi.boxes.len(), 1, "{:?}", roi.boxes);
        assert!(roi.contains(40.0, 70.0) && !roi.contains(220.0, 70.0));
    }
}
