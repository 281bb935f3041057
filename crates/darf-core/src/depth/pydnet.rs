//! Mobile PyDNet: relative inverse depth for outdoor frames from a stretched 640×192 input.
//!
//! The network outputs negative disparity at half its input's resolution: `−output` is
//! inverse depth up to an unknown scale (KITTI-trained, not calibrated to metres), the same
//! kind as MiDaS's, so ranging needs the road-plane fit (`fused`, with a camera) or a
//! calibration for metres.

use std::path::Path;

use image::RgbImage;
use ort::session::Session;

use super::{run_depth, DepthEstimator, DepthIo, DepthKind, DepthMap};
use crate::error::Result;
use crate::preprocess::{resample_plane, to_chw, Letterbox, Normalization};
use crate::runtime::{load_session, ModelInfo, RuntimeConfig};

/// Mobile PyDNet (`pydnet_mobile_kitti_192x640.onnx`).
pub struct PyDNet {
    session: Session,
    io: DepthIo,
    buffer: Vec<f32>,
}

impl PyDNet {
    /// Loads the model; its input is fixed at 640×192, so `input_size` must be that or `None`.
    pub fn load(path: &Path, runtime: &RuntimeConfig, input_size: Option<[u32; 2]>) -> Result<Self> {
        let session = load_session(path, runtime)?;
        let info = ModelInfo::of(&session, path);
        let io = DepthIo::check_sized_scaled(&info, "pydnet", (640, 192), input_size, 2)?;
        Ok(PyDNet { session, io, buffer: Vec::new() })
    }
}

impl DepthEstimator for PyDNet {
    fn name(&self) -> &str {
        "pydnet"
    }

    fn kind(&self) -> DepthKind {
        DepthKind::RelativeInverse
    }

    fn estimate(&mut self, frame: &RgbImage) -> Result<DepthMap> {
        let (w, h) = self.io.input_size;
        let lb = Letterbox::stretch(frame.width(), frame.height(), w, h);
        to_chw(frame, &lb, &Normalization::UNIT, 0, &mut self.buffer);
        let (mut plane, out_w) = run_depth(&mut self.session, &self.io, "pydnet", &self.buffer)?;
        let out_h = plane.len() / out_w;
        for v in &mut plane {
            *v = -*v;
        }
        let data = resample_plane(&plane, out_w, (0.0, 0.0, out_w as f32, out_h as f32), frame.width() as usize, frame.height() as usize);
        Ok(DepthMap { width: frame.width(), height: frame.height(), data, kind: DepthKind::RelativeInverse })
    }
}
