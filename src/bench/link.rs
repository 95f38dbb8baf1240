//! `seatrack bench link`: capture -> websocket latency over a throttled robot link.
//!
//! The edge runs as `seatrack edge` (this binary) in a network namespace of its own
//! (`crate::netns`), its session listening on the veth; the shore runs in this
//! process and connects to it. The same run measures the link unthrottled (the
//! baseline), then with a token-bucket limit on what leaves the robot (`tc tbf`,
//! `--rate`, default 1 Mbit/s: less than the default 10 fps JPEG stream needs), so
//! the ratio shows what a starved WiFi link does to tracks and frames. With
//! `--max-kbps` the edge streams under a frame byte-rate budget (`stream.max_kbps`),
//! which keeps its JPEGs below the link's rate so tracks do not queue behind them.

use std::path::Path;
use std::time::Duration;

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::Context;
use seatrack_common::args::number_in;
use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::session::ZenohSettings;
use seatrack_shore::auth::{self, Role};
use seatrack_shore::store::Store;
use seatrack_shore::{Shore, ShoreOptions};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

use super::{Summary, websocket_client, zenoh_baseline};
use crate::netns::Netns;

#[derive(Debug, Clone, clap::Args)]
pub struct LinkArgs {
    /// Seconds each of the two measurements (unthrottled, throttled) runs
    #[arg(long, default_value_t = 20.0, value_parser = number_in(1.0, 86_400.0))]
    pub seconds: f64,
    /// The robot -> shore rate limit, as `tc` spells it
    #[arg(long, default_value = "1mbit")]
    pub rate: String,
    /// Two links per peer split by priority (docs/deployment.md "Keep frames from
    /// delaying tracks") instead of one
    #[arg(long)]
    pub split_links: bool,
    /// The edge's frame byte-rate budget, kbit/s (`--stream-max-kbps`; 0: none)
    #[arg(long, default_value_t = 0)]
    pub max_kbps: u32,
    /// The edge's stream scale (`--stream-scale`; its default is 0.5)
    #[arg(long)]
    pub stream_scale: Option<f32>,
    /// The edge's JPEG quality (`--jpeg-quality`; its default is 70)
    #[arg(long)]
    pub jpeg_quality: Option<u8>,
    /// How often the shore re-reads the edge's journal while it is online, seconds
    /// (the shore's default is 30; each re-read sends the journal since the shore's
    /// backfill cursor robot -> shore, over the same link)
    #[arg(long, default_value_t = 30.0, value_parser = number_in(1.0, 86_400.0))]
    pub backfill_interval_s: f64,
}

/// One measurement: tracks and frames at the websocket client and on Zenoh.
#[derive(Debug, Clone, Copy)]
pub struct LinkRun {
    pub tracks_ws: Summary,
    pub tracks_zenoh: Summary,
    /// `None` when no frame arrived (a budget no frame fits, or a paused stream).
    pub frames_ws: Option<Summary>,
    pub tracks_per_s: f64,
    pub frames_per_s: f64,
    /// What crossed the link per second, payload (and attachment) bytes as the
    /// shore's session received them, kbit/s: tracks and frames.
    pub tracks_kbps: f64,
    pub frames_kbps: f64,
}

