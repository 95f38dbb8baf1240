//! Candidate tracks: detections across frames become candidates with stable ids, so
//! the operator sees `#3 person 0.91` and can pick one; an auto-lock policy picks one
//! when no operator is connected.
//!
//! Each candidate carries a constant-velocity Kalman filter over its box (centre and
//! size, with their rates). Every detector run, predicted boxes and new detections are
//! paired by an optimal assignment (Hungarian method) on `1 - IoU`, gated by a minimum
//! IoU. A target that moves more than its own size between detector runs (the
//! detector runs on every 5th frame, so 15-20 px per frame is 75-100 px) overlaps no
//! prediction, so a second gate pairs same-class boxes by centre distance, within a
//! few box sizes plus the candidate's own predicted motion; such pairs cost more than
//! any overlapping pair, so overlap still wins. A coasting candidate (missed last
//! update) pairs by distance only within its filter's own uncertainty as well
//! (`motion_gate`, a Mahalanobis gate as SORT-style trackers use): while it is hidden,
//! a newcomer where it could not have got to is a new candidate, not its id. A matched
//! candidate of an inert class (`with_inert_classes`: people and boats carry their
//! momentum through a run) is held to the same gate around its prediction, or around
//! that prediction mirrored about its last position, where one that turned back
//! lands: a player the detector missed does not take a team-mate's box a few hundred
//! pixels away. A thrown life ring may turn back anywhere within a run, so a matched
//! one of a class not named inert keeps the distance gate alone.
//!
//! Detections are associated in two rounds, as ByteTrack does (Zhang et al., ECCV
//! 2022): those scoring at least `min_confidence` first, as above, and may start new
//! candidates; then the weaker ones (the detector is asked for boxes down to
//! [`DEFAULT_LOW_CONFIDENCE`]) pair only with the confirmed or coasting candidates
//! left over, and only by overlap (`low_min_iou`). A person half hidden by a
//! team-mate or a pole scores low but is still where their candidate predicts: the
//! candidate stays matched instead of coasting, so its id is not left for a
//! look-alike's detection to take. A weak detection says where a candidate is, not
//! what: it moves the box but leaves the class votes and the confidence alone, and it
//! never starts a candidate. Lifecycle ([`CandidateState`], named as on the wire):
//! `tentative` (fewer than `confirm_hits` matches; dropped at its first miss) ->
//! `confirmed` (matched this update) <-> `coasting` (missed, box predicted) ->
//! `lost` (missed more than `max_coast_updates` times running; reported once, then
//! removed). Ids are never reused within one tracker. Frames in, candidates out: no I/O.

use seatrack_common::wire::{self, BoxPx, ImageSize, TrackState, VelocityPx};

use super::detect::Detection;
use super::geometry::BBox;
use super::kalman::{CandidateKalman, CandidateNoise};

mod assignment;

pub use assignment::hungarian;

/// Default number of matched updates before a candidate is confirmed.
pub const DEFAULT_CONFIRM_HITS: u32 = 3;
/// Default number of consecutive missed updates a confirmed candidate coasts through.
pub const DEFAULT_MAX_COAST_UPDATES: u32 = 10;
/// Default minimum IoU between a prediction and a detection to pair them by overlap.
pub const DEFAULT_MIN_IOU: f32 = 0.1;
/// Default reach of the distance gate, in sizes of the predicted box (its larger side).
pub const DEFAULT_JUMP_SIZES: f32 = 2.5;
/// Default reach of the distance gate, in lengths of the candidate's predicted motion
/// since the last update (a reversal lands up to twice its motion from the prediction).
pub const DEFAULT_JUMP_MOTIONS: f32 = 2.0;
/// IoU of a candidate's prediction with the detection it was matched to, at or above
/// which the match is [`Candidate::steady`]: the candidate followed one object.
pub const STEADY_IOU: f32 = 0.5;
/// Default gate of a candidate's distance pairs: the squared Mahalanobis distance of
/// the detection's centre under the candidate filter's predicted covariance, at 99 %
/// of chi-square with 2 degrees of freedom.
pub const DEFAULT_MOTION_GATE: f32 = 9.21;
/// Default score a detection needs to pair in the first round and to start a
/// candidate: the detector's own default threshold.
pub const DEFAULT_MIN_CONFIDENCE: f32 = super::detect::DEFAULT_CONFIDENCE_THRESHOLD;
/// The lowest score the edge asks the detector for (ByteTrack's low bound): the
/// detections between this and `min_confidence` only keep existing candidates matched.
pub const DEFAULT_LOW_CONFIDENCE: f32 = 0.1;
/// Default IoU a weak detection needs with a candidate's prediction to pair with it
/// in the second round (ByteTrack's).
pub const DEFAULT_LOW_MIN_IOU: f32 = 0.5;
/// Default bound on how much a detection's width and height may differ from a
/// candidate's predicted ones (as a factor, either way) for the two to pair.
pub const DEFAULT_MAX_SIZE_RATIO: f32 = 2.0;

