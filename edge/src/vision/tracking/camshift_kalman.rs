//! Ours (`camshift-kalman`): CamShift seeded by a Kalman prediction, with a
//! background-weighted colour model over a colour space chosen per target, a
//! correlation filter as a second, shape-aware cue measured into the same Kalman
//! filter, distractor awareness, a bound on window growth, occlusion detection,
//! coasting, re-acquisition and loss. `docs/tracking.md` explains each part and
//! measures what it buys (the switches in [`Parts`] drive that ablation).
//!
//! One update:
//! 1. predict the box with the Kalman filter ([`super::kalman`]), and correct its
//!    centre with the correlation peak there ([`super::correlation`]);
//! 2. convert only a search region around the prediction to HSV and back-project the
//!    model there (the whole frame when lost or when the prediction left the image);
//! 3. run `cv::CamShift` from the predicted window (locked) or from the best colour
//!    blob in the region (coasting or lost: re-acquisition);
//! 4. bound the window's size to the prediction; a window that grew far past the
//!    bound has merged with something of the same colour and is not trusted;
//! 5. check the window: back-projection mass against the initial one, Bhattacharyya
//!    similarity of its histogram to the model, the Kalman gate on its centre, and,
//!    when the frame has depth, whether something nearer than the target covers it;
//! 6. the correlation peak is withdrawn when the colour window merged with a
//!    look-alike seen near the target, or something nearer covers it;
//! 7. accepted (either cue): Kalman update, `Locked`, and on a confident frame the
//!    correlation filter learns. Refused: coast on the prediction (`Coasting`), and
//!    after `lost_after_us` report `Lost`.

use opencv::core::{self, CV_32F, Mat, Rect, Scalar};
use opencv::imgproc;
use opencv::prelude::*;
use opencv::video;

use super::camshift::criteria;
use super::correlation::{CfConfig, CfResult, CorrelationFilter};
use super::histogram::{
    Buffers, ColourSpace, HUE_BINS, SAT_BINS, inner, similarity, variance_ratio,
};
use super::kalman::{BoxKalman, KalmanNoise, Measurement};
use super::{Estimate, TrackError, TrackState, Tracker, init_rect};
use crate::vision::frame::Frame;
use crate::vision::geometry::BBox;

/// Colour blobs tried per frame while re-acquiring.
const MAX_CANDIDATES: usize = 6;
/// A look-alike seen near the target is remembered this many frames.
const DISTRACTOR_MEMORY_FRAMES: u32 = 15;
/// Depth of the target: this percentile of the valid depths in its inner box (the
/// target stands in front of the sea, so its pixels are the nearer ones).
const DEPTH_PERCENTILE: usize = 30;

/// Which parts of the tracker are on. All on is `camshift-kalman`; the ablation in
/// `docs/tracking.md` turns them off one at a time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Parts {
    /// Seed CamShift's window with the Kalman prediction (off: the last window).
    pub kalman_seed: bool,
    /// Down-weight colours common in the ring around the initial box.
    pub background_weighting: bool,
    /// Bound the window's growth relative to the prediction.
    pub growth_bound: bool,
    /// Detect occlusion and coast on the prediction (off: always measure).
    pub occlusion: bool,
    /// Search for the target again while coasting or lost (off: wait at the prediction).
    pub reacquisition: bool,
    /// Use the aligned depth image, when the frame has one, to see occluders.
    pub depth: bool,
    /// Process only a region around the prediction (off: the whole frame).
    pub region_search: bool,
    /// The second, shape-aware cue: a correlation filter on gradient cells, its
    /// peak measured into the Kalman filter before CamShift runs.
    pub correlation: bool,
    /// Choose the colour feature per target (off: hue-saturation for every target).
    pub feature_selection: bool,
    /// Learn the correlation filter only on confident frames (off: every frame
    /// with a box, as KCF does).
    pub confident_updates: bool,
}

impl Default for Parts {
    fn default() -> Self {
        Self {
            kalman_seed: true,
            background_weighting: true,
            growth_bound: true,
            occlusion: true,
            reacquisition: true,
            depth: true,
            region_search: true,
            correlation: true,
            feature_selection: true,
            confident_updates: true,
        }
    }
}

