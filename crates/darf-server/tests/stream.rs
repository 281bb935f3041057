//! `GET /v1/stream` against a real server: ordering, several streams, backpressure, bad messages.

mod common;

use std::time::{Duration, Instant};

use common::{connect, kitti_jpegs, kitti_png, metric, run_stream, schema, to_jpeg, video_jpegs, Server};
use futures_util::{SinkExt, StreamExt};
use serde_json::Value;
use tokio_tungstenite::tungstenite::Message;

/// The next JSON message, skipping pings.
async fn next(ws: &mut common::Ws) -> Value {
    loop {
        match tokio::time::timeout(Duration::from_secs(120), ws.next()).await.expect("reply").expect("open").expect("ok") {
            Message::Text(t) => return serde_json::from_str(&t).expect("JSON"),
            Message::Close(c) => panic!("stream closed: {c:?}"),
            _ => {}
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn video_frames_over_one_stream_come_back_in_order() {
    let server = Server::start(&["--stream-queue", "64"]);
    let (frames, origin) = video_jpegs();
    assert_eq!(frames.len(), 38, "{origin}");
    eprintln!("streaming 38 frames from {origin}");
    let ws = connect(&server.ws_url("/v1/stream?mode=lossless"), None).await.expect("connect");
    let report = run_stream(ws, &frames, None).await;

    report.assert_complete_and_ordered(38);
    assert_eq!(report.results, (0..38).collect::<Vec<_>>(), "lossless: every frame gets a result");
    let validator = schema();
    for (i, msg) in report.messages.iter().enumerate() {
        assert_eq!(msg["type"], "result", "{msg}");
        assert_eq!(msg["timestamp_ms"].as_u64(), Some(1000 + 40 * i as u64), "timestamp not echoed: {msg}");
        assert!(validator.is_valid(&msg["result"]), "not a frame result: {msg}");
        assert_eq!(msg["result"]["frame"].as_u64(), Some(i as u64));
    }
    let with_distance = report.messages.iter().flat_map(|m| m["result"]["detections"].as_array().cloned().unwrap_or_default())
        .filter(|d| d["distance_m"].as_f64().is_some_and(|m| m > 0.0))
        .count();
    assert!(with_distance > 10, "only {with_distance} detections with a distance over 38 frames");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn four_streams_at_once_each_get_complete_ordered_results() {
    let server = Server::start(&["--stream-queue", "16"]);
    let frames: Vec<Vec<u8>> = kitti_jpegs().into_iter().take(6).collect();
    let mut clients = Vec::new();
    for _ in 0..4 {
        let ws = connect(&server.ws_url("/v1/stream?mode=lossless"), None).await.expect("connect");
        let frames = frames.clone();
        clients.push(tokio::spawn(async move { run_stream(ws, &frames, None).await }));
    }
    let text = loop {
        let t = server.metrics().await;
        if metric(&t, "darf_active_streams") == Some(4.0) || clients.iter().all(|c| c.is_finished()) {
            break t;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(metric(&text, "darf_active_streams"), Some(4.0), "four streams open at once");
    for client in clients {
        let report = client.await.expect("client finishes");
        report.assert_complete_and_ordered(6);
        assert_eq!(report.results.len(), 6, "lossless streams lose nothing: {:?}", report.messages);
    }
    let text = server.metrics().await;
    assert_eq!(metric(&text, r#"darf_frames_total{outcome="ok",transport="stream"}"#), Some(24.0));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flooding_in_realtime_mode_reports_drops_and_memory_stays_bounded() {
    let server = Server::start(&["--stream-queue", "2"]);
    let frame = to_jpeg(&kitti_png("000005"));
    // Warm up the models' buffers so the memory baseline includes them: a first, smaller
    // flood, so that every pass the stream's schedule makes has run.
    let ws = connect(&server.ws_url("/v1/stream"), None).await.expect("connect");
    run_stream(ws, &vec![frame.clone(); 100], None).await;
    let rss = |t: &str| metric(t, "process_resident_memory_bytes").expect("resident memory exported");
    let warm = server.metrics().await;
    let before = rss(&warm);
    let dropped_before = metric(&warm, "darf_frames_dropped_total").unwrap_or(0.0);

    // 400 frames of ~150 kB (about 60 MB) as fast as the socket takes them.
    let n = 400u64;
    let flood = vec![frame; n as usize];
    let sent_bytes: usize = flood.iter().map(Vec::len).sum();
    let ws = connect(&server.ws_url("/v1/stream"), None).await.expect("connect");
    let report = run_stream(ws, &flood, None).await;
    report.assert_complete_and_ordered(n);
    assert!(report.dropped.len() > n as usize / 2, "real-time mode should drop most of a flood: {} dropped", report.dropped.len());
    assert!(!report.results.is_empty());
    assert!(report.messages.iter().any(|m| m["type"] == "dropped" && m["reason"] == "queue_full"));

    let text = server.metrics().await;
    assert_eq!(metric(&text, "darf_frames_dropped_total"), Some(dropped_before + report.dropped.len() as f64));
    assert_eq!(metric(&text, "darf_queue_depth"), Some(0.0));
    let after = rss(&text);
    let growth = after - before;
    eprintln!("flood of {sent_bytes} bytes: resident {before:.0} → {after:.0} bytes");
    assert!(growth < sent_bytes as f64 / 3.0, "memory grew by {growth:.0} bytes for a {sent_bytes}-byte flood");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_messages_get_errors_and_the_stream_stays_open() {
    let server = Server::start(&[]);
    let good = to_jpeg(&kitti_png("000003"));
    let mut ws = connect(&server.ws_url("/v1/stream"), None).await.expect("connect");
    for bad in ["not json", r#"{"id": [1, 2]}"#, r#"{"id": 1, "colour": "red"}"#] {
        ws.send(Message::Text(bad.into())).await.expect("send");
        let msg = next(&mut ws).await;
        assert_eq!(msg["type"], "error", "{msg}");
        assert_eq!(msg["error"], "bad_message", "{msg}");
        assert!(msg["id"].is_null());
        assert!(msg["detail"].as_str().is_some_and(|d| !d.is_empty()));
    }
    let frames: [(&str, Vec<u8>, &str); 4] = [
        ("garbage", b"garbage bytes".to_vec(), "not an image"),
        ("empty", Vec::new(), "not an image"),
        ("cut", good[..good.len() / 2].to_vec(), "truncated JPEG"),
        ("zero", common::EMPTY_PNG.to_vec(), "dimensions"),
    ];
    for (id, bytes, detail) in frames {
        ws.send(Message::Text(format!(r#"{{"id": "{id}", "timestamp_ms": 5}}"#).into())).await.expect("send");
        ws.send(Message::Binary(bytes.into())).await.expect("send");
        let msg = next(&mut ws).await;
        assert_eq!((msg["type"].as_str(), msg["id"].as_str(), msg["error"].as_str()), (Some("error"), Some(id), Some("bad_image")), "{msg}");
        assert!(msg["detail"].as_str().is_some_and(|d| d.contains(detail)), "{msg}");
    }
    // Still open; a frame without a text message gets its sequence number as id, and here an
    // error: the stream runs on the client's timestamps, and a frame without one would mix in
    // its arrival time.
    ws.send(Message::Binary(good.clone().into())).await.expect("send");
    let msg = next(&mut ws).await;
    assert_eq!((msg["type"].as_str(), msg["error"].as_str()), (Some("error"), Some("bad_timestamp")), "{msg}");
    assert_eq!(msg["id"], 4, "{msg}");
    assert!(msg["detail"].as_str().is_some_and(|d| d.contains("one clock")), "{msg}");
    assert!(msg["timestamp_ms"].is_null());

    // A frame whose time does not come after the last one's gets an error, and the next does not.
    for (id, ms, want) in [("t1", 1e6, "result"), ("t1-again", 1e6, "bad_timestamp"), ("t0", 5e5, "bad_timestamp"), ("t2", 1.1e6, "result")] {
        ws.send(Message::Text(format!(r#"{{"id": "{id}", "timestamp_ms": {ms}}}"#).into())).await.expect("send");
        ws.send(Message::Binary(good.clone().into())).await.expect("send");
        let msg = next(&mut ws).await;
        let got = if msg["type"] == "result" { "result" } else { msg["error"].as_str().unwrap_or("?") };
        assert_eq!((msg["id"].as_str(), got), (Some(id), want), "{msg}");
        if want == "bad_timestamp" {
            assert!(msg["detail"].as_str().is_some_and(|d| d.contains("does not come after")), "{msg}");
        }
    }

    // Oversized messages close this stream only.
    let huge = vec![0u8; 17 * 1024 * 1024];
    let _ = ws.send(Message::Binary(huge.into())).await;
    let r = reqwest::get(server.url("/healthz")).await.expect("healthz");
    assert_eq!(r.status(), 200);
    let r = reqwest::get(server.url("/v1/stream?mode=fast")).await.expect("GET");
    assert_eq!(r.status(), 400);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_vanished_client_frees_its_stream() {
    let server = Server::start(&["--stream-queue", "8"]);
    let frame = to_jpeg(&kitti_png("000010"));
    let mut ws = connect(&server.ws_url("/v1/stream?mode=lossless"), None).await.expect("connect");
    for _ in 0..6 {
        ws.send(Message::Binary(frame.clone().into())).await.expect("send");
    }
    // Gone without a close frame.
    drop(ws);
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let text = server.metrics().await;
        if metric(&text, "darf_active_streams") == Some(0.0) && metric(&text, "darf_queue_depth") == Some(0.0) {
            let done = metric(&text, r#"darf_frames_total{outcome="ok",transport="stream"}"#).unwrap_or(0.0);
            assert!(done < 6.0, "frames of a vanished client should be discarded, {done} were processed");
            break;
        }
        assert!(Instant::now() < deadline, "stream resources not freed:\n{text}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_on_arrival_times_refuses_client_timestamps_in_order() {
    let server = Server::start(&["--stream-queue", "8"]);
    let good = to_jpeg(&kitti_png("000010"));
    let mut ws = connect(&server.ws_url("/v1/stream?mode=lossless"), None).await.expect("connect");
    // No timestamp first: the stream runs on arrival times. A timestamped frame sent right
    // behind it is refused, and its answer still comes in its turn.
    ws.send(Message::Binary(good.clone().into())).await.expect("send");
    ws.send(Message::Text(r#"{"id": "stamped", "timestamp_ms": 123}"#.into())).await.expect("send");
    ws.send(Message::Binary(good.clone().into())).await.expect("send");
    ws.send(Message::Binary(good.into())).await.expect("send");
    let mut answers = Vec::new();
    while answers.len() < 3 {
        let msg = next(&mut ws).await;
        answers.push((msg["id"].to_string(), msg["type"].as_str().unwrap_or("").to_owned(), msg["error"].as_str().unwrap_or("").to_owned()));
    }
    assert_eq!(answers[0], ("0".into(), "result".into(), String::new()), "{answers:?}");
    assert_eq!(answers[1], ("\"stamped\"".into(), "error".into(), "bad_timestamp".into()), "{answers:?}");
    assert_eq!(answers[2], ("2".into(), "result".into(), String::new()), "{answers:?}");
}
