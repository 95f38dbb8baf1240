//! Shore ingest -> websocket latency under fleet load, as a ratio against the same
//! path unloaded, in one run.
//!
//! Simulated robots publish `TrackUpdate`s at 30 Hz and 60 KB JPEG frames at 5 Hz
//! over real Zenoh on loopback into one shore (SQLite fleet log, every track row
//! written); real websocket viewers (tokio-tungstenite through a real listener)
//! subscribe to every robot and measure capture -> receive latency of track
//! messages and frames. Phase 1 (baseline): 1 robot, 1 viewer. Phase 2 (load):
//! `ROBOTS` robots, `VIEWERS` viewers.
//!
//! `cargo bench -p seatrack-shore --bench fanout` (full: 50 robots x 10 viewers,
//! 10 s per phase); `SEATRACK_BENCH_SECONDS=3 SEATRACK_BENCH_ROBOTS=10` for a short run.

use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::session::ZenohSettings;
use seatrack_common::time::now_us;
use seatrack_common::wire::{
    self, BoxPx, FrameMeta, ImageSize, StageTimings, Track, TrackState, TrackUpdate, VelocityPx,
};
use seatrack_shore::auth::{self, Role};
use seatrack_shore::store::Store;
use seatrack_shore::{Shore, ShoreOptions};
use tokio::sync::Mutex;
use tokio_tungstenite::tungstenite::{self, client::IntoClientRequest};
use tokio_util::sync::CancellationToken;

