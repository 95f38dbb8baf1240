//! The lock hand-off over the synthetic renderer with the shipped detector, through the
//! edge's own `VisionCore`: the detector every 5th frame -> candidates -> `TargetLock`
//! (CamShift+Kalman every frame), auto-locked by the default policy. As in the
//! pipeline, whose detector has its own thread, a detection is applied one frame
//! late: the run on frame k is folded into the candidates before frame k+1 is
//! tracked (the lag it has when the detector finishes within a frame). When the locked
//! target is lost (the robot turns away) the detector's candidates re-acquire it and
//! the tracker is handed the lock back.

use std::path::PathBuf;

use seatrack_common::wire::TrackState;
use seatrack_edge::config::DEFAULT_DETECT_EVERY;
use seatrack_edge::vision::BBox;
use seatrack_edge::vision::candidates::CandidateState;
use seatrack_edge::vision::core::{DetectorRun, VisionConfig, VisionCore};
use seatrack_edge::vision::detect::{Detector, DetectorConfig};
use seatrack_edge::vision::synthetic::scenarios::{self, TARGET_INDEX};
use seatrack_edge::vision::target_lock::Handoff;

/// What the lock said about one frame.
#[derive(Clone)]
struct LockSeen {
    track_id: u32,
    /// The locked candidate's class name ("region" for a region).
    class: String,
    /// The last box with its state.
    last: Option<(BBox, TrackState)>,
}

/// One frame of a run: the target's ground truth and what the lock said.
struct Step {
    frame: u32,
    visible: bool,
    truth: Option<BBox>,
    lock: Option<LockSeen>,
    /// The lock's id is a confirmed candidate (the operator sees it as a detection).
    lock_is_confirmed_candidate: bool,
}

impl Step {
    /// The lock follows the target: its box overlaps the truth by IoU >= 0.5.
    fn on_target(&self) -> bool {
        match (&self.lock, self.truth) {
            (
                Some(LockSeen {
                    last: Some((b, state)),
                    ..
                }),
                Some(t),
            ) => *state != TrackState::Lost && b.iou(&t) >= 0.5,
            _ => false,
        }
    }
}

struct Run {
    steps: Vec<Step>,
    handoffs: Vec<(u32, Handoff)>,
}

fn run(name: &str) -> Run {
    let model = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/seatrack-det.onnx");
    let mut detector =
        Detector::open(&model, DetectorConfig::default()).expect("the shipped model loads");
    let names = detector.class_names().to_vec();
    let scenario = scenarios::by_name(name).expect("shipped scenario");
    let detect_every = DEFAULT_DETECT_EVERY;
    let mut core = VisionCore::new(names.clone(), VisionConfig::default());
    let mut steps = Vec::new();
    let mut handoffs = Vec::new();
    // The last detector run, not yet applied (it is applied before the next frame).
    let mut pending: Option<DetectorRun> = None;
    for frame_index in 0..scenario.frames {
        let (frame, truths) = scenario.render(frame_index).expect("scenario renders");
        if let Some(detected) = pending.take()
            && let Some(handoff) = core.apply_detections(&detected)
            && handoff != Handoff::Kept
        {
            handoffs.push((frame_index, handoff));
        }
        core.track(&frame);
        if frame_index % detect_every == 0 {
            pending = Some(DetectorRun {
                frame_seq: frame.frame_seq,
                captured_at_us: frame.captured_at_us as i64,
                detections: detector.detect(&frame.color).expect("detect runs"),
            });
        }
        let truth = &truths[TARGET_INDEX];
        let locked = core.target_lock();
        steps.push(Step {
            frame: frame_index,
            visible: truth.visible,
            truth: truth.bbox_in_image,
            lock: locked.map(|l| {
                let class = l
                    .class_id()
                    .and_then(|c| names.get(c).cloned())
                    .unwrap_or_else(|| "region".into());
                LockSeen {
                    track_id: l.track_id(),
                    class,
                    last: l.last().map(|(b, state, _)| (b, state)),
                }
            }),
            lock_is_confirmed_candidate: locked
                .and_then(|l| core.candidates().get(l.track_id()))
                .is_some_and(|c| c.state == CandidateState::Confirmed),
        });
    }
    Run { steps, handoffs }
}

fn describe(run: &Run) -> String {
    let lock_ids: Vec<(u32, u32)> = run
        .steps
        .iter()
        .filter_map(|s| s.lock.as_ref().map(|l| (s.frame, l.track_id)))
        .filter(|(frame, _)| frame % 10 == 0)
        .collect();
    let on: Vec<u32> = run
        .steps
        .iter()
        .filter(|s| s.on_target())
        .map(|s| s.frame)
        .collect();
    format!(
        "handoffs {:?}; lock ids every 10th frame {lock_ids:?}; on target in frames {on:?}",
        run.handoffs
    )
}

