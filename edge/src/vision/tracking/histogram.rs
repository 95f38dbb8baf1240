//! Colour histograms for the CamShift trackers: HSV conversion of a region, the
//! low-saturation/low-value mask, hue and hue-saturation histograms, back-projection
//! and Bhattacharyya similarity. Buffers are kept and reused between frames.

use opencv::core::{self, Mat, Rect, Scalar, Vector};
use opencv::imgproc;
use opencv::prelude::*;

/// Hue bins of the 2-D model (OpenCV hue is 0..180).
pub const HUE_BINS: i32 = 16;
/// Saturation bins of the 2-D model.
pub const SAT_BINS: i32 = 16;

/// Reused per-frame buffers: the HSV image of the searched region (inside the
/// `Vector` that `calc_hist`/`calc_back_project` take, so it is never cloned), its
/// colour mask and the back-projection.
#[derive(Debug)]
pub struct Buffers {
    pub images: Vector<Mat>,
    pub mask: Mat,
    pub backproj: Mat,
    /// The region of the frame the buffers hold, frame pixels.
    pub region: Rect,
}

impl Buffers {
    pub fn new() -> Self {
        Self {
            images: Vector::new(),
            mask: Mat::default(),
            backproj: Mat::default(),
            region: Rect::default(),
        }
    }

    /// Converts `region` of a BGR image to HSV and computes the mask of pixels with
    /// saturation >= `s_min` and value >= `v_min` (grey water, white foam and glare,
    /// and dark pixels carry no reliable hue).
    pub fn load(&mut self, bgr: &Mat, region: Rect, s_min: f64, v_min: f64) -> opencv::Result<()> {
        let roi = Mat::roi(bgr, region)?;
        let mut hsv = if self.images.is_empty() {
            Mat::default()
        } else {
            self.images.get(0)?
        };
        imgproc::cvt_color(&roi, &mut hsv, imgproc::COLOR_BGR2HSV, 0)?;
        if self.images.is_empty() {
            self.images.push(hsv);
        } else {
            self.images.set(0, hsv)?;
        }
        let hsv = self.images.get(0)?;
        core::in_range(
            &hsv,
            &Scalar::new(0.0, s_min, v_min, 0.0),
            &Scalar::new(180.0, 256.0, 256.0, 0.0),
            &mut self.mask,
        )?;
        self.region = region;
        Ok(())
    }

    /// The HSV image of the region.
    pub fn hsv(&self) -> opencv::Result<Mat> {
        self.images.get(0)
    }

    /// Back-projects `hist` (over `channels`) into `self.backproj`, masked.
    pub fn back_project(
        &mut self,
        hist: &Mat,
        channels: &[i32],
        ranges: &[f32],
    ) -> opencv::Result<()> {
        let mut bp = Mat::default();
        imgproc::calc_back_project(
            &self.images,
            &Vector::from_slice(channels),
            hist,
            &mut bp,
            &Vector::from_slice(ranges),
            1.0,
        )?;
        core::bitwise_and(&bp, &self.mask, &mut self.backproj, &core::no_array())?;
        Ok(())
    }

    /// A histogram of the pixels of `local` (region coordinates) under the mask.
    pub fn histogram(
        &self,
        local: Rect,
        channels: &[i32],
        bins: &[i32],
        ranges: &[f32],
    ) -> opencv::Result<Mat> {
        let hsv = self.images.get(0)?;
        let roi = Mat::roi(&hsv, local)?;
        let mask = Mat::roi(&self.mask, local)?;
        let mut images = Vector::<Mat>::new();
        images.push(roi.try_clone()?);
        let mut hist = Mat::default();
        imgproc::calc_hist(
            &images,
            &Vector::from_slice(channels),
            &mask,
            &mut hist,
            &Vector::from_slice(bins),
            &Vector::from_slice(ranges),
            false,
        )?;
        Ok(hist)
    }
}

impl Default for Buffers {
    fn default() -> Self {
        Self::new()
    }
}

/// `1 - Bhattacharyya distance` between two histograms (1 same, 0 disjoint);
/// 0 when either is empty.
pub fn similarity(a: &Mat, b: &Mat) -> opencv::Result<f64> {
    let (sa, sb) = (core::sum_elems(a)?[0], core::sum_elems(b)?[0]);
    if sa <= 0.0 || sb <= 0.0 {
        return Ok(0.0);
    }
    let d = imgproc::compare_hist(a, b, imgproc::HISTCMP_BHATTACHARYYA)?;
    Ok((1.0 - d).clamp(0.0, 1.0))
}

/// The central `fraction` of a rectangle (the target's inner region: its border
/// pixels are mostly background).
pub fn inner(rect: Rect, fraction: f32) -> Rect {
    let w = ((rect.width as f32 * fraction).round() as i32).max(1);
    let h = ((rect.height as f32 * fraction).round() as i32).max(1);
    Rect::new(
        rect.x + (rect.width - w) / 2,
        rect.y + (rect.height - h) / 2,
        w,
        h,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::CV_8UC3;

    #[test]
    fn back_projection_lights_up_the_model_colour_and_masks_grey() {
        // left half orange, right half grey
        let mut img =
            Mat::new_rows_cols_with_default(20, 40, CV_8UC3, Scalar::new(128.0, 128.0, 128.0, 0.0))
                .unwrap();
        imgproc::rectangle(
            &mut img,
            Rect::new(0, 0, 20, 20),
            Scalar::new(20.0, 95.0, 250.0, 0.0),
            -1,
            8,
            0,
        )
        .unwrap();
        let mut b = Buffers::new();
        b.load(&img, Rect::new(0, 0, 40, 20), 40.0, 30.0).unwrap();
        let mut hist = b
            .histogram(
                Rect::new(2, 2, 10, 10),
                &[0, 1],
                &[HUE_BINS, SAT_BINS],
                &[0.0, 180.0, 0.0, 256.0],
            )
            .unwrap();
        let mut norm = Mat::default();
        core::normalize(
            &hist,
            &mut norm,
            0.0,
            255.0,
            core::NORM_MINMAX,
            -1,
            &core::no_array(),
        )
        .unwrap();
        hist = norm;
        b.back_project(&hist, &[0, 1], &[0.0, 180.0, 0.0, 256.0])
            .unwrap();
        assert_eq!(*b.backproj.at_2d::<u8>(10, 5).unwrap(), 255);
        assert_eq!(
            *b.backproj.at_2d::<u8>(10, 30).unwrap(),
            0,
            "grey is masked"
        );
        let other = b
            .histogram(
                Rect::new(25, 2, 10, 10),
                &[0, 1],
                &[HUE_BINS, SAT_BINS],
                &[0.0, 180.0, 0.0, 256.0],
            )
            .unwrap();
        assert_eq!(
            similarity(&hist, &other).unwrap(),
            0.0,
            "an all-masked histogram is empty"
        );
        let same = b
            .histogram(
                Rect::new(5, 5, 10, 10),
                &[0, 1],
                &[HUE_BINS, SAT_BINS],
                &[0.0, 180.0, 0.0, 256.0],
            )
            .unwrap();
        assert!(similarity(&hist, &same).unwrap() > 0.99);
    }

    #[test]
    fn inner_region_is_centred() {
        assert_eq!(
            inner(Rect::new(10, 10, 100, 50), 0.5),
            Rect::new(35, 22, 50, 25)
        );
    }
}
