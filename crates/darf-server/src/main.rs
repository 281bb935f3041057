//! `darf-server`: the DARF pipeline over HTTP and WebSocket.

use std::io::{IsTerminal, Write};
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use darf_server::options::ServerArgs;
use darf_server::{shutdown_signal, Server};

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    match run(ServerArgs::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: ServerArgs) -> anyhow::Result<()> {
    let config = args.model.config()?;
    // Bind before loading the models so a taken port fails at once.
    let listener = std::net::TcpListener::bind(args.listen).with_context(|| format!("cannot listen on {}", args.listen))?;
    listener.set_nonblocking(true).context("cannot make the listening socket non-blocking")?;
    let settings = args.settings().map_err(anyhow::Error::msg)?;
    let cluster = args.cluster().map_err(anyhow::Error::msg)?;
    let workers = settings.workers;
    let cameras = match &args.cameras {
        Some(path) => darf_server::cameras::read_camera_file(path).map_err(anyhow::Error::msg)?,
        None => Vec::new(),
    };

    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("cannot start the async runtime")?;
    runtime.block_on(async move {
        let listener = std::sync::Arc::new(tokio::net::TcpListener::from_std(listener).context("cannot register the listening socket")?);
        let addr = listener.local_addr().context("cannot read the listening address")?;
        // While the models load, connections are answered (503 `not_ready`, /healthz 200)
        // instead of waiting in the backlog.
        let loading = darf_server::listen::Loading::start(std::sync::Arc::clone(&listener), &settings);
        let server = tokio::task::spawn_blocking(move || Server::start(config, settings)).await.context("loading the models")?;
        loading.stop().await;
        let server = server.context("cannot start the inference workers")?;
        match cluster {
            // A cluster node stores its file's cameras for the cluster (one another node stored
            // first stays as it is) and runs its share of them all.
            Some(cluster_config) => {
                let node = cluster_config.node_id.clone();
                let cluster = darf_server::cluster::Cluster::connect(cluster_config, &server.app().metrics).await?;
                for spec in &cameras {
                    if let Err(e) = cluster.register(spec).await {
                        if e.status != axum::http::StatusCode::CONFLICT {
                            anyhow::bail!("camera {:?}: {}", spec.id, e.body.detail);
                        }
                    }
                }
                let cluster = std::sync::Arc::new(cluster);
                let _ = server.app().cluster.set(std::sync::Arc::clone(&cluster));
                tokio::spawn(cluster.run(std::sync::Arc::clone(server.app())));
                tracing::info!(node, "joined the cluster");
            }
            // A camera that cannot be opened is reported in its state, not fatal.
            None => {
                for spec in cameras {
                    let id = spec.id.clone();
                    server.app().cameras.add(server.app(), spec).map_err(|e| anyhow::anyhow!("camera {id:?}: {}", e.body.detail))?;
                }
            }
        }
        tracing::info!(%addr, workers, "models loaded; serving");
        // One line on stdout so scripts (and the tests) learn the port when --listen used port 0.
        let mut stdout = std::io::stdout();
        writeln!(stdout, "darf-server listening on http://{addr}")?;
        stdout.flush()?;
        server.serve(listener, shutdown_signal()).await?;
        tracing::info!("stopped");
        anyhow::Ok(())
    })
}
