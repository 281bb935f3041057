//! Turning frames into network input tensors, and network outputs back into frame space.

use image::{imageops, RgbImage};

/// Rec. 601 luma of an RGB pixel, grey levels.
pub(crate) fn luma(rgb: &[u8]) -> f32 {
    0.299 * f32::from(rgb[0]) + 0.587 * f32::from(rgb[1]) + 0.114 * f32::from(rgb[2])
}

/// How pixel values become tensor values: `(v · scale − mean) / std`, per channel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalization {
    pub scale: f32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    /// Feed channels as BGR instead of RGB.
    pub bgr: bool,
}

impl Normalization {
    /// RGB in `[0, 1]`.
    pub const UNIT: Normalization = Normalization { scale: 1.0 / 255.0, mean: [0.0; 3], std: [1.0; 3], bgr: false };
    /// RGB `/255` then ImageNet mean and std (MiDaS v2.1 small).
    pub const IMAGENET: Normalization =
        Normalization { scale: 1.0 / 255.0, mean: [0.485, 0.456, 0.406], std: [0.229, 0.224, 0.225], bgr: false };
    /// RGB `/255` then mean 0.5, std 0.5 (DPT).
    pub const HALF: Normalization = Normalization { scale: 1.0 / 255.0, mean: [0.5; 3], std: [0.5; 3], bgr: false };
    /// BGR, raw 0..255 (YOLOX).
    pub const RAW_BGR: Normalization = Normalization { scale: 1.0, mean: [0.0; 3], std: [1.0; 3], bgr: true };

    /// The tensor value of one pixel channel `c` (in RGB order) of value `v`.
    #[inline]
    fn apply(&self, c: usize, v: u8) -> f32 {
        (v as f32 * self.scale - self.mean[c]) / self.std[c]
    }
}

/// Where a frame (or crop) sits inside a network input: `input = source · scale + pad`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Letterbox {
    pub scale_x: f32,
    pub scale_y: f32,
    pub pad_x: u32,
    pub pad_y: u32,
    /// Size of the resized image inside the input.
    pub inner_w: u32,
    pub inner_h: u32,
    /// Size of the whole input tensor.
    pub input_w: u32,
    pub input_h: u32,
}

/// Where the padding goes when the aspect ratio is kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PadAlign {
    Centre,
    TopLeft,
}

impl Letterbox {
    /// Fits `src_w × src_h` into `input_w × input_h` keeping the aspect ratio.
    pub fn fit(src_w: u32, src_h: u32, input_w: u32, input_h: u32, align: PadAlign) -> Self {
        let scale = (input_w as f32 / src_w as f32).min(input_h as f32 / src_h as f32);
        let inner_w = ((src_w as f32 * scale).round() as u32).clamp(1, input_w);
        let inner_h = ((src_h as f32 * scale).round() as u32).clamp(1, input_h);
        let (pad_x, pad_y) = match align {
            PadAlign::Centre => ((input_w - inner_w) / 2, (input_h - inner_h) / 2),
            PadAlign::TopLeft => (0, 0),
        };
        Letterbox {
            scale_x: inner_w as f32 / src_w as f32,
            scale_y: inner_h as f32 / src_h as f32,
            pad_x,
            pad_y,
            inner_w,
            inner_h,
            input_w,
            input_h,
        }
    }

    /// Stretches `src_w × src_h` to fill the input (no padding).
    pub fn stretch(src_w: u32, src_h: u32, input_w: u32, input_h: u32) -> Self {
        Letterbox {
            scale_x: input_w as f32 / src_w as f32,
            scale_y: input_h as f32 / src_h as f32,
            pad_x: 0,
            pad_y: 0,
            inner_w: input_w,
            inner_h: input_h,
            input_w,
            input_h,
        }
    }

    /// Maps a point in input pixels back to source pixels.
    #[inline]
    pub fn point_in_source(&self, x: f32, y: f32) -> (f32, f32) {
        ((x - self.pad_x as f32) / self.scale_x, (y - self.pad_y as f32) / self.scale_y)
    }
}

/// Resizes `image` into the letterbox and writes it as a `[3, H, W]` tensor into `out`,
/// padding with `pad` (a pixel value, before normalisation).
pub fn to_chw(image: &RgbImage, lb: &Letterbox, norm: &Normalization, pad: u8, out: &mut Vec<f32>) {
    let (w, h) = (lb.input_w as usize, lb.input_h as usize);
    let plane = w * h;
    out.clear();
    out.resize(3 * plane, 0.0);
    let channel_of = |c: usize| if norm.bgr { 2 - c } else { c };
    for c in 0..3 {
        let v = norm.apply(c, pad);
        out[channel_of(c) * plane..(channel_of(c) + 1) * plane].fill(v);
    }
    let resized;
    let raw: &[u8] = if image.width() == lb.inner_w && image.height() == lb.inner_h {
        image.as_raw()
    } else {
        resized = resize_rgb(image, lb.inner_w, lb.inner_h);
        &resized
    };
    let (px, py) = (lb.pad_x as usize, lb.pad_y as usize);
    let iw = lb.inner_w as usize;
    let (c0, c1, c2) = (channel_of(0) * plane, channel_of(1) * plane, channel_of(2) * plane);
    for (y, row) in raw.chunks_exact(iw * 3).enumerate() {
        let base = (y + py) * w + px;
        for (x, p) in row.chunks_exact(3).enumerate() {
            out[c0 + base + x] = norm.apply(0, p[0]);
            out[c1 + base + x] = norm.apply(1, p[1]);
            out[c2 + base + x] = norm.apply(2, p[2]);
        }
    }
}

