//! Backfill from the edge journals, and the count probe that skips what live
//! ingest already stored.
//!
//! Each robot has a journal cursor in the fleet log (every track and ack entry below
//! it is in the log). When a robot (re)appears, when the shore starts, and every
//! `backfill_interval` while it is online, the shore pages through
//! `seatrack/<robot_id>/journal?since=<cursor>` and inserts what it gets; the unique
//! (robot_id, seq) key drops what live ingest already stored, so after any outage the
//! log holds every journal entry exactly once.
//!
//! Probe: reading back what live ingest already stored would pull every entry over
//! the robot's link again, so a run first asks the journal to count
//! (`since=<cursor>;until=<H+1>;count=1`) up to `H`, the highest seq live ingest is
//! known to have stored (track rows the writer wrote, acks received). If nothing in
//! that range was dropped, its track count equals the fleet log's rows there and its
//! ack count equals the acks received live there, every entry of the range is stored:
//! the cursor moves to `H+1` unread. That is a proof because the edge stamps each seq
//! and journals the entry before publishing it, so no entry below a seq seen live can
//! be journaled later. Anything else (a gap, an error, an edge without count queries,
//! no live seqs known yet) falls back to the paging read.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::time::now_us;
use seatrack_common::wire::{
    self, JournalCount, JournalCountQuery, JournalPage, JournalQuery, JournalRecord, WireError,
};
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use super::live_seqs::LiveSeqs;
use super::options::IngestOptions;
use super::refusal::{Refusal, Refusals};
use super::writer::TrackLog;
use crate::events::Events;
use crate::fleet::{Fleet, FleetEvent};
use crate::metrics::Metrics;
use crate::store::{Store, StoreError, TrackRow, TrackSource, to_db};

/// First wait before a robot's arrival backfill is retried when its journal did not
/// answer; it doubles up to [`BACKFILL_RETRY_MAX`], [`BACKFILL_RETRIES`] runs in all.
pub const BACKFILL_RETRY_FIRST: Duration = Duration::from_secs(1);
pub const BACKFILL_RETRY_MAX: Duration = Duration::from_secs(8);
pub const BACKFILL_RETRIES: u32 = 6;
/// The most journal pages one run reads; the cursor has moved with each, so the
/// next run goes on from there. A journal's replies are its robot's to choose, and
/// one that always has a next page would otherwise hold the run (and the periodic
/// round, which runs robots one after another) for good. The edge's default
/// journal (256 MiB) is under 1200 pages of 200 tracks.
pub const MAX_PAGES_PER_RUN: u32 = 2000;

/// Why backfill of one robot stopped short.
#[derive(Debug, thiserror::Error)]
pub enum BackfillError {
    #[error("fleet log: {0}")]
    Store(#[from] StoreError),
    #[error("zenoh query failed: {0}")]
    Zenoh(#[source] zenoh::Error),
    /// The journal answered the query with an error.
    #[error("the journal refused the query: {0}")]
    Refused(String),
    /// The journal's answer was refused (counted like a refused message).
    #[error("journal reply refused: {0}")]
    Reply(#[source] Refusal),
}

/// How much one backfill run did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BackfillReport {
    pub pages: u32,
    pub entries: u64,
    /// Track rows that were new (the others were already in the log).
    pub inserted: u64,
    /// Journal entries the edge's caps dropped before the shore read them.
    pub lost: u64,
    /// Whether any journal answered.
    pub answered: bool,
    /// Sequence numbers the count probe proved stored, skipped unread.
    pub proven: u64,
}

/// Which part of a journal a backfill run must read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BackfillScope {
    /// To the journal's end (reappearance, shore start, on request): a proven range is
    /// skipped, what follows it is read.
    ToEnd,
    /// The periodic run: a proven range is skipped and the run stops there, the rest
    /// is the next run's (live ingest is receiving it now). Without a proof it reads
    /// to the end.
    Periodic,
}

/// What a count probe found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Probe {
    /// The range is proven stored.
    Complete,
    /// The journal holds entries the fleet log lacks (or dropped some).
    Gap,
    /// An error reply (an edge without count queries) or an unreadable one.
    Unsupported,
    /// No reply in time.
    Unanswered,
}

