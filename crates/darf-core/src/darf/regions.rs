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
/// `min_pixels` pixels; also returns the mask of the pixels they cover (edge pixels included).
pub fn label(near: &[bool], edges: &[bool], width: usize, height: usize, min_pixels: usize) -> (Vec<Component>, Vec<bool>) {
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
    let mut edge_labels = Vec::new();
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
                edge_labels.push((i, label));
                let c = &mut comps[label - 1];
                c.x0 = c.x0.min(x);
                c.y0 = c.y0.min(y);
                c.x1 = c.x1.max(x);
                c.y1 = c.y1.max(y);
                c.pixels += 1;
            }
        }
    }
    let keep: Vec<bool> = comps.iter().map(|c| c.pixels >= min_pixels).collect();
    let mut mask: Vec<bool> = labels.pixels().map(|p| p[0] != 0 && keep[p[0] as usize - 1]).collect();
    for (i, label) in edge_labels {
        mask[i] |= keep[label - 1];
    }
    comps.retain(|c| c.pixels >= min_pixels);
    (comps, mask)
}

/// An inclusive pixel rectangle at working resolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    pub x0: usize,
    pub y0: usize,
    pub x1: usize,
    pub y1: usize,
}

impl Rect {
    pub fn area(&self) -> usize {
        (self.x1 + 1 - self.x0) * (self.y1 + 1 - self.y0)
    }
}

/// Covers the `mask` pixels inside `rect` with boxes that cost less to detect in than one.
///
/// A crop costs its area plus a fixed `box_cost` (both in working pixels): the detector's
/// time grows with its input, and every run adds overhead. The box is cut in two along the
/// row or column that saves the most, recursively, while cutting pays; a road joining two
/// near objects, or an L of wall and car, thus becomes tight boxes instead of one that covers
/// the far scene between them.
pub fn cover(mask: &[bool], width: usize, rect: Rect, box_cost: f32) -> Vec<Rect> {
    let mut out = Vec::new();
    let mut todo = vec![rect];
    while let Some(r) = todo.pop() {
        let Some(tight) = tighten(mask, width, r) else { continue };
        match best_cut(mask, width, tight) {
            Some((a, b, cost)) if cost + box_cost < tight.area() as f32 && out.len() + todo.len() < MAX_BOXES => {
                todo.push(a);
                todo.push(b);
            }
            _ => out.push(tight),
        }
    }
    out
}

/// Enough boxes for any scene; a bound on the work a pathological mask can cause.
const MAX_BOXES: usize = 32;

/// The bounding rectangle of the mask pixels inside `r`, if any.
fn tighten(mask: &[bool], width: usize, r: Rect) -> Option<Rect> {
    let mut t: Option<Rect> = None;
    for y in r.y0..=r.y1 {
        let row = &mask[y * width + r.x0..=y * width + r.x1];
        let (Some(first), Some(last)) = (row.iter().position(|&m| m), row.iter().rposition(|&m| m)) else { continue };
        let (x0, x1) = (r.x0 + first, r.x0 + last);
        t = Some(match t {
            None => Rect { x0, y0: y, x1, y1: y },
            Some(t) => Rect { x0: t.x0.min(x0), y0: t.y0, x1: t.x1.max(x1), y1: y },
        });
    }
    t
}

/// The cut of `r` into two tight halves with the least total area: (first, second, area).
fn best_cut(mask: &[bool], width: usize, r: Rect) -> Option<(Rect, Rect, f32)> {
    let (w, h) = (r.x1 + 1 - r.x0, r.y1 + 1 - r.y0);
    // Per column: first and last mask row; per row: first and last mask column.
    let mut cols = vec![(usize::MAX, 0usize); w];
    let mut rows = vec![(usize::MAX, 0usize); h];
    for y in 0..h {
        for x in 0..w {
            if mask[(r.y0 + y) * width + r.x0 + x] {
                cols[x] = (cols[x].0.min(y), cols[x].1.max(y));
                rows[y] = (rows[y].0.min(x), rows[y].1.max(x));
            }
        }
    }
    let (vx, va) = best_split(&cols)?;
    let (hy, ha) = best_split(&rows)?;
    let (a, b, area) = if va <= ha {
        (Rect { x1: r.x0 + vx - 1, ..r }, Rect { x0: r.x0 + vx, ..r }, va)
    } else {
        (Rect { y1: r.y0 + hy - 1, ..r }, Rect { y0: r.y0 + hy, ..r }, ha)
    };
    Some((a, b, area as f32))
}

