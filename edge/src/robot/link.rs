//! The Pi's side of the MCU link: sequence numbers, heartbeats at 10 Hz, latest-wins
//! drive commands, telemetry, reconnecting when the device goes away, and the link's
//! supervision: its health as one state ([`Health`]) and the reconciliation of the
//! mode in force with the mode the edge wants ([`Wanted`]), re-sent with back-off for
//! as long as they differ.
//!
//! [`PiEndpoint`] is the pure protocol half (bytes in, events out; the closed-loop
//! scenario uses it directly). [`Supervisor`] is the pure supervision half (events and
//! time in, what to send out). [`McuLink`] runs both as a task over a [`Connector`].
//! **Invariant:** on shutdown the link sends `Stop` before it lets go of the device.
//! **Invariant:** no Drive leaves the link unless the health is `connected` and the
//! MCU is known to be in the wanted (moving) mode with no stop latched;
//! [`McuLink::drive`] refuses (and counts) every other one.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, oneshot, watch};
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::mcu::{
    self, Decoded, Decoder, DecoderStats, Drive, FrameError, Message, MessageType, Mode,
    NackReason, Telemetry,
};
use super::transport::{Connector, Transport, TransportError};

/// Something the MCU said.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum McuEvent {
    Ack {
        seq: u16,
        message_type: u8,
    },
    Nack {
        seq: u16,
        message_type: u8,
        reason: NackReason,
    },
    Telemetry(Telemetry),
    Heartbeat {
        uptime_ms: u32,
    },
    /// A frame that failed to decode (counted, skipped).
    Bad(FrameError),
    /// A valid frame the Pi does not expect from an MCU (a command echoed back).
    Unexpected(Message),
}

/// The Pi's protocol state: outgoing sequence numbers and the incoming decoder.
#[derive(Debug, Default)]
pub struct PiEndpoint {
    seq: u16,
    decoder: Decoder,
}

impl PiEndpoint {
    pub fn new() -> PiEndpoint {
        PiEndpoint::default()
    }

    /// Appends `message` as a frame to `out`; returns its sequence number.
    pub fn encode(&mut self, message: &Message, out: &mut Vec<u8>) -> u16 {
        let seq = self.seq;
        self.seq = self.seq.wrapping_add(1);
        mcu::encode(seq, message, out);
        seq
    }

    /// Decodes received bytes into `events`.
    pub fn receive(&mut self, bytes: &[u8], events: &mut Vec<McuEvent>) {
        self.decoder.push(bytes);
        loop {
            let event = match self.decoder.next_frame() {
                Decoded::Incomplete => return,
                Decoded::Bad(error) => McuEvent::Bad(error),
                Decoded::Frame(frame) => match frame.message {
                    Message::Ack { seq, message_type } => McuEvent::Ack { seq, message_type },
                    Message::Nack {
                        seq,
                        message_type,
                        reason,
                    } => McuEvent::Nack {
                        seq,
                        message_type,
                        reason,
                    },
                    Message::Telemetry(t) => McuEvent::Telemetry(t),
                    Message::Heartbeat { uptime_ms } => McuEvent::Heartbeat { uptime_ms },
                    other => McuEvent::Unexpected(other),
                },
            };
            events.push(event);
        }
    }

    pub fn decoder_stats(&self) -> DecoderStats {
        self.decoder.stats()
    }
}

/// Link settings. The defaults are the spec's (`docs/mcu-protocol.md`, "The Pi's
/// timeouts and retries").
#[derive(Debug, Clone, PartialEq)]
pub struct LinkConfig {
    /// Heartbeat period (the spec: 10 Hz).
    pub heartbeat_period: Duration,
    /// How long to wait for the ack of a `SetMode` or `Stop` before resending.
    pub ack_timeout: Duration,
    /// Sends of one request (each with a new `seq`) before the attempt fails.
    pub attempts: u32,
    /// Reconnect back-off, doubling from `reconnect_min` up to `reconnect_max`.
    pub reconnect_min: Duration,
    pub reconnect_max: Duration,
    /// No valid frame from the MCU for this long: the link is `unresponsive` (Drives
    /// stop, one Stop is sent). The MCU sends a valid frame at least every 100 ms.
    pub silence_timeout: Duration,
    /// Silent for this long: the device is closed and opened again (and again, every
    /// `reopen_after`, while the silence lasts).
    pub reopen_after: Duration,
    /// Wait after a failed mode reconciliation attempt, doubling from `retry_min` up
    /// to `retry_max`; attempts go on for as long as the mismatch lasts.
    pub retry_min: Duration,
    pub retry_max: Duration,
}

