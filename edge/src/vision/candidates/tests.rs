//! Tests of the candidate tracker: its Kalman filter, the lifecycle, ids through
//! occlusions, crossings and fast motion, the weak detections' second round, and the
//! auto-lock policy.

use super::*;

fn det(class_id: usize, confidence: f32, x: f32, y: f32, w: f32, h: f32) -> Detection {
    Detection {
        class_id,
        confidence,
        bbox_in_image: BBox::new(x, y, w, h),
    }
}

#[test]
fn lifecycle_tentative_confirmed_coasting_lost() {
    let config = CandidateConfig {
        confirm_hits: 3,
        max_coast_updates: 2,
        ..CandidateConfig::default()
    };
    let mut tracker = CandidateTracker::new(config);
    let d = [det(0, 0.9, 100.0, 100.0, 20.0, 20.0)];
    let states: Vec<CandidateState> = (0..3).map(|_| tracker.update(&d, 0.1)[0].state).collect();
    assert_eq!(
        states,
        vec![
            CandidateState::Tentative,
            CandidateState::Tentative,
            CandidateState::Confirmed
        ]
    );
    assert_eq!(tracker.update(&[], 0.1)[0].state, CandidateState::Coasting);
    assert_eq!(tracker.update(&[], 0.1)[0].state, CandidateState::Coasting);
    assert_eq!(tracker.update(&[], 0.1)[0].state, CandidateState::Lost);
    assert!(tracker.update(&[], 0.1).is_empty(), "lost is reported once");
    // A tentative candidate that misses once is dropped without being offered.
    tracker.update(&d, 0.1);
    assert!(tracker.update(&[], 0.1).is_empty());
    // Ids are never reused.
    assert_eq!(tracker.update(&d, 0.1)[0].track_id, 3);
}

#[test]
fn ids_survive_a_short_occlusion_and_crossing() {
    // Two people moving towards each other at 10 Hz; B passes behind a wave crest
    // (no detection) for 4 updates around the moment they cross.
    let mut tracker = CandidateTracker::new(CandidateConfig::default());
    let mut ids_a = Vec::new();
    let mut ids_b = Vec::new();
    for k in 0..40 {
        let t = k as f32;
        let a = det(0, 0.9, 50.0 + 8.0 * t, 200.0, 30.0, 30.0);
        let b = det(0, 0.8, 400.0 - 6.0 * t, 210.0, 30.0, 30.0);
        let occluded = (18..22).contains(&k);
        let detections: Vec<Detection> = if occluded {
            vec![a.clone()]
        } else {
            vec![a.clone(), b.clone()]
        };
        let candidates = tracker.update(&detections, 0.1);
        let nearest = |target: &Detection| {
            candidates
                .iter()
                .filter(|c| c.state != CandidateState::Lost)
                .min_by(|x, y| {
                    let dist = |c: &Candidate| {
                        let (cx, cy) = c.bbox_in_image.center();
                        let (tx, ty) = target.bbox_in_image.center();
                        (cx - tx).hypot(cy - ty)
                    };
                    dist(x).total_cmp(&dist(y))
                })
                .map(|c| (c.track_id, c.state))
        };
        ids_a.push(nearest(&a).expect("a is tracked").0);
        if let Some((id, state)) = nearest(&b) {
            if occluded {
                if id != ids_a[k] {
                    assert_eq!(
                        state,
                        CandidateState::Coasting,
                        "update {k}: B coasts while hidden"
                    );
                }
            } else {
                ids_b.push(id);
            }
        }
    }
    assert!(
        ids_a.iter().all(|&id| id == ids_a[0]),
        "A keeps its id: {ids_a:?}"
    );
    assert!(
        ids_b.iter().all(|&id| id == ids_b[0]),
        "B keeps its id: {ids_b:?}"
    );
    assert_ne!(ids_a[0], ids_b[0]);
    let final_b = tracker.get(ids_b[0]).expect("B alive");
    assert_eq!(final_b.state, CandidateState::Confirmed);
    assert!(
        (final_b.velocity.x_px_s + 60.0).abs() < 5.0,
        "{:?}",
        final_b.velocity
    );
}

