//! The fleet log against both backends: the same tests on SQLite (a temp file) and on
//! a real PostgreSQL server (`seatrack_shore::testing`: a throwaway cluster, or
//! `SEATRACK_TEST_POSTGRES_URL`).

use seatrack_common::keys::RobotId;
use seatrack_shore::role::Role;
use seatrack_shore::store::{
    CommandAnswer, CommandOutcome, CommandRecord, EventRecord, FrameRecord, Store, TimeRange,
    TrackRow, TrackSource, UserRow,
};
use seatrack_tests::within;

use crate::shore_support::track_update;

async fn sqlite_store() -> (Store, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let store = within("open sqlite", Store::open_sqlite_in(dir.path()))
        .await
        .unwrap();
    (store, dir)
}

async fn postgres_store() -> Store {
    let url = seatrack_shore::testing::fresh_postgres_database().await;
    within("open postgres", Store::open(&url)).await.unwrap()
}

macro_rules! on_both_backends {
    ($($test:ident),* $(,)?) => {$(
        mod $test {
            #[tokio::test(flavor = "multi_thread")]
            async fn sqlite() {
                let (store, _dir) = super::sqlite_store().await;
                super::$test(store).await;
            }
            #[tokio::test(flavor = "multi_thread")]
            async fn postgres() {
                super::$test(super::postgres_store().await).await;
            }
        }
    )*};
}

on_both_backends!(
    track_rows_are_stored_once_per_robot_and_seq,
    a_stored_seq_with_other_content_is_a_conflict,
    track_history_pages_by_time_and_seq,
    missions_and_backfill_cursor,
    track_rows_counted_by_seq_range,
    audit_log_keeps_the_first_answer,
    events_users_and_sessions,
    frames_index_and_retention,
);

fn rows(robot: &RobotId, seqs: impl Iterator<Item = u64>, source: TrackSource) -> Vec<TrackRow> {
    seqs.map(|seq| TrackRow::from_update(&track_update(robot, seq, &[1, 2, 3]), 5, source).unwrap())
        .collect()
}

async fn track_rows_are_stored_once_per_robot_and_seq(store: Store) {
    let r1 = RobotId::new("r1").unwrap();
    let r2 = RobotId::new("r2").unwrap();
    // More than one multi-row statement per call.
    assert_eq!(
        within(
            "insert",
            store.insert_tracks(&rows(&r1, 1..=1200, TrackSource::Live))
        )
        .await
        .unwrap(),
        1200
    );
    // Backfill overlapping what live ingest stored: only the new rows count.
    let overlap = rows(&r1, 1100..=1500, TrackSource::Backfill);
    assert_eq!(
        within("insert overlap", store.insert_tracks(&overlap))
            .await
            .unwrap(),
        300
    );
    assert_eq!(
        within("insert again", store.insert_tracks(&overlap))
            .await
            .unwrap(),
        0
    );
    // The same sequence numbers of another robot are other rows.
    assert_eq!(
        within(
            "other robot",
            store.insert_tracks(&rows(&r2, 1..=10, TrackSource::Live))
        )
        .await
        .unwrap(),
        10
    );
    // The row-at-a-time baseline deduplicates too.
    assert_eq!(
        within(
            "row by row",
            store.insert_tracks_row_by_row(&rows(&r2, 5..=15, TrackSource::Live))
        )
        .await
        .unwrap(),
        5
    );

    let seqs = within("seqs", store.track_seqs(&r1)).await.unwrap();
    assert_eq!(seqs, (1..=1500).collect::<Vec<u64>>());
    assert_eq!(within("count", store.track_count()).await.unwrap(), 1515);
    assert_eq!(
        within("empty insert", store.insert_tracks(&[]))
            .await
            .unwrap(),
        0
    );
}

