//! The edge service (`seatrack edge`): capture -> detector -> candidate tracks -> the
//! locked CamShift+Kalman track -> controller -> MCU, with everything the shore needs
//! published over Zenoh and journaled.
//!
//! Threads: **capture** (its own OS thread, paced at the scenario's rate for `sim`)
//! hands frames to the **vision** thread through a bounded queue of 2 (a full queue
//! drops the new frame: capture never waits). The vision thread runs the locked
//! tracker and the controller on every frame, drives the MCU (latest-wins, never
//! waits), journals the frame's `TrackUpdate` and hands it to the link's tracks
//! uplink (its own thread puts it: `link::publisher`), then hands every `detect_every`-th frame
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
//! The async side journals status and acks and hands them to their uplinks the same
//! way (neither side ever waits on the network, so a congested uplink cannot hold a
//! command back), handles commands, and runs the MCU link, the simulator and the
//! journal queryable.
//! **Invariant:** a `Stop` reaches the MCU before its ack is sent, and on shutdown the
//! MCU is stopped before the journal is flushed and the liveliness token withdrawn.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, mpsc as std_mpsc};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

mod capture;
mod commands;
mod detector;
mod status;
mod vision;

use capture::capture_loop;
use commands::{ack, handle_command, operator_contact, record};
use status::{build_status, status_changed};
use vision::{VisionContext, vision_loop};

use seatrack_common::wire::{
    BoxNorm, CommandAction, ControllerOutput, LinkState, Rejection, RobotStatus, StageRates,
    StreamSettings,
};
use tokio::sync::{oneshot, watch};
use tokio_util::sync::CancellationToken;

use crate::config::EdgeConfig;
use crate::link::commands::{CommandIntake, Intake};
use crate::link::journal::{JournalError, SharedJournal};
use crate::link::journal_server;
use crate::link::latest::LatestSlot;
use crate::link::publisher::{EdgeLink, LinkError};
use crate::robot::mcu::Mode;
use crate::robot::mcu_link::{McuLink, McuLinkConfig};
use crate::robot::sim::{self, SimConfig, SimConnector};
use crate::robot::transport::{Connector, McuSpec, McuSpecError};
use crate::stages::StageStats;
use crate::vision::detect::DetectError;
use crate::vision::frame::Frame;
use crate::vision::source::{SourceError, SourceSpec};

/// Frames waiting between capture and vision; more are dropped at capture.
const FRAME_QUEUE: usize = 2;
/// How often the status is checked for changes (it is sent at 1 Hz regardless).
const STATUS_POLL: Duration = Duration::from_millis(100);
const STATUS_PERIOD: Duration = Duration::from_secs(1);
/// How much nicer (lower priority) than the rest of the process the detector
/// thread runs (`setpriority` on the thread; Linux nice values are per thread).
pub const DETECTOR_NICE: i32 = 10;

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

type Reply = oneshot::Sender<Result<(), Rejection>>;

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
    let journal = SharedJournal::open(&config.journal.dir, config.journal.caps())?;
    // fsync on the journal's own thread, never in this loop or under the append lock.
    let journal_syncer =
        journal.spawn_syncer(Duration::from_millis(config.journal.sync_interval_ms))?;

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
    let (mcu, mcu_task) = McuLink::spawn(connector, McuLinkConfig::default(), link_cancel.clone());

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
    // Dropped when the vision thread returns: the loop below notices an early end.
    let (vision_alive, mut vision_ended) = oneshot::channel::<()>();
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
        };
        let stop = threads_stop.clone();
        spawn_thread("vision", move || {
            let _alive = vision_alive;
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
    let mut result = Ok(());
    let mut mode_open = true;
    let no_contact_limit = config.safety.stop_after_no_contact();
    let mut last_contact = Instant::now();
    loop {
        tokio::select! {
            () = shutdown.cancelled() => break,
            _ = &mut vision_ended => {
                tracing::error!(robot_id = %robot_id, "the vision thread ended");
                result = Err(PipelineError::Thread { what: "vision", message: "ended early".into() });
                break;
            }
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
                Some(Intake::Rejected { command, rejection }) => {
                    // No sign of an operator: the shore sends only commands that pass
                    // these checks, so a refused one is stale (old, or for another
                    // robot) or from something else, and must neither hold off the
                    // no-contact stop nor end it (which restores the mode: a refused
                    // stop made the robot move).
                    record(&link, &command);
                    ack(&link, &command, rejection.into());
                }
                Some(Intake::Replayed { command, rejection }) => {
                    record(&link, &command);
                    ack(&link, &command, rejection.into());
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
                    if let Err(error) = link.send_status(status.clone()) {
                        tracing::warn!(robot_id = %robot_id, %error, "status not journaled; sent live only");
                    }
                    last_status = Some((status, Instant::now()));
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
    link_cancel.cancel();
    let _ = mcu_task.await;
    mcu_cancel.cancel();
    if let Some(handle) = sim_handle {
        handle.join().await;
    }
    server_cancel.cancel();
    let _ = server.await;
    journal_syncer.stop();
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
