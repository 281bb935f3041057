//! What runs on each frame of a video or stream.
//!
//! A video is not a pile of independent frames: between two looks at the scene, tracks carry
//! the objects. The [`Scheduler`] of a stream decides per frame whether the depth net runs and
//! where the detector looks ([`DetectPlan`]), and then tracks the frame's detections:
//!
//! - **Depth** every `depth_interval_ms`, and early (at least `early_depth_gap_ms` after the
//!   last) when the picture jumps or a confirmed track near enough to watch has no distance yet
//!   (something new came into view that its class's size cannot range); with `rerange_missed`,
//!   also once per pass on the cadence when a near track that pass did not range (the detector
//!   missed it on that frame) is seen again: a *re-ranging* pass, which ranges only such tracks
//!   and keeps the cadence, so that a missed frame does not double the track's carry. Between
//!   depth frames a detection's distance is its track's, carried by the box's scale (`K / h`,
//!   `K` the object's size constant from its measured distances) through the range filter, or
//!   by its class's size ([`crate::ranging::size`]) until one is measured, so every frame still
//!   has distances, closing speeds and times to collision.
//! - **Full-frame detection** every `keyframe_interval_ms`, on the first frame, when the
//!   picture jumps ([`ChangeDetector`]) and with every depth pass on the cadence, whose map
//!   then ranges the objects that crops leave out (an early pass moves the depth cadence; the
//!   keyframes follow it from the next pass on).
//! - **Between keyframes, detection only where it matters**: crops around the predicted boxes of
//!   tracks that are near (within `watch_range_m`; without a distance, by their size's near
//!   bound, or near where that is unknown) or closing with a time to collision under
//!   `watch_ttc_s`, padded by their uncertainty, each at the smallest scale (down to
//!   `min_crop_scale`) that keeps its object `crop_object_px` tall (two crops merge where one
//!   run over their union, at the larger scale, costs less than two); and of tentative tracks
//!   wherever they are, at full scale, for the `min_hits` frames that confirm them (a far object
//!   is then already confirmed when it comes near; with `follow_weak_tentatives`, a weak
//!   detection in a crop keeps such a track rather than dropping it);
//!   and the near components of the latest depth map (DARF's region, the thesis's method) that
//!   no track explains, nearest first, up to `unexplained_max_share` of the frame; on the frame
//!   after a full-frame pass, its near detections too weak to start a track (scoring between
//!   the tracker's `high_confidence` and `new_track_confidence`), which would otherwise wait
//!   for the next keyframe however near they came. On crop frames, with
//!   `sibling_classes_in_crops`, a car, truck or bus track takes a detection of another of the
//!   three where none of its own class matches. Far, slow
//!   tracks coast on their prediction until the next keyframe and are reported with
//!   `predicted: true`. Crops that would cost `max_crop_share` of a full-frame
//!   pass or more become one.
//!
//! [`ScheduleMode::EveryFrame`] runs depth and DARF-ROI detection on every frame (the method on
//! still images), and [`ScheduleMode::Interval`] is the plain baseline of video analytics: the
//! full-frame detector every `keyframe_interval_ms`, the tracker in between, no depth.
//!
//! ```
//! use darf_core::schedule::{ScheduleConfig, ScheduleMode};
//!
//! let config = darf_core::Config::from_toml_str("[schedule]\nmode = \"every-frame\"").unwrap();
//! assert_eq!(config.schedule.mode, ScheduleMode::EveryFrame);
//! assert_eq!(ScheduleConfig::default().mode, ScheduleMode::Adaptive);
//! ```

mod change;

use std::sync::Arc;

use image::RgbImage;
use serde::{Deserialize, Serialize};

pub use change::ChangeDetector;

use crate::ranging::camera::Camera;
use crate::ranging::size::SizeRanging;
use crate::darf::regions::merge_by_cost;
use crate::darf::Roi;
use crate::depth::DepthMap;
use crate::error::{Error, Result};
use crate::geometry::BBox;
use crate::output::{DetectPass, FrameResult};
use crate::roi::{Crop, CropPricing};
use crate::track::{CropFrame, Cut, TrackSighting, Tracker, TrackerConfig};

/// Cadences are met this much early, ms: frame timestamps jitter (a 10 fps video's steps are
/// 99.99 or 100.01 ms), and a pass due "every 100 ms" must not skip frames for it.
const CADENCE_SLACK_MS: f64 = 2.0;

/// The detector's classes of one kind that a crop confuses ([`ScheduleConfig::sibling_classes_in_crops`]):
/// COCO has no van, and YOLO calls one any of these.
pub const VEHICLE_CLASSES: [&str; 3] = ["car", "truck", "bus"];

/// How a stream's frames are scheduled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScheduleMode {
    /// Depth on a cadence, full frames on keyframes, crops of what matters in between.
    Adaptive,
    /// Depth and DARF-ROI detection on every frame.
    EveryFrame,
    /// The full-frame detector every `keyframe_interval_ms`, the tracker in between, no depth.
    Interval,
}

impl ScheduleMode {
    pub fn as_str(&self) -> &'static str {
        match self {
            ScheduleMode::Adaptive => "adaptive",
            ScheduleMode::EveryFrame => "every-frame",
            ScheduleMode::Interval => "interval",
        }
    }
}