async fn a_stored_seq_with_other_content_is_a_conflict(store: Store) {
    let r1 = RobotId::new("r1").unwrap();
    let r2 = RobotId::new("r2").unwrap();
    within(
        "insert",
        store.insert_tracks(&rows(&r1, 1..=600, TrackSource::Live)),
    )
    .await
    .unwrap();
    // The same rows again (from backfill: another source, the same content).
    let again = rows(&r1, 1..=600, TrackSource::Backfill);
    assert_eq!(
        within("same content", store.conflicting_tracks(&again))
            .await
            .unwrap(),
        []
    );
    // Other content under stored seqs (across two chunks), beside new rows and rows
    // of another robot with the same seqs.
    let mut batch: Vec<TrackRow> = [3, 499, 501]
        .into_iter()
        .map(|seq| {
            TrackRow::from_update(&track_update(&r1, seq, &[9]), 5, TrackSource::Live).unwrap()
        })
        .collect();
    batch.extend(rows(&r1, 601..=602, TrackSource::Live));
    batch.extend(rows(&r2, 3..=3, TrackSource::Live));
    batch.extend(rows(&r1, 4..=4, TrackSource::Live));
    let mut conflicts = within("conflicts", store.conflicting_tracks(&batch))
        .await
        .unwrap();
    conflicts.sort();
    assert_eq!(
        conflicts,
        [
            ("r1".to_owned(), 3),
            ("r1".to_owned(), 499),
            ("r1".to_owned(), 501)
        ]
    );
}

async fn track_history_pages_by_time_and_seq(store: Store) {
    let r1 = RobotId::new("r1").unwrap();
    store
        .insert_tracks(&rows(&r1, 1..=100, TrackSource::Live))
        .await
        .unwrap();
    let all = store
        .tracks(&r1, TimeRange::default(), None, 1000)
        .await
        .unwrap();
    assert_eq!(all.len(), 100);
    assert_eq!(
        all[0].update,
        track_update(&r1, 1, &[1, 2, 3]),
        "the wire message comes back whole"
    );
    assert_eq!(all[0].source, TrackSource::Live);

    let from = track_update(&r1, 20, &[]).captured_at_us;
    let to = track_update(&r1, 29, &[]).captured_at_us;
    let range = TimeRange {
        from_us: Some(from),
        to_us: Some(to),
    };
    let page = store.tracks(&r1, range, None, 4).await.unwrap();
    assert_eq!(
        page.iter().map(|t| t.seq).collect::<Vec<_>>(),
        [20, 21, 22, 23]
    );
    let next = store.tracks(&r1, range, Some(23), 100).await.unwrap();
    assert_eq!(
        next.iter().map(|t| t.seq).collect::<Vec<_>>(),
        [24, 25, 26, 27, 28, 29]
    );
    let other = store
        .tracks(
            &RobotId::new("nobody").unwrap(),
            TimeRange::default(),
            None,
            10,
        )
        .await
        .unwrap();
    assert!(other.is_empty());

    // A page cut by its limit says more may follow; the last one does not.
    let cut = store
        .track_page(&r1, range, None, 4, usize::MAX)
        .await
        .unwrap();
    assert!(cut.more && cut.rows.len() == 4);
    let last = store
        .track_page(&r1, range, Some(23), 100, usize::MAX)
        .await
        .unwrap();
    assert!(!last.more && last.rows.len() == 6);

    // Large updates (a robot's may be up to the wire's 1 MiB each): a page ends once
    // its rows reach the byte budget, with the row that reached it, and says more
    // may follow; the next page goes on from its last row.
    let many: Vec<u32> = (0..200).collect();
    let big: Vec<TrackRow> = (101..=105)
        .map(|seq| {
            TrackRow::from_update(&track_update(&r1, seq, &many), 5, TrackSource::Live).unwrap()
        })
        .collect();
    let size = big[0].body.len();
    assert!(size > 20_000, "{size}");
    store.insert_tracks(&big).await.unwrap();
    let seqs = |rows: &[seatrack_shore::store::StoredTrack]| -> Vec<u64> {
        rows.iter().map(|t| t.seq).collect()
    };
    let page = store
        .track_page(&r1, TimeRange::default(), Some(100), 100, 2 * size + 1)
        .await
        .unwrap();
    assert_eq!(seqs(&page.rows), [101, 102, 103]);
    assert!(page.more);
    assert_eq!(page.rows[0].update.tracks.len(), 200);
    let page = store
        .track_page(&r1, TimeRange::default(), Some(103), 100, 2 * size + 1)
        .await
        .unwrap();
    assert_eq!(seqs(&page.rows), [104, 105]);
    assert!(!page.more);
    // A budget smaller than one row still gives that row.
    let page = store
        .track_page(&r1, TimeRange::default(), Some(100), 100, 1)
        .await
        .unwrap();
    assert_eq!(seqs(&page.rows), [101]);
    assert!(page.more);
}

