//! The shore's Prometheus metrics: ingest rates, malformed payloads, latency
//! histograms from capture timestamps, websocket clients and dropped frames, fleet-log
//! write latency, commands. Served as text at `/metrics`.

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;

/// Label set: `(name, value)` pairs.
pub type Labels = Vec<(&'static str, String)>;

fn latency_buckets() -> impl Iterator<Item = f64> {
    // 0.5 ms .. ~4 s, doubling.
    prometheus_client::metrics::histogram::exponential_buckets(0.0005, 2.0, 14)
}

fn latency_histogram() -> Histogram {
    Histogram::new(latency_buckets())
}

/// Every metric the shore exports.
pub struct Metrics {
    registry: Registry,
    /// Messages accepted, by topic.
    pub ingest_messages: Family<Labels, Counter>,
    /// Messages dropped because ingest's queue was full, by topic (`unknown` for a key
    /// that names none): zenoh's receive threads never wait for ingest.
    pub ingest_dropped: Family<Labels, Counter>,
    /// Payloads refused, by robot and topic.
    pub malformed: Family<Labels, Counter>,
    /// Capture (edge clock) to the shore decoding the message, seconds, by topic.
    pub capture_to_ingest: Family<Labels, Histogram, fn() -> Histogram>,
    /// Capture to the message being handed to a websocket client, seconds.
    pub capture_to_websocket: Histogram,
    pub websocket_clients: Gauge,
    /// Frames replaced in a client's latest-only slot before it could send them.
    pub websocket_frames_dropped: Counter,
    /// Clients that fell behind on tracks/events and were resynchronised.
    pub websocket_resyncs: Counter,
    /// Clients closed for taking longer than `api::ws::SEND_TIMEOUT` over a message.
    pub websocket_send_timeouts: Counter,
    /// Clients closed for sending nothing, not even a pong, for `api::ws::SILENT_FOR`.
    pub websocket_silent: Counter,
    /// Time of one fleet-log batch write, seconds.
    pub db_write_seconds: Histogram,
    pub track_rows_inserted: Counter,
    /// Track rows already stored with the same content (live and backfill overlap),
    /// skipped; other content under a stored seq is `zenoh_refused{reason="seq_conflict"}`.
    pub track_rows_duplicate: Counter,
    /// Track updates the writer could not keep (queue full or write failed).
    pub track_rows_lost: Counter,
    /// Messages (or backfill runs) whose handling panicked, by `task`: caught, and
    /// the task went on with the next. Any count here is a shore bug to report.
    pub ingest_panics: Family<Labels, Counter>,
    /// Journal entries read by backfill.
    pub backfill_entries: Counter,
    /// Count probes of a backfill run, by `result`: `complete` (the range was proven
    /// stored and skipped), `gap` (it was not: read in full), `unsupported` (the edge
    /// refused the count query or its reply was unreadable), `unanswered` (no reply in
    /// time).
    pub backfill_probes: Family<Labels, Counter>,
    /// Commands by outcome (`accepted`, `rejected`, `timeout`, `forbidden`, `rate_limited`).
    pub commands: Family<Labels, Counter>,
    /// HTTP requests refused with a 4xx, by `reason` (the error body's `code`:
    /// `bad_request`, `payload_too_large`, `unauthorized`, ...).
    pub http_rejected: Family<Labels, Counter>,
    /// Websocket client messages refused, by `reason` (`json`: not a message of the
    /// protocol, `robot_id`: a bad robot id, `binary`: a binary message, `too_large`:
    /// over 64 KiB, which also closes the socket, `subscriptions`: over 256 robots).
    pub websocket_malformed: Family<Labels, Counter>,
    /// Zenoh messages refused before any state or storage saw them, by `reason`
    /// (`unknown_robot`: not an enrolled robot; `seq_conflict`: a seq already stored
    /// with other content; `unmatched_ack`: an ack no command of this robot waits
    /// for; zenoh's own, see `crate::zenoh_refusals`: `tls_handshake`, a TLS
    /// handshake refused, and `access_control`, a message its access control dropped).
    /// No robot label: made-up robot ids cannot grow the series.
    pub zenoh_refused: Family<Labels, Counter>,
    /// Login attempts by `result`: `ok`, `wrong_credentials`, or refused before any
    /// check: `address` (too many failures from it), `account` (too many waiting for
    /// a backing-off account), `busy` (the hashing pool stayed full).
    pub logins: Family<Labels, Counter>,
    /// Each robot's MCU link health from its last status: 1 for the `state` it is in,
    /// 0 for the others.
    pub mcu_health: Family<Labels, Gauge>,
    /// Each robot's failed MCU mode attempts and MCU restarts, as its edge counts them
    /// since it started (from the last status).
    pub mcu_mode_failures: Family<Labels, Gauge>,
    pub mcu_reboots: Family<Labels, Gauge>,
}

/// The states `seatrack_shore_mcu_health` has a series for (`unknown`: an older edge).
pub const MCU_HEALTH_STATES: [&str; 6] = [
    "connected",
    "connecting",
    "unresponsive",
    "rebooted",
    "disconnected",
    "unknown",
];

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}

