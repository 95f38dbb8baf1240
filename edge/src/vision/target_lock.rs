//! The locked target: one candidate (or an operator's region) followed every frame by
//! the CamShift+Kalman tracker and checked against the detector's candidates after
//! every detector run. Frames and candidates in, the lock's box out; no I/O.
//!
//! The hand-off, after each detector run ([`TargetLock::after_detection`]), for a lock
//! on a candidate:
//!
//! - its candidate was matched (`confirmed` or `tentative`) and the tracker agrees (not
//!   lost, IoU >= [`VERIFY_IOU`]): verified, nothing to do;
//! - its candidate was matched but the tracker is lost or elsewhere: the tracker
//!   restarts on the candidate's box ([`Handoff::Restarted`]);
//! - its candidate is coasting: the tracker carries on alone;
//! - its candidate is gone (lost, removed: the target was out of sight longer than the
//!   candidate tracker coasts): while the tracker still follows something, a confirmed
//!   candidate of the lock's class covering the tracker's box lends the lock its id
//!   ([`Handoff::Adopted`]); once the tracker has lost it too, the confirmed candidate
//!   of the lock's class with confidence >= [`REACQUIRE_MIN_CONFIDENCE`] nearest to where
//!   the target was last seen is re-acquired: the lock takes its id and the tracker
//!   restarts on its box ([`Handoff::Reacquired`]).
//!
//! A lock on an operator's region has no candidate: its tracker alone follows it.

use seatrack_common::wire::{BoxPx, TrackState};

use super::candidates::{Candidate, CandidateTracker};
use super::detect::iou;
use super::frame::Frame;
use super::geometry::BBox;
use super::tracking::{TrackError, Tracker, TrackerKind};

/// IoU of the tracker's box with its candidate's for the two to agree.
pub const VERIFY_IOU: f32 = 0.3;
/// Smoothed confidence a candidate needs to be re-acquired after a loss.
pub const REACQUIRE_MIN_CONFIDENCE: f32 = 0.5;

/// What a detector run did to the lock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Handoff {
    /// Nothing changed: verified, coasting, a region, or nothing to re-acquire yet.
    Kept,
    /// The tracker restarts on the lock's own candidate at the next frame.
    Restarted,
    /// The lock's candidate was gone; the candidate `to` under the tracker's box is
    /// the lock now (the tracker carries on).
    Adopted { from: u32, to: u32 },
    /// The lock's candidate and the tracker had both lost the target; candidate `to`
    /// is the lock now and the tracker restarts on it at the next frame.
    Reacquired { from: u32, to: u32 },
}

/// The lock and its tracker.
pub struct TargetLock {
    track_id: u32,
    /// The candidate's class (`None` for an operator's region).
    class_id: Option<usize>,
    tracker: Option<Box<dyn Tracker + Send>>,
    /// The box to (re)start the tracker on at the next frame.
    init_on: Option<BBox>,
    last: Option<(BoxPx, TrackState, f32)>,
    /// Where the target was last seen (verified or measured), for re-acquisition.
    last_seen: Option<BoxPx>,
}

fn to_bbox(b: BoxPx) -> BBox {
    BBox::new(b.x, b.y, b.width, b.height)
}

fn start_tracker(frame: &Frame, bbox: BBox) -> Result<Box<dyn Tracker + Send>, TrackError> {
    let mut tracker = TrackerKind::CamShiftKalman.create()?;
    tracker.init(frame, bbox)?;
    Ok(tracker)
}

impl TargetLock {
    /// A lock on a candidate; the tracker starts on its box at the next frame.
    pub fn on_candidate(candidate: &Candidate) -> TargetLock {
        TargetLock {
            track_id: candidate.track_id,
            class_id: Some(candidate.class_id),
            tracker: None,
            init_on: Some(to_bbox(candidate.bbox_in_image)),
            last: None,
            last_seen: Some(candidate.bbox_in_image),
        }
    }

