//! A cheap test for a sudden change of the picture: something large entered, or the video cut.
//!
//! Each frame is reduced to a grid of mean luma values (sampling every few pixels, well under a
//! millisecond), and its score is the mean absolute change of those cells since the previous
//! frame. Ego-motion changes every frame by a level that depends on the drive, the camera and
//! the frame rate, so no absolute threshold fits all: a frame is a *jump* when its score exceeds
//! the recent scores' median by `ratio` times their median absolute deviation (and by a floor
//! of grey levels, so a static scene's sensor noise does not trigger).

use crate::preprocess::luma;
use std::collections::VecDeque;

use image::RgbImage;

/// Cells across the grid; rows follow the frame's aspect ratio.
const GRID_COLS: u32 = 32;
/// Pixels sampled per cell side (at most): enough for a stable mean.
const SAMPLES: u32 = 4;
/// Scores kept for the running median.
const HISTORY: usize = 15;
/// Scores needed before a jump can be declared.
const MIN_HISTORY: usize = 3;

/// Compares each frame with the previous one.
#[derive(Debug, Clone)]
pub struct ChangeDetector {
    ratio: f32,
    floor: f32,
    previous: Option<(u32, u32, Vec<f32>)>,
    scores: VecDeque<f32>,
}

impl ChangeDetector {
    /// A detector declaring a jump above `median + ratio · MAD` of recent scores and above
    /// `median + floor` grey levels.
    pub fn new(ratio: f32, floor: f32) -> Self {
        ChangeDetector { ratio, floor, previous: None, scores: VecDeque::with_capacity(HISTORY) }
    }

    /// Takes the next frame; returns its score and whether it is a jump. A frame of another
    /// size than the previous one is a jump.
    pub fn update(&mut self, frame: &RgbImage) -> (f32, bool) {
        let (w, h) = frame.dimensions();
        let grid = cells(frame);
        let jump_and_score = match &self.previous {
            Some((pw, ph, prev)) if (*pw, *ph) == (w, h) && prev.len() == grid.len() && !grid.is_empty() => {
                let score = grid.iter().zip(prev).map(|(a, b)| (a - b).abs()).sum::<f32>() / grid.len() as f32;
                Some((score, self.is_jump(score)))
            }
            Some(_) => Some((f32::INFINITY, true)),
            None => None,
        };
        self.previous = Some((w, h, grid));
        match jump_and_score {
            Some((score, jump)) => {
                // A jump is not ordinary motion: keep it out of the baseline.
                if !jump {
                    if self.scores.len() == HISTORY {
                        self.scores.pop_front();
                    }
                    self.scores.push_back(score);
                }
                (score, jump)
            }
            None => (0.0, false),
        }
    }

    /// Forgets the previous frame and the history (a new stream).
    pub fn reset(&mut self) {
        self.previous = None;
        self.scores.clear();
    }

    fn is_jump(&self, score: f32) -> bool {
        if self.scores.len() < MIN_HISTORY {
            return false;
        }
        let mut v: Vec<f32> = self.scores.iter().copied().collect();
        let mid = median(&mut v);
        let mut dev: Vec<f32> = v.iter().map(|s| (s - mid).abs()).collect();
        let mad = median(&mut dev);
        score > mid + self.ratio * mad.max(0.5) && score > mid + self.floor
    }
}

fn median(v: &mut [f32]) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

/// Mean luma of each grid cell, row-major.
fn cells(frame: &RgbImage) -> Vec<f32> {
    let (w, h) = frame.dimensions();
    if w == 0 || h == 0 {
        return Vec::new();
    }
    let cols = GRID_COLS.min(w);
    let rows = ((GRID_COLS * h) / w).clamp(1, h);
    let mut out = Vec::with_capacity((cols * rows) as usize);
    for r in 0..rows {
        let (y0, y1) = (r * h / rows, ((r + 1) * h / rows).max(r * h / rows + 1));
        for c in 0..cols {
            let (x0, x1) = (c * w / cols, ((c + 1) * w / cols).max(c * w / cols + 1));
            let (sx, sy) = (((x1 - x0) / SAMPLES).max(1), ((y1 - y0) / SAMPLES).max(1));
            let (mut sum, mut n) = (0.0f32, 0u32);
            for y in (y0..y1).step_by(sy as usize) {
                for x in (x0..x1).step_by(sx as usize) {
                    sum += luma(&frame.get_pixel(x, y).0);
                    n += 1;
                }
            }
            out.push(sum / n.max(1) as f32);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame with a bright square at `x`, over a gradient.
    fn frame(x: u32, noise: u8) -> RgbImage {
        RgbImage::from_fn(320, 120, |px, py| {
            let base = ((px + py) % 200) as u8 / 2 + noise;
            if (x..x + 40).contains(&px) && (40..80).contains(&py) {
                image::Rgb([250, 250, 250])
            } else {
                image::Rgb([base, base, base])
            }
        })
    }

    #[test]
    fn steady_motion_is_no_jump_and_a_cut_is() {
        let mut d = ChangeDetector::new(6.0, 4.0);
        for k in 0..10 {
            let (_, jump) = d.update(&frame(20 + 4 * k, (k % 3) as u8));
            assert!(!jump, "frame {k}");
        }
        // A cut to a different picture.
        let other = RgbImage::from_fn(320, 120, |px, _| image::Rgb([(px % 256) as u8, 0, 200]));
        let (score, jump) = d.update(&other);
        assert!(jump, "score {score}");
        // A new size is a jump too.
        assert!(d.update(&RgbImage::new(100, 100)).1);
    }
}
