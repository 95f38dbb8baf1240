//! The controller: from the locked track to a [`Drive`] and the [`Mode`] to be in.
//!
//! PID on the horizontal offset of the box centre from the image centre (normalised
//! image coordinates) steers; range from depth (RGB-D) or from the box height under a
//! pinhole model with a configured target size drives ahead to a standoff distance.
//! Coasting holds the last command briefly; lost stops or searches (slow rotation
//! toward where the target was last seen). An operator stop always wins. The mode
//! follows the float switch. **Invariant:** pure: plain Rust in, plain Rust out, no
//! I/O, no clock (time is an input), so every behaviour is tested by stepping it.

use std::time::Duration;

use seatrack_common::wire::{BoxNorm, TrackState};

use super::mcu::{Drive, Mode};

/// What to do once the locked target is lost.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LostPolicy {
    /// Stop and wait for the operator.
    Stop,
    /// Rotate in place at this fraction (0..1) of the mode's yaw rate, toward the side
    /// the target was last seen on.
    Search { yaw_rate: f32 },
}

/// Drive limits sent with every command, per mode (SI units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveLimits {
    pub max_yaw_rate_dps: f32,
    pub max_speed_mps: f32,
}

/// Controller settings. Gains act on the offset in normalised image units
/// (-0.5..0.5, positive right of centre) and give normalised commands (-1..1).
#[derive(Debug, Clone, PartialEq)]
pub struct ControlConfig {
    pub kp: f32,
    pub ki: f32,
    pub kd: f32,
    /// Integral term clamp (normalised yaw).
    pub integral_limit: f32,
    /// Offsets smaller than this are treated as centred (normalised image units).
    pub deadband: f32,
    /// Largest change of the yaw command per second (normalised per second).
    pub yaw_slew_per_s: f32,
    /// Largest change of the forward command per second (normalised per second).
    pub forward_slew_per_s: f32,
    /// Real height of the target, metres (range from box height).
    pub target_height_m: f32,
    /// Camera vertical field of view, degrees (range from box height).
    pub vertical_fov_deg: f32,
    /// Distance to hold from the target, metres.
    pub standoff_m: f32,
    /// Forward command per metre of range error.
    pub range_kp: f32,
    /// Most forward command (0..1) and most reverse (0..1) toward the standoff.
    pub max_forward: f32,
    pub max_reverse: f32,
    /// Forward is scaled down to zero as the offset grows to this (turn first).
    pub align_window: f32,
    /// How long a coasting track keeps the last command.
    pub coast_hold: Duration,
    pub lost: LostPolicy,
    pub land: DriveLimits,
    pub water: DriveLimits,
}

pub const DEFAULT_STANDOFF_M: f32 = 3.0;

impl Default for ControlConfig {
    fn default() -> ControlConfig {
        ControlConfig {
            // Tuned on the closed-loop scenario (`closed_loop`): kp 3 / ki 0.4 centred
            // 91.6 % of frames, kp 4 / ki 2 99.7 %.
            kp: 4.0,
            ki: 2.0,
            kd: 0.15,
            integral_limit: 0.5,
            deadband: 0.01,
            yaw_slew_per_s: 6.0,
            forward_slew_per_s: 1.0,
            target_height_m: 0.6,
            vertical_fov_deg: 55.0,
            standoff_m: DEFAULT_STANDOFF_M,
            range_kp: 0.4,
            max_forward: 1.0,
            max_reverse: 0.3,
            align_window: 0.25,
            coast_hold: Duration::from_millis(700),
            lost: LostPolicy::Search { yaw_rate: 0.25 },
            land: DriveLimits {
                max_yaw_rate_dps: 60.0,
                max_speed_mps: 0.3,
            },
            water: DriveLimits {
                max_yaw_rate_dps: 30.0,
                max_speed_mps: 0.8,
            },
        }
    }
}

/// The locked track as the controller sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackObservation {
    pub state: TrackState,
    pub bbox_norm: BoxNorm,
    /// Distance to the target from the depth image, metres, when an RGB-D frame gives it.
    pub depth_m: Option<f32>,
}

