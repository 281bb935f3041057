//! KITTI object data: labels (`label_2/*.txt`), calibration (`calib/*.txt`), the folder layout,
//! and matching detections to labels — the ground truth distances are measured against — and
//! KITTI tracking labels (`label_02/*.txt`) with a raw drive's frame timestamps.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::geometry::BBox;

/// One labelled object of a KITTI `label_2` file.
#[derive(Debug, Clone, PartialEq)]
pub struct Label {
    /// `Car`, `Van`, `Truck`, `Pedestrian`, `Person_sitting`, `Cyclist`, `Tram`, `Misc` or `DontCare`.
    pub class: String,
    /// 0 (fully visible in the frame) to 1 (leaving it).
    pub truncated: f32,
    /// 0 fully visible, 1 partly occluded, 2 largely occluded, 3 unknown.
    pub occluded: i32,
    pub bbox: BBox,
    /// Height, width, length of the 3D box, metres.
    pub dimensions: [f32; 3],
    /// Bottom centre of the 3D box in camera coordinates, metres; `z` is the forward distance.
    pub location: [f32; 3],
    pub rotation_y: f32,
    /// Line number in its file (1-based), for messages.
    pub line: usize,
}

impl Label {
    /// Forward distance of the object's bottom centre: the ground truth for ranging.
    pub fn z(&self) -> f32 {
        self.location[2]
    }

    /// KITTI's "moderate" objects: at least 25 px tall, at most partly occluded, ≤ 30 % truncated.
    pub fn is_moderate(&self) -> bool {
        self.bbox.height() >= 25.0 && self.occluded <= 1 && self.truncated <= 0.3
    }

    pub fn is_dont_care(&self) -> bool {
        self.class == "DontCare"
    }
}

/// Parses a label file's text; `path` only names the file in errors.
pub fn parse_labels(text: &str, path: &Path) -> Result<Vec<Label>> {
    label_lines(text, path, 15)
        .map(|fields| {
            let f = fields?;
            let occluded = f.int(2, "occluded")? as i32;
            let bbox = f.bbox(4)?;
            let class = f.text(0).to_owned();
            if class != "DontCare" && (bbox.width() <= 0.0 || bbox.height() <= 0.0) {
                return Err(f.bad(format!("box [{}, {}, {}, {}] is empty", bbox.x1, bbox.y1, bbox.x2, bbox.y2)));
            }
            Ok(Label {
                class,
                truncated: f.num(1, "truncated")?,
                occluded,
                bbox,
                dimensions: [f.num(8, "height")?, f.num(9, "width")?, f.num(10, "length")?],
                location: [f.num(11, "x")?, f.num(12, "y")?, f.num(13, "z")?],
                rotation_y: f.num(14, "rotation_y")?,
                line: f.line,
            })
        })
        .collect()
}

/// One line of a label file split into fields; its errors name the file, the line and the field.
struct Fields<'a> {
    fields: Vec<&'a str>,
    path: &'a Path,
    line: usize,
}

impl<'a> Fields<'a> {
    fn bad(&self, detail: String) -> Error {
        Error::Parse { path: self.path.to_owned(), line: self.line, detail }
    }

    fn text(&self, k: usize) -> &'a str {
        self.fields[k]
    }

    fn num(&self, k: usize, name: &str) -> Result<f32> {
        let v = self.fields[k];
        v.parse::<f32>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| self.bad(format!("field {} ({name}) is `{v}`, not a number", k + 1)))
    }

    /// An integer that fits an `i32` (the file's integer fields all do).
    fn int(&self, k: usize, name: &str) -> Result<i64> {
        let v = self.fields[k];
        v.parse::<i32>().map(i64::from).map_err(|_| self.bad(format!("field {} ({name}) is `{v}`, not an integer", k + 1)))
    }

    /// `left top right bottom` from field `k` on.
    fn bbox(&self, k: usize) -> Result<BBox> {
        Ok(BBox::new(self.num(k, "left")?, self.num(k + 1, "top")?, self.num(k + 2, "right")?, self.num(k + 3, "bottom")?))
    }
}

