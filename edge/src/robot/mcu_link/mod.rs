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
    self, Decoded, Decoder, DecoderStats, Drive, FrameError, Message, Mode, NackReason, Telemetry,
};
use super::transport::Connector;

mod supervisor;
mod task;

pub use supervisor::{Flow, Health, Supervisor, Wanted};

/// Something the MCU said.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum McuEvent {
    /// A valid frame of a type the MCU sends ([`mcu::MessageType::sent_by_mcu`]:
    /// `Ack`, `Nack`, `Telemetry`, `Heartbeat`).
    Received(Message),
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
                Decoded::Frame(frame) if frame.message.message_type().sent_by_mcu() => {
                    McuEvent::Received(frame.message)
                }
                Decoded::Frame(frame) => McuEvent::Unexpected(frame.message),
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
pub struct McuLinkConfig {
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
    /// Silent for this long, or a write the device takes nothing of for this long
    /// (the MCU stopped reading): the device is closed and opened again (and again,
    /// every `reopen_after`, while it lasts).
    pub reopen_after: Duration,
    /// Wait after a failed mode reconciliation attempt, doubling from `retry_min` up
    /// to `retry_max`; attempts go on for as long as the mismatch lasts.
    pub retry_min: Duration,
    pub retry_max: Duration,
}

/// The spec's silence timeout: three Telemetry periods.
pub const DEFAULT_SILENCE_TIMEOUT: Duration = Duration::from_millis(300);

impl Default for McuLinkConfig {
    fn default() -> McuLinkConfig {
        McuLinkConfig {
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
pub enum McuLinkError {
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

/// What the link knows, for status reports.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct McuLinkStatus {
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
    pub last_mode_error: Option<McuLinkError>,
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

impl McuLinkStatus {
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

type Reply = oneshot::Sender<Result<(), McuLinkError>>;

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
    status: watch::Receiver<McuLinkStatus>,
}

impl McuLink {
    /// Starts the link task: connects through `connector` (retrying), then keeps the
    /// MCU's watchdog fed and its mode reconciled until `cancel` fires, when it sends
    /// `Stop` and ends.
    pub fn spawn(
        connector: Arc<dyn Connector>,
        config: McuLinkConfig,
        cancel: CancellationToken,
    ) -> (McuLink, JoinHandle<()>) {
        let (requests_tx, requests_rx) = mpsc::unbounded_channel();
        let (drive_tx, drive_rx) = watch::channel(None);
        let status = McuLinkStatus {
            device: connector.device(),
            ..McuLinkStatus::default()
        };
        let (status_tx, status_rx) = watch::channel(status);
        let task = tokio::spawn(task::run(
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
    /// it is refused (and counted in `McuLinkStatus.drives_refused`), not queued.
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

    async fn request(&self, wanted: Wanted) -> Result<(), McuLinkError> {
        let (reply, answer) = oneshot::channel();
        self.requests
            .send(Request {
                wanted,
                force: true,
                reply: Some(reply),
            })
            .map_err(|_| McuLinkError::Closed)?;
        answer.await.map_err(|_| McuLinkError::Closed)?
    }

    /// Wants `mode` and waits for the MCU's answer to one attempt (up to `attempts`
    /// sends). On failure the link keeps trying in the background, with back-off.
    pub async fn set_mode(&self, mode: Mode) -> Result<(), McuLinkError> {
        self.request(Wanted::Mode(mode)).await
    }

    /// Wants the MCU stopped: no more Drives, `Stop` sent at once, waits for its ack.
    pub async fn stop(&self) -> Result<(), McuLinkError> {
        self.drive.send_replace(None);
        self.request(Wanted::Stopped).await
    }

    pub fn status(&self) -> watch::Receiver<McuLinkStatus> {
        self.status.clone()
    }
}

#[cfg(test)]
mod tests;
