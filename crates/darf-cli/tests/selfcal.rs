//! Self-calibration on real video: a run without a camera converges to one and ranges with it,
//! and `calibrate --auto` writes it for later runs.
#![cfg(feature = "video")]

mod common;

use common::{darf, darf_sub, jsonl, shared, stderr};

#[test]
fn a_video_without_a_camera_calibrates_itself_and_ranges_with_it() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("out.jsonl");
    let video = shared().join("data/kitti_tracking/0000/video.mp4");
    let out = darf(&[video.to_str().unwrap(), "--jsonl", out_path.to_str().unwrap(), "-q"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let frames = jsonl(&out_path);
    assert_eq!(frames.len(), 154);
    let camera = |f: &serde_json::Value| f["ranging"]["camera"].clone();
    // Every frame reports the estimate; early on it is not sure and says why.
    assert!(frames.iter().all(|f| camera(f)["source"] == "self-calibration"));
    assert_eq!(camera(&frames[0])["converged"], false);
    assert!(camera(&frames[0])["reason"].as_str().is_some_and(|r| r.contains("needed")), "{}", camera(&frames[0]));
    assert_eq!(frames[0]["ranging"]["method"], "depth-metric");
    // By the end it has converged on KITTI's rig (1.65 m, level) and ranges by the road plane.
    let last = frames.last().unwrap();
    let c = camera(last);
    assert_eq!(c["converged"], true, "{c}");
    let height = c["height_m"].as_f64().unwrap();
    assert!((1.65f64 - height).abs() / 1.65 < 0.10, "height {height}");
    assert!(c["pitch_deg"].as_f64().unwrap().abs() < 2.0 && c["roll_deg"].as_f64().unwrap().abs() < 2.0, "{c}");
    let fused = frames.iter().filter(|f| f["ranging"]["method"] == "fused").count();
    eprintln!("camera at the end: {c}; {fused} of 154 frames ranged with it");
    assert!(fused >= 40, "{fused} frames ranged with the self-calibrated camera");
}

#[test]
fn calibrate_auto_writes_a_camera_for_later_runs() {
    let dir = tempfile::tempdir().unwrap();
    let cam = dir.path().join("cam.toml");
    let video = shared().join("data/kitti_tracking/0000/video.mp4");
    let out = darf_sub(&["calibrate"], &["--auto", video.to_str().unwrap(), "-o", cam.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let config = darf_core::Config::from_file(&cam).unwrap();
    let camera = config.camera.as_ref().unwrap().resolve().unwrap();
    eprintln!("{}", std::fs::read_to_string(&cam).unwrap());
    assert!((camera.height_m - 1.65).abs() / 1.65 < 0.10, "{camera:?}");
    assert!(camera.pitch.to_degrees().abs() < 2.0, "{camera:?}");

    // A later run on a frame of the same camera ranges with it from the first frame.
    let frame = shared().join("data/kitti/image_2/000003.png");
    let out = darf(&[frame.to_str().unwrap(), "--config", cam.to_str().unwrap(), "--jsonl", "-", "-q"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["ranging"]["method"], "fused");
    assert!(r["ranging"].get("camera").is_none(), "a given camera is not estimated: {r}");

    // Frames with nothing on the road to calibrate from fail clearly.
    let sky = dir.path().join("sky");
    std::fs::create_dir(&sky).unwrap();
    image::RgbImage::from_pixel(320, 240, image::Rgb([120, 160, 220])).save(sky.join("a.png")).unwrap();
    let out = darf_sub(&["calibrate"], &["--auto", sky.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("could not be calibrated"), "{}", stderr(&out));
}

#[test]
fn a_phone_videos_focal_length_tag_gives_fx_and_a_broken_one_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    let video = shared().join("data/kitti_tracking/0000/video.mp4");
    // The KITTI clip remuxed with the tag Apple's phones write (24 mm-equivalent is KITTI's
    // camera: 721 px over 1242 × 375); "0" is a broken one.
    let run = |focal: &str| {
        let tagged = dir.path().join(format!("tagged_{focal}.mov"));
        let status = std::process::Command::new("ffmpeg")
            .args(["-loglevel", "error", "-y", "-i", video.to_str().unwrap(), "-frames:v", "3", "-c", "copy"])
            .args(["-movflags", "use_metadata_tags", "-metadata"])
            .arg(format!("com.apple.quicktime.camera.focal_length.35mm_equivalent={focal}"))
            .arg(&tagged)
            .status()
            .expect("the ffmpeg command-line tool (Debian package ffmpeg) is installed");
        assert!(status.success());
        let out_path = dir.path().join(format!("{focal}.jsonl"));
        let out = darf(&[tagged.to_str().unwrap(), "--jsonl", out_path.to_str().unwrap(), "-q"]);
        assert!(out.status.success(), "{}", stderr(&out));
        let frames = jsonl(&out_path);
        assert_eq!(frames.len(), 3);
        frames[2]["ranging"]["camera"].clone()
    };
    let camera = run("24");
    assert_eq!(camera["fx_source"], "container", "{camera}");
    let fx = camera["fx"].as_f64().unwrap();
    assert!((fx - 721.5).abs() < 5.0, "fx {fx}");
    let camera = run("0");
    assert_eq!(camera["fx_source"], "field-of-view", "{camera}");
    assert!(camera["fx_note"].as_str().is_some_and(|n| n.contains("unknown")), "{camera}");
    assert!(camera["fx"].as_f64().unwrap().is_finite());
}
