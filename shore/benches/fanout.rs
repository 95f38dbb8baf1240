//! Shore ingest -> websocket latency and the shore's own CPU under fleet load, as a
//! ratio against the same path unloaded, in one run; and (`SEATRACK_BENCH_SWEEP=1`)
//! the scale knee: robots at 30 Hz until capture -> websocket p99 passes 100 ms.
//!
//! Two processes. The bench process is the shore alone: SQLite fleet log (every
//! track row written), the HTTP listener and its websocket sessions, its Zenoh
//! session. It re-executes itself (`current_exe()` with `SEATRACK_FANOUT_ROLE=fleet`)
//! as the fleet: simulated robots publishing `TrackUpdate`s at 30 Hz and 60 KB JPEG
//! frames at 5 Hz over real Zenoh on loopback, and real websocket viewers
//! (tokio-tungstenite) subscribed to every robot, measuring capture -> receive. Zenoh's
//! runtime threads are process-global, so only a second process separates the
//! shore's CPU from the fleet's: "shore cores" is the bench process's
//! `getrusage(RUSAGE_SELF)` user + system time over the measured window divided by
//! its wall time. The fleet child reports its latency samples and publish counts on
//! stdout; it exits when its stdin closes (the parent died) and is killed when the
//! parent drops it.
//!
//! Phase 1 (baseline): 1 robot, 1 viewer. Phase 2 (load): `ROBOTS` robots,
//! `VIEWERS` viewers.
//!
//! `cargo bench -p seatrack-shore --bench fanout` (full: 50 robots x 10 viewers,
//! 10 s per phase); `SEATRACK_BENCH_SECONDS=3 SEATRACK_BENCH_ROBOTS=10` for a short
//! run; `SEATRACK_BENCH_SWEEP=1` for the knee (4 s phases, `SEATRACK_BENCH_SECONDS`
//! overrides, capped at 3 minutes in all); `SEATRACK_BENCH_SECURITY=1` for what
//! security costs: the load phase alternated twice between plain zenoh and the
//! fleet as it ships (mutual TLS with one certificate per robot, the shore's access
//! control and its drop counters, enrolment checks), one session per robot in both.

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::session::{AccessControl, ZenohSettings, open_listening};
use seatrack_common::time::now_us;
use seatrack_common::wire::{self, FrameMeta, ImageSize, TrackUpdate};
use seatrack_shore::auth::{self, Role};
use seatrack_shore::enrolment;
use seatrack_shore::store::Store;
use seatrack_shore::{Shore, ShoreOptions};
use serde_json::{Value, json};
use tokio::sync::{Mutex, mpsc};
use tokio_tungstenite::tungstenite::{self, client::IntoClientRequest};
use tokio_util::sync::CancellationToken;

/// Set to `fleet` in the child process.
const ROLE_ENV: &str = "SEATRACK_FANOUT_ROLE";
const TRACK_HZ: u64 = 30;
/// Every 6th track tick also sends a frame: 5 Hz.
const FRAME_EVERY: u64 = 6;
const FRAME_BYTES: usize = 60 * 1024;
/// A phase whose fleet published less than this share of its tracks measured the
/// machine, not the shore.
const FLEET_RATE_FLOOR: f64 = 0.9;