/// The spec's silence timeout: three Telemetry periods.
pub const DEFAULT_SILENCE_TIMEOUT: Duration = Duration::from_millis(300);

impl Default for LinkConfig {
    fn default() -> LinkConfig {
        LinkConfig {
            heartbeat_period: Duration::from_millis(100),
            ack_timeout: Duration::from_millis(150),
            attempts: 3,
            reconnect_min: Duration::from_millis(100),
            reconnect_max: Duration::from_secs(2),
            silence_timeout: DEFAULT_SILENCE_TIMEOUT,
            reopen_after: Duration::from_secs(2),
            retry_min: Duration::from_millis(250),
            retry_max: Duration::from_secs(2),
        }
    }
}

/// Why a request to the MCU failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum LinkError {
    #[error("the mcu refused the request: {0:?}")]
    Nack(NackReason),
    #[error("the mcu did not acknowledge after {attempts} attempts")]
    NoAck { attempts: u32 },
    #[error("the mcu link is not connected")]
    NotConnected,
    #[error("the mcu is not answering (no valid frame within the silence timeout)")]
    Unresponsive,
    #[error("a later request replaced this one before it was carried out")]
    Superseded,
    #[error("the mcu link has shut down")]
    Closed,
}

/// The MCU link as one state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Health {
    /// No device open (never opened, unplugged, or being reopened).
    #[default]
    Disconnected,
    /// The device is open and nothing has been heard yet (for at most the silence timeout).
    Connecting,
    /// Valid frames arrive; Drives may go out when the wanted mode is in force.
    Connected,
    /// No valid frame for the silence timeout: no Drives, a Stop sent, the device
    /// reopened every `reopen_after` until the MCU answers.
    Unresponsive,
    /// The MCU's uptime went backwards (it restarted): no Drives until the wanted mode
    /// is back in force, then `Connected`.
    Rebooted,
}

impl Health {
    /// The name the status and the logs use.
    pub fn name(self) -> &'static str {
        match self {
            Health::Disconnected => "disconnected",
            Health::Connecting => "connecting",
            Health::Connected => "connected",
            Health::Unresponsive => "unresponsive",
            Health::Rebooted => "rebooted",
        }
    }
}

/// What the edge wants the MCU to be in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Wanted {
    /// Stopped (an operator or safety stop, or shutdown): mode idle, by `Stop`.
    Stopped,
    /// This mode, with no stop latched.
    Mode(Mode),
}

impl Default for Wanted {
    fn default() -> Wanted {
        Wanted::Mode(Mode::Idle)
    }
}

impl Wanted {
    fn message(self) -> Message {
        match self {
            Wanted::Stopped => Message::Stop,
            Wanted::Mode(mode) => Message::SetMode(mode),
        }
    }

    fn message_type(self) -> MessageType {
        self.message().message_type()
    }
}

/// What the link knows of the MCU's state: from the last Telemetry, or from an Ack
/// since (an Ack is sent once the mode is in force, and frames arrive in order).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Known {
    mode: Mode,
    stop_latched: bool,
    watchdog_stopped: bool,
}

impl Known {
    fn of(t: &Telemetry) -> Known {
        Known {
            mode: t.mode_in_force,
            stop_latched: t.stop_latched,
            watchdog_stopped: t.watchdog_stopped,
        }
    }

    /// Whether this is the state `wanted` asks for.
    fn satisfies(self, wanted: Wanted) -> bool {
        match wanted {
            Wanted::Stopped => self.mode == Mode::Idle,
            Wanted::Mode(mode) => self.mode == mode && !self.stop_latched && !self.watchdog_stopped,
        }
    }
}

