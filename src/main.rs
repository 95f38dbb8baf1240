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
    /// Run the shore station: fleet ingest, fleet log, REST + websocket API, dashboard
    Shore(seatrack_shore::cli::ShoreArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    seatrack::logging::init(cli.log.as_deref())?;
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    runtime.block_on(async {
        match cli.command {
            Command::Demo(args) => seatrack::demo::run(args).await,
            Command::Shore(args) => seatrack_shore::cli::main(args).await,
        }
    })
}
