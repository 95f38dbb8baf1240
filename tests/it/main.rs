//! seatrack's integration tests, one binary: edge, shore and Zenoh in one process.

mod detector;
mod detector_model;
mod edge_link;
mod edge_service;
mod journal;
mod mcu_pty;
mod python_client;
mod routers;
mod shore_api;
mod shore_ingest;
mod shore_store;
mod shore_support;
mod shore_ws;
mod target_lock;
mod tidy;
mod tracking;
mod wire_over_zenoh;
