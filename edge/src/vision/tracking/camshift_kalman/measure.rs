//! Measuring a window: the predicted box and search region, colour blobs for
//! re-acquisition, the target's depth, look-alikes near it, and one window's scores.

use opencv::core::{self, CV_32F, Mat, Rect};
use opencv::imgproc;
use opencv::prelude::*;
use opencv::video;

use super::{CamShiftKalman, DEPTH_PERCENTILE, DISTRACTOR_MEMORY_FRAMES, MAX_CANDIDATES};
use crate::vision::frame::Frame;
use crate::vision::geometry::BBox;
use crate::vision::tracking::camshift::criteria;
use crate::vision::tracking::histogram::{HUE_BINS, SAT_BINS, inner, similarity};
use crate::vision::tracking::{TrackError, TrackerState};

impl CamShiftKalman {
    /// Whether a look-alike was seen near the target within the last half second.
    pub(super) fn distractor_near(&self) -> bool {
        self.distractor_age <= DISTRACTOR_MEMORY_FRAMES
    }

    /// Whether the loaded region holds a blob of the target's colour, at least a
    /// third of its size, apart from the predicted box.
    pub(super) fn look_alike_near(&self, predicted: &BBox) -> Result<bool, TrackError> {
        let region = self.buffers.region;
        let (pcx, pcy) = predicted.center();
        let reach = 0.75 * predicted.width.max(predicted.height);
        let min_area = (predicted.area() / 3.0) as i32;
        Ok(self.blob_areas(predicted)?.into_iter().any(|(area, r)| {
            let (cx, cy) = BBox::from(r).center();
            let d = (cx + region.x as f32 - pcx).hypot(cy + region.y as f32 - pcy);
            area >= min_area && d > reach
        }))
    }

    pub(super) fn predicted_box(&self) -> BBox {
        let Some(kf) = &self.kalman else {
            return BBox::default();
        };
        let (cx, cy) = kf.center();
        let (w, h) = kf.size();
        BBox::from_center(
            cx as f32,
            cy as f32,
            (w as f32).max(4.0),
            (h as f32).max(4.0),
        )
    }

    /// The region to search this frame.
    pub(super) fn search_region(&self, predicted: &BBox) -> Rect {
        let (w, h) = self.frame_size;
        let full = Rect::new(0, 0, w, h);
        if !self.config.parts.region_search || self.state == TrackerState::Lost {
            return full;
        }
        let sigma = self.kalman.as_ref().map_or(0.0, |k| k.center_sigma()) as f32;
        let region = BBox::from_center(
            predicted.center().0,
            predicted.center().1,
            predicted.width * self.config.search_scale + 6.0 * sigma,
            predicted.height * self.config.search_scale + 6.0 * sigma,
        );
        match region.to_rect_clipped(w, h) {
            // A region squeezed against the border (the prediction left the image)
            // cannot hold the target when it comes back: search everything.
            Some(r)
                if r.width >= 8
                    && r.height >= 8
                    && BBox::from(r).area() >= 0.25 * region.area() =>
            {
                r
            }
            _ => full,
        }
    }

    /// Depth (mm) of what is in `rect` (the [`DEPTH_PERCENTILE`]th percentile of its
    /// valid pixels), if the frame has depth.
    pub(super) fn target_depth(frame: &Frame, rect: Rect) -> Result<Option<f32>, TrackError> {
        let Some(depth) = &frame.depth else {
            return Ok(None);
        };
        let roi = Mat::roi(depth, rect)?;
        let mut values: Vec<u16> = Vec::with_capacity((rect.width * rect.height) as usize);
        for y in 0..roi.rows() {
            values.extend(roi.at_row::<u16>(y)?.iter().copied().filter(|&d| d > 0));
        }
        if values.len() < 4 {
            return Ok(None);
        }
        let at = values.len() * DEPTH_PERCENTILE / 100;
        let (_, m, _) = values.select_nth_unstable(at);
        Ok(Some(f32::from(*m)))
    }

    /// Candidate seed windows (region coordinates) for re-acquisition: the densest
    /// colour blobs of the back-projection (smoothed over half the target's size, so
    /// a target split by white stripes or glare is one blob), sized like the prediction.
    pub(super) fn blobs(&self, predicted: &BBox) -> Result<Vec<Rect>, TrackError> {
        Ok(self
            .blob_areas(predicted)?
            .into_iter()
            .map(|(_, r)| r)
            .collect())
    }

