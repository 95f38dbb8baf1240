//! The edge journal over Zenoh: backfill returns exactly the missing sequence numbers,
//! count queries count a range (dropped entries included) and bad ones are refused.

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::wire::{
    self, AckOutcome, CommandAck, JournalCount, JournalCountQuery, JournalPage, JournalQuery,
    JournalRecord, examples,
};
use seatrack_edge::link::journal::{Journal, JournalCaps, SharedJournal};
use seatrack_edge::link::journal_server;
use seatrack_tests::{SessionPair, wait_until, within};
use tokio_util::sync::CancellationToken;

async fn query(session: &zenoh::Session, selector: &str) -> Result<JournalPage, String> {
    reply::<JournalPage>(session, selector).await
}

async fn reply<T: wire::WireMessage>(
    session: &zenoh::Session,
    selector: &str,
) -> Result<T, String> {
    // The queryable's declaration may still be on its way to this peer: ask again.
    wait_until("a journal reply", async || {
        let replies = session.get(selector).await.unwrap();
        let reply = replies.recv_async().await.ok()?;
        Some(match reply.result() {
            Ok(sample) => Ok(wire::decode::<T>(&sample.payload().to_bytes()).unwrap()),
            Err(error) => Err(error.payload().try_to_string().unwrap().into_owned()),
        })
    })
    .await
}