impl std::str::FromStr for ScheduleMode {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        [ScheduleMode::Adaptive, ScheduleMode::EveryFrame, ScheduleMode::Interval]
            .into_iter()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| Error::Config(format!("unknown schedule `{s}` (known: adaptive, every-frame, interval)")))
    }
}

/// The `[schedule]` section: what runs on which frame of a video or stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScheduleConfig {
    pub mode: ScheduleMode,
    /// The depth net runs at least this often, ms.
    pub depth_interval_ms: f64,
    /// An early depth pass (a jump, a new object without distance, a near track the last
    /// pass missed) comes at least this long after the last, ms.
    pub early_depth_gap_ms: f64,
    /// The detector looks at the whole frame at least this often, ms, and with each depth pass
    /// on the cadence.
    pub keyframe_interval_ms: f64,
    /// Tracks nearer than this are looked for on every frame, m.
    pub watch_range_m: f32,
    /// Tracks closing with a time to collision under this are looked for on every frame, s.
    pub watch_ttc_s: f32,
    /// A track's crop is its predicted box grown by this fraction of its size on each side…
    pub crop_pad: f32,
    /// …or by this many sigmas of its predicted position, whichever is more.
    pub crop_sigmas: f32,
    /// A track's crop runs at a reduced scale where its object would still be this many
    /// network pixels tall (near objects are large); 0 keeps the full frame's scale. A crop
    /// merged with another runs at the larger of their scales, so crops merge only where that
    /// run costs less than one at each crop's own scale. Alone, YOLOv8n missed 31 of 78 near
    /// KITTI objects at 32 px, 4 at 48 and none at 64: at 32, crops left at their own scale
    /// found 83 % of the confident near detections every frame's pass made in the Dhaka clip
    /// (see the README).
    pub crop_object_px: f32,
    /// The least scale a crop runs at, relative to the full frame's.
    pub min_crop_scale: f32,
    /// What one more detector run costs, in frame pixels of crop at the full frame's scale: crops
    /// merge where one run over their union (at the larger of their scales) costs less than
    /// two. Measured on 2 cores, YOLOv8n costs about 0.8 ms a run plus 0.14 ms per thousand
    /// input pixels, so this is generous; 20 000 to 120 000 made no measurable difference on
    /// KITTI 0000.
    pub run_cost_px: f32,
    /// Crops costing this share of a full-frame pass or more run as one full-frame pass.
    pub max_crop_share: f32,
    /// Between depth frames, near components of the latest depth map that no track explains
    /// are looked at while they cover at most this share of the frame (nearest first).
    pub unexplained_max_share: f32,
    /// A picture change this many median absolute deviations above the recent median is a
    /// jump ([`ChangeDetector`]).
    pub jump_ratio: f32,
    /// …and at least this many grey levels above it.
    pub jump_floor: f32,
    /// A near track the last depth pass on the cadence did not range (the detector missed it on
    /// that frame) asks for a re-ranging pass when it is seen again, at most one per pass on
    /// the cadence, which ranges only such tracks: without it, one missed frame doubles the
    /// track's carry. Off by default: on KITTI 0000 it made distances better on five of six
    /// drives but kept fewer near objects on four (see the README).
    pub rerange_missed: bool,
    /// On a frame that looked only at crops, a tentative track that only a weak detection
    /// (under the tracker's `high_confidence`) matches follows it, once in a row, instead of
    /// being dropped: a crop's edge weakens detections the whole frame scores high, and a
    /// dropped track waits for the next keyframe to start over. On KITTI 0000 started 47–53
    /// this took near recall from 95.5 to 99.0 % of every frame's (see the README).
    pub follow_weak_tentatives: bool,
    /// On a frame that looked only at crops, a confirmed track that no detection of its own
    /// class matches takes one of another class of its kind ([`VEHICLE_CLASSES`]): in a crop
    /// the detector calls a van a car, a truck or a bus from frame to frame, where the whole
    /// frame's pass holds one, and the track was missed while a new one started on its box.
    /// On KITTI 0000 through a 1.33× lens this kept the van ahead behind a nearer cyclist, and
    /// near recall rose from 97.3 to 99.1 % of every frame's (see the README).
    pub sibling_classes_in_crops: bool,
    /// The depth net runs on its own thread beside the frames ([`crate::stream`]), so that a
    /// pass does not hold up the frames behind it; its map comes in a frame or so later, which
    /// on KITTI 0000 costs 0.6 points of distance error (see the README).
    pub depth_async: bool,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        ScheduleConfig {
            mode: ScheduleMode::Adaptive,
            depth_interval_ms: 800.0,
            early_depth_gap_ms: 150.0,
            keyframe_interval_ms: 800.0,
            watch_range_m: 30.0,
            watch_ttc_s: 4.0,
            crop_pad: 0.25,
            crop_sigmas: 3.0,
            crop_object_px: 48.0,
            min_crop_scale: 0.3,
            run_cost_px: 60_000.0,
            max_crop_share: 0.8,
            unexplained_max_share: 0.1,
            jump_ratio: 8.0,
            jump_floor: 6.0,
            rerange_missed: false,
            follow_weak_tentatives: true,
            sibling_classes_in_crops: true,
            depth_async: false,
        }
    }
}

