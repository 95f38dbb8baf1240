//! Live fleet state: the registry of robots (online/offline from liveliness, last
//! seen, current mission), each robot's latest status, tracks and frame, per-robot
//! counts of refused payloads, and the live fan-out to websocket clients.
//!
//! Two fan-outs with different promises:
//! - `live` (tracks, status, events) is a fan-out bounded by count and by bytes
//!   ([`live`]): a client that falls behind gets `Lagged(n)` from it and is told and
//!   resynchronised, never silently skipped;
//! - `frames` is lossy by design: it says which robot has a new frame, and a client
//!   reads that robot's latest (`latest_frame`). The frames themselves are held once,
//!   the latest per robot: a client that falls behind pins none.
//!
//! **Invariant:** nothing here does I/O or awaits; every lock is held only to copy
//! or replace a value.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

use bytes::Bytes;
use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::wire::{FrameMeta, RobotStatus, TrackUpdate};
use tokio::sync::{broadcast, watch};

pub mod live;

pub use live::{LIVE_BYTES, LIVE_CAPACITY, Lagged, LiveReceiver};

/// Capacity of the frame notifications (the robot's id, for each frame); frames are
/// latest-only, so lapping is harmless: a client that lapped looks at every robot's
/// latest frame.
pub const FRAME_CAPACITY: usize = 256;
/// At most one warning per robot and topic in this interval about refused payloads.
pub const MALFORMED_WARN_INTERVAL: Duration = Duration::from_secs(10);

/// A JPEG frame as received.
#[derive(Debug)]
pub struct Frame {
    pub meta: FrameMeta,
    pub jpeg: Bytes,
    pub received_at_us: i64,
    /// The websocket message for it, made by the first client that sends it and
    /// shared by the rest (see [`Frame::encoded_once`]).
    encoded: OnceLock<Bytes>,
}

impl Frame {
    pub fn new(meta: FrameMeta, jpeg: Bytes, received_at_us: i64) -> Frame {
        Frame {
            meta,
            jpeg,
            received_at_us,
            encoded: OnceLock::new(),
        }
    }

    /// `encode(self)`, computed once however many clients ask.
    pub fn encoded_once(&self, encode: impl FnOnce(&Frame) -> Bytes) -> Bytes {
        self.encoded.get_or_init(|| encode(self)).clone()
    }
}

/// A live message as broadcast to every websocket client, with its text encoding
/// made by the first client that sends it and shared by the rest: serialising a
/// track update once per fleet message instead of once per viewer.
#[derive(Debug)]
pub struct Live {
    pub message: LiveMessage,
    encoded: OnceLock<String>,
}

impl Live {
    fn new(message: LiveMessage) -> Arc<Live> {
        Arc::new(Live {
            message,
            encoded: OnceLock::new(),
        })
    }

    /// `encode(message)`, computed once however many clients ask.
    pub fn encoded_once(&self, encode: impl FnOnce(&LiveMessage) -> String) -> String {
        self.encoded.get_or_init(|| encode(&self.message)).clone()
    }
}

/// What happened in the fleet (persisted in the fleet log and sent live).
#[derive(Debug, Clone, PartialEq)]
pub struct FleetEvent {
    pub event_id: String,
    pub robot_id: Option<RobotId>,
    pub at_us: i64,
    /// `robot_online`, `robot_offline`, `command`, `ack`, `journal_gap`, `backfill`,
    /// `seq_conflict` (`ingest::writer::TrackLog`),
    /// `mcu_health`, `mcu_reboot`, `mcu_mode_refused` (from status changes).
    pub kind: String,
    pub detail: String,
}

impl FleetEvent {
    pub fn new(
        robot_id: Option<RobotId>,
        at_us: i64,
        kind: &str,
        detail: impl Into<String>,
    ) -> FleetEvent {
        FleetEvent {
            event_id: uuid::Uuid::new_v4().to_string(),
            robot_id,
            at_us,
            kind: kind.to_owned(),
            detail: detail.into(),
        }
    }
}

/// One message of the live fan-out.
#[derive(Debug, Clone)]
pub enum LiveMessage {
    Track(Arc<TrackUpdate>),
    Status(Arc<RobotStatus>),
    Event(Arc<FleetEvent>),
}

