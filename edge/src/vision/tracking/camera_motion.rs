//! The camera's own motion between two frames, for `camshift-kalman`'s
//! prediction: a hand-held camera's jerk, a robot turning to keep its target
//! centred or thrown about by a wave moves the whole image more than the target
//! moves in it (OTB's Couple: up to 42 px in a frame, the target 3 px against
//! its background).
//!
//! Each frame is shrunk to [`MotionConfig::working_px`] on its longer side, made
//! grey, and phase-correlated with the previous one (`cv::phaseCorrelate`, a
//! Hanning window against the border): the peak of the normalised cross-power
//! spectrum is the translation shared by most of the image, the background's.
//! Its height (`response`, 0..1) says how much of the image agrees; below
//! [`MotionConfig::min_response`] (a featureless sea, a cut, sensor noise) the
//! shift is not trusted and the caller predicts without it. Only translation is
//! estimated: between two frames a camera's rotation moves a target's
//! neighbourhood almost like a translation.
//!
//! What "most of the image" is depends on the scene: over open water it can be
//! the waves, which travel a few pixels a frame under a still camera. The
//! tracker therefore uses only the changes of this shift (see
//! `camshift_kalman`), not the shift itself.
//!
//! The cost is the point of the working size: 96 px costs about a quarter of
//! a millisecond here (`docs/benchmarks.md`), most of it the two DFTs inside
//! `phaseCorrelate`; 160 px costs twice that and tracks no better on the real
//! set. The frame is shrunk by plain bilinear sampling: OpenCV's area filter
//! costs several times more at these ratios, and two frames aliased alike still
//! correlate at the same shift.

use opencv::core::{self, CV_32F, Mat, Size};
use opencv::imgproc;
use opencv::prelude::*;

/// Parameters of the estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionConfig {
    /// The frame is shrunk to this many pixels on its longer side.
    pub working_px: i32,
    /// A shift is trusted when the correlation peak is at least this high.
    pub min_response: f64,
    /// A shift larger than this fraction of the frame's longer side is refused
    /// (the peak wrapped around, or the view changed).
    pub max_shift_fraction: f32,
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            working_px: 96,
            min_response: 0.2,
            max_shift_fraction: 0.25,
        }
    }
}

/// One measured shift of the image, full-resolution pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraShift {
    /// How far the background moved from the previous frame to this one.
    pub dx: f32,
    pub dy: f32,
    /// The correlation peak's height, 0..1.
    pub response: f64,
}

/// The previous frame, shrunk, and the buffers the next estimate reuses.
#[derive(Debug)]
pub struct CameraMotion {
    config: MotionConfig,
    /// Full-resolution pixels per working pixel.
    scale: f32,
    full: Size,
    window: Mat,
    small: Mat,
    grey: Mat,
    previous: Option<Mat>,
    /// The buffer the next frame goes into (the one before last).
    spare: Mat,
}

impl CameraMotion {
    pub fn new(config: MotionConfig) -> Self {
        Self {
            config,
            scale: 1.0,
            full: Size::default(),
            window: Mat::default(),
            small: Mat::default(),
            grey: Mat::default(),
            previous: None,
            spare: Mat::default(),
        }
    }

    /// Forgets the previous frame: the next [`Self::shift`] returns `None`.
    pub fn reset(&mut self) {
        self.previous = None;
    }

    /// The background's shift from the previous frame to `bgr` (8-bit, 3
    /// channels, or 1 for grey), or `None` on the first frame, after a change
    /// of frame size, or when the estimate is not trusted.
    pub fn shift(&mut self, bgr: &Mat) -> opencv::Result<Option<CameraShift>> {
        let full = bgr.size()?;
        if full.width < 16 || full.height < 16 {
            self.previous = None;
            return Ok(None);
        }
        if full != self.full {
            self.full = full;
            self.previous = None;
            let longer = full.width.max(full.height);
            let working = self.config.working_px.clamp(16, longer);
            self.scale = longer as f32 / working as f32;
            let size = Size::new(
                ((full.width as f32 / self.scale).round() as i32).max(8),
                ((full.height as f32 / self.scale).round() as i32).max(8),
            );
            imgproc::create_hanning_window(&mut self.window, size, CV_32F)?;
        }
        let size = self.window.size()?;
        // Bilinear: see the module's documentation.
        imgproc::resize(bgr, &mut self.small, size, 0.0, 0.0, imgproc::INTER_LINEAR)?;
        if self.small.channels() == 3 {
            imgproc::cvt_color_def(&self.small, &mut self.grey, imgproc::COLOR_BGR2GRAY)?;
        } else {
            self.small.copy_to(&mut self.grey)?;
        }
        // Less the mean: a flat frame would otherwise correlate with any other
        // through the window's own shape, at no shift.
        let mean = core::mean_def(&self.grey)?[0];
        let mut current = std::mem::take(&mut self.spare);
        self.grey.convert_to(&mut current, CV_32F, 1.0, -mean)?;
        let Some(previous) = self.previous.take() else {
            self.previous = Some(current);
            return Ok(None);
        };
        let mut response = 0.0;
        let p = imgproc::phase_correlate(&previous, &current, &self.window, Some(&mut response))?;
        self.previous = Some(current);
        self.spare = previous;
        let (dx, dy) = (p.x as f32 * self.scale, p.y as f32 * self.scale);
        let limit = self.config.max_shift_fraction * full.width.max(full.height) as f32;
        let trusted = response.is_finite()
            && response >= self.config.min_response
            && dx.is_finite()
            && dy.is_finite()
            && dx.hypot(dy) <= limit;
        Ok(trusted.then_some(CameraShift { dx, dy, response }))
    }
}