    /// A lock on an operator's region of `frame`, tracked from this frame on.
    pub fn on_region(
        track_id: u32,
        frame: &Frame,
        region: BoxPx,
    ) -> Result<TargetLock, TrackError> {
        let tracker = start_tracker(frame, to_bbox(region))?;
        Ok(TargetLock {
            track_id,
            class_id: None,
            tracker: Some(tracker),
            init_on: None,
            last: None,
            last_seen: Some(region),
        })
    }

    /// The candidate id (or region id) the lock is on.
    pub fn track_id(&self) -> u32 {
        self.track_id
    }

    /// The class of the locked candidate; `None` for a region.
    pub fn class_id(&self) -> Option<usize> {
        self.class_id
    }

    /// The last frame's box, state and confidence (`None` before the first frame and
    /// while the tracker has no estimate).
    pub fn last(&self) -> Option<(BoxPx, TrackState, f32)> {
        self.last
    }

    /// Checks the lock against the candidates of the detector run just made (see the
    /// module doc for the rules).
    pub fn after_detection(&mut self, candidates: &CandidateTracker) -> Handoff {
        let Some(class_id) = self.class_id else {
            return Handoff::Kept;
        };
        let tracked = self
            .last
            .filter(|(_, state, _)| *state != TrackState::Lost)
            .map(|(b, _, _)| b);
        match candidates.get(self.track_id) {
            Some(own) if matches!(own.state, TrackState::Confirmed | TrackState::Tentative) => {
                self.class_id = Some(own.class_id);
                self.last_seen = Some(own.bbox_in_image);
                let agrees = tracked.is_some_and(|b| iou(&b, &own.bbox_in_image) >= VERIFY_IOU);
                if agrees {
                    Handoff::Kept
                } else {
                    self.init_on = Some(to_bbox(own.bbox_in_image));
                    tracing::debug!(
                        track_id = self.track_id,
                        "tracker disagrees with the candidate: restarted on it"
                    );
                    Handoff::Restarted
                }
            }
            Some(own) if own.state == TrackState::Coasting => Handoff::Kept,
            _ => {
                let from = self.track_id;
                let same_class = candidates.candidates().iter().filter(|c| {
                    c.state == TrackState::Confirmed && c.class_id == class_id && c.track_id != from
                });
                if let Some(b) = tracked {
                    let under = same_class
                        .filter(|c| iou(&b, &c.bbox_in_image) >= VERIFY_IOU)
                        .max_by(|x, y| {
                            iou(&b, &x.bbox_in_image).total_cmp(&iou(&b, &y.bbox_in_image))
                        });
                    return match under {
                        Some(c) => {
                            self.track_id = c.track_id;
                            self.last_seen = Some(c.bbox_in_image);
                            tracing::info!(
                                from,
                                to = c.track_id,
                                "lock adopted the candidate under its tracker"
                            );
                            Handoff::Adopted {
                                from,
                                to: c.track_id,
                            }
                        }
                        None => Handoff::Kept,
                    };
                }
                let distance = |c: &Candidate| {
                    let (cx, cy) = c.bbox_in_image.center();
                    self.last_seen.map_or(0.0, |s| {
                        let (sx, sy) = s.center();
                        (cx - sx).hypot(cy - sy)
                    })
                };
                let chosen = same_class
                    .filter(|c| c.confidence >= REACQUIRE_MIN_CONFIDENCE)
                    .min_by(|x, y| {
                        distance(x)
                            .total_cmp(&distance(y))
                            .then(x.track_id.cmp(&y.track_id))
                    });
                match chosen {
                    Some(c) => {
                        self.track_id = c.track_id;
                        self.last_seen = Some(c.bbox_in_image);
                        self.init_on = Some(to_bbox(c.bbox_in_image));
                        tracing::info!(
                            from,
                            to = c.track_id,
                            "lost target re-acquired from a candidate"
                        );
                        Handoff::Reacquired {
                            from,
                            to: c.track_id,
                        }
                    }
                    None => Handoff::Kept,
                }
            }
        }
    }

