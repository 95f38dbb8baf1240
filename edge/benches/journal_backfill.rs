//! Track publish latency while the shore's backfill pages the journal (issue 17):
//! journal-then-publish of one `TrackUpdate` (append, then the Zenoh put), p50/p99,
//! with and without a backfill paging 30 s of journal (900 entries at 30 fps, pages
//! of 200 as the shore asks) over and over beside it, as a ratio against the
//! no-backfill baseline of the same locking in the same run.
//!
//! Two lockings, interleaved round by round so machine load falls on both alike:
//! - **one lock** (before issue 17): one `Mutex<Journal>` for everything; the
//!   publisher locks, stamps, appends, unlocks and puts (the old `EdgeLink`), and the
//!   backfill locks, reads and encodes a page (the old journal queryable).
//! - **shared** (now): the real `EdgeLink::send_tracks` on a `SharedJournal` (the
//!   append, then the hand-off to the tracks uplink, whose thread does the put) and
//!   the real `journal_server::answer`, which reads pages from a snapshot without the
//!   lock.
//!
//! The backfill runs on a thread of its own, as the queryable's reads run on tokio's
//! blocking pool. Puts go to a subscriber on the same Zenoh session (no network).
//!
//! `cargo bench -p seatrack-edge --bench journal_backfill` runs the full mode (5
//! rounds of 600 publishes at 200 Hz per case); under `cargo test --benches` (no
//! `--bench` argument) it runs one round of 20, so it cannot rot.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::session::ZenohSettings;
use seatrack_common::time::now_us;
use seatrack_common::wire::{
    self, JournalQuery, JournalRecord, JournalRequest, TrackUpdate, examples,
};
use seatrack_edge::link::journal::{Journal, JournalCaps, SharedJournal};
use seatrack_edge::link::journal_server;
use seatrack_edge::link::publisher::EdgeLink;
use zenoh::pubsub::Publisher;

/// 30 s of a robot at 30 fps: what one backfill pass reads.
const BACKFILL_ENTRIES: u64 = 900;
/// Entries a page, as the shore asks (`IngestOptions::backfill_page`).
const PAGE_LIMIT: u32 = 200;
/// One publish every this long (faster than 30 fps, for more samples a second).
const PUBLISH_EVERY: Duration = Duration::from_millis(5);

fn track_update() -> TrackUpdate {
    examples::decoded("TrackUpdate")
}

/// One way of sharing the journal between the publisher and the backfill.
enum Locking {
    OneLock {
        journal: Arc<Mutex<Journal>>,
        tracks: Publisher<'static>,
    },
    Shared {
        journal: SharedJournal,
        // Boxed: the link is much larger than the other variant.
        link: Box<EdgeLink>,
    },
}

fn lock(journal: &Mutex<Journal>) -> std::sync::MutexGuard<'_, Journal> {
    journal
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl Locking {
    fn name(&self) -> &'static str {
        match self {
            Locking::OneLock { .. } => "one lock (before)",
            Locking::Shared { .. } => "shared (now)",
        }
    }

    /// Journal-then-publish of one update.
    async fn publish(&self, mut update: TrackUpdate) {
        match self {
            Locking::OneLock { journal, tracks } => {
                {
                    let mut journal = lock(journal);
                    update.seq = journal.next_seq();
                    journal
                        .append(now_us(), JournalRecord::Track(update.clone()))
                        .expect("append");
                }
                tracks.put(wire::encode(&update)).await.expect("put");
            }
            Locking::Shared { link, .. } => {
                link.send_tracks(update).expect("send tracks");
            }
        }
    }

    /// One page of the backfill, encoded as the queryable replies it.
    fn read_page(&self, robot_id: &RobotId, since: u64) -> wire::JournalPage {
        let query = JournalQuery {
            since,
            limit: PAGE_LIMIT,
        };
        let payload = match self {
            Locking::OneLock { journal, .. } => {
                // The old queryable: the lock held for the read and the encoding.
                let journal = lock(journal);
                wire::encode(&journal.page(robot_id, query).expect("page"))
            }
            Locking::Shared { journal, .. } => {
                journal_server::answer(journal, robot_id, JournalRequest::Page(query))
                    .expect("page")
            }
        };
        wire::decode(&payload).expect("a valid page")
    }
}

/// A backfill paging the first [`BACKFILL_ENTRIES`] over and over until stopped.
struct Backfill {
    stop: Arc<AtomicBool>,
    pages: Arc<AtomicU64>,
    thread: JoinHandle<()>,
}

impl Backfill {
    fn start(locking: Arc<Locking>, robot_id: RobotId) -> Backfill {
        let stop = Arc::new(AtomicBool::new(false));
        let pages = Arc::new(AtomicU64::new(0));
        let thread = {
            let (stop, pages) = (stop.clone(), pages.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let mut since = 1;
                    while since <= BACKFILL_ENTRIES && !stop.load(Ordering::Relaxed) {
                        let page = locking.read_page(&robot_id, since);
                        pages.fetch_add(1, Ordering::Relaxed);
                        match page.next_since {
                            Some(next) => since = next,
                            None => break,
                        }
                    }
                }
            })
        };
        Backfill {
            stop,
            pages,
            thread,
        }
    }

    /// Stops it; the pages it read.
    fn stop(self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.join().expect("backfill thread");
        self.pages.load(Ordering::Relaxed)
    }
}

