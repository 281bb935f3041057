//! Shared helpers for the integration tests: where the shared models and data are, and the
//! shared KITTI frames' labels.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use darf_core::Config;

/// `../shared` beside the repository (or `DARF_SHARED`).
pub fn shared() -> PathBuf {
    std::env::var_os("DARF_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"))
}

pub fn models() -> PathBuf {
    shared().join("models")
}

pub fn data(rel: &str) -> PathBuf {
    shared().join("data").join(rel)
}

/// The default configuration with the shared models.
pub fn config() -> Config {
    Config::default().with_models_dir(models())
}

pub use darf_core::eval::kitti::Label;

/// The labelled objects (not `DontCare` regions) of a shared KITTI frame.
pub fn read_labels(stem: &str) -> Vec<Label> {
    let path = data("kitti/label_2").join(format!("{stem}.txt"));
    let labels = darf_core::eval::kitti::read_labels(&path).unwrap_or_else(|e| panic!("{e}"));
    labels.into_iter().filter(|l| !l.is_dont_care()).collect()
}

/// The stems of the shared KITTI frames, sorted.
pub fn kitti_stems() -> Vec<String> {
    let mut stems: Vec<String> = std::fs::read_dir(data("kitti/image_2"))
        .expect("shared KITTI frames")
        .filter_map(|e| e.ok())
        .filter_map(|e| e.path().file_stem().map(|s| s.to_string_lossy().into_owned()))
        .collect();
    stems.sort();
    stems
}

/// Writes `image` as a PNG, with `exif` (TIFF bytes) in an `eXIf` chunk.
pub fn save_png(image: &image::RgbImage, path: &Path, exif: Option<&[u8]>) {
    let mut info = png::Info::with_size(image.width(), image.height());
    info.color_type = png::ColorType::Rgb;
    info.bit_depth = png::BitDepth::Eight;
    info.exif_metadata = exif.map(|e| e.to_vec().into());
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut writer = png::Encoder::with_info(file, info).unwrap().write_header().unwrap();
    writer.write_image_data(image.as_raw()).unwrap();
}

/// An EXIF block (TIFF bytes) with only `FocalLengthIn35mmFilm`.
pub fn exif_35mm(focal_mm: u16) -> Vec<u8> {
    let field = exif::Field { tag: exif::Tag::FocalLengthIn35mmFilm, ifd_num: exif::In::PRIMARY, value: exif::Value::Short(vec![focal_mm]) };
    let mut writer = exif::experimental::Writer::new();
    writer.push_field(&field);
    let mut buf = std::io::Cursor::new(Vec::new());
    writer.write(&mut buf, false).unwrap();
    buf.into_inner()
}

/// A copy of the shared KITTI frames in `dst` as if shot through a lens `1 / frac` times longer
/// (what `../shared/tools/kitti_recamera.py SRC DST FRAC` does): the centred `frac` of each
/// frame scaled back to full size, boxes and `P2` following; objects left less than 90 %
/// visible become `DontCare`. With `focal_35mm`, each PNG carries an EXIF block giving that
/// 35 mm-equivalent focal length, as a camera writes it.
pub fn recamera(dst: &Path, frac: f64, focal_35mm: Option<u16>) {
    for d in ["image_2", "label_2", "calib"] {
        std::fs::create_dir_all(dst.join(d)).unwrap();
    }
    for stem in kitti_stems() {
        let im = image::open(data(&format!("kitti/image_2/{stem}.png"))).unwrap().to_rgb8();
        let (w, h) = (im.width() as f64, im.height() as f64);
        let (cw, ch) = (w * frac, h * frac);
        let (x0, y0) = ((w - cw) / 2.0, (h - ch) / 2.0);
        let s = w / cw;
        let crop = image::imageops::crop_imm(&im, x0.round() as u32, y0.round() as u32, cw.round() as u32, ch.round() as u32).to_image();
        let shot = image::imageops::resize(&crop, im.width(), im.height(), image::imageops::FilterType::CatmullRom);
        save_png(&shot, &dst.join(format!("image_2/{stem}.png")), focal_35mm.map(exif_35mm).as_deref());
        let labels = std::fs::read_to_string(data(&format!("kitti/label_2/{stem}.txt"))).unwrap();
        let mut out = Vec::new();
        for line in labels.lines() {
            let mut f: Vec<String> = line.split_whitespace().map(str::to_owned).collect();
            if f.len() < 8 {
                continue;
            }
            let b: Vec<f64> = f[4..8].iter().map(|v| v.parse().unwrap()).collect();
            let n = [(b[0] - x0) * s, (b[1] - y0) * s, (b[2] - x0) * s, (b[3] - y0) * s];
            let c = [n[0].max(0.0), n[1].max(0.0), n[2].min(w - 1.0), n[3].min(h - 1.0)];
            let area = (n[2] - n[0]).max(1e-6) * (n[3] - n[1]).max(1e-6);
            let visible = (c[2] - c[0]).max(0.0) * (c[3] - c[1]).max(0.0) / area;
            if visible <= 0.0 {
                continue;
            }
            if visible < 0.9 {
                f[0] = "DontCare".into();
            }
            for (i, v) in c.iter().enumerate() {
                f[4 + i] = format!("{v:.2}");
            }
            out.push(f.join(" "));
        }
        std::fs::write(dst.join(format!("label_2/{stem}.txt")), out.join("\n") + "\n").unwrap();
        let calib = std::fs::read_to_string(data(&format!("kitti/calib/{stem}.txt"))).unwrap();
        let rewritten: Vec<String> = calib
            .lines()
            .map(|l| {
                let Some(rest) = l.strip_prefix("P2:") else { return l.to_owned() };
                let v: Vec<f64> = rest.split_whitespace().map(|x| x.parse().unwrap()).collect();
                let (r2, mut r0, mut r1) = (v[8..12].to_vec(), v[0..4].to_vec(), v[4..8].to_vec());
                for i in 0..4 {
                    r0[i] = s * (r0[i] - x0 * r2[i]);
                    r1[i] = s * (r1[i] - y0 * r2[i]);
                }
                let all: Vec<String> = r0.iter().chain(&r1).chain(&r2).map(|x| format!("{x:.12e}")).collect();
                format!("P2: {}", all.join(" "))
            })
            .collect();
        std::fs::write(dst.join(format!("calib/{stem}.txt")), rewritten.join("\n") + "\n").unwrap();
    }
}
