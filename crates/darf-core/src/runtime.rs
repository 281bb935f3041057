//! ONNX Runtime, loaded at run time from the library `scripts/setup.sh` fetches.
//!
//! `ort` is built with `load-dynamic`, so nothing links against ONNX Runtime at build time;
//! the shared library is found here once per process and every session shares it.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The ONNX Runtime release whose API level `ort` is built against.
pub const ORT_VERSION: &str = "1.31.1";

/// Whether this CPU's int8 matrix kernels sum u8×s8 products in 16 bits: x86-64 without VNNI
/// (`vpmaddubsw`), where ONNX Runtime's kernels saturate on models quantized without
/// `reduce_range`, as its quantization guide warns. The shipped int8 depth net then loses
/// accuracy (on the shared KITTI frames, depth-metric median 8.9 % against 6.6 % for fp32 on
/// such a CPU; 6.1 % with VNNI), so it is not the default there.
pub fn int8_saturates() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        !(std::arch::is_x86_feature_detected!("avx512vnni") || std::arch::is_x86_feature_detected!("avxvnni"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Untimed runs that timings start after: a session's first two runs take 1.2–1.35× a later
/// one's (RT-MonoDepth-S: 63 and 57 ms, then 47 ms, on 2 cores), its set-up and not its cost.
pub const WARM_UP_RUNS: usize = 2;

/// Where the setup script puts the library, relative to the project root.
const LOCAL_LIB_DIR: &str = ".darf/onnxruntime";

/// Per-session ONNX Runtime options.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RuntimeConfig {
    /// Threads ONNX Runtime uses inside one operator; 0 lets it pick (one per core).
    pub intra_threads: usize,
    /// The depth net's own thread count; 0 takes `intra_threads`.
    pub depth_threads: usize,
    /// The detector's own thread count; 0 takes `intra_threads`.
    pub detector_threads: usize,
    /// Graph optimisation before the first run.
    pub optimization: Optimization,
    /// Plan each input shape's memory once and reuse the plan on later runs.
    pub memory_pattern: bool,
    /// Idle intra-op threads spin before they sleep. Off by default: the depth net's and the
    /// detector's pools take turns, and each one's spinning took the cores the other needed
    /// (spinning on made the pipeline 20–28 % slower on 2 cores).
    pub spinning: bool,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        RuntimeConfig {
            intra_threads: 0,
            depth_threads: 0,
            detector_threads: 0,
            optimization: Optimization::All,
            memory_pattern: true,
            spinning: false,
        }
    }
}

impl RuntimeConfig {
    /// The settings of the depth net's session: its own thread count where set.
    pub fn for_depth(&self) -> RuntimeConfig {
        self.with_threads(self.depth_threads)
    }

    /// The settings of the detector's session: its own thread count where set.
    pub fn for_detector(&self) -> RuntimeConfig {
        self.with_threads(self.detector_threads)
    }

    fn with_threads(&self, threads: usize) -> RuntimeConfig {
        let intra_threads = if threads > 0 { threads } else { self.intra_threads };
        RuntimeConfig { intra_threads, ..self.clone() }
    }
}

/// ONNX Runtime's graph optimisation levels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Optimization {
    Disable,
    /// Constant folding and redundant node removal.
    Basic,
    /// Also operator fusions.
    Extended,
    /// Also memory layout changes.
    All,
}

impl From<Optimization> for GraphOptimizationLevel {
    fn from(level: Optimization) -> Self {
        match level {
            Optimization::Disable => GraphOptimizationLevel::Disable,
            Optimization::Basic => GraphOptimizationLevel::Level1,
            Optimization::Extended => GraphOptimizationLevel::Level2,
            Optimization::All => GraphOptimizationLevel::All,
        }
    }
}

static ENVIRONMENT: OnceLock<std::result::Result<Environment, String>> = OnceLock::new();

/// Finds the ONNX Runtime library: `ORT_DYLIB_PATH`, else `.darf/onnxruntime/` in the
/// working directory or any parent of it or of the running executable.
pub fn find_library() -> Option<PathBuf> {
    if let Some(path) = std::env::var_os("ORT_DYLIB_PATH") {
        return Some(PathBuf::from(path));
    }
    find_local(&Path::new(LOCAL_LIB_DIR).join("libonnxruntime.so"))
}

/// Where the setup script puts models it derives from the shared ones, relative to the
/// project root.
pub const LOCAL_MODELS_DIR: &str = ".darf/models";

/// The RT-MonoDepth-S variant setup picked for this CPU (`scripts/depth_variants.py`): the
/// fastest here of the shared nets, their copies with the last decoder stage at half
/// resolution and copies with 7-bit int8 weights, among those that range the labelled KITTI
/// frames within a point of the fp32 net. Its measurements are in `rtmonodepth.json` beside it.
pub const DEPTH_SETUP_FILE: &str = "rtmonodepth.onnx";

/// `relative` (a path under the project root, such as `.darf/…`) in the working directory or
/// any parent of it or of the running executable.
pub fn find_local(relative: &Path) -> Option<PathBuf> {
    let mut starts = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        starts.push(cwd);
    }
    if let Ok(exe) = std::env::current_exe() {
        if let Some(dir) = exe.parent() {
            starts.push(dir.to_path_buf());
        }
    }
    find_under(&starts, relative)
}

