//! Load client for `darf-server`: K concurrent WebSocket streams × F frames, repeated R times.
//!
//! Reports frames/s, end-to-end latency (send → result, p50/p99), dropped frames, and the
//! server's resident memory (from `/metrics`) before and after each run, so growth across runs
//! shows up. Sends only to the address given (default loopback).
//!
//! ```text
//! cargo run --release -p darf-server --example load -- --addr 127.0.0.1:8080 --streams 4 --frames 20 --repeat 3
//! ```
//!
//! `--soak SECONDS` instead mixes, for that long, paced streams and HTTP clients sending good
//! frames, a client cycling through bad requests (garbage, mislabelled and oversized bodies, a
//! decompression bomb, bad queries, WebSocket protocol abuse, a mixed-clock stream) and slow
//! clients (headers a byte at a time, idle sockets), and reports every `--report-every` seconds
//! what was served, the errors by kind, latency p50/p99 and the server's resident memory.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Parser;
use futures_util::{SinkExt, StreamExt};
use serde_json::Value;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

#[derive(Debug, Parser)]
struct Args {
    /// Server address.
    #[arg(long, default_value = "127.0.0.1:8080")]
    addr: String,
    /// Concurrent streams.
    #[arg(long, default_value_t = 4)]
    streams: usize,
    /// Frames per stream per run.
    #[arg(long, default_value_t = 20)]
    frames: usize,
    /// Runs, to see whether memory grows from one to the next.
    #[arg(long, default_value_t = 3)]
    repeat: usize,
    /// Stream mode: realtime (drops when behind) or lossless.
    #[arg(long, default_value = "realtime")]
    mode: String,
    /// Frames per second each stream sends (0: as fast as the socket takes them).
    #[arg(long, default_value_t = 0.0)]
    fps: f64,
    /// Folder of PNG/JPEG frames (PNGs are sent re-encoded as JPEG, like a camera).
    #[arg(long, default_value = "../shared/data/kitti/image_2")]
    frames_dir: PathBuf,
    /// Bearer token, if the server wants one.
    #[arg(long, env = "DARF_TOKEN")]
    token: Option<String>,
    /// Mix good, bad and slow clients for this many seconds instead (see the module docs).
    #[arg(long, value_name = "SECONDS")]
    soak: Option<u64>,
    /// With --soak: seconds between reports.
    #[arg(long, default_value_t = 60)]
    report_every: u64,
}