fn env_or(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The id of simulated robot `i`.
fn robot_id(i: u64) -> RobotId {
    RobotId::new(format!("bench-{i:03}")).unwrap()
}

/// This process's CPU time (user + system), seconds.
fn own_cpu_seconds() -> f64 {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage fills the struct it is given; RUSAGE_SELF is always valid.
    let usage = unsafe {
        libc::getrusage(libc::RUSAGE_SELF, usage.as_mut_ptr());
        usage.assume_init()
    };
    let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 / 1e6;
    seconds(usage.ru_utime) + seconds(usage.ru_stime)
}

fn percentile_ms(sorted: &[i64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let index = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[index] as f64 / 1000.0
}

fn main() {
    // `cargo bench` passes `--bench`; nothing else to parse.
    if std::env::var(ROLE_ENV).as_deref() == Ok("fleet") {
        fleet::main();
        return;
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    if env_or("SEATRACK_BENCH_SWEEP", 0) == 1 {
        runtime.block_on(sweep());
    } else if env_or("SEATRACK_BENCH_SECURITY", 0) == 1 {
        runtime.block_on(security());
    } else {
        runtime.block_on(baseline_and_load());
    }
}

async fn baseline_and_load() {
    let seconds = env_or("SEATRACK_BENCH_SECONDS", 10);
    let robots = env_or("SEATRACK_BENCH_ROBOTS", 50);
    let viewers = env_or("SEATRACK_BENCH_VIEWERS", 10);
    let baseline = shore::phase(1, 1, seconds, Zenoh::Plain).await;
    baseline.report("baseline");
    let loaded = shore::phase(robots, viewers, seconds, Zenoh::Plain).await;
    loaded.report("load");
    println!(
        "ratio load/baseline: tracks p99 x{:.2}, frames p99 x{:.2}, shore CPU x{:.1} (target: load tracks p99 <= 50 ms, shore <= 1 core)",
        loaded.tracks_p99_ms / baseline.tracks_p99_ms,
        loaded.frames_p99_ms / baseline.frames_p99_ms,
        loaded.shore_cores / baseline.shore_cores,
    );
}

/// Robots at 30 Hz (+5 Hz frames), short phases, until tracks p99 passes 100 ms or
/// the fleet child cannot keep its rate; capped at 3 minutes.
async fn sweep() {
    const P99_LIMIT_MS: f64 = 100.0;
    const CAP: Duration = Duration::from_secs(180);
    let seconds = env_or("SEATRACK_BENCH_SECONDS", 4);
    let viewers = env_or("SEATRACK_BENCH_VIEWERS", 10);
    let started = Instant::now();
    let mut rows = Vec::new();
    let mut outcome = String::from("every step passed");
    let mut longest_phase = Duration::ZERO;
    for robots in [10, 25, 50, 75, 100, 150, 200, 300, 400] {
        if started.elapsed() + longest_phase > CAP {
            outcome = format!("stopped before {robots} robots: the 3-minute cap");
            break;
        }
        let phase_started = Instant::now();
        let result = shore::phase(robots, viewers, seconds, Zenoh::Plain).await;
        longest_phase = longest_phase.max(phase_started.elapsed());
        result.report("sweep");
        let over = result.tracks_p99_ms > P99_LIMIT_MS;
        let fleet_short = result.fleet_rate < FLEET_RATE_FLOOR;
        rows.push(result);
        if over || fleet_short {
            outcome = match (over, fleet_short) {
                (true, false) => format!("tracks p99 passed {P99_LIMIT_MS} ms at {robots} robots"),
                (false, _) => format!(
                    "the fleet child reached under {:.0} % of its rate at {robots} robots (the machine, not the shore, is the limit there)",
                    FLEET_RATE_FLOOR * 100.0
                ),
                (true, true) => format!(
                    "tracks p99 passed {P99_LIMIT_MS} ms at {robots} robots, with the fleet child also under {:.0} % of its rate",
                    FLEET_RATE_FLOOR * 100.0
                ),
            };
            break;
        }
    }
    println!();
    println!(
        "| robots x {viewers} viewers | tracks p50 / p99 (ms) | frames p50 / p99 (ms) | fleet rate | fleet-log rows/s | shore cores | fleet cores |"
    );
    println!("|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {:.1} / {:.1} | {:.1} / {:.1} | {:.0} % | {:.0} | {:.2} | {:.2} |",
            r.robots,
            r.tracks_p50_ms,
            r.tracks_p99_ms,
            r.frames_p50_ms,
            r.frames_p99_ms,
            r.fleet_rate * 100.0,
            r.rows_per_s,
            r.shore_cores,
            r.fleet_cores
        );
    }
    let knee = rows
        .iter()
        .take_while(|r| r.tracks_p99_ms <= P99_LIMIT_MS && r.fleet_rate >= FLEET_RATE_FLOOR)
        .last()
        .map(|r| r.robots);
    match knee {
        Some(robots) => println!(
            "knee: {robots} robots x {TRACK_HZ} Hz is the last step with p99 <= {P99_LIMIT_MS} ms ({outcome}; {:.0} s)",
            started.elapsed().as_secs_f64()
        ),
        None => println!(
            "knee: below the first step ({outcome}; {:.0} s)",
            started.elapsed().as_secs_f64()
        ),
    }
}

/// How the fleet and the shore speak zenoh in a phase.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Zenoh {
    /// Plain TCP, 10 simulated robots per session (the other modes' fleet).
    Plain,
    /// Plain TCP, one session per robot: the baseline for [`Zenoh::Enrolled`].
    PlainPerRobot,
    /// As shipped: each robot enrolled with its own certificate and session, the
    /// shore enforcing the access control generated from the enrolment.
    Enrolled,
}

/// The load phase, plain and enrolled alternated twice in one run: what security
/// costs the shore at fleet scale.
async fn security() {
    let seconds = env_or("SEATRACK_BENCH_SECONDS", 10);
    let robots = env_or("SEATRACK_BENCH_ROBOTS", 50);
    let viewers = env_or("SEATRACK_BENCH_VIEWERS", 10);
    let mut plain = Vec::new();
    let mut enrolled = Vec::new();
    for _ in 0..2 {
        let result = shore::phase(robots, viewers, seconds, Zenoh::PlainPerRobot).await;
        result.report("plain");
        plain.push(result);
        let result = shore::phase(robots, viewers, seconds, Zenoh::Enrolled).await;
        result.report("enrolled");
        enrolled.push(result);
    }
    let mean = |rows: &[PhaseResult], value: fn(&PhaseResult) -> f64| {
        rows.iter().map(value).sum::<f64>() / rows.len() as f64
    };
    let ratio = |value: fn(&PhaseResult) -> f64| mean(&enrolled, value) / mean(&plain, value);
    println!(
        "ratio enrolled/plain (means of 2): tracks p99 x{:.2}, frames p99 x{:.2}, shore CPU x{:.2} (target: <= x1.10)",
        ratio(|r| r.tracks_p99_ms),
        ratio(|r| r.frames_p99_ms),
        ratio(|r| r.shore_cores),
    );
}

/// One phase's figures.
struct PhaseResult {
    robots: u64,
    viewers: u64,
    tracks_p50_ms: f64,
    tracks_p99_ms: f64,
    frames_p50_ms: f64,
    frames_p99_ms: f64,
    track_messages: u64,
    frame_messages: u64,
    lagged: u64,
    /// Track updates the fleet published / what 30 Hz per robot would be.
    fleet_rate: f64,
    rows_per_s: f64,
    /// The shore process's CPU over the window.
    shore_cores: f64,
    /// The fleet child's (robots and viewers) CPU over the window.
    fleet_cores: f64,
}

impl PhaseResult {
    fn report(&self, name: &str) {
        println!(
            "{name:8} {:3} robots x {:2} viewers: tracks p50 {:6.2} ms p99 {:6.2} ms ({} msgs) | frames p50 {:6.2} ms p99 {:6.2} ms ({} msgs) | lagged {} | fleet at {:.0} % of {TRACK_HZ} Hz | fleet log {:6.0} rows/s | shore CPU {:.2} cores | fleet child CPU {:.2} cores",
            self.robots,
            self.viewers,
            self.tracks_p50_ms,
            self.tracks_p99_ms,
            self.track_messages,
            self.frames_p50_ms,
            self.frames_p99_ms,
            self.frame_messages,
            self.lagged,
            self.fleet_rate * 100.0,
            self.rows_per_s,
            self.shore_cores,
            self.fleet_cores
        );
    }
}

/// The parent: the shore alone, and the fleet child it drives.
mod shore {
    use super::*;

    /// The fleet child process. Dropping it kills it; if the parent dies instead,
    /// its stdin closes and it exits on its own.
    struct FleetChild {
        child: Child,
        stdin: ChildStdin,
        lines: mpsc::UnboundedReceiver<String>,
    }

    impl FleetChild {
        fn spawn(
            endpoint: &str,
            ws_url: &str,
            token: &str,
            robots: u64,
            viewers: u64,
            zenoh: Zenoh,
            fleet_dir: &std::path::Path,
        ) -> FleetChild {
            let robots_per_session = if zenoh == Zenoh::Plain { 10 } else { 1 };
            let mut child = Command::new(std::env::current_exe().expect("the bench's own path"))
                .env(ROLE_ENV, "fleet")
                .env(
                    "SEATRACK_FANOUT_PER_SESSION",
                    robots_per_session.to_string(),
                )
                .env(
                    "SEATRACK_FANOUT_FLEET",
                    if zenoh == Zenoh::Enrolled {
                        fleet_dir.as_os_str()
                    } else {
                        "".as_ref()
                    },
                )
                .env("SEATRACK_FANOUT_ENDPOINT", endpoint)
                .env("SEATRACK_FANOUT_WS", ws_url)
                .env("SEATRACK_FANOUT_TOKEN", token)
                .env("SEATRACK_FANOUT_ROBOTS", robots.to_string())
                .env("SEATRACK_FANOUT_VIEWERS", viewers.to_string())
                .stdin(Stdio::piped())
                .stdout(Stdio::piped())
                .stderr(Stdio::inherit())
                .spawn()
                .expect("start the fleet child");
            let stdin = child.stdin.take().expect("child stdin");
            let stdout = child.stdout.take().expect("child stdout");
            let (sender, lines) = mpsc::unbounded_channel();
            std::thread::spawn(move || {
                for line in BufReader::new(stdout).lines() {
                    let Ok(line) = line else { break };
                    if sender.send(line).is_err() {
                        break;
                    }
                }
            });
            FleetChild {
                child,
                stdin,
                lines,
            }
        }

        fn tell(&mut self, command: &str) {
            writeln!(self.stdin, "{command}").expect("the fleet child is gone");
            self.stdin.flush().expect("the fleet child is gone");
        }

        /// The next line starting with `prefix`, its rest.
        async fn expect(&mut self, prefix: &str, timeout: Duration) -> String {
            let wait = async {
                while let Some(line) = self.lines.recv().await {
                    if let Some(rest) = line.strip_prefix(prefix) {
                        return rest.trim().to_owned();
                    }
                }
                panic!("the fleet child exited before sending {prefix:?}");
            };
            tokio::time::timeout(timeout, wait)
                .await
                .unwrap_or_else(|_| panic!("no {prefix:?} from the fleet child within {timeout:?}"))
        }
    }

    impl Drop for FleetChild {
        fn drop(&mut self) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }

    pub async fn phase(robots: u64, viewers: u64, seconds: u64, zenoh: Zenoh) -> PhaseResult {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open_sqlite_in(dir.path()).await.unwrap();
        auth::add_user(&store, "viewer", "bench-password", Role::Viewer)
            .await
            .unwrap();
        let fleet_dir = dir.path().join("fleet");
        let mut options = ShoreOptions::default();
        let shore_settings = if zenoh == Zenoh::Enrolled {
            enrolment::init(&fleet_dir, &[]).unwrap();
            for i in 0..robots {
                enrolment::enroll(&fleet_dir, &robot_id(i), &[]).unwrap();
            }
            let shore_identity = fleet_dir.join(enrolment::SHORE_DIR);
            let access_control = AccessControl::load(&shore_identity).unwrap();
            options.zenoh_access_control = true;
            options.ingest.enrolled = Some(access_control.robots.iter().cloned().collect());
            ZenohSettings {
                access_control: Some(access_control),
                ..ZenohSettings::enrolled(shore_identity, vec!["tls/127.0.0.1:0".into()], vec![])
            }
        } else {
            ZenohSettings::loopback(vec!["tcp/127.0.0.1:0".to_owned()], vec![])
        };
        let (shore_session, endpoint) = open_listening(&shore_settings).await.unwrap();
        let shutdown = CancellationToken::new();
        options.ingest.frames_dir = dir.path().join("frames");
        let shore = Shore::start(
            store.clone(),
            shore_session.clone(),
            options,
            shutdown.clone(),
        )
        .await
        .unwrap();
        let login = auth::login(
            &store,
            "viewer",
            "bench-password",
            Duration::from_secs(3600),
        )
        .await
        .unwrap()
        .unwrap();
        let (address, server) = seatrack_shore::testing::serve_on_loopback(
            shore.app(),
            seatrack_shore::http::ServeLimits::default(),
        )
        .await
        .unwrap();

        let mut fleet_child = FleetChild::spawn(
            &endpoint,
            &format!("ws://{address}/api/v1/ws"),
            &login.token,
            robots,
            viewers,
            zenoh,
            &fleet_dir,
        );
        fleet_child.expect("ready", Duration::from_secs(60)).await;
        let fleet = shore.state.fleet.clone();
        let deadline = Instant::now() + Duration::from_secs(20);
        while (fleet.online_robots().len() as u64) < robots && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }

        // Publish, warm up 1 s, then measure.
        fleet_child.tell("go");
        tokio::time::sleep(Duration::from_secs(1)).await;
        fleet_child.tell("measure");
        let rows_before = store.track_count().await.unwrap();
        let child_pid = fleet_child.child.id();
        let (shore_cpu_before, fleet_cpu_before) = (
            own_cpu_seconds(),
            seatrack_shore::testing::process_cpu_seconds(&child_pid.to_string()),
        );
        let started = Instant::now();
        tokio::time::sleep(Duration::from_secs(seconds)).await;
        let elapsed = started.elapsed().as_secs_f64();
        let shore_cpu = own_cpu_seconds() - shore_cpu_before;
        let fleet_cpu =
            seatrack_shore::testing::process_cpu_seconds(&child_pid.to_string()) - fleet_cpu_before;
        let rows_after = store.track_count().await.unwrap();
        fleet_child.tell("stop");
        let result: Value =
            serde_json::from_str(&fleet_child.expect("result", Duration::from_secs(30)).await)
                .expect("the fleet child's result is JSON");
        drop(fleet_child);

        shutdown.cancel();
        server.abort();
        shore.stop().await;
        let _ = shore_session.close().await;

        let number = |name: &str| result[name].as_f64().unwrap_or(f64::NAN);
        let count = |name: &str| result[name].as_u64().unwrap_or(0);
        PhaseResult {
            robots,
            viewers,
            tracks_p50_ms: number("tracks_p50_ms"),
            tracks_p99_ms: number("tracks_p99_ms"),
            frames_p50_ms: number("frames_p50_ms"),
            frames_p99_ms: number("frames_p99_ms"),
            track_messages: count("track_messages"),
            frame_messages: count("frame_messages"),
            lagged: count("lagged"),
            fleet_rate: number("tracks_published")
                / (number("seconds") * (robots * TRACK_HZ) as f64),
            rows_per_s: (rows_after - rows_before) as f64 / elapsed,
            shore_cores: shore_cpu / elapsed,
            fleet_cores: fleet_cpu / elapsed,
        }
    }
}

