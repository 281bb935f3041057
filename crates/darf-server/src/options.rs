//! Command-line options: the same model options as `darf-cli`, plus the server's own.

use std::net::SocketAddr;
use std::time::Duration;

use clap::Parser;
pub use darf_core::args::ModelArgs;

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

    /// Memory decoding one frame may take, in bytes: the decoded picture at its own bytes per
    /// pixel, the decoder's working copy and the RGB copy, judged from the header first.
    #[arg(long, value_name = "BYTES", default_value_t = 256 * 1024 * 1024)]
    pub max_decode_bytes: u64,

    /// HTTP frames that may wait for a worker before requests get 503.
    #[arg(long, value_name = "N", default_value_t = 32)]
    pub http_queue: usize,

    /// Frames a stream may hold waiting for a worker (real-time mode drops the oldest beyond it).
    #[arg(long, value_name = "N", default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub stream_queue: u32,

    /// Seconds a client may take to send a request body or accept a message before it is dropped.
    #[arg(long, value_name = "SECONDS", default_value_t = 30)]
    pub io_timeout: u64,

    /// Connections open at once (WebSocket streams included); the next one gets 503 `busy`.
    /// Default: 256, or the process's open-file limit less 32 where that is lower.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
    pub max_connections: Option<u32>,

    /// Seconds a client has to send a request's headers; also how long a keep-alive connection
    /// may sit idle.
    #[arg(long, value_name = "SECONDS", default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    pub header_timeout: u64,

    /// Seconds a stream may go without a message from the client before it is closed.
    #[arg(long, value_name = "SECONDS", default_value_t = 60, value_parser = clap::value_parser!(u64).range(1..))]
    pub stream_idle_timeout: u64,

    /// Largest video `POST /v1/uploads` takes (the viewer's upload), in bytes.
    #[arg(long, value_name = "BYTES", default_value_t = 256 * 1024 * 1024)]
    pub max_upload_bytes: u64,

    /// A TOML file of cameras to pull from the start: `[[camera]]` tables with `id`, `uri` and
    /// optionally `loop` (as `POST /v1/cameras` takes them).
    #[arg(long, value_name = "FILE")]
    pub cameras: Option<std::path::PathBuf>,

    /// Join a cluster through this NATS server (with JetStream), e.g. nats://127.0.0.1:4222:
    /// cameras are shared by all nodes, each run by the one that holds its lease.
    #[arg(long, value_name = "URL", requires = "node_id")]
    pub nats: Option<String>,

    /// This node's name in the cluster (letters, digits, - and _).
    #[arg(long, value_name = "NAME", requires = "nats")]
    pub node_id: Option<String>,

    /// Seconds a camera's lease lasts unrenewed before another node takes the camera over.
    #[arg(long, value_name = "SECONDS", default_value_t = 3.0)]
    pub lease_s: f64,
}

impl ServerArgs {
    /// The cluster to join, if `--nats` is given.
    pub fn cluster(&self) -> Result<Option<crate::cluster::ClusterConfig>, String> {
        let (Some(url), Some(node_id)) = (&self.nats, &self.node_id) else { return Ok(None) };
        if !(self.lease_s.is_finite() && self.lease_s >= 1.0) {
            return Err(format!("--lease-s must be at least 1, got {}", self.lease_s));
        }
        let config = crate::cluster::ClusterConfig { url: url.clone(), node_id: node_id.clone(), lease: Duration::from_secs_f64(self.lease_s) };
        config.check()?;
        Ok(Some(config))
    }

    /// The server's settings; an empty `--token` is refused (a `--token "$TOKEN"` whose
    /// variable is unset would otherwise run the server open).
    pub fn settings(&self) -> Result<Settings, String> {
        if self.token.as_deref().is_some_and(|t| t.trim().is_empty()) {
            return Err("--token (or DARF_TOKEN) is empty: is the variable it comes from unset? Give a token, or leave --token out to run without authentication".into());
        }
        Ok(Settings {
            workers: usize::from(self.workers),
            token: self.token.clone(),
            max_body_bytes: self.max_body_bytes,
            max_pixels: self.max_pixels,
            max_decode_bytes: self.max_decode_bytes,
            http_queue: self.http_queue.max(1),
            stream_queue: self.stream_queue as usize,
            io_timeout: Duration::from_secs(self.io_timeout.max(1)),
            max_connections: self.max_connections.map_or_else(default_max_connections, |n| n as usize),
            header_timeout: Duration::from_secs(self.header_timeout),
            stream_idle_timeout: Duration::from_secs(self.stream_idle_timeout),
            max_upload_bytes: self.max_upload_bytes,
        })
    }
}

/// 256 connections, or fewer where the open-file limit would run out first: each connection is a
/// file descriptor, and the models, logs and the listening socket need some of their own.
fn default_max_connections() -> usize {
    const RESERVED: u64 = 32;
    let mut limit = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit only writes the struct it is given.
    let soft = if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit) } == 0 { limit.rlim_cur } else { libc::RLIM_INFINITY };
    if soft == libc::RLIM_INFINITY {
        return 256;
    }
    (soft.saturating_sub(RESERVED) as usize).clamp(1, 256)
}
