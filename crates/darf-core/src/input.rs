//! Reading frames from image files and folders, with errors that name the file.

use std::path::{Path, PathBuf};

use image::{ImageReader, RgbImage};

use crate::error::{Error, Result};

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
    let bytes = std::fs::read(path).map_err(|e| Error::Image {
        source_name: path.display().to_string(),
        detail: format!("cannot read: {e}"),
    })?;
    decode_image(&bytes, &path.display().to_string())
}

/// Decodes an encoded image held in memory (JPEG, PNG, BMP).
pub fn decode_image(bytes: &[u8], source_name: &str) -> Result<RgbImage> {
    let err = |detail: String| Error::Image { source_name: source_name.to_owned(), detail };
    let reader = ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| err(format!("cannot read: {e}")))?;
    if reader.format().is_none() {
        return Err(err("not an image (unrecognised format)".into()));
    }
    let image = reader.decode().map_err(|e| err(format!("cannot decode: {e}")))?;
    if image.width() == 0 || image.height() == 0 {
        return Err(err(format!("image is {}×{}", image.width(), image.height())));
    }
    Ok(image.to_rgb8())
}