impl ScheduleConfig {
    /// Checks ranges, and that a coasting track outlives the gap between keyframes.
    pub fn validate(&self, tracker: &TrackerConfig) -> Result<()> {
        let err = |m: String| Err(Error::Config(m));
        for (name, v) in [
            ("depth_interval_ms", self.depth_interval_ms),
            ("keyframe_interval_ms", self.keyframe_interval_ms),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return err(format!("schedule.{name} must be positive, got {v}"));
            }
        }
        if !(self.early_depth_gap_ms.is_finite() && self.early_depth_gap_ms >= 0.0) {
            return err(format!("schedule.early_depth_gap_ms must not be negative, got {}", self.early_depth_gap_ms));
        }
        for (name, v) in [
            ("watch_range_m", self.watch_range_m),
            ("watch_ttc_s", self.watch_ttc_s),
            ("crop_pad", self.crop_pad),
            ("crop_sigmas", self.crop_sigmas),
            ("crop_object_px", self.crop_object_px),
            ("run_cost_px", self.run_cost_px),
            ("unexplained_max_share", self.unexplained_max_share),
            ("jump_ratio", self.jump_ratio),
            ("jump_floor", self.jump_floor),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return err(format!("schedule.{name} must be finite and not negative, got {v}"));
            }
        }
        if !(self.min_crop_scale > 0.0 && self.min_crop_scale <= 1.0) {
            return err(format!("schedule.min_crop_scale must be in (0, 1], got {}", self.min_crop_scale));
        }
        if !(self.max_crop_share > 0.0 && self.max_crop_share <= 1.0) {
            return err(format!("schedule.max_crop_share must be in (0, 1], got {}", self.max_crop_share));
        }
        if self.mode != ScheduleMode::EveryFrame && self.keyframe_interval_ms >= tracker.max_age_s * 1e3 {
            return err(format!(
                "schedule.keyframe_interval_ms ({}) must be shorter than tracker.max_age_s ({} s): tracks coasting between keyframes would die before the next one",
                self.keyframe_interval_ms, tracker.max_age_s
            ));
        }
        Ok(())
    }
}

/// Where the detector looks on one frame.
#[derive(Debug, Clone, PartialEq)]
pub enum DetectPlan {
    /// The whole frame.
    Full,
    /// DARF's near region of this frame's depth, as the method does on still images.
    Darf,
    /// These crops, in frame pixels, each at its own scale.
    Crops(Vec<Crop>),
    /// Nowhere.
    None,
}

/// Frames by what ran on them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ScheduleCounts {
    pub frames: u64,
    pub depth: u64,
    pub detect_full: u64,
    pub detect_roi: u64,
    pub detect_none: u64,
    /// Frames the change test called a jump.
    pub jumps: u64,
}

impl ScheduleCounts {
    /// What ran since `earlier`, a count taken before on the same stream.
    pub fn since(self, earlier: ScheduleCounts) -> ScheduleCounts {
        ScheduleCounts {
            frames: self.frames.saturating_sub(earlier.frames),
            depth: self.depth.saturating_sub(earlier.depth),
            detect_full: self.detect_full.saturating_sub(earlier.detect_full),
            detect_roi: self.detect_roi.saturating_sub(earlier.detect_roi),
            detect_none: self.detect_none.saturating_sub(earlier.detect_none),
            jumps: self.jumps.saturating_sub(earlier.jumps),
        }
    }
}

/// A DARF component of the latest depth map, with its nearest depth value's nearness.
#[derive(Debug, Clone, Copy)]
struct NearComponent {
    bbox: BBox,
    /// Nearness (1 = the map's nearest) of the component's nearest pixel, to look at the
    /// nearest first.
    nearness: f32,
}

/// The schedule of one stream: its tracker, the time of each pass, and the latest near region.
#[derive(Debug, Clone)]
pub struct Scheduler {
    config: ScheduleConfig,
    tracker: Tracker,
    /// Track at all (`tracker.enabled`); without tracks nothing can be skipped.
    tracking: bool,
    change: ChangeDetector,
    /// The last depth pass's time (the early gap counts from it), and the last one's that
    /// kept the cadence (every pass but a re-ranging one).
    last_depth_s: Option<f64>,
    cadence_s: Option<f64>,
    last_full_s: Option<f64>,
    near: Vec<NearComponent>,
    /// Near detections of the last full-frame pass that were too weak to start a track (but
    /// strong enough to match one): looked at once more on the next frame.
    weak: Vec<BBox>,
    /// The latest depth map, for drawing frames that have none of their own.
    depth: Option<Arc<DepthMap>>,
    jump: bool,
    wants_depth: bool,
    /// A near track the last pass on the cadence did not range has been seen: one more pass,
    /// for such tracks only ([`Scheduler::missed_by_depth`]).
    wants_rerange: bool,
    /// …and has asked since that pass (once per pass).
    reranged: bool,
    /// This frame's depth pass is a re-ranging one.
    rerange_pass: bool,
    /// This frame's depth pass is on the cadence: the full-frame detector runs with it.
    cadence_pass: bool,
    /// A depth pass computing beside the frames ([`depth_sent`](Self::depth_sent)).
    late: Option<LateDepth>,
    /// The time of the last frame finished, s.
    last_t: Option<f64>,
    counts: ScheduleCounts,
    /// Ranges tracks without a distance by their class's size ([`Self::plan_detect`]).
    size: Option<SizeRanging>,
}

