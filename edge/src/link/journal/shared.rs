//! [`SharedJournal`]: the journal as the edge's tasks share it (the publisher, the
//! journal queryable, the sync thread), arranged so that reads and fsync never wait
//! in front of a publish.
//!
//! - An append holds the writer's lock while the record is stamped, encoded and
//!   written into the page cache (one `write`, a few microseconds), so an entry is
//!   journaled before its message is published.
//! - A page or count read holds the lock only to copy the segment list (a
//!   [`JournalSnapshot`]) and reads the files without it: a backfill reading 768 KiB
//!   pages runs beside the publisher, not in front of it.
//! - fsync runs on the journal's own thread ([`JournalSyncer`]) over duplicated file
//!   handles taken under the lock ([`Journal::pending_sync`]), never on the async
//!   runtime and never with the lock held.

use std::path::PathBuf;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use seatrack_common::keys::RobotId;
use seatrack_common::wire::{
    JournalCount, JournalCountQuery, JournalPage, JournalQuery, JournalRecord,
};

use super::{EntriesSince, Journal, JournalCaps, JournalError, JournalSnapshot};
use crate::warn_limit::WarnLimit;

/// How many times a read starts over from a fresh snapshot when the caps dropped a
/// segment it was about to open (each retry means another whole segment was
/// dropped meanwhile, so a few always suffice).
const VANISHED_SEGMENT_RETRIES: usize = 3;

/// The sync thread syncs at most this often, whatever `journal.sync_interval_ms`
/// says (as often as the pipeline's status poll used to).
pub const MIN_SYNC_INTERVAL: Duration = Duration::from_millis(100);

/// A [`Journal`] shared between the edge's tasks; cloning shares the same journal.
#[derive(Debug, Clone)]
pub struct SharedJournal {
    journal: Arc<Mutex<Journal>>,
}

impl SharedJournal {
    pub fn new(journal: Journal) -> SharedJournal {
        SharedJournal {
            journal: Arc::new(Mutex::new(journal)),
        }
    }

    /// [`Journal::open`], shared.
    pub fn open(dir: impl Into<PathBuf>, caps: JournalCaps) -> Result<SharedJournal, JournalError> {
        Journal::open(dir, caps).map(SharedJournal::new)
    }

    /// The writer. Held only for appends and to copy what reads and syncs need.
    fn writer(&self) -> MutexGuard<'_, Journal> {
        self.journal
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// The sequence number the next entry will get.
    pub fn next_seq(&self) -> u64 {
        self.writer().next_seq()
    }

    /// Appends the record `record_for(seq)` makes for the next sequence number `seq`
    /// (so a message can carry its own seq) and returns that number.
    pub fn append_next(
        &self,
        recorded_at_us: i64,
        record_for: impl FnOnce(u64) -> JournalRecord,
    ) -> Result<u64, JournalError> {
        let mut journal = self.writer();
        let seq = journal.next_seq();
        journal.append(recorded_at_us, record_for(seq))
    }

    /// [`Journal::append`]: for records that carry no seq of their own (commands).
    pub fn append(&self, recorded_at_us: i64, record: JournalRecord) -> Result<u64, JournalError> {
        self.writer().append(recorded_at_us, record)
    }

    /// The segment list as it is now.
    pub fn snapshot(&self) -> JournalSnapshot {
        self.writer().snapshot()
    }

    /// [`Journal::page`], read without the writer's lock: it holds every entry
    /// appended before the call.
    pub fn page(
        &self,
        robot_id: &RobotId,
        query: JournalQuery,
    ) -> Result<JournalPage, JournalError> {
        self.read(|snapshot| snapshot.page(robot_id, query))
    }

    /// [`Journal::count`], read without the writer's lock: it counts every entry
    /// appended before the call.
    pub fn count(
        &self,
        robot_id: &RobotId,
        query: JournalCountQuery,
    ) -> Result<JournalCount, JournalError> {
        self.read(|snapshot| snapshot.count(robot_id, query))
    }

