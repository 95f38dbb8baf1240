//! Dispatch: every message on `seatrack/**` and every liveliness change, decoded
//! through `seatrack_common::wire`, checked (key and payload name the same robot,
//! the robot is enrolled) and handed on: tracks to the live state at once and to the
//! writer's queue, status and frames to the live state (frames also to the
//! recorder), acks to `Commands`. A refused payload is a [`Refusal`], counted.

use std::sync::Arc;

use bytes::Bytes;
use seatrack_common::keys::{self, KeyError, RobotId, RobotKey, Topic};
use seatrack_common::time::now_us;
use seatrack_common::wire::{self, CommandAck, RobotStatus, TrackUpdate};
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, trace, warn};
use zenoh::sample::{Sample, SampleKind};

use super::backfill::Backfill;
use super::live_seqs::LiveSeqs;
use super::queue;
use super::recorder::Recorder;
use super::refusal::{Refusal, Refusals};
use super::writer::row_bytes;
use crate::commands::Commands;
use crate::events::Events;
use crate::fleet::{Fleet, FleetEvent, Frame, PresenceChange};
use crate::metrics::Metrics;
use crate::store::{Store, TrackRow, TrackSource};

/// Where dispatch hands what it receives.
pub struct Dispatch {
    pub store: Store,
    pub fleet: Arc<Fleet>,
    pub metrics: Arc<Metrics>,
    pub commands: Arc<Commands>,
    pub events: Events,
    pub refusals: Arc<Refusals>,
    pub live: Arc<LiveSeqs>,
    /// The writer's queue of live track rows.
    pub tracks: queue::Sender<TrackRow>,
    pub recorder: Arc<Recorder>,
    pub backfill: Arc<Backfill>,
}

/// One message on `seatrack/**` with its key parsed, once, by the subscription's
/// callback (which queues it by topic) for dispatch.
pub struct Incoming {
    pub key: Result<RobotKey, KeyError>,
    pub sample: Sample,
}

impl Incoming {
    pub fn new(sample: Sample) -> Incoming {
        Incoming {
            key: sample.key_expr().as_str().parse(),
            sample,
        }
    }

    /// The topic its key names, if it is a robot's key.
    pub fn topic(&self) -> Option<Topic> {
        self.key.as_ref().ok().map(|key| key.topic)
    }

    /// What it holds in memory: its key, payload and attachment.
    pub fn bytes(&self) -> usize {
        self.sample.key_expr().as_str().len()
            + self.sample.payload().len()
            + self.sample.attachment().map_or(0, |a| a.len())
    }
}

impl Dispatch {
    /// One message on `seatrack/**`: decoded, checked, handed on; refused ones counted.
    pub async fn on_sample(&self, incoming: &Incoming) {
        let received_at_us = now_us();
        let sample = &incoming.sample;
        let key = match &incoming.key {
            Ok(key) => key,
            Err(error) => {
                let robot_id = robot_of_key(sample.key_expr().as_str());
                self.refusals
                    .refuse(robot_id.as_ref(), None, &error.clone().into());
                return;
            }
        };
        if !self.refusals.is_enrolled(&key.robot_id) {
            self.refusals.refuse_unknown(&key.robot_id, key.topic);
            return;
        }
        let payload = sample.payload().to_bytes();
        let topic = key.topic;
        let result = match topic {
            Topic::Tracks => {
                self.on_tracks(&key.robot_id, &payload, received_at_us)
                    .await
            }
            Topic::Status => {
                self.on_status(&key.robot_id, &payload, received_at_us)
                    .await
            }
            Topic::Frame => {
                let attachment = sample.attachment().map(|a| a.to_bytes());
                self.on_frame(
                    &key.robot_id,
                    Bytes::copy_from_slice(&payload),
                    attachment.as_deref(),
                    received_at_us,
                )
                .await
            }
            Topic::Ack => self.on_ack(&key.robot_id, &payload, received_at_us).await,
            // Our own (or another station's) commands: the audit log has ours.
            Topic::Cmd => Ok(()),
            Topic::Alive | Topic::Journal => Err(Refusal::NotPublished(topic)),
        };
        match result {
            Ok(()) => {
                self.metrics
                    .ingest_messages
                    .get_or_create(&vec![("topic", topic.as_str().to_owned())])
                    .inc();
            }
            Err(reason) => self
                .refusals
                .refuse(Some(&key.robot_id), Some(topic), &reason),
        }
    }