/// What a frame saw, for ranging against its depth map when that comes in later.
#[derive(Debug, Clone, Default)]
pub struct Sightings {
    /// Every detection of the frame, by class name and box (ranged together, as ranging the
    /// frame would: the road fit leaves them all out).
    pub objects: Vec<(String, BBox)>,
    /// The tracks it matched; each one's box is among `objects`.
    pub tracks: Vec<TrackSighting>,
}

/// A depth pass of an earlier frame, on its way.
#[derive(Debug, Clone)]
struct LateDepth {
    /// The frame's time, s.
    t: f64,
    /// What its frame saw, kept when it finished, to range against the map.
    sightings: Option<Sightings>,
    /// The picture jumped since: the map is of another scene.
    stale: bool,
    /// A re-ranging pass: it ranges only the tracks without a distance measured since this
    /// time, s.
    unranged_since: Option<f64>,
}

impl Scheduler {
    /// A stream's schedule. Without tracking (`tracker.enabled = false`) every frame gets the
    /// every-frame treatment: nothing would carry the objects between looks.
    pub fn new(config: &ScheduleConfig, tracker: &TrackerConfig) -> Self {
        let mut config = config.clone();
        if !tracker.enabled {
            config.mode = ScheduleMode::EveryFrame;
        }
        Scheduler {
            change: ChangeDetector::new(config.jump_ratio, config.jump_floor),
            config,
            tracker: Tracker::new(tracker.clone()),
            tracking: tracker.enabled,
            last_depth_s: None,
            cadence_s: None,
            last_full_s: None,
            near: Vec::new(),
            weak: Vec::new(),
            depth: None,
            jump: false,
            wants_depth: false,
            wants_rerange: false,
            reranged: false,
            rerange_pass: false,
            cadence_pass: false,
            late: None,
            last_t: None,
            counts: ScheduleCounts::default(),
            size: None,
        }
    }

    pub fn mode(&self) -> ScheduleMode {
        self.config.mode
    }

    pub fn counts(&self) -> ScheduleCounts {
        self.counts
    }

    pub fn tracker(&self) -> &Tracker {
        &self.tracker
    }

    /// Refuses a frame whose time `t` (s) is not finite or does not come after the last
    /// frame's: speeds and times to collision are per second, and a step of zero or less would
    /// invent them. The frame gets an error; the stream goes on from the last good frame.
    fn check_time(&self, t: f64, source: &str) -> Result<()> {
        let detail = match self.last_t {
            _ if !t.is_finite() => format!("timestamp {t} is not a number"),
            Some(last) if t <= last => {
                format!("timestamp {:.3} ms does not come after the previous frame's {:.3} ms", t * 1e3, last * 1e3)
            }
            _ => return Ok(()),
        };
        Err(Error::Timestamp { source_name: source.to_owned(), detail })
    }

    /// First step of every frame, at `t` seconds: whether the depth net runs on it. A frame
    /// whose time does not come after the last one's is refused here, before it changes
    /// anything (`source` names it in the error).
    pub fn wants_depth(&mut self, t: f64, frame: &RgbImage, source: &str) -> Result<bool> {
        self.check_time(t, source)?;
        let since = |last: Option<f64>| last.map_or(f64::INFINITY, |l| (t - l) * 1e3);
        let depth = match self.config.mode {
            ScheduleMode::EveryFrame => true,
            ScheduleMode::Interval => false,
            ScheduleMode::Adaptive => {
                self.rerange_pass = false;
                self.cadence_pass = false;
                self.jump = self.change.update(frame).1;
                self.counts.jumps += u64::from(self.jump);
                if let Some(late) = &mut self.late {
                    // One pass at a time; after a jump the one on its way is of another scene.
                    late.stale |= self.jump;
                    self.wants_depth |= self.jump;
                    return Ok(false);
                }
                let gap = since(self.last_depth_s) >= self.config.early_depth_gap_ms;
                let due = since(self.cadence_s) >= self.config.depth_interval_ms - CADENCE_SLACK_MS;
                let early = (self.jump || self.wants_depth) && gap;
                if due || early {
                    self.cadence_s = Some(t);
                    self.reranged = false;
                }
                // A re-ranging pass keeps the cadence: the tracks it ranges missed their pass.
                self.rerange_pass = self.wants_rerange && gap && !due && !early;
                self.cadence_pass = due;
                due || early || self.rerange_pass
            }
        };
        if depth {
            self.last_depth_s = Some(t);
            self.wants_depth = false;
            self.wants_rerange = false;
        }
        Ok(depth)
    }

    /// The depth pass [`wants_depth`](Self::wants_depth) asked for at `t` runs beside the
    /// frames: this frame's matched tracks are kept to range against its map, which comes in
    /// on a later frame ([`ScheduledDepth::Earlier`](crate::pipeline::ScheduledDepth::Earlier)). No other
    /// pass is asked for until it has come in ([`depth_arrived`](Self::depth_arrived)).
    pub fn depth_sent(&mut self, t: f64) {
        let unranged_since = self.cadence_s.filter(|_| self.rerange_pass);
        self.late = Some(LateDepth { t, sightings: None, stale: false, unranged_since });
    }