impl Probe {
    fn as_str(self) -> &'static str {
        match self {
            Probe::Complete => "complete",
            Probe::Gap => "gap",
            Probe::Unsupported => "unsupported",
            Probe::Unanswered => "unanswered",
        }
    }
}

/// A journal's answer to one query.
enum JournalReply {
    Payload(zenoh::bytes::ZBytes),
    /// An error reply, with its message.
    Refused(String),
    /// No reply before the timeout.
    Unanswered,
}

/// What a [`Backfill`] works with, besides its options.
pub struct BackfillParts {
    pub session: zenoh::Session,
    pub store: Store,
    pub fleet: Arc<Fleet>,
    pub metrics: Arc<Metrics>,
    pub events: Events,
    pub refusals: Arc<Refusals>,
    pub live: Arc<LiveSeqs>,
    pub log: Arc<TrackLog>,
}

/// Backfill: the runs of every robot (serialised per robot) and the probe.
pub struct Backfill {
    parts: BackfillParts,
    interval: Duration,
    page: u32,
    timeout: Duration,
    locks: Mutex<HashMap<RobotId, Arc<tokio::sync::Mutex<()>>>>,
    /// Robots whose arrival backfill is queued or running: a token that comes and
    /// goes many times starts one, not one per appearance.
    arriving: Mutex<HashSet<RobotId>>,
}

/// A robot's place in [`Backfill::arriving`], left when dropped.
struct Arriving<'a> {
    backfill: &'a Backfill,
    robot_id: RobotId,
}

impl Drop for Arriving<'_> {
    fn drop(&mut self) {
        self.backfill
            .arriving
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(&self.robot_id);
    }
}

impl Backfill {
    pub fn new(parts: BackfillParts, options: &IngestOptions) -> Backfill {
        Backfill {
            parts,
            interval: options.backfill_interval,
            page: options.backfill_page,
            timeout: options.backfill_timeout,
            locks: Mutex::new(HashMap::new()),
            arriving: Mutex::new(HashSet::new()),
        }
    }

    /// Robots whose arrival backfill is queued or running.
    pub fn arrivals(&self) -> usize {
        self.arriving
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .len()
    }

    /// The backfill when a robot appears: a run whose journal did not answer (the
    /// robot's queryable not reachable yet) is retried after [`BACKFILL_RETRY_FIRST`],
    /// doubling up to [`BACKFILL_RETRY_MAX`], while the robot stays online, at most
    /// [`BACKFILL_RETRIES`] times (then the periodic run takes over). While one is
    /// queued or running for the robot, another arrival adds none: the one there
    /// reads to the journal's end.
    pub async fn on_arrival(&self, robot_id: &RobotId) {
        if !self
            .arriving
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(robot_id.clone())
        {
            debug!(robot_id = %robot_id, "backfill: an arrival run is already queued");
            return;
        }
        let _arriving = Arriving {
            backfill: self,
            robot_id: robot_id.clone(),
        };
        let mut delay = BACKFILL_RETRY_FIRST;
        for attempt in 1..=BACKFILL_RETRIES {
            let result = self.run(robot_id, BackfillScope::ToEnd).await;
            match result {
                Ok(report) if !report.answered && attempt < BACKFILL_RETRIES => {
                    if self.parts.fleet.is_online(robot_id) != Some(true) {
                        return;
                    }
                    info!(robot_id = %robot_id, attempt, retry_in_ms = delay.as_millis() as u64, "backfill: the robot's journal did not answer; retrying");
                    tokio::time::sleep(delay).await;
                    delay = (delay * 2).min(BACKFILL_RETRY_MAX);
                }
                result => {
                    Self::log(robot_id, result);
                    return;
                }
            }
        }
    }