/// What the link knows, for status reports.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LinkStatus {
    /// A device is open (the transport, whatever the MCU says).
    pub connected: bool,
    pub health: Health,
    pub device: String,
    pub telemetry: Option<Telemetry>,
    pub telemetry_at: Option<Instant>,
    /// When the last valid frame from the MCU arrived.
    pub last_valid_at: Option<Instant>,
    pub wanted: Wanted,
    /// The MCU is known to be in the wanted state (mode, no stop latched).
    pub reconciled: bool,
    /// Drives may go out now (connected, reconciled, a moving mode wanted).
    pub drive_allowed: bool,
    /// Failed `SetMode`/`Stop` attempts (each up to `attempts` sends) since start.
    pub mode_failures: u64,
    /// Why the last attempt failed, until one succeeds.
    pub last_mode_error: Option<LinkError>,
    /// Times the MCU was seen to restart (uptime went backwards).
    pub reboots: u64,
    /// Successful connections after the first.
    pub reconnects: u64,
    /// Times the device was closed and reopened because the MCU was silent.
    pub reopens: u64,
    pub frames_sent: u64,
    pub drives_sent: u64,
    /// Drives refused by the link (unhealthy, or the wanted mode not in force).
    pub drives_refused: u64,
    pub decoder: DecoderStats,
    pub nacks: u64,
}

impl LinkStatus {
    /// The link as `RobotStatus.mcu` reports it to the shore.
    pub fn to_wire(&self) -> seatrack_common::wire::McuStatus {
        use seatrack_common::wire::{LinkState, McuHealth};
        seatrack_common::wire::McuStatus {
            link: if self.connected {
                LinkState::Connected
            } else {
                LinkState::Reconnecting
            },
            mode_in_force: self.telemetry.map(|t| t.mode_in_force.into()),
            in_water: self.telemetry.map(|t| t.in_water),
            faults: self.telemetry.map(|t| t.faults.names()).unwrap_or_default(),
            health: Some(match self.health {
                Health::Disconnected => McuHealth::Disconnected,
                Health::Connecting => McuHealth::Connecting,
                Health::Connected => McuHealth::Connected,
                Health::Unresponsive => McuHealth::Unresponsive,
                Health::Rebooted => McuHealth::Rebooted,
            }),
            mode_wanted: match self.wanted {
                Wanted::Stopped => None,
                Wanted::Mode(mode) => Some(mode.into()),
            },
            reconciled: Some(self.reconciled),
            stop_latched: self.telemetry.map(|t| t.stop_latched),
            watchdog_stopped: self.telemetry.map(|t| t.watchdog_stopped),
            mode_failures: self.mode_failures,
            last_mode_error: self.last_mode_error.map(|e| e.to_string()),
            reboots: self.reboots,
        }
    }
}

type Reply = oneshot::Sender<Result<(), LinkError>>;

struct Request {
    wanted: Wanted,
    /// Send the request even if the MCU is known to be in that state already.
    force: bool,
    reply: Option<Reply>,
}

/// A handle to the running link task.
#[derive(Clone)]
pub struct McuLink {
    requests: mpsc::UnboundedSender<Request>,
    drive: Arc<watch::Sender<Option<Drive>>>,
    status: watch::Receiver<LinkStatus>,
}

impl McuLink {
    /// Starts the link task: connects through `connector` (retrying), then keeps the
    /// MCU's watchdog fed and its mode reconciled until `cancel` fires, when it sends
    /// `Stop` and ends.
    pub fn spawn(
        connector: Arc<dyn Connector>,
        config: LinkConfig,
        cancel: CancellationToken,
    ) -> (McuLink, JoinHandle<()>) {
        let (requests_tx, requests_rx) = mpsc::unbounded_channel();
        let (drive_tx, drive_rx) = watch::channel(None);
        let status = LinkStatus {
            device: connector.device(),
            ..LinkStatus::default()
        };
        let (status_tx, status_rx) = watch::channel(status);
        let task = tokio::spawn(run(
            connector,
            config,
            cancel,
            requests_rx,
            drive_rx,
            status_tx,
        ));
        (
            McuLink {
                requests: requests_tx,
                drive: Arc::new(drive_tx),
                status: status_rx,
            },
            task,
        )
    }

    /// Sets the drive command: latest wins, never waits. The link sends it at once
    /// if the health is `connected` and the wanted moving mode is in force; otherwise
    /// it is refused (and counted in `LinkStatus.drives_refused`), not queued.
    pub fn drive(&self, drive: Drive) {
        self.drive.send_replace(Some(drive));
    }

    /// Tells the link the mode the edge wants, without waiting: the link reconciles
    /// the MCU to it (SetMode, re-sent with back-off while the MCU is in another mode).
    pub fn want_mode(&self, mode: Mode) {
        let _ = self.requests.send(Request {
            wanted: Wanted::Mode(mode),
            force: false,
            reply: None,
        });
    }

