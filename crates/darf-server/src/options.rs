//! Command-line options: the same model options as `darf-cli`, plus the server's own.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, Parser};
use darf_core::depth::DepthPreset;
use darf_core::Config;

use crate::Settings;

/// Serve DARF over HTTP and WebSocket: frames in, objects with distances in metres out.
#[derive(Debug, Parser)]
#[command(name = "darf-server", version, about)]
pub struct ServerArgs {
    #[command(flatten)]
    pub model: ModelArgs,

    /// Address to listen on (port 0 picks a free port, printed at start).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,

    /// Inference worker threads, each with its own copy of the models.
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64))]
    pub workers: u16,

    /// Bearer token every /v1 route requires (unset: no authentication).
    #[arg(long, env = "DARF_TOKEN", value_name = "TOKEN", hide_env_values = true)]
    pub token: Option<String>,

    /// Largest accepted request body or WebSocket message, in bytes.
    #[arg(long, value_name = "BYTES", default_value_t = 16 * 1024 * 1024)]
    pub max_body_bytes: usize,

    /// Largest accepted image, in pixels (width × height).
    #[arg(long, value_name = "PIXELS", default_value_t = 8192 * 8192)]
    pub max_pixels: u64,

    /// HTTP frames that may wait for a worker before requests get 503.
    #[arg(long, value_name = "N", default_value_t = 32)]
    pub http_queue: usize,

    /// Frames a stream may hold waiting for a worker (real-time mode drops the oldest beyond it).
    #[arg(long, value_name = "N", default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub stream_queue: u32,

    /// Seconds a client may take to send a request body or accept a message before it is dropped.
    #[arg(long, value_name = "SECONDS", default_value_t = 30)]
    pub io_timeout: u64,
}

impl ServerArgs {
    pub fn settings(&self) -> Settings {
        Settings {
            workers: usize::from(self.workers),
            token: self.token.clone().filter(|t| !t.is_empty()),
            max_body_bytes: self.max_body_bytes,
            max_pixels: self.max_pixels,
            http_queue: self.http_queue.max(1),
            stream_queue: self.stream_queue as usize,
            io_timeout: Duration::from_secs(self.io_timeout.max(1)),
        }
    }
}

/// Where the models are and how the pipeline is configured (as in `darf-cli`).
#[derive(Debug, Clone, Args)]
pub struct ModelArgs {
    /// Directory holding the models.
    #[arg(long, env = "DARF_MODELS", value_name = "DIR")]
    pub models: Option<PathBuf>,

    /// Depth network preset: midas-small, dpt-hybrid, dpt-large, rtmonodepth.
    #[arg(long, value_name = "PRESET")]
    pub depth: Option<DepthPreset>,

    /// Depth model file (default: the preset's file in the models directory).
    #[arg(long, value_name = "PATH")]
    pub depth_model: Option<PathBuf>,

    /// Detector model file (Ultralytics or YOLOX ONNX export).
    #[arg(long, value_name = "PATH")]
    pub detector: Option<PathBuf>,

    /// Configuration file (TOML); command-line options override it.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,

    /// Skip DARF by default: run the detector on the full frame (requests can still choose).
    #[arg(long)]
    pub no_darf: bool,

    /// Default minimum detection confidence (requests can override it).
    #[arg(long, value_name = "P")]
    pub conf: Option<f32>,

    /// ONNX Runtime intra-op threads per worker (0: one per core).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
}

impl ModelArgs {
    /// Defaults, then the config file, then `DARF_MODELS`/`--models` and the other options.
    pub fn config(&self) -> anyhow::Result<Config> {
        let mut config = match &self.config {
            Some(path) => Config::from_file(path)?,
            None => Config::default(),
        };
        if let Some(dir) = &self.models {
            config.models_dir = dir.clone();
        }
        if let Some(preset) = self.depth {
            config.depth.preset = preset;
            config.depth.model = None;
        }
        if let Some(path) = &self.depth_model {
            config.depth.model = Some(path.clone());
        }
        if let Some(path) = &self.detector {
            config.detector.model = path.clone();
        }
        if self.no_darf {
            config.darf.enabled = false;
        }
        if let Some(conf) = self.conf {
            config.detector.confidence = conf;
        }
        if let Some(threads) = self.threads {
            config.runtime.intra_threads = threads;
        }
        config.validate()?;
        Ok(config)
    }
}