/// `image` resized to `width × height` (bilinear convolution, which also averages when shrinking),
/// as packed RGB bytes.
///
/// SIMD resizing: on a 1242×375 frame to the detector's 640×193 it is several times faster than
/// `image::imageops::resize` with the same filter.
pub fn resize_rgb(image: &RgbImage, width: u32, height: u32) -> Vec<u8> {
    use fast_image_resize::{images::{Image, ImageRef}, FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
    let fallback = || imageops::resize(image, width, height, imageops::FilterType::Triangle).into_raw();
    // RGB bytes need no alignment, and the buffer is exactly the image's: these cannot fail, but
    // if they ever did, the slower resize gives the same picture.
    let Ok(src) = ImageRef::new(image.width(), image.height(), image.as_raw(), PixelType::U8x3) else { return fallback() };
    let mut dst = Image::new(width, height, PixelType::U8x3);
    let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
    match Resizer::new().resize(&src, &mut dst, &options) {
        Ok(()) => dst.into_vec(),
        Err(_) => fallback(),
    }
}

/// Bilinear resampling of the sub-rectangle `(x0, y0, w, h)` of a `src_w`-wide plane to `dst_w × dst_h`.
///
/// Used to undo letterbox padding and bring network outputs back to frame resolution.
pub fn resample_plane(
    src: &[f32],
    src_w: usize,
    rect: (f32, f32, f32, f32),
    dst_w: usize,
    dst_h: usize,
) -> Vec<f32> {
    let src_h = src.len() / src_w.max(1);
    let (rx, ry, rw, rh) = rect;
    let sx = rw / dst_w as f32;
    let sy = rh / dst_h as f32;
    let mut out = vec![0.0f32; dst_w * dst_h];
    let max_x = (src_w - 1) as f32;
    let max_y = (src_h.max(1) - 1) as f32;
    // Horizontal taps are the same for every row: compute them once.
    let taps: Vec<(usize, usize, f32)> = (0..dst_w)
        .map(|x| {
            let fx = (rx + (x as f32 + 0.5) * sx - 0.5).clamp(0.0, max_x);
            let x0 = fx.floor() as usize;
            (x0, (x0 + 1).min(src_w - 1), fx - x0 as f32)
        })
        .collect();
    for (y, row) in out.chunks_exact_mut(dst_w).enumerate() {
        let fy = (ry + (y as f32 + 0.5) * sy - 0.5).clamp(0.0, max_y);
        let y0 = fy.floor() as usize;
        let y1 = (y0 + 1).min(src_h - 1);
        let ty = fy - y0 as f32;
        let (r0, r1) = (&src[y0 * src_w..(y0 + 1) * src_w], &src[y1 * src_w..(y1 + 1) * src_w]);
        for (v, &(x0, x1, tx)) in row.iter_mut().zip(&taps) {
            let top = r0[x0] + (r0[x1] - r0[x0]) * tx;
            let bottom = r1[x0] + (r1[x1] - r1[x0]) * tx;
            *v = top + (bottom - top) * ty;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn letterbox_centres_a_wide_frame() {
        let lb = Letterbox::fit(1242, 375, 384, 384, PadAlign::Centre);
        assert_eq!(lb.inner_w, 384);
        assert_eq!(lb.inner_h, 116);
        assert_eq!(lb.pad_y, (384 - 116) / 2);
        let (x, y) = lb.point_in_source(384.0, lb.pad_y as f32 + 116.0);
        assert!((x - 1242.0).abs() < 0.5 && (y - 375.0).abs() < 0.5);
    }

    #[test]
    fn chw_pads_and_swaps_channels() {
        let img = RgbImage::from_pixel(2, 1, image::Rgb([10, 20, 30]));
        let lb = Letterbox::fit(2, 1, 2, 2, PadAlign::TopLeft);
        let mut out = Vec::new();
        to_chw(&img, &lb, &Normalization::RAW_BGR, 114, &mut out);
        // Channel 0 is blue in BGR; row 0 is the image, row 1 padding.
        assert_eq!(&out[0..4], &[30.0, 30.0, 114.0, 114.0]);
        assert_eq!(&out[8..12], &[10.0, 10.0, 114.0, 114.0]);
    }

    #[test]
    fn resample_identity_and_crop() {
        let src: Vec<f32> = (0..16).map(|v| v as f32).collect();
        assert_eq!(resample_plane(&src, 4, (0.0, 0.0, 4.0, 4.0), 4, 4), src);
        let crop = resample_plane(&src, 4, (0.0, 1.0, 4.0, 2.0), 4, 2);
        assert_eq!(crop, src[4..12].to_vec());
    }
}