/// For lines with the mask's extent across them (`(MAX, 0)` where empty), the split index
/// `k` (lines `..k` and `k..`) minimising the two halves' bounding areas, and that area.
fn best_split(lines: &[(usize, usize)]) -> Option<(usize, usize)> {
    let n = lines.len();
    if n < 2 {
        return None;
    }
    // Bounding area of lines[i..j] when they hold mask pixels, from running extents.
    let sweep = |order: &mut dyn Iterator<Item = usize>| -> Vec<usize> {
        let (mut lo, mut hi, mut first, mut last) = (usize::MAX, 0, None, 0);
        order
            .map(|i| {
                let (a, b) = lines[i];
                if a != usize::MAX {
                    (lo, hi) = (lo.min(a), hi.max(b));
                    first.get_or_insert(i);
                    last = i;
                }
                first.map_or(0, |f: usize| (f.abs_diff(last) + 1) * (hi + 1 - lo))
            })
            .collect()
    };
    let prefix = sweep(&mut (0..n));
    let mut suffix = sweep(&mut (0..n).rev());
    suffix.reverse();
    (1..n).map(|k| (k, prefix[k - 1] + suffix[k])).min_by_key(|&(_, area)| area)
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

/// Merges boxes into their union wherever one crop would cost less than two, with each crop
/// costing its area plus `box_cost` (frame pixels); boxes inside another always merge.
pub fn merge_boxes(boxes: Vec<BBox>, box_cost: f32) -> Vec<BBox> {
    merge_by_cost(boxes, |b| *b, |b| f64::from(b.area()), |a, b| a.union(&b), f64::from(box_cost))
}

/// [`merge_boxes`] for items that carry more than their box and may cost more than its area:
/// `bbox` reads an item's box, `cost` what a run on it costs, and `join` makes one item of two
/// merged ones (its box their union). Two items merge wherever one run on the joined item costs
/// no more than a run on each, `run_cost` being what a run costs beyond its item's `cost`.
/// Sorted top to bottom, then left to right.
pub fn merge_by_cost<T: Copy>(
    mut items: Vec<T>,
    bbox: impl Fn(&T) -> BBox,
    cost: impl Fn(&T) -> f64,
    join: impl Fn(T, T) -> T,
    run_cost: f64,
) -> Vec<T> {
    let mut merged = true;
    while merged {
        merged = false;
        'outer: for i in 0..items.len() {
            for j in i + 1..items.len() {
                let (a, b) = (items[i], items[j]);
                let joined = join(a, b);
                if cost(&joined) <= cost(&a) + cost(&b) + run_cost {
                    // The union takes i's place, as the order of later merges depends on it.
                    items.swap_remove(j);
                    items.swap_remove(i);
                    items.push(joined);
                    let last = items.len() - 1;
                    items.swap(i, last);
                    merged = true;
                    break 'outer;
                }
            }
        }
    }
    items.sort_by(|a, b| {
        let (a, b) = (bbox(a), bbox(b));
        a.y1.total_cmp(&b.y1).then(a.x1.total_cmp(&b.x1))
    });
    items
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merges_where_one_crop_is_cheaper() {
        let boxes = vec![
            BBox::new(0.0, 0.0, 10.0, 10.0),
            BBox::new(20.0, 0.0, 30.0, 10.0),
            BBox::new(8.0, 0.0, 22.0, 5.0),
            BBox::new(50.0, 50.0, 60.0, 60.0),
        ];
        // Free crops: only a box inside another merges.
        assert_eq!(merge_boxes(boxes.clone(), 0.0).len(), 4);
        // Costly crops: the chain merges into one, the far box stays apart (its union with the
        // chain would be 3600 px against 400 px of crops and a crop's cost).
        let out = merge_boxes(boxes, 200.0);
        assert_eq!(out, vec![BBox::new(0.0, 0.0, 30.0, 10.0), BBox::new(50.0, 50.0, 60.0, 60.0)]);
        let inside = merge_boxes(vec![BBox::new(0.0, 0.0, 10.0, 10.0), BBox::new(2.0, 2.0, 5.0, 5.0)], 0.0);
        assert_eq!(inside, vec![BBox::new(0.0, 0.0, 10.0, 10.0)]);
    }

    /// A crop run at a small scale (a near object) does not merge with a full-scale one beside
    /// it where their union, at the larger scale, would cost more than both at their own.
    #[test]
    fn merges_by_each_items_own_cost() {
        let cost = |c: &(BBox, f32)| f64::from(c.0.area() * c.1 * c.1);
        let join = |a: (BBox, f32), b: (BBox, f32)| (a.0.union(&b.0), a.1.max(b.1));
        let near = (BBox::new(0.0, 0.0, 100.0, 100.0), 0.3);
        let far = (BBox::new(100.0, 0.0, 120.0, 20.0), 1.0);
        // By area alone they would merge: 12 000 px of union against 10 400 px and a run's 2000.
        assert_eq!(merge_boxes(vec![near.0, far.0], 2000.0).len(), 1);
        assert_eq!(merge_by_cost(vec![near, far], |c| c.0, cost, join, 2000.0).len(), 2);
        let out = merge_by_cost(vec![(near.0, 1.0), far], |c| c.0, cost, join, 2000.0);
        assert_eq!(out, vec![(BBox::new(0.0, 0.0, 120.0, 100.0), 1.0)]);
    }

    /// Rows of a mask drawn with `#`.
    fn mask(rows: &[&str]) -> (Vec<bool>, usize) {
        (rows.iter().flat_map(|r| r.chars().map(|c| c == '#')).collect(), rows[0].len())
    }

    #[test]
    fn cover_cuts_an_l_into_two_tight_boxes() {
        let (m, w) = mask(&[
            "##........",
            "##........",
            "##........",
            "##........",
            "##....##..",
            "##########",
        ]);
        let all = Rect { x0: 0, y0: 0, x1: w - 1, y1: 5 };
        // Cutting saves 60 − (12 + 16) = 32 px: worth it at a cost of 10, not at 40.
        let mut boxes = cover(&m, w, all, 10.0);
        boxes.sort_by_key(|r| r.x0);
        assert_eq!(boxes, vec![Rect { x0: 0, y0: 0, x1: 1, y1: 5 }, Rect { x0: 2, y0: 4, x1: 9, y1: 5 }]);
        assert_eq!(cover(&m, w, all, 40.0), vec![all]);
    }

    #[test]
    fn cover_keeps_a_compact_blob_whole_and_drops_empty_space() {
        let (m, w) = mask(&["......", ".####.", ".####.", "......"]);
        let boxes = cover(&m, w, Rect { x0: 0, y0: 0, x1: 5, y1: 3 }, 0.0);
        assert_eq!(boxes, vec![Rect { x0: 1, y0: 1, x1: 4, y1: 2 }]);
    }

    #[test]
    fn label_masks_only_kept_components() {
        let (near, w) = mask(&["##....####", "##....####", "......####"]);
        let edges = vec![false; near.len()];
        let (comps, kept) = label(&near, &edges, w, 3, 5);
        assert_eq!(comps.len(), 1);
        assert_eq!(kept.iter().filter(|&&k| k).count(), 12);
        assert!(!kept[0] && kept[6]);
    }
}