impl Metrics {
    pub fn new() -> Metrics {
        let mut registry = Registry::with_prefix("seatrack_shore");
        let metrics = Metrics {
            ingest_messages: Family::default(),
            ingest_dropped: Family::default(),
            malformed: Family::default(),
            capture_to_ingest: Family::new_with_constructor(latency_histogram as fn() -> Histogram),
            capture_to_websocket: latency_histogram(),
            websocket_clients: Gauge::default(),
            websocket_frames_dropped: Counter::default(),
            websocket_resyncs: Counter::default(),
            websocket_send_timeouts: Counter::default(),
            websocket_silent: Counter::default(),
            db_write_seconds: latency_histogram(),
            track_rows_inserted: Counter::default(),
            track_rows_duplicate: Counter::default(),
            track_rows_lost: Counter::default(),
            ingest_panics: Family::default(),
            backfill_entries: Counter::default(),
            backfill_probes: Family::default(),
            commands: Family::default(),
            http_rejected: Family::default(),
            websocket_malformed: Family::default(),
            zenoh_refused: Family::default(),
            logins: Family::default(),
            mcu_health: Family::default(),
            mcu_mode_failures: Family::default(),
            mcu_reboots: Family::default(),
            registry: Registry::default(),
        };
        registry.register(
            "ingest_messages",
            "Zenoh messages accepted, by topic",
            metrics.ingest_messages.clone(),
        );
        registry.register(
            "ingest_dropped",
            "Zenoh messages dropped with ingest's queue full, by topic",
            metrics.ingest_dropped.clone(),
        );
        registry.register(
            "malformed_payloads",
            "Zenoh payloads refused, by robot and topic",
            metrics.malformed.clone(),
        );
        registry.register(
            "capture_to_ingest_seconds",
            "Capture timestamp (edge clock) to shore ingest",
            metrics.capture_to_ingest.clone(),
        );
        registry.register(
            "capture_to_websocket_seconds",
            "Capture timestamp (edge clock) to websocket send",
            metrics.capture_to_websocket.clone(),
        );
        registry.register(
            "websocket_clients",
            "Connected websocket clients",
            metrics.websocket_clients.clone(),
        );
        registry.register(
            "websocket_frames_dropped",
            "Frames superseded in a client's latest-only slot",
            metrics.websocket_frames_dropped.clone(),
        );
        registry.register(
            "websocket_resyncs",
            "Websocket clients told they fell behind and resynchronised",
            metrics.websocket_resyncs.clone(),
        );
        registry.register(
            "websocket_send_timeouts",
            "Websocket clients closed for taking too long over a message",
            metrics.websocket_send_timeouts.clone(),
        );
        registry.register(
            "websocket_silent",
            "Websocket clients closed for sending nothing, not even a pong",
            metrics.websocket_silent.clone(),
        );
        registry.register(
            "db_write_seconds",
            "Fleet-log batch write time",
            metrics.db_write_seconds.clone(),
        );
        registry.register(
            "track_rows_inserted",
            "Track rows written to the fleet log",
            metrics.track_rows_inserted.clone(),
        );
        registry.register(
            "track_rows_duplicate",
            "Track rows already in the fleet log",
            metrics.track_rows_duplicate.clone(),
        );
        registry.register(
            "track_rows_lost",
            "Track rows the writer could not store",
            metrics.track_rows_lost.clone(),
        );
        registry.register(
            "ingest_panics",
            "Ingest work that panicked, caught (a shore bug), by task",
            metrics.ingest_panics.clone(),
        );
        registry.register(
            "backfill_entries",
            "Edge journal entries read by backfill",
            metrics.backfill_entries.clone(),
        );
        registry.register(
            "backfill_probes",
            "Backfill count probes of an edge journal, by result",
            metrics.backfill_probes.clone(),
        );
        registry.register(
            "commands",
            "Operator commands by outcome",
            metrics.commands.clone(),
        );
        registry.register(
            "http_rejected",
            "HTTP requests refused with a client error, by reason (the error code)",
            metrics.http_rejected.clone(),
        );
        registry.register(
            "websocket_malformed",
            "Websocket client messages refused, by reason",
            metrics.websocket_malformed.clone(),
        );
        registry.register("logins", "Login attempts by result", metrics.logins.clone());
        registry.register(
            "zenoh_refused",
            "Zenoh messages refused before ingest, by reason",
            metrics.zenoh_refused.clone(),
        );
        registry.register(
            "mcu_health",
            "Each robot's MCU link health from its last status (1 for the state it is in)",
            metrics.mcu_health.clone(),
        );
        registry.register(
            "mcu_mode_failures",
            "Failed MCU mode attempts, as the robot's edge counts them since it started",
            metrics.mcu_mode_failures.clone(),
        );
        registry.register(
            "mcu_reboots",
            "MCU restarts the robot's edge has seen since it started",
            metrics.mcu_reboots.clone(),
        );
        Metrics {
            registry,
            ..metrics
        }
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let mut text = String::new();
        // Writing into a String cannot fail.
        let _ = encode(&mut text, &self.registry);
        text
    }

