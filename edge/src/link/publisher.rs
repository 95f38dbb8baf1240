//! The edge's Zenoh side: journal-then-publish for tracks, status and acks, a
//! latest-only frame stream on its own thread, and the liveliness token.
//!
//! Every message that goes into the fleet log is stamped with the journal's next
//! sequence number, appended to the journal, and only then published, so whatever the
//! shore misses live it can backfill by `seq`. The append is the only journal work on
//! this path: reads and fsync happen elsewhere, without the writer's lock
//! ([`SharedJournal`]).
//!
//! **The caller never waits on the network.** Tracks, status and acks are put with
//! `CongestionControl::Block`, and Zenoh's `put` (its future too) blocks the calling
//! thread while the link's transmit queue is full, for up to `wait_before_close` (5 s
//! by default), on a slow or stalled uplink. So each of the three topics has an
//! *uplink*: a thread of its own that does the puts, fed through a bounded queue
//! ([`UPLINK_QUEUE`]). A send journals the message and hands it to the queue; a full
//! queue drops the live copy (counted in [`LinkCounters::uplink_dropped`]), which the
//! shore backfills from the journal. The pipeline's vision thread, which sends the
//! tracks, never stalls on the network, and its command loop, which sends status and
//! acks, is always free to take the next command: a STOP is acted on while the
//! uplink is congested. One thread per topic, so a blocked track put does
//! not hold an ack back either (Zenoh queues each priority on its own).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, mpsc as std_mpsc};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::time::now_us;
use seatrack_common::wire::{
    self, Command, CommandAck, FrameMeta, JournalRecord, RobotStatus, TrackUpdate, WireMessage,
};
use zenoh::Wait;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Publisher;
use zenoh::qos::{CongestionControl, Priority};

use super::journal::{JournalError, SharedJournal};
use super::latest::LatestSlot;
use crate::warn_limit::WarnLimit;

/// The `seq` of a status or ack sent live although the journal could not take it
/// (journal sequence numbers start at 1).
pub const LIVE_ONLY_SEQ: u64 = 0;

/// What becomes of a message the journal cannot take ([`EdgeLink`]'s
/// journal-then-publish).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Unjournaled {
    /// Not sent either.
    Lost,
    /// Sent live all the same.
    LiveAnyway,
}

#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("cannot declare {what} on {key}: {message}")]
    Declare {
        what: &'static str,
        key: String,
        message: String,
    },
    #[error("cannot publish on {key}: {message}")]
    Publish { key: String, message: String },
    #[error(transparent)]
    Journal(#[from] JournalError),
}

/// Zenoh priorities of what the edge publishes. Tracks, status and acks (1-3) and
/// frames (6) fall into different ranges of the two-link split `?prio=1-5` /
/// `?prio=6-7` (`docs/edge.example.toml`), so a backlog of frames on one TCP link never
/// queues in front of a track (a single link is FIFO whatever the priority).
pub const ACK_PRIORITY: Priority = Priority::RealTime;
pub const TRACKS_PRIORITY: Priority = Priority::InteractiveHigh;
pub const STATUS_PRIORITY: Priority = Priority::InteractiveLow;
pub const FRAME_PRIORITY: Priority = Priority::DataLow;

/// Messages of one topic (tracks, status or acks) waiting for its uplink thread. At
/// 30 track updates a second this is over 8 s of a stalled link; what does not fit is
/// dropped live and backfilled from the journal.
pub const UPLINK_QUEUE: usize = 256;
/// How long [`EdgeLink::close`] lets the uplinks send what is queued; what is left
/// after that is in the journal for the shore's backfill.
pub const CLOSE_DRAIN: Duration = Duration::from_secs(2);

/// A JPEG frame waiting to be streamed.
#[derive(Debug, Clone)]
pub struct OutgoingFrame {
    pub meta: FrameMeta,
    pub jpeg: Vec<u8>,
}

/// Counters of the link, for status and metrics.
#[derive(Debug, Default)]
pub struct LinkCounters {
    pub frames_sent: AtomicU64,
    pub frames_failed: AtomicU64,
    /// Tracks, status and acks journaled but not published live because their
    /// uplink's queue was full (the shore backfills them).
    pub uplink_dropped: AtomicU64,
    /// Tracks, status and acks whose put failed (journaled: the shore backfills them).
    pub uplink_failed: AtomicU64,
}

/// The edge's open link to the fleet.
pub struct EdgeLink {
    robot_id: RobotId,
    journal: SharedJournal,
    tracks: Uplink,
    status: Uplink,
    acks: Uplink,
    frames: Arc<LatestSlot<OutgoingFrame>>,
    frame_thread: Option<JoinHandle<()>>,
    counters: Arc<LinkCounters>,
    alive: Option<LivelinessToken>,
}

