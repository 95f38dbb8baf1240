//! The edge journal over Zenoh: backfill returns exactly the missing sequence numbers.

use std::sync::{Arc, Mutex};

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::wire::{self, AckOutcome, CommandAck, JournalPage, JournalQuery, JournalRecord};
use seatrack_edge::link::journal::{Journal, JournalCaps};
use seatrack_edge::link::journal_server;
use seatrack_tests::{SessionPair, within};
use tokio_util::sync::CancellationToken;

async fn query(session: &zenoh::Session, selector: &str) -> Result<JournalPage, String> {
    within("a journal reply", async {
        loop {
            let replies = session.get(selector).await.unwrap();
            if let Ok(reply) = replies.recv_async().await {
                break match reply.result() {
                    Ok(sample) => Ok(wire::decode::<JournalPage>(&sample.payload().to_bytes()).unwrap()),
                    Err(error) => Err(error.payload().try_to_string().unwrap().into_owned()),
                };
            }
            // The queryable's declaration may still be on its way to this peer.
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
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
        let ack = CommandAck { robot_id: robot_id.clone(), seq, command_id: format!("c-{seq}"), acked_at_us: 0, outcome: AckOutcome::Accepted };
        journal.append(0, JournalRecord::Ack(ack)).unwrap();
    }
    let journal = Arc::new(Mutex::new(journal));
    let pair = SessionPair::open().await;
    let shutdown = CancellationToken::new();
    let server = tokio::spawn(journal_server::serve(pair.listener.clone(), robot_id.clone(), journal, shutdown.clone()));

    // The shore saw up to seq 19 and then lost the link: it asks from 20.
    let key = robot_id.key(Topic::Journal).to_string();
    let selector = format!("{key}?{}", JournalQuery { since: 20, limit: 25 }.to_parameters());
    let page = query(&pair.connector, &selector).await.unwrap();
    assert_eq!(page.entries.iter().map(|e| e.seq).collect::<Vec<_>>(), (20..45).collect::<Vec<_>>());
    assert_eq!(page.next_since, Some(45));
    let rest = query(&pair.connector, &format!("{key}?since=45")).await.unwrap();
    assert_eq!(rest.entries.iter().map(|e| e.seq).collect::<Vec<_>>(), (45..=50).collect::<Vec<_>>());
    assert_eq!(rest.next_since, None);

    let refused = query(&pair.connector, &format!("{key}?since=banana")).await.unwrap_err();
    assert!(refused.contains("since=\"banana\""), "{refused}");

    shutdown.cancel();
    within("the server to stop", server).await.unwrap().unwrap();
}
