//! How much an object's picture has grown since a reference frame, by aligning it.
//!
//! A detector's box height jitters by a few percent from frame to frame, and a box partly
//! hidden by a nearer object grows as the object comes out from behind it rather than with
//! its distance. The texture inside the box scales as `1 / Z`: aligning the reference frame's
//! picture of the object with the current frame under a similarity warp (a scale and a shift)
//! measures the scale change to 1.3–2.7 % (median, one to eight frames on) where the box's own
//! ratio errs by 2.7–3.9 % (KITTI 0000 against its labelled boxes, see the README).
//!
//! The alignment is inverse-compositional Lucas–Kanade (Baker & Matthews, 2004): the
//! template's gradients and Hessian are computed once, at the reference frame, so each
//! iteration only samples the current frame. Both pictures are taken at the same resolution
//! relative to the object (area-averaged windows, so a large object's fine texture does not
//! alias) and normalised to zero mean and unit variance, which absorbs exposure changes.

use crate::geometry::BBox;
use crate::preprocess::luma;
use image::RgbImage;
use nalgebra::{Matrix3, Vector3};

/// Samples along the reference box's height (fewer for a smaller box).
const SAMPLES_TALL: f32 = 32.0;
/// The least box height, px, worth aligning.
const MIN_HEIGHT_PX: f32 = 16.0;
/// Share of the box trimmed off each side for the template: its edges show background.
const INSET: f32 = 0.1;
/// How far down a person's box, as a share of its height from the top, the picture keeps its
/// shape: head and torso. Below that the legs swing as they walk or pedal, and a template
/// holding them aligns to their pose: on a cyclist seen from behind the box's bottom moves
/// between his lower foot and the wheel, and the whole box's picture shrank with it.
pub(super) const UPPER_BODY: f32 = 0.58;
/// Margin of the current window around the box, as a share of its size: room for the warp
/// to move.
const MARGIN: f32 = 0.25;
const MAX_ITERATIONS: usize = 20;
/// An alignment whose normalised pictures correlate less than this is a failure (occluded,
/// turned, or slid onto something else).
const MIN_CORRELATION: f32 = 0.6;
/// …as is one that moves the scale more than this factor from the box's own guess.
const MAX_SCALE_CORRECTION: f32 = 1.15;

/// An object's picture on a reference frame, ready to align.
#[derive(Debug, Clone)]
pub(super) struct Template {
    /// Sample positions relative to the box centre, in samples (one sample = `spacing` px).
    points: Vec<[f32; 2]>,
    /// Normalised intensities at `points`.
    values: Vec<f32>,
    /// Steepest-descent rows `∇T · ∂W/∂p` for `p = (scale − 1, shift x, shift y)`.
    steepest: Vec<[f32; 3]>,
    hessian_inv: Matrix3<f32>,
    /// Frame px per sample on the reference frame.
    spacing: f32,
    /// The reference box's height, px.
    height: f32,
}

/// A window of a frame, area-averaged to a grey image of `spacing` frame px per pixel.
struct Window {
    w: usize,
    h: usize,
    data: Vec<f32>,
    /// Frame position of the window's pixel (0, 0) centre.
    origin: (f32, f32),
    spacing: f32,
}

impl Window {
    /// The frame over `region` at `spacing` px per pixel; `None` where nothing of it is in the
    /// frame or it would be degenerate.
    fn of(frame: &RgbImage, region: &BBox, spacing: f32) -> Option<Window> {
        let (fw, fh) = (frame.width() as f32, frame.height() as f32);
        let region = region.clamp(fw, fh);
        if !(spacing.is_finite() && spacing > 0.0) || region.width() < 2.0 * spacing || region.height() < 2.0 * spacing {
            return None;
        }
        let w = (region.width() / spacing).floor() as usize;
        let h = (region.height() / spacing).floor() as usize;
        if w < 4 || h < 4 || w * h > 1 << 16 {
            return None;
        }
        // Each window pixel is the mean of the frame pixels whose centres fall in its cell, every
        // `step`th of them where cells are large.
        let step = ((spacing / 2.0).floor() as usize).max(1);
        let mut sum = vec![0.0f32; w * h];
        let mut count = vec![0u32; w * h];
        let (x0, y0) = (region.x1, region.y1);
        let cells = |start: f32, n: usize, limit: u32| -> Vec<(usize, usize)> {
            let first = start.floor().max(0.0) as u32;
            let last = ((start + n as f32 * spacing).ceil() as u32).min(limit);
            (first..last)
                .step_by(step)
                .filter_map(|p| {
                    let i = ((p as f32 + 0.5 - start) / spacing).floor();
                    (i >= 0.0 && i < n as f32).then_some((p as usize, i as usize))
                })
                .collect()
        };
        let columns = cells(x0, w, frame.width());
        let rows = cells(y0, h, frame.height());
        let raw = frame.as_raw();
        let stride = frame.width() as usize * 3;
        for &(py, j) in &rows {
            let line = &raw[py * stride..(py + 1) * stride];
            let (sum_row, count_row) = (&mut sum[j * w..(j + 1) * w], &mut count[j * w..(j + 1) * w]);
            for &(px, i) in &columns {
                let p = &line[px * 3..px * 3 + 3];
                sum_row[i] += luma(p);
                count_row[i] += 1;
            }
        }
        if count.contains(&0) {
            return None;
        }
        let data = sum.iter().zip(&count).map(|(s, &c)| s / c as f32).collect();
        Some(Window { w, h, data, origin: (x0 + 0.5 * spacing, y0 + 0.5 * spacing), spacing })
    }

