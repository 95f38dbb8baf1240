//! Ours (`camshift-kalman`): CamShift seeded by a Kalman prediction, with a
//! background-weighted colour model over a colour space chosen per target, a
//! correlation filter as a second, shape-aware cue measured into the same Kalman
//! filter, the camera's own motion in the prediction, distractor awareness, a
//! bound on window growth, occlusion detection, coasting, re-acquisition and loss.
//! `docs/tracking.md` explains each part and measures what it buys (the switches
//! in [`Parts`] drive that ablation).
//!
//! One update:
//! 1. add the change of the camera's own motion ([`super::camera_motion`]) to the
//!    velocity, predict the box with the Kalman filter ([`super::kalman`]), and
//!    correct its centre with the correlation peak there ([`super::correlation`]);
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
//!    look-alike seen near the target, unless the peak is clear enough to
//!    re-acquire on (two look-alikes would give it two peaks), or when something
//!    nearer covers it;
//! 7. accepted (either cue): Kalman update, `Locked`, and on a confident frame the
//!    correlation filter learns. Refused: coast on the prediction (`Coasting`), and
//!    after `lost_after_us` report `Lost`.

use opencv::core::{Mat, Rect};

use super::camera_motion::{CameraMotion, MotionConfig};
use super::correlation::{CfConfig, CfResult, CorrelationFilter};
use super::histogram::{Buffers, ColourSpace, inner};
use super::{Estimate, TrackError, Tracker, TrackerKind, TrackerState, init_rect};
use crate::vision::frame::Frame;
use crate::vision::geometry::BBox;
use crate::vision::kalman::tracker::{Measurement, TrackerKalman, TrackerNoise};

mod measure;
mod model;

use measure::Candidate;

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
    /// Bound the window's growth and its change of shape relative to the prediction.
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
    /// Measure the camera's own motion on the whole frame and add its changes to
    /// the predicted velocity (off: the image's motion is the target's).
    pub camera_motion: bool,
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
            camera_motion: true,
        }
    }
}

/// Parameters of `camshift-kalman`, with the defaults the evaluation uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Config {
    pub parts: Parts,
    pub noise: TrackerNoise,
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
    /// Largest factor by which the window's aspect ratio (width over height) may
    /// differ from the prediction's in one frame, its area kept. A colour window
    /// that takes in a same-coloured neighbour stretches towards it.
    pub max_aspect_change: f32,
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
    /// least this while locked, `cf_reacquire_psr` while coasting. A peak at
    /// `cf_reacquire_psr` or above also stands when the colour window merged with a
    /// look-alike (step 6).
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
    /// While a look-alike is near (the distractor memory), CamShift's width and
    /// height count this many times their configured noise: the window may hold
    /// part of the look-alike, so its size says little about the target's.
    pub look_alike_size_scale: f64,
    /// The camera-motion estimate's own parameters.
    pub motion: MotionConfig,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            parts: Parts::default(),
            noise: TrackerNoise::default(),
            frame_period_us: 33_333,
            lost_after_us: 3_000_000,
            s_min: 50.0,
            v_min: 40.0,
            inner_fraction: 0.8,
            background_scale: 2.0,
            search_scale: 2.5,
            max_growth: 1.15,
            max_aspect_change: 1.01,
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
            look_alike_size_scale: 16.0,
            motion: MotionConfig::default(),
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
    kalman: Option<TrackerKalman>,
    state: TrackerState,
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
    /// The background's shift from frame to frame.
    motion: CameraMotion,
    /// The background's last measured velocity in the image, px per frame.
    camera_velocity: Option<(f64, f64)>,
}

impl CamShiftKalman {
    pub fn new(config: Config) -> Self {
        Self {
            config,
            model: None,
            kalman: None,
            state: TrackerState::Lost,
            frame_size: (0, 0),
            last_us: 0,
            coasting_since_us: None,
            last_window: Rect::default(),
            depth_mm: None,
            size_scale: (1.0, 1.0),
            buffers: Buffers::new(),
            cf: None,
            distractor_age: u32::MAX,
            motion: CameraMotion::new(config.motion),
            camera_velocity: None,
        }
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The colour feature chosen at init (`None` before init).
    pub fn colour_space(&self) -> Option<ColourSpace> {
        self.model.as_ref().map(|m| m.space)
    }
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
        TrackerKind::CamShiftKalman.name()
    }

