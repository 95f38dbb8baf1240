//! The locked target: one candidate (or an operator's region) followed every frame by
//! the CamShift+Kalman tracker and checked against the detector's candidates after
//! every detector run. Frames and candidates in, the lock's box out; no I/O.
//!
//! The hand-off, after each detector run ([`TargetLock::after_detection`]), for a lock
//! on a candidate:
//!
//! - the tracker measured the target this frame (`locked`) and a matched candidate of
//!   the lock's class covers its box (IoU >= [`VERIFY_IOU`]): verified; if that is not
//!   the lock's own candidate (the candidate tracker swapped ids between look-alikes),
//!   the lock takes its id ([`Handoff::Adopted`]) and the tracker carries on, unless
//!   the lock's own candidate was matched steadily this run ([`Candidate::steady`])
//!   away from the tracker's box: then its id did not move, the tracker did (onto a
//!   look-alike passing in front), and it restarts on the candidate
//!   ([`Handoff::Restarted`]); nor does it take the id of a look-alike's steady
//!   candidate while its own is coasting (missed this run: the target may be behind
//!   the look-alike), and keeps its own;
//! - its candidate was matched (`confirmed` or `tentative`) and the tracker agrees (not
//!   lost, IoU >= [`VERIFY_IOU`], or measuring with its box at least [`VERIFY_INSIDE`]
//!   inside the candidate's: the detector boxed the target with a look-alike
//!   overlapping it): verified, nothing to do;
//! - its candidate was matched but the tracker is lost or elsewhere: the tracker
//!   restarts on the candidate's box ([`Handoff::Restarted`]), except that a tracker
//!   that measured the target this frame is not moved farther than its box's smaller
//!   side ([`RESTART_GATE_SIZES`]): such a candidate has taken another object's
//!   detection; but after [`MAX_UNVERIFIED_RUNS`] such runs in a row with no
//!   detection of the lock's class on the tracker's box, it is the tracker that has
//!   drifted onto something else, and it restarts on the candidate;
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

use seatrack_common::wire::{TrackState, VelocityPx};

use super::candidates::{Candidate, CandidateState, CandidateTracker};
use super::frame::Frame;
use super::geometry::BBox;
use super::tracking::{TrackError, Tracker, TrackerKind};

/// IoU of the tracker's box with its candidate's for the two to agree.
pub const VERIFY_IOU: f32 = 0.3;
/// A measuring tracker whose box lies at least this much inside its own candidate's
/// box agrees with it, whatever their IoU. When two look-alikes overlap (players of
/// one team), the detector boxes them as one, far larger than the target, and the
/// candidate takes that box; the tracker restarted on it would lose the target.
pub const VERIFY_INSIDE: f32 = 0.8;
/// A measuring tracker is restarted on its own candidate only when the candidate's
/// centre is within this many of the tracker box's smaller side; farther, the
/// candidate is taken to be on another object (a crossing look-alike's detection).
pub const RESTART_GATE_SIZES: f32 = 1.0;
/// Smoothed confidence a candidate needs to be re-acquired after a loss.
pub const REACQUIRE_MIN_CONFIDENCE: f32 = 0.5;
/// A measuring tracker kept away from its own candidate (the gate above) is trusted
/// for this many detector runs in a row without a detection of the lock's class on
/// its box; then it is taken to have drifted onto something else (a car beside the
/// walker) and restarts on the candidate. One run is a detector miss; several in a
/// row, while the candidate is seen elsewhere, are not.
pub const MAX_UNVERIFIED_RUNS: u32 = 3;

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
    /// The candidate to (re)start the tracker on at the next frame.
    init_on: Option<Restart>,
    last: Option<(BBox, TrackState, f32)>,
    /// Where the target was last seen (verified or measured), for re-acquisition.
    last_seen: Option<BBox>,
    /// Detector runs in a row in which the measuring tracker was kept away from its
    /// own, matched candidate with no detection of the lock's class on its box.
    unverified_runs: u32,
}