fn env_or(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn update(robot_id: &RobotId, seq: u64) -> TrackUpdate {
    let image = ImageSize {
        width_px: 640,
        height_px: 480,
    };
    let tracks = (0..3)
        .map(|i| {
            let bbox_in_image = BoxPx {
                x: 100.0 + i as f32 * 50.0,
                y: 200.0,
                width: 40.0,
                height: 30.0,
            };
            Track {
                track_id: i,
                class: "person".into(),
                confidence: 0.8,
                bbox_norm: bbox_in_image.to_norm(image),
                bbox_in_image,
                velocity: VelocityPx {
                    x_px_s: 3.0,
                    y_px_s: -1.0,
                },
                state: TrackState::Confirmed,
            }
        })
        .collect();
    TrackUpdate {
        robot_id: robot_id.clone(),
        seq,
        frame_seq: seq,
        captured_at_us: now_us(),
        image,
        tracks,
        locked_track_id: None,
        timings: StageTimings {
            capture_us: 800,
            detect_us: None,
            track_us: 600,
            capture_to_publish_us: 1000,
        },
    }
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

fn percentile(sorted: &[i64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let index = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[index] as f64 / 1000.0
}

struct PhaseResult {
    tracks_p50_ms: f64,
    tracks_p99_ms: f64,
    frames_p50_ms: f64,
    frames_p99_ms: f64,
    track_messages: usize,
    frame_messages: usize,
    lagged: u64,
    rows_per_s: f64,
    cpu_cores: f64,
}

fn process_cpu_seconds() -> f64 {
    // utime + stime of this process, in clock ticks (100 Hz on Linux).
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit_once(')').map(|(_, rest)| rest).unwrap_or("");
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (ticks(11) + ticks(12)) / 100.0
}

async fn phase(robots: u64, viewers: u64, seconds: u64) -> PhaseResult {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open_sqlite_in(dir.path()).await.unwrap();
    auth::add_user(&store, "viewer", "bench-password", Role::Viewer)
        .await
        .unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let shore_session = zenoh::open(
        ZenohSettings::loopback(vec![endpoint.clone()], vec![])
            .to_config()
            .unwrap(),
    )
    .await
    .unwrap();
    let shutdown = CancellationToken::new();
    let mut options = ShoreOptions::default();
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
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let app = shore.app();
    let server =
        tokio::spawn(async move { axum::serve(seatrack_shore::no_delay(listener), app).await });

    // Robots: one Zenoh session per 10 robots, each robot with a liveliness token.
    let mut sessions = Vec::new();
    let mut tokens = Vec::new();
    for group in 0..robots.div_ceil(10) {
        let session = zenoh::open(
            ZenohSettings::loopback(vec![], vec![endpoint.clone()])
                .to_config()
                .unwrap(),
        )
        .await
        .unwrap();
        for i in group * 10..((group + 1) * 10).min(robots) {
            let robot_id = RobotId::new(format!("bench-{i:02}")).unwrap();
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
    let fleet = shore.state.ingest.fleet.clone();
    let deadline = Instant::now() + Duration::from_secs(20);
    while (fleet.online_robots().len() as u64) < robots && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }

    // Viewers.
    let samples = Arc::new(Mutex::new(Samples::default()));
    let measuring = CancellationToken::new();
    let mut viewer_tasks = Vec::new();
    for _ in 0..viewers {
        let mut request = format!("ws://{address}/api/v1/ws")
            .into_client_request()
            .unwrap();
        request.headers_mut().insert(
            "authorization",
            format!("Bearer {}", login.token).parse().unwrap(),
        );
        let (mut socket, _) = tokio_tungstenite::connect_async(request).await.unwrap();
        socket
            .send(tungstenite::Message::Text(
                r#"{"type":"subscribe","robots":["*"],"frames":true}"#.into(),
            ))
            .await
            .unwrap();
        let samples = samples.clone();
        let stop = measuring.clone();
        viewer_tasks.push(tokio::spawn(async move {
            let mut local = Samples::default();
            loop {
                let message = tokio::select! {
                    _ = stop.cancelled() => break,
                    message = socket.next() => message,
                };
                let Some(Ok(message)) = message else { break };
                let now = now_us();
                match message {
                    tungstenite::Message::Text(text) => {
                        let value: serde_json::Value =
                            serde_json::from_str(text.as_str()).unwrap_or_default();
                        match value["type"].as_str() {
                            Some("track") => {
                                if let Some(captured) = value["update"]["captured_at_us"].as_i64() {
                                    local.tracks_us.push(now - captured);
                                }
                            }
                            Some("lagged") => local.lagged += value["missed"].as_u64().unwrap_or(0),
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

    // Publishers: each robot at 30 Hz tracks, every 6th tick a 60 KB frame.
    let publishing = CancellationToken::new();
    let jpeg = Arc::new(fake_jpeg(60 * 1024));
    let mut publishers = Vec::new();
    for i in 0..robots {
        let session = sessions[(i / 10) as usize].clone();
        let robot_id = RobotId::new(format!("bench-{i:02}")).unwrap();
        let stop = publishing.clone();
        let jpeg = jpeg.clone();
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
            tokio::time::sleep(Duration::from_micros(33_333 * i / robots.max(1))).await;
            let mut tick = tokio::time::interval(Duration::from_micros(33_333));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            let mut seq = 1u64;
            loop {
                tokio::select! {
                    _ = stop.cancelled() => break,
                    _ = tick.tick() => {}
                }
                let _ = tracks.put(wire::encode(&update(&robot_id, seq))).await;
                if seq.is_multiple_of(6) {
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

    // Warm up 1 s, then measure.
    tokio::time::sleep(Duration::from_secs(1)).await;
    samples.lock().await.tracks_us.clear();
    let rows_before = store.track_count().await.unwrap();
    let cpu_before = process_cpu_seconds();
    let started = Instant::now();
    tokio::time::sleep(Duration::from_secs(seconds)).await;
    let elapsed = started.elapsed().as_secs_f64();
    let cpu = process_cpu_seconds() - cpu_before;
    publishing.cancel();
    for publisher in publishers {
        let _ = publisher.await;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    measuring.cancel();
    for viewer in viewer_tasks {
        let _ = viewer.await;
    }
    let rows_after = store.track_count().await.unwrap();
    shutdown.cancel();
    server.abort();
    shore.stop().await;
    drop(tokens);
    for session in sessions {
        let _ = session.close().await;
    }
    let _ = shore_session.close().await;

    let mut all = std::mem::take(&mut *samples.lock().await);
    all.tracks_us.sort_unstable();
    all.frames_us.sort_unstable();
    PhaseResult {
        tracks_p50_ms: percentile(&all.tracks_us, 0.50),
        tracks_p99_ms: percentile(&all.tracks_us, 0.99),
        frames_p50_ms: percentile(&all.frames_us, 0.50),
        frames_p99_ms: percentile(&all.frames_us, 0.99),
        track_messages: all.tracks_us.len(),
        frame_messages: all.frames_us.len(),
        lagged: all.lagged,
        rows_per_s: (rows_after - rows_before) as f64 / elapsed,
        cpu_cores: cpu / elapsed,
    }
}

fn report(name: &str, robots: u64, viewers: u64, r: &PhaseResult) {
    println!(
        "{name:9} {robots:3} robots x {viewers:2} viewers: tracks p50 {:6.2} ms p99 {:6.2} ms ({} msgs) | frames p50 {:6.2} ms p99 {:6.2} ms ({} msgs) | lagged {} | fleet log {:7.0} rows/s | process CPU {:.2} cores",
        r.tracks_p50_ms,
        r.tracks_p99_ms,
        r.track_messages,
        r.frames_p50_ms,
        r.frames_p99_ms,
        r.frame_messages,
        r.lagged,
        r.rows_per_s,
        r.cpu_cores
    );
}

fn main() {
    // `cargo bench` passes `--bench`; nothing else to parse.
    let seconds = env_or("SEATRACK_BENCH_SECONDS", 10);
    let robots = env_or("SEATRACK_BENCH_ROBOTS", 50);
    let viewers = env_or("SEATRACK_BENCH_VIEWERS", 10);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(async {
        let baseline = phase(1, 1, seconds).await;
        report("baseline", 1, 1, &baseline);
        let loaded = phase(robots, viewers, seconds).await;
        report("load", robots, viewers, &loaded);
        println!(
            "ratio load/baseline: tracks p99 x{:.2}, frames p99 x{:.2} (target: load tracks p99 <= 50 ms)",
            loaded.tracks_p99_ms / baseline.tracks_p99_ms,
            loaded.frames_p99_ms / baseline.frames_p99_ms
        );
    });
}