/// Tuning of the candidate tracker.
#[derive(Debug, Clone, PartialEq)]
pub struct CandidateConfig {
    pub confirm_hits: u32,
    pub max_coast_updates: u32,
    pub min_iou: f32,
    /// Distance gate for same-class pairs that do not overlap enough: centres within
    /// `jump_sizes` box sizes plus `jump_motions` times the predicted motion.
    pub jump_sizes: f32,
    pub jump_motions: f32,
    /// A detection pairs with a candidate only when its width and its height are each
    /// within this factor of the candidate's predicted ones (DeepSORT gates on the
    /// box's height and aspect ratio for the same reason): one detection boxing two
    /// people who overlap is not either of them, and absorbed it would widen the
    /// candidate's box and with it the distance gate above.
    pub max_size_ratio: f32,
    /// A coasting candidate pairs with a detection it does not overlap only when the
    /// detection's centre is within this squared Mahalanobis distance of its
    /// prediction, under its filter's own uncertainty (which grows the longer it goes
    /// unseen): a hidden walker's id does not pass to a newcomer where he could not
    /// have got to. A matched candidate of an inert class is held to it too, around
    /// its prediction or that prediction mirrored about its last position (it
    /// turned back): a missed player's id does not pass to a team-mate's box beside
    /// him.
    pub motion_gate: f32,
    /// Detections scoring at least this pair in the first round and may start a
    /// candidate; weaker ones pair in the second round only.
    pub min_confidence: f32,
    /// IoU with a leftover candidate's prediction a weak detection needs to pair.
    pub low_min_iou: f32,
    /// Extra assignment cost for pairing a detection with a candidate of another
    /// class (the classifier may flicker; a same-class pair wins a close call).
    pub class_switch_cost: f32,
    /// The noise of each candidate's Kalman filter.
    pub noise: CandidateNoise,
    /// Weight of the newest detection in the smoothed confidence (0..1).
    pub confidence_smoothing: f32,
}

impl Default for CandidateConfig {
    fn default() -> CandidateConfig {
        CandidateConfig {
            confirm_hits: DEFAULT_CONFIRM_HITS,
            max_coast_updates: DEFAULT_MAX_COAST_UPDATES,
            min_iou: DEFAULT_MIN_IOU,
            jump_sizes: DEFAULT_JUMP_SIZES,
            jump_motions: DEFAULT_JUMP_MOTIONS,
            max_size_ratio: DEFAULT_MAX_SIZE_RATIO,
            motion_gate: DEFAULT_MOTION_GATE,
            min_confidence: DEFAULT_MIN_CONFIDENCE,
            low_min_iou: DEFAULT_LOW_MIN_IOU,
            class_switch_cost: 0.3,
            noise: CandidateNoise::default(),
            confidence_smoothing: 0.5,
        }
    }
}

/// Where a candidate is in its lifecycle; the wire's `TrackState` of the same name
/// when a message is built.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CandidateState {
    /// Matched fewer than `confirm_hits` times; never offered for locking.
    Tentative,
    /// Matched this update.
    Confirmed,
    /// Missed this update; its box is the prediction.
    Coasting,
    /// Missed more than `max_coast_updates` times running; reported once, then removed.
    Lost,
}