#[cfg(test)]
mod tests {
    use opencv::core::{Rect, Scalar};

    use super::*;

    /// A textured scene (rectangles of many greys) seen through a 320x240 window
    /// whose top-left corner is at `(x, y)`: moving the window by `(d, e)` moves
    /// the scene in the image by `(-d, -e)`.
    fn view(x: i32, y: i32) -> Mat {
        let mut scene =
            Mat::new_rows_cols_with_default(400, 500, core::CV_8UC3, Scalar::all(90.0)).unwrap();
        let mut seed = 7u32;
        for _ in 0..120 {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let (rx, ry) = ((seed >> 8) % 470, (seed >> 16) % 370);
            let grey = f64::from((seed >> 4) % 255);
            let r = Rect::new(
                rx as i32,
                ry as i32,
                8 + (seed % 23) as i32,
                8 + (seed % 17) as i32,
            );
            imgproc::rectangle(
                &mut scene,
                r,
                Scalar::new(grey, 255.0 - grey, grey / 2.0, 0.0),
                -1,
                imgproc::LINE_8,
                0,
            )
            .unwrap();
        }
        Mat::roi(&scene, Rect::new(x, y, 320, 240))
            .unwrap()
            .try_clone()
            .unwrap()
    }

    #[test]
    fn a_panning_camera_is_measured_as_the_scene_shifting_the_other_way() {
        let mut m = CameraMotion::new(MotionConfig::default());
        assert_eq!(
            m.shift(&view(60, 40)).unwrap(),
            None,
            "nothing to compare the first frame with"
        );
        let s = m
            .shift(&view(72, 33))
            .unwrap()
            .expect("a textured scene gives a trusted shift");
        assert!(
            (s.dx + 12.0).abs() <= 1.0 && (s.dy - 7.0).abs() <= 1.0,
            "{s:?}"
        );
        assert!(s.response >= MotionConfig::default().min_response, "{s:?}");
        // The next frame is compared with the last one, not the first.
        let s = m.shift(&view(72, 33)).unwrap().expect("trusted");
        assert!(s.dx.abs() <= 0.5 && s.dy.abs() <= 0.5, "{s:?}");
    }

    #[test]
    fn a_featureless_frame_gives_no_shift() {
        let flat =
            Mat::new_rows_cols_with_default(240, 320, core::CV_8UC3, Scalar::all(120.0)).unwrap();
        let mut noisy = flat.clone();
        core::randn(&mut noisy, &Scalar::all(120.0), &Scalar::all(3.0)).unwrap();
        for (next, why) in [
            (&noisy, "sensor noise on a flat sea is no motion"),
            (&flat, "two flat frames: nothing to go by"),
        ] {
            let mut m = CameraMotion::new(MotionConfig::default());
            assert_eq!(m.shift(&flat).unwrap(), None);
            assert_eq!(m.shift(next).unwrap(), None, "{why}");
        }
    }

    #[test]
    fn a_new_frame_size_starts_again() {
        let mut m = CameraMotion::new(MotionConfig::default());
        m.shift(&view(60, 40)).unwrap();
        let mut small = Mat::default();
        imgproc::resize(
            &view(60, 40),
            &mut small,
            Size::new(160, 120),
            0.0,
            0.0,
            imgproc::INTER_AREA,
        )
        .unwrap();
        assert_eq!(m.shift(&small).unwrap(), None);
        assert!(
            m.shift(&small).unwrap().is_some(),
            "the new size is compared with itself"
        );
        m.reset();
        assert_eq!(m.shift(&small).unwrap(), None);
    }
}
