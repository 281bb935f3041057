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

use crate::depth::{DepthKind, DepthMap, NearnessScale};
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
    /// Bilateral window radius, in working pixels (1: a 3×3 window).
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
    /// Leave the road out of the near region: pixels whose nearness grows downwards by at
    /// least `ground_min_slope` (relative, per frame pixel) are ground, not obstacles.
    pub exclude_ground: bool,
    /// Relative vertical nearness gradient `∂n/∂y / (n + edge_floor)` above which a pixel is ground.
    pub ground_min_slope: f32,
    /// A component counts as cut when at least this many of its border pixels (working
    /// resolution) continue smoothly into non-near depth.
    pub cut_min_px: u32,
    /// What one more detector crop costs, as an area in frame pixels: a component's box is cut
    /// into tighter ones, and boxes are merged, wherever that saves more area than this.
    pub box_cost_px: f32,
}

impl Default for DarfConfig {
    fn default() -> Self {
        DarfConfig {
            enabled: true,
            work_scale: 0.25,
            smooth_radius: 1,
            smooth_sigma_space: 1.0,
            smooth_sigma_range: 0.05,
            edge_threshold: 0.04,
            edge_floor: 0.05,
            near_threshold: 0.35,
            near_range_m: 30.0,
            min_component_px: 150,
            pad_ratio: 0.15,
            pad_min_px: 8.0,
            cut_min_px: 3,
            exclude_ground: false,
            ground_min_slope: 0.0025,
            box_cost_px: 20_000.0,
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
        let work = self.nearness(depth);
        let (ww, wh) = (work.width, work.height);
        let p = work.step_params(cfg);

        let smoothed = smooth::bilateral(&work.data, ww, cfg.smooth_radius, cfg.smooth_sigma_space, cfg.smooth_sigma_range);
        let edges = edges::sobel_edges(&smoothed, ww, p.edge_threshold, cfg.edge_floor);
        let mut near: Vec<bool> = smoothed.iter().map(|&n| n >= work.near_min).collect();
        if cfg.exclude_ground {
            let ground = edges::ground(&smoothed, ww, p.ground_min_slope, cfg.edge_floor);
            for (n, g) in near.iter_mut().zip(&ground) {
                *n &= !g;
            }
        }

        let (components, kept) = regions::label(&near, &edges, ww, wh, p.min_component_px);

        let boxes = regions::merge_boxes(self.component_boxes(&work, &components, &kept), cfg.box_cost_px.max(0.0));
        let roi = Roi::from_boxes(boxes, depth.width, depth.height);
        (roi, DarfDebug { work_width: ww, work_height: wh, smoothed, edges, near, components })
    }

    /// What the four steps start from: `depth` downsampled to the working resolution
    /// (`work_scale`), then normalised to nearness, with the near threshold for it.
    ///
    /// Downsampling comes first, so the filter never touches full-resolution pixels.
    pub fn nearness(&self, depth: &DepthMap) -> WorkingNearness {
        let cfg = &self.config;
        let (fw, fh) = (depth.width as usize, depth.height as usize);
        let scale = cfg.work_scale.clamp(0.05, 1.0);
        let ww = ((fw as f32 * scale).round() as usize).max(1);
        let wh = ((fh as f32 * scale).round() as usize).max(1);
        let work = if (ww, wh) == (fw, fh) {
            depth.data.clone()
        } else {
            resample_plane(&depth.data, fw, (0.0, 0.0, fw as f32, fh as f32), ww, wh)
        };
        let (data, near_min) = nearness_and_threshold(work, depth.kind, cfg);
        WorkingNearness {
            data,
            width: ww,
            height: wh,
            scale_x: fw as f32 / ww as f32,
            scale_y: fh as f32 / wh as f32,
            near_min,
            frame_width: depth.width,
            frame_height: depth.height,
        }
    }

    /// Step 4 before merging: each kept component covered by boxes in frame pixels
    /// ([`regions::cover`] over the `kept` mask), padded where the near threshold cuts the
    /// object off, clamped to the frame.
    pub fn component_boxes(&self, work: &WorkingNearness, components: &[regions::Component], kept: &[bool]) -> Vec<BBox> {
        let cfg = &self.config;
        let (sx, sy) = (work.scale_x, work.scale_y);
        let (fw, fh) = (work.frame_width as f32, work.frame_height as f32);
        let box_cost = cfg.box_cost_px.max(0.0) / (sx * sy);
        let mut boxes = Vec::with_capacity(components.len());
        for c in components {
            let rect = regions::Rect { x0: c.x0, y0: c.y0, x1: c.x1, y1: c.y1 };
            for r in regions::cover(kept, work.width, rect, box_cost) {
                let mut b = BBox::new(r.x0 as f32 * sx, r.y0 as f32 * sy, (r.x1 + 1) as f32 * sx, (r.y1 + 1) as f32 * sy);
                if c.cut_px >= cfg.cut_min_px as usize {
                    let px = (b.width() * cfg.pad_ratio).max(cfg.pad_min_px);
                    let py = (b.height() * cfg.pad_ratio).max(cfg.pad_min_px);
                    b = b.padded(px, py);
                }
                boxes.push(b.clamp(fw, fh));
            }
        }
        boxes
    }
}

/// A depth map as the filter's steps see it ([`DarfFilter::nearness`]).
#[derive(Debug, Clone)]
pub struct WorkingNearness {
    /// Nearness at the working resolution, row-major, in `[0, 1]` with 1 = the frame's nearest.
    pub data: Vec<f32>,
    /// The working resolution.
    pub width: usize,
    pub height: usize,
    /// Frame pixels per working pixel.
    pub scale_x: f32,
    pub scale_y: f32,
    /// Nearness at or above which a pixel is near: `near_threshold`, or for metric depth the
    /// nearness of `near_range_m` in this frame.
    pub near_min: f32,
    /// The frame's size.
    pub frame_width: u32,
    pub frame_height: u32,
}

/// The settings that are per frame pixel, turned into working pixels
/// ([`WorkingNearness::step_params`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepParams {
    /// `edge_threshold` per working pixel of gradient.
    pub edge_threshold: f32,
    /// `ground_min_slope` per working row.
    pub ground_min_slope: f32,
    /// `min_component_px` in working pixels.
    pub min_component_px: usize,
}

