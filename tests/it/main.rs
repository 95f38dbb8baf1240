//! seatrack's integration tests, one binary: edge, shore and Zenoh in one process.

mod mcu_pty;
mod tidy;
mod wire_over_zenoh;