#[tokio::test(flavor = "multi_thread")]
async fn backfill_after_a_gap_returns_exactly_the_missing_entries() {
    let dir = tempfile::tempdir().unwrap();
    let robot_id = RobotId::new("sphere-11").unwrap();
    let mut journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
    for _ in 0..50 {
        let seq = journal.next_seq();
        let ack = CommandAck {
            robot_id: robot_id.clone(),
            seq,
            command_id: format!("c-{seq}"),
            acked_at_us: 0,
            outcome: AckOutcome::Accepted,
        };
        journal.append(0, JournalRecord::Ack(ack)).unwrap();
    }
    let journal = SharedJournal::new(journal);
    let pair = SessionPair::open().await;
    let shutdown = CancellationToken::new();
    let server = tokio::spawn(journal_server::serve(
        pair.listener.clone(),
        robot_id.clone(),
        journal,
        shutdown.clone(),
    ));

    // The shore saw up to seq 19 and then lost the link: it asks from 20.
    let key = robot_id.key(Topic::Journal).to_string();
    let selector = format!(
        "{key}?{}",
        JournalQuery {
            since: 20,
            limit: 25
        }
        .to_parameters()
    );
    let page = query(&pair.connector, &selector).await.unwrap();
    assert_eq!(
        page.entries.iter().map(|e| e.seq).collect::<Vec<_>>(),
        (20..45).collect::<Vec<_>>()
    );
    assert_eq!(page.next_since, Some(45));
    let rest = query(&pair.connector, &format!("{key}?since=45"))
        .await
        .unwrap();
    assert_eq!(
        rest.entries.iter().map(|e| e.seq).collect::<Vec<_>>(),
        (45..=50).collect::<Vec<_>>()
    );
    assert_eq!(rest.next_since, None);

    let refused = query(&pair.connector, &format!("{key}?since=banana"))
        .await
        .unwrap_err();
    assert!(refused.contains("since=\"banana\""), "{refused}");

    shutdown.cancel();
    within("the server to stop", server).await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn count_queries_count_a_range_and_say_what_was_dropped() {
    let dir = tempfile::tempdir().unwrap();
    let robot_id = RobotId::new("sphere-12").unwrap();
    // Small caps: the oldest segments are dropped while 300 entries are appended.
    let caps = JournalCaps {
        segment_bytes: 8 * 1024,
        max_bytes: 32 * 1024,
        ..JournalCaps::default()
    };
    let mut journal = Journal::open(dir.path(), caps).unwrap();
    let example: wire::TrackUpdate =
        wire::decode(examples::get("TrackUpdate").unwrap().as_bytes()).unwrap();
    for _ in 0..300 {
        let seq = journal.next_seq();
        // Every tenth entry an ack, the others tracks.
        let record = if seq.is_multiple_of(10) {
            JournalRecord::Ack(CommandAck {
                robot_id: robot_id.clone(),
                seq,
                command_id: format!("c-{seq}"),
                acked_at_us: 0,
                outcome: AckOutcome::Accepted,
            })
        } else {
            JournalRecord::Track(wire::TrackUpdate {
                robot_id: robot_id.clone(),
                seq,
                frame_seq: seq,
                ..example.clone()
            })
        };
        journal.append(0, record).unwrap();
    }
    let first = journal.first_available_seq();
    assert!(first > 1, "the caps dropped the oldest entries");
    let journal = SharedJournal::new(journal);
    let pair = SessionPair::open().await;
    let shutdown = CancellationToken::new();
    let server = tokio::spawn(journal_server::serve(
        pair.listener.clone(),
        robot_id.clone(),
        journal,
        shutdown.clone(),
    ));
    let key = robot_id.key(Topic::Journal).to_string();

    let count_of = |since: u64, until: u64| {
        let acks = (since.max(first)..until)
            .filter(|seq| seq.is_multiple_of(10))
            .count() as u64;
        (until.saturating_sub(since.max(first)) - acks, acks)
    };
    for (since, until) in [
        (first, 301),
        (first + 5, first + 37),
        (first + 9, first + 10),
        (first + 10, first + 11),
        (1, 301),
        (295, 400),
    ] {
        let selector = format!(
            "{key}?{}",
            JournalCountQuery {
                since,
                until: Some(until)
            }
            .to_parameters()
        );
        let count: JournalCount = reply(&pair.connector, &selector).await.unwrap();
        let end = until.min(301);
        assert_eq!(
            (count.tracks, count.acks),
            count_of(since, end),
            "[{since}, {until})"
        );
        assert_eq!(
            (count.robot_id.as_str(), count.since, count.until),
            (robot_id.as_str(), since, until)
        );
        assert_eq!(
            (count.first_available_seq, count.dropped),
            (first, first - 1)
        );
    }
    // Without `until` the count runs to the end.
    let to_end: JournalCount = reply(&pair.connector, &format!("{key}?since={first};count=1"))
        .await
        .unwrap();
    assert_eq!(
        (to_end.until, (to_end.tracks, to_end.acks)),
        (301, count_of(first, 301))
    );
    assert!(to_end.tracks > 0 && to_end.acks > 0);

    for (parameters, refusal) in [
        (
            "since=10;until=10;count=1",
            "until=10 must be greater than since=10",
        ),
        (
            "since=10;until=x;count=1",
            "until=\"x\" is not a sequence number",
        ),
        ("since=10;until=20", "until is only accepted with count=1"),
        (
            "since=10;count=2",
            "count=\"2\": the only count mode is count=1",
        ),
        ("count=1;limit=5", "limit does not apply to a count query"),
    ] {
        let refused = reply::<JournalCount>(&pair.connector, &format!("{key}?{parameters}"))
            .await
            .unwrap_err();
        assert!(refused.contains(refusal), "{parameters}: {refused}");
    }
    // Page queries are unchanged.
    let page = query(&pair.connector, &format!("{key}?since=295;limit=3"))
        .await
        .unwrap();
    assert_eq!(
        page.entries.iter().map(|e| e.seq).collect::<Vec<_>>(),
        vec![295, 296, 297]
    );

    shutdown.cancel();
    within("the server to stop", server).await.unwrap().unwrap();
}

/// Journal queries that wait for an answer (the edge declares its queryable before
/// it serves it, and a count over a long journal takes seconds on a Pi) never hold
/// up what else the link carries to the robot: past `QUERIES_WAITING` the oldest is
/// dropped. Before, they waited in Zenoh's default FIFO of 256, which blocks the
/// link's receive thread when full: a command sent after the queries (a Stop) was
/// not delivered.
#[tokio::test(flavor = "multi_thread")]
async fn waiting_journal_queries_never_hold_up_the_robots_commands() {
    let pair = SessionPair::open().await;
    let robot_id = RobotId::new("sphere-14").unwrap();
    // Declared, never served: every query waits.
    let _queries = within(
        "the journal queryable",
        journal_server::declare(&pair.listener, &robot_id),
    )
    .await
    .unwrap();
    let cmd_key = robot_id.key(Topic::Cmd).to_string();
    let commands = within(
        "a command subscriber",
        pair.listener.declare_subscriber(cmd_key.clone()),
    )
    .await
    .unwrap();
    // Once a probe arrives, both declarations (made in order on one session) have
    // reached the querier.
    wait_until("the subscriber known to the other session", async || {
        pair.connector.put(cmd_key.clone(), "probe").await.unwrap();
        tokio::time::timeout(std::time::Duration::from_millis(100), commands.recv_async())
            .await
            .is_ok()
    })
    .await;
    while commands.try_recv().ok().flatten().is_some() {}

    let journal_key = robot_id.key(Topic::Journal).to_string();
    let mut waiting = Vec::new();
    for _ in 0..600 {
        waiting.push(
            within(
                "a journal query sent",
                pair.connector
                    .get(format!("{journal_key}?since=0"))
                    .timeout(std::time::Duration::from_secs(60)),
            )
            .await
            .unwrap(),
        );
    }
    pair.connector.put(cmd_key, "stop").await.unwrap();
    let delivered = within("the command sent after the queries", async {
        loop {
            let sample = commands.recv_async().await.unwrap();
            if sample.payload().try_to_string().unwrap() == "stop" {
                return sample;
            }
        }
    })
    .await;
    assert_eq!(delivered.payload().try_to_string().unwrap(), "stop");
    // The oldest queries were dropped: their queriers have their (empty) answer.
    let answered = waiting.remove(0);
    let first = within("the first query's end", answered.recv_async()).await;
    assert!(first.is_err(), "a dropped query has no reply: {first:?}");
}
