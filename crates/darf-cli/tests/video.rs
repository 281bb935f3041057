//! `darf-cli video.mp4`: every frame, outputs that read back, streams over HTTP, bad input.
#![cfg(feature = "video")]

mod common;
#[path = "../../../tests/support/clip_server.rs"]
mod clip_server;

use std::path::{Path, PathBuf};
use std::process::Command;

use clip_server::ClipServer;
use common::{darf, jsonl as lines, shared, stderr};
use darf_core::video::{VideoItem, VideoOptions, VideoReader};

fn test_video() -> PathBuf {
    shared().join("data/video/test_video.mp4")
}

/// Per channel topic: its schema name and message count, read back with the `mcap` crate.
fn mcap_channels(path: &Path) -> std::collections::BTreeMap<String, (String, u64)> {
    let bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("the file has its summary section");
    let stats = summary.stats.expect("statistics");
    summary
        .channels
        .values()
        .map(|c| {
            let schema = c.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
            (c.topic.clone(), (schema, stats.channel_message_counts.get(&c.id).copied().unwrap_or(0)))
        })
        .collect()
}

fn decoded_frames(path: &Path) -> Vec<(u32, u32)> {
    VideoReader::open(path.to_str().unwrap(), VideoOptions::default())
        .unwrap()
        .filter_map(|i| match i {
            Ok(VideoItem::Frame(f)) => Some(f.image.dimensions()),
            _ => None,
        })
        .collect()
}

#[test]
fn test_video_gives_38_results_an_mcap_and_an_annotated_mp4() {
    let dir = tempfile::tempdir().unwrap();
    let (jsonl, mcap, mp4) = (dir.path().join("out.jsonl"), dir.path().join("out.mcap"), dir.path().join("out.mp4"));
    let out = darf(&[
        test_video().to_str().unwrap(),
        "--jsonl",
        jsonl.to_str().unwrap(),
        "--mcap",
        mcap.to_str().unwrap(),
        "--out-video",
        mp4.to_str().unwrap(),
    ]);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("38 frame(s) processed, 0 failed"), "{err}");

    let results = lines(&jsonl);
    assert_eq!(results.len(), 38);
    for (i, r) in results.iter().enumerate() {
        assert_eq!(r["frame"].as_u64(), Some(i as u64));
        let ts = r["timestamp_ms"].as_f64().unwrap();
        assert!((ts - 40.0 * i as f64).abs() < 1.0, "frame {i} at {ts} ms");
    }
    let with_cars = results
        .iter()
        .filter(|r| {
            r["detections"].as_array().unwrap().iter().any(|d| d["class"] == "car" && d["distance_m"].as_f64().is_some_and(|m| m > 0.0))
        })
        .count();
    assert!(with_cars >= 30, "cars with distances in {with_cars} of 38 frames");

    let channels = mcap_channels(&mcap);
    let expected = [
        ("/camera/image", "foxglove.CompressedImage"),
        ("/darf/annotations", "foxglove.ImageAnnotations"),
        ("/darf/depth", "foxglove.CompressedImage"),
        ("/darf/detections", "darf.FrameResult"),
    ];
    assert_eq!(channels.len(), 4, "{channels:?}");
    // Depth is published on the frames it ran on: the schedule's every 800 ms, and more.
    let depth_frames = results.iter().filter(|r| r["ran"]["depth"] == true).count();
    assert!((2..38).contains(&depth_frames), "depth on {depth_frames} frames");
    for (topic, schema) in expected {
        let n = if topic == "/darf/depth" { depth_frames as u64 } else { 38 };
        assert_eq!(channels.get(topic), Some(&(schema.to_owned(), n)), "{topic}: {channels:?}");
    }
    // Message times are the frames' timestamps, and images are JPEG.
    let bytes = std::fs::read(&mcap).unwrap();
    let mut times = Vec::new();
    let mut tracked_labels = 0;
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let message = message.unwrap();
        if message.channel.topic == "/camera/image" {
            times.push(message.log_time);
            assert_eq!(message.publish_time, message.log_time);
            let v: serde_json::Value = serde_json::from_slice(&message.data).unwrap();
            assert_eq!(v["format"], "jpeg");
            assert_eq!(v["frame_id"], "camera");
        }
        if message.channel.topic == "/darf/annotations" {
            let v: serde_json::Value = serde_json::from_slice(&message.data).unwrap();
            assert!(v["points"].as_array().unwrap().iter().all(|p| p["type"] == 2 && p["points"].as_array().unwrap().len() == 4));
            // Labels of tracked objects start with their id: "#1 car 0.88 19.7m TTC 6.4s".
            let texts = v["texts"].as_array().unwrap();
            tracked_labels += texts.iter().filter(|t| t["text"].as_str().unwrap().starts_with('#')).count();
        }
    }
    assert!(tracked_labels >= 60, "two cars tracked over most of 38 frames, got {tracked_labels} labels with an id");
    assert_eq!(times.len(), 38);
    assert_eq!(times[1] - times[0], 40_000_000);

    let frames = decoded_frames(&mp4);
    assert_eq!(frames.len(), 38);
    assert!(frames.iter().all(|&d| d == (1280, 720)));
}