/// The child: simulated robots and websocket viewers, driven over stdin
/// (`go`, `measure`, `stop`), answering on stdout (`ready`, `result {json}`).
mod fleet {
    use super::*;

    fn env(name: &str) -> String {
        std::env::var(name).unwrap_or_else(|_| panic!("{name} is not set for the fleet child"))
    }

    pub fn main() {
        let robots: u64 = env("SEATRACK_FANOUT_ROBOTS").parse().expect("robot count");
        let viewers: u64 = env("SEATRACK_FANOUT_VIEWERS")
            .parse()
            .expect("viewer count");
        let endpoint = env("SEATRACK_FANOUT_ENDPOINT");
        let ws_url = env("SEATRACK_FANOUT_WS");
        let token = env("SEATRACK_FANOUT_TOKEN");
        let per_session: u64 = env("SEATRACK_FANOUT_PER_SESSION")
            .parse()
            .expect("robots per session");
        let fleet_dir = Some(env("SEATRACK_FANOUT_FLEET"))
            .filter(|dir| !dir.is_empty())
            .map(std::path::PathBuf::from);
        // Commands from the parent; EOF means the parent is gone: exit at once.
        let (sender, commands) = mpsc::unbounded_channel::<String>();
        std::thread::spawn(move || {
            for line in std::io::stdin().lock().lines() {
                let Ok(line) = line else { break };
                if sender.send(line.trim().to_owned()).is_err() {
                    return;
                }
            }
            std::process::exit(0);
        });
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()
            .unwrap();
        runtime.block_on(run(
            Robots {
                count: robots,
                per_session,
                fleet_dir,
            },
            viewers,
            endpoint,
            ws_url,
            token,
            commands,
        ));
    }

