//! Decoding real videos through FFmpeg: every frame, in order, with timestamps.
#![cfg(feature = "video")]

use std::path::{Path, PathBuf};

use darf_core::video::{VideoItem, VideoOptions, VideoReader};

fn shared() -> PathBuf {
    std::env::var_os("DARF_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared"))
}

fn video(rel: &str) -> String {
    shared().join("data").join(rel).to_string_lossy().into_owned()
}

/// All items of a video: (index, timestamp, size) of frames, and failures.
fn decode(source: &str) -> (Vec<(u64, f64, (u32, u32))>, usize, Option<String>) {
    let reader = VideoReader::open(source, VideoOptions::default()).unwrap();
    let (mut frames, mut failed, mut error) = (Vec::new(), 0, None);
    for item in reader {
        match item {
            Ok(VideoItem::Frame(f)) => frames.push((f.index, f.timestamp_ms, f.image.dimensions())),
            Ok(VideoItem::Failed { .. }) => failed += 1,
            Err(e) => error = Some(e.to_string()),
        }
    }
    (frames, failed, error)
}

fn assert_in_order(frames: &[(u64, f64, (u32, u32))], fps: f64) {
    for (i, w) in frames.windows(2).enumerate() {
        assert_eq!(w[1].0, w[0].0 + 1);
        let dt = w[1].1 - w[0].1;
        assert!((dt - 1e3 / fps).abs() < 1.5, "frame {i}: Δt {dt} ms at {fps} fps");
    }
}

#[test]
fn test_video_has_38_frames_at_25_fps_after_its_audio_track() {
    let reader = VideoReader::open(&video("video/test_video.mp4"), VideoOptions::default()).unwrap();
    let info = reader.info().clone();
    assert_eq!((info.width, info.height, info.codec.as_str()), (1280, 720, "h264"));
    assert!((info.fps - 25.0).abs() < 1e-6);
    let (frames, failed, error) = decode(&video("video/test_video.mp4"));
    assert_eq!((frames.len(), failed, error), (38, 0, None));
    assert_eq!(frames[0].1, 0.0);
    assert_in_order(&frames, 25.0);
}

#[test]
fn kitti_tracking_with_b_frames_decodes_all_154_in_order() {
    let (frames, failed, error) = decode(&video("kitti_tracking/0000/video.mp4"));
    assert_eq!((frames.len(), failed, error), (154, 0, None));
    assert!(frames.iter().all(|f| f.2 == (1242, 376)));
    assert_in_order(&frames, 10.0);
}

#[test]
fn fragmented_portrait_dhaka_video_decodes_all_306() {
    let (frames, failed, error) = decode(&video("south_asia/video/dhaka_rickshaw_traffic.mp4"));
    assert_eq!((frames.len(), failed, error), (306, 0, None));
    assert!(frames.iter().all(|f| f.2 == (720, 1080)));
    assert_eq!(frames[0].1, 0.0);
    assert_in_order(&frames, 30.0);
}

#[test]
fn a_text_file_is_not_a_video() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("notes.mp4");
    std::fs::write(&path, "this is plain text, not a video\n".repeat(20)).unwrap();
    let err = VideoReader::open(path.to_str().unwrap(), VideoOptions::default()).err().expect("refused").to_string();
    assert!(err.contains("notes.mp4") && err.contains("not a video"), "{err}");
    let err = VideoReader::open("/nonexistent/clip.mp4", VideoOptions::default()).err().unwrap().to_string();
    assert!(err.contains("clip.mp4") && err.contains("not found"), "{err}");
}

#[test]
fn a_truncated_file_yields_its_frames_then_the_error() {
    let bytes = std::fs::read(video("kitti_tracking/0000/video.mp4")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("half.mp4");
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let (frames, _, error) = decode(path.to_str().unwrap());
    assert!(frames.len() > 20 && frames.len() < 154, "{} frames", frames.len());
    assert!(error.is_some(), "the break is reported");
}

#[test]
fn written_mp4_decodes_back_at_its_size_and_rate() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.mp4");
    let mut writer = darf_core::video::VideoWriter::create(&path, 320, 240, 25.0).unwrap();
    for i in 0..30u8 {
        let frame = image::RgbImage::from_pixel(320, 240, image::Rgb([i * 8, 100, 200 - i * 4]));
        writer.write(&frame).unwrap();
    }
    writer.finish().unwrap();
    let reader = VideoReader::open(path.to_str().unwrap(), VideoOptions::default()).unwrap();
    assert_eq!(reader.info().codec, "h264");
    let (frames, failed, error) = decode(path.to_str().unwrap());
    assert_eq!((frames.len(), failed, error), (30, 0, None));
    assert!(frames.iter().all(|f| f.2 == (320, 240)));
    assert_in_order(&frames, 25.0);
}