/// `relative` under the first of `starts` or their parents that has it.
fn find_under(starts: &[PathBuf], relative: &Path) -> Option<PathBuf> {
    starts.iter().flat_map(|start| start.ancestors()).map(|dir| dir.join(relative)).find(|candidate| candidate.exists())
}

/// The process-wide ONNX Runtime environment, loading the library on first use.
pub fn environment() -> Result<&'static Environment> {
    let env = ENVIRONMENT.get_or_init(|| {
        let path = find_library().ok_or_else(|| {
            format!("libonnxruntime.so not found (looked at ORT_DYLIB_PATH and {LOCAL_LIB_DIR}/ in this directory and its parents)")
        })?;
        let builder = ort::init_from(&path).map_err(|e| e.to_string())?;
        builder.with_name("darf").build().map_err(|e| format!("{}: {e}", path.display()))
    });
    env.as_ref().map_err(|detail| Error::Runtime { detail: detail.clone(), version: ORT_VERSION })
}

/// Opens a model file as an ONNX Runtime session.
pub fn load_session(path: &Path, config: &RuntimeConfig) -> Result<Session> {
    if !path.is_file() {
        return Err(Error::Model { path: path.to_owned(), detail: "file not found".into() });
    }
    let env = environment()?;
    let model_err = |e: &dyn std::fmt::Display| Error::Model { path: path.to_owned(), detail: e.to_string() };
    let mut builder = Session::builder(env)
        .map_err(|e| model_err(&e))?
        .with_optimization_level(config.optimization.into())
        .map_err(|e| model_err(&e))?
        .with_memory_pattern(config.memory_pattern)
        .map_err(|e| model_err(&e))?
        .with_intra_op_spinning(config.spinning)
        .map_err(|e| model_err(&e))?;
    if config.intra_threads > 0 {
        builder = builder.with_intra_threads(config.intra_threads).map_err(|e| model_err(&e))?;
    }
    builder.commit_from_file(path).map_err(|e| model_err(&e))
}

/// A tensor's name and shape as the model declares it; dynamic dimensions are `None`.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorInfo {
    pub name: String,
    pub shape: Vec<Option<i64>>,
}

impl TensorInfo {
    /// The shape written like `[1, 3, ?, ?]`.
    pub fn shape_string(&self) -> String {
        let dims: Vec<String> =
            self.shape.iter().map(|d| d.map_or_else(|| "?".to_owned(), |v| v.to_string())).collect();
        format!("[{}]", dims.join(", "))
    }
}

/// What a loaded model declares about itself.
#[derive(Debug, Clone)]
pub struct ModelInfo {
    pub path: PathBuf,
    pub inputs: Vec<TensorInfo>,
    pub outputs: Vec<TensorInfo>,
    pub metadata: HashMap<String, String>,
}

impl ModelInfo {
    /// Reads the inputs, outputs and custom metadata of a session.
    pub fn of(session: &Session, path: &Path) -> Self {
        let info = |outlets: &[ort::value::Outlet]| {
            outlets
                .iter()
                .map(|o| TensorInfo {
                    name: o.name().to_owned(),
                    shape: o
                        .dtype()
                        .tensor_shape()
                        .map(|s| s.iter().map(|&d| (d > 0).then_some(d)).collect())
                        .unwrap_or_default(),
                })
                .collect::<Vec<_>>()
        };
        let mut metadata = HashMap::new();
        if let Ok(meta) = session.metadata() {
            for key in meta.custom_keys().unwrap_or_default() {
                if let Some(value) = meta.custom(&key) {
                    metadata.insert(key, value);
                }
            }
        }
        ModelInfo {
            path: path.to_owned(),
            inputs: info(session.inputs()),
            outputs: info(session.outputs()),
            metadata,
        }
    }

    /// Model name for messages: the file name.
    pub fn display_name(&self) -> String {
        self.path.file_name().map_or_else(|| self.path.display().to_string(), |n| n.to_string_lossy().into_owned())
    }
}

/// Runs a single-input model on an `NCHW` f32 tensor and copies out one f32 output with its shape.
pub(crate) fn run_image_model(
    session: &mut Session,
    model: &str,
    input: &str,
    shape: [usize; 4],
    data: &[f32],
    output: &str,
) -> Result<(Vec<i64>, Vec<f32>)> {
    let value = ort::value::TensorRef::from_array_view((shape, data)).map_err(|e| Error::inference(model, e))?;
    let outputs = session.run(ort::inputs![input => value]).map_err(|e| Error::inference(model, e))?;
    let value = outputs
        .get(output)
        .ok_or_else(|| Error::inference(model, format!("the model produced no output named `{output}`")))?;
    let (out_shape, out) = value.try_extract_tensor::<f32>().map_err(|e| Error::inference(model, e))?;
    Ok((out_shape.to_vec(), out.to_vec()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_local_file_is_found_from_any_folder_below_the_project_root() {
        let root = std::env::temp_dir().join(format!("darf-find-local-{}", std::process::id()));
        let deep = root.join("crates/x/src");
        std::fs::create_dir_all(&deep).unwrap();
        std::fs::create_dir_all(root.join(LOCAL_MODELS_DIR)).unwrap();
        let relative = Path::new(LOCAL_MODELS_DIR).join(DEPTH_SETUP_FILE);
        assert_eq!(find_under(&[deep.clone()], &relative), None);
        std::fs::write(root.join(&relative), b"model").unwrap();
        assert_eq!(find_under(&[deep], &relative), Some(root.join(&relative)));
        std::fs::remove_dir_all(&root).unwrap();
    }
}
