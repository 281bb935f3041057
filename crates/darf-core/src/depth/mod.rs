//! Monocular depth estimation behind one trait.
//!
//! Every estimator returns a [`DepthMap`] at frame resolution (depth pixel `(x, y)` is frame
//! pixel `(x, y)`) and says what its values mean ([`DepthKind`]).

mod midas;
mod pydnet;
mod rtmonodepth;

use std::path::Path;
use std::str::FromStr;

use image::RgbImage;
use serde::{Deserialize, Serialize};

pub use midas::MidasDepth;
pub use pydnet::PyDNet;
pub use rtmonodepth::RtMonoDepth;

use crate::error::{Error, Result};
use crate::runtime::{run_image_model, ModelInfo, RuntimeConfig, TensorInfo};

/// What the values of a depth map mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthKind {
    /// Larger is nearer; right only up to an unknown scale and shift per frame (MiDaS, DPT).
    RelativeInverse,
    /// Metres along the optical axis.
    Metric,
}

/// A depth map at frame resolution, row-major.
#[derive(Debug, Clone)]
pub struct DepthMap {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
    pub kind: DepthKind,
}

impl DepthMap {
    /// The map normalised per frame to `[0, 1]` with 1 = nearest (SPEC §2.2).
    ///
    /// Metric depth is inverted first, so both kinds normalise the same quantity.
    pub fn nearness(&self) -> Vec<f32> {
        let scale = self.nearness_scale();
        self.data.iter().map(|&v| scale.apply(v)).collect()
    }

    /// The per-frame map from depth values to nearness, for normalising only the pixels a
    /// caller needs (the boxes of a frame's objects) instead of the whole map.
    pub fn nearness_scale(&self) -> NearnessScale {
        NearnessScale::of(&self.data, self.kind)
    }

    /// The value at frame pixel `(x, y)`.
    pub fn at(&self, x: u32, y: u32) -> f32 {
        self.data[(y * self.width + x) as usize]
    }
}

/// `n = (inverse depth − min) / (max − min)` of one frame (SPEC §2.2); a constant map gives 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NearnessScale {
    kind: DepthKind,
    lo: f32,
    range: f32,
}

impl NearnessScale {
    /// The scale of a map's `values` of kind `kind` (a whole depth map, or one resampled).
    pub fn of(values: &[f32], kind: DepthKind) -> Self {
        let (lo, hi) = match kind {
            DepthKind::RelativeInverse => values
                .iter()
                .copied()
                .filter(|v| v.is_finite())
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v))),
            // `1 / max(v, 1e-3)` never grows with `v` and is never NaN (a NaN takes the floor),
            // so its extremes are those of the clamped depth: two divisions, not one a pixel.
            DepthKind::Metric => {
                let (near, far) = values
                    .iter()
                    .map(|&v| v.max(1e-3))
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |(near, far), v| (near.min(v), far.max(v)));
                if values.is_empty() {
                    (f32::INFINITY, f32::NEG_INFINITY)
                } else {
                    (1.0 / far, 1.0 / near)
                }
            }
        };
        let range = hi - lo;
        let range = if range.is_finite() && range > 0.0 { range } else { 0.0 };
        NearnessScale { kind, lo, range }
    }

    /// Whether the map was constant (or had no finite value): every nearness is then 0.
    pub fn is_flat(&self) -> bool {
        self.range == 0.0
    }

    fn inverse(kind: DepthKind, v: f32) -> f32 {
        match kind {
            DepthKind::RelativeInverse => v,
            DepthKind::Metric => 1.0 / v.max(1e-3),
        }
    }

    /// The nearness of one depth value (0 for a non-finite one).
    pub fn apply(&self, v: f32) -> f32 {
        let inverse = Self::inverse(self.kind, v);
        if self.range > 0.0 && inverse.is_finite() {
            (inverse - self.lo) / self.range
        } else {
            0.0
        }
    }
}

/// A depth network.
///
/// Implement this to plug in a new depth model: estimate one frame, say what the values mean.
pub trait DepthEstimator: Send {
    /// Short name for logs and output, e.g. `rtmonodepth`.
    fn name(&self) -> &str;
    /// What the returned maps mean.
    fn kind(&self) -> DepthKind;
    /// Depth of one RGB frame, at the frame's resolution.
    fn estimate(&mut self, frame: &RgbImage) -> Result<DepthMap>;
}