impl From<CandidateState> for TrackState {
    fn from(state: CandidateState) -> TrackState {
        match state {
            CandidateState::Tentative => TrackState::Tentative,
            CandidateState::Confirmed => TrackState::Confirmed,
            CandidateState::Coasting => TrackState::Coasting,
            CandidateState::Lost => TrackState::Lost,
        }
    }
}

/// One candidate as the rest of the edge sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    pub track_id: u32,
    pub class_id: usize,
    /// Smoothed detector confidence, 0..1.
    pub confidence: f32,
    /// The filtered box (the prediction while coasting), image pixels.
    pub bbox_in_image: BBox,
    pub velocity: VelocityPx,
    pub state: CandidateState,
    /// Matched updates in total, and missed updates in a row.
    pub hits: u32,
    pub misses: u32,
    /// Matched this update to a detection its prediction overlapped by IoU >=
    /// [`STEADY_IOU`]: its id did not jump to another object in this update (a
    /// swap among look-alikes pairs it with a detection away from its prediction).
    pub steady: bool,
}

impl Candidate {
    /// The candidate as a wire [`wire::Track`], with its class named from `class_names`.
    pub fn to_wire(&self, class_names: &[String], image: ImageSize) -> wire::Track {
        wire::Track {
            track_id: self.track_id,
            class: class_names
                .get(self.class_id)
                .cloned()
                .unwrap_or_else(|| "unknown".to_owned()),
            confidence: self.confidence,
            bbox_in_image: BoxPx::from(self.bbox_in_image),
            bbox_norm: BoxPx::from(self.bbox_in_image).to_norm(image),
            velocity: self.velocity,
            state: self.state.into(),
        }
    }
}

/// The assignment cost of a pair that is no pair (the assignment needs finite costs).
const NO_PAIR: f64 = 1e6;

/// Which round of the association a detection paired in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Round {
    /// At least `min_confidence`.
    Strong,
    /// Below it: only keeps a candidate matched.
    Weak,
}

#[derive(Debug, Clone)]
struct Slot {
    candidate: Candidate,
    filter: CandidateKalman,
    /// Smoothed confidence per class, so a flickering classifier settles on the
    /// class seen most confidently.
    class_votes: Vec<f32>,
}

/// Keeps the candidates of one camera stream.
#[derive(Debug, Clone)]
pub struct CandidateTracker {
    config: CandidateConfig,
    /// The class ids held to the motion gate when matched ([`Self::with_inert_classes`]).
    inert_classes: Vec<usize>,
    slots: Vec<Slot>,
    next_track_id: u32,
    snapshot: Vec<Candidate>,
}

impl CandidateTracker {
    pub fn new(config: CandidateConfig) -> CandidateTracker {
        CandidateTracker {
            config,
            inert_classes: Vec::new(),
            slots: Vec::new(),
            next_track_id: 1,
            snapshot: Vec::new(),
        }
    }

    /// The same tracker with `class_ids` as its inert classes: those whose objects
    /// carry their momentum through a detector run (people, boats: `VisionCore`
    /// resolves `VisionConfig::inert_class_names` against the detector's classes), so
    /// a matched candidate's distance pairs are held to `motion_gate`. Others (a
    /// thrown life ring, debris in the surf) may turn back anywhere within a run, and
    /// a matched one keeps the distance gate alone. None by default.
    pub fn with_inert_classes(mut self, class_ids: Vec<usize>) -> CandidateTracker {
        self.inert_classes = class_ids;
        self
    }

    pub fn config(&self) -> &CandidateConfig {
        &self.config
    }

    /// The class ids held to the motion gate when matched.
    pub fn inert_classes(&self) -> &[usize] {
        &self.inert_classes
    }

