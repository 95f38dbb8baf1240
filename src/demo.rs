//! `seatrack demo`: the whole system in one process. The shore on SQLite (fleet
//! ingest, fleet log, REST + websocket API, the dashboard) and simulated robots, each
//! a full edge service (synthetic sea camera, the shipped detector, CamShift+Kalman,
//! the controller driving the in-process MCU simulator, whose motion turns the
//! camera: a closed loop), all talking over real Zenoh sessions on loopback.
//!
//! [`Demo::start`] is what the binary, the browser tests and the end-to-end tests
//! share, so what a newcomer runs is what is tested.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use seatrack_common::keys::RobotId;
use seatrack_common::session::{AccessControl, ZenohSettings, open_listening};
use seatrack_edge::config::EdgeConfig;
use seatrack_edge::pipeline;
use seatrack_edge::robot::sim::SimProbe;
use seatrack_shore::auth::{self, Role};
use seatrack_shore::ingest::IngestOptions;
use seatrack_shore::store::Store;
use seatrack_shore::{Shore, ShoreOptions};
use tokio::net::TcpListener;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use crate::fleet;

/// The synthetic scenarios the demo's robots watch, in turn.
const SCENARIOS: [&str; 3] = ["sim:fog", "sim:dusk", "sim:rocking"];
/// The most robots one demo process runs.
pub const MAX_ROBOTS: usize = 8;
const START_TIMEOUT: Duration = Duration::from_secs(20);

/// Flags of `seatrack demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Where the dashboard and API are served
    #[arg(long, value_name = "ADDR", default_value = seatrack_shore::DEFAULT_HTTP)]
    pub http: SocketAddr,
    /// How many simulated robots to run (1..=8)
    #[arg(long, value_name = "N", default_value_t = 3)]
    pub robots: usize,
    /// Keep the fleet log and the robots' journals here (default: a temporary
    /// directory removed on exit)
    #[arg(long, value_name = "DIR")]
    pub data_dir: Option<PathBuf>,
    /// Loopback port the Zenoh sessions meet on (0: any free port); a separate
    /// `seatrack edge --identity DATA/fleet/robots/ID --connect tls/127.0.0.1:PORT
    /// --no-multicast-scouting` of an enrolled robot can join
    #[arg(long, value_name = "PORT", default_value_t = 0)]
    pub zenoh_port: u16,
    /// Plain Zenoh on tcp/ without TLS, authentication or access control (anyone
    /// who reaches the port can command the robots)
    #[arg(long)]
    pub insecure: bool,
}

/// What [`Demo::start`] needs beyond the HTTP listener.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    pub robots: usize,
    /// The fleet log (`fleet.sqlite`), recorded frames and journals go here.
    pub data_dir: PathBuf,
    /// 0 picks a free loopback port.
    pub zenoh_port: u16,
    /// Recorded JPEGs per second per robot, for mission replay.
    pub record_frames_fps: f64,
    /// Plain Zenoh instead of mutual TLS and access control (for fixtures that attach
    /// plain sessions of their own).
    pub insecure: bool,
}

impl DemoOptions {
    pub fn new(data_dir: impl Into<PathBuf>) -> DemoOptions {
        DemoOptions {
            robots: 3,
            data_dir: data_dir.into(),
            zenoh_port: 0,
            record_frames_fps: 2.0,
            insecure: false,
        }
    }
}

/// A user the demo created.
#[derive(Debug, Clone)]
pub struct Login {
    pub username: String,
    pub password: String,
}

/// One simulated robot of the demo.
#[derive(Clone)]
pub struct DemoRobot {
    pub id: RobotId,
    /// The robot's MCU simulator: pose, drive, counters, faults.
    pub sim: SimProbe,
}

