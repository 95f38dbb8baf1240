//! The `seatrack` binary's library: start-up pieces shared by its subcommands, and
//! the demo, which wires the edge and shore crates together in one process, and the
//! end-to-end benchmarks run on it.

#[cfg(feature = "shore")]
pub mod bench;
#[cfg(feature = "shore")]
pub mod demo;
#[cfg(feature = "shore")]
/// `seatrack fleet`: the fleet's keys and enrolment (in the shore's library, so its
/// benches can enrol a fleet too).
pub use seatrack_shore::enrolment as fleet;
pub mod logging;
#[cfg(feature = "shore")]
pub mod netns;
pub mod router;
