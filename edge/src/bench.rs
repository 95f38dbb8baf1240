//! `seatrack edge --bench SECONDS`: the whole edge pipeline (`pipeline::run`), the
//! process pinned to one core, publishing to a subscriber in the same process over
//! loopback Zenoh.
//!
//! On a recorded source (an OTB folder or a video file: real footage, where the COCO
//! detector finds people to lock) it makes one measurement, [`RecordedReport`]: the
//! pipeline paced at the recording's frame rate, with the detector's rate and cost
//! and how many track updates carried a lock. A recording shorter than the run loops.
//!
//! On the synthetic source, [`BenchReport`]:
//! Five measurements in one command, so their ratios hold on a noisy machine:
//! 1. **baseline**: the synthetic renderer alone (`SyntheticSource::next_frame` in a
//!    loop), the cost of producing frames at all; rendering is part of the synthetic
//!    source and so also inside the pipeline's capture stage.
//! 2. **unpaced**: the pipeline with the source rendering the next frame as soon as
//!    the vision thread's queue has room; frames per second through the vision thread
//!    (= track updates the subscriber receives), per-stage ms.
//! 3. **paced**: the pipeline at the scenario camera's rate (30 fps), for the
//!    capture -> `TrackUpdate` latency a subscriber sees (unpaced, every frame waits
//!    in the full queue, which measures the queue, not the pipeline).
//! 4. **diagnostic**: paced, with only the capture thread (the synthetic render)
//!    moved to the other core: how much of the latency is the render preempting the
//!    pipeline on the shared core.
//! 5. **congested**: paced, streaming full-size JPEGs at 30 fps to a shore whose frame
//!    subscriber has stopped (its link's receiver blocks, so that link backs up), with
//!    the two-link priority split: the track latency under frame congestion.

use std::fmt;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use seatrack_common::keys::Topic;
use seatrack_common::session::{ZenohSettings, open_listening};
use seatrack_common::time::now_us;
use seatrack_common::wire::{self, TrackUpdate};
use tokio_util::sync::CancellationToken;

use crate::config::{EdgeConfig, SyntheticPacing};
use crate::pipeline::{self, PipelineError};
use crate::stages::{CpuTimer, Stage, StageTotals};
use crate::vision::source::{FrameSource, SourceError, SourceSpec, SyntheticSource};

/// Time the pipeline runs before the measured window (model load, first frames).
const WARM_UP: Duration = Duration::from_secs(3);
/// The CPU everything is pinned to.
const CPU: usize = 0;

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(
        "the benchmark runs on the synthetic sea (sim, sim:NAME), an OTB folder or a video file, not {0:?}"
    )]
    Unsupported(String),
    #[error(transparent)]
    Source(#[from] SourceError),
    #[error("cannot pin the process to one cpu: {0}")]
    Pin(std::io::Error),
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    #[error("the pipeline did not come up")]
    NotStarted,
}

/// One pipeline run's figures over the measured window.
#[derive(Debug, Clone)]
pub struct RunFigures {
    pub seconds: f64,
    /// CPU seconds the whole process (every thread: pipeline, Zenoh on both sides,
    /// the subscriber) used in the window; all of it on the one pinned core.
    pub cpu_seconds: f64,
    /// Track updates the subscriber received per second (one per processed frame).
    pub fps: f64,
    /// Frames the capture stage produced per second (processed or dropped).
    pub capture_fps: f64,
    pub frames_streamed: u64,
    pub stages: StageTotals,
    pub frames: u64,
    /// Track updates that carried a locked target (`locked_track_id`), of `frames`.
    pub locked: u64,
    /// Where the slowest updates' time went (those at or above the p99 latency).
    pub tail: Tail,
    /// Capture -> received by the subscriber, milliseconds.
    pub latency_p50_ms: f64,
    pub latency_p99_ms: f64,
    pub latency_max_ms: f64,
    /// The machine's load average (`/proc/loadavg`) just before and after the window.
    pub load_before: String,
    pub load_after: String,
}

