//! Step 2: depth edges, where nearness changes fast between neighbouring pixels.

/// Pixels whose Sobel gradient magnitude relative to the local value, `|∇v| / (v + floor)`
/// per pixel, exceeds `threshold`.
///
/// Relative, because a depth step of the same ratio (a car at 10 m before a wall at 20 m, or
/// at 20 m before 40 m) is the same boundary, while its size in nearness units shrinks with
/// distance; `floor` keeps the farthest, near-zero values from turning noise into edges.
pub fn sobel_edges(src: &[f32], width: usize, threshold: f32, floor: f32) -> Vec<bool> {
    let height = src.len() / width.max(1);
    let mut out = vec![false; src.len()];
    if width < 3 || height < 3 {
        return out;
    }
    // A Sobel response is 8× the per-pixel gradient (weights 1-2-1 over a two-pixel span).
    let t8 = threshold * 8.0;
    for y in 1..height - 1 {
        let (up, mid, down) = (&src[(y - 1) * width..y * width], &src[y * width..(y + 1) * width], &src[(y + 1) * width..(y + 2) * width]);
        for x in 1..width - 1 {
            let gx = (up[x + 1] + 2.0 * mid[x + 1] + down[x + 1]) - (up[x - 1] + 2.0 * mid[x - 1] + down[x - 1]);
            let gy = (down[x - 1] + 2.0 * down[x] + down[x + 1]) - (up[x - 1] + 2.0 * up[x] + up[x + 1]);
            let limit = t8 * (mid[x].max(0.0) + floor);
            out[y * width + x] = gx * gx + gy * gy > limit * limit;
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
        // A gentle ramp (0.01 per pixel) with a 0.5 step at x = 5; the floor makes it absolute.
        let src: Vec<f32> = (0..w * 5).map(|i| (i % w) as f32 * 0.01 + if i % w >= 5 { 0.5 } else { 0.0 }).collect();
        let edges = sobel_edges(&src, w, 0.005, 10.0);
        let row: Vec<bool> = edges[2 * w..3 * w].to_vec();
        assert_eq!(row, [false, false, false, false, true, true, false, false, false, false]);
        // Relative: the same step ratio is an edge far (small values) as near.
        let far: Vec<f32> = (0..w * 5).map(|i| if i % w >= 5 { 0.02 } else { 0.01 }).collect();
        let near: Vec<f32> = far.iter().map(|v| v * 40.0).collect();
        let (ef, en) = (sobel_edges(&far, w, 0.1, 0.0), sobel_edges(&near, w, 0.1, 0.0));
        assert_eq!(ef, en);
        assert!(ef[2 * w + 5]);
    }
}
