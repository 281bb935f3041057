//! MiDaS v2.1 and DPT: relative inverse depth from a letterboxed square input.

use std::path::Path;

use image::RgbImage;
use ort::session::Session;

use super::{run_depth, DepthEstimator, DepthIo, DepthKind, DepthMap, DepthPreset};
use crate::error::Result;
use crate::preprocess::{resample_plane, to_chw, Letterbox, Normalization, PadAlign};
use crate::runtime::{load_session, ModelInfo, RuntimeConfig};

/// A MiDaS-family network (`midas-small`, `dpt-hybrid`, `dpt-large`).
///
/// The frame is scaled to fit the square input keeping its aspect ratio and centred on
/// padding (SPEC §2.1); the output is cropped back to the frame's part and resized to the
/// frame.
pub struct MidasDepth {
    session: Session,
    io: DepthIo,
    norm: Normalization,
    name: String,
    buffer: Vec<f32>,
}

impl MidasDepth {
    /// Loads `path` with the contract of `preset`. Mean and std come from the model's
    /// `mean`/`std` metadata (three comma-separated numbers) where present.
    pub fn load(path: &Path, preset: DepthPreset, runtime: &RuntimeConfig, input_size: Option<[u32; 2]>) -> Result<Self> {
        let (size, mut norm) = match preset {
            DepthPreset::MidasSmall => (256, Normalization::IMAGENET),
            _ => (384, Normalization::HALF),
        };
        let session = load_session(path, runtime)?;
        let info = ModelInfo::of(&session, path);
        let io = DepthIo::check_sized(&info, preset.as_str(), (size, size), input_size)?;
        if let Some(mean) = info.metadata.get("mean").and_then(|s| parse_triple(s)) {
            norm.mean = mean;
        }
        if let Some(std) = info.metadata.get("std").and_then(|s| parse_triple(s)) {
            norm.std = std;
        }
        Ok(MidasDepth { session, io, norm, name: preset.as_str().to_owned(), buffer: Vec::new() })
    }
}

fn parse_triple(s: &str) -> Option<[f32; 3]> {
    let v: Vec<f32> = s
        .trim_matches(|c| c == '[' || c == ']' || c == '(' || c == ')')
        .split(',')
        .map(|p| p.trim().parse().ok())
        .collect::<Option<_>>()?;
    v.try_into().ok()
}

impl DepthEstimator for MidasDepth {
    fn name(&self) -> &str {
        &self.name
    }

    fn kind(&self) -> DepthKind {
        DepthKind::RelativeInverse
    }

    fn estimate(&mut self, frame: &RgbImage) -> Result<DepthMap> {
        let (w, h) = self.io.input_size;
        let lb = Letterbox::fit(frame.width(), frame.height(), w, h, PadAlign::Centre);
        // Pad with the mean colour, which normalises to zero.
        let pad = (self.norm.mean[1] / self.norm.scale).round().clamp(0.0, 255.0) as u8;
                to_chw(frame, &lb, &self.norm, pad, &mut self.buffer);
        let (plane, out_w) = run_depth(&mut self.session, &self.io, &self.name, &self.buffer)?;
        // The output may be at a different resolution than the input: scale the crop with it.
        let out_h = plane.len() / out_w;
        let (kx, ky) = (out_w as f32 / w as f32, out_h as f32 / h as f32);
        let rect = (lb.pad_x as f32 * kx, lb.pad_y as f32 * ky, lb.inner_w as f32 * kx, lb.inner_h as f32 * ky);
        let data = resample_plane(&plane, out_w, rect, frame.width() as usize, frame.height() as usize);
        Ok(DepthMap { width: frame.width(), height: frame.height(), data, kind: DepthKind::RelativeInverse })
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn parses_mean_triples() {
        assert_eq!(super::parse_triple("[0.5, 0.25, 1]"), Some([0.5, 0.25, 1.0]));
        assert_eq!(super::parse_triple("0.5,x,1"), None);
    }
}