/// Parameters of `camshift-kalman`, with the defaults the evaluation uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Config {
    pub parts: Parts,
    pub noise: KalmanNoise,
    /// Nominal frame period, microseconds: turns timestamps into Kalman steps.
    pub frame_period_us: u64,
    /// Report `Lost` after coasting this long, microseconds.
    pub lost_after_us: u64,
    /// Lower bounds of saturation and value for a pixel to count (0..255); lowered
    /// automatically for a target that is itself pale (fog, dusk).
    pub s_min: f64,
    pub v_min: f64,
    /// The central fraction of the box the model is built from.
    pub inner_fraction: f32,
    /// The background ring extends the box by this factor (per side length).
    pub background_scale: f32,
    /// The searched region is the predicted box times this, plus 3 sigma of the
    /// predicted centre.
    pub search_scale: f32,
    /// Largest factor by which the window's width or height may differ from the
    /// prediction in one frame.
    pub max_growth: f32,
    /// A raw window larger than `merge_area` times the predicted area has merged with
    /// a same-coloured neighbour: not trusted.
    pub merge_area: f32,
    /// Occlusion: the window's back-projection mass below this fraction of the initial
    /// mass, or its similarity to the model below `min_similarity`.
    pub min_mass_ratio: f64,
    pub min_similarity: f64,
    /// Re-acquisition needs a better match than tracking does.
    pub reacquire_similarity: f64,
    /// Squared Mahalanobis distance beyond which a measured centre is refused
    /// (chi-square, 2 degrees of freedom: 13.8 is the 99.9 % quantile).
    pub gate: f64,
    /// Depth: something nearer than `1 - depth_margin` of the target's depth covers it.
    pub depth_margin: f32,
    /// Each coasting frame multiplies the velocity by this (a blind prediction
    /// should not run away).
    pub coast_damping: f64,
    /// The correlation filter's own parameters.
    pub cf: CfConfig,
    /// A correlation peak is a measurement when its peak-to-sidelobe ratio is at
    /// least this while locked, `cf_reacquire_psr` while coasting.
    pub cf_min_psr: f32,
    pub cf_reacquire_psr: f32,
    /// The filter learns the frame when its peak is at least this clear.
    pub cf_learn_psr: f32,
    /// At this ratio the peak's noise is the configured centre noise; a weaker
    /// peak is noisier by the square of the ratio.
    pub cf_noise_psr: f32,
    /// When the correlation filter has placed the centre, CamShift's centre counts
    /// this many times its configured noise (its size as configured).
    pub colour_center_scale: f64,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            parts: Parts::default(),
            noise: KalmanNoise::default(),
            frame_period_us: 33_333,
            lost_after_us: 3_000_000,
            s_min: 50.0,
            v_min: 40.0,
            inner_fraction: 0.8,
            background_scale: 2.0,
            search_scale: 2.5,
            max_growth: 1.15,
            merge_area: 1.7,
            min_mass_ratio: 0.35,
            min_similarity: 0.3,
            reacquire_similarity: 0.4,
            gate: 13.8,
            depth_margin: 0.07,
            coast_damping: 0.8,
            cf: CfConfig::default(),
            cf_min_psr: 4.0,
            cf_reacquire_psr: 7.0,
            cf_learn_psr: 6.0,
            cf_noise_psr: 8.0,
            colour_center_scale: 4.0,
        }
    }
}

/// The colour model built at init.
#[derive(Debug)]
struct Model {
    /// The colour feature chosen for this target.
    space: ColourSpace,
    /// Back-projection table: P(target | colour) scaled to 0..255 (float hist).
    lookup: Mat,
    /// The target's own histogram restricted to its own colours (bins the lookup
    /// keeps), for the Bhattacharyya similarity: water seen through or around the
    /// target changes with the sea and must not make the target look different.
    target: Mat,
    /// 1 for the target's colour bins, 0 elsewhere (float, the histogram's shape).
    bins: Mat,
    s_min: f64,
    v_min: f64,
    /// Mean back-projection (0..1) over the inner box at init.
    mass: f64,
}