#[test]
fn one_detection_boxing_two_people_takes_neither_id() {
    // Two walkers 40x90 side by side, detected apart for 4 runs; then one run has a
    // single detection boxing both (150 px wide, as YOLOX gives when they overlap),
    // then they are detected apart again.
    let mut tracker = CandidateTracker::new(CandidateConfig::default());
    let apart = |t: f32| {
        vec![
            det(0, 0.9, 100.0 + t, 200.0, 40.0, 90.0),
            det(0, 0.9, 190.0 + t, 200.0, 40.0, 90.0),
        ]
    };
    for k in 0..4 {
        tracker.update(&apart(k as f32), 0.1);
    }
    let ids: Vec<u32> = tracker.candidates().iter().map(|c| c.track_id).collect();
    assert_eq!(ids.len(), 2);
    let merged = [det(0, 0.5, 100.0, 195.0, 150.0, 100.0)];
    let after_merge = tracker.update(&merged, 0.1).to_vec();
    for c in after_merge.iter().filter(|c| ids.contains(&c.track_id)) {
        assert_eq!(c.state, CandidateState::Coasting, "{c:?}");
        assert!(
            c.bbox_in_image.width < 50.0,
            "the merged box was absorbed: {c:?}"
        );
    }
    let again = tracker.update(&apart(5.0), 0.1);
    let left = again
        .iter()
        .find(|c| c.bbox_in_image.x < 150.0)
        .map(|c| c.track_id);
    let right = again
        .iter()
        .find(|c| c.bbox_in_image.x > 150.0)
        .map(|c| c.track_id);
    assert_eq!((left, right), (Some(ids[0]), Some(ids[1])));
}

#[test]
fn a_target_faster_than_its_size_keeps_its_id() {
    // A 40 px ring thrown about at 80 px per detector run (16 px/frame, detector on
    // every 5th frame at 30 fps), reversing every 4 runs: no prediction overlaps
    // the next detection, and a buoy sits still nearby. The same whether its class is
    // taken as inert or not: its reversals fall between detector runs, where the
    // mirrored prediction catches them.
    for inert_classes in [vec![], vec![1, 2]] {
        ring_keeps_its_id(
            CandidateTracker::new(CandidateConfig::default()).with_inert_classes(inert_classes),
        );
    }
}

fn ring_keeps_its_id(mut tracker: CandidateTracker) {
    let mut ring_ids = Vec::new();
    let mut x = 100.0f32;
    let mut step = 80.0f32;
    for k in 0..40 {
        if k % 4 == 0 && k > 0 {
            step = -step;
        }
        x += step;
        let ring = det(1, 0.8, x + 200.0, 220.0, 40.0, 40.0);
        let buoy = det(2, 0.9, 560.0, 300.0, 30.0, 30.0);
        let candidates = tracker.update(&[ring.clone(), buoy], 1.0 / 6.0);
        let ring_now = candidates
            .iter()
            .filter(|c| c.class_id == 1 && c.state != CandidateState::Lost)
            .collect::<Vec<_>>();
        assert_eq!(
            ring_now.len(),
            1,
            "update {k}: one ring candidate, not a new one per jump: {candidates:?}"
        );
        ring_ids.push(ring_now[0].track_id);
    }
    assert!(
        ring_ids.iter().all(|&id| id == ring_ids[0]),
        "the ring keeps its id: {ring_ids:?}"
    );
    assert_eq!(
        tracker.get(ring_ids[0]).unwrap().state,
        CandidateState::Confirmed
    );
    let buoys = tracker
        .candidates()
        .iter()
        .filter(|c| c.class_id == 2)
        .count();
    assert_eq!(buoys, 1, "the buoy is never taken for the ring");
}