/// Payload bytes received on one key expression, counted by a subscriber callback.
struct ByteCounter {
    bytes: Arc<AtomicU64>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl ByteCounter {
    async fn declare(session: &zenoh::Session, topic: Topic) -> anyhow::Result<ByteCounter> {
        let bytes = Arc::new(AtomicU64::new(0));
        let counted = bytes.clone();
        let subscriber = session
            .declare_subscriber(topic.all_robots())
            .callback(move |sample| {
                let attachment = sample.attachment().map_or(0, |a| a.len());
                counted.fetch_add(
                    (sample.payload().len() + attachment) as u64,
                    Ordering::Relaxed,
                );
            })
            .await
            .map_err(|e| anyhow::anyhow!("cannot count the {} bytes: {e}", topic.as_str()))?;
        Ok(ByteCounter {
            bytes,
            _subscriber: subscriber,
        })
    }

    fn kbps(&self, seconds: f64) -> f64 {
        self.bytes.load(Ordering::Relaxed) as f64 * 8.0 / 1000.0 / seconds
    }
}

const EDGE_PORT: u16 = 7447;

/// Runs the edge (`edge_exe edge ...`) in a namespace and measures.
pub async fn link(
    edge_exe: &Path,
    args: &LinkArgs,
    data_dir: &Path,
) -> anyhow::Result<(LinkRun, LinkRun)> {
    let LinkArgs {
        seconds,
        ref rate,
        split_links,
        max_kbps,
        backfill_interval_s,
        stream_scale,
        jpeg_quality,
    } = *args;
    let measure = Duration::from_secs_f64(seconds.max(1.0));
    let net = Netns::create()?;
    let endpoint = format!("tcp/{}:{EDGE_PORT}", net.ns_addr);
    // The edge's side of a split: it accepts two links from the shore.
    let zenoh_file = data_dir.join("edge-zenoh.json5");
    std::fs::write(&zenoh_file, "{ transport: { unicast: { max_links: 2 } } }")?;
    let robot_id = RobotId::new("link-1")?;
    let log = std::fs::File::create(data_dir.join("edge.log"))?;
    let mut edge = net
        .command(edge_exe)
        .args([
            "--log",
            "warn",
            "edge",
            "--robot-id",
            robot_id.as_str(),
            "--source",
            "sim:fog",
            "--mcu",
            "sim",
            "--stream-max-kbps",
            &max_kbps.to_string(),
        ])
        .args(stream_scale.map(|scale| format!("--stream-scale={scale}")))
        .args(jpeg_quality.map(|quality| format!("--jpeg-quality={quality}")))
        .arg("--journal-dir")
        .arg(data_dir.join("journal"))
        // The namespace's own veth pair, nothing else on it: plain links keep the
        // figures comparable with the earlier runs.
        .args([
            "--listen",
            &endpoint,
            "--no-multicast-scouting",
            "--insecure",
        ])
        .args(if split_links {
            vec!["--zenoh-config".into(), zenoh_file.into_os_string()]
        } else {
            vec![]
        })
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .context("cannot start the edge in its namespace")?;
    let shore_settings = if split_links {
        ZenohSettings::loopback_split_by_priority(&endpoint)
    } else {
        ZenohSettings::loopback(vec![], vec![endpoint.clone()])
    };
    let backfill_interval = Duration::from_secs_f64(backfill_interval_s.max(1.0));
    let result = measure_both(
        &net,
        shore_settings,
        &robot_id,
        (measure, backfill_interval),
        rate,
        data_dir,
    )
    .await;
    // SIGTERM: the edge stops its MCU and flushes its journal.
    let _ = std::process::Command::new("kill")
        .args(["-TERM", &edge.id().to_string()])
        .status();
    let _ = tokio::task::spawn_blocking(move || edge.wait()).await;
    drop(net);
    result
}

async fn measure_both(
    net: &Netns,
    settings: ZenohSettings,
    robot_id: &RobotId,
    (measure, backfill_interval): (Duration, Duration),
    rate: &str,
    data_dir: &Path,
) -> anyhow::Result<(LinkRun, LinkRun)> {
    let store = Store::open_sqlite_in(data_dir).await?;
    let password = auth::random_password();
    auth::set_user(&store, "bench", &password, Role::Viewer).await?;
    let config = settings.to_config()?;
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("cannot open the shore's session: {e}"))?;
    let shutdown = CancellationToken::new();
    let mut options = ShoreOptions {
        retention: None,
        ..ShoreOptions::default()
    };
    options.ingest.backfill_interval = backfill_interval;
    let shore = Shore::start(store, session.clone(), options, shutdown.clone()).await?;
    let fleet = shore.state.fleet.clone();
    let listener = TcpListener::bind("127.0.0.1:0").await?;
    let base = format!("http://{}", listener.local_addr()?);
    let serving = tokio::spawn(shore.serve(listener));