/// A running demo.
pub struct Demo {
    /// The dashboard, e.g. `http://127.0.0.1:8080/`.
    pub url: String,
    pub http: SocketAddr,
    /// Where the Zenoh sessions meet (`tls/127.0.0.1:PORT`, `tcp/` when insecure).
    pub zenoh_endpoint: String,
    /// The fleet's keys (`DATA/fleet`, see `crate::fleet`); `None` when insecure.
    pub fleet_dir: Option<PathBuf>,
    pub operator: Login,
    pub viewer: Login,
    pub robots: Vec<DemoRobot>,
    /// The shore's Zenoh session (to watch the robots' keys from outside the shore).
    pub session: zenoh::Session,
    shutdown: CancellationToken,
    shore: JoinHandle<std::io::Result<()>>,
    edges: Vec<(RobotId, JoinHandle<Result<(), pipeline::PipelineError>>)>,
    robot_sessions: Vec<zenoh::Session>,
}

impl Demo {
    /// Starts the shore on `listener` and `options.robots` simulated robots, and waits
    /// until every robot runs (its simulator is up and its Zenoh keys declared).
    pub async fn start(options: DemoOptions, listener: TcpListener) -> anyhow::Result<Demo> {
        seatrack_shore::login_guard::return_large_allocations();
        anyhow::ensure!(
            (1..=MAX_ROBOTS).contains(&options.robots),
            "--robots {} must be within 1..={MAX_ROBOTS}",
            options.robots
        );
        std::fs::create_dir_all(&options.data_dir).with_context(|| {
            format!(
                "cannot create the data directory {}",
                options.data_dir.display()
            )
        })?;
        let http = listener
            .local_addr()
            .context("the HTTP listener has no local address")?;
        // The shore's session binds the port itself (port 0: zenoh picks a free one)
        // and the robots connect to the port read back from it, so no port is probed,
        // let go and bound again (a race with anything else binding meanwhile).
        let port = options.zenoh_port;
        let robot_ids = (0..options.robots)
            .map(|index| RobotId::new(format!("sphere-{:02}", index + 1)))
            .collect::<Result<Vec<_>, _>>()?;
        let (listen_endpoint, fleet_dir, enrolled) = if options.insecure {
            tracing::warn!(
                "demo: zenoh is INSECURE (--insecure): plain tcp, no authentication, no access control"
            );
            (format!("tcp/127.0.0.1:{port}"), None, None)
        } else {
            let fleet_dir = options.data_dir.join("fleet");
            let enrolled = enrol_demo_fleet(&fleet_dir, &robot_ids)?;
            (
                format!("tls/127.0.0.1:{port}"),
                Some(fleet_dir),
                Some(enrolled),
            )
        };
        let shore_settings = match (&fleet_dir, &enrolled) {
            (Some(fleet), Some(enrolled)) => ZenohSettings {
                access_control: Some(AccessControl {
                    robots: enrolled.clone(),
                    routers: Vec::new(),
                }),
                ..ZenohSettings::enrolled(
                    fleet.join(fleet::SHORE_DIR),
                    vec![listen_endpoint],
                    vec![],
                )
            },
            _ => ZenohSettings::loopback(vec![listen_endpoint], vec![]),
        };

        let store = Store::open_sqlite_in(&options.data_dir).await?;
        let operator = demo_user(&store, "operator", Role::Operator).await?;
        let viewer = demo_user(&store, "viewer", Role::Viewer).await?;

        let zenoh_access_control = shore_settings.access_control.is_some();
        // (Port 0: zenoh binds a free port, read back from the session.)
        let (session, zenoh_endpoint) = open_listening(&shore_settings)
            .await
            .context("cannot open the shore's zenoh session")?;
        let robot_settings = |id: &RobotId| match &fleet_dir {
            Some(fleet) => ZenohSettings::enrolled(
                fleet.join(fleet::ROBOTS_DIR).join(id.as_str()),
                vec![],
                vec![zenoh_endpoint.clone()],
            ),
            None => ZenohSettings::loopback(vec![], vec![zenoh_endpoint.clone()]),
        };
        let shutdown = CancellationToken::new();
        let shore_options = ShoreOptions {
            ingest: IngestOptions {
                record_frames_every: IngestOptions::record_every(options.record_frames_fps),
                frames_dir: options.data_dir.join("frames"),
                enrolled: enrolled.map(|robots| robots.into_iter().collect()),
                ..IngestOptions::default()
            },
            api: seatrack_shore::api::ApiOptions {
                web_dir: Some(seatrack_shore::cli::default_web_dir()),
                ..seatrack_shore::api::ApiOptions::default()
            },
            zenoh_access_control,
            ..ShoreOptions::default()
        };
        let shore = Shore::start(
            store,
            session.clone(),
            shore_options,
            shutdown.child_token(),
        )
        .await?;
        let shore = tokio::spawn(shore.serve(listener));

        let mut robots = Vec::new();
        let mut edges = Vec::new();
        let mut robot_sessions = Vec::new();
        for (index, id) in robot_ids.into_iter().enumerate() {
            let config = robot_config(
                &id,
                SCENARIOS[index % SCENARIOS.len()],
                &options.data_dir.join("journal").join(id.as_str()),
            )?;
            let robot_session = open(robot_settings(&id), id.as_str()).await?;
            let (observed_tx, observed_rx) = tokio::sync::oneshot::channel();
            let task = tokio::spawn(pipeline::run_observed(
                config,
                robot_session.clone(),
                shutdown.child_token(),
                move |observed| {
                    let _ = observed_tx.send(observed);
                },
            ));
            let observed = match tokio::time::timeout(START_TIMEOUT, observed_rx).await {
                Ok(Ok(observed)) => observed,
                _ => {
                    shutdown.cancel();
                    let reason = match tokio::time::timeout(START_TIMEOUT, task).await {
                        Ok(Ok(Err(error))) => error.to_string(),
                        _ => "it did not start in time".to_owned(),
                    };
                    anyhow::bail!("robot {id} did not start: {reason}");
                }
            };
            let sim = observed
                .sim
                .context("a demo robot runs the MCU simulator")?;
            robots.push(DemoRobot {
                id: id.clone(),
                sim,
            });
            edges.push((id, task));
            robot_sessions.push(robot_session);
        }
        Ok(Demo {
            url: format!("http://{http}/"),
            http,
            zenoh_endpoint,
            fleet_dir,
            operator,
            viewer,
            robots,
            session,
            shutdown,
            shore,
            edges,
            robot_sessions,
        })
    }