/// The updates at or above the p99 latency, split by the timings each carries
/// (`TrackUpdate::timings`): means, milliseconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct Tail {
    pub updates: usize,
    /// The vision thread's wall time on the frame (candidates and the tracker).
    pub track_ms: f64,
    /// Capture timestamp to the hand-off to the tracks uplink (the track above,
    /// then the controller and the journal append, all on the vision thread).
    pub to_publish_ms: f64,
    /// Hand-off to the uplink to the subscriber's callback (the uplink thread's
    /// put, Zenoh on both sides).
    pub transport_ms: f64,
    /// Of these updates, how many came from a frame the detector's results were
    /// folded in on (`timings.detect_us` set).
    pub with_detection: usize,
}

/// One track update as the subscriber received it.
#[derive(Debug, Clone, Copy)]
struct Arrival {
    latency_us: i64,
    track_us: u32,
    to_publish_us: u32,
    detection: bool,
}

impl Tail {
    fn of(arrivals: &[Arrival], p99_us: i64) -> Tail {
        let tail: Vec<&Arrival> = arrivals.iter().filter(|a| a.latency_us >= p99_us).collect();
        let n = tail.len().max(1) as f64;
        let mean = |f: &dyn Fn(&Arrival) -> f64| tail.iter().map(|a| f(a)).sum::<f64>() / n;
        Tail {
            updates: tail.len(),
            track_ms: mean(&|a| f64::from(a.track_us) / 1000.0),
            to_publish_ms: mean(&|a| f64::from(a.to_publish_us) / 1000.0),
            transport_ms: mean(&|a| (a.latency_us - i64::from(a.to_publish_us)) as f64 / 1000.0),
            with_detection: tail.iter().filter(|a| a.detection).count(),
        }
    }
}

/// What `seatrack edge --bench` prints.
#[derive(Debug, Clone)]
pub struct BenchReport {
    pub scenario: String,
    pub setup: Setup,
    pub render_fps: f64,
    /// Wall-clock and CPU milliseconds per rendered frame.
    pub render_ms: f64,
    pub render_cpu_ms: f64,
    pub unpaced: RunFigures,
    pub paced: RunFigures,
    /// Paced, with the capture thread (the synthetic render) on the other core: a
    /// diagnostic of how much of the latency is the render preempting the pipeline.
    /// `None` on a machine with one CPU.
    pub render_elsewhere: Option<RunFigures>,
    /// Paced, streaming full-size frames at 30 fps into a stalled frame link.
    pub congested: RunFigures,
}

/// Pins every thread of this process (and so every thread they start later) to `cpu`.
pub fn pin_process_to(cpu: usize) -> std::io::Result<()> {
    pin_threads(cpu, |_| true)
}

/// Pins the threads of this process whose name (`/proc/self/task/<tid>/comm`)
/// `chosen` accepts to `cpu`.
fn pin_threads(cpu: usize, chosen: impl Fn(&str) -> bool) -> std::io::Result<()> {
    // SAFETY: cpu_set_t is plain data; CPU_ZERO/CPU_SET only write inside it.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    unsafe {
        libc::CPU_ZERO(&mut set);
        libc::CPU_SET(cpu, &mut set);
    }
    for entry in std::fs::read_dir("/proc/self/task")? {
        let entry = entry?;
        let Some(tid) = entry
            .file_name()
            .to_str()
            .and_then(|s| s.parse::<libc::pid_t>().ok())
        else {
            continue;
        };
        let name = std::fs::read_to_string(entry.path().join("comm")).unwrap_or_default();
        if !chosen(name.trim_end()) {
            continue;
        }
        // SAFETY: a valid set of the right size; a thread that ended meanwhile gives ESRCH.
        let rc =
            unsafe { libc::sched_setaffinity(tid, std::mem::size_of::<libc::cpu_set_t>(), &set) };
        if rc != 0 {
            let error = std::io::Error::last_os_error();
            if error.raw_os_error() != Some(libc::ESRCH) {
                return Err(error);
            }
        }
    }
    Ok(())
}

/// The pipeline every run of one bench shares: its detector, how often it runs, the
/// JPEG stream's rate.
#[derive(Debug, Clone)]
pub struct Setup {
    /// The detector model the pipeline ran.
    pub model: String,
    pub detect_every: u32,
    pub stream_max_fps: f32,
}