async fn missions_and_backfill_cursor(store: Store) {
    let r1 = RobotId::new("r1").unwrap();
    store.touch_robot(&r1, 100).await.unwrap();
    store.touch_robot(&r1, 50).await.unwrap();
    let robots = store.robots().await.unwrap();
    assert_eq!(
        (robots[0].first_seen_at_us, robots[0].last_seen_at_us),
        (100, 100),
        "last seen never goes back"
    );

    let first = store.start_mission(&r1, 100).await.unwrap();
    store.end_mission(&first, 200).await.unwrap();
    let second = store.start_mission(&r1, 300).await.unwrap();
    store.touch_robot(&r1, 400).await.unwrap();
    assert_eq!(store.close_open_missions().await.unwrap(), 1);
    let missions = store.missions(&r1, 1000).await.unwrap();
    assert_eq!(missions.len(), 2);
    assert_eq!(
        (missions[0].mission_id.as_str(), missions[0].ended_at_us),
        (first.as_str(), Some(200))
    );
    assert_eq!(
        (missions[1].mission_id.as_str(), missions[1].ended_at_us),
        (second.as_str(), Some(400))
    );

    // A limit takes the newest, still oldest first.
    let third = store.start_mission(&r1, 500).await.unwrap();
    let newest: Vec<String> = (store.missions(&r1, 2).await.unwrap())
        .into_iter()
        .map(|mission| mission.mission_id)
        .collect();
    assert_eq!(newest, [second.clone(), third]);

    assert_eq!(store.journal_cursor(&r1).await.unwrap(), 0);
    store.advance_journal_cursor(&r1, 42).await.unwrap();
    store.advance_journal_cursor(&r1, 7).await.unwrap();
    assert_eq!(
        store.journal_cursor(&r1).await.unwrap(),
        42,
        "the cursor never moves back"
    );
    assert_eq!(
        store
            .journal_cursor(&RobotId::new("new").unwrap())
            .await
            .unwrap(),
        0
    );
}

async fn track_rows_counted_by_seq_range(store: Store) {
    let r1 = RobotId::new("r1").unwrap();
    let r2 = RobotId::new("r2").unwrap();
    // r1 holds 1..=20 without 7 and 13; r2 overlaps it and must not be counted.
    let seqs = (1..=20).filter(|seq| *seq != 7 && *seq != 13);
    within(
        "insert",
        store.insert_tracks(&rows(&r1, seqs, TrackSource::Live)),
    )
    .await
    .unwrap();
    within(
        "insert",
        store.insert_tracks(&rows(&r2, 1..=30, TrackSource::Live)),
    )
    .await
    .unwrap();
    // (since, until exclusive, rows)
    for (since, until, expected) in [
        (0, 21, 18),
        (1, 21, 18),
        (1, 7, 6),
        (7, 8, 0),
        (7, 14, 5),
        (20, 21, 1),
        (21, 100, 0),
        (5, 5, 0),
    ] {
        let counted = within("count", store.track_count_in(&r1, since, until))
            .await
            .unwrap();
        assert_eq!(counted, expected, "[{since}, {until})");
    }
    assert_eq!(
        store
            .track_count_in(&RobotId::new("r9").unwrap(), 0, 100)
            .await
            .unwrap(),
        0
    );
    // Beyond what the fleet log can hold: a clear error, not a wrong count.
    assert!(store.track_count_in(&r1, 0, u64::MAX).await.is_err());
}