    async fn request(&self, wanted: Wanted) -> Result<(), LinkError> {
        let (reply, answer) = oneshot::channel();
        self.requests
            .send(Request {
                wanted,
                force: true,
                reply: Some(reply),
            })
            .map_err(|_| LinkError::Closed)?;
        answer.await.map_err(|_| LinkError::Closed)?
    }

    /// Wants `mode` and waits for the MCU's answer to one attempt (up to `attempts`
    /// sends). On failure the link keeps trying in the background, with back-off.
    pub async fn set_mode(&self, mode: Mode) -> Result<(), LinkError> {
        self.request(Wanted::Mode(mode)).await
    }

    /// Wants the MCU stopped: no more Drives, `Stop` sent at once, waits for its ack.
    pub async fn stop(&self) -> Result<(), LinkError> {
        self.drive.send_replace(None);
        self.request(Wanted::Stopped).await
    }

    pub fn status(&self) -> watch::Receiver<LinkStatus> {
        self.status.clone()
    }
}

/// One `SetMode` or `Stop` being sent until it is answered.
#[derive(Debug)]
struct Attempt {
    target: Wanted,
    /// Every `seq` it was sent with: an ack of any of them answers it.
    seqs: Vec<u16>,
    sends: u32,
    deadline: Instant,
}

/// What the link task should do after [`Supervisor::poll`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    /// The MCU has been silent for `reopen_after`: close the device and open it again.
    Reopen,
}

/// An uptime that wraps (every ~49.7 days) goes from near `u32::MAX` to near zero;
/// within this margin of both ends it is a wrap, not a reboot.
const UPTIME_WRAP_MARGIN_MS: u32 = 60_000;

fn went_backwards(previous_ms: u32, now_ms: u32) -> bool {
    now_ms < previous_ms
        && !(previous_ms > u32::MAX - UPTIME_WRAP_MARGIN_MS && now_ms < UPTIME_WRAP_MARGIN_MS)
}

/// The link's supervision, without I/O: events and time in, frames to send out.
/// One lives for the whole link (across reconnections).
#[derive(Debug)]
pub struct Supervisor {
    config: LinkConfig,
    health: Health,
    /// No valid frame since the MCU fell silent (survives a reopen).
    silent: bool,
    wanted: Wanted,
    force: bool,
    known: Option<Known>,
    attempt: Option<Attempt>,
    waiters: Vec<(Wanted, Reply)>,
    next_attempt_at: Instant,
    backoff: Duration,
    last_uptime_ms: Option<u32>,
    connected_at: Instant,
    last_valid_at: Option<Instant>,
    mode_failures: u64,
    last_mode_error: Option<LinkError>,
    reboots: u64,
}

impl Supervisor {
    pub fn new(config: LinkConfig, now: Instant) -> Supervisor {
        Supervisor {
            backoff: config.retry_min,
            config,
            health: Health::Disconnected,
            silent: false,
            wanted: Wanted::default(),
            force: false,
            known: None,
            attempt: None,
            waiters: Vec::new(),
            next_attempt_at: now,
            last_uptime_ms: None,
            connected_at: now,
            last_valid_at: None,
            mode_failures: 0,
            last_mode_error: None,
            reboots: 0,
        }
    }

    pub fn health(&self) -> Health {
        self.health
    }

    fn set_health(&mut self, health: Health) {
        if health != self.health {
            tracing::info!(
                from = self.health.name(),
                to = health.name(),
                "mcu link health changed"
            );
            self.health = health;
        }
    }

    fn reconciled(&self) -> bool {
        self.known.is_some_and(|k| k.satisfies(self.wanted))
    }

    /// Whether a Drive may go out now.
    pub fn drive_allowed(&self) -> bool {
        self.health == Health::Connected
            && matches!(self.wanted, Wanted::Mode(Mode::Land | Mode::Water))
            && self.reconciled()
    }

    fn retry_now(&mut self, now: Instant) {
        self.next_attempt_at = now;
        self.backoff = self.config.retry_min;
    }

    /// A device was opened. While the MCU is silent it stays `unresponsive`, and a
    /// Stop goes out first (the new handle may reach an MCU the old one did not).
    pub fn on_connect(&mut self, now: Instant, pi: &mut PiEndpoint, out: &mut Vec<u8>) {
        self.connected_at = now;
        self.last_valid_at = None;
        self.known = None;
        self.attempt = None;
        self.retry_now(now);
        if self.silent {
            pi.encode(&Message::Stop, out);
            self.set_health(Health::Unresponsive);
        } else {
            self.set_health(Health::Connecting);
        }
    }

