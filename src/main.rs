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
    McuSim(seatrack_edge::robot::cli::McuSimArgs),
    /// Render a labelled synthetic dataset (letterboxed PNGs + YOLO labels) for the detector
    Dataset(seatrack_edge::vision::dataset::DatasetArgs),
    /// Run the shore station: fleet ingest, fleet log, REST + websocket API, dashboard
    Shore(seatrack_shore::cli::ShoreArgs),
    /// Run the robot's edge service: camera, detector, tracker, controller, MCU, Zenoh
    Edge(EdgeArgs),
    /// Benchmark a whole system in one process: capture -> websocket, command -> MCU latency
    Bench(seatrack::bench::BenchArgs),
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
            Command::McuSim(args) => seatrack_edge::robot::cli::run(args).await,
            Command::Eval(EvalArgs { what: Some(EvalWhat::Detector(args)), .. }) => {
                seatrack_edge::vision::detect::eval::run(&args).map(|_| ()).map_err(Into::into)
            }
            Command::Dataset(args) => seatrack_edge::vision::dataset::run(&args).map(|_| ()).map_err(Into::into),
            Command::Shore(args) => seatrack_shore::cli::main(args).await,
            Command::Edge(args) => edge(args).await,
            Command::Bench(args) => seatrack::bench::run(args).await,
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