    pub async fn run_logged(&self, robot_id: &RobotId, scope: BackfillScope) {
        Self::log(robot_id, self.run(robot_id, scope).await);
    }

    fn log(robot_id: &RobotId, result: Result<BackfillReport, BackfillError>) {
        match result {
            Ok(report) if report.entries > 0 || report.lost > 0 => {
                info!(robot_id = %robot_id, entries = report.entries, inserted = report.inserted, lost = report.lost, proven = report.proven, "backfilled from the edge journal")
            }
            Ok(report) if !report.answered => {
                info!(robot_id = %robot_id, "backfill: the robot's journal did not answer; the periodic run retries")
            }
            Ok(report) => {
                debug!(robot_id = %robot_id, proven = report.proven, "backfill: nothing new")
            }
            Err(error) => {
                warn!(robot_id = %robot_id, %error, "backfill stopped; retried at the next interval")
            }
        }
    }

    /// One backfill run of `robot_id` over `scope`. Runs of one robot are serialised.
    pub async fn run(
        &self,
        robot_id: &RobotId,
        scope: BackfillScope,
    ) -> Result<BackfillReport, BackfillError> {
        let lock = {
            let mut locks = self.locks.lock().unwrap_or_else(|p| p.into_inner());
            locks.entry(robot_id.clone()).or_default().clone()
        };
        let _running = lock.lock().await;
        self.parts.store.touch_robot(robot_id, now_us()).await?;
        let cursor = self.parts.store.journal_cursor(robot_id).await?;
        let key = zenoh::key_expr::KeyExpr::try_from(robot_id.key(Topic::Journal).to_string())
            .map_err(BackfillError::Zenoh)?;
        let mut report = BackfillReport::default();
        let mut since = cursor;
        if let Some((until, acks_live)) = self.parts.live.probe_range(robot_id, cursor) {
            let probe = self.probe(robot_id, &key, cursor, until, acks_live).await?;
            self.parts.metrics.count_backfill_probe(probe.as_str());
            if probe == Probe::Complete {
                self.parts
                    .store
                    .advance_journal_cursor(robot_id, until)
                    .await?;
                self.parts.live.prune_acks(robot_id, until);
                report.answered = true;
                report.proven = until - cursor;
                if scope == BackfillScope::Periodic {
                    return Ok(report);
                }
                since = until;
            }
        }
        let report = self.read_journal(robot_id, &key, since, report).await?;
        let cursor = self.parts.store.journal_cursor(robot_id).await?;
        self.parts.live.prune_acks(robot_id, cursor);
        Ok(report)
    }

    /// Asks the journal to count `[since, until)` and compares the counts with the
    /// fleet log's track rows and the acks received live there.
    async fn probe(
        &self,
        robot_id: &RobotId,
        key: &zenoh::key_expr::KeyExpr<'static>,
        since: u64,
        until: u64,
        acks_live: u64,
    ) -> Result<Probe, BackfillError> {
        let query = JournalCountQuery {
            since,
            until: Some(until),
        };
        let payload = match self.ask_journal(key, query.to_parameters()).await {
            Ok(JournalReply::Payload(payload)) => payload,
            Ok(JournalReply::Refused(message)) => {
                debug!(robot_id = %robot_id, message, "journal count query refused");
                return Ok(Probe::Unsupported);
            }
            Ok(JournalReply::Unanswered) => return Ok(Probe::Unanswered),
            Err(error) => {
                debug!(robot_id = %robot_id, %error, "journal count query not sent");
                return Ok(Probe::Unanswered);
            }
        };
        let count = match wire::decode::<JournalCount>(&payload.to_bytes()) {
            Ok(count) => count,
            Err(error) => {
                debug!(robot_id = %robot_id, %error, "journal count reply unreadable");
                return Ok(Probe::Unsupported);
            }
        };
        if count.robot_id != *robot_id || count.since != since || count.until != until {
            debug!(robot_id = %robot_id, answered_for = %count.robot_id, count.since, count.until, "journal count of another range");
            return Ok(Probe::Unsupported);
        }
        let stored = self
            .parts
            .store
            .track_count_in(robot_id, since, until)
            .await?;
        let complete = count.first_available_seq <= since.max(1)
            && count.tracks == stored
            && count.acks == acks_live;
        debug!(
            robot_id = %robot_id, since, until, journal_tracks = count.tracks, stored, journal_acks = count.acks,
            acks_live, first_available_seq = count.first_available_seq, complete, "journal count probe"
        );
        Ok(if complete {
            Probe::Complete
        } else {
            Probe::Gap
        })
    }

