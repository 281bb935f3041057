//! Steps 3 and 4: near components cut along depth edges, small ones dropped, boxes merged.

use image::{GrayImage, Luma};
use imageproc::region_labelling::{connected_components, Connectivity};

use crate::geometry::BBox;

/// A kept component, in working-resolution pixels (inclusive bounds).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Component {
    pub x0: usize,
    pub y0: usize,
    pub x1: usize,
    pub y1: usize,
    pub pixels: usize,
    /// Border pixels whose neighbour is neither near nor an edge: the object goes on past the
    /// near threshold without a depth discontinuity, so it is only partly inside the ROI.
    pub cut_px: usize,
}

/// Labels near, non-edge pixels into 4-connected components and keeps those of at least
/// `min_pixels` pixels.
pub fn components(near: &[bool], edges: &[bool], width: usize, height: usize, min_pixels: usize) -> Vec<Component> {
    let inside = |i: usize| near[i] && !edges[i];
    let img = GrayImage::from_fn(width as u32, height as u32, |x, y| {
        Luma([if inside(y as usize * width + x as usize) { 255 } else { 0 }])
    });
    let labels = connected_components(&img, Connectivity::Four, Luma([0u8]));
    let mut comps: Vec<Component> = Vec::new();
    for y in 0..height {
        for x in 0..width {
            let label = labels.get_pixel(x as u32, y as u32)[0] as usize;
            if label == 0 {
                continue;
            }
            if comps.len() < label {
                comps.resize(label, Component { x0: usize::MAX, y0: usize::MAX, x1: 0, y1: 0, pixels: 0, cut_px: 0 });
            }
            let c = &mut comps[label - 1];
            c.x0 = c.x0.min(x);
            c.y0 = c.y0.min(y);
            c.x1 = c.x1.max(x);
            c.y1 = c.y1.max(y);
            c.pixels += 1;
            let cut = neighbours(x, y, width, height).any(|j| !near[j] && !edges[j]);
            if cut {
                c.cut_px += 1;
            }
        }
    }
    // Edge pixels on the near side of a discontinuity belong to the object they border: give
    // each to its labelled neighbours so edges do not erode an object's size or box.
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            if !(near[i] && edges[i]) {
                continue;
            }
            let mut seen = [0usize; 4];
            for (k, j) in neighbours(x, y, width, height).enumerate() {
                let label = labels.get_pixel((j % width) as u32, (j / width) as u32)[0] as usize;
                if label == 0 || seen[..k].contains(&label) {
                    continue;
                }
                seen[k] = label;
                let c = &mut comps[label - 1];
                c.x0 = c.x0.min(x);
                c.y0 = c.y0.min(y);
                c.x1 = c.x1.max(x);
                c.y1 = c.y1.max(y);
                c.pixels += 1;
            }
        }
    }
    comps.retain(|c| c.pixels >= min_pixels);
    comps
}

fn neighbours(x: usize, y: usize, width: usize, height: usize) -> impl Iterator<Item = usize> {
    let i = y * width + x;
    [
        (x > 0).then(|| i - 1),
        (x + 1 < width).then(|| i + 1),
        (y > 0).then(|| i - width),
        (y + 1 < height).then(|| i + width),
    ]
    .into_iter()
    .flatten()
}

/// Merges overlapping boxes into their union until none overlap.
pub fn merge_overlapping(mut boxes: Vec<BBox>) -> Vec<BBox> {
    let mut merged = true;
    while merged {
        merged = false;
        'outer: for i in 0..boxes.len() {
            for j in i + 1..boxes.len() {
                if boxes[i].intersection(&boxes[j]) > 0.0 {
                    let b = boxes.swap_remove(j);
                    boxes[i] = boxes[i].union(&b);
                    merged = true;
                    break 'outer;
                }
            }
        }
    }
    boxes.sort_by(|a, b| a.y1.total_cmp(&b.y1).then(a.x1.total_cmp(&b.x1)));
    boxes
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merges_chains_of_overlaps() {
        let boxes = vec![
            BBox::new(0.0, 0.0, 10.0, 10.0),
            BBox::new(20.0, 0.0, 30.0, 10.0),
            BBox::new(8.0, 0.0, 22.0, 5.0),
            BBox::new(50.0, 50.0, 60.0, 60.0),
        ];
        let out = merge_overlapping(boxes);
        assert_eq!(out, vec![BBox::new(0.0, 0.0, 30.0, 10.0), BBox::new(50.0, 50.0, 60.0, 60.0)]);
    }
}