/// A candidate's box to start the tracker on, from the detector run at `detected_at_us`
/// (capture time of the detected frame): moved along the candidate's velocity to the
/// frame the tracker starts on, which comes a frame or more later.
#[derive(Debug, Clone, Copy)]
struct Restart {
    bbox: BBox,
    velocity: VelocityPx,
    detected_at_us: Option<i64>,
}

/// The longest a restart box is moved along its velocity: past it the motion is a guess.
const MAX_RESTART_PREDICTION_S: f32 = 0.5;

impl Restart {
    fn of(candidate: &Candidate, detected_at_us: Option<i64>) -> Restart {
        Restart {
            bbox: candidate.bbox_in_image,
            velocity: candidate.velocity,
            detected_at_us,
        }
    }

    /// The box in the frame captured at `at_us`.
    fn at(&self, at_us: i64) -> BBox {
        let dt_s = self.detected_at_us.map_or(0.0, |from| {
            ((at_us - from) as f32 / 1e6).clamp(0.0, MAX_RESTART_PREDICTION_S)
        });
        let b = self.bbox;
        BBox::new(
            b.x + self.velocity.x_px_s * dt_s,
            b.y + self.velocity.y_px_s * dt_s,
            b.width,
            b.height,
        )
    }
}

fn start_tracker(frame: &Frame, bbox: BBox) -> Result<Box<dyn Tracker + Send>, TrackError> {
    let mut tracker = TrackerKind::CamShiftKalman.create()?;
    tracker.init(frame, bbox)?;
    Ok(tracker)
}

impl TargetLock {
    /// A lock on a candidate from the detector run at `detected_at_us`; the tracker
    /// starts on its box, moved along its velocity, at the next frame.
    pub fn on_candidate(candidate: &Candidate, detected_at_us: Option<i64>) -> TargetLock {
        TargetLock {
            track_id: candidate.track_id,
            class_id: Some(candidate.class_id),
            tracker: None,
            init_on: Some(Restart::of(candidate, detected_at_us)),
            last: None,
            last_seen: Some(candidate.bbox_in_image),
            unverified_runs: 0,
        }
    }