    /// The pass sent at `t` is in: the tracks its frame matched, to range against its map, or
    /// `None` where the map is of no use (the picture jumped since, or the stream restarted).
    pub fn depth_arrived(&mut self, t: f64) -> Option<Sightings> {
        let late = self.late.take().filter(|l| l.t == t && !l.stale)?;
        // The map ranges the tracks that asked for it; the next frames ask again if need be.
        self.wants_depth = false;
        let mut sightings = late.sightings.unwrap_or_default();
        if let Some(since) = late.unranged_since {
            sightings.tracks.retain(|s| !self.tracker.ranged_since(s, since));
        }
        Some(sightings)
    }

    /// A distance ranged late for a sighting ([`Tracker::add_sighting_distance`]).
    pub fn add_sighting_distance(&mut self, sighting: &TrackSighting, distance_m: f32, centre_offset_m: f32, cut: Cut) {
        self.tracker.add_sighting_distance(sighting, distance_m, centre_offset_m, cut);
    }

    /// The latest depth map.
    pub fn depth(&self) -> Option<&Arc<DepthMap>> {
        self.depth.as_ref()
    }

    /// Takes a fresh depth map and its near region (DARF's ROI), kept to look at what no
    /// track explains until the next depth frame.
    pub fn set_depth(&mut self, depth: Arc<DepthMap>, roi: &Roi) {
        let scale = depth.nearness_scale();
        self.near = roi
            .boxes
            .iter()
            .map(|b| {
                let (x0, y0, x1, y1) = b.pixel_range(depth.width, depth.height);
                let mut nearest = 0.0f32;
                // A coarse scan is enough to order components.
                for y in (y0..y1).step_by(4) {
                    for x in (x0..x1).step_by(4) {
                        nearest = nearest.max(scale.apply(depth.at(x, y)));
                    }
                }
                NearComponent { bbox: *b, nearness: nearest }
            })
            .collect();
        self.depth = Some(depth);
    }

    /// Second step: where the detector looks; `pricing` weighs crops against a full-frame pass,
    /// and `size` ranges the tracks that have no distance yet, so that a new object far away
    /// is not watched as if it were near.
    pub fn plan_detect(&mut self, t: f64, pricing: &CropPricing, size: Option<SizeRanging>) -> DetectPlan {
        self.size = size;
        let plan = self.plan(t, pricing);
        if plan == DetectPlan::Full {
            self.last_full_s = Some(t);
        }
        plan
    }

    fn plan(&mut self, t: f64, pricing: &CropPricing) -> DetectPlan {
        let (w, h) = pricing.frame_size();
        let keyframe_due =
            self.last_full_s.is_none_or(|l| t < l || (t - l) * 1e3 >= self.config.keyframe_interval_ms - CADENCE_SLACK_MS);
        match self.config.mode {
            ScheduleMode::EveryFrame => return DetectPlan::Darf,
            ScheduleMode::Interval => return if keyframe_due { DetectPlan::Full } else { DetectPlan::None },
            // A depth pass on the cadence ranges every object, the far ones too, which crops
            // leave out. An early pass moves the depth cadence off the keyframes'; the next
            // pass on it brings the two back together.
            ScheduleMode::Adaptive if keyframe_due || self.jump || self.cadence_pass => return DetectPlan::Full,
            ScheduleMode::Adaptive => {}
        }
        let c = &self.config;
        let base = pricing.frame_scale();
        // A track's object is seen well at `crop_object_px`: its crop may run smaller.
        let scale_for = |object_h: f32| {
            if c.crop_object_px <= 0.0 || object_h.is_nan() || object_h <= 0.0 {
                return 1.0;
            }
            (c.crop_object_px / (object_h * base)).clamp(c.min_crop_scale, 1.0)
        };
        let mut crops: Vec<Crop> = Vec::new();
        for p in self.tracker.predict(t) {
            let near = self.may_be_near(p.distance_m, p.class_id, &p.bbox, h);
            let closing = p.ttc_s.is_some_and(|ttc| ttc <= c.watch_ttc_s);
            // A tentative track, near or far, is confirmed only by `min_hits` frames in a row:
            // left to the next keyframe it would start over there, and a far object coming
            // near would be reported only two frames after it came within the watch range.
            let tentative = p.track_id.is_none();
            if near || closing || tentative {
                let pad = |side: f32| (c.crop_pad * side).max(c.crop_sigmas * p.sigma_px);
                let b = p.bbox;
                let (px, py) = (pad(b.width()), pad(b.height()));
                let bbox = b.padded(px, py).clamp(w as f32, h as f32);
                // A tentative track is confirmed only by confident detections: full scale.
                let scale = if tentative { 1.0 } else { scale_for(b.height()) };
                crops.push(Crop { bbox, scale });
            }
        }
        for b in self.weak.drain(..) {
            let bbox = b.padded(c.crop_pad * b.width(), c.crop_pad * b.height()).clamp(w as f32, h as f32);
            if !crops.iter().any(|c| c.bbox.intersection(&bbox) >= 0.5 * bbox.area()) {
                crops.push(Crop { bbox, scale: 1.0 });
            }
        }
        let frame_area = w as f32 * h as f32;
        // Near components of the latest depth map that no track explains, nearest first,
        // within the budget: something new may have come close.
        let mut unexplained: Vec<&NearComponent> = self
            .near
            .iter()
            .filter(|n| {
                let covered: f32 = crops.iter().map(|c| c.bbox.intersection(&n.bbox)).sum();
                covered < 0.5 * n.bbox.area()
            })
            .collect();
        unexplained.sort_by(|a, b| b.nearness.total_cmp(&a.nearness));
        let mut budget = c.unexplained_max_share * frame_area;
        for n in unexplained {
            if n.bbox.area() <= budget {
                budget -= n.bbox.area();
                crops.push(Crop { bbox: n.bbox, scale: 1.0 });
            }
        }
        crops.retain(|c| c.bbox.width() >= 2.0 && c.bbox.height() >= 2.0);
        if crops.is_empty() {
            return DetectPlan::None;
        }
        // A merged crop runs at the larger scale of the two, so neither object is seen worse.
        let join = |a: Crop, b: Crop| Crop { bbox: a.bbox.union(&b.bbox), scale: a.scale.max(b.scale) };
        // At the larger scale, a union can cost more than both crops at their own: a near car's
        // small-scale crop is not run at full scale for the sake of a far object beside it.
        let price = |c: &Crop| pricing.crop_at(&c.bbox, c.scale);
        let run_px = f64::from(c.run_cost_px * base * base);
        let crops = merge_by_cost(crops, |c| c.bbox, |c| price(c) as f64, join, run_px);
        let cost: u64 = crops.iter().map(price).sum();
        tracing::debug!(?crops, cost, full = pricing.full(), "crops");
        if cost as f64 >= f64::from(c.max_crop_share) * pricing.full() as f64 {
            DetectPlan::Full
        } else {
            DetectPlan::Crops(crops)
        }
    }