#[derive(Default)]
struct StreamStats {
    latencies: Vec<Duration>,
    results: usize,
    errors: usize,
    dropped: usize,
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<()> {
    let args = Args::parse();
    let frames = load_frames(&args.frames_dir)?;
    if let Some(seconds) = args.soak {
        return soak::run(&args, frames, Duration::from_secs(seconds)).await;
    }
    println!(
        "{} streams × {} frames × {} runs, mode {}, {} fps per stream, {} distinct frames from {}",
        args.streams,
        args.frames,
        args.repeat,
        args.mode,
        if args.fps > 0.0 { format!("{}", args.fps) } else { "unpaced".into() },
        frames.len(),
        args.frames_dir.display()
    );
    let mut first_rss = None;
    let mut last_rss = 0.0;
    for run in 1..=args.repeat {
        let before = resident_memory(&args).await?;
        first_rss.get_or_insert(before);
        let start = Instant::now();
        let mut tasks = Vec::new();
        for s in 0..args.streams {
            let frames: Vec<Vec<u8>> = (0..args.frames).map(|i| frames[(i + s) % frames.len()].clone()).collect();
            let url = format!("ws://{}/v1/stream?mode={}", args.addr, args.mode);
            let token = args.token.clone();
            let fps = args.fps;
            tasks.push(tokio::spawn(async move { stream(&url, token.as_deref(), frames, fps).await }));
        }
        let mut total = StreamStats::default();
        for task in tasks {
            let s = task.await.context("stream task")??;
            total.latencies.extend(s.latencies);
            total.results += s.results;
            total.errors += s.errors;
            total.dropped += s.dropped;
        }
        let wall = start.elapsed();
        let after = resident_memory(&args).await?;
        last_rss = after;
        total.latencies.sort();
        let pct = |p: f64| {
            total.latencies.get(((total.latencies.len() as f64 * p).ceil() as usize).saturating_sub(1)).map_or(0.0, |d| d.as_secs_f64() * 1e3)
        };
        println!(
            "run {run}: {} results, {} errors, {} dropped in {:.2} s = {:.2} frames/s; latency p50 {:.0} ms, p99 {:.0} ms; server RSS {:.1} → {:.1} MiB",
            total.results,
            total.errors,
            total.dropped,
            wall.as_secs_f64(),
            total.results as f64 / wall.as_secs_f64(),
            pct(0.50),
            pct(0.99),
            before / 1048576.0,
            after / 1048576.0
        );
    }
    if let Some(first) = first_rss {
        println!("server RSS across runs: {:.1} → {:.1} MiB ({:+.1} MiB)", first / 1048576.0, last_rss / 1048576.0, (last_rss - first) / 1048576.0);
    }
    Ok(())
}

async fn stream(url: &str, token: Option<&str>, frames: Vec<Vec<u8>>, fps: f64) -> Result<StreamStats> {
    let mut request = url.into_client_request()?;
    if let Some(t) = token {
        request.headers_mut().insert("authorization", format!("Bearer {t}").parse()?);
    }
    let (ws, _) = tokio_tungstenite::connect_async(request).await.with_context(|| format!("cannot connect to {url}"))?;
    let (mut tx, mut rx) = ws.split();
    let n = frames.len();
    let epoch = Instant::now();
    let sender = tokio::spawn(async move {
        for (i, frame) in frames.into_iter().enumerate() {
            let sent_us = epoch.elapsed().as_micros() as u64;
            tx.send(Message::Text(serde_json::json!({ "id": i, "timestamp_ms": sent_us as f64 / 1e3 }).to_string().into())).await?;
            tx.send(Message::Binary(frame.into())).await?;
            if fps > 0.0 {
                tokio::time::sleep(Duration::from_secs_f64(1.0 / fps)).await;
            }
        }
        anyhow::Ok(tx)
    });
    let mut stats = StreamStats::default();
    while stats.results + stats.errors + stats.dropped < n {
        let Some(msg) = tokio::time::timeout(Duration::from_secs(120), rx.next()).await.context("no reply in 120 s")? else {
            bail!("the server closed the stream");
        };
        let Message::Text(text) = msg? else { continue };
        let v: Value = serde_json::from_str(&text)?;
        match v["type"].as_str() {
            Some("result") => {
                stats.results += 1;
                if let Some(sent_ms) = v["timestamp_ms"].as_f64() {
                    let now_ms = epoch.elapsed().as_secs_f64() * 1e3;
                    stats.latencies.push(Duration::from_secs_f64((now_ms - sent_ms).max(0.0) / 1e3));
                }
            }
            Some("error") => stats.errors += 1,
            Some("dropped") => stats.dropped += v["ids"].as_array().map_or(0, Vec::len),
            _ => {}
        }
    }
    let tx = sender.await??;
    if let Ok(mut ws) = tx.reunite(rx) {
        let _ = ws.close(None).await;
    }
    Ok(stats)
}

mod soak;

async fn resident_memory(args: &Args) -> Result<f64> {
    let text = reqwest::get(format!("http://{}/metrics", args.addr)).await?.text().await?;
    text.lines()
        .find_map(|l| l.strip_prefix("process_resident_memory_bytes ").and_then(|v| v.parse().ok()))
        .context("the server's /metrics has no process_resident_memory_bytes")
}

fn load_frames(dir: &PathBuf) -> Result<Vec<Vec<u8>>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().and_then(|e| e.to_str()).is_some_and(|e| ["png", "jpg", "jpeg"].contains(&e.to_ascii_lowercase().as_str())))
        .collect();
    paths.sort();
    if paths.is_empty() {
        bail!("no PNG or JPEG frames in {}", dir.display());
    }
    paths
        .iter()
        .map(|p| {
            let bytes = std::fs::read(p).with_context(|| format!("cannot read {}", p.display()))?;
            if p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")) {
                let image = image::load_from_memory(&bytes).with_context(|| format!("cannot decode {}", p.display()))?.to_rgb8();
                let mut out = Vec::new();
                image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90).encode_image(&image)?;
                Ok(out)
            } else {
                Ok(bytes)
            }
        })
        .collect()
}
