//! The link's supervision without I/O ([`Supervisor`]): its health as one state
//! ([`Health`]) and the reconciliation of the MCU's mode with the one the edge wants
//! ([`Wanted`]): `SetMode` or `Stop` attempts, retried with back-off for as long as
//! they differ, each failure counted. Events and time in, frames to send out.

use std::time::Duration;

use tokio::time::Instant;

use super::{McuEvent, McuLinkConfig, McuLinkError, McuLinkStatus, PiEndpoint, Reply};
use crate::robot::mcu::{Message, MessageType, Mode, Telemetry};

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

pub(super) fn went_backwards(previous_ms: u32, now_ms: u32) -> bool {
    now_ms < previous_ms
        && !(previous_ms > u32::MAX - UPTIME_WRAP_MARGIN_MS && now_ms < UPTIME_WRAP_MARGIN_MS)
}

/// The link's supervision, without I/O: events and time in, frames to send out.
/// One lives for the whole link (across reconnections).
#[derive(Debug)]
pub struct Supervisor {
    config: McuLinkConfig,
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
    pub(super) mode_failures: u64,
    pub(super) last_mode_error: Option<McuLinkError>,
    reboots: u64,
}

impl Supervisor {
    pub fn new(config: McuLinkConfig, now: Instant) -> Supervisor {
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
        self.refuse_waiters(McuLinkError::NotConnected);
        self.set_health(Health::Disconnected);
    }

    pub(super) fn refuse_waiters(&mut self, error: McuLinkError) {
        for (_, reply) in self.waiters.drain(..) {
            let _ = reply.send(Err(error));
        }
    }

    /// The edge wants `wanted` (`force`: send it even if already in force); `reply`
    /// hears the result of the next attempt at it.
    pub(super) fn want(&mut self, wanted: Wanted, force: bool, reply: Option<Reply>, now: Instant) {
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
                    let _ = reply.send(Err(McuLinkError::Superseded));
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
                let _ = reply.send(Err(McuLinkError::NotConnected));
            }
            Health::Unresponsive => {
                let _ = reply.send(Err(McuLinkError::Unresponsive));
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
            McuEvent::Received(Message::Telemetry(t)) => {
                let rebooted = self.check_uptime(t.uptime_ms, now);
                let before = self.known;
                self.known = Some(Known::of(&t));
                if t.watchdog_stopped && before.is_some_and(|k| !k.watchdog_stopped) && !rebooted {
                    tracing::warn!("mcu reports its watchdog stopped the actuators");
                }
            }
            McuEvent::Received(Message::Heartbeat { uptime_ms }) => {
                if self.check_uptime(uptime_ms, now) {
                    // The spec's boot state, until Telemetry says more.
                    self.known = Some(Known {
                        mode: Mode::Idle,
                        stop_latched: false,
                        watchdog_stopped: false,
                    });
                }
            }
            McuEvent::Received(Message::Ack { seq, message_type }) => {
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
            McuEvent::Received(Message::Nack { seq, reason, .. }) => {
                if self.attempt.as_ref().is_some_and(|a| a.seqs.contains(&seq)) {
                    self.fail(McuLinkError::Nack(reason), now);
                }
            }
            // Drive, SetMode and Stop come as `Unexpected`, never `Received`.
            McuEvent::Received(_) | McuEvent::Bad(_) | McuEvent::Unexpected(_) => {}
        }
    }

    fn answer(&mut self, target: Wanted, result: Result<(), McuLinkError>) {
        for (wanted, reply) in std::mem::take(&mut self.waiters) {
            if wanted == target {
                let _ = reply.send(result);
            } else {
                self.waiters.push((wanted, reply));
            }
        }
    }

    fn fail(&mut self, error: McuLinkError, now: Instant) {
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

    pub(super) fn silence_base(&self) -> Instant {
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
                self.fail(McuLinkError::NoAck { attempts }, now);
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
            self.refuse_waiters(McuLinkError::Unresponsive);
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
    pub(super) fn report(&self, status: &mut McuLinkStatus) {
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
