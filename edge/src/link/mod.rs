//! The edge's link to the shore: the on-disk journal and (with the edge service) the
//! Zenoh publishing and command intake.

pub mod budget;
pub mod commands;
pub mod journal;
pub mod journal_server;
pub mod latest;
pub mod publisher;
