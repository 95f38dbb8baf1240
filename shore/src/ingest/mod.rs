//! Zenoh in: one subscription over every robot's keys, one liveliness subscription,
//! and the parts they feed, one module each:
//!
//! - `dispatch`: decodes and checks every message and liveliness change and hands it
//!   on (live state, the writer's queue, the recorder, `Commands`, backfill);
//! - `writer`: the batching fleet-log writer (bounded queue, multi-row transactions);
//! - `backfill`: reading the edge journals from each robot's cursor, and the count
//!   probe that proves a range stored without reading it;
//! - `recorder`: frame recording on its own task;
//! - `live_seqs`: what live ingest stored, for the probe;
//! - `latest`: the liveliness changes waiting, the latest per robot;
//! - `queue`: the queues between the tasks, bounded by count and by bytes;
//! - `refusal`: why input was refused, counted and warned about in one place;
//! - `options`: [`IngestOptions`].
//!
//! This module only wires them: [`Ingest::start`] declares the subscriptions and
//! starts the tasks. The subscription's callback only queues (acks apart from the
//! rest), so Zenoh's receive threads never wait for the fleet log. No part imports
//! this module.

mod backfill;
mod dispatch;
mod latest;
mod live_seqs;
mod options;
mod queue;
mod recorder;
mod refusal;
mod supervised;
mod writer;

use std::sync::{Arc, Mutex};

use seatrack_common::keys::{self, RobotId, Topic};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tracing::info;

pub use backfill::{
    BACKFILL_RETRIES, BACKFILL_RETRY_FIRST, BACKFILL_RETRY_MAX, BackfillError, BackfillReport,
    BackfillScope, MAX_PAGES_PER_RUN,
};
pub use dispatch::mcu_events;
pub use options::IngestOptions;
pub use recorder::{RECORD_QUEUE, RECORD_QUEUE_BYTES, RecordError};
pub use refusal::Refusal;
pub use writer::{WRITER_BATCH, WRITER_FLUSH, WRITER_QUEUE, WRITER_QUEUE_BYTES};

use self::backfill::{Backfill, BackfillParts};
use self::dispatch::{Dispatch, Incoming};
use self::latest::LatestByKey;
use self::live_seqs::LiveSeqs;
use self::queue::{NotQueued, Queued};
use self::recorder::Recorder;
use self::refusal::Refusals;
use self::writer::{TrackLog, Writer};
use crate::commands::Commands;
use crate::events::Events;
use crate::fleet::{Fleet, Frame};
use crate::metrics::Metrics;
use crate::store::{Store, StoreError, TrackRow};

/// Samples of every topic but acks waiting for dispatch; when it is full (this
/// many, or [`DISPATCH_QUEUE_BYTES`]), a new one is dropped and counted
/// (`ingest_dropped`): a track comes back by backfill, a status or a frame is
/// superseded by the next. Zenoh's own default was the same size, blocking when
/// full.
pub const DISPATCH_QUEUE: usize = 256;
/// Bytes of the samples (key, payload, attachment) queued for dispatch or being
/// dispatched: 256 frames of 256 KiB, or 7 of the wire's largest.
pub const DISPATCH_QUEUE_BYTES: usize = 64 << 20;
/// Most of the dispatch queue one robot's samples may hold at once, by count and
/// by bytes (a quarter of each): a robot flooding the queue (a fault, or a stolen
/// identity) has the rest dropped and counted (`ingest_dropped`), and the others'
/// samples still find room. At one robot's usual 40 samples a second the share is
/// more than 1.5 s of them.
pub const DISPATCH_SHARE: usize = DISPATCH_QUEUE / 4;
/// The bytes of [`DISPATCH_SHARE`].
pub const DISPATCH_SHARE_BYTES: usize = DISPATCH_QUEUE_BYTES / 4;
/// Robots whose liveliness change may wait for its task at once (the latest change
/// of each); a change of another robot past it is dropped and counted
/// (`ingest_dropped{topic="alive"}`). An enrolled fleet is far smaller.
pub const PRESENCE_WAITING: usize = 4096;
/// Acks waiting for dispatch, on their own so that they never wait behind tracks.
pub const ACK_QUEUE: usize = 256;
/// Bytes of the acks queued or being dispatched (an ack is a few hundred bytes).
pub const ACK_QUEUE_BYTES: usize = 16 << 20;
/// Most of the ack queue one robot's acks may hold, by count and by bytes (a
/// quarter), as [`DISPATCH_SHARE`].
pub const ACK_SHARE: usize = ACK_QUEUE / 4;

