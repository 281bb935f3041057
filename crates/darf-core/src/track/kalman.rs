//! ByteTrack's constant-velocity Kalman filter on a box, in continuous time.
//!
//! State `[cx, cy, a, h, vcx, vcy, va, vh]`: centre, aspect ratio `w / h`, height and their
//! rates per second. As in ByteTrack the noise is proportional to the box height, so a near
//! (large) box may move more pixels than a far one, with ByteTrack's magnitudes, which it tuned
//! per frame at 30 fps ([`REF_DT`]).
//!
//! Where ByteTrack adds a per-frame random walk to both position and velocity, the process
//! noise here is a continuous white acceleration: it composes exactly over any time step, so a
//! dropped frame widens the prediction as it should, and without a position random walk the
//! velocity is estimated from the motion rather than discounted as jitter. That matters for
//! the scale time to collision, which reads `ḣ`: with ByteTrack's noise at 10 fps it lags about
//! 0.6 s behind a steadily approaching object, with this about 0.25 s.

use nalgebra::{SMatrix, SVector};

use crate::geometry::BBox;

type State = SVector<f64, 8>;
type Cov = SMatrix<f64, 8, 8>;
type Meas = SVector<f64, 4>;

/// ByteTrack's measurement noise on position and height (and its initial sigma, doubled), as a
/// fraction of the box height.
const STD_POS: f64 = 1.0 / 20.0;
/// ByteTrack's velocity noise, as a fraction of the box height per frame.
const STD_VEL: f64 = 1.0 / 160.0;
/// The frame interval ByteTrack's noise was tuned at.
const REF_DT: f64 = 1.0 / 30.0;
/// Heights used to scale noise never go below a pixel, so the covariance stays positive.
const MIN_NOISE_H: f64 = 1.0;

/// `[cx, cy, a, h]` of a usable box: finite, with positive width and height.
fn measure(b: &BBox) -> Option<Meas> {
    let finite = [b.x1, b.y1, b.x2, b.y2].iter().all(|v| v.is_finite());
    let (w, h) = (f64::from(b.x2 - b.x1), f64::from(b.y2 - b.y1));
    (finite && w > 0.0 && h > 0.0).then(|| {
        let (cx, cy) = b.centre();
        Meas::new(f64::from(cx), f64::from(cy), w / h, h)
    })
}

/// Whether [`BoxFilter`] can take this box as a measurement.
pub(super) fn is_measurable(b: &BBox) -> bool {
    measure(b).is_some()
}

#[derive(Debug, Clone)]
pub(super) struct BoxFilter {
    mean: State,
    cov: Cov,
}

impl BoxFilter {
    /// A filter at rest on `b`; `None` for a box [`is_measurable`] rejects.
    pub(super) fn new(b: &BBox) -> Option<Self> {
        let z = measure(b)?;
        let h = z[3].max(MIN_NOISE_H);
        let mut mean = State::zeros();
        mean.fixed_rows_mut::<4>(0).copy_from(&z);
        let (p, v) = (2.0 * STD_POS * h, 10.0 * STD_VEL * h / REF_DT);
        let std = State::from([p, p, 1e-2, p, v, v, 10.0 * 1e-5 / REF_DT, v]);
        Some(BoxFilter { mean, cov: Cov::from_diagonal(&std.component_mul(&std)) })
    }

    /// Advances by `dt` seconds. `hold_height` zeroes the height rate first, as ByteTrack does
    /// for lost tracks, so an unseen box does not keep growing or shrinking without bound.
    pub(super) fn predict(&mut self, dt: f64, hold_height: bool) {
        if hold_height {
            self.mean[7] = 0.0;
        }
        let mut f = Cov::identity();
        for i in 0..4 {
            f[(i, i + 4)] = dt;
        }
        // ByteTrack's per-frame velocity noise, as the density of a white acceleration on each
        // of cx, cy, a, h: the variance it adds composes over any dt.
        let h = self.mean[3].max(MIN_NOISE_H);
        let v = STD_VEL * h / REF_DT;
        let mut q = Cov::zeros();
        for (i, sigma) in [v, v, 1e-5 / REF_DT, v].into_iter().enumerate() {
            let density = sigma * sigma / REF_DT;
            q[(i, i)] = density * dt.powi(3) / 3.0;
            q[(i, i + 4)] = density * dt * dt / 2.0;
            q[(i + 4, i)] = density * dt * dt / 2.0;
            q[(i + 4, i + 4)] = density * dt;
        }
        self.mean = f * self.mean;
        self.cov = f * self.cov * f.transpose() + q;
    }

