//! `seatrack`: the one binary. Parses the command line, starts logging, and hands
//! over to the library that owns each subcommand. The robot's slim build (no
//! `shore` feature) has the edge's subcommands only.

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
    #[cfg(feature = "shore")]
    /// Run a whole seatrack system in one process on loopback and show what flows
    Demo(seatrack::demo::DemoArgs),
    /// Run a Zenoh router linking robot sites and the shore (zenoh's router mode; enrolled,
    /// it enforces the fleet's access control)
    Router(seatrack::router::RouterArgs),
    /// Evaluate trackers on the synthetic suite and OTB folders: plots, table, summary.json
    Eval(EvalArgs),
    /// Simulate the robot's STM32 (docs/mcu-protocol.md) on a pty, or run the closed loop
    McuSim(seatrack_edge::robot::cli::McuSimArgs),
    /// Render a labelled synthetic dataset (letterboxed PNGs + YOLO labels) for the detector
    Dataset(seatrack_edge::vision::dataset::DatasetArgs),
    #[cfg(feature = "shore")]
    /// Run the shore station: fleet ingest, fleet log, REST + websocket API, dashboard
    Shore(seatrack_shore::cli::ShoreArgs),
    /// Run the robot's edge service: camera, detector, tracker, controller, MCU, Zenoh
    Edge(seatrack_edge::cli::EdgeArgs),
    #[cfg(feature = "shore")]
    /// Benchmark a whole system in one process: capture -> websocket, command -> MCU latency
    Bench(seatrack::bench::BenchArgs),
    #[cfg(feature = "shore")]
    /// The fleet's keys: `fleet init` (a CA and the shore's identity), `fleet enroll ROBOT_ID`,
    /// `fleet enroll-router NAME`, `fleet revoke NAME`
    Fleet(seatrack::fleet::FleetArgs),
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
    /// Score the detector (AP@0.5 per class, mAP, precision/recall, ms) on a held-out synthetic set,
    /// or with --otb its recall of labelled targets on real footage
    Detector(seatrack_edge::vision::detect::eval::EvalDetectorArgs),
}

/// Resolves on the first Ctrl-C or SIGTERM.
async fn ctrl_c() {
    let mut terminate =
        tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = async { match terminate.as_mut() { Some(s) => { s.recv().await; } None => std::future::pending().await } } => {}
    }
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    seatrack::logging::init(cli.log.as_deref())?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        match cli.command {
            #[cfg(feature = "shore")]
            Command::Demo(args) => seatrack::demo::run(args).await,
            Command::Router(args) => seatrack::router::run(args, ctrl_c()).await,
            // CPU-bound and synchronous (OpenCV): runs to completion on this thread.
            Command::Eval(EvalArgs {
                what: Some(EvalWhat::Trackers(args)),
                ..
            })
            | Command::Eval(EvalArgs {
                what: None,
                trackers: Some(args),
            }) => seatrack_edge::eval::cli::run(&args).map(|_| ()),
            Command::Eval(EvalArgs {
                what: None,
                trackers: None,
            }) => {
                anyhow::bail!("seatrack eval needs --out OUTDIR (see seatrack eval --help)")
            }
            Command::McuSim(args) => seatrack_edge::robot::cli::run(args).await,
            Command::Eval(EvalArgs {
                what: Some(EvalWhat::Detector(args)),
                ..
            }) => seatrack_edge::vision::detect::eval::run(&args)
                .map(|_| ())
                .map_err(Into::into),
            Command::Dataset(args) => seatrack_edge::vision::dataset::run(&args)
                .map(|_| ())
                .map_err(Into::into),
            #[cfg(feature = "shore")]
            Command::Shore(args) => seatrack_shore::cli::main(args).await,
            Command::Edge(args) => edge(args).await,
            #[cfg(feature = "shore")]
            Command::Bench(args) => seatrack::bench::run(args).await,
            #[cfg(feature = "shore")]
            Command::Fleet(args) => seatrack::fleet::run(&args).map_err(Into::into),
        }
    })
}

async fn edge(args: seatrack_edge::cli::EdgeArgs) -> anyhow::Result<()> {
    let config = args.to_config()?;
    if let Some(seconds) = args.bench {
        let report =
            seatrack_edge::bench::run(config, std::time::Duration::from_secs_f32(seconds)).await?;
        println!("{report}");
        return Ok(());
    }
    let settings = config.zenoh.clone().overridden_by(&args.zenoh);
    seatrack::logging::security(&settings)?;
    let session = zenoh::open(settings.to_config()?)
        .await
        .map_err(|e| anyhow::anyhow!("cannot open the zenoh session: {e}"))?;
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