#[test]
fn frame_selection_and_serial_stages_give_the_same_results() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.jsonl"), dir.path().join("b.jsonl"));
    let select = ["--start", "10", "--every", "5", "--max-frames", "3"];
    let mut args = vec![test_video().to_str().unwrap().to_owned(), "--jsonl".into(), a.to_str().unwrap().into()];
    args.extend(select.iter().map(|s| s.to_string()));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    assert!(darf(&args).status.success());
    let mut serial: Vec<&str> = args.clone();
    serial[2] = b.to_str().unwrap();
    serial.push("--serial");
    let out = darf(&serial);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stderr(&out).contains("(serial)"));
    let (staged, serial) = (lines(&a), lines(&b));
    let frames: Vec<u64> = staged.iter().map(|r| r["frame"].as_u64().unwrap()).collect();
    assert_eq!(frames, [10, 15, 20]);
    for (x, y) in staged.iter().zip(&serial) {
        assert_eq!(x["detections"], y["detections"]);
    }
}

/// Serves `path` over HTTP on a free local port; after `stall_after` bytes of a response it
/// stops sending but keeps the connection open.
fn serve(path: PathBuf, stall_after: Option<usize>) -> ClipServer {
    ClipServer::start(0, std::sync::Arc::new(std::fs::read(path).unwrap()), stall_after)
}

#[test]
fn a_stream_url_gives_the_same_38_results() {
    let dir = tempfile::tempdir().unwrap();
    let (file, http) = (dir.path().join("file.jsonl"), dir.path().join("http.jsonl"));
    assert!(darf(&[test_video().to_str().unwrap(), "--jsonl", file.to_str().unwrap(), "-q"]).status.success());
    let clip = serve(test_video(), None);
    let url = &clip.url;
    let out = darf(&[url, "--jsonl", http.to_str().unwrap(), "-q"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let (a, b) = (lines(&file), lines(&http));
    assert_eq!(b.len(), 38);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!((&x["frame"], &x["timestamp_ms"], &x["detections"]), (&y["frame"], &y["timestamp_ms"], &y["detections"]));
    }
    assert_eq!(b[0]["source"], url.as_str());
}

#[test]
fn a_stream_that_stops_sending_times_out_with_closed_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let (jsonl, mcap) = (dir.path().join("out.jsonl"), dir.path().join("out.mcap"));
    let bytes = std::fs::metadata(test_video()).unwrap().len() as usize;
    let clip = serve(test_video(), Some(bytes / 2));
    let started = std::time::Instant::now();
    let out = darf(&[&clip.url, "--jsonl", jsonl.to_str().unwrap(), "--mcap", mcap.to_str().unwrap(), "--timeout", "3", "-q"]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(started.elapsed().as_secs() < 40, "took {:?}", started.elapsed());
    assert!(err.contains("no data for 3 s") || err.contains("no answer within 3 s"), "{err}");
    let results = lines(&jsonl);
    assert!(results.len() < 38);
    let channels = mcap_channels(&mcap);
    assert_eq!(channels["/darf/detections"].1 as usize, results.len());
}

#[test]
fn a_truncated_video_keeps_what_was_processed_valid() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(test_video()).unwrap();
    let half = dir.path().join("half.mp4");
    std::fs::write(&half, &bytes[..bytes.len() / 2]).unwrap();
    let (jsonl, mcap, mp4) = (dir.path().join("out.jsonl"), dir.path().join("out.mcap"), dir.path().join("out.mp4"));
    let out = darf(&[
        half.to_str().unwrap(),
        "--jsonl",
        jsonl.to_str().unwrap(),
        "--mcap",
        mcap.to_str().unwrap(),
        "--out-video",
        mp4.to_str().unwrap(),
        "-q",
    ]);
    let err = stderr(&out);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("half.mp4") && err.contains("cut off"), "{err}");
    let results = lines(&jsonl);
    let ok = results.iter().filter(|r| r.get("error").is_none()).count();
    assert!(ok >= 5 && results.len() < 38, "{ok} results of {}", results.len());
    // Every output is complete up to the break: the MCAP has its summary, the MP4 its index.
    let channels = mcap_channels(&mcap);
    assert_eq!(channels["/camera/image"].1 as usize, ok, "{channels:?}");
    assert_eq!(channels["/darf/detections"].1 as usize, results.len(), "{channels:?}");
    assert_eq!(decoded_frames(&mp4).len(), ok);
}