    /// Corrects with a measured box; a box [`is_measurable`] rejects, or a numerically singular
    /// innovation, leaves the filter as it was.
    pub(super) fn update(&mut self, b: &BBox) {
        let Some(z) = measure(b) else { return };
        let h = self.mean[3].max(MIN_NOISE_H);
        let r = SVector::<f64, 4>::new(STD_POS * h, STD_POS * h, 1e-1, STD_POS * h);
        // H = [I 0], so H·P is P's first four rows.
        let hp: SMatrix<f64, 4, 8> = self.cov.fixed_rows::<4>(0).into_owned();
        let s = hp.fixed_columns::<4>(0) + SMatrix::<f64, 4, 4>::from_diagonal(&r.component_mul(&r));
        let Some(chol) = s.cholesky() else { return };
        let gain = chol.solve(&hp).transpose(); // K = P·Hᵀ·S⁻¹, with S symmetric
        let innovation = z - self.mean.fixed_rows::<4>(0);
        let mean = self.mean + gain * innovation;
        let cov = self.cov - gain * hp;
        if mean.iter().chain(cov.iter()).all(|v| v.is_finite()) {
            self.mean = mean;
            self.cov = (cov + cov.transpose()) * 0.5;
        }
    }

    /// The box the state describes.
    pub(super) fn bbox(&self) -> BBox {
        let (cx, cy, a, h) = (self.mean[0], self.mean[1], self.mean[2], self.mean[3]);
        let w = a * h;
        BBox::new((cx - w / 2.0) as f32, (cy - h / 2.0) as f32, (cx + w / 2.0) as f32, (cy + h / 2.0) as f32)
    }

    /// Sigma of the box's position, pixels: the larger of the centre's two axes.
    pub(super) fn position_sigma(&self) -> f64 {
        self.cov[(0, 0)].max(self.cov[(1, 1)]).max(0.0).sqrt()
    }

    /// The relative growth rate `ḣ / h` (1/s) and its variance. A box's height goes as `1 / Z`,
    /// so this equals `−Ż / Z`, the inverse of the time to collision. `None` for a non-positive
    /// height.
    pub(super) fn expansion_rate(&self) -> Option<(f64, f64)> {
        let (h, vh) = (self.mean[3], self.mean[7]);
        if !h.is_finite() || h <= 0.0 {
            return None;
        }
        // First-order propagation with the Jacobian [∂/∂h, ∂/∂vh] = [−vh/h², 1/h].
        let (jh, jv) = (-vh / (h * h), 1.0 / h);
        let c = &self.cov;
        let var = jh * jh * c[(3, 3)] + 2.0 * jh * jv * c[(3, 7)] + jv * jv * c[(7, 7)];
        let rate = vh / h;
        (rate.is_finite() && var.is_finite()).then_some((rate, var.max(0.0)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learns_velocity_per_second_and_extrapolates() {
        // A 40×80 box moving +30 px/s in x at 10 fps.
        let at = |t: f64| {
            let x = 100.0 + 30.0 * t as f32;
            BBox::new(x, 50.0, x + 40.0, 130.0)
        };
        let mut kf = BoxFilter::new(&at(0.0)).unwrap();
        for k in 1..=30 {
            kf.predict(0.1, false);
            kf.update(&at(k as f64 * 0.1));
        }
        assert!((kf.mean[4] - 30.0).abs() < 1.0, "vx {}", kf.mean[4]);
        kf.predict(0.5, false);
        let b = kf.bbox();
        assert!((b.x1 - at(3.5).x1).abs() < 1.0, "{b:?}");
        assert!((b.height() - 80.0).abs() < 0.5);
    }

    #[test]
    fn one_long_step_equals_several_short_ones() {
        let mut kf = BoxFilter::new(&BBox::new(10.0, 20.0, 50.0, 100.0)).unwrap();
        kf.predict(0.1, false);
        kf.update(&BBox::new(12.0, 20.0, 52.0, 100.0));
        let mut steps = kf.clone();
        kf.predict(0.5, false);
        for _ in 0..5 {
            steps.predict(0.1, false);
        }
        assert!((kf.mean - steps.mean).amax() < 1e-9);
        // Equal but for the noise's scaling by the height, which moves a little in between.
        assert!(((kf.cov - steps.cov).amax() / kf.cov.amax()) < 1e-3);
    }

    #[test]
    fn rejects_unusable_boxes() {
        assert!(BoxFilter::new(&BBox::new(0.0, 0.0, 0.0, 10.0)).is_none());
        let mut kf = BoxFilter::new(&BBox::new(0.0, 0.0, 10.0, 10.0)).unwrap();
        kf.predict(0.1, false);
        kf.update(&BBox::new(f32::NAN, 0.0, 10.0, 10.0));
        kf.update(&BBox::new(0.0, 0.0, f32::INFINITY, 10.0));
        assert!(kf.mean.iter().chain(kf.cov.iter()).all(|v| v.is_finite()));
        assert_eq!(kf.bbox(), BBox::new(0.0, 0.0, 10.0, 10.0));
    }
}
