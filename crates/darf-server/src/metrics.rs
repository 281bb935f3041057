//! Prometheus metrics: what was asked, how long each stage took, and how full the queues are.

use prometheus::{
    Encoder, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts, Registry, TextEncoder,
};

use crate::error::ServerError;

/// Every metric the server exports, registered in one registry.
#[derive(Clone)]
pub struct Metrics {
    registry: Registry,
    /// HTTP requests by route template and status code (a WebSocket upgrade counts as 101).
    pub requests: IntCounterVec,
    /// Seconds per stage: queue wait, decode, depth, darf, detect, ranging, total.
    pub stage_seconds: HistogramVec,
    /// Frames accepted but not yet picked up by a worker.
    pub queue_depth: IntGauge,
    /// Stream frames dropped in real-time mode because the client sent faster than inference.
    pub frames_dropped: IntCounter,
    /// Frames processed, by transport (`http`, `stream`) and outcome (`ok`, `error`).
    pub frames: IntCounterVec,
    /// Open WebSocket streams.
    pub active_streams: IntGauge,
    /// Inference workers with their models loaded.
    pub workers_up: IntGauge,
}

impl Metrics {
    /// Adds a metric of another part of the server (the cluster's) to the same registry.
    pub fn register(&self, metric: Box<dyn prometheus::core::Collector>) -> Result<(), ServerError> {
        Ok(self.registry.register(metric)?)
    }

    pub fn new() -> Result<Self, ServerError> {
        let registry = Registry::new();
        let requests = IntCounterVec::new(
            Opts::new("darf_http_requests_total", "HTTP requests by route and status"),
            &["route", "status"],
        )?;
        let buckets = vec![0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];
        let stage_seconds = HistogramVec::new(
            HistogramOpts::new("darf_stage_seconds", "Seconds spent per frame in each stage").buckets(buckets),
            &["stage"],
        )?;
        let queue_depth = IntGauge::new("darf_queue_depth", "Frames waiting for an inference worker")?;
        let frames_dropped =
            IntCounter::new("darf_frames_dropped_total", "Stream frames dropped because the stream's queue was full")?;
        let frames = IntCounterVec::new(
            Opts::new("darf_frames_total", "Frames processed, by transport and outcome"),
            &["transport", "outcome"],
        )?;
        let active_streams = IntGauge::new("darf_active_streams", "Open WebSocket streams")?;
        let workers_up = IntGauge::new("darf_workers_up", "Inference workers running with their models loaded")?;
        registry.register(Box::new(requests.clone()))?;
        registry.register(Box::new(stage_seconds.clone()))?;
        registry.register(Box::new(queue_depth.clone()))?;
        registry.register(Box::new(frames_dropped.clone()))?;
        registry.register(Box::new(frames.clone()))?;
        registry.register(Box::new(active_streams.clone()))?;
        registry.register(Box::new(workers_up.clone()))?;
        // Resident memory and open descriptors, so leaks show from outside.
        registry.register(Box::new(prometheus::process_collector::ProcessCollector::for_self()))?;
        Ok(Metrics {
            registry,
            requests,
            stage_seconds,
            queue_depth,
            frames_dropped,
            frames,
            active_streams,
            workers_up,
        })
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> Result<String, ServerError> {
        let mut out = Vec::new();
        TextEncoder::new().encode(&self.registry.gather(), &mut out)?;
        String::from_utf8(out).map_err(|e| ServerError::Metrics(e.to_string()))
    }

    pub fn observe_stage(&self, stage: &str, seconds: f64) {
        self.stage_seconds.with_label_values(&[stage]).observe(seconds);
    }
}

/// One frame counted in `darf_queue_depth` until it is dropped (picked up, discarded or cancelled).
pub struct Queued(IntGauge);

impl Queued {
    pub fn new(gauge: &IntGauge) -> Self {
        gauge.inc();
        Queued(gauge.clone())
    }
}

impl Drop for Queued {
    fn drop(&mut self) {
        self.0.dec();
    }
}
