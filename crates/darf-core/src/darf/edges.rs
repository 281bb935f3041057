//! Step 2: depth edges, where nearness changes fast between neighbouring pixels.

/// Pixels whose Sobel gradient magnitude (in value units per pixel) exceeds `threshold`.
pub fn sobel_edges(src: &[f32], width: usize, threshold: f32) -> Vec<bool> {
    let height = src.len() / width.max(1);
    let mut out = vec![false; src.len()];
    if width < 3 || height < 3 {
        return out;
    }
    // A Sobel response is 8× the per-pixel gradient (weights 1-2-1 over a two-pixel span).
    let t2 = (threshold * 8.0) * (threshold * 8.0);
    for y in 1..height - 1 {
        let (up, mid, down) = (&src[(y - 1) * width..y * width], &src[y * width..(y + 1) * width], &src[(y + 1) * width..(y + 2) * width]);
        for x in 1..width - 1 {
            let gx = (up[x + 1] + 2.0 * mid[x + 1] + down[x + 1]) - (up[x - 1] + 2.0 * mid[x - 1] + down[x - 1]);
            let gy = (down[x - 1] + 2.0 * down[x] + down[x + 1]) - (up[x - 1] + 2.0 * up[x] + up[x + 1]);
            out[y * width + x] = gx * gx + gy * gy > t2;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_a_step_not_a_ramp() {
        let w = 10;
        // A gentle ramp (0.01 per pixel) with a 0.5 step at x = 5.
        let src: Vec<f32> = (0..w * 5).map(|i| (i % w) as f32 * 0.01 + if i % w >= 5 { 0.5 } else { 0.0 }).collect();
        let edges = sobel_edges(&src, w, 0.05);
        let row: Vec<bool> = edges[2 * w..3 * w].to_vec();
        assert_eq!(row, [false, false, false, false, true, true, false, false, false, false]);
    }
}
