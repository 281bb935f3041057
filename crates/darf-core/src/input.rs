//! Reading frames from image files and folders, with errors that name the file.

use std::path::{Path, PathBuf};

use image::{DynamicImage, ImageDecoder, ImageReader, RgbImage};

use crate::error::{Error, Result};
use crate::ranging::focal::{focal_from_exif, FocalReading};

/// File extensions treated as images when listing a folder.
pub const IMAGE_EXTENSIONS: [&str; 4] = ["png", "jpg", "jpeg", "bmp"];

/// The image files of `path`: the file itself, or a folder's image files sorted by name.
pub fn list_images(path: &Path) -> Result<Vec<PathBuf>> {
    let meta = std::fs::metadata(path).map_err(|source| Error::Io { path: path.to_owned(), error: source })?;
    if meta.is_file() {
        return Ok(vec![path.to_owned()]);
    }
    let entries = std::fs::read_dir(path).map_err(|source| Error::Io { path: path.to_owned(), error: source })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && has_image_extension(p))
        .collect();
    files.sort();
    Ok(files)
}

pub fn has_image_extension(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)))
}

/// Decodes an image file to RGB, refusing unreadable, non-image and empty files.
pub fn read_image(path: &Path) -> Result<RgbImage> {
    read(path, false).map(|(image, _)| image)
}

/// [`read_image`], with what the file's EXIF block says of the focal length (`None` where it
/// says nothing; see [`crate::ranging::focal`]).
pub fn read_image_with_focal(path: &Path) -> Result<(RgbImage, Option<FocalReading>)> {
    read(path, true)
}

fn read(path: &Path, focal: bool) -> Result<(RgbImage, Option<FocalReading>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::Image {
        source_name: path.display().to_string(),
        detail: format!("cannot read: {e}"),
    })?;
    decode(&bytes, &path.display().to_string(), focal)
}

/// Decodes an encoded image held in memory (JPEG, PNG, BMP).
pub fn decode_image(bytes: &[u8], source_name: &str) -> Result<RgbImage> {
    decode(bytes, source_name, false).map(|(image, _)| image)
}

/// [`decode_image`], with the focal length from the image's EXIF block.
pub fn decode_image_with_focal(bytes: &[u8], source_name: &str) -> Result<(RgbImage, Option<FocalReading>)> {
    decode(bytes, source_name, true)
}

/// Decodes `bytes`, reading the EXIF block only where `focal` asks for it (for a JPEG that is
/// a second pass over its headers).
fn decode(bytes: &[u8], source_name: &str, focal: bool) -> Result<(RgbImage, Option<FocalReading>)> {
    let err = |detail: String| Error::Image { source_name: source_name.to_owned(), detail };
    if !jpeg_is_complete(bytes) {
        return Err(err(format!("truncated JPEG ({} bytes, no end-of-image marker)", bytes.len())));
    }
    let reader = ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| err(format!("cannot read: {e}")))?;
    if reader.format().is_none() {
        return Err(err("not an image (unrecognised format)".into()));
    }
    let mut decoder = reader.into_decoder().map_err(|e| err(format!("cannot decode: {e}")))?;
    // Metadata is a hint: an unreadable block only loses the hint.
    let exif = if focal { decoder.exif_metadata().ok().flatten() } else { None };
    let image = DynamicImage::from_decoder(decoder).map_err(|e| err(format!("cannot decode: {e}")))?;
    if image.width() == 0 || image.height() == 0 {
        return Err(err(format!("image is {}×{}", image.width(), image.height())));
    }
    let focal = exif.and_then(|raw| focal_from_exif(&raw, image.width(), image.height()).transpose());
    Ok((image.to_rgb8(), focal))
}

/// Whether `bytes`, if a JPEG, ends with its end-of-image marker (FF D9, maybe followed by
/// zero padding). The JPEG decoder fills a cut-off scan with grey instead of failing, so a
/// frame cut short on disk or in transit would otherwise pass as whole; inside the scan FF is
/// always escaped, so the marker cannot appear there by accident. Non-JPEG bytes pass.
pub fn jpeg_is_complete(bytes: &[u8]) -> bool {
    if !bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        return true;
    }
    let end = bytes.iter().rposition(|&b| b != 0x00).map_or(0, |i| i + 1);
    bytes[..end].ends_with(&[0xFF, 0xD9])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truncated_jpeg_is_refused_and_complete_or_padded_ones_pass() {
        let whole = [0xFF, 0xD8, 0xFF, 0xE0, 0x00, 0x10, 0x12, 0xFF, 0x00, 0xFF, 0xD9];
        assert!(jpeg_is_complete(&whole));
        let mut padded = whole.to_vec();
        padded.extend([0u8; 7]);
        assert!(jpeg_is_complete(&padded));
        assert!(!jpeg_is_complete(&whole[..8]));
        assert!(jpeg_is_complete(b"\x89PNG not a jpeg"));
        let err = decode_image(&whole[..8], "cut.jpg").unwrap_err().to_string();
        assert!(err.contains("cut.jpg") && err.contains("truncated JPEG"), "{err}");
    }
}
