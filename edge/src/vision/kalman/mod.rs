//! The two Kalman filters of the edge's vision, each a constant-velocity model of a
//! box in image pixels, kept apart because they answer different rates:
//!
//! - [`TrackerKalman`] (`tracker`): the single-target tracker's (`camshift-kalman`),
//!   f64, state `[cx, cy, vx, vy, w, h]` in pixels and pixels per *frame* (a random
//!   walk on the size), with centre-only updates and a gate for CamShift's windows;
//! - [`CandidateKalman`] (`candidate`): the candidate tracker's, f32, state
//!   `[cx, cy, w, h]` and their rates in pixels and pixels per *second*, stepped by
//!   the time between detector runs.
//!
//! **Invariant:** no I/O, no clock: time comes in as a step.

pub mod candidate;
pub mod tracker;

pub use candidate::{CandidateKalman, CandidateNoise};
pub use tracker::{TrackerKalman, TrackerNoise};

/// Squared Mahalanobis distance of the offset `(dx, dy)` under the symmetric 2x2
/// covariance `[[s00, s01], [s01, s11]]`: both filters' gate on a measured centre.
/// Infinite when the covariance is not positive definite (or not finite), so a
/// corrupted filter gates everything out.
fn squared_mahalanobis_2d(s00: f64, s01: f64, s11: f64, dx: f64, dy: f64) -> f64 {
    let det = s00 * s11 - s01 * s01;
    if !(det.is_finite() && det > 0.0) {
        return f64::INFINITY;
    }
    (s11 * dx * dx - 2.0 * s01 * dx * dy + s00 * dy * dy) / det
}