impl Setup {
    fn of(config: &EdgeConfig) -> Setup {
        Setup {
            model: config
                .detector_choice(&SourceSpec::parse(&config.source))
                .model
                .display()
                .to_string(),
            detect_every: config.detect_every,
            stream_max_fps: config.stream.max_fps,
        }
    }
}

impl fmt::Display for Setup {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "detector {} every {} frames (on its own thread at nice +{}), JPEG at {} fps, one core (cpu {CPU}), loopback subscriber",
            self.model,
            self.detect_every,
            crate::pipeline::DETECTOR_NICE,
            self.stream_max_fps
        )
    }
}

/// What `seatrack edge --bench` measured: on the synthetic sea or on a recording.
#[derive(Debug, Clone)]
pub enum Report {
    Synthetic(Box<BenchReport>),
    Recorded(Box<RecordedReport>),
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Report::Synthetic(report) => report.fmt(f),
            Report::Recorded(report) => report.fmt(f),
        }
    }
}

/// `seatrack edge --bench` on a recorded source.
#[derive(Debug, Clone)]
pub struct RecordedReport {
    pub source: String,
    pub setup: Setup,
    /// The recording's frame rate, at which its frames are delivered.
    pub frame_rate: f64,
    pub paced: RunFigures,
}

impl fmt::Display for RecordedReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "edge pipeline benchmark: {} at its {:.1} fps, {}",
            self.source, self.frame_rate, self.setup
        )?;
        write!(f, "{}", self.paced)
    }
}

/// Runs the measurements for the configured source, each pipeline run for `window`
/// after a warm-up.
pub async fn run(config: EdgeConfig, window: Duration) -> Result<Report, BenchError> {
    match SourceSpec::parse(&config.source) {
        SourceSpec::Synthetic(scenario) => Ok(Report::Synthetic(Box::new(
            run_synthetic(config, scenario, window).await?,
        ))),
        spec @ (SourceSpec::Otb(_) | SourceSpec::File(_)) => Ok(Report::Recorded(Box::new(
            run_recorded(config, spec, window).await?,
        ))),
        _ => Err(BenchError::Unsupported(config.source.clone())),
    }
}

/// The pipeline on a recording, paced at its frame rate. A recording shorter than the
/// warm-up and `window` loops: the edge reopens a source that ended, the scene jumps
/// back to its first frame, and the lock is re-acquired there, as after any loss.
async fn run_recorded(
    config: EdgeConfig,
    spec: SourceSpec,
    window: Duration,
) -> Result<RecordedReport, BenchError> {
    let frame_rate = spec
        .open(Duration::from_secs(10))?
        .frame_period()
        .map_or(30.0, |period| 1.0 / period.as_secs_f64().max(1e-3));
    pin_process_to(CPU).map_err(BenchError::Pin)?;
    let paced = run_paced(&config, window).await?;
    Ok(RecordedReport {
        source: config.source.clone(),
        setup: Setup::of(&config),
        frame_rate,
        paced,
    })
}

/// The synthetic sea's five measurements.
async fn run_synthetic(
    config: EdgeConfig,
    scenario: String,
    window: Duration,
) -> Result<BenchReport, BenchError> {
    // Before pinning: afterwards the process sees one CPU.
    let two_cpus = std::thread::available_parallelism().is_ok_and(|n| n.get() >= 2);
    pin_process_to(CPU).map_err(BenchError::Pin)?;

    let (render_fps, render_ms, render_cpu_ms) = {
        let mut source = SyntheticSource::new(&scenario)?;
        tokio::task::spawn_blocking(move || -> Result<(f64, f64, f64), SourceError> {
            let started = Instant::now();
            let cpu = CpuTimer::start();
            let mut frames = 0u64;
            while started.elapsed() < window.min(Duration::from_secs(5)) {
                source.next_frame()?;
                frames += 1;
            }
            let cpu_ms = f64::from(cpu.elapsed_us()) / 1000.0;
            let seconds = started.elapsed().as_secs_f64();
            Ok((
                frames as f64 / seconds,
                seconds * 1000.0 / frames as f64,
                cpu_ms / frames as f64,
            ))
        })
        .await
        .map_err(|_| BenchError::NotStarted)??
    };

    let unpaced = run_pipeline(
        &config,
        SyntheticPacing::Unpaced,
        window,
        Frames::Read,
        None,
    )
    .await?;
    let paced = run_paced(&config, window).await?;
    // Full-size, high-quality frames into a frame link that has backed up.
    let mut heavy = config.clone();
    heavy.stream.scale = 1.0;
    heavy.stream.jpeg_quality = 95;
    heavy.stream.max_fps = 30.0;
    // Diagnostic: the synthetic render (the capture thread) moved to the other core.
    let render_elsewhere = if two_cpus {
        Some(
            run_pipeline(
                &config,
                SyntheticPacing::CameraRate,
                window,
                Frames::Read,
                Some(CPU + 1),
            )
            .await?,
        )
    } else {
        None
    };
    let congested = run_pipeline(
        &heavy,
        SyntheticPacing::CameraRate,
        window,
        Frames::StalledOnTheirOwnLink,
        None,
    )
    .await?;
    Ok(BenchReport {
        scenario,
        setup: Setup::of(&config),
        render_fps,
        render_ms,
        render_cpu_ms,
        unpaced,
        paced,
        render_elsewhere,
        congested,
    })
}