    fn observe_latency(&self, topic: Topic, captured_at_us: i64, received_at_us: i64) {
        let seconds = seatrack_common::time::seconds_between(captured_at_us, received_at_us);
        self.metrics
            .capture_to_ingest
            .get_or_create(&vec![("topic", topic.as_str().to_owned())])
            .observe(seconds);
    }

    async fn on_tracks(
        &self,
        robot_id: &RobotId,
        payload: &[u8],
        received_at_us: i64,
    ) -> Result<(), Refusal> {
        let update = wire::decode::<TrackUpdate>(payload)?;
        Refusal::check_robot(robot_id, &update.robot_id)?;
        let row = TrackRow::from_update(&update, received_at_us, TrackSource::Live)?;
        trace!(robot_id = %robot_id, seq = update.seq, "track update");
        self.observe_latency(Topic::Tracks, update.captured_at_us, received_at_us);
        self.fleet.update_tracks(Arc::new(update), received_at_us);
        let bytes = row_bytes(&row);
        if self.tracks.try_send(row, bytes).is_err() {
            // Backfill re-reads this robot's journal from its cursor and recovers it.
            self.metrics.track_rows_lost.inc();
        }
        Ok(())
    }

    async fn on_status(
        &self,
        robot_id: &RobotId,
        payload: &[u8],
        received_at_us: i64,
    ) -> Result<(), Refusal> {
        let status = wire::decode::<RobotStatus>(payload)?;
        Refusal::check_robot(robot_id, &status.robot_id)?;
        self.observe_latency(Topic::Status, status.sent_at_us, received_at_us);
        self.metrics.observe_mcu(robot_id, &status.mcu);
        let status = Arc::new(status);
        let previous = self.fleet.update_status(status.clone(), received_at_us);
        for (kind, detail) in mcu_events(previous.as_deref().map(|p| &p.mcu), &status.mcu) {
            self.events
                .emit(FleetEvent::new(
                    Some(robot_id.clone()),
                    received_at_us,
                    kind,
                    detail,
                ))
                .await;
        }
        Ok(())
    }

    async fn on_frame(
        &self,
        robot_id: &RobotId,
        jpeg: Bytes,
        attachment: Option<&[u8]>,
        received_at_us: i64,
    ) -> Result<(), Refusal> {
        let meta = wire::decode_frame(&jpeg, attachment)?;
        Refusal::check_robot(robot_id, &meta.robot_id)?;
        self.observe_latency(Topic::Frame, meta.captured_at_us, received_at_us);
        let frame = Arc::new(Frame::new(meta, jpeg, received_at_us));
        self.fleet.update_frame(frame.clone());
        self.recorder.offer(frame);
        Ok(())
    }

    async fn on_ack(
        &self,
        robot_id: &RobotId,
        payload: &[u8],
        received_at_us: i64,
    ) -> Result<(), Refusal> {
        let ack = wire::decode::<CommandAck>(payload)?;
        Refusal::check_robot(robot_id, &ack.robot_id)?;
        self.fleet.update_presence_seen(robot_id, received_at_us);
        // Seq 0: sent live although its journal could not take it (a full disk on
        // the robot): no journal entry, so it proves nothing about a range.
        if ack.seq > 0 {
            self.live.note_ack(robot_id, ack.seq);
        }
        self.commands.on_ack(robot_id, ack).await;
        Ok(())
    }