    /// The device went away: requests waiting for an answer get `NotConnected`.
    pub fn on_disconnect(&mut self) {
        self.known = None;
        self.attempt = None;
        self.refuse_waiters(LinkError::NotConnected);
        self.set_health(Health::Disconnected);
    }

    fn refuse_waiters(&mut self, error: LinkError) {
        for (_, reply) in self.waiters.drain(..) {
            let _ = reply.send(Err(error));
        }
    }

    /// The edge wants `wanted` (`force`: send it even if already in force); `reply`
    /// hears the result of the next attempt at it.
    fn want(&mut self, wanted: Wanted, force: bool, reply: Option<Reply>, now: Instant) {
        if wanted != self.wanted {
            tracing::info!(?wanted, "mcu link wants a new state");
            self.wanted = wanted;
            self.retry_now(now);
            // An attempt at something no longer wanted is dropped (a Stop must not
            // wait behind a SetMode); a late answer to it is ignored.
            if self.attempt.as_ref().is_some_and(|a| a.target != wanted) {
                self.attempt = None;
            }
            for (target, reply) in std::mem::take(&mut self.waiters) {
                if target == wanted {
                    self.waiters.push((target, reply));
                } else {
                    let _ = reply.send(Err(LinkError::Superseded));
                }
            }
        }
        if force {
            self.force = true;
            self.retry_now(now);
        }
        let Some(reply) = reply else { return };
        match self.health {
            Health::Disconnected => {
                let _ = reply.send(Err(LinkError::NotConnected));
            }
            Health::Unresponsive => {
                let _ = reply.send(Err(LinkError::Unresponsive));
            }
            _ if !self.force && self.reconciled() => {
                let _ = reply.send(Ok(()));
            }
            _ => self.waiters.push((wanted, reply)),
        }
    }

    fn check_uptime(&mut self, uptime_ms: u32, now: Instant) -> bool {
        let rebooted = self
            .last_uptime_ms
            .is_some_and(|previous| went_backwards(previous, uptime_ms));
        if rebooted {
            self.reboots += 1;
            tracing::warn!(
                previous_uptime_ms = self.last_uptime_ms,
                uptime_ms,
                reboots = self.reboots,
                "mcu rebooted; no drives until the wanted mode is back in force"
            );
            self.set_health(Health::Rebooted);
            self.retry_now(now);
        }
        self.last_uptime_ms = Some(uptime_ms);
        rebooted
    }

    /// Something the MCU said, at `now`.
    pub fn on_event(&mut self, event: &McuEvent, now: Instant) {
        if matches!(event, McuEvent::Bad(_)) {
            return; // corrupt bytes are not a sign of life
        }
        self.last_valid_at = Some(now);
        if self.silent || matches!(self.health, Health::Connecting | Health::Unresponsive) {
            if self.silent {
                tracing::info!("mcu answering again");
            }
            self.silent = false;
            self.set_health(Health::Connected);
            self.retry_now(now);
        }
        match *event {
            McuEvent::Telemetry(t) => {
                let rebooted = self.check_uptime(t.uptime_ms, now);
                let before = self.known;
                self.known = Some(Known::of(&t));
                if t.watchdog_stopped && before.is_some_and(|k| !k.watchdog_stopped) && !rebooted {
                    tracing::warn!("mcu reports its watchdog stopped the actuators");
                }
            }
            McuEvent::Heartbeat { uptime_ms } => {
                if self.check_uptime(uptime_ms, now) {
                    // The spec's boot state, until Telemetry says more.
                    self.known = Some(Known {
                        mode: Mode::Idle,
                        stop_latched: false,
                        watchdog_stopped: false,
                    });
                }
            }
            McuEvent::Ack { seq, message_type } => {
                if let Some(attempt) = self.attempt.as_ref()
                    && attempt.seqs.contains(&seq)
                    && message_type == attempt.target.message_type() as u8
                {
                    let target = attempt.target;
                    self.attempt = None;
                    self.known = Some(match target {
                        Wanted::Stopped => Known {
                            mode: Mode::Idle,
                            stop_latched: true,
                            watchdog_stopped: self.known.is_some_and(|k| k.watchdog_stopped),
                        },
                        Wanted::Mode(mode) => Known {
                            mode,
                            stop_latched: false,
                            watchdog_stopped: false,
                        },
                    });
                    self.last_mode_error = None;
                    self.backoff = self.config.retry_min;
                    tracing::info!(?target, seq, "mcu acknowledged");
                    self.answer(target, Ok(()));
                }
            }
            McuEvent::Nack { seq, reason, .. } => {
                if self.attempt.as_ref().is_some_and(|a| a.seqs.contains(&seq)) {
                    self.fail(LinkError::Nack(reason), now);
                }
            }
            McuEvent::Bad(_) | McuEvent::Unexpected(_) => {}
        }
    }

