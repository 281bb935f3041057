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

/// Pixels that look like the road: nearness rising downwards (relative slope above
/// `min_slope` per pixel) more than it changes sideways. Upright objects have nearly constant
/// nearness down their height; the ground's inverse depth grows linearly below the horizon.
pub fn ground(src: &[f32], width: usize, min_slope: f32, floor: f32) -> Vec<bool> {
    let height = src.len() / width.max(1);
    let mut out = vec![false; src.len()];
    if width < 2 || height < 2 {
        return out;
    }
    // Central differences inside, one-sided at the borders, so the bottom row is tested too.
    let at = |x: usize, y: usize| src[y * width + x];
    for y in 0..height {
        let (ya, yb) = (y.saturating_sub(1), (y + 1).min(height - 1));
        for x in 0..width {
            let (xa, xb) = (x.saturating_sub(1), (x + 1).min(width - 1));
            let dy = (at(x, yb) - at(x, ya)) / (yb - ya) as f32;
            let dx = (at(xb, y) - at(xa, y)) / (xb - xa) as f32;
            out[y * width + x] = dy > dx.abs() && dy > min_slope * (at(x, y).max(0.0) + floor);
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

#[cfg(test)]
mod ground_tests {
    use super::ground;

    #[test]
    fn a_road_ramp_is_ground_an_upright_block_is_not() {
        let (w, h) = (20usize, 20usize);
        // Left half: nearness rising 0.02 per row (the road); right half: constant 0.5 (a wall).
        let src: Vec<f32> = (0..w * h).map(|i| if i % w < 10 { 0.1 + 0.02 * (i / w) as f32 } else { 0.5 }).collect();
        let g = ground(&src, w, 0.01, 0.05);
        assert!((0..h).all(|y| g[y * w + 3]), "road column");
        assert!((0..h).all(|y| !g[y * w + 15]), "wall column");
    }
}
