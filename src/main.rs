//! `seatrack`: the one binary. Parses the command line, starts logging, and hands
//! over to the library that owns each subcommand.

use clap::{Args, Parser, Subcommand};
use seatrack_edge::eval::TrackerEvalArgs;

/// Robot target tracking at sea: the robot's edge tracker, the shore server and the
/// operators' dashboard, talking over Eclipse Zenoh.
#[derive(Debug, Parser)]
#[command(name = "seatrack", version, about, long_about = None, propagate_version = true)]
struct Cli {
    /// Log filter, e.g. `info` or `seatrack_edge=debug` (RUST_LOG is read when absent)
    #[arg(long, global = true, value_name = "FILTER")]
    log: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run a whole seatrack system in one process on loopback and show what flows
    Demo(seatrack::demo::DemoArgs),
    /// Run a Zenoh router linking robot sites and the shore (zenoh's router mode)
    Router(seatrack::router::RouterArgs),
    /// Evaluate trackers on the synthetic suite and OTB folders: plots, table, summary.json
    Eval(EvalArgs),
    /// Simulate the robot's STM32 (docs/mcu-protocol.md) on a pty, or run the closed loop
    McuSim(McuSimArgs),
    /// Render a labelled synthetic dataset (letterboxed PNGs + YOLO labels) for the detector
    Dataset(seatrack_edge::vision::dataset::DatasetArgs),
    /// Run the shore station: fleet ingest, fleet log, REST + websocket API, dashboard
    Shore(seatrack_shore::cli::ShoreArgs),
    /// Run the robot's edge service: camera, detector, tracker, controller, MCU, Zenoh
    Edge(EdgeArgs),
}

/// `seatrack edge --config FILE` or `seatrack edge --source sim --mcu sim --robot-id ID`.
#[derive(Debug, clap::Args)]
struct EdgeArgs {
    /// The edge's TOML config (docs/edge.example.toml); flags below override it
    #[arg(long, value_name = "FILE")]
    config: Option<std::path::PathBuf>,
    /// The robot's id on the wire
    #[arg(long, value_name = "ID")]
    robot_id: Option<String>,
    /// Frame source: sim, a camera index, /dev/videoN, a file, a URL, gst:...
    #[arg(long, value_name = "SOURCE")]
    source: Option<String>,
    /// MCU transport: sim, serial:<device>[@baud], i2c:<bus>@<address>
    #[arg(long, value_name = "SPEC")]
    mcu: Option<String>,
    /// Where the journal lives
    #[arg(long, value_name = "DIR")]
    journal_dir: Option<std::path::PathBuf>,
    /// The detector's ONNX model
    #[arg(long, value_name = "FILE")]
    model: Option<std::path::PathBuf>,
    #[command(flatten)]
    zenoh: seatrack_common::session::ZenohArgs,
}

/// `seatrack eval [--suite synthetic] [--otb DIR...] [--trackers ...] --out OUTDIR`, or an
/// explicit `seatrack eval <what> ...` (room for `eval detector`).
#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct EvalArgs {
    #[command(subcommand)]
    what: Option<EvalWhat>,
    #[command(flatten)]
    trackers: Option<TrackerEvalArgs>,
}

#[derive(Debug, Subcommand)]
enum EvalWhat {
    /// Evaluate trackers (what `seatrack eval` does without a subcommand)
    Trackers(TrackerEvalArgs),
    /// Score the detector (AP@0.5 per class, mAP, precision/recall, ms) on a held-out synthetic set
    Detector(seatrack_edge::vision::detect::eval::EvalDetectorArgs),
}

/// Resolves on the first Ctrl-C or SIGTERM.
async fn ctrl_c() {
    let mut terminate = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = async { match terminate.as_mut() { Some(s) => { s.recv().await; } None => std::future::pending().await } } => {}
    }
}


/// `seatrack mcu-sim`: the simulated MCU and robot.
#[derive(Debug, clap::Args)]
struct McuSimArgs {
    /// Serve the MCU protocol on a pseudo-terminal and print its device path (runs until Ctrl-C)
    #[arg(long, conflicts_with = "closed_loop")]
    pty: bool,
    /// Run the closed-loop scenario (camera, controller, MCU) in virtual time and print the centring figure
    #[arg(long)]
    closed_loop: bool,
    /// Watchdog: stop all actuators after this long without a valid frame, milliseconds
    #[arg(long, default_value_t = 500, value_name = "MS")]
    watchdog_ms: u64,
    /// Length of the closed-loop scenario, seconds of virtual time
    #[arg(long, default_value_t = 60, value_name = "S")]
    seconds: u64,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    seatrack::logging::init(cli.log.as_deref())?;
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    runtime.block_on(async {
        match cli.command {
            Command::Demo(args) => seatrack::demo::run(args).await,
            Command::Router(args) => seatrack::router::run(args, ctrl_c()).await,
            // CPU-bound and synchronous (OpenCV): runs to completion on this thread.
            Command::Eval(EvalArgs { what: Some(EvalWhat::Trackers(args)), .. })
            | Command::Eval(EvalArgs { what: None, trackers: Some(args) }) => {
                seatrack_edge::eval::cli::run(&args).map(|_| ())
            }
            Command::Eval(EvalArgs { what: None, trackers: None }) => {
                anyhow::bail!("seatrack eval needs --out OUTDIR (see seatrack eval --help)")
            }
            Command::McuSim(args) => mcu_sim(args).await,
            Command::Eval(EvalArgs { what: Some(EvalWhat::Detector(args)), .. }) => {
                seatrack_edge::vision::detect::eval::run(&args).map(|_| ()).map_err(Into::into)
            }
            Command::Dataset(args) => seatrack_edge::vision::dataset::run(&args).map(|_| ()).map_err(Into::into),
            Command::Shore(args) => seatrack_shore::cli::main(args).await,
            Command::Edge(args) => edge(args).await,
        }
    })
}

