//! [`CandidateKalman`], the candidate tracker's filter: constant velocity over a
//! detected box's centre and size (both with rates), stepped by the seconds between
//! detector runs.

use nalgebra::{SMatrix, SVector};
use seatrack_common::wire::VelocityPx;

use crate::vision::geometry::BBox;

/// The noise figures of a [`CandidateKalman`]: standard deviations in image pixels
/// (per second squared for the accelerations); `CandidateConfig::noise`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CandidateNoise {
    /// Random-acceleration noise of the box centre, px/s^2.
    pub centre_accel_px_s2: f32,
    /// Random-acceleration noise of the box width and height, px/s^2.
    pub size_accel_px_s2: f32,
    /// Detection noise of the box centre, px.
    pub centre_noise_px: f32,
    /// Detection noise of the box width and height, px.
    pub size_noise_px: f32,
    /// Prior uncertainty of a new candidate's velocity, px/s.
    pub initial_speed_px_s: f32,
}

impl Default for CandidateNoise {
    fn default() -> CandidateNoise {
        CandidateNoise {
            centre_accel_px_s2: 200.0,
            size_accel_px_s2: 50.0,
            centre_noise_px: 2.0,
            size_noise_px: 3.0,
            initial_speed_px_s: 200.0,
        }
    }
}

type State = SVector<f32, 8>;
type Cov = SMatrix<f32, 8, 8>;

/// Constant-velocity Kalman filter over `[cx, cy, w, h, vcx, vcy, vw, vh]`, measured
/// `[cx, cy, w, h]`; pixels and pixels per second.
#[derive(Debug, Clone)]
pub struct CandidateKalman {
    x: State,
    p: Cov,
}

impl CandidateKalman {
    pub fn new(b: &BBox, noise: &CandidateNoise) -> CandidateKalman {
        let (cx, cy) = b.center();
        let x = State::from_column_slice(&[cx, cy, b.width, b.height, 0.0, 0.0, 0.0, 0.0]);
        let (pos, size, speed) = (
            noise.centre_noise_px,
            noise.size_noise_px,
            noise.initial_speed_px_s,
        );
        let p = Cov::from_diagonal(&State::from_column_slice(&[
            pos * pos,
            pos * pos,
            size * size,
            size * size,
            speed * speed,
            speed * speed,
            (speed / 4.0).powi(2),
            (speed / 4.0).powi(2),
        ]));
        CandidateKalman { x, p }
    }

    pub fn predict(&mut self, dt_s: f32, noise: &CandidateNoise) {
        let mut f = Cov::identity();
        let mut q = Cov::zeros();
        for axis in 0..4 {
            f[(axis, axis + 4)] = dt_s;
            let accel = if axis < 2 {
                noise.centre_accel_px_s2
            } else {
                noise.size_accel_px_s2
            };
            let a2 = accel * accel;
            // Discrete white-noise acceleration: position dt^4/4, cross dt^3/2, rate dt^2.
            q[(axis, axis)] = a2 * dt_s.powi(4) / 4.0;
            q[(axis, axis + 4)] = a2 * dt_s.powi(3) / 2.0;
            q[(axis + 4, axis)] = a2 * dt_s.powi(3) / 2.0;
            q[(axis + 4, axis + 4)] = a2 * dt_s * dt_s;
        }
        self.x = f * self.x;
        self.p = f * self.p * f.transpose() + q;
        // A shrinking box may not pass through zero size.
        self.x[2] = self.x[2].max(1.0);
        self.x[3] = self.x[3].max(1.0);
    }