/// Dispatches what `queue` holds, in order, until `stop` or the queue closes; a
/// message whose handling panics is dropped and counted (`supervised`).
async fn dispatch_from(
    queue: mpsc::Receiver<Queued<Incoming>>,
    dispatch: &Dispatch,
    stop: &CancellationToken,
) {
    supervised::each(
        queue,
        stop,
        &dispatch.metrics,
        "dispatch",
        // The key, not a formatted string: it is taken for every message.
        |queued| queued.item.sample.key_expr().clone(),
        // The sample's bytes are given back once it is handled.
        async |queued| dispatch.on_sample(&queued.item).await,
    )
    .await;
}

/// Why ingest could not start.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("cannot subscribe to the fleet's keys: {0}")]
    Subscribe(#[source] zenoh::Error),
}

/// Ingest, wired: the parts and the queues their tasks drain once started.
pub struct Ingest {
    session: zenoh::Session,
    store: Store,
    dispatch: Arc<Dispatch>,
    backfill: Arc<Backfill>,
    recorder: Arc<Recorder>,
    live: Arc<LiveSeqs>,
    log: Arc<TrackLog>,
    metrics: Arc<Metrics>,
    /// Taken by [`Ingest::start`].
    queues: Mutex<Option<Queues>>,
}

struct Queues {
    tracks: mpsc::Receiver<Queued<TrackRow>>,
    recordings: mpsc::Receiver<Queued<Arc<Frame>>>,
}

impl Ingest {
    pub fn new(
        session: zenoh::Session,
        store: Store,
        fleet: Arc<Fleet>,
        metrics: Arc<Metrics>,
        commands: Arc<Commands>,
        events: Events,
        options: IngestOptions,
    ) -> Arc<Ingest> {
        let (tracks_tx, tracks) = queue::channel(WRITER_QUEUE, WRITER_QUEUE_BYTES);
        let (recorder, recordings) = Recorder::new(store.clone(), &options);
        let recorder = Arc::new(recorder);
        let live = Arc::new(LiveSeqs::default());
        let log = Arc::new(TrackLog::new(
            store.clone(),
            metrics.clone(),
            events.clone(),
        ));
        let refusals = Arc::new(Refusals::new(
            metrics.clone(),
            fleet.clone(),
            options.enrolled.clone(),
        ));
        let backfill = Arc::new(Backfill::new(
            BackfillParts {
                session: session.clone(),
                store: store.clone(),
                fleet: fleet.clone(),
                metrics: metrics.clone(),
                events: events.clone(),
                refusals: refusals.clone(),
                live: live.clone(),
                log: log.clone(),
            },
            &options,
        ));
        let dispatch = Arc::new(Dispatch {
            store: store.clone(),
            fleet,
            metrics: metrics.clone(),
            commands,
            events,
            refusals,
            live: live.clone(),
            tracks: tracks_tx,
            recorder: recorder.clone(),
            backfill: backfill.clone(),
        });
        Arc::new(Ingest {
            session,
            store,
            dispatch,
            backfill,
            recorder,
            live,
            log,
            metrics,
            queues: Mutex::new(Some(Queues { tracks, recordings })),
        })
    }

