//! Multi-object tracking accuracy on KITTI tracking ground truth: CLEAR-MOT (MOTA, ID switches,
//! fragmentations), IDF1, and how well each track's distance and closing speed match the labels.
//!
//! The evaluation is pure: the caller runs its tracker over a sequence and hands in one
//! [`TrackedFrame`] per frame it processed (an empty one where it saw nothing), with the frame's
//! own timestamp; only those frames are scored, so a run over the first N frames is scored on
//! those N.
//!
//! **Classes.** A prediction may match a label of a compatible class ([`class_compatible`]): the
//! single-frame evaluation's map ([`kitti_classes_for`]: car→Car/Van, truck/bus→Truck,
//! person→Pedestrian, bicycle/motorcycle→Cyclist) plus truck→Van (COCO detectors call vans either),
//! person→Person_sitting, and person→Cyclist (a COCO detector sees the rider and the bicycle
//! apart; KITTI's one box holds both, and either may track it). Predictions of classes with no
//! KITTI counterpart (traffic light, dog, …) are left out altogether.
//!
//! **Ignored, neither counted nor missed** (in the spirit of KITTI's devkit, whose thresholds are
//! the defaults of [`TrackingEvalOptions`]):
//! - labels shorter than 25 px, truncated above 0, or occluded above 2 (3 = unknown), and labels of
//!   classes no detector class maps to (Tram, Misc): not ground truth; a prediction left over on
//!   one (IoU ≥ 0.5, compatible class) is not a false positive;
//! - left-over predictions with half their area or more inside a `DontCare` region, or shorter
//!   than 25 px, and left-over person/bicycle/motorcycle predictions half inside a Cyclist's box
//!   (the other half of a cyclist).
//!
//! **Matching.** Per frame, a ground-truth object keeps the prediction it was last matched to
//! while their IoU stays ≥ 0.5 (the CLEAR-MOT rule, which keeps a brief overlap from stealing an
//! established track); the rest are matched by an optimal assignment (Hungarian) that maximises
//! the number of pairs with IoU ≥ 0.5, then their total IoU. Ignored labels take part in that
//! assignment, as in the devkit, and a prediction assigned to one is ignored: a car in front of
//! an occluded one is not scored as the occluded car because its box happens to overlap that
//! label by half while the car's own label is ignored (truncated, say). An ID switch is a matched object whose
//! prediction's id differs from the one it was last matched to (also across a gap); a
//! fragmentation is a tracked stretch of an object interrupted by misses and later resumed.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt;

use serde::{Deserialize, Serialize};

use crate::geometry::BBox;
use super::kitti::{kitti_classes_for, TrackLabel};
use crate::output::FrameResult;
use crate::stats::median;
use super::gap::{gap_interval, GapInterval};
use crate::track::assign::assign_weights as assign;

/// One tracked object of one frame, as the tracker reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackedObject {
    pub track_id: u64,
    /// The detector's class name: `car`, `person`, `truck`, …
    pub class: String,
    pub bbox: BBox,
    /// The frame's own distance estimate, metres.
    pub distance_raw_m: Option<f32>,
    /// The track's smoothed distance, metres.
    pub distance_m: Option<f32>,
    /// Rate at which the distance shrinks (positive when approaching), m/s.
    pub closing_speed_mps: Option<f32>,
}

/// The tracker's output for one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackedFrame {
    /// The frame index the labels use (the video's frame number from 0).
    pub frame: u64,
    /// The frame's timestamp, seconds (any origin): the ground-truth speeds are differentiated
    /// over these, so they are the times the tracker itself saw.
    pub timestamp_s: f64,
    pub objects: Vec<TrackedObject>,
}

impl TrackedFrame {
    /// The tracked detections of a frame's result (those with a track id), at `timestamp_s`.
    pub fn from_result(result: &FrameResult, timestamp_s: f64) -> Self {
        let objects = result
            .detections
            .iter()
            .filter_map(|d| {
                Some(TrackedObject {
                    track_id: d.track_id?,
                    class: d.class.clone(),
                    bbox: d.bbox,
                    distance_raw_m: d.distance_raw_m,
                    distance_m: d.distance_m,
                    closing_speed_mps: d.closing_speed_mps,
                })
            })
            .collect();
        TrackedFrame { frame: result.frame, timestamp_s, objects }
    }
}

/// How to evaluate; the defaults follow KITTI's tracking devkit where it has a rule.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackingEvalOptions {
    /// IoU a prediction needs to match a label.
    pub min_iou: f32,
    /// Labels (and left-over predictions) shorter than this are ignored, pixels.
    pub min_height_px: f32,
    /// Labels occluded above this (0–3) are ignored.
    pub max_occlusion: i32,
    /// Labels truncated above this (0–2) are ignored.
    pub max_truncation: i32,
    /// Share of a left-over prediction's area inside a `DontCare` region (or a cyclist's box)
    /// that makes it ignored.
    pub min_region_share: f32,
    /// The ground-truth closing speed at `t` differentiates the label's Z between the frames of
    /// its track nearest `t ± speed_half_window_s`, seconds…
    pub speed_half_window_s: f64,
    /// …when those frames are at least this far apart, seconds.
    pub min_speed_span_s: f64,
    /// Closing speed is scored on objects up to this far (label Z), metres.
    pub max_speed_range_m: f32,
    /// `near_recall` counts labelled objects up to this far (label Z), metres.
    pub near_range_m: f32,
}

