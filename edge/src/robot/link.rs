//! The Pi's side of the MCU link: sequence numbers, heartbeats at 10 Hz, latest-wins
//! drive commands, mode changes and stops that wait for their ack (with retries),
//! telemetry, and reconnecting when the device goes away.
//!
//! [`PiEndpoint`] is the pure protocol half (bytes in, events out; the closed-loop
//! scenario uses it directly). [`McuLink`] runs it as a task over a [`Connector`].
//! **Invariant:** on shutdown the link sends `Stop` before it lets go of the device.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, oneshot, watch};
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::mcu::{
    self, Decoded, Decoder, DecoderStats, Drive, FrameError, Message, Mode, NackReason, Telemetry,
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

/// Link settings.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkConfig {
    /// Heartbeat period (the spec: 10 Hz).
    pub heartbeat_period: Duration,
    /// How long to wait for the ack of a `SetMode` or `Stop` before resending.
    pub ack_timeout: Duration,
    /// Sends of one request before it fails with [`LinkError::NoAck`].
    pub attempts: u32,
    /// Reconnect back-off, doubling from `reconnect_min` up to `reconnect_max`.
    pub reconnect_min: Duration,
    pub reconnect_max: Duration,
    /// Telemetry older than this marks the link as not hearing the MCU.
    pub telemetry_timeout: Duration,
}

impl Default for LinkConfig {
    fn default() -> LinkConfig {
        LinkConfig {
            heartbeat_period: Duration::from_millis(100),
            ack_timeout: Duration::from_millis(150),
            attempts: 3,
            reconnect_min: Duration::from_millis(100),
            reconnect_max: Duration::from_secs(2),
            telemetry_timeout: Duration::from_millis(500),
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
    #[error("the mcu link has shut down")]
    Closed,
}

/// What the link knows, for status reports.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LinkStatus {
    pub connected: bool,
    pub device: String,
    pub telemetry: Option<Telemetry>,
    pub telemetry_at: Option<Instant>,
    /// Successful connections after the first.
    pub reconnects: u64,
    pub frames_sent: u64,
    pub drives_sent: u64,
    pub decoder: DecoderStats,
    pub nacks: u64,
}

impl LinkStatus {
    /// The link as `RobotStatus.mcu` reports it to the shore.
    pub fn to_wire(&self) -> seatrack_common::wire::McuStatus {
        use seatrack_common::wire::LinkState;
        seatrack_common::wire::McuStatus {
            link: if self.connected {
                LinkState::Connected
            } else {
                LinkState::Reconnecting
            },
            mode_in_force: self.telemetry.map(|t| t.mode_in_force.into()),
            in_water: self.telemetry.map(|t| t.in_water),
            faults: self.telemetry.map(|t| t.faults.names()).unwrap_or_default(),
        }
    }
}

struct Request {
    message: Message,
    reply: oneshot::Sender<Result<(), LinkError>>,
}

/// A handle to the running link task.
#[derive(Clone)]
pub struct McuLink {
    requests: mpsc::Sender<Request>,
    drive: Arc<watch::Sender<Option<Drive>>>,
    status: watch::Receiver<LinkStatus>,
}

impl McuLink {
    /// Starts the link task: connects through `connector` (retrying), then keeps the
    /// MCU's watchdog fed until `cancel` fires, when it sends `Stop` and ends.
    pub fn spawn(
        connector: Arc<dyn Connector>,
        config: LinkConfig,
        cancel: CancellationToken,
    ) -> (McuLink, JoinHandle<()>) {
        let (requests_tx, requests_rx) = mpsc::channel(16);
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

    /// Sets the drive command: latest wins, sent at once, never waits.
    pub fn drive(&self, drive: Drive) {
        self.drive.send_replace(Some(drive));
    }

    async fn request(&self, message: Message) -> Result<(), LinkError> {
        let (reply, answer) = oneshot::channel();
        self.requests
            .send(Request { message, reply })
            .await
            .map_err(|_| LinkError::Closed)?;
        answer.await.map_err(|_| LinkError::Closed)?
    }

    /// Asks the MCU for `mode` and waits for its ack (resending on silence).
    pub async fn set_mode(&self, mode: Mode) -> Result<(), LinkError> {
        self.request(Message::SetMode(mode)).await
    }

    /// Stops all actuators, ahead of any queued drive, and waits for the ack.
    pub async fn stop(&self) -> Result<(), LinkError> {
        self.drive.send_replace(None);
        self.request(Message::Stop).await
    }

    pub fn status(&self) -> watch::Receiver<LinkStatus> {
        self.status.clone()
    }
}

struct Pending {
    seq: u16,
    message: Message,
    reply: oneshot::Sender<Result<(), LinkError>>,
    attempts: u32,
    deadline: Instant,
}

async fn connect(
    connector: &dyn Connector,
    config: &LinkConfig,
    cancel: &CancellationToken,
    requests: &mut mpsc::Receiver<Request>,
) -> Option<Box<dyn Transport>> {
    let mut backoff = config.reconnect_min;
    loop {
        // Requests that arrive while there is no device are refused at once.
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
                        let _ = request.reply.send(Err(LinkError::NotConnected));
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
                    let _ = request.reply.send(Err(LinkError::NotConnected));
                }
            }
        }
    }
}

