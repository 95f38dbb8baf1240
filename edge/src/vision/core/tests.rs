//! `VisionCore` on recorded detector runs over drawn frames: auto-lock, the operator's
//! selections, following a moving target between detector runs, re-acquisition.

use opencv::core::{CV_8UC3, Mat, Rect, Scalar};
use opencv::imgproc;

use super::*;

const W: i32 = 320;
const H: i32 = 240;
const SIDE: i32 = 24;
/// Frames are 30 fps; the detector sees every 5th, as the edge's default.
const FRAME_US: i64 = 33_333;
const DETECT_EVERY: u64 = 5;

fn classes() -> Vec<String> {
    ["person", "life_ring", "boat"].map(str::to_owned).to_vec()
}

/// A blue sea with an orange square whose top-left corner is at `at`.
fn frame(seq: u64, at: Option<(i32, i32)>) -> Frame {
    let mut color =
        Mat::new_rows_cols_with_default(H, W, CV_8UC3, Scalar::new(150.0, 90.0, 30.0, 0.0))
            .unwrap();
    if let Some((x, y)) = at {
        imgproc::rectangle(
            &mut color,
            Rect::new(x, y, SIDE, SIDE),
            Scalar::new(20.0, 90.0, 240.0, 0.0),
            imgproc::FILLED,
            imgproc::LINE_8,
            0,
        )
        .unwrap();
    }
    Frame::new(color, None, seq, seq * FRAME_US as u64).unwrap()
}

fn detection(class_id: usize, (x, y): (i32, i32)) -> Detection {
    Detection {
        class_id,
        confidence: 0.9,
        bbox_in_image: BBox::new(x as f32, y as f32, SIDE as f32, SIDE as f32),
    }
}

fn run(seq: u64, detections: Vec<Detection>) -> DetectorRun {
    DetectorRun {
        frame_seq: seq,
        captured_at_us: seq as i64 * FRAME_US,
        detections,
    }
}

/// Plays `frames` through the core as the pipeline does: a detector run on every
/// `DETECT_EVERY`-th frame, applied before the next frame is tracked.
fn play(
    core: &mut VisionCore,
    frames: impl IntoIterator<Item = (u64, Option<(i32, i32)>)>,
) -> Vec<Perception> {
    let mut pending: Option<DetectorRun> = None;
    let mut out = Vec::new();
    for (seq, at) in frames {
        if let Some(detected) = pending.take() {
            core.apply_detections(&detected);
        }
        out.push(core.track(&frame(seq, at)));
        if seq % DETECT_EVERY == 0 {
            pending = Some(run(
                seq,
                at.map(|at| detection(0, at)).into_iter().collect(),
            ));
        }
    }
    out
}

fn centre_error(b: &BBox, (x, y): (i32, i32)) -> f32 {
    let (cx, cy) = b.center();
    let half = SIDE as f32 / 2.0;
    (cx - (x as f32 + half)).hypot(cy - (y as f32 + half))
}

#[test]
fn a_confirmed_candidate_is_auto_locked_and_followed_between_detector_runs() {
    let mut core = VisionCore::new(classes(), VisionConfig::default());
    // The target moves 3 px a frame to the right.
    let at = |seq: u64| Some((40 + 3 * seq as i32, 100));
    let perceptions = play(&mut core, (0..60).map(|seq| (seq, at(seq))));
    // Confirmed after three detector runs (frames 0, 5, 10), locked from then on.
    assert!(
        perceptions[..10]
            .iter()
            .all(|p| p.locked_track_id.is_none())
    );
    let first_locked = perceptions
        .iter()
        .position(|p| p.locked_track_id.is_some())
        .expect("auto-locked");
    assert!(first_locked <= 12, "locked at frame {first_locked}");
    for (seq, p) in perceptions.iter().enumerate().skip(first_locked + 1) {
        let (b, state, _) = p.locked.expect("the tracker has a box");
        assert_eq!(state, TrackState::Locked, "frame {seq}");
        let error = centre_error(&b, at(seq as u64).unwrap());
        assert!(error < 6.0, "frame {seq}: centre error {error}");
        let observation = p.observation.expect("controller input");
        assert!((observation.bbox_norm.x - b.x / W as f32).abs() < 1e-6);
        let wire = p
            .tracks
            .iter()
            .find(|t| Some(t.track_id) == p.locked_track_id)
            .expect("the locked candidate is among the tracks");
        assert_eq!(wire.state, TrackState::Locked);
        assert_eq!(wire.class, "person");
        assert_eq!(
            wire.bbox_in_image,
            BoxPx::from(b),
            "the wire carries this frame's box"
        );
    }
}

#[test]
fn release_stops_auto_lock_until_the_operator_selects_again() {
    let mut core = VisionCore::new(classes(), VisionConfig::default());
    let still = |seq| (seq, Some((100, 100)));
    play(&mut core, (0..15).map(still));
    let locked = core.locked_track_id().expect("auto-locked");
    assert_eq!(core.release(), Some(locked));
    let after = play(&mut core, (15..40).map(still));
    assert!(
        after.iter().all(|p| p.locked_track_id.is_none()),
        "nothing is auto-locked after a release"
    );
    assert!(matches!(
        core.select_track(999),
        Err(SelectError::UnknownTrack(999))
    ));
    core.select_track(locked).unwrap();
    let again = play(&mut core, (40..42).map(still));
    assert_eq!(again[1].locked_track_id, Some(locked));
}