/// The `camshift-kalman` tracker.
#[derive(Debug)]
pub struct CamShiftKalman {
    config: Config,
    model: Option<Model>,
    kalman: Option<BoxKalman>,
    state: TrackState,
    frame_size: (i32, i32),
    last_us: u64,
    coasting_since_us: Option<u64>,
    /// The last accepted window (the seed when `kalman_seed` is off).
    last_window: Rect,
    /// Median depth of the target, mm, when known.
    depth_mm: Option<f32>,
    /// Ratio of the initial box to CamShift's window on the initial frame (width,
    /// height): CamShift's size is biased by the target's shape; this removes the bias.
    size_scale: (f32, f32),
    buffers: Buffers,
    cf: Option<CorrelationFilter>,
    /// Frames since a look-alike was last seen near the target.
    distractor_age: u32,
}

impl CamShiftKalman {
    pub fn new(config: Config) -> Self {
        Self {
            config,
            model: None,
            kalman: None,
            state: TrackState::Lost,
            frame_size: (0, 0),
            last_us: 0,
            coasting_since_us: None,
            last_window: Rect::default(),
            depth_mm: None,
            size_scale: (1.0, 1.0),
            buffers: Buffers::new(),
            cf: None,
            distractor_age: u32::MAX,
        }
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    fn build_model(&mut self, frame: &Frame, rect: Rect) -> Result<Model, TrackError> {
        let cfg = self.config;
        let (w, h) = self.frame_size;
        let bg = BBox::from(rect)
            .scaled(cfg.background_scale)
            .to_rect_clipped(w, h)
            .unwrap_or(rect);
        let core_rect = inner(rect, cfg.inner_fraction);
        // A pale target (fog, dusk) would be masked away entirely by fixed bounds:
        // lower them to half the saturation and value of its most colourful quarter.
        self.buffers.load(&frame.color, bg, 0.0, 0.0)?;
        let local = |r: Rect| Rect::new(r.x - bg.x, r.y - bg.y, r.width, r.height);
        let hsv = self.buffers.hsv()?;
        let (s_med, v_med) = upper_quartile_sv(&Mat::roi(&hsv, local(core_rect))?)?;
        let s_min = cfg.s_min.min(0.5 * s_med).max(12.0);
        let v_min = cfg.v_min.min(0.5 * v_med).max(12.0);
        // Feature selection: the colour space whose target and background histograms
        // separate best (variance ratio of their log-likelihood ratio), pixels the
        // hue mask drops counted in a bin of their own (a pale target on a pale sea
        // is all "masked" and so not separated by hue).
        let spaces: &[ColourSpace] = if cfg.parts.feature_selection {
            &ColourSpace::ALL
        } else {
            &[ColourSpace::HueSat]
        };
        let areas = (
            f64::from(core_rect.area()),
            f64::from(bg.area() - rect.area()),
        );
        let mut best: Option<(f64, ColourSpace)> = None;
        for &space in spaces {
            self.buffers
                .load_in(&frame.color, bg, space, s_min, v_min)?;
            let (target, background) =
                self.target_and_background(space, local(core_rect), local(rect), local(bg))?;
            // A space that masks (nearly) all of the target has nothing to model.
            if core::sum_elems(&target)?[0] < 0.1 * areas.0 && spaces.len() > 1 {
                continue;
            }
            let p = with_masked_bin(&target, areas.0)?;
            let q = with_masked_bin(&background, areas.1)?;
            let vr = variance_ratio(&p, &q);
            tracing::trace!(space = space.name(), variance_ratio = vr, "colour feature");
            if best.is_none_or(|(b, _)| vr > b) {
                best = Some((vr, space));
            }
        }
        let space = best.map_or(ColourSpace::HueSat, |(_, s)| s);
        self.buffers
            .load_in(&frame.color, bg, space, s_min, v_min)?;
        let (target, background) =
            self.target_and_background(space, local(core_rect), local(rect), local(bg))?;
        let target_sum = core::sum_elems(&target)?[0];
        if target_sum <= 0.0 {
            return Err(TrackError::NoColour);
        }
        let bg_sum = core::sum_elems(&background)?[0];
        let channels = space.channels();
        let ranges = space.ranges();

        // Background-weighted model: the target's histogram times P(target | colour)
        // = q / (q + b) (both normalised to unit mass). Colours the background holds
        // as much as the target are cut; colours rare in the target stay low even
        // where the background has none (sky, glare reflections).
        let mut q = Mat::default();
        target.convert_to(&mut q, CV_32F, 1.0 / target_sum, 0.0)?;
        let mut weighted = Mat::default();
        if cfg.parts.background_weighting && bg_sum > 0.0 {
            let mut b = Mat::default();
            background.convert_to(&mut b, CV_32F, 1.0 / bg_sum, 0.0)?;
            let mut denom = Mat::default();
            core::add(&q, &b, &mut denom, &core::no_array(), -1)?;
            let mut denom_eps = Mat::default();
            core::add(
                &denom,
                &Scalar::all(1e-9),
                &mut denom_eps,
                &core::no_array(),
                -1,
            )?;
            let mut posterior = Mat::default();
            core::divide2(&q, &denom_eps, &mut posterior, 1.0, -1)?;
            // (posterior - 0.5) * 2, clipped at 0
            let mut shifted = Mat::default();
            posterior.convert_to(&mut shifted, CV_32F, 2.0, -1.0)?;
            let mut clipped = Mat::default();
            imgproc::threshold(&shifted, &mut clipped, 0.0, 0.0, imgproc::THRESH_TOZERO)?;
            core::multiply(&q, &clipped, &mut weighted, 1.0, -1)?;
        } else {
            weighted = q;
        }
        let mut lookup = Mat::default();
        core::normalize(
            &weighted,
            &mut lookup,
            0.0,
            255.0,
            core::NORM_MINMAX,
            -1,
            &core::no_array(),
        )?;
        // Reference mass over the inner box.
        self.buffers.back_project(&lookup, &channels, &ranges)?;
        let mass = core::mean(
            &Mat::roi(&self.buffers.backproj, local(core_rect))?,
            &core::no_array(),
        )?[0]
            / 255.0;
        if mass <= 0.0 {
            return Err(TrackError::NoColour);
        }
        let mut window = local(rect);
        video::cam_shift(&self.buffers.backproj, &mut window, criteria()?)?;
        self.size_scale = if window.width >= 2 && window.height >= 2 {
            (
                (rect.width as f32 / window.width as f32).clamp(0.5, 2.0),
                (rect.height as f32 / window.height as f32).clamp(0.5, 2.0),
            )
        } else {
            (1.0, 1.0)
        };
        let mut bins = Mat::default();
        imgproc::threshold(&lookup, &mut bins, 0.0, 1.0, imgproc::THRESH_BINARY)?;
        let mut own = Mat::default();
        core::multiply(&target, &bins, &mut own, 1.0, CV_32F)?;
        Ok(Model {
            space,
            lookup,
            target: own,
            bins,
            s_min,
            v_min,
            mass,
        })
    }

    /// The target's histogram over `core` and the background's over the ring
    /// between `rect` and `bg` (all region coordinates of the loaded buffers).
    fn target_and_background(
        &self,
        space: ColourSpace,
        core: Rect,
        rect: Rect,
        bg: Rect,
    ) -> Result<(Mat, Mat), TrackError> {
        let (ch, r) = (space.channels(), space.ranges());
        let bins = [HUE_BINS, SAT_BINS];
        let target = self.buffers.histogram(core, &ch, &bins, &r)?;
        let whole = self.buffers.histogram(bg, &ch, &bins, &r)?;
        let box_hist = self.buffers.histogram(rect, &ch, &bins, &r)?;
        let mut background = Mat::default();
        core::subtract(&whole, &box_hist, &mut background, &core::no_array(), -1)?;
        Ok((target, background))
    }

    /// Whether a look-alike was seen near the target within the last half second.
    fn distractor_near(&self) -> bool {
        self.distractor_age <= DISTRACTOR_MEMORY_FRAMES
    }

    /// Whether the loaded region holds a blob of the target's colour, at least a
    /// third of its size, apart from the predicted box.
    fn look_alike_near(&self, predicted: &BBox) -> Result<bool, TrackError> {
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

    /// Back-projection mass (relative to the initial one) of the inner box of a
    /// target of `size` centred at `center` (image pixels), from the loaded region.
    fn colour_support(&self, center: (f32, f32), size: &BBox) -> Result<f64, TrackError> {
        let model = self.model.as_ref().ok_or(TrackError::NotInitialised)?;
        let region = self.buffers.region;
        let bp = &self.buffers.backproj;
        let local = BBox::from_center(
            center.0 - region.x as f32,
            center.1 - region.y as f32,
            size.width,
            size.height,
        );
        let Some(rect) = local.to_rect_clipped(bp.cols(), bp.rows()) else {
            return Ok(0.0);
        };
        let core_rect = inner(rect, self.config.inner_fraction);
        Ok(core::mean(&Mat::roi(bp, core_rect)?, &core::no_array())?[0] / 255.0 / model.mass)
    }

    /// The colour feature chosen at init (`None` before init).
    pub fn colour_space(&self) -> Option<ColourSpace> {
        self.model.as_ref().map(|m| m.space)
    }

    fn predicted_box(&self) -> BBox {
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
    fn search_region(&self, predicted: &BBox) -> Rect {
        let (w, h) = self.frame_size;
        let full = Rect::new(0, 0, w, h);
        if !self.config.parts.region_search || self.state == TrackState::Lost {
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
    fn target_depth(frame: &Frame, rect: Rect) -> Result<Option<f32>, TrackError> {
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
    fn blobs(&self, predicted: &BBox) -> Result<Vec<Rect>, TrackError> {
        Ok(self
            .blob_areas(predicted)?
            .into_iter()
            .map(|(_, r)| r)
            .collect())
    }

    /// As [`Self::blobs`], with each blob's area in pixels.
    fn blob_areas(&self, predicted: &BBox) -> Result<Vec<(i32, Rect)>, TrackError> {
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
    fn measure(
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
        if cfg.parts.growth_bound && self.state == TrackState::Locked {
            merged = w * h > cfg.merge_area * predicted.area();
            let g = cfg.max_growth;
            w = w.clamp(predicted.width / g, predicted.width * g);
            h = h.clamp(predicted.height / g, predicted.height * g);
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
struct Candidate {
    bbox: BBox,
    /// Back-projection mass relative to the initial one.
    mass: f64,
    similarity: f64,
    merged: bool,
    depth_mm: Option<f32>,
}

/// A histogram's bins with one more: the pixels of `area` it does not hold (the
/// hue mask dropped them).
fn with_masked_bin(hist: &Mat, area: f64) -> Result<Vec<f32>, TrackError> {
    let mut v: Vec<f32> = Vec::with_capacity(hist.total() + 1);
    for r in 0..hist.rows() {
        v.extend_from_slice(hist.at_row::<f32>(r)?);
    }
    let held: f64 = v.iter().map(|&x| f64::from(x)).sum();
    v.push((area - held).max(0.0) as f32);
    Ok(v)
}

/// The 75th percentiles of saturation and value of an HSV region.
fn upper_quartile_sv(hsv: &impl MatTraitConst) -> Result<(f64, f64), TrackError> {
    let mut s = Vec::new();
    let mut v = Vec::new();
    for y in 0..hsv.rows() {
        for px in hsv.at_row::<core::Vec3b>(y)? {
            s.push(px[1]);
            v.push(px[2]);
        }
    }
    if s.is_empty() {
        return Ok((0.0, 0.0));
    }
    let upper = s.len() * 3 / 4;
    let (_, sm, _) = s.select_nth_unstable(upper);
    let sm = f64::from(*sm);
    let (_, vm, _) = v.select_nth_unstable(upper);
    Ok((sm, f64::from(*vm)))
}

fn measurement(b: &BBox) -> Measurement {
    let (cx, cy) = b.center();
    Measurement::new(
        f64::from(cx),
        f64::from(cy),
        f64::from(b.width),
        f64::from(b.height),
    )
}

impl Tracker for CamShiftKalman {
    fn name(&self) -> &'static str {
        "camshift-kalman"
    }

    fn init(&mut self, frame: &Frame, bbox: BBox) -> Result<(), TrackError> {
        let rect = init_rect(frame, bbox)?;
        self.frame_size = (frame.width(), frame.height());
        self.model = Some(self.build_model(frame, rect)?);
        let clipped = BBox::from(rect);
        self.kalman = Some(BoxKalman::new(measurement(&clipped), self.config.noise));
        self.state = TrackState::Locked;
        self.last_us = frame.captured_at_us;
        self.coasting_since_us = None;
        self.last_window = rect;
        self.depth_mm = Self::target_depth(frame, inner(rect, self.config.inner_fraction))?;
        self.distractor_age = u32::MAX;
        self.cf = if self.config.parts.correlation {
            Some(CorrelationFilter::new(
                self.config.cf,
                &frame.color,
                &clipped,
            )?)
        } else {
            None
        };
        Ok(())
    }

    fn update(&mut self, frame: &Frame) -> Result<Estimate, TrackError> {
        let cfg = self.config;
        let (fw, fh) = self.frame_size;
        let Some(model) = &self.model else {
            return Err(TrackError::NotInitialised);
        };
        if (frame.width(), frame.height()) != (fw, fh) {
            return Err(TrackError::FrameSize {
                width: frame.width(),
                height: frame.height(),
                init_width: fw,
                init_height: fh,
            });
        }
        let (s_min, v_min) = (model.s_min, model.v_min);
        let now = frame.captured_at_us;
        let dt = if now > self.last_us {
            ((now - self.last_us) as f64 / cfg.frame_period_us.max(1) as f64).clamp(0.2, 30.0)
        } else {
            1.0
        };
        self.last_us = now;
        let kf = self.kalman.as_mut().ok_or(TrackError::NotInitialised)?;
        kf.predict(dt);
        if self.state != TrackState::Locked {
            kf.damp_velocity(cfg.coast_damping.powf(dt));
        }
        let predicted = self.predicted_box();

        // The shape cue first: the correlation peak near the prediction corrects the
        // centre, and CamShift then starts from the corrected window.
        let mut cf_hit: Option<CfResult> = None;
        let mut cf_psr = -1.0f32;
        let mut prior: Option<BoxKalman> = None;
        let (pcx, pcy) = predicted.center();
        // Off the image the filter would be matching the repeated border.
        let in_view = (0.0..fw as f32).contains(&pcx) && (0.0..fh as f32).contains(&pcy);
        if let Some(cf) = self.cf.as_ref().filter(|_| in_view) {
            let r = cf.detect(
                &frame.color,
                predicted.center(),
                (predicted.width, predicted.height),
            )?;
            let kf = self.kalman.as_mut().ok_or(TrackError::NotInitialised)?;
            let d2 = kf.center_gate(f64::from(r.center.0), f64::from(r.center.1));
            cf_psr = r.psr;
            let min_psr = if self.state == TrackState::Locked {
                cfg.cf_min_psr
            } else {
                cfg.cf_reacquire_psr
            };
            if r.psr >= min_psr && d2 <= 16.0 * cfg.gate && self.state != TrackState::Lost {
                let scale = (cfg.cf_noise_psr / r.psr).powi(2).clamp(0.25, 16.0);
                prior = Some(kf.clone());
                kf.update_center(
                    f64::from(r.center.0),
                    f64::from(r.center.1),
                    f64::from(scale),
                );
                cf_hit = Some(r);
            }
        }
        let predicted = if cf_hit.is_some() {
            self.predicted_box()
        } else {
            predicted
        };

        let region = self.search_region(&predicted);
        {
            let model = self.model.as_ref().ok_or(TrackError::NotInitialised)?;
            self.buffers
                .load_in(&frame.color, region, model.space, s_min, v_min)?;
            self.buffers.back_project(
                &model.lookup,
                &model.space.channels(),
                &model.space.ranges(),
            )?;
        }

        let to_local = |b: &BBox| {
            BBox::new(
                b.x - region.x as f32,
                b.y - region.y as f32,
                b.width,
                b.height,
            )
            .to_rect_clipped(region.width, region.height)
        };
        // Distractor awareness (after DAT): a look-alike blob of the target's colour
        // near it, apart from it, makes a merged colour window a warning that the
        // correlation filter may be matching the look-alike too.
        if self.state == TrackState::Locked && cfg.parts.correlation {
            let seen = self.look_alike_near(&predicted)?;
            self.distractor_age = if seen {
                0
            } else {
                self.distractor_age.saturating_add(1)
            };
        }
        let mut accepted: Option<Candidate> = None;
        // The colour window says a look-alike overlaps the target, or something
        // nearer covers it: the correlation peak cannot be trusted either.
        let mut colour_veto = false;
        if self.state == TrackState::Locked || !cfg.parts.occlusion || cf_hit.is_some() {
            let seed_box = if cfg.parts.kalman_seed {
                predicted
            } else {
                BBox::from(self.last_window)
            };
            if let Some(seed) = to_local(&seed_box)
                && let Some(c) = self.measure(seed, &predicted, frame)?
            {
                let kf = self.kalman.as_ref().ok_or(TrackError::NotInitialised)?;
                let (cx, cy) = c.bbox.center();
                // A strong colour match outside the gate is a manoeuvre (the target
                // reversed), not a distractor: accept it up to 4x the gate distance.
                let d2 = kf.center_gate(f64::from(cx), f64::from(cy));
                let strong = c.similarity >= cfg.reacquire_similarity + 0.05 && c.mass >= 0.5;
                let gated = d2 > cfg.gate && !(strong && d2 <= 16.0 * cfg.gate);
                let occluded_by_depth = match (c.depth_mm, self.depth_mm) {
                    (Some(d), Some(t)) => d < t * (1.0 - cfg.depth_margin),
                    _ => false,
                };
                let good = c.mass >= cfg.min_mass_ratio
                    && c.similarity >= cfg.min_similarity
                    && !c.merged
                    && !gated
                    && !occluded_by_depth;
                colour_veto = cfg.parts.occlusion
                    && ((c.merged && self.distractor_near()) || occluded_by_depth);
                if good || !cfg.parts.occlusion {
                    accepted = Some(c);
                }
            }
        } else if cfg.parts.reacquisition {
            // Coasting or lost: look for the target among the colour blobs.
            let kf = self.kalman.as_ref().ok_or(TrackError::NotInitialised)?;
            let mut best: Option<(f64, Candidate)> = None;
            for seed in self.blobs(&predicted)? {
                let Some(c) = self.measure(seed, &predicted, frame)? else {
                    continue;
                };
                let size_ratio = (c.bbox.area() / predicted.area().max(1.0)).sqrt();
                if c.similarity < cfg.reacquire_similarity
                    || c.mass < 0.5
                    || !(0.5..=2.0).contains(&size_ratio)
                {
                    continue;
                }
                if let (Some(d), Some(t)) = (c.depth_mm, self.depth_mm)
                    && self.state == TrackState::Coasting
                    && (d - t).abs() > t * cfg.depth_margin
                {
                    continue;
                }
                // Prefer what is near the prediction while coasting; when lost, the best match.
                let (cx, cy) = c.bbox.center();
                let cost = if self.state == TrackState::Coasting {
                    kf.center_gate(f64::from(cx), f64::from(cy)).sqrt() - 10.0 * c.similarity
                } else {
                    -c.similarity
                };
                if best.as_ref().is_none_or(|(b, _)| cost < *b) {
                    best = Some((cost, c));
                }
            }
            accepted = best.map(|(_, c)| c);
        }

        // The correlation peak is a measurement only where the colour model agrees
        // that the target is there (its back-projection mass at the peak's box):
        // a filter that has matched the sea after the target left, or an occluder,
        // must not carry the filter away.
        let mut support = -1.0;
        let mut cf_agrees = false;
        if let Some(r) = cf_hit {
            support = self.colour_support(r.center, &predicted)?;
            cf_agrees = !colour_veto;
            if cfg.parts.occlusion && !cf_agrees {
                cf_hit = None;
                if let Some(p) = prior.take() {
                    self.kalman = Some(p);
                }
            }
        }
        if let Some(c) = &accepted {
            let kf = self.kalman.as_mut().ok_or(TrackError::NotInitialised)?;
            let (cx, cy) = c.bbox.center();
            let far = kf.center_gate(f64::from(cx), f64::from(cy)) > cfg.gate;
            if self.state == TrackState::Locked || !far || cf_hit.is_some() {
                if far {
                    // manoeuvre: let the velocity catch up
                    kf.inflate_velocity(4.0);
                }
                let center_scale = if cf_hit.is_some() {
                    cfg.colour_center_scale
                } else {
                    1.0
                };
                kf.update_scaled(measurement(&c.bbox), center_scale, 1.0);
            } else {
                *kf = BoxKalman::new(measurement(&c.bbox), cfg.noise);
            }
            // Follow the target's depth slowly, and only with consistent readings
            // (an occluder's depth must not become the target's); after a loss,
            // start again from what was found.
            self.depth_mm = match (c.depth_mm, self.depth_mm) {
                (Some(d), _) if self.state == TrackState::Lost => Some(d),
                (Some(d), Some(t)) if (d - t).abs() <= t * cfg.depth_margin => {
                    Some(0.7 * t + 0.3 * d)
                }
                (Some(d), None) => Some(d),
                (_, t) => t,
            };
            if let Some(r) = c.bbox.to_rect_clipped(fw, fh) {
                self.last_window = r;
            }
        }
        // Appearance updates: the correlation filter learns this frame only when
        // it is sure of it (a clear peak, or a strong colour match), so an occluder
        // does not become the target.
        let colour_strong = accepted
            .as_ref()
            .is_some_and(|c| c.similarity >= cfg.reacquire_similarity + 0.05 && c.mass >= 0.5);
        let confident = cf_hit.is_some_and(|r| r.psr >= cfg.cf_learn_psr && cf_agrees)
            || (cf_hit.is_none() && colour_strong);
        let measured = accepted.is_some() || cf_hit.is_some();
        tracing::trace!(
            frame_seq = frame.frame_seq,
            psr = cf_psr,
            support,
            cf = cf_hit.is_some(),
            colour = accepted.is_some(),
            similarity = accepted.map_or(-1.0, |c| c.similarity),
            mass = accepted.map_or(-1.0, |c| c.mass),
            "measured"
        );
        if (confident && measured) || !cfg.parts.confident_updates {
            let bbox = self.predicted_box();
            if let Some(cf) = &mut self.cf {
                cf.learn(
                    &frame.color,
                    bbox.center(),
                    (bbox.width, bbox.height),
                    cfg.cf.learning_rate,
                )?;
            }
        }

        if measured {
            if self.state != TrackState::Locked {
                tracing::debug!(
                    state = "locked",
                    frame_seq = frame.frame_seq,
                    "target re-acquired"
                );
            }
            self.state = TrackState::Locked;
            self.coasting_since_us = None;
            let bbox = self.predicted_box();
            let colour = accepted.map_or(0.0, |c| c.similarity * c.mass.min(1.0));
            let shape = cf_hit.map_or(0.0, |r| f64::from(r.psr / (2.0 * cfg.cf_noise_psr)));
            let confidence = colour.max(shape).min(1.0) as f32;
            Ok(Estimate {
                bbox_in_image: Some(bbox),
                state: TrackState::Locked,
                confidence,
            })
        } else {
            let since = *self.coasting_since_us.get_or_insert(now);
            if self.state == TrackState::Locked {
                tracing::debug!(
                    state = "coasting",
                    frame_seq = frame.frame_seq,
                    "target not measured, coasting"
                );
                self.state = TrackState::Coasting;
            }
            if self.state == TrackState::Lost || now.saturating_sub(since) >= cfg.lost_after_us {
                if self.state != TrackState::Lost {
                    tracing::debug!(state = "lost", frame_seq = frame.frame_seq, "target lost");
                }
                self.state = TrackState::Lost;
                return Ok(Estimate::lost());
            }
            let frames = now.saturating_sub(since) as f32 / cfg.frame_period_us.max(1) as f32;
            let bbox = self.predicted_box();
            Ok(Estimate {
                bbox_in_image: Some(bbox),
                state: TrackState::Coasting,
                confidence: 0.5 * (-frames / 30.0).exp(),
            })
        }
    }
}
