//! Candidate ids on the shipped scenarios with the shipped detector, run as the edge
//! runs them (detector on every 5th frame at 30 fps): the target keeps one id while
//! it stays in view, even at `fast_motion`'s 15-20 px per frame with reversals.

use std::path::PathBuf;

use seatrack_edge::vision::candidates::{CandidateConfig, CandidateState, CandidateTracker};
use seatrack_edge::vision::detect::{Detector, DetectorConfig};
use seatrack_edge::vision::synthetic::scenarios;

const DETECT_EVERY: u32 = 5;

/// The ids the candidate tracker gave the scenario's target (object 0), one per
/// detector run in which a candidate overlapped the target's true box.
fn target_ids(scenario_name: &str) -> Vec<u32> {
    let scenario = scenarios::by_name(scenario_name).unwrap();
    let model = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/seatrack-det.onnx");
    let mut detector =
        Detector::open(&model, DetectorConfig::default()).expect("the shipped model loads");
    let mut candidates = CandidateTracker::new(CandidateConfig::default());
    let dt_s = DETECT_EVERY as f32 / scenario.scene.camera.fps;
    let mut ids = Vec::new();
    for frame_index in (0..scenario.frames).step_by(DETECT_EVERY as usize) {
        let (frame, truths) = scenario.render(frame_index).unwrap();
        let detections = detector.detect(&frame.color).unwrap();
        let current = candidates.update(&detections, dt_s);
        let Some(truth) = truths
            .iter()
            .find(|t| t.object_index == 0 && t.visible)
            .and_then(|t| t.bbox_in_image)
        else {
            continue;
        };
        let best = current
            .iter()
            .filter(|c| {
                matches!(
                    c.state,
                    CandidateState::Confirmed | CandidateState::Coasting
                )
            })
            .map(|c| (c.bbox_in_image.iou(&truth), c.track_id))
            .filter(|(overlap, _)| *overlap >= 0.3)
            .max_by(|a, b| a.0.total_cmp(&b.0));
        if let Some((_, track_id)) = best {
            ids.push(track_id);
        }
    }
    ids
}

#[test]
fn the_fast_moving_target_keeps_its_candidate_id() {
    let ids = target_ids("fast_motion");
    assert!(
        ids.len() >= 30,
        "the target was a confirmed candidate in only {} of 60 detector runs: {ids:?}",
        ids.len()
    );
    let switches = ids.windows(2).filter(|w| w[0] != w[1]).count();
    assert_eq!(switches, 0, "the target's candidate id changed: {ids:?}");
}