    /// [`Journal::entries_since`], page by page through [`SharedJournal::page`].
    pub fn entries_since(&self, robot_id: &RobotId, since: u64) -> EntriesSince<'_> {
        let robot_id = robot_id.clone();
        EntriesSince::new(since, move |query| self.page(&robot_id, query))
    }

    /// Reads from a fresh snapshot; starts over if a segment it lists was dropped by
    /// the caps before the read reached it (a file already open stays readable).
    fn read<T>(
        &self,
        read: impl Fn(&JournalSnapshot) -> Result<T, JournalError>,
    ) -> Result<T, JournalError> {
        let mut retries = 0;
        loop {
            match read(&self.snapshot()) {
                Err(error) if error.is_vanished_segment() && retries < VANISHED_SEGMENT_RETRIES => {
                    retries += 1;
                }
                result => return result,
            }
        }
    }

    /// Forces every entry appended so far to stable storage. Blocks for the fsync,
    /// but holds the writer's lock only to duplicate the file handles.
    pub fn sync(&self) -> Result<(), JournalError> {
        let pending = self.writer().pending_sync()?;
        pending.run()
    }

    /// Starts the journal's sync thread: [`SharedJournal::sync`] every `every` (at
    /// least [`MIN_SYNC_INTERVAL`]) until the returned handle is stopped or dropped.
    pub fn spawn_syncer(&self, every: Duration) -> Result<JournalSyncer, JournalError> {
        let journal = self.clone();
        let every = every.max(MIN_SYNC_INTERVAL);
        let stop = Arc::new(Stop::default());
        let thread = {
            let stop = stop.clone();
            std::thread::Builder::new()
                .name("journal-sync".into())
                .spawn(move || sync_loop(&journal, every, &stop))
                .map_err(JournalError::SyncThread)?
        };
        Ok(JournalSyncer {
            stop,
            thread: Some(thread),
        })
    }
}

#[derive(Debug, Default)]
struct Stop {
    stopped: Mutex<bool>,
    wake: Condvar,
}

/// The journal's sync thread; stopping (or dropping) it ends the thread after at
/// most one more sync. The owner syncs once more itself when it is done appending.
#[derive(Debug)]
pub struct JournalSyncer {
    stop: Arc<Stop>,
    thread: Option<JoinHandle<()>>,
}

impl JournalSyncer {
    /// Ends the sync thread and waits for it.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        *self
            .stop
            .stopped
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner()) = true;
        self.stop.wake.notify_all();
        if let Some(thread) = self.thread.take()
            && thread.join().is_err()
        {
            tracing::error!("journal sync thread panicked");
        }
    }
}

impl Drop for JournalSyncer {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn sync_loop(journal: &SharedJournal, every: Duration, stop: &Stop) {
    let mut warns = WarnLimit::default();
    loop {
        let stopped = stop
            .stopped
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        let (stopped, _) = stop
            .wake
            .wait_timeout_while(stopped, every, |stopped| !*stopped)
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        if *stopped {
            return;
        }
        drop(stopped);
        if let Err(error) = journal.sync()
            && let Some(suppressed) = warns.allow("journal sync", Instant::now())
        {
            tracing::warn!(%error, suppressed, "journal sync failed");
        }
    }
}

#[cfg(test)]
mod tests {
    use seatrack_common::wire::{self, examples};

    use super::*;

    fn robot() -> RobotId {
        RobotId::new("sphere-01").unwrap()
    }

    fn track(seq: u64) -> JournalRecord {
        let mut update: wire::TrackUpdate = examples::decoded("TrackUpdate");
        update.seq = seq;
        JournalRecord::Track(update)
    }

    fn seqs(page: &JournalPage) -> Vec<u64> {
        page.entries.iter().map(|entry| entry.seq).collect()
    }

    #[test]
    fn append_next_stamps_the_record_with_its_own_seq() {
        let dir = tempfile::tempdir().unwrap();
        let journal = SharedJournal::open(dir.path(), JournalCaps::default()).unwrap();
        for expected in 1..=3 {
            let seq = journal.append_next(0, track).unwrap();
            assert_eq!(seq, expected);
        }
        // A record whose seq is not the next one is still refused.
        assert!(matches!(
            journal.append(0, track(9)),
            Err(JournalError::OutOfSequence {
                seq: 9,
                expected: 4
            })
        ));
        let page = journal
            .page(
                &robot(),
                JournalQuery {
                    since: 1,
                    limit: 10,
                },
            )
            .unwrap();
        assert_eq!(seqs(&page), [1, 2, 3]);
    }

