//! The focal length from what a file says about its camera.
//!
//! Self-calibration finds the horizon and the camera's height from the pixels, but not the
//! focal length (see [`super::selfcal`]): a camera's EXIF block or a phone video's container
//! carries it. In order of trust:
//!
//! 1. EXIF `FocalLength` with `FocalPlaneXResolution`: the lens's millimetres over the sensor's
//!    pixels per millimetre, scaled to the file's width where the picture was resized;
//! 2. EXIF `FocalLengthIn35mmFilm`, or a QuickTime `…focal_length.35mm_equivalent` tag (Apple's
//!    phones write one into their videos): the focal length that would give a 35 mm frame's
//!    field of view, mapped through the diagonal (43.27 mm) as camera makers compute it.
//!
//! A value that is missing, zero (EXIF's "unknown") or implies a field of view outside 10–170°
//! is no hint: the reason is kept, and the stated field of view is used instead.
//!
//! ```
//! use darf_core::ranging::focal::{focal_from_35mm, FocalSource};
//! // KITTI's camera (721 px over 1242 × 375) is a 24 mm lens in 35 mm terms.
//! let hint = focal_from_35mm(24.0, 1242, 375, FocalSource::Exif).unwrap();
//! assert!((hint.fx_px - 721.0).abs() < 5.0);
//! ```

use serde::{Deserialize, Serialize};

/// The diagonal of a 35 mm film frame (36 × 24 mm), mm.
const FILM_DIAGONAL_MM: f64 = 43.266_615;
/// Fields of view outside this range, degrees, are taken for broken metadata.
const FOV_RANGE_DEG: (f64, f64) = (10.0, 170.0);

/// Where a focal length came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FocalSource {
    /// `[camera] fx` (or fy).
    Configured,
    /// The image's EXIF block.
    Exif,
    /// The video container's metadata.
    Container,
    /// The stated horizontal field of view (`[camera] hfov_deg`).
    FieldOfView,
}

impl FocalSource {
    pub fn as_str(&self) -> &'static str {
        match self {
            FocalSource::Configured => "configured",
            FocalSource::Exif => "exif",
            FocalSource::Container => "container",
            FocalSource::FieldOfView => "field-of-view",
        }
    }
}

/// A focal length in pixels for frames of the size it was read for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FocalHint {
    pub fx_px: f64,
    pub source: FocalSource,
}

/// What the metadata said: a usable focal length, or why there is none.
pub type FocalReading = Result<FocalHint, String>;

/// A 35 mm-equivalent focal length (mm) in pixels of a `width × height` frame.
pub fn focal_from_35mm(f35_mm: f64, width: u32, height: u32, source: FocalSource) -> FocalReading {
    if !(f35_mm.is_finite() && f35_mm > 0.0) {
        return Err(format!("35 mm-equivalent focal length {f35_mm} is unknown or invalid"));
    }
    let diagonal_px = f64::from(width).hypot(f64::from(height));
    checked(f35_mm * diagonal_px / FILM_DIAGONAL_MM, width, source)
}

/// The focal length in an EXIF block (TIFF bytes, as image decoders return it) for frames
/// `width` pixels wide; `Ok(None)` where the block has no focal length at all.
pub fn focal_from_exif(raw: &[u8], width: u32, height: u32) -> Result<Option<FocalHint>, String> {
    let exif = exif::Reader::new().read_raw(raw.to_vec()).map_err(|e| format!("unreadable EXIF block: {e}"))?;
    let rational = |tag| {
        exif.get_field(tag, exif::In::PRIMARY).and_then(|f| match &f.value {
            exif::Value::Rational(v) => v.first().map(|r| r.to_f64()),
            _ => f.value.get_uint(0).map(f64::from),
        })
    };
    let uint = |tag| exif.get_field(tag, exif::In::PRIMARY).and_then(|f| f.value.get_uint(0));
    let mut why = None;
    // The sensor's own scale: exact where the camera wrote it.
    if let (Some(f_mm), Some(res), Some(unit)) =
        (rational(exif::Tag::FocalLength), rational(exif::Tag::FocalPlaneXResolution), uint(exif::Tag::FocalPlaneResolutionUnit))
    {
        let unit_mm = match unit {
            2 => Some(25.4),
            3 => Some(10.0),
            4 => Some(1.0),
            5 => Some(1e-3),
            _ => None,
        };
        // The resolution is of the picture as shot; the file may have been scaled since.
        let shot_width = uint(exif::Tag::PixelXDimension).filter(|w| *w > 0).unwrap_or(width);
        match unit_mm {
            Some(unit_mm) if f_mm > 0.0 && res > 0.0 => {
                let fx = f_mm * res / unit_mm * f64::from(width) / f64::from(shot_width);
                match checked(fx, width, FocalSource::Exif) {
                    Ok(hint) => return Ok(Some(hint)),
                    Err(e) => why = Some(e),
                }
            }
            _ => why = Some(format!("EXIF focal length {f_mm} mm at {res} px per unit {unit} is invalid")),
        }
    }
    match uint(exif::Tag::FocalLengthIn35mmFilm) {
        Some(f35) => focal_from_35mm(f64::from(f35), width, height, FocalSource::Exif).map(Some),
        None => why.map_or(Ok(None), Err),
    }
}