impl LiveMessage {
    pub fn robot_id(&self) -> Option<&RobotId> {
        match self {
            LiveMessage::Track(update) => Some(&update.robot_id),
            LiveMessage::Status(status) => Some(&status.robot_id),
            LiveMessage::Event(event) => event.robot_id.as_ref(),
        }
    }
}

/// A robot's live state, copied out of the registry.
#[derive(Debug, Clone)]
pub struct RobotSnapshot {
    pub robot_id: RobotId,
    pub online: bool,
    pub first_seen_at_us: i64,
    pub last_seen_at_us: i64,
    pub mission_id: Option<String>,
    pub status: Option<Arc<RobotStatus>>,
    pub tracks: Option<Arc<TrackUpdate>>,
    pub frame: Option<FrameMeta>,
    /// Refused payloads by topic name.
    pub malformed: BTreeMap<String, u64>,
}

struct RobotEntry {
    online: bool,
    first_seen_at_us: i64,
    last_seen_at_us: i64,
    mission_id: Option<String>,
    status: Option<Arc<RobotStatus>>,
    tracks: Option<Arc<TrackUpdate>>,
    frame: watch::Sender<Option<Arc<Frame>>>,
    malformed: BTreeMap<String, u64>,
    last_warned: HashMap<String, (Instant, u64)>,
}

impl RobotEntry {
    fn new(at_us: i64) -> RobotEntry {
        RobotEntry {
            online: false,
            first_seen_at_us: at_us,
            last_seen_at_us: at_us,
            mission_id: None,
            status: None,
            tracks: None,
            frame: watch::channel(None).0,
            malformed: BTreeMap::new(),
            last_warned: HashMap::new(),
        }
    }
}

/// The registry and the fan-outs. Shared as `Arc<Fleet>`.
pub struct Fleet {
    robots: Mutex<BTreeMap<RobotId, RobotEntry>>,
    live: live::LiveSender,
    /// The robot whose latest frame has just changed.
    frames: broadcast::Sender<RobotId>,
    /// Payloads on keys that name no valid robot.
    unattributed_malformed: Mutex<u64>,
}

impl Default for Fleet {
    fn default() -> Self {
        Fleet::new()
    }
}

/// Whether a presence change is news.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PresenceChange {
    CameOnline,
    WentOffline,
    Unchanged,
}

impl Fleet {
    pub fn new() -> Fleet {
        Fleet {
            robots: Mutex::new(BTreeMap::new()),
            live: live::LiveSender::new(LIVE_CAPACITY, LIVE_BYTES),
            frames: broadcast::channel(FRAME_CAPACITY).0,
            unattributed_malformed: Mutex::new(0),
        }
    }

    fn robots(&self) -> MutexGuard<'_, BTreeMap<RobotId, RobotEntry>> {
        // A panic while holding this lock cannot leave an entry half-written (every
        // update is a plain assignment), so a poisoned lock is still consistent.
        self.robots
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    pub fn subscribe_live(&self) -> LiveReceiver {
        self.live.subscribe()
    }

    /// Messages and bytes ([`live::held_bytes`]) the live fan-out holds now.
    pub fn live_held(&self) -> (usize, usize) {
        self.live.held()
    }

    /// The ids of robots as each gets a new frame ([`Fleet::latest_frame`]).
    pub fn subscribe_frames(&self) -> broadcast::Receiver<RobotId> {
        self.frames.subscribe()
    }

    /// Every robot the fleet knows.
    pub fn robot_ids(&self) -> Vec<RobotId> {
        self.robots().keys().cloned().collect()
    }

    /// The latest frame of one robot, as a watch (for MJPEG streams).
    pub fn watch_frame(&self, robot_id: &RobotId) -> Option<watch::Receiver<Option<Arc<Frame>>>> {
        self.robots()
            .get(robot_id)
            .map(|entry| entry.frame.subscribe())
    }

    pub fn latest_frame(&self, robot_id: &RobotId) -> Option<Arc<Frame>> {
        self.robots()
            .get(robot_id)
            .and_then(|entry| entry.frame.borrow().clone())
    }

    /// Sets a robot online or offline; creates it on first sight.
    pub fn set_presence(&self, robot_id: &RobotId, online: bool, at_us: i64) -> PresenceChange {
        let mut robots = self.robots();
        let entry = robots
            .entry(robot_id.clone())
            .or_insert_with(|| RobotEntry::new(at_us));
        entry.last_seen_at_us = entry.last_seen_at_us.max(at_us);
        let change = match (entry.online, online) {
            (false, true) => PresenceChange::CameOnline,
            (true, false) => PresenceChange::WentOffline,
            _ => PresenceChange::Unchanged,
        };
        entry.online = online;
        change
    }

