//! darf-server nodes sharing cameras through NATS JetStream (`--nats URL --node-id NAME`).
//!
//! The camera is the unit of state: its decoder, tracker and schedule live on the one node that
//! owns it, and only specs, ownership and results go through the broker.
//!
//! - **Specs** live in the key-value bucket `darf_cameras` (key: camera id, value: the spec's
//!   JSON): a camera registered on any node is the cluster's.
//! - **Ownership by lease**: the bucket `darf_leases` keeps each key for `lease` only, so a lease
//!   lives while its owner renews it (a compare-and-set on its revision, every third of the
//!   lease) and expires with a node that stopped. A node claims a camera with a create, which
//!   only one node can win, and claims no more than its share (cameras over the live nodes of
//!   `darf_nodes`, rounded up); above it, it gives one back per round, so a node that joins gets
//!   its share. At shutdown it hands its cameras back at once.
//! - **Results** go to the JetStream stream `DARF_RESULTS` on `darf.v1.results.<camera_id>`, the
//!   camera's usual result message plus `node` and `lease` (the claim's revision: a new owner
//!   starts the camera's tracker afresh, and its `lease` says so), with the message id
//!   `<camera>:<lease>:<frame>` so a retried publish is stored once.
//! - **Pushed cameras** take their frames from the stream `DARF_FRAMES` ([`crate::pushed`]).

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use async_nats::jetstream::{self, kv};
use futures_util::{StreamExt, TryStreamExt};
use tokio::sync::{broadcast, Mutex};

use crate::cameras::{CameraSpec, CameraState, CameraStatus};
use crate::error::{ApiError, ServerError};
use crate::pushed::Feed;
use crate::App;

const SPECS: &str = "darf_cameras";
const LEASES: &str = "darf_leases";
const NODES: &str = "darf_nodes";
const RESULTS_STREAM: &str = "DARF_RESULTS";
/// Results are kept this long in their stream.
const RESULTS_MAX_AGE: Duration = Duration::from_secs(3600);
/// A round that takes longer than this (a broker that stopped answering) is given up.
const ROUND_TIMEOUT: Duration = Duration::from_secs(10);
/// A publish retried within this is stored once.
const DUPLICATE_WINDOW: Duration = Duration::from_secs(120);

/// How a node joins the cluster.
#[derive(Debug, Clone)]
pub struct ClusterConfig {
    /// The NATS server, e.g. `nats://127.0.0.1:4222`.
    pub url: String,
    /// This node's name, unique in the cluster.
    pub node_id: String,
    /// A lease not renewed this long expires and another node takes the camera over.
    pub lease: Duration,
}

impl ClusterConfig {
    pub fn check(&self) -> Result<(), String> {
        if !crate::cameras::is_valid_id(&self.node_id) {
            return Err(format!("--node-id {:?} must be 1–64 letters, digits, - or _", self.node_id));
        }
        if self.lease < Duration::from_secs(1) {
            return Err(format!("the lease must be at least 1 s, got {:?}", self.lease));
        }
        Ok(())
    }
}

/// A camera this node owns.
struct Owned {
    /// The lease key's latest revision, renewed by compare-and-set.
    revision: u64,
    /// The claim's revision, in every result of this ownership.
    epoch: u64,
    /// Publishes a pulled camera's results (a pushed one publishes its own).
    publisher: Option<tokio::task::JoinHandle<()>>,
}

/// What every result of one ownership carries: the node, and the claim's revision (`lease`).
#[derive(Debug, Clone)]
pub struct Tag {
    pub node: String,
    pub epoch: u64,
}

/// This node's view of the cluster.
pub struct Cluster {
    config: ClusterConfig,
    js: jetstream::Context,
    specs: kv::Store,
    leases: kv::Store,
    nodes: kv::Store,
    owned: Mutex<BTreeMap<String, Owned>>,
    metrics: ClusterMetrics,
    /// Held through each round and through the drain: a round still running at shutdown could
    /// put the heartbeat back after the drain purged it, and the others would count this node
    /// live, and leave its cameras alone, until the key expired a lease later.
    rounds: Mutex<()>,
}

/// Counters of `/metrics`.
#[derive(Clone)]
pub struct ClusterMetrics {
    pub owned: prometheus::IntGauge,
    pub renewals: prometheus::IntCounter,
    pub takeovers: prometheus::IntCounter,
    pub lost: prometheus::IntCounter,
    pub published: prometheus::IntCounter,
    pub publish_errors: prometheus::IntCounter,
    /// From a result's publish to JetStream's acknowledgement, s.
    pub publish_seconds: prometheus::Histogram,
}

