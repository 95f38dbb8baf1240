//! [`TrackerKalman`], the single-target tracker's filter (`camshift-kalman`): constant
//! velocity over a box's centre, centre velocity and size, one step per frame.
//!
//! State `x = [cx, cy, vx, vy, w, h]` in pixels and pixels per frame; measurement
//! `z = [cx, cy, w, h]` in pixels. Time is counted in nominal frames (`dt = 1` at the
//! camera's rate), so the noise parameters read as "pixels per frame".
//!
//! Prediction (`F` the constant-velocity transition):
//!
//! ```text
//! x' = F x            F = | I2  dt*I2  0  |      Q = | q_a * G  0        |
//! P' = F P F^T + Q        | 0   I2     0  |          | 0        q_s*dt*I2|
//!                         | 0   0      I2 |
//! ```
//!
//! with `G = [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]` per axis (white-noise
//! acceleration with standard deviation `accel_px`, `q_a = accel_px^2`) and a random
//! walk on the size (`q_s = size_px^2`). Update (`H` picks `cx, cy, w, h`):
//! `S = H P' H^T + R`, `K = P' H^T S^-1`, `x = x' + K (z - H x')`,
//! `P = (I - K H) P' (I - K H)^T + K R K^T` (Joseph form, stays symmetric).

use nalgebra::{SMatrix, SVector};

pub type State = SVector<f64, 6>;
pub type Measurement = SVector<f64, 4>;
type M6 = SMatrix<f64, 6, 6>;
type M4 = SMatrix<f64, 4, 4>;
type M46 = SMatrix<f64, 4, 6>;

/// The filter's noise parameters (standard deviations).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerNoise {
    /// Process: unmodelled acceleration of the centre, px/frame^2. Large enough for a
    /// target that reverses within a few frames (the fast-motion scenario), small
    /// enough that a prediction over a short occlusion stays near the target.
    pub accel_px: f64,
    /// Process: change of the box size per frame, px.
    pub size_px: f64,
    /// Measurement: CamShift's centre, px.
    pub center_px: f64,
    /// Measurement: CamShift's width and height, px (noisier than the centre).
    pub meas_size_px: f64,
    /// Initial standard deviation of the velocity, px/frame.
    pub initial_velocity_px: f64,
}

impl Default for TrackerNoise {
    fn default() -> Self {
        Self {
            accel_px: 2.0,
            size_px: 1.0,
            center_px: 2.0,
            meas_size_px: 5.0,
            initial_velocity_px: 10.0,
        }
    }
}

/// The filter: state and covariance.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackerKalman {
    pub x: State,
    pub p: M6,
    pub noise: TrackerNoise,
}

impl TrackerKalman {
    /// Starts at a measured box, at rest, with the velocity uncertain.
    pub fn new(z: Measurement, noise: TrackerNoise) -> Self {
        let x = State::from_column_slice(&[z[0], z[1], 0.0, 0.0, z[2], z[3]]);
        let c = noise.center_px.powi(2);
        let s = noise.meas_size_px.powi(2);
        let v = noise.initial_velocity_px.powi(2);
        let p = M6::from_diagonal(&State::from_column_slice(&[c, c, v, v, s, s]));
        Self { x, p, noise }
    }

    fn transition(dt: f64) -> M6 {
        let mut f = M6::identity();
        f[(0, 2)] = dt;
        f[(1, 3)] = dt;
        f
    }

    fn process_noise(&self, dt: f64) -> M6 {
        let qa = self.noise.accel_px.powi(2);
        let qs = self.noise.size_px.powi(2);
        let mut q = M6::zeros();
        for (pos, vel) in [(0, 2), (1, 3)] {
            q[(pos, pos)] = qa * dt.powi(4) / 4.0;
            q[(pos, vel)] = qa * dt.powi(3) / 2.0;
            q[(vel, pos)] = qa * dt.powi(3) / 2.0;
            q[(vel, vel)] = qa * dt.powi(2);
        }
        q[(4, 4)] = qs * dt;
        q[(5, 5)] = qs * dt;
        q
    }

    fn observation() -> M46 {
        let mut h = M46::zeros();
        h[(0, 0)] = 1.0;
        h[(1, 1)] = 1.0;
        h[(2, 4)] = 1.0;
        h[(3, 5)] = 1.0;
        h
    }