/// The 1, 5 and 15 minute load averages (`/proc/loadavg`), or `unknown`.
pub fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|text| {
            text.split_whitespace()
                .take(3)
                .collect::<Vec<_>>()
                .join(" ")
        })
        .filter(|load| !load.is_empty())
        .unwrap_or_else(|| "unknown".to_owned())
}

/// CPU seconds of the whole process so far.
fn process_cpu_s() -> f64 {
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid timespec to write into; the clock id is a constant Linux provides.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut now) };
    if rc != 0 {
        return f64::NAN;
    }
    now.tv_sec as f64 + now.tv_nsec as f64 / 1e9
}

impl RunFigures {
    /// Frames per CPU second of the process: the rate on a core of its own.
    pub fn fps_per_cpu_second(&self) -> f64 {
        self.frames as f64 / self.cpu_seconds
    }
}

async fn open(settings: ZenohSettings) -> Result<zenoh::Session, BenchError> {
    let config = settings
        .to_config()
        .map_err(|e| BenchError::Zenoh(e.to_string()))?;
    zenoh::open(config)
        .await
        .map_err(|e| BenchError::Zenoh(e.to_string()))
}

#[derive(Default)]
struct Received {
    arrivals: Vec<Arrival>,
    locked: u64,
}

/// How the shore takes the frame stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Frames {
    /// One link, frames read as they come.
    Read,
    /// Two links split by priority (`?prio=1-5`, `?prio=6-7`, `max_links = 2`) and a
    /// shore that stops reading frames (a one-slot FIFO never drained): the frame link
    /// backs up, as a congested radio link does.
    StalledOnTheirOwnLink,
}

/// The pipeline at the source's own rate, frames read as they come: the run whose
/// latency a subscriber sees.
async fn run_paced(config: &EdgeConfig, window: Duration) -> Result<RunFigures, BenchError> {
    run_pipeline(
        config,
        SyntheticPacing::CameraRate,
        window,
        Frames::Read,
        None,
    )
    .await
}