/// The depth networks darf knows how to feed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthPreset {
    /// MiDaS v2.1 small: 256×256, ImageNet mean/std, relative inverse depth.
    MidasSmall,
    /// DPT-Hybrid: 384×384, mean/std 0.5, relative inverse depth (the thesis's choice).
    DptHybrid,
    /// DPT-Large: 384×384, mean/std 0.5, relative inverse depth.
    DptLarge,
    /// RT-MonoDepth-S trained on KITTI: 640×192, metric depth.
    Rtmonodepth,
    /// Mobile PyDNet trained on KITTI: 640×192 in, half-resolution relative inverse depth out.
    Pydnet,
}

impl DepthPreset {
    pub const ALL: [DepthPreset; 5] =
        [DepthPreset::MidasSmall, DepthPreset::DptHybrid, DepthPreset::DptLarge, DepthPreset::Rtmonodepth, DepthPreset::Pydnet];

    pub fn as_str(&self) -> &'static str {
        match self {
            DepthPreset::MidasSmall => "midas-small",
            DepthPreset::DptHybrid => "dpt-hybrid",
            DepthPreset::DptLarge => "dpt-large",
            DepthPreset::Rtmonodepth => "rtmonodepth",
            DepthPreset::Pydnet => "pydnet",
        }
    }

    /// The file this preset's model is looked for under in the models directory. RT-MonoDepth-S
    /// is its int8 copy where this CPU runs int8 without saturating, else its fp32 one (see
    /// [`crate::runtime::int8_saturates`]). [`crate::Config::depth_model_path`] takes the
    /// variant setup picked for this CPU before either.
    pub fn default_file(&self) -> &'static str {
        match self {
            DepthPreset::MidasSmall => "midas_v21_small_256.onnx",
            DepthPreset::DptHybrid => "dpt_hybrid_384.onnx",
            DepthPreset::DptLarge => "dpt_large_384.onnx",
            DepthPreset::Rtmonodepth if crate::runtime::int8_saturates() => "rtmonodepth_s_dyn.onnx",
            DepthPreset::Rtmonodepth => "rtmonodepth_s_dyn_int8.onnx",
            DepthPreset::Pydnet => "pydnet_mobile_kitti_192x640.onnx",
        }
    }

    /// Loads the model at `path` with this preset's contract.
    pub fn load(&self, path: &Path, runtime: &RuntimeConfig) -> Result<Box<dyn DepthEstimator>> {
        self.load_sized(path, runtime, None)
    }

    /// [`load`](Self::load), running a model with free input dims at `input_size` (`[w, h]`; the
    /// network's downsampling decides which sizes it takes) instead of the preset's size; a
    /// fixed-size model must match it.
    pub fn load_sized(&self, path: &Path, runtime: &RuntimeConfig, input_size: Option<[u32; 2]>) -> Result<Box<dyn DepthEstimator>> {
        Ok(match self {
            DepthPreset::Rtmonodepth => Box::new(RtMonoDepth::load(path, runtime, input_size)?),
            DepthPreset::Pydnet => Box::new(PyDNet::load(path, runtime, input_size)?),
            _ => Box::new(MidasDepth::load(path, *self, runtime, input_size)?),
        })
    }
}

impl std::fmt::Display for DepthPreset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for DepthPreset {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        DepthPreset::ALL.into_iter().find(|p| p.as_str() == s).ok_or_else(|| {
            let names: Vec<_> = DepthPreset::ALL.iter().map(|p| p.as_str()).collect();
            Error::Config(format!("unknown depth preset `{s}` (known: {})", names.join(", ")))
        })
    }
}

/// The single image input and single depth output of a depth network, checked against
/// what a preset expects: input `[1, 3, H, W]`, output `[1, H', W']` or `[1, 1, H', W']`.
pub(crate) struct DepthIo {
    pub input: String,
    pub output: String,
    /// Input size `(w, h)`: the model's where fixed, else the preset's.
    pub input_size: (u32, u32),
}

impl DepthIo {
    /// [`check_scaled`](Self::check_scaled) of a network with a full-resolution output at a
    /// requested size: the size free dims take, and the size fixed dims must have.
    pub fn check_sized(info: &ModelInfo, preset: &str, default: (u32, u32), requested: Option<[u32; 2]>) -> Result<Self> {
        DepthIo::check_sized_scaled(info, preset, default, requested, 1)
    }

    /// [`check_sized`](Self::check_sized) for a network whose output is `1 / output_div` of
    /// its input's size.
    pub fn check_sized_scaled(
        info: &ModelInfo,
        preset: &str,
        default: (u32, u32),
        requested: Option<[u32; 2]>,
        output_div: u32,
    ) -> Result<Self> {
        let Some([w, h]) = requested else { return DepthIo::check_scaled(info, preset, default, output_div) };
        let refuse = |detail: String| Error::Contract { path: info.path.clone(), preset: preset.to_owned(), detail };
        if w == 0 || h == 0 || w % 16 != 0 || h % 16 != 0 {
            return Err(refuse(format!("depth.input_size {w}×{h}: both sides must be positive multiples of 16")));
        }
        let io = DepthIo::check_scaled(info, preset, (w, h), output_div)?;
        if io.input_size != (w, h) {
            return Err(refuse(format!(
                "its input is fixed at {}×{}, so depth.input_size {w}×{h} needs a model with free input dims",
                io.input_size.0, io.input_size.1
            )));
        }
        Ok(io)
    }