    let result = async {
        tokio::time::timeout(Duration::from_secs(60), async {
            while fleet.is_online(robot_id) != Some(true) {
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        })
        .await
        .context("the edge did not come online within 60 s (see edge.log)")?;
        let login = reqwest::Client::new()
            .post(format!("{base}/api/v1/auth/login"))
            .json(&serde_json::json!({"username": "bench", "password": password}))
            .send()
            .await?
            .error_for_status()?
            .json::<serde_json::Value>()
            .await?;
        let token = login["token"]
            .as_str()
            .context("a session token")?
            .to_owned();
        // Let the edge settle (detector warm-up, the shore's first backfill).
        tokio::time::sleep(Duration::from_secs(3)).await;
        let unthrottled = one_run(&session, &base, &token, measure).await?;
        net.throttle(Some(rate))?;
        tokio::time::sleep(Duration::from_secs(1)).await;
        let throttled = one_run(&session, &base, &token, measure).await;
        net.throttle(None)?;
        Ok::<_, anyhow::Error>((unthrottled, throttled?))
    }
    .await;
    shutdown.cancel();
    let _ = serving.await;
    let _ = session.close().await;
    result
}

async fn one_run(
    session: &zenoh::Session,
    base: &str,
    token: &str,
    measure: Duration,
) -> anyhow::Result<LinkRun> {
    let (tracks_zenoh, _frames_zenoh) = zenoh_baseline(session).await?;
    let track_bytes = ByteCounter::declare(session, Topic::Tracks).await?;
    let frame_bytes = ByteCounter::declare(session, Topic::Frame).await?;
    let counting = std::time::Instant::now();
    let (tracks_ws, _on_edge, frames_ws, window) =
        websocket_client(format!("{base}/api/v1/ws"), token.to_owned(), measure).await?;
    let counted_s = counting.elapsed().as_secs_f64();
    let tracks_zenoh = tracks_zenoh.finish(window);
    let none = || anyhow::anyhow!("no samples: nothing arrived over the link");
    Ok(LinkRun {
        tracks_per_s: tracks_ws.len() as f64 / measure.as_secs_f64(),
        frames_per_s: frames_ws.len() as f64 / measure.as_secs_f64(),
        tracks_kbps: track_bytes.kbps(counted_s),
        frames_kbps: frame_bytes.kbps(counted_s),
        tracks_ws: Summary::of(&tracks_ws).ok_or_else(none)?,
        tracks_zenoh: Summary::of(&tracks_zenoh).ok_or_else(none)?,
        frames_ws: Summary::of(&frames_ws),
    })
}

/// The two runs as the markdown table `docs/benchmarks.md` shows, with what they ran
/// under (links, budget, load average before and after).
pub fn to_markdown(
    args: &LinkArgs,
    load: (&str, &str),
    unthrottled: &LinkRun,
    throttled: &LinkRun,
) -> String {
    let rate = &args.rate;
    let row = |name: &str, run: &LinkRun| {
        format!(
            "| {name} | {:.1} | {:.1} / {:.1} ms | {:.1} / {:.1} ms | {:.1} | {:.1} / {:.1} ms | {:.0} / {:.0} |\n",
            run.tracks_per_s,
            run.tracks_ws.p50_ms,
            run.tracks_ws.p99_ms,
            run.tracks_zenoh.p50_ms,
            run.tracks_zenoh.p99_ms,
            run.frames_per_s,
            run.frames_ws.map_or(f64::NAN, |f| f.p50_ms),
            run.frames_ws.map_or(f64::NAN, |f| f.p99_ms),
            run.tracks_kbps,
            run.frames_kbps,
        )
    };
    let mut out = format!(
        "{}, frame budget {}, stream scale {} quality {}, shore backfill every {} s; load average {} before, {} after\n\n",
        if args.split_links {
            "two links split by priority"
        } else {
            "one link"
        },
        if args.max_kbps == 0 {
            "none".to_owned()
        } else {
            format!("{} kbit/s", args.max_kbps)
        },
        args.stream_scale
            .map_or("0.5 (default)".to_owned(), |s| s.to_string()),
        args.jpeg_quality
            .map_or("70 (default)".to_owned(), |q| q.to_string()),
        args.backfill_interval_s,
        load.0,
        load.1,
    );
    out.push_str(
        "| link | tracks/s at the client | tracks p50 / p99 (websocket) | tracks p50 / p99 (Zenoh) | frames/s at the client | frames p50 / p99 | kbit/s received, tracks / frames |\n|---|---|---|---|---|---|---|\n",
    );
    out += &row("veth, unthrottled (baseline)", unthrottled);
    out += &row(
        &format!("veth, robot -> shore limited to {rate}"),
        throttled,
    );
    out += &format!(
        "\nratio throttled / unthrottled: tracks p50 {:.2}, p99 {:.2}; frames/s {:.2}\n",
        throttled.tracks_ws.p50_ms / unthrottled.tracks_ws.p50_ms,
        throttled.tracks_ws.p99_ms / unthrottled.tracks_ws.p99_ms,
        throttled.frames_per_s / unthrottled.frames_per_s,
    );
    out
}