#[test]
fn a_text_file_named_mp4_is_refused_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let fake = dir.path().join("clip.mp4");
    std::fs::write(&fake, "not a video at all\n".repeat(100)).unwrap();
    let out = darf(&[fake.to_str().unwrap()]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(err.contains("clip.mp4") && err.contains("not a video"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn a_video_with_a_corrupt_middle_goes_on_past_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut bytes = std::fs::read(test_video()).unwrap();
    // 4 kB of noise in the middle of the picture data, as a bad sector or a broken copy leaves.
    let mid = bytes.len() / 2;
    let mut x = 0x2545_f491u32;
    for b in &mut bytes[mid..mid + 4096] {
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        *b = x as u8;
    }
    let video = dir.path().join("scratched.mp4");
    std::fs::write(&video, &bytes).unwrap();
    let (jsonl, mp4) = (dir.path().join("out.jsonl"), dir.path().join("out.mp4"));
    let out = darf(&[video.to_str().unwrap(), "--jsonl", jsonl.to_str().unwrap(), "--out-video", mp4.to_str().unwrap(), "-q"]);
    let err = stderr(&out);
    assert!(!err.contains("panicked"), "{err}");
    let results = lines(&jsonl);
    let ok = results.iter().filter(|r| r.get("error").is_none()).count();
    // Frames past the damage are processed: most of the clip comes through, each line whole.
    assert!(ok >= 30 && results.len() <= 38, "{ok} results of {}: {err}", results.len());
    assert!(results.iter().all(|r| r["frame"].is_u64()), "{results:?}");
    let last = results.last().unwrap()["frame"].as_u64().unwrap();
    assert!(last >= 35, "stopped at frame {last}: {err}");
    assert_eq!(decoded_frames(&mp4).len(), ok);
}

#[test]
fn a_zero_byte_file_and_a_stream_of_garbage_are_refused_clearly() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["empty.mp4", "empty.png"] {
        let path = dir.path().join(name);
        std::fs::write(&path, b"").unwrap();
        let out = darf(&[path.to_str().unwrap(), "-q"]);
        let err = stderr(&out);
        assert!(!out.status.success(), "{name}: {err}");
        assert!(err.contains(name) && !err.contains("panicked"), "{name}: {err}");
    }
    // An HTTP "stream" whose bytes are noise: refused once FFmpeg has looked, not waited on.
    let noise = dir.path().join("noise.bin");
    std::fs::write(&noise, (0..200_000u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect::<Vec<_>>()).unwrap();
    let clip = serve(noise, None);
    let started = std::time::Instant::now();
    let out = darf(&[&clip.url, "-q", "--timeout", "5"]);
    let err = stderr(&out);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("clip.mp4") && !err.contains("panicked"), "{err}");
    assert!(started.elapsed() < std::time::Duration::from_secs(30), "took {:?}", started.elapsed());
}

#[test]
fn ctrl_c_stops_cleanly_with_outputs_closed() {
    let dir = tempfile::tempdir().unwrap();
    let (jsonl, mcap, mp4) = (dir.path().join("out.jsonl"), dir.path().join("out.mcap"), dir.path().join("out.mp4"));
    let clip = shared().join("data/video/solidWhiteRight.mp4");
    let child = Command::new(env!("CARGO_BIN_EXE_darf-cli"))
        .arg("--models")
        .arg(shared().join("models"))
        .arg(&clip)
        .args(["--jsonl", jsonl.to_str().unwrap(), "--mcap", mcap.to_str().unwrap(), "--out-video", mp4.to_str().unwrap()])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while std::fs::read_to_string(&jsonl).map_or(0, |t| t.lines().count()) < 3 {
        assert!(std::time::Instant::now() < deadline, "no results within 120 s");
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let status = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert!(err.contains("interrupted: outputs closed"), "{err}");
    let results = lines(&jsonl);
    assert!(results.len() >= 3 && results.len() < 221, "{} results", results.len());
    let channels = mcap_channels(&mcap);
    assert_eq!(channels["/darf/detections"].1 as usize, results.len());
    assert_eq!(decoded_frames(&mp4).len(), results.len());
}