    /// Checks a model's one input `[1, 3, H, W]` and its depth output `[1, H', W']` or
    /// `[1, 1, H', W']`, `1 / output_div` of the input's size; `expected` is the size free
    /// input dims take.
    pub fn check_scaled(info: &ModelInfo, preset: &str, expected: (u32, u32), output_div: u32) -> Result<Self> {
        let (ew, eh) = expected;
        let (ow, oh) = (ew / output_div, eh / output_div);
        let want_in = format!("[1, 3, {eh}, {ew}]");
        let want_out = format!("[1, {oh}, {ow}] or [1, 1, {oh}, {ow}]");
        let refuse = |detail: String| Error::Contract { path: info.path.clone(), preset: preset.to_owned(), detail };
        let shapes = |t: &[TensorInfo]| t.iter().map(|t| format!("{} {}", t.name, t.shape_string())).collect::<Vec<_>>().join(", ");
        let (input, output) = match (info.inputs.as_slice(), info.outputs.as_slice()) {
            ([i], [o, ..]) => (i, o),
            _ => {
                return Err(refuse(format!(
                    "expected one input {want_in} and a depth output {want_out}, the model has inputs ({}) and outputs ({})",
                    shapes(&info.inputs),
                    shapes(&info.outputs)
                )))
            }
        };
        let dims = &input.shape;
        let ok_in = dims.len() == 4 && matches!(dims[0], None | Some(1)) && dims[1] == Some(3);
        if !ok_in {
            return Err(refuse(format!("input `{}` is {}, expected {want_in}", input.name, input.shape_string())));
        }
        let size = (
            dims[3].map_or(ew, |v| v as u32),
            dims[2].map_or(eh, |v| v as u32),
        );
        let out = &output.shape;
        let spatial = match out.len() {
            3 if matches!(out[0], None | Some(1)) => Some((out[2], out[1])),
            4 if matches!(out[0], None | Some(1)) && matches!(out[1], None | Some(1)) => Some((out[3], out[2])),
            _ => None,
        };
        let matches_input = |d: Option<i64>, want: u32| d.is_none_or(|v| v == (want / output_div) as i64);
        match spatial {
            Some((w, h)) if matches_input(w, size.0) && matches_input(h, size.1) => {}
            _ => {
                return Err(refuse(format!(
                    "output `{}` is {}, expected {} for input {}",
                    output.name,
                    output.shape_string(),
                    format_args!("[1, {h}, {w}] or [1, 1, {h}, {w}]", h = size.1 / output_div, w = size.0 / output_div),
                    input.shape_string()
                )))
            }
        }
        Ok(DepthIo { input: input.name.clone(), output: output.name.clone(), input_size: size })
    }
}

/// Runs a depth session on a prepared `[1, 3, h, w]` tensor; returns the output plane and its width.
pub(crate) fn run_depth(
    session: &mut ort::session::Session,
    io: &DepthIo,
    model: &str,
    tensor: &[f32],
) -> Result<(Vec<f32>, usize)> {
    let (w, h) = io.input_size;
    let (shape, data) =
        run_image_model(session, model, &io.input, [1, 3, h as usize, w as usize], tensor, &io.output)?;
    let out_w = shape.last().copied().unwrap_or(0).max(0) as usize;
    if out_w == 0 || data.len() % out_w != 0 {
        return Err(Error::inference(model, format!("unexpected output shape {shape:?}")));
    }
    Ok((data, out_w))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metric_extremes_match_the_inverse_of_every_pixel() {
        let values = [4.0, 0.5, f32::NAN, 80.0, 0.0, -3.0, f32::INFINITY, 1e-4, 12.5];
        for slice in [&values[..], &values[..1], &values[3..4], &values[6..7], &[][..]] {
            let naive = slice
                .iter()
                .map(|&v| 1.0 / v.max(1e-3))
                .filter(|v: &f32| v.is_finite())
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
            let range = naive.1 - naive.0;
            let scale = NearnessScale::of(slice, DepthKind::Metric);
            assert_eq!(scale.range, if range.is_finite() && range > 0.0 { range } else { 0.0 }, "{slice:?}");
            if scale.range > 0.0 {
                assert_eq!(scale.lo, naive.0, "{slice:?}");
            }
        }
    }
}
