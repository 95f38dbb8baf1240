//! A congested uplink must not hold a STOP back, nor lose what the edge sends. The
//! edge reaches the shore through a TCP relay whose edge-to-shore direction the test
//! pauses, as a stalled WiFi uplink would; the shore-to-edge direction keeps flowing.
//! A flood on the tracks' priority, from the edge's own session, fills the link's
//! transmit queue, so any track, status or ack put there blocks (for Zenoh's
//! `wait_before_close`, raised to 60 s here so nothing ends the congestion before the
//! test does).
//!
//! - The whole edge service (synthetic camera, the in-process MCU simulator): a STOP
//!   sent meanwhile must reach the MCU while the flood is still blocked, and its ack
//!   must reach the shore once the uplink flows again.
//! - The same with a journal reply blocked on the congested uplink, on a runtime of
//!   one worker: the reply must not hold the worker the command loop needs.
//! - `EdgeLink` alone: sends never wait; what overflows the tracks uplink's queue is
//!   counted and dropped live but kept in the journal; and closing the link while
//!   the uplink is stalled returns after `CLOSE_DRAIN`, the journal holding it all.

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::session::ZenohSettings;
use seatrack_common::wire::{
    self, AckOutcome, CommandAck, CommandAction, JournalCountQuery, JournalPage, JournalQuery,
    TrackUpdate,
};
use seatrack_edge::link::journal::{Journal, JournalCaps, SharedJournal};
use seatrack_edge::link::publisher::{EdgeLink, TRACKS_PRIORITY, UPLINK_QUEUE};
use seatrack_edge::robot::mcu::Mode;
use seatrack_tests::{ANY_PORT, example, open_listening, open_session, wait_until, within};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;
use zenoh::Wait;
use zenoh::handlers::FifoChannel;
use zenoh::qos::{CongestionControl, Priority};

use crate::edge_faults::Service;
use crate::edge_service::{command, command_publisher, config};

/// One flood message: a handful fill the loopback socket buffers.
const FLOOD_BYTES: usize = 1 << 20;
/// The flood's put has not returned for this long: the transmit queue is full.
const BLOCKED_FOR: Duration = Duration::from_millis(500);

/// A relay from the edge to the shore whose edge-to-shore direction can be paused
/// (it stops reading from the edge, so the edge's socket and then its Zenoh
/// transmit queue fill up); shore-to-edge always flows.
struct Relay {
    endpoint: String,
    paused: watch::Sender<bool>,
    task: tokio::task::JoinHandle<()>,
}

impl Relay {
    async fn start(shore: SocketAddr) -> Relay {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let endpoint = format!("tcp/{}", listener.local_addr().unwrap());
        let (paused, paused_rx) = watch::channel(false);
        let task = tokio::spawn(async move {
            while let Ok((edge, _)) = listener.accept().await {
                let Ok(shore) = TcpStream::connect(shore).await else {
                    continue;
                };
                let (mut edge_rx, mut edge_tx) = edge.into_split();
                let (mut shore_rx, mut shore_tx) = shore.into_split();
                tokio::spawn(async move {
                    let _ = tokio::io::copy(&mut shore_rx, &mut edge_tx).await;
                });
                let mut paused = paused_rx.clone();
                tokio::spawn(async move {
                    let mut buffer = vec![0u8; 64 << 10];
                    loop {
                        if paused.wait_for(|paused| !paused).await.is_err() {
                            return;
                        }
                        let n = match edge_rx.read(&mut buffer).await {
                            Ok(0) | Err(_) => return,
                            Ok(n) => n,
                        };
                        if shore_tx.write_all(&buffer[..n]).await.is_err() {
                            return;
                        }
                    }
                });
            }
        });
        Relay {
            endpoint,
            paused,
            task,
        }
    }

