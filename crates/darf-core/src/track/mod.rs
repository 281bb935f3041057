//! Multi-object tracking, ByteTrack-style, with a range filter per track.
//!
//! Each track has a constant-velocity Kalman filter on its box (`kalman.rs`), detections are
//! matched to the predicted boxes by IoU with an optimal one-to-one assignment (`assign.rs`), and
//! ByteTrack's second pass gives low-confidence detections to tracks the first pass left over:
//! a partly occluded object's score drops long before its box goes wrong. Each track also
//! smooths its distance with a 1-D Kalman filter (`range.rs`), which yields the closing speed and
//! a time to collision.
//!
//! Time is the caller's timestamps, not frame counts: velocities are per second and a dropped
//! frame simply makes a longer prediction step.
//!
//! On a frame the detector saw only in part ([`Tracker::track_result_searched`]), a confirmed
//! track it did not look for coasts on its prediction and is reported from it, unless its
//! predicted centre has left the frame: an object there cannot be seen, so the track is missed.
//!
//! A distance read on a box that the frame's edge cuts is provisional, as a class-size prior
//! is ([`TrackerConfig::cut_sigma_rel`]): the depth map sees only the object's near side there,
//! and such a first reading of a car coming into view must not hold its track once the box is
//! whole. So is one read on a box that objects in front of it mostly hide ([`Cut::hidden`]):
//! the depth map sees a sliver of it beside its occluder's edge.
//!
//! Between depth frames a track's distance is carried by its object's scale change: the
//! picture in its box (a person's upper body, [`TrackInput::articulated`]), aligned against the
//! frame of its last measured distance (`align.rs`, [`TrackerConfig::align_scale`]), or the
//! box's height where that fails.
//!
//! ```
//! use darf_core::track::{TrackInput, Tracker, TrackerConfig};
//! use darf_core::BBox;
//!
//! let mut tracker = Tracker::new(TrackerConfig::default());
//! for frame in 0..20 {
//!     let t = frame as f64 * 0.1;
//!     let z = 20.0 - 2.0 * t as f32; // approaching at 2 m/s
//!     let h = 1500.0 / z; // the box grows as 1 / Z
//!     let bbox = BBox::new(600.0 - h, 300.0 - h / 2.0, 600.0 + h, 300.0 + h / 2.0);
//!     let out = tracker.update(t, &[TrackInput { bbox, confidence: 0.9, class_id: 2, distance_m: Some(z), centre_offset_m: 0.0, cut: Default::default(), horizon: None, prior: None, articulated: false }]);
//!     // A track is reported once it has been seen `min_hits` (3) frames in a row.
//!     assert_eq!(out[0].is_some(), frame >= 2);
//!     if let Some(info) = out[0] {
//!         assert_eq!(info.track_id, 1);
//!     }
//! }
//! ```
//!
//! # Time to collision
//!
//! Two estimates of the same quantity exist: the range filter's `Z / (−Ż)`, and the box's scale
//! change `h / ḣ` (a box's height goes as `1 / Z`, so `ḣ / h = −Ż / Z`). Both are fused as the
//! *rate* `−Ż / Z`, the inverse TTC, weighted by inverse variance ([`TtcSource::Fused`]): that
//! rate passes smoothly through zero when an object stops closing, where the TTC itself jumps to
//! infinity, and its variance follows from each filter's covariance. The range estimate alone is
//! used when the box filter gives no rate ([`TtcSource::Range`]); the scale alone when the track
//! has no recent distance ([`TtcSource::Scale`]), e.g. a detector without ranging. A TTC is
//! reported only while closing: at least [`TrackerConfig::min_closing_speed_mps`] where the
//! distance is known, else a growth of at least [`TrackerConfig::min_expansion_rate`].

mod align;
pub(crate) mod assign;
mod kalman;
mod range;

use serde::{Deserialize, Serialize};

use crate::ranging::camera::Camera;
use crate::ranging::size::SizeRanging;
use crate::error::{Error, Result};
use crate::geometry::BBox;
use crate::output::{FrameResult, RangedDetection};
use crate::stats::median;
use image::RgbImage;
use kalman::BoxFilter;
use range::RangeFilter;

/// The least age an aligned scale's sigma is taken at, s (a frame at 10 fps).
const MIN_ALIGN_AGE_S: f32 = 0.1;

/// Measured distances a track's size constant keeps (see `Track::sizes`).
const SIZE_READINGS: usize = 8;

/// The time step taken when timestamps do not increase (repeated, backwards or not finite):
/// positive so nothing divides by zero, small enough to leave the state as it was.
const MIN_DT: f64 = 1e-3;

/// Tracker settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackerConfig {
    /// Track objects across the frames of a video or stream (`--no-track` turns it off).
    pub enabled: bool,
    /// Detections scoring at least this are matched first, against every confirmed track.
    pub high_confidence: f32,
    /// Detections scoring in `[low_confidence, high_confidence)` are matched second, only to
    /// tracks seen last frame that the first pass left over; lower ones are ignored.
    pub low_confidence: f32,
    /// Only unmatched detections scoring at least this start a track, so that a flickering
    /// false positive rarely does.
    pub new_track_confidence: f32,
    /// Least IoU between a predicted box and a detection in the first pass (and for tentative
    /// tracks).
    pub match_iou: f32,
    /// Least IoU in the second, low-confidence pass: stricter, as those detections are less sure.
    pub low_match_iou: f32,
    /// A detection whose measured distance differs from a track's by more than this factor
    /// (either way) is not that track's object, however well the boxes overlap (a car passing
    /// in front of a van far behind it); 0 turns the gate off. Monocular readings of a partly
    /// hidden object can be off by twice: on KITTI 0000 a gate of 1.56 (the second δ threshold
    /// of depth evaluation) or 1.95 split true tracks on the second half (MOTA 63.1 → 61.0),
    /// 2.5 split none.
    pub match_distance_ratio: f32,
    /// Consecutive matched frames a new track needs before it is confirmed and reported.
    pub min_hits: u32,
    /// A confirmed track survives up to this many frames in a row without a match...
    pub max_misses: u32,
    /// ...and up to this many seconds, whichever ends it first.
    pub max_age_s: f64,
    /// Sigma of a measured distance's scatter, as a fraction of the distance (monocular ranging
    /// errs in proportion to it). Ranging's error wanders rather than jumps, so this is its
    /// change over about a second, the span a closing speed is read over: on KITTI 0000's
    /// every-frame distances against the labels, 2.7 % from one frame to the next, 4.4 % over
    /// 0.5 s and 5.4 % over 1 s on either half of the sequence. Scaling it by the method's error
    /// curve (`distance_sigma_m`) instead, at 0.6 or 1.2 of it, made smoothed distances and
    /// speeds worse on both halves.
    pub range_sigma_rel: f32,
    /// White-acceleration noise density of the range filter, m/s² per √Hz: how fast the closing
    /// speed is allowed to change.
    pub range_accel_sigma: f32,
    /// A measured distance further than this many sigmas from the track's prediction is taken
    /// for an outlier and skipped; three in a row restart the distance filter (the distances a
    /// track carries between depth frames do not break the run). 0 turns the gate off.
    pub range_gate_sigma: f32,
    /// Sigma of a distance carried by the box's scale change (`Z_ref · h_ref / h`, on frames
    /// without depth), as a fraction of the distance, beside the size constant's own error:
    /// the box's jitter and how far its growth strays from the object's. On KITTI 0000's
    /// scheduled runs the carried distances spread about the labels 1.0, 1.5 and 1.3 times as
    /// widely as the measured ones (robust sigmas, frames 0–76, 40–119 and 77–153), which
    /// makes this 0.047, 0.074 and 0.064 beside `range_sigma_rel`; 0.06 ranged all three
    /// stretches closer and read closing speeds better than 0.04, the box's jitter alone.
    pub scale_sigma_rel: f32,
    /// Sigma of a distance measured on a box the frame's edge cuts, as a fraction of the
    /// distance: the depth map sees only the part of the object in view (its near side, at the
    /// picture's edge, where the net reads worst). On KITTI 0000, forward and played backward,
    /// such readings erred by 20 % (median of 151) against 5.2 % inside the frame, so they are
    /// provisional, as a size prior is: they range a track until its box is whole, they give no
    /// size constant, and the first whole box's distance restarts the filter. A box that
    /// objects in front mostly hide ([`Cut::hidden`]) is taken alike.
    pub cut_sigma_rel: f32,
    /// Carry distances between depth frames by the scale of the object's picture, aligned
    /// against the frame of its last measured distance ([`align`]), rather than by its box's
    /// height, where the alignment holds (a whole box, a picture that still matches).
    pub align_scale: bool,
    /// Sigma of an aligned scale, as a fraction: this much on the frame after its reference…
    pub align_sigma_rel: f32,
    /// …and this much more per second since (the picture turns and its background changes as
    /// the object moves). Measured on KITTI 0000 against the labelled boxes' height ratios
    /// (frames 0–70, 40–113 and 77–147, scheduled): median errors of 1.3 % a frame after the
    /// reference to 2.7 % eight frames after, against 2.7–3.9 % for the detector's box.
    pub align_sigma_rel_per_s: f32,
    /// Holds the error that the distances carried between depth frames share in the range
    /// filter's state, as their bias ([`range`]'s module documentation), rather than taking
    /// each as an independent reading; the size constant's sigma then counts each reading's box
    /// too. Measured with `eval kitti-tracking --offsets 0,1,2,3,4,5,6 --compare every-frame`
    /// on KITTI 0000 (frames 77–153, 40–119, 0–76, whole, through a 1.33× lens, played
    /// backward), the paired smoothed distance errors went from 4.04, 5.11, 3.61, 3.49, 4.04 and
    /// 4.50 % without it to 3.91, 4.86, 4.03, 3.55, 3.62 and 4.49 %, with near recall at least
    /// 99.9 % of every frame's on each (see the README's "The carry's shared error, on by
    /// default").
    pub carry_bias: bool,
    /// Sigma of the camera's pitch about its mean over a carry (up to a keyframe interval),
    /// degrees: it moves the horizon, and so the distance a box's ground contact carries.
    /// KITTI 0000's inertial unit gives 0.16° about the 8-frame running mean.
    pub pitch_sigma_deg: f32,
    /// Least closing speed, m/s, for a time to collision where the distance is known.
    pub min_closing_speed_mps: f32,
    /// Least box growth `ḣ / h`, 1/s, for a time to collision from scale alone (0.01 reports
    /// TTCs up to 100 s).
    pub min_expansion_rate: f32,
    /// Time to collision below which drawing marks an object, s.
    pub ttc_warning_s: f32,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        TrackerConfig {
            enabled: true,
            high_confidence: 0.5,
            low_confidence: 0.1,
            new_track_confidence: 0.6,
            match_iou: 0.2,
            low_match_iou: 0.5,
            match_distance_ratio: 2.5,
            min_hits: 3,
            max_misses: 30,
            max_age_s: 1.0,
            range_sigma_rel: 0.05,
            range_accel_sigma: 2.0,
            range_gate_sigma: 3.0,
            scale_sigma_rel: 0.06,
            cut_sigma_rel: 0.3,
            align_scale: true,
            align_sigma_rel: 0.018,
            align_sigma_rel_per_s: 0.03,
            carry_bias: true,
            pitch_sigma_deg: 0.2,
            min_closing_speed_mps: 0.1,
            min_expansion_rate: 0.01,
            ttc_warning_s: crate::sink::DEFAULT_TTC_WARNING_S,
        }
    }
}