    /// Advances every candidate by `dt_s` seconds and folds in one detector run's
    /// detections (strong ones first, then weak ones: see the module's doc); returns
    /// all candidates (including those lost in this update, reported once), ordered
    /// by track id.
    pub fn update(&mut self, detections: &[Detection], dt_s: f32) -> &[Candidate] {
        let dt_s = if dt_s.is_finite() && dt_s > 0.0 {
            dt_s
        } else {
            0.0
        };
        // Candidates reported lost last time are gone now.
        self.slots
            .retain(|s| s.candidate.state != CandidateState::Lost);
        for slot in &mut self.slots {
            slot.filter.predict(dt_s, &self.config.noise);
        }
        let (detections, weak): (Vec<&Detection>, Vec<&Detection>) = detections
            .iter()
            .filter(|d| d.bbox_in_image.is_valid() && d.confidence.is_finite())
            .partition(|d| d.confidence >= self.config.min_confidence);

        let predicted: Vec<BBox> = self.slots.iter().map(|s| s.filter.bbox()).collect();
        let cost: Vec<Vec<f64>> = predicted
            .iter()
            .zip(&self.slots)
            .map(|(p, slot)| {
                let v = slot.filter.velocity();
                let motion = v.x_px_s.hypot(v.y_px_s) * dt_s;
                let reach = self.config.jump_sizes * p.width.max(p.height)
                    + self.config.jump_motions * motion;
                detections
                    .iter()
                    .map(|d| {
                        if !similar_size(p, &d.bbox_in_image, self.config.max_size_ratio) {
                            return NO_PAIR;
                        }
                        let overlap = p.iou(&d.bbox_in_image);
                        let same_class = d.class_id == slot.candidate.class_id;
                        if overlap >= self.config.min_iou {
                            let switch = if same_class {
                                0.0
                            } else {
                                self.config.class_switch_cost
                            };
                            f64::from(1.0 - overlap + switch)
                        } else {
                            let ((px, py), (dx, dy)) = (p.center(), d.bbox_in_image.center());
                            let distance = (dx - px).hypot(dy - py);
                            // Above every overlapping pair's cost (at most 1 + switch).
                            if same_class
                                && distance <= reach
                                && self.plausible(slot, (dx, dy), dt_s)
                            {
                                f64::from(
                                    1.0 + self.config.class_switch_cost + distance / reach.max(1.0),
                                )
                            } else {
                                NO_PAIR
                            }
                        }
                    })
                    .collect()
            })
            .collect();
        let assignment = hungarian(&cost);
        let mut detection_used = vec![false; detections.len()];
        let mut slot_matched = vec![false; self.slots.len()];
        for (slot_index, detection_index) in assignment.into_iter().enumerate() {
            if let Some(j) = detection_index.filter(|&j| cost[slot_index][j] < NO_PAIR) {
                detection_used[j] = true;
                slot_matched[slot_index] = true;
                self.absorb(slot_index, detections[j], Round::Strong);
            }
        }
        self.pair_weak(&predicted, &weak, &mut slot_matched);
        for (slot, matched) in self.slots.iter_mut().zip(&slot_matched) {
            let c = &mut slot.candidate;
            if *matched {
                continue;
            }
            c.misses += 1;
            c.steady = false;
            // Unseen, its size is not measured: the rate learnt while it was would
            // shrink or swell the box over the runs it coasts, past the size its
            // object's next detection can pair with (`max_size_ratio`).
            slot.filter.hold_size();
            let previous = c.state;
            c.state = match c.state {
                CandidateState::Tentative => CandidateState::Lost,
                _ if c.misses > self.config.max_coast_updates => CandidateState::Lost,
                _ => CandidateState::Coasting,
            };
            if previous != c.state && previous != CandidateState::Tentative {
                tracing::info!(track_id = c.track_id, from = ?previous, to = ?c.state, "candidate state");
            }
        }
        // Tentative candidates that missed are dropped silently (never offered).
        self.slots.retain(|s| {
            !(s.candidate.state == CandidateState::Lost
                && s.candidate.hits < self.config.confirm_hits)
        });
        for (j, d) in detections.iter().enumerate() {
            if !detection_used[j] {
                self.spawn(d);
            }
        }
        for slot in &mut self.slots {
            slot.candidate.bbox_in_image = slot.filter.bbox();
            slot.candidate.velocity = slot.filter.velocity();
        }
        self.snapshot.clear();
        self.snapshot
            .extend(self.slots.iter().map(|s| s.candidate.clone()));
        self.snapshot.sort_by_key(|c| c.track_id);
        &self.snapshot
    }