    fn answer(&mut self, target: Wanted, result: Result<(), LinkError>) {
        for (wanted, reply) in std::mem::take(&mut self.waiters) {
            if wanted == target {
                let _ = reply.send(result);
            } else {
                self.waiters.push((wanted, reply));
            }
        }
    }

    fn fail(&mut self, error: LinkError, now: Instant) {
        let Some(attempt) = self.attempt.take() else {
            return;
        };
        self.mode_failures += 1;
        // The first failure of a run is worth a warning; the retries are counted.
        let first = self.last_mode_error.is_none();
        self.last_mode_error = Some(error);
        self.next_attempt_at = now + self.backoff;
        let retry_in_ms = self.backoff.as_millis() as u64;
        let target_state = attempt.target;
        if first {
            tracing::warn!(?target_state, %error, failures = self.mode_failures, retry_in_ms, "mcu did not take the wanted state; retrying with back-off");
        } else {
            tracing::debug!(?target_state, %error, failures = self.mode_failures, retry_in_ms, "mcu still refuses the wanted state");
        }
        self.backoff = (self.backoff * 2).min(self.config.retry_max);
        self.answer(attempt.target, Err(error));
    }

    fn silence_base(&self) -> Instant {
        self.last_valid_at.unwrap_or(self.connected_at)
    }

    /// Runs the timers at `now`: resends and failures of the attempt in flight,
    /// silence and reopening, starting a new attempt. Frames to send go to `out`.
    pub fn poll(&mut self, now: Instant, pi: &mut PiEndpoint, out: &mut Vec<u8>) -> Flow {
        if self.health == Health::Disconnected {
            return Flow::Continue;
        }
        if let Some(attempt) = self.attempt.as_mut()
            && now >= attempt.deadline
        {
            if attempt.sends < self.config.attempts {
                let seq = pi.encode(&attempt.target.message(), out);
                attempt.seqs.push(seq);
                attempt.sends += 1;
                attempt.deadline = now + self.config.ack_timeout;
            } else {
                let attempts = attempt.sends;
                self.fail(LinkError::NoAck { attempts }, now);
            }
        }
        let silent_for = now.saturating_duration_since(self.silence_base());
        if self.health != Health::Unresponsive && silent_for >= self.config.silence_timeout {
            tracing::warn!(
                silent_ms = silent_for.as_millis() as u64,
                "mcu silent: no drives, stop sent"
            );
            self.silent = true;
            self.known = None;
            self.refuse_waiters(LinkError::Unresponsive);
            pi.encode(&Message::Stop, out);
            self.set_health(Health::Unresponsive);
        }
        if self.health == Health::Unresponsive {
            return if silent_for >= self.config.reopen_after {
                Flow::Reopen
            } else {
                Flow::Continue
            };
        }
        if self.health == Health::Rebooted && self.reconciled() {
            self.set_health(Health::Connected);
        }
        if self.attempt.is_none()
            && (self.force || !self.reconciled())
            && now >= self.next_attempt_at
        {
            let target = self.wanted;
            let seq = pi.encode(&target.message(), out);
            self.force = false;
            self.attempt = Some(Attempt {
                target,
                seqs: vec![seq],
                sends: 1,
                deadline: now + self.config.ack_timeout,
            });
        }
        Flow::Continue
    }

    /// When [`Supervisor::poll`] next has something to do (`None`: nothing timed).
    pub fn next_deadline(&self) -> Option<Instant> {
        if self.health == Health::Disconnected {
            return None;
        }
        let base = self.silence_base();
        let mut next = if self.health == Health::Unresponsive {
            base + self.config.reopen_after
        } else {
            base + self.config.silence_timeout
        };
        if let Some(attempt) = &self.attempt {
            next = next.min(attempt.deadline);
        } else if self.health != Health::Unresponsive && (self.force || !self.reconciled()) {
            next = next.min(self.next_attempt_at);
        }
        Some(next)
    }

