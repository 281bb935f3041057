//! Accepting connections: at most `max_connections` open at once (the next one gets a 503 and
//! is closed, so idle sockets cannot use up the process's file descriptors), a deadline for each
//! request's headers that also ends keep-alive connections left idle, and graceful shutdown.
//!
//! hyper's header timer starts whenever a connection waits for a request's head: for a slow
//! client sending headers a byte at a time and for an idle keep-alive connection alike. A
//! WebSocket keeps its connection's place until the stream ends.

use std::sync::Arc;
use std::time::Duration;

use axum::extract::Request;
use axum::Router;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tower::ServiceExt;

/// A connection's place among the `max_connections`, held by its requests (and by a stream
/// upgraded from it) as a request extension.
#[derive(Clone)]
pub struct ConnectionSlot(#[allow(dead_code)] Arc<OwnedSemaphorePermit>);

/// How connections are limited.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    pub max_connections: usize,
    /// Time a client has to send a request's headers, counted from when the connection starts
    /// waiting for them (so also the longest a keep-alive connection may sit idle).
    pub header_timeout: Duration,
}

impl ConnectionLimits {
    pub fn of(settings: &crate::Settings) -> Self {
        ConnectionLimits { max_connections: settings.max_connections, header_timeout: settings.header_timeout }
    }
}

/// Serves `router` on `listener` until `shutdown` is cancelled; then connections still open
/// finish their requests and close, and it returns once they have.
pub async fn serve(listener: &TcpListener, router: Router, limits: ConnectionLimits, shutdown: CancellationToken) {
    let connections = TaskTracker::new();
    let slots = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new()).header_read_timeout(Some(limits.header_timeout)).keep_alive(true);
    loop {
        let stream = tokio::select! {
            _ = shutdown.cancelled() => break,
            accepted = listener.accept() => match accepted {
                Ok((stream, _peer)) => stream,
                Err(e) => {
                    // Out of file descriptors, most likely: wait for some to close.
                    tracing::warn!("cannot accept a connection: {e}");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
        };
        let Ok(permit) = Arc::clone(&slots).try_acquire_owned() else {
            connections.spawn(refuse(stream, limits.max_connections));
            continue;
        };
        let slot = ConnectionSlot(Arc::new(permit));
        let router = router.clone();
        let service = hyper::service::service_fn(move |mut request: Request<Incoming>| {
            request.extensions_mut().insert(slot.clone());
            router.clone().oneshot(request)
        });
        let http = http.clone();
        let shutdown = shutdown.clone();
        connections.spawn(async move {
            let connection = http.serve_connection(TokioIo::new(stream), service).with_upgrades();
            tokio::pin!(connection);
            let outcome = tokio::select! {
                outcome = connection.as_mut() => outcome,
                _ = shutdown.cancelled() => {
                    connection.as_mut().graceful_shutdown();
                    connection.await
                }
            };
            if let Err(e) = outcome {
                tracing::debug!("connection ended: {e}");
            }
        });
    }
    connections.close();
    connections.wait().await;
}

/// Answers connections while the models load: `/healthz` 200, anything else 503 `not_ready`.
pub struct Loading {
    stop: CancellationToken,
    task: tokio::task::JoinHandle<()>,
}

impl Loading {
    pub fn start(listener: Arc<TcpListener>, settings: &crate::Settings) -> Loading {
        let limits = ConnectionLimits::of(settings);
        let router = Router::new()
            .route("/healthz", axum::routing::get(crate::http::healthz))
            .fallback(|| async {
                crate::ApiError::new(axum::http::StatusCode::SERVICE_UNAVAILABLE, "not_ready", "the models are still loading; retry shortly")
            });
        let stop = CancellationToken::new();
        let token = stop.clone();
        let task = tokio::spawn(async move { serve(&listener, router, limits, token).await });
        Loading { stop, task }
    }

    /// Stops accepting; connections already open finish their requests and close.
    pub async fn stop(self) {
        self.stop.cancel();
        let _ = self.task.await;
    }
}

/// Answers a connection over the limit with a 503 and closes it.
async fn refuse(mut stream: TcpStream, max: usize) {
    let body = format!(r#"{{"error":"busy","detail":"{max} connections are open, the most this server takes (--max-connections); retry later"}}"#);
    let head = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\ncontent-length: {}\r\nretry-after: 1\r\nconnection: close\r\n\r\n",
        body.len()
    );
    // Take what the client has sent, so that closing does not reset the connection before the
    // answer is read.
    let mut scratch = [0u8; 4096];
    let _ = tokio::time::timeout(Duration::from_millis(200), stream.read(&mut scratch)).await;
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        stream.write_all(head.as_bytes()).await?;
        stream.write_all(body.as_bytes()).await?;
        stream.shutdown().await
    })
    .await;
}