async fn edge(args: EdgeArgs) -> anyhow::Result<()> {
    use seatrack_edge::config::EdgeConfig;
    let mut config = match &args.config {
        Some(path) => EdgeConfig::load(path)?,
        None => {
            let (Some(robot_id), Some(source), Some(mcu)) = (&args.robot_id, &args.source, &args.mcu) else {
                anyhow::bail!("seatrack edge needs --config FILE, or --robot-id, --source and --mcu");
            };
            let text = format!("robot_id = {robot_id:?}\nsource = {source:?}\nmcu = {mcu:?}\n");
            EdgeConfig::parse(&text, std::path::Path::new("<command line>"))?
        }
    };
    if let Some(robot_id) = &args.robot_id {
        config.robot_id = seatrack_common::keys::RobotId::new(robot_id)?;
    }
    if let Some(source) = &args.source {
        config.source.clone_from(source);
    }
    if let Some(mcu) = &args.mcu {
        config.mcu.clone_from(mcu);
    }
    if let Some(dir) = &args.journal_dir {
        config.journal.dir.clone_from(dir);
    }
    if let Some(model) = &args.model {
        config.model.clone_from(model);
    }
    let settings = config.zenoh.clone().overridden_by(&args.zenoh);
    let session = zenoh::open(settings.to_config()?).await.map_err(|e| anyhow::anyhow!("cannot open the zenoh session: {e}"))?;
    let shutdown = seatrack_edge::robot::CancellationToken::new();
    let on_signal = shutdown.clone();
    tokio::spawn(async move {
        ctrl_c().await;
        on_signal.cancel();
    });
    let robot_id = config.robot_id.clone();
    seatrack_edge::pipeline::run(config, session.clone(), shutdown).await?;
    let _ = session.close().await;
    println!("seatrack edge: {robot_id} stopped (MCU stopped, journal flushed)");
    Ok(())
}

async fn mcu_sim(args: McuSimArgs) -> anyhow::Result<()> {
    use seatrack_edge::robot::{closed_loop, sim};
    let config = sim::SimConfig { watchdog: std::time::Duration::from_millis(args.watchdog_ms), ..sim::SimConfig::default() };
    if args.closed_loop {
        let scenario = closed_loop::Scenario {
            duration: std::time::Duration::from_secs(args.seconds),
            sim: config,
            ..closed_loop::Scenario::default()
        };
        let report = closed_loop::run(&scenario);
        println!("{report:#?}");
        println!(
            "closed loop: target centred (+/-10 % of image width) in {:.1} % of {} frames after acquisition",
            report.centred_fraction() * 100.0,
            report.frames_after_acquisition
        );
        return Ok(());
    }
    anyhow::ensure!(args.pty, "choose --pty (serve the MCU protocol) or --closed-loop (run the scenario)");
    let cancel = seatrack_edge::robot::CancellationToken::new();
    let on_signal = cancel.clone();
    tokio::spawn(async move {
        // An error installing the handler leaves the process to be killed instead.
        let _ = tokio::signal::ctrl_c().await;
        on_signal.cancel();
    });
    let last = sim::serve_pty(config, cancel, |device| {
        println!("{}", device.display());
        println!("mcu-sim: serving the MCU protocol on {0}; point the edge at it with mcu = \"serial:{0}\". Ctrl-C stops.", device.display());
    })
    .await?;
    println!(
        "mcu-sim: stopped. frames {} (drives {}, heartbeats {}, bad {}), watchdog trips {}, final pose x {:.2} m y {:.2} m heading {:.0} deg",
        last.counters.frames,
        last.counters.drives,
        last.counters.heartbeats,
        last.counters.bad_frames,
        last.telemetry.watchdog_trips,
        last.pose.x_m,
        last.pose.y_m,
        last.pose.heading_rad.to_degrees()
    );
    Ok(())
}