impl TrackerConfig {
    /// Checks that every setting is in its range.
    pub fn validate(&self) -> Result<()> {
        let unit = [
            ("high_confidence", self.high_confidence),
            ("low_confidence", self.low_confidence),
            ("new_track_confidence", self.new_track_confidence),
        ];
        for (name, v) in unit {
            if !(0.0..=1.0).contains(&v) {
                return Err(Error::Config(format!("tracker.{name} must be in [0, 1], got {v}")));
            }
        }
        if self.low_confidence > self.high_confidence {
            return Err(Error::Config(format!(
                "tracker.low_confidence ({}) must not exceed tracker.high_confidence ({})",
                self.low_confidence, self.high_confidence
            )));
        }
        for (name, v) in [("match_iou", self.match_iou), ("low_match_iou", self.low_match_iou)] {
            if !(v > 0.0 && v <= 1.0) {
                return Err(Error::Config(format!("tracker.{name} must be in (0, 1], got {v}")));
            }
        }
        if self.min_hits == 0 {
            return Err(Error::Config("tracker.min_hits must be at least 1".into()));
        }
        if !(self.max_age_s.is_finite() && self.max_age_s > 0.0) {
            return Err(Error::Config(format!("tracker.max_age_s must be positive, got {}", self.max_age_s)));
        }
        let positive = [
            ("range_sigma_rel", self.range_sigma_rel),
            ("range_accel_sigma", self.range_accel_sigma),
            ("scale_sigma_rel", self.scale_sigma_rel),
            ("cut_sigma_rel", self.cut_sigma_rel),
            ("align_sigma_rel", self.align_sigma_rel),
            ("align_sigma_rel_per_s", self.align_sigma_rel_per_s),
            ("ttc_warning_s", self.ttc_warning_s),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::Config(format!("tracker.{name} must be positive, got {v}")));
            }
        }
        for (name, v) in [
            ("min_closing_speed_mps", self.min_closing_speed_mps),
            ("min_expansion_rate", self.min_expansion_rate),
            ("pitch_sigma_deg", self.pitch_sigma_deg),
            ("match_distance_ratio", self.match_distance_ratio),
            ("range_gate_sigma", self.range_gate_sigma),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::Config(format!("tracker.{name} must be finite and not negative, got {v}")));
            }
        }
        Ok(())
    }
}

/// One detection to track.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackInput {
    pub bbox: BBox,
    pub confidence: f32,
    /// Only detections of a track's class are matched to it.
    pub class_id: usize,
    /// Measured distance, m, when ranging gave one.
    pub distance_m: Option<f32>,
    /// How much of `distance_m` is the step from the object's visible surface to its centre
    /// (ranging's `to_centre`), m: the box's scale follows the surface.
    #[serde(default)]
    pub centre_offset_m: f32,
    /// Which frame edges cut the box: a cut side does not follow the object's scale.
    #[serde(default)]
    pub cut: Cut,
    /// The horizon above the box, where the camera's mounting is known: the box's ground
    /// contact then carries its distance where its scale cannot (see `Track::scaled_distance`).
    #[serde(default)]
    pub horizon: Option<Horizon>,
    /// The distance the object's class size gives (`fy · H / h` plus the centre offset), m, and
    /// its relative sigma: a new track's distance until a measured one comes in, so that an
    /// object first seen between depth frames is ranged at once.
    #[serde(default)]
    pub prior: Option<(f32, f32)>,
    /// The object moves its limbs ([`articulated`]): only its upper body's picture is aligned
    /// to carry its scale.
    #[serde(default)]
    pub articulated: bool,
}

/// Whether a detector's `class` is a person, whose legs change the box's shape as they walk or
/// pedal ([`TrackInput::articulated`]).
///
/// ```
/// use darf_core::track::articulated;
///
/// assert!(articulated("person"));
/// assert!(!articulated("car") && !articulated("bicycle"));
/// ```
pub fn articulated(class: &str) -> bool {
    class == "person"
}

/// The horizon's row above a box, for ranging by its ground contact.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Horizon {
    /// Image row of the horizon at the box's centre column, pixels.
    pub y: f32,
    /// Its uncertainty from the camera's pitching, pixels (`fy · tan σ_pitch`).
    pub sigma_px: f32,
}

impl TrackInput {
    /// The measured distance where it can give a size constant: usable, on a whole box.
    fn whole_distance(&self) -> Option<f32> {
        self.distance_m.filter(|z| z.is_finite() && *z > 0.0 && !self.cut.any())
    }
}

/// Frame edges a box touches.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Cut {
    /// The top or bottom edge: the box's height is not the object's.
    pub vertical: bool,
    /// The left or right edge: its width is not.
    pub horizontal: bool,
    /// The bottom edge: its ground contact is out of view.
    #[serde(default)]
    pub bottom: bool,
    /// Objects in front hide most of the box ([`HIDDEN_SHARE`]): what the depth map reads
    /// there is a sliver of the object or its occluder's edge.
    #[serde(default)]
    pub hidden: bool,
}

/// A box with less than this share in view ([`ranging::share_in_view`](crate::ranging::share_in_view))
/// is [`Cut::hidden`]: KITTI calls such objects largely occluded.
pub const HIDDEN_SHARE: f32 = 0.5;

impl Cut {
    /// Any edge, or objects in front: the box is not the whole object.
    pub fn any(&self) -> bool {
        self.vertical || self.horizontal || self.hidden
    }

    /// [`Cut::of`], hidden where the frame's other `objects` in front of `b` (a `class`
    /// object) leave less than [`HIDDEN_SHARE`] of it in view.
    pub fn among(class: &str, b: &BBox, objects: &[(&str, BBox)], width: u32, height: u32) -> Self {
        Cut { hidden: crate::ranging::share_in_view(class, b, objects) < HIDDEN_SHARE, ..Cut::of(b, width, height) }
    }

    /// The edges of a `width × height` frame that `b` reaches (within 2 pixels).
    pub fn of(b: &BBox, width: u32, height: u32) -> Self {
        const EDGE_PX: f32 = 2.0;
        Cut {
            vertical: b.y1 <= EDGE_PX || b.y2 >= height as f32 - EDGE_PX,
            horizontal: b.x1 <= EDGE_PX || b.x2 >= width as f32 - EDGE_PX,
            bottom: b.y2 >= height as f32 - EDGE_PX,
            hidden: false,
        }
    }
}

/// Which estimate gave a time to collision (see the [module docs](self#time-to-collision)).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TtcSource {
    /// The range filter's distance over closing speed.
    Range,
    /// The box's growth rate.
    Scale,
    /// Both, weighted by inverse variance.
    Fused,
}

/// What the tracker says about one detection.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackInfo {
    /// Stable for the object's life, from 1, never reused by this tracker.
    pub track_id: u64,
    /// Smoothed distance, m.
    pub distance_m: Option<f32>,
    /// `−dZ/dt`, m/s: positive when approaching the camera.
    pub closing_speed_mps: Option<f32>,
    /// Time to collision, s, only while closing.
    pub ttc_s: Option<f32>,
    /// What `ttc_s` came from; `Some` exactly when it is.
    pub ttc_source: Option<TtcSource>,
    /// The distance the box's scale change carried from the last measured one, m, when the
    /// detection came without a distance (a frame without depth).
    pub scaled_distance_m: Option<f32>,
}

/// A track as it is expected at a time to come, for deciding where to look.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictedTrack {
    /// `None` while the track is tentative.
    pub track_id: Option<u64>,
    pub class_id: usize,
    /// The predicted box.
    pub bbox: BBox,
    /// Sigma of the predicted box's position, pixels.
    pub sigma_px: f32,
    /// Predicted distance, m.
    pub distance_m: Option<f32>,
    pub closing_speed_mps: Option<f32>,
    pub ttc_s: Option<f32>,
}

/// What a frame whose detector looked only at crops allows the tracker
/// ([`Tracker::next_frame_in_crops`]): a crop's edge and its reduced scale change how the
/// detector sees an object that the whole frame's pass sees steadily.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct CropFrame {
    /// A tentative track that only a weak detection (under `high_confidence`) matches follows
    /// it, neither hit nor missed, once in a row.
    pub follow_weak: bool,
    /// Class ids of one kind of object (a car, a truck, a bus): a confirmed track that no
    /// detection of its own class matches takes one of another of them. A crop's detector
    /// calls a van any of the three from frame to frame.
    pub sibling_classes: Vec<usize>,
}

/// A confirmed track that was not looked for this frame: reported from its prediction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoastingTrack {
    pub class_id: usize,
    /// The predicted box.
    pub bbox: BBox,
    /// The confidence of its last detection.
    pub confidence: f32,
    pub info: TrackInfo,
}

/// A confirmed track, as [`Tracker::tracks`] shows it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackView {
    pub track_id: u64,
    pub class_id: usize,
    /// The filter's box: the match's correction, or the prediction when it was missed.
    pub bbox: BBox,
    /// Frames in a row without a match.
    pub misses: u32,
}

/// A track as one frame saw it ([`Tracker::sightings`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackSighting {
    /// The track, tentative or not.
    key: u64,
    pub class_id: usize,
    /// The matched detection's box.
    pub bbox: BBox,
    /// The filter's (smoothed) box height and bottom row then, pixels.
    pub height_px: f32,
    pub bottom_y: f32,
    /// The horizon above it, where known.
    pub horizon: Option<Horizon>,
    /// The frame's time, s.
    pub t: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Status {
    /// Not yet `min_hits` frames in a row: no id, not reported, dropped at its first miss (on a
    /// frame that looked only at crops, a weak detection on it is no miss:
    /// [`Tracker::next_frame_in_crops`]).
    Tentative,
    /// Confirmed and matched last frame.
    Tracked,
    /// Confirmed, missed last frame.
    Lost,
}

#[derive(Debug, Clone)]
struct Track {
    /// 0 while tentative.
    id: u64,
    /// Unique from birth, tentative or not: names the track in a [`TrackSighting`].
    key: u64,
    class_id: usize,
    status: Status,
    kf: BoxFilter,
    range: Option<RangeFilter>,
    /// `range` has only the class size's distances ([`TrackInput::prior`]): the first measured
    /// one starts it afresh, since a size prior errs alike frame after frame.
    range_prior: bool,
    /// Matched frames in a row.
    hits: u32,
    /// Missed frames in a row.
    misses: u32,
    /// Seconds since the last match.
    since_update: f64,
    /// Seconds since a depth map last ranged the object (a whole box's distance or a cut
    /// one's); `None` before the first.
    since_measured: Option<f64>,
    /// The last detection's confidence.
    confidence: f32,
    /// The object's size constants `(Z_surface · h, Z_surface · w)` (metres × box pixels: the
    /// focal length times its real height and width), one per measured distance, the latest
    /// [`SIZE_READINGS`], from whole boxes only (a cut box's distance is provisional): their
    /// median carries the distance over frames without one, as `K / h + centre offset` (by the
    /// width where the frame's top or bottom cuts the box).
    sizes: std::collections::VecDeque<SizeReading>,
    /// The centre offset of the latest measured distance, m.
    offset_m: f64,
    /// The size constant carried readings since the last measured distance: those readings all
    /// share its error ([`Track::constant_sigma_rel`]), so the next measured distance is gated
    /// and weighed against a prediction that holds it.
    carried: bool,
    /// Carried readings were taken as independent readings since the last measured distance
    /// (all of them, or with [`TrackerConfig::carry_bias`] those of cut boxes): the next one
    /// widens the filter by their share.
    carried_apart: bool,
    /// Not looked for this frame: neither hit nor missed.
    coasting: bool,
    /// The object's picture on the frame of its latest size constant, to carry its scale by.
    reference: Option<Reference>,
    /// The latest matched detection's box.
    last_box: BBox,
    /// The latest matched detection's horizon.
    last_horizon: Option<Horizon>,
    /// [`TrackInput::articulated`], from its first detection.
    articulated: bool,
    /// Tentative, it followed a weak detection on its last frame ([`Track::follow`]).
    followed: bool,
}