async fn run(
    connector: Arc<dyn Connector>,
    config: LinkConfig,
    cancel: CancellationToken,
    mut requests: mpsc::Receiver<Request>,
    mut drive: watch::Receiver<Option<Drive>>,
    status: watch::Sender<LinkStatus>,
) {
    let mut connections = 0u64;
    while let Some(transport) = connect(connector.as_ref(), &config, &cancel, &mut requests).await {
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
        )
        .await;
        status.send_modify(|s| s.connected = false);
        match ended {
            Ok(()) => return,
            Err(error) => tracing::warn!(%error, device, "mcu link lost, reconnecting"),
        }
    }
}

/// Runs one connection until it fails (`Err`) or the link is cancelled (`Ok`, after `Stop`).
async fn serve(
    mut transport: Box<dyn Transport>,
    config: &LinkConfig,
    cancel: &CancellationToken,
    requests: &mut mpsc::Receiver<Request>,
    drive: &mut watch::Receiver<Option<Drive>>,
    status: &watch::Sender<LinkStatus>,
) -> Result<(), TransportError> {
    let mut pi = PiEndpoint::new();
    let mut out = Vec::with_capacity(256);
    let mut events = Vec::new();
    let mut pending: Vec<Pending> = Vec::new();
    let mut buf = [0u8; 256];
    let mut heartbeat = tokio::time::interval(config.heartbeat_period);
    heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let started = Instant::now();
    // A leading delimiter ends whatever partial frame the MCU had buffered.
    out.push(mcu::DELIMITER);
    let mut drives = 0u64;
    let result = loop {
        let next_deadline = pending.iter().map(|p| p.deadline).min();
        tokio::select! {
            biased;
            () = cancel.cancelled() => break Ok(()),
            Some(request) = requests.recv() => {
                let seq = pi.encode(&request.message, &mut out);
                pending.push(Pending {
                    seq,
                    message: request.message,
                    reply: request.reply,
                    attempts: 1,
                    deadline: Instant::now() + config.ack_timeout,
                });
            }
            Ok(()) = drive.changed() => {
                if let Some(command) = *drive.borrow_and_update() {
                    pi.encode(&Message::Drive(command), &mut out);
                    drives += 1;
                }
            }
            received = transport.recv(&mut buf) => match received {
                Ok(n) => pi.receive(&buf[..n], &mut events),
                Err(error) => break Err(error),
            },
            _ = heartbeat.tick() => {
                let uptime_ms = started.elapsed().as_millis() as u32;
                pi.encode(&Message::Heartbeat { uptime_ms }, &mut out);
            }
            () = async { match next_deadline { Some(at) => tokio::time::sleep_until(at).await, None => std::future::pending().await } } => {
                let now = Instant::now();
                let mut still = Vec::with_capacity(pending.len());
                for mut p in pending.drain(..) {
                    if p.deadline > now {
                        still.push(p);
                    } else if p.attempts >= config.attempts {
                        let _ = p.reply.send(Err(LinkError::NoAck { attempts: p.attempts }));
                    } else {
                        p.seq = pi.encode(&p.message, &mut out);
                        p.attempts += 1;
                        p.deadline = now + config.ack_timeout;
                        still.push(p);
                    }
                }
                pending = still;
            }
        }
        let mut nacks = 0;
        let mut telemetry = None;
        for event in events.drain(..) {
            match event {
                McuEvent::Ack { seq, .. } | McuEvent::Nack { seq, .. } => {
                    if let Some(at) = pending.iter().position(|p| p.seq == seq) {
                        let p = pending.swap_remove(at);
                        let result = match event {
                            McuEvent::Nack { reason, .. } => Err(LinkError::Nack(reason)),
                            _ => Ok(()),
                        };
                        let _ = p.reply.send(result);
                    }
                    if let McuEvent::Nack {
                        seq,
                        message_type,
                        reason,
                    } = event
                    {
                        nacks += 1;
                        tracing::warn!(seq, message_type, ?reason, "mcu refused a frame");
                    }
                }
                McuEvent::Telemetry(t) => telemetry = Some(t),
                McuEvent::Heartbeat { .. } => {}
                McuEvent::Bad(error) => tracing::debug!(%error, "corrupt frame from the mcu"),
                McuEvent::Unexpected(message) => {
                    tracing::debug!(?message, "unexpected message from the mcu")
                }
            }
        }
        if !out.is_empty()
            && let Err(error) = transport.send(&out).await
        {
            out.clear();
            break Err(error);
        }
        let sent = count_frames(&out);
        out.clear();
        status.send_if_modified(|s| {
            let before = (s.frames_sent, s.telemetry, s.decoder, s.nacks);
            s.frames_sent += sent;
            s.drives_sent = drives;
            s.nacks += nacks;
            s.decoder = pi.decoder_stats();
            if let Some(t) = telemetry {
                if s.telemetry.map(|old| old.watchdog_stopped) != Some(t.watchdog_stopped)
                    && t.watchdog_stopped
                {
                    tracing::warn!("mcu reports its watchdog stopped the actuators");
                }
                s.telemetry = Some(t);
                s.telemetry_at = Some(Instant::now());
            }
            before != (s.frames_sent, s.telemetry, s.decoder, s.nacks)
        });
    };
    for p in pending.drain(..) {
        let _ = p.reply.send(Err(LinkError::NotConnected));
    }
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
