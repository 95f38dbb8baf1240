//! seatrack's integration tests, one binary: edge, shore and Zenoh in one process.

mod tidy;
mod tracking;
mod wire_over_zenoh;