/// A walker 30x65 px standing for 6 detector runs, missed for one (behind a pole),
/// then a newcomer of his size 100 px away, and then the walker again; returns the
/// ids of the newcomer's and the walker's candidates at that last run.
fn hidden_walker_and_newcomer(config: CandidateConfig) -> (u32, u32, u32) {
    let dt_s = 1.0 / 6.0;
    let walker = det(0, 0.8, 220.0, 270.0, 30.0, 65.0);
    let mut tracker = CandidateTracker::new(config);
    for _ in 0..6 {
        tracker.update(std::slice::from_ref(&walker), dt_s);
    }
    let walker_id = tracker.candidates()[0].track_id;
    tracker.update(&[], dt_s);
    let newcomer = det(0, 0.8, 120.0, 275.0, 30.0, 70.0);
    let candidates = tracker.update(std::slice::from_ref(&newcomer), dt_s);
    let newcomer_id = candidates
        .iter()
        .find(|c| c.bbox_in_image.iou(&newcomer.bbox_in_image) > 0.5)
        .map(|c| c.track_id)
        .unwrap();
    let newcomer_moved = det(0, 0.8, 128.0, 275.0, 30.0, 70.0);
    let candidates = tracker.update(&[walker.clone(), newcomer_moved], dt_s);
    let walker_now = candidates
        .iter()
        .find(|c| c.bbox_in_image.iou(&walker.bbox_in_image) > 0.5)
        .map(|c| c.track_id)
        .unwrap();
    (walker_id, newcomer_id, walker_now)
}

#[test]
fn a_coasting_candidate_keeps_its_size_and_its_object() {
    // A walker going away from the camera (his box shrinks by 4 px a run) is hidden
    // for six runs, then seen again where he stood, at the size he had. His size
    // rate is not extrapolated through the gap: unseen, the box keeps the size it
    // was last measured at (about 40 px; without the rule it coasts down to 16 px,
    // which the size gate keeps from his returning 40 px box), and pairs again.
    let mut tracker = CandidateTracker::new(CandidateConfig::default());
    for k in 0..6 {
        let w = 60.0 - 4.0 * k as f32;
        tracker.update(&[det(0, 0.9, 200.0, 100.0, w, 2.0 * w)], 0.2);
    }
    let before = tracker.candidates()[0].track_id;
    for _ in 0..6 {
        tracker.update(&[], 0.2);
    }
    let coasting_width = tracker.get(before).map_or(0.0, |c| c.bbox_in_image.width);
    assert!(
        (35.0..=45.0).contains(&coasting_width),
        "coasting width {coasting_width}"
    );
    let after = tracker.update(&[det(0, 0.9, 200.0, 100.0, 40.0, 80.0)], 0.2);
    let ids_and_states: Vec<(u32, CandidateState)> =
        after.iter().map(|c| (c.track_id, c.state)).collect();
    assert_eq!(ids_and_states, vec![(before, CandidateState::Confirmed)]);
}

#[test]
fn a_hidden_walker_does_not_take_a_newcomer_beyond_his_reach() {
    let (walker, newcomer, walker_again) = hidden_walker_and_newcomer(CandidateConfig::default());
    assert_ne!(newcomer, walker, "the newcomer took the hidden walker's id");
    assert_eq!(walker_again, walker, "the walker is back under his own id");
    // The distance gate alone (2.5 box heights, 162 px) lets the coasting walker's
    // candidate jump to the newcomer.
    let ungated = CandidateConfig {
        motion_gate: f32::INFINITY,
        ..CandidateConfig::default()
    };
    let (walker, newcomer, _) = hidden_walker_and_newcomer(ungated);
    assert_eq!(newcomer, walker);
}

/// A walker 30x65 px standing for 6 detector runs; at the 7th the detector misses him
/// and finds a team-mate 120 px to his side, nobody's candidate yet. Returns the
/// walker's id, the id the team-mate's box went to, and the walker's state then.
fn missed_walker_and_team_mate(
    mut tracker: CandidateTracker,
) -> (u32, u32, Option<CandidateState>) {
    for _ in 0..6 {
        tracker.update(&[det(0, 0.9, 100.0, 100.0, 30.0, 65.0)], 1.0 / 6.0);
    }
    let walker = tracker.candidates()[0].track_id;
    let candidates = tracker.update(&[det(0, 0.9, 220.0, 100.0, 30.0, 65.0)], 1.0 / 6.0);
    let team_mate = candidates
        .iter()
        .find(|c| c.state != CandidateState::Coasting)
        .expect("the team-mate's box matched a candidate")
        .track_id;
    (walker, team_mate, tracker.get(walker).map(|c| c.state))
}

