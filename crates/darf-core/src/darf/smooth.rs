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
        .collect();
    let to_bin = BINS as f32 / span;
    let side = (2 * r + 1) as usize;
    let mut out = vec![0.0f32; src.len()];
    out.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        for (x, value) in row.iter_mut().enumerate() {
            let centre = src[y * width + x];
            let (mut acc, mut norm) = (0.0f32, 0.0f32);
            for dy in -r..=r {
                let yy = (y as isize + dy).clamp(0, height as isize - 1) as usize;
                let line = &src[yy * width..(yy + 1) * width];
                let krow = &spatial[((dy + r) as usize) * side..((dy + r) as usize + 1) * side];
                for (k, dx) in (-r..=r).enumerate() {
                    let xx = (x as isize + dx).clamp(0, width as isize - 1) as usize;
                    let v = line[xx];
                    let bin = ((v - centre).abs() * to_bin) as usize;
                    if bin <= BINS {
                        let w = krow[k] * range_lut[bin];
                        acc += w * v;
                        norm += w;
                    }
                }
            }
            *value = if norm > 0.0 { acc / norm } else { centre };
        }
    });
    out
}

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