    /// A lock on an operator's region of `frame`, tracked from this frame on.
    pub fn on_region(track_id: u32, frame: &Frame, region: BBox) -> Result<TargetLock, TrackError> {
        let tracker = start_tracker(frame, region)?;
        Ok(TargetLock {
            track_id,
            class_id: None,
            tracker: Some(tracker),
            init_on: None,
            last: None,
            last_seen: Some(region),
            unverified_runs: 0,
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
    /// while the tracker has no estimate). The state is the wire's: the tracker's
    /// `TrackerState`, or its candidate's `CandidateState` while no tracker runs.
    pub fn last(&self) -> Option<(BBox, TrackState, f32)> {
        self.last
    }

    /// Restarts the tracker on `candidate`'s box (from the detector run at
    /// `detected_at_us`) at the next frame: the target is where the candidate is.
    fn restart_on(&mut self, candidate: &Candidate, detected_at_us: Option<i64>) {
        self.last_seen = Some(candidate.bbox_in_image);
        self.init_on = Some(Restart::of(candidate, detected_at_us));
        self.unverified_runs = 0;
    }

    /// Counts a detector run in which no detection of the lock's class covered the
    /// measuring tracker; true once [`MAX_UNVERIFIED_RUNS`] have come in a row.
    fn drifted_after_unverified_run(&mut self) -> bool {
        self.unverified_runs += 1;
        self.unverified_runs >= MAX_UNVERIFIED_RUNS
    }

    /// Checks the lock against the candidates of the detector run just made (see the
    /// module doc for the rules).
    /// `detected_at_us` is the capture time of the frame the detector ran on.
    pub fn after_detection(
        &mut self,
        candidates: &CandidateTracker,
        detected_at_us: Option<i64>,
    ) -> Handoff {
        let Some(class_id) = self.class_id else {
            return Handoff::Kept;
        };
        let tracked = self
            .last
            .filter(|(_, state, _)| *state != TrackState::Lost)
            .map(|(b, _, _)| b);
        // The lock's class is the one the operator chose: a candidate the candidate
        // tracker has since matched to a detection of another class (its id wandered
        // onto a car beside the walker) is no longer the lock's.
        let own = candidates
            .get(self.track_id)
            .filter(|own| own.class_id == class_id);
        // The tracker measured the target this frame: the candidate of the lock's class
        // that covers its box best is the target, whatever id the candidate tracker gave
        // it. Among look-alikes crossing (players of one team) the candidates' ids can
        // swap between detector runs; the tracker's appearance model does not.
        let measured = self
            .last
            .filter(|(_, state, _)| *state == TrackState::Locked)
            .map(|(b, _, _)| b);
        if let Some(b) = measured
            && let Some(under) = candidates
                .candidates()
                .iter()
                .filter(|c| {
                    c.class_id == class_id
                        && matches!(
                            c.state,
                            CandidateState::Confirmed | CandidateState::Tentative
                        )
                })
                .map(|c| (b.iou(&c.bbox_in_image), c))
                .filter(|(overlap, _)| *overlap >= VERIFY_IOU)
                .max_by(|(x, _), (y, _)| x.total_cmp(y))
                .map(|(_, c)| c)
        {
            self.last_seen = Some(under.bbox_in_image);
            self.unverified_runs = 0;
            if under.track_id == self.track_id {
                return Handoff::Kept;
            }
            // ... unless the lock's own candidate was matched steadily this run, away
            // from the tracker: its id did not move, so it is the tracker that moved,
            // onto a look-alike passing in front of the target.
            if let Some(own) = own.filter(|own| {
                own.state == CandidateState::Confirmed
                    && own.steady
                    && b.iou(&own.bbox_in_image) < VERIFY_IOU
            }) {
                self.restart_on(own, detected_at_us);
                tracing::debug!(
                    track_id = self.track_id,
                    "tracker left its steady candidate: restarted on it"
                );
                return Handoff::Restarted;
            }
            // ... and a look-alike's candidate matched steadily this run has followed
            // its own object: while the lock's own candidate is only missed (coasting:
            // the target may be behind the look-alike), the tracker covering the
            // look-alike does not make it the target.
            if under.steady && own.is_some_and(|own| own.state == CandidateState::Coasting) {
                tracing::debug!(
                    track_id = self.track_id,
                    other = under.track_id,
                    "own candidate missed, a steady look-alike under the tracker: id kept"
                );
                return Handoff::Kept;
            }
            let from = self.track_id;
            self.track_id = under.track_id;
            tracing::debug!(
                from,
                to = under.track_id,
                "lock follows its tracker onto the candidate under it"
            );
            return Handoff::Adopted {
                from,
                to: under.track_id,
            };
        }
        // Not measured (or nothing covers the tracker): the lock's own candidate decides.
        match own {
            Some(own)
                if matches!(
                    own.state,
                    CandidateState::Confirmed | CandidateState::Tentative
                ) =>
            {
                let agrees = tracked.is_some_and(|b| b.iou(&own.bbox_in_image) >= VERIFY_IOU)
                    || measured
                        .is_some_and(|b| b.inside_fraction(&own.bbox_in_image) >= VERIFY_INSIDE);
                // A tracker that measured the target this frame is not pulled across the
                // image by its candidate: a candidate far from it took another object's
                // detection (no candidate covers the tracker's box, see above).
                let far_from_measured = measured.is_some_and(|b| {
                    let ((bx, by), (cx, cy)) = (b.center(), own.bbox_in_image.center());
                    (bx - cx).hypot(by - cy) > RESTART_GATE_SIZES * b.width.min(b.height)
                });
                let kept = if agrees {
                    self.unverified_runs = 0;
                    true
                } else {
                    // ... unless that has gone on too long: then the tracker drifted.
                    far_from_measured && !self.drifted_after_unverified_run()
                };
                if kept {
                    if far_from_measured {
                        tracing::debug!(
                            track_id = self.track_id,
                            "candidate far from the measuring tracker: tracker kept"
                        );
                    }
                    Handoff::Kept
                } else {
                    self.restart_on(own, detected_at_us);
                    tracing::debug!(
                        track_id = self.track_id,
                        "tracker disagrees with the candidate: restarted on it"
                    );
                    Handoff::Restarted
                }
            }
            Some(own) if own.state == CandidateState::Coasting => Handoff::Kept,
            _ => {
                let from = self.track_id;
                let same_class = candidates.candidates().iter().filter(|c| {
                    c.state == CandidateState::Confirmed
                        && c.class_id == class_id
                        && c.track_id != from
                });
                if let Some(b) = tracked {
                    let under = same_class
                        .clone()
                        .filter(|c| b.iou(&c.bbox_in_image) >= VERIFY_IOU)
                        .max_by(|x, y| b.iou(&x.bbox_in_image).total_cmp(&b.iou(&y.bbox_in_image)));
                    if let Some(c) = under {
                        self.track_id = c.track_id;
                        self.last_seen = Some(c.bbox_in_image);
                        self.unverified_runs = 0;
                        tracing::info!(
                            from,
                            to = c.track_id,
                            "lock adopted the candidate under its tracker"
                        );
                        return Handoff::Adopted {
                            from,
                            to: c.track_id,
                        };
                    }
                    // A tracker that no detection of the lock's class has covered for
                    // several runs is following something else: re-acquire below.
                    if !self.drifted_after_unverified_run() {
                        return Handoff::Kept;
                    }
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
                        self.restart_on(c, detected_at_us);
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
        if let Some(restart) = self.init_on.take() {
            let at_us = i64::try_from(frame.captured_at_us).unwrap_or(i64::MAX);
            match start_tracker(frame, restart.at(at_us)) {
                Ok(tracker) => self.tracker = Some(tracker),
                Err(error) => {
                    tracing::debug!(track_id = self.track_id, %error, "tracker not started on the candidate")
                }
            }
        }
        self.last = match self.tracker.as_mut().map(|tracker| tracker.update(frame)) {
            Some(Ok(estimate)) => estimate
                .bbox_in_image
                .map(|b| (b, estimate.state.into(), estimate.confidence)),
            Some(Err(error)) => {
                tracing::debug!(%error, "tracker update failed");
                None
            }
            None => candidates
                .get(self.track_id)
                .map(|c| (c.bbox_in_image, c.state.into(), c.confidence)),
        };
        if let Some((b, TrackState::Locked, _)) = self.last {
            self.last_seen = Some(b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::candidates::{CandidateConfig, DEFAULT_MAX_COAST_UPDATES};
    use crate::vision::detect::Detection;

    fn det(class_id: usize, x: f32, y: f32) -> Detection {
        Detection {
            class_id,
            confidence: 0.9,
            bbox_in_image: BBox::new(x, y, 20.0, 20.0),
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
        let mut lock = TargetLock::on_candidate(&candidates.candidates()[0], None);
        // No frame seen yet: the tracker has no box, so the candidate's box restarts it.
        fed(&mut candidates, &[det(1, 102.0, 100.0)], 1);
        assert_eq!(lock.after_detection(&candidates, None), Handoff::Restarted);
        // Coasting: the tracker is left alone.
        fed(&mut candidates, &[], 1);
        assert_eq!(lock.after_detection(&candidates, None), Handoff::Kept);
        assert_eq!(lock.track_id(), 1);
    }

    #[test]
    fn a_measuring_tracker_no_detection_confirms_is_restarted_after_a_few_runs() {
        let mut candidates = CandidateTracker::new(CandidateConfig::default());
        fed(&mut candidates, &[det(1, 100.0, 100.0)], 3);
        let mut lock = TargetLock::on_candidate(&candidates.candidates()[0], None);
        // The tracker measures something far from its candidate, which the detector
        // keeps seeing where it was: a crossing look-alike's detection, for a run or
        // two (the tracker is kept), then the tracker's own drift (restarted).
        let elsewhere = BBox::new(300.0, 300.0, 20.0, 20.0);
        for run in 1..=MAX_UNVERIFIED_RUNS {
            lock.last = Some((elsewhere, TrackState::Locked, 0.9));
            fed(&mut candidates, &[det(1, 100.0, 100.0)], 1);
            let handoff = lock.after_detection(&candidates, None);
            if run < MAX_UNVERIFIED_RUNS {
                assert_eq!(handoff, Handoff::Kept, "run {run}");
            } else {
                assert_eq!(handoff, Handoff::Restarted, "run {run}");
            }
        }
        assert_eq!(lock.track_id(), 1);
    }

    #[test]
    fn a_missed_target_keeps_its_id_from_a_steady_look_alike_under_the_tracker() {
        // Target and look-alike tracked apart; then the target is missed (behind the
        // look-alike) while the tracker's box covers the look-alike, matched steadily.
        let setup = || {
            let mut candidates = CandidateTracker::new(CandidateConfig::default());
            let target = det(1, 100.0, 100.0);
            let look_alike = det(1, 160.0, 100.0);
            fed(&mut candidates, &[target, look_alike.clone()], 3);
            let (own, other) = (
                candidates.candidates()[0].track_id,
                candidates.candidates()[1].track_id,
            );
            let mut lock = TargetLock::on_candidate(&candidates.candidates()[0], None);
            lock.last = Some((look_alike.bbox_in_image, TrackState::Locked, 0.9));
            (candidates, lock, look_alike, own, other)
        };
        let (mut candidates, mut lock, look_alike, own, _) = setup();
        fed(&mut candidates, std::slice::from_ref(&look_alike), 1);
        assert_eq!(candidates.get(own).unwrap().state, CandidateState::Coasting);
        assert_eq!(lock.after_detection(&candidates, None), Handoff::Kept);
        assert_eq!(lock.track_id(), own);
        // Once the target's candidate is gone, the candidate under the tracker lends
        // the lock its id as before.
        let (mut candidates, mut lock, look_alike, own, other) = setup();
        for _ in 0..=DEFAULT_MAX_COAST_UPDATES + 1 {
            lock.last = Some((look_alike.bbox_in_image, TrackState::Locked, 0.9));
            fed(&mut candidates, std::slice::from_ref(&look_alike), 1);
            lock.after_detection(&candidates, None);
        }
        assert!(candidates.get(own).is_none());
        assert_eq!(lock.track_id(), other);
    }

    #[test]
    fn a_measuring_tracker_inside_its_merged_candidate_is_kept() {
        let person = |x: f32, y: f32, w: f32, h: f32| Detection {
            class_id: 1,
            confidence: 0.9,
            bbox_in_image: BBox::new(x, y, w, h),
        };
        let mut candidates = CandidateTracker::new(CandidateConfig::default());
        fed(&mut candidates, &[person(100.0, 100.0, 40.0, 80.0)], 3);
        let own = candidates.candidates()[0].track_id;
        let mut lock = TargetLock::on_candidate(&candidates.candidates()[0], None);
        // A team-mate overlaps the target from below: the detector boxes both as one
        // person, and the target's candidate takes that box.
        let tracker_box = BBox::new(100.0, 100.0, 40.0, 80.0);
        for run in 0..6 {
            lock.last = Some((tracker_box, TrackState::Locked, 0.9));
            fed(&mut candidates, &[person(82.0, 100.0, 76.0, 150.0)], 1);
            assert_eq!(
                lock.after_detection(&candidates, None),
                Handoff::Kept,
                "run {run}"
            );
        }
        // By IoU alone the two disagree, and the candidate's centre is near enough
        // for a restart there.
        let candidate = candidates.get(own).unwrap().bbox_in_image;
        assert!(tracker_box.iou(&candidate) < VERIFY_IOU, "{candidate:?}");
        assert!(tracker_box.inside_fraction(&candidate) >= VERIFY_INSIDE);
        assert!(
            tracker_box.center_distance(&candidate)
                <= RESTART_GATE_SIZES * tracker_box.width.min(tracker_box.height)
        );
        // A tracker that has lost the target is restarted on the candidate as before.
        lock.last = Some((tracker_box, TrackState::Coasting, 0.5));
        fed(&mut candidates, &[person(82.0, 100.0, 76.0, 150.0)], 1);
        assert_eq!(lock.after_detection(&candidates, None), Handoff::Restarted);
        assert_eq!(lock.track_id(), own);
    }

    #[test]
    fn a_tracker_that_left_its_steady_candidate_is_restarted_on_it() {
        let mut candidates = CandidateTracker::new(CandidateConfig::default());
        let target = det(1, 100.0, 100.0);
        let look_alike = det(1, 160.0, 100.0);
        fed(&mut candidates, &[target.clone(), look_alike.clone()], 3);
        let own = candidates.candidates()[0].track_id;
        let other = candidates.candidates()[1].track_id;
        let mut lock = TargetLock::on_candidate(&candidates.candidates()[0], None);
        // The tracker measures the look-alike, whose candidate covers its box, while
        // the lock's own candidate is detected where it was: the tracker moved.
        lock.last = Some((look_alike.bbox_in_image, TrackState::Locked, 0.9));
        fed(&mut candidates, &[target.clone(), look_alike.clone()], 1);
        assert!(candidates.get(own).is_some_and(|c| c.steady));
        assert_eq!(lock.after_detection(&candidates, None), Handoff::Restarted);
        assert_eq!(lock.track_id(), own);
        // The lock's own candidate missed, and the look-alike's matched off its
        // prediction (not steady: ids may have moved): the lock follows its tracker.
        let moved = det(1, 172.0, 100.0);
        lock.last = Some((moved.bbox_in_image, TrackState::Locked, 0.9));
        fed(&mut candidates, &[moved], 1);
        assert!(candidates.get(own).is_some_and(|c| !c.steady));
        assert!(candidates.get(other).is_some_and(|c| !c.steady));
        assert_eq!(
            lock.after_detection(&candidates, None),
            Handoff::Adopted {
                from: own,
                to: other
            }
        );
    }

    #[test]
    fn a_candidate_reclassed_as_something_else_is_not_the_lock_any_more() {
        let mut candidates = CandidateTracker::new(CandidateConfig::default());
        fed(&mut candidates, &[det(1, 100.0, 100.0)], 3);
        let mut lock = TargetLock::on_candidate(&candidates.candidates()[0], None);
        // The candidate's id wanders onto a detection of another class (a car beside
        // the walker) until it votes that class.
        for _ in 0..20 {
            if candidates.get(1).is_some_and(|c| c.class_id == 2) {
                break;
            }
            fed(&mut candidates, &[det(2, 100.0, 100.0)], 1);
        }
        assert_eq!(candidates.get(1).map(|c| c.class_id), Some(2));
        // Without a tracker box, the lock's own candidate would restart it; a
        // candidate of another class does not, and the lock keeps the operator's class.
        assert_eq!(lock.after_detection(&candidates, None), Handoff::Kept);
        assert_eq!(lock.class_id(), Some(1));
    }

    #[test]
    fn a_lost_lock_reacquires_the_nearest_confirmed_candidate_of_its_class() {
        let config = CandidateConfig {
            max_coast_updates: 2,
            ..CandidateConfig::default()
        };
        let mut candidates = CandidateTracker::new(config);
        fed(&mut candidates, &[det(1, 100.0, 100.0)], 3);
        let mut lock = TargetLock::on_candidate(&candidates.candidates()[0], None);
        assert_eq!(lock.class_id(), Some(1));
        // The target leaves: its candidate coasts, is lost and removed; nothing to take yet.
        for _ in 0..4 {
            fed(&mut candidates, &[], 1);
            assert_eq!(lock.after_detection(&candidates, None), Handoff::Kept);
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
            lock.after_detection(&candidates, None),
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
            lock.after_detection(&candidates, None),
            Handoff::Reacquired { from: 1, to: near }
        );
        assert_eq!(lock.track_id(), near);
        // Now its own candidate again: verified against it like any lock.
        fed(&mut candidates, &back, 1);
        assert_eq!(
            lock.after_detection(&candidates, None),
            Handoff::Restarted,
            "no frame tracked yet"
        );
    }
}