/// The non-empty lines of a label file, each with `count` fields (`count + 1` with a score).
fn label_lines<'a>(text: &'a str, path: &'a Path, count: usize) -> impl Iterator<Item = Result<Fields<'a>>> + 'a {
    text.lines().enumerate().filter(|(_, line)| !line.trim().is_empty()).map(move |(i, line)| {
        let f = Fields { fields: line.split_whitespace().collect(), path, line: i + 1 };
        if f.fields.len() == count || f.fields.len() == count + 1 {
            Ok(f)
        } else {
            Err(f.bad(format!("expected {count} fields ({} with a score), found {}", count + 1, f.fields.len())))
        }
    })
}

/// Reads a `label_2` file.
pub fn read_labels(path: &Path) -> Result<Vec<Label>> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.to_owned(), error: source })?;
    parse_labels(&text, path)
}

/// One row of a KITTI tracking label file (`label_02/NNNN.txt`): an object in one frame of a
/// sequence, with the track id that links it across frames.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackLabel {
    /// Frame index in the sequence (0-based, the video's frame number).
    pub frame: u64,
    /// The same physical object keeps its id across frames; −1 only for `DontCare` regions.
    pub track_id: i64,
    /// `Car`, `Van`, `Truck`, `Pedestrian`, `Person_sitting`, `Cyclist`, `Tram`, `Misc` or `DontCare`.
    pub class: String,
    /// Tracking labels grade truncation as an integer: 0 none, 1 partly, 2 largely (−1 for `DontCare`).
    pub truncated: i32,
    /// 0 fully visible, 1 partly occluded, 2 largely occluded, 3 unknown (−1 for `DontCare`).
    pub occluded: i32,
    pub bbox: BBox,
    /// Height, width, length of the 3D box, metres.
    pub dimensions: [f32; 3],
    /// Bottom centre of the 3D box in camera coordinates, metres; `z` is the forward distance.
    pub location: [f32; 3],
    pub rotation_y: f32,
    /// Line number in its file (1-based), for messages.
    pub line: usize,
}

impl TrackLabel {
    /// Forward distance of the object's bottom centre: the ground truth for ranging.
    pub fn z(&self) -> f32 {
        self.location[2]
    }

    pub fn is_dont_care(&self) -> bool {
        self.class == "DontCare"
    }
}

/// Parses a tracking label file's text (17 fields a line, 18 with a score); `path` only names
/// the file in errors.
pub fn parse_track_labels(text: &str, path: &Path) -> Result<Vec<TrackLabel>> {
    label_lines(text, path, 17)
        .map(|fields| {
            let f = fields?;
            let frame = u64::try_from(f.int(0, "frame")?).map_err(|_| f.bad(format!("frame `{}` is negative", f.text(0))))?;
            let track_id = f.int(1, "track id")?;
            let class = f.text(2).to_owned();
            let dont_care = class == "DontCare";
            if (track_id < 0 && !dont_care) || track_id < -1 {
                return Err(f.bad(format!("track id {track_id} (only DontCare regions have −1)")));
            }
            let bbox = f.bbox(6)?;
            if !dont_care && (bbox.width() <= 0.0 || bbox.height() <= 0.0) {
                return Err(f.bad(format!("box [{}, {}, {}, {}] is empty", bbox.x1, bbox.y1, bbox.x2, bbox.y2)));
            }
            Ok(TrackLabel {
                frame,
                track_id,
                class,
                truncated: f.int(3, "truncated")? as i32,
                occluded: f.int(4, "occluded")? as i32,
                bbox,
                dimensions: [f.num(10, "height")?, f.num(11, "width")?, f.num(12, "length")?],
                location: [f.num(13, "x")?, f.num(14, "y")?, f.num(15, "z")?],
                rotation_y: f.num(16, "rotation_y")?,
                line: f.line,
            })
        })
        .collect()
}

