//! Ingest over real Zenoh: liveliness and missions, refused payloads counted per
//! robot, and backfill from a journal queryable speaking the documented
//! `JournalPage` protocol, closing gaps exactly once (robot outage, shore restart);
//! the count probe against the edge's own journal and queryable skips what live
//! ingest stored and reads in full after a missed track or ack; a stalled fleet log
//! never stalls Zenoh's receive threads.

use std::sync::Arc;
use std::time::Duration;

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::session::ZenohSettings;
use seatrack_common::time::now_us;
use seatrack_common::wire::{self, AckOutcome, CommandAck, JournalCount, JournalRecord};
use seatrack_edge::link::journal::{Journal, JournalCaps, SharedJournal};
use seatrack_edge::link::journal_server;
use seatrack_shore::ingest::{BackfillReport, BackfillScope, Ingest};
use seatrack_shore::store::{CommandAnswer, CommandRecord, Store, TimeRange, TrackSource};
use seatrack_tests::{open_session, wait_until, within};
use tokio_util::sync::CancellationToken;

use crate::shore_support::{SimRobot, TestShore, jpeg, track_update};

/// Waits until the fleet log holds exactly `expected` for `robot_id`.
async fn wait_for_seqs(store: &Store, robot_id: &RobotId, expected: &[u64]) {
    wait_until("the fleet log to hold every sequence number", async || {
        let seqs = store.track_seqs(robot_id).await.unwrap();
        assert!(
            seqs.len() <= expected.len(),
            "more rows than journal entries: {seqs:?}"
        );
        seqs == expected
    })
    .await;
}