    /// A robot's liveliness token appeared or went: presence, missions, events, and
    /// the arrival backfill.
    pub async fn on_liveliness(
        &self,
        sample: &zenoh::sample::Sample,
        tracker: &tokio_util::task::TaskTracker,
        shutdown: &CancellationToken,
    ) {
        let key = match sample.key_expr().as_str().parse::<RobotKey>() {
            Ok(key) if key.topic == Topic::Alive => key,
            _ => {
                debug!(key = %sample.key_expr(), "liveliness token that is not a robot's, ignored");
                return;
            }
        };
        let robot_id = key.robot_id;
        if !self.refusals.is_enrolled(&robot_id) {
            self.refusals.refuse_unknown(&robot_id, Topic::Alive);
            return;
        }
        let at_us = now_us();
        let online = sample.kind() == SampleKind::Put;
        match self.fleet.set_presence(&robot_id, online, at_us) {
            PresenceChange::CameOnline => {
                info!(robot_id = %robot_id, "robot online");
                let mission = async {
                    self.store.touch_robot(&robot_id, at_us).await?;
                    self.store.start_mission(&robot_id, at_us).await
                };
                match mission.await {
                    Ok(mission_id) => {
                        self.fleet.set_mission(&robot_id, Some(mission_id));
                    }
                    Err(error) => {
                        warn!(robot_id = %robot_id, %error, "cannot record the robot's mission")
                    }
                }
                self.events
                    .emit(FleetEvent::new(
                        Some(robot_id.clone()),
                        at_us,
                        "robot_online",
                        "liveliness token appeared",
                    ))
                    .await;
                let backfill = self.backfill.clone();
                let stop = shutdown.clone();
                tracker.spawn(async move {
                    tokio::select! {
                        _ = stop.cancelled() => {}
                        _ = backfill.on_arrival(&robot_id) => {}
                    }
                });
            }
            PresenceChange::WentOffline => {
                info!(robot_id = %robot_id, "robot offline");
                if let Some(mission_id) = self.fleet.set_mission(&robot_id, None)
                    && let Err(error) = self.store.end_mission(&mission_id, at_us).await
                {
                    warn!(robot_id = %robot_id, %error, "cannot close the robot's mission");
                }
                if let Err(error) = self.store.touch_robot(&robot_id, at_us).await {
                    warn!(robot_id = %robot_id, %error, "cannot record last-seen time");
                }
                self.events
                    .emit(FleetEvent::new(
                        Some(robot_id),
                        at_us,
                        "robot_offline",
                        "liveliness token gone",
                    ))
                    .await;
            }
            PresenceChange::Unchanged => {}
        }
    }
}

/// The most bytes of a robot's `last_mode_error` an `mcu_mode_refused` event quotes.
pub const MAX_MODE_ERROR_BYTES: usize = 256;

/// The fleet events a change of the MCU link's state is worth (`mcu_health`,
/// `mcu_reboot`, `mcu_mode_refused`), from the previous status to `now`. The first
/// status of a robot raises an event only if its link is not healthy.
pub fn mcu_events(
    previous: Option<&seatrack_common::wire::McuStatus>,
    now: &seatrack_common::wire::McuStatus,
) -> Vec<(&'static str, String)> {
    use seatrack_common::wire::McuHealth;
    fn name(health: Option<McuHealth>) -> &'static str {
        health.map_or("unknown", McuHealth::name)
    }
    let mut events = Vec::new();
    let was = previous.and_then(|p| p.health);
    let changed = match previous {
        Some(_) => was != now.health,
        None => now.health.is_some_and(|h| h != McuHealth::Connected),
    };
    if changed {
        let detail = match now.health {
            Some(McuHealth::Unresponsive) => {
                "mcu link unresponsive: no valid frame from the mcu within the silence timeout; motion stopped".to_owned()
            }
            Some(McuHealth::Rebooted) => {
                "mcu rebooted: motion held until the wanted mode is back in force".to_owned()
            }
            health => format!("mcu link {}", name(health)),
        };
        events.push(("mcu_health", format!("{detail} (was {})", name(was))));
    }
    if previous.is_some_and(|p| now.reboots > p.reboots) {
        events.push((
            "mcu_reboot",
            format!("the mcu restarted ({} since the edge started)", now.reboots),
        ));
    }
    if let Some(error) = &now.last_mode_error
        && previous.is_none_or(|p| p.last_mode_error.is_none())
    {
        // The robot's own words: kept to a bound in the fleet log and on every
        // dashboard (a status may be up to the wire's 1 MiB).
        let mut error = error.clone();
        wire::cut(&mut error, MAX_MODE_ERROR_BYTES);
        let wanted = now
            .mode_wanted
            .map_or("stopped".to_owned(), |m| format!("{m:?}").to_lowercase());
        events.push((
            "mcu_mode_refused",
            format!(
                "the mcu did not take {wanted}: {error}; retrying with back-off ({} failures so far)",
                now.mode_failures
            ),
        ));
    }
    events
}