fn command(command_id: &str, issued_at_us: i64) -> CommandRecord {
    CommandRecord {
        command_id: command_id.into(),
        robot_id: "r1".into(),
        issued_by: "olga".into(),
        issued_at_us,
        action_type: "stop".into(),
        action: r#"{"type":"stop"}"#.into(),
        answer: CommandAnswer::pending(),
    }
}

/// An answer with every column given.
fn answer(
    outcome: CommandOutcome,
    reason: Option<&str>,
    detail: Option<&str>,
    acked_at_us: Option<i64>,
    ack_seq: Option<i64>,
) -> CommandAnswer {
    CommandAnswer {
        outcome,
        reason: reason.map(str::to_owned),
        detail: detail.map(str::to_owned),
        acked_at_us,
        ack_seq,
    }
}

async fn audit_log_keeps_the_first_answer(store: Store) {
    store.insert_command(&command("c1", 10)).await.unwrap();
    store.insert_command(&command("c2", 20)).await.unwrap();
    // Another robot's ack never completes r1's command.
    assert!(
        !store
            .complete_command(
                "r2",
                "c1",
                &answer(CommandOutcome::Accepted, None, None, Some(11), Some(5))
            )
            .await
            .unwrap()
    );
    assert!(
        store
            .complete_command(
                "r1",
                "c1",
                &answer(CommandOutcome::Accepted, None, None, Some(11), Some(5))
            )
            .await
            .unwrap()
    );
    assert!(
        !store
            .complete_command(
                "r1",
                "c1",
                &answer(
                    CommandOutcome::Rejected,
                    Some("stale_command"),
                    Some("x"),
                    Some(12),
                    Some(6)
                )
            )
            .await
            .unwrap()
    );
    // A timeout may still get its (late or backfilled) ack.
    assert!(
        store
            .complete_command(
                "r1",
                "c2",
                &answer(CommandOutcome::Timeout, None, Some("no ack"), None, None)
            )
            .await
            .unwrap()
    );
    assert!(
        store
            .complete_command(
                "r1",
                "c2",
                &answer(
                    CommandOutcome::Rejected,
                    Some("unavailable"),
                    Some("stopped"),
                    Some(25),
                    Some(9)
                )
            )
            .await
            .unwrap()
    );

    let log = store
        .commands(None, TimeRange::default(), 10)
        .await
        .unwrap();
    assert_eq!(
        log.iter()
            .map(|c| c.command_id.as_str())
            .collect::<Vec<_>>(),
        ["c2", "c1"],
        "newest first"
    );
    assert_eq!(
        (
            log[1].answer.outcome.as_str(),
            log[1].answer.acked_at_us,
            log[1].answer.ack_seq
        ),
        ("accepted", Some(11), Some(5))
    );
    assert_eq!(
        (
            log[0].answer.outcome.as_str(),
            log[0].answer.reason.as_deref()
        ),
        ("rejected", Some("unavailable"))
    );
    let r1 = RobotId::new("r1").unwrap();
    let ranged = store
        .commands(
            Some(&r1),
            TimeRange {
                from_us: Some(15),
                to_us: None,
            },
            10,
        )
        .await
        .unwrap();
    assert_eq!(ranged.len(), 1);
    assert!(
        store
            .commands(Some(&RobotId::new("r9").unwrap()), TimeRange::default(), 10)
            .await
            .unwrap()
            .is_empty()
    );
}

