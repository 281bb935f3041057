//! The per-frame result, as serialised to JSON (schema: `schema/frame.schema.json`).

use serde::{Deserialize, Serialize};

use crate::geometry::BBox;
use crate::ranging::RangingInfo;
use crate::track::TtcSource;

/// One frame's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameResult {
    /// Index of the frame in its input (0-based).
    pub frame: u64,
    /// Where the frame came from (file path or stream name).
    pub source: String,
    /// Presentation time of a video frame from the stream's start, milliseconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timestamp_ms: Option<f64>,
    pub width: u32,
    pub height: u32,
    pub roi: RoiSummary,
    pub detections: Vec<RangedDetection>,
    /// How distances were computed.
    pub ranging: RangingInfo,
    /// What ran on this frame: on video, the scheduler skips the depth net and the detector
    /// where tracks carry the objects.
    #[serde(default)]
    pub ran: Ran,
    pub timings_ms: Timings,
}

/// The passes a frame got.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ran {
    /// A depth map came in on this frame: its own, or one of `depth_frame`'s picture computed
    /// beside the frames since; otherwise distances come from the tracks.
    pub depth: bool,
    /// The earlier frame the map that came in is of; absent when it is this frame's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_frame: Option<u64>,
    pub detect: DetectPass,
}

impl Default for Ran {
    fn default() -> Self {
        Ran { depth: true, depth_frame: None, detect: DetectPass::Roi }
    }
}

/// Where the detector looked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DetectPass {
    /// The whole frame.
    Full,
    /// Crops: DARF's near region, or the boxes of near and closing tracks.
    Roi,
    /// Nowhere: every object is predicted by its track.
    None,
}

/// The DARF region: boxes in frame pixels and the fraction of the frame covered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoiSummary {
    pub boxes: Vec<BBox>,
    pub fraction: f32,
}

/// A detection with its depth and distance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RangedDetection {
    pub class_id: usize,
    pub class: String,
    pub confidence: f32,
    /// `[x1, y1, x2, y2]` in frame pixels.
    pub bbox: BBox,
    /// SPEC §2.4 on the normalised depth map (1 = the frame's nearest); null if the box is empty.
    #[serde(with = "nan_as_null")]
    pub relative_depth: f32,
    /// Metres from the camera, smoothed along the track when tracked; null when it could not
    /// be computed.
    pub distance_m: Option<f32>,
    /// This frame's own distance, before smoothing along the track.
    #[serde(default)]
    pub distance_raw_m: Option<f32>,
    /// One sigma of `distance_raw_m`, m, from the ranging method's error measured at that
    /// distance (`fused` weighs the depth map and the box's size by theirs); null for the
    /// relative-depth methods and on frames without depth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance_sigma_m: Option<f32>,
    /// Stable within a stream, never reused; null while not (yet) tracked.
    #[serde(default)]
    pub track_id: Option<u64>,
    /// Speed towards the camera, m/s (positive when approaching); null when not tracked.
    #[serde(default)]
    pub closing_speed_mps: Option<f32>,
    /// Time to collision, s, only while closing.
    #[serde(default)]
    pub ttc_s: Option<f32>,
    /// What `ttc_s` came from: `range`, `scale` or `fused`.
    #[serde(default)]
    pub ttc_source: Option<TtcSource>,
    /// Not detected on this frame: the track's predicted box, distance and speed, because the
    /// detector did not look there (a far, slow object between keyframes).
    #[serde(default)]
    pub predicted: bool,
    /// The part of `distance_raw_m` that steps from the visible surface to the object's centre,
    /// m, for the tracker (not serialised).
    #[serde(skip)]
    pub centre_offset_m: f32,
}

/// Milliseconds per stage.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Timings {
    pub depth: f64,
    pub darf: f64,
    pub detect: f64,
    pub ranging: f64,
    pub total: f64,
}

impl FrameResult {
    /// One compact JSON line.
    pub fn to_json_line(&self) -> String {
        serde_json::to_string(self).unwrap_or_else(|e| format!("{{\"error\":\"serialisation\",\"detail\":\"{e}\"}}"))
    }
}

#[cfg(test)]
impl FrameResult {
    /// A `width × height` frame's result holding `detections`, everything else empty.
    pub(crate) fn with_detections(width: u32, height: u32, timestamp_ms: f64, detections: Vec<RangedDetection>) -> Self {
        FrameResult {
            frame: 0,
            source: "test".into(),
            timestamp_ms: Some(timestamp_ms),
            width,
            height,
            roi: RoiSummary { boxes: vec![], fraction: 0.0 },
            detections,
            ran: Default::default(),
            ranging: crate::ranging::RangingInfo {
                method: "depth-metric".into(),
                model: None,
                statistic: None,
                fallback_from: None,
                road_fit: None,
                camera: None,
            },
            timings_ms: Default::default(),
        }
    }
}

#[cfg(test)]
impl RangedDetection {
    /// A car (COCO class 2) detected at `bbox`, not yet ranged or tracked.
    pub(crate) fn car(bbox: BBox, confidence: f32) -> Self {
        RangedDetection {
            class_id: 2,
            class: "car".into(),
            confidence,
            bbox,
            relative_depth: f32::NAN,
            distance_m: None,
            distance_raw_m: None,
            distance_sigma_m: None,
            track_id: None,
            closing_speed_mps: None,
            ttc_s: None,
            ttc_source: None,
            predicted: false,
            centre_offset_m: 0.0,
        }
    }
}

mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f32, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f32(*v)
        } else {
            s.serialize_none()
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
        Ok(Option::<f32>::deserialize(d)?.unwrap_or(f32::NAN))
    }
}