    #[test]
    fn a_snapshot_reads_what_was_appended_before_it_and_nothing_after() {
        let dir = tempfile::tempdir().unwrap();
        let journal = SharedJournal::open(dir.path(), JournalCaps::default()).unwrap();
        for _ in 0..5 {
            journal.append_next(0, track).unwrap();
        }
        let snapshot = journal.snapshot();
        for _ in 0..5 {
            journal.append_next(0, track).unwrap();
        }
        let query = JournalQuery {
            since: 1,
            limit: 100,
        };
        assert_eq!(
            seqs(&snapshot.page(&robot(), query).unwrap()),
            [1, 2, 3, 4, 5]
        );
        assert_eq!(snapshot.next_seq(), 6);
        assert_eq!(journal.page(&robot(), query).unwrap().entries.len(), 10);
        let count = journal
            .count(
                &robot(),
                JournalCountQuery {
                    since: 1,
                    until: None,
                },
            )
            .unwrap();
        assert_eq!((count.tracks, count.until), (10, 11));
    }

    #[test]
    fn a_read_over_a_segment_the_caps_dropped_starts_over_from_what_is_left() {
        let dir = tempfile::tempdir().unwrap();
        // Small segments and a total cap of about three of them.
        let caps = JournalCaps {
            segment_bytes: 4096,
            max_bytes: 3 * 4096,
            ..JournalCaps::default()
        };
        let journal = SharedJournal::open(dir.path(), caps).unwrap();
        for _ in 0..10 {
            journal.append_next(0, track).unwrap();
        }
        let stale = journal.snapshot();
        // Enough appends that the snapshot's oldest segments are gone from disk.
        for _ in 0..40 {
            journal.append_next(0, track).unwrap();
        }
        let query = JournalQuery {
            since: 1,
            limit: 1000,
        };
        let error = stale.page(&robot(), query).unwrap_err();
        assert!(error.is_vanished_segment(), "{error}");
        // The shared journal's own read takes a fresh snapshot and answers.
        let page = journal.page(&robot(), query).unwrap();
        let first = page.first_available_seq;
        assert!(first > 1, "the caps dropped something");
        assert_eq!(seqs(&page), (first..=50).collect::<Vec<_>>());
        assert_eq!(page.dropped, first - 1);
    }

    #[test]
    fn entries_since_reads_the_shared_journal_to_its_end() {
        let dir = tempfile::tempdir().unwrap();
        let journal = SharedJournal::open(dir.path(), JournalCaps::default()).unwrap();
        for _ in 0..25 {
            journal.append_next(0, track).unwrap();
        }
        let read: Vec<u64> = journal
            .entries_since(&robot(), 10)
            .map(|entry| entry.unwrap().seq)
            .collect();
        assert_eq!(read, (10..=25).collect::<Vec<_>>());
    }

    #[test]
    fn sync_covers_segments_rolled_over_since_the_last_one() {
        let dir = tempfile::tempdir().unwrap();
        let caps = JournalCaps {
            segment_bytes: 4096,
            ..JournalCaps::default()
        };
        let mut journal = Journal::open(dir.path(), caps).unwrap();
        for seq in 1..=20 {
            journal.append(0, track(seq)).unwrap();
        }
        let segments = journal.snapshot().segments.len();
        assert!(segments > 2, "{segments} segments");
        let pending = journal.pending_sync().unwrap();
        // Every rolled segment and the one being written.
        assert_eq!(pending.files.len(), segments);
        pending.run().unwrap();
        assert_eq!(journal.pending_sync().unwrap().files.len(), 1);
    }

    #[test]
    fn the_sync_thread_stops_when_asked() {
        let dir = tempfile::tempdir().unwrap();
        let journal = SharedJournal::open(dir.path(), JournalCaps::default()).unwrap();
        journal.append_next(0, track).unwrap();
        let syncer = journal.spawn_syncer(Duration::from_secs(3600)).unwrap();
        // Stopping wakes the thread from its hour-long wait at once.
        let (stopped_tx, stopped) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            syncer.stop();
            let _ = stopped_tx.send(());
        });
        stopped
            .recv_timeout(Duration::from_secs(10))
            .expect("the sync thread stopped");
        journal.sync().unwrap();
    }
}