    /// Sends one query to a robot's journal queryable and returns its first reply
    /// (the edge's queryable answers once).
    async fn ask_journal(
        &self,
        key: &zenoh::key_expr::KeyExpr<'static>,
        parameters: String,
    ) -> Result<JournalReply, BackfillError> {
        let replies = self
            .parts
            .session
            .get((key.clone(), parameters))
            .timeout(self.timeout)
            .await
            .map_err(BackfillError::Zenoh)?;
        let Ok(reply) = replies.recv_async().await else {
            return Ok(JournalReply::Unanswered);
        };
        Ok(match reply.result() {
            Ok(sample) => JournalReply::Payload(sample.payload().clone()),
            Err(error) => JournalReply::Refused(
                String::from_utf8_lossy(&error.payload().to_bytes()).into_owned(),
            ),
        })
    }

    /// Pages through the journal from `since` to its end, storing what the fleet log
    /// lacks and advancing the cursor page by page.
    async fn read_journal(
        &self,
        robot_id: &RobotId,
        key: &zenoh::key_expr::KeyExpr<'static>,
        mut since: u64,
        mut report: BackfillReport,
    ) -> Result<BackfillReport, BackfillError> {
        let mut limit = self.page.clamp(1, JournalQuery::MAX_LIMIT);
        loop {
            let query = JournalQuery { since, limit };
            let mut page = None;
            let mut shrink = false;
            match self.ask_journal(key, query.to_parameters()).await? {
                JournalReply::Payload(payload) => {
                    match wire::decode::<JournalPage>(&payload.to_bytes()) {
                        Ok(decoded) if decoded.robot_id != *robot_id => {
                            return Err(self.refuse(
                                robot_id,
                                Refusal::OtherJournal {
                                    asked: robot_id.clone(),
                                    answered: decoded.robot_id,
                                },
                            ));
                        }
                        Ok(decoded) => page = Some(decoded),
                        // A page over the JSON size cap: ask for fewer entries.
                        Err(WireError::TooLarge { .. }) if limit > 1 => {
                            limit = (limit / 4).max(1);
                            debug!(robot_id = %robot_id, limit, "journal page too large; asking for fewer entries");
                            shrink = true;
                        }
                        Err(error) => return Err(self.refuse(robot_id, error.into())),
                    }
                }
                JournalReply::Refused(message) => return Err(BackfillError::Refused(message)),
                JournalReply::Unanswered => {}
            }
            if shrink {
                continue;
            }
            let Some(page) = page else {
                return Ok(report);
            };
            // Every sequence number the page gives must fit the fleet log (63 bits):
            // past it, the cursor arithmetic below would overflow.
            let sequence_numbers = page
                .entries
                .iter()
                .map(|entry| ("seq", entry.seq))
                .chain(page.next_since.map(|next| ("next_since", next)))
                .chain([("first_available_seq", page.first_available_seq)]);
            for (field, value) in sequence_numbers {
                if let Err(error) = to_db(field, value) {
                    return Err(self.refuse(robot_id, error.into()));
                }
            }
            report.answered = true;
            report.pages += 1;
            // Entries below the journal's oldest were dropped by its caps. On a robot's
            // first backfill (cursor 0) that is only a loss if the journal says it dropped.
            let from = since.max(1);
            if page.first_available_seq > from && (since > 0 || page.dropped > 0) {
                let lost = page.first_available_seq - from;
                report.lost += lost;
                self.parts.events.emit(FleetEvent::new(
                    Some(robot_id.clone()),
                    now_us(),
                    "journal_gap",
                    format!(
                        "entries {from}..{} were dropped by the edge journal's caps before the shore read them",
                        page.first_available_seq - 1
                    ),
                ))
                .await;
            }
            let received_at_us = now_us();
            let mut rows = Vec::new();
            let mut last_seq = None;
            for entry in &page.entries {
                if entry.seq < since {
                    continue;
                }
                last_seq = Some(last_seq.map_or(entry.seq, |last: u64| last.max(entry.seq)));
                match &entry.record {
                    JournalRecord::Track(update) if update.robot_id == *robot_id => rows.push(
                        TrackRow::from_update(update, received_at_us, TrackSource::Backfill)?,
                    ),
                    JournalRecord::Ack(ack) if ack.robot_id == *robot_id => {
                        self.parts.store.record_ack(ack).await?;
                    }
                    _ => {}
                }
            }
            report.entries += page.entries.len() as u64;
            self.parts
                .metrics
                .backfill_entries
                .inc_by(page.entries.len() as u64);
            let inserted = self.parts.log.write(&rows).await?;
            report.inserted += inserted;
            let next = match (page.next_since, last_seq) {
                (Some(next), _) => Some(next),
                (None, Some(last)) => Some(last + 1),
                (None, None) => None,
            };
            if let Some(next) = next {
                let next = next.max(page.first_available_seq);
                self.parts
                    .store
                    .advance_journal_cursor(robot_id, next)
                    .await?;
                if page.next_since.is_none() || next <= since {
                    return Ok(report);
                }
                if report.pages >= MAX_PAGES_PER_RUN {
                    info!(robot_id = %robot_id, pages = report.pages, next, "backfill: page limit of one run reached; the next run goes on from here");
                    return Ok(report);
                }
                since = next;
            } else {
                return Ok(report);
            }
        }
    }