/// An object's picture at its latest measured distance ([`TrackerConfig::align_scale`]).
#[derive(Debug, Clone)]
struct Reference {
    template: align::Template,
    /// The (filtered) box height the picture had on the reference frame, px: the mean of the
    /// predecessor's height carried there by its alignment and of each frame's box since,
    /// divided by the scale aligned on it. A box's jitter is independent from frame to frame
    /// while an alignment's error is not, so the mean holds the boxes' information and the
    /// alignment's shape of the growth.
    height: f64,
    /// What `height` is worth, in boxes.
    weight: f64,
    /// Seconds since the reference frame.
    age_s: f64,
}

impl Reference {
    /// The box height now as the aligned `scale` carries it.
    fn height_now(&self, scale: f32) -> f64 {
        self.height * f64::from(scale)
    }

    /// The height carried to now by `scale`, and what it is worth in boxes: its boxes'
    /// jitter (`box_sigma` each) averaged, beside the alignment's own error.
    fn carried(&self, scale: f32, box_sigma: f32, config: &TrackerConfig) -> (f64, f64) {
        let box_var = f64::from(box_sigma).powi(2);
        let align_var = f64::from(align_sigma(self.age_s, config)).powi(2);
        (self.height_now(scale), box_var / (box_var / self.weight.max(1.0) + align_var))
    }

    /// One more frame's box height `height_px`, seen at the aligned `scale`.
    fn add_box(&mut self, height_px: f32, scale: f32) {
        let h = f64::from(height_px) / f64::from(scale);
        if h.is_finite() && h > 0.0 {
            self.height = (self.height * self.weight + h) / (self.weight + 1.0);
            self.weight += 1.0;
        }
    }
}

/// Sigma of a scale aligned `age_s` after its reference ([`TrackerConfig::align_sigma_rel`]).
fn align_sigma(age_s: f64, config: &TrackerConfig) -> f32 {
    config.align_sigma_rel + config.align_sigma_rel_per_s * (age_s as f32).max(MIN_ALIGN_AGE_S)
}

/// What one measured distance on a whole box says of the object, each `None` where it says
/// nothing (the ground constant without a horizon): its size constants `K = Z_surface · h`
/// and `Z_surface · w`, and its ground constant `G = Z_surface · (y_bottom − y_horizon)` (on a
/// flat road, `fy · H_camera`).
#[derive(Debug, Clone, Copy, PartialEq)]
struct SizeReading {
    height: Option<f64>,
    width: Option<f64>,
    ground: Option<f64>,
}

/// A box bottom this close to the horizon (in its sigmas) carries nothing by its contact.
const MIN_BELOW_HORIZON_SIGMAS: f32 = 3.0;

/// How far below its horizon the bottom row `bottom_y` of `det`'s box is, px; `None` without a
/// horizon, where the frame's bottom cuts the box, or too near the horizon to say much.
fn below_horizon(det: &TrackInput, bottom_y: f32) -> Option<f32> {
    let horizon = det.horizon.filter(|_| !det.cut.bottom)?;
    let below = bottom_y - horizon.y;
    (below.is_finite() && below > MIN_BELOW_HORIZON_SIGMAS * horizon.sigma_px.max(1.0)).then_some(below)
}


impl Track {
    fn new(det: &TrackInput, key: u64, config: &TrackerConfig, frame: Option<&RgbImage>) -> Option<Self> {
        let mut track = Track {
            id: 0,
            key,
            class_id: det.class_id,
            status: Status::Tentative,
            kf: BoxFilter::new(&det.bbox)?,
            range: det.distance_m.filter(|_| !det.cut.any()).and_then(|z| RangeFilter::new(z, config.range_sigma_rel)),
            range_prior: false,
            hits: 1,
            misses: 0,
            since_update: 0.0,
            since_measured: det.distance_m.is_some_and(|z| z.is_finite() && z > 0.0).then_some(0.0),
            confidence: det.confidence,
            sizes: std::collections::VecDeque::with_capacity(SIZE_READINGS),
            offset_m: 0.0,
            carried: false,
            carried_apart: false,
            coasting: false,
            reference: None,
            last_box: det.bbox,
            last_horizon: det.horizon,
            articulated: det.articulated,
            followed: false,
        };
        let filtered = track.kf.bbox();
        track.add_size(det, filtered.height(), filtered.y2);
        track.take_reference(det, frame, config, f64::from(filtered.height()), 1.0);
        track.take_prior(det);
        if let Some(z) = det.distance_m.filter(|_| det.cut.any()) {
            track.take_cut(z, config);
        }
        Some(track)
    }

    /// Takes a distance measured on a whole box into the size and ground constants, at the
    /// filter's (smoothed) box `height` and bottom `bottom_y`, and the detection's width.
    fn add_size(&mut self, det: &TrackInput, height: f32, bottom_y: f32) {
        let Some(z) = det.whole_distance() else { return };
        let offset = f64::from(det.centre_offset_m).max(0.0);
        let surface = f64::from(z) - offset;
        let k = |side: f32| Some(surface * f64::from(side)).filter(|k| *k > 0.0 && k.is_finite());
        let reading = SizeReading {
            height: k(height),
            width: k(det.bbox.width()),
            ground: below_horizon(det, bottom_y).and_then(k),
        };
        if surface > 0.0 && (reading.height.is_some() || reading.width.is_some() || reading.ground.is_some()) {
            if self.sizes.len() == SIZE_READINGS {
                self.sizes.pop_front();
            }
            self.sizes.push_back(reading);
            self.offset_m = offset;
        }
    }

    /// Keeps the object's picture in `det`'s box on `frame` where `det` gave a size constant,
    /// with its box height then estimated at `height`, worth `weight` boxes.
    fn take_reference(&mut self, det: &TrackInput, frame: Option<&RgbImage>, config: &TrackerConfig, height: f64, weight: f64) {
        let (Some(frame), true, Some(_)) = (frame, config.align_scale, det.whole_distance()) else { return };
        let rigid = if self.articulated { align::UPPER_BODY } else { 1.0 };
        self.reference = align::Template::capture(frame, &det.bbox, rigid).map(|template| Reference { template, height, weight, age_s: 0.0 });
    }

    /// The distance the box carries, and its own relative sigma, the box's jitter (the size
    /// constant's error comes beside it, [`Track::take_carried`]).
    ///
    /// By the box's scale, `K / h`, or by its width where the frame's top or bottom cuts it.
    /// Where both are cut, by its ground contact, `G / (y_bottom − y_horizon)`, which errs more:
    /// on KITTI 0000's labelled boxes, carried up to 8 frames, the scale errs by 0.34 % (median)
    /// and the ground contact by 1.65 % (the road is not flat, the camera pitches), and fused
    /// at the weights its error model gives it raised the smoothed distances' error from 4.4 to
    /// 5.4 %.
    fn scaled_distance(&self, det: &TrackInput, config: &TrackerConfig, aligned: Option<f32>) -> Option<(f32, f32)> {
        let filtered = self.kf.bbox();
        let constant = |pick: fn(&SizeReading) -> Option<f64>| median(self.sizes.iter().filter_map(pick).collect());
        // Where the picture aligned, its scale since the reference carries the height.
        let aligned = || {
            let (reference, scale) = self.reference.as_ref().zip(aligned)?;
            let k = constant(|r| r.height)?;
            Some((k / reference.height_now(scale), align_sigma(reference.age_s, config)))
        };
        // The (smoothed) height follows the scale unless the frame's top or bottom cuts the
        // box; then the detection's own width (the filter's aspect ratio adapts too slowly).
        let by_scale = match (det.cut.vertical, det.cut.horizontal) {
            (false, _) => constant(|r| r.height).map(|k| (k / f64::from(filtered.height()), config.scale_sigma_rel)),
            (true, false) => constant(|r| r.width).map(|k| (k / f64::from(det.bbox.width()), config.scale_sigma_rel)),
            (true, true) => None,
        };
        let by_ground = || {
            let below = below_horizon(det, filtered.y2)?;
            let g = constant(|r| r.ground)?;
            let horizon_sigma = det.horizon.map_or(0.0, |h| h.sigma_px);
            // One edge's jitter: the height's is two edges'.
            let edge_sigma = config.scale_sigma_rel * filtered.height() / std::f32::consts::SQRT_2;
            Some((g / f64::from(below), edge_sigma.hypot(horizon_sigma) / below))
        };
        let (z, jitter) = aligned().or(by_scale).or_else(by_ground)?;
        let z = (z + self.offset_m) as f32;
        (z.is_finite() && z > 0.0).then_some((z, jitter))
    }

    /// Relative sigma of the size constant: one measured distance's, shrinking with the
    /// readings behind the median. With [`TrackerConfig::carry_bias`], each reading's box
    /// height errs too (`K = Z · h`, the box's jitter `scale_sigma_rel`), which matters most
    /// for a young track, whose constant rests on one or two boxes.
    fn constant_sigma_rel(&self, config: &TrackerConfig) -> f32 {
        let one = if config.carry_bias { config.range_sigma_rel.hypot(config.scale_sigma_rel) } else { config.range_sigma_rel };
        self.behind_median(one)
    }

    /// The measured distances' share of the size constant's error.
    fn depth_share_rel(&self, config: &TrackerConfig) -> f32 {
        self.behind_median(config.range_sigma_rel)
    }

    /// One reading's relative sigma `one`, shrunk by the readings behind the size constant.
    fn behind_median(&self, one: f32) -> f32 {
        one / (self.sizes.len().max(1) as f32).sqrt()
    }

    /// Ranges the track by the detection's class size while it has no measured distance.
    fn take_prior(&mut self, det: &TrackInput) -> Option<f32> {
        if !(self.range.is_none() || self.range_prior) || !self.sizes.is_empty() {
            return None;
        }
        let (z, sigma) = det.prior.filter(|(z, s)| z.is_finite() && *z > 0.0 && s.is_finite() && *s > 0.0)?;
        match &mut self.range {
            Some(range) => range.update(z, sigma, 0.0),
            None => {
                self.range = RangeFilter::new(z, sigma);
                self.range_prior = self.range.is_some();
            }
        }
        Some(z)
    }

    /// A distance measured on a box the frame cuts ([`TrackerConfig::cut_sigma_rel`]): a weak
    /// reading where the track has whole boxes' distances, else provisional (ungated) like a
    /// size prior.
    fn take_cut(&mut self, z: f32, config: &TrackerConfig) {
        self.since_measured = Some(0.0);
        let gate = if self.range_prior { 0.0 } else { config.range_gate_sigma };
        match &mut self.range {
            Some(range) => range.update(z, config.cut_sigma_rel, gate),
            None => {
                self.range = RangeFilter::new(z, config.cut_sigma_rel);
                self.range_prior = self.range.is_some();
            }
        }
    }

    /// A distance measured `ago_s` seconds before the track's time into the range filter, which
    /// starts afresh where it had only priors; after readings the size constant carried, the
    /// filter's distance first gets back the error they shared.
    fn measure(&mut self, z: f32, sigma: f32, gate: f32, ago_s: f64, config: &TrackerConfig) {
        let shared = self.depth_share_rel(config);
        self.since_measured = Some(ago_s.max(0.0));
        if let Some(range) = self.range.as_mut().filter(|_| self.carried_apart) {
            range.widen(shared);
        }
        self.carried = false;
        self.carried_apart = false;
        self.take(z, sigma, gate, ago_s);
    }