    pub fn set_mission(&self, robot_id: &RobotId, mission_id: Option<String>) -> Option<String> {
        let mut robots = self.robots();
        robots
            .get_mut(robot_id)
            .and_then(|entry| std::mem::replace(&mut entry.mission_id, mission_id))
    }

    /// Marks a robot as heard from (an ack) without changing what it last sent.
    pub fn update_presence_seen(&self, robot_id: &RobotId, at_us: i64) {
        let online = self.is_online(robot_id).unwrap_or(false);
        self.set_presence(robot_id, online, at_us);
    }

    pub fn is_online(&self, robot_id: &RobotId) -> Option<bool> {
        self.robots().get(robot_id).map(|entry| entry.online)
    }

    fn seen(
        &self,
        robot_id: &RobotId,
        at_us: i64,
    ) -> MutexGuard<'_, BTreeMap<RobotId, RobotEntry>> {
        let mut robots = self.robots();
        let entry = robots
            .entry(robot_id.clone())
            .or_insert_with(|| RobotEntry::new(at_us));
        entry.last_seen_at_us = entry.last_seen_at_us.max(at_us);
        robots
    }

    pub fn update_tracks(&self, update: Arc<TrackUpdate>, at_us: i64) {
        {
            let mut robots = self.seen(&update.robot_id, at_us);
            if let Some(entry) = robots.get_mut(&update.robot_id) {
                entry.tracks = Some(update.clone());
            }
        }
        self.live.send(LiveMessage::Track(update));
    }

    /// Stores the robot's latest status and sends it live; returns the one it replaced.
    pub fn update_status(&self, status: Arc<RobotStatus>, at_us: i64) -> Option<Arc<RobotStatus>> {
        let previous = {
            let mut robots = self.seen(&status.robot_id, at_us);
            robots
                .get_mut(&status.robot_id)
                .and_then(|entry| entry.status.replace(status.clone()))
        };
        self.live.send(LiveMessage::Status(status));
        previous
    }

    pub fn update_frame(&self, frame: Arc<Frame>) {
        {
            let robots = self.seen(&frame.meta.robot_id, frame.received_at_us);
            if let Some(entry) = robots.get(&frame.meta.robot_id) {
                entry.frame.send_replace(Some(frame.clone()));
            }
        }
        let _ = self.frames.send(frame.meta.robot_id.clone());
    }

    pub fn publish_event(&self, event: Arc<FleetEvent>) {
        self.live.send(LiveMessage::Event(event));
    }

    /// Counts a refused payload. Returns `Some(count since the last warning)` when a
    /// warning is due (at most one per robot and topic per [`MALFORMED_WARN_INTERVAL`]).
    pub fn count_malformed(
        &self,
        robot_id: Option<&RobotId>,
        topic: Option<Topic>,
        now: Instant,
    ) -> Option<u64> {
        let Some(robot_id) = robot_id else {
            let mut count = self
                .unattributed_malformed
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            *count += 1;
            return (*count == 1 || (*count).is_power_of_two()).then_some(*count);
        };
        let topic = topic.map(Topic::as_str).unwrap_or("unknown").to_owned();
        let mut robots = self.robots();
        let entry = robots
            .entry(robot_id.clone())
            .or_insert_with(|| RobotEntry::new(seatrack_common::time::now_us()));
        *entry.malformed.entry(topic.clone()).or_insert(0) += 1;
        match entry.last_warned.get_mut(&topic) {
            Some((at, pending)) if now.duration_since(*at) < MALFORMED_WARN_INTERVAL => {
                *pending += 1;
                None
            }
            Some((at, pending)) => {
                let count = *pending + 1;
                *at = now;
                *pending = 0;
                Some(count)
            }
            None => {
                entry.last_warned.insert(topic, (now, 0));
                Some(1)
            }
        }
    }

    pub fn unattributed_malformed(&self) -> u64 {
        *self
            .unattributed_malformed
            .lock()
            .unwrap_or_else(|p| p.into_inner())
    }

    pub fn snapshot(&self, robot_id: &RobotId) -> Option<RobotSnapshot> {
        self.robots()
            .get(robot_id)
            .map(|entry| snapshot(robot_id, entry))
    }

    pub fn snapshots(&self) -> Vec<RobotSnapshot> {
        self.robots()
            .iter()
            .map(|(robot_id, entry)| snapshot(robot_id, entry))
            .collect()
    }

    pub fn online_robots(&self) -> Vec<RobotId> {
        self.robots()
            .iter()
            .filter(|(_, entry)| entry.online)
            .map(|(robot_id, _)| robot_id.clone())
            .collect()
    }
}

