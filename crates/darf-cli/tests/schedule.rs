//! The frame scheduler on real video: what runs on which frame, results one per frame in order,
//! distances on frames without depth, a scene that jumps, and `--schedule every-frame`.
#![cfg(feature = "video")]

mod common;

use std::path::{Path, PathBuf};

use common::{darf, darf_sub, jsonl, shared, stderr};
use serde_json::Value;

fn kitti_video() -> PathBuf {
    shared().join("data/kitti_tracking/0000/video.mp4")
}

/// Every frame's result of `darf-cli VIDEO --serial` with `extra` options.
fn run(video: &Path, extra: &[&str]) -> Vec<Value> {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("out.jsonl");
    let mut args = vec![video.to_str().unwrap(), "--jsonl", out_path.to_str().unwrap(), "-q", "--serial"];
    args.extend_from_slice(extra);
    let out = darf(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    jsonl(&out_path)
}

fn ran(frame: &Value) -> (bool, String) {
    (frame["ran"]["depth"].as_bool().unwrap(), frame["ran"]["detect"].as_str().unwrap().to_owned())
}

fn iou(a: &Value, b: &Value) -> f64 {
    let f = |v: &Value, i: usize| v[i].as_f64().unwrap();
    let (ix, iy) = ((f(a, 2).min(f(b, 2)) - f(a, 0).max(f(b, 0))).max(0.0), (f(a, 3).min(f(b, 3)) - f(a, 1).max(f(b, 1))).max(0.0));
    let area = |v: &Value| (f(v, 2) - f(v, 0)) * (f(v, 3) - f(v, 1));
    let inter = ix * iy;
    inter / (area(a) + area(b) - inter)
}

#[test]
fn adaptive_schedule_skips_work_and_keeps_every_frame() {
    let frames = run(&kitti_video(), &[]);
    assert_eq!(frames.len(), 154, "one result per frame");
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f["frame"], i as u64, "results in order");
    }
    let depth = frames.iter().filter(|f| ran(f).0).count();
    let full = frames.iter().filter(|f| ran(f).1 == "full").count();
    let crops = frames.iter().filter(|f| ran(f).1 == "roi").count();
    eprintln!("KITTI 0000 (10 fps): depth on {depth}, full-frame detection on {full}, crops on {crops} of 154 frames");
    // 800 ms cadences at 10 fps: every 8th frame, plus the early passes.
    assert!((16..=40).contains(&depth), "depth on {depth} frames");
    assert!((16..=50).contains(&full), "full-frame detection on {full} frames");
    assert_eq!(ran(&frames[0]), (true, "full".to_owned()), "the first frame gets everything");
    assert!(!ran(&frames[1]).0 && ran(&frames[1]).1 != "full", "{}", frames[1]["ran"]);

    // Frames without depth still range their objects, from the tracks.
    let (mut carried, mut with_speed) = (0, 0);
    for f in frames.iter().filter(|f| !ran(f).0) {
        for d in f["detections"].as_array().unwrap() {
            assert!(d["relative_depth"].is_null(), "no depth map on this frame: {d}");
            if d["track_id"].is_u64() && d["distance_m"].is_f64() {
                carried += 1;
                // A speed needs two distances; a range filter that just restarted has one.
                with_speed += usize::from(d["closing_speed_mps"].is_f64());
            }
        }
    }
    assert!(carried >= 200, "tracked objects with distances on frames without depth: {carried}");
    // A car or person first seen between depth frames is ranged by its size at once: every
    // tracked one detected on the frame, whose box the frame does not cut, has a distance (a
    // predicted box's track forgets a distance left unmeasured for `max_age_s`).
    for f in &frames {
        let (w, h) = (f["width"].as_f64().unwrap(), f["height"].as_f64().unwrap());
        for d in f["detections"].as_array().unwrap() {
            let b: Vec<f64> = d["bbox"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            let whole = b[0] > 1.0 && b[1] > 1.0 && b[2] < w - 1.0 && b[3] < h - 1.0;
            let seen = d["predicted"] == false;
            if d["track_id"].is_u64() && seen && whole && (d["class"] == "car" || d["class"] == "person") {
                assert!(d["distance_m"].is_f64(), "frame {}: a tracked {} without a distance: {d}", f["frame"], d["class"]);
            }
        }
    }
    assert!(with_speed * 10 >= carried * 9, "{with_speed} of {carried} with a closing speed");
    let predicted = frames.iter().flat_map(|f| f["detections"].as_array().unwrap()).filter(|d| d["predicted"] == true).count();
    eprintln!("{carried} tracked distances on frames without depth, {predicted} predicted boxes");
    for d in frames.iter().flat_map(|f| f["detections"].as_array().unwrap()).filter(|d| d["predicted"] == true) {
        assert!(d["track_id"].is_u64(), "a predicted box belongs to a track: {d}");
    }
}