    /// Advances the state by `dt` frames.
    pub fn predict(&mut self, dt: f64) {
        let f = Self::transition(dt);
        self.x = f * self.x;
        self.p = f * self.p * f.transpose() + self.process_noise(dt);
    }

    /// Squared Mahalanobis distance of a measured centre from the predicted one.
    pub fn center_gate(&self, cx: f64, cy: f64) -> f64 {
        let s00 = self.p[(0, 0)] + self.noise.center_px.powi(2);
        let s11 = self.p[(1, 1)] + self.noise.center_px.powi(2);
        let s01 = self.p[(0, 1)];
        super::squared_mahalanobis_2d(s00, s01, s11, cx - self.x[0], cy - self.x[1])
    }

    /// Corrects the state with a measurement whose noise is `noise_scale` times the
    /// configured one (1 for a clean CamShift result, more for a doubtful one).
    pub fn update(&mut self, z: Measurement, noise_scale: f64) {
        self.update_scaled(z, noise_scale, noise_scale);
    }

    /// As [`Self::update`], with separate noise scales for the centre and the size
    /// (a colour window's centre is worth less when a sharper cue has placed it).
    pub fn update_scaled(&mut self, z: Measurement, center_scale: f64, size_scale: f64) {
        let h = Self::observation();
        let c = self.noise.center_px.powi(2) * center_scale;
        let s = self.noise.meas_size_px.powi(2) * size_scale;
        let r = M4::from_diagonal(&Measurement::from_column_slice(&[c, c, s, s]));
        let s = h * self.p * h.transpose() + r;
        let Some(s_inv) = s.try_inverse() else { return };
        let k = self.p * h.transpose() * s_inv;
        self.x += k * (z - h * self.x);
        let i_kh = M6::identity() - k * h;
        self.p = i_kh * self.p * i_kh.transpose() + k * r * k.transpose();
    }

    /// Corrects the state with a measured centre only (a second cue that sees where
    /// the target is but not its size), its noise `noise_scale` times the configured
    /// centre noise.
    pub fn update_center(&mut self, cx: f64, cy: f64, noise_scale: f64) {
        let mut h = SMatrix::<f64, 2, 6>::zeros();
        h[(0, 0)] = 1.0;
        h[(1, 1)] = 1.0;
        let c = self.noise.center_px.powi(2) * noise_scale;
        let r = SMatrix::<f64, 2, 2>::from_diagonal(&SVector::<f64, 2>::new(c, c));
        let s = h * self.p * h.transpose() + r;
        let Some(s_inv) = s.try_inverse() else { return };
        let k = self.p * h.transpose() * s_inv;
        self.x += k * (SVector::<f64, 2>::new(cx, cy) - h * self.x);
        let i_kh = M6::identity() - k * h;
        self.p = i_kh * self.p * i_kh.transpose() + k * r * k.transpose();
    }

    /// Multiplies the velocity's variance (and its covariances) by `factor`: after a
    /// manoeuvre the old velocity is not to be trusted.
    pub fn inflate_velocity(&mut self, factor: f64) {
        let f = factor.sqrt();
        for i in 0..6 {
            for v in [2, 3] {
                self.p[(i, v)] *= f;
                self.p[(v, i)] *= f;
            }
        }
    }

    /// Adds `(dx, dy)` px per frame to the velocity, its uncertainty unchanged:
    /// the camera's motion changed by that much, and the target's in the image
    /// with it.
    pub fn add_velocity(&mut self, dx: f64, dy: f64) {
        self.x[2] += dx;
        self.x[3] += dy;
    }

    /// Multiplies the velocity by `factor` (damping while coasting blind).
    pub fn damp_velocity(&mut self, factor: f64) {
        self.x[2] *= factor;
        self.x[3] *= factor;
    }

    pub fn center(&self) -> (f64, f64) {
        (self.x[0], self.x[1])
    }

    pub fn size(&self) -> (f64, f64) {
        (self.x[4], self.x[5])
    }

