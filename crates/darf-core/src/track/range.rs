//! A 1-D constant-velocity Kalman filter on an object's distance.
//!
//! State `[Z, Ż]` in metres and metres per second. Monocular ranging errs in proportion to the
//! distance, so the measurement sigma is `sigma_rel · Z`, taken at the predicted `Z` rather than
//! the measured one (scaling by the measurement would trust short readings more and bias the
//! estimate low). Process noise is continuous white acceleration of density `accel_sigma²`,
//! which composes exactly over any time step: one 0.5 s step equals five 0.1 s steps.
//!
//! Monocular ranges have heavy tails: a box cut by the frame edge or an occluder, or one that
//! slid onto a neighbour, is off by tens of percent for a frame or two. Once the filter has a
//! rate, a reading further than `gate_sigma` innovation sigmas from the prediction is skipped,
//! and [`RESTART_AFTER`] such readings in a row restart the filter on the newest (the distance
//! really did change, or the first readings were the odd ones). The distances a track carries
//! between depth frames by its own size constant ([`RangeFilter::update_carried`]) say nothing
//! new, so they do not break such a run: under a schedule that measures every 800 ms, the
//! measurements are the run.
//!
//! Those carried distances all share one error, the size constant's. Taken as independent
//! readings, a run of them pulls the distance onto that error and holds it there as if measured
//! many times over, and [`RangeFilter::widen`] gives the error back only at the next measured
//! distance. The state's third element can hold it instead: the carried distances' relative
//! bias `b` (a carried distance reads `Z · (1 + b)`), which a carry starts afresh at the
//! constant's sigma ([`RangeFilter::begin_carry`]); the carried distances then say how the
//! distance changed, and only as much of where it is as the constant knows. Without a carry
//! begun, `b` is 0 and known, and a carried distance is an independent reading.

use nalgebra::{Matrix3, RowVector3, Vector3};

/// Sigma of the unknown initial rate of change, m/s: road traffic closes at up to tens of m/s.
const INITIAL_SPEED_SIGMA: f64 = 10.0;

/// Readings the gate skips in a row before the filter restarts on the latest.
const RESTART_AFTER: u32 = 3;

/// Measurements a filter takes before its gate applies: until then its rate is a guess.
const GATE_AFTER: u32 = 3;

#[derive(Debug, Clone)]
pub(super) struct RangeFilter {
    /// `[Z, Ż, b]`: distance, rate, and the relative bias of the distances carried since the
    /// last measured one.
    x: Vector3<f64>,
    p: Matrix3<f64>,
    /// Measurements taken; one gives a distance, two a rate.
    updates: u32,
    /// Seconds since the last measurement.
    since_update: f64,
    /// Readings skipped by the gate in a row.
    rejected: u32,
}

/// A distance [`RangeFilter`] can take: finite and positive.
fn usable(z: f32) -> Option<f64> {
    (z.is_finite() && z > 0.0).then_some(f64::from(z))
}

impl RangeFilter {
    /// A filter at `z` metres, rate unknown; `None` for an unusable distance.
    pub(super) fn new(z: f32, sigma_rel: f32) -> Option<Self> {
        let z = usable(z)?;
        let sz = f64::from(sigma_rel) * z;
        Some(RangeFilter {
            x: Vector3::new(z, 0.0, 0.0),
            p: Matrix3::from_diagonal(&Vector3::new(sz * sz, INITIAL_SPEED_SIGMA * INITIAL_SPEED_SIGMA, 0.0)),
            updates: 1,
            since_update: 0.0,
            rejected: 0,
        })
    }