    /// A token that stops the demo when cancelled (e.g. from Ctrl-C).
    pub fn shutdown_token(&self) -> CancellationToken {
        self.shutdown.clone()
    }

    /// Waits until the demo's shutdown token is cancelled, then stops everything.
    pub async fn run_until_stopped(self) -> anyhow::Result<()> {
        self.shutdown.cancelled().await;
        self.stop().await
    }

    /// Stops the robots (each stops its MCU and flushes its journal) and then the
    /// shore (which drains its fleet-log writer).
    pub async fn stop(self) -> anyhow::Result<()> {
        self.shutdown.cancel();
        let mut failures = Vec::new();
        for (id, task) in self.edges {
            match task.await {
                Ok(Ok(())) => {}
                Ok(Err(error)) => failures.push(format!("robot {id}: {error}")),
                Err(error) => failures.push(format!("robot {id}: {error}")),
            }
        }
        match self.shore.await {
            Ok(Ok(())) => {}
            Ok(Err(error)) => failures.push(format!("shore: {error}")),
            Err(error) => failures.push(format!("shore: {error}")),
        }
        for session in self.robot_sessions.into_iter().chain([self.session]) {
            let _ = session.close().await;
        }
        anyhow::ensure!(
            failures.is_empty(),
            "the demo did not stop cleanly: {}",
            failures.join("; ")
        );
        Ok(())
    }
}