/// Reads a tracking `label_02` file.
pub fn read_track_labels(path: &Path) -> Result<Vec<TrackLabel>> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.to_owned(), error: source })?;
    parse_track_labels(&text, path)
}

/// Parses a raw drive's `image_02_timestamps.txt` (`2011-09-26 13:02:25.964389445` a line) into
/// seconds since its first line: the capture times, which jitter around the nominal 10 fps that
/// a re-encoded video's timestamps show.
pub fn parse_timestamps(text: &str, path: &Path) -> Result<Vec<f64>> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let bad = || Error::Parse { path: path.to_owned(), line: i + 1, detail: format!("`{line}` is not `YYYY-MM-DD hh:mm:ss.fraction`") };
        let (date, time) = line.split_once(' ').ok_or_else(bad)?;
        let ymd: Vec<i64> = date.split('-').map(|v| v.parse().map_err(|_| bad())).collect::<Result<_>>()?;
        let hms: Vec<&str> = time.trim().split(':').collect();
        let [y, m, d] = ymd[..] else { return Err(bad()) };
        let [h, min, sec] = hms[..] else { return Err(bad()) };
        let (whole, fraction) = sec.split_once('.').unwrap_or((sec, "0"));
        let (h, min, whole): (i64, i64, i64) = (h.parse().map_err(|_| bad())?, min.parse().map_err(|_| bad())?, whole.parse().map_err(|_| bad())?);
        if fraction.is_empty() || !fraction.bytes().all(|c| c.is_ascii_digit()) {
            return Err(bad());
        }
        let fraction: f64 = format!("0.{fraction}").parse().map_err(|_| bad())?;
        if !(1..=12).contains(&m) || !(1..=31).contains(&d) || !(0..24).contains(&h) || !(0..60).contains(&min) || !(0..61).contains(&whole) {
            return Err(bad());
        }
        // Days since 1970-01-01 of a Gregorian date (H. Hinnant's `days_from_civil`), so a
        // sequence that runs past midnight stays monotonic.
        let y = if m <= 2 { y - 1 } else { y };
        let era = y.div_euclid(400);
        let yoe = y - era * 400;
        let doy = (153 * ((m + 9) % 12) + 2) / 5 + d - 1;
        let days = era * 146_097 + yoe * 365 + yoe / 4 - yoe / 100 + doy - 719_468;
        // Whole seconds stay integers until the first is subtracted: an f64 of seconds since
        // 1970 would keep only about 0.2 µs.
        out.push((((days * 24 + h) * 60 + min) * 60 + whole, fraction));
    }
    let (first_whole, first_fraction) = out.first().copied().unwrap_or((0, 0.0));
    Ok(out.into_iter().map(|(w, f)| (w - first_whole) as f64 + (f - first_fraction)).collect())
}

/// Reads a raw drive's `image_02_timestamps.txt`; see [`parse_timestamps`].
pub fn read_timestamps(path: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.to_owned(), error: source })?;
    parse_timestamps(&text, path)
}

/// The projection matrices of a KITTI object calibration file.
#[derive(Debug, Clone, PartialEq)]
pub struct Calib {
    /// Camera 2's (the colour camera's) 3×4 projection matrix, row-major.
    pub p2: [[f64; 4]; 3],
}

impl Calib {
    /// `[fx, fy, cx, cy]` of camera 2.
    pub fn p2_intrinsics(&self) -> [f64; 4] {
        [self.p2[0][0], self.p2[1][1], self.p2[0][2], self.p2[1][2]]
    }
}

