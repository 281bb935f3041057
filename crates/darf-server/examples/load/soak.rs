//! `--soak`: good, bad and slow clients at once for a given time, reported at intervals.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Result;
use futures_util::{SinkExt, StreamExt};
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

use super::{resident_memory, Args};

/// What the clients saw since the last report.
#[derive(Default)]
struct Tally {
    served: u64,
    /// Answers other than a result, by kind (`413 payload_too_large`, `ws close 1002`, …).
    errors: BTreeMap<String, u64>,
    /// Send → result of good frames.
    latencies: Vec<Duration>,
}

type Shared = Arc<Mutex<Tally>>;

fn note(tally: &Shared, f: impl FnOnce(&mut Tally)) {
    if let Ok(mut t) = tally.lock() {
        f(&mut t);
    }
}

fn error(tally: &Shared, kind: impl Into<String>) {
    note(tally, |t| *t.errors.entry(kind.into()).or_default() += 1);
}

pub async fn run(args: &Args, frames: Vec<Vec<u8>>, length: Duration) -> Result<()> {
    let tally: Shared = Arc::default();
    let end = Instant::now() + length;
    let frames = Arc::new(frames);
    println!(
        "soak for {} s against {}: {} paced streams at 5 fps, 1 HTTP client, 1 bad client, 1 slow client; a report every {} s",
        length.as_secs(),
        args.addr,
        args.streams,
        args.report_every
    );
    let mut tasks = Vec::new();
    for s in 0..args.streams {
        tasks.push(tokio::spawn(good_streams(args.addr.clone(), args.token.clone(), Arc::clone(&frames), s, end, Arc::clone(&tally))));
    }
    tasks.push(tokio::spawn(good_http(args.addr.clone(), args.token.clone(), Arc::clone(&frames), end, Arc::clone(&tally))));
    tasks.push(tokio::spawn(bad_client(args.addr.clone(), args.token.clone(), Arc::clone(&frames), end, Arc::clone(&tally))));
    tasks.push(tokio::spawn(slow_client(args.addr.clone(), end, Arc::clone(&tally))));

    let started = Instant::now();
    println!("{:>6} | {:>7} | {:>9} | {:>9} | {:>9} | errors by kind", "t (s)", "served", "p50 (ms)", "p99 (ms)", "RSS (MiB)");
    while Instant::now() < end {
        tokio::time::sleep(Duration::from_secs(args.report_every).min(end.saturating_duration_since(Instant::now()))).await;
        let rss = resident_memory(args).await.map_or(f64::NAN, |b| b / 1048576.0);
        let t = std::mem::take(&mut *tally.lock().map_err(|_| anyhow::anyhow!("tally poisoned"))?);
        let mut lat = t.latencies;
        lat.sort();
        let pct = |p: f64| lat.get(((lat.len() as f64 * p).ceil() as usize).saturating_sub(1)).map_or(f64::NAN, |d| d.as_secs_f64() * 1e3);
        let errors: Vec<String> = t.errors.iter().map(|(k, n)| format!("{k}: {n}")).collect();
        println!(
            "{:>6.0} | {:>7} | {:>9.0} | {:>9.0} | {:>9.1} | {}",
            started.elapsed().as_secs_f64(),
            t.served,
            pct(0.5),
            pct(0.99),
            rss,
            errors.join(", ")
        );
    }
    for task in tasks {
        task.await??;
    }
    Ok(())
}

