//! Operator commands on the async side: each checked command journaled, acted on (the
//! MCU, the stream settings, the vision thread's selections) and acked exactly once;
//! operator contact for the no-contact stop.

use std::sync::atomic::Ordering;
use std::sync::mpsc as std_mpsc;
use std::time::{Duration, Instant};

use seatrack_common::keys::RobotId;
use seatrack_common::time::now_us;
use seatrack_common::wire::{
    AckOutcome, Command, CommandAck, CommandAction, ModeRequest, RejectReason, StreamChange,
    StreamSettings,
};
use tokio::sync::oneshot;

use super::{Reply, Shared, VisionRequest, lock};
use crate::link::publisher::EdgeLink;
use crate::robot::mcu::Mode;
use crate::robot::mcu_link::McuLink;

/// An operator reached the edge: the no-contact clock restarts, and a no-contact stop
/// ends; the robot takes `restore` mode again (the override wins) unless an operator
/// stop is in force.
pub(super) async fn operator_contact(
    robot_id: &RobotId,
    last_contact: &mut Instant,
    shared: &Shared,
    mcu: &McuLink,
    restore: Option<Mode>,
) {
    *last_contact = Instant::now();
    if shared.contact_stop.swap(false, Ordering::SeqCst) {
        tracing::info!(robot_id = %robot_id, "operator contact again; the no-contact stop ends");
        let mode = restore.map(|desired_mode| lock(&shared.mode_override).unwrap_or(desired_mode));
        if let Some(mode) = mode
            && !shared.operator_stop.load(Ordering::SeqCst)
            && let Err(error) = mcu.set_mode(mode).await
        {
            tracing::warn!(robot_id = %robot_id, %error, "mode not restored after the no-contact stop");
        }
    }
}

pub(super) fn record(link: &EdgeLink, command: &Command) {
    if let Err(error) = link.record_command(command) {
        tracing::warn!(command_id = %command.command_id, %error, "command not journaled");
    }
}

pub(super) fn ack(link: &EdgeLink, command: &Command, outcome: AckOutcome) {
    tracing::info!(command_id = %command.command_id, ?outcome, "command acked");
    let ack = CommandAck {
        robot_id: command.robot_id.clone(),
        seq: 0,
        command_id: command.command_id.clone(),
        acked_at_us: now_us(),
        outcome,
    };
    if let Err(error) = link.send_ack(ack) {
        tracing::warn!(command_id = %command.command_id, %error, "ack not journaled; sent live only");
    }
}

/// Longest the command loop waits for the vision thread's answer. Commands are
/// handled one at a time, so an answer that never came (a region waits for the
/// next frame, and a stalled camera sends none) kept every later command, STOP
/// included, waiting for good. Past it the command is refused, and the vision
/// thread drops a request whose asker has gone.
pub(super) const VISION_ANSWER_TIMEOUT: Duration = Duration::from_secs(1);

pub(super) async fn ask_vision(
    requests: &std_mpsc::Sender<VisionRequest>,
    make: impl FnOnce(Reply) -> VisionRequest,
) -> AckOutcome {
    let (reply, answer) = oneshot::channel();
    if requests.send(make(reply)).is_err() {
        return AckOutcome::Rejected {
            reason: RejectReason::Unavailable,
            detail: "the vision thread has stopped".into(),
        };
    }
    match tokio::time::timeout(VISION_ANSWER_TIMEOUT, answer).await {
        Ok(Ok(Ok(()))) => AckOutcome::Accepted,
        Ok(Ok(Err(rejection))) => rejection.into(),
        Ok(Err(_)) => AckOutcome::Rejected {
            reason: RejectReason::Unavailable,
            detail: "the vision thread has stopped".into(),
        },
        Err(_) => AckOutcome::Rejected {
            reason: RejectReason::Unavailable,
            detail: format!(
                "the vision thread did not answer within {} ms (no frames from the camera?)",
                VISION_ANSWER_TIMEOUT.as_millis()
            ),
        },
    }
}

/// Acts on one checked command, journaling it first and acking it exactly once.
pub(super) async fn handle_command(
    command: Command,
    link: &EdgeLink,
    mcu: &McuLink,
    shared: &Shared,
    requests: &std_mpsc::Sender<VisionRequest>,
    desired_mode: Mode,
) {
    record(link, &command);
    let outcome = match &command.action {
        CommandAction::Stop => {
            // The flag first so the vision thread issues no drive after the stop.
            shared.operator_stop.store(true, Ordering::SeqCst);
            match mcu.stop().await {
                Ok(()) => AckOutcome::Accepted,
                Err(error) => AckOutcome::Rejected {
                    reason: RejectReason::Unavailable,
                    detail: error.to_string(),
                },
            }
        }
        CommandAction::Resume => {
            shared.operator_stop.store(false, Ordering::SeqCst);
            // The MCU's latched stop clears with the next accepted mode.
            let mode = lock(&shared.mode_override).unwrap_or(desired_mode);
            match mcu.set_mode(mode).await {
                Ok(()) => AckOutcome::Accepted,
                Err(error) => {
                    // Not resumed, as the ack will say: the stop stays in force. The
                    // link keeps wanting what it was last asked for, so it is asked
                    // for the stop again; else a link that came back would take the
                    // mode, and the robot would move after a refused resume.
                    shared.operator_stop.store(true, Ordering::SeqCst);
                    if let Err(again) = mcu.stop().await {
                        tracing::debug!(%again, "the stop is wanted again; the link applies it when it can");
                    }
                    AckOutcome::Rejected {
                        reason: RejectReason::Unavailable,
                        detail: error.to_string(),
                    }
                }
            }
        }
        CommandAction::SetMode { mode } => {
            let forced = match mode {
                ModeRequest::Auto => None,
                ModeRequest::Idle => Some(Mode::Idle),
                ModeRequest::Land => Some(Mode::Land),
                ModeRequest::Water => Some(Mode::Water),
            };
            *lock(&shared.mode_override) = forced;
            if let Some(mode) = forced
                && !shared.operator_stop.load(Ordering::SeqCst)
            {
                match mcu.set_mode(mode).await {
                    Ok(()) => AckOutcome::Accepted,
                    Err(error) => AckOutcome::Rejected {
                        reason: RejectReason::Unavailable,
                        detail: error.to_string(),
                    },
                }
            } else {
                AckOutcome::Accepted
            }
        }
        CommandAction::SetStream { change } => {
            apply_stream_change(&mut lock(&shared.stream), change);
            AckOutcome::Accepted
        }
        CommandAction::SelectTrack { track_id } => {
            let id = *track_id;
            ask_vision(requests, |reply| VisionRequest::SelectTrack(id, reply)).await
        }
        CommandAction::SelectRegion { bbox_norm } => {
            let region = *bbox_norm;
            ask_vision(requests, |reply| VisionRequest::SelectRegion(region, reply)).await
        }
        CommandAction::Release => ask_vision(requests, VisionRequest::Release).await,
    };
    ack(link, &command, outcome);
}

pub(super) fn apply_stream_change(settings: &mut StreamSettings, change: &StreamChange) {
    if let Some(fps) = change.max_fps {
        settings.max_fps = fps;
    }
    if let Some(quality) = change.jpeg_quality {
        settings.jpeg_quality = quality;
    }
    if let Some(scale) = change.scale {
        settings.scale = scale;
    }
    if let Some(kbps) = change.max_kbps {
        settings.max_kbps = kbps;
    }
}