    /// A distance the size constant carried, with its own relative sigma `jitter` beside the
    /// constant's, on a box the frame or objects in front cut where `cut`.
    ///
    /// With [`TrackerConfig::carry_bias`], the first since a measured distance begins a carry
    /// ([`RangeFilter::begin_carry`]) and the carried readings share its bias; a cut box's, which
    /// comes beside a (weak) distance measured on it, is still an independent reading.
    /// Otherwise every carried reading is one ([`RangeFilter::update_carried`]).
    fn take_carried(&mut self, z: f32, jitter: f32, gate: f32, cut: bool, config: &TrackerConfig) {
        let shared = self.constant_sigma_rel(config);
        let depth_share = self.depth_share_rel(config);
        match &mut self.range {
            Some(range) if !self.range_prior && config.carry_bias && cut => {
                range.update(z, jitter.hypot(depth_share), gate);
                self.carried_apart = true;
                return;
            }
            Some(range) if !self.range_prior && config.carry_bias => {
                if !self.carried {
                    range.begin_carry(shared);
                }
                range.update_carried(z, jitter, gate);
            }
            Some(range) if !self.range_prior => {
                range.update_carried(z, jitter.hypot(shared), gate);
                self.carried_apart = true;
            }
            _ => {
                self.take(z, jitter.hypot(shared), gate, 0.0);
                self.carried_apart = !config.carry_bias;
            }
        }
        self.carried = true;
    }

    /// A reading into the range filter: measured or a prior's (carried ones come through
    /// [`take_carried`](Self::take_carried), which falls back on this where there is no filter to carry).
    fn take(&mut self, z: f32, sigma: f32, gate: f32, ago_s: f64) {
        match &mut self.range {
            Some(range) if !self.range_prior => range.update_ago(z, sigma, gate, ago_s),
            _ => {
                self.range = RangeFilter::new(z, sigma);
                self.range_prior = false;
            }
        }
    }

    fn predict(&mut self, dt: f64, config: &TrackerConfig) {
        self.kf.predict(dt, self.status == Status::Lost);
        if let Some(reference) = &mut self.reference {
            reference.age_s += dt;
        }
        if let Some(range) = &mut self.range {
            range.predict(dt, config.range_accel_sigma);
        }
        // A distance unmeasured this long is only a guess: forget it and start afresh.
        if self.range.as_ref().is_some_and(|r| r.since_update() > config.max_age_s) {
            self.range = None;
            self.range_prior = false;
        }
        self.since_update += dt;
        if let Some(s) = &mut self.since_measured {
            *s += dt;
        }
    }

    /// Takes a matched detection; returns the distance the box's scale carried when the
    /// detection had none.
    fn hit(&mut self, det: &TrackInput, config: &TrackerConfig, frame: Option<&RgbImage>) -> Option<f32> {
        self.followed = false;
        self.kf.update(&det.bbox);
        let measured = det.distance_m.filter(|z| z.is_finite() && *z > 0.0);
        // The object's scale since its reference picture, where that aligns on a whole box.
        let aligned = match (&mut self.reference, frame) {
            (Some(reference), Some(frame)) if !det.cut.any() => {
                let scale = reference.template.scale_in(frame, &det.bbox);
                if let Some(scale) = scale {
                    reference.add_box(self.kf.bbox().height(), scale);
                }
                scale
            }
            _ => None,
        };
        // A cut box's distance is weak ([`TrackerConfig::cut_sigma_rel`]): its scale carries
        // the track beside it.
        let whole = det.whole_distance();
        let scaled = if whole.is_none() { self.scaled_distance(det, config, aligned) } else { None };
        let prior = match (whole, scaled) {
            (Some(z), _) => {
                self.measure(z, config.range_sigma_rel, config.range_gate_sigma, 0.0, config);
                None
            }
            (None, Some((z, jitter))) => {
                self.take_carried(z, jitter, config.range_gate_sigma, measured.is_some(), config);
                None
            }
            (None, None) => self.take_prior(det),
        };
        if let Some(z) = measured.filter(|_| whole.is_none()) {
            self.take_cut(z, config);
        }
        if whole.is_some() {
            let filtered = self.kf.bbox();
            // The height the aligned pictures carried here (this frame's box among them) is
            // the size constant's and the next reference's.
            let (height, weight) = self
                .reference
                .as_ref()
                .zip(aligned)
                .map_or((f64::from(filtered.height()), 1.0), |(r, scale)| r.carried(scale, config.scale_sigma_rel, config));
            self.add_size(det, height as f32, filtered.y2);
            self.take_reference(det, frame, config, height, weight);
        }
        self.last_box = det.bbox;
        self.last_horizon = det.horizon;
        let scaled = scaled.map(|(z, _)| z).or(prior);
        self.confidence = det.confidence;
        self.coasting = false;
        self.hits += 1;
        self.misses = 0;
        self.since_update = 0.0;
        if self.status == Status::Lost {
            self.status = Status::Tracked;
        }
        scaled
    }

    /// Whether a depth map ranged the object at `since_s` or after (within a millisecond: the
    /// track's clock sums frame steps), the track's time being `now_s`.
    fn ranged_since(&self, now_s: f64, since_s: f64) -> bool {
        self.since_measured.is_some_and(|ago| now_s - ago >= since_s - 1e-3)
    }

    /// A weak detection's box on a frame that looked only at crops, for a tentative track: a
    /// crop's edge can weaken a detection that the whole frame would score high. Once in a
    /// row: an object that stays weak is not the crop's doing. It is no match: the track is
    /// not among the frame's [`Tracker::sightings`].
    fn follow(&mut self, b: &BBox) {
        self.followed = true;
        self.kf.update(b);
        self.coasting = false;
    }

    fn miss(&mut self) {
        self.coasting = false;
        self.hits = 0;
        self.misses += 1;
        if self.status == Status::Tracked {
            self.status = Status::Lost;
        }
    }

    fn confirm_if_due(&mut self, min_hits: u32, next_id: &mut u64) {
        if self.status == Status::Tentative && self.hits >= min_hits {
            self.status = Status::Tracked;
            self.id = *next_id;
            *next_id += 1;
        }
    }

    /// After a frame's matching: a tentative track dies at its first miss, a confirmed one after
    /// `max_misses` (`max_age_s` is checked before matching, see [`Tracker::update`]).
    fn alive(&self, config: &TrackerConfig) -> bool {
        match self.status {
            Status::Tentative => self.misses == 0,
            _ => self.misses <= config.max_misses,
        }
    }

    fn info(&self, config: &TrackerConfig) -> Option<TrackInfo> {
        if self.status == Status::Tentative {
            return None;
        }
        let finite = |v: f64| Some(v as f32).filter(|v| v.is_finite());
        let ttc = self.ttc(config);
        Some(TrackInfo {
            track_id: self.id,
            // A prediction carried past the camera is no distance.
            distance_m: self.range.as_ref().and_then(|r| finite(r.distance())).filter(|z| *z > 0.0),
            closing_speed_mps: self.range.as_ref().and_then(RangeFilter::closing_speed).and_then(finite),
            ttc_s: ttc.map(|(t, _)| t),
            ttc_source: ttc.map(|(_, s)| s),
            scaled_distance_m: None,
        })
    }

    /// Time to collision and where it came from (see the module docs).
    fn ttc(&self, config: &TrackerConfig) -> Option<(f32, TtcSource)> {
        let range_rate = self.range.as_ref().and_then(RangeFilter::closing_rate);
        let scale_rate = self.kf.expansion_rate();
        let (rate, source) = match (range_rate, scale_rate) {
            (Some((r, var_r)), Some((s, var_s))) => {
                let (wr, ws) = (1.0 / var_r.max(1e-12), 1.0 / var_s.max(1e-12));
                ((r * wr + s * ws) / (wr + ws), TtcSource::Fused)
            }
            (Some((r, _)), None) => (r, TtcSource::Range),
            (None, Some((s, _))) => (s, TtcSource::Scale),
            (None, None) => return None,
        };
        let closing = match self.range.as_ref().map(RangeFilter::distance) {
            Some(z) => rate * z >= f64::from(config.min_closing_speed_mps),
            None => rate >= f64::from(config.min_expansion_rate),
        };
        // The box may be growing while the reported closing speed says the object recedes: no
        // time to collision beside a speed away from the camera.
        let receding = self.range.as_ref().and_then(RangeFilter::closing_speed).is_some_and(|v| v < f64::from(config.min_closing_speed_mps));
        let closing = closing && !receding;
        let ttc = (1.0 / rate) as f32;
        (closing && rate > 0.0 && ttc.is_finite()).then_some((ttc, source))
    }
}

/// The tracker of one stream.
#[derive(Debug, Clone)]
pub struct Tracker {
    config: TrackerConfig,
    tracks: Vec<Track>,
    next_id: u64,
    next_key: u64,
    last_timestamp: Option<f64>,
    /// The next frame's measured distances go only to tracks no depth map has ranged since
    /// this time ([`Tracker::range_only_unranged_since`]).
    unranged_since: Option<f64>,
    /// The next frame's detector looked only at crops ([`Tracker::next_frame_in_crops`]).
    crop_frame: Option<CropFrame>,
}

impl Tracker {
    /// A tracker with no tracks. It takes the configuration as given: check it with
    /// [`TrackerConfig::validate`] first.
    pub fn new(config: TrackerConfig) -> Self {
        Tracker { config, tracks: Vec::new(), next_id: 1, next_key: 1, last_timestamp: None, unranged_since: None, crop_frame: None }
    }

    /// On the next frame only, a track that a depth map ranged at `since_s` or after keeps
    /// to what it had and takes the box's scale instead of the frame's measured distance: a
    /// re-ranging pass is for the tracks the pass at `since_s` missed.
    pub(crate) fn range_only_unranged_since(&mut self, since_s: f64) {
        self.unranged_since = Some(since_s);
    }

    /// On the next frame only, the detector looked only at crops, and the tracker makes
    /// allowances for what a crop does to a detection ([`CropFrame`]).
    pub(crate) fn next_frame_in_crops(&mut self, crop_frame: CropFrame) {
        self.crop_frame = Some(crop_frame);
    }

    /// Whether a depth map ranged the track `sighting` saw at `since_s` or after.
    pub(crate) fn ranged_since(&self, sighting: &TrackSighting, since_s: f64) -> bool {
        let now = self.last_timestamp.unwrap_or(f64::NAN);
        self.tracks.iter().any(|t| t.key == sighting.key && t.ranged_since(now, since_s))
    }

    /// The ids of the confirmed tracks a depth map ranged once, but not at `since_s` or after.
    pub(crate) fn unranged_since(&self, since_s: f64) -> Vec<u64> {
        let now = self.last_timestamp.unwrap_or(f64::NAN);
        self.tracks
            .iter()
            .filter(|t| t.status != Status::Tentative && t.since_measured.is_some() && !t.ranged_since(now, since_s))
            .map(|t| t.id)
            .collect()
    }

    pub fn config(&self) -> &TrackerConfig {
        &self.config
    }

    /// One frame: returns one entry per input detection, in input order: `Some` for detections
    /// matched to a confirmed track (or confirming one this frame), `None` otherwise.
    ///
    /// Detections with a non-finite or empty box are ignored, as are non-finite or non-positive
    /// distances (the box is still tracked).
    pub fn update(&mut self, timestamp_s: f64, detections: &[TrackInput]) -> Vec<Option<TrackInfo>> {
        self.update_searched(timestamp_s, detections, |_| true, None).0
    }

