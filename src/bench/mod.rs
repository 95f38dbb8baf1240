//! `seatrack bench latency`: end-to-end latencies of a whole system in one process
//! (the [`Demo`]: a real edge with the synthetic camera, the detector and the MCU
//! simulator, the shore, real Zenoh on loopback, a real HTTP listener).
//!
//! Two paths, each against a baseline measured in the same run:
//! - **capture -> websocket client**, tracks and JPEG frames at 30 fps, against the
//!   same messages taken straight off Zenoh on the shore's session (so the ratio is
//!   what the shore's ingest and websocket add to the edge and the Zenoh hop);
//! - **operator command -> MCU**: `POST /api/v1/robots/{id}/commands` until the MCU
//!   simulator has processed the resulting frame (`stop` -> `Stop`, `resume` ->
//!   `SetMode`), against the same command put straight on the robot's Zenoh key
//!   (so the ratio is what REST, auth, the audit log and the shore's publish add).
//!
//! `--robots N` runs N robots at once, all streaming to the one websocket client
//! (commands go to the first): the fleet-scale variant on one machine.
//!
//! Times are wall clock on one machine (capture stamps and receive times share the
//! clock). Commands are paced under the shore's per-user rate limit.

use std::time::{Duration, Instant};

use anyhow::Context;
use futures_util::StreamExt;
use seatrack_common::args::number_in;
use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::time::now_us;
use seatrack_common::wire::{self, Command, CommandAction, TrackUpdate};
use serde_json::{Value, json};
use tokio::net::TcpListener;
use tokio_tungstenite::tungstenite::{Message, client::IntoClientRequest};

use crate::demo::{Demo, DemoOptions, DemoRobot};

pub mod link;

/// How long one benchmarked command may take to reach the MCU before the bench gives up.
const COMMAND_GIVE_UP: Duration = Duration::from_secs(15);
/// `seatrack bench ...`
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub what: BenchWhat,
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum BenchWhat {
    /// Capture -> websocket client, and operator command -> MCU, latency p50/p99
    Latency(LatencyArgs),
    /// Capture -> websocket latency over a rate-limited robot link (needs root: a
    /// network namespace)
    Link(link::LinkArgs),
}

#[derive(Debug, Clone, clap::Args)]
pub struct LatencyArgs {
    /// Seconds each of the two measurements runs (3 for a quick CI run)
    #[arg(long, default_value_t = 30.0, value_parser = number_in(0.5, 86_400.0))]
    pub seconds: f64,
    /// Simulated robots streaming at once (1..=8); the websocket client takes them
    /// all, commands go to the first
    #[arg(long, default_value_t = 1)]
    pub robots: usize,
    /// Run the demo on plain Zenoh (no TLS, no access control): the baseline of the
    /// security's cost
    #[arg(long)]
    pub insecure: bool,
}

/// Latency figures of one series, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    pub count: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

