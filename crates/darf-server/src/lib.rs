//! # darf-server
//!
//! The DARF pipeline as a service: `POST /v1/detect` for single frames, `GET /v1/stream`
//! (WebSocket) for camera streams, `/v1/cameras` for sources the server pulls itself, a viewer
//! page at `/`, plus health, readiness, metrics and configuration routes.
//! The API is described in `openapi.yaml` beside this crate's `Cargo.toml`.
//!
//! Models load once, in [`Server::start`], into dedicated worker threads; the async runtime only
//! moves bytes. Frames reach the workers through a round-robin [`workers::Scheduler`], so one
//! busy stream cannot starve the others or the HTTP endpoint.

pub mod cameras;
pub mod cluster;
pub mod error;
pub mod http;
pub mod listen;
pub mod live;
pub mod metrics;
pub mod options;
pub mod pushed;
pub mod recording;
pub mod stream;
pub mod uploads;
pub mod viewer;
pub mod workers;

use std::future::Future;
use std::sync::atomic::{AtomicBool, AtomicU64};
use std::sync::Arc;
use std::time::Duration;

use darf_core::Config;
use serde::Serialize;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

pub use error::{ApiError, ServerError};
use metrics::Metrics;
use workers::{FrameLimits, Scheduler, Workers};

/// The server's own settings (the pipeline's are in [`Config`]).
#[derive(Debug, Clone, Serialize)]
pub struct Settings {
    pub workers: usize,
    /// Bearer token for the /v1 routes; never serialised.
    #[serde(skip)]
    pub token: Option<String>,
    pub max_body_bytes: usize,
    pub max_pixels: u64,
    pub max_decode_bytes: u64,
    pub http_queue: usize,
    pub stream_queue: usize,
    #[serde(serialize_with = "seconds")]
    pub io_timeout: Duration,
    /// Connections open at once; the next gets 503 `busy`.
    pub max_connections: usize,
    /// Time to send a request's headers, also the longest idle keep-alive.
    #[serde(serialize_with = "seconds")]
    pub header_timeout: Duration,
    /// A stream with no message from the client this long is closed (1001).
    #[serde(serialize_with = "seconds")]
    pub stream_idle_timeout: Duration,
    /// Largest video `POST /v1/uploads` takes, in bytes.
    pub max_upload_bytes: u64,
}

fn seconds<S: serde::Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_f64(d.as_secs_f64())
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            workers: 1,
            token: None,
            max_body_bytes: 16 * 1024 * 1024,
            max_pixels: 8192 * 8192,
            max_decode_bytes: 256 * 1024 * 1024,
            http_queue: 32,
            stream_queue: 4,
            io_timeout: Duration::from_secs(30),
            max_connections: 256,
            header_timeout: Duration::from_secs(10),
            stream_idle_timeout: Duration::from_secs(60),
            max_upload_bytes: 256 * 1024 * 1024,
        }
    }
}

/// State every handler shares.
pub struct App {
    pub config: Config,
    pub settings: Settings,
    pub metrics: Metrics,
    pub scheduler: Arc<Scheduler>,
    /// Cancelled when shutdown begins: streams stop reading and close after their last result.
    pub shutdown: CancellationToken,
    /// Open streams, awaited at shutdown (upgraded connections are outside axum's own tracking).
    pub streams: TaskTracker,
    pub shutting_down: AtomicBool,
    /// Index given to the next HTTP frame.
    pub http_frames: AtomicU64,
    /// The cameras the server pulls.
    pub cameras: cameras::Cameras,
    /// The async runtime, for the cameras' threads to hand results to.
    pub runtime: tokio::runtime::Handle,
    /// Where uploaded videos are kept while their cameras play them; removed at shutdown.
    pub uploads_dir: std::path::PathBuf,
    pub uploads_made: AtomicU64,
    /// The cluster this node is part of (`--nats`), set once after it connects.
    pub cluster: std::sync::OnceLock<Arc<cluster::Cluster>>,
}