pub(crate) fn nats_error(what: &str, e: impl std::fmt::Display) -> ServerError {
    ServerError::Io { context: format!("NATS: {what}"), source: std::io::Error::other(e.to_string()) }
}

impl Cluster {
    /// Connects, and creates the buckets and the results stream where they are missing.
    pub async fn connect(config: ClusterConfig, metrics: &crate::metrics::Metrics) -> Result<Cluster, ServerError> {
        config.check().map_err(|e| nats_error("settings", e))?;
        let client = async_nats::ConnectOptions::new()
            .name(format!("darf-server {}", config.node_id))
            .retry_on_initial_connect()
            .connection_timeout(Duration::from_secs(5))
            .connect(config.url.as_str())
            .await
            .map_err(|e| nats_error(&format!("cannot connect to {}", config.url), e))?;
        let js = jetstream::new(client);
        let bucket = |name: &str, max_age: Duration| kv::Config {
            bucket: name.to_owned(),
            history: 1,
            max_age,
            storage: jetstream::stream::StorageType::File,
            ..Default::default()
        };
        let open = |config: kv::Config| {
            let js = js.clone();
            async move {
                let name = config.bucket.clone();
                match js.get_key_value(&name).await {
                    Ok(store) => Ok(store),
                    Err(_) => js.create_key_value(config).await.map_err(|e| nats_error(&format!("bucket {name}"), e)),
                }
            }
        };
        let specs = open(bucket(SPECS, Duration::ZERO)).await?;
        let leases = open(bucket(LEASES, config.lease)).await?;
        let nodes = open(bucket(NODES, config.lease)).await?;
        js.get_or_create_stream(jetstream::stream::Config {
            name: RESULTS_STREAM.to_owned(),
            subjects: vec!["darf.v1.results.>".to_owned()],
            max_age: RESULTS_MAX_AGE,
            duplicate_window: DUPLICATE_WINDOW,
            storage: jetstream::stream::StorageType::File,
            ..Default::default()
        })
        .await
        .map_err(|e| nats_error("the results stream", e))?;
        crate::pushed::create_stream(&js).await?;
        let metrics = ClusterMetrics::register(metrics)?;
        Ok(Cluster { config, js, specs, leases, nodes, owned: Mutex::new(BTreeMap::new()), metrics, rounds: Mutex::new(()) })
    }

    pub fn node_id(&self) -> &str {
        &self.config.node_id
    }

    /// Stores a camera for the cluster; an id already taken is refused (409).
    pub async fn register(&self, spec: &CameraSpec) -> Result<(), ApiError> {
        spec.check().map_err(ApiError::bad_request)?;
        let value = serde_json::to_vec(spec).map_err(|e| internal(format!("cannot encode the camera: {e}")))?;
        match self.specs.create(&spec.id, value.into()).await {
            Ok(_) => Ok(()),
            Err(e) if e.kind() == kv::CreateErrorKind::AlreadyExists => Err(ApiError::new(
                axum::http::StatusCode::CONFLICT,
                "conflict",
                format!("camera {:?} is already registered", spec.id),
            )),
            Err(e) => Err(unavailable(format!("cannot store the camera: {e}"))),
        }
    }

    /// Removes a camera from the cluster; its owner stops it within a round. `false` if there
    /// was none.
    pub async fn unregister(&self, id: &str) -> Result<bool, ApiError> {
        let exists = self.specs.get(id).await.map_err(|e| unavailable(format!("cannot read the cameras: {e}")))?.is_some();
        if exists {
            self.specs.delete(id).await.map_err(|e| unavailable(format!("cannot remove the camera: {e}")))?;
        }
        Ok(exists)
    }

    /// Every camera of the cluster with its owner; the ones this node owns with their state.
    pub async fn list(&self, app: &App) -> Result<Vec<CameraStatus>, ApiError> {
        let specs = self.specs().await.map_err(|e| unavailable(e.to_string()))?;
        let mut out = Vec::with_capacity(specs.len());
        for spec in specs.into_values() {
            out.push(self.status(app, spec).await);
        }
        Ok(out)
    }

