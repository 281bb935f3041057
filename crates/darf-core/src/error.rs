//! The library's one error type.

use std::path::PathBuf;

/// Everything that can go wrong in darf-core, each variant naming what was wrong.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// ONNX Runtime's shared library could not be found or loaded, or has the wrong version.
    #[error("ONNX Runtime: {detail}; run `./scripts/setup.sh` to fetch ONNX Runtime {version}, or point ORT_DYLIB_PATH at libonnxruntime.so {version}")]
    Runtime { detail: String, version: &'static str },

    /// A model file is missing or cannot be opened.
    #[error("model {path}: {detail}")]
    Model { path: PathBuf, detail: String },

    /// A model loaded but its inputs or outputs are not what its preset expects.
    #[error("model {path} does not match the {preset} contract: {detail}")]
    Contract { path: PathBuf, preset: String, detail: String },

    /// ONNX Runtime failed while running a model.
    #[error("inference with {model}: {detail}")]
    Inference { model: String, detail: String },

    /// An input image could not be read or is unusable.
    #[error("image {source_name}: {detail}")]
    Image { source_name: String, detail: String },

    /// A video file or stream could not be opened, decoded or written.
    #[error("video {source_name}: {detail}")]
    Video { source_name: String, detail: String },

    /// The configuration is invalid.
    #[error("configuration: {0}")]
    Config(String),

    /// A stream frame whose time does not come after the previous frame's.
    #[error("frame {source_name}: {detail}")]
    Timestamp { source_name: String, detail: String },

    /// A line of a data file (labels, calibration, samples) is malformed.
    #[error("{path}:{line}: {detail}")]
    Parse { path: PathBuf, line: usize, detail: String },

    /// A file could not be read or written.
    #[error("{path}: {error}")]
    Io { path: PathBuf, error: std::io::Error },
}

/// Result alias for darf-core.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn inference(model: &str, err: impl std::fmt::Display) -> Self {
        Error::Inference { model: model.to_owned(), detail: err.to_string() }
    }
}
