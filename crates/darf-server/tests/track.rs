//! Tracking on `GET /v1/stream`: one tracker per stream, driven by the client's timestamps.

mod common;

use std::collections::BTreeSet;

use common::{connect, run_stream_with, schema, video_jpegs, Server, StreamReport};
use serde_json::{json, Value};

/// The test video's two cars are what the tracking checks follow; KITTI stills are no sequence.
fn video() -> Option<Vec<Vec<u8>>> {
    let (frames, origin) = video_jpegs();
    if !origin.starts_with("test_video.mp4") {
        eprintln!("skipped: tracking needs the test video's frames, and ffmpeg is not installed");
        return None;
    }
    assert_eq!(frames.len(), 38, "{origin}");
    Some(frames)
}

fn detections(msg: &Value) -> Vec<&Value> {
    assert_eq!(msg["type"], "result", "{msg}");
    msg["result"]["detections"].as_array().map(|d| d.iter().collect()).unwrap_or_default()
}

/// The track ids of the cars in each result, in frame order.
fn car_ids(report: &StreamReport) -> Vec<Vec<u64>> {
    report
        .messages
        .iter()
        .map(|m| detections(m).into_iter().filter(|d| d["class"] == "car").filter_map(|d| d["track_id"].as_u64()).collect())
        .collect()
}

/// Opens a lossless stream and sends `frames` on it in the background.
async fn spawn_stream(
    url: &str,
    frames: Vec<Vec<u8>>,
    meta: impl Fn(usize) -> Option<Value> + Send + 'static,
) -> tokio::task::JoinHandle<StreamReport> {
    let ws = connect(url, None).await.expect("connect");
    tokio::spawn(async move { run_stream_with(ws, &frames, None, meta).await })
}