/// Transcodes the first frames of `test_video.mp4` into `dir` with the `ffmpeg` command-line tool.
fn transcode(dir: &Path, name: &str, args: &[&str]) -> PathBuf {
    let out = dir.join(name);
    let status = std::process::Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-i", &video("video/test_video.mp4"), "-frames:v", "10", "-an"])
        .args(args)
        .arg(&out)
        .status()
        .expect("the ffmpeg command-line tool (Debian package ffmpeg) is installed");
    assert!(status.success(), "ffmpeg {args:?}");
    out
}

#[test]
fn every_container_and_codec_ffmpeg_reads() {
    let small = ["-vf", "scale=320:180"];
    let cases: [(&str, &str, Vec<&str>); 6] = [
        ("h264.mkv", "h264", vec!["-c:v", "libx264"]),
        ("h264.mov", "h264", vec!["-c:v", "libx264"]),
        ("frag.mp4", "h264", vec!["-c:v", "libx264", "-movflags", "frag_keyframe+empty_moov"]),
        ("hevc.mkv", "hevc", vec!["-c:v", "libx265", "-x265-params", "log-level=error"]),
        ("vp9.webm", "vp9", vec!["-c:v", "libvpx-vp9", "-deadline", "realtime", "-cpu-used", "8"]),
        ("av1.mkv", "av1", vec!["-c:v", "libaom-av1", "-cpu-used", "8", "-row-mt", "1"]),
    ];
    let dir = tempfile::tempdir().unwrap();
    for (name, codec, args) in cases {
        let mut all: Vec<&str> = small.to_vec();
        all.extend(args);
        let path = transcode(dir.path(), name, &all);
        let reader = VideoReader::open(path.to_str().unwrap(), VideoOptions::default()).unwrap();
        assert_eq!(reader.info().codec, codec, "{name}");
        let (frames, failed, error) = decode(path.to_str().unwrap());
        assert_eq!((frames.len(), failed, error), (10, 0, None), "{name}");
        assert!(frames.iter().all(|f| f.2 == (320, 180)), "{name}");
        assert_in_order(&frames, 25.0);
    }
}

#[test]
fn the_display_rotation_is_applied() {
    let dir = tempfile::tempdir().unwrap();
    let path = transcode(dir.path(), "rotated.mp4", &["-c", "copy", "-metadata:s:v:0", "rotate=90"]);
    let reader = VideoReader::open(path.to_str().unwrap(), VideoOptions::default()).unwrap();
    assert_eq!((reader.info().width, reader.info().height), (720, 1280));
    let first = reader
        .filter_map(|i| match i {
            Ok(VideoItem::Frame(f)) => Some(f.image),
            _ => None,
        })
        .next()
        .unwrap();
    assert_eq!(first.dimensions(), (720, 1280));
    // FFmpeg's own tool rotates on decode: our frame must match its picture, not the mirror turn.
    let reference = path.with_extension("png");
    let status = std::process::Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-i", path.to_str().unwrap(), "-frames:v", "1"])
        .arg(&reference)
        .status()
        .unwrap();
    assert!(status.success());
    let reference = image::open(&reference).unwrap().to_rgb8();
    assert_eq!(reference.dimensions(), (720, 1280));
    let diff = |a: &image::RgbImage, b: &image::RgbImage| {
        a.as_raw().iter().zip(b.as_raw()).map(|(x, y)| (*x as f64 - *y as f64).abs()).sum::<f64>() / a.as_raw().len() as f64
    };
    let upside_down = image::imageops::rotate180(&first);
    let (right, wrong) = (diff(&first, &reference), diff(&upside_down, &reference));
    assert!(right < 8.0 && right < wrong / 3.0, "mean difference {right} vs {wrong} turned the other way");
}