    fn say(line: &str) {
        let mut stdout = std::io::stdout().lock();
        let _ = writeln!(stdout, "{line}");
        let _ = stdout.flush();
    }

    async fn next_command(commands: &mut mpsc::UnboundedReceiver<String>, expected: &str) {
        while let Some(command) = commands.recv().await {
            if command == expected {
                return;
            }
        }
        std::process::exit(0);
    }

    fn fake_jpeg(bytes: usize) -> Vec<u8> {
        let mut jpeg = vec![0x5Au8; bytes];
        jpeg[0] = 0xFF;
        jpeg[1] = 0xD8;
        jpeg[bytes - 2] = 0xFF;
        jpeg[bytes - 1] = 0xD9;
        jpeg
    }

    #[derive(Default)]
    struct Samples {
        tracks_us: Vec<i64>,
        frames_us: Vec<i64>,
        lagged: u64,
    }

    /// The simulated robots: how many, grouped how many to a zenoh session, and
    /// (enrolled) the fleet directory with each one's identity.
    pub struct Robots {
        pub count: u64,
        pub per_session: u64,
        pub fleet_dir: Option<std::path::PathBuf>,
    }

    async fn run(
        robots: Robots,
        viewers: u64,
        endpoint: String,
        ws_url: String,
        token: String,
        mut commands: mpsc::UnboundedReceiver<String>,
    ) {
        // Robots: one Zenoh session per `per_session` robots (enrolled: per robot, as
        // its own certificate), each robot with a liveliness token.
        let per_session = robots.per_session;
        let mut sessions = Vec::new();
        let mut tokens = Vec::new();
        for group in 0..robots.count.div_ceil(per_session) {
            let settings = match &robots.fleet_dir {
                Some(fleet_dir) => ZenohSettings::enrolled(
                    fleet_dir
                        .join(enrolment::ROBOTS_DIR)
                        .join(robot_id(group).as_str()),
                    vec![],
                    vec![endpoint.clone()],
                ),
                None => ZenohSettings::loopback(vec![], vec![endpoint.clone()]),
            };
            let session = zenoh::open(settings.to_config().unwrap()).await.unwrap();
            for i in group * per_session..((group + 1) * per_session).min(robots.count) {
                let robot_id = robot_id(i);
                tokens.push(
                    session
                        .liveliness()
                        .declare_token(robot_id.key(Topic::Alive).to_string())
                        .await
                        .unwrap(),
                );
            }
            sessions.push(session);
        }

        // Viewers, subscribed to every robot with frames; they record only while
        // `recording` is set.
        let recording = Arc::new(AtomicBool::new(false));
        let samples = Arc::new(Mutex::new(Samples::default()));
        let viewing = CancellationToken::new();
        let mut viewer_tasks = Vec::new();
        for _ in 0..viewers {
            let mut request = ws_url.as_str().into_client_request().unwrap();
            request
                .headers_mut()
                .insert("authorization", format!("Bearer {token}").parse().unwrap());
            let (mut socket, _) = tokio_tungstenite::connect_async(request).await.unwrap();
            socket
                .send(tungstenite::Message::Text(
                    r#"{"type":"subscribe","robots":["*"],"frames":true}"#.into(),
                ))
                .await
                .unwrap();
            let samples = samples.clone();
            let recording = recording.clone();
            let stop = viewing.clone();
            viewer_tasks.push(tokio::spawn(async move {
                let mut local = Samples::default();
                loop {
                    let message = tokio::select! {
                        _ = stop.cancelled() => break,
                        message = socket.next() => message,
                    };
                    let Some(Ok(message)) = message else { break };
                    let now = now_us();
                    if !recording.load(Ordering::Relaxed) {
                        continue;
                    }
                    match message {
                        tungstenite::Message::Text(text) => {
                            let value: Value =
                                serde_json::from_str(text.as_str()).unwrap_or_default();
                            match value["type"].as_str() {
                                Some("track") => {
                                    if let Some(captured) =
                                        value["update"]["captured_at_us"].as_i64()
                                    {
                                        local.tracks_us.push(now - captured);
                                    }
                                }
                                Some("lagged") => {
                                    local.lagged += value["missed"].as_u64().unwrap_or(0)
                                }
                                _ => {}
                            }
                        }
                        tungstenite::Message::Binary(bytes) => {
                            if let Some((header, _)) = seatrack_shore::api::ws::decode_frame(&bytes)
                                && let Some(captured) = header["captured_at_us"].as_i64()
                            {
                                local.frames_us.push(now - captured);
                            }
                        }
                        _ => {}
                    }
                }
                let mut all = samples.lock().await;
                all.tracks_us.extend(local.tracks_us);
                all.frames_us.extend(local.frames_us);
                all.lagged += local.lagged;
            }));
        }
        say("ready");
        next_command(&mut commands, "go").await;

        // Publishers: each robot at 30 Hz tracks, every 6th tick a 60 KB frame.
        let publishing = CancellationToken::new();
        let published = Arc::new(AtomicU64::new(0));
        let jpeg = Arc::new(fake_jpeg(FRAME_BYTES));
        let mut publishers = Vec::new();
        let robot_count = robots.count;
        for i in 0..robot_count {
            let session = sessions[(i / per_session) as usize].clone();
            let robot_id = robot_id(i);
            let stop = publishing.clone();
            let jpeg = jpeg.clone();
            let recording = recording.clone();
            let published = published.clone();
            publishers.push(tokio::spawn(async move {
                let tracks = session
                    .declare_publisher(robot_id.key(Topic::Tracks).to_string())
                    .await
                    .unwrap();
                let frames = session
                    .declare_publisher(robot_id.key(Topic::Frame).to_string())
                    .congestion_control(zenoh::qos::CongestionControl::Drop)
                    .priority(zenoh::qos::Priority::DataLow)
                    .await
                    .unwrap();
                // Spread robots over the 33 ms period.
                let period_us = 1_000_000 / TRACK_HZ;
                tokio::time::sleep(Duration::from_micros(period_us * i / robot_count.max(1))).await;
                let mut tick = tokio::time::interval(Duration::from_micros(period_us));
                tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
                let mut seq = 1u64;
                loop {
                    tokio::select! {
                        _ = stop.cancelled() => break,
                        _ = tick.tick() => {}
                    }
                    let update = TrackUpdate {
                        captured_at_us: now_us(),
                        ..seatrack_shore::testing::track_update(&robot_id, seq, &[0, 1, 2])
                    };
                    let _ = tracks.put(wire::encode(&update)).await;
                    if recording.load(Ordering::Relaxed) {
                        published.fetch_add(1, Ordering::Relaxed);
                    }
                    if seq.is_multiple_of(FRAME_EVERY) {
                        let meta = FrameMeta {
                            robot_id: robot_id.clone(),
                            frame_seq: seq,
                            captured_at_us: now_us(),
                            image: ImageSize {
                                width_px: 640,
                                height_px: 480,
                            },
                            jpeg_quality: 70,
                        };
                        let _ = frames
                            .put(jpeg.as_slice().to_vec())
                            .attachment(wire::encode(&meta))
                            .await;
                    }
                    seq += 1;
                }
            }));
        }

        next_command(&mut commands, "measure").await;
        recording.store(true, Ordering::Relaxed);
        let started = Instant::now();
        next_command(&mut commands, "stop").await;
        // The window ends when publishing stops; what is in flight is still received.
        let window = started.elapsed().as_secs_f64();
        let tracks_published = published.load(Ordering::Relaxed);
        publishing.cancel();
        for publisher in publishers {
            let _ = publisher.await;
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        viewing.cancel();
        for viewer in viewer_tasks {
            let _ = viewer.await;
        }
        let mut all = std::mem::take(&mut *samples.lock().await);
        all.tracks_us.sort_unstable();
        all.frames_us.sort_unstable();
        let result = json!({
            "tracks_p50_ms": percentile_ms(&all.tracks_us, 0.50),
            "tracks_p99_ms": percentile_ms(&all.tracks_us, 0.99),
            "frames_p50_ms": percentile_ms(&all.frames_us, 0.50),
            "frames_p99_ms": percentile_ms(&all.frames_us, 0.99),
            "track_messages": all.tracks_us.len(),
            "frame_messages": all.frames_us.len(),
            "lagged": all.lagged,
            "tracks_published": tracks_published,
            "seconds": window,
        });
        say(&format!("result {result}"));
        drop(tokens);
        for session in sessions {
            let _ = session.close().await;
        }
    }
}