    /// The candidates after the last update, ordered by track id.
    pub fn candidates(&self) -> &[Candidate] {
        &self.snapshot
    }

    /// The candidate with `track_id`, if it is still alive.
    pub fn get(&self, track_id: u32) -> Option<&Candidate> {
        self.snapshot.iter().find(|c| c.track_id == track_id)
    }

    /// Whether `slot`'s candidate could have moved to a detection centred at
    /// `(dx, dy)` in `dt_s` seconds (its box does not overlap the prediction): within
    /// `motion_gate` of its prediction; or, unless it is coasting, of its prediction
    /// mirrored about its last position, where an inert target that turned back
    /// lands (a coasting candidate's last position is itself a prediction, so it has
    /// no reversal to go by); or, for a class not among the inert classes, anywhere
    /// unless it is coasting.
    fn plausible(&self, slot: &Slot, (dx, dy): (f32, f32), dt_s: f32) -> bool {
        let coasting = slot.candidate.state == CandidateState::Coasting;
        if !coasting && !self.inert_classes.contains(&slot.candidate.class_id) {
            // Thrown or carried: it may be anywhere its reach allows.
            return true;
        }
        let (gate, noise) = (self.config.motion_gate, &self.config.noise);
        if slot.filter.center_gate(dx, dy, noise) <= gate {
            return true;
        }
        if coasting {
            return false;
        }
        // Mirroring the prediction is testing the mirrored detection against it.
        let v = slot.filter.velocity();
        let (mx, my) = (dx + 2.0 * v.x_px_s * dt_s, dy + 2.0 * v.y_px_s * dt_s);
        slot.filter.center_gate(mx, my, noise) <= gate
    }

    /// The second round: the confirmed and coasting candidates the strong detections
    /// left unmatched pair with the weak detections they overlap (same class, IoU >=
    /// `low_min_iou`, similar size), by the same optimal assignment on `1 - IoU`.
    fn pair_weak(&mut self, predicted: &[BBox], weak: &[&Detection], slot_matched: &mut [bool]) {
        let left: Vec<usize> = (0..self.slots.len())
            .filter(|&i| {
                !slot_matched[i] && self.slots[i].candidate.state != CandidateState::Tentative
            })
            .collect();
        if left.is_empty() || weak.is_empty() {
            return;
        }
        let config = &self.config;
        let cost: Vec<Vec<f64>> = left
            .iter()
            .map(|&i| {
                let p = &predicted[i];
                weak.iter()
                    .map(|d| {
                        let overlap = p.iou(&d.bbox_in_image);
                        if overlap >= config.low_min_iou
                            && d.class_id == self.slots[i].candidate.class_id
                            && similar_size(p, &d.bbox_in_image, config.max_size_ratio)
                        {
                            f64::from(1.0 - overlap)
                        } else {
                            NO_PAIR
                        }
                    })
                    .collect()
            })
            .collect();
        for (k, j) in hungarian(&cost).into_iter().enumerate() {
            if let Some(j) = j.filter(|&j| cost[k][j] < NO_PAIR) {
                slot_matched[left[k]] = true;
                self.absorb(left[k], weak[j], Round::Weak);
            }
        }
    }

    fn absorb(&mut self, slot_index: usize, d: &Detection, round: Round) {
        let config = &self.config;
        let slot = &mut self.slots[slot_index];
        slot.candidate.steady = slot.filter.bbox().iou(&d.bbox_in_image) >= STEADY_IOU;
        slot.filter.update(&d.bbox_in_image, &config.noise);
        // A weak detection moves the box; what the candidate is stays as the strong
        // ones said (a run of weak person boxes would otherwise vote the class away).
        if round == Round::Strong {
            if slot.class_votes.len() <= d.class_id {
                slot.class_votes.resize(d.class_id + 1, 0.0);
            }
            let alpha = config.confidence_smoothing.clamp(0.0, 1.0);
            for (class_id, vote) in slot.class_votes.iter_mut().enumerate() {
                let seen = if class_id == d.class_id {
                    d.confidence
                } else {
                    0.0
                };
                *vote = (1.0 - alpha) * *vote + alpha * seen;
            }
            let (best_class, _) = slot.class_votes.iter().copied().enumerate().fold(
                (d.class_id, f32::MIN),
                |best, (i, v)| {
                    if v > best.1 { (i, v) } else { best }
                },
            );
            slot.candidate.class_id = best_class;
            slot.candidate.confidence =
                (1.0 - alpha) * slot.candidate.confidence + alpha * d.confidence;
        }
        let c = &mut slot.candidate;
        c.hits += 1;
        c.misses = 0;
        let previous = c.state;
        c.state = if c.hits >= config.confirm_hits {
            CandidateState::Confirmed
        } else {
            CandidateState::Tentative
        };
        if previous != c.state {
            tracing::info!(track_id = c.track_id, from = ?previous, to = ?c.state, "candidate state");
        }
    }

