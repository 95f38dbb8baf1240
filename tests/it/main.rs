//! seatrack's integration tests, one binary: edge, shore and Zenoh in one process.

mod detector;
mod detector_model;
mod edge_link;
mod journal;
mod mcu_pty;
mod python_client;
mod routers;
mod tidy;
mod tracking;
mod wire_over_zenoh;
