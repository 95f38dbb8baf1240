//! seatrack's integration tests, one binary: edge, shore and Zenoh in one process.

mod shore_api;
mod shore_ingest;
mod shore_store;
mod shore_support;
mod shore_ws;
mod tidy;
mod wire_over_zenoh;
