//! The edge service (`seatrack edge`): capture -> detector -> candidate tracks -> the
//! locked CamShift+Kalman track -> controller -> MCU, with everything the shore needs
//! published over Zenoh and journaled.
//!
//! Threads: **capture** (its own OS thread, paced at the scenario's rate for `sim`)
//! hands frames to the **vision** thread through a bounded queue of 2 (a full queue
//! drops the new frame: capture never waits). The vision thread runs the locked
//! tracker and the controller on every frame, drives the MCU (latest-wins, never
//! waits), sends the frame's `TrackUpdate`, then hands every `detect_every`-th frame
//! to the **detector** thread ([`detector`]: latest-only, one pending frame, shared
//! through an `Arc`, not copied) and encodes JPEGs at the stream rate. Detector runs
//! come back over a channel and are folded into the candidate tracker (and the lock
//! checked against them) between frames; the vision thread never waits for one. So
//! a `TrackUpdate`'s candidates may come from a detection one or two frames older
//! than the update (their boxes, in that older frame's pixels, are the candidate
//! tracker's, which predicts only at detector runs); the locked track (CamShift+Kalman)
//! is always this frame's. The detector thread runs at a lower scheduling priority
//! (nice +[`DETECTOR_NICE`]): on a busy core, capture, tracking and publishing win and
//! the detector falls behind (fewer detections), not the tracks.
//! The async side publishes tracks, status and acks, handles commands, and runs the
//! MCU link, the simulator and the journal queryable.
//! **Invariant:** a `Stop` reaches the MCU before its ack is sent, and on shutdown the
//! MCU is stopped before the journal is flushed and the liveliness token withdrawn.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, mpsc as std_mpsc};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

mod detector;

