//! The vision thread: the operator's selections between frames, the detector runs
//! folded into the `VisionCore`, the locked tracker and the controller on every frame
//! (drives to the MCU, latest-wins), the frame's `TrackUpdate` journaled and handed to
//! the tracks uplink (`link::publisher`: never waits on the network), every
//! `detect_every`-th frame to the detector, and the JPEG stream within its budget.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc as std_mpsc};
use std::time::{Duration, Instant};

use opencv::core::{Mat, Size, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use seatrack_common::keys::RobotId;
use seatrack_common::time::now_us;
use seatrack_common::wire::{
    BoxNorm, ControllerOutput, FrameMeta, ImageSize, RejectReason, Rejection, StageRates,
    StageTimings, StreamSettings, TrackUpdate,
};
use tokio::sync::watch;

use super::commands::VISION_ANSWER_TIMEOUT;
use super::{Captured, Reply, Shared, VisionRequest, detector, elapsed_us, lock};
use crate::link::budget::FrameBudget;
use crate::link::latest::LatestSlot;
use crate::link::publisher::{EdgeLink, OutgoingFrame};
use crate::robot::control::{ControlConfig, ControlInput, Controller};
use crate::robot::mcu::{Drive, Mode};
use crate::robot::mcu_link::McuLink;
use crate::stages::{CpuTimer, Stage};
use crate::vision::core::{DetectorRun, VisionConfig, VisionCore, image_size};
use crate::warn_limit::WarnLimit;

pub(super) struct VisionContext {
    pub(super) robot_id: RobotId,
    pub(super) class_names: Vec<String>,
    pub(super) detect_jobs: Arc<LatestSlot<detector::DetectJob>>,
    pub(super) detected: std_mpsc::Receiver<detector::Detected>,
    pub(super) detect_every: u32,
    pub(super) control: ControlConfig,
    pub(super) shared: Arc<Shared>,
    pub(super) link: Arc<EdgeLink>,
    pub(super) mcu: McuLink,
    pub(super) mode_tx: watch::Sender<Mode>,
}

struct Rates {
    since: Instant,
    frames: u32,
    detections: u32,
    streamed: u32,
    captured_dropped_at: u64,
}

/// Answers one operator request between frames: a selection or release at once, a
/// region queued for the next frame (`pending_region`), or refused when the camera
/// has sent nothing for `waited`. A request whose asker gave up
/// (`VISION_ANSWER_TIMEOUT`) has been refused to the operator already: it is not
/// applied, so the robot does what its ack said.
fn answer_request(
    core: &mut VisionCore,
    request: VisionRequest,
    waited: Duration,
    pending_region: &mut Vec<(BoxNorm, Reply)>,
) {
    match request {
        VisionRequest::SelectTrack(_, reply)
        | VisionRequest::SelectRegion(_, reply)
        | VisionRequest::Release(reply)
            if reply.is_closed() => {}
        VisionRequest::SelectTrack(track_id, reply) => {
            let answer = core
                .select_track(track_id)
                .map_err(|error| Rejection::new(RejectReason::UnknownTrack, error.to_string()));
            let _ = reply.send(answer);
        }
        // A region starts on the next frame; with none for a while (a stalled
        // camera) it is refused now rather than left waiting.
        VisionRequest::SelectRegion(region, reply) => {
            if waited > VISION_ANSWER_TIMEOUT {
                let _ = reply.send(Err(Rejection::new(
                    RejectReason::Unavailable,
                    format!(
                        "no frame from the camera for {:.1} s: a region starts on one",
                        waited.as_secs_f64()
                    ),
                )));
            } else {
                pending_region.push((region, reply));
            }
        }
        VisionRequest::Release(reply) => {
            core.release();
            let _ = reply.send(Ok(()));
        }
    }
}

pub(super) fn vision_loop(
    mut ctx: VisionContext,
    frames: std_mpsc::Receiver<Captured>,
    requests: std_mpsc::Receiver<VisionRequest>,
    stop: &AtomicBool,
) {
    let mut core = VisionCore::new(
        std::mem::take(&mut ctx.class_names),
        VisionConfig::default(),
    );
    let mut controller = Controller::new(ctx.control.clone());
    let started = Instant::now();
    let mut frame_count: u64 = 0;
    let mut last_stream_at: Option<Instant> = None;
    let mut budget = FrameBudget::new(lock(&ctx.shared.stream).max_kbps, Instant::now());
    let mut rates = Rates {
        since: Instant::now(),
        frames: 0,
        detections: 0,
        streamed: 0,
        captured_dropped_at: 0,
    };
    let mut pending_region: Vec<(BoxNorm, Reply)> = Vec::new();
    let mut last_frame_at = Instant::now();
    // No frame for longer than the coast hold: the drive was stopped.
    let mut blind = false;
    let mut warns = WarnLimit::default();

    while !stop.load(Ordering::SeqCst) {
        // Requests between frames: selections apply to the next frame.
        while let Ok(request) = requests.try_recv() {
            answer_request(
                &mut core,
                request,
                last_frame_at.elapsed(),
                &mut pending_region,
            );
        }
        let captured = match frames.recv_timeout(Duration::from_millis(100)) {
            Ok(captured) => captured,
            Err(std_mpsc::RecvTimeoutError::Timeout) => {
                // No frame, so the controller is not stepped, and the MCU keeps the
                // last drive (the link's heartbeat feeds its watchdog): past the
                // controller's coast hold, the robot stops moving until frames
                // come back rather than drive on blind.
                let waited = last_frame_at.elapsed();
                if !blind && waited > controller.config().coast_hold {
                    blind = true;
                    let limits = controller.config().land;
                    ctx.mcu
                        .drive(Drive::still(limits.max_yaw_rate_dps, limits.max_speed_mps));
                    tracing::warn!(
                        robot_id = %ctx.robot_id,
                        waited_ms = waited.as_millis() as u64,
                        "no frame from the camera: motion stopped until frames come back"
                    );
                }
                continue;
            }
            Err(std_mpsc::RecvTimeoutError::Disconnected) => return,
        };
        last_frame_at = Instant::now();
        blind = false;
        // Owned here; the detector thread gets a second handle, never a copy.
        let frame = Arc::new(captured.frame);
        let image = image_size(&frame);
        for (region, reply) in pending_region.drain(..) {
            // Its asker gave up meanwhile (see `answer_request`).
            if reply.is_closed() {
                continue;
            }
            let answer = core
                .select_region(&frame, region)
                .map(drop)
                .map_err(|error| Rejection::new(RejectReason::InvalidArgument, error.to_string()));
            let _ = reply.send(answer);
        }

        // Detector runs that finished since the last frame -> candidates, and the
        // lock checked against them.
        let mut detect_us = None;
        while let Ok(detected) = ctx.detected.try_recv() {
            rates.detections += 1;
            detect_us = Some(detected.wall_us);
            let detections = match detected.detections {
                Ok(detections) => detections,
                Err(error) => {
                    if let Some(suppressed) = warns.allow("detector", Instant::now()) {
                        tracing::warn!(%error, frame_seq = detected.frame_seq, suppressed, "detector failed on a frame");
                    }
                    continue;
                }
            };
            let cpu = CpuTimer::start();
            core.apply_detections(&DetectorRun {
                frame_seq: detected.frame_seq,
                captured_at_us: detected.captured_at_us,
                detections,
            });
            ctx.shared
                .stages
                .record(Stage::Candidates, cpu.elapsed_us());
            tracing::trace!(
                detected_frame_seq = detected.frame_seq,
                frame_seq = frame.frame_seq,
                "detection applied"
            );
        }

        // The locked tracker, every frame.
        let t = Instant::now();
        let cpu = CpuTimer::start();
        let perception = core.track(&frame);
        let track_us = elapsed_us(t);
        ctx.shared.stages.record(Stage::Track, cpu.elapsed_us());

        // Controller -> MCU: only over a connected link (no stale drive is queued
        // for a reconnect), and nothing while a stop is in force.
        let cpu = CpuTimer::start();
        let mcu_connected = ctx.mcu.status().borrow().connected;
        let hold = ctx.shared.stopped() || !mcu_connected;
        let in_water = ctx.mcu.status().borrow().telemetry.map(|t| t.in_water);
        let output = controller.step(ControlInput {
            now: started.elapsed(),
            track: perception.observation,
            stop: hold,
            in_water,
        });
        if !hold {
            ctx.mcu.drive(output.drive);
        }
        let mode = lock(&ctx.shared.mode_override).unwrap_or(output.mode);
        ctx.mode_tx.send_if_modified(|current| {
            let changed = *current != mode;
            *current = mode;
            changed
        });
        ctx.shared.stages.record(Stage::Control, cpu.elapsed_us());

        // The track update.
        let locked_track_id = perception.locked_track_id;
        let mut update = TrackUpdate {
            robot_id: ctx.robot_id.clone(),
            seq: 0,
            frame_seq: frame.frame_seq,
            captured_at_us: captured.captured_at_us,
            image,
            tracks: perception.tracks,
            locked_track_id,
            timings: StageTimings {
                capture_us: captured.capture_us,
                detect_us,
                track_us,
                capture_to_publish_us: 0,
            },
        };
        tracing::trace!(
            frame_seq = frame.frame_seq,
            track_us,
            ?detect_us,
            "frame processed"
        );
        // Journaled and handed to the tracks uplink here, before this frame's JPEG
        // is encoded and offered: the track is always put ahead of its frame, and no
        // other thread stands between the two.
        update.timings.capture_to_publish_us =
            u32::try_from(now_us().saturating_sub(update.captured_at_us)).unwrap_or(u32::MAX);
        let cpu = CpuTimer::start();
        if let Err(error) = ctx.link.send_tracks(update)
            && let Some(suppressed) = warns.allow("track send", Instant::now())
        {
            tracing::warn!(robot_id = %ctx.robot_id, %error, suppressed, "track update not journaled");
        }
        ctx.shared.stages.record(Stage::Publish, cpu.elapsed_us());

        // Every Nth frame to the detector, after this frame's update is on its way
        // (on a shared core the detector thread then runs behind it, not before it).
        if frame_count.is_multiple_of(u64::from(ctx.detect_every)) {
            ctx.detect_jobs.offer(detector::DetectJob {
                frame: frame.clone(),
                captured_at_us: captured.captured_at_us,
            });
        }

        // The JPEG stream, rate-limited, then within the byte-rate budget: a frame
        // that does not fit is skipped (the next one comes at the stream's next tick).
        let stream = *lock(&ctx.shared.stream);
        let now = Instant::now();
        budget.set_max_kbps(stream.max_kbps, now);
        let due = stream.max_fps > 0.0
            && last_stream_at.is_none_or(|at| at.elapsed().as_secs_f32() >= 1.0 / stream.max_fps);
        if due {
            last_stream_at = Some(now);
            let cpu = CpuTimer::start();
            let encoded = encode_jpeg(&frame.color, stream);
            ctx.shared.stages.record(Stage::Jpeg, cpu.elapsed_us());
            match encoded {
                Ok((jpeg, _)) if !budget.try_take(jpeg.len(), now) => {
                    ctx.shared
                        .frames_over_budget
                        .fetch_add(1, Ordering::Relaxed);
                    tracing::trace!(
                        frame_seq = frame.frame_seq,
                        bytes = jpeg.len(),
                        "frame over the budget; skipped"
                    );
                }
                Ok((jpeg, size)) => {
                    rates.streamed += 1;
                    let meta = FrameMeta {
                        robot_id: ctx.robot_id.clone(),
                        frame_seq: frame.frame_seq,
                        captured_at_us: captured.captured_at_us,
                        image: size,
                        jpeg_quality: stream.jpeg_quality,
                    };
                    ctx.link.offer_frame(OutgoingFrame { meta, jpeg });
                }
                Err(error) => {
                    if let Some(suppressed) = warns.allow("jpeg", now) {
                        tracing::warn!(%error, suppressed, "jpeg encoding failed");
                    }
                }
            }
        }

        // Status figures.
        frame_count += 1;
        rates.frames += 1;
        let elapsed = rates.since.elapsed().as_secs_f32();
        let mut vision = lock(&ctx.shared.vision);
        vision.locked_track_id = locked_track_id;
        vision.controller = ControllerOutput {
            yaw_rate: output.drive.yaw_rate,
            forward_speed: output.drive.forward_speed,
            engaged: output.engaged && !hold,
        };
        if elapsed >= 1.0 {
            let dropped = ctx.shared.frames_dropped.load(Ordering::Relaxed);
            let captured_frames =
                rates.frames as u64 + dropped.saturating_sub(rates.captured_dropped_at);
            vision.rates = StageRates {
                capture_fps: captured_frames as f32 / elapsed,
                detect_fps: rates.detections as f32 / elapsed,
                track_fps: rates.frames as f32 / elapsed,
                stream_fps: rates.streamed as f32 / elapsed,
            };
            rates = Rates {
                since: Instant::now(),
                frames: 0,
                detections: 0,
                streamed: 0,
                captured_dropped_at: dropped,
            };
        }
    }
    for (_, reply) in pending_region {
        let _ = reply.send(Err(Rejection::new(
            RejectReason::Unavailable,
            "the edge is shutting down",
        )));
    }
}

/// Scales `color` per the stream settings and encodes it as JPEG.
fn encode_jpeg(color: &Mat, stream: StreamSettings) -> Result<(Vec<u8>, ImageSize), opencv::Error> {
    let scaled;
    let image = if stream.scale < 1.0 {
        let size = Size::new(
            ((color.cols() as f32 * stream.scale).round() as i32).max(1),
            ((color.rows() as f32 * stream.scale).round() as i32).max(1),
        );
        let mut out = Mat::default();
        imgproc::resize(color, &mut out, size, 0.0, 0.0, imgproc::INTER_AREA)?;
        scaled = out;
        &scaled
    } else {
        color
    };
    let mut buffer = Vector::<u8>::new();
    let params = Vector::<i32>::from_slice(&[
        imgcodecs::IMWRITE_JPEG_QUALITY,
        i32::from(stream.jpeg_quality),
    ]);
    imgcodecs::imencode(".jpg", image, &mut buffer, &params)?;
    Ok((
        buffer.to_vec(),
        ImageSize {
            width_px: image.cols().max(0) as u32,
            height_px: image.rows().max(0) as u32,
        },
    ))
}

#[cfg(test)]
mod tests {
    use opencv::core::{CV_8UC3, Scalar};
    use tokio::sync::oneshot;

    use super::*;
    use crate::vision::frame::Frame;

    /// A region a fifth of the image's side, its top-left corner at (`at`, `at`).
    fn region_at(at: f32) -> BoxNorm {
        BoxNorm {
            x: at,
            y: at,
            width: 0.2,
            height: 0.2,
        }
    }

    fn locked_on_a_region() -> VisionCore {
        let mut core = VisionCore::new(vec!["person".to_owned()], VisionConfig::default());
        let mut image =
            Mat::new_rows_cols_with_default(120, 160, CV_8UC3, Scalar::new(150.0, 90.0, 30.0, 0.0))
                .unwrap();
        imgproc::rectangle(
            &mut image,
            opencv::core::Rect::new(64, 48, 32, 24),
            Scalar::new(20.0, 90.0, 240.0, 0.0),
            imgproc::FILLED,
            imgproc::LINE_8,
            0,
        )
        .unwrap();
        let frame = Frame::new(image, None, 0, 0).unwrap();
        core.select_region(&frame, region_at(0.4)).unwrap();
        assert!(core.locked_track_id().is_some());
        core
    }

    /// The command loop stopped waiting for the vision thread (`VISION_ANSWER_TIMEOUT`)
    /// and acked the command as refused: when the thread comes to it, it must not act.
    #[test]
    fn a_request_whose_asker_gave_up_is_not_applied() {
        let mut core = locked_on_a_region();
        let locked = core.locked_track_id();
        let mut pending = Vec::new();
        let given_up = || {
            let (reply, answer) = oneshot::channel();
            drop(answer);
            reply
        };
        answer_request(
            &mut core,
            VisionRequest::Release(given_up()),
            Duration::ZERO,
            &mut pending,
        );
        assert_eq!(core.locked_track_id(), locked, "released though refused");
        let region = region_at(0.1);
        answer_request(
            &mut core,
            VisionRequest::SelectRegion(region, given_up()),
            Duration::ZERO,
            &mut pending,
        );
        assert!(pending.is_empty(), "a refused region queued");

        // The same requests with their askers waiting are applied.
        let (reply, mut answer) = oneshot::channel();
        answer_request(
            &mut core,
            VisionRequest::Release(reply),
            Duration::ZERO,
            &mut pending,
        );
        assert_eq!(answer.try_recv(), Ok(Ok(())));
        assert_eq!(core.locked_track_id(), None);
        let (reply, _answer) = oneshot::channel();
        answer_request(
            &mut core,
            VisionRequest::SelectRegion(region, reply),
            Duration::ZERO,
            &mut pending,
        );
        assert_eq!(pending.len(), 1);
    }

    #[test]
    fn a_region_is_refused_while_the_camera_sends_nothing() {
        let mut core = locked_on_a_region();
        let mut pending = Vec::new();
        let (reply, mut answer) = oneshot::channel();
        let region = region_at(0.1);
        answer_request(
            &mut core,
            VisionRequest::SelectRegion(region, reply),
            VISION_ANSWER_TIMEOUT * 2,
            &mut pending,
        );
        assert!(pending.is_empty());
        let refused = answer.try_recv().unwrap().unwrap_err();
        assert_eq!(refused.reason, RejectReason::Unavailable);
    }
}
