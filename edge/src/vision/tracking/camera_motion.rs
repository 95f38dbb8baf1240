//! The camera's own motion between two frames: the dominant translation of the
//! whole image, by phase correlation (`cv::phaseCorrelate`) of small grey copies.
//!
//! A robot that rocks on the swell or turns moves every point of its image at once,
//! as a hand-held or panning camera does, and a tracker whose motion model sees only
//! image positions is left behind by a jump. Most of a real image is background, so
//! the dominant translation is mostly the camera's, but on a sea without texture a
//! large boat crossing is the dominant motion. `camshift-kalman` therefore takes the
//! shift as a second hypothesis of where its target went, and its correlation filter
//! judges between the two (`camshift_kalman`).

use opencv::core::{self, Mat, Point2d, Size};
use opencv::imgproc;
use opencv::prelude::*;

use super::TrackError;

/// Width of the grey copy the shift is measured on, about, px: the frame is shrunk by
/// the whole factor that comes nearest (OpenCV's area resize is fastest by a whole
/// factor), its aspect kept.
pub const DEFAULT_WIDTH: i32 = 64;
/// A shift is believed only when phase correlation's peak response is at least
/// this (0..1). Measured: consecutive frames gave 0.38-0.99 (5th percentiles
/// 0.53-0.74) on the six OTB sequences and 0.34-0.99 on the synthetic sea; a cut
/// between two unrelated scenes 0.14 (`tests`).
pub const DEFAULT_MIN_RESPONSE: f64 = 0.3;

/// Measures the camera's shift from one frame to the next.
#[derive(Debug)]
pub struct CameraMotion {
    width: i32,
    min_response: f64,
    /// The previous frame's small grey copy (CV_32F), and the window over it.
    previous: Option<Mat>,
    window: Mat,
    small: Mat,
    grey: Mat,
}

/// One measured shift, full-image pixels: where a point of the scene at `(x, y)` in
/// the previous frame is now, `(x + dx, y + dy)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shift {
    pub dx: f32,
    pub dy: f32,
    /// Phase correlation's peak response, 0..1.
    pub response: f64,
}

impl CameraMotion {
    pub fn new(width: i32, min_response: f64) -> Self {
        Self {
            width: width.max(16),
            min_response,
            previous: None,
            window: Mat::default(),
            small: Mat::default(),
            grey: Mat::default(),
        }
    }

    /// Forgets the previous frame and takes `color` (BGR) as the new one.
    pub fn reset(&mut self, color: &Mat) -> Result<(), TrackError> {
        self.previous = Some(self.small_grey(color)?);
        Ok(())
    }

    /// The shift from the previous frame to `color`, which becomes the previous one;
    /// `None` for the first frame, or when the shift is not clear enough to believe.
    pub fn shift(&mut self, color: &Mat) -> Result<Option<Shift>, TrackError> {
        let current = self.small_grey(color)?;
        let Some(previous) = self.previous.replace(current) else {
            return Ok(None);
        };
        let current = self.previous.as_ref().ok_or(TrackError::NotInitialised)?;
        if previous.size()? != current.size()? {
            return Ok(None);
        }
        let scale = f64::from(color.cols()) / f64::from(current.cols());
        if self.window.size()? != current.size()? {
            imgproc::create_hanning_window(&mut self.window, current.size()?, core::CV_32F)?;
        }
        let mut response = 0.0;
        let p: Point2d =
            imgproc::phase_correlate(&previous, current, &self.window, Some(&mut response))?;
        if !(response >= self.min_response) || !p.x.is_finite() || !p.y.is_finite() {
            return Ok(None);
        }
        Ok(Some(Shift {
            dx: (p.x * scale) as f32,
            dy: (p.y * scale) as f32,
            response,
        }))
    }

    fn small_grey(&mut self, color: &Mat) -> Result<Mat, TrackError> {
        let (w, h) = (color.cols(), color.rows());
        if w <= 0 || h <= 0 {
            return Err(TrackError::NotInitialised);
        }
        let factor = ((f64::from(w) / f64::from(self.width)).round() as i32).max(1);
        let (width, height) = ((w / factor).max(1), (h / factor).max(1));
        // Grey first: the area resize of one channel costs a third of three. (A
        // linear resize is cheaper, but aliased: it lost fast_motion, 1.000 -> 0.760.)
        let grey = if color.channels() == 3 {
            imgproc::cvt_color_def(color, &mut self.grey, imgproc::COLOR_BGR2GRAY)?;
            &self.grey
        } else {
            color
        };
        imgproc::resize(
            grey,
            &mut self.small,
            Size::new(width, height),
            0.0,
            0.0,
            imgproc::INTER_AREA,
        )?;
        let mut out = Mat::default();
        self.small.convert_to(&mut out, core::CV_32F, 1.0, 0.0)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{Rect, Scalar};

    /// A scene of seeded random rectangles (no period a shift could alias with),
    /// seen by a camera moved so that every point appears `(dx, dy)` pixels further
    /// right and down.
    fn scene(dx: i32, dy: i32) -> Mat {
        scene_of(0x5eed, dx, dy)
    }

    fn scene_of(mut seed: u64, dx: i32, dy: i32) -> Mat {
        let mut m = Mat::new_rows_cols_with_default(480, 640, core::CV_8UC3, Scalar::all(60.0))
            .expect("a frame");
        let mut next = |n: u64| {
            seed = seed
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((seed >> 33) % n) as i32
        };
        for _ in 0..300 {
            let (x, y) = (next(760) - 60, next(600) - 60);
            let (w, h) = (next(60) + 4, next(60) + 4);
            let g = f64::from(next(256));
            imgproc::rectangle(
                &mut m,
                Rect::new(x + dx, y + dy, w, h),
                Scalar::all(g),
                -1,
                imgproc::LINE_8,
                0,
            )
            .expect("draw");
        }
        m
    }

    #[test]
    fn a_moved_camera_is_measured_as_the_shift_of_the_scene() {
        let mut motion = CameraMotion::new(DEFAULT_WIDTH, DEFAULT_MIN_RESPONSE);
        assert_eq!(
            motion.shift(&scene(0, 0)).unwrap(),
            None,
            "no previous frame"
        );
        let s = motion
            .shift(&scene(24, -12))
            .unwrap()
            .expect("a clear shift");
        assert!(
            (s.dx - 24.0).abs() < 2.0 && (s.dy + 12.0).abs() < 2.0,
            "{s:?}"
        );
        // and back
        let s = motion.shift(&scene(0, 0)).unwrap().expect("a clear shift");
        assert!(
            (s.dx + 24.0).abs() < 2.0 && (s.dy - 12.0).abs() < 2.0,
            "{s:?}"
        );
    }

    #[test]
    fn a_cut_to_another_scene_gives_no_shift() {
        let mut motion = CameraMotion::new(DEFAULT_WIDTH, DEFAULT_MIN_RESPONSE);
        motion.reset(&scene_of(1, 0, 0)).unwrap();
        assert_eq!(motion.shift(&scene_of(2, 0, 0)).unwrap(), None);
        // and the next frame of the new scene is measured again
        let s = motion
            .shift(&scene_of(2, 8, 0))
            .unwrap()
            .expect("a clear shift");
        assert!((s.dx - 8.0).abs() < 2.0 && s.dy.abs() < 2.0, "{s:?}");
    }
}
