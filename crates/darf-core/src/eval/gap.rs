//! How sure a gap between two runs' distance errors is.
//!
//! Two schedules over one sequence differ in their median smoothed distance error
//! ([`PairedScores`]) by a figure that rests on few objects: a KITTI drive labels ten or so,
//! and each object's frames err alike (its size, its occlusion, how the depth net sees it), so
//! a hundred frames of one van are nearer one sample than a hundred. The interval here
//! resamples the labelled objects with replacement (a percentile bootstrap over clusters) and
//! recomputes the gap, the mean over the runs given (several starts of one part score the same
//! objects, so an object is drawn for all of them at once). A target such as "within 0.5
//! points" is met where the interval's upper end is under it, missed where its lower end is
//! over, and undecided on this data between.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::mot::PairedScores;
use crate::stats::median;

/// Resamples drawn; the interval's ends move by about 0.05 points between seeds at this count.
const REPLICATES: usize = 2000;
/// Fixed, so that a report is the same each time it is computed.
const SEED: u64 = 0x0da7_f11e;

/// The gap in median `|d − Z| / Z` of the smoothed distance, the runs' own less the other
/// schedule's (positive: the runs' own errs more), and its bootstrap interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GapInterval {
    /// The gap on the objects as they are (the mean over the runs).
    pub gap: f64,
    /// The interval's level, e.g. 0.9.
    pub level: f64,
    pub low: f64,
    pub high: f64,
    /// Labelled objects resampled.
    pub objects: usize,
}

/// The smoothed distance gap over `runs` and its `level` interval by resampling their labelled
/// objects; `None` where no run has a sample both schedules ranged, or `level` is not in (0, 1).
///
/// ```
/// use darf_core::eval::gap::gap_interval;
/// use darf_core::eval::mot::PairedScores;
///
/// // Twelve objects, each 1 point worse in this run on all its frames: the gap is 1 point
/// // whichever objects are drawn.
/// let p = PairedScores::from_smoothed((0..12).flat_map(|id| (0..10).map(move |f| (id, 0.02 + f as f64 * 1e-4, 0.01 + f as f64 * 1e-4))));
/// let g = gap_interval(&[&p], 0.9).unwrap();
/// assert!((g.gap - 0.01).abs() < 1e-9 && (g.low - 0.01).abs() < 1e-9 && (g.high - 0.01).abs() < 1e-9);
/// ```
pub fn gap_interval(runs: &[&PairedScores], level: f64) -> Option<GapInterval> {
    if !(level > 0.0 && level < 1.0) {
        return None;
    }
    let mut objects: Vec<i64> = runs.iter().flat_map(|r| r.smoothed_by_object.keys().copied()).collect();
    objects.sort_unstable();
    objects.dedup();
    let gap = mean_gap(runs, &objects)?;
    let mut rng = StdRng::seed_from_u64(SEED);
    let mut gaps: Vec<f64> = (0..REPLICATES)
        .filter_map(|_| {
            let drawn: Vec<i64> = (0..objects.len()).map(|_| objects[rng.random_range(0..objects.len())]).collect();
            mean_gap(runs, &drawn)
        })
        .collect();
    gaps.sort_by(f64::total_cmp);
    if gaps.is_empty() {
        return None;
    }
    let at = |q: f64| gaps[((q * (gaps.len() - 1) as f64).round() as usize).min(gaps.len() - 1)];
    Some(GapInterval { gap, level, low: at(0.5 - level / 2.0), high: at(0.5 + level / 2.0), objects: objects.len() })
}

/// The mean over `runs` of each run's gap on the samples of `objects` (one drawn twice counts
/// twice); runs with none of them are left out.
fn mean_gap(runs: &[&PairedScores], objects: &[i64]) -> Option<f64> {
    let gaps: Vec<f64> = runs
        .iter()
        .filter_map(|r| {
            let samples: Vec<(f64, f64)> = objects.iter().filter_map(|id| r.smoothed_by_object.get(id)).flatten().copied().collect();
            Some(median(samples.iter().map(|s| s.0).collect())? - median(samples.iter().map(|s| s.1).collect())?)
        })
        .collect();
    (!gaps.is_empty()).then(|| gaps.iter().sum::<f64>() / gaps.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` objects of 20 frames each, object `id`'s frames `gap(id)` worse in this run.
    fn runs(n: i64, gap: impl Fn(i64) -> f64) -> PairedScores {
        PairedScores::from_smoothed((0..n).flat_map(|id| {
            let g = gap(id);
            (0..20).map(move |f| (id, 0.03 + g + f as f64 * 1e-4, 0.03 + f as f64 * 1e-4))
        }))
    }

    #[test]
    fn one_object_that_holds_the_gap_leaves_it_undecided() {
        // Eleven objects alike in both runs, one 10 points worse: the median moves a little,
        // and whether the gap is there at all hangs on that one object being drawn.
        let p = runs(12, |id| if id == 0 { 0.1 } else { 0.0 });
        let g = gap_interval(&[&p], 0.9).unwrap();
        assert_eq!(g.objects, 12);
        assert!(g.gap > 0.0 && g.low <= 0.0 + 1e-12 && g.high > g.gap, "{g:?}");
    }

    #[test]
    fn a_gap_every_object_shares_is_certain() {
        let p = runs(12, |_| 0.005);
        let g = gap_interval(&[&p, &p], 0.9).unwrap();
        assert!((g.gap - 0.005).abs() < 1e-9 && g.high - g.low < 1e-9, "{g:?}");
    }

    #[test]
    fn no_samples_or_no_level_give_none() {
        let p = runs(0, |_| 0.0);
        assert!(gap_interval(&[&p], 0.9).is_none());
        assert!(gap_interval(&[&runs(3, |_| 0.0)], 1.0).is_none());
    }
}