/// The first frame and the frame after the end of the longest stretch in which the
/// target is not visible.
fn longest_hidden(run: &Run) -> (u32, u32) {
    let mut best = (0, 0);
    let mut start = None;
    for s in &run.steps {
        match (s.visible, start) {
            (false, None) => start = Some(s.frame),
            (true, Some(from)) => {
                if s.frame - from > best.1 - best.0 {
                    best = (from, s.frame);
                }
                start = None;
            }
            _ => {}
        }
    }
    assert!(best.1 > best.0, "the target is never hidden");
    best
}

#[test]
fn a_target_that_leaves_the_image_is_reacquired_and_the_lock_handed_back() {
    let run = run("leave_and_return");
    let why = describe(&run);
    // Before the robot turns away (frame 60) the lock is on the life ring.
    let before: Vec<&Step> = run
        .steps
        .iter()
        .filter(|s| (30..60).contains(&s.frame))
        .collect();
    assert!(
        before.iter().all(|s| s.on_target()),
        "locked on the target before it leaves: {why}"
    );
    let first_lock = before[0].lock.as_ref().expect("locked");
    assert_eq!(first_lock.class, "life_ring", "{why}");
    // It leaves the image for a while...
    let (gone, back) = longest_hidden(&run);
    assert!(
        back - gone >= 60,
        "out of sight for 2 s, longer than a candidate coasts: {gone}..{back}"
    );
    // ...longer than its candidate coasts, so the candidate is gone; once it is back,
    // the lock takes the id of the detector's new candidate on it (the tracker may
    // have found it again by colour first: then the candidate under its box is
    // adopted; if not, the candidate is re-acquired and the tracker restarted on it).
    let handed_back: Vec<&(u32, Handoff)> = run
        .handoffs
        .iter()
        .filter(|(frame, h)| {
            *frame >= gone && matches!(h, Handoff::Reacquired { .. } | Handoff::Adopted { .. })
        })
        .collect();
    assert!(
        !handed_back.is_empty(),
        "no hand-off after the target came back: {why}"
    );
    let after: Vec<&Step> = run.steps.iter().filter(|s| s.frame >= back + 30).collect();
    let on = after.iter().filter(|s| s.on_target()).count();
    assert!(
        on * 10 >= after.len() * 9,
        "on target in {on} of {} frames after its return: {why}",
        after.len()
    );
    let last = run.steps.last().expect("frames ran");
    let last_lock = last.lock.as_ref().expect("still locked at the end");
    assert_eq!(last_lock.class, "life_ring", "{why}");
    assert_ne!(
        last_lock.track_id, first_lock.track_id,
        "the first candidate is long gone: {why}"
    );
    assert!(
        last.lock_is_confirmed_candidate,
        "the lock is a live candidate again, not a stale id: {why}"
    );
    assert!(last.on_target(), "{why}");
}

#[test]
fn a_full_occlusion_by_a_boat_ends_with_the_lock_on_the_target() {
    let run = run("occlusion");
    let why = describe(&run);
    let first = run
        .steps
        .iter()
        .find_map(|s| s.lock.as_ref())
        .expect("auto-locked")
        .clone();
    assert_eq!(first.class, "person", "{why}");
    let (gone, back) = longest_hidden(&run);
    assert!(
        run.steps
            .iter()
            .filter(|s| (30..60).contains(&s.frame))
            .all(|s| s.on_target()),
        "{why}"
    );
    assert!(
        back - gone >= 15,
        "hidden for half a second or more: {gone}..{back}"
    );
    let after: Vec<&Step> = run.steps.iter().filter(|s| s.frame >= back + 30).collect();
    let on = after.iter().filter(|s| s.on_target()).count();
    assert!(
        on * 10 >= after.len() * 9,
        "on target in {on} of {} frames after the occlusion: {why}",
        after.len()
    );
    let last = run.steps.last().expect("frames ran");
    // The person is hidden about as long as a candidate coasts (10 detector runs), so
    // whether their candidate survives depends on how soon the detector sees them at
    // the boat's edge. Either way the lock ends on a live candidate on the person, and
    // a new id comes only through a hand-off to the candidate that found them again.
    assert!(
        last.lock_is_confirmed_candidate && last.lock.as_ref().is_some_and(|l| l.class == "person"),
        "{why}"
    );
    let last_id = last.lock.as_ref().map(|l| l.track_id).expect("locked");
    let handed_to = run.handoffs.iter().any(|(frame, h)| {
        *frame >= gone && matches!(h, Handoff::Adopted { to, .. } | Handoff::Reacquired { to, .. } if *to == last_id)
    });
    assert!(
        last_id == first.track_id || handed_to,
        "lock id {last_id} came from nowhere: {why}"
    );
}
