//! `seatrack`: the one binary. Parses the command line, starts logging, and hands
//! over to the library that owns each subcommand.

use clap::{Parser, Subcommand};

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
    /// Render a labelled synthetic dataset (letterboxed PNGs + YOLO labels) for the detector
    Dataset(seatrack_edge::vision::dataset::DatasetArgs),
    /// Score the detector (AP@0.5 per class, mAP, precision/recall, ms) on a held-out synthetic set
    EvalDetector(seatrack_edge::vision::detect::eval::EvalDetectorArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    seatrack::logging::init(cli.log.as_deref())?;
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    runtime.block_on(async {
        match cli.command {
            Command::Demo(args) => seatrack::demo::run(args).await,
            Command::Dataset(args) => seatrack_edge::vision::dataset::run(&args).map(|_| ()).map_err(Into::into),
            Command::EvalDetector(args) => {
                seatrack_edge::vision::detect::eval::run(&args).map(|_| ()).map_err(Into::into)
            }
        }
    })
}
