//! The `seatrack` binary's library: start-up pieces shared by its subcommands, and
//! the demo, which wires the edge and shore crates together in one process, and the
//! end-to-end benchmarks run on it.

pub mod bench;
pub mod demo;
pub mod fleet;
pub mod logging;
pub mod netns;
pub mod router;