/// Every result is a valid frame result, no id is given twice in one frame, and the ids start at 1.
fn check_ids(name: &str, report: &StreamReport) -> BTreeSet<u64> {
    let validator = schema();
    let mut all = BTreeSet::new();
    for msg in &report.messages {
        assert!(validator.is_valid(&msg["result"]), "{name}: not a frame result: {msg}");
        let ids: Vec<u64> = detections(msg).iter().filter_map(|d| d["track_id"].as_u64()).collect();
        let distinct: BTreeSet<u64> = ids.iter().copied().collect();
        assert_eq!(distinct.len(), ids.len(), "{name}: an id given twice in one frame: {msg}");
        all.extend(distinct);
    }
    assert_eq!(all.first(), Some(&1), "{name}: a stream's ids start at 1: {all:?}");
    all
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_stream_tracks_its_objects_at_the_client_timestamps() {
    let Some(frames) = video() else { return };
    let server = Server::start(&["--stream-queue", "64"]);
    let url = server.ws_url("/v1/stream?mode=lossless");

    // Four streams at once: every frame at 40 ms steps; every other frame at its real time
    // (80 ms steps); twelve frames with a 5 s jump in the timestamps after the sixth, longer
    // than a track outlives its last match; six frames with no metadata (the arrival time).
    let halved: Vec<Vec<u8>> = frames.iter().step_by(2).cloned().collect();
    let gap_ms = |i: usize| 1000 + 40 * i + if i >= 6 { 5000 } else { 0 };
    let full = spawn_stream(&url, frames.clone(), |i| Some(json!({ "id": i, "timestamp_ms": 1000 + 40 * i }))).await;
    let skip = spawn_stream(&url, halved, |i| Some(json!({ "id": i, "timestamp_ms": 1000 + 80 * i }))).await;
    let gap = spawn_stream(&url, frames[..12].to_vec(), move |i| Some(json!({ "id": i, "timestamp_ms": gap_ms(i) }))).await;
    let bare = spawn_stream(&url, frames[..6].to_vec(), |_| None).await;
    let (full, skip, gap, bare) = (full.await.expect("full"), skip.await.expect("skip"), gap.await.expect("gap"), bare.await.expect("bare"));

    // Every frame: the two cars keep their ids.
    full.assert_complete_and_ordered(38);
    assert_eq!(full.results.len(), 38, "lossless: every frame gets a result");
    check_ids("every frame", &full);
    for (i, msg) in full.messages.iter().enumerate() {
        assert_eq!(msg["result"]["timestamp_ms"].as_f64(), Some(1000.0 + 40.0 * i as f64), "the time used is in the result: {msg}");
        for d in detections(msg) {
            assert!(d["distance_raw_m"].is_number() || d["distance_raw_m"].is_null(), "{d}");
            if d["track_id"].is_null() {
                assert_eq!(d["distance_m"], d["distance_raw_m"], "an untracked distance is the frame's own: {d}");
            }
        }
    }
    // The stream's schedule: depth and the full frame every 800 ms of its clock, crops between.
    let ran: Vec<(bool, String)> = full
        .messages
        .iter()
        .map(|m| (m["result"]["ran"]["depth"].as_bool().unwrap(), m["result"]["ran"]["detect"].as_str().unwrap().to_owned()))
        .collect();
    let depth_frames = ran.iter().filter(|r| r.0).count();
    eprintln!("stream of 38 frames at 40 ms: depth on {depth_frames}: {ran:?}");
    assert_eq!(ran[0], (true, "full".to_owned()), "the first frame gets everything");
    assert!((2..=8).contains(&depth_frames), "depth on {depth_frames} of 38 frames (1.5 s at 800 ms)");
    assert!(ran.iter().filter(|r| r.1 != "full").count() >= 25, "{ran:?}");
    let ids = car_ids(&full);
    let car_ids_seen: BTreeSet<u64> = ids.iter().flatten().copied().collect();
    let tracked_frames = ids.iter().filter(|f| !f.is_empty()).count();
    assert!(car_ids_seen.len() <= 3, "the two cars should keep their ids: {ids:?}");
    assert!(tracked_frames >= 30, "only {tracked_frames} of 38 frames have a tracked car: {ids:?}");
    let raw = full.messages.iter().flat_map(detections).filter(|d| d["distance_raw_m"].as_f64().is_some_and(|m| m > 0.0)).count();
    assert!(raw > 30, "only {raw} detections with a raw distance");
    let speeds = full
        .messages
        .iter()
        .flat_map(detections)
        .filter(|d| d["track_id"].is_u64() && d["closing_speed_mps"].is_number())
        .count();
    assert!(speeds > 20, "only {speeds} tracked detections with a closing speed");

    // Every other frame, at its real time: still tracked, from 1 again (its own tracker).
    skip.assert_complete_and_ordered(19);
    check_ids("every other frame", &skip);
    let ids = car_ids(&skip);
    let seen: BTreeSet<u64> = ids.iter().flatten().copied().collect();
    let tracked_frames = ids.iter().filter(|f| !f.is_empty()).count();
    assert!(seen.len() <= 3 && tracked_frames >= 14, "every other frame: {ids:?}");

    // The 5 s jump ends every track: the cars come back with new ids. Had the server counted
    // frames or used arrival times, the ids would go on.
    gap.assert_complete_and_ordered(12);
    check_ids("gap", &gap);
    let ids = car_ids(&gap);
    let before: BTreeSet<u64> = ids[..6].iter().flatten().copied().collect();
    let after: BTreeSet<u64> = ids[6..].iter().flatten().copied().collect();
    assert!(!before.is_empty() && !after.is_empty(), "cars tracked on both sides of the gap: {ids:?}");
    assert!(before.last() < after.first(), "new ids after the gap, never reused: {ids:?}");

    // No timestamps: the arrival times drive the tracker; the result has no timestamp.
    bare.assert_complete_and_ordered(6);
    check_ids("no timestamps", &bare);
    assert!(bare.messages.iter().all(|m| m["timestamp_ms"].is_null() && m["result"].get("timestamp_ms").is_none()));

    // Single HTTP frames are not tracked.
    let response = reqwest::Client::new()
        .post(server.url("/v1/detect"))
        .header("content-type", "image/jpeg")
        .body(frames[10].clone())
        .send()
        .await
        .expect("POST /v1/detect");
    assert_eq!(response.status(), 200);
    let body: Value = response.json().await.expect("JSON");
    let dets = body["detections"].as_array().expect("detections");
    assert!(!dets.is_empty(), "{body}");
    assert!(dets.iter().all(|d| d["track_id"].is_null() && d["ttc_s"].is_null()), "{body}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_track_gives_no_ids() {
    let Some(frames) = video() else { return };
    let server = Server::start(&["--no-track", "--stream-queue", "16"]);
    let config: Value = reqwest::get(server.url("/v1/config")).await.expect("config").json().await.expect("JSON");
    assert_eq!(config["pipeline"]["tracker"]["enabled"], false, "{config}");
    let ws = connect(&server.ws_url("/v1/stream?mode=lossless"), None).await.expect("connect");
    let report = run_stream_with(ws, &frames[..8], None, |i| Some(json!({ "id": i, "timestamp_ms": 40 * i }))).await;
    report.assert_complete_and_ordered(8);
    let validator = schema();
    let mut with_distance = 0;
    for msg in &report.messages {
        assert!(validator.is_valid(&msg["result"]), "not a frame result: {msg}");
        for d in detections(msg) {
            assert!(d["track_id"].is_null() && d["closing_speed_mps"].is_null() && d["ttc_s"].is_null(), "{d}");
            assert_eq!(d["distance_m"], d["distance_raw_m"], "{d}");
            with_distance += usize::from(d["distance_m"].is_number());
        }
    }
    assert!(with_distance > 8, "only {with_distance} detections with a distance");
}