/// Streams of 50 frames at 5 fps, one after another, each answered in full.
async fn good_streams(addr: String, token: Option<String>, frames: Arc<Vec<Vec<u8>>>, offset: usize, end: Instant, tally: Shared) -> Result<()> {
    while Instant::now() < end {
        let mut request = format!("ws://{addr}/v1/stream?mode=realtime").into_client_request()?;
        if let Some(t) = &token {
            request.headers_mut().insert("authorization", format!("Bearer {t}").parse()?);
        }
        let Ok((ws, _)) = tokio_tungstenite::connect_async(request).await else {
            error(&tally, "stream: cannot connect");
            tokio::time::sleep(Duration::from_secs(1)).await;
            continue;
        };
        let (mut tx, mut rx) = ws.split();
        let epoch = Instant::now();
        let n = 50;
        let to_send: Vec<Vec<u8>> = (0..n).map(|i| frames[(i + offset) % frames.len()].clone()).collect();
        let sender = tokio::spawn(async move {
            for (i, frame) in to_send.into_iter().enumerate() {
                let ms = epoch.elapsed().as_secs_f64() * 1e3;
                tx.send(Message::Text(serde_json::json!({ "id": i, "timestamp_ms": ms }).to_string().into())).await?;
                tx.send(Message::Binary(frame.into())).await?;
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            anyhow::Ok(tx)
        });
        let mut answered = 0;
        while answered < n {
            let Ok(Some(Ok(msg))) = tokio::time::timeout(Duration::from_secs(60), rx.next()).await else {
                error(&tally, "stream: ended early");
                break;
            };
            let Message::Text(text) = msg else { continue };
            let v: Value = serde_json::from_str(&text).unwrap_or_default();
            match v["type"].as_str() {
                Some("result") => {
                    answered += 1;
                    let latency = v["timestamp_ms"].as_f64().map(|ms| Duration::from_secs_f64((epoch.elapsed().as_secs_f64() * 1e3 - ms).max(0.0) / 1e3));
                    note(&tally, |t| {
                        t.served += 1;
                        t.latencies.extend(latency);
                    });
                }
                Some("error") => {
                    answered += 1;
                    error(&tally, format!("stream error {}", v["error"].as_str().unwrap_or("?")));
                }
                Some("dropped") => {
                    let k = v["ids"].as_array().map_or(0, Vec::len);
                    answered += k;
                    note(&tally, |t| *t.errors.entry("stream dropped (real-time)".into()).or_default() += k as u64);
                }
                _ => {}
            }
        }
        if let Ok(Ok(tx)) = sender.await {
            if let Ok(mut ws) = tx.reunite(rx) {
                let _ = ws.close(None).await;
            }
        }
    }
    Ok(())
}

/// One good frame over HTTP every 500 ms.
async fn good_http(addr: String, token: Option<String>, frames: Arc<Vec<Vec<u8>>>, end: Instant, tally: Shared) -> Result<()> {
    let client = reqwest::Client::new();
    let mut i = 0;
    while Instant::now() < end {
        let start = Instant::now();
        let mut request = client.post(format!("http://{addr}/v1/detect")).header("content-type", "image/jpeg").body(frames[i % frames.len()].clone());
        if let Some(t) = &token {
            request = request.bearer_auth(t);
        }
        match request.send().await {
            Ok(r) if r.status().is_success() => {
                let _ = r.bytes().await;
                note(&tally, |t| {
                    t.served += 1;
                    t.latencies.push(start.elapsed());
                });
            }
            Ok(r) => error(&tally, format!("good HTTP got {}", r.status().as_u16())),
            Err(_) => error(&tally, "good HTTP: no answer"),
        }
        i += 1;
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    Ok(())
}

/// Bad requests in turn, each answer tallied by status and error code.
async fn bad_client(addr: String, token: Option<String>, frames: Arc<Vec<Vec<u8>>>, end: Instant, tally: Shared) -> Result<()> {
    let client = reqwest::Client::new();
    let bomb = {
        let image = image::RgbImage::from_pixel(8000, 8000, image::Rgb([90, 90, 90]));
        let mut png = Vec::new();
        image.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
        png
    };
    let jpeg = frames[0].clone();
    let cases: Vec<(&str, &str, Vec<u8>)> = vec![
        ("", "image/png", b"definitely not an image".to_vec()),
        ("", "image/png", jpeg.clone()),
        ("", "text/plain", jpeg.clone()),
        ("", "image/jpeg", jpeg[..jpeg.len() / 2].to_vec()),
        ("", "image/png", bomb),
        ("?conf=7", "image/jpeg", jpeg.clone()),
        ("?colour=red", "image/jpeg", jpeg.clone()),
        ("", "image/jpeg", vec![0u8; 17 * 1024 * 1024]),
    ];
    let mut i = 0;
    while Instant::now() < end {
        match i % (cases.len() + 2) {
            k if k < cases.len() => {
                let (query, content_type, body) = &cases[k];
                let mut request = client.post(format!("http://{addr}/v1/detect{query}")).header("content-type", *content_type).body(body.clone());
                if let Some(t) = &token {
                    request = request.bearer_auth(t);
                }
                match request.send().await {
                    Ok(r) => {
                        let status = r.status().as_u16();
                        let v: Value = r.json().await.unwrap_or_default();
                        error(&tally, format!("{status} {}", v["error"].as_str().unwrap_or("?")));
                    }
                    Err(_) => error(&tally, "bad HTTP: no answer"),
                }
            }
            k if k == cases.len() => error(&tally, format!("ws close {}", unmasked_frame(&addr).await.map_or("none".into(), |c| c.to_string()))),
            _ => error(&tally, mixed_clock(&addr, &token, &jpeg).await),
        }
        i += 1;
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    Ok(())
}

/// Opens a stream by hand and sends an unmasked frame; the close code the server answers.
async fn unmasked_frame(addr: &str) -> Option<u16> {
    let mut socket = TcpStream::connect(addr).await.ok()?;
    socket
        .write_all(b"GET /v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
        .await
        .ok()?;
    let mut buf = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(5), socket.read(&mut buf)).await.ok()?.ok()?;
    let head = String::from_utf8_lossy(&buf[..n]);
    if !head.starts_with("HTTP/1.1 101") {
        return None;
    }
    socket.write_all(&[0x82, 0x01, 0x00]).await.ok()?;
    let n = tokio::time::timeout(Duration::from_secs(5), socket.read(&mut buf)).await.ok()?.ok()?;
    (n >= 4 && buf[0] == 0x88).then(|| u16::from_be_bytes([buf[2], buf[3]]))
}

/// A stream whose second frame has a timestamp the first did not: the error it gets.
async fn mixed_clock(addr: &str, token: &Option<String>, jpeg: &[u8]) -> String {
    let Ok(mut request) = format!("ws://{addr}/v1/stream?mode=lossless").into_client_request() else { return "mixed clock: bad URL".into() };
    if let Some(t) = token {
        if let Ok(v) = format!("Bearer {t}").parse() {
            request.headers_mut().insert("authorization", v);
        }
    }
    let Ok((mut ws, _)) = tokio_tungstenite::connect_async(request).await else { return "mixed clock: cannot connect".into() };
    let sent = async {
        ws.send(Message::Binary(jpeg.to_vec().into())).await?;
        ws.send(Message::Text(r#"{"id": "late", "timestamp_ms": 5}"#.into())).await?;
        ws.send(Message::Binary(jpeg.to_vec().into())).await
    };
    if sent.await.is_err() {
        return "mixed clock: send failed".into();
    }
    let mut kinds = Vec::new();
    while kinds.len() < 2 {
        let Ok(Some(Ok(Message::Text(text)))) = tokio::time::timeout(Duration::from_secs(30), ws.next()).await else { break };
        let v: Value = serde_json::from_str(&text).unwrap_or_default();
        kinds.push(v["error"].as_str().unwrap_or(v["type"].as_str().unwrap_or("?")).to_owned());
    }
    let _ = ws.close(None).await;
    format!("mixed clock: {}", kinds.join(" then "))
}

/// Slow clients: headers a byte a second, and sockets that send nothing; how long each lasted.
async fn slow_client(addr: String, end: Instant, tally: Shared) -> Result<()> {
    while Instant::now() < end {
        let slow = async {
            let mut socket = TcpStream::connect(&addr).await.ok()?;
            let start = Instant::now();
            for b in b"GET /healthz HTTP/1.1\r\nHost: slow\r\n" {
                if socket.write_all(&[*b]).await.is_err() {
                    break;
                }
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
            Some(start.elapsed())
        };
        let idle = async {
            let mut socket = TcpStream::connect(&addr).await.ok()?;
            let start = Instant::now();
            let mut buf = [0u8; 64];
            let _ = tokio::time::timeout(Duration::from_secs(120), socket.read(&mut buf)).await;
            Some(start.elapsed())
        };
        let (slow, idle) = tokio::join!(slow, idle);
        let bucket = |d: Option<Duration>| d.map_or("no connection".to_owned(), |d| format!("cut within {} s", d.as_secs_f64().ceil() as u64));
        error(&tally, format!("slow headers {}", bucket(slow)));
        error(&tally, format!("idle socket {}", bucket(idle)));
    }
    Ok(())
}