    /// Bilinear sample at window coordinates; `None` outside.
    fn sample(&self, x: f32, y: f32) -> Option<f32> {
        if !(x >= 0.0 && y >= 0.0 && x <= (self.w - 1) as f32 && y <= (self.h - 1) as f32) {
            return None;
        }
        let (x0, y0) = ((x.floor() as usize).min(self.w - 2), (y.floor() as usize).min(self.h - 2));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let at = |i: usize, j: usize| self.data[j * self.w + i];
        let top = at(x0, y0) * (1.0 - fx) + at(x0 + 1, y0) * fx;
        let bottom = at(x0, y0 + 1) * (1.0 - fx) + at(x0 + 1, y0 + 1) * fx;
        Some(top * (1.0 - fy) + bottom * fy)
    }

    /// Window coordinates of a frame position.
    fn to_window(&self, x: f32, y: f32) -> (f32, f32) {
        ((x - self.origin.0) / self.spacing, (y - self.origin.1) / self.spacing)
    }
}

/// Zero mean, unit variance in place; `None` for a flat picture.
fn normalise(values: &mut [f32]) -> Option<f32> {
    let n = values.len() as f32;
    let mean = values.iter().sum::<f32>() / n;
    let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    let sd = var.sqrt();
    if !(sd.is_finite() && sd > 1.0) {
        return None;
    }
    for v in values.iter_mut() {
        *v = (*v - mean) / sd;
    }
    Some(sd)
}

impl Template {
    /// The object in `bbox` on `frame`, the rows down to `rigid` of the box's height (1 for
    /// the whole box, [`UPPER_BODY`] for a person); `None` for a box too small or too flat to
    /// align.
    pub(super) fn capture(frame: &RgbImage, bbox: &BBox, rigid: f32) -> Option<Template> {
        let height = bbox.height();
        if !(height.is_finite() && height >= MIN_HEIGHT_PX && bbox.width() >= MIN_HEIGHT_PX / 2.0) {
            return None;
        }
        let spacing = (height / SAMPLES_TALL).max(1.0);
        let (cx, cy) = bbox.centre();
        // The window reaches one sample past the template for its gradients.
        let window = Window::of(frame, &bbox.padded(2.0 * spacing, 2.0 * spacing), spacing)?;
        let (wcx, wcy) = window.to_window(cx, cy);
        let half_w = 0.5 * bbox.width() * (1.0 - 2.0 * INSET) / spacing;
        let half_h = 0.5 * height * (1.0 - 2.0 * INSET) / spacing;
        let mut points = Vec::new();
        let mut values = Vec::new();
        let mut gradients = Vec::new();
        let (nx, ny) = (half_w.floor() as i32, half_h.floor() as i32);
        let bottom = (rigid.min(1.0 - INSET) - 0.5) * height / spacing;
        for j in (-ny..=ny).take_while(|&j| j as f32 <= bottom) {
            for i in -nx..=nx {
                let (u, v) = (i as f32, j as f32);
                let (x, y) = (wcx + u, wcy + v);
                let (Some(c), Some(l), Some(r), Some(t), Some(b)) =
                    (window.sample(x, y), window.sample(x - 1.0, y), window.sample(x + 1.0, y), window.sample(x, y - 1.0), window.sample(x, y + 1.0))
                else {
                    continue;
                };
                points.push([u, v]);
                values.push(c);
                gradients.push([0.5 * (r - l), 0.5 * (b - t)]);
            }
        }
        if points.len() < 64 {
            return None;
        }
        let sd = normalise(&mut values)?;
        let mut hessian = Matrix3::zeros();
        let steepest: Vec<[f32; 3]> = points
            .iter()
            .zip(&gradients)
            .map(|([u, v], [gx, gy])| {
                let (gx, gy) = (gx / sd, gy / sd);
                let row = [gx * u + gy * v, gx, gy];
                let r = Vector3::from(row);
                hessian += r * r.transpose();
                row
            })
            .collect();
        let hessian_inv = hessian.try_inverse()?;
        Some(Template { points, values, steepest, hessian_inv, spacing, height })
    }