    /// As [`Self::blobs`], with each blob's area in pixels.
    pub(super) fn blob_areas(&self, predicted: &BBox) -> Result<Vec<(i32, Rect)>, TrackError> {
        let bp = &self.buffers.backproj;
        let model = self.model.as_ref().ok_or(TrackError::NotInitialised)?;
        let k = |v: f32| ((v / 2.0).round() as i32).max(3);
        let mut density = Mat::default();
        imgproc::blur_def(
            bp,
            &mut density,
            core::Size::new(k(predicted.width), k(predicted.height)),
        )?;
        let mut binary = Mat::default();
        imgproc::threshold(
            &density,
            &mut binary,
            0.3 * model.mass * 255.0,
            255.0,
            imgproc::THRESH_BINARY,
        )?;
        let (mut labels, mut stats, mut centroids) =
            (Mat::default(), Mat::default(), Mat::default());
        let n = imgproc::connected_components_with_stats(
            &binary,
            &mut labels,
            &mut stats,
            &mut centroids,
            8,
            core::CV_32S,
        )?;
        let mut found: Vec<(i32, Rect)> = Vec::new();
        for i in 1..n {
            let area = *stats.at_2d::<i32>(i, imgproc::CC_STAT_AREA)?;
            if area < 4 {
                continue;
            }
            let cx = *centroids.at_2d::<f64>(i, 0)? as f32;
            let cy = *centroids.at_2d::<f64>(i, 1)? as f32;
            let b = BBox::from_center(cx, cy, predicted.width, predicted.height);
            if let Some(r) = b.to_rect_clipped(bp.cols(), bp.rows()) {
                found.push((area, r));
            }
        }
        found.sort_by_key(|b| std::cmp::Reverse(b.0));
        found.truncate(MAX_CANDIDATES);
        Ok(found)
    }

    /// Runs CamShift from `seed` (region coordinates) and scores the result.
    pub(super) fn measure(
        &self,
        seed: Rect,
        predicted: &BBox,
        frame: &Frame,
    ) -> Result<Option<Candidate>, TrackError> {
        let cfg = self.config;
        let region = self.buffers.region;
        let bp = &self.buffers.backproj;
        let mut window = seed;
        video::cam_shift(bp, &mut window, criteria()?)?;
        if window.width < 2 || window.height < 2 {
            return Ok(None);
        }
        let (raw_cx, raw_cy) = BBox::from(window).center();
        let (mut w, mut h) = (
            window.width as f32 * self.size_scale.0,
            window.height as f32 * self.size_scale.1,
        );
        let mut merged = false;
        let mut center = (raw_cx, raw_cy);
        if cfg.parts.growth_bound && self.state == TrackerState::Locked {
            merged = w * h > cfg.merge_area * predicted.area();
            let g = cfg.max_growth;
            w = w.clamp(predicted.width / g, predicted.width * g);
            h = h.clamp(predicted.height / g, predicted.height * g);
            // ... and its shape changes slowly: a window stretching onto a neighbour
            // of the target's colour keeps its area but not its new aspect.
            let a = cfg.max_aspect_change;
            let predicted_aspect = predicted.width / predicted.height.max(1.0);
            let aspect = (w / h.max(1.0)).clamp(predicted_aspect / a, predicted_aspect * a);
            let area = w * h;
            (w, h) = ((area * aspect).sqrt(), (area / aspect).sqrt());
            if merged {
                // Re-find the centre with a window that cannot grow.
                let mut fixed = BBox::from_center(
                    predicted.center().0 - region.x as f32,
                    predicted.center().1 - region.y as f32,
                    w,
                    h,
                )
                .to_rect_clipped(bp.cols(), bp.rows())
                .unwrap_or(seed);
                video::mean_shift(bp, &mut fixed, criteria()?)?;
                center = BBox::from(fixed).center();
            }
        }
        let local = BBox::from_center(center.0, center.1, w, h);
        let Some(local_rect) = local.to_rect_clipped(bp.cols(), bp.rows()) else {
            return Ok(None);
        };
        let core_rect = inner(local_rect, cfg.inner_fraction);
        let model = self.model.as_ref().ok_or(TrackError::NotInitialised)?;
        let mass =
            core::mean(&Mat::roi(bp, core_rect)?, &core::no_array())?[0] / 255.0 / model.mass;
        let hist = self.buffers.histogram(
            core_rect,
            &model.space.channels(),
            &[HUE_BINS, SAT_BINS],
            &model.space.ranges(),
        )?;
        let mut own = Mat::default();
        core::multiply(&hist, &model.bins, &mut own, 1.0, CV_32F)?;
        // Bhattacharyya over the target's colours, times the share of the window's
        // coloured pixels that are target colours at all.
        let (all_px, own_px) = (core::sum_elems(&hist)?[0], core::sum_elems(&own)?[0]);
        let coverage = if all_px > 0.0 { own_px / all_px } else { 0.0 };
        let similarity = similarity(&own, &model.target)? * coverage.sqrt();
        let global = BBox::new(local.x + region.x as f32, local.y + region.y as f32, w, h);
        let core_global = Rect::new(
            core_rect.x + region.x,
            core_rect.y + region.y,
            core_rect.width,
            core_rect.height,
        );
        let depth_mm = if cfg.parts.depth {
            Self::target_depth(frame, core_global)?
        } else {
            None
        };
        Ok(Some(Candidate {
            bbox: global,
            mass,
            similarity,
            merged,
            depth_mm,
        }))
    }
}

/// One measured window and its scores.
#[derive(Debug, Clone, Copy)]
pub(super) struct Candidate {
    pub(super) bbox: BBox,
    /// Back-projection mass relative to the initial one.
    pub(super) mass: f64,
    pub(super) similarity: f64,
    pub(super) merged: bool,
    pub(super) depth_mm: Option<f32>,
}