impl WorkingNearness {
    /// `cfg`'s per-frame-pixel settings at this working resolution.
    pub fn step_params(&self, cfg: &DarfConfig) -> StepParams {
        let (sx, sy) = (self.scale_x, self.scale_y);
        StepParams {
            // The gradient is per working pixel; the threshold is per frame pixel.
            edge_threshold: cfg.edge_threshold * (sx + sy) * 0.5,
            ground_min_slope: cfg.ground_min_slope * sy,
            min_component_px: ((cfg.min_component_px as f32) / (sx * sy)).ceil().max(1.0) as usize,
        }
    }
}

/// The nearness map (SPEC §2.2 normalisation of `values`) and the nearness at or above which
/// a pixel is near: the configured threshold, or for metric depth the nearness of `near_range_m`.
fn nearness_and_threshold(values: Vec<f32>, kind: DepthKind, cfg: &DarfConfig) -> (Vec<f32>, f32) {
    let scale = NearnessScale::of(&values, kind);
    let threshold = match kind {
        DepthKind::RelativeInverse => cfg.near_threshold,
        // A constant metric map has no nearer part: nothing is near.
        DepthKind::Metric if scale.is_flat() => f32::INFINITY,
        // The range's nearness from the same per-frame bounds as the map's.
        DepthKind::Metric => scale.apply(cfg.near_range_m).max(0.0),
    };
    (values.into_iter().map(|v| scale.apply(v)).collect(), threshold)
}
