//! MCAP recordings that Foxglove opens: the camera image, the annotations drawn on it, the
//! colourised depth, and our own result messages, all JSON-encoded with JSON Schemas.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use base64::Engine;
use image::RgbImage;
use serde_json::{json, Value};

use super::{encode_jpeg, FailedFrame, FrameSink};
use crate::annotate;
use crate::error::{Error, Result};
use crate::geometry::BBox;
use crate::pipeline::FrameOutput;

/// Topic and schema name of each channel, in the order they are created.
pub const CHANNELS: [(&str, &str); 4] = [
    ("/camera/image", "foxglove.CompressedImage"),
    ("/darf/annotations", "foxglove.ImageAnnotations"),
    ("/darf/depth", "foxglove.CompressedImage"),
    ("/darf/detections", "darf.FrameResult"),
];

const COMPRESSED_IMAGE_SCHEMA: &str = include_str!("schemas/foxglove.CompressedImage.json");
const IMAGE_ANNOTATIONS_SCHEMA: &str = include_str!("schemas/foxglove.ImageAnnotations.json");
const FRAME_RESULT_SCHEMA: &str = include_str!("../../../../schema/frame.schema.json");

/// The frame the camera image is in, so Foxglove's Image panel pairs image and annotations.
const CAMERA_FRAME: &str = "camera";
const JPEG_QUALITY: u8 = 85;

/// Writes an MCAP file; messages' log and publish times are the frame's timestamp (or its
/// index in seconds for still images).
pub struct McapSink {
    writer: Option<mcap::Writer<BufWriter<File>>>,
    channels: [u16; 4],
    sequence: u32,
    path: String,
    ttc_warning_s: f32,
}

impl McapSink {
    pub fn create(path: &Path) -> Result<Self> {
        let name = path.display().to_string();
        let err = |e: mcap::McapError| Error::Io { path: path.to_owned(), error: std::io::Error::other(e.to_string()) };
        let file = File::create(path).map_err(|source| Error::Io { path: path.to_owned(), error: source })?;
        let mut writer = mcap::Writer::new(BufWriter::new(file)).map_err(err)?;
        let image_schema = writer.add_schema("foxglove.CompressedImage", "jsonschema", COMPRESSED_IMAGE_SCHEMA.as_bytes()).map_err(err)?;
        let annotations_schema =
            writer.add_schema("foxglove.ImageAnnotations", "jsonschema", IMAGE_ANNOTATIONS_SCHEMA.as_bytes()).map_err(err)?;
        let result_schema = writer.add_schema("darf.FrameResult", "jsonschema", FRAME_RESULT_SCHEMA.as_bytes()).map_err(err)?;
        let schema_of = |name: &str| match name {
            "foxglove.CompressedImage" => image_schema,
            "foxglove.ImageAnnotations" => annotations_schema,
            _ => result_schema,
        };
        let mut channels = [0u16; 4];
        for (slot, (topic, schema)) in channels.iter_mut().zip(CHANNELS) {
            *slot = writer.add_channel(schema_of(schema), topic, "json", &BTreeMap::new()).map_err(err)?;
        }
        Ok(McapSink { writer: Some(writer), channels, sequence: 0, path: name, ttc_warning_s: super::DEFAULT_TTC_WARNING_S })
    }

    /// Draws objects with a time to collision under `seconds` as warnings.
    pub fn with_ttc_warning(mut self, seconds: f32) -> Self {
        self.ttc_warning_s = seconds;
        self
    }

    fn error(&self, detail: impl std::fmt::Display) -> Error {
        Error::Io { path: self.path.clone().into(), error: std::io::Error::other(detail.to_string()) }
    }

    fn publish(&mut self, channel: usize, time_ns: u64, message: &Value) -> Result<()> {
        let header = mcap::records::MessageHeader {
            channel_id: self.channels[channel],
            sequence: self.sequence,
            log_time: time_ns,
            publish_time: time_ns,
        };
        let bytes = serde_json::to_vec(message).map_err(|e| self.error(e))?;
        let writer = self.writer.as_mut().ok_or_else(|| Error::Config("MCAP file already finished".into()))?;
        let written = writer.write_to_known_channel(&header, &bytes).map_err(|e| e.to_string());
        written.map_err(|e| self.error(e))
    }
}