    /// Folds the supervision into `status`.
    fn report(&self, status: &mut LinkStatus) {
        status.health = self.health;
        status.last_valid_at = self.last_valid_at;
        status.wanted = self.wanted;
        status.reconciled = self.reconciled();
        status.drive_allowed = self.drive_allowed();
        status.mode_failures = self.mode_failures;
        status.last_mode_error = self.last_mode_error;
        status.reboots = self.reboots;
    }
}

async fn connect(
    connector: &dyn Connector,
    config: &LinkConfig,
    cancel: &CancellationToken,
    requests: &mut mpsc::UnboundedReceiver<Request>,
    supervisor: &mut Supervisor,
) -> Option<Box<dyn Transport>> {
    let mut backoff = config.reconnect_min;
    loop {
        // Requests that arrive while there is no device are refused at once (their
        // wanted state is kept for when it comes back).
        let mut retry_at = None;
        {
            let opening = connector.connect();
            tokio::pin!(opening);
            while retry_at.is_none() {
                tokio::select! {
                    biased;
                    () = cancel.cancelled() => return None,
                    opened = &mut opening => match opened {
                        Ok(transport) => return Some(transport),
                        Err(error) => {
                            tracing::warn!(%error, retry_in_ms = backoff.as_millis() as u64, "mcu link cannot connect");
                            retry_at = Some(Instant::now() + backoff);
                        }
                    },
                    Some(request) = requests.recv() => {
                        supervisor.want(request.wanted, request.force, request.reply, Instant::now());
                    }
                }
            }
        }
        let retry_at = retry_at.unwrap_or_else(Instant::now);
        backoff = (backoff * 2).min(config.reconnect_max);
        loop {
            tokio::select! {
                () = cancel.cancelled() => return None,
                () = tokio::time::sleep_until(retry_at) => break,
                Some(request) = requests.recv() => {
                    supervisor.want(request.wanted, request.force, request.reply, Instant::now());
                }
            }
        }
    }
}

/// Why a connection ended.
#[derive(Debug, thiserror::Error)]
enum Ended {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("the mcu was silent for {silent_ms} ms; reopening the device")]
    Silent { silent_ms: u64 },
}

async fn run(
    connector: Arc<dyn Connector>,
    config: LinkConfig,
    cancel: CancellationToken,
    mut requests: mpsc::UnboundedReceiver<Request>,
    mut drive: watch::Receiver<Option<Drive>>,
    status: watch::Sender<LinkStatus>,
) {
    let mut supervisor = Supervisor::new(config.clone(), Instant::now());
    let mut connections = 0u64;
    let mut reopens = 0u64;
    while let Some(transport) = connect(
        connector.as_ref(),
        &config,
        &cancel,
        &mut requests,
        &mut supervisor,
    )
    .await
    {
        connections += 1;
        let device = transport.device().to_string();
        tracing::info!(device, "mcu link connected");
        status.send_modify(|s| {
            s.connected = true;
            s.device = device.clone();
            s.reconnects = connections - 1;
        });
        let ended = serve(
            transport,
            &config,
            &cancel,
            &mut requests,
            &mut drive,
            &status,
            &mut supervisor,
        )
        .await;
        let silent = matches!(ended, Err(Ended::Silent { .. }));
        reopens += u64::from(silent);
        if silent {
            // Still unresponsive while the device is reopened.
            supervisor.refuse_waiters(LinkError::Unresponsive);
        } else {
            supervisor.on_disconnect();
        }
        status.send_modify(|s| {
            s.connected = false;
            s.reopens = reopens;
            supervisor.report(s);
        });
        match ended {
            Ok(()) => return,
            Err(error @ Ended::Silent { .. }) => tracing::warn!(%error, device),
            Err(error) => tracing::warn!(%error, device, "mcu link lost, reconnecting"),
        }
    }
    supervisor.on_disconnect();
}