    /// Last step: counts what ran (`result.ran`), tracks the frame's detections (searched where
    /// `searched` is) and appends the coasting tracks; `frame` is the picture the detections
    /// are of, whose objects the adaptive schedule aligns to carry their distances. A
    /// confirmed track still without a distance asks for an early depth pass.
    pub fn finish(&mut self, result: &mut FrameResult, t: f64, searched: &Roi, class_names: &[String], camera: Option<&Camera>, frame: &RgbImage) {
        self.last_t = Some(t);
        let ran = result.ran;
        let c = &mut self.counts;
        c.frames += 1;
        c.depth += u64::from(ran.depth);
        match ran.detect {
            DetectPass::Full => c.detect_full += 1,
            DetectPass::Roi => c.detect_roi += 1,
            DetectPass::None => c.detect_none += 1,
        }
        if !self.tracking {
            return;
        }
        // Every frame looks at all DARF keeps, as on still images: a track it misses is missed.
        let full = ran.detect == DetectPass::Full || self.config.mode == ScheduleMode::EveryFrame;
        if let Some(since) = self.cadence_s.filter(|_| self.rerange_pass && ran.depth && ran.depth_frame.is_none()) {
            self.tracker.range_only_unranged_since(since);
        }
        if ran.detect == DetectPass::Roi && self.config.mode == ScheduleMode::Adaptive {
            let sibling_classes = if self.config.sibling_classes_in_crops {
                let kind: Vec<usize> =
                    class_names.iter().enumerate().filter(|(_, n)| VEHICLE_CLASSES.contains(&n.as_str())).map(|(i, _)| i).collect();
                if kind.len() > 1 { kind } else { Vec::new() }
            } else {
                Vec::new()
            };
            self.tracker.next_frame_in_crops(CropFrame { follow_weak: self.config.follow_weak_tentatives, sibling_classes });
        }
        self.tracker.track_result_searched(
            result,
            t,
            |b| {
                let (cx, cy) = b.centre();
                full || searched.contains(cx, cy)
            },
            class_names,
            camera,
            self.size.as_ref(),
            // Only the adaptive schedule carries distances between depth frames.
            (self.config.mode == ScheduleMode::Adaptive).then_some(frame),
        );
        if self.config.mode == ScheduleMode::Adaptive {
            let frame_h = result.height;
            let tracker = self.tracker.config();
            let weak = (tracker.high_confidence, tracker.new_track_confidence);
            self.weak = if ran.detect == DetectPass::Full {
                result
                    .detections
                    .iter()
                    .filter(|d| d.track_id.is_none() && !d.predicted && d.confidence >= weak.0 && d.confidence < weak.1)
                    .filter(|d| self.may_be_near(None, d.class_id, &d.bbox, frame_h))
                    .map(|d| d.bbox)
                    .collect()
            } else {
                Vec::new()
            };
            self.wants_depth |= result.detections.iter().any(|d| {
                d.track_id.is_some() && !d.predicted && d.distance_m.is_none() && self.may_be_near(None, d.class_id, &d.bbox, frame_h)
            });
            if self.config.rerange_missed && !self.reranged && self.late.is_none() && self.missed_by_depth(result) {
                self.wants_rerange = true;
                self.reranged = true;
            }
        }
        if let Some(late) = self.late.as_mut().filter(|l| l.t == t && l.sightings.is_none()) {
            let objects = result.detections.iter().filter(|d| !d.predicted).map(|d| (d.class.clone(), d.bbox)).collect();
            late.sightings = Some(Sightings { objects, tracks: self.tracker.sightings() });
        }
    }

