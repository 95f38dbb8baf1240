//! Serves the journal on `seatrack/<robot_id>/journal` as a Zenoh queryable, so the
//! shore can backfill any range it missed (`since=<seq>;limit=<n>`) or count what a
//! range holds (`since=<seq>;until=<seq>;count=1`).
//!
//! Answers are read from a snapshot of the journal's segments ([`SharedJournal`]), so
//! a backfill paging the journal never holds the lock the publisher appends under.
//! Reading and replying run on tokio's blocking pool, one query at a time: a reply
//! blocks its thread while the uplink is congested (see `publisher`), and that
//! thread must not be one of the runtime's workers.
//!
//! Queries wait in a ring of [`QUERIES_WAITING`]: when it is full the oldest is
//! dropped (its querier gets an empty answer at once). Zenoh's default handler, a
//! FIFO of 256, blocks the receive thread of the query's link when it is full, and
//! with it everything else that link carries to this robot, its commands (a Stop)
//! included.

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::wire::{self, JournalRequest};

use tokio_util::sync::CancellationToken;

use zenoh::Wait;
use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::query::{Query, Queryable};

use super::journal::{JournalError, SharedJournal};
use super::publisher::LinkError;

/// Journal queries that may wait for an answer; past it the oldest is dropped. The
/// shore asks one page at a time per robot.
pub const QUERIES_WAITING: usize = 16;

/// The declared queryable's handler.
pub type Queries = Queryable<RingChannelHandler<Query>>;

#[derive(Debug, thiserror::Error)]
pub enum JournalServerError {
    #[error("cannot declare the journal queryable on {key}: {message}")]
    Declare { key: String, message: String },
}

/// The journal queryable, declared. The edge declares it before its liveliness token
/// (`EdgeLink::open`), so the shore's first backfill after the robot appears always
/// finds an answer; queries that arrive before [`serve_declared`] runs wait in its
/// ring.
pub async fn declare(session: &zenoh::Session, robot_id: &RobotId) -> Result<Queries, LinkError> {
    let key = robot_id.key(Topic::Journal).to_string();
    session
        .declare_queryable(key.clone())
        .with(RingChannel::new(QUERIES_WAITING))
        .await
        .map_err(|e| LinkError::Declare {
            what: "the journal queryable",
            key,
            message: e.to_string(),
        })
}

/// Answers journal queries until `shutdown` is cancelled.
///
/// A query with bad parameters gets a Zenoh error reply naming the problem; reading
/// the journal and replying happen on the blocking pool, so neither disk I/O nor a
/// congested uplink stalls the runtime.
pub async fn serve(
    session: zenoh::Session,
    robot_id: RobotId,
    journal: SharedJournal,
    shutdown: CancellationToken,
) -> Result<(), JournalServerError> {
    let queryable = declare(&session, &robot_id)
        .await
        .map_err(|error| match error {
            LinkError::Declare { key, message, .. } => JournalServerError::Declare { key, message },
            other => JournalServerError::Declare {
                key: robot_id.key(Topic::Journal).to_string(),
                message: other.to_string(),
            },
        })?;
    serve_declared(queryable, robot_id, journal, shutdown).await;
    Ok(())
}

/// Answers the queries of a [`declare`]d queryable until `shutdown` is cancelled or
/// the session closes.
pub async fn serve_declared(
    queryable: Queries,
    robot_id: RobotId,
    journal: SharedJournal,
    shutdown: CancellationToken,
) {
    loop {
        let query = tokio::select! {
            _ = shutdown.cancelled() => return,
            query = queryable.recv_async() => match query {
                Ok(query) => query,
                Err(_) => return, // the session closed
            },
        };
        let parsed = JournalRequest::parse(query.parameters().as_str());
        let journal = journal.clone();
        let thread_robot_id = robot_id.clone();
        // The read and the reply both on the blocking pool: the reply is put with the
        // query's congestion control (`Block` for a get), and Zenoh's put blocks its
        // thread while the uplink is congested, which must never be a runtime worker.
        let sent = tokio::task::spawn_blocking(move || {
            let reply = parsed
                .map_err(|error| error.to_string())
                .and_then(|request| {
                    // A reader that panics still gets the querier an error reply.
                    let read = std::panic::AssertUnwindSafe(|| {
                        answer(&journal, &thread_robot_id, request).map_err(|e| e.to_string())
                    });
                    std::panic::catch_unwind(read)
                        .unwrap_or_else(|_| Err("journal reader failed: it panicked".to_owned()))
                });
            match reply {
                Ok(payload) => query.reply(query.key_expr().clone(), payload).wait(),
                Err(message) => {
                    tracing::warn!(robot_id = %thread_robot_id, %message, "journal query refused");
                    query.reply_err(message).wait()
                }
            }
        })
        .await;
        match sent {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                tracing::warn!(robot_id = %robot_id, error = %e, "journal reply not sent")
            }
            Err(e) => {
                tracing::error!(robot_id = %robot_id, error = %e, "journal reply task failed")
            }
        }
    }
}

/// The encoded reply to one request: a [`wire::JournalPage`] or a
/// [`wire::JournalCount`]. Blocking (it reads the segment files), but without the
/// journal's writer lock. What the queryable answers, and what a test robot that
/// answers only some requests (as an older edge) answers with.
pub fn answer(
    journal: &SharedJournal,
    robot_id: &RobotId,
    request: JournalRequest,
) -> Result<Vec<u8>, JournalError> {
    match request {
        JournalRequest::Page(page) => journal.page(robot_id, page).map(|page| wire::encode(&page)),
        JournalRequest::Count(count) => journal
            .count(robot_id, count)
            .map(|count| wire::encode(&count)),
    }
}