async fn events_users_and_sessions(store: Store) {
    for (index, kind) in ["robot_online", "command", "robot_offline"]
        .iter()
        .enumerate()
    {
        let event = EventRecord {
            event_id: format!("e{index}"),
            robot_id: (index != 1).then(|| "r1".to_owned()),
            at_us: index as i64 * 10,
            kind: (*kind).into(),
            detail: "d".into(),
        };
        store.insert_event(&event).await.unwrap();
    }
    let events = store.events(None, TimeRange::default(), 10).await.unwrap();
    assert_eq!(
        events.iter().map(|e| e.kind.as_str()).collect::<Vec<_>>(),
        ["robot_offline", "command", "robot_online"]
    );
    let r1 = RobotId::new("r1").unwrap();
    assert_eq!(
        store
            .events(Some(&r1), TimeRange::default(), 10)
            .await
            .unwrap()
            .len(),
        2
    );
    assert_eq!(
        store
            .events(None, TimeRange::default(), 1)
            .await
            .unwrap()
            .len(),
        1
    );

    let user = UserRow {
        username: "olga".into(),
        role: Role::Operator,
        password_hash: "h".into(),
        created_at_us: 1,
    };
    assert!(store.create_user(&user).await.unwrap());
    assert!(
        !store.create_user(&user).await.unwrap(),
        "user names are unique"
    );
    assert_eq!(store.user_count().await.unwrap(), 1);
    assert_eq!(store.user("olga").await.unwrap(), Some(user.clone()));
    assert_eq!(store.user("nobody").await.unwrap(), None);
    // An upsert replaces the role and hash of an existing user and creates a new one.
    let reset = UserRow {
        role: Role::Viewer,
        password_hash: "h2".into(),
        created_at_us: 2,
        ..user.clone()
    };
    store.upsert_user(&reset).await.unwrap();
    assert_eq!(
        store.user("olga").await.unwrap(),
        Some(UserRow {
            created_at_us: 1,
            ..reset
        })
    );
    store
        .upsert_user(&UserRow {
            username: "piet".into(),
            ..user.clone()
        })
        .await
        .unwrap();
    assert_eq!(store.user_count().await.unwrap(), 2);
    store.upsert_user(&user).await.unwrap();

    store
        .create_session("live", "olga", 0, 1_000)
        .await
        .unwrap();
    store
        .create_session("expired", "olga", 0, 10)
        .await
        .unwrap();
    assert_eq!(
        store
            .session_user("live", 500)
            .await
            .unwrap()
            .map(|u| u.username),
        Some("olga".into())
    );
    assert_eq!(store.session_user("expired", 500).await.unwrap(), None);
    assert_eq!(store.session_user("unknown", 500).await.unwrap(), None);
    store.delete_session("live").await.unwrap();
    assert_eq!(store.session_user("live", 500).await.unwrap(), None);

    // A login past the user's session cap ends the oldest; one that has expired by
    // then ends too (before, every session stayed until retention).
    let cap = seatrack_shore::store::MAX_SESSIONS_PER_USER as i64;
    for n in 0..cap + 6 {
        let token = format!("s{n}");
        store
            .create_session(&token, "olga", 100 + n, 10_000)
            .await
            .unwrap();
    }
    let live = async |n: i64| {
        store
            .session_user(&format!("s{n}"), 200)
            .await
            .unwrap()
            .is_some()
    };
    for n in 0..6 {
        assert!(!live(n).await, "s{n}, among the oldest, still live");
    }
    for n in 6..cap + 6 {
        assert!(live(n).await, "s{n}, among the newest, ended");
    }
    assert_eq!(
        store.session_user("expired", 5).await.unwrap(),
        None,
        "expired, gone"
    );
}