/// A started server: models loaded, workers waiting for frames.
pub struct Server {
    app: Arc<App>,
    workers: Workers,
}

impl Server {
    /// Loads the models into `settings.workers` workers; fails if any worker cannot load them.
    pub fn start(mut config: Config, settings: Settings) -> Result<Server, ServerError> {
        config.validate()?;
        // Frames from every client pass through every worker: one self-calibration would mix
        // their cameras, so the server ranges with the configured camera or none.
        let auto = config.camera.as_ref().is_none_or(|c| c.mode == darf_core::ranging::camera::CameraMode::Auto);
        if auto {
            if config.camera.is_some() {
                tracing::warn!("[camera] mode = \"auto\" is not used by the server: its workers see every client's frames");
            }
            config.camera = Some(darf_core::ranging::camera::CameraConfig { mode: darf_core::ranging::camera::CameraMode::Off, ..Default::default() });
        }
        let metrics = Metrics::new()?;
        let scheduler = Arc::new(Scheduler::default());
        let limits = FrameLimits { max_pixels: settings.max_pixels, max_decode_bytes: settings.max_decode_bytes };
        let workers = Workers::start(settings.workers.max(1), &config, Arc::clone(&scheduler), metrics.clone(), limits)?;
        let app = Arc::new(App {
            config,
            settings,
            metrics,
            scheduler,
            shutdown: CancellationToken::new(),
            streams: TaskTracker::new(),
            shutting_down: AtomicBool::new(false),
            http_frames: AtomicU64::new(0),
            cameras: cameras::Cameras::default(),
            runtime: tokio::runtime::Handle::try_current()
                .map_err(|e| ServerError::Io { context: "the server starts inside a Tokio runtime".into(), source: std::io::Error::other(e) })?,
            uploads_dir: std::env::temp_dir().join(format!("darf-server-uploads-{}", std::process::id())),
            uploads_made: AtomicU64::new(0),
            cluster: std::sync::OnceLock::new(),
        });
        Ok(Server { app, workers })
    }

    pub fn app(&self) -> &Arc<App> {
        &self.app
    }

    /// Serves until `signal` resolves, then shuts down gracefully: no new connections, HTTP
    /// requests and stream frames already accepted finish, streams get a close frame, workers exit.
    pub async fn serve(self, listener: Arc<TcpListener>, signal: impl Future<Output = ()> + Send + 'static) -> Result<(), ServerError> {
        let Server { app, workers } = self;
        let router = http::router(Arc::clone(&app));
        let shutdown_app = Arc::clone(&app);
        tokio::spawn(async move {
            signal.await;
            tracing::info!("shutting down: finishing accepted frames");
            shutdown_app.shutting_down.store(true, std::sync::atomic::Ordering::SeqCst);
            shutdown_app.shutdown.cancel();
            // A cluster node hands its cameras back at once, so the others take them over
            // while this one finishes.
            if let Some(cluster) = shutdown_app.cluster.get() {
                cluster.drain(&shutdown_app).await;
            }
        });
        listen::serve(&listener, router, listen::ConnectionLimits::of(&app.settings), app.shutdown.clone()).await;
        app.streams.close();
        app.streams.wait().await;
        // Cameras stop reading; what they queued is still answered.
        let cameras_app = Arc::clone(&app);
        let _ = tokio::task::spawn_blocking(move || cameras_app.cameras.stop_all()).await;
        if let Err(e) = std::fs::remove_dir(&app.uploads_dir) {
            if e.kind() != std::io::ErrorKind::NotFound {
                tracing::warn!("cannot remove the upload folder {}: {e}", app.uploads_dir.display());
            }
        }
        app.scheduler.close();
        // Joining blocks: keep it off the runtime's threads.
        let _ = tokio::task::spawn_blocking(move || workers.join()).await;
        Ok(())
    }
}

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::warn!("cannot listen for Ctrl-C: {e}");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::warn!("cannot listen for SIGTERM: {e}");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = terminate => {}
    }
}
