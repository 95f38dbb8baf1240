//! Ingest over real Zenoh: liveliness and missions, refused payloads counted per
//! robot, and backfill from a journal queryable speaking the documented
//! `JournalPage` protocol, closing gaps exactly once (robot outage, shore restart).

use std::time::Duration;

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::session::ZenohSettings;
use seatrack_common::wire;
use seatrack_shore::store::Store;
use seatrack_tests::{free_port, open_session, within};

use crate::shore_support::{SimRobot, TestShore, jpeg, track_update};

/// Waits until the fleet log holds exactly `expected` for `robot_id`.
async fn wait_for_seqs(store: &Store, robot_id: &RobotId, expected: &[u64]) {
    within("the fleet log to hold every sequence number", async {
        loop {
            let seqs = store.track_seqs(robot_id).await.unwrap();
            if seqs == expected {
                return;
            }
            assert!(seqs.len() <= expected.len(), "more rows than journal entries: {seqs:?}");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn backfill_closes_a_robot_outage_exactly_once() {
    let shore = TestShore::start().await;
    let mut robot = shore.robot("sphere-01").await;
    let robot_id = robot.robot_id.clone();
    robot.ready(&shore).await;
    for seq in 1..=10 {
        robot.track(seq, true).await;
    }
    wait_for_seqs(&shore.store, &robot_id, &(1..=10).collect::<Vec<_>>()).await;

    // The link drops: the robot keeps journaling but nothing reaches the shore.
    robot.go_offline().await;
    shore.wait_online(&robot_id, false).await;
    for seq in 11..=40 {
        robot.track(seq, false).await;
    }
    // It comes back and carries on live; reappearing triggers backfill.
    robot.ready(&shore).await;
    for seq in 41..=50 {
        robot.track(seq, true).await;
    }
    wait_for_seqs(&shore.store, &robot_id, &(1..=50).collect::<Vec<_>>()).await;

    // Backfilling again finds nothing new: every entry is stored once.
    let ingest = shore.shore.as_ref().unwrap().state.ingest.clone();
    let report = within("backfill", ingest.backfill(&robot_id)).await.unwrap();
    assert!(report.answered);
    assert_eq!(report.inserted, 0, "{report:?}");
    assert_eq!(shore.store.track_seqs(&robot_id).await.unwrap(), (1..=50).collect::<Vec<_>>());
    let rows = shore.store.tracks(&robot_id, Default::default(), None, 1000).await.unwrap();
    assert!(rows.iter().any(|row| row.source == "backfill"), "the gap came from the journal");
    assert_eq!(rows[15].update, track_update(&robot_id, 16, &[1, 2]));
    assert_eq!(shore.store.journal_cursor(&robot_id).await.unwrap(), 51);

    // Two online periods, two missions, the first closed.
    let missions = shore.store.missions(&robot_id).await.unwrap();
    assert_eq!(missions.len(), 2);
    assert!(missions[0].ended_at_us.is_some() && missions[1].ended_at_us.is_none());
}

#[tokio::test(flavor = "multi_thread")]
async fn backfill_pages_through_a_long_journal() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open_sqlite_in(dir.path()).await.unwrap();
    let mut options = crate::shore_support::test_options(dir.path());
    options.ingest.backfill_page = 100;
    let shore = TestShore::start_with(store, dir, Some(options)).await;
    let mut robot = shore.robot("long-1").await;
    for seq in 1..=1234 {
        robot.track(seq, false).await;
    }
    robot.ready(&shore).await;
    let robot_id = robot.robot_id.clone();
    wait_for_seqs(&shore.store, &robot_id, &(1..=1234).collect::<Vec<_>>()).await;
    let ingest = shore.shore.as_ref().unwrap().state.ingest.clone();
    let report = within("backfill", ingest.backfill(&robot_id)).await.unwrap();
    assert_eq!((report.entries, report.inserted), (0, 0), "the cursor is past the end: {report:?}");
}

#[tokio::test(flavor = "multi_thread")]
async fn journal_pages_over_the_size_cap_are_fetched_in_smaller_pages() {
    let shore = TestShore::start().await;
    let mut robot = shore.robot("crowded-1").await;
    // 40 candidates per frame: 200 entries would be ~2 MB, over the 1 MiB JSON cap.
    let crowd: Vec<u32> = (0..40).collect();
    for seq in 1..=300 {
        robot.track_with(seq, &crowd, false).await;
    }
    robot.ready(&shore).await;
    wait_for_seqs(&shore.store, &robot.robot_id, &(1..=300).collect::<Vec<_>>()).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_restarted_shore_backfills_what_it_missed() {
    // The robot listens; each shore run connects to it.
    let robot_endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut robot = SimRobot::open(ZenohSettings::loopback(vec![robot_endpoint.clone()], vec![]), "sphere-09").await;
    let robot_id = robot.robot_id.clone();
    robot.go_online().await;
    let dir = tempfile::tempdir().unwrap();
    let data_dir = dir.path().to_owned();

    let store = Store::open_sqlite_in(&data_dir).await.unwrap();
    let session = open_session(ZenohSettings::loopback(vec![], vec![robot_endpoint.clone()])).await;
    let mut first = TestShore::start_on(store, dir, session, robot_endpoint.clone(), None).await;
    first.wait_online(&robot_id, true).await;
    // Wait until the robot's session routes to the shore's subscription: the first
    // live update arrives.
    within("first live update", async {
        loop {
            robot.track(1, true).await;
            if first.store.track_seqs(&robot_id).await.unwrap() == [1] {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
    for seq in 2..=20 {
        robot.track(seq, true).await;
    }
    wait_for_seqs(&first.store, &robot_id, &(1..=20).collect::<Vec<_>>()).await;
    first.stop().await;
    let _ = first.session.close().await;

    // While no shore runs, the robot goes on.
    for seq in 21..=60 {
        robot.track(seq, false).await;
    }

    let dir = tempfile::TempDir::new().unwrap();
    let store = Store::open_sqlite_in(&data_dir).await.unwrap();
    let session = open_session(ZenohSettings::loopback(vec![], vec![robot_endpoint.clone()])).await;
    let second = TestShore::start_on(store, dir, session, robot_endpoint, None).await;
    second.wait_online(&robot_id, true).await;
    wait_for_seqs(&second.store, &robot_id, &(1..=60).collect::<Vec<_>>()).await;
    let missions = second.store.missions(&robot_id).await.unwrap();
    assert_eq!(missions.len(), 2, "the restart closed the first run's mission and opened one");
    assert!(missions[0].ended_at_us.is_some());
}

#[tokio::test(flavor = "multi_thread")]
async fn refused_payloads_are_counted_per_robot_and_valid_ones_kept() {
    let shore = TestShore::start().await;
    let mut robot = shore.robot("noisy-1").await;
    robot.ready(&shore).await;
    let robot_id = robot.robot_id.clone();
    robot.put_raw(Topic::Tracks, b"not json".to_vec()).await;
    robot.put_raw(Topic::Tracks, br#"{"schema": 99}"#.to_vec()).await;
    // Another robot's update on this robot's key.
    let other = track_update(&RobotId::new("other").unwrap(), 1, &[]);
    robot.put_raw(Topic::Tracks, wire::encode(&other)).await;
    robot.put_raw(Topic::Status, b"{}".to_vec()).await;
    // A frame without its metadata attachment, and a truncated JPEG.
    robot.put_raw(Topic::Frame, jpeg(1)).await;
    let mut truncated = jpeg(2);
    truncated.truncate(4);
    let meta = wire::FrameMeta {
        robot_id: robot_id.clone(),
        frame_seq: 2,
        captured_at_us: 0,
        image: wire::ImageSize { width_px: 1, height_px: 1 },
        jpeg_quality: 50,
    };
    within("put", robot.session.put(robot_id.key(Topic::Frame).to_string(), truncated).attachment(wire::encode(&meta)))
        .await
        .unwrap();
    within("put", robot.session.put("seatrack/noisy-1/video", "x")).await.unwrap();
    within("put", robot.session.put("seatrack/bad.robot/tracks", "x")).await.unwrap();
    // A valid update after the garbage.
    robot.track(1, true).await;
    wait_for_seqs(&shore.store, &robot_id, &[1]).await;

    let fleet = shore.shore.as_ref().unwrap().state.ingest.fleet.clone();
    let id = robot_id.clone();
    shore
        .wait_for("every refusal counted", move |_| {
            let malformed = fleet.snapshot(&id).unwrap().malformed;
            malformed.values().sum::<u64>() == 7 && fleet.unattributed_malformed() == 1
        })
        .await;
    let malformed = shore.shore.as_ref().unwrap().state.ingest.fleet.snapshot(&robot_id).unwrap().malformed;
    assert_eq!(malformed.get("tracks"), Some(&3));
    assert_eq!(malformed.get("status"), Some(&1));
    assert_eq!(malformed.get("frame"), Some(&2));
    assert_eq!(malformed.get("unknown"), Some(&1));
    let metrics = shore.shore.as_ref().unwrap().state.ingest.metrics.render();
    assert!(metrics.contains(r#"seatrack_shore_malformed_payloads_total{robot_id="noisy-1",topic="tracks"} 3"#), "{metrics}");
    assert!(shore.shore.as_ref().unwrap().state.ingest.fleet.latest_frame(&robot_id).is_none());
}
