//! The batching fleet-log writer: live track rows through a bounded queue, written
//! in multi-row transactions (at [`WRITER_BATCH`] rows or every [`WRITER_FLUSH`]);
//! a full queue loses the row, counted, and backfill recovers it. [`TrackLog`] is
//! the one way rows are written, by the writer and by backfill.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use seatrack_common::keys::RobotId;
use seatrack_common::time::now_us;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tracing::{debug, warn};

use super::live_seqs::LiveSeqs;
use super::queue::Queued;
use crate::events::Events;
use crate::fleet::FleetEvent;
use crate::metrics::Metrics;
use crate::store::{Store, StoreError, TrackRow};

/// Most track rows waiting for the writer (about 1 minute of 50 robots at 30 Hz);
/// beyond it rows are counted as lost and backfill recovers them.
pub const WRITER_QUEUE: usize = 100_000;
/// Bytes of the track rows queued for the writer or in its batch ([`row_bytes`]):
/// the count above at 2.6 KiB a row. A row is its update's JSON, up to the wire's
/// 1 MiB, so the count alone allowed 100 GB.
pub const WRITER_QUEUE_BYTES: usize = 256 << 20;
/// The writer flushes when this many rows wait or [`WRITER_FLUSH`] has passed.
pub const WRITER_BATCH: usize = 2_000;
pub const WRITER_FLUSH: Duration = Duration::from_millis(50);

/// At most one `seq_conflict` event per robot in this long (every conflict is
/// counted in `/metrics` all the same).
pub const CONFLICT_EVENT_INTERVAL: Duration = Duration::from_secs(10);
/// Robots remembered for [`CONFLICT_EVENT_INTERVAL`]; past it the memory starts
/// again (an insecure shore hears any robot id).
const CONFLICT_ROBOTS: usize = 4096;

/// What a queued track row holds in memory, for [`WRITER_QUEUE_BYTES`].
pub fn row_bytes(row: &TrackRow) -> usize {
    std::mem::size_of::<TrackRow>() + row.robot_id.len() + row.body.len()
}

/// The one way track rows reach the fleet log, for the writer and backfill alike:
/// inserted (skipping stored ones) and counted. A row whose (robot_id, seq) is stored
/// with other content is a conflict: the stored row is kept, the conflict counted
/// (`zenoh_refused{reason="seq_conflict"}`) and raised as a `seq_conflict` event,
/// never dropped silently as a duplicate.
pub struct TrackLog {
    store: Store,
    metrics: Arc<Metrics>,
    events: Events,
    /// When each robot's last `seq_conflict` event was raised.
    conflict_events: Mutex<HashMap<String, Instant>>,
}

impl TrackLog {
    pub fn new(store: Store, metrics: Arc<Metrics>, events: Events) -> TrackLog {
        TrackLog {
            store,
            metrics,
            events,
            conflict_events: Mutex::new(HashMap::new()),
        }
    }

    /// Writes `rows`; returns how many were new.
    pub async fn write(&self, rows: &[TrackRow]) -> Result<u64, StoreError> {
        if rows.is_empty() {
            return Ok(0);
        }
        let started = Instant::now();
        let inserted = self.store.insert_tracks(rows).await?;
        self.metrics
            .db_write_seconds
            .observe(started.elapsed().as_secs_f64());
        self.metrics.track_rows_inserted.inc_by(inserted);
        let skipped = rows.len() as u64 - inserted;
        if skipped == 0 {
            return Ok(inserted);
        }
        let conflicts = match self.store.conflicting_tracks(rows).await {
            Ok(conflicts) => conflicts,
            Err(error) => {
                // The rows are stored; only the comparison is missing.
                warn!(rows = skipped, %error, "cannot compare skipped track rows with the stored ones");
                Vec::new()
            }
        };
        self.metrics
            .track_rows_duplicate
            .inc_by(skipped.saturating_sub(conflicts.len() as u64));
        self.report_conflicts(&conflicts).await;
        Ok(inserted)
    }

    async fn report_conflicts(&self, conflicts: &[(String, i64)]) {
        if conflicts.is_empty() {
            return;
        }
        self.metrics
            .count_zenoh_refused_by("seq_conflict", conflicts.len() as u64);
        let mut by_robot: BTreeMap<&str, Vec<i64>> = BTreeMap::new();
        for (robot_id, seq) in conflicts {
            by_robot.entry(robot_id.as_str()).or_default().push(*seq);
        }
        let now = Instant::now();
        for (robot_id, seqs) in by_robot {
            let due = {
                let mut last = self
                    .conflict_events
                    .lock()
                    .unwrap_or_else(|p| p.into_inner());
                if last.len() >= CONFLICT_ROBOTS && !last.contains_key(robot_id) {
                    last.clear();
                }
                match last.get(robot_id) {
                    Some(at) if now.duration_since(*at) < CONFLICT_EVENT_INTERVAL => false,
                    _ => {
                        last.insert(robot_id.to_owned(), now);
                        true
                    }
                }
            };
            if !due {
                continue;
            }
            let (first, last) = (
                seqs.iter().min().copied().unwrap_or_default(),
                seqs.iter().max().copied().unwrap_or_default(),
            );
            warn!(
                robot_id,
                rows = seqs.len(),
                first_seq = first,
                "track updates reuse sequence numbers stored with other content; the stored ones are kept"
            );
            self.events
                .emit(FleetEvent::new(
                    RobotId::new(robot_id.to_owned()).ok(),
                    now_us(),
                    "seq_conflict",
                    format!(
                        "{} track updates came with a seq the fleet log holds with other content (seq {first}..={last}); the stored ones are kept (a forger, or a robot whose journal started again)",
                        seqs.len()
                    ),
                ))
                .await;
        }
    }
}