/// Parses a calibration file's text (`KEY: v1 v2 …` lines; `P2` must have 12 numbers).
pub fn parse_calib(text: &str, path: &Path) -> Result<Calib> {
    let mut p2 = None;
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let bad = |detail: String| Error::Parse { path: path.to_owned(), line: n, detail };
        let Some((key, values)) = line.split_once(':') else {
            return Err(bad(format!("expected `KEY: values`, found `{}`", line.trim())));
        };
        if key.trim() != "P2" {
            continue;
        }
        let v = values
            .split_whitespace()
            .map(|t| t.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| bad(format!("P2 value `{t}` is not a number"))))
            .collect::<Result<Vec<f64>>>()?;
        if v.len() != 12 {
            return Err(bad(format!("P2 needs 12 numbers (3×4), found {}", v.len())));
        }
        let mut m = [[0.0; 4]; 3];
        for (k, value) in v.into_iter().enumerate() {
            m[k / 4][k % 4] = value;
        }
        p2 = Some(m);
    }
    let p2 = p2.ok_or_else(|| Error::Parse { path: path.to_owned(), line: 0, detail: "no P2 line".into() })?;
    Ok(Calib { p2 })
}

/// Reads a calibration file.
pub fn read_calib(path: &Path) -> Result<Calib> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.to_owned(), error: source })?;
    parse_calib(&text, path)
}

/// A folder in KITTI object layout: `image_2/`, `label_2/`, `calib/`.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    /// Frame stems (`000003`) that have an image, a label and a calibration file, sorted.
    pub stems: Vec<String>,
}

impl Dataset {
    /// Lists the frames of `root`; a frame missing its label or calibration file is an error.
    pub fn open(root: &Path) -> Result<Self> {
        let images = root.join("image_2");
        let entries = std::fs::read_dir(&images).map_err(|source| Error::Io { path: images.clone(), error: source })?;
        let mut stems = Vec::new();
        for entry in entries {
            let path = entry.map_err(|source| Error::Io { path: images.clone(), error: source })?.path();
            if !crate::input::has_image_extension(&path) {
                continue;
            }
            let Some(stem) = path.file_stem().map(|s| s.to_string_lossy().into_owned()) else { continue };
            stems.push(stem);
        }
        stems.sort();
        let dataset = Dataset { root: root.to_owned(), stems };
        for stem in &dataset.stems {
            for p in [dataset.label_path(stem), dataset.calib_path(stem)] {
                if !p.is_file() {
                    return Err(Error::Config(format!("{}: missing (every image in image_2/ needs its label and calib)", p.display())));
                }
            }
        }
        Ok(dataset)
    }

    pub fn image_path(&self, stem: &str) -> PathBuf {
        let dir = self.root.join("image_2");
        crate::input::IMAGE_EXTENSIONS
            .iter()
            .map(|ext| dir.join(format!("{stem}.{ext}")))
            .find(|p| p.is_file())
            .unwrap_or_else(|| dir.join(format!("{stem}.png")))
    }

    pub fn label_path(&self, stem: &str) -> PathBuf {
        self.root.join("label_2").join(format!("{stem}.txt"))
    }

    pub fn calib_path(&self, stem: &str) -> PathBuf {
        self.root.join("calib").join(format!("{stem}.txt"))
    }
}

/// The KITTI classes a COCO class may match: car→Car/Van, truck/bus→Truck, person→Pedestrian,
/// bicycle/motorcycle→Cyclist (the rider and the bicycle are one KITTI object).
pub fn kitti_classes_for(coco: &str) -> &'static [&'static str] {
    match coco {
        "car" => &["Car", "Van"],
        "truck" | "bus" => &["Truck"],
        "person" => &["Pedestrian"],
        "bicycle" | "motorcycle" => &["Cyclist"],
        _ => &[],
    }
}

/// Whether a labelled object counts in evaluation: a class some COCO class maps to.
pub fn is_evaluated(label: &Label) -> bool {
    matches!(label.class.as_str(), "Car" | "Van" | "Truck" | "Pedestrian" | "Cyclist")
}