async fn run_pipeline(
    config: &EdgeConfig,
    pacing: SyntheticPacing,
    window: Duration,
    frames_taken: Frames,
    capture_cpu: Option<usize>,
) -> Result<RunFigures, BenchError> {
    // The edge listens on a port zenoh picks; the shore connects to the one it got.
    let any_port = vec!["tcp/127.0.0.1:0".to_owned()];
    let edge_settings = match frames_taken {
        Frames::Read => ZenohSettings::loopback(any_port, vec![]),
        Frames::StalledOnTheirOwnLink => ZenohSettings {
            max_links: Some(2),
            ..ZenohSettings::loopback(any_port, vec![])
        },
    };
    let (edge_session, endpoint) = open_listening(&edge_settings)
        .await
        .map_err(|e| BenchError::Zenoh(e.to_string()))?;
    let shore_settings = match frames_taken {
        Frames::Read => ZenohSettings::loopback(vec![], vec![endpoint]),
        Frames::StalledOnTheirOwnLink => ZenohSettings::loopback_split_by_priority(&endpoint),
    };
    let shore = open(shore_settings).await?;
    let received = Arc::new(Mutex::new(Received::default()));
    let tracks = {
        let received = received.clone();
        shore
            .declare_subscriber(config.robot_id.key(Topic::Tracks).to_string())
            .callback(move |sample| {
                let at = now_us();
                if let Ok(update) = wire::decode::<TrackUpdate>(&sample.payload().to_bytes()) {
                    let mut received = received.lock().unwrap_or_else(|p| p.into_inner());
                    received.arrivals.push(Arrival {
                        latency_us: at - update.captured_at_us,
                        track_us: update.timings.track_us,
                        to_publish_us: update.timings.capture_to_publish_us,
                        detection: update.timings.detect_us.is_some(),
                    });
                    received.locked += u64::from(update.locked_track_id.is_some());
                }
            })
            .await
            .map_err(|e| BenchError::Zenoh(e.to_string()))?
    };
    let frames_streamed = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let (stall_tx, stall_rx) = std::sync::mpsc::sync_channel::<()>(0);
    let frames = {
        let frames_streamed = frames_streamed.clone();
        let stall = Mutex::new(stall_rx);
        shore
            .declare_subscriber(config.robot_id.key(Topic::Frame).to_string())
            .callback(move |_| {
                frames_streamed.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if frames_taken == Frames::StalledOnTheirOwnLink {
                    // Blocks this link's receiver until the run ends (the sender drops).
                    let _ = stall.lock().unwrap_or_else(|p| p.into_inner()).recv();
                }
            })
            .await
            .map_err(|e| BenchError::Zenoh(e.to_string()))?
    };

    let mut config = config.clone();
    config.synthetic_pacing = pacing;
    let shutdown = CancellationToken::new();
    let (observed_tx, observed_rx) = tokio::sync::oneshot::channel();
    let service = tokio::spawn(pipeline::run_observed(
        config,
        edge_session.clone(),
        shutdown.clone(),
        move |observed| {
            let _ = observed_tx.send(observed);
        },
    ));
    let Ok(observed) = observed_rx.await else {
        return Err(match service.await {
            Ok(Err(error)) => error.into(),
            _ => BenchError::NotStarted,
        });
    };
    if let Some(cpu) = capture_cpu {
        pin_threads(cpu, |name| name == "edge-capture").map_err(BenchError::Pin)?;
    }
    tokio::time::sleep(WARM_UP).await;

    let take = |received: &Mutex<Received>| {
        std::mem::take(&mut *received.lock().unwrap_or_else(|p| p.into_inner()))
    };
    take(&received);
    let stages_before = observed.stages.snapshot();
    let streamed_before = frames_streamed.load(std::sync::atomic::Ordering::Relaxed);
    let load_before = load_average();
    let started = Instant::now();
    let cpu_before = process_cpu_s();
    tokio::time::sleep(window).await;
    let seconds = started.elapsed().as_secs_f64();
    let cpu_seconds = process_cpu_s() - cpu_before;
    let load_after = load_average();
    let Received { arrivals, locked } = take(&received);
    let mut latencies: Vec<i64> = arrivals.iter().map(|a| a.latency_us).collect();
    let stages = observed.stages.snapshot().since(&stages_before);
    let streamed = frames_streamed.load(std::sync::atomic::Ordering::Relaxed) - streamed_before;

    drop(stall_tx);
    shutdown.cancel();
    let stopped = service.await.map_err(|_| BenchError::NotStarted)?;
    stopped?;
    drop((tracks, frames));
    let _ = shore.close().await;
    let _ = edge_session.close().await;

    latencies.sort_unstable();
    let frames = latencies.len() as u64;
    let quantile = |q: f64| -> f64 {
        if latencies.is_empty() {
            return f64::NAN;
        }
        let index = ((latencies.len() as f64 - 1.0) * q).round() as usize;
        latencies[index] as f64 / 1000.0
    };
    Ok(RunFigures {
        seconds,
        cpu_seconds,
        fps: frames as f64 / seconds,
        capture_fps: stages.runs(Stage::Capture) as f64 / seconds,
        frames_streamed: streamed,
        stages,
        frames,
        locked,
        tail: Tail::of(&arrivals, (quantile(0.99) * 1000.0).round() as i64),
        latency_p50_ms: quantile(0.5),
        latency_p99_ms: quantile(0.99),
        latency_max_ms: quantile(1.0),
        load_before,
        load_after,
    })
}

