//! Vision on the robot: pure frames-in, estimates-out code (no I/O beyond loading models).

pub mod detect;
pub mod candidates;