async fn publisher(
    session: &zenoh::Session,
    robot_id: &RobotId,
    topic: Topic,
    priority: Priority,
    congestion_control: CongestionControl,
) -> Result<Publisher<'static>, LinkError> {
    let key = robot_id.key(topic).to_string();
    session
        .declare_publisher(key.clone())
        .priority(priority)
        .congestion_control(congestion_control)
        .await
        .map_err(|e| LinkError::Declare {
            what: "a publisher",
            key,
            message: e.to_string(),
        })
}

impl EdgeLink {
    /// Declares the robot's publishers and liveliness token on `session`.
    ///
    /// Tracks, status and acks are reliable and block under congestion (they are
    /// small and must not be lost), each put from its own uplink thread; frames are
    /// low priority, dropped under congestion and latest-only, published from their
    /// own thread. A blocked `put` never stalls the async runtime or the pipeline.
    pub async fn open(
        session: &zenoh::Session,
        robot_id: RobotId,
        journal: SharedJournal,
    ) -> Result<EdgeLink, LinkError> {
        let tracks = publisher(
            session,
            &robot_id,
            Topic::Tracks,
            TRACKS_PRIORITY,
            CongestionControl::Block,
        )
        .await?;
        let status = publisher(
            session,
            &robot_id,
            Topic::Status,
            STATUS_PRIORITY,
            CongestionControl::Block,
        )
        .await?;
        let acks = publisher(
            session,
            &robot_id,
            Topic::Ack,
            ACK_PRIORITY,
            CongestionControl::Block,
        )
        .await?;
        let frame_publisher = publisher(
            session,
            &robot_id,
            Topic::Frame,
            FRAME_PRIORITY,
            CongestionControl::Drop,
        )
        .await?;
        let alive_key = robot_id.key(Topic::Alive).to_string();
        let alive = session
            .liveliness()
            .declare_token(alive_key.clone())
            .await
            .map_err(|e| LinkError::Declare {
                what: "the liveliness token",
                key: alive_key,
                message: e.to_string(),
            })?;

        let frames = Arc::new(LatestSlot::new());
        let counters = Arc::new(LinkCounters::default());
        let tracks = Uplink::spawn(&robot_id, Topic::Tracks, tracks, &counters)?;
        let status = Uplink::spawn(&robot_id, Topic::Status, status, &counters)?;
        let acks = Uplink::spawn(&robot_id, Topic::Ack, acks, &counters)?;
        let frame_thread = {
            let frames = frames.clone();
            let counters = counters.clone();
            let thread_robot_id = robot_id.clone();
            std::thread::Builder::new()
                .name(format!("frames-{robot_id}"))
                .spawn(move || {
                    stream_frames(&frame_publisher, &frames, &counters, &thread_robot_id)
                })
                .map_err(|e| LinkError::Declare {
                    what: "the frame thread",
                    key: robot_id.to_string(),
                    message: e.to_string(),
                })?
        };
        Ok(EdgeLink {
            robot_id,
            journal,
            tracks,
            status,
            acks,
            frames,
            frame_thread: Some(frame_thread),
            counters,
            alive: Some(alive),
        })
    }

    pub fn robot_id(&self) -> &RobotId {
        &self.robot_id
    }

    pub fn counters(&self) -> &LinkCounters {
        &self.counters
    }

    /// Frames replaced in the latest-only slot before the link could send them.
    pub fn frames_skipped(&self) -> u64 {
        self.frames.replaced()
    }

    /// Stamps `message` with the journal's next sequence number, appends it, and only
    /// then hands it to its uplink: whatever the shore misses live, it can backfill by
    /// `seq`. Never waits on the network.
    ///
    /// When the journal cannot take it (a full or failed disk), a message that is
    /// `LiveAnyway` is still handed to its uplink, with `seq` 0: no journal entry
    /// carries 0, so the shore counts it in no proof of a journal range, and the
    /// next entry keeps the number the journal did not take. A `Lost` one is not
    /// sent (the shore stores track rows by their seq). Either way the error is
    /// returned.
    fn journal_then_publish<T: WireMessage + Clone>(
        &self,
        uplink: &Uplink,
        mut message: T,
        seq_of: fn(&mut T) -> &mut u64,
        record: fn(T) -> JournalRecord,
        unjournaled: Unjournaled,
    ) -> Result<u64, LinkError> {
        let journaled = self.journal.append_next(now_us(), |seq| {
            *seq_of(&mut message) = seq;
            record(message.clone())
        });
        match journaled {
            Ok(seq) => {
                uplink.offer(wire::encode(&message));
                Ok(seq)
            }
            Err(error) => {
                if unjournaled == Unjournaled::LiveAnyway {
                    *seq_of(&mut message) = LIVE_ONLY_SEQ;
                    uplink.offer(wire::encode(&message));
                }
                Err(error.into())
            }
        }
    }