/// One controller input, per frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlInput {
    /// Monotonic time of the frame.
    pub now: Duration,
    /// The locked track, `None` when nothing is locked.
    pub track: Option<TrackObservation>,
    /// An operator (or shutdown) stop is in force.
    pub stop: bool,
    /// The float switch from the last telemetry, `None` before any.
    pub in_water: Option<bool>,
}

/// What the controller is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// A stop is in force.
    Stopped,
    /// Nothing locked (or no telemetry yet): still.
    Idle,
    Tracking,
    /// Holding the last command while the tracker coasts.
    Coasting,
    /// The target is lost and the policy is to search.
    Searching,
    /// The target is lost and the policy is to stop.
    Lost,
}

/// One controller output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    pub drive: Drive,
    /// The mode the MCU should be in (the link sends `SetMode` when it differs).
    pub mode: Mode,
    pub phase: Phase,
    /// Whether the controller is driving toward a target.
    pub engaged: bool,
    /// Estimated range to the target, metres.
    pub range_m: Option<f32>,
    /// Horizontal offset of the target from the image centre, normalised (-0.5..0.5).
    pub offset_x: Option<f32>,
}

/// The controller's state between frames.
#[derive(Debug, Clone)]
pub struct Controller {
    config: ControlConfig,
    integral: f32,
    last_offset: Option<f32>,
    last_time: Option<Duration>,
    last_seen_at: Option<Duration>,
    last_seen_side: f32,
    yaw: f32,
    forward: f32,
}

/// Range from the box height under a pinhole model: `H * f / h`, where `f` is the
/// focal length in units of the image height (`0.5 / tan(vfov / 2)`).
pub fn range_from_box_height(
    box_height_norm: f32,
    target_height_m: f32,
    vertical_fov_deg: f32,
) -> Option<f32> {
    let focal = 0.5 / (vertical_fov_deg.to_radians() / 2.0).tan();
    let range = target_height_m * focal / box_height_norm;
    (box_height_norm > 1e-4 && range.is_finite() && range > 0.0).then_some(range)
}

fn slew(current: f32, target: f32, max_step: f32) -> f32 {
    current + (target - current).clamp(-max_step, max_step)
}

impl Controller {
    pub fn new(config: ControlConfig) -> Controller {
        Controller {
            config,
            integral: 0.0,
            last_offset: None,
            last_time: None,
            last_seen_at: None,
            last_seen_side: 1.0,
            yaw: 0.0,
            forward: 0.0,
        }
    }

    pub fn config(&self) -> &ControlConfig {
        &self.config
    }

    fn reset_pid(&mut self) {
        self.integral = 0.0;
        self.last_offset = None;
    }