    fn init(&mut self, frame: &Frame, bbox: BBox) -> Result<(), TrackError> {
        let rect = init_rect(frame, bbox)?;
        self.frame_size = (frame.width(), frame.height());
        self.model = Some(self.build_model(frame, rect)?);
        let clipped = BBox::from(rect);
        self.kalman = Some(TrackerKalman::new(measurement(&clipped), self.config.noise));
        self.state = TrackerState::Locked;
        self.last_us = frame.captured_at_us;
        self.coasting_since_us = None;
        self.last_window = rect;
        self.depth_mm = Self::target_depth(frame, inner(rect, self.config.inner_fraction))?;
        self.distractor_age = u32::MAX;
        self.motion.reset();
        self.camera_velocity = None;
        if self.config.parts.camera_motion {
            self.motion.shift(&frame.color)?;
        }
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
        // The camera's own motion (after the frame-to-frame registration of
        // trackers on moving platforms): the velocity is the target's motion in the
        // image, a steady pan included, so what it cannot foresee is a change of the
        // camera's motion (a jerk of the hand, the robot turning or thrown by a
        // wave). That change, per frame, goes into the velocity. A steady shift is
        // left to the velocity, so a drift that is not the camera (the sea's waves
        // travelling) does not move a prediction on its own while coasting.
        let shift = if cfg.parts.camera_motion {
            self.motion
                .shift(&frame.color)?
                .map(|s| (f64::from(s.dx) / dt, f64::from(s.dy) / dt))
        } else {
            None
        };
        let kf = self.kalman.as_mut().ok_or(TrackError::NotInitialised)?;
        if let (Some((vx, vy)), Some((px, py))) = (shift, self.camera_velocity) {
            kf.add_velocity(vx - px, vy - py);
        }
        self.camera_velocity = shift;
        kf.predict(dt);
        if self.state != TrackerState::Locked {
            kf.damp_velocity(cfg.coast_damping.powf(dt));
        }
        let predicted = self.predicted_box();

        // The shape cue first: the correlation peak near the prediction corrects the
        // centre, and CamShift then starts from the corrected window.
        let mut cf_hit: Option<CfResult> = None;
        let mut cf_psr = -1.0f32;
        let mut prior: Option<TrackerKalman> = None;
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
            let min_psr = if self.state == TrackerState::Locked {
                cfg.cf_min_psr
            } else {
                cfg.cf_reacquire_psr
            };
            if r.psr >= min_psr && d2 <= 16.0 * cfg.gate && self.state != TrackerState::Lost {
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
        if self.state == TrackerState::Locked && cfg.parts.correlation {
            let seen = self.look_alike_near(&predicted)?;
            self.distractor_age = if seen {
                0
            } else {
                self.distractor_age.saturating_add(1)
            };
        }
        let mut accepted: Option<Candidate> = None;
        // The colour window says a look-alike overlaps the target (`merge_veto`), or
        // something nearer covers it (`depth_veto`): the correlation peak cannot be
        // trusted either.
        let mut merge_veto = false;
        let mut depth_veto = false;
        if self.state == TrackerState::Locked || !cfg.parts.occlusion || cf_hit.is_some() {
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
                merge_veto = cfg.parts.occlusion && c.merged && self.distractor_near();
                depth_veto = cfg.parts.occlusion && occluded_by_depth;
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
                    && self.state == TrackerState::Coasting
                    && (d - t).abs() > t * cfg.depth_margin
                {
                    continue;
                }
                // Prefer what is near the prediction while coasting; when lost, the best match.
                let (cx, cy) = c.bbox.center();
                let cost = if self.state == TrackerState::Coasting {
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

        // The correlation peak is withdrawn when the colour window merged with a
        // look-alike seen near the target (the filter may be matching the look-alike
        // too), except that a peak clear enough to re-acquire on is one match, not
        // two: a look-alike beside the target would give the filter a second peak
        // and a low ratio. Something nearer in depth covers it regardless.
        let mut cf_agrees = false;
        if let Some(r) = cf_hit {
            cf_agrees = !depth_veto && (!merge_veto || r.psr >= cfg.cf_reacquire_psr);
            if cfg.parts.occlusion && !cf_agrees {
                cf_hit = None;
                if let Some(p) = prior.take() {
                    self.kalman = Some(p);
                }
            }
        }
        let size_scale = if self.distractor_near() {
            cfg.look_alike_size_scale
        } else {
            1.0
        };
        if let Some(c) = &accepted {
            let kf = self.kalman.as_mut().ok_or(TrackError::NotInitialised)?;
            let (cx, cy) = c.bbox.center();
            let far = kf.center_gate(f64::from(cx), f64::from(cy)) > cfg.gate;
            if self.state == TrackerState::Locked || !far || cf_hit.is_some() {
                if far {
                    // manoeuvre: let the velocity catch up
                    kf.inflate_velocity(4.0);
                }
                let center_scale = if cf_hit.is_some() {
                    cfg.colour_center_scale
                } else {
                    1.0
                };
                kf.update_scaled(measurement(&c.bbox), center_scale, size_scale);
            } else {
                *kf = TrackerKalman::new(measurement(&c.bbox), cfg.noise);
            }
            // Follow the target's depth slowly, and only with consistent readings
            // (an occluder's depth must not become the target's); after a loss,
            // start again from what was found.
            self.depth_mm = match (c.depth_mm, self.depth_mm) {
                (Some(d), _) if self.state == TrackerState::Lost => Some(d),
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
            if self.state != TrackerState::Locked {
                tracing::debug!(
                    state = "locked",
                    frame_seq = frame.frame_seq,
                    "target re-acquired"
                );
            }
            self.state = TrackerState::Locked;
            self.coasting_since_us = None;
            let bbox = self.predicted_box();
            let colour = accepted.map_or(0.0, |c| c.similarity * c.mass.min(1.0));
            let shape = cf_hit.map_or(0.0, |r| f64::from(r.psr / (2.0 * cfg.cf_noise_psr)));
            let confidence = colour.max(shape).min(1.0) as f32;
            Ok(Estimate {
                bbox_in_image: Some(bbox),
                state: TrackerState::Locked,
                confidence,
            })
        } else {
            let since = *self.coasting_since_us.get_or_insert(now);
            if self.state == TrackerState::Locked {
                tracing::debug!(
                    state = "coasting",
                    frame_seq = frame.frame_seq,
                    "target not measured, coasting"
                );
                self.state = TrackerState::Coasting;
            }
            if self.state == TrackerState::Lost || now.saturating_sub(since) >= cfg.lost_after_us {
                if self.state != TrackerState::Lost {
                    tracing::debug!(state = "lost", frame_seq = frame.frame_seq, "target lost");
                }
                self.state = TrackerState::Lost;
                return Ok(Estimate::lost());
            }
            let frames = now.saturating_sub(since) as f32 / cfg.frame_period_us.max(1) as f32;
            let bbox = self.predicted_box();
            Ok(Estimate {
                bbox_in_image: Some(bbox),
                state: TrackerState::Coasting,
                confidence: 0.5 * (-frames / 30.0).exp(),
            })
        }
    }
}