    /// Whether a near track seen on this frame has no distance from the last depth pass on the
    /// cadence, though it had one before: the detector missed it on that pass's frame (a weak
    /// or hidden box), or its box gave no distance. Its size constant would carry it until the
    /// pass after next, drifting by the constant's error, so it asks for one more pass, which
    /// ranges only such tracks (the others keep their one reading per interval).
    fn missed_by_depth(&self, result: &FrameResult) -> bool {
        let Some(cadence) = self.cadence_s else { return false };
        let missed = self.tracker.unranged_since(cadence);
        result.detections.iter().any(|d| {
            !d.predicted
                && d.track_id.is_some_and(|id| missed.contains(&id))
                && self.may_be_near(d.distance_m, d.class_id, &d.bbox, result.height)
        })
    }

    /// The nearest an object plausibly is: its track's `distance_m`, else the size method's
    /// near bound for its box; `None` where neither is known (it may be near).
    fn near_bound(&self, distance_m: Option<f32>, class_id: usize, bbox: &BBox, frame_h: u32) -> Option<f32> {
        distance_m.or_else(|| self.size.as_ref()?.near_bound(class_id, bbox, frame_h))
    }

    /// Whether an object may be within `watch_range_m` by [`near_bound`](Self::near_bound).
    fn may_be_near(&self, distance_m: Option<f32>, class_id: usize, bbox: &BBox, frame_h: u32) -> bool {
        self.near_bound(distance_m, class_id, bbox, frame_h).is_none_or(|z| z <= self.config.watch_range_m)
    }