    pub(super) fn predict(&mut self, dt: f64, accel_sigma: f32) {
        let f = Matrix3::new(1.0, dt, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let q = f64::from(accel_sigma).powi(2);
        let (a, b) = (dt.powi(3) / 3.0, dt * dt / 2.0);
        let noise = Matrix3::new(a, b, 0.0, b, dt, 0.0, 0.0, 0.0, 0.0) * q;
        self.x = f * self.x;
        self.p = f * self.p * f.transpose() + noise;
        self.since_update += dt;
    }

    /// Corrects with a measured distance; an unusable one is skipped, and so is one beyond
    /// `gate_sigma` innovation sigmas (0: no gate) once the filter has a rate, unless it is the
    /// [`RESTART_AFTER`]th in a row, which restarts the filter on it.
    pub(super) fn update(&mut self, z: f32, sigma_rel: f32, gate_sigma: f32) {
        self.update_ago(z, sigma_rel, gate_sigma, 0.0);
    }

    /// [`update`](Self::update) with a distance measured `ago_s` seconds before the filter's
    /// time (a depth map that came in late): it observes `Z − ago·Ż`, the state then, to first
    /// order (the process noise in between is left out: it is small over a frame or two).
    pub(super) fn update_ago(&mut self, z: f32, sigma_rel: f32, gate_sigma: f32, ago_s: f64) {
        self.correct(z, sigma_rel, gate_sigma, ago_s, false);
    }

    /// Starts a carry: the distances carried from now on share an error of `shared_rel`
    /// (relative sigma), unknown to the filter and apart from everything it holds.
    pub(super) fn begin_carry(&mut self, shared_rel: f32) {
        self.x[2] = 0.0;
        self.p.fill_row(2, 0.0);
        self.p.fill_column(2, 0.0);
        self.p[(2, 2)] = f64::from(shared_rel).powi(2);
    }

    /// [`update`](Self::update) with a distance the track carried from its own measurements,
    /// `Z · (1 + b)` with its own sigma `sigma_rel` beside the carry's shared one
    /// ([`begin_carry`](Self::begin_carry)); an accepted one does not end a run of skipped
    /// measurements.
    pub(super) fn update_carried(&mut self, z: f32, sigma_rel: f32, gate_sigma: f32) {
        self.correct(z, sigma_rel, gate_sigma, 0.0, true);
    }

    /// Adds `(rel · Z)²` to the distance's variance: an error the filter's readings shared, which
    /// its covariance, built as if each reading erred on its own, does not hold.
    pub(super) fn widen(&mut self, rel: f32) {
        let extra = (f64::from(rel) * self.x[0]).powi(2);
        if extra.is_finite() {
            self.p[(0, 0)] += extra;
        }
    }

    fn correct(&mut self, z: f32, sigma_rel: f32, gate_sigma: f32, ago_s: f64, carried: bool) {
        let Some(zm) = usable(z) else { return };
        let ago = if ago_s.is_finite() { ago_s.max(0.0) } else { 0.0 };
        // Measured: `Z − ago·Ż`; carried: `Z · (1 + b)`, linearised about the state.
        let (h, expected) = if carried {
            let (z, b) = (self.x[0], self.x[2]);
            (RowVector3::new(1.0 + b, 0.0, z), z * (1.0 + b))
        } else {
            let h = RowVector3::new(1.0, -ago, 0.0);
            (h, (h * self.x)[0])
        };
        let scale = if expected > 0.0 { expected } else { zm };
        let sz = f64::from(sigma_rel) * scale;
        let ph = self.p * h.transpose();
        let s = (h * ph)[0] + sz * sz;
        if !s.is_finite() || s <= 0.0 {
            return;
        }
        let innovation = zm - expected;
        if gate_sigma > 0.0 && self.updates >= GATE_AFTER && innovation.abs() > f64::from(gate_sigma) * s.sqrt() {
            self.rejected += 1;
            if self.rejected >= RESTART_AFTER {
                let shared = if carried { self.p[(2, 2)].sqrt() as f32 } else { 0.0 };
                if let Some(fresh) = RangeFilter::new(z, sigma_rel.hypot(shared)) {
                    *self = fresh;
                }
            }
            return;
        }
        if !carried {
            self.rejected = 0;
        }
        let gain = ph / s;
        let x = self.x + gain * innovation;
        let p = self.p - gain * ph.transpose();
        if x.iter().chain(p.iter()).all(|v| v.is_finite()) {
            self.x = x;
            self.p = (p + p.transpose()) * 0.5;
            self.updates += 1;
            self.since_update = self.since_update.min(ago);
        }
    }

    /// Smoothed distance, m.
    pub(super) fn distance(&self) -> f64 {
        self.x[0]
    }

    /// `−Ż`, m/s, positive when approaching; `None` until two measurements fix a rate.
    pub(super) fn closing_speed(&self) -> Option<f64> {
        (self.updates >= 2).then_some(-self.x[1])
    }

    /// `−Ż / Z` (1/s), the inverse time to collision, and its variance; `None` until two
    /// measurements or for a non-positive distance.
    pub(super) fn closing_rate(&self) -> Option<(f64, f64)> {
        let (z, v) = (self.x[0], self.x[1]);
        if self.updates < 2 || !z.is_finite() || z <= 0.0 {
            return None;
        }
        // First-order propagation with the Jacobian [∂/∂Z, ∂/∂Ż] = [Ż/Z², −1/Z].
        let j = RowVector3::new(v / (z * z), -1.0 / z, 0.0);
        let var = (j * self.p * j.transpose())[0];
        let rate = -v / z;
        (rate.is_finite() && var.is_finite()).then_some((rate, var.max(0.0)))
    }

    pub(super) fn since_update(&self) -> f64 {
        self.since_update
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_a_constant_closing_speed() {
        let mut f = RangeFilter::new(40.0, 0.08).unwrap();
        for k in 1..=40 {
            f.predict(0.1, 1.0);
            f.update(40.0 - 5.0 * 0.1 * k as f32, 0.08, 3.0);
        }
        assert!((f.closing_speed().unwrap() - 5.0).abs() < 0.05);
        assert!((f.distance() - 20.0).abs() < 0.05);
        let (rate, var) = f.closing_rate().unwrap();
        assert!((1.0 / rate - 4.0).abs() < 0.1 && var > 0.0);
    }

    #[test]
    fn a_late_reading_counts_at_its_own_time() {
        // Closing at 5 m/s: a reading taken 0.2 s ago is 1 m further than the distance now.
        let mut f = RangeFilter::new(40.0, 0.05).unwrap();
        for k in 1..=30 {
            f.predict(0.1, 1.0);
            f.update(40.0 - 0.5 * k as f32, 0.05, 3.0);
        }
        let now = f.distance();
        let (mut late, mut naive) = (f.clone(), f);
        late.update_ago((now + 1.0) as f32, 0.05, 3.0, 0.2);
        naive.update((now + 1.0) as f32, 0.05, 3.0);
        assert!((late.distance() - now).abs() < 0.05, "{} against {now}", late.distance());
        assert!(naive.distance() - now > 0.1, "read as now, it pulls the distance out: {}", naive.distance());
    }

    #[test]
    fn skips_unusable_distances() {
        assert!(RangeFilter::new(f32::NAN, 0.08).is_none());
        let mut f = RangeFilter::new(10.0, 0.08).unwrap();
        for z in [f32::NAN, f32::INFINITY, -3.0, 0.0] {
            f.predict(0.1, 1.0);
            f.update(z, 0.08, 3.0);
        }
        assert_eq!(f.distance(), 10.0);
        assert_eq!(f.closing_speed(), None);
        assert!((f.since_update() - 0.4).abs() < 1e-9);
    }

    #[test]
    fn carried_distances_do_not_end_a_run_of_measurements_that_disagree() {
        let settled = || {
            let mut f = RangeFilter::new(20.0, 0.05).unwrap();
            for _ in 0..10 {
                f.predict(0.1, 2.0);
                f.update(20.0, 0.05, 3.0);
            }
            f
        };
        // Measured every 0.8 s, carried by the track's size constant in between: the third
        // measurement that disagrees restarts the filter, though the carried distances agreed.
        let mut f = settled();
        for k in 0..17 {
            f.predict(0.1, 2.0);
            if k % 8 == 0 {
                assert!((f.distance() - 20.0).abs() < 0.5, "reading {k}: {f:?}");
                f.update(30.0, 0.05, 3.0);
            } else {
                f.update_carried(20.0, 0.05, 3.0);
            }
        }
        assert_eq!(f.distance(), 30.0, "{f:?}");
    }

    #[test]
    fn a_carry_s_shared_error_is_not_taken_as_measured_many_times() {
        // At 20 m, measured; then eight carried distances that all read 8 % far, as a size
        // constant 8 % off carries them.
        let run = |bias: bool| {
            let mut f = RangeFilter::new(20.0, 0.05).unwrap();
            for _ in 0..10 {
                f.predict(0.1, 2.0);
                f.update(20.0, 0.05, 3.0);
            }
            if bias {
                f.begin_carry(0.05);
            }
            for _ in 0..8 {
                f.predict(0.1, 2.0);
                f.update_carried(21.6, if bias { 0.02 } else { 0.02f32.hypot(0.05) }, 3.0);
            }
            f.distance()
        };
        let (independent, shared) = (run(false), run(true));
        assert!(independent > 20.9, "independent readings pull the distance onto their error: {independent}");
        assert!(shared < 20.7, "a shared bias mostly stays a bias: {shared}");
        // Without a carry begun, the bias is known to be 0: a carried distance counts in full.
        let mut f = RangeFilter::new(20.0, 0.05).unwrap();
        f.update_carried(21.0, 0.05, 0.0);
        assert!((f.distance() - 20.5).abs() < 0.01, "{f:?}");
    }

    #[test]
    fn gate_skips_outliers_and_restarts_on_a_lasting_change() {
        let step = |f: &mut RangeFilter, z: f32| {
            f.predict(0.1, 2.0);
            f.update(z, 0.05, 3.0);
        };
        let mut f = RangeFilter::new(20.0, 0.05).unwrap();
        for _ in 0..10 {
            step(&mut f, 20.0);
        }
        // One reading a third short (an occluded box): skipped.
        step(&mut f, 13.0);
        assert!((f.distance() - 20.0).abs() < 1e-6, "{f:?}");
        step(&mut f, 20.0);
        // A lasting change: skipped twice, the third reading in a row restarts the filter on it.
        for k in 0..RESTART_AFTER {
            step(&mut f, 30.0);
            let restarted = k + 1 == RESTART_AFTER;
            assert_eq!(f.distance() == 30.0, restarted, "reading {k}: {f:?}");
        }
        assert_eq!(f.closing_speed(), None, "a restarted filter has no rate yet");
        // Without the gate the outlier pulls the estimate.
        let mut f = RangeFilter::new(20.0, 0.05).unwrap();
        for _ in 0..10 {
            f.predict(0.1, 2.0);
            f.update(20.0, 0.05, 0.0);
        }
        f.predict(0.1, 2.0);
        f.update(13.0, 0.05, 0.0);
        assert!(f.distance() < 19.5, "{f:?}");
    }
}