    /// One camera of the cluster, as [`list`](Self::list) shows it; `None` if there is none.
    pub async fn show(&self, app: &App, id: &str) -> Result<Option<CameraStatus>, ApiError> {
        let value = self.specs.get(id).await.map_err(|e| unavailable(format!("cannot read the cameras: {e}")))?;
        let Some(spec) = value.and_then(|v| serde_json::from_slice::<CameraSpec>(&v).ok()) else { return Ok(None) };
        Ok(Some(self.status(app, spec).await))
    }

    /// A camera's status with its owner: this node's own state where it runs it.
    async fn status(&self, app: &App, spec: CameraSpec) -> CameraStatus {
        let owner = self.owner(&spec.id).await;
        let local = app.cameras.get(&spec.id).filter(|_| owner.as_deref() == Some(self.node_id()));
        let mut status = match local {
            Some(camera) => camera.status(),
            None => CameraStatus::new(spec, if owner.is_some() { CameraState::Remote } else { CameraState::Unowned }),
        };
        status.node = owner;
        status
    }

    async fn owner(&self, id: &str) -> Option<String> {
        let value = self.leases.get(id).await.ok()??;
        Some(String::from_utf8_lossy(&value).into_owned()).filter(|s| !s.is_empty())
    }

    async fn specs(&self) -> Result<BTreeMap<String, CameraSpec>, ServerError> {
        let keys: Vec<String> = self.specs.keys().await.map_err(|e| nats_error("camera keys", e))?.try_collect().await.map_err(|e| nats_error("camera keys", e))?;
        let mut specs = BTreeMap::new();
        for key in keys {
            let Some(value) = self.specs.get(&key).await.map_err(|e| nats_error("camera", e))? else { continue };
            match serde_json::from_slice::<CameraSpec>(&value) {
                Ok(spec) => {
                    specs.insert(key, spec);
                }
                Err(e) => tracing::warn!(camera = key, "skipping a camera the bucket holds in another form: {e}"),
            }
        }
        Ok(specs)
    }

    async fn live_nodes(&self) -> usize {
        match self.nodes.keys().await {
            Ok(keys) => keys.try_collect::<Vec<String>>().await.map_or(1, |k| k.len().max(1)),
            Err(_) => 1,
        }
    }

    /// The node's round, every third of the lease until shutdown: heartbeat, renew, give back
    /// above its share, claim below it.
    pub async fn run(self: Arc<Self>, app: Arc<App>) {
        let mut tick = tokio::time::interval(self.config.lease / 3);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        // A lease given back (a node draining, a camera removed) starts a round at once, so a
        // camera handed over does not wait for the next tick.
        let mut released = match self.leases.watch_all().await {
            Ok(watch) => Some(watch),
            Err(e) => {
                tracing::warn!("cannot watch the leases, rounds run on the clock only: {e}");
                None
            }
        };
        loop {
            tokio::select! {
                biased;
                _ = app.shutdown.cancelled() => break,
                _ = tick.tick() => {}
                entry = async { released.as_mut()?.next().await }, if released.is_some() => match entry {
                    Some(Ok(entry)) if entry.operation != kv::Operation::Put => {}
                    Some(Ok(_)) => continue,
                    _ => released = None,
                },
            }
            let _round = self.rounds.lock().await;
            if app.shutdown.is_cancelled() {
                break;
            }
            // A broker that stops answering must not stall the node's rounds for good.
            match tokio::time::timeout(ROUND_TIMEOUT, self.round(&app)).await {
                Ok(Ok(())) => {}
                Ok(Err(e)) => tracing::warn!(node = self.node_id(), "cluster round failed: {e}"),
                Err(_) => tracing::warn!(node = self.node_id(), "cluster round took over {ROUND_TIMEOUT:?}: given up, the next one starts"),
            }
        }
    }