/// The robot a (possibly malformed) key names, if its robot chunk is valid.
fn robot_of_key(key: &str) -> Option<RobotId> {
    let mut chunks = key.split('/');
    match (chunks.next(), chunks.next()) {
        (Some(keys::PREFIX), Some(robot)) => RobotId::new(robot).ok(),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::mcu_events;
    use seatrack_common::wire::McuStatus;

    fn mcu(fields: serde_json::Value) -> McuStatus {
        let mut base = serde_json::json!({
            "link": "connected", "mode_in_force": "land", "in_water": false, "faults": [],
            "health": "connected", "mode_wanted": "land", "reconciled": true,
            "mode_failures": 0, "reboots": 0
        });
        for (key, value) in fields.as_object().expect("an object") {
            base[key] = value.clone();
        }
        serde_json::from_value(base).expect("an mcu status")
    }

    #[test]
    fn mcu_status_changes_become_events() {
        let healthy = mcu(serde_json::json!({}));
        let kinds = |previous: Option<&McuStatus>, now: &McuStatus| {
            mcu_events(previous, now)
                .into_iter()
                .map(|(kind, _)| kind)
                .collect::<Vec<_>>()
        };
        assert!(kinds(None, &healthy).is_empty(), "a healthy first status");
        assert!(
            kinds(Some(&healthy), &healthy).is_empty(),
            "nothing changed"
        );
        let silent = mcu(serde_json::json!({ "health": "unresponsive" }));
        let events = mcu_events(Some(&healthy), &silent);
        assert_eq!(events.len(), 1);
        assert_eq!(events[0].0, "mcu_health");
        assert!(
            events[0].1.contains("unresponsive") && events[0].1.contains("(was connected)"),
            "{events:?}"
        );
        assert_eq!(
            kinds(None, &silent),
            vec!["mcu_health"],
            "an unhealthy first status"
        );
        let rebooted = mcu(serde_json::json!({ "health": "rebooted", "reboots": 1 }));
        assert_eq!(
            kinds(Some(&healthy), &rebooted),
            vec!["mcu_health", "mcu_reboot"]
        );
        let refused = mcu(serde_json::json!({
            "mode_wanted": "water", "reconciled": false, "mode_failures": 1,
            "last_mode_error": "the mcu refused the request: Refused"
        }));
        let events = mcu_events(Some(&healthy), &refused);
        assert_eq!(events.len(), 1, "{events:?}");
        assert_eq!(events[0].0, "mcu_mode_refused");
        assert!(events[0].1.contains("did not take water"), "{events:?}");
        let still_refused = mcu(serde_json::json!({
            "mode_wanted": "water", "reconciled": false, "mode_failures": 2,
            "last_mode_error": "the mcu refused the request: Refused"
        }));
        assert!(
            kinds(Some(&refused), &still_refused).is_empty(),
            "one event per run of failures, not per failure"
        );
        // The robot's error text is quoted to a bound, on a character boundary.
        let long = mcu(serde_json::json!({
            "mode_wanted": "water", "reconciled": false, "mode_failures": 1,
            "last_mode_error": "é".repeat(100_000)
        }));
        let events = mcu_events(Some(&healthy), &long);
        assert_eq!(events[0].0, "mcu_mode_refused");
        assert!(
            events[0].1.len() < super::MAX_MODE_ERROR_BYTES + 200,
            "{} bytes",
            events[0].1.len()
        );
        assert!(
            events[0]
                .1
                .contains(&"é".repeat(super::MAX_MODE_ERROR_BYTES / 2))
        );
        // An older edge (no health field) raises nothing.
        let old: McuStatus = serde_json::from_value(serde_json::json!({
            "link": "connected", "mode_in_force": "land", "in_water": false, "faults": []
        }))
        .expect("an old mcu status");
        assert!(kinds(None, &old).is_empty() && kinds(Some(&old), &old).is_empty());
    }
}