#[test]
fn highway_clip_at_25_fps_skips_most_passes() {
    let frames = run(&shared().join("data/video/solidWhiteRight.mp4"), &["--max-frames", "100"]);
    assert_eq!(frames.len(), 100);
    let depth = frames.iter().filter(|f| ran(f).0).count();
    let full = frames.iter().filter(|f| ran(f).1 == "full").count();
    eprintln!("solidWhiteRight (25 fps), 100 frames: depth on {depth}, full-frame detection on {full}");
    // 4 s at 800 ms: 5 of each, and a few early ones at most.
    assert!((5..=15).contains(&depth), "depth on {depth} frames");
    assert!((5..=15).contains(&full), "full-frame detection on {full} frames");
}

#[test]
fn every_frame_schedule_runs_everything_on_every_frame() {
    let video = shared().join("data/video/test_video.mp4");
    let frames = run(&video, &["--schedule", "every-frame"]);
    assert_eq!(frames.len(), 38);
    for f in &frames {
        assert!(ran(f).0, "depth on every frame: {}", f["ran"]);
        assert_ne!(ran(f).1, "none");
        assert!(f["detections"].as_array().unwrap().iter().all(|d| d["predicted"] == false && d["relative_depth"].is_f64()));
    }
    // The staged run (depth and detection on their own threads) gives the same results.
    let staged = {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.jsonl");
        let out = darf(&[video.to_str().unwrap(), "--schedule", "every-frame", "--jsonl", path.to_str().unwrap(), "-q"]);
        assert!(out.status.success(), "{}", stderr(&out));
        jsonl(&path)
    };
    let boxes = |fs: &[Value]| -> Vec<Value> { fs.iter().map(|f| f["detections"].clone()).map(|mut d| { strip_timings(&mut d); d }).collect() };
    assert_eq!(boxes(&frames), boxes(&staged));
}

fn strip_timings(v: &mut Value) {
    if let Some(a) = v.as_array_mut() {
        for d in a {
            if let Some(o) = d.as_object_mut() {
                o.retain(|k, _| matches!(k.as_str(), "class" | "bbox" | "track_id"));
            }
        }
    }
}

/// `video.mp4` of KITTI 0000 with frames `[cut_from, cut_to)` cut out: at frame `cut_from` the
/// picture jumps to another place of the drive, with other cars near.
fn cut_video(dir: &Path, cut_from: u32, cut_to: u32) -> PathBuf {
    let out = dir.join("cut.mp4");
    let select = format!("select='lt(n\\,{cut_from})+gte(n\\,{cut_to})',setpts=N/10/TB");
    let status = std::process::Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-i"])
        .arg(kitti_video())
        .args(["-vf", &select, "-r", "10", "-c:v", "libx264", "-pix_fmt", "yuv420p"])
        .arg(&out)
        .status()
        .expect("the ffmpeg command-line tool (Debian package ffmpeg) is installed");
    assert!(status.success());
    out
}

#[test]
fn an_object_that_appears_close_between_keyframes_is_detected_within_one_frame() {
    let dir = tempfile::tempdir().unwrap();
    // Cut at frame 52 (two frames after a keyframe at 800 ms cadence would be frame 48/56).
    let (cut_from, cut_to) = (52u32, 110u32);
    let video = cut_video(dir.path(), cut_from, cut_to);
    let adaptive = run(&video, &[]);
    let every = run(&video, &["--schedule", "every-frame"]);
    assert_eq!(adaptive.len(), every.len());
    let cut = cut_from as usize;
    eprintln!("around the cut: {:?}", (cut - 2..cut + 3).map(|i| adaptive[i]["ran"].clone()).collect::<Vec<_>>());
    // The jump itself triggers depth and a full-frame pass.
    assert_eq!(ran(&adaptive[cut]), (true, "full".to_owned()), "the cut frame: {}", adaptive[cut]["ran"]);
    // Every near object every-frame finds on the cut frame is detected there too.
    let near: Vec<&Value> = every[cut]["detections"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|d| d["confidence"].as_f64().unwrap() >= 0.5 && d["distance_raw_m"].as_f64().is_some_and(|z| z < 30.0))
        .collect();
    assert!(!near.is_empty(), "the new scene has near objects: {}", every[cut]);
    for want in near {
        let found = adaptive[cut]["detections"].as_array().unwrap().iter().any(|d| {
            d["predicted"] == false && d["class"] == want["class"] && iou(&d["bbox"], &want["bbox"]) >= 0.5
        });
        assert!(found, "near {} at {} m not detected on the cut frame", want["class"], want["distance_raw_m"]);
    }
}