/// Publishes track update 1 with `publish` until the fleet log holds it: the first
/// live update may go out before the shore's subscriber is matched.
async fn first_update_stored<F, Fut>(store: &Store, robot_id: &RobotId, mut publish: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = ()>,
{
    wait_until("the first live update", async || {
        publish().await;
        store.track_seqs(robot_id).await.unwrap() == [1]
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
    let ingest = shore.shore.as_ref().unwrap().ingest.clone();
    let report = within("backfill", ingest.backfill(&robot_id))
        .await
        .unwrap();
    assert!(report.answered);
    assert_eq!(report.inserted, 0, "{report:?}");
    assert_eq!(
        shore.store.track_seqs(&robot_id).await.unwrap(),
        (1..=50).collect::<Vec<_>>()
    );
    let rows = shore
        .store
        .tracks(&robot_id, Default::default(), None, 1000)
        .await
        .unwrap();
    assert!(
        rows.iter().any(|row| row.source == TrackSource::Backfill),
        "the gap came from the journal"
    );
    assert_eq!(rows[15].update, track_update(&robot_id, 16, &[1, 2]));
    assert_eq!(shore.store.journal_cursor(&robot_id).await.unwrap(), 51);

    // Two online periods, two missions, the first closed.
    let missions = shore.store.missions(&robot_id, 1000).await.unwrap();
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
    let ingest = shore.shore.as_ref().unwrap().ingest.clone();
    let report = within("backfill", ingest.backfill(&robot_id))
        .await
        .unwrap();
    assert_eq!(
        (report.entries, report.inserted),
        (0, 0),
        "the cursor is past the end: {report:?}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn journal_pages_over_the_size_cap_are_fetched_in_smaller_pages() {
    let shore = TestShore::start().await;
    let mut robot = shore.robot("crowded-1").await;
    // Pages as an edge answered before they were capped by size, so the shore's own
    // fallback (fewer entries a page) is what keeps them under the wire's cap.
    robot
        .uncapped_pages
        .store(true, std::sync::atomic::Ordering::SeqCst);
    // 40 candidates per frame: 200 entries would be ~2 MB, over the 1 MiB JSON cap.
    let crowd: Vec<u32> = (0..40).collect();
    for seq in 1..=300 {
        robot.track_with(seq, &crowd, false).await;
    }
    robot.ready(&shore).await;
    wait_for_seqs(
        &shore.store,
        &robot.robot_id,
        &(1..=300).collect::<Vec<_>>(),
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_restarted_shore_backfills_what_it_missed() {
    // The robot listens; each shore run connects to it.
    let (mut robot, robot_endpoint) = SimRobot::listening("sphere-09").await;
    let robot_id = robot.robot_id.clone();
    robot.go_online().await;
    let dir = tempfile::tempdir().unwrap();
    let data_dir = dir.path().to_owned();

    let store = Store::open_sqlite_in(&data_dir).await.unwrap();
    let session = open_session(ZenohSettings::loopback(
        vec![],
        vec![robot_endpoint.clone()],
    ))
    .await;
    let mut first = TestShore::start_on(store, dir, session, robot_endpoint.clone(), None).await;
    first.wait_online(&robot_id, true).await;
    // Wait until the robot's session routes to the shore's subscription: the first
    // live update arrives.
    first_update_stored(&first.store, &robot_id, || async {
        robot.track(1, true).await;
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
    let session = open_session(ZenohSettings::loopback(
        vec![],
        vec![robot_endpoint.clone()],
    ))
    .await;
    let second = TestShore::start_on(store, dir, session, robot_endpoint, None).await;
    second.wait_online(&robot_id, true).await;
    wait_for_seqs(&second.store, &robot_id, &(1..=60).collect::<Vec<_>>()).await;
    let missions = second.store.missions(&robot_id, 1000).await.unwrap();
    assert_eq!(
        missions.len(),
        2,
        "the restart closed the first run's mission and opened one"
    );
    assert!(missions[0].ended_at_us.is_some());
}

#[tokio::test(flavor = "multi_thread")]
async fn refused_payloads_are_counted_per_robot_and_valid_ones_kept() {
    let shore = TestShore::start().await;
    let mut robot = shore.robot("noisy-1").await;
    robot.ready(&shore).await;
    let robot_id = robot.robot_id.clone();
    robot.put_raw(Topic::Tracks, b"not json".to_vec()).await;
    robot
        .put_raw(Topic::Tracks, br#"{"schema": 99}"#.to_vec())
        .await;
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
        image: wire::ImageSize {
            width_px: 1,
            height_px: 1,
        },
        jpeg_quality: 50,
    };
    within(
        "put",
        robot
            .session
            .put(robot_id.key(Topic::Frame).to_string(), truncated)
            .attachment(wire::encode(&meta)),
    )
    .await
    .unwrap();
    within("put", robot.session.put("seatrack/noisy-1/video", "x"))
        .await
        .unwrap();
    within("put", robot.session.put("seatrack/bad.robot/tracks", "x"))
        .await
        .unwrap();
    // A valid update after the garbage.
    robot.track(1, true).await;
    wait_for_seqs(&shore.store, &robot_id, &[1]).await;

    let fleet = shore.shore.as_ref().unwrap().state.fleet.clone();
    let id = robot_id.clone();
    shore
        .wait_for("every refusal counted", move |_| {
            let malformed = fleet.snapshot(&id).unwrap().malformed;
            malformed.values().sum::<u64>() == 7 && fleet.unattributed_malformed() == 1
        })
        .await;
    let malformed = shore
        .shore
        .as_ref()
        .unwrap()
        .state
        .fleet
        .snapshot(&robot_id)
        .unwrap()
        .malformed;
    assert_eq!(malformed.get("tracks"), Some(&3));
    assert_eq!(malformed.get("status"), Some(&1));
    assert_eq!(malformed.get("frame"), Some(&2));
    assert_eq!(malformed.get("unknown"), Some(&1));
    let metrics = shore.shore.as_ref().unwrap().state.metrics.render();
    assert!(
        metrics.contains(
            r#"seatrack_shore_malformed_payloads_total{robot_id="noisy-1",topic="tracks"} 3"#
        ),
        "{metrics}"
    );
    assert!(
        shore
            .shore
            .as_ref()
            .unwrap()
            .state
            .fleet
            .latest_frame(&robot_id)
            .is_none()
    );
}

/// A robot with the edge's real journal and queryable (count queries included) that
/// journals before it publishes, as the edge's link does, and may leave a message
/// unpublished (lost on the link). No liveliness token: the test runs every backfill.
struct JournalRobot {
    robot_id: RobotId,
    session: zenoh::Session,
    journal: SharedJournal,
    shutdown: CancellationToken,
    _dir: tempfile::TempDir,
}

impl JournalRobot {
    /// Connects to `shore` and returns once its first track update (seq 1, live) is in
    /// the fleet log and the shore's session reaches its journal queryable.
    async fn connect(shore: &TestShore, name: &str) -> JournalRobot {
        let dir = tempfile::tempdir().unwrap();
        let journal =
            SharedJournal::new(Journal::open(dir.path(), JournalCaps::default()).unwrap());
        let session = open_session(ZenohSettings::loopback(
            vec![],
            vec![shore.endpoint.clone()],
        ))
        .await;
        let robot_id = RobotId::new(name).unwrap();
        let shutdown = CancellationToken::new();
        tokio::spawn(journal_server::serve(
            session.clone(),
            robot_id.clone(),
            journal.clone(),
            shutdown.clone(),
        ));
        let robot = JournalRobot {
            robot_id,
            session,
            journal,
            shutdown,
            _dir: dir,
        };
        let first = robot.journal_track();
        first_update_stored(&shore.store, &robot.robot_id, || {
            robot.put(Topic::Tracks, wire::encode(&first))
        })
        .await;
        let selector = format!("{}?count=1", robot.robot_id.key(Topic::Journal));
        wait_until("the journal queryable", async || {
            let replies = shore.session.get(&selector).await.unwrap();
            let Ok(reply) = replies.recv_async().await else {
                return false;
            };
            wire::decode::<JournalCount>(&reply.result().unwrap().payload().to_bytes()).unwrap();
            true
        })
        .await;
        robot
    }

    fn journal_track(&self) -> wire::TrackUpdate {
        let mut update = None;
        self.journal
            .append_next(now_us(), |seq| {
                let track = track_update(&self.robot_id, seq, &[1, 2]);
                update = Some(track.clone());
                JournalRecord::Track(track)
            })
            .unwrap();
        update.expect("the record was made")
    }

    async fn put(&self, topic: Topic, payload: Vec<u8>) {
        within(
            "put",
            self.session
                .put(self.robot_id.key(topic).to_string(), payload),
        )
        .await
        .unwrap();
    }

    /// Journals `n` track updates and publishes them if `publish`; returns their seqs.
    async fn tracks(&self, n: u64, publish: bool) -> Vec<u64> {
        let mut seqs = Vec::new();
        for _ in 0..n {
            let update = self.journal_track();
            if publish {
                self.put(Topic::Tracks, wire::encode(&update)).await;
            }
            seqs.push(update.seq);
        }
        seqs
    }

    /// Journals an ack of `command_id` and publishes it if `publish`; returns its seq.
    async fn ack(&self, command_id: &str, publish: bool) -> u64 {
        let mut ack = CommandAck {
            robot_id: self.robot_id.clone(),
            seq: 0,
            command_id: command_id.to_owned(),
            acked_at_us: now_us(),
            outcome: AckOutcome::Accepted,
        };
        self.journal
            .append_next(now_us(), |seq| {
                ack.seq = seq;
                JournalRecord::Ack(ack.clone())
            })
            .unwrap();
        if publish {
            self.put(Topic::Ack, wire::encode(&ack)).await;
        }
        ack.seq
    }
}

impl Drop for JournalRobot {
    fn drop(&mut self) {
        self.shutdown.cancel();
    }
}

fn ingest(shore: &TestShore) -> Arc<Ingest> {
    shore.shore.as_ref().unwrap().ingest.clone()
}

/// Waits until live ingest knows it stored everything up to `seq` for `robot_id`.
async fn wait_for_high_water(ingest: &Ingest, robot_id: &RobotId, seq: u64) {
    wait_until("live ingest to store up to the seq", async || {
        ingest.live_high_water(robot_id) == Some(seq)
    })
    .await;
}

/// Another writer on `shore`'s SQLite fleet log, holding its lock
/// (`BEGIN EXCLUSIVE`) until [`unlock_fleet_log`]: every write of the shore waits.
async fn lock_fleet_log(shore: &TestShore) -> sqlx::SqliteConnection {
    use sqlx::Connection;
    let file = shore.data_dir().join(seatrack_shore::store::SQLITE_FILE);
    let mut writer = within(
        "another writer on the fleet log",
        sqlx::SqliteConnection::connect(&format!("sqlite://{}", file.display())),
    )
    .await
    .unwrap();
    within(
        "its lock",
        sqlx::query("BEGIN EXCLUSIVE").execute(&mut writer),
    )
    .await
    .unwrap();
    writer
}

async fn unlock_fleet_log(writer: &mut sqlx::SqliteConnection) {
    within("the lock released", sqlx::query("ROLLBACK").execute(writer))
        .await
        .unwrap();
}

async fn periodic_backfill(ingest: &Ingest, robot_id: &RobotId) -> BackfillReport {
    within(
        "periodic backfill",
        ingest.backfill_in(robot_id, BackfillScope::Periodic),
    )
    .await
    .unwrap()
}

const PROBES: &str = "seatrack_shore_backfill_probes_total";
const BACKFILL_ENTRIES: &str = "seatrack_shore_backfill_entries_total";

async fn probes(shore: &TestShore, result: &str) -> u64 {
    shore
        .metric(&format!("{PROBES}{{result=\"{result}\"}}"))
        .await
}

#[tokio::test(flavor = "multi_thread")]
async fn a_periodic_backfill_skips_what_live_ingest_stored_without_reading_it() {
    let shore = TestShore::start().await;
    let robot = JournalRobot::connect(&shore, "probe-1").await;
    let robot_id = robot.robot_id.clone();
    let ingest = ingest(&shore);
    // An ack received live between track updates, for a command of another station.
    let mut tracks = vec![1];
    tracks.extend(robot.tracks(29, true).await);
    let ack_seq = robot.ack("c-elsewhere", true).await;
    tracks.extend(robot.tracks(10, true).await);
    assert_eq!(ack_seq, 31);
    wait_for_seqs(&shore.store, &robot_id, &tracks).await;
    wait_for_high_water(&ingest, &robot_id, 41).await;
    shore
        .wait_for("the live ack", |shore| {
            shore
                .state
                .metrics
                .render()
                .contains(r#"seatrack_shore_ingest_messages_total{topic="ack"} 1"#)
        })
        .await;
    let entries_before = shore.metric(BACKFILL_ENTRIES).await;

    let report = periodic_backfill(&ingest, &robot_id).await;
    assert_eq!(
        (report.proven, report.entries, report.pages),
        (42, 0, 0),
        "{report:?}"
    );
    assert_eq!(
        shore.store.journal_cursor(&robot_id).await.unwrap(),
        42,
        "the cursor moved to H+1"
    );
    assert_eq!(
        shore.metric(BACKFILL_ENTRIES).await,
        entries_before,
        "no entry crossed the link"
    );
    assert_eq!(
        (
            probes(&shore, "complete").await,
            probes(&shore, "gap").await
        ),
        (1, 0)
    );

    // More live updates: the next run proves just those.
    tracks.extend(robot.tracks(5, true).await);
    wait_for_high_water(&ingest, &robot_id, 46).await;
    let report = periodic_backfill(&ingest, &robot_id).await;
    assert_eq!((report.proven, report.entries), (5, 0), "{report:?}");
    assert_eq!(shore.store.journal_cursor(&robot_id).await.unwrap(), 47);
    // Nothing new live: the run reads from the cursor, and finds the journal's end.
    let report = periodic_backfill(&ingest, &robot_id).await;
    assert_eq!(
        (report.proven, report.entries, report.answered),
        (0, 0, true),
        "{report:?}"
    );
    assert_eq!(probes(&shore, "complete").await, 2);
    assert_eq!(shore.metric(BACKFILL_ENTRIES).await, entries_before);
    assert_eq!(shore.store.track_seqs(&robot_id).await.unwrap(), tracks);
}

#[tokio::test(flavor = "multi_thread")]
async fn track_updates_missed_live_make_the_probe_find_a_gap_and_are_read_once() {
    let shore = TestShore::start().await;
    let robot = JournalRobot::connect(&shore, "probe-2").await;
    let robot_id = robot.robot_id.clone();
    let ingest = ingest(&shore);
    robot.tracks(9, true).await; // 2..=10
    let missed = robot.tracks(5, false).await; // journaled, never on the link
    robot.tracks(5, true).await; // 16..=20
    assert_eq!(missed, (11..=15).collect::<Vec<_>>());
    wait_for_high_water(&ingest, &robot_id, 20).await;
    let all: Vec<u64> = (1..=20).collect();
    let live: Vec<u64> = all
        .iter()
        .copied()
        .filter(|seq| !missed.contains(seq))
        .collect();
    wait_for_seqs(&shore.store, &robot_id, &live).await;
    let duplicates_before = shore
        .metric("seatrack_shore_track_rows_duplicate_total")
        .await;

    let report = periodic_backfill(&ingest, &robot_id).await;
    assert_eq!(probes(&shore, "gap").await, 1);
    assert_eq!(probes(&shore, "complete").await, 0);
    assert_eq!(
        (report.proven, report.entries, report.inserted),
        (0, 20, 5),
        "read in full, the missing 5 new: {report:?}"
    );
    assert_eq!(
        shore.store.track_seqs(&robot_id).await.unwrap(),
        all,
        "every seq once"
    );
    assert_eq!(
        shore
            .metric("seatrack_shore_track_rows_duplicate_total")
            .await
            - duplicates_before,
        15,
        "the live ones were dropped by the key"
    );
    let rows = shore
        .store
        .tracks(&robot_id, Default::default(), None, 100)
        .await
        .unwrap();
    let backfilled: Vec<u64> = rows
        .iter()
        .filter(|row| row.source == TrackSource::Backfill)
        .map(|row| row.update.seq)
        .collect();
    assert_eq!(backfilled, missed);
    assert_eq!(shore.store.journal_cursor(&robot_id).await.unwrap(), 21);

    // Once closed, the next live range is proven again.
    robot.tracks(3, true).await;
    wait_for_high_water(&ingest, &robot_id, 23).await;
    let report = periodic_backfill(&ingest, &robot_id).await;
    assert_eq!((report.proven, report.entries), (3, 0), "{report:?}");
    assert_eq!(probes(&shore, "complete").await, 1);
}

#[tokio::test(flavor = "multi_thread")]
async fn an_ack_missed_live_makes_the_probe_find_a_gap_and_is_read() {
    let shore = TestShore::start().await;
    let robot = JournalRobot::connect(&shore, "probe-3").await;
    let robot_id = robot.robot_id.clone();
    let ingest = ingest(&shore);
    // A command of ours whose ack never reached us live (it timed out).
    let command = CommandRecord {
        command_id: "c-lost-ack".into(),
        robot_id: robot_id.to_string(),
        issued_by: "olga".into(),
        issued_at_us: now_us(),
        action_type: "stop".into(),
        action: r#"{"type":"stop"}"#.into(),
        answer: CommandAnswer::timeout("no ack within the timeout"),
    };
    shore.store.insert_command(&command).await.unwrap();
    robot.tracks(4, true).await; // 2..=5
    let ack_seq = robot.ack("c-lost-ack", false).await;
    robot.tracks(4, true).await; // 7..=10
    assert_eq!(ack_seq, 6);
    wait_for_high_water(&ingest, &robot_id, 10).await;

    let report = periodic_backfill(&ingest, &robot_id).await;
    assert_eq!(
        probes(&shore, "gap").await,
        1,
        "the journal holds an ack live ingest never saw"
    );
    assert_eq!(
        (report.proven, report.entries, report.inserted),
        (0, 10, 0),
        "{report:?}"
    );
    let log = shore
        .store
        .commands(Some(&robot_id), TimeRange::default(), 10)
        .await
        .unwrap();
    assert_eq!(
        (log[0].answer.outcome.as_str(), log[0].answer.ack_seq),
        ("accepted", Some(6)),
        "the backfilled ack answered the command"
    );
    assert_eq!(shore.store.journal_cursor(&robot_id).await.unwrap(), 11);
}

/// Journals and publishes track updates 1..=5 of `robot` and waits until live ingest
/// has stored them (`H` = 5).
async fn tracks_1_to_5_stored_live(shore: &TestShore, robot: &SimRobot) -> Arc<Ingest> {
    let robot_id = &robot.robot_id;
    robot.track(1, false).await;
    first_update_stored(&shore.store, robot_id, || {
        robot.put_raw(
            Topic::Tracks,
            wire::encode(&track_update(robot_id, 1, &[1, 2])),
        )
    })
    .await;
    for seq in 2..=5 {
        robot.track(seq, true).await;
    }
    let ingest = ingest(shore);
    wait_for_high_water(&ingest, robot_id, 5).await;
    ingest
}

#[tokio::test(flavor = "multi_thread")]
async fn an_edge_without_count_queries_is_read_in_full() {
    // SimRobot's queryable answers pages only and refuses `count=1`, as an older edge.
    // No liveliness token, so that the only backfill is the test's.
    let shore = TestShore::start().await;
    let robot = shore.robot("old-edge-1").await;
    let robot_id = robot.robot_id.clone();
    let ingest = tracks_1_to_5_stored_live(&shore, &robot).await;
    let report = within("backfill", ingest.backfill(&robot_id))
        .await
        .unwrap();
    assert_eq!(probes(&shore, "unsupported").await, 1);
    assert_eq!(probes(&shore, "complete").await, 0);
    assert_eq!((report.proven, report.inserted), (0, 0), "{report:?}");
    assert!(report.answered);
    assert_eq!(shore.store.journal_cursor(&robot_id).await.unwrap(), 6);
    assert_eq!(
        shore.store.track_seqs(&robot_id).await.unwrap(),
        (1..=5).collect::<Vec<_>>()
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn an_edge_that_does_not_answer_the_count_is_read_in_full() {
    // The queryable drops count queries without a reply; pages are still answered.
    let shore = TestShore::start().await;
    let robot = shore.robot("silent-count-1").await;
    robot
        .ignore_count_queries
        .store(true, std::sync::atomic::Ordering::SeqCst);
    let robot_id = robot.robot_id.clone();
    let ingest = tracks_1_to_5_stored_live(&shore, &robot).await;
    // Journaled, never published: only the full read can find it.
    robot.track(6, false).await;
    let report = within("backfill", ingest.backfill(&robot_id))
        .await
        .unwrap();
    assert_eq!(probes(&shore, "unanswered").await, 1);
    assert_eq!(probes(&shore, "complete").await, 0);
    assert_eq!((report.proven, report.inserted), (0, 1), "{report:?}");
    assert_eq!(shore.store.journal_cursor(&robot_id).await.unwrap(), 7);
    assert_eq!(
        shore.store.track_seqs(&robot_id).await.unwrap(),
        (1..=6).collect::<Vec<_>>()
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_catch_up_run_skips_the_proven_range_and_reads_only_what_follows() {
    let shore = TestShore::start().await;
    let robot = JournalRobot::connect(&shore, "probe-4").await;
    let robot_id = robot.robot_id.clone();
    let ingest = ingest(&shore);
    robot.tracks(9, true).await; // 2..=10, stored live
    wait_for_high_water(&ingest, &robot_id, 10).await;
    // The link drops: the robot journals on, nothing more is stored live.
    let missed = robot.tracks(5, false).await;
    let entries_before = shore.metric(BACKFILL_ENTRIES).await;

    // What a reappearance runs: the range up to H is proven, the rest is read.
    let report = within("backfill", ingest.backfill(&robot_id))
        .await
        .unwrap();
    assert_eq!(
        (report.proven, report.entries, report.inserted),
        (11, 5, 5),
        "{report:?}"
    );
    assert_eq!(probes(&shore, "complete").await, 1);
    assert_eq!(
        shore.metric(BACKFILL_ENTRIES).await - entries_before,
        5,
        "only the entries after H crossed the link"
    );
    assert_eq!(
        shore.store.track_seqs(&robot_id).await.unwrap(),
        (1..=15).collect::<Vec<_>>()
    );
    assert_eq!(missed, (11..=15).collect::<Vec<_>>());
    assert_eq!(shore.store.journal_cursor(&robot_id).await.unwrap(), 16);
}

/// A fleet log that stalls (another writer holds its SQLite file, so every write
/// waits out the busy timeout) stalls ingest's dispatch, but never Zenoh: the
/// subscription's callback only queues, so the shore's session still receives what
/// the robot sends at once, and what does not fit ingest's queue is dropped and
/// counted. Acks have a queue of their own and are not dropped with the tracks.
/// (Zenoh's default FIFO handler blocks its receive thread when full: the robot's
/// link, and every other link served by that thread, would stop.)
#[tokio::test(flavor = "multi_thread")]
async fn a_stalled_fleet_log_never_blocks_zenohs_receive_threads() {
    use seatrack_common::wire::{McuHealth, RobotStatus};

    let shore = TestShore::start().await;
    let mut robot = shore.robot("sphere-45").await;
    robot.ready(&shore).await;
    let probe = within(
        "a probe on the shore's own session",
        shore
            .session
            .declare_subscriber(robot.robot_id.key(Topic::Status).to_string())
            .with(zenoh::handlers::RingChannel::new(64)),
    )
    .await
    .unwrap();

    let mut writer = lock_fleet_log(&shore).await;

    // Statuses whose MCU health changes each time: ingest stores a fleet event for
    // each, and waits on the lock (5 s of busy timeout each).
    let mut status: RobotStatus = seatrack_tests::example("RobotStatus");
    status.robot_id = robot.robot_id.clone();
    for health in [
        McuHealth::Unresponsive,
        McuHealth::Connected,
        McuHealth::Unresponsive,
    ] {
        status.mcu.health = Some(health);
        robot.put_raw(Topic::Status, wire::encode(&status)).await;
    }
    // Then more tracks than ingest's queue holds, and an ack.
    let flood = seatrack_shore::ingest::DISPATCH_QUEUE as u64 * 2;
    for seq in 1..=flood {
        robot.track(seq, true).await;
    }
    let ack = CommandAck {
        robot_id: robot.robot_id.clone(),
        seq: flood + 1,
        command_id: "no-such-command".into(),
        acked_at_us: now_us(),
        outcome: AckOutcome::Accepted,
    };
    robot.put_raw(Topic::Ack, wire::encode(&ack)).await;
    // A last status, the marker: the shore's session gets it while ingest still waits.
    status.mcu.health = Some(McuHealth::Connected);
    status.seq = flood + 2;
    robot.put_raw(Topic::Status, wire::encode(&status)).await;
    let marker = within("the marker on the shore's session, ingest stalled", async {
        loop {
            let sample = probe.recv_async().await.unwrap();
            let got: RobotStatus = wire::decode(&sample.payload().to_bytes()).unwrap();
            if got.seq == flood + 2 {
                return got;
            }
        }
    })
    .await;
    assert_eq!(marker.mcu.health, Some(McuHealth::Connected));
    let dropped = shore
        .metric("seatrack_shore_ingest_dropped_total{topic=\"tracks\"}")
        .await;
    assert!(
        dropped > 0,
        "{flood} tracks behind a stalled dispatch, none dropped: was the queue bypassed?"
    );
    assert_eq!(
        shore
            .metric("seatrack_shore_ingest_dropped_total{topic=\"ack\"}")
            .await,
        0,
        "the ack was dropped with the tracks"
    );

    unlock_fleet_log(&mut writer).await;
    // Ingest catches up: the ack, queued on its own, is dispatched (an ack no command
    // awaits is counted as refused).
    wait_until("the ack to be dispatched", async || {
        shore
            .metric("seatrack_shore_zenoh_refused_total{reason=\"unmatched_ack\"}")
            .await
            == 1
    })
    .await;
}

/// One robot flooding the shore while its dispatch is stalled fills only its share
/// of the queue: another robot's status, sent after the flood, is still taken and
/// reaches the fleet state once the fleet log is free. Before, the flood filled
/// the whole queue and every other robot's samples were dropped with its own.
#[tokio::test(flavor = "multi_thread")]
async fn a_robot_flooding_a_stalled_shore_does_not_crowd_out_the_others() {
    use seatrack_common::wire::{McuHealth, RobotStatus};

    let shore = TestShore::start().await;
    let mut flooder = shore.robot("sphere-46").await;
    flooder.ready(&shore).await;
    let mut other = shore.robot("sphere-47").await;
    other.ready(&shore).await;
    let probe = within(
        "a probe on the shore's own session",
        shore
            .session
            .declare_subscriber("seatrack/*/status")
            .with(zenoh::handlers::RingChannel::new(64)),
    )
    .await
    .unwrap();
    let seen_on_the_shore = async |robot_id: &RobotId, seq: u64| {
        within("the status on the shore's session", async {
            loop {
                let sample = probe.recv_async().await.unwrap();
                let got: RobotStatus = wire::decode(&sample.payload().to_bytes()).unwrap();
                if got.robot_id == *robot_id && got.seq == seq {
                    return;
                }
            }
        })
        .await
    };
    let mut writer = lock_fleet_log(&shore).await;

    // The flooder stalls dispatch (each health change is a fleet event to store,
    // which waits on the lock), then sends far more than the whole queue holds.
    let mut status: RobotStatus = seatrack_tests::example("RobotStatus");
    status.robot_id = flooder.robot_id.clone();
    for health in [McuHealth::Unresponsive, McuHealth::Connected] {
        status.mcu.health = Some(health);
        flooder.put_raw(Topic::Status, wire::encode(&status)).await;
    }
    let flood = seatrack_shore::ingest::DISPATCH_QUEUE as u64 * 2;
    for seq in 1..=flood {
        flooder.track(seq, true).await;
    }
    // The last, a marker: once the shore's session has it, it has had the flood.
    status.seq = flood + 1;
    flooder.put_raw(Topic::Status, wire::encode(&status)).await;
    seen_on_the_shore(&flooder.robot_id, flood + 1).await;
    // Then the other robot's status, after the flood.
    let mut theirs: RobotStatus = seatrack_tests::example("RobotStatus");
    theirs.robot_id = other.robot_id.clone();
    theirs.seq = 1_000;
    other.put_raw(Topic::Status, wire::encode(&theirs)).await;
    seen_on_the_shore(&other.robot_id, 1_000).await;
    let dropped = shore
        .metric("seatrack_shore_ingest_dropped_total{topic=\"tracks\"}")
        .await;
    assert!(
        dropped > 0,
        "the flood was not dropped: was dispatch stalled?"
    );

    unlock_fleet_log(&mut writer).await;
    shore
        .wait_for("the other robot's status in the fleet state", |running| {
            running
                .state
                .fleet
                .snapshot(&other.robot_id)
                .and_then(|snapshot| snapshot.status)
                .is_some_and(|status| status.seq == 1_000)
        })
        .await;
}

/// An ack that answers no command the shore waits on is refused without the fleet
/// log (counted at once while another writer holds it), so a robot flooding
/// forged acks cannot hold the ack queue every robot shares; the late ack of a
/// command that timed out is still recorded live. Before, every ack that no
/// waiter took queried the fleet log, and waited on its lock.
#[tokio::test(flavor = "multi_thread")]
async fn a_forged_ack_is_refused_without_the_fleet_log_and_a_late_one_recorded() {
    let shore = TestShore::start_configured(|options| {
        options.ack_timeout = Duration::from_millis(300);
    })
    .await;
    let operator = shore.token("olga").await;
    let robot = shore.bare_session().await;
    let robot_id = RobotId::new("mute-2").unwrap();
    let _token = shore.go_online(&robot, &robot_id).await;
    let (status, _) = shore
        .call(
            "POST",
            "/api/v1/robots/mute-2/commands",
            Some(&operator),
            Some(serde_json::json!({"type": "stop"})),
        )
        .await;
    assert_eq!(status, reqwest::StatusCode::GATEWAY_TIMEOUT);
    let (_, audit) = shore
        .call("GET", "/api/v1/commands", Some(&operator), None)
        .await;
    let command_id = audit[0]["command_id"].as_str().unwrap().to_owned();
    let ack = |seq: u64, command_id: &str| {
        wire::encode(&CommandAck {
            robot_id: robot_id.clone(),
            seq,
            command_id: command_id.to_owned(),
            acked_at_us: now_us(),
            outcome: AckOutcome::Accepted,
        })
    };

    let mut writer = lock_fleet_log(&shore).await;
    let key = robot_id.key(Topic::Ack).to_string();
    within(
        "put a forged ack",
        robot.put(key.clone(), ack(1, "forged-1")),
    )
    .await
    .unwrap();
    let unmatched = "seatrack_shore_zenoh_refused_total{reason=\"unmatched_ack\"}";
    wait_until(
        "the forged ack refused while the fleet log is locked",
        async || shore.metric(unmatched).await == 1,
    )
    .await;
    unlock_fleet_log(&mut writer).await;

    within("put the late ack", robot.put(key, ack(2, &command_id)))
        .await
        .unwrap();
    wait_until("the late ack in the audit log", async || {
        let (_, audit) = shore
            .call("GET", "/api/v1/commands", Some(&operator), None)
            .await;
        audit[0]["outcome"] == "accepted"
    })
    .await;
    assert_eq!(shore.metric(unmatched).await, 1);
}

/// Capture times are whatever a robot's clock (or an attacker holding a robot's
/// identity) says. The extremes of `i64` once overflowed the shore's latency and
/// recording arithmetic and, in a build with overflow checks, killed the one task
/// that ingests every robot's tracks and frames.
#[tokio::test(flavor = "multi_thread")]
async fn extreme_capture_times_are_kept_and_ingest_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open_sqlite_in(dir.path()).await.unwrap();
    let mut options = crate::shore_support::test_options(dir.path());
    options.ingest.record_frames_every = Some(std::time::Duration::from_micros(1));
    let shore = TestShore::start_with(store, dir, Some(options)).await;
    let mut robot = shore.robot("clock-1").await;
    robot.ready(&shore).await;
    let robot_id = robot.robot_id.clone();
    let mut first = track_update(&robot_id, 1, &[1]);
    first.captured_at_us = i64::MIN;
    robot.put_raw(Topic::Tracks, wire::encode(&first)).await;
    let fleet = shore.running().state.fleet.clone();
    for (frame_seq, captured_at_us) in [(1, i64::MIN), (2, i64::MAX), (3, i64::MIN), (4, now_us())]
    {
        let meta = wire::FrameMeta {
            robot_id: robot_id.clone(),
            frame_seq,
            captured_at_us,
            image: wire::ImageSize {
                width_px: 320,
                height_px: 240,
            },
            jpeg_quality: 70,
        };
        within(
            "put frame",
            robot
                .session
                .put(
                    robot_id.key(Topic::Frame).to_string(),
                    jpeg(frame_seq as u8),
                )
                .attachment(wire::encode(&meta)),
        )
        .await
        .unwrap();
        let (fleet, id) = (fleet.clone(), robot_id.clone());
        shore
            .wait_for("the frame", move |_| {
                fleet
                    .latest_frame(&id)
                    .is_some_and(|f| f.meta.frame_seq == frame_seq)
            })
            .await;
    }
    let mut second = track_update(&robot_id, 2, &[1]);
    second.captured_at_us = i64::MAX;
    robot.put_raw(Topic::Tracks, wire::encode(&second)).await;

    wait_for_seqs(&shore.store, &robot_id, &[1, 2]).await;
    let stored = shore
        .store
        .tracks(&robot_id, TimeRange::default(), None, 10)
        .await
        .unwrap();
    assert_eq!(
        stored
            .iter()
            .map(|t| t.update.captured_at_us)
            .collect::<Vec<_>>(),
        [i64::MIN, i64::MAX],
        "stored as sent"
    );
    // Recording is paced by the shore's clock, so the frames' own times neither
    // stop nor skip it: every frame is recorded (one a microsecond at most, and
    // each arrived after the one before was ingested).
    let recorded = shore.store.clone();
    let id = robot_id.clone();
    wait_until("all four frames recorded", async || {
        recorded
            .frames(&id, Default::default(), 10)
            .await
            .unwrap()
            .len()
            == 4
    })
    .await;
}

/// A liveliness token that comes and goes while the robot's journal is slow to
/// answer starts one arrival backfill, not one per appearance: before, each
/// appearance queued a run of its own behind the robot's lock.
#[tokio::test(flavor = "multi_thread")]
async fn a_flapping_token_starts_one_arrival_backfill() {
    // The journal holds the arrival run's query through five appearances: on a
    // loaded machine that outlasted the 5 s query timeout, and the run's retry
    // was a third query.
    let shore = TestShore::start_configured(|options| {
        options.ingest.backfill_timeout = Duration::from_secs(60);
    })
    .await;
    let robot = shore.bare_session().await;
    let robot_id = RobotId::new("flap-1").unwrap();
    // The journal holds its queries until told to answer, then answers all,
    // held and new, with an empty page.
    let held: Arc<std::sync::Mutex<(bool, Vec<zenoh::query::Query>)>> = Arc::default();
    let queries = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let page = wire::encode(&wire::JournalPage {
        robot_id: robot_id.clone(),
        first_available_seq: 1,
        dropped: 0,
        next_since: None,
        entries: vec![],
    });
    let runtime = tokio::runtime::Handle::current();
    let (state, count, reply) = (held.clone(), queries.clone(), page.clone());
    let _journal = within(
        "the journal",
        robot
            .declare_queryable(robot_id.key(Topic::Journal).to_string())
            .callback(move |query| {
                count.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                let mut state = state.lock().unwrap();
                if state.0 {
                    let reply = reply.clone();
                    runtime.spawn(async move {
                        let _ = query.reply(query.key_expr().clone(), reply).await;
                    });
                } else {
                    state.1.push(query);
                }
            }),
    )
    .await
    .unwrap();
    let ingest = ingest(&shore);
    let mut last_token = None;
    for appearance in 1..=5 {
        let token = shore.go_online(&robot, &robot_id).await;
        if appearance == 1 {
            wait_until("the first run's query", async || {
                queries.load(std::sync::atomic::Ordering::SeqCst) == 1
            })
            .await;
        }
        assert_eq!(ingest.arrival_backfills(), 1, "appearance {appearance}");
        if appearance < 5 {
            within("the token to go", token.undeclare()).await.unwrap();
            shore.wait_online(&robot_id, false).await;
        } else {
            last_token = Some(token);
        }
    }
    // Answer: the one arrival run reads its empty page and ends.
    let waiting = {
        let mut state = held.lock().unwrap();
        state.0 = true;
        std::mem::take(&mut state.1)
    };
    for query in waiting {
        within(
            "a reply",
            query.reply(query.key_expr().clone(), page.clone()),
        )
        .await
        .unwrap();
    }
    // Runs of one robot are served in turn: when this one is done, every run
    // queued before it is too.
    within("a run after them", ingest.backfill(&robot_id))
        .await
        .unwrap();
    wait_until("the arrival run to end", async || {
        ingest.arrival_backfills() == 0
    })
    .await;
    assert_eq!(
        queries.load(std::sync::atomic::Ordering::SeqCst),
        2,
        "the arrival run's page and this run's"
    );
    drop(last_token);
}

/// `robot_id`'s journal on `robot`, with no end: every page it is asked for is
/// empty and names the next seq, answered after `delay`. Also the number of queries
/// it got.
async fn endless_journal(
    robot: &zenoh::Session,
    robot_id: &RobotId,
    delay: Duration,
) -> (
    zenoh::query::Queryable<()>,
    Arc<std::sync::atomic::AtomicU64>,
) {
    let runtime = tokio::runtime::Handle::current();
    let answering = robot_id.clone();
    let queries = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let counted = queries.clone();
    let journal = within(
        "the journal",
        robot
            .declare_queryable(robot_id.key(Topic::Journal).to_string())
            .callback(move |query| {
                counted.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                let Ok(wire::JournalRequest::Page(asked)) =
                    wire::JournalRequest::parse(query.parameters().as_str())
                else {
                    return;
                };
                let page = wire::encode(&wire::JournalPage {
                    robot_id: answering.clone(),
                    first_available_seq: 1,
                    dropped: 0,
                    next_since: Some(asked.since + 1),
                    entries: vec![],
                });
                runtime.spawn(async move {
                    tokio::time::sleep(delay).await;
                    let _ = query.reply(query.key_expr().clone(), page).await;
                });
            }),
    )
    .await
    .unwrap();
    (journal, queries)
}

/// A journal that answers slowly and always has a next page cannot hold the
/// shore's shutdown while a periodic round reads it. Before, the round's run went
/// on for up to `MAX_PAGES_PER_RUN` pages (here 2000 x 100 ms) behind the arrival
/// run, and `stop` waited for it; now it stops at once (and the round's run is cut
/// at its interval).
#[tokio::test(flavor = "multi_thread")]
async fn a_slow_endless_journal_does_not_hold_shutdown() {
    let mut shore = TestShore::start_configured(|options| {
        options.ingest.backfill_interval = Duration::from_millis(500);
    })
    .await;
    let robot = shore.bare_session().await;
    let robot_id = RobotId::new("endless-2").unwrap();
    let (_journal, queries) = endless_journal(&robot, &robot_id, Duration::from_millis(100)).await;
    let _token = shore.go_online(&robot, &robot_id).await;
    wait_until("the journal being read", async || {
        queries.load(std::sync::atomic::Ordering::SeqCst) >= 5
    })
    .await;
    // Two intervals: a periodic round has begun, behind the arrival run.
    tokio::time::sleep(Duration::from_millis(1000)).await;
    shore.stop().await;
}

/// A journal that always has a next page (each empty, one seq on) cannot hold a
/// run for good: it stops at `MAX_PAGES_PER_RUN`, its cursor where the pages
/// left it, and the next run goes on from there.
#[tokio::test(flavor = "multi_thread")]
async fn a_journal_without_end_stops_a_run_at_the_page_limit() {
    let shore = TestShore::start().await;
    let robot = shore.bare_session().await;
    let robot_id = RobotId::new("endless-1").unwrap();
    let (_journal, _queries) = endless_journal(&robot, &robot_id, Duration::ZERO).await;
    let ingest = ingest(&shore);
    let limit = seatrack_shore::ingest::MAX_PAGES_PER_RUN;
    let report = tokio::time::timeout(
        std::time::Duration::from_secs(120),
        ingest.backfill(&robot_id),
    )
    .await
    .expect("the run ends")
    .unwrap();
    assert_eq!(report.pages, limit);
    // The cursor moved one seq a page, from 0; the next run starts there.
    assert_eq!(
        shore.store.journal_cursor(&robot_id).await.unwrap(),
        u64::from(limit)
    );
}