fn snapshot(robot_id: &RobotId, entry: &RobotEntry) -> RobotSnapshot {
    RobotSnapshot {
        robot_id: robot_id.clone(),
        online: entry.online,
        first_seen_at_us: entry.first_seen_at_us,
        last_seen_at_us: entry.last_seen_at_us,
        mission_id: entry.mission_id.clone(),
        status: entry.status.clone(),
        tracks: entry.tracks.clone(),
        frame: entry
            .frame
            .borrow()
            .as_ref()
            .map(|frame| frame.meta.clone()),
        malformed: entry.malformed.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presence_reports_only_changes() {
        let fleet = Fleet::new();
        let robot_id = RobotId::new("r1").unwrap();
        assert_eq!(
            fleet.set_presence(&robot_id, true, 10),
            PresenceChange::CameOnline
        );
        assert_eq!(
            fleet.set_presence(&robot_id, true, 20),
            PresenceChange::Unchanged
        );
        assert_eq!(
            fleet.set_presence(&robot_id, false, 30),
            PresenceChange::WentOffline
        );
        let snapshot = fleet.snapshot(&robot_id).unwrap();
        assert!(!snapshot.online);
        assert_eq!(
            (snapshot.first_seen_at_us, snapshot.last_seen_at_us),
            (10, 30)
        );
    }

    #[test]
    fn malformed_warnings_are_rate_limited_but_every_payload_counted() {
        let fleet = Fleet::new();
        let robot_id = RobotId::new("r1").unwrap();
        let start = Instant::now();
        assert_eq!(
            fleet.count_malformed(Some(&robot_id), Some(Topic::Tracks), start),
            Some(1)
        );
        for _ in 0..5 {
            assert_eq!(
                fleet.count_malformed(
                    Some(&robot_id),
                    Some(Topic::Tracks),
                    start + Duration::from_secs(1)
                ),
                None
            );
        }
        // Another topic warns on its own.
        assert_eq!(
            fleet.count_malformed(Some(&robot_id), Some(Topic::Status), start),
            Some(1)
        );
        let later = start + MALFORMED_WARN_INTERVAL + Duration::from_secs(1);
        assert_eq!(
            fleet.count_malformed(Some(&robot_id), Some(Topic::Tracks), later),
            Some(6)
        );
        let snapshot = fleet.snapshot(&robot_id).unwrap();
        assert_eq!(snapshot.malformed.get("tracks"), Some(&7));
        assert_eq!(snapshot.malformed.get("status"), Some(&1));
    }

    #[test]
    fn a_stalled_client_holds_the_live_byte_bound_of_the_largest_track_updates() {
        let fleet = Fleet::new();
        let robot_id = RobotId::new("r1").unwrap();
        let mut stalled = fleet.subscribe_live();
        // About the largest a robot can send: 1 MiB of JSON is some 4000 tracks.
        let ids: Vec<u32> = (0..4000).collect();
        let sent = 200u64;
        for seq in 1..=sent {
            let update = crate::testing::track_update(&robot_id, seq, &ids);
            fleet.update_tracks(Arc::new(update), 0);
            let (_, bytes) = fleet.live_held();
            assert!(bytes <= LIVE_BYTES, "{bytes} bytes held");
        }
        let (held, _) = fleet.live_held();
        assert!(held > 1 && (held as u64) < sent, "{held} held");
        assert_eq!(
            stalled.try_recv().unwrap().unwrap_err(),
            Lagged(sent - held as u64)
        );
        let Some(Ok(next)) = stalled.try_recv() else {
            panic!("the oldest held comes next")
        };
        let LiveMessage::Track(update) = &next.message else {
            panic!("a track update")
        };
        assert_eq!(update.seq, sent - held as u64 + 1);
    }
}