#[test]
fn a_region_lock_is_tracked_without_a_candidate_and_named_region() {
    let mut core = VisionCore::new(classes(), VisionConfig::default());
    let first = frame(0, Some((60, 60)));
    let region = BoxPx {
        x: 60.0,
        y: 60.0,
        width: SIDE as f32,
        height: SIDE as f32,
    }
    .to_norm(image_size(&first));
    let id = core.select_region(&first, region).unwrap();
    assert_eq!(id, REGION_ID_BASE);
    // No detections at all: the region's tracker alone follows the square.
    let mut seen = Vec::new();
    for seq in 1..20u64 {
        let at = (60 + 2 * seq as i32, 60 + seq as i32);
        let p = core.track(&frame(seq, Some(at)));
        let (b, _, _) = p.locked.expect("region tracked");
        assert!(centre_error(&b, at) < 6.0, "frame {seq}");
        seen.push(p);
    }
    let last = seen.last().unwrap();
    assert_eq!(last.tracks.len(), 1);
    assert_eq!(last.tracks[0].class, "region");
    assert_eq!(last.tracks[0].track_id, REGION_ID_BASE);
    // The next region gets the next id; an empty region is refused.
    let empty = BoxNorm {
        x: 0.5,
        y: 0.5,
        width: 0.0,
        height: 0.0,
    };
    assert!(matches!(
        core.select_region(&frame(20, None), empty),
        Err(SelectError::Region(_))
    ));
    let next = core.select_region(&first, region).unwrap();
    assert_eq!(next, REGION_ID_BASE + 1);
}

#[test]
fn a_target_that_vanishes_and_returns_elsewhere_is_reacquired() {
    let mut core = VisionCore::new(classes(), VisionConfig::default());
    let mut frames: Vec<(u64, Option<(i32, i32)>)> = (0..20).map(|s| (s, Some((50, 80)))).collect();
    // Gone for 4 s (the candidate coasts out and the tracker gives up), then back on
    // the other side of the image.
    frames.extend((20..140).map(|s| (s, None)));
    frames.extend((140..200).map(|s| (s, Some((240, 150)))));
    let perceptions = play(&mut core, frames);
    let before = perceptions[19].locked_track_id.expect("locked before");
    let lost = &perceptions[139];
    assert!(
        lost.locked
            .is_none_or(|(_, state, _)| state != TrackState::Locked),
        "not measured while gone: {:?}",
        lost.locked
    );
    let back = perceptions.last().unwrap();
    let (b, state, _) = back.locked.expect("re-acquired");
    assert_eq!(state, TrackState::Locked);
    assert!(centre_error(&b, (240, 150)) < 6.0, "{b:?}");
    assert_ne!(
        back.locked_track_id,
        Some(before),
        "the returned target is a new candidate (ids are never reused)"
    );
}

#[test]
fn people_and_boats_are_the_inert_classes() {
    let core = VisionCore::new(classes(), VisionConfig::default());
    // person and boat carry their momentum; a life ring may be thrown about.
    assert_eq!(core.candidates().inert_classes(), [0, 2]);
    let none = VisionConfig {
        inert_class_names: Vec::new(),
        ..VisionConfig::default()
    };
    let core = VisionCore::new(classes(), none);
    assert!(core.candidates().inert_classes().is_empty());
}

#[test]
fn a_detector_run_is_described_with_its_handoff_lock_detections_and_candidates() {
    let mut core = VisionCore::new(classes(), VisionConfig::default());
    let at = |seq: u64| Some((40 + 3 * seq as i32, 100));
    play(&mut core, (0..20).map(|seq| (seq, at(seq))));
    let lock = core.locked_track_id().expect("auto-locked");
    // A run with the target and a ring beside it.
    let detected = run(20, vec![detection(0, (100, 100)), detection(1, (200, 50))]);
    let handoff = core.apply_detections(&detected);
    let text = core.describe_run(&detected, handoff);
    let lines: Vec<&str> = text.lines().collect();
    assert!(
        lines[0].starts_with(&format!(
            "detector run on frame 20: handoff {handoff:?}, lock #{lock}, tracker ("
        )),
        "{text}"
    );
    assert!(lines[0].ends_with("Locked"), "{text}");
    assert_eq!(lines[1], "  detection person 0.90 (100,100 24x24)");
    assert_eq!(lines[2], "  detection life_ring 0.90 (200,50 24x24)");
    let candidates: Vec<&&str> = lines[3..].iter().collect();
    assert_eq!(
        candidates.len(),
        core.candidates().candidates().len(),
        "{text}"
    );
    assert!(
        candidates
            .iter()
            .any(|l| l.starts_with(&format!("  candidate #{lock} person Confirmed steady ("))),
        "{text}"
    );
    assert!(
        candidates
            .iter()
            .any(|l| l.contains(" life_ring Tentative (200,50 24x24) v(0,0)")),
        "{text}"
    );
}