    /// One frame on which the detector looked only where `searched` says (a predicted box's
    /// centre in the searched region): a track that was not looked for is neither hit nor
    /// missed, and comes back among the [`CoastingTrack`]s when it is confirmed. With the
    /// `frame` the detections are of, distances are carried by the objects' aligned pictures
    /// ([`TrackerConfig::align_scale`]). Otherwise as [`update`](Self::update).
    pub fn update_searched(
        &mut self,
        timestamp_s: f64,
        detections: &[TrackInput],
        searched: impl Fn(&BBox) -> bool,
        frame: Option<&RgbImage>,
    ) -> (Vec<Option<TrackInfo>>, Vec<CoastingTrack>) {
        let dt = self.step(timestamp_s);
        let unranged_since = self.unranged_since.take();
        let crop_frame = self.crop_frame.take().unwrap_or_default();
        let Tracker { config, tracks, next_id, next_key, .. } = self;
        for track in tracks.iter_mut() {
            track.predict(dt, config);
        }
        // Unmatched for longer than max_age_s, a track's prediction is a guess: drop it before
        // matching, so that a stream that stalls does not revive stale tracks either.
        tracks.retain(|t| t.since_update <= config.max_age_s);
        let predicted: Vec<BBox> = tracks.iter().map(|t| t.kf.bbox()).collect();

        let usable = |d: &TrackInput| kalman::is_measurable(&d.bbox);
        let high: Vec<usize> = (0..detections.len())
            .filter(|&i| usable(&detections[i]) && detections[i].confidence >= config.high_confidence)
            .collect();
        let low: Vec<usize> = (0..detections.len())
            .filter(|&i| {
                let c = detections[i].confidence;
                usable(&detections[i]) && c >= config.low_confidence && c < config.high_confidence
            })
            .collect();

        // (track, detection) pairs, each optimal among the given tracks and detections.
        // `sibling`: only a detection of another class of the track's kind ([`CropFrame`]).
        let associate_as = |track_ids: &[usize], det_ids: &[usize], min_iou: f32, sibling: bool| -> Vec<(usize, usize)> {
            let pairs = assign::assign(track_ids.len(), det_ids.len(), |r, c| {
                let (t, d) = (track_ids[r], &detections[det_ids[c]]);
                let iou = predicted[t].iou(&d.bbox);
                let near = |z: f32| z.is_finite() && z > 0.0;
                let same_distance = match (tracks[t].range.as_ref().map(|r| r.distance() as f32), d.distance_m) {
                    (Some(zt), Some(zd)) if config.match_distance_ratio > 1.0 && near(zt) && near(zd) => {
                        (zd / zt).max(zt / zd) <= config.match_distance_ratio
                    }
                    _ => true,
                };
                let class_fits = if sibling {
                    let kind = &crop_frame.sibling_classes;
                    tracks[t].class_id != d.class_id && kind.contains(&tracks[t].class_id) && kind.contains(&d.class_id)
                } else {
                    tracks[t].class_id == d.class_id
                };
                (class_fits && iou >= min_iou && same_distance).then_some(iou)
            });
            pairs.into_iter().map(|(r, c)| (track_ids[r], det_ids[c])).collect()
        };
        let associate = |track_ids: &[usize], det_ids: &[usize], min_iou: f32| associate_as(track_ids, det_ids, min_iou, false);
        // Each pair's detection goes to its track.
        fn claim(pairs: Vec<(usize, usize)>, det_track: &mut [Option<usize>], track_hit: &mut [bool]) {
            for (t, d) in pairs {
                det_track[d] = Some(t);
                track_hit[t] = true;
            }
        }
        // det_track[d]: the track detection d went to.
        let mut det_track: Vec<Option<usize>> = vec![None; detections.len()];
        let mut track_hit = vec![false; tracks.len()];
        let confirmed: Vec<usize> = (0..tracks.len()).filter(|&t| tracks[t].status != Status::Tentative).collect();
        let tentative: Vec<usize> = (0..tracks.len()).filter(|&t| tracks[t].status == Status::Tentative).collect();
        // ByteTrack: high detections against every confirmed track, lost ones included...
        claim(associate(&confirmed, &high, config.match_iou), &mut det_track, &mut track_hit);
        // ...low ones against the tracks seen last frame that are still unmatched...
        let tracked_left: Vec<usize> =
            confirmed.iter().copied().filter(|&t| tracks[t].status == Status::Tracked && !track_hit[t]).collect();
        claim(associate(&tracked_left, &low, config.low_match_iou), &mut det_track, &mut track_hit);
        // ...then tentative tracks against the high detections still free.
        let high_left: Vec<usize> = high.iter().copied().filter(|&d| det_track[d].is_none()).collect();
        claim(associate(&tentative, &high_left, config.match_iou), &mut det_track, &mut track_hit);
        // ...then, on a crop frame, the confirmed tracks still unmatched against the detections
        // still free of a sibling class, in the same two steps.
        if !crop_frame.sibling_classes.is_empty() {
            let left: Vec<usize> = confirmed.iter().copied().filter(|&t| !track_hit[t]).collect();
            let high_left: Vec<usize> = high.iter().copied().filter(|&d| det_track[d].is_none()).collect();
            claim(associate_as(&left, &high_left, config.match_iou, true), &mut det_track, &mut track_hit);
            let tracked_left: Vec<usize> =
                confirmed.iter().copied().filter(|&t| tracks[t].status == Status::Tracked && !track_hit[t]).collect();
            let low_left: Vec<usize> = low.iter().copied().filter(|&d| det_track[d].is_none()).collect();
            claim(associate_as(&tracked_left, &low_left, config.low_match_iou, true), &mut det_track, &mut track_hit);
        }
        let mut followed = vec![false; tracks.len()];
        if crop_frame.follow_weak {
            let tentative_left: Vec<usize> = tentative.iter().copied().filter(|&t| !track_hit[t] && !tracks[t].followed).collect();
            let low_left: Vec<usize> = low.iter().copied().filter(|&d| det_track[d].is_none()).collect();
            for (t, d) in associate(&tentative_left, &low_left, config.low_match_iou) {
                tracks[t].follow(&detections[d].bbox);
                followed[t] = true;
            }
        }

        let mut scaled: Vec<Option<f32>> = vec![None; detections.len()];
        for (d, t) in det_track.iter().enumerate() {
            let Some(t) = *t else { continue };
            // On a re-ranging pass, a track ranged since keeps its one reading per interval.
            let keeps_reading = unranged_since.is_some_and(|since| tracks[t].ranged_since(timestamp_s, since));
            let det = &detections[d];
            scaled[d] = if keeps_reading && det.distance_m.is_some() {
                tracks[t].hit(&TrackInput { distance_m: None, ..*det }, config, frame)
            } else {
                tracks[t].hit(det, config, frame)
            };
        }
        for (t, track) in tracks.iter_mut().enumerate().filter(|(t, _)| !track_hit[*t] && !followed[*t]) {
            if searched(&predicted[t]) {
                track.miss();
            } else {
                track.coasting = true;
            }
        }
        for &d in &high {
            if det_track[d].is_none() && detections[d].confidence >= config.new_track_confidence {
                if let Some(track) = Track::new(&detections[d], *next_key, config, frame) {
                    *next_key += 1;
                    det_track[d] = Some(tracks.len());
                    tracks.push(track);
                }
            }
        }
        for track in tracks.iter_mut() {
            track.confirm_if_due(config.min_hits, next_id);
        }

        let out = det_track
            .iter()
            .zip(scaled)
            .map(|(t, scaled)| {
                let mut info = t.and_then(|t| tracks[t].info(config))?;
                info.scaled_distance_m = scaled;
                Some(info)
            })
            .collect();
        let coasting = tracks
            .iter()
            .filter(|t| t.coasting)
            .filter_map(|t| {
                Some(CoastingTrack { class_id: t.class_id, bbox: t.kf.bbox(), confidence: t.confidence, info: t.info(config)? })
            })
            .collect();
        tracks.retain(|t| t.alive(config));
        (out, coasting)
    }

    /// Every live track as it is expected at `timestamp_s`, tentative ones included; the
    /// tracker itself is left as it is.
    pub fn predict(&self, timestamp_s: f64) -> Vec<PredictedTrack> {
        let dt = self.dt_to(timestamp_s);
        let finite = |v: f64| Some(v as f32).filter(|v| v.is_finite());
        self.tracks
            .iter()
            .filter(|t| t.since_update + dt <= self.config.max_age_s)
            .map(|t| {
                let mut t = t.clone();
                t.predict(dt, &self.config);
                PredictedTrack {
                    track_id: (t.status != Status::Tentative).then_some(t.id),
                    class_id: t.class_id,
                    bbox: t.kf.bbox(),
                    sigma_px: t.kf.position_sigma() as f32,
                    distance_m: t.range.as_ref().and_then(|r| finite(r.distance())),
                    closing_speed_mps: t.range.as_ref().and_then(RangeFilter::closing_speed).and_then(finite),
                    ttc_s: t.ttc(&self.config).map(|(ttc, _)| ttc),
                }
            })
            .collect()
    }

    /// The tracks the latest frame matched, as they were seen, for ranging them later against
    /// that frame's depth ([`add_sighting_distance`](Self::add_sighting_distance)).
    pub fn sightings(&self) -> Vec<TrackSighting> {
        self.tracks
            .iter()
            .filter(|t| t.since_update == 0.0 && !t.coasting)
            .map(|t| TrackSighting {
                key: t.key,
                class_id: t.class_id,
                bbox: t.last_box,
                height_px: t.kf.bbox().height(),
                bottom_y: t.kf.bbox().y2,
                horizon: t.last_horizon,
                t: self.last_timestamp.unwrap_or(f64::NAN),
            })
            .collect()
    }

    /// A distance measured late, on the frame of `sighting` (a depth map that came in after
    /// it): the range filter takes it at its own time, and it joins the track's size constant,
    /// which carries it to the frames since. A track that has died since is skipped.
    pub fn add_sighting_distance(&mut self, sighting: &TrackSighting, distance_m: f32, centre_offset_m: f32, cut: Cut) {
        let ago = self.last_timestamp.map_or(0.0, |now| now - sighting.t);
        let config = &self.config;
        if let Some(track) = self.tracks.iter_mut().find(|t| t.key == sighting.key) {
            if cut.any() {
                track.take_cut(distance_m, config);
                return;
            }
            track.measure(distance_m, config.range_sigma_rel, config.range_gate_sigma, ago, config);
            let det = TrackInput {
                bbox: sighting.bbox,
                confidence: track.confidence,
                class_id: sighting.class_id,
                distance_m: Some(distance_m),
                centre_offset_m,
                cut,
                horizon: sighting.horizon,
                prior: None,
                articulated: track.articulated,
            };
            track.add_size(&det, sighting.height_px, sighting.bottom_y);
        }
    }

    /// Tracks one frame's result in place, at its `timestamp_ms` (or `fallback_s` without one):
    /// each detection keeps its per-frame distance as `distance_raw_m`, and a tracked one gets
    /// its id, the smoothed `distance_m`, closing speed and time to collision.
    pub fn track_result(&mut self, result: &mut FrameResult, fallback_s: f64) {
        self.track_result_searched(result, fallback_s, |_| true, &[], None, None, None);
    }