#[test]
fn a_missed_walker_does_not_take_a_team_mates_box_beside_him() {
    let walker_is_inert = |config| CandidateTracker::new(config).with_inert_classes(vec![0]);
    let (walker, team_mate, state) =
        missed_walker_and_team_mate(walker_is_inert(CandidateConfig::default()));
    assert_ne!(
        team_mate, walker,
        "the missed walker's id went to his team-mate"
    );
    assert_eq!(
        state,
        Some(CandidateState::Coasting),
        "the walker coasts where he was"
    );
    // The distance gate alone (2.5 box heights, 162 px) gives his id to the team-mate:
    // with the gate off, and for a class not named inert.
    let ungated = CandidateConfig {
        motion_gate: f32::INFINITY,
        ..CandidateConfig::default()
    };
    let not_inert = CandidateTracker::new(CandidateConfig::default());
    for tracker in [walker_is_inert(ungated), not_inert] {
        let (walker, team_mate, _) = missed_walker_and_team_mate(tracker);
        assert_eq!(team_mate, walker);
    }
}

#[test]
fn a_fast_target_unseen_for_a_while_is_looked_for_wider() {
    // The ring of the test above at 80 px per run, not detected for three runs (0.5 s):
    // it is found again 60 px off its coasting prediction, overlapping it nowhere.
    // That is within its filter's uncertainty, which has grown while it was unseen.
    let mut tracker = CandidateTracker::new(CandidateConfig::default());
    let ring = |x: f32| det(1, 0.8, x, 220.0, 40.0, 40.0);
    for k in 0..6 {
        tracker.update(&[ring(100.0 + 80.0 * k as f32)], 1.0 / 6.0);
    }
    let id = tracker.candidates()[0].track_id;
    for _ in 0..3 {
        tracker.update(&[], 1.0 / 6.0);
    }
    let predicted_x = 100.0 + 80.0 * 9.0;
    let candidates = tracker.update(&[ring(predicted_x - 60.0)], 1.0 / 6.0);
    assert_eq!(candidates.len(), 1, "{candidates:?}");
    assert_eq!(candidates[0].track_id, id);
    assert_eq!(candidates[0].state, CandidateState::Confirmed);
}

/// A person confirmed by three strong detections, then seen for `weak_runs` runs only
/// by weak ones (a team-mate in front): the candidate after each of those runs.
fn half_hidden(config: CandidateConfig, weak_runs: usize) -> Vec<Candidate> {
    let dt_s = 1.0 / 6.0;
    let mut tracker = CandidateTracker::new(config);
    for k in 0..3 {
        tracker.update(
            &[det(0, 0.8, 200.0 + 6.0 * k as f32, 150.0, 30.0, 70.0)],
            dt_s,
        );
    }
    (3..3 + weak_runs)
        .map(|k| {
            let seen = det(0, 0.15, 200.0 + 6.0 * k as f32, 150.0, 30.0, 70.0);
            let candidates = tracker.update(&[seen], dt_s);
            assert_eq!(candidates.len(), 1, "a weak detection started a candidate");
            candidates[0].clone()
        })
        .collect()
}

#[test]
fn a_half_hidden_person_stays_matched_by_weak_detections() {
    let runs = half_hidden(CandidateConfig::default(), 5);
    let first_id = runs[0].track_id;
    for c in &runs {
        assert_eq!(c.track_id, first_id);
        assert_eq!(c.state, CandidateState::Confirmed, "{c:?}");
        assert_eq!(c.misses, 0);
        assert!(c.steady, "it followed its own object: {c:?}");
        // A weak box says where, not what: the class and confidence are the strong
        // detections' (0.8 smoothed), not pulled down to 0.15.
        assert_eq!(c.class_id, 0);
        assert!(c.confidence > 0.7, "{c:?}");
    }
    let last = runs.last().unwrap();
    assert!(
        (last.bbox_in_image.x - (200.0 + 6.0 * 7.0)).abs() < 3.0,
        "the box followed: {last:?}"
    );
    // Without the second round the same person coasts on the prediction and is lost.
    let one_round = CandidateConfig {
        low_min_iou: f32::INFINITY,
        ..CandidateConfig::default()
    };
    let states: Vec<CandidateState> = half_hidden(one_round, 5).iter().map(|c| c.state).collect();
    assert_eq!(states[0], CandidateState::Coasting);
}