    async fn round(&self, app: &Arc<App>) -> Result<(), ServerError> {
        self.nodes.put(self.node_id(), bytes::Bytes::new()).await.map_err(|e| nats_error("heartbeat", e))?;
        let specs = self.specs().await?;
        let node = bytes::Bytes::from(self.node_id().to_owned());
        // Renew what is still ours and still registered.
        let owned_ids: Vec<String> = self.owned.lock().await.keys().cloned().collect();
        for id in owned_ids {
            // A listing may come back short while the broker is busy: a camera is gone only
            // when reading its own key says so.
            if !specs.contains_key(&id) && matches!(self.specs.get(&id).await, Ok(None)) {
                let _ = self.leases.purge(&id).await;
                self.stop(app, &id).await;
                continue;
            }
            let revision = self.owned.lock().await.get(&id).map(|o| o.revision);
            let Some(revision) = revision else { continue };
            match self.leases.update(&id, node.clone(), revision).await {
                Ok(revision) => {
                    self.metrics.renewals.inc();
                    if let Some(o) = self.owned.lock().await.get_mut(&id) {
                        o.revision = revision;
                    }
                }
                Err(e) => {
                    tracing::warn!(camera = id, node = self.node_id(), "lease lost: {e}");
                    self.metrics.lost.inc();
                    self.stop(app, &id).await;
                }
            }
        }
        let share = specs.len().div_ceil(self.live_nodes().await);
        let owned = self.owned.lock().await.len();
        if owned > share {
            // One a round, so that the cluster settles without every node giving all back.
            let last = self.owned.lock().await.keys().next_back().cloned();
            if let Some(id) = last {
                let _ = self.leases.purge(&id).await;
                self.stop(app, &id).await;
            }
            return Ok(());
        }
        for (id, spec) in specs {
            if self.owned.lock().await.len() >= share {
                break;
            }
            if self.owned.lock().await.contains_key(&id) || self.owner(&id).await.is_some() {
                continue;
            }
            let revision = match self.leases.create(&id, node.clone()).await {
                Ok(revision) => revision,
                Err(e) => {
                    tracing::debug!(camera = id, node = self.node_id(), "not claimed: {e}");
                    continue;
                }
            };
            self.start(app, spec, revision).await;
        }
        Ok(())
    }

    /// Runs a camera whose lease this node just won, publishing its results.
    async fn start(&self, app: &Arc<App>, spec: CameraSpec, revision: u64) {
        let (id, pushed) = (spec.id.clone(), spec.push);
        let add_app = Arc::clone(app);
        let feed = pushed.then(|| self.feed(revision));
        let added = tokio::task::spawn_blocking(move || match feed {
            Some(feed) => add_app.cameras.add_pushed(&add_app, spec, feed),
            None => add_app.cameras.add(&add_app, spec),
        })
        .await;
        let camera = match added {
            Ok(Ok(_)) => app.cameras.get(&id),
            Ok(Err(e)) => {
                tracing::warn!(camera = id, "cannot run the camera: {}", e.body.detail);
                None
            }
            Err(e) => {
                tracing::warn!(camera = id, "cannot run the camera: {e}");
                None
            }
        };
        let Some(camera) = camera else {
            let _ = self.leases.purge(&id).await;
            return;
        };
        self.metrics.takeovers.inc();
        self.metrics.owned.inc();
        tracing::info!(camera = id, node = self.node_id(), lease = revision, "camera claimed");
        let publisher = (!pushed).then(|| tokio::spawn(publish(self.feed(revision), camera.subscribe(), id.clone())));
        self.owned.lock().await.insert(id, Owned { revision, epoch: revision, publisher });
    }

    /// What a camera claimed at lease revision `epoch` publishes with.
    fn feed(&self, epoch: u64) -> Feed {
        Feed { js: self.js.clone(), tag: Tag { node: self.node_id().to_owned(), epoch }, metrics: self.metrics.clone() }
    }

    /// Stops a camera this node owned (its last results still go out).
    async fn stop(&self, app: &Arc<App>, id: &str) {
        let Some(owned) = self.owned.lock().await.remove(id) else { return };
        self.metrics.owned.dec();
        let (remove_app, remove_id) = (Arc::clone(app), id.to_owned());
        let _ = tokio::task::spawn_blocking(move || remove_app.cameras.remove(&remove_id)).await;
        // The camera's channel closed with it: the publisher ends after its last result.
        if let Some(publisher) = owned.publisher {
            let _ = tokio::time::timeout(Duration::from_secs(5), publisher).await;
        }
        tracing::info!(camera = id, node = self.node_id(), lease = owned.epoch, "camera given back");
    }