impl fmt::Display for RunFigures {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "  {:.1} fps through the pipeline ({} track updates in {:.1} s; capture {:.1} fps, frames streamed {:.1} fps)",
            self.fps,
            self.frames,
            self.seconds,
            self.capture_fps,
            self.frames_streamed as f64 / self.seconds
        )?;
        writeln!(
            f,
            "  CPU: {:.2} ms per frame for the whole process, so {:.1} frames per CPU second (it had {:.0} % of the core)",
            self.cpu_seconds * 1000.0 / self.frames as f64,
            self.fps_per_cpu_second(),
            100.0 * self.cpu_seconds / self.seconds
        )?;
        writeln!(
            f,
            "  | stage | runs | mean CPU ms per run | CPU ms per processed frame |"
        )?;
        writeln!(f, "  |---|---:|---:|---:|")?;
        for stage in Stage::ALL {
            writeln!(
                f,
                "  | {} | {} | {:.3} | {:.3} |",
                stage.name(),
                self.stages.runs(stage),
                self.stages.mean_ms(stage),
                self.stages.ms_per_frame(stage, self.frames)
            )?;
        }
        writeln!(
            f,
            "  detector: {:.1} runs per second, {:.2} CPU ms per run",
            self.stages.runs(Stage::Detect) as f64 / self.seconds,
            self.stages.mean_ms(Stage::Detect)
        )?;
        let staged: f64 = Stage::ALL
            .iter()
            .map(|&stage| self.stages.ms_per_frame(stage, self.frames))
            .sum();
        writeln!(
            f,
            "  the stages: {staged:.2} of the {:.2} CPU ms per frame (the rest: Zenoh on both sides, the runtime, the subscriber, the MCU link and simulator)",
            self.cpu_seconds * 1000.0 / self.frames as f64
        )?;
        writeln!(
            f,
            "  a locked target in {} of the {} track updates ({:.0} %)",
            self.locked,
            self.frames,
            100.0 * self.locked as f64 / self.frames.max(1) as f64
        )?;
        writeln!(
            f,
            "  capture -> TrackUpdate at the subscriber: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
            self.latency_p50_ms, self.latency_p99_ms, self.latency_max_ms
        )?;
        writeln!(
            f,
            "  the {} updates at or above p99, mean: vision thread {:.2} ms, capture -> handed to the uplink {:.2} ms, uplink -> subscriber {:.2} ms; {} on a frame a detector run was folded in on",
            self.tail.updates,
            self.tail.track_ms,
            self.tail.to_publish_ms,
            self.tail.transport_ms,
            self.tail.with_detection
        )?;
        writeln!(
            f,
            "  load average (1 5 15 min) {} before the window, {} after (the machine's other work shares the core)",
            self.load_before, self.load_after
        )
    }
}

impl fmt::Display for BenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "edge pipeline benchmark: sim:{}, {}",
            self.scenario, self.setup
        )?;
        writeln!(
            f,
            "baseline, synthetic render alone: {:.1} fps wall clock ({:.3} ms per frame), {:.3} CPU ms per frame = {:.1} frames per CPU second",
            self.render_fps,
            self.render_ms,
            self.render_cpu_ms,
            1000.0 / self.render_cpu_ms
        )?;
        writeln!(
            f,
            "unpaced pipeline (frames per CPU second, ratio to the render alone: {:.2}):",
            self.unpaced.fps_per_cpu_second() * self.render_cpu_ms / 1000.0
        )?;
        write!(f, "{}", self.unpaced)?;
        writeln!(f, "paced at the camera's rate:")?;
        write!(f, "{}", self.paced)?;
        if let Some(render_elsewhere) = &self.render_elsewhere {
            writeln!(
                f,
                "diagnostic, paced with the synthetic render (the capture thread) on cpu {} instead:",
                CPU + 1
            )?;
            write!(f, "{render_elsewhere}")?;
        }
        writeln!(
            f,
            "paced, full-size JPEGs (quality 95, 30 fps) into a frame link that stopped reading, tracks on their own prio link:"
        )?;
        write!(f, "{}", self.congested)
    }
}
