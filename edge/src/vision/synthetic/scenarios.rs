//! The named benchmark scenarios (filled in below).
