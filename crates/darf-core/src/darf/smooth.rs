//! Step 1: adaptive, edge-preserving smoothing of the nearness map.

use rayon::prelude::*;

/// Bilateral filter: each pixel becomes a weighted mean of its `(2r+1)²` window, weighted by
/// distance (`sigma_space`, pixels) and by similarity of value (`sigma_range`).
///
/// The range kernel is what makes it adaptive: on a smooth surface neighbours are similar and
/// the pixel is averaged with all of them; across a depth discontinuity the other side weighs
/// nearly nothing, so object edges stay sharp.
pub fn bilateral(src: &[f32], width: usize, radius: u32, sigma_space: f32, sigma_range: f32) -> Vec<f32> {
    let height = src.len() / width.max(1);
    let r = radius as isize;
    if r == 0 || width == 0 {
        return src.to_vec();
    }
    let spatial: Vec<f32> = (-r..=r)
        .flat_map(|dy| (-r..=r).map(move |dx| (dx, dy)))
        .map(|(dx, dy)| (-((dx * dx + dy * dy) as f32) / (2.0 * sigma_space * sigma_space)).exp())
        .collect();
    // Range weights tabulated over |Δ| in [0, 4σ]; beyond that the weight is negligible.
    const BINS: usize = 256;
    let span = 4.0 * sigma_range.max(1e-6);
    let range_lut: Vec<f32> = (0..=BINS)
        .map(|i| {
            let d = i as f32 / BINS as f32 * span;
            (-(d * d) / (2.0 * sigma_range * sigma_range)).exp()
        })
        .chain([0.0])
        .collect();
    let to_bin = BINS as f32 / span;
    // The source with its border replicated `r` pixels out, so the window never needs clamping.
    let side = (2 * r + 1) as usize;
    let r = r as usize;
    let pw = width + 2 * r;
    let mut padded = Vec::with_capacity(pw * (height + 2 * r));
    for py in 0..height + 2 * r {
        let line = &src[py.saturating_sub(r).min(height - 1) * width..][..width];
        padded.extend(std::iter::repeat_n(line[0], r));
        padded.extend_from_slice(line);
        padded.extend(std::iter::repeat_n(line[width - 1], r));
    }
    let smooth_row = |y: usize, row: &mut [f32]| {
        for (x, value) in row.iter_mut().enumerate() {
            let centre = padded[(y + r) * pw + x + r];
            let (mut acc, mut norm) = (0.0f32, 0.0f32);
            for (wy, krow) in spatial.chunks_exact(side).enumerate() {
                let line = &padded[(y + wy) * pw + x..][..side];
                for (&v, &k) in line.iter().zip(krow) {
                    // Past the table's end the weight is the table's last entry, 0.
                    let bin = (((v - centre).abs() * to_bin) as usize).min(BINS + 1);
                    let w = k * range_lut[bin];
                    acc += w * v;
                    norm += w;
                }
            }
            *value = if norm > 0.0 { acc / norm } else { centre };
        }
    };
    let mut out = vec![0.0f32; src.len()];
    // Rows in parallel only where the map is large enough to pay for waking another thread:
    // at the filter's quarter resolution a frame is a fraction of a millisecond of work.
    if src.len() >= PARALLEL_MIN_PIXELS {
        out.par_chunks_mut(width).enumerate().for_each(|(y, row)| smooth_row(y, row));
    } else {
        out.chunks_mut(width).enumerate().for_each(|(y, row)| smooth_row(y, row));
    }
    out
}

/// Maps at least this large are smoothed on several threads.
const PARALLEL_MIN_PIXELS: usize = 250_000;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn removes_noise_but_keeps_a_step() {
        let w = 20;
        let src: Vec<f32> = (0..w * 10)
            .map(|i| {
                let x = i % w;
                let noise = if i % 2 == 0 { 0.01 } else { -0.01 };
                (if x < 10 { 0.2 } else { 0.8 }) + noise
            })
            .collect();
        let out = bilateral(&src, w, 2, 1.5, 0.05);
        // Noise shrinks on each side.
        let row = &out[5 * w..6 * w];
        assert!(row[2..8].iter().all(|v| (v - 0.2).abs() < 0.006), "{row:?}");
        assert!(row[12..18].iter().all(|v| (v - 0.8).abs() < 0.006));
        // The step stays a step.
        assert!(row[9] < 0.25 && row[10] > 0.75);
    }
}