    fn spawn(&mut self, d: &Detection) {
        let track_id = self.next_track_id;
        self.next_track_id = self.next_track_id.wrapping_add(1).max(1);
        let mut class_votes = vec![0.0; d.class_id + 1];
        class_votes[d.class_id] = d.confidence;
        let filter = CandidateKalman::new(&d.bbox_in_image, &self.config.noise);
        let state = if self.config.confirm_hits <= 1 {
            CandidateState::Confirmed
        } else {
            CandidateState::Tentative
        };
        let candidate = Candidate {
            track_id,
            class_id: d.class_id,
            confidence: d.confidence,
            bbox_in_image: filter.bbox(),
            velocity: filter.velocity(),
            state,
            hits: 1,
            misses: 0,
            steady: false,
        };
        tracing::trace!(track_id, class_id = d.class_id, "candidate spawned");
        self.slots.push(Slot {
            candidate,
            filter,
            class_votes,
        });
    }
}

/// Which candidate to lock when no operator is connected.
#[derive(Debug, Clone, PartialEq)]
pub struct AutoLockPolicy {
    /// Class names in order of priority; classes not listed are never auto-locked.
    pub class_priority: Vec<String>,
    /// Smoothed confidence a candidate needs.
    pub min_confidence: f32,
}

impl Default for AutoLockPolicy {
    fn default() -> AutoLockPolicy {
        // A person in the water first, then what marks one (life ring), then vessels
        // and markers; debris last.
        let class_priority = ["person", "life_ring", "boat", "buoy", "debris"]
            .map(str::to_owned)
            .to_vec();
        AutoLockPolicy {
            class_priority,
            min_confidence: 0.5,
        }
    }
}

impl AutoLockPolicy {
    /// Picks the candidate to lock among confirmed ones: keeps `current` while it is
    /// still confirmed or coasting (no flapping between equals); otherwise the
    /// highest-priority class, then the highest confidence, then the oldest id.
    pub fn choose<'a>(
        &self,
        candidates: &'a [Candidate],
        class_names: &[String],
        current: Option<u32>,
    ) -> Option<&'a Candidate> {
        if let Some(current) = current {
            let alive = candidates.iter().find(|c| {
                c.track_id == current
                    && matches!(
                        c.state,
                        CandidateState::Confirmed | CandidateState::Coasting
                    )
            });
            if alive.is_some() {
                return alive;
            }
        }
        let rank = |c: &Candidate| {
            let name = class_names.get(c.class_id)?;
            self.class_priority.iter().position(|p| p == name)
        };
        candidates
            .iter()
            .filter(|c| c.state == CandidateState::Confirmed && c.confidence >= self.min_confidence)
            .filter_map(|c| rank(c).map(|r| (r, c)))
            .min_by(|(ra, a), (rb, b)| {
                ra.cmp(rb)
                    .then(b.confidence.total_cmp(&a.confidence))
                    .then(a.track_id.cmp(&b.track_id))
            })
            .map(|(_, c)| c)
    }
}

/// Whether `b`'s width and height are each within `ratio` times (either way) of `a`'s.
fn similar_size(a: &BBox, b: &BBox, ratio: f32) -> bool {
    let within = |x: f32, y: f32| {
        let r = x.max(1.0) / y.max(1.0);
        r <= ratio && r * ratio >= 1.0
    };
    within(a.width, b.width) && within(a.height, b.height)
}

#[cfg(test)]
mod tests;
