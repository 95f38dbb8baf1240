//! seatrack's integration tests, one binary: edge, shore and Zenoh in one process.

mod detector;
mod detector_model;
mod tidy;
mod wire_over_zenoh;
