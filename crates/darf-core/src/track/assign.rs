//! Optimal one-to-one assignment of tracks to detections by IoU.

use pathfinding::kuhn_munkres::kuhn_munkres;
use pathfinding::matrix::Matrix;

/// IoU is turned into integer weights for Kuhn–Munkres: integers keep the algorithm exact (it
/// may loop on float round-off) and 10⁶ steps are finer than any IoU difference that matters.
const SCALE: f32 = 1_000_000.0;

/// The pairs `(row, column)` that maximise the summed score over the admissible pairs.
///
/// `score(r, c)` is `Some(s)` with `s` in `(0, 1]` for a pair that may be matched and `None`
/// otherwise. Inadmissible pairs weigh 0, so the optimum over the full matrix restricted to its
/// positive pairs is the optimum over admissible pairs alone; unmatched rows and columns are
/// simply absent from the result.
pub(super) fn assign(rows: usize, cols: usize, score: impl Fn(usize, usize) -> Option<f32>) -> Vec<(usize, usize)> {
    if rows == 0 || cols == 0 {
        return Vec::new();
    }
    let weight = |r: usize, c: usize| -> i64 {
        match score(r, c) {
            // At least 1, so that a barely admissible pair still beats no pair at all.
            Some(s) if s.is_finite() && s > 0.0 => ((s.min(1.0) * SCALE).round() as i64).max(1),
            _ => 0,
        }
    };
    assign_weights(rows, cols, weight)
}

/// Maximum-weight one-to-one assignment of rows to columns on integer weights; the
/// `(row, column)` pairs of positive weight (0 marks a pair that may not match).
pub(crate) fn assign_weights(rows: usize, cols: usize, weight: impl Fn(usize, usize) -> i64) -> Vec<(usize, usize)> {
    if rows == 0 || cols == 0 {
        return Vec::new();
    }
    // Kuhn–Munkres wants no more rows than columns: solve the transpose when there are.
    let transposed = rows > cols;
    let weights = if transposed {
        Matrix::from_fn(cols, rows, |(c, r)| weight(r, c))
    } else {
        Matrix::from_fn(rows, cols, |(r, c)| weight(r, c))
    };
    let (_, assignment) = kuhn_munkres(&weights);
    assignment
        .into_iter()
        .enumerate()
        .filter(|&(i, j)| weights[(i, j)] > 0)
        .map(|(i, j)| if transposed { (j, i) } else { (i, j) })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(t: &'static [&'static [f32]]) -> impl Fn(usize, usize) -> Option<f32> {
        move |r, c| Some(t[r][c]).filter(|&s| s > 0.0)
    }

    #[test]
    fn picks_the_global_optimum_not_the_greedy_one() {
        // Greedy would take (0, 0) = 0.9 and leave (1, 1) = 0.1; the optimum is 0.8 + 0.8.
        let mut pairs = assign(2, 2, table(&[&[0.9, 0.8], &[0.8, 0.1]]));
        pairs.sort_unstable();
        assert_eq!(pairs, vec![(0, 1), (1, 0)]);
    }

    #[test]
    fn rectangular_both_ways_and_inadmissible_pairs_left_out() {
        let mut wide = assign(1, 3, table(&[&[0.0, 0.3, 0.6]]));
        wide.sort_unstable();
        assert_eq!(wide, vec![(0, 2)]);
        let mut tall = assign(3, 1, table(&[&[0.2], &[0.0], &[0.7]]));
        tall.sort_unstable();
        assert_eq!(tall, vec![(2, 0)]);
        assert!(assign(2, 2, table(&[&[0.0, 0.0], &[0.0, 0.0]])).is_empty());
        assert!(assign(0, 4, |_, _| Some(1.0)).is_empty());
    }
}