impl Default for TrackingEvalOptions {
    fn default() -> Self {
        TrackingEvalOptions {
            min_iou: 0.5,
            min_height_px: 25.0,
            max_occlusion: 2,
            max_truncation: 0,
            min_region_share: 0.5,
            speed_half_window_s: 0.5,
            min_speed_span_s: 0.5,
            max_speed_range_m: 30.0,
            near_range_m: 30.0,
        }
    }
}

/// The evaluation's result; serialises to the documented JSON object. Ratios are `None` where
/// their denominator is empty.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackingReport {
    /// Frames evaluated (the caller's).
    pub frames: usize,
    /// `1 − (FN + FP + IDSW) / GT`.
    pub mota: Option<f64>,
    /// `2·IDTP / (2·IDTP + IDFP + IDFN)` under the best one-to-one map of tracks to labelled tracks.
    pub idf1: Option<f64>,
    pub id_switches: usize,
    /// Median of `|d − Z| / Z` of the per-frame distance over matched objects that have both distances.
    pub distance_abs_rel_median_raw: Option<f64>,
    /// The same of the smoothed distance, on the same objects.
    pub distance_abs_rel_median_smoothed: Option<f64>,
    /// Median of `|v − v_gt|` over matched objects within range that have a closing speed, m/s.
    pub closing_speed_mae_mps: Option<f64>,
    pub n_speed_samples: usize,
    pub n_distance_samples: usize,
    pub fragmentations: usize,
    /// Ground-truth objects scored (summed over frames); `TP + FN`.
    pub gt_objects: usize,
    /// Labelled tracks with at least one scored object.
    pub gt_tracks: usize,
    /// Labels ignored by the rules above (summed over frames).
    pub ignored_gt_objects: usize,
    pub true_positives: usize,
    pub false_positives: usize,
    pub false_negatives: usize,
    /// Predictions ignored by the rules above (summed over frames).
    pub ignored_predictions: usize,
    pub precision: Option<f64>,
    pub recall: Option<f64>,
    /// Scored labelled objects within `near_range_m` (summed over frames)…
    pub near_gt_objects: usize,
    /// …and the share of them matched.
    pub near_recall: Option<f64>,
    /// Each score behind the distance and closing-speed medians, by labelled object, for
    /// comparing two runs on the objects both matched ([`paired`]).
    #[serde(skip)]
    pub samples: Samples,
}

/// The scores of a [`TrackingReport`], each keyed by `(frame, labelled track id)`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Samples {
    /// `|d − Z| / Z` of the per-frame and the smoothed distance.
    pub distance_rel: Vec<((u64, i64), (f64, f64))>,
    /// `|v − v_gt|`, m/s.
    pub speed_err: Vec<((u64, i64), f64)>,
}

/// Two runs' distance and closing-speed errors on the labelled objects both matched (the
/// medians of their reports are over the objects each one matched: a run that keeps more of
/// the hard objects scores worse there for it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedScores {
    pub n_distance_samples: usize,
    /// `[this run, the other]`: medians of `|d − Z| / Z` of the per-frame distance…
    pub distance_abs_rel_median_raw: [Option<f64>; 2],
    /// …and of the smoothed one.
    pub distance_abs_rel_median_smoothed: [Option<f64>; 2],
    pub n_speed_samples: usize,
    /// Medians of `|v − v_gt|`, m/s.
    pub closing_speed_mae_mps: [Option<f64>; 2],
    /// The same smoothed distances by labelled object, the one whose distances this run gets
    /// most worse than the other first: which object a schedule loses its distances on.
    #[serde(default)]
    pub by_object: Vec<PairedObject>,
    /// The gap between the two runs' smoothed distance errors and its 90 % interval over the
    /// labelled objects ([`super::gap`]): how much of it these few objects can tell.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gap: Option<GapInterval>,
    /// `(this run, the other)`'s smoothed `|d − Z| / Z` on each frame both ranged, by labelled
    /// object, for intervals over several runs ([`super::gap::gap_interval`]).
    #[serde(skip)]
    pub smoothed_by_object: BTreeMap<i64, Vec<(f64, f64)>>,
}

impl PairedScores {
    /// Paired scores of the smoothed distance alone (its medians, by object and the gap), from
    /// `(labelled track id, this run's error, the other's)` per frame: what [`paired`] starts
    /// from, and for intervals over runs scored elsewhere.
    pub fn from_smoothed(samples: impl IntoIterator<Item = (i64, f64, f64)>) -> Self {
        let mut smoothed_by_object: BTreeMap<i64, Vec<(f64, f64)>> = BTreeMap::new();
        for (id, a, b) in samples {
            smoothed_by_object.entry(id).or_default().push((a, b));
        }
        let medians = |d: &mut dyn Iterator<Item = &(f64, f64)>| {
            let (a, b): (Vec<f64>, Vec<f64>) = d.copied().unzip();
            [median(a), median(b)]
        };
        let mut by_object: Vec<PairedObject> = smoothed_by_object
            .iter()
            .map(|(&track_id, d)| PairedObject {
                track_id,
                n_distance_samples: d.len(),
                distance_abs_rel_median_smoothed: medians(&mut d.iter()),
                excess: d.iter().map(|d| d.0 - d.1).sum(),
            })
            .collect();
        by_object.sort_by(|a, b| b.excess.total_cmp(&a.excess));
        let mut p = PairedScores {
            n_distance_samples: smoothed_by_object.values().map(Vec::len).sum(),
            distance_abs_rel_median_raw: [None, None],
            distance_abs_rel_median_smoothed: medians(&mut smoothed_by_object.values().flatten()),
            n_speed_samples: 0,
            closing_speed_mae_mps: [None, None],
            by_object,
            gap: None,
            smoothed_by_object,
        };
        p.gap = gap_interval(&[&p], GAP_LEVEL);
        p
    }
}

