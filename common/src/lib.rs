//! seatrack's API boundary: the wire schema, the Zenoh key expressions and the
//! Zenoh session configuration shared by the edge, the shore and outside clients.
//!
//! Everything another program needs to talk to seatrack is defined here once and
//! documented field by field in `docs/protocol.md` (checked against this code by
//! tests). The crate does no I/O of its own.

pub mod args;
pub mod keys;
pub mod session;
pub mod time;
pub mod wire;

pub use keys::{KeyError, RobotId, RobotKey, Topic};
pub use wire::{SCHEMA_VERSION, WireError};