    /// The object's scale now against the reference (`h_now / h_then` of a rigid picture),
    /// aligned on `frame` starting from the detection's `bbox`; `None` where the alignment
    /// fails its checks.
    pub(super) fn scale_in(&self, frame: &RgbImage, bbox: &BBox) -> Option<f32> {
        let guess = bbox.height() / self.height;
        if !(guess.is_finite() && guess > 0.0) {
            return None;
        }
        // The current window at the reference's resolution relative to the object.
        let spacing = self.spacing * guess;
        let window = Window::of(frame, &bbox.padded(MARGIN * bbox.width(), MARGIN * bbox.height()), spacing)?;
        let (cx, cy) = bbox.centre();
        let (mut tx, mut ty) = window.to_window(cx, cy);
        let mut s = 1.0f32;
        let n = self.points.len();
        let mut warped = vec![0.0f32; n];
        let mut converged = false;
        for _ in 0..MAX_ITERATIONS {
            for (k, [u, v]) in self.points.iter().enumerate() {
                warped[k] = window.sample(tx + s * u, ty + s * v)?;
            }
            normalise(&mut warped)?;
            let mut g = Vector3::zeros();
            for ((w, t), row) in warped.iter().zip(&self.values).zip(&self.steepest) {
                g += Vector3::from(*row) * (w - t);
            }
            let dp = self.hessian_inv * g;
            if !dp.iter().all(|d| d.is_finite()) {
                return None;
            }
            // W(x) ← W(x) ∘ W(x; Δp)⁻¹, W(x; Δp) = (1 + a)·x + d.
            let a = 1.0 + dp[0];
            if a <= 0.5 {
                return None;
            }
            tx -= s * dp[1] / a;
            ty -= s * dp[2] / a;
            s /= a;
            if dp[0].abs() < 1e-3 && dp[1].abs() < 0.1 && dp[2].abs() < 0.1 {
                converged = true;
                break;
            }
        }
        if !converged || !(1.0 / MAX_SCALE_CORRECTION..=MAX_SCALE_CORRECTION).contains(&s) {
            return None;
        }
        for (k, [u, v]) in self.points.iter().enumerate() {
            warped[k] = window.sample(tx + s * u, ty + s * v)?;
        }
        normalise(&mut warped)?;
        let correlation = warped.iter().zip(&self.values).map(|(a, b)| a * b).sum::<f32>() / n as f32;
        (correlation >= MIN_CORRELATION).then_some(guess * s)
    }
}

/// Pictures to align, for the tests here and the tracker's.
#[cfg(test)]
pub(super) mod testing {
    use super::*;
    use image::Rgb;

    /// A textured object (a smooth random pattern) centred at (cx, cy), `size` px tall, on a
    /// grey background.
    pub(in crate::track) fn scene(cx: f32, cy: f32, size: f32) -> RgbImage {
        RgbImage::from_fn(400, 300, |x, y| {
            let (u, v) = ((x as f32 + 0.5 - cx) / size, (y as f32 + 0.5 - cy) / size);
            if u.abs() > 0.6 || v.abs() > 0.5 {
                return Rgb([90, 90, 90]);
            }
            let t = (7.0 * u).sin() * (5.0 * v).cos() + (13.0 * u + 3.0 * v).sin() * 0.5 + (11.0 * v - 4.0 * u).cos() * 0.7;
            let g = (128.0 + 60.0 * t).clamp(0.0, 255.0) as u8;
            Rgb([g, g / 2 + 40, 255 - g])
        })
    }

    pub(in crate::track) fn object_box(cx: f32, cy: f32, size: f32) -> BBox {
        BBox::new(cx - 0.6 * size, cy - 0.5 * size, cx + 0.6 * size, cy + 0.5 * size)
    }

}

#[cfg(test)]
mod tests {
    use super::testing::{object_box, scene};
    use super::*;
    use image::Rgb;

