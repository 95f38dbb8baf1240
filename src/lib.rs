//! The `seatrack` binary's library: start-up pieces shared by its subcommands, and
//! the demo, which wires the edge and shore crates together in one process.

pub mod demo;
pub mod logging;
pub mod router;