/// The level of [`PairedScores::gap`]'s interval.
pub const GAP_LEVEL: f64 = 0.9;

/// One labelled object's smoothed distance errors in two runs, on the frames both matched it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedObject {
    /// The label's track id.
    pub track_id: i64,
    pub n_distance_samples: usize,
    /// `[this run, the other]`: medians of `|d − Z| / Z` of the smoothed distance.
    pub distance_abs_rel_median_smoothed: [Option<f64>; 2],
    /// `Σ (|d − Z| / Z)_this − (|d − Z| / Z)_other` over those frames: the object's share of
    /// the gap between the two runs, in frames' worth of error (0.5 is one frame 50 % worse).
    pub excess: f64,
}

/// `a`'s and `b`'s scores on the objects both have a score for.
pub fn paired(a: &TrackingReport, b: &TrackingReport) -> PairedScores {
    let distances: HashMap<(u64, i64), (f64, f64)> = b.samples.distance_rel.iter().copied().collect();
    let speeds: HashMap<(u64, i64), f64> = b.samples.speed_err.iter().copied().collect();
    // (labelled track, a's errors, b's errors), each error (per-frame, smoothed).
    type Errors = (f64, f64);
    let both_d: Vec<(i64, Errors, Errors)> =
        a.samples.distance_rel.iter().filter_map(|(k, da)| Some((k.1, *da, *distances.get(k)?))).collect();
    let both_v: Vec<(f64, f64)> = a.samples.speed_err.iter().filter_map(|(k, va)| Some((*va, *speeds.get(k)?))).collect();
    PairedScores {
        distance_abs_rel_median_raw: [median(both_d.iter().map(|d| d.1 .0).collect()), median(both_d.iter().map(|d| d.2 .0).collect())],
        n_speed_samples: both_v.len(),
        closing_speed_mae_mps: [median(both_v.iter().map(|v| v.0).collect()), median(both_v.iter().map(|v| v.1).collect())],
        ..PairedScores::from_smoothed(both_d.iter().map(|(id, da, db)| (*id, da.1, db.1)))
    }
}

/// Whether a prediction of detector class `detector` may match a label of KITTI class `kitti`.
pub fn class_compatible(kitti: &str, detector: &str) -> bool {
    kitti_classes_for(detector).contains(&kitti)
        || matches!((kitti, detector), ("Van", "truck") | ("Person_sitting", "person") | ("Cyclist", "person"))
}

/// Labelled classes that are scored; every other non-`DontCare` class is an ignore region.
const SCORED_CLASSES: [&str; 6] = ["Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist"];

/// A scored pair's weight: the count of pairs first, then IoU (in millionths).
const PAIR_WEIGHT: i64 = 1_000_000_000;

fn ratio(num: usize, den: usize) -> Option<f64> {
    (den > 0).then(|| num as f64 / den as f64)
}

/// Share of `b`'s area inside `region`.
fn share_inside(b: &BBox, region: &BBox) -> f32 {
    let area = b.area();
    if area <= 0.0 {
        0.0
    } else {
        b.intersection(region) / area
    }
}

/// Ground-truth closing speed (`−dZ/dt`) of a labelled track at time `t`, from its `(time, Z)`
/// samples sorted by time.
fn gt_closing_speed(samples: &[(f64, f32)], t: f64, options: &TrackingEvalOptions) -> Option<f64> {
    let nearest = |target: f64| samples.iter().min_by(|a, b| (a.0 - target).abs().total_cmp(&(b.0 - target).abs()));
    let (a, b) = (nearest(t - options.speed_half_window_s)?, nearest(t + options.speed_half_window_s)?);
    let span = b.0 - a.0;
    (span >= options.min_speed_span_s).then(|| -(f64::from(b.1) - f64::from(a.1)) / span)
}

