//! The robot's per-frame perception, pure: detector runs in, candidates and the locked
//! target out. `VisionCore` folds detector runs into the candidate tracker (and checks
//! the lock against them), auto-locks when nothing is locked, applies the operator's
//! selections (a candidate, a region, release), follows the locked target into every
//! frame, and says what the controller should steer by.
//!
//! No threads, no clock, no I/O: `edge::pipeline` owns those and calls this once per
//! frame, and `seatrack eval --trackers lock` runs the same code over recorded video
//! (`edge::eval::lock`).

use seatrack_common::wire::{BoxNorm, BoxPx, ImageSize, Track, TrackState, VelocityPx};

use super::candidates::{AutoLockPolicy, CandidateConfig, CandidateTracker};
use super::detect::Detection;
use super::frame::Frame;
use super::geometry::BBox;
use super::target_lock::{Handoff, TargetLock};
use super::tracking::TrackError;
use crate::robot::control::TrackObservation;

/// Ids of operator-selected regions (no detector candidate) start here, far above any
/// candidate id a robot reaches in a mission.
pub const REGION_ID_BASE: u32 = 1_000_000;
/// The candidates' time step before the second detector run (a detector at ~6 Hz).
const FIRST_DETECT_DT_S: f32 = 1.0 / 6.0;
/// Shortest time step between two detector runs (two runs on frames stamped alike).
const MIN_DETECT_DT_S: f32 = 1e-3;

/// One finished detector run, for the frame it names (boxes in that frame's pixels).
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorRun {
    pub frame_seq: u64,
    pub captured_at_us: i64,
    pub detections: Vec<Detection>,
}

/// Why an operator's selection was refused.
#[derive(Debug, thiserror::Error)]
pub enum SelectError {
    #[error("no candidate track {0}")]
    UnknownTrack(u32),
    #[error("cannot track that region: {0}")]
    Region(#[from] TrackError),
}

/// What one frame's perception produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Perception {
    /// Every candidate, with the locked target's box from this frame's tracker
    /// (a region lock is added as class `region`).
    pub tracks: Vec<Track>,
    pub locked_track_id: Option<u32>,
    /// The locked target as the controller sees it (`None` when nothing is locked or
    /// its tracker has no box).
    pub observation: Option<TrackObservation>,
    /// The locked target's box, state and confidence this frame.
    pub locked: Option<(BBox, TrackState, f32)>,
}

/// The detector classes whose objects carry their momentum through a detector run, so
/// their candidates are held to the motion gate ([`CandidateTracker::with_inert_classes`]).
pub const INERT_CLASS_NAMES: [&str; 2] = ["person", "boat"];

/// How the core is set up.
#[derive(Debug, Clone, PartialEq)]
pub struct VisionConfig {
    /// The candidate tracker's tuning.
    pub candidates: CandidateConfig,
    pub auto_lock: AutoLockPolicy,
    /// Names of the inert classes: [`INERT_CLASS_NAMES`] by default. Resolved against
    /// the detector's class names into the candidate tracker's inert class ids.
    pub inert_class_names: Vec<String>,
}

impl Default for VisionConfig {
    fn default() -> VisionConfig {
        VisionConfig {
            candidates: CandidateConfig::default(),
            auto_lock: AutoLockPolicy::default(),
            inert_class_names: INERT_CLASS_NAMES.map(str::to_owned).to_vec(),
        }
    }
}

/// The perception state between frames.
pub struct VisionCore {
    class_names: Vec<String>,
    candidates: CandidateTracker,
    policy: AutoLockPolicy,
    locked: Option<TargetLock>,
    /// After an operator release, nothing is auto-locked until the next selection.
    auto_lock: bool,
    next_region_id: u32,
    last_detect_at_us: Option<i64>,
}

impl VisionCore {
    /// A core for a detector with `class_names`.
    pub fn new(class_names: Vec<String>, config: VisionConfig) -> VisionCore {
        let inert_classes = class_names
            .iter()
            .enumerate()
            .filter(|(_, name)| config.inert_class_names.contains(name))
            .map(|(class_id, _)| class_id)
            .collect();
        VisionCore {
            class_names,
            candidates: CandidateTracker::new(config.candidates).with_inert_classes(inert_classes),
            policy: config.auto_lock,
            locked: None,
            auto_lock: true,
            next_region_id: REGION_ID_BASE,
            last_detect_at_us: None,
        }
    }

    pub fn class_names(&self) -> &[String] {
        &self.class_names
    }

    pub fn candidates(&self) -> &CandidateTracker {
        &self.candidates
    }

    /// The locked target, if any.
    pub fn target_lock(&self) -> Option<&TargetLock> {
        self.locked.as_ref()
    }

    /// The id of the locked target, if any.
    pub fn locked_track_id(&self) -> Option<u32> {
        self.locked.as_ref().map(TargetLock::track_id)
    }

    /// Folds a finished detector run into the candidates (their time step is between
    /// the detected frames' capture stamps) and checks the lock against them.
    pub fn apply_detections(&mut self, run: &DetectorRun) -> Option<Handoff> {
        let dt_s = self
            .last_detect_at_us
            .map_or(FIRST_DETECT_DT_S, |at| {
                (run.captured_at_us - at) as f32 / 1e6
            })
            .max(MIN_DETECT_DT_S);
        self.last_detect_at_us = Some(run.captured_at_us);
        self.candidates.update(&run.detections, dt_s);
        let handoff = self
            .locked
            .as_mut()
            .map(|lock| lock.after_detection(&self.candidates, Some(run.captured_at_us)));
        // What a lock's hand-off was decided on, for tracing a loss run by run
        // (`--log seatrack_edge::vision::core=debug`); `tracing` evaluates an event's
        // arguments only when the event is enabled, so it is formatted only then.
        tracing::debug!("{}", self.describe_run(run, handoff));
        handoff
    }