impl Summary {
    /// Nearest-rank percentiles of `samples_us`; `None` if there are none.
    pub fn of(samples_us: &[i64]) -> Option<Summary> {
        if samples_us.is_empty() {
            return None;
        }
        let mut sorted = samples_us.to_vec();
        sorted.sort_unstable();
        let rank = |p: f64| {
            sorted[((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1] as f64
                / 1000.0
        };
        Some(Summary {
            count: sorted.len(),
            p50_ms: rank(0.50),
            p99_ms: rank(0.99),
            max_ms: rank(1.0),
        })
    }
}

/// Everything one `seatrack bench latency` run measured.
#[derive(Debug, Clone)]
pub struct LatencyReport {
    pub tracks_ws: Summary,
    pub tracks_zenoh: Summary,
    /// The edge's own share of the websocket client's tracks: capture -> publish as
    /// the edge stamps it (`timings.capture_to_publish_us`).
    pub tracks_edge: Summary,
    pub frames_ws: Summary,
    pub frames_zenoh: Summary,
    pub command_rest: Summary,
    pub command_zenoh: Summary,
    /// Track updates the websocket client received per second.
    pub tracks_per_s: f64,
    pub frames_per_s: f64,
    /// Robots streaming during the run.
    pub robots: usize,
}

impl LatencyReport {
    /// The report as the markdown table `docs/benchmarks.md` shows.
    pub fn to_markdown(&self) -> String {
        let row = |name: &str, measured: &Summary, baseline: &Summary| {
            format!(
                "| {name} | {} | {:.1} / {:.1} ms | {:.1} / {:.1} ms | {:.2} / {:.2} | {:.1} ms |\n",
                measured.count,
                measured.p50_ms,
                measured.p99_ms,
                baseline.p50_ms,
                baseline.p99_ms,
                measured.p50_ms / baseline.p50_ms,
                measured.p99_ms / baseline.p99_ms,
                measured.max_ms,
            )
        };
        let mut out = String::from(
            "| path | samples | p50 / p99 | baseline p50 / p99 | ratio p50 / p99 | max |\n|---|---|---|---|---|---|\n",
        );
        out += &row(
            "capture -> websocket client: tracks (baseline: Zenoh subscriber)",
            &self.tracks_ws,
            &self.tracks_zenoh,
        );
        out += &format!(
            "| of which on the edge: capture -> publish (the updates' own timings) | {} | {:.1} / {:.1} ms | | | {:.1} ms |\n",
            self.tracks_edge.count,
            self.tracks_edge.p50_ms,
            self.tracks_edge.p99_ms,
            self.tracks_edge.max_ms
        );
        out += &row(
            "capture -> websocket client: frames (baseline: Zenoh subscriber)",
            &self.frames_ws,
            &self.frames_zenoh,
        );
        out += &row(
            "REST command -> MCU frame (baseline: command put on Zenoh)",
            &self.command_rest,
            &self.command_zenoh,
        );
        out += &format!(
            "\n{} robot(s); the websocket client received {:.1} track updates/s and {:.1} frames/s\n",
            self.robots, self.tracks_per_s, self.frames_per_s
        );
        out
    }
}

/// Runs the benchmark on a fresh demo of `robots` robots in `data_dir`.
pub async fn latency(
    seconds: f64,
    robots: usize,
    data_dir: &std::path::Path,
) -> anyhow::Result<LatencyReport> {
    latency_with(seconds, robots, data_dir, false).await
}

/// [`latency`], on plain Zenoh when `insecure` (the demo is enrolled by default).
pub async fn latency_with(
    seconds: f64,
    robots: usize,
    data_dir: &std::path::Path,
    insecure: bool,
) -> anyhow::Result<LatencyReport> {
    let measure = Duration::from_secs_f64(seconds.max(0.5));
    let listener = TcpListener::bind("127.0.0.1:0")
        .await
        .context("cannot bind a loopback HTTP port")?;
    let options = DemoOptions {
        robots,
        record_frames_fps: 0.0,
        insecure,
        ..DemoOptions::new(data_dir)
    };
    let demo = Demo::start(options, listener).await?;
    let result = measure_all(&demo, measure).await;
    let stopped = demo.stop().await;
    let report = result?;
    stopped?;
    Ok(report)
}

async fn measure_all(demo: &Demo, measure: Duration) -> anyhow::Result<LatencyReport> {
    let robot = demo.robots.first().context("the demo has a robot")?.clone();
    let http = reqwest::Client::new();
    let base = demo.url.trim_end_matches('/').to_owned();
    let login = http
        .post(format!("{base}/api/v1/auth/login"))
        .json(&json!({"username": demo.operator.username, "password": demo.operator.password}))
        .send()
        .await?
        .error_for_status()?
        .json::<Value>()
        .await?;
    let token = login["token"]
        .as_str()
        .context("a session token")?
        .to_owned();
    let command_to = |robot_id: &RobotId, action: Value| {
        let request = http
            .post(format!("{base}/api/v1/robots/{robot_id}/commands"))
            .bearer_auth(&token)
            .json(&action);
        async move {
            let body = request
                .send()
                .await?
                .error_for_status()?
                .json::<Value>()
                .await?;
            anyhow::ensure!(body["outcome"] == "accepted", "{action} -> {body}");
            Ok::<_, anyhow::Error>(())
        }
    };
    let command = |action: Value| command_to(&robot.id, action);
    // Every captured frame streamed: the edge's limiter skips a frame that comes even
    // slightly early for its rate, so the rate is set above the camera's 30 fps.
    for other in &demo.robots {
        command_to(
            &other.id,
            json!({"type": "set_stream", "change": {"max_fps": 60.0}}),
        )
        .await?;
    }

    let (tracks_zenoh, frames_zenoh) = zenoh_baseline(&demo.session).await?;
    let ws = tokio::spawn(websocket_client(
        format!("{base}/api/v1/ws"),
        token.clone(),
        measure,
    ));
    let (tracks_ws, tracks_edge, frames_ws, window) =
        ws.await.context("the websocket client task")??;
    let tracks_zenoh = tracks_zenoh.finish(window);
    let frames_zenoh = frames_zenoh.finish(window);

    let (command_rest, command_zenoh) = command_latencies(demo, &robot, &command, measure).await?;
    let none = || anyhow::anyhow!("no samples: nothing arrived");
    Ok(LatencyReport {
        robots: demo.robots.len(),
        tracks_per_s: tracks_ws.len() as f64 / measure.as_secs_f64(),
        frames_per_s: frames_ws.len() as f64 / measure.as_secs_f64(),
        tracks_ws: Summary::of(&tracks_ws).ok_or_else(none)?,
        tracks_edge: Summary::of(&tracks_edge).ok_or_else(none)?,
        frames_ws: Summary::of(&frames_ws).ok_or_else(none)?,
        tracks_zenoh: Summary::of(&tracks_zenoh).ok_or_else(none)?,
        frames_zenoh: Summary::of(&frames_zenoh).ok_or_else(none)?,
        command_rest: Summary::of(&command_rest).ok_or_else(none)?,
        command_zenoh: Summary::of(&command_zenoh).ok_or_else(none)?,
    })
}

/// (received at, latency) pairs, microseconds; `None` once finished.
type Samples = std::sync::Arc<std::sync::Mutex<Option<Vec<(i64, i64)>>>>;

/// Samples collected on Zenoh callback threads until [`Collector::finish`].
struct Collector {
    samples: Samples,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl Collector {
    /// The latencies of what arrived within `window` (unix microseconds).
    fn finish(self, window: (i64, i64)) -> Vec<i64> {
        let samples = self
            .samples
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take()
            .unwrap_or_default();
        samples
            .into_iter()
            .filter(|&(at, _)| at >= window.0 && at <= window.1)
            .map(|(_, latency)| latency)
            .collect()
    }
}

async fn collect(
    session: &zenoh::Session,
    key: String,
    captured_at_us: impl Fn(&zenoh::sample::Sample) -> Option<i64> + Send + Sync + 'static,
) -> anyhow::Result<Collector> {
    let samples: Samples = std::sync::Arc::new(std::sync::Mutex::new(Some(Vec::new())));
    let sink = samples.clone();
    let subscriber = session
        .declare_subscriber(key)
        .callback(move |sample| {
            let received = now_us();
            if let Some(captured) = captured_at_us(&sample)
                && let Some(samples) = sink.lock().unwrap_or_else(|p| p.into_inner()).as_mut()
            {
                samples.push((received, received - captured));
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("cannot subscribe: {e}"))?;
    Ok(Collector {
        samples,
        _subscriber: subscriber,
    })
}

async fn zenoh_baseline(session: &zenoh::Session) -> anyhow::Result<(Collector, Collector)> {
    let tracks = collect(session, Topic::Tracks.all_robots(), |sample| {
        wire::decode::<TrackUpdate>(&sample.payload().to_bytes())
            .ok()
            .map(|u| u.captured_at_us)
    })
    .await?;
    let frames = collect(session, Topic::Frame.all_robots(), |sample| {
        let attachment = sample.attachment().map(|a| a.to_bytes());
        wire::decode_frame(&sample.payload().to_bytes(), attachment.as_deref())
            .ok()
            .map(|m| m.captured_at_us)
    })
    .await?;
    Ok((tracks, frames))
}

/// A websocket client subscribed to every robot with frames, measuring capture ->
/// receive for `measure` (after a one-second warm-up); returns the tracks'
/// latencies, the edge's share of them, the frames' latencies and the measuring
/// window (unix microseconds).
async fn websocket_client(
    url: String,
    token: String,
    measure: Duration,
) -> anyhow::Result<(Vec<i64>, Vec<i64>, Vec<i64>, (i64, i64))> {
    use futures_util::SinkExt;
    let url = url.replacen("http://", "ws://", 1);
    let mut request = url.into_client_request()?;
    request
        .headers_mut()
        .insert("authorization", format!("Bearer {token}").parse()?);
    let (mut socket, _) = tokio_tungstenite::connect_async(request).await?;
    socket
        .send(Message::Text(
            json!({"type": "subscribe", "robots": ["*"], "frames": true})
                .to_string()
                .into(),
        ))
        .await?;
    let warm_until = Instant::now() + Duration::from_secs(1);
    let until = warm_until + measure;
    let window_from_us = now_us() + 1_000_000;
    let (mut tracks, mut on_edge, mut frames) = (Vec::new(), Vec::new(), Vec::new());
    loop {
        let Ok(next) = tokio::time::timeout_at(until.into(), socket.next()).await else {
            break;
        };
        let message = next.context("the websocket closed")??;
        let received = now_us();
        let captured = match &message {
            Message::Text(text) => {
                let value: Value = serde_json::from_str(text.as_str())?;
                let update = &value["update"];
                match (value["type"].as_str(), update["captured_at_us"].as_i64()) {
                    (Some("track"), Some(at)) => {
                        Some((at, update["timings"]["capture_to_publish_us"].as_i64()))
                    }
                    _ => None,
                }
            }
            Message::Binary(bytes) => {
                let (header, _) =
                    seatrack_shore::api::ws::decode_frame(bytes).context("a bad frame message")?;
                header["captured_at_us"].as_i64().map(|at| (at, None))
            }
            _ => None,
        };
        if Instant::now() < warm_until {
            continue;
        }
        match (&message, captured) {
            (Message::Text(_), Some((at, edge))) => {
                tracks.push(received - at);
                on_edge.extend(edge);
            }
            (_, Some((at, _))) => frames.push(received - at),
            _ => {}
        }
    }
    let window = (window_from_us, now_us());
    let _ = socket.close(None).await;
    Ok((tracks, on_edge, frames, window))
}

/// Alternates stop and resume, through REST and straight on Zenoh in turn, timing
/// each until the MCU simulator shows it processed the frame.
async fn command_latencies<F, Fut>(
    demo: &Demo,
    robot: &DemoRobot,
    rest: &F,
    measure: Duration,
) -> anyhow::Result<(Vec<i64>, Vec<i64>)>
where
    F: Fn(Value) -> Fut,
    Fut: std::future::Future<Output = anyhow::Result<()>>,
{
    // Two REST commands per second, well under the shore's default 5/s per user.
    const PACE: Duration = Duration::from_millis(250);
    let commands = demo
        .session
        .declare_publisher(robot.id.key(Topic::Cmd).to_string())
        .await
        .map_err(|e| anyhow::anyhow!("cannot declare a publisher: {e}"))?;
    let (mut via_rest, mut via_zenoh) = (Vec::new(), Vec::new());
    let until = Instant::now() + measure;
    let mut index = 0u64;
    // At least one stop and one resume each way, however short the run.
    while Instant::now() < until || index < 4 {
        let stop = index.is_multiple_of(2);
        let through_rest = (index / 2).is_multiple_of(2);
        let mut mcu = robot.sim.watch();
        mcu.mark_unchanged();
        let started = Instant::now();
        let action = if stop {
            CommandAction::Stop
        } else {
            CommandAction::Resume
        };
        let send = async {
            if through_rest {
                rest(serde_json::to_value(&action)?).await
            } else {
                let command = Command {
                    robot_id: robot.id.clone(),
                    command_id: format!("bench-{}-{index}", std::process::id()),
                    issued_by: "bench".into(),
                    issued_at_us: now_us(),
                    action: action.clone(),
                };
                commands
                    .put(wire::encode(&command))
                    .await
                    .map_err(|e| anyhow::anyhow!("cannot put the command: {e}"))
            }
        };
        let reached = async {
            loop {
                mcu.changed().await.context("the MCU simulator stopped")?;
                if mcu.borrow_and_update().telemetry.stop_latched == stop {
                    return Ok::<_, anyhow::Error>(started.elapsed());
                }
            }
        };
        // A slow command is a sample in the tail, not a failure: only one that never
        // arrives is (a CI run with the whole suite beside it once took over 5 s).
        let (sent, reached) =
            tokio::time::timeout(COMMAND_GIVE_UP, async { tokio::join!(send, reached) })
                .await
                .with_context(|| {
                    format!("a command did not reach the MCU within {COMMAND_GIVE_UP:?}")
                })?;
        sent?;
        let micros = i64::try_from(reached?.as_micros()).unwrap_or(i64::MAX);
        if through_rest {
            via_rest.push(micros)
        } else {
            via_zenoh.push(micros)
        }
        index += 1;
        tokio::time::sleep(PACE).await;
    }
    Ok((via_rest, via_zenoh))
}

/// `seatrack bench latency`: prints the markdown table.
pub async fn run(args: BenchArgs) -> anyhow::Result<()> {
    match args.what {
        BenchWhat::Latency(args) => {
            let dir = tempfile::Builder::new()
                .prefix("seatrack-bench-")
                .tempdir()?;
            let report = latency_with(args.seconds, args.robots, dir.path(), args.insecure).await?;
            print!("{}", report.to_markdown());
            Ok(())
        }
        BenchWhat::Link(args) => {
            let dir = tempfile::Builder::new()
                .prefix("seatrack-bench-")
                .tempdir()?;
            let exe = std::env::current_exe().context("cannot find this binary to run the edge")?;
            let before = seatrack_edge::bench::load_average();
            let (unthrottled, throttled) = link::link(&exe, &args, dir.path()).await?;
            let load = (before.as_str(), &*seatrack_edge::bench::load_average());
            print!(
                "{}",
                link::to_markdown(&args, load, &unthrottled, &throttled)
            );
            Ok(())
        }
    }
}