use opencv::core::{Mat, Size, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use seatrack_common::keys::RobotId;
use seatrack_common::time::now_us;
use seatrack_common::wire::{
    AckOutcome, Battery, BoxNorm, Command, CommandAck, CommandAction, ControllerOutput, DriveMode,
    FrameMeta, ImageSize, LinkState, ModeRequest, RejectReason, RobotStatus, SafetyStop,
    StageRates, StageTimings, StreamChange, StreamSettings, TrackUpdate,
};
use tokio::sync::{mpsc, oneshot, watch};
use tokio_util::sync::CancellationToken;

use crate::config::{EdgeConfig, SyntheticPacing};
use crate::link::budget::FrameBudget;
use crate::link::commands::{CommandIntake, Intake};
use crate::link::journal::{Journal, JournalError};
use crate::link::journal_server;
use crate::link::latest::LatestSlot;
use crate::link::publisher::{EdgeLink, LinkError, OutgoingFrame};
use crate::robot::control::{ControlConfig, ControlInput, Controller};
use crate::robot::link::{LinkConfig, McuLink};
use crate::robot::mcu::Mode;
use crate::robot::sim::{self, SimConfig, SimConnector, SimSnapshot};
use crate::robot::transport::{Connector, McuSpec, McuSpecError};
use crate::stages::{CpuTimer, Stage, StageStats};
use crate::vision::core::{DetectorRun, VisionConfig, VisionCore, image_size};
use crate::vision::detect::DetectError;
use crate::vision::frame::Frame;
use crate::vision::source::{FrameSource, SourceError, SourceSpec, SyntheticSource};
use crate::vision::synthetic::CameraPose;

/// Frames waiting between capture and vision; more are dropped at capture.
const FRAME_QUEUE: usize = 2;
/// Track updates waiting between vision and the publisher.
const TRACK_QUEUE: usize = 256;
/// How often the status is checked for changes (it is sent at 1 Hz regardless).
const STATUS_POLL: Duration = Duration::from_millis(100);
const STATUS_PERIOD: Duration = Duration::from_secs(1);
/// How much nicer (lower priority) than the rest of the process the detector
/// thread runs (`setpriority` on the thread; Linux nice values are per thread).
pub const DETECTOR_NICE: i32 = 10;
/// A camera that fails is reopened after this long.
const CAMERA_RETRY: Duration = Duration::from_secs(1);
const OPEN_TIMEOUT: Duration = Duration::from_secs(5);

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Mcu(#[from] McuSpecError),
    #[error("cannot open the frame source: {0}")]
    Source(#[from] SourceError),
    #[error("cannot load the detector: {0}")]
    Detector(#[from] DetectError),
    #[error("cannot open the journal: {0}")]
    Journal(#[from] JournalError),
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error("cannot start the {what} thread: {message}")]
    Thread { what: &'static str, message: String },
}

/// What the vision thread and the command handler share.
struct Shared {
    operator_stop: AtomicBool,
    /// The no-operator-contact stop is in force (see `safety` in the config).
    contact_stop: AtomicBool,
    stream: Mutex<StreamSettings>,
    mode_override: Mutex<Option<Mode>>,
    vision: Mutex<VisionStatus>,
    frames_dropped: AtomicU64,
    /// Stream frames skipped because they did not fit `stream.max_kbps`.
    frames_over_budget: AtomicU64,
    stages: Arc<StageStats>,
}

impl Shared {
    /// A stop is in force: the operator's or the edge's own.
    fn stopped(&self) -> bool {
        self.operator_stop.load(Ordering::SeqCst) || self.contact_stop.load(Ordering::SeqCst)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct VisionStatus {
    locked_track_id: Option<u32>,
    controller: ControllerOutput,
    camera: LinkState,
    rates: StageRates,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

type Reply = oneshot::Sender<Result<(), (RejectReason, String)>>;

/// Requests the vision thread handles between frames.
enum VisionRequest {
    SelectTrack(u32, Reply),
    SelectRegion(BoxNorm, Reply),
    Release(Reply),
}

/// One captured frame with its wall-clock stamp.
struct Captured {
    frame: Frame,
    captured_at_us: i64,
    capture_us: u32,
}

/// What a running service lets its embedder (the demo, tests) watch.
#[derive(Clone)]
pub struct Observed {
    /// The in-process MCU simulator, when `mcu = "sim"`.
    pub sim: Option<sim::SimProbe>,
    /// Per-stage timing totals (`seatrack edge --bench` reads them).
    pub stages: Arc<StageStats>,
}

/// Runs the edge service on `session` until `shutdown` is cancelled.
pub async fn run(
    config: EdgeConfig,
    session: zenoh::Session,
    shutdown: CancellationToken,
) -> Result<(), PipelineError> {
    run_observed(config, session, shutdown, |_| ()).await
}

/// [`run`], handing `observe` what can be watched once the service is up (its threads
/// started, its Zenoh declarations made).
pub async fn run_observed(
    config: EdgeConfig,
    session: zenoh::Session,
    shutdown: CancellationToken,
    observe: impl FnOnce(Observed),
) -> Result<(), PipelineError> {
    let robot_id = config.robot_id.clone();
    let mcu_spec = McuSpec::parse(&config.mcu)?;
    let source_spec = SourceSpec::parse(&config.source);
    let detector = config.detector_choice(&source_spec).open()?;
    let journal = Arc::new(Mutex::new(Journal::open(
        &config.journal.dir,
        config.journal.caps(),
    )?));

    // The MCU: hardware through its connector, or the in-process simulator.
    let mcu_cancel = CancellationToken::new();
    let (connector, sim_handle): (Arc<dyn Connector>, Option<sim::SimHandle>) =
        match mcu_spec.connector() {
            Some(connector) => (connector, None),
            None => {
                // Plugged in by the link's first connect, again after every loss.
                let handle = sim::spawn(None, SimConfig::default(), mcu_cancel.clone());
                (Arc::new(SimConnector::new(handle.probe())), Some(handle))
            }
        };
    let link_cancel = CancellationToken::new();
    let (mcu, mcu_task) = McuLink::spawn(connector, LinkConfig::default(), link_cancel.clone());

    // The journal answers and commands are heard before the liveliness token (in
    // `EdgeLink::open`) tells the shore the robot is there.
    let queryable = journal_server::declare(&session, &robot_id).await?;
    let mut intake = CommandIntake::open(
        &session,
        robot_id.clone(),
        Duration::from_millis(config.commands.max_age_ms),
    )
    .await?;
    let link = Arc::new(EdgeLink::open(&session, robot_id.clone(), journal.clone()).await?);
    let server_cancel = shutdown.child_token();
    let server = tokio::spawn(journal_server::serve_declared(
        queryable,
        robot_id.clone(),
        journal.clone(),
        server_cancel.clone(),
    ));

    let shared = Arc::new(Shared {
        operator_stop: AtomicBool::new(false),
        contact_stop: AtomicBool::new(false),
        stream: Mutex::new(config.stream.settings()),
        mode_override: Mutex::new(None),
        vision: Mutex::new(VisionStatus {
            locked_track_id: None,
            controller: ControllerOutput {
                yaw_rate: 0.0,
                forward_speed: 0.0,
                engaged: false,
            },
            camera: LinkState::Reconnecting,
            rates: StageRates {
                capture_fps: 0.0,
                detect_fps: 0.0,
                track_fps: 0.0,
                stream_fps: 0.0,
            },
        }),
        frames_dropped: AtomicU64::new(0),
        frames_over_budget: AtomicU64::new(0),
        stages: Arc::new(StageStats::default()),
    });

    // Threads: capture -> vision.
    let threads_stop = Arc::new(AtomicBool::new(false));
    let (frames_tx, frames_rx) = std_mpsc::sync_channel::<Captured>(FRAME_QUEUE);
    let (requests_tx, requests_rx) = std_mpsc::channel::<VisionRequest>();
    let (tracks_tx, mut tracks_rx) = mpsc::channel::<TrackUpdate>(TRACK_QUEUE);
    let (mode_tx, mut mode_rx) = watch::channel(Mode::Idle);
    let pose = sim_handle.as_ref().map(|handle| handle.watch());
    let capture = {
        let (shared, stop) = (shared.clone(), threads_stop.clone());
        let pacing = config.synthetic_pacing;
        spawn_thread("capture", move || {
            capture_loop(source_spec, pacing, pose, frames_tx, &shared, &stop)
        })?
    };
    let class_names = detector.class_names().to_vec();
    let detect_jobs = Arc::new(LatestSlot::<detector::DetectJob>::new());
    let (detected_tx, detected_rx) = std_mpsc::channel::<detector::Detected>();
    let detect = {
        let (jobs, stages) = (detect_jobs.clone(), shared.stages.clone());
        spawn_thread("detect", move || {
            lower_priority(DETECTOR_NICE);
            detector::run(detector, &jobs, detected_tx, &stages)
        })?
    };
    let vision = {
        let ctx = VisionContext {
            robot_id: robot_id.clone(),
            class_names,
            detect_jobs: detect_jobs.clone(),
            detected: detected_rx,
            detect_every: config.detect_every.max(1),
            control: config.controller.control_config(),
            shared: shared.clone(),
            link: link.clone(),
            mcu: mcu.clone(),
            mode_tx,
            tracks_tx,
        };
        let stop = threads_stop.clone();
        spawn_thread("vision", move || {
            let jobs = ctx.detect_jobs.clone();
            vision_loop(ctx, frames_rx, requests_rx, &stop);
            // The detector thread ends with the vision thread.
            jobs.close();
        })?
    };
    tracing::info!(robot_id = %robot_id, source = %config.source, mcu = %config.mcu, "edge pipeline running");
    observe(Observed {
        sim: sim_handle.as_ref().map(sim::SimHandle::probe),
        stages: shared.stages.clone(),
    });

    let mut status_tick = tokio::time::interval(STATUS_POLL);
    status_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last_status: Option<(RobotStatus, Instant)> = None;
    let mut last_sync = Instant::now();
    let sync_every = Duration::from_millis(config.journal.sync_interval_ms);
    let mut result = Ok(());
    let mut mode_open = true;
    let no_contact_limit = config.safety.stop_after_no_contact();
    let mut last_contact = Instant::now();
    loop {
        tokio::select! {
            () = shutdown.cancelled() => break,
            update = tracks_rx.recv() => match update {
                Some(mut update) => {
                    update.timings.capture_to_publish_us = u32::try_from(now_us().saturating_sub(update.captured_at_us)).unwrap_or(u32::MAX);
                    // CPU time of this worker thread: the journal append and the put
                    // (which does not yield on an uncongested link).
                    let cpu = CpuTimer::start();
                    if let Err(error) = link.send_tracks(update).await {
                        tracing::warn!(robot_id = %robot_id, %error, "track update not sent");
                    }
                    shared.stages.record(Stage::Publish, cpu.elapsed_us());
                }
                None => {
                    tracing::error!(robot_id = %robot_id, "the vision thread ended");
                    result = Err(PipelineError::Thread { what: "vision", message: "ended early".into() });
                    break;
                }
            },
            changed = mode_rx.changed(), if mode_open => match changed {
                Ok(()) => {
                    // The link reconciles the MCU to it (and keeps doing so after a
                    // reboot, a reconnect or a refusal); a stop in force wins.
                    let mode = *mode_rx.borrow_and_update();
                    if !shared.stopped() {
                        mcu.want_mode(mode);
                    }
                }
                Err(_) => mode_open = false,
            },
            intake = intake.next() => match intake {
                Some(Intake::Command(command)) => {
                    let desired_mode = *mode_rx.borrow();
                    // A stop must not set a mode first (the robot would move before it stops).
                    let restore = (!matches!(command.action, CommandAction::Stop)).then_some(desired_mode);
                    operator_contact(&robot_id, &mut last_contact, &shared, &mcu, restore).await;
                    handle_command(command, &link, &mcu, &shared, &requests_tx, desired_mode).await;
                }
                Some(Intake::Rejected { command, reason, detail }) => {
                    // A stale command (old, or for another robot) is no sign of an operator now.
                    if reason != RejectReason::StaleCommand {
                        let desired_mode = *mode_rx.borrow();
                        operator_contact(&robot_id, &mut last_contact, &shared, &mcu, Some(desired_mode)).await;
                    }
                    record(&link, &command);
                    ack(&link, &command, AckOutcome::Rejected { reason, detail }).await;
                }
                Some(Intake::Malformed(_)) => {}
                None => break, // the session closed
            },
            _ = status_tick.tick() => {
                if let Some(limit) = no_contact_limit
                    && last_contact.elapsed() >= limit
                    && !shared.contact_stop.swap(true, Ordering::SeqCst)
                {
                    tracing::warn!(robot_id = %robot_id, silent_s = last_contact.elapsed().as_secs(), "no operator contact; stopping the robot");
                    if let Err(error) = mcu.stop().await {
                        tracing::warn!(robot_id = %robot_id, %error, "mcu stop for lost operator contact failed");
                    }
                }
                let status = build_status(&robot_id, &shared, &mcu);
                let due = match &last_status {
                    None => true,
                    Some((previous, at)) => at.elapsed() >= STATUS_PERIOD || status_changed(previous, &status),
                };
                if due {
                    if let Err(error) = link.send_status(status.clone()).await {
                        tracing::warn!(robot_id = %robot_id, %error, "status not sent");
                    }
                    last_status = Some((status, Instant::now()));
                }
                if last_sync.elapsed() >= sync_every {
                    last_sync = Instant::now();
                    if let Err(error) = lock(&journal).sync() {
                        tracing::warn!(robot_id = %robot_id, %error, "journal sync failed");
                    }
                }
            }
        }
    }

    // Shutdown: the MCU stops first, then the threads, the journal, liveliness.
    tracing::info!(robot_id = %robot_id, "edge pipeline stopping");
    shared.operator_stop.store(true, Ordering::SeqCst);
    if let Err(error) = mcu.stop().await {
        tracing::warn!(robot_id = %robot_id, %error, "mcu stop on shutdown failed");
    }
    threads_stop.store(true, Ordering::SeqCst);
    drop(requests_tx);
    for (name, thread) in [("capture", capture), ("vision", vision), ("detect", detect)] {
        let joined = tokio::task::spawn_blocking(move || thread.join().is_ok())
            .await
            .unwrap_or(false);
        if !joined {
            tracing::error!(robot_id = %robot_id, thread = name, "thread panicked");
        }
    }
    // Track updates already made still go into the journal.
    while let Ok(update) = tracks_rx.try_recv() {
        let _ = link.send_tracks(update).await;
    }
    link_cancel.cancel();
    let _ = mcu_task.await;
    mcu_cancel.cancel();
    if let Some(handle) = sim_handle {
        handle.join().await;
    }
    server_cancel.cancel();
    let _ = server.await;
    match Arc::try_unwrap(link) {
        Ok(link) => link.close().await?,
        Err(_) => {
            tracing::error!(robot_id = %robot_id, "edge link still shared at shutdown; journal not flushed")
        }
    }
    tracing::info!(robot_id = %robot_id, "edge pipeline stopped");
    result
}

pub(crate) fn elapsed_us(since: Instant) -> u32 {
    u32::try_from(since.elapsed().as_micros()).unwrap_or(u32::MAX)
}

/// An operator reached the edge: the no-contact clock restarts, and a no-contact stop
/// ends; the robot takes `restore` mode again (the override wins) unless an operator
/// stop is in force.
async fn operator_contact(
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

/// Lowers the calling thread's scheduling priority by `nice` (a failure is logged:
/// the thread still runs, only at the normal priority).
fn lower_priority(nice: i32) {
    // SAFETY: gettid has no preconditions; setpriority on our own thread id.
    let rc = unsafe {
        let tid = libc::gettid();
        libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, nice)
    };
    if rc != 0 {
        let error = std::io::Error::last_os_error();
        tracing::warn!(%error, nice, "cannot lower the detector thread's priority");
    }
}

fn spawn_thread(
    what: &'static str,
    body: impl FnOnce() + Send + 'static,
) -> Result<JoinHandle<()>, PipelineError> {
    std::thread::Builder::new()
        .name(format!("edge-{what}"))
        .spawn(body)
        .map_err(|e| PipelineError::Thread {
            what,
            message: e.to_string(),
        })
}

fn record(link: &EdgeLink, command: &Command) {
    if let Err(error) = link.record_command(command) {
        tracing::warn!(command_id = %command.command_id, %error, "command not journaled");
    }
}

async fn ack(link: &EdgeLink, command: &Command, outcome: AckOutcome) {
    tracing::info!(command_id = %command.command_id, ?outcome, "command acked");
    let ack = CommandAck {
        robot_id: command.robot_id.clone(),
        seq: 0,
        command_id: command.command_id.clone(),
        acked_at_us: now_us(),
        outcome,
    };
    if let Err(error) = link.send_ack(ack).await {
        tracing::warn!(command_id = %command.command_id, %error, "ack not sent");
    }
}

async fn ask_vision(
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
    match answer.await {
        Ok(Ok(())) => AckOutcome::Accepted,
        Ok(Err((reason, detail))) => AckOutcome::Rejected { reason, detail },
        Err(_) => AckOutcome::Rejected {
            reason: RejectReason::Unavailable,
            detail: "the vision thread has stopped".into(),
        },
    }
}

/// Acts on one checked command, journaling it first and acking it exactly once.
async fn handle_command(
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
                Err(error) => AckOutcome::Rejected {
                    reason: RejectReason::Unavailable,
                    detail: error.to_string(),
                },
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
    ack(link, &command, outcome).await;
}

fn apply_stream_change(settings: &mut StreamSettings, change: &StreamChange) {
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

fn build_status(robot_id: &RobotId, shared: &Shared, mcu: &McuLink) -> RobotStatus {
    let link = mcu.status().borrow().clone();
    let vision = *lock(&shared.vision);
    let operator_stop = shared.operator_stop.load(Ordering::SeqCst);
    let safety_stop = shared
        .contact_stop
        .load(Ordering::SeqCst)
        .then_some(SafetyStop::NoOperatorContact);
    let mut controller = vision.controller;
    // Nothing reaches the actuators unless the link lets Drives out.
    if operator_stop || safety_stop.is_some() || !link.drive_allowed {
        controller = ControllerOutput {
            yaw_rate: 0.0,
            forward_speed: 0.0,
            engaged: false,
        };
    }
    RobotStatus {
        robot_id: robot_id.clone(),
        seq: 0,
        sent_at_us: now_us(),
        mode: link
            .telemetry
            .map(|t| DriveMode::from(t.mode_in_force))
            .unwrap_or(DriveMode::Idle),
        battery: link.telemetry.map(|t| Battery {
            voltage_v: f32::from(t.battery_mv) / 1000.0,
            percent: None,
        }),
        rates: vision.rates,
        camera: vision.camera,
        mcu: link.to_wire(),
        controller,
        locked_track_id: vision.locked_track_id,
        stream: *lock(&shared.stream),
        operator_stop,
        safety_stop,
        frames_over_budget: shared.frames_over_budget.load(Ordering::Relaxed),
    }
}

/// A status worth sending before the next 1 Hz tick: anything but stamps, rates,
/// battery and the controller's continuous outputs changed.
fn status_changed(a: &RobotStatus, b: &RobotStatus) -> bool {
    a.mode != b.mode
        || a.camera != b.camera
        || a.mcu != b.mcu
        || a.controller.engaged != b.controller.engaged
        || a.locked_track_id != b.locked_track_id
        || a.stream != b.stream
        || a.operator_stop != b.operator_stop
        || a.safety_stop != b.safety_stop
}

// ---------------------------------------------------------------------------
// Capture thread

enum Capture {
    Synthetic {
        source: Box<SyntheticSource>,
        base: CameraPose,
        fps: f64,
    },
    Device(Box<dyn FrameSource>),
}

fn open_capture(spec: &SourceSpec) -> Result<Capture, SourceError> {
    Ok(match spec {
        SourceSpec::Synthetic(name) => {
            let source = Box::new(SyntheticSource::new(name)?);
            let base = source.scenario.pose(0);
            let fps = f64::from(source.scenario.scene.camera.fps.max(1.0));
            Capture::Synthetic { source, base, fps }
        }
        other => Capture::Device(other.open(OPEN_TIMEOUT)?),
    })
}

fn set_camera(shared: &Shared, state: LinkState) {
    let mut vision = lock(&shared.vision);
    if vision.camera != state {
        tracing::info!(camera = ?state, "camera state");
        vision.camera = state;
    }
}

fn capture_loop(
    spec: SourceSpec,
    pacing: SyntheticPacing,
    pose: Option<watch::Receiver<SimSnapshot>>,
    frames: std_mpsc::SyncSender<Captured>,
    shared: &Shared,
    stop: &AtomicBool,
) {
    let mut capture: Option<Capture> = None;
    let mut next_at = Instant::now();
    while !stop.load(Ordering::SeqCst) {
        let Some(current) = capture.as_mut() else {
            match open_capture(&spec) {
                Ok(opened) => {
                    set_camera(shared, LinkState::Connected);
                    capture = Some(opened);
                }
                Err(error) => {
                    tracing::warn!(%error, "camera not available; retrying");
                    set_camera(shared, LinkState::Reconnecting);
                    std::thread::sleep(CAMERA_RETRY);
                }
            }
            continue;
        };
        // Pace a synthetic scene or a recorded video at its frame rate, as a camera
        // would deliver it (a live camera paces itself).
        let period = match current {
            Capture::Synthetic { fps, .. } => Some(Duration::from_secs_f64(1.0 / *fps)),
            Capture::Device(source) => source.frame_period(),
        };
        if pacing == SyntheticPacing::CameraRate
            && let Some(period) = period
        {
            let now = Instant::now();
            if next_at > now {
                std::thread::sleep(next_at - now);
            }
            next_at = next_at.max(now) + period;
        }
        let started = Instant::now();
        let cpu = CpuTimer::start();
        let read = match current {
            Capture::Synthetic { source, base, .. } => {
                if let Some(pose) = &pose {
                    let robot = pose.borrow().pose;
                    source.set_pose(CameraPose {
                        x_m: base.x_m + robot.x_m as f32,
                        z_m: base.z_m + robot.y_m as f32,
                        yaw_deg: base.yaw_deg + robot.heading_rad.to_degrees() as f32,
                        ..*base
                    });
                }
                source.next_frame()
            }
            Capture::Device(source) => source.next_frame(),
        };
        let captured_at_us = now_us();
        let capture_us = elapsed_us(started);
        let capture_cpu_us = cpu.elapsed_us();
        // Unpaced (the benchmark), the source waits for room rather than render frames
        // only to drop them; a camera never waits.
        let unpaced =
            pacing == SyntheticPacing::Unpaced && matches!(current, Capture::Synthetic { .. });
        match read {
            Ok(Some(frame)) if unpaced => match frames.send(Captured {
                frame,
                captured_at_us,
                capture_us,
            }) {
                Ok(()) => shared.stages.record(Stage::Capture, capture_cpu_us),
                Err(_) => return,
            },
            Ok(Some(frame)) => match frames.try_send(Captured {
                frame,
                captured_at_us,
                capture_us,
            }) {
                Ok(()) => shared.stages.record(Stage::Capture, capture_cpu_us),
                Err(std_mpsc::TrySendError::Full(_)) => {
                    shared.stages.record(Stage::Capture, capture_cpu_us);
                    shared.frames_dropped.fetch_add(1, Ordering::Relaxed);
                }
                Err(std_mpsc::TrySendError::Disconnected(_)) => return,
            },
            Ok(None) => {
                tracing::info!("frame source ended; reopening");
                capture = None;
            }
            Err(error) => {
                tracing::warn!(%error, "camera read failed; reopening");
                set_camera(shared, LinkState::Reconnecting);
                capture = None;
                std::thread::sleep(CAMERA_RETRY);
            }
        }
    }
}

// ---------------------------------------------------------------------------
// Vision thread

struct VisionContext {
    robot_id: RobotId,
    class_names: Vec<String>,
    detect_jobs: Arc<LatestSlot<detector::DetectJob>>,
    detected: std_mpsc::Receiver<detector::Detected>,
    detect_every: u32,
    control: ControlConfig,
    shared: Arc<Shared>,
    link: Arc<EdgeLink>,
    mcu: McuLink,
    mode_tx: watch::Sender<Mode>,
    tracks_tx: mpsc::Sender<TrackUpdate>,
}

struct Rates {
    since: Instant,
    frames: u32,
    detections: u32,
    streamed: u32,
    captured_dropped_at: u64,
}

fn vision_loop(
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

    while !stop.load(Ordering::SeqCst) {
        // Requests between frames: selections apply to the next frame.
        while let Ok(request) = requests.try_recv() {
            match request {
                VisionRequest::SelectTrack(track_id, reply) => {
                    let answer = core
                        .select_track(track_id)
                        .map_err(|error| (RejectReason::UnknownTrack, error.to_string()));
                    let _ = reply.send(answer);
                }
                VisionRequest::SelectRegion(region, reply) => pending_region.push((region, reply)),
                VisionRequest::Release(reply) => {
                    core.release();
                    let _ = reply.send(Ok(()));
                }
            }
        }
        let captured = match frames.recv_timeout(Duration::from_millis(100)) {
            Ok(captured) => captured,
            Err(std_mpsc::RecvTimeoutError::Timeout) => continue,
            Err(std_mpsc::RecvTimeoutError::Disconnected) => return,
        };
        // Owned here; the detector thread gets a second handle, never a copy.
        let frame = Arc::new(captured.frame);
        let image = image_size(&frame);
        for (region, reply) in pending_region.drain(..) {
            let answer = core
                .select_region(&frame, region)
                .map(drop)
                .map_err(|error| (RejectReason::InvalidArgument, error.to_string()));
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
                    tracing::warn!(%error, frame_seq = detected.frame_seq, "detector failed on a frame");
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
        let update = TrackUpdate {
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
        if ctx.tracks_tx.try_send(update).is_err() {
            tracing::warn!("track update queue full; update dropped");
        }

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
                Err(error) => tracing::warn!(%error, "jpeg encoding failed"),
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
        let _ = reply.send(Err((
            RejectReason::Unavailable,
            "the edge is shutting down".into(),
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