/// Publish latencies of one case, microseconds, and the backfill's pages a second.
#[derive(Default)]
struct Case {
    latencies_us: Vec<u64>,
    pages: u64,
    seconds: f64,
}

impl Case {
    fn percentile(&self, p: f64) -> f64 {
        let mut sorted = self.latencies_us.clone();
        sorted.sort_unstable();
        if sorted.is_empty() {
            return f64::NAN;
        }
        // Nearest rank.
        let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
        sorted[rank.clamp(1, sorted.len()) - 1] as f64
    }
}

async fn measure(
    locking: &Arc<Locking>,
    robot_id: &RobotId,
    samples: usize,
    with_backfill: bool,
    into: &mut Case,
) {
    let update = track_update();
    let backfill = with_backfill.then(|| Backfill::start(locking.clone(), robot_id.clone()));
    let started = Instant::now();
    let mut tick = tokio::time::interval(PUBLISH_EVERY);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    for _ in 0..samples {
        tick.tick().await;
        let sent = Instant::now();
        locking.publish(update.clone()).await;
        into.latencies_us.push(sent.elapsed().as_micros() as u64);
    }
    into.seconds += started.elapsed().as_secs_f64();
    if let Some(backfill) = backfill {
        into.pages += backfill.stop();
    }
}

async fn open_locking(
    session: &zenoh::Session,
    robot_id: &RobotId,
    shared: bool,
    dir: &std::path::Path,
) -> Locking {
    let mut journal = Journal::open(dir, JournalCaps::default()).expect("journal");
    let mut update = track_update();
    for _ in 0..BACKFILL_ENTRIES {
        update.seq = journal.next_seq();
        journal
            .append(now_us(), JournalRecord::Track(update.clone()))
            .expect("append");
    }
    if shared {
        let journal = SharedJournal::new(journal);
        let link = EdgeLink::open(session, robot_id.clone(), journal.clone())
            .await
            .expect("edge link");
        Locking::Shared {
            journal,
            link: Box::new(link),
        }
    } else {
        let tracks = session
            .declare_publisher(robot_id.key(Topic::Tracks).to_string())
            .await
            .expect("publisher");
        Locking::OneLock {
            journal: Arc::new(Mutex::new(journal)),
            tracks,
        }
    }
}

async fn run(rounds: usize, samples: usize) {
    let robot_id = RobotId::new(track_update().robot_id.as_str()).expect("robot id");
    let config = ZenohSettings::loopback(vec![], vec![])
        .to_config()
        .expect("zenoh config");
    let session = zenoh::open(config).await.expect("zenoh session");
    let received = Arc::new(AtomicU64::new(0));
    let counter = received.clone();
    let _subscriber = session
        .declare_subscriber(robot_id.key(Topic::Tracks).to_string())
        .callback(move |_| {
            counter.fetch_add(1, Ordering::Relaxed);
        })
        .await
        .expect("subscriber");
    let dir = tempfile::tempdir().expect("temp dir");
    let lockings = [
        Arc::new(open_locking(&session, &robot_id, false, &dir.path().join("one-lock")).await),
        Arc::new(open_locking(&session, &robot_id, true, &dir.path().join("shared")).await),
    ];
    let mut cases: Vec<[Case; 2]> = (0..lockings.len()).map(|_| Default::default()).collect();
    for _ in 0..rounds {
        for (locking, cases) in lockings.iter().zip(cases.iter_mut()) {
            for (with_backfill, case) in [false, true].into_iter().zip(cases.iter_mut()) {
                measure(locking, &robot_id, samples, with_backfill, case).await;
            }
        }
    }
    println!(
        "track publish latency (journal append + put; shared: + hand-off to the uplink), {rounds} x {samples} publishes a case, \
         backfill of {BACKFILL_ENTRIES} entries in pages of {PAGE_LIMIT}; {} updates received",
        received.load(Ordering::Relaxed)
    );
    println!(
        "{:<18} {:>10} {:>10} {:>10} {:>10} {:>10} {:>12}",
        "locking", "p50 µs", "p99 µs", "bf p50 µs", "bf p99 µs", "p99 ratio", "bf pages/s"
    );
    for (locking, [alone, with_backfill]) in lockings.iter().zip(&cases) {
        println!(
            "{:<18} {:>10.0} {:>10.0} {:>10.0} {:>10.0} {:>10.2} {:>12.0}",
            locking.name(),
            alone.percentile(50.0),
            alone.percentile(99.0),
            with_backfill.percentile(50.0),
            with_backfill.percentile(99.0),
            with_backfill.percentile(99.0) / alone.percentile(99.0),
            with_backfill.pages as f64 / with_backfill.seconds,
        );
    }
    drop(lockings);
    session.close().await.expect("close");
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --benches` does not.
    let full = std::env::args().any(|arg| arg == "--bench");
    let (rounds, samples) = if full { (5, 600) } else { (1, 20) };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("tokio runtime");
    runtime.block_on(run(rounds, samples));
}