#[test]
fn a_near_detection_too_weak_to_start_a_track_is_looked_at_again_on_the_next_frame() {
    let centre = |b: &Value| {
        let f = |i: usize| b[i].as_f64().unwrap();
        ((f(0) + f(2)) / 2.0, (f(1) + f(3)) / 2.0)
    };
    let mut weak = 0;
    // Started two frames later, the keyframes fall on other frames and find other such boxes.
    let frames: Vec<Vec<Value>> = ["0", "2"].iter().map(|start| run(&kitti_video(), &["--start", start])).collect();
    for pair in frames.iter().flat_map(|f| f.windows(2)) {
        if ran(&pair[0]).1 != "full" || ran(&pair[1]).1 != "roi" {
            continue;
        }
        for d in pair[0]["detections"].as_array().unwrap() {
            // Between the tracker's high_confidence (0.5) and new_track_confidence (0.6), and
            // near by the keyframe's depth map.
            let c = d["confidence"].as_f64().unwrap();
            let near = d["distance_raw_m"].as_f64().is_some_and(|z| z <= 25.0);
            if !(d["track_id"].is_null() && (0.5..0.6).contains(&c) && near) {
                continue;
            }
            weak += 1;
            let (cx, cy) = centre(&d["bbox"]);
            let looked = pair[1]["roi"]["boxes"].as_array().unwrap().iter().any(|r| {
                let f = |i: usize| r[i].as_f64().unwrap();
                (f(0)..=f(2)).contains(&cx) && (f(1)..=f(3)).contains(&cy)
            });
            assert!(looked, "frame {}: {} at {} m, {c:.2}, not looked at on the next frame: {}", pair[0]["frame"], d["class"], d["distance_raw_m"], pair[1]["roi"]);
        }
    }
    assert!(weak >= 3, "KITTI 0000 has {weak} such detections from the two starts");
}