    /// [`track_result`](Self::track_result) for a frame the detector saw only where `searched`
    /// says: a detection without a distance gets the one its track's scale change carries, and
    /// each confirmed track that was not looked for is appended from its prediction
    /// (`predicted: true`), its class named from `class_names`. With the `camera`, a box's
    /// ground contact carries its distance where its scale cannot; with `size`, a new track is
    /// ranged by its class's size until a measured distance comes in; with the `frame`, the
    /// objects' aligned pictures carry their distances ([`Tracker::update_searched`]).
    #[allow(clippy::too_many_arguments)]
    pub fn track_result_searched(
        &mut self,
        result: &mut FrameResult,
        fallback_s: f64,
        searched: impl Fn(&BBox) -> bool,
        class_names: &[String],
        camera: Option<&Camera>,
        size: Option<&SizeRanging>,
        frame: Option<&RgbImage>,
    ) {
        let t = result.timestamp_ms.map_or(fallback_s, |ms| ms / 1e3);
        let pitch_sigma = f64::from(self.config.pitch_sigma_deg).to_radians();
        let horizon = |b: &BBox| {
            camera.map(|c| Horizon { y: c.horizon_y(f64::from(b.centre().0)) as f32, sigma_px: (c.fy * pitch_sigma.tan()) as f32 })
        };
        let objects: Vec<(&str, BBox)> = result.detections.iter().map(|d| (d.class.as_str(), d.bbox)).collect();
        let inputs: Vec<TrackInput> = result
            .detections
            .iter()
            .map(|d| TrackInput {
                bbox: d.bbox,
                confidence: d.confidence,
                class_id: d.class_id,
                distance_m: d.distance_raw_m,
                centre_offset_m: d.centre_offset_m,
                cut: Cut::among(&d.class, &d.bbox, &objects, result.width, result.height),
                horizon: horizon(&d.bbox),
                prior: size.and_then(|size| size.prior(d.class_id, &d.class, &d.bbox, (result.width, result.height))),
                articulated: articulated(&d.class),
            })
            .collect();
        // A box whose centre has left the frame cannot be seen: the track is missed, not
        // carried on as if it were still there.
        let (w, h) = (result.width as f32, result.height as f32);
        let in_frame = |b: &BBox| {
            let (cx, cy) = b.centre();
            (0.0..w).contains(&cx) && (0.0..h).contains(&cy)
        };
        let (infos, coasting) = self.update_searched(t, &inputs, |b| !in_frame(b) || searched(b), frame);
        for (det, info) in result.detections.iter_mut().zip(infos) {
            let Some(info) = info else { continue };
            det.distance_raw_m = det.distance_raw_m.or(info.scaled_distance_m);
            det.track_id = Some(info.track_id);
            det.distance_m = info.distance_m.or(det.distance_raw_m);
            det.closing_speed_mps = info.closing_speed_mps;
            det.ttc_s = info.ttc_s;
            det.ttc_source = info.ttc_source;
        }
        for c in coasting {
            result.detections.push(RangedDetection {
                class_id: c.class_id,
                class: class_names.get(c.class_id).cloned().unwrap_or_else(|| format!("class_{}", c.class_id)),
                confidence: c.confidence,
                bbox: c.bbox,
                relative_depth: f32::NAN,
                distance_m: c.info.distance_m,
                distance_raw_m: None,
                distance_sigma_m: None,
                track_id: Some(c.info.track_id),
                closing_speed_mps: c.info.closing_speed_mps,
                ttc_s: c.info.ttc_s,
                ttc_source: c.info.ttc_source,
                predicted: true,
                centre_offset_m: 0.0,
            });
        }
    }

    /// Drops every track and the clock. Ids go on from where they were, so an id is never
    /// reused by this tracker; a new stream that wants ids from 1 takes a new tracker.
    pub fn reset(&mut self) {
        self.tracks.clear();
        self.last_timestamp = None;
        self.unranged_since = None;
    }

