//! Object-size ranging, `Z = fy · H / h`: a class's real height over its box's.
//!
//! It needs nothing but the focal length and the class's height prior, so it ranges an
//! object the moment it is detected, before any depth map has seen it; the scheduler uses it to
//! tell a new object that is far from one that came close.

use std::collections::BTreeMap;

use super::selfcal::HeightPrior;
use super::{centre_offset_m, error_rel, RangingMethod};
use crate::geometry::BBox;

/// Size ranging by class id, for one focal length and one detector's classes.
///
/// ```
/// use darf_core::ranging::size::SizeRanging;
/// use darf_core::ranging::selfcal::default_height_priors;
/// use darf_core::geometry::BBox;
///
/// let names = ["person".to_owned(), "car".to_owned(), "kite".to_owned()];
/// let size = SizeRanging::new(721.5, &default_height_priors(), &names);
/// let car = BBox::new(600.0, 150.0, 700.0, 186.0); // 36 px tall
/// let z = size.distance(1, &car, 375).unwrap();
/// assert!((z - 30.06).abs() < 0.01);
/// // The lower bound is two sigmas of the measured error nearer.
/// assert!(size.near_bound(1, &car, 375).unwrap() < z);
/// // No prior for kites, and a box cut by the frame's bottom shows no full height.
/// assert!(size.distance(2, &car, 375).is_none());
/// assert!(size.distance(1, &BBox::new(600.0, 300.0, 700.0, 375.0), 375).is_none());
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct SizeRanging {
    fy: f64,
    /// Each class id's height, m, where it has a prior.
    heights: Vec<Option<f64>>,
}

impl SizeRanging {
    /// For a camera of focal length `fy` (pixels) and a detector's `class_names`.
    pub fn new(fy: f64, priors: &BTreeMap<String, HeightPrior>, class_names: &[String]) -> Self {
        SizeRanging { fy, heights: class_names.iter().map(|n| priors.get(n).map(|p| p.height_m)).collect() }
    }

    /// The distance to the object's visible face, m; `None` without a prior for the class, or
    /// where the frame's top or bottom edge (the frame `frame_height` px tall) cuts the box.
    pub fn distance(&self, class_id: usize, bbox: &BBox, frame_height: u32) -> Option<f32> {
        distance_m(self.fy, (*self.heights.get(class_id)?)?, bbox, frame_height)
    }

    /// The distance to the object's centre (its visible face's plus [`centre_offset_m`] for
    /// `class`) and its relative sigma by the size method's measured error, for a tracker
    /// ([`crate::track::TrackInput::prior`]).
    /// A box cut by the frame's side (the frame `frame_size` px) keeps its face's distance, as
    /// ranging does.
    pub fn prior(&self, class_id: usize, class: &str, bbox: &BBox, frame_size: (u32, u32)) -> Option<(f32, f32)> {
        let surface = f64::from(self.distance(class_id, bbox, frame_size.1)?);
        let cut = bbox.x1 <= 1.0 || bbox.x2 >= frame_size.0 as f32 - 1.0;
        let offset = if cut { 0.0 } else { centre_offset_m(class, f64::from(bbox.width()), surface, Some(self.fy)) };
        let z = surface + offset;
        Some((z as f32, error_rel(RangingMethod::Size, z)? as f32))
    }

    /// The nearest the object plausibly is: [`distance`](Self::distance) two sigmas nearer, by
    /// the size method's measured error at that range ([`error_rel`]).
    pub fn near_bound(&self, class_id: usize, bbox: &BBox, frame_height: u32) -> Option<f32> {
        let z = self.distance(class_id, bbox, frame_height)?;
        let sigma = error_rel(RangingMethod::Size, f64::from(z))?;
        Some((f64::from(z) / (1.0 + 2.0 * sigma)) as f32)
    }
}

/// `fy · height_m / h` for a box in a frame `frame_height` px tall; `None` where the frame's top
/// or bottom edge cuts the box (its full height is not seen) or the box is under 2 px.
pub fn distance_m(fy: f64, height_m: f64, bbox: &BBox, frame_height: u32) -> Option<f32> {
    let cut = bbox.y1 <= 1.0 || bbox.y2 >= frame_height as f32 - 1.0;
    if cut || bbox.height().is_nan() || bbox.height() < 2.0 || !fy.is_finite() || fy <= 0.0 {
        return None;
    }
    Some((fy * height_m / f64::from(bbox.height())) as f32)
}