    /// Starts the stream afresh (ids go on, see [`Tracker::reset`]).
    pub fn reset(&mut self) {
        self.tracker.reset();
        self.change.reset();
        self.last_depth_s = None;
        self.cadence_s = None;
        self.last_full_s = None;
        self.near.clear();
        self.weak.clear();
        self.depth = None;
        self.jump = false;
        self.wants_depth = false;
        self.wants_rerange = false;
        self.reranged = false;
        self.rerange_pass = false;
        self.cadence_pass = false;
        self.late = None;
        self.last_t = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detect::InputShape;
    use crate::output::{Ran, RangedDetection};
    use crate::ranging::selfcal::default_height_priors;

    const W: u32 = 1242;
    const H: u32 = 375;

    /// A car first seen on a keyframe beyond the watch range is looked at on the frames after
    /// it, where its tentative track is confirmed, and not once it is.
    #[test]
    fn a_far_new_object_is_looked_at_until_its_track_is_confirmed() {
        let names: Vec<String> = ["person", "bicycle", "car"].iter().map(|s| s.to_string()).collect();
        let size = SizeRanging::new(721.5, &default_height_priors(), &names);
        let pricing = CropPricing::new(InputShape::Dynamic { stride: 32 }, W, H, 640);
        // 20 px tall: about 54 m by a car's height, over 40 m even two sigmas nearer.
        let b = BBox::new(600.0, 170.0, 636.0, 190.0);
        assert!(size.near_bound(2, &b, H).is_some_and(|z| z > 40.0));
        let config = ScheduleConfig::default();
        let tracker = TrackerConfig::default();
        let mut s = Scheduler::new(&config, &tracker);
        let picture = RgbImage::new(W, H);
        let (cx, cy) = b.centre();
        let mut ids = Vec::new();
        for (i, t) in [0.0, 0.1, 0.2, 0.3].into_iter().enumerate() {
            s.wants_depth(t, &picture, "test").unwrap();
            let plan = s.plan_detect(t, &pricing, Some(size.clone()));
            let detect = match &plan {
                DetectPlan::Full => DetectPass::Full,
                DetectPlan::Crops(crops) => {
                    // Looked at while tentative (frames 1 and 2), left to coast once confirmed.
                    let looked = crops.iter().any(|c| (c.bbox.x1..c.bbox.x2).contains(&cx) && (c.bbox.y1..c.bbox.y2).contains(&cy));
                    assert_eq!(looked, i < 3, "frame {i}: {crops:?}");
                    DetectPass::Roi
                }
                DetectPlan::None => {
                    assert_eq!(i, 3, "frame {i}: the tentative track was not looked at");
                    DetectPass::None
                }
                DetectPlan::Darf => unreachable!("the adaptive schedule plans no DARF pass"),
            };
            assert_eq!(detect == DetectPass::Full, i == 0, "frame {i}: {plan:?}");
            let detections = if detect == DetectPass::None { Vec::new() } else { vec![RangedDetection::car(b, 0.8)] };
            // Where the detector looked: a track there that it did not see is missed.
            let searched = match plan {
                DetectPlan::Crops(crops) => Roi::from_boxes(crops.iter().map(|c| c.bbox).collect(), W, H),
                DetectPlan::None => Roi::from_boxes(Vec::new(), W, H),
                _ => Roi::full(W, H),
            };
            let mut result = FrameResult::with_detections(W, H, t * 1e3, detections);
            result.ran = Ran { depth: false, depth_frame: None, detect };
            s.finish(&mut result, t, &searched, &names, None, &picture);
            ids.push(result.detections.first().and_then(|d| d.track_id));
        }
        assert!(ids[..2].iter().all(Option::is_none) && ids[2].is_some() && ids[3] == ids[2], "{ids:?}");
    }

    /// A depth pass on the cadence comes with a full-frame pass, so that it ranges the objects
    /// that crops leave out; after an early pass moved the depth cadence, the keyframes follow.
    #[test]
    fn a_depth_pass_on_the_cadence_detects_the_whole_frame() {
        let names: Vec<String> = ["person", "bicycle", "car"].iter().map(|s| s.to_string()).collect();
        let pricing = CropPricing::new(InputShape::Dynamic { stride: 32 }, W, H, 640);
        let car = BBox::new(500.0, 150.0, 700.0, 280.0);
        let picture = RgbImage::new(W, H);
        let mut s = Scheduler::new(&ScheduleConfig::default(), &TrackerConfig::default());
        let (mut depth_frames, mut full_frames) = (Vec::new(), Vec::new());
        for i in 0..26 {
            let t = i as f64 * 0.1;
            let depth = s.wants_depth(t, &picture, "test").unwrap();
            let detect = match s.plan_detect(t, &pricing, None) {
                DetectPlan::Full => DetectPass::Full,
                DetectPlan::Crops(_) => DetectPass::Roi,
                _ => DetectPass::None,
            };
            depth_frames.extend(depth.then_some(i));
            full_frames.extend((detect == DetectPass::Full).then_some(i));
            // The first depth map gives the car no distance: once confirmed (frame 2) it asks
            // for an early pass, which ranges it on frame 3.
            let mut det = RangedDetection::car(car, 0.9);
            det.distance_raw_m = (depth && i > 0).then_some(12.0);
            let mut result = FrameResult::with_detections(W, H, t * 1e3, vec![det]);
            result.ran = Ran { depth, depth_frame: None, detect };
            s.finish(&mut result, t, &Roi::full(W, H), &names, None, &picture);
        }
        assert_eq!(depth_frames, vec![0, 3, 11, 19]);
        assert_eq!(full_frames, vec![0, 8, 11, 19], "keyframes every 800 ms, and on each depth pass on the cadence");
    }

    /// A near car the detector misses on a depth frame asks for another depth pass as soon as
    /// it is seen again, once per pass on the cadence, which the extra pass keeps; a car the
    /// missed pass ranged keeps its reading then.
    #[test]
    fn a_near_track_missed_by_a_depth_pass_asks_for_another() {
        let names: Vec<String> = ["person", "bicycle", "car"].iter().map(|s| s.to_string()).collect();
        let pricing = CropPricing::new(InputShape::Dynamic { stride: 32 }, W, H, 640);
        let (a, b) = (BBox::new(500.0, 150.0, 700.0, 280.0), BBox::new(100.0, 150.0, 300.0, 280.0));
        let picture = RgbImage::new(W, H);
        // Frames 0 to 20 at 10 fps; car `a` is missed on the frames in `missed`, car `b` is seen
        // on all, ranged at 12 m but on frame 10 at 13.5 m. Returns the frames the depth net ran
        // on and car b's distance on frame 10.
        let run = |missed: &[usize]| {
            let config = ScheduleConfig { rerange_missed: true, ..ScheduleConfig::default() };
            let mut s = Scheduler::new(&config, &TrackerConfig::default());
            let (mut depth_frames, mut b_on_10) = (Vec::new(), None);
            for i in 0..21 {
                let t = i as f64 * 0.1;
                let depth = s.wants_depth(t, &picture, "test").unwrap();
                if depth {
                    depth_frames.push(i);
                }
                let detect = match s.plan_detect(t, &pricing, None) {
                    DetectPlan::Full => DetectPass::Full,
                    DetectPlan::Crops(_) => DetectPass::Roi,
                    _ => DetectPass::None,
                };
                let mut car_b = RangedDetection::car(b, 0.9);
                car_b.distance_raw_m = depth.then_some(if i == 10 { 13.5 } else { 12.0 });
                let mut detections = vec![car_b];
                if !missed.contains(&i) {
                    let mut car_a = RangedDetection::car(a, 0.9);
                    car_a.distance_raw_m = depth.then_some(12.0);
                    detections.push(car_a);
                }
                let mut result = FrameResult::with_detections(W, H, t * 1e3, detections);
                result.ran = Ran { depth, depth_frame: None, detect };
                s.finish(&mut result, t, &Roi::full(W, H), &names, None, &picture);
                if i == 10 {
                    b_on_10 = result.detections[0].distance_m;
                }
            }
            (depth_frames, b_on_10)
        };
        let (depth, b_on_10) = run(&[]);
        assert_eq!(depth, vec![0, 8, 16]);
        assert!(b_on_10.is_some_and(|z| (z - 12.0).abs() < 0.2), "{b_on_10:?}");
        // Missed on frame 8 and seen on 9: a pass on 10 (the early gap after 8 allows it), and
        // the cadence goes on from 8. Car b, ranged on 8, keeps to 12 m on 10.
        let (depth, b_on_10) = run(&[8]);
        assert_eq!(depth, vec![0, 8, 10, 16]);
        assert!(b_on_10.is_some_and(|z| (z - 12.0).abs() < 0.2), "{b_on_10:?}");
        // Missed again on 10: no second ask before the next pass on the cadence.
        assert_eq!(run(&[8, 10]).0, vec![0, 8, 10, 16]);
        // Seen only from 11 on: it still asks.
        assert_eq!(run(&[8, 9, 10]).0, vec![0, 8, 12, 16]);
    }
}