    /// At shutdown: the node leaves and hands every camera back at once (the others claim them
    /// as the leases go), then stops them.
    pub async fn drain(&self, app: &Arc<App>) {
        // After the round in flight, if any; none starts after it (shutdown is cancelled).
        let _round = self.rounds.lock().await;
        let _ = self.nodes.purge(self.node_id()).await;
        let ids: Vec<String> = self.owned.lock().await.keys().cloned().collect();
        for id in &ids {
            let _ = self.leases.purge(id).await;
        }
        futures_util::future::join_all(ids.iter().map(|id| self.stop(app, id))).await;
    }
}

/// The subject of a camera's results.
pub(crate) fn results_subject(camera_id: &str) -> String {
    format!("darf.v1.results.{camera_id}")
}

/// Publishes a pulled camera's results to its subject until the camera stops.
async fn publish(feed: Feed, mut results: broadcast::Receiver<Arc<str>>, id: String) {
    let subject = results_subject(&id);
    let mut seq = 0u64;
    loop {
        let text = match results.recv().await {
            Ok(text) => text,
            Err(broadcast::error::RecvError::Lagged(n)) => {
                tracing::warn!(camera = id, "the broker fell {n} results behind");
                continue;
            }
            Err(broadcast::error::RecvError::Closed) => break,
        };
        seq += 1;
        let Ok(message) = serde_json::from_str::<serde_json::Value>(&text) else { continue };
        let frame = message["result"]["frame"].as_u64().or(message["frame"].as_u64()).map_or_else(|| format!("e{seq}"), |f| f.to_string());
        feed.publish(&subject, &format!("{id}:{}:{frame}", feed.tag.epoch), message).await;
    }
}

impl Feed {
    /// Stores one result message on `subject`, with `node` and `lease` added and message id
    /// `msg_id`; `false` where JetStream did not take it.
    pub(crate) async fn publish(&self, subject: &str, msg_id: &str, mut message: serde_json::Value) -> bool {
        message["node"] = self.tag.node.clone().into();
        message["lease"] = self.tag.epoch.into();
        let mut headers = async_nats::HeaderMap::new();
        headers.insert("Nats-Msg-Id", msg_id);
        let started = std::time::Instant::now();
        let sent = match self.js.publish_with_headers(subject.to_owned(), headers, message.to_string().into()).await {
            Ok(ack) => ack.await.map(|_| ()).map_err(|e| e.to_string()),
            Err(e) => Err(e.to_string()),
        };
        match sent {
            Ok(()) => {
                self.metrics.published.inc();
                self.metrics.publish_seconds.observe(started.elapsed().as_secs_f64());
                true
            }
            Err(e) => {
                self.metrics.publish_errors.inc();
                tracing::warn!(subject, "cannot publish a result: {e}");
                false
            }
        }
    }
}

impl ClusterMetrics {
    fn register(metrics: &crate::metrics::Metrics) -> Result<Self, ServerError> {
        let gauge = |name: &str, help: &str| -> Result<prometheus::IntGauge, ServerError> {
            let g = prometheus::IntGauge::new(name, help)?;
            metrics.register(Box::new(g.clone()))?;
            Ok(g)
        };
        let counter = |name: &str, help: &str| -> Result<prometheus::IntCounter, ServerError> {
            let c = prometheus::IntCounter::new(name, help)?;
            metrics.register(Box::new(c.clone()))?;
            Ok(c)
        };
        Ok(ClusterMetrics {
            owned: gauge("darf_cameras_owned", "Cameras this node owns")?,
            renewals: counter("darf_lease_renewals_total", "Leases this node renewed")?,
            takeovers: counter("darf_lease_takeovers_total", "Cameras this node claimed")?,
            lost: counter("darf_leases_lost_total", "Leases this node failed to renew")?,
            published: counter("darf_results_published_total", "Results published to JetStream")?,
            publish_errors: counter("darf_results_publish_errors_total", "Results JetStream did not take")?,
            publish_seconds: {
                let buckets = vec![0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 1.0];
                let opts = prometheus::HistogramOpts::new("darf_results_publish_seconds", "From a result's publish to JetStream's acknowledgement").buckets(buckets);
                let h = prometheus::Histogram::with_opts(opts)?;
                metrics.register(Box::new(h.clone()))?;
                h
            },
        })
    }
}

fn internal(detail: String) -> ApiError {
    ApiError::new(axum::http::StatusCode::INTERNAL_SERVER_ERROR, "internal", detail)
}

fn unavailable(detail: String) -> ApiError {
    ApiError::new(axum::http::StatusCode::SERVICE_UNAVAILABLE, "cluster_unavailable", detail)
}