/// The focal length in a video container's metadata tags (`key`, `value`), where a phone wrote
/// one; `Ok(None)` where none of the tags is about it.
pub fn focal_from_tags<'a>(tags: impl IntoIterator<Item = (&'a str, &'a str)>, width: u32, height: u32) -> Result<Option<FocalHint>, String> {
    for (key, value) in tags {
        if key.to_ascii_lowercase().ends_with("focal_length.35mm_equivalent") {
            let f35: f64 = value.trim().parse().map_err(|_| format!("container tag {key} = {value:?} is not a number"))?;
            return focal_from_35mm(f35, width, height, FocalSource::Container).map(Some);
        }
    }
    Ok(None)
}

/// The focal length that gives `hfov_deg` across `width` pixels.
pub fn focal_from_fov(hfov_deg: f64, width: u32) -> f64 {
    f64::from(width) / 2.0 / (hfov_deg.to_radians() / 2.0).tan()
}

fn checked(fx: f64, width: u32, source: FocalSource) -> FocalReading {
    let fov = 2.0 * (f64::from(width) / 2.0 / fx).atan().to_degrees();
    if fx.is_finite() && fx > 0.0 && (FOV_RANGE_DEG.0..=FOV_RANGE_DEG.1).contains(&fov) {
        Ok(FocalHint { fx_px: fx, source })
    } else {
        Err(format!(
            "{} focal length {fx:.1} px gives a field of view of {fov:.1}° across {width} px, outside {}–{}°",
            source.as_str(),
            FOV_RANGE_DEG.0,
            FOV_RANGE_DEG.1
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exif_block(fields: Vec<exif::Field>) -> Vec<u8> {
        let mut writer = exif::experimental::Writer::new();
        for f in &fields {
            writer.push_field(f);
        }
        let mut buf = std::io::Cursor::new(Vec::new());
        writer.write(&mut buf, false).unwrap();
        buf.into_inner()
    }

    fn field(tag: exif::Tag, value: exif::Value) -> exif::Field {
        exif::Field { tag, ifd_num: exif::In::PRIMARY, value }
    }

    #[test]
    fn thirty_five_mm_equivalent_maps_through_the_diagonal() {
        // A 3:2 frame has 35 mm film's shape, so 18 mm-equivalent (half of 36 mm) is 90° across.
        let hint = focal_from_35mm(18.0, 3000, 2000, FocalSource::Exif).unwrap();
        assert!((hint.fx_px - 1500.0).abs() < 1.0, "{hint:?}");
        assert!(focal_from_35mm(0.0, 3000, 2000, FocalSource::Exif).unwrap_err().contains("unknown"));
        // 1 mm-equivalent: a field of view of nearly 180°, broken metadata.
        assert!(focal_from_35mm(1.0, 3000, 2000, FocalSource::Exif).unwrap_err().contains("field of view"));
    }

    #[test]
    fn exif_prefers_the_sensor_scale_and_follows_a_resize() {
        // A 4.25 mm lens on a sensor of 1000 px per mm, shot 4000 px wide, saved at 2000 px.
        let raw = exif_block(vec![
            field(exif::Tag::FocalLength, exif::Value::Rational(vec![exif::Rational { num: 425, denom: 100 }])),
            field(exif::Tag::FocalPlaneXResolution, exif::Value::Rational(vec![exif::Rational { num: 1000, denom: 1 }])),
            field(exif::Tag::FocalPlaneResolutionUnit, exif::Value::Short(vec![4])),
            field(exif::Tag::PixelXDimension, exif::Value::Long(vec![4000])),
            field(exif::Tag::FocalLengthIn35mmFilm, exif::Value::Short(vec![99])),
        ]);
        let hint = focal_from_exif(&raw, 2000, 1500).unwrap().unwrap();
        assert!((hint.fx_px - 2125.0).abs() < 0.5, "{hint:?}");
        assert_eq!(hint.source, FocalSource::Exif);
    }

    #[test]
    fn exif_without_a_focal_length_or_with_a_zero_one() {
        let none = exif_block(vec![field(exif::Tag::Orientation, exif::Value::Short(vec![1]))]);
        assert_eq!(focal_from_exif(&none, 1242, 375).unwrap(), None);
        let zero = exif_block(vec![field(exif::Tag::FocalLengthIn35mmFilm, exif::Value::Short(vec![0]))]);
        assert!(focal_from_exif(&zero, 1242, 375).unwrap_err().contains("unknown"));
        assert!(focal_from_exif(b"not exif", 1242, 375).unwrap_err().contains("unreadable"));
    }

    #[test]
    fn container_tags() {
        let tags = [("major_brand", "qt  "), ("com.apple.quicktime.camera.focal_length.35mm_equivalent", "26")];
        let hint = focal_from_tags(tags, 1920, 1080).unwrap().unwrap();
        assert_eq!(hint.source, FocalSource::Container);
        // 26 mm-equivalent on 16:9: about 71° across.
        let fov = 2.0 * (960.0 / hint.fx_px).atan().to_degrees();
        assert!((fov - 71.0).abs() < 2.0, "{fov}");
        assert_eq!(focal_from_tags([("title", "drive")], 1920, 1080).unwrap(), None);
        assert!(focal_from_tags([("com.apple.quicktime.camera.focal_length.35mm_equivalent", "wide")], 1920, 1080).is_err());
    }
}