/// Runs `seatrack demo` until Ctrl-C.
pub async fn run(args: DemoArgs) -> anyhow::Result<()> {
    // Without --data-dir the demo's files live in a temporary directory, removed when `temporary` drops.
    let (data_dir, temporary) = match &args.data_dir {
        Some(dir) => (dir.clone(), None),
        None => {
            let dir = tempfile::Builder::new()
                .prefix("seatrack-demo-")
                .tempdir()
                .context("cannot create a temporary data directory")?;
            (dir.path().to_owned(), Some(dir))
        }
    };
    let listener = TcpListener::bind(args.http)
        .await
        .with_context(|| format!("cannot listen on {} (pass --http ADDR)", args.http))?;
    let options = DemoOptions {
        robots: args.robots,
        zenoh_port: args.zenoh_port,
        insecure: args.insecure,
        ..DemoOptions::new(&data_dir)
    };
    let demo = Demo::start(options, listener).await?;
    println!(
        "seatrack demo: {} simulated robots and the shore are running.",
        demo.robots.len()
    );
    println!();
    println!("  dashboard  {}", demo.url);
    println!(
        "  operator   user `{}`, password `{}`",
        demo.operator.username, demo.operator.password
    );
    println!(
        "  viewer     user `{}`, password `{}`",
        demo.viewer.username, demo.viewer.password
    );
    match &demo.fleet_dir {
        Some(fleet) => println!(
            "  zenoh      {} (mutual TLS, access control; fleet keys in {})",
            demo.zenoh_endpoint,
            fleet.display()
        ),
        None => println!(
            "  zenoh      {} (INSECURE: no TLS, no access control)",
            demo.zenoh_endpoint
        ),
    }
    println!(
        "  data       {}{}",
        data_dir.display(),
        if temporary.is_some() {
            " (removed on exit)"
        } else {
            ""
        }
    );
    println!();
    println!("Press Ctrl-C to stop.");
    let stop = demo.shutdown_token();
    tokio::spawn(async move {
        if tokio::signal::ctrl_c().await.is_ok() {
            tracing::info!("interrupted; stopping the demo");
        }
        stop.cancel();
    });
    demo.run_until_stopped().await?;
    println!("seatrack demo stopped.");
    drop(temporary);
    Ok(())
}

/// The demo's fleet in `fleet_dir`: a CA made on first use, every robot enrolled
/// once (a kept `--data-dir` keeps its keys); returns the enrolled robots.
fn enrol_demo_fleet(fleet_dir: &Path, robots: &[RobotId]) -> anyhow::Result<Vec<RobotId>> {
    if !fleet::is_initialised(fleet_dir) {
        fleet::init(fleet_dir, &[])?;
    }
    let shore = fleet_dir.join(fleet::SHORE_DIR);
    let enrolled = fleet::enrolled(&shore)?;
    for robot_id in robots {
        if !enrolled.contains(robot_id) {
            fleet::enroll(fleet_dir, robot_id, &[])?;
        }
    }
    Ok(fleet::enrolled(&shore)?)
}

fn robot_config(id: &RobotId, source: &str, journal: &Path) -> anyhow::Result<EdgeConfig> {
    let text = format!(
        "robot_id = {:?}\nsource = {source:?}\nmcu = \"sim\"\n",
        id.as_str()
    );
    let mut config = EdgeConfig::parse(&text, Path::new("demo"))?;
    config.model = Some(seatrack_edge::config::default_model_path());
    config.journal.dir = journal.to_owned();
    Ok(config)
}

/// The demo's own users, with fresh random passwords (an existing one is reset, so a
/// kept `--data-dir` still logs in with what is printed).
async fn demo_user(store: &Store, username: &str, role: Role) -> anyhow::Result<Login> {
    let password = auth::random_password();
    auth::set_user(store, username, &password, role)
        .await
        .with_context(|| format!("cannot create the demo user {username}"))?;
    Ok(Login {
        username: username.to_owned(),
        password,
    })
}

async fn open(settings: ZenohSettings, who: &str) -> anyhow::Result<zenoh::Session> {
    let config = settings.to_config()?;
    zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("cannot open the zenoh session of {who}: {e}"))
}