    fn pause(&self, paused: bool) {
        self.paused.send_replace(paused);
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Zenoh settings with a long lease and `wait_before_close`, from a config file in `dir`.
fn patient(dir: &Path, settings: ZenohSettings) -> ZenohSettings {
    let file = dir.join("patient.json5");
    std::fs::write(
        &file,
        "{ transport: { link: { tx: { lease: 60000, queue: { congestion_control: { block: { wait_before_close: 60000000 } } } } } } }",
    )
    .unwrap();
    ZenohSettings {
        config_file: Some(file),
        ..settings
    }
}

/// A shore session and an edge session that reaches it through a [`Relay`].
struct Joined {
    shore: zenoh::Session,
    relay: Relay,
    edge: zenoh::Session,
}

impl Joined {
    async fn open(dir: &Path) -> Joined {
        let (shore, shore_endpoint) = open_listening(patient(
            dir,
            ZenohSettings::loopback(vec![ANY_PORT.to_owned()], vec![]),
        ))
        .await;
        let relay = Relay::start(
            shore_endpoint
                .strip_prefix("tcp/")
                .unwrap()
                .parse()
                .unwrap(),
        )
        .await;
        let edge = open_session(patient(
            dir,
            ZenohSettings::loopback(vec![], vec![relay.endpoint.clone()]),
        ))
        .await;
        Joined { shore, relay, edge }
    }

    /// An `EdgeLink` for `robot_id` on the edge's session, journaling into
    /// `dir/journal`, once the shore's subscriber of its tracks (declared before)
    /// has reached the edge.
    async fn open_link(&self, dir: &Path, robot_id: &RobotId) -> (SharedJournal, EdgeLink) {
        let journal =
            SharedJournal::new(Journal::open(dir.join("journal"), JournalCaps::default()).unwrap());
        let link = EdgeLink::open(&self.edge, robot_id.clone(), journal.clone())
            .await
            .unwrap();
        self.edge_sees_subscriber(robot_id.key(Topic::Tracks).to_string())
            .await;
        (journal, link)
    }

    /// Waits until the shore's subscription to `key` has reached the edge.
    async fn edge_sees_subscriber(&self, key: String) {
        let probe = self.edge.declare_publisher(key).await.unwrap();
        wait_until("the shore's subscriber to reach the edge", async || {
            probe.matching_status().await.unwrap().matching()
        })
        .await;
    }

    /// Pauses the uplink and floods it on `priority` until a put stays blocked:
    /// from then on, every put on that priority blocks.
    async fn congest(&self, priority: Priority) -> Flood {
        let key = "seatrack-test/uplink-flood";
        let sink = within(
            "the flood's subscriber",
            self.shore.declare_subscriber(key).callback(|_| {}),
        )
        .await
        .unwrap();
        let publisher = within(
            "the flood's publisher",
            self.edge
                .declare_publisher(key)
                .priority(priority)
                .congestion_control(CongestionControl::Block),
        )
        .await
        .unwrap();
        wait_until("the flood's subscriber to reach the edge", async || {
            publisher.matching_status().await.unwrap().matching()
        })
        .await;
        self.relay.pause(true);
        let flooding = Arc::new(AtomicBool::new(true));
        let puts_done = Arc::new(AtomicU64::new(0));
        let put_started_ms = Arc::new(AtomicU64::new(0));
        let epoch = Instant::now();
        let thread = {
            let (flooding, puts_done, put_started_ms) =
                (flooding.clone(), puts_done.clone(), put_started_ms.clone());
            std::thread::spawn(move || {
                while flooding.load(Ordering::SeqCst) {
                    put_started_ms.store(epoch.elapsed().as_millis() as u64, Ordering::SeqCst);
                    let _ = publisher.put(vec![0x5Au8; FLOOD_BYTES]).wait();
                    puts_done.fetch_add(1, Ordering::SeqCst);
                }
            })
        };
        let blocked_at = wait_until("the flood's put to block", async || {
            let done = puts_done.load(Ordering::SeqCst);
            let started = Duration::from_millis(put_started_ms.load(Ordering::SeqCst));
            let blocked = done > 0 && epoch.elapsed().saturating_sub(started) >= BLOCKED_FOR;
            // Still the same put, still blocked.
            (blocked && puts_done.load(Ordering::SeqCst) == done).then_some(done)
        })
        .await;
        Flood {
            flooding,
            puts_done,
            blocked_at,
            thread,
            _sink: sink,
        }
    }
}

/// The flood that keeps the uplink congested.
struct Flood {
    flooding: Arc<AtomicBool>,
    puts_done: Arc<AtomicU64>,
    /// Puts done when the last one blocked.
    blocked_at: u64,
    thread: std::thread::JoinHandle<()>,
    _sink: zenoh::pubsub::Subscriber<()>,
}

impl Flood {
    /// The put that blocked has not returned.
    fn still_blocked(&self) -> bool {
        self.puts_done.load(Ordering::SeqCst) == self.blocked_at
    }

    /// Ends the flood and lets the uplink flow again.
    async fn release(self, relay: &Relay) {
        self.flooding.store(false, Ordering::SeqCst);
        relay.pause(false);
        let thread = self.thread;
        tokio::task::spawn_blocking(move || thread.join().unwrap())
            .await
            .unwrap();
    }
}

/// The whole edge service behind a congested uplink (flooded on `priority`); with
/// `journal_query`, the shore asks for a journal page once it is congested, so the
/// edge's reply blocks. A STOP must reach the MCU while the flood is still blocked,
/// and its ack the shore once the uplink flows again.
async fn stop_while_congested(robot_id: &str, priority: Priority, journal_query: bool) {
    let dir = tempfile::tempdir().unwrap();
    let robot_id = RobotId::new(robot_id).unwrap();
    let joined = Joined::open(dir.path()).await;
    let shore = &joined.shore;
    let acks = within(
        "acks",
        shore.declare_subscriber(robot_id.key(Topic::Ack).to_string()),
    )
    .await
    .unwrap();
    // The shore reads tracks and status (into nothing): without a subscriber Zenoh
    // would not route the edge's puts at all, so none could block.
    let mut sinks = Vec::new();
    for topic in [Topic::Tracks, Topic::Status] {
        sinks.push(
            within(
                "a shore subscriber",
                shore
                    .declare_subscriber(robot_id.key(topic).to_string())
                    .callback(|_| {}),
            )
            .await
            .unwrap(),
        );
    }

    let service = Service::start(
        config(robot_id.as_str(), &dir.path().join("journal")),
        joined.edge.clone(),
    )
    .await;
    let sim = service.observed.sim.clone().expect("mcu = sim");
    let commands = command_publisher(shore, &robot_id).await;
    for topic in [Topic::Tracks, Topic::Status] {
        joined
            .edge_sees_subscriber(robot_id.key(topic).to_string())
            .await;
    }
    // The robot is driving: the edge locked a target and follows it.
    let mut mcu = sim.watch();
    within(
        "the robot to drive",
        mcu.wait_for(|s| s.telemetry.mode_in_force == Mode::Land && !s.telemetry.stop_latched),
    )
    .await
    .unwrap();

    let flood = joined.congest(priority).await;
    let page = if journal_query {
        let query = JournalQuery {
            since: 0,
            limit: 100,
        };
        let replies = within(
            "the journal query",
            shore.get(format!(
                "{}?{}",
                robot_id.key(Topic::Journal),
                query.to_parameters()
            )),
        )
        .await
        .unwrap();
        // The query crosses the open direction at once; give the edge the moment it
        // takes to read the page and block in its reply.
        tokio::time::sleep(Duration::from_millis(300)).await;
        Some(replies)
    } else {
        None
    };
    // The STOP crosses the relay's open direction and must reach the MCU while the
    // uplink is still congested.
    let stop = command(&robot_id, "stop-congested", CommandAction::Stop);
    commands.put(wire::encode(&stop)).await.unwrap();
    within(
        "the stop to reach the MCU while the uplink is congested",
        mcu.wait_for(|s| s.telemetry.stop_latched && s.telemetry.mode_in_force == Mode::Idle),
    )
    .await
    .unwrap();
    assert!(
        flood.still_blocked(),
        "the uplink was still congested when the MCU stopped"
    );

    // The uplink flows again: the STOP's ack reaches the shore.
    flood.release(&joined.relay).await;
    let ack = within("the stop's ack once the uplink flows", async {
        loop {
            let ack: CommandAck =
                wire::decode(&acks.recv_async().await.unwrap().payload().to_bytes()).unwrap();
            if ack.command_id == stop.command_id {
                return ack;
            }
        }
    })
    .await;
    assert_eq!(ack.outcome, AckOutcome::Accepted);
    if let Some(replies) = page {
        let reply = within("the journal reply", replies.recv_async())
            .await
            .unwrap();
        let page: JournalPage =
            wire::decode(&reply.result().expect("a page").payload().to_bytes()).unwrap();
        assert!(!page.entries.is_empty());
    }

    service.stop().await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_stop_is_obeyed_while_the_uplink_is_congested() {
    stop_while_congested("sphere-95", TRACKS_PRIORITY, false).await;
}

/// One worker, so a reply blocked on it would hold the command loop too.
#[tokio::test(flavor = "multi_thread", worker_threads = 1)]
async fn a_stop_is_obeyed_while_a_journal_reply_is_blocked() {
    // A get's reply goes at the query's priority, `Data` by default.
    stop_while_congested("sphere-97", Priority::Data, true).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_full_uplink_drops_live_copies_and_the_journal_keeps_them() {
    const SENT: u64 = UPLINK_QUEUE as u64 + 10;
    let dir = tempfile::tempdir().unwrap();
    let robot_id = RobotId::new("sphere-96").unwrap();
    let joined = Joined::open(dir.path()).await;
    let tracks = within(
        "tracks",
        joined
            .shore
            .declare_subscriber(robot_id.key(Topic::Tracks).to_string())
            .with(FifoChannel::new(2 * UPLINK_QUEUE)),
    )
    .await
    .unwrap();
    let (journal, link) = joined.open_link(dir.path(), &robot_id).await;

    let flood = joined.congest(TRACKS_PRIORITY).await;
    // Every send returns at once; the uplink's thread takes at most one and blocks in
    // its put, the queue holds UPLINK_QUEUE, the newest of the rest are dropped live.
    let mut update: TrackUpdate = example("TrackUpdate");
    update.robot_id = robot_id.clone();
    for frame_seq in 0..SENT {
        update.frame_seq = frame_seq;
        assert_eq!(link.send_tracks(update.clone()).unwrap(), frame_seq + 1);
    }
    assert!(flood.still_blocked(), "the uplink stayed congested");
    let dropped = link.counters().uplink_dropped.load(Ordering::SeqCst);
    assert!((9..=10).contains(&dropped), "{dropped} dropped of {SENT}");
    let count = journal
        .count(
            &robot_id,
            JournalCountQuery {
                since: 0,
                until: None,
            },
        )
        .unwrap();
    assert_eq!(count.tracks, SENT, "the journal keeps every update");

    // Once the uplink flows, the shore gets the oldest ones, in order, none twice.
    flood.release(&joined.relay).await;
    for seq in 1..=SENT - dropped {
        let sample = within("a track update", tracks.recv_async()).await.unwrap();
        let received: TrackUpdate = wire::decode(&sample.payload().to_bytes()).unwrap();
        assert_eq!(received.seq, seq);
    }
    within("close", link.close()).await.unwrap();
    assert!(tracks.is_empty(), "nothing after the last queued update");
}

#[tokio::test(flavor = "multi_thread")]
async fn closing_on_a_stalled_uplink_does_not_wait_for_it() {
    let dir = tempfile::tempdir().unwrap();
    let robot_id = RobotId::new("sphere-98").unwrap();
    let joined = Joined::open(dir.path()).await;
    let _tracks = within(
        "tracks",
        joined
            .shore
            .declare_subscriber(robot_id.key(Topic::Tracks).to_string())
            .callback(|_| {}),
    )
    .await
    .unwrap();
    let (_journal, link) = joined.open_link(dir.path(), &robot_id).await;

    let flood = joined.congest(TRACKS_PRIORITY).await;
    let mut update: TrackUpdate = example("TrackUpdate");
    update.robot_id = robot_id.clone();
    for frame_seq in 0..5 {
        update.frame_seq = frame_seq;
        link.send_tracks(update.clone()).unwrap();
    }
    // The tracks uplink is stuck in its put (for Zenoh's 60 s here): close gives it
    // CLOSE_DRAIN, then leaves the rest to the journal, flushed.
    within("close on a stalled uplink", link.close())
        .await
        .unwrap();
    assert!(flood.still_blocked(), "the uplink stayed stalled");
    let reopened = Journal::open(dir.path().join("journal"), JournalCaps::default()).unwrap();
    let count = reopened
        .count(
            &robot_id,
            JournalCountQuery {
                since: 0,
                until: None,
            },
        )
        .unwrap();
    assert_eq!(count.tracks, 5, "every update is in the journal's files");
    flood.release(&joined.relay).await;
}
