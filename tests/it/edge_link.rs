//! The edge's Zenoh link on real sessions: journal-then-publish, frames with their
//! metadata, liveliness, and command intake.

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::wire::{self, Command, FrameMeta, JournalQuery, TrackUpdate};
use seatrack_edge::link::commands::{CommandIntake, DEFAULT_MAX_COMMAND_AGE, Intake};
use seatrack_edge::link::journal::{Journal, JournalCaps, SharedJournal};
use seatrack_edge::link::publisher::{EdgeLink, OutgoingFrame};
use seatrack_tests::{SessionPair, example, wait_until, within};
use zenoh::sample::SampleKind;

#[tokio::test(flavor = "multi_thread")]
async fn tracks_are_journaled_then_published_with_their_sequence_number() {
    let dir = tempfile::tempdir().unwrap();
    let robot_id = RobotId::new("sphere-21").unwrap();
    let journal = SharedJournal::new(Journal::open(dir.path(), JournalCaps::default()).unwrap());
    let pair = SessionPair::open().await;
    let tracks = within(
        "subscribe",
        pair.connector
            .declare_subscriber(Topic::Tracks.all_robots()),
    )
    .await
    .unwrap();
    let alive = within(
        "liveliness",
        pair.connector
            .liveliness()
            .declare_subscriber(Topic::Alive.all_robots())
            .history(true),
    )
    .await
    .unwrap();
    let link = EdgeLink::open(&pair.listener, robot_id.clone(), journal.clone())
        .await
        .unwrap();
    assert_eq!(
        within("robot appears", alive.recv_async())
            .await
            .unwrap()
            .kind(),
        SampleKind::Put
    );

    // Wait until the subscriber's declaration has reached the edge's session.
    let probe = pair
        .listener
        .declare_publisher(robot_id.key(Topic::Tracks).to_string())
        .await
        .unwrap();
    wait_until("a matching subscriber", async || {
        probe.matching_status().await.unwrap().matching()
    })
    .await;

    let mut update: TrackUpdate = example("TrackUpdate");
    update.robot_id = robot_id.clone();
    for frame_seq in 0..3 {
        update.frame_seq = frame_seq;
        let seq = link.send_tracks(update.clone()).unwrap();
        assert_eq!(seq, frame_seq + 1);
    }
    for expected_seq in 1..=3 {
        let sample = within("a track update", tracks.recv_async()).await.unwrap();
        let received: TrackUpdate = wire::decode(&sample.payload().to_bytes()).unwrap();
        assert_eq!(received.seq, expected_seq);
        assert_eq!(received.frame_seq, expected_seq - 1);
    }
    let page = journal
        .page(
            &robot_id,
            JournalQuery {
                since: 0,
                limit: 10,
            },
        )
        .unwrap();
    assert_eq!(
        page.entries.iter().map(|e| e.seq).collect::<Vec<_>>(),
        [1, 2, 3]
    );

    within("close", link.close()).await.unwrap();
    assert_eq!(
        within("robot leaves", alive.recv_async())
            .await
            .unwrap()
            .kind(),
        SampleKind::Delete
    );
}

/// A journal that cannot be written (its directory gone, as a failed or full disk
/// would make it) loses track updates to backfill but still answers commands and
/// reports status live: the shore's "exactly one ack" does not hang on the disk.
#[tokio::test(flavor = "multi_thread")]
async fn acks_and_status_go_out_live_when_the_journal_cannot_be_written() {
    use seatrack_common::wire::{CommandAck, RobotStatus};
    let dir = tempfile::tempdir().unwrap();
    let journal_dir = dir.path().join("journal");
    let robot_id = RobotId::new("sphere-24").unwrap();
    let journal = SharedJournal::new(Journal::open(&journal_dir, JournalCaps::default()).unwrap());
    let pair = SessionPair::open().await;
    let everything = within(
        "subscribe",
        pair.connector
            .declare_subscriber(format!("seatrack/{robot_id}/*")),
    )
    .await
    .unwrap();
    let link = EdgeLink::open(&pair.listener, robot_id.clone(), journal.clone())
        .await
        .unwrap();
    let probe = pair
        .listener
        .declare_publisher(robot_id.key(Topic::Ack).to_string())
        .await
        .unwrap();
    wait_until("a matching subscriber", async || {
        probe.matching_status().await.unwrap().matching()
    })
    .await;
    std::fs::remove_dir_all(&journal_dir).unwrap();

    let mut update: TrackUpdate = example("TrackUpdate");
    update.robot_id = robot_id.clone();
    assert!(
        link.send_tracks(update).is_err(),
        "journaled into a removed directory"
    );
    let mut ack: CommandAck = example("CommandAck:accepted");
    ack.command_id = "stop-on-a-full-disk".into();
    assert!(link.send_ack(ack).is_err());
    let mut status: RobotStatus = example("RobotStatus");
    status.robot_id = robot_id.clone();
    assert!(link.send_status(status).is_err());

    // The ack and the status arrive; the track update, which the shore would store
    // by a sequence number the journal has not taken, does not.
    let mut keys = Vec::new();
    for _ in 0..2 {
        let sample = within("a live message", everything.recv_async())
            .await
            .unwrap();
        keys.push(sample.key_expr().as_str().to_owned());
        if sample.key_expr().as_str().ends_with("/ack") {
            let ack: CommandAck = wire::decode(&sample.payload().to_bytes()).unwrap();
            assert_eq!(ack.command_id, "stop-on-a-full-disk");
            assert_eq!(ack.robot_id, robot_id);
            assert_eq!(ack.seq, seatrack_edge::link::publisher::LIVE_ONLY_SEQ);
        }
    }
    keys.sort();
    assert_eq!(
        keys,
        [
            format!("seatrack/{robot_id}/ack"),
            format!("seatrack/{robot_id}/status")
        ]
    );
    assert!(
        tokio::time::timeout(
            std::time::Duration::from_millis(300),
            everything.recv_async()
        )
        .await
        .is_err(),
        "the unjournaled track update was published"
    );
    drop(link);
}