async fn frames_index_and_retention(store: Store) {
    let r1 = RobotId::new("r1").unwrap();
    store.touch_robot(&r1, 0).await.unwrap();
    // Received in the opposite order to their capture times: the robot's clock
    // went back.
    for captured_at_us in [100, 200, 300] {
        let frame = FrameRecord {
            robot_id: "r1".into(),
            captured_at_us,
            frame_seq: captured_at_us / 100,
            path: format!("r1/{captured_at_us}.jpg"),
            size_bytes: 1000,
            received_at_us: 400 - captured_at_us,
        };
        store.insert_frame(&frame).await.unwrap();
        store.insert_frame(&frame).await.unwrap();
    }
    assert_eq!(store.frames_bytes().await.unwrap(), 3000);
    assert_eq!(
        store.oldest_frames(1).await.unwrap()[0].captured_at_us,
        300,
        "the oldest is the first received, whatever the robot's clock said"
    );
    let in_range = store
        .frames(
            &r1,
            TimeRange {
                from_us: Some(150),
                to_us: Some(300),
            },
            10,
        )
        .await
        .unwrap();
    assert_eq!(in_range.len(), 2);

    // Retention goes by the shore's clock: seq 1 was captured "in the future" and
    // seq 3 in 1970 (a Pi without a real-time clock), and both go by when they
    // were received.
    let mut tracks = rows(&r1, 1..=3, TrackSource::Live);
    for (row, (captured_at_us, received_at_us)) in
        tracks
            .iter_mut()
            .zip([(i64::MAX, 100), (200, 200), (0, 300)])
    {
        row.captured_at_us = captured_at_us;
        row.received_at_us = received_at_us;
    }
    store.insert_tracks(&tracks).await.unwrap();
    let (purged, old_frames) = store.purge_before(250).await.unwrap();
    assert_eq!(purged.tracks, 2);
    assert_eq!(store.track_seqs(&r1).await.unwrap(), [3]);
    assert_eq!(purged.frames, 2);
    let mut purged_paths: Vec<_> = old_frames.iter().map(|f| f.path.as_str()).collect();
    purged_paths.sort();
    assert_eq!(
        purged_paths,
        ["r1/200.jpg", "r1/300.jpg"],
        "the caller gets the files to delete"
    );
    assert_eq!(store.frames_bytes().await.unwrap(), 1000);
    let (purged, _) = store.purge_before(301).await.unwrap();
    assert_eq!((purged.tracks, purged.frames), (1, 1));
    assert_eq!(store.frames_bytes().await.unwrap(), 0);
}

#[tokio::test(flavor = "multi_thread")]
async fn postgres_reopens_a_migrated_database_with_its_rows() {
    let url = seatrack_shore::testing::fresh_postgres_database().await;
    let r1 = RobotId::new("r1").unwrap();
    let store = within("open", Store::open(&url)).await.unwrap();
    store
        .insert_tracks(&rows(&r1, 1..=3, TrackSource::Live))
        .await
        .unwrap();
    store.close().await;
    let reopened = within("reopen", Store::open(&url)).await.unwrap();
    assert_eq!(reopened.track_seqs(&r1).await.unwrap(), [1, 2, 3]);
}

#[tokio::test(flavor = "multi_thread")]
async fn sqlite_fleet_log_is_one_wal_file_in_the_data_dir() {
    let (store, dir) = sqlite_store().await;
    assert_eq!(
        store.sqlite_journal_mode().await.unwrap().as_deref(),
        Some("wal")
    );
    assert!(
        dir.path()
            .join(seatrack_shore::store::SQLITE_FILE)
            .is_file()
    );
    store.close().await;
    // Reopening the same file runs the migrator again (a no-op) and keeps the rows.
    let reopened = Store::open_sqlite_in(dir.path()).await.unwrap();
    reopened
        .insert_tracks(&rows(
            &RobotId::new("r1").unwrap(),
            1..=2,
            TrackSource::Live,
        ))
        .await
        .unwrap();
    reopened.close().await;
    let again = Store::open_sqlite_in(dir.path()).await.unwrap();
    assert_eq!(again.track_count().await.unwrap(), 2);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_bad_database_url_is_a_clear_error() {
    let error = Store::open("mysql://localhost/db")
        .await
        .unwrap_err()
        .to_string();
    assert!(error.contains("neither sqlite"), "{error}");
}