    /// Follows the target into `frame`: (re)starts the tracker if a hand-off asked for
    /// it, then updates it. Without a tracker (it could not start) the lock reports
    /// its candidate's box.
    pub fn update(&mut self, frame: &Frame, candidates: &CandidateTracker) {
        if let Some(bbox) = self.init_on.take() {
            match start_tracker(frame, bbox) {
                Ok(tracker) => self.tracker = Some(tracker),
                Err(error) => {
                    tracing::debug!(track_id = self.track_id, %error, "tracker not started on the candidate")
                }
            }
        }
        self.last = match self.tracker.as_mut().map(|tracker| tracker.update(frame)) {
            Some(Ok(estimate)) => estimate.bbox_in_image.map(|b| {
                (
                    BoxPx {
                        x: b.x,
                        y: b.y,
                        width: b.width,
                        height: b.height,
                    },
                    estimate.state,
                    estimate.confidence,
                )
            }),
            Some(Err(error)) => {
                tracing::debug!(%error, "tracker update failed");
                None
            }
            None => candidates
                .get(self.track_id)
                .map(|c| (c.bbox_in_image, c.state, c.confidence)),
        };
        if let Some((b, TrackState::Locked, _)) = self.last {
            self.last_seen = Some(b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::candidates::CandidateConfig;
    use crate::vision::detect::Detection;

    fn det(class_id: usize, x: f32, y: f32) -> Detection {
        Detection {
            class_id,
            confidence: 0.9,
            bbox_in_image: BoxPx {
                x,
                y,
                width: 20.0,
                height: 20.0,
            },
        }
    }

    /// A tracker fed `detections` for `updates` detector runs.
    fn fed(tracker: &mut CandidateTracker, detections: &[Detection], updates: usize) {
        for _ in 0..updates {
            tracker.update(detections, 0.2);
        }
    }

    #[test]
    fn a_lock_without_an_agreeing_tracker_restarts_on_its_candidate() {
        let mut candidates = CandidateTracker::new(CandidateConfig::default());
        fed(&mut candidates, &[det(1, 100.0, 100.0)], 3);
        let mut lock = TargetLock::on_candidate(&candidates.candidates()[0]);
        // No frame seen yet: the tracker has no box, so the candidate's box restarts it.
        fed(&mut candidates, &[det(1, 102.0, 100.0)], 1);
        assert_eq!(lock.after_detection(&candidates), Handoff::Restarted);
        // Coasting: the tracker is left alone.
        fed(&mut candidates, &[], 1);
        assert_eq!(lock.after_detection(&candidates), Handoff::Kept);
        assert_eq!(lock.track_id(), 1);
    }

    #[test]
    fn a_lost_lock_reacquires_the_nearest_confirmed_candidate_of_its_class() {
        let config = CandidateConfig {
            max_coast_updates: 2,
            ..CandidateConfig::default()
        };
        let mut candidates = CandidateTracker::new(config);
        fed(&mut candidates, &[det(1, 100.0, 100.0)], 3);
        let mut lock = TargetLock::on_candidate(&candidates.candidates()[0]);
        assert_eq!(lock.class_id(), Some(1));
        // The target leaves: its candidate coasts, is lost and removed; nothing to take yet.
        for _ in 0..4 {
            fed(&mut candidates, &[], 1);
            assert_eq!(lock.after_detection(&candidates), Handoff::Kept);
        }
        assert!(candidates.get(1).is_none());
        // Three things appear: another class near where it was, the same class far
        // away and the same class near; only confirmed candidates count.
        let back = [
            det(0, 105.0, 100.0),
            det(1, 400.0, 300.0),
            det(1, 130.0, 110.0),
        ];
        fed(&mut candidates, &back, 2);
        assert_eq!(
            lock.after_detection(&candidates),
            Handoff::Kept,
            "still tentative"
        );
        fed(&mut candidates, &back, 1);
        let near = candidates
            .candidates()
            .iter()
            .find(|c| c.bbox_in_image.x < 200.0 && c.class_id == 1)
            .unwrap()
            .track_id;
        assert_eq!(
            lock.after_detection(&candidates),
            Handoff::Reacquired { from: 1, to: near }
        );
        assert_eq!(lock.track_id(), near);
        // Now its own candidate again: verified against it like any lock.
        fed(&mut candidates, &back, 1);
        assert_eq!(
            lock.after_detection(&candidates),
            Handoff::Restarted,
            "no frame tracked yet"
        );
    }
}