    /// Journals a frame's track update and hands it to the tracks uplink; returns its
    /// sequence number.
    pub fn send_tracks(&self, update: TrackUpdate) -> Result<u64, LinkError> {
        self.journal_then_publish(
            &self.tracks,
            update,
            |u| &mut u.seq,
            JournalRecord::Track,
            Unjournaled::Lost,
        )
    }

    /// Journals a status and hands it to the status uplink.
    pub fn send_status(&self, status: RobotStatus) -> Result<u64, LinkError> {
        // Live without the journal too: the dashboard's view of the robot (its MCU's
        // health, its stops) must not freeze because the disk is full.
        self.journal_then_publish(
            &self.status,
            status,
            |s| &mut s.seq,
            JournalRecord::Status,
            Unjournaled::LiveAnyway,
        )
    }

    /// Journals a command's ack and hands it to the ack uplink.
    pub fn send_ack(&self, ack: CommandAck) -> Result<u64, LinkError> {
        // Whatever robot the command named, the ack is this robot's: one with
        // another's id on this key is refused by the shore and answers nobody.
        let ack = CommandAck {
            robot_id: self.robot_id.clone(),
            ..ack
        };
        // Live without the journal too: every command the edge acts on is answered,
        // a STOP on a full disk included.
        self.journal_then_publish(
            &self.acks,
            ack,
            |a| &mut a.seq,
            JournalRecord::Ack,
            Unjournaled::LiveAnyway,
        )
    }

    /// Journals a command as received (before it is acted on).
    pub fn record_command(&self, command: &Command) -> Result<u64, LinkError> {
        Ok(self
            .journal
            .append(now_us(), JournalRecord::Command(command.clone()))?)
    }

    /// Offers a frame to the stream; never waits. An unsent older frame is replaced.
    pub fn offer_frame(&self, frame: OutgoingFrame) {
        self.frames.offer(frame);
    }

    /// Stops the frame thread, lets the uplinks send what is queued (for up to
    /// [`CLOSE_DRAIN`]), flushes the journal and withdraws the liveliness token. The
    /// flush is the one fsync on the async runtime: nothing is published any more.
    pub async fn close(mut self) -> Result<(), LinkError> {
        self.shutdown_frames();
        self.drain_uplinks().await;
        self.journal.sync()?;
        if let Some(alive) = self.alive.take() {
            alive.undeclare().await.map_err(|e| LinkError::Publish {
                key: self.robot_id.key(Topic::Alive).to_string(),
                message: e.to_string(),
            })?;
        }
        Ok(())
    }

    fn shutdown_frames(&mut self) {
        self.frames.close();
        if let Some(thread) = self.frame_thread.take()
            && thread.join().is_err()
        {
            tracing::error!(robot_id = %self.robot_id, "frame thread panicked");
        }
    }

    /// Closes the uplinks' queues and waits, up to [`CLOSE_DRAIN`], for their threads
    /// to send what was queued. A thread still in a blocked put after that is left to
    /// finish on its own: what it holds is journaled.
    async fn drain_uplinks(&mut self) {
        let deadline = Instant::now() + CLOSE_DRAIN;
        let threads: Vec<(Topic, JoinHandle<()>)> =
            [&mut self.tracks, &mut self.status, &mut self.acks]
                .into_iter()
                .filter_map(|uplink| uplink.close().map(|thread| (uplink.topic, thread)))
                .collect();
        while threads.iter().any(|(_, thread)| !thread.is_finished()) && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        for (topic, thread) in threads {
            if !thread.is_finished() {
                tracing::warn!(robot_id = %self.robot_id, topic = topic.as_str(), "uplink still blocked at close; the rest is left to the shore's backfill");
            } else if thread.join().is_err() {
                tracing::error!(robot_id = %self.robot_id, topic = topic.as_str(), "uplink thread panicked");
            }
        }
    }
}

impl Drop for EdgeLink {
    fn drop(&mut self) {
        self.shutdown_frames();
        // The uplink threads end once their queues are sent; not waited for here.
        for uplink in [&mut self.tracks, &mut self.status, &mut self.acks] {
            uplink.close();
        }
    }
}

/// One topic's publisher, on a thread of its own, fed through a bounded queue.
struct Uplink {
    robot_id: RobotId,
    topic: Topic,
    counters: Arc<LinkCounters>,
    queue: Option<std_mpsc::SyncSender<Vec<u8>>>,
    thread: Option<JoinHandle<()>>,
    /// Held only when a message is dropped.
    warns: Mutex<WarnLimit>,
}

