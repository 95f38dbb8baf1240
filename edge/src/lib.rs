//! seatrack on the robot: frame sources, tracking, detection, the MCU link, the controller and the publishing service (landing issue by issue).

pub mod vision;
