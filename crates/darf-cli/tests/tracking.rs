//! Tracking across video frames: `eval kitti-tracking` on a labelled KITTI sequence, and the
//! track ids `darf-cli VIDEO` reports.
#![cfg(feature = "video")]

mod common;

use std::collections::BTreeMap;

use common::{darf, darf_sub, shared, stderr};
use serde_json::Value;

fn sequence() -> std::path::PathBuf {
    shared().join("data/kitti_tracking/0000")
}

#[test]
fn eval_kitti_tracking_on_sequence_0000_meets_the_targets() {
    // The tracker on every frame's depth and detections, as the accuracy figures are given for.
    let out = darf_sub(&["eval", "kitti-tracking"], &[sequence().to_str().unwrap(), "--json", "-q", "--schedule", "every-frame"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    eprintln!("eval kitti-tracking {}:\n{}", sequence().display(), serde_json::to_string_pretty(&v).unwrap());
    for key in [
        "frames",
        "mota",
        "idf1",
        "id_switches",
        "distance_abs_rel_median_raw",
        "distance_abs_rel_median_smoothed",
        "closing_speed_mae_mps",
        "n_speed_samples",
        "fragmentations",
    ] {
        assert!(v.get(key).is_some(), "{key} missing in {v}");
    }
    let f = |key: &str| v[key].as_f64().unwrap_or_else(|| panic!("{key} is not a number in {v}"));
    assert_eq!(v["frames"], 154);
    assert!(f("mota") > 0.0 && f("idf1") > 0.0, "{v}");
    assert!(f("id_switches") <= 5.0, "{v}");
    assert!(f("distance_abs_rel_median_smoothed") < f("distance_abs_rel_median_raw"), "smoothing must help: {v}");
    assert!(f("closing_speed_mae_mps") <= 1.5, "{v}");
    assert!(f("n_speed_samples") >= 20.0, "{v}");
}

#[test]
fn eval_kitti_tracking_names_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let run = |extra: &[&str]| {
        let mut args = vec![dir.path().to_str().unwrap()];
        args.extend_from_slice(extra);
        let out = darf_sub(&["eval", "kitti-tracking"], &args);
        assert!(!out.status.success());
        stderr(&out)
    };
    let err = run(&[]);
    assert!(err.contains("video.mp4: missing"), "{err}");
    std::fs::write(dir.path().join("video.mp4"), b"").unwrap();
    let err = run(&[]);
    assert!(err.contains("label_02") && err.contains("cannot list the labels"), "{err}");
    std::fs::create_dir(dir.path().join("label_02")).unwrap();
    let err = run(&[]);
    assert!(err.contains("label_02") && err.contains("no label file"), "{err}");
    std::fs::copy(sequence().join("label_02/0000.txt"), dir.path().join("label_02/0000.txt")).unwrap();
    let err = run(&[]);
    assert!(err.contains("calib/0000.txt: missing"), "{err}");
    let err = run(&["--no-track"]);
    assert!(err.contains("--no-track") && err.contains("nothing to evaluate"), "{err}");
}

#[test]
fn eval_kitti_tracking_scores_a_cut_off_video_on_the_frames_it_has() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(sequence().join("video.mp4")).unwrap();
    std::fs::write(dir.path().join("video.mp4"), &bytes[..bytes.len() / 3]).unwrap();
    for sub in ["label_02", "calib"] {
        std::fs::create_dir(dir.path().join(sub)).unwrap();
        std::fs::copy(sequence().join(sub).join("0000.txt"), dir.path().join(sub).join("0000.txt")).unwrap();
    }
    let out = darf_sub(&["eval", "kitti-tracking"], &[dir.path().to_str().unwrap(), "--json", "-q"]);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("broke off") && err.contains("only those are scored"), "{err}");
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let frames = v["frames"].as_u64().unwrap();
    assert!((10..154).contains(&frames), "{frames} frames scored");
    assert!(v["broke_off"].as_str().is_some_and(|b| b.contains(&format!("after {frames} frame"))), "{v}");
    // Labels past the break are not counted as misses: recall stays that of the frames run
    // (about 0.3 on the first 42; with all 154 frames' 711 labels it would be under 0.06).
    assert!(v["gt_objects"].as_u64().unwrap() < 711 / 2, "{v}");
    assert!(v["recall"].as_f64().unwrap() > 0.2, "{v}");
}

#[test]
fn the_schedule_ranges_the_sequence_played_backward_as_every_frame_does() {
    // Backward, cars come into view cut by the frame's side, as overtaking traffic does, and
    // the depth map reads such a box's near corner far too short; that first reading must not
    // hold the track once its box is whole (7.5 against 4.9 % before it was provisional).
    let dir = tempfile::tempdir().unwrap();
    let reversed = dir.path().join("0000");
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/reverse_sequence.sh");
    let out = std::process::Command::new(&script).arg(sequence()).arg(&reversed).output().unwrap();
    assert!(out.status.success(), "{}: {}", script.display(), stderr(&out));
    let out = darf_sub(&["eval", "kitti-tracking"], &[reversed.to_str().unwrap(), "--json", "-q", "--compare", "every-frame"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frames"], 154);
    let distance = |r: &Value| r["distance_abs_rel_median_smoothed"].as_f64().unwrap_or_else(|| panic!("no distance error in {r}"));
    let (adaptive, every) = (distance(&v), distance(&v["compare"]["report"]));
    eprintln!("played backward: smoothed distance AbsRel {adaptive:.4} (adaptive) against {every:.4} (every frame)");
    // Within 1.5 points of every frame's: on an AMD EPYC without VNNI (setup's 7-bit depth
    // net) it measured 5.5 against 4.3 %.
    assert!(adaptive < 0.06 && adaptive < every + 0.015, "{adaptive} against {every}");
}

/// Each frame's detections of `class`, as `darf-cli VIDEO --jsonl -` reports them.
fn detections(extra: &[&str], class: &str) -> Vec<Vec<Value>> {
    let video = shared().join("data/video/test_video.mp4");
    let mut args = vec![video.to_str().unwrap(), "--jsonl", "-", "-q"];
    args.extend_from_slice(extra);
    let out = darf(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    let frames: Vec<Value> = String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(frames.len(), 38);
    frames
        .iter()
        .map(|f| f["detections"].as_array().unwrap().iter().filter(|d| d["class"] == class).cloned().collect())
        .collect()
}

#[test]
fn video_track_ids_are_stable_and_absent_without_tracking() {
    // Two cars the whole way: each keeps one id.
    let mut frames_of: BTreeMap<u64, usize> = BTreeMap::new();
    for frame in detections(&[], "car") {
        for id in frame.iter().filter_map(|d| d["track_id"].as_u64()) {
            *frames_of.entry(id).or_default() += 1;
        }
    }
    eprintln!("car track id → frames: {frames_of:?}");
    assert!(frames_of.len() <= 3, "{frames_of:?}");
    let mut counts: Vec<usize> = frames_of.values().copied().collect();
    counts.sort_unstable_by(|a, b| b.cmp(a));
    assert!(counts.len() >= 2 && counts[1] >= 30, "two ids in at least 30 of 38 frames each: {frames_of:?}");

    let untracked = detections(&["--no-track"], "car");
    assert!(untracked.iter().flatten().count() >= 60, "the cars are still detected");
    for d in untracked.iter().flatten() {
        assert!(d["track_id"].is_null() && d["closing_speed_mps"].is_null(), "{d}");
    }
}