    /// Standard deviation of the centre position, px (the larger axis).
    pub fn center_sigma(&self) -> f64 {
        self.p[(0, 0)].max(self.p[(1, 1)]).max(0.0).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise() -> TrackerNoise {
        TrackerNoise {
            accel_px: 2.0,
            size_px: 1.0,
            center_px: 2.0,
            meas_size_px: 4.0,
            initial_velocity_px: 3.0,
        }
    }

    #[test]
    fn predict_matches_hand_computed_values() {
        let mut kf = TrackerKalman::new(Measurement::new(100.0, 50.0, 20.0, 10.0), noise());
        kf.x[2] = 3.0;
        kf.x[3] = -1.0;
        kf.predict(1.0);
        // position moves by the velocity, size holds
        assert_eq!(kf.x.as_slice(), &[103.0, 49.0, 3.0, -1.0, 20.0, 10.0]);
        // P'xx = Pxx + dt^2 Pvv + qa/4 = 4 + 9 + 1 = 14; P'xv = dt Pvv + qa/2 = 9 + 2 = 11;
        // P'vv = 9 + 4 = 13; P'ww = 16 + 1 = 17
        assert!((kf.p[(0, 0)] - 14.0).abs() < 1e-12);
        assert!((kf.p[(0, 2)] - 11.0).abs() < 1e-12);
        assert!((kf.p[(2, 0)] - 11.0).abs() < 1e-12);
        assert!((kf.p[(2, 2)] - 13.0).abs() < 1e-12);
        assert!((kf.p[(4, 4)] - 17.0).abs() < 1e-12);
        assert_eq!(kf.p[(0, 1)], 0.0);
    }

    #[test]
    fn update_matches_hand_computed_values() {
        let mut kf = TrackerKalman::new(Measurement::new(100.0, 50.0, 20.0, 10.0), noise());
        kf.x[2] = 3.0;
        kf.x[3] = -1.0;
        kf.predict(1.0);
        kf.update(Measurement::new(107.0, 49.0, 24.0, 10.0), 1.0);
        // x axis: S = 14 + 4 = 18, K_x = 14/18, K_v = 11/18, innovation 4
        assert!((kf.x[0] - (103.0 + 4.0 * 14.0 / 18.0)).abs() < 1e-9);
        assert!((kf.x[2] - (3.0 + 4.0 * 11.0 / 18.0)).abs() < 1e-9);
        // y: no innovation
        assert!((kf.x[1] - 49.0).abs() < 1e-9);
        // width: S = 17 + 16 = 33, K = 17/33, innovation 4
        assert!((kf.x[4] - (20.0 + 4.0 * 17.0 / 33.0)).abs() < 1e-9);
        // posterior variance of x: (1 - K) P' = 14 * 4 / 18
        assert!((kf.p[(0, 0)] - 14.0 * 4.0 / 18.0).abs() < 1e-9);
        // Joseph form keeps the covariance symmetric
        assert!((kf.p - kf.p.transpose()).abs().max() < 1e-12);
    }

    #[test]
    fn a_centre_only_update_moves_the_centre_and_keeps_the_size() {
        let mut kf = TrackerKalman::new(Measurement::new(100.0, 50.0, 20.0, 10.0), noise());
        kf.predict(1.0);
        let before = kf.clone();
        kf.update_center(104.0, 50.0, 1.0);
        // same gain on the centre as the full update: S = 14 + 4, K = 14/18
        assert!((kf.x[0] - (100.0 + 4.0 * 14.0 / 18.0)).abs() < 1e-9);
        assert_eq!(kf.x[4], before.x[4]);
        assert_eq!(kf.x[5], before.x[5]);
        assert!(kf.p[(0, 0)] < before.p[(0, 0)]);
        assert_eq!(kf.p[(4, 4)], before.p[(4, 4)]);
    }

    #[test]
    fn gate_grows_with_distance_and_shrinks_with_uncertainty() {
        let mut kf = TrackerKalman::new(Measurement::new(0.0, 0.0, 10.0, 10.0), noise());
        let near = kf.center_gate(2.0, 0.0);
        let far = kf.center_gate(20.0, 0.0);
        assert!(near < far);
        // S = Pxx + r = 4 + 4 = 8: d^2 = 400 / 8
        assert!((far - 50.0).abs() < 1e-9);
        for _ in 0..10 {
            kf.predict(1.0);
        }
        assert!(kf.center_gate(20.0, 0.0) < far, "coasting widens the gate");
    }
}
