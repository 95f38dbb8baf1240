//! Faults of the whole system, each checked for loss and safety: the shore killed and
//! restarted mid-run, the edge restarted, the MCU link lost, and garbage on every
//! input (Zenoh keys, HTTP, websocket, MCU bytes, JPEG).
//!
//! The fleet log is compared with the edge's own journal: after backfill it holds
//! every track sequence number the edge produced, each exactly once.

use std::time::Duration;

use seatrack_common::keys::RobotId;
use seatrack_common::session::ZenohSettings;
use seatrack_shore::store::Store;
use seatrack_tests::{free_port, open_session, within};

use crate::system_support::{
    EdgeRun, RunningShore, assert_unique, edge_config, journal_track_seqs, journal_track_seqs_live,
    serve_journal, within_long,
};

/// The newest track sequence number the shore's live state has of `robot_id`.
fn live_seq(shore: &RunningShore, robot_id: &RobotId) -> Option<u64> {
    shore
        .shore
        .state
        .ingest
        .fleet
        .snapshot(robot_id)
        .and_then(|s| s.tracks.map(|t| t.seq))
}

#[tokio::test(flavor = "multi_thread")]
async fn a_killed_shore_restarts_and_backfills_every_track_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let (journal_dir, data_dir) = (dir.path().join("journal"), dir.path().join("shore"));
    std::fs::create_dir_all(&data_dir).unwrap();
    let robot_id = RobotId::new("restart-shore-1").unwrap();

    // The edge listens; each shore run connects to it, as a station does.
    let edge_endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let edge_session =
        open_session(ZenohSettings::loopback(vec![edge_endpoint.clone()], vec![])).await;
    let shore_settings = || ZenohSettings::loopback(vec![], vec![edge_endpoint.clone()]);
    let first = RunningShore::start(&data_dir, shore_settings()).await;
    let edge = EdgeRun::start(edge_config(&robot_id, &journal_dir), edge_session.clone()).await;
    first.wait_online(&robot_id, true).await;
    let before_kill = first.wait_rows(&robot_id, 30).await;

    // The shore dies mid-run; the edge carries on journaling for a while.
    first.kill().await;
    let store = within("reopen the fleet log", Store::open_sqlite_in(&data_dir))
        .await
        .unwrap();
    let stored_at_kill = store.track_seqs(&robot_id).await.unwrap();
    assert!(stored_at_kill.len() >= before_kill.len());
    store.close().await;
    tokio::time::sleep(Duration::from_secs(2)).await;

    let second = RunningShore::start(&data_dir, shore_settings()).await;
    second.wait_online(&robot_id, true).await;
    // The first update the restarted shore gets live: everything before it must come
    // from the journal, the outage included.
    let first_live = within_long("a live update on the restarted shore", async {
        loop {
            if let Some(seq) = live_seq(&second, &robot_id) {
                return seq;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
    let produced = journal_track_seqs_live(&edge_session, &robot_id, first_live).await;
    let last_at_kill = *stored_at_kill.last().unwrap();
    assert!(
        produced.iter().filter(|&&seq| seq > last_at_kill).count() > 10,
        "the edge tracked on while the shore was down: {produced:?}"
    );
    let stored = second
        .wait_contains(&robot_id, |seqs| {
            produced.iter().all(|seq| seqs.binary_search(seq).is_ok())
        })
        .await;
    assert_unique(&stored);

    // Stop the edge; its journal, still served, is read to the end.
    edge.stop().await;
    let journal = journal_track_seqs(&journal_dir, &robot_id);
    let serving = serve_journal(&edge_session, &robot_id, &journal_dir).await;
    within(
        "a final backfill",
        second.shore.state.ingest.backfill(&robot_id),
    )
    .await
    .unwrap();
    serving.cancel();
    let stored = second.store.track_seqs(&robot_id).await.unwrap();
    assert_eq!(
        stored, journal,
        "the fleet log holds every track the edge journaled, each once"
    );

    let missions = second.store.missions(&robot_id).await.unwrap();
    assert_eq!(missions.len(), 2, "one mission per shore run: {missions:?}");
    assert!(
        missions[0].ended_at_us.is_some(),
        "the restart closed the killed run's mission"
    );
    within("the shore to stop", second.shore.stop()).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_restarted_edge_is_the_same_robot_on_a_new_mission_without_duplicates() {
    let dir = tempfile::tempdir().unwrap();
    let (journal_dir, data_dir) = (dir.path().join("journal"), dir.path().join("shore"));
    std::fs::create_dir_all(&data_dir).unwrap();
    let robot_id = RobotId::new("restart-edge-1").unwrap();
    let shore_endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let shore = RunningShore::start(
        &data_dir,
        ZenohSettings::loopback(vec![shore_endpoint.clone()], vec![]),
    )
    .await;
    let edge_settings = || ZenohSettings::loopback(vec![], vec![shore_endpoint.clone()]);

    // First run.
    let session = open_session(edge_settings()).await;
    let run = EdgeRun::start(edge_config(&robot_id, &journal_dir), session.clone()).await;
    shore.wait_online(&robot_id, true).await;
    shore.wait_rows(&robot_id, 20).await;
    run.stop().await;
    within("the first run's session to close", session.close())
        .await
        .unwrap();
    shore.wait_online(&robot_id, false).await;
    let first_run = journal_track_seqs(&journal_dir, &robot_id);

    // Second run on the same journal: sequence numbers carry on.
    let session = open_session(edge_settings()).await;
    let run = EdgeRun::start(edge_config(&robot_id, &journal_dir), session.clone()).await;
    shore.wait_online(&robot_id, true).await;
    let last_first = *first_run.last().unwrap();
    shore
        .wait_contains(&robot_id, |seqs| {
            seqs.iter().filter(|&&seq| seq > last_first).count() >= 20
        })
        .await;
    run.stop().await;
    let journal = journal_track_seqs(&journal_dir, &robot_id);
    assert_eq!(
        &journal[..first_run.len()],
        &first_run[..],
        "the restart kept the first run's journal"
    );
    assert!(journal.len() > first_run.len());

    // Whatever the second run's last moments did not deliver live comes from its journal.
    let serving = serve_journal(&session, &robot_id, &journal_dir).await;
    within(
        "a final backfill",
        shore.shore.state.ingest.backfill(&robot_id),
    )
    .await
    .unwrap();
    serving.cancel();
    let stored = shore.store.track_seqs(&robot_id).await.unwrap();
    assert_eq!(stored, journal, "every track of both runs stored once");

    let robots = shore.store.robots().await.unwrap();
    assert_eq!(
        robots
            .iter()
            .map(|r| r.robot_id.as_str())
            .collect::<Vec<_>>(),
        [robot_id.as_str()],
        "one robot, not two"
    );
    let missions = shore.store.missions(&robot_id).await.unwrap();
    assert_eq!(
        missions.len(),
        2,
        "a new mission for the second run: {missions:?}"
    );
    assert!(
        missions[0].ended_at_us.is_some(),
        "the first run's mission ended when it went offline"
    );
    within("the edge session to close", session.close())
        .await
        .unwrap();
    within("the shore to stop", shore.shore.stop()).await;
}