    #[test]
    fn measures_the_growth_that_a_jittery_box_misstates() {
        let t = Template::capture(&scene(200.0, 150.0, 60.0), &object_box(200.0, 150.0, 60.0), 1.0).expect("a template");
        // Grown by 12 % and moved; the detector's box 4 % short and 3 px off.
        let now = scene(210.0, 146.0, 67.2);
        let jittered = BBox::new(210.0 - 0.6 * 64.5 + 3.0, 146.0 - 0.5 * 64.5, 210.0 + 0.6 * 64.5 + 3.0, 146.0 + 0.5 * 64.5);
        let s = t.scale_in(&now, &jittered).expect("aligned");
        assert!((s / 1.12 - 1.0).abs() < 0.01, "scale {s}");
    }

    /// A person `size` px tall centred at (cx, cy): a textured head and torso over two legs
    /// whose stride (`stride`, a share of the height) sets how far apart their feet are and how
    /// high the rear one is lifted.
    fn walker(cx: f32, cy: f32, size: f32, stride: f32) -> RgbImage {
        RgbImage::from_fn(400, 300, |x, y| {
            let (u, v) = ((x as f32 + 0.5 - cx) / size, (y as f32 + 0.5 - cy) / size);
            let grey = Rgb([90, 90, 90]);
            if u.abs() > 0.25 || v.abs() > 0.5 {
                return grey;
            }
            if v < 0.05 {
                let t = (17.0 * u).sin() * (9.0 * v).cos() + (23.0 * u + 5.0 * v).sin() * 0.5 + (19.0 * v - 7.0 * u).cos() * 0.7;
                let g = (128.0 + 60.0 * t).clamp(0.0, 255.0) as u8;
                return Rgb([g, g / 2 + 40, 255 - g]);
            }
            // Each leg swings about the hip, the rear foot lifted by the stride.
            let down = v - 0.05;
            let front = (u - 0.08 - stride * down).abs() < 0.05;
            let rear = (u + 0.08 + stride * down).abs() < 0.05 && v < 0.5 - stride;
            if front || rear { Rgb([30, 30, 140]) } else { grey }
        })
    }

    #[test]
    fn a_person_s_upper_body_keeps_the_scale_that_a_stride_changes() {
        let reference = walker(200.0, 150.0, 100.0, 0.0);
        let then = BBox::new(175.0, 100.0, 225.0, 200.0);
        let upper = Template::capture(&reference, &then, UPPER_BODY).expect("an upper-body template");
        // The same distance, one stride on: the box ends at the lifted foot, 12 % short.
        let now = walker(204.0, 150.0, 100.0, 0.12);
        let short = BBox::new(179.0, 100.0, 229.0, 188.0);
        let s = upper.scale_in(&now, &short).expect("aligned");
        assert!((s - 1.0).abs() < 0.015, "upper body: scale {s}");
        // The whole box's picture, legs and all, fails to align or aligns to the stride: the
        // track would fall back on the box, 12 % short.
        let whole = Template::capture(&reference, &then, 1.0).expect("a whole-box template");
        let w = whole.scale_in(&now, &short);
        assert!(w.is_none_or(|w| (w - 1.0).abs() > 0.03), "whole box: scale {w:?}");
    }

    #[test]
    fn exposure_changes_do_not_move_the_scale() {
        let t = Template::capture(&scene(200.0, 150.0, 80.0), &object_box(200.0, 150.0, 80.0), 1.0).unwrap();
        let mut brighter = scene(200.0, 150.0, 72.0);
        for p in brighter.pixels_mut() {
            p.0 = p.0.map(|c| (f32::from(c) * 0.8 + 30.0) as u8);
        }
        let s = t.scale_in(&brighter, &object_box(200.0, 150.0, 74.0)).expect("aligned");
        assert!((s / 0.9 - 1.0).abs() < 0.01, "scale {s}");
    }

    #[test]
    fn refuses_what_it_cannot_align() {
        let frame = scene(200.0, 150.0, 60.0);
        assert!(Template::capture(&frame, &object_box(200.0, 150.0, 10.0), 1.0).is_none(), "too small");
        let flat = RgbImage::from_pixel(400, 300, Rgb([90, 90, 90]));
        assert!(Template::capture(&flat, &object_box(200.0, 150.0, 60.0), 1.0).is_none(), "nothing to align");
        let t = Template::capture(&frame, &object_box(200.0, 150.0, 60.0), 1.0).unwrap();
        // Something else in the box: no alignment, rather than a scale.
        let other = RgbImage::from_fn(400, 300, |x, y| {
            let g = (((x / 7) + (y / 5)) % 2 * 200) as u8;
            Rgb([g, g, g])
        });
        assert_eq!(t.scale_in(&other, &object_box(200.0, 150.0, 60.0)), None);
        // A box off the frame.
        assert_eq!(t.scale_in(&frame, &BBox::new(500.0, 400.0, 560.0, 460.0)), None);
    }
}