#[test]
fn a_weak_detection_starts_nothing_and_pairs_only_by_overlap() {
    let dt_s = 1.0 / 6.0;
    let mut tracker = CandidateTracker::new(CandidateConfig::default());
    assert!(
        tracker
            .update(&[det(0, 0.2, 50.0, 50.0, 30.0, 70.0)], dt_s)
            .is_empty(),
        "a weak detection alone is no candidate"
    );
    let person = |x: f32, confidence: f32| det(0, confidence, x, 150.0, 30.0, 70.0);
    for _ in 0..3 {
        tracker.update(&[person(200.0, 0.8)], dt_s);
    }
    // 40 px aside (no overlap; a strong box there would pair by distance): no pair.
    let candidates = tracker.update(&[person(240.0, 0.2)], dt_s);
    assert_eq!(candidates.len(), 1);
    assert_eq!(candidates[0].state, CandidateState::Coasting);
    // Of another class, or twice the size, where it is: no pair either.
    let other_class = det(1, 0.2, 200.0, 150.0, 30.0, 70.0);
    let twice = det(0, 0.2, 185.0, 115.0, 60.0, 140.0);
    let candidates = tracker.update(&[other_class, twice], dt_s);
    assert_eq!(candidates.len(), 1);
    assert_eq!(candidates[0].misses, 2, "{candidates:?}");
    // A tentative candidate is not kept alive by a weak box: it is dropped at its miss.
    let mut tracker = CandidateTracker::new(CandidateConfig::default());
    tracker.update(&[person(200.0, 0.8)], dt_s);
    assert!(tracker.update(&[person(200.0, 0.2)], dt_s).is_empty());
}

#[test]
fn auto_lock_prefers_class_priority_then_confidence_and_sticks() {
    let names: Vec<String> = ["person", "life_ring", "buoy", "boat", "debris"]
        .map(str::to_owned)
        .to_vec();
    let mk = |track_id: u32, class_id: usize, confidence: f32, state: CandidateState| Candidate {
        track_id,
        class_id,
        confidence,
        bbox_in_image: BBox::new(0.0, 0.0, 1.0, 1.0),
        velocity: VelocityPx {
            x_px_s: 0.0,
            y_px_s: 0.0,
        },
        state,
        hits: 5,
        misses: 0,
        steady: false,
    };
    let policy = AutoLockPolicy::default();
    let candidates = vec![
        mk(1, 2, 0.99, CandidateState::Confirmed), // buoy
        mk(2, 0, 0.70, CandidateState::Confirmed), // person
        mk(3, 0, 0.90, CandidateState::Confirmed), // person, more confident
        mk(4, 0, 0.95, CandidateState::Tentative), // not yet offered
        mk(5, 0, 0.40, CandidateState::Confirmed), // below min confidence
    ];
    assert_eq!(
        policy.choose(&candidates, &names, None).map(|c| c.track_id),
        Some(3)
    );
    // The current lock is kept while alive, even if a better one appears.
    assert_eq!(
        policy
            .choose(&candidates, &names, Some(1))
            .map(|c| c.track_id),
        Some(1)
    );
    // A lock that is gone is replaced.
    assert_eq!(
        policy
            .choose(&candidates, &names, Some(42))
            .map(|c| c.track_id),
        Some(3)
    );
    let only_debris = vec![mk(9, 4, 0.9, CandidateState::Confirmed)];
    let strict = AutoLockPolicy {
        class_priority: vec!["person".into()],
        ..AutoLockPolicy::default()
    };
    assert!(strict.choose(&only_debris, &names, None).is_none());
}