/// Runs one connection until it fails or the MCU stays silent (`Err`), or the link
/// is cancelled (`Ok`, after `Stop`).
async fn serve(
    mut transport: Box<dyn Transport>,
    config: &LinkConfig,
    cancel: &CancellationToken,
    requests: &mut mpsc::UnboundedReceiver<Request>,
    drive: &mut watch::Receiver<Option<Drive>>,
    status: &watch::Sender<LinkStatus>,
    supervisor: &mut Supervisor,
) -> Result<(), Ended> {
    let mut pi = PiEndpoint::new();
    let mut out = Vec::with_capacity(256);
    let mut events = Vec::new();
    let mut buf = [0u8; 256];
    let mut heartbeat = tokio::time::interval(config.heartbeat_period);
    heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let started = Instant::now();
    // A leading delimiter ends whatever partial frame the MCU had buffered.
    out.push(mcu::DELIMITER);
    supervisor.on_connect(started, &mut pi, &mut out);
    // A drive set before this connection is stale: only new ones go out.
    let _ = drive.borrow_and_update();
    let (mut drives, mut refused) = {
        let s = status.borrow();
        (s.drives_sent, s.drives_refused)
    };
    let result = loop {
        let deadline = supervisor.next_deadline();
        let mut nacks = 0;
        let mut telemetry = None;
        tokio::select! {
            biased;
            () = cancel.cancelled() => break Ok(()),
            Some(request) = requests.recv() => {
                supervisor.want(request.wanted, request.force, request.reply, Instant::now());
            }
            Ok(()) = drive.changed() => {
                if let Some(command) = *drive.borrow_and_update() {
                    if supervisor.drive_allowed() {
                        pi.encode(&Message::Drive(command), &mut out);
                        drives += 1;
                    } else {
                        refused += 1;
                        tracing::trace!(health = supervisor.health().name(), "drive refused");
                    }
                }
            }
            received = transport.recv(&mut buf) => match received {
                Ok(n) => pi.receive(&buf[..n], &mut events),
                Err(error) => break Err(error.into()),
            },
            _ = heartbeat.tick() => {
                let uptime_ms = started.elapsed().as_millis() as u32;
                pi.encode(&Message::Heartbeat { uptime_ms }, &mut out);
            }
            () = async { match deadline { Some(at) => tokio::time::sleep_until(at).await, None => std::future::pending().await } } => {}
        }
        let now = Instant::now();
        for event in events.drain(..) {
            supervisor.on_event(&event, now);
            match event {
                McuEvent::Nack {
                    seq,
                    message_type,
                    reason,
                } => {
                    nacks += 1;
                    tracing::warn!(seq, message_type, ?reason, "mcu refused a frame");
                }
                McuEvent::Telemetry(t) => telemetry = Some(t),
                McuEvent::Ack { .. } | McuEvent::Heartbeat { .. } => {}
                McuEvent::Bad(error) => tracing::debug!(%error, "corrupt frame from the mcu"),
                McuEvent::Unexpected(message) => {
                    tracing::debug!(?message, "unexpected message from the mcu")
                }
            }
        }
        let flow = supervisor.poll(now, &mut pi, &mut out);
        if !out.is_empty()
            && let Err(error) = transport.send(&out).await
        {
            out.clear();
            break Err(error.into());
        }
        let sent = count_frames(&out);
        out.clear();
        status.send_if_modified(|s| {
            let before = s.clone();
            s.frames_sent += sent;
            s.drives_sent = drives;
            s.drives_refused = refused;
            s.nacks += nacks;
            s.decoder = pi.decoder_stats();
            if let Some(t) = telemetry {
                s.telemetry = Some(t);
                s.telemetry_at = Some(now);
            }
            supervisor.report(s);
            before != *s
        });
        if flow == Flow::Reopen {
            let silent_ms = now
                .saturating_duration_since(supervisor.silence_base())
                .as_millis() as u64;
            break Err(Ended::Silent { silent_ms });
        }
    };
    if result.is_ok() {
        // Shutting down: tell the MCU to stop before letting go.
        let mut stop = vec![mcu::DELIMITER];
        let seq = pi.encode(&Message::Stop, &mut stop);
        match tokio::time::timeout(config.ack_timeout, transport.send(&stop)).await {
            Ok(Ok(())) => tracing::info!(seq, "mcu link sent stop on shutdown"),
            Ok(Err(error)) => tracing::warn!(%error, "mcu link could not send stop on shutdown"),
            Err(_) => tracing::warn!("mcu link timed out sending stop on shutdown"),
        }
    }
    result
}

fn count_frames(bytes: &[u8]) -> u64 {
    // Frames end with the delimiter; a lone leading delimiter is not a frame.
    let mut count = 0u64;
    let mut run = 0usize;
    for &b in bytes {
        if b == mcu::DELIMITER {
            if run > 0 {
                count += 1;
            }
            run = 0;
        } else {
            run += 1;
        }
    }
    count
}

#[cfg(test)]
mod tests;