    /// One step: call once per frame (or whenever the track or the stop changes).
    pub fn step(&mut self, input: ControlInput) -> ControlOutput {
        let dt = match self.last_time {
            Some(last) if input.now > last => (input.now - last).as_secs_f32().min(0.5),
            _ => 0.0,
        };
        self.last_time = Some(input.now);
        let mode = match input.in_water {
            _ if input.stop => Mode::Idle,
            Some(true) => Mode::Water,
            Some(false) => Mode::Land,
            None => Mode::Idle,
        };
        let limits = if mode == Mode::Water {
            self.config.water
        } else {
            self.config.land
        };
        let output = |yaw: f32, forward: f32, phase, engaged, range_m, offset_x| ControlOutput {
            drive: Drive {
                yaw_rate: yaw,
                forward_speed: forward,
                max_yaw_rate_dps: limits.max_yaw_rate_dps,
                max_speed_mps: limits.max_speed_mps,
            },
            mode,
            phase,
            engaged,
            range_m,
            offset_x,
        };

        // Stop always wins: zero at once, no slew.
        if input.stop || mode == Mode::Idle {
            self.reset_pid();
            self.yaw = 0.0;
            self.forward = 0.0;
            let phase = if input.stop {
                Phase::Stopped
            } else {
                Phase::Idle
            };
            return output(0.0, 0.0, phase, false, None, None);
        }

        let (yaw_target, forward_target, phase, engaged, range_m, offset_x) = match input.track {
            Some(track)
                if track.state == TrackState::Locked && track.bbox_norm.is_within_image() =>
            {
                let b = track.bbox_norm;
                let offset = b.x + b.width / 2.0 - 0.5;
                self.last_seen_at = Some(input.now);
                if offset.abs() > 1e-3 {
                    self.last_seen_side = offset.signum();
                }
                let error = if offset.abs() <= self.config.deadband {
                    0.0
                } else {
                    offset - self.config.deadband * offset.signum()
                };
                if dt > 0.0 {
                    self.integral = (self.integral + self.config.ki * error * dt)
                        .clamp(-self.config.integral_limit, self.config.integral_limit);
                }
                let derivative = match (self.last_offset, dt > 0.0) {
                    (Some(last), true) => (offset - last) / dt,
                    _ => 0.0,
                };
                self.last_offset = Some(offset);
                let yaw = (self.config.kp * error + self.integral + self.config.kd * derivative)
                    .clamp(-1.0, 1.0);
                let range = track
                    .depth_m
                    .filter(|d| d.is_finite() && *d > 0.0)
                    .or_else(|| {
                        range_from_box_height(
                            b.height,
                            self.config.target_height_m,
                            self.config.vertical_fov_deg,
                        )
                    });
                let forward = match range {
                    Some(range) => {
                        let align = (1.0 - offset.abs() / self.config.align_window).max(0.0);
                        (self.config.range_kp * (range - self.config.standoff_m))
                            .clamp(-self.config.max_reverse, self.config.max_forward)
                            * align
                    }
                    None => 0.0,
                };
                (yaw, forward, Phase::Tracking, true, range, Some(offset))
            }
            Some(track)
                if track.state == TrackState::Coasting || track.state == TrackState::Locked =>
            {
                // Coasting (or a locked box outside the image): keep the last command briefly.
                let held = self
                    .last_seen_at
                    .is_some_and(|seen| input.now.saturating_sub(seen) <= self.config.coast_hold);
                if held {
                    (self.yaw, self.forward, Phase::Coasting, true, None, None)
                } else {
                    self.lost_behaviour()
                }
            }
            Some(track) if track.state == TrackState::Lost => self.lost_behaviour(),
            // Nothing locked (tentative and confirmed tracks are candidates only).
            _ => {
                self.reset_pid();
                self.last_seen_at = None;
                (0.0, 0.0, Phase::Idle, false, None, None)
            }
        };
        self.yaw = slew(self.yaw, yaw_target, self.config.yaw_slew_per_s * dt);
        self.forward = slew(
            self.forward,
            forward_target,
            self.config.forward_slew_per_s * dt,
        );
        if phase == Phase::Lost || phase == Phase::Idle {
            // Stopping is never rate limited.
            self.yaw = 0.0;
            self.forward = 0.0;
        }
        output(self.yaw, self.forward, phase, engaged, range_m, offset_x)
    }

