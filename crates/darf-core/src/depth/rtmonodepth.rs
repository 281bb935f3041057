//! RT-MonoDepth-S: metric depth for a KITTI-like camera from a stretched 640×192 input (or
//! another size, for the export with free input dims).

use std::path::Path;

use image::RgbImage;
use ort::session::Session;

use super::{run_depth, DepthEstimator, DepthIo, DepthKind, DepthMap};
use crate::error::Result;
use crate::preprocess::{resample_plane, to_chw, Letterbox, Normalization};
use crate::runtime::{load_session, ModelInfo, RuntimeConfig};

/// Monodepth2 disparity range the network was trained with (0.1 m to 100 m).
const MIN_DISP: f32 = 0.01;
const MAX_DISP: f32 = 10.0;
/// Scale from the network's stereo baseline units to metres.
const STEREO_SCALE: f32 = 5.4;

/// RT-MonoDepth-S (`rtmonodepth_s_640x192.onnx`, its exports with free input dims, or the
/// variant of them setup picked for this CPU, [`crate::runtime::DEPTH_SETUP_FILE`]).
pub struct RtMonoDepth {
    session: Session,
    io: DepthIo,
    buffer: Vec<f32>,
}

impl RtMonoDepth {
    /// Loads the model; one with free input dims runs at `input_size` (`[w, h]`), else 640×192.
    pub fn load(path: &Path, runtime: &RuntimeConfig, input_size: Option<[u32; 2]>) -> Result<Self> {
        let session = load_session(path, runtime)?;
        let info = ModelInfo::of(&session, path);
        let io = DepthIo::check_sized(&info, "rtmonodepth", (640, 192), input_size)?;
        Ok(RtMonoDepth { session, io, buffer: Vec::new() })
    }
}

/// Metres from the network's sigmoid disparity: `5.4 / (0.01 + 9.99·disp)`.
#[inline]
pub fn depth_from_disparity(disp: f32) -> f32 {
    STEREO_SCALE / (MIN_DISP + (MAX_DISP - MIN_DISP) * disp)
}

impl DepthEstimator for RtMonoDepth {
    fn name(&self) -> &str {
        "rtmonodepth"
    }

    fn kind(&self) -> DepthKind {
        DepthKind::Metric
    }

    fn estimate(&mut self, frame: &RgbImage) -> Result<DepthMap> {
        let (w, h) = self.io.input_size;
        let lb = Letterbox::stretch(frame.width(), frame.height(), w, h);
        to_chw(frame, &lb, &Normalization::UNIT, 0, &mut self.buffer);
        let (plane, out_w) = run_depth(&mut self.session, &self.io, "rtmonodepth", &self.buffer)?;
        let out_h = plane.len() / out_w;
        // Interpolate disparity, not depth: it is what the network predicts smoothly.
        let mut data = resample_plane(
            &plane,
            out_w,
            (0.0, 0.0, out_w as f32, out_h as f32),
            frame.width() as usize,
            frame.height() as usize,
        );
        for v in &mut data {
            *v = depth_from_disparity(*v);
        }
        Ok(DepthMap { width: frame.width(), height: frame.height(), data, kind: DepthKind::Metric })
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn disparity_range_is_point_one_to_hundred_metres() {
        assert!((super::depth_from_disparity(1.0) - 0.54).abs() < 1e-4);
        assert!((super::depth_from_disparity(0.0) - 540.0).abs() < 1e-2);
    }
}
