//! Property tests of every parser of untrusted input: arbitrary bytes and mutations of real
//! files (the shared KITTI frames, labels and calibration, the default configuration) must get
//! a clean error or a value, never a panic or an unbounded allocation.
//!
//! 48 cases per parser here; `DARF_FUZZ_CASES=5000 cargo test --release --test fuzz` runs longer.

mod common;

use std::path::Path;

use common::data;
use darf_core::eval::kitti::{parse_calib, parse_labels, parse_timestamps, parse_track_labels};
use darf_core::ranging::calibrate::{parse_samples, Calibration};
use darf_core::ranging::focal::focal_from_exif;
use darf_core::Config;
use proptest::prelude::*;

fn cases() -> u32 {
    std::env::var("DARF_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(48)
}

fn config() -> ProptestConfig {
    ProptestConfig { cases: cases(), failure_persistence: None, ..ProptestConfig::default() }
}

/// Edits to a seed file: each flips a byte, cuts the rest, or repeats a stretch.
#[derive(Debug, Clone)]
enum Edit {
    Set(usize, u8),
    Cut(usize),
    Repeat(usize, usize),
    Delete(usize, usize),
}

fn edits() -> impl Strategy<Value = Vec<Edit>> {
    let edit = prop_oneof![
        4 => (any::<usize>(), any::<u8>()).prop_map(|(i, b)| Edit::Set(i, b)),
        1 => any::<usize>().prop_map(Edit::Cut),
        1 => (any::<usize>(), 1usize..64).prop_map(|(i, n)| Edit::Repeat(i, n)),
        1 => (any::<usize>(), 1usize..64).prop_map(|(i, n)| Edit::Delete(i, n)),
    ];
    prop::collection::vec(edit, 1..8)
}

fn mutate(seed: &[u8], edits: &[Edit]) -> Vec<u8> {
    let mut bytes = seed.to_vec();
    for e in edits {
        if bytes.is_empty() {
            break;
        }
        let at = |i: usize| i % bytes.len();
        match *e {
            Edit::Set(i, b) => {
                let i = at(i);
                bytes[i] = b;
            }
            Edit::Cut(i) => {
                let i = at(i);
                bytes.truncate(i);
            }
            Edit::Repeat(i, n) => {
                let i = at(i);
                let end = (i + n).min(bytes.len());
                let stretch = bytes[i..end].to_vec();
                bytes.splice(i..i, stretch);
            }
            Edit::Delete(i, n) => {
                let i = at(i);
                let end = (i + n).min(bytes.len());
                bytes.drain(i..end);
            }
        }
    }
    bytes
}

fn seed(path: &str) -> Vec<u8> {
    std::fs::read(data(path)).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// A real frame in each format the decoders read, small enough to decode often.
fn image_seeds() -> Vec<Vec<u8>> {
    let frame = image::open(data("kitti/image_2/000003.png")).unwrap().to_rgb8();
    let small = image::imageops::resize(&frame, 310, 94, image::imageops::FilterType::Triangle);
    [image::ImageFormat::Png, image::ImageFormat::Jpeg, image::ImageFormat::Bmp]
        .into_iter()
        .map(|format| {
            let mut out = Vec::new();
            small.write_to(&mut std::io::Cursor::new(&mut out), format).unwrap();
            out
        })
        .collect()
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn image_bytes(which in 0usize..3, edits in edits(), junk in prop::collection::vec(any::<u8>(), 0..512)) {
        thread_local!(static SEEDS: Vec<Vec<u8>> = image_seeds());
        let bytes = SEEDS.with(|s| mutate(&s[which], &edits));
        if let Ok((image, _focal)) = darf_core::input::decode_image_with_focal(&bytes, "fuzz") {
            prop_assert!(image.width() > 0 && image.height() > 0);
        }
        let _ = darf_core::input::decode_image(&junk, "junk");
    }

    #[test]
    fn exif_blocks(bytes in prop::collection::vec(any::<u8>(), 0..256), w in 0u32..10_000, h in 0u32..10_000) {
        if let Ok(Some(hint)) = focal_from_exif(&bytes, w, h) {
            prop_assert!(hint.fx_px.is_finite() && hint.fx_px > 0.0);
        }
    }

    #[test]
    fn kitti_object_labels(edits in edits(), text in "\\PC{0,200}") {
        let seed = seed("kitti/label_2/000003.txt");
        let path = Path::new("fuzz.txt");
        let _ = parse_labels(&String::from_utf8_lossy(&mutate(&seed, &edits)), path);
        let _ = parse_labels(&text, path);
    }

    #[test]
    fn kitti_tracking_labels_and_timestamps(edits in edits(), text in "\\PC{0,200}") {
        let seed = seed("kitti_tracking/0000/label_02/0000.txt");
        let path = Path::new("fuzz.txt");
        let _ = parse_track_labels(&String::from_utf8_lossy(&mutate(&seed, &edits)), path);
        let _ = parse_track_labels(&text, path);
        let _ = parse_timestamps(&text, path);
        let _ = parse_timestamps("2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.0", path);
    }

    #[test]
    fn kitti_calibration(edits in edits(), text in "\\PC{0,200}") {
        let seed = seed("kitti/calib/000003.txt");
        let path = Path::new("fuzz.txt");
        if let Ok(calib) = parse_calib(&String::from_utf8_lossy(&mutate(&seed, &edits)), path) {
            let _ = calib.p2_intrinsics();
        }
        let _ = parse_calib(&text, path);
    }

    #[test]
    fn configuration_toml(edits in edits(), text in "\\PC{0,200}") {
        let seed = Config::default().to_toml();
        if let Ok(config) = Config::from_toml_str(&String::from_utf8_lossy(&mutate(seed.as_bytes(), &edits))) {
            let _ = config.validate();
        }
        let _ = Config::from_toml_str(&text);
        let _ = Calibration::from_toml_str(&text, Path::new("fuzz.toml"));
    }

    #[test]
    fn calibration_samples_csv(edits in edits(), text in "\\PC{0,200}") {
        let seed = b"relative_depth,distance_m\n0.5,10.0\n0.25,20.5\n0.1,41.0\n0.8,5.2\n";
        let _ = parse_samples(&mutate(seed, &edits)[..], Path::new("fuzz.csv"));
        let _ = parse_samples(text.as_bytes(), Path::new("fuzz.csv"));
    }
}
