//! seatrack's integration tests, one binary: edge, shore and Zenoh in one process.

mod candidate_ids;
mod demo;
mod detector;
mod detector_model;
mod edge_faults;
mod edge_frames;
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
mod system_bench;
mod system_e2e;
mod system_faults;
mod system_netns;
mod system_support;
mod tidy;
mod tracking;
mod web_dashboard;
mod wire_over_zenoh;