fn time_ns(timestamp_ms: Option<f64>, index: u64) -> u64 {
    let ms = timestamp_ms.unwrap_or(index as f64 * 1000.0).max(0.0);
    (ms * 1e6).round() as u64
}

fn stamp(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

fn colour(rgb: [u8; 3], a: f32) -> Value {
    json!({"r": rgb[0] as f32 / 255.0, "g": rgb[1] as f32 / 255.0, "b": rgb[2] as f32 / 255.0, "a": a})
}

fn loop_of(b: &BBox, ts: &Value, rgb: [u8; 3], thickness: f32) -> Value {
    json!({
        "timestamp": ts,
        "type": 2,
        "points": [{"x": b.x1, "y": b.y1}, {"x": b.x2, "y": b.y1}, {"x": b.x2, "y": b.y2}, {"x": b.x1, "y": b.y2}],
        "outline_color": colour(rgb, 1.0),
        "outline_colors": [],
        "fill_color": colour(rgb, 0.0),
        "thickness": thickness,
    })
}

fn compressed(ts: &Value, jpeg: &[u8]) -> Value {
    json!({
        "timestamp": ts,
        "frame_id": CAMERA_FRAME,
        "data": base64::engine::general_purpose::STANDARD.encode(jpeg),
        "format": "jpeg",
    })
}

impl FrameSink for McapSink {
    fn write(&mut self, image: &RgbImage, output: &FrameOutput) -> Result<()> {
        let result = &output.result;
        let ns = time_ns(result.timestamp_ms, result.frame);
        let ts = stamp(ns);

        let jpeg = encode_jpeg(image, JPEG_QUALITY).map_err(|e| self.error(e))?;
        self.publish(0, ns, &compressed(&ts, &jpeg))?;

        let mut points: Vec<Value> = result.roi.boxes.iter().map(|b| loop_of(b, &ts, annotate::ROI_RGB, 1.0)).collect();
        for det in &result.detections {
            let (rgb, thickness) = annotate::style(det, self.ttc_warning_s);
            points.push(loop_of(&det.bbox, &ts, rgb, thickness as f32));
        }
        // The labels where the annotated video has them, so that none covers another. A text
        // annotation's position is its bottom-left corner.
        let texts: Vec<Value> = annotate::place_labels(result, self.ttc_warning_s)
            .into_iter()
            .map(|placed| {
                let (rgb, _) = annotate::style(&result.detections[placed.detection], self.ttc_warning_s);
                json!({
                    "timestamp": ts,
                    "position": {"x": placed.rect.x1 + 2.0, "y": placed.rect.y2 - 3.0},
                    "text": placed.text,
                    "font_size": 14.0,
                    "text_color": colour([255, 255, 255], 1.0),
                    "background_color": colour(rgb, 0.8),
                })
            })
            .collect();
        self.publish(1, ns, &json!({"circles": [], "points": points, "texts": texts}))?;

        // Depth is published when it was computed, on the frame it belongs to.
        if let (true, Some(depth)) = (result.ran.depth, &output.depth) {
            let jpeg = encode_jpeg(&annotate::colourise_depth(depth), JPEG_QUALITY).map_err(|e| self.error(e))?;
            self.publish(2, ns, &compressed(&ts, &jpeg))?;
        }

        let value = serde_json::to_value(result).map_err(|e| self.error(e))?;
        self.publish(3, ns, &value)?;
        self.sequence += 1;
        Ok(())
    }

    fn write_failed(&mut self, failed: &FailedFrame) -> Result<()> {
        let ns = time_ns(failed.timestamp_ms, failed.index);
        let message = json!({"frame": failed.index, "source": failed.source, "error": failed.error});
        self.publish(3, ns, &message)?;
        self.sequence += 1;
        Ok(())
    }

    fn finish(&mut self) -> Result<()> {
        if let Some(mut writer) = self.writer.take() {
            writer.finish().map_err(|e| self.error(e))?;
        }
        Ok(())
    }
}

impl Drop for McapSink {
    fn drop(&mut self) {
        if let Err(e) = self.finish() {
            tracing::warn!("{e}");
        }
    }
}