    pub fn update(&mut self, b: &BBox, noise: &CandidateNoise) {
        let (cx, cy) = b.center();
        let z = SVector::<f32, 4>::new(cx, cy, b.width, b.height);
        let mut h = SMatrix::<f32, 4, 8>::zeros();
        for i in 0..4 {
            h[(i, i)] = 1.0;
        }
        let (pos, size) = (noise.centre_noise_px.powi(2), noise.size_noise_px.powi(2));
        let r = SMatrix::<f32, 4, 4>::from_diagonal(&SVector::<f32, 4>::new(pos, pos, size, size));
        let innovation = z - h * self.x;
        let s = h * self.p * h.transpose() + r;
        // S is symmetric positive definite (P is, R > 0); if numerical trouble made it
        // singular, skip this measurement rather than corrupt the state.
        let Some(s_inv) = s.try_inverse() else { return };
        let k = self.p * h.transpose() * s_inv;
        self.x += k * innovation;
        self.p = (Cov::identity() - k * h) * self.p;
        self.p = (self.p + self.p.transpose()) * 0.5;
    }

    /// Squared Mahalanobis distance of a detected centre from the predicted one, under
    /// the predicted centre covariance plus the detection noise (chi-square with 2
    /// degrees of freedom when the filter's noise figures hold). Infinite if that
    /// covariance is degenerate.
    pub fn center_gate(&self, cx: f32, cy: f32, noise: &CandidateNoise) -> f32 {
        let r = noise.centre_noise_px.powi(2);
        super::squared_mahalanobis_2d(
            f64::from(self.p[(0, 0)] + r),
            f64::from(self.p[(0, 1)]),
            f64::from(self.p[(1, 1)] + r),
            f64::from(cx - self.x[0]),
            f64::from(cy - self.x[1]),
        ) as f32
    }

    /// Stops the size changing: the box keeps its current size through the
    /// predictions that follow, until a measurement says otherwise. For a box no
    /// detection measures (a coasting candidate), whose size rate, extrapolated over
    /// runs unseen, would otherwise shrink or swell it past what it could pair with.
    pub fn hold_size(&mut self) {
        self.x[6] = 0.0;
        self.x[7] = 0.0;
    }

    pub fn bbox(&self) -> BBox {
        let (w, h) = (self.x[2].max(1.0), self.x[3].max(1.0));
        BBox {
            x: self.x[0] - w / 2.0,
            y: self.x[1] - h / 2.0,
            width: w,
            height: h,
        }
    }

    pub fn velocity(&self) -> VelocityPx {
        VelocityPx {
            x_px_s: self.x[4],
            y_px_s: self.x[5],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_center_gate_grows_with_the_time_unseen() {
        let noise = CandidateNoise::default();
        let mut kf = CandidateKalman::new(&BBox::new(0.0, 0.0, 10.0, 10.0), &noise);
        for _ in 0..5 {
            kf.predict(0.2, &noise);
            kf.update(&BBox::new(0.0, 0.0, 10.0, 10.0), &noise);
        }
        kf.predict(0.2, &noise);
        let (cx, cy) = kf.bbox().center();
        assert!(kf.center_gate(cx, cy, &noise) < 1e-3);
        let seen = kf.center_gate(cx + 30.0, cy, &noise);
        for _ in 0..3 {
            kf.predict(0.2, &noise);
        }
        let unseen = kf.center_gate(cx + 30.0, cy, &noise);
        assert!(seen > 9.21 && unseen < seen, "{seen} {unseen}");
    }

    #[test]
    fn kalman_predicts_constant_velocity() {
        let noise = CandidateNoise::default();
        let mut kf = CandidateKalman::new(&BBox::new(0.0, 0.0, 10.0, 10.0), &noise);
        // Feed a box moving +30 px/s in x, 10 Hz.
        for k in 1..=20 {
            kf.predict(0.1, &noise);
            kf.update(&BBox::new(3.0 * k as f32, 0.0, 10.0, 10.0), &noise);
        }
        assert!(
            (kf.velocity().x_px_s - 30.0).abs() < 1.0,
            "{:?}",
            kf.velocity()
        );
        kf.predict(0.5, &noise);
        let (cx, _) = kf.bbox().center();
        assert!((cx - (60.0 + 15.0 + 5.0)).abs() < 1.0, "cx {cx}");
    }
}