#[test]
fn eval_and_bench_report_the_cost_ratio() {
    let sequence = shared().join("data/kitti_tracking/0000");
    let out = darf_sub(&["eval", "kitti-tracking"], &[sequence.to_str().unwrap(), "--json", "-q", "--max-frames", "60", "--compare", "every-frame"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let f = |key: &str| v[key].as_f64().unwrap_or_else(|| panic!("{key} is not a number in {v}"));
    let ratio = f("ms_per_frame") / f("detector_ms_per_frame");
    assert!((f("cost_ratio") - ratio).abs() < 1e-9, "{v}");
    assert!(f("near_recall") > 0.0 && f("near_gt_objects") > 0.0, "{v}");
    assert_eq!(v["schedule"], "adaptive");
    assert!(v["runs"]["depth"].as_u64().unwrap() < 60 && v["runs"]["frames"] == 60, "{v}");
    eprintln!("eval kitti-tracking, 60 frames, adaptive: cost_ratio {:.3}", f("cost_ratio"));
    // --compare: the every-frame run beside it, and both on the objects both matched.
    let other = &v["compare"]["report"];
    assert_eq!(other["schedule"], "every-frame", "{v}");
    assert_eq!(other["runs"]["depth"], 60, "{other}");
    let paired = &v["compare"]["paired"];
    let n = paired["n_distance_samples"].as_u64().unwrap();
    let fewest = v["n_distance_samples"].as_u64().unwrap().min(other["n_distance_samples"].as_u64().unwrap());
    assert!(n > 0 && n <= fewest, "{paired} against {fewest}");
    for side in paired["distance_abs_rel_median_smoothed"].as_array().unwrap() {
        assert!(side.as_f64().is_some_and(|e| (0.0..0.5).contains(&e)), "{paired}");
    }
    // By labelled object: the same frames, the object this run loses most on first.
    let objects = paired["by_object"].as_array().unwrap();
    let of = |o: &Value, key: &str| o[key].as_f64().unwrap_or_else(|| panic!("{key} is not a number in {o}"));
    assert_eq!(objects.iter().map(|o| of(o, "n_distance_samples")).sum::<f64>(), n as f64, "{paired}");
    assert!(objects.len() >= 2 && objects.windows(2).all(|w| of(&w[0], "excess") >= of(&w[1], "excess")), "{paired}");
    // The gap between the two, and its interval with those objects resampled.
    let gap = &paired["gap"];
    let sides: Vec<f64> = paired["distance_abs_rel_median_smoothed"].as_array().unwrap().iter().filter_map(Value::as_f64).collect();
    assert!((of(gap, "gap") - (sides[0] - sides[1])).abs() < 1e-9, "{paired}");
    assert!(of(gap, "low") <= of(gap, "high") && of(gap, "level") == 0.9, "{gap}");
    assert_eq!(of(gap, "objects") as usize, objects.len(), "{paired}");

    let video = shared().join("data/video/test_video.mp4");
    let out = darf_sub(&["bench"], &[video.to_str().unwrap(), "--runs", "1", "--max-frames", "20", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let b: Value = serde_json::from_slice(&out.stdout).unwrap();
    let g = |key: &str| b[key].as_f64().unwrap_or_else(|| panic!("{key} is not a number in {b}"));
    assert!((g("cost_ratio") - g("scheduled_ms_per_frame") / g("detector_ms_per_frame")).abs() < 1e-9, "{b}");
    assert_eq!(b["schedule"], "adaptive");
}

#[test]
fn eval_from_several_starts_reports_each_run_and_their_spread() {
    let sequence = shared().join("data/kitti_tracking/0000");
    let args = [sequence.to_str().unwrap(), "--json", "-q", "--start", "40", "--max-frames", "15", "--offsets", "0,3"];
    let out = darf_sub(&["eval", "kitti-tracking"], &args);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["starts"], serde_json::json!([40, 43]), "{v}");
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2);
    assert!(runs.iter().all(|r| r["frames"] == 15 && r["runs"]["frames"] == 15), "{v}");
    // The two starts put the cadence's passes on other frames of the same stretch.
    let mean = |key: &str| runs.iter().map(|r| r[key].as_f64().unwrap()).sum::<f64>() / 2.0;
    for key in ["cost_ratio", "near_recall", "mota"] {
        let s = &v["summary"][key];
        let (m, lo, hi) = (s["mean"].as_f64().unwrap(), s["min"].as_f64().unwrap(), s["max"].as_f64().unwrap());
        assert!((m - mean(key)).abs() < 1e-9 && lo <= m && m <= hi, "{key}: {s}");
    }
    // Without --compare there is nothing compared to summarise.
    assert!(v["summary"].get("compare.cost_ratio").is_none(), "{v}");
    // An offset past the end is an error naming the run, before any run.
    let started = std::time::Instant::now();
    let out = darf_sub(&["eval", "kitti-tracking"], &[sequence.to_str().unwrap(), "-q", "--offsets", "0,500"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("500 frame(s) after --start") && stderr(&out).contains("154 frames"), "{}", stderr(&out));
    eprintln!("refused in {:.1} s", started.elapsed().as_secs_f64());
}

#[test]
fn eval_warmed_up_scores_only_its_part_with_the_tracks_already_under_way() {
    let sequence = shared().join("data/kitti_tracking/0000");
    // Frames 77 and 78: a car and the cyclist ahead, three labelled objects within 30 m.
    let eval = |extra: &[&str]| -> Value {
        let mut args = vec![sequence.to_str().unwrap(), "--json", "-q", "--start", "77", "--max-frames", "2"];
        args.extend_from_slice(extra);
        let out = darf_sub(&["eval", "kitti-tracking"], &args);
        assert!(out.status.success(), "{}", stderr(&out));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let (cold, warm) = (eval(&[]), eval(&["--warm-up", "20"]));
    // The 20 frames before frame 77 ran but are neither scored nor counted.
    for v in [&cold, &warm] {
        assert!(v["frames"] == 2 && v["runs"]["frames"] == 2, "{v}");
    }
    // A cold start runs everything on its first frame and confirms its first tracks on its
    // third; the warm one is 20 frames into the cadence, with its tracks confirmed.
    assert!(cold["runs"]["depth"] == 1 && cold["runs"]["detect_full"] == 1, "{cold}");
    assert_eq!(cold["near_recall"].as_f64(), Some(0.0), "{cold}");
    assert_eq!(warm["near_recall"].as_f64(), Some(1.0), "{warm}");
}

#[test]
fn depth_beside_the_frames_comes_in_a_frame_later_and_keeps_every_frame() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.jsonl");
    let video = kitti_video();
    let out = darf(&[video.to_str().unwrap(), "--depth-async", "--jsonl", path.to_str().unwrap(), "-q"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let frames = jsonl(&path);
    let serial = run(&video, &[]);
    assert_eq!(frames.len(), 154, "one result per frame");
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f["frame"], i as u64, "results in order");
    }
    // The first frame sends its picture off; its map comes in on a later frame, the next one
    // where a pass takes less than the 100 ms between frames (tests running side by side on
    // two cores can slow a pass past that), and so does every other map.
    assert_eq!(ran(&frames[0]), (false, "full".to_owned()), "{}", frames[0]["ran"]);
    let arrivals: Vec<(u64, u64)> = frames
        .iter()
        .filter(|f| ran(f).0)
        .map(|f| (f["frame"].as_u64().unwrap(), f["ran"]["depth_frame"].as_u64().expect("a map of an earlier frame")))
        .collect();
    assert_eq!(arrivals[0].1, 0, "{arrivals:?}");
    // One picture is out at a time: each map comes in before the next picture is sent off
    // (how many frames late depends on how busy the machine is).
    assert!(arrivals.iter().all(|(j, k)| k < j), "{arrivals:?}");
    assert!(arrivals.windows(2).all(|w| w[0].0 <= w[1].1), "{arrivals:?}");
    let lag = arrivals.iter().map(|(j, k)| j - k).max().unwrap_or(0);
    let next = arrivals.iter().filter(|(j, k)| j - k == 1).count();
    eprintln!("{next} of {} maps came in on the next frame", arrivals.len());
    // As many passes as inline, to within the early ones.
    let inline = serial.iter().filter(|f| ran(f).0).count();
    assert!(arrivals.len().abs_diff(inline) <= 3, "{} maps came in against {inline} inline passes", arrivals.len());
    assert!(serial.iter().all(|f| f["ran"].get("depth_frame").is_none()), "inline maps are the frame's own");
    // Self-calibration takes the frames the maps come in on: it converges as it does inline.
    let camera = &frames.last().unwrap()["ranging"]["camera"];
    assert_eq!(camera["converged"], true, "{camera}");

    // The maps range the tracks: a confirmed detection has a distance once a map has come in
    // since its track began, so tracks are counted from the frame after the longest lag on.
    let mut first_seen = std::collections::HashMap::new();
    let tracked: Vec<&Value> = frames
        .iter()
        .flat_map(|f| f["detections"].as_array().unwrap().iter().map(move |d| (f["frame"].as_u64().unwrap(), d)))
        .filter(|(i, d)| {
            let Some(id) = d["track_id"].as_u64() else { return false };
            let since = *first_seen.entry(id).or_insert(*i);
            d["predicted"] == false && i - since > lag
        })
        .map(|(_, d)| d)
        .collect();
    let ranged = tracked.iter().filter(|d| d["distance_m"].is_f64()).count();
    assert!(ranged * 10 >= tracked.len() * 9, "{ranged} of {} tracked detections with a distance", tracked.len());
    // Distances agree with the inline run's where both tracked the same box.
    let mut rel = Vec::new();
    for (a, b) in frames.iter().zip(&serial) {
        for d in a["detections"].as_array().unwrap().iter().filter(|d| d["distance_m"].is_f64()) {
            if let Some(e) = b["detections"].as_array().unwrap().iter().find(|e| e["distance_m"].is_f64() && iou(&d["bbox"], &e["bbox"]) > 0.8) {
                let (x, y) = (d["distance_m"].as_f64().unwrap(), e["distance_m"].as_f64().unwrap());
                rel.push((x / y - 1.0).abs());
            }
        }
    }
    rel.sort_by(f64::total_cmp);
    let median = rel[rel.len() / 2];
    eprintln!("depth beside: {} maps, median distance difference to inline {:.1} % over {} boxes", arrivals.len(), median * 100.0, rel.len());
    assert!(rel.len() > 300 && median < 0.05, "median {median} over {}", rel.len());
}