/// Matches labels to detections one-to-one, greedily by IoU (≥ `min_iou`), class-compatible
/// only. Returns `(label index, detection index)` pairs.
pub fn match_detections<'a>(
    labels: &[Label],
    detections: impl IntoIterator<Item = (&'a str, BBox)>,
    min_iou: f32,
) -> Vec<(usize, usize)> {
    let detections: Vec<(&str, BBox)> = detections.into_iter().collect();
    let mut pairs: Vec<(f32, usize, usize)> = Vec::new();
    for (i, l) in labels.iter().enumerate() {
        if !is_evaluated(l) {
            continue;
        }
        for (j, (class, bbox)) in detections.iter().enumerate() {
            let iou = l.bbox.iou(bbox);
            if iou >= min_iou && kitti_classes_for(class).contains(&l.class.as_str()) {
                pairs.push((iou, i, j));
            }
        }
    }
    pairs.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut used_l, mut used_d) = (vec![false; labels.len()], vec![false; detections.len()]);
    let mut out = Vec::new();
    for (_, i, j) in pairs {
        if !used_l[i] && !used_d[j] {
            used_l[i] = true;
            used_d[j] = true;
            out.push((i, j));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const LINE: &str = "Car 0.00 0 1.55 614.24 181.78 727.31 284.77 1.57 1.73 4.15 1.00 1.75 13.22 1.62";

    #[test]
    fn parses_a_label_line() {
        let labels = parse_labels(&format!("{LINE}\n\nDontCare -1 -1 -10 5 229 214 367 -1 -1 -1 -1000 -1000 -1000 -10\n"), Path::new("x.txt")).unwrap();
        assert_eq!(labels.len(), 2);
        assert_eq!(labels[0].class, "Car");
        assert_eq!(labels[0].z(), 13.22);
        assert_eq!(labels[0].dimensions, [1.57, 1.73, 4.15]);
        assert!(labels[1].is_dont_care());
        assert_eq!(labels[1].line, 3);
    }

    #[test]
    fn malformed_label_lines_name_file_and_line() {
        let short = format!("{LINE}\nCar 0.0 0 1.5 1 2 3\n");
        let e = parse_labels(&short, Path::new("000001.txt")).unwrap_err().to_string();
        assert!(e.starts_with("000001.txt:2:") && e.contains("15 fields"), "{e}");
        let nan = LINE.replace("13.22", "far");
        let e = parse_labels(&nan, Path::new("a.txt")).unwrap_err().to_string();
        assert!(e.starts_with("a.txt:1:") && e.contains("field 14 (z)") && e.contains("`far`"), "{e}");
        let empty = LINE.replace("727.31", "600.00");
        assert!(parse_labels(&empty, Path::new("a.txt")).unwrap_err().to_string().contains("empty"));
    }

    #[test]
    fn malformed_calib_lines_name_the_line() {
        let e = parse_calib("P0: 1 2 3\nP2: 1 2 3\n", Path::new("c.txt")).unwrap_err().to_string();
        assert!(e.starts_with("c.txt:2:") && e.contains("12 numbers"), "{e}");
        let e = parse_calib("P2: 1 2 3 4 5 6 7 x 9 10 11 12\n", Path::new("c.txt")).unwrap_err().to_string();
        assert!(e.contains("c.txt:1:") && e.contains("`x`"), "{e}");
        let e = parse_calib("garbage line\n", Path::new("c.txt")).unwrap_err().to_string();
        assert!(e.contains("c.txt:1:"), "{e}");
        assert!(parse_calib("P0: 1\n", Path::new("c.txt")).unwrap_err().to_string().contains("no P2"));
    }

    /// Sequence 0000 of the KITTI tracking training set, as shipped in shared/.
    fn sequence_0000(rel: &str) -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/kitti_tracking/0000").join(rel)
    }

    #[test]
    fn parses_the_real_tracking_labels() {
        let labels = read_track_labels(&sequence_0000("label_02/0000.txt")).unwrap();
        assert_eq!(labels.len(), 1089);
        let frames: std::collections::BTreeSet<u64> = labels.iter().map(|l| l.frame).collect();
        assert_eq!(frames.len(), 154);
        assert_eq!((frames.first(), frames.last()), (Some(&0), Some(&153)));
        let van = labels.iter().find(|l| l.track_id == 0).unwrap();
        assert_eq!((van.frame, van.class.as_str(), van.truncated, van.occluded, van.line), (0, "Van", 0, 0, 3));
        let want: [f64; 4] = [296.744956, 161.752147, 455.226042, 292.372804];
        assert!(<[f32; 4]>::from(van.bbox).iter().zip(want).all(|(g, w)| (f64::from(*g) - w).abs() < 1e-4), "{:?}", van.bbox);
        assert!((van.z() - 13.410495).abs() < 1e-5);
        let cyclist = labels.iter().find(|l| l.track_id == 1).unwrap();
        assert_eq!(cyclist.class, "Cyclist");
        assert!(labels.iter().filter(|l| l.is_dont_care()).all(|l| l.track_id == -1));
    }

    #[test]
    fn malformed_tracking_lines_name_file_and_line() {
        let good = "0 0 Van 0 0 -1.79 296.7 161.7 455.2 292.3 2.0 1.82 4.43 -4.55 1.85 13.41 -2.11";
        let e = parse_track_labels(&format!("{good}\n{}\n", good.replace(" 13.41", "")), Path::new("0000.txt")).unwrap_err().to_string();
        assert!(e.starts_with("0000.txt:2:") && e.contains("17 fields"), "{e}");
        let e = parse_track_labels(&good.replace("0 0 Van", "0 x Van"), Path::new("s.txt")).unwrap_err().to_string();
        assert!(e.starts_with("s.txt:1:") && e.contains("track id") && e.contains("`x`"), "{e}");
        let e = parse_track_labels(&good.replace("0 0 Van", "0 -1 Van"), Path::new("s.txt")).unwrap_err().to_string();
        assert!(e.contains("DontCare"), "{e}");
        let e = parse_track_labels(&good.replace("13.41", "far"), Path::new("s.txt")).unwrap_err().to_string();
        assert!(e.contains("field 16 (z)"), "{e}");
        assert!(parse_track_labels(&good.replace("455.2", "200.0"), Path::new("s.txt")).unwrap_err().to_string().contains("empty"));
    }

    #[test]
    fn timestamps_are_seconds_since_the_first() {
        let t = read_timestamps(&sequence_0000("raw/image_02_timestamps.txt")).unwrap();
        assert_eq!(t.len(), 154);
        assert_eq!(t[0], 0.0);
        assert!(t.windows(2).all(|w| (w[1] - w[0] - 0.1).abs() < 0.01), "10 fps with jitter");
        let t = parse_timestamps("2011-09-26 23:59:59.900000000\n2011-09-27 00:00:00.000000000\n", Path::new("t")).unwrap();
        assert!((t[1] - 0.1).abs() < 1e-9, "{t:?}");
        let e = parse_timestamps("2011-09-26 13:02:25.96\n13:02:26\n", Path::new("t.txt")).unwrap_err().to_string();
        assert!(e.starts_with("t.txt:2:"), "{e}");
    }

    #[test]
    fn matching_is_one_to_one_and_class_aware() {
        let labels = parse_labels(&format!("{LINE}\n{}\n", LINE.replace("Car", "Pedestrian")), Path::new("x")).unwrap();
        let b = labels[0].bbox;
        let m = match_detections(&labels, [("car", b), ("car", b), ("truck", b)], 0.5);
        assert_eq!(m, vec![(0, 0)]);
        let m = match_detections(&labels, [("person", b), ("car", b)], 0.5);
        assert_eq!(m.len(), 2);
        assert!(m.contains(&(1, 0)) && m.contains(&(0, 1)));
    }
}