    /// A detector run as the lock saw it: the hand-off, the lock and its tracker's
    /// last box, then one line per detection and per candidate (boxes in pixels,
    /// velocities in px/s).
    pub fn describe_run(&self, run: &DetectorRun, handoff: Option<Handoff>) -> String {
        use std::fmt::Write;
        let class = |id: usize| self.class_names.get(id).map_or("?", String::as_str);
        let b = |b: &BBox| format!("({:.0},{:.0} {:.0}x{:.0})", b.x, b.y, b.width, b.height);
        let mut out = format!(
            "detector run on frame {}: handoff {handoff:?}",
            run.frame_seq
        );
        match &self.locked {
            Some(lock) => {
                let _ = write!(out, ", lock #{}", lock.track_id());
                if let Some((bbox, state, _)) = lock.last() {
                    let _ = write!(out, ", tracker {} {state:?}", b(&bbox));
                }
            }
            None => out.push_str(", no lock"),
        }
        for d in &run.detections {
            let _ = write!(
                out,
                "\n  detection {} {:.2} {}",
                class(d.class_id),
                d.confidence,
                b(&d.bbox_in_image)
            );
        }
        for c in self.candidates.candidates() {
            let _ = write!(
                out,
                "\n  candidate #{} {} {:?}{} {} v({:.0},{:.0})",
                c.track_id,
                class(c.class_id),
                c.state,
                if c.steady { " steady" } else { "" },
                b(&c.bbox_in_image),
                c.velocity.x_px_s,
                c.velocity.y_px_s
            );
        }
        out
    }

    /// The operator locks candidate `track_id`; its tracker starts at the next frame.
    pub fn select_track(&mut self, track_id: u32) -> Result<(), SelectError> {
        let candidate = self
            .candidates
            .get(track_id)
            .ok_or(SelectError::UnknownTrack(track_id))?;
        self.locked = Some(TargetLock::on_candidate(candidate, self.last_detect_at_us));
        self.auto_lock = true;
        tracing::info!(track_id, "operator locked a candidate");
        Ok(())
    }

    /// The operator locks a region of `frame` (normalised image coordinates); returns
    /// the region's track id.
    pub fn select_region(&mut self, frame: &Frame, region: BoxNorm) -> Result<u32, SelectError> {
        let image = image_size(frame);
        let track_id = self.next_region_id;
        let lock = TargetLock::on_region(track_id, frame, BBox::from(region.to_px(image)))?;
        self.next_region_id = self.next_region_id.wrapping_add(1).max(REGION_ID_BASE);
        self.locked = Some(lock);
        self.auto_lock = true;
        tracing::info!(track_id, "operator locked a region");
        Ok(track_id)
    }

    /// The operator releases the target: nothing is locked, and nothing is auto-locked
    /// until the next selection. Returns the id that was locked.
    pub fn release(&mut self) -> Option<u32> {
        self.auto_lock = false;
        let released = self.locked.take().map(|lock| lock.track_id());
        if let Some(track_id) = released {
            tracing::info!(track_id, "operator released the target");
        }
        released
    }

    /// Follows the target into `frame`: auto-locks a candidate when nothing is locked
    /// (and no release is in force), updates the locked tracker, and builds the
    /// frame's tracks.
    pub fn track(&mut self, frame: &Frame) -> Perception {
        if self.locked.is_none()
            && self.auto_lock
            && let Some(candidate) =
                self.policy
                    .choose(self.candidates.candidates(), &self.class_names, None)
        {
            tracing::info!(track_id = candidate.track_id, "auto-locked a candidate");
            self.locked = Some(TargetLock::on_candidate(candidate, self.last_detect_at_us));
        }
        if let Some(lock) = self.locked.as_mut() {
            lock.update(frame, &self.candidates);
        }
        let image = image_size(frame);
        let mut tracks: Vec<Track> = self
            .candidates
            .candidates()
            .iter()
            .map(|c| c.to_wire(&self.class_names, image))
            .collect();
        let locked = self.locked.as_ref().and_then(TargetLock::last);
        if let Some(lock) = &self.locked
            && let Some((b, state, confidence)) = locked
        {
            let b = BoxPx::from(b);
            // On the wire the locked target is `locked` while its tracker has it.
            let state = if state == TrackState::Lost {
                TrackState::Lost
            } else {
                TrackState::Locked
            };
            match tracks.iter_mut().find(|t| t.track_id == lock.track_id()) {
                Some(track) => {
                    track.bbox_in_image = b;
                    track.bbox_norm = b.to_norm(image);
                    track.state = state;
                }
                None => tracks.push(Track {
                    track_id: lock.track_id(),
                    class: "region".into(),
                    confidence,
                    bbox_in_image: b,
                    bbox_norm: b.to_norm(image),
                    velocity: VelocityPx {
                        x_px_s: 0.0,
                        y_px_s: 0.0,
                    },
                    state,
                }),
            }
        }
        Perception {
            tracks,
            locked_track_id: self.locked_track_id(),
            observation: locked.map(|(b, state, _)| TrackObservation {
                state,
                bbox_norm: BoxPx::from(b).to_norm(image),
                depth_m: None,
            }),
            locked,
        }
    }
}

/// The frame's size as the wire spells it.
pub fn image_size(frame: &Frame) -> ImageSize {
    ImageSize {
        width_px: frame.width().max(0) as u32,
        height_px: frame.height().max(0) as u32,
    }
}

#[cfg(test)]
mod tests;