/// Scores a tracker's output against a sequence's labels; see the module documentation for the
/// rules. `labels` may hold the whole sequence: only the frames in `frames` are scored.
pub fn evaluate_tracking(labels: &[TrackLabel], frames: &[TrackedFrame], options: &TrackingEvalOptions) -> TrackingReport {
    let mut by_frame: BTreeMap<u64, Vec<&TrackLabel>> = BTreeMap::new();
    for l in labels {
        by_frame.entry(l.frame).or_default().push(l);
    }
    let mut order: Vec<&TrackedFrame> = frames.iter().collect();
    order.sort_by_key(|f| f.frame);
    let time_of: HashMap<u64, f64> = order.iter().filter(|f| f.timestamp_s.is_finite()).map(|f| (f.frame, f.timestamp_s)).collect();

    // Each labelled track's (time, Z) over the frames the caller timed, for its closing speed.
    let mut track_z: HashMap<i64, Vec<(f64, f32)>> = HashMap::new();
    for l in labels.iter().filter(|l| !l.is_dont_care()) {
        if let Some(&t) = time_of.get(&l.frame) {
            track_z.entry(l.track_id).or_default().push((t, l.z()));
        }
    }
    for samples in track_z.values_mut() {
        samples.sort_by(|a, b| a.0.total_cmp(&b.0));
    }

    let is_ignored = |l: &TrackLabel| {
        !SCORED_CLASSES.contains(&l.class.as_str())
            || l.bbox.height() < options.min_height_px
            || l.occluded > options.max_occlusion
            || l.truncated > options.max_truncation
    };
    let iou_if_compatible = |l: &TrackLabel, o: &TrackedObject| {
        let iou = l.bbox.iou(&o.bbox);
        (iou >= options.min_iou && class_compatible(&l.class, &o.class)).then_some(iou)
    };
    // An ignored label of an unscored class (Tram, Misc) may cover a prediction of any class.
    let ignored_iou = |l: &TrackLabel, o: &TrackedObject| {
        let iou = l.bbox.iou(&o.bbox);
        let any_class = !SCORED_CLASSES.contains(&l.class.as_str());
        (iou >= options.min_iou && (any_class || class_compatible(&l.class, &o.class))).then_some(iou)
    };

    let (mut tp, mut fp, mut fn_, mut idsw, mut ignored_gt, mut ignored_pred) = (0, 0, 0, 0, 0, 0);
    let (mut near_gt, mut near_tp) = (0usize, 0usize);
    // Each labelled track's last matched prediction id, and whether it was tracked, frame by frame.
    let mut last: HashMap<i64, u64> = HashMap::new();
    let mut tracked: BTreeMap<i64, Vec<bool>> = BTreeMap::new();
    // IDF1: frames in which each (label track, predicted track) pair overlaps, and each predicted
    // track's scored objects.
    let mut co_occurrence: HashMap<(i64, u64), i64> = HashMap::new();
    let mut pred_objects: BTreeMap<u64, i64> = BTreeMap::new();
    let mut samples = Samples::default();

    for frame in &order {
        let frame_labels = by_frame.get(&frame.frame).map_or(&[][..], Vec::as_slice);
        let (dont_care, objects): (Vec<&TrackLabel>, Vec<&TrackLabel>) = frame_labels.iter().copied().partition(|l| l.is_dont_care());
        let (ignored, scored): (Vec<&TrackLabel>, Vec<&TrackLabel>) = objects.iter().copied().partition(|l| is_ignored(l));
        ignored_gt += ignored.len();
        let preds: Vec<&TrackedObject> = frame.objects.iter().filter(|o| !kitti_classes_for(&o.class).is_empty()).collect();

        // Keep last correspondences that still hold, then assign the rest optimally.
        let mut pred_of: Vec<Option<usize>> = vec![None; scored.len()];
        let mut taken = vec![false; preds.len()];
        for (g, l) in scored.iter().enumerate() {
            let Some(&id) = last.get(&l.track_id) else { continue };
            if let Some(p) = (0..preds.len()).find(|&p| !taken[p] && preds[p].track_id == id && iou_if_compatible(l, preds[p]).is_some()) {
                pred_of[g] = Some(p);
                taken[p] = true;
            }
        }
        // Ignored labels take part in the assignment too, so that a prediction on one is not
        // handed to a neighbour it barely overlaps; whatever they get is ignored.
        let free_g: Vec<usize> = (0..scored.len()).filter(|&g| pred_of[g].is_none()).collect();
        let free_p: Vec<usize> = (0..preds.len()).filter(|&p| !taken[p]).collect();
        let weight = |i: usize, j: usize| {
            let o = preds[free_p[j]];
            let iou = match free_g.get(i) {
                Some(&g) => iou_if_compatible(scored[g], o),
                None => ignored_iou(ignored[i - free_g.len()], o),
            };
            iou.map_or(0, |iou| PAIR_WEIGHT + (f64::from(iou) * 1e6) as i64)
        };
        let mut on_ignored = vec![false; preds.len()];
        for (i, j) in assign(free_g.len() + ignored.len(), free_p.len(), weight) {
            match free_g.get(i) {
                Some(&g) => {
                    pred_of[g] = Some(free_p[j]);
                    taken[free_p[j]] = true;
                }
                None => on_ignored[free_p[j]] = true,
            }
        }

        for (g, l) in scored.iter().enumerate() {
            let near = l.z() <= options.near_range_m;
            near_gt += usize::from(near);
            near_tp += usize::from(near && pred_of[g].is_some());
            let Some(p) = pred_of[g] else {
                fn_ += 1;
                tracked.entry(l.track_id).or_default().push(false);
                continue;
            };
            let o = preds[p];
            tp += 1;
            tracked.entry(l.track_id).or_default().push(true);
            if last.insert(l.track_id, o.track_id).is_some_and(|before| before != o.track_id) {
                idsw += 1;
            }
            let z = f64::from(l.z());
            if let (Some(raw), Some(smooth)) = (o.distance_raw_m, o.distance_m) {
                if z > 0.0 {
                    samples.distance_rel.push(((frame.frame, l.track_id), ((f64::from(raw) - z).abs() / z, (f64::from(smooth) - z).abs() / z)));
                }
            }
            if let Some(v) = o.closing_speed_mps.filter(|v| v.is_finite() && l.z() <= options.max_speed_range_m) {
                if let Some(v_gt) = time_of.get(&frame.frame).and_then(|&t| gt_closing_speed(track_z.get(&l.track_id)?, t, options)) {
                    samples.speed_err.push(((frame.frame, l.track_id), (f64::from(v) - v_gt).abs()));
                }
            }
        }

        let cyclists: Vec<&TrackLabel> = objects.iter().copied().filter(|l| l.class == "Cyclist").collect();
        let mut scored_preds = Vec::new();
        for (p, o) in preds.iter().enumerate() {
            let ignore = !taken[p]
                && (on_ignored[p]
                    || o.bbox.height() < options.min_height_px
                    || dont_care.iter().any(|d| share_inside(&o.bbox, &d.bbox) >= options.min_region_share)
                    || ignored.iter().any(|l| ignored_iou(l, o).is_some())
                    || cyclists.iter().any(|c| class_compatible("Cyclist", &o.class) && share_inside(&o.bbox, &c.bbox) >= options.min_region_share));
            if ignore {
                ignored_pred += 1;
                continue;
            }
            if !taken[p] {
                fp += 1;
            }
            scored_preds.push(*o);
        }

        let mut pairs = BTreeSet::new();
        for l in &scored {
            for o in &scored_preds {
                if iou_if_compatible(l, o).is_some() {
                    pairs.insert((l.track_id, o.track_id));
                }
            }
        }
        for pair in pairs {
            *co_occurrence.entry(pair).or_default() += 1;
        }
        for o in scored_preds {
            *pred_objects.entry(o.track_id).or_default() += 1;
        }
    }

    // Fragmentations: tracked stretches that end in a miss and resume later.
    // Each resumption is one, except one that starts the first stretch.
    let fragmentations = tracked
        .values()
        .map(|t| t.windows(2).filter(|w| !w[0] && w[1]).count().saturating_sub(usize::from(t.first() == Some(&false))))
        .sum();

    let gt_ids: Vec<i64> = tracked.keys().copied().collect();
    let pred_ids: Vec<u64> = pred_objects.keys().copied().collect();
    let idtp: i64 = assign(gt_ids.len(), pred_ids.len(), |i, j| co_occurrence.get(&(gt_ids[i], pred_ids[j])).copied().unwrap_or(0))
        .into_iter()
        .map(|(i, j)| co_occurrence.get(&(gt_ids[i], pred_ids[j])).copied().unwrap_or(0))
        .sum();
    let gt_objects = tp + fn_;
    let n_pred: i64 = pred_objects.values().sum();
    let (idfp, idfn) = (n_pred - idtp, gt_objects as i64 - idtp);
    let id_den = 2 * idtp + idfp + idfn;

    let n_distance_samples = samples.distance_rel.len();
    let (raw, smoothed): (Vec<f64>, Vec<f64>) = samples.distance_rel.iter().map(|(_, d)| *d).unzip();
    TrackingReport {
        frames: order.len(),
        mota: (gt_objects > 0).then(|| 1.0 - (fn_ + fp + idsw) as f64 / gt_objects as f64),
        idf1: (id_den > 0).then(|| 2.0 * idtp as f64 / id_den as f64),
        id_switches: idsw,
        distance_abs_rel_median_raw: median(raw),
        distance_abs_rel_median_smoothed: median(smoothed),
        n_speed_samples: samples.speed_err.len(),
        closing_speed_mae_mps: median(samples.speed_err.iter().map(|(_, e)| *e).collect()),
        n_distance_samples,
        fragmentations,
        gt_objects,
        gt_tracks: tracked.len(),
        ignored_gt_objects: ignored_gt,
        true_positives: tp,
        false_positives: fp,
        false_negatives: fn_,
        ignored_predictions: ignored_pred,
        precision: ratio(tp, tp + fp),
        recall: ratio(tp, gt_objects),
        near_gt_objects: near_gt,
        near_recall: ratio(near_tp, near_gt),
        samples,
    }
}

