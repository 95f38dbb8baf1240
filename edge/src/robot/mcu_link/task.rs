//! The link task behind [`McuLink`](super::McuLink): connecting through the
//! [`Connector`] (with back-off), serving one connection (heartbeats, drives,
//! requests, telemetry) until it fails or the MCU stays silent, and reopening it.

use std::sync::Arc;

use tokio::sync::{mpsc, watch};
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::supervisor::{Flow, Supervisor};
use super::{McuEvent, McuLinkConfig, McuLinkError, McuLinkStatus, PiEndpoint, Request};
use crate::robot::mcu::{self, Drive, Message};
use crate::robot::transport::{Connector, Transport, TransportError};

async fn connect(
    connector: &dyn Connector,
    config: &McuLinkConfig,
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
    /// A write the device took none of for `reopen_after`: the MCU stopped reading
    /// (hung firmware whose USB stack still runs). Without a bound, the link task
    /// would wait in the write for good: no request answered, no silence noticed.
    #[error("the mcu took no byte for {stalled_ms} ms; reopening the device")]
    Stalled { stalled_ms: u64 },
}

pub(super) async fn run(
    connector: Arc<dyn Connector>,
    config: McuLinkConfig,
    cancel: CancellationToken,
    mut requests: mpsc::UnboundedReceiver<Request>,
    mut drive: watch::Receiver<Option<Drive>>,
    status: watch::Sender<McuLinkStatus>,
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
        let silent = matches!(ended, Err(Ended::Silent { .. } | Ended::Stalled { .. }));
        reopens += u64::from(silent);
        if silent {
            // Still unresponsive while the device is reopened.
            supervisor.refuse_waiters(McuLinkError::Unresponsive);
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
            Err(error @ (Ended::Silent { .. } | Ended::Stalled { .. })) => {
                tracing::warn!(%error, device)
            }
            Err(error) => tracing::warn!(%error, device, "mcu link lost, reconnecting"),
        }
    }
    supervisor.on_disconnect();
}

/// Runs one connection until it fails or the MCU stays silent (`Err`), or the link
/// is cancelled (`Ok`, after `Stop`).
async fn serve(
    mut transport: Box<dyn Transport>,
    config: &McuLinkConfig,
    cancel: &CancellationToken,
    requests: &mut mpsc::UnboundedReceiver<Request>,
    drive: &mut watch::Receiver<Option<Drive>>,
    status: &watch::Sender<McuLinkStatus>,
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
                McuEvent::Received(Message::Nack {
                    seq,
                    message_type,
                    reason,
                }) => {
                    nacks += 1;
                    tracing::warn!(seq, message_type, ?reason, "mcu refused a frame");
                }
                McuEvent::Received(Message::Telemetry(t)) => telemetry = Some(t),
                McuEvent::Received(_) => {}
                McuEvent::Bad(error) => tracing::debug!(%error, "corrupt frame from the mcu"),
                McuEvent::Unexpected(message) => {
                    tracing::debug!(?message, "unexpected message from the mcu")
                }
            }
        }
        let flow = supervisor.poll(now, &mut pi, &mut out);
        if !out.is_empty() {
            match tokio::time::timeout(config.reopen_after, transport.send(&out)).await {
                Ok(Ok(())) => {}
                Ok(Err(error)) => break Err(error.into()),
                Err(_) => {
                    break Err(Ended::Stalled {
                        stalled_ms: config.reopen_after.as_millis() as u64,
                    });
                }
            }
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

pub(super) fn count_frames(bytes: &[u8]) -> u64 {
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
