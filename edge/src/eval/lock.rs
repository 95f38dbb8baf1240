//! `seatrack eval --trackers lock`: the robot's whole lock as one tracker, so it is
//! scored on recorded video like any other. It runs what the edge runs
//! ([`VisionCore`]: the detector every `detect_every`-th frame, candidates, the target
//! lock followed by camshift-kalman between detections, re-acquisition), with the
//! detector run in line instead of on its own thread: a frame's detections are applied
//! before the next frame is tracked, as the pipeline applies them a frame late.
//!
//! The first frame's ground-truth box is the operator's lock, chosen as the dashboard
//! would: the candidate under it (the detector's box with the highest IoU, at least
//! [`SELECT_MIN_IOU`]), else a region lock on the box itself.
//!
//! Time: `update` includes the detector on the frames it runs on, so the mean time
//! per frame counts the detector at its real rate (the median does not).

use std::path::Path;

use seatrack_common::wire::{BoxPx, TrackState};

use super::run::EvalSequence;
use crate::config::{DetectorChoice, DetectorSection};
use crate::vision::core::{DetectorRun, VisionConfig, VisionCore, image_size};
use crate::vision::detect::Detector;
use crate::vision::frame::Frame;
use crate::vision::geometry::BBox;
use crate::vision::source::SourceSpec;
use crate::vision::tracking::{Estimate, TrackError, Tracker, TrackerState};

/// IoU a detection needs with the operator's box to be the candidate clicked.
pub const SELECT_MIN_IOU: f32 = 0.3;

/// The tracker name `--trackers` takes.
pub const NAME: &str = "lock";

/// How the lock is run.
#[derive(Debug, Clone, PartialEq)]
pub struct LockSettings {
    /// The detector and why it was chosen.
    pub detector: DetectorChoice,
    /// The detector runs on every Nth frame (the edge's `detect_every`).
    pub detect_every: u32,
}

/// The lock's settings for `seq`: the edge's default `[detector]` section, so the
/// model is the one the edge runs on that kind of source (the synthetic-sea model on
/// a synthetic scene, the real-footage model on an OTB folder) unless `model` is given.
pub fn settings_for(seq: &EvalSequence, model: Option<&Path>, detect_every: u32) -> LockSettings {
    let source = match seq {
        EvalSequence::Synthetic(s) => SourceSpec::Synthetic(s.name.to_string()),
        EvalSequence::Otb(o) => SourceSpec::Otb(o.dir.clone()),
    };
    LockSettings {
        detector: DetectorSection::default().choice(model, &source),
        detect_every,
    }
}

/// How the operator's first lock was made.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FirstLock {
    /// A candidate under the box (its track id).
    Candidate(u32),
    /// No candidate matched: a region lock on the box.
    Region(u32),
}

/// The robot's lock as a [`Tracker`].
pub struct LockTracker {
    detector: Detector,
    core: VisionCore,
    detect_every: u64,
    frames: u64,
    pending: Option<DetectorRun>,
    first_lock: Option<FirstLock>,
}

impl LockTracker {
    pub fn open(settings: &LockSettings) -> Result<LockTracker, TrackError> {
        let detector = settings
            .detector
            .clone()
            .open()
            .map_err(|error| TrackError::Detector(Box::new(error)))?;
        let core = VisionCore::new(detector.class_names().to_vec(), VisionConfig::default());
        Ok(LockTracker {
            detector,
            core,
            detect_every: u64::from(settings.detect_every.max(1)),
            frames: 0,
            pending: None,
            first_lock: None,
        })
    }

    /// How the operator's lock was made at `init` (`None` before it).
    pub fn first_lock(&self) -> Option<FirstLock> {
        self.first_lock
    }

    fn detect(&mut self, frame: &Frame) -> Result<DetectorRun, TrackError> {
        let detections = self
            .detector
            .detect(&frame.color)
            .map_err(|error| TrackError::Detector(Box::new(error)))?;
        Ok(DetectorRun {
            frame_seq: frame.frame_seq,
            captured_at_us: i64::try_from(frame.captured_at_us).unwrap_or(i64::MAX),
            detections,
        })
    }
}

impl Tracker for LockTracker {
    fn name(&self) -> &'static str {
        NAME
    }

    fn init(&mut self, frame: &Frame, bbox: BBox) -> Result<(), TrackError> {
        // What the operator's screen shows on the first frame: the detector's boxes.
        let run = self.detect(frame)?;
        self.core.apply_detections(&run);
        let under = self
            .core
            .candidates()
            .candidates()
            .iter()
            .map(|c| (c.bbox_in_image.iou(&bbox), c))
            .filter(|(iou, _)| *iou >= SELECT_MIN_IOU)
            .max_by(|(a, _), (b, _)| a.total_cmp(b))
            .map(|(_, c)| c.track_id);
        self.first_lock = Some(match under {
            Some(track_id) => {
                self.core
                    .select_track(track_id)
                    .map_err(|_| TrackError::NotInitialised)?;
                FirstLock::Candidate(track_id)
            }
            None => {
                let region = BoxPx::from(bbox).to_norm(image_size(frame));
                let id = self
                    .core
                    .select_region(frame, region)
                    .map_err(|e| match e {
                        crate::vision::core::SelectError::Region(error) => error,
                        crate::vision::core::SelectError::UnknownTrack(_) => {
                            TrackError::NotInitialised
                        }
                    })?;
                FirstLock::Region(id)
            }
        });
        self.frames = 1;
        Ok(())
    }

    fn update(&mut self, frame: &Frame) -> Result<Estimate, TrackError> {
        if self.first_lock.is_none() {
            return Err(TrackError::NotInitialised);
        }
        if let Some(run) = self.pending.take() {
            self.core.apply_detections(&run);
        }
        let perception = self.core.track(frame);
        if self.frames.is_multiple_of(self.detect_every) {
            self.pending = Some(self.detect(frame)?);
        }
        self.frames += 1;
        Ok(match perception.locked {
            Some((b, state, confidence)) if state != TrackState::Lost => Estimate {
                bbox_in_image: Some(b),
                // Measured by the lock's tracker, or a box it did not measure (coasting,
                // or its candidate's while no tracker runs); the score reads only boxes.
                state: if state == TrackState::Locked {
                    TrackerState::Locked
                } else {
                    TrackerState::Coasting
                },
                confidence,
            },
            _ => Estimate::lost(),
        })
    }
}