#[tokio::test(flavor = "multi_thread")]
async fn frames_stream_as_jpeg_with_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let robot_id = RobotId::new("sphere-22").unwrap();
    let journal = SharedJournal::new(Journal::open(dir.path(), JournalCaps::default()).unwrap());
    let pair = SessionPair::open().await;
    let frames = within(
        "subscribe",
        pair.connector.declare_subscriber(Topic::Frame.all_robots()),
    )
    .await
    .unwrap();
    let link = EdgeLink::open(&pair.listener, robot_id.clone(), journal)
        .await
        .unwrap();
    let probe = pair
        .listener
        .declare_publisher(robot_id.key(Topic::Frame).to_string())
        .await
        .unwrap();
    wait_until("a matching subscriber", async || {
        probe.matching_status().await.unwrap().matching()
    })
    .await;

    let mut meta: FrameMeta = example("FrameMeta");
    meta.robot_id = robot_id.clone();
    let jpeg = [&[0xFF, 0xD8][..], &[1, 2, 3][..], &[0xFF, 0xD9][..]].concat();
    link.offer_frame(OutgoingFrame {
        meta: meta.clone(),
        jpeg: jpeg.clone(),
    });
    let sample = within("a frame", frames.recv_async()).await.unwrap();
    let attachment = sample.attachment().map(|a| a.to_bytes());
    assert_eq!(
        wire::decode_frame(&sample.payload().to_bytes(), attachment.as_deref()).unwrap(),
        meta
    );
    assert_eq!(&sample.payload().to_bytes()[..], &jpeg[..]);
    within("close", link.close()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn command_intake_separates_good_stale_and_malformed_commands() {
    let robot_id = RobotId::new("sphere-23").unwrap();
    let pair = SessionPair::open().await;
    let mut intake = CommandIntake::open(&pair.listener, robot_id.clone(), DEFAULT_MAX_COMMAND_AGE)
        .await
        .unwrap();
    let shore = within(
        "publisher",
        pair.connector
            .declare_publisher(robot_id.key(Topic::Cmd).to_string()),
    )
    .await
    .unwrap();
    wait_until("the edge's subscriber", async || {
        shore.matching_status().await.unwrap().matching()
    })
    .await;

    let mut command: Command = example("Command:select_track");
    command.robot_id = robot_id.clone();
    command.issued_at_us = seatrack_common::time::now_us();
    let mut stale = command.clone();
    stale.issued_at_us -= 60_000_000;
    within("put", shore.put(b"{\"schema\":1,\"robot_id\":7}".to_vec()))
        .await
        .unwrap();
    within("put", shore.put(wire::encode(&stale)))
        .await
        .unwrap();
    within("put", shore.put(wire::encode(&command)))
        .await
        .unwrap();

    assert!(matches!(
        within("intake 1", intake.next()).await,
        Some(Intake::Malformed(_))
    ));
    assert!(matches!(
        within("intake 2", intake.next()).await,
        Some(Intake::Rejected { .. })
    ));
    match within("intake 3", intake.next()).await {
        Some(Intake::Command(received)) => assert_eq!(received, command),
        other => panic!("expected the command, got {other:?}"),
    }
    assert_eq!(intake.malformed(), 1);
}