impl TrackingReport {
    /// The figures as a few lines of text, for people.
    pub fn table(&self) -> String {
        let pct = |v: Option<f64>| v.map_or("–".to_owned(), |v| format!("{:.1} %", v * 100.0));
        let speed = self.closing_speed_mae_mps.map_or("–".to_owned(), |v| format!("{v:.2} m/s"));
        format!(
            "{} frames, {} labelled objects in {} tracks ({} labels and {} predictions ignored)\n\
             MOTA {}  IDF1 {}  ID switches {}  fragmentations {}\n\
             TP {}  FP {}  FN {}  precision {}  recall {}  near recall {} of {} objects within range\n\
             distance median abs rel over {} matched objects: raw {}, smoothed {}\n\
             closing speed median abs error over {} matched objects: {}\n",
            self.frames,
            self.gt_objects,
            self.gt_tracks,
            self.ignored_gt_objects,
            self.ignored_predictions,
            pct(self.mota),
            pct(self.idf1),
            self.id_switches,
            self.fragmentations,
            self.true_positives,
            self.false_positives,
            self.false_negatives,
            pct(self.precision),
            pct(self.recall),
            pct(self.near_recall),
            self.near_gt_objects,
            self.n_distance_samples,
            pct(self.distance_abs_rel_median_raw),
            pct(self.distance_abs_rel_median_smoothed),
            self.n_speed_samples,
            speed,
        )
    }
}