    /// Counts a journal reply refused and returns it as the run's error.
    fn refuse(&self, robot_id: &RobotId, refusal: Refusal) -> BackfillError {
        self.parts
            .refusals
            .refuse(Some(robot_id), Some(Topic::Journal), &refusal);
        BackfillError::Reply(refusal)
    }

    /// The periodic run over every online robot, every `backfill_interval`, until
    /// `stop`. One robot's run takes at most one interval (a journal that answers
    /// each page just inside the query timeout would otherwise hold the round, and
    /// every other robot's run behind it, for hours), and `stop` does not wait for
    /// it. Cutting a run loses nothing: the cursor moves page by page, and the next
    /// round goes on from it.
    pub async fn run_periodically(&self, stop: CancellationToken) {
        let mut every = tokio::time::interval(self.interval);
        every.tick().await;
        loop {
            tokio::select! {
                _ = stop.cancelled() => break,
                _ = every.tick() => {
                    for robot_id in self.parts.fleet.online_robots() {
                        let run = super::supervised::caught(
                            &self.parts.metrics,
                            "backfill",
                            || format!("periodic backfill of {robot_id}"),
                            self.run_logged(&robot_id, BackfillScope::Periodic),
                        );
                        tokio::select! {
                            _ = stop.cancelled() => return,
                            ran = tokio::time::timeout(self.interval, run) => if ran.is_err() {
                                info!(robot_id = %robot_id, "periodic backfill cut at its interval; the next round goes on from its cursor");
                            },
                        }
                    }
                }
            }
        }
    }
}