impl Uplink {
    fn spawn(
        robot_id: &RobotId,
        topic: Topic,
        publisher: Publisher<'static>,
        counters: &Arc<LinkCounters>,
    ) -> Result<Uplink, LinkError> {
        let (queue, queued) = std_mpsc::sync_channel(UPLINK_QUEUE);
        let (thread_counters, thread_robot_id) = (counters.clone(), robot_id.clone());
        let thread = std::thread::Builder::new()
            .name(format!("{}-{robot_id}", topic.as_str()))
            .spawn(move || publish_queued(&publisher, &queued, &thread_counters, &thread_robot_id))
            .map_err(|e| LinkError::Declare {
                what: "an uplink thread",
                key: robot_id.key(topic).to_string(),
                message: e.to_string(),
            })?;
        Ok(Uplink {
            robot_id: robot_id.clone(),
            topic,
            counters: counters.clone(),
            queue: Some(queue),
            thread: Some(thread),
            warns: Mutex::new(WarnLimit::default()),
        })
    }

    /// Queues `payload` for the thread; never waits. A full queue (or an ended
    /// thread) drops it, counted in `uplink_dropped`; after `close` it is ignored.
    fn offer(&self, payload: Vec<u8>) {
        let Some(queue) = &self.queue else { return };
        if queue.try_send(payload).is_err() {
            self.counters.uplink_dropped.fetch_add(1, Ordering::Relaxed);
            let mut warns = self.warns.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(suppressed) = warns.allow("uplink full", Instant::now()) {
                tracing::warn!(
                    robot_id = %self.robot_id,
                    topic = self.topic.as_str(),
                    suppressed,
                    "uplink queue full: not published live, left to the shore's backfill"
                );
            }
        }
    }

    /// Closes the queue (the thread ends once it has sent what is queued) and hands
    /// back the thread, once.
    fn close(&mut self) -> Option<JoinHandle<()>> {
        self.queue = None;
        self.thread.take()
    }
}

/// An uplink thread: put each queued message, in order, until the queue is closed
/// and empty.
fn publish_queued(
    publisher: &Publisher<'static>,
    queued: &std_mpsc::Receiver<Vec<u8>>,
    counters: &LinkCounters,
    robot_id: &RobotId,
) {
    let mut warns = WarnLimit::default();
    while let Ok(payload) = queued.recv() {
        if let Err(e) = publisher.put(payload).wait() {
            counters.uplink_failed.fetch_add(1, Ordering::Relaxed);
            if let Some(suppressed) = warns.allow("uplink put", Instant::now()) {
                tracing::warn!(robot_id = %robot_id, key = %publisher.key_expr(), error = %e, suppressed, "not published; left to the shore's backfill");
            }
        }
    }
}

/// The frame thread: send the newest frame whenever there is one, until closed.
fn stream_frames(
    publisher: &Publisher<'static>,
    frames: &LatestSlot<OutgoingFrame>,
    counters: &LinkCounters,
    robot_id: &RobotId,
) {
    let mut warns = WarnLimit::default();
    loop {
        let Some(frame) = frames.take(Duration::from_millis(200)) else {
            if frames.is_closed() {
                return;
            }
            continue;
        };
        match publisher
            .put(frame.jpeg)
            .attachment(wire::encode(&frame.meta))
            .wait()
        {
            Ok(()) => counters.frames_sent.fetch_add(1, Ordering::Relaxed),
            Err(e) => {
                if let Some(suppressed) = warns.allow("frame send", Instant::now()) {
                    tracing::warn!(robot_id = %robot_id, error = %e, suppressed, "frame not sent");
                }
                counters.frames_failed.fetch_add(1, Ordering::Relaxed)
            }
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The `prio=a-b` range of a documented endpoint.
    fn prio_range(endpoint: &str) -> std::ops::RangeInclusive<u8> {
        let range = endpoint
            .split("prio=")
            .nth(1)
            .expect("an endpoint with ?prio=");
        let (low, high) = range.split_once('-').expect("a range a-b");
        low.parse().unwrap()..=high.parse().unwrap()
    }

    #[test]
    fn frames_and_tracks_map_onto_different_links_of_the_documented_split() {
        let example = include_str!("../../../docs/edge.example.toml");
        let config = crate::config::EdgeConfig::parse(
            example,
            std::path::Path::new("docs/edge.example.toml"),
        )
        .unwrap();
        let [first, second] = config.zenoh.connect.as_slice() else {
            panic!("two endpoints: {:?}", config.zenoh.connect)
        };
        let (fast, slow) = (prio_range(first), prio_range(second));
        assert_eq!(config.zenoh.max_links, Some(2));
        for priority in [ACK_PRIORITY, TRACKS_PRIORITY, STATUS_PRIORITY] {
            assert!(
                fast.contains(&(priority as u8)),
                "{priority:?} on the first link {fast:?}"
            );
        }
        assert!(
            slow.contains(&(FRAME_PRIORITY as u8)) && !fast.contains(&(FRAME_PRIORITY as u8)),
            "frames on the second link"
        );
    }
}