/// The writer task: drains `receiver` until shutdown (then what is queued), noting
/// what it stored in `live`.
pub struct Writer {
    pub store: Store,
    pub metrics: Arc<Metrics>,
    pub log: Arc<TrackLog>,
    pub live: Arc<LiveSeqs>,
}

impl Writer {
    pub async fn run(
        self,
        mut receiver: mpsc::Receiver<Queued<TrackRow>>,
        shutdown: CancellationToken,
    ) {
        let mut batch = Vec::with_capacity(WRITER_BATCH);
        // The batch's bytes of the queue's budget, given back once it is written.
        let mut held = Vec::with_capacity(WRITER_BATCH);
        let add = |queued: Queued<TrackRow>, batch: &mut Vec<TrackRow>, held: &mut Vec<_>| {
            let (row, bytes) = queued.into_parts();
            batch.push(row);
            held.push(bytes);
        };
        let mut known: HashSet<String> = HashSet::new();
        loop {
            let first = tokio::select! {
                row = receiver.recv() => row,
                _ = shutdown.cancelled() => {
                    receiver.close();
                    receiver.recv().await
                }
            };
            let Some(first) = first else { break };
            add(first, &mut batch, &mut held);
            let deadline = tokio::time::Instant::now() + WRITER_FLUSH;
            while batch.len() < WRITER_BATCH {
                match tokio::time::timeout_at(deadline, receiver.recv()).await {
                    Ok(Some(row)) => add(row, &mut batch, &mut held),
                    Ok(None) | Err(_) => break,
                }
            }
            for row in &batch {
                if !known.contains(&row.robot_id)
                    && let Ok(robot_id) = RobotId::new(row.robot_id.clone())
                    && self
                        .store
                        .touch_robot(&robot_id, row.received_at_us)
                        .await
                        .is_ok()
                {
                    known.insert(row.robot_id.clone());
                }
            }
            match self.log.write(&batch).await {
                Ok(_) => self.live.note_stored(&batch),
                Err(error) => {
                    self.metrics.track_rows_lost.inc_by(batch.len() as u64);
                    warn!(rows = batch.len(), %error, "cannot write track rows; backfill will recover them");
                }
            }
            batch.clear();
            held.clear();
        }
        debug!("fleet-log writer stopped");
    }
}

#[cfg(test)]
mod tests {
    use seatrack_common::wire::{TrackUpdate, examples};

    use super::super::queue;
    use super::*;
    use crate::fleet::Fleet;
    use crate::store::TrackSource;

    /// The writer holds its batch's bytes of the queue's budget until the batch is
    /// stored, then gives them back: a writer that is behind refuses new rows by
    /// bytes, and one that has caught up takes them again.
    #[tokio::test]
    async fn the_writer_gives_the_queue_its_bytes_back_once_the_rows_are_stored() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open_sqlite_in(dir.path()).await.unwrap();
        let metrics = Arc::new(Metrics::new());
        let events = Events::new(store.clone(), Arc::new(Fleet::new()));
        let update: TrackUpdate = examples::decoded("TrackUpdate");
        let rows: Vec<TrackRow> = (0..3)
            .map(|seq| {
                let update = TrackUpdate {
                    seq,
                    ..update.clone()
                };
                TrackRow::from_update(&update, 1, TrackSource::Live).unwrap()
            })
            .collect();
        let bytes = row_bytes(&rows[0]);
        // Room for two rows' bytes, and for ten rows by count.
        let (sender, receiver) = queue::channel(10, 2 * bytes);
        for row in &rows[..2] {
            sender.try_send(row.clone(), bytes).unwrap();
        }
        assert_eq!(
            sender.try_send(rows[2].clone(), bytes),
            Err(queue::NotQueued::Full),
            "the third row's bytes are over the budget"
        );

        let writer = Writer {
            store: store.clone(),
            metrics: metrics.clone(),
            log: Arc::new(TrackLog::new(store.clone(), metrics, events)),
            live: Arc::new(LiveSeqs::default()),
        };
        let stop = CancellationToken::new();
        let task = tokio::spawn(writer.run(receiver, stop.clone()));
        let deadline = Instant::now() + Duration::from_secs(30);
        while store.track_count().await.unwrap() < 2 || sender.available_bytes() < 2 * bytes {
            assert!(Instant::now() < deadline, "the rows were not written");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        sender.try_send(rows[2].clone(), bytes).unwrap();
        stop.cancel();
        tokio::time::timeout(Duration::from_secs(30), task)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(store.track_count().await.unwrap(), 3);
    }
}