    fn lost_behaviour(&mut self) -> (f32, f32, Phase, bool, Option<f32>, Option<f32>) {
        self.reset_pid();
        match self.config.lost {
            LostPolicy::Stop => (0.0, 0.0, Phase::Lost, false, None, None),
            LostPolicy::Search { yaw_rate } => (
                yaw_rate.clamp(0.0, 1.0) * self.last_seen_side,
                0.0,
                Phase::Searching,
                false,
                None,
                None,
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn locked(center_x: f32, height: f32) -> Option<TrackObservation> {
        Some(TrackObservation {
            state: TrackState::Locked,
            bbox_norm: BoxNorm {
                x: center_x - 0.05,
                y: 0.5 - height / 2.0,
                width: 0.1,
                height,
            },
            depth_m: None,
        })
    }

    fn input(ms: u64, track: Option<TrackObservation>) -> ControlInput {
        ControlInput {
            now: Duration::from_millis(ms),
            track,
            stop: false,
            in_water: Some(true),
        }
    }

    /// Runs `frames` frames at 30 fps from `start_ms` with the same track.
    fn run(
        c: &mut Controller,
        start_ms: u64,
        frames: u64,
        track: Option<TrackObservation>,
    ) -> ControlOutput {
        let mut out = None;
        for i in 0..frames {
            out = Some(c.step(input(start_ms + i * 33, track)));
        }
        out.expect("at least one frame")
    }

    #[test]
    fn range_from_box_height_follows_the_pinhole_model() {
        // 90 degree vertical fov: focal = 0.5 image heights; a 1 m target filling a
        // quarter of the image is 2 m away.
        let range = range_from_box_height(0.25, 1.0, 90.0).expect("a range");
        assert!((range - 2.0).abs() < 1e-4, "{range}");
        assert_eq!(range_from_box_height(0.0, 1.0, 90.0), None);
        assert_eq!(range_from_box_height(f32::NAN, 1.0, 90.0), None);
    }

    /// One table, one checker: where the target is -> which way the controller goes.
    #[test]
    fn steering_and_approach_table() {
        let config = ControlConfig::default();
        let at_standoff = 0.6 * (0.5 / (55f32.to_radians() / 2.0).tan()) / config.standoff_m;
        let far = at_standoff / 3.0; // three times the standoff
        let near = at_standoff * 2.0; // half the standoff
        // (name, centre x, box height, yaw sign, forward sign)
        let cases = [
            ("centred at standoff", 0.5, at_standoff, 0.0, 0.0),
            ("inside the deadband", 0.505, at_standoff, 0.0, 0.0),
            ("right of centre", 0.7, at_standoff, 1.0, 0.0),
            ("left of centre", 0.3, at_standoff, -1.0, 0.0),
            ("far and centred: approach", 0.5, far, 0.0, 1.0),
            ("too close: back off", 0.5, near, 0.0, -1.0),
            ("far but far off-centre: turn first", 0.85, far, 1.0, 0.0),
        ];
        for (name, x, h, yaw_sign, fwd_sign) in cases {
            let mut c = Controller::new(ControlConfig {
                ki: 0.0,
                ..config.clone()
            });
            let out = run(&mut c, 0, 15, locked(x, h));
            let sign = |v: f32| if v.abs() < 0.02 { 0.0 } else { v.signum() };
            assert_eq!(
                sign(out.drive.yaw_rate),
                yaw_sign,
                "{name}: yaw {}",
                out.drive.yaw_rate
            );
            assert_eq!(
                sign(out.drive.forward_speed),
                fwd_sign,
                "{name}: forward {}",
                out.drive.forward_speed
            );
            assert_eq!(out.phase, Phase::Tracking, "{name}");
            assert!(out.drive.is_valid(), "{name}: {:?}", out.drive);
        }
    }

    #[test]
    fn depth_overrides_the_box_height_range() {
        let mut c = Controller::new(ControlConfig::default());
        let mut track = locked(0.5, 0.9).expect("track"); // box says very close
        track.depth_m = Some(10.0); // depth says far
        let out = run(&mut c, 0, 30, Some(track));
        assert_eq!(out.range_m, Some(10.0));
        assert!(out.drive.forward_speed > 0.5, "{:?}", out.drive);
    }

    #[test]
    fn yaw_command_is_rate_limited() {
        let mut c = Controller::new(ControlConfig::default());
        c.step(input(0, locked(0.5, 0.1)));
        let out = c.step(input(33, locked(0.95, 0.1)));
        let max_step = ControlConfig::default().yaw_slew_per_s * 0.033;
        assert!(
            out.drive.yaw_rate > 0.0 && out.drive.yaw_rate <= max_step + 1e-4,
            "{}",
            out.drive.yaw_rate
        );
    }

    #[test]
    fn stop_always_wins_at_once() {
        let mut c = Controller::new(ControlConfig::default());
        let moving = run(&mut c, 0, 30, locked(0.6, 0.02));
        assert!(
            moving.drive.yaw_rate > 0.2 && moving.drive.forward_speed > 0.2,
            "{:?}",
            moving.drive
        );
        let out = c.step(ControlInput {
            stop: true,
            ..input(1000, locked(0.6, 0.02))
        });
        assert_eq!((out.drive.yaw_rate, out.drive.forward_speed), (0.0, 0.0));
        assert_eq!(out.phase, Phase::Stopped);
        assert_eq!(
            out.mode,
            Mode::Idle,
            "a stop must not re-arm the MCU with SetMode"
        );
        assert!(!out.engaged);
    }

    #[test]
    fn coasting_holds_briefly_then_the_lost_policy_applies() {
        for (policy, phase_after) in [
            (LostPolicy::Stop, Phase::Lost),
            (LostPolicy::Search { yaw_rate: 0.25 }, Phase::Searching),
        ] {
            let mut c = Controller::new(ControlConfig {
                lost: policy,
                ..ControlConfig::default()
            });
            let tracking = run(&mut c, 0, 30, locked(0.2, 0.05)); // target to the left
            let coasting = TrackObservation {
                state: TrackState::Coasting,
                ..locked(0.2, 0.05).expect("track")
            };
            let coasting_track = Some(coasting);
            let held = c.step(input(1000, coasting_track));
            assert_eq!(held.phase, Phase::Coasting);
            assert!(
                (held.drive.yaw_rate - tracking.drive.yaw_rate).abs() < 0.25,
                "{held:?} vs {tracking:?}"
            );
            let late = c.step(input(1000 + 800, coasting_track));
            assert_eq!(late.phase, phase_after, "{policy:?}");
            let lost = run(
                &mut c,
                2000,
                30,
                Some(TrackObservation {
                    state: TrackState::Lost,
                    ..coasting
                }),
            );
            assert_eq!(lost.phase, phase_after);
            assert_eq!(lost.drive.forward_speed, 0.0);
            match policy {
                LostPolicy::Stop => assert_eq!(lost.drive.yaw_rate, 0.0),
                // Searches toward the side it was last seen on (left).
                LostPolicy::Search { yaw_rate } => assert!(
                    (lost.drive.yaw_rate + yaw_rate).abs() < 1e-4,
                    "{:?}",
                    lost.drive
                ),
            }
        }
    }

    #[test]
    fn mode_follows_the_float_switch() {
        let mut c = Controller::new(ControlConfig::default());
        let land = c.step(ControlInput {
            in_water: Some(false),
            ..input(0, locked(0.5, 0.1))
        });
        assert_eq!(land.mode, Mode::Land);
        assert_eq!(
            land.drive.max_yaw_rate_dps,
            ControlConfig::default().land.max_yaw_rate_dps
        );
        let water = c.step(ControlInput {
            in_water: Some(true),
            ..input(33, locked(0.5, 0.1))
        });
        assert_eq!(water.mode, Mode::Water);
        assert_eq!(
            water.drive.max_speed_mps,
            ControlConfig::default().water.max_speed_mps
        );
        let unknown = c.step(ControlInput {
            in_water: None,
            ..input(66, locked(0.9, 0.1))
        });
        assert_eq!(
            (unknown.mode, unknown.drive.yaw_rate),
            (Mode::Idle, 0.0),
            "no telemetry, no motion"
        );
    }

    #[test]
    fn garbage_boxes_never_produce_an_invalid_drive() {
        let mut c = Controller::new(ControlConfig::default());
        for (i, v) in [f32::NAN, f32::INFINITY, -3.0, 0.0, 1e30]
            .into_iter()
            .enumerate()
        {
            let track = TrackObservation {
                state: TrackState::Locked,
                bbox_norm: BoxNorm {
                    x: v,
                    y: v,
                    width: v,
                    height: v,
                },
                depth_m: Some(v),
            };
            let out = c.step(input(i as u64 * 33, Some(track)));
            assert!(out.drive.is_valid(), "{v}: {:?}", out.drive);
        }
    }
}