    /// Confirmed tracks currently alive (for drawing predicted boxes, debugging).
    pub fn tracks(&self) -> impl Iterator<Item = TrackView> + '_ {
        self.tracks.iter().filter(|t| t.status != Status::Tentative).map(|t| TrackView {
            track_id: t.id,
            class_id: t.class_id,
            bbox: t.kf.bbox(),
            misses: t.misses,
        })
    }

    /// The time since the previous frame, [`MIN_DT`] when timestamps do not increase.
    fn step(&mut self, timestamp_s: f64) -> f64 {
        let dt = self.dt_to(timestamp_s);
        if timestamp_s.is_finite() {
            self.last_timestamp = Some(timestamp_s);
        }
        dt
    }

    /// The time from the previous frame to `timestamp_s`, [`MIN_DT`] when it does not increase.
    fn dt_to(&self, timestamp_s: f64) -> f64 {
        match self.last_timestamp {
            Some(last) if (timestamp_s - last).is_finite() && timestamp_s - last > MIN_DT => timestamp_s - last,
            _ => MIN_DT,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FPS: f64 = 10.0;
    /// Focal length × object height, px·m: a 1.5 m tall object is 1500 / Z px tall.
    const FH: f32 = 1500.0;

    /// A car-shaped box at `(cx, cy)`, `h` px tall.
    fn car(cx: f32, cy: f32, h: f32, confidence: f32, distance_m: Option<f32>) -> TrackInput {
        let w = 1.6 * h;
        TrackInput {
            bbox: BBox::new(cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0),
            confidence,
            class_id: 2,
            distance_m,
            centre_offset_m: 0.0,
            cut: Cut::default(),
            horizon: None,
            prior: None,
            articulated: false,
        }
    }

    /// An object at `z(t)` metres straight ahead, its box `FH / Z` tall.
    fn ahead(z: f32, ranged: bool) -> TrackInput {
        car(640.0, 360.0, FH / z, 0.9, ranged.then_some(z))
    }

    /// Deterministic noise in `[-1, 1)`.
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f32 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        }
    }

    fn only(out: &[Option<TrackInfo>]) -> TrackInfo {
        assert_eq!(out.len(), 1);
        out[0].expect("the detection is tracked")
    }

    #[test]
    fn approaching_object_gives_speed_and_ttc() {
        let (z0, v) = (30.0f32, 5.0f32);
        let mut ranged = Tracker::new(TrackerConfig::default());
        let mut unranged = Tracker::new(TrackerConfig::default());
        for k in 0..=40 {
            let t = k as f64 / FPS;
            let z = z0 - v * t as f32;
            let a = ranged.update(t, &[ahead(z, true)]);
            let b = unranged.update(t, &[ahead(z, false)]);
            if k < 2 {
                assert_eq!((a[0], b[0]), (None, None));
                continue;
            }
            let (a, b) = (only(&a), only(&b));
            assert_eq!((a.track_id, b.track_id), (1, 1));
            assert_eq!(b.distance_m, None);
            if t < 1.5 {
                continue;
            }
            let truth = z / v;
            let closing = a.closing_speed_mps.unwrap();
            assert!((closing - v).abs() < 0.2, "t {t}: closing {closing}");
            assert!((a.distance_m.unwrap() - z).abs() < 0.1);
            let track = &ranged.tracks[0];
            let (rate, _) = track.range.as_ref().unwrap().closing_rate().unwrap();
            let range_ttc = 1.0 / rate as f32;
            assert!((range_ttc / truth - 1.0).abs() < 0.10, "t {t}: range TTC {range_ttc} vs {truth}");
            assert_eq!(a.ttc_source, Some(TtcSource::Fused));
            let fused = a.ttc_s.unwrap();
            assert!((fused / truth - 1.0).abs() < 0.10, "t {t}: fused TTC {fused} vs {truth}");
            assert_eq!(b.ttc_source, Some(TtcSource::Scale));
            let scale = b.ttc_s.unwrap();
            assert!((scale / truth - 1.0).abs() < 0.15, "t {t}: scale TTC {scale} vs {truth}");
        }
    }

    #[test]
    fn a_size_prior_ranges_a_new_track_until_a_distance_is_measured() {
        // Approaching at 4 m/s; the class's size says 10 % too far (a low box, a tall prior):
        // the prior ranges the track from its first frame, and the first measured distance,
        // on frame 10, replaces it rather than being averaged with its run of biased readings.
        let mut tracker = Tracker::new(TrackerConfig::default());
        for k in 0..20 {
            let t = k as f64 / FPS;
            let z = 30.0 - 4.0 * t as f32;
            let det = TrackInput { prior: Some((1.1 * z, 0.1)), ..ahead(z, k == 10) };
            let info = tracker.update(t, &[det])[0];
            if k < 2 {
                continue;
            }
            let got = info.expect("tracked").distance_m.expect("ranged from the first frame");
            let want = if k < 10 { 1.1 * z } else { z };
            assert!((got / want - 1.0).abs() < 0.03, "frame {k}: {got} vs {want}");
        }
        // A prior never outweighs a measured distance: with one behind it, the box's scale
        // carries the track.
        let tracker_range = tracker.tracks[0].range.as_ref().unwrap().distance() as f32;
        assert!((tracker_range / (30.0 - 4.0 * 1.9) - 1.0).abs() < 0.02);
    }

    #[test]
    fn a_measured_distance_is_not_gated_out_by_readings_its_predecessor_carried() {
        // Ranged on every 8th frame; the first reading is 20 % short (a box an occluder cuts),
        // and the box's scale carries that error over the frames between. Those readings share
        // one error, so the next, true reading is not an outlier against them: the filter takes
        // it at once, as it would if the readings in between had not been there.
        let mut tracker = Tracker::new(TrackerConfig::default());
        for k in 0..=8 {
            let t = k as f64 / FPS;
            let z = 30.0 - 4.0 * t as f32;
            let reading = match k {
                0 => Some(0.8 * z),
                8 => Some(z),
                _ => None,
            };
            let info = tracker.update(t, &[TrackInput { distance_m: reading, ..ahead(z, false) }])[0];
            if k == 8 {
                let got = info.expect("tracked").distance_m.expect("ranged");
                assert!((got / z - 1.0).abs() < 0.1, "{got} vs {z}: the true reading was skipped");
            }
        }
    }

    #[test]
    fn the_box_scale_carries_distances_between_depth_frames() {
        // Approaching at 4 m/s, ranged on every 8th frame only; at the end the frame's bottom
        // cuts the box (its height shrinks), so the width carries the distance instead.
        let mut tracker = Tracker::new(TrackerConfig::default());
        for k in 0..40 {
            let t = k as f64 / FPS;
            let z = 30.0 - 4.0 * t as f32;
            let mut det = ahead(z, k % 8 == 0);
            if k >= 32 {
                det.bbox.y2 -= 0.3 * det.bbox.height();
                det.cut = Cut { vertical: true, horizontal: false, bottom: true, hidden: false };
            }
            let info = tracker.update(t, &[det])[0];
            if k >= 2 && k % 8 != 0 {
                let info = info.expect("tracked");
                let scaled = info.scaled_distance_m.expect("a distance from the scale");
                assert!((scaled / z - 1.0).abs() < 0.02, "frame {k}: scaled {scaled} vs {z}");
                assert!((info.distance_m.unwrap() / z - 1.0).abs() < 0.03, "frame {k}: {info:?} vs {z}");
                if k >= 12 {
                    assert!((info.closing_speed_mps.unwrap() - 4.0).abs() < 0.5, "frame {k}: {info:?}");
                }
            }
        }
    }

    #[test]
    fn the_aligned_picture_carries_a_distance_that_a_box_growing_too_fast_would_not() {
        // Approaching at 4 m/s, ranged on every 8th frame only; in between, the detector's box
        // grows 2 % a frame faster than the object (it comes out from behind something).
        let run = |align_scale: bool| {
            let mut tracker = Tracker::new(TrackerConfig { align_scale, ..TrackerConfig::default() });
            let mut worst = 0.0f32;
            for k in 0..24 {
                let t = k as f64 / FPS;
                let z = 20.0 - 4.0 * t as f32;
                let size = 1500.0 / z;
                let frame = align::testing::scene(200.0, 150.0, size);
                let since = (k % 8) as f32;
                let bbox = align::testing::object_box(200.0, 150.0, size * (1.0 + 0.02 * since));
                let ranged = k % 8 == 0;
                let det = TrackInput { bbox, distance_m: ranged.then_some(z), ..car(200.0, 150.0, size, 0.9, None) };
                let info = tracker.update_searched(t, &[det], |_| true, Some(&frame)).0[0];
                if k >= 9 && !ranged {
                    let scaled = info.and_then(|i| i.scaled_distance_m).expect("a carried distance");
                    worst = worst.max((scaled / z - 1.0).abs());
                }
            }
            worst
        };
        let aligned = run(true);
        assert!(aligned < 0.04, "aligned: {aligned}");
        let by_box = run(false);
        assert!(by_box > 0.08, "by the box alone: {by_box}");
    }

    #[test]
    fn a_distance_read_on_a_cut_box_does_not_hold_the_track_once_its_box_is_whole() {
        // A car that overtakes comes into view at the frame's side, receding at 5 m/s; while
        // the side cuts its box the depth map reads its near corner, 45 % short. Ranged on
        // every 8th frame: twice cut, then whole. The cut readings must neither seed the size
        // constant nor let the filter gate out the whole box's distance.
        let mut tracker = Tracker::new(TrackerConfig::default());
        for k in 0..40 {
            let t = k as f64 / FPS;
            let z = 6.0 + 5.0 * t as f32;
            let ranged = k % 8 == 0;
            let mut det = ahead(z, ranged);
            if k < 12 {
                det.distance_m = ranged.then_some(0.55 * z);
                det.cut = Cut { vertical: false, horizontal: true, bottom: false, hidden: false };
            }
            let info = tracker.update(t, &[det])[0];
            if k >= 16 {
                let d = info.and_then(|i| i.distance_m).expect("a distance");
                assert!((d / z - 1.0).abs() < 0.05, "frame {k}: {d} vs {z}");
            }
        }
    }

    #[test]
    fn the_ground_contact_carries_a_box_cut_at_the_top_and_side() {
        // A truck coming close on the right: seen whole at first, then the frame's top and
        // right edges cut its box, so neither its height nor its width follows its scale; its
        // bottom row below the horizon does (on a flat road `y_bottom − y_horizon = fy·H / Z`).
        const FY: f32 = 720.0;
        const HORIZON_Y: f32 = 180.0;
        let mut tracker = Tracker::new(TrackerConfig::default());
        let horizon = Horizon { y: HORIZON_Y, sigma_px: 2.5 };
        for k in 0..24 {
            let t = k as f64 / FPS;
            let z = 14.0 - 3.0 * t as f32;
            let bottom = HORIZON_Y + FY * 1.65 / z;
            let whole = k < 8;
            let (top, right) = if whole { (HORIZON_Y - FY * 2.0 / z, 1200.0) } else { (0.0, 1280.0) };
            let det = TrackInput {
                bbox: BBox::new(900.0, top, right, bottom),
                confidence: 0.9,
                class_id: 7,
                distance_m: (k % 8 == 0).then_some(z),
                centre_offset_m: 0.0,
                cut: if whole { Cut::default() } else { Cut { vertical: true, horizontal: true, bottom: false, hidden: false } },
                horizon: Some(horizon),
                prior: None,
                articulated: false,
            };
            let info = tracker.update(t, &[det])[0];
            if k >= 3 && k % 8 != 0 {
                let scaled = info.and_then(|i| i.scaled_distance_m).expect("a distance from the scale or the ground contact");
                assert!((scaled / z - 1.0).abs() < 0.03, "frame {k}: {scaled} vs {z}");
            }
        }
        // Without a horizon nothing carries it.
        let mut tracker = Tracker::new(TrackerConfig::default());
        let cut = Cut { vertical: true, horizontal: true, bottom: false, hidden: false };
        for k in 0..4 {
            let det = TrackInput { horizon: None, cut, ..ahead(10.0, k == 0) };
            let info = tracker.update(k as f64 / FPS, &[det])[0];
            assert!(info.is_none_or(|i| i.scaled_distance_m.is_none()), "{info:?}");
        }
    }

    #[test]
    fn a_distance_that_comes_in_late_ranges_the_track_it_saw() {
        // Ranged only through a sighting: the distance of frame 3 comes in at frame 4.
        let mut tracker = Tracker::new(TrackerConfig::default());
        let z_at = |k: usize| 20.0 - 0.5 * k as f32;
        let mut sighting = None;
        for k in 0..10 {
            let t = k as f64 / FPS;
            if k == 4 {
                let s: TrackSighting = sighting.expect("seen on frame 3");
                assert!((s.t - 0.3).abs() < 1e-9);
                tracker.add_sighting_distance(&s, z_at(3), 0.0, Cut::default());
            }
            let info = tracker.update(t, &[ahead(z_at(k), false)])[0];
            if k == 3 {
                assert!(info.is_some_and(|i| i.distance_m.is_none()), "no distance yet: {info:?}");
                let seen = tracker.sightings();
                assert_eq!(seen.len(), 1);
                sighting = Some(seen[0]);
            }
            if k >= 4 {
                let d = info.and_then(|i| i.distance_m).expect("the late distance, carried");
                // The carried distances share the one reading's error (`carry_bias`): they say
                // how the distance changes, and the filter's rate, unknown from one reading,
                // comes in over the frames after.
                let tolerance = if k < 8 { 0.03 } else { 0.01 };
                assert!((d / z_at(k) - 1.0).abs() < tolerance, "frame {k}: {d} vs {}", z_at(k));
            }
        }
        // A track that died meanwhile is skipped.
        let stale = sighting.unwrap();
        let mut other = Tracker::new(TrackerConfig::default());
        other.add_sighting_distance(&stale, 10.0, 0.0, Cut::default());
        assert_eq!(other.tracks().count(), 0);
    }

    /// A frame result `w × h` with cars at these boxes, `t` seconds in.
    fn result_with(t: f64, w: u32, h: u32, boxes: &[BBox]) -> FrameResult {
        let det = |b: &BBox| crate::output::RangedDetection { distance_raw_m: Some(10.0), ..crate::output::RangedDetection::car(*b, 0.9) };
        FrameResult::with_detections(w, h, t * 1e3, boxes.iter().map(det).collect())
    }

    #[test]
    fn a_track_that_leaves_the_frame_is_not_reported_from_its_prediction() {
        let mut tracker = Tracker::new(TrackerConfig::default());
        // A car drives out to the right at 60 px a frame, seen on the first five frames.
        let car_at = |k: usize| BBox::new(250.0 + 60.0 * k as f32, 200.0, 350.0 + 60.0 * k as f32, 260.0);
        for k in 0..5 {
            let mut r = result_with(k as f64 / FPS, 640, 360, &[car_at(k)]);
            tracker.track_result_searched(&mut r, 0.0, |_| true, &[], None, None, None);
        }
        // Then the detector looks elsewhere: the track coasts while its box is in the frame...
        let mut r = result_with(0.5, 640, 360, &[]);
        tracker.track_result_searched(&mut r, 0.0, |_| false, &["car".into()], None, None, None);
        assert_eq!(r.detections.len(), 1, "{:?}", r.detections);
        assert!(r.detections[0].predicted);
        // ...and is no longer reported once its predicted centre has left it.
        for k in 6..9 {
            let mut r = result_with(k as f64 / FPS, 640, 360, &[]);
            tracker.track_result_searched(&mut r, 0.0, |_| false, &["car".into()], None, None, None);
            assert!(r.detections.is_empty(), "frame {k}: {:?}", r.detections);
        }
    }

    #[test]
    fn receding_object_has_no_ttc() {
        let mut ranged = Tracker::new(TrackerConfig::default());
        let mut unranged = Tracker::new(TrackerConfig::default());
        for k in 0..30 {
            let t = k as f64 / FPS;
            let z = 10.0 + 4.0 * t as f32;
            let (a, b) = (ranged.update(t, &[ahead(z, true)]), unranged.update(t, &[ahead(z, false)]));
            if t >= 1.0 {
                let (a, b) = (only(&a), only(&b));
                assert!(a.closing_speed_mps.unwrap() < -3.5, "{a:?}");
                assert_eq!((a.ttc_s, a.ttc_source), (None, None));
                assert_eq!((b.ttc_s, b.ttc_source), (None, None));
            }
        }
    }

    #[test]
    fn a_growing_box_gives_no_ttc_beside_a_receding_distance() {
        // The box grows (as a box swallowing a second object would) while the measured
        // distance says the object moves away: the speed shown is negative, so no TTC.
        let mut tracker = Tracker::new(TrackerConfig::default());
        for k in 0..30 {
            let t = k as f64 / FPS;
            let z = 10.0 + 2.0 * t as f32;
            let det = car(640.0, 360.0, FH / 10.0 * (1.0 + 0.3 * t as f32), 0.9, Some(z));
            let info = tracker.update(t, &[det]);
            if t >= 1.0 {
                let info = only(&info);
                assert!(info.closing_speed_mps.unwrap() < 0.0, "{info:?}");
                assert_eq!((info.ttc_s, info.ttc_source), (None, None), "t {t}: {info:?}");
            }
        }
    }

    #[test]
    fn stationary_object_has_no_ttc() {
        // A stationary object at a known distance: neither estimate is closing.
        let mut tracker = Tracker::new(TrackerConfig::default());
        for k in 0..20 {
            let info = tracker.update(k as f64 / FPS, &[ahead(15.0, true)]);
            if k >= 2 {
                let info = only(&info);
                assert!((info.distance_m.unwrap() - 15.0).abs() < 1e-3);
                assert!(info.closing_speed_mps.unwrap().abs() < 1e-3);
                assert_eq!(info.ttc_s, None);
            }
        }
    }

    #[test]
    fn smoothed_distance_beats_noisy_measurements() {
        let mut tracker = Tracker::new(TrackerConfig::default());
        let mut noise = Lcg(7);
        let (mut raw_sq, mut smooth_sq, mut n) = (0.0f64, 0.0f64, 0);
        for k in 0..80 {
            let t = k as f64 / FPS;
            let z = 40.0 - 3.0 * t as f32;
            let measured = z * (1.0 + 0.08 * noise.next());
            let info = tracker.update(t, &[car(640.0, 360.0, FH / z, 0.9, Some(measured))]);
            if k >= 10 {
                let smoothed = only(&info).distance_m.unwrap();
                raw_sq += f64::from(measured - z).powi(2);
                smooth_sq += f64::from(smoothed - z).powi(2);
                n += 1;
            }
        }
        let (raw, smooth) = ((raw_sq / n as f64).sqrt(), (smooth_sq / n as f64).sqrt());
        assert!(smooth < 0.6 * raw, "RMS error smoothed {smooth} vs raw {raw}");
    }

    /// A box moving right at 40 px/s, shown except in frames `gap`.
    fn run_with_gap(tracker: &mut Tracker, frames: usize, gap: std::ops::Range<usize>) -> Vec<Option<u64>> {
        (0..frames)
            .map(|k| {
                let t = k as f64 / FPS;
                let det = car(200.0 + 40.0 * t as f32, 300.0, 60.0, 0.9, Some(12.0));
                let dets = if gap.contains(&k) { vec![] } else { vec![det] };
                tracker.update(t, &dets).first().copied().flatten().map(|i| i.track_id)
            })
            .collect()
    }

    #[test]
    fn short_occlusion_keeps_the_id() {
        let mut tracker = Tracker::new(TrackerConfig::default());
        let ids = run_with_gap(&mut tracker, 30, 10..15);
        assert!(ids[2..10].iter().chain(&ids[15..]).all(|&id| id == Some(1)), "{ids:?}");
        assert!(ids[10..15].iter().all(Option::is_none));
    }

    #[test]
    fn long_occlusion_gives_a_new_id() {
        // Gone 1.2 s > max_age_s.
        let mut tracker = Tracker::new(TrackerConfig::default());
        let ids = run_with_gap(&mut tracker, 40, 10..22);
        assert_eq!(ids[9], Some(1));
        assert_eq!(&ids[22..24], &[None, None], "a new track must be confirmed again");
        assert!(ids[24..].iter().all(|&id| id == Some(2)), "{ids:?}");
        // Gone 4 frames > max_misses = 3, well within max_age_s.
        let config = TrackerConfig { max_misses: 3, max_age_s: 10.0, ..TrackerConfig::default() };
        let mut tracker = Tracker::new(config);
        let ids = run_with_gap(&mut tracker, 30, 10..14);
        assert!(ids[16..].iter().all(|&id| id == Some(2)), "{ids:?}");
        let ids = run_with_gap(&mut tracker, 30, 10..13);
        assert!(ids[2..10].iter().chain(&ids[13..]).all(|&id| id == Some(3)), "ids go on, never reused: {ids:?}");
        // A stream that stalls 2 s > max_age_s: a stationary object is not revived either.
        let mut tracker = Tracker::new(TrackerConfig::default());
        let det = car(300.0, 300.0, 60.0, 0.9, None);
        let ids: Vec<_> =
            [0.0, 0.1, 0.2, 2.2, 2.3, 2.4].iter().map(|&t| tracker.update(t, &[det])[0].map(|i| i.track_id)).collect();
        assert_eq!(ids, [None, None, Some(1), None, None, Some(2)]);
    }

    #[test]
    fn crossing_objects_keep_their_ids() {
        let mut tracker = Tracker::new(TrackerConfig::default());
        let mut first = None;
        for k in 0..40 {
            let t = k as f32 / FPS as f32;
            // Two cars passing each other, one a little nearer (larger, lower).
            let left = car(300.0 + 150.0 * t, 300.0, 80.0, 0.9, Some(15.0));
            let right = car(900.0 - 150.0 * t, 320.0, 95.0, 0.8, Some(13.0));
            let out = tracker.update(f64::from(t), &[left, right]);
            if k >= 2 {
                let ids = (out[0].unwrap().track_id, out[1].unwrap().track_id);
                assert_ne!(ids.0, ids.1);
                assert_eq!(*first.get_or_insert(ids), ids, "frame {k}");
            }
        }
    }

    #[test]
    fn a_detection_at_another_distance_does_not_take_the_track() {
        // A van at 12 m tracked; then, in the same place, a car ranged at 36 m (the van left and
        // a farther car shows through): a new object, not the van's track.
        let mut tracker = Tracker::new(TrackerConfig::default());
        let mut van_id = None;
        for k in 0..5 {
            van_id = tracker.update(k as f64 / FPS, &[car(600.0, 300.0, 90.0, 0.9, Some(12.0))])[0].map(|i| i.track_id).or(van_id);
        }
        let out = tracker.update(0.5, &[car(600.0, 300.0, 90.0, 0.9, Some(36.0))]);
        assert!(out[0].is_none_or(|i| Some(i.track_id) != van_id), "{out:?}");
        // Without the gate it would have.
        let config = TrackerConfig { match_distance_ratio: 0.0, ..TrackerConfig::default() };
        let mut tracker = Tracker::new(config);
        for k in 0..5 {
            tracker.update(k as f64 / FPS, &[car(600.0, 300.0, 90.0, 0.9, Some(12.0))]);
        }
        assert!(tracker.update(0.5, &[car(600.0, 300.0, 90.0, 0.9, Some(36.0))])[0].is_some());
    }

    #[test]
    fn dropped_frames_widen_the_step() {
        // 0.1 s steps with a 0.5 s hole, the object approaching at 4 m/s and moving across.
        let times: Vec<f64> = (0..30).map(|k| k as f64 * 0.1).filter(|t| !(1.55..2.0).contains(t)).collect();
        let mut tracker = Tracker::new(TrackerConfig::default());
        for &t in &times {
            let z = 30.0 - 4.0 * t as f32;
            let info = tracker.update(t, &[car(300.0 + 50.0 * t as f32, 360.0, FH / z, 0.9, Some(z))]);
            if t > 1.0 {
                let info = only(&info);
                assert_eq!(info.track_id, 1);
                let closing = info.closing_speed_mps.unwrap();
                assert!((closing - 4.0).abs() < 0.2, "t {t}: closing {closing}");
                assert!((info.ttc_s.unwrap() / (z / 4.0) - 1.0).abs() < 0.1, "t {t}: {info:?}");
            }
        }
        let view = tracker.tracks().next().unwrap();
        let (cx, _) = view.bbox.centre();
        assert!((cx - (300.0 + 50.0 * 2.9)).abs() < 2.0, "{view:?}");
    }

    #[test]
    fn low_confidence_detections_keep_a_track() {
        let mut tracker = Tracker::new(TrackerConfig::default());
        for k in 0..30 {
            let t = k as f64 / FPS;
            let confidence = if (10..15).contains(&k) { 0.3 } else { 0.9 };
            let info = tracker.update(t, &[car(400.0 + 30.0 * t as f32, 300.0, 70.0, confidence, None)]);
            if k >= 2 {
                assert_eq!(only(&info).track_id, 1, "frame {k}");
                assert_eq!(tracker.tracks().next().unwrap().misses, 0);
            }
        }
        // A low-confidence detection never starts a track, nor one between high and new-track.
        let mut tracker = Tracker::new(TrackerConfig::default());
        for k in 0..10 {
            let out = tracker.update(k as f64 / FPS, &[car(100.0, 100.0, 50.0, 0.3, None), car(500.0, 100.0, 50.0, 0.55, None)]);
            assert_eq!(out, vec![None, None]);
        }
        assert_eq!(tracker.tracks().count(), 0);
    }

    #[test]
    fn birth_needs_min_hits_in_a_row() {
        let config = TrackerConfig { min_hits: 4, ..TrackerConfig::default() };
        let mut tracker = Tracker::new(config);
        let det = car(300.0, 300.0, 60.0, 0.9, None);
        // Three hits, a miss: the tentative track is dropped and nothing is reported.
        for k in 0..3 {
            assert_eq!(tracker.update(k as f64 / FPS, &[det]), vec![None]);
        }
        assert_eq!(tracker.update(0.3, &[]), vec![]);
        let reported: Vec<bool> = (4..10).map(|k| tracker.update(k as f64 / FPS, &[det])[0].is_some()).collect();
        assert_eq!(reported, [false, false, false, true, true, true]);
        assert_eq!(tracker.tracks().map(|v| v.track_id).collect::<Vec<_>>(), [1]);
        // min_hits 1 reports at once.
        let mut tracker = Tracker::new(TrackerConfig { min_hits: 1, ..TrackerConfig::default() });
        assert_eq!(tracker.update(0.0, &[det])[0].map(|i| i.track_id), Some(1));
    }

    #[test]
    fn a_weak_detection_in_a_crop_keeps_a_tentative_track() {
        // Seen at 0.9, then at 0.45 (a crop's edge weakens it), then at 0.9 twice: on frames
        // that looked only at crops the weak one is no miss, and the track is confirmed on the
        // third strong hit; on whole frames it is dropped there and starts over.
        let run = |in_crops: bool, conf: &[f32]| {
            let mut tracker = Tracker::new(TrackerConfig::default());
            let mut reported = Vec::new();
            for (k, &c) in conf.iter().enumerate() {
                if in_crops {
                    tracker.next_frame_in_crops(CropFrame { follow_weak: true, sibling_classes: Vec::new() });
                }
                let out = tracker.update(k as f64 / FPS, &[car(300.0 + 8.0 * k as f32, 300.0, 60.0, c, None)]);
                reported.push(out[0].is_some());
            }
            reported
        };
        assert_eq!(run(true, &[0.9, 0.45, 0.9, 0.9]), [false, false, false, true]);
        assert_eq!(run(false, &[0.9, 0.45, 0.9, 0.9]), [false, false, false, false]);
        // Weak twice in a row: the object, not the crop; the track is dropped on the second.
        assert_eq!(run(true, &[0.9, 0.45, 0.45, 0.9, 0.9, 0.9]), [false, false, false, false, false, true]);
    }

    #[test]
    fn a_sibling_class_in_a_crop_keeps_a_confirmed_track() {
        // A car track seen five frames, then called a truck (class 7), strongly or weakly: on
        // a crop frame the track takes it; on a whole frame it is missed, and a person is
        // never taken.
        let run = |in_crops: bool, det: TrackInput| {
            let mut tracker = Tracker::new(TrackerConfig::default());
            for k in 0..5 {
                tracker.update(k as f64 / FPS, &[car(300.0 + 4.0 * k as f32, 300.0, 60.0, 0.9, None)]);
            }
            if in_crops {
                tracker.next_frame_in_crops(CropFrame { follow_weak: true, sibling_classes: vec![2, 5, 7] });
            }
            let out = tracker.update(0.5, &[det]);
            let track = tracker.tracks().next().map(|v| (v.track_id, v.class_id, v.misses));
            (out[0].map(|i| i.track_id), track)
        };
        let truck = |conf: f32| TrackInput { class_id: 7, ..car(320.0, 300.0, 60.0, conf, None) };
        assert_eq!(run(true, truck(0.9)), (Some(1), Some((1, 2, 0))));
        assert_eq!(run(true, truck(0.3)), (Some(1), Some((1, 2, 0))));
        assert_eq!(run(false, truck(0.9)), (None, Some((1, 2, 1))));
        let person = TrackInput { class_id: 0, ..truck(0.9) };
        assert_eq!(run(true, person), (None, Some((1, 2, 1))));
    }

    #[test]
    fn classes_are_not_mixed() {
        let mut tracker = Tracker::new(TrackerConfig::default());
        let car_det = car(300.0, 300.0, 60.0, 0.9, None);
        let person = TrackInput { class_id: 0, ..car_det };
        for k in 0..5 {
            tracker.update(k as f64 / FPS, &[car_det]);
        }
        let out = tracker.update(0.5, &[person]);
        assert_eq!(out, vec![None]);
        assert_eq!(tracker.tracks().next().map(|v| (v.class_id, v.misses)), Some((2, 1)));
    }

    #[test]
    fn bad_timestamps_and_values_do_not_poison_the_filters() {
        let mut tracker = Tracker::new(TrackerConfig::default());
        let times = [0.0, 0.1, 0.2, 0.2, 0.15, f64::NAN, 0.3, f64::INFINITY, 0.4, 0.5];
        for (k, &t) in times.iter().enumerate() {
            let mut dets = vec![car(300.0, 300.0, 60.0, 0.9, Some(if k % 3 == 0 { f32::NAN } else { 10.0 }))];
            dets.push(car(f32::NAN, 300.0, 60.0, 0.9, Some(10.0)));
            dets.push(TrackInput { bbox: BBox::new(0.0, 0.0, 0.0, 50.0), ..dets[0] });
            dets.push(TrackInput { confidence: f32::NAN, ..dets[0] });
            let out = tracker.update(t, &dets);
            assert_eq!(out[1..], [None, None, None]);
            if k >= 2 {
                let info = out[0].unwrap();
                assert_eq!(info.track_id, 1);
                assert!((info.distance_m.unwrap() - 10.0).abs() < 1e-3, "{info:?}");
                assert!(info.closing_speed_mps.unwrap().is_finite());
            }
        }
        let view = tracker.tracks().next().unwrap();
        assert!((view.bbox.height() - 60.0).abs() < 0.1, "{view:?}");
        tracker.reset();
        assert_eq!(tracker.tracks().count(), 0);
        let ids: Vec<_> = (0..3).map(|k| tracker.update(k as f64, &[car(300.0, 300.0, 60.0, 0.9, None)])[0]).collect();
        assert_eq!(ids[2].map(|i| i.track_id), Some(2));
    }

    #[test]
    fn config_validates_and_round_trips() {
        let config = TrackerConfig::default();
        config.validate().unwrap();
        let bad = [
            TrackerConfig { low_confidence: 0.7, ..config.clone() },
            TrackerConfig { match_iou: 0.0, ..config.clone() },
            TrackerConfig { min_hits: 0, ..config.clone() },
            TrackerConfig { max_age_s: f64::NAN, ..config.clone() },
            TrackerConfig { range_sigma_rel: -0.1, ..config.clone() },
            TrackerConfig { range_gate_sigma: -1.0, ..config.clone() },
            TrackerConfig { high_confidence: 1.5, ..config.clone() },
        ];
        for c in bad {
            assert!(matches!(c.validate(), Err(Error::Config(_))), "{c:?}");
        }
        let json = serde_json::to_string(&config).unwrap();
        assert_eq!(serde_json::from_str::<TrackerConfig>(&json).unwrap(), config);
        let partial: TrackerConfig = serde_json::from_str(r#"{"min_hits": 5}"#).unwrap();
        assert_eq!(partial.min_hits, 5);
        assert!(serde_json::from_str::<TrackerConfig>(r#"{"min_hit": 5}"#).is_err());
        assert_eq!(serde_json::to_string(&TtcSource::Fused).unwrap(), r#""fused""#);
    }
}