impl fmt::Display for TrackingReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.table())
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    const A: [f32; 4] = [100.0, 100.0, 200.0, 200.0];
    const B: [f32; 4] = [400.0, 100.0, 500.0, 200.0];
    const FAR: [f32; 4] = [700.0, 100.0, 800.0, 200.0];

    fn label(frame: u64, track_id: i64, class: &str, bbox: [f32; 4], z: f32) -> TrackLabel {
        TrackLabel {
            frame,
            track_id,
            class: class.into(),
            truncated: 0,
            occluded: 0,
            bbox: bbox.into(),
            dimensions: [1.5, 1.6, 4.0],
            location: [0.0, 1.6, z],
            rotation_y: 0.0,
            line: 0,
        }
    }

    fn obj(track_id: u64, class: &str, bbox: [f32; 4]) -> TrackedObject {
        TrackedObject { track_id, class: class.into(), bbox: bbox.into(), distance_raw_m: None, distance_m: None, closing_speed_mps: None }
    }

    /// Frames `0..n` at 10 fps, each with the objects `objects(frame)` gives.
    fn frames(n: u64, objects: impl Fn(u64) -> Vec<TrackedObject>) -> Vec<TrackedFrame> {
        (0..n).map(|f| TrackedFrame { frame: f, timestamp_s: f as f64 * 0.1, objects: objects(f) }).collect()
    }

    /// A car on `A` (track 0) and a pedestrian on `B` (track 1) in frames `0..n`.
    fn two_tracks(n: u64) -> Vec<TrackLabel> {
        (0..n).flat_map(|f| [label(f, 0, "Car", A, 10.0), label(f, 1, "Pedestrian", B, 12.0)]).collect()
    }

    fn eval(labels: &[TrackLabel], frames: &[TrackedFrame]) -> TrackingReport {
        evaluate_tracking(labels, frames, &TrackingEvalOptions::default())
    }

    #[test]
    fn a_perfect_tracker_scores_one() {
        let r = eval(&two_tracks(10), &frames(10, |_| vec![obj(7, "car", A), obj(8, "person", B)]));
        assert_eq!((r.frames, r.gt_objects, r.gt_tracks, r.true_positives), (10, 20, 2, 20));
        assert_eq!((r.false_positives, r.false_negatives, r.id_switches, r.fragmentations), (0, 0, 0, 0));
        assert_eq!((r.mota, r.idf1, r.precision, r.recall), (Some(1.0), Some(1.0), Some(1.0), Some(1.0)));
    }

    #[test]
    fn an_id_swap_is_two_switches_and_halves_idf1() {
        let labels: Vec<TrackLabel> = (0..10).flat_map(|f| [label(f, 0, "Car", A, 10.0), label(f, 1, "Car", B, 12.0)]).collect();
        let r = eval(&labels, &frames(10, |f| if f < 5 { vec![obj(7, "car", A), obj(8, "car", B)] } else { vec![obj(8, "car", A), obj(7, "car", B)] }));
        assert_eq!((r.true_positives, r.id_switches, r.fragmentations), (20, 2, 0));
        assert!((r.mota.unwrap() - 0.9).abs() < 1e-12);
        // Each predicted track covers half of each labelled one: IDTP 10, IDFP 10, IDFN 10.
        assert!((r.idf1.unwrap() - 0.5).abs() < 1e-12, "{r:?}");
    }

    #[test]
    fn a_missed_stretch_is_false_negatives_and_one_fragmentation() {
        let labels: Vec<TrackLabel> = (0..10).map(|f| label(f, 0, "Car", A, 10.0)).collect();
        let r = eval(&labels, &frames(10, |f| if (3..6).contains(&f) { vec![] } else { vec![obj(7, "car", A)] }));
        assert_eq!((r.true_positives, r.false_negatives, r.fragmentations, r.id_switches), (7, 3, 1, 0));
        assert!((r.mota.unwrap() - 0.7).abs() < 1e-12);
        // Misses before the first match are no fragmentation; a new id after the gap is a switch.
        let r = eval(&labels, &frames(10, |f| match f {
            0..2 | 5..7 => vec![],
            2..5 => vec![obj(7, "car", A)],
            _ => vec![obj(9, "car", A)],
        }));
        assert_eq!((r.false_negatives, r.fragmentations, r.id_switches), (4, 1, 1));
    }

    #[test]
    fn false_positives_and_incompatible_classes() {
        let labels: Vec<TrackLabel> = (0..4).map(|f| label(f, 0, "Car", A, 10.0)).collect();
        let r = eval(&labels, &frames(4, |f| {
            let mut o = vec![obj(7, "car", A), obj(50, "traffic light", FAR)];
            if f == 2 {
                o.push(obj(9, "car", FAR));
            }
            o
        }));
        assert_eq!((r.true_positives, r.false_positives, r.ignored_predictions), (4, 1, 0), "traffic lights are left out");
        assert_eq!(r.mota, Some(0.75));
        assert_eq!(r.precision, Some(0.8));
        // A person is not a car; a truck may be a van.
        let r = eval(&labels, &frames(4, |_| vec![obj(7, "person", A)]));
        assert_eq!((r.true_positives, r.false_positives, r.false_negatives), (0, 4, 4));
        let vans: Vec<TrackLabel> = (0..4).map(|f| label(f, 0, "Van", A, 10.0)).collect();
        assert_eq!(eval(&vans, &frames(4, |f| vec![obj(7, if f % 2 == 0 { "truck" } else { "car" }, A)])).mota, Some(1.0));
    }

    #[test]
    fn dont_care_regions_and_ignored_labels_count_neither_way() {
        let mut labels = vec![label(0, -1, "DontCare", [650.0, 50.0, 900.0, 300.0], -1000.0), label(0, 0, "Car", A, 10.0)];
        let r = eval(&labels, &frames(1, |_| vec![obj(7, "car", A), obj(8, "car", FAR)]));
        assert_eq!((r.true_positives, r.false_positives, r.ignored_predictions), (1, 0, 1));
        // Less than half inside: a false positive.
        let r = eval(&labels, &frames(1, |_| vec![obj(7, "car", A), obj(8, "car", [580.0, 100.0, 680.0, 200.0])]));
        assert_eq!((r.false_positives, r.ignored_predictions), (1, 0));
        // Too small, too occluded, too truncated or a tram: neither found nor missed.
        labels = vec![label(0, 1, "Car", [100.0, 100.0, 150.0, 120.0], 40.0), label(0, 2, "Car", B, 10.0), label(0, 3, "Car", FAR, 10.0), label(0, 4, "Tram", A, 10.0)];
        labels[1].occluded = 3;
        labels[2].truncated = 1;
        let r = eval(&labels, &frames(1, |_| vec![obj(7, "car", B), obj(8, "bus", A)]));
        assert_eq!((r.gt_objects, r.ignored_gt_objects, r.false_positives, r.false_negatives, r.ignored_predictions), (0, 4, 0, 0, 2));
        assert_eq!((r.mota, r.idf1), (None, None));
    }

    #[test]
    fn a_prediction_on_an_ignored_label_is_not_given_to_its_neighbour() {
        // A car (track 0) tracked as 7; then 7 is gone and 8 sits on a truncated car (ignored)
        // in front of it, overlapping track 0's box by 0.69 but the truncated car's by 0.96.
        let front = [120.0, 100.0, 220.0, 200.0];
        let mut labels = vec![label(0, 0, "Car", A, 20.0), label(1, 0, "Car", A, 20.0), label(1, 1, "Car", front, 10.0)];
        labels[2].truncated = 1;
        let r = eval(&labels, &frames(2, |f| if f == 0 { vec![obj(7, "car", A)] } else { vec![obj(8, "car", [118.0, 100.0, 218.0, 200.0])] }));
        assert_eq!((r.true_positives, r.false_negatives, r.false_positives, r.ignored_predictions), (1, 1, 0, 1), "{r:?}");
        assert_eq!(r.id_switches, 0);
    }

    #[test]
    fn a_cyclist_is_matched_once_and_its_other_half_ignored() {
        let cyclist = [300.0, 100.0, 360.0, 220.0];
        let labels = vec![label(0, 0, "Cyclist", cyclist, 8.0)];
        let r = eval(&labels, &frames(1, |_| vec![obj(7, "bicycle", [300.0, 150.0, 360.0, 220.0]), obj(8, "person", [305.0, 100.0, 355.0, 200.0])]));
        assert_eq!((r.true_positives, r.false_positives, r.ignored_predictions), (1, 0, 1), "{r:?}");
    }

    #[test]
    fn an_established_match_survives_a_better_overlap() {
        let labels: Vec<TrackLabel> = (0..2).map(|f| label(f, 0, "Car", A, 10.0)).collect();
        let worse = [100.0, 100.0, 200.0, 260.0]; // IoU 0.625 with A
        let r = eval(&labels, &frames(2, |f| if f == 0 { vec![obj(7, "car", worse)] } else { vec![obj(7, "car", worse), obj(8, "car", A)] }));
        assert_eq!((r.true_positives, r.id_switches, r.false_positives), (2, 0, 1));
    }

    #[test]
    fn closing_speed_error_against_the_labels_derivative() {
        // Z falls 1 m every 0.1 s: 10 m/s; the tracker says 9 m/s.
        let mut labels: Vec<TrackLabel> = (0..20).map(|f| label(f, 0, "Car", A, 29.0 - f as f32)).collect();
        // Beyond 30 m: not scored.
        labels.extend((0..20).map(|f| label(f, 1, "Car", B, 50.0)));
        // Too short a track (0.2 s) for a derivative.
        labels.extend((0..3).map(|f| label(f, 2, "Car", FAR, 10.0)));
        let speed = |id, b| TrackedObject { closing_speed_mps: Some(9.0), ..obj(id, "car", b) };
        let r = eval(&labels, &frames(20, |f| {
            let mut o = vec![speed(7, A), speed(8, B)];
            if f < 3 {
                o.push(speed(9, FAR));
            }
            o
        }));
        assert_eq!(r.n_speed_samples, 20);
        assert!((r.closing_speed_mae_mps.unwrap() - 1.0).abs() < 1e-6, "{r:?}");
        let v = gt_closing_speed(&[(0.0, 20.0), (0.1, 19.0), (0.2, 18.0), (0.6, 14.0), (1.1, 9.0)], 0.6, &TrackingEvalOptions::default());
        assert!((v.unwrap() - 10.0).abs() < 1e-9);
    }

    #[test]
    fn distance_medians_over_the_same_objects() {
        let labels: Vec<TrackLabel> = (0..4).map(|f| label(f, 0, "Car", A, 10.0)).collect();
        let d = [(Some(11.0), Some(10.5)), (Some(12.0), Some(10.0)), (Some(9.5), Some(10.0)), (Some(30.0), None)];
        let r = eval(&labels, &frames(4, |f| {
            let (raw, smooth) = d[f as usize];
            vec![TrackedObject { distance_raw_m: raw, distance_m: smooth, ..obj(7, "car", A) }]
        }));
        assert_eq!(r.n_distance_samples, 3);
        assert!((r.distance_abs_rel_median_raw.unwrap() - 0.1).abs() < 1e-6);
        assert!(r.distance_abs_rel_median_smoothed.unwrap().abs() < 1e-6);
        assert_eq!(r.closing_speed_mae_mps, None);
    }

    #[test]
    fn paired_scores_are_over_the_objects_both_runs_matched() {
        // Run a matches the car on all four frames, 10 % off on the fourth only; run b misses
        // the fourth and is 2 % off on the others. Alone, a's median is 0 and b's 2 %; on the
        // three frames both matched, 0 against 2 %.
        let labels: Vec<TrackLabel> = (0..4).map(|f| label(f, 0, "Car", A, 10.0)).collect();
        let ranged = |z: f32| TrackedObject { distance_raw_m: Some(z), distance_m: Some(z), ..obj(7, "car", A) };
        let a = eval(&labels, &frames(4, |f| vec![ranged(if f == 3 { 11.0 } else { 10.0 })]));
        let b = eval(&labels, &frames(4, |f| if f == 3 { vec![] } else { vec![ranged(10.2)] }));
        let p = paired(&a, &b);
        assert_eq!(p.n_distance_samples, 3);
        let [pa, pb] = p.distance_abs_rel_median_smoothed;
        assert!(pa.unwrap().abs() < 1e-6 && (pb.unwrap() - 0.02).abs() < 1e-6, "{p:?}");
        assert_eq!(p.n_speed_samples, 0);
        assert_eq!(p.closing_speed_mae_mps, [None, None]);
        assert_eq!(p.by_object.len(), 1);
        let car = &p.by_object[0];
        assert_eq!((car.track_id, car.n_distance_samples), (0, 3));
        assert!((car.excess + 0.06).abs() < 1e-6, "a is 2 % better on each of the three: {car:?}");
        // Against itself, every sample pairs.
        assert_eq!(paired(&a, &a).n_distance_samples, a.n_distance_samples);
    }

    #[test]
    fn report_serialises_to_the_documented_shape() {
        let r = eval(&two_tracks(2), &frames(2, |_| vec![obj(7, "car", A)]));
        let v = serde_json::to_value(&r).unwrap();
        for key in ["frames", "mota", "idf1", "id_switches", "distance_abs_rel_median_raw", "distance_abs_rel_median_smoothed", "closing_speed_mae_mps", "n_speed_samples"] {
            assert!(v.get(key).is_some(), "{key} missing in {v}");
        }
        assert_eq!(v["frames"], 2);
        assert_eq!(v["mota"], 0.5);
        assert!(v["closing_speed_mae_mps"].is_null());
        let table = r.to_string();
        assert!(table.contains("MOTA 50.0 %") && table.contains("2 frames"), "{table}");
    }

    #[test]
    fn the_real_labels_score_themselves_perfectly() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/kitti_tracking/0000/label_02/0000.txt");
        let labels = crate::eval::kitti::read_track_labels(&path).unwrap();
        let coco = |kitti: &str| match kitti {
            "Car" | "Van" => "car",
            "Truck" => "truck",
            "Cyclist" => "bicycle",
            _ => "person",
        };
        let frames = frames(154, |f| {
            labels
                .iter()
                .filter(|l| l.frame == f && !l.is_dont_care())
                .map(|l| TrackedObject { distance_raw_m: Some(l.z()), distance_m: Some(l.z()), ..obj(l.track_id as u64, coco(&l.class), l.bbox.into()) })
                .collect()
        });
        let r = eval(&labels, &frames);
        assert_eq!(r.frames, 154);
        assert_eq!(r.gt_objects + r.ignored_gt_objects, 711);
        assert_eq!((r.mota, r.idf1, r.id_switches, r.false_positives), (Some(1.0), Some(1.0), 0, 0), "{r:?}");
        assert_eq!(r.distance_abs_rel_median_raw, Some(0.0));
    }
}