    pub fn count_login(&self, result: &str) {
        self.logins
            .get_or_create(&vec![("result", result.to_owned())])
            .inc();
    }

    pub fn count_zenoh_refused(&self, reason: &str) {
        self.count_zenoh_refused_by(reason, 1);
    }

    /// Adds `count` refusals (0 still makes the series appear).
    pub fn count_zenoh_refused_by(&self, reason: &str, count: u64) {
        self.zenoh_refused
            .get_or_create(&vec![("reason", reason.to_owned())])
            .inc_by(count);
    }

    pub fn count_command(&self, outcome: &str) {
        self.commands
            .get_or_create(&vec![("outcome", outcome.to_owned())])
            .inc();
    }

    pub fn count_backfill_probe(&self, result: &str) {
        self.backfill_probes
            .get_or_create(&vec![("result", result.to_owned())])
            .inc();
    }

    pub fn count_http_rejected(&self, reason: &str) {
        self.http_rejected
            .get_or_create(&vec![("reason", reason.to_owned())])
            .inc();
    }

    /// Sets the per-robot MCU gauges from a status.
    pub fn observe_mcu(
        &self,
        robot_id: &seatrack_common::keys::RobotId,
        mcu: &seatrack_common::wire::McuStatus,
    ) {
        use seatrack_common::wire::McuHealth;
        let state = mcu.health.map_or("unknown", McuHealth::name);
        let robot = robot_id.to_string();
        for name in MCU_HEALTH_STATES {
            self.mcu_health
                .get_or_create(&vec![
                    ("robot_id", robot.clone()),
                    ("state", name.to_owned()),
                ])
                .set(i64::from(name == state));
        }
        let robot_label = vec![("robot_id", robot)];
        self.mcu_mode_failures
            .get_or_create(&robot_label)
            .set(i64::try_from(mcu.mode_failures).unwrap_or(i64::MAX));
        self.mcu_reboots
            .get_or_create(&robot_label)
            .set(i64::try_from(mcu.reboots).unwrap_or(i64::MAX));
    }

    pub fn count_websocket_malformed(&self, reason: &str) {
        self.websocket_malformed
            .get_or_create(&vec![("reason", reason.to_owned())])
            .inc();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn render_names_every_family() {
        let metrics = Metrics::new();
        metrics.count_command("accepted");
        metrics
            .ingest_messages
            .get_or_create(&vec![("topic", "tracks".into())])
            .inc();
        metrics
            .capture_to_ingest
            .get_or_create(&vec![("topic", "tracks".into())])
            .observe(0.002);
        metrics.count_http_rejected("bad_request");
        metrics.count_websocket_malformed("json");
        metrics.count_backfill_probe("complete");
        let mcu: seatrack_common::wire::McuStatus = serde_json::from_value(serde_json::json!({
            "link": "connected", "mode_in_force": "idle", "in_water": false, "faults": [],
            "health": "unresponsive", "mode_failures": 4, "reboots": 1
        }))
        .expect("an mcu status");
        let robot = seatrack_common::keys::RobotId::new("sphere-01").expect("robot id");
        metrics.observe_mcu(&robot, &mcu);
        let text = metrics.render();
        for name in [
            "seatrack_shore_http_rejected_total{reason=\"bad_request\"} 1",
            "seatrack_shore_websocket_malformed_total{reason=\"json\"} 1",
            "seatrack_shore_ingest_messages_total{topic=\"tracks\"} 1",
            "seatrack_shore_commands_total{outcome=\"accepted\"} 1",
            "seatrack_shore_capture_to_ingest_seconds_count{topic=\"tracks\"} 1",
            "seatrack_shore_websocket_clients 0",
            "seatrack_shore_backfill_probes_total{result=\"complete\"} 1",
            "seatrack_shore_db_write_seconds_bucket",
            "seatrack_shore_mcu_health{robot_id=\"sphere-01\",state=\"unresponsive\"} 1",
            "seatrack_shore_mcu_health{robot_id=\"sphere-01\",state=\"connected\"} 0",
            "seatrack_shore_mcu_mode_failures{robot_id=\"sphere-01\"} 4",
            "seatrack_shore_mcu_reboots{robot_id=\"sphere-01\"} 1",
        ] {
            assert!(text.contains(name), "{name} missing from\n{text}");
        }
    }
}