    /// Declares the subscriptions and starts ingest's tasks on `tracker`; they stop
    /// when `shutdown` is cancelled (the writer flushes what it holds first).
    pub async fn start(
        &self,
        tracker: &TaskTracker,
        shutdown: CancellationToken,
    ) -> Result<(), IngestError> {
        let closed = self.store.close_open_missions().await?;
        if closed > 0 {
            info!(
                missions = closed,
                "closed missions left open by the previous shore run"
            );
        }
        self.recorder.load_total().await?;
        // The callback only queues: it runs on one of zenoh's receive threads, which
        // every link of the process shares, and a callback that waited for the fleet
        // log would stall them all (zenoh's FIFO handler blocks when full). Acks have
        // their own queue, so an operator's command is answered while tracks wait.
        // Each robot may hold a share of each queue: one that floods cannot crowd
        // out the fleet.
        let (samples_tx, samples) = queue::channel(DISPATCH_QUEUE, DISPATCH_QUEUE_BYTES);
        let samples_tx = samples_tx.with_shares(DISPATCH_SHARE, DISPATCH_SHARE_BYTES);
        let (acks_tx, acks) = queue::channel(ACK_QUEUE, ACK_QUEUE_BYTES);
        let acks_tx = acks_tx.with_shares(ACK_SHARE, ACK_QUEUE_BYTES / 4);
        let metrics = self.metrics.clone();
        let subscriber = self
            .session
            .declare_subscriber(keys::fleet())
            .callback(move |sample| {
                let incoming = Incoming::new(sample);
                let topic = incoming.topic();
                let queue = if topic == Some(Topic::Ack) {
                    &acks_tx
                } else {
                    &samples_tx
                };
                let bytes = incoming.bytes();
                let robot_id = incoming.key.as_ref().ok().map(|key| key.robot_id.clone());
                if let Err(NotQueued::Full | NotQueued::OverShare) =
                    queue.try_send_from(robot_id.as_ref(), incoming, bytes)
                {
                    let topic = topic.map_or("unknown", Topic::as_str);
                    metrics
                        .ingest_dropped
                        .get_or_create(&vec![("topic", topic.to_owned())])
                        .inc();
                }
            })
            .await
            .map_err(IngestError::Subscribe)?;
        // Liveliness changes never wait either: the latest per robot is kept for
        // the task (`latest`), where Zenoh's default FIFO would block its receive
        // thread behind a flapping token.
        let presence = Arc::new(LatestByKey::new(PRESENCE_WAITING));
        let offered = presence.clone();
        let metrics = self.metrics.clone();
        let liveliness = self
            .session
            .liveliness()
            .declare_subscriber(Topic::Alive.all_robots())
            .history(true)
            .callback(move |sample| {
                if !offered.offer(sample.key_expr().as_str().to_owned(), sample) {
                    metrics
                        .ingest_dropped
                        .get_or_create(&vec![("topic", Topic::Alive.as_str().to_owned())])
                        .inc();
                }
            })
            .await
            .map_err(IngestError::Subscribe)?;
        let Some(queues) = self.queues.lock().unwrap_or_else(|p| p.into_inner()).take() else {
            // Started before: the tasks run already.
            return Ok(());
        };

        let recorder = self.recorder.clone();
        let stop = shutdown.clone();
        tracker.spawn(async move { recorder.run(queues.recordings, stop).await });

        let (dispatch, stop) = (self.dispatch.clone(), shutdown.clone());
        tracker.spawn(async move {
            // The subscription lives as long as this task.
            let _subscriber = subscriber;
            dispatch_from(samples, &dispatch, &stop).await;
        });
        let (dispatch, stop) = (self.dispatch.clone(), shutdown.clone());
        tracker.spawn(async move { dispatch_from(acks, &dispatch, &stop).await });

        let dispatch = self.dispatch.clone();
        let stop = shutdown.clone();
        let spawner = tracker.clone();
        tracker.spawn(async move {
            // The subscription lives as long as this task.
            let _liveliness = liveliness;
            loop {
                let samples = tokio::select! {
                    _ = stop.cancelled() => break,
                    samples = presence.take() => samples,
                };
                for sample in samples {
                    supervised::caught(
                        &dispatch.metrics,
                        "liveliness",
                        || format!("liveliness of {}", sample.key_expr()),
                        dispatch.on_liveliness(&sample, &spawner, &stop),
                    )
                    .await;
                }
            }
        });

        let writer = Writer {
            store: self.store.clone(),
            metrics: self.metrics.clone(),
            log: self.log.clone(),
            live: self.live.clone(),
        };
        let stop = shutdown.clone();
        tracker.spawn(async move { writer.run(queues.tracks, stop).await });

        let backfill = self.backfill.clone();
        tracker.spawn(async move { backfill.run_periodically(shutdown).await });
        Ok(())
    }

    /// Brings `robot_id`'s fleet log up to its journal's end: skips the range the
    /// count probe proves stored, reads the rest and stores what the log lacks.
    pub async fn backfill(&self, robot_id: &RobotId) -> Result<BackfillReport, BackfillError> {
        self.backfill.run(robot_id, BackfillScope::ToEnd).await
    }

    /// One backfill run of `robot_id` over `scope`. Runs of one robot are serialised.
    pub async fn backfill_in(
        &self,
        robot_id: &RobotId,
        scope: BackfillScope,
    ) -> Result<BackfillReport, BackfillError> {
        self.backfill.run(robot_id, scope).await
    }

    /// `H` of `robot_id`: the highest journal seq live ingest is known to have stored
    /// (a track row the writer wrote, or an ack received); `None` when none is known.
    pub fn live_high_water(&self, robot_id: &RobotId) -> Option<u64> {
        self.live.high_water(robot_id)
    }

    /// Robots whose arrival backfill is queued or running (at most one each).
    pub fn arrival_backfills(&self) -> usize {
        self.backfill.arrivals()
    }
}
