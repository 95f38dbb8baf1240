//! The closed loop in simulation: a target moving in the world, a pinhole camera on
//! the simulated robot projecting it into normalised image coordinates, a model of
//! the tracker's output (noise, occlusions, coasting, lost), the controller, and the
//! simulated MCU, joined by the real wire codec in both directions.
//!
//! Deterministic (virtual time, seeded noise), so the centring figure is a test: once
//! the target is acquired, its true centre stays within +/-10 % of the image width of
//! the centre in at least 90 % of frames.

use std::time::Duration;

use seatrack_common::wire::{BoxNorm, ImageSize, TrackState};

use super::control::{ControlConfig, ControlInput, Controller, TrackObservation};
use super::mcu::{Message, Mode};
use super::mcu_link::{McuEvent, PiEndpoint};
use super::sim::{Pose, SimConfig, SimMcu, TELEMETRY_PERIOD};

/// A pinhole camera looking along the robot's heading, optical axis level.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    pub horizontal_fov_deg: f32,
    pub image: ImageSize,
    /// Height of the optical centre above the target's base, metres.
    pub mount_height_m: f32,
}

impl Default for PinholeCamera {
    fn default() -> PinholeCamera {
        PinholeCamera {
            horizontal_fov_deg: 69.0,
            image: ImageSize {
                width_px: 640,
                height_px: 480,
            },
            mount_height_m: 0.3,
        }
    }
}

impl PinholeCamera {
    /// Focal length in pixels (square pixels).
    pub fn focal_px(&self) -> f64 {
        f64::from(self.image.width_px)
            / 2.0
            / (f64::from(self.horizontal_fov_deg).to_radians() / 2.0).tan()
    }

    pub fn vertical_fov_deg(&self) -> f32 {
        (2.0 * (f64::from(self.image.height_px) / 2.0 / self.focal_px()).atan()).to_degrees() as f32
    }

    /// Where a target of `width_m` x `height_m` standing at `(x_m, y_m)` appears, as a
    /// box in normalised image coordinates; `None` behind the camera or outside the image.
    pub fn project(
        &self,
        pose: Pose,
        x_m: f64,
        y_m: f64,
        width_m: f64,
        height_m: f64,
    ) -> Option<BoxNorm> {
        let (dx, dy) = (x_m - pose.x_m, y_m - pose.y_m);
        let (sin, cos) = pose.heading_rad.sin_cos();
        let depth = dx * sin + dy * cos; // along the heading
        let right = dx * cos - dy * sin; // to the right of it
        if depth < 0.2 {
            return None;
        }
        let f = self.focal_px();
        let (w, h) = (
            f64::from(self.image.width_px),
            f64::from(self.image.height_px),
        );
        let cx = w / 2.0 + f * right / depth;
        let box_w = f * width_m / depth;
        let top = h / 2.0 - f * (height_m - f64::from(self.mount_height_m)) / depth;
        let bottom = h / 2.0 + f * f64::from(self.mount_height_m) / depth;
        if cx < 0.0 || cx > w {
            return None;
        }
        let x0 = (cx - box_w / 2.0).max(0.0);
        let x1 = (cx + box_w / 2.0).min(w);
        let y0 = top.max(0.0);
        let y1 = bottom.min(h);
        Some(BoxNorm {
            x: (x0 / w) as f32,
            y: (y0 / h) as f32,
            width: ((x1 - x0) / w) as f32,
            height: ((y1 - y0) / h) as f32,
        })
    }
}

/// A target drifting on the sea: a centre point plus a slow figure of eight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetPath {
    pub centre_x_m: f64,
    pub centre_y_m: f64,
    pub amplitude_x_m: f64,
    pub period_x_s: f64,
    pub amplitude_y_m: f64,
    pub period_y_s: f64,
    pub width_m: f64,
    pub height_m: f64,
}

impl TargetPath {
    pub fn position(&self, t_s: f64) -> (f64, f64) {
        let tau = std::f64::consts::TAU;
        (
            self.centre_x_m + self.amplitude_x_m * (tau * t_s / self.period_x_s).sin(),
            self.centre_y_m + self.amplitude_y_m * (tau * t_s / self.period_y_s).sin(),
        )
    }
}

/// One closed-loop run.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub duration: Duration,
    pub fps: f64,
    pub sim: SimConfig,
    pub control: ControlConfig,
    pub camera: PinholeCamera,
    pub target: TargetPath,
    /// Standard deviation of the tracker's centre noise, normalised image units.
    pub centre_noise: f32,
    /// Intervals (start, length) when a wave hides the target: the tracker coasts.
    pub occlusions: Vec<(Duration, Duration)>,
    /// A track unseen this long is lost.
    pub lost_after: Duration,
    pub seed: u64,
}

impl Default for Scenario {
    /// The robot starts on the beach facing the sea; a life ring drifts 10 m out,
    /// sweeping +/-3 m across; two waves hide it for 0.4 s each.
    fn default() -> Scenario {
        let camera = PinholeCamera::default();
        let target = TargetPath {
            centre_x_m: 1.5,
            centre_y_m: 10.0,
            amplitude_x_m: 3.0,
            period_x_s: 40.0,
            amplitude_y_m: 1.5,
            period_y_s: 55.0,
            width_m: 0.6,
            height_m: 0.6,
        };
        let control = ControlConfig {
            target_height_m: target.height_m as f32,
            vertical_fov_deg: camera.vertical_fov_deg(),
            ..ControlConfig::default()
        };
        Scenario {
            duration: Duration::from_secs(60),
            fps: 30.0,
            sim: SimConfig::default(),
            control,
            camera,
            target,
            centre_noise: 0.004,
            occlusions: vec![
                (Duration::from_secs(20), Duration::from_millis(400)),
                (Duration::from_secs(41), Duration::from_millis(400)),
            ],
            lost_after: Duration::from_secs(1),
            seed: 5,
        }
    }
}

/// What a run measured.
#[derive(Debug, Clone, PartialEq)]
pub struct ClosedLoopReport {
    pub frames: u64,
    /// Frame at which the target was first locked.
    pub acquired_at_frame: Option<u64>,
    /// Frames from acquisition on, and those with the target's true centre within
    /// +/-10 % of the image width of the centre.
    pub frames_after_acquisition: u64,
    pub frames_centred: u64,
    pub max_abs_offset: f32,
    pub mean_abs_offset: f32,
    pub frames_coasting: u64,
    /// Seconds into the run when the float switch first reported water.
    pub entered_water_at_s: Option<f64>,
    /// Mode changes the MCU acknowledged.
    pub mode_acks: u64,
    pub final_mode: Mode,
    pub final_range_m: f64,
    pub final_pose: Pose,
    pub drive_frames: u64,
    /// Frames the MCU refused (should be 0).
    pub mcu_bad_frames: u64,
}

impl ClosedLoopReport {
    /// Fraction of frames after acquisition with the target centred (0..1).
    pub fn centred_fraction(&self) -> f64 {
        if self.frames_after_acquisition == 0 {
            0.0
        } else {
            self.frames_centred as f64 / self.frames_after_acquisition as f64
        }
    }
}

/// splitmix64: a tiny seeded generator, enough for noise.
struct Noise(u64);

impl Noise {
    fn uniform(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Roughly normal (Irwin-Hall of 4), mean 0, standard deviation `sigma`.
    fn normal(&mut self, sigma: f32) -> f32 {
        let sum: f32 = (0..4).map(|_| self.uniform()).sum();
        (sum - 2.0) * sigma * 3f32.sqrt()
    }
}

/// Runs `scenario` to the end.
pub fn run(scenario: &Scenario) -> ClosedLoopReport {
    let mut sim = SimMcu::new(scenario.sim.clone());
    let mut pi = PiEndpoint::new();
    let mut controller = Controller::new(scenario.control.clone());
    let mut noise = Noise(scenario.seed);
    let frames = (scenario.duration.as_secs_f64() * scenario.fps).round() as u64;
    let frame_period = Duration::from_secs_f64(1.0 / scenario.fps);

    let mut to_pi = Vec::new();
    let mut to_mcu = Vec::new();
    let mut events = Vec::new();
    let mut next_telemetry = Duration::ZERO;
    let mut next_heartbeat = Duration::ZERO;
    let mut in_water = None;
    let mut mode_in_force = Mode::Idle;
    // A SetMode awaiting its ack: (seq, mode, sent at).
    let mut pending_mode: Option<(u16, Mode, Duration)> = None;
    let mut last_box: Option<(BoxNorm, Duration)> = None;
    let mut last_velocity = 0.0f32;
    let mut report = ClosedLoopReport {
        frames,
        acquired_at_frame: None,
        frames_after_acquisition: 0,
        frames_centred: 0,
        max_abs_offset: 0.0,
        mean_abs_offset: 0.0,
        frames_coasting: 0,
        entered_water_at_s: None,
        mode_acks: 0,
        final_mode: Mode::Idle,
        final_range_m: 0.0,
        final_pose: sim.pose(),
        drive_frames: 0,
        mcu_bad_frames: 0,
    };
    let mut offset_sum = 0.0f64;

    for frame in 0..frames {
        let now = frame_period * frame as u32;
        // The MCU: time passes, telemetry at 10 Hz.
        sim.advance(now, &mut to_pi);
        while next_telemetry <= now {
            sim.send_telemetry(&mut to_pi);
            next_telemetry += TELEMETRY_PERIOD;
        }
        // The Pi hears it.
        pi.receive(&to_pi, &mut events);
        to_pi.clear();
        for event in events.drain(..) {
            match event {
                McuEvent::Received(Message::Telemetry(t)) => {
                    if t.in_water && report.entered_water_at_s.is_none() {
                        report.entered_water_at_s = Some(now.as_secs_f64());
                    }
                    in_water = Some(t.in_water);
                    mode_in_force = t.mode_in_force;
                }
                McuEvent::Received(Message::Ack { seq, .. })
                    if pending_mode.is_some_and(|(s, _, _)| s == seq) =>
                {
                    // An acked mode is in force (the next telemetry will say so too).
                    mode_in_force = pending_mode.map_or(mode_in_force, |(_, mode, _)| mode);
                    pending_mode = None;
                    report.mode_acks += 1;
                }
                McuEvent::Received(Message::Nack { seq, .. })
                    if pending_mode.is_some_and(|(s, _, _)| s == seq) =>
                {
                    pending_mode = None
                }
                _ => {}
            }
        }

        // The camera and the tracker.
        let t_s = now.as_secs_f64();
        let (tx, ty) = scenario.target.position(t_s);
        let pose = sim.pose();
        let truth = scenario.camera.project(
            pose,
            tx,
            ty,
            scenario.target.width_m,
            scenario.target.height_m,
        );
        let hidden = scenario
            .occlusions
            .iter()
            .any(|&(start, length)| now >= start && now < start + length);
        let track = match truth {
            Some(b) if !hidden => {
                let mut seen = b;
                seen.x =
                    (seen.x + noise.normal(scenario.centre_noise)).clamp(0.0, 1.0 - seen.width);
                if let Some((previous, at)) = last_box {
                    let dt = (now - at).as_secs_f32().max(1e-3);
                    last_velocity = (seen.x - previous.x) / dt;
                }
                last_box = Some((seen, now));
                Some(TrackObservation {
                    state: TrackState::Locked,
                    bbox_norm: seen,
                    depth_m: None,
                })
            }
            _ => match last_box {
                Some((b, at)) if now - at < scenario.lost_after => {
                    let mut predicted = b;
                    predicted.x =
                        (b.x + last_velocity * (now - at).as_secs_f32()).clamp(0.0, 1.0 - b.width);
                    Some(TrackObservation {
                        state: TrackState::Coasting,
                        bbox_norm: predicted,
                        depth_m: None,
                    })
                }
                Some(_) => Some(TrackObservation {
                    state: TrackState::Lost,
                    bbox_norm: BoxNorm {
                        x: 0.0,
                        y: 0.0,
                        width: 0.0,
                        height: 0.0,
                    },
                    depth_m: None,
                }),
                None => None,
            },
        };
        if report.acquired_at_frame.is_none()
            && track.is_some_and(|t| t.state == TrackState::Locked)
        {
            report.acquired_at_frame = Some(frame);
        }
        if track.is_some_and(|t| t.state == TrackState::Coasting) {
            report.frames_coasting += 1;
        }
        if report.acquired_at_frame.is_some() {
            report.frames_after_acquisition += 1;
            let offset = truth.map_or(0.5, |b| (b.x + b.width / 2.0 - 0.5).abs());
            offset_sum += f64::from(offset);
            report.max_abs_offset = report.max_abs_offset.max(offset);
            if offset <= 0.1 {
                report.frames_centred += 1;
            }
        }

        // The controller, and its commands on the wire.
        let out = controller.step(ControlInput {
            now,
            track,
            stop: false,
            in_water,
        });
        let retry = pending_mode.is_none_or(|(_, _, sent)| now - sent > Duration::from_millis(150));
        if out.mode != mode_in_force && retry {
            let seq = pi.encode(&Message::SetMode(out.mode), &mut to_mcu);
            pending_mode = Some((seq, out.mode, now));
        }
        pi.encode(&Message::Drive(out.drive), &mut to_mcu);
        report.drive_frames += 1;
        if next_heartbeat <= now {
            pi.encode(
                &Message::Heartbeat {
                    uptime_ms: now.as_millis() as u32,
                },
                &mut to_mcu,
            );
            next_heartbeat += Duration::from_millis(100);
        }
        sim.receive(&to_mcu, now, &mut to_pi);
        to_mcu.clear();
    }

    let (tx, ty) = scenario.target.position(scenario.duration.as_secs_f64());
    let pose = sim.pose();
    report.final_pose = pose;
    report.final_range_m = ((tx - pose.x_m).powi(2) + (ty - pose.y_m).powi(2)).sqrt();
    report.final_mode = sim.mode();
    report.mcu_bad_frames = sim.counters().bad_frames;
    if report.frames_after_acquisition > 0 {
        report.mean_abs_offset = (offset_sum / report.frames_after_acquisition as f64) as f32;
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_projects_ahead_to_the_centre_and_right_to_the_right() {
        let camera = PinholeCamera::default();
        let pose = Pose {
            x_m: 0.0,
            y_m: 0.0,
            heading_rad: 0.0,
        };
        let ahead = camera.project(pose, 0.0, 10.0, 0.6, 0.6).expect("visible");
        assert!((ahead.x + ahead.width / 2.0 - 0.5).abs() < 1e-4);
        let right = camera.project(pose, 2.0, 10.0, 0.6, 0.6).expect("visible");
        assert!(right.x + right.width / 2.0 > 0.6);
        assert_eq!(camera.project(pose, 0.0, -5.0, 0.6, 0.6), None, "behind");
        // Turned right by 90 degrees, a target due east is dead ahead.
        let east = Pose {
            heading_rad: std::f64::consts::FRAC_PI_2,
            ..pose
        };
        let b = camera.project(east, 10.0, 0.0, 0.6, 0.6).expect("visible");
        assert!((b.x + b.width / 2.0 - 0.5).abs() < 1e-4);
        // Box height shrinks with distance as the pinhole model says.
        let near = camera.project(pose, 0.0, 5.0, 0.6, 0.6).expect("visible");
        assert!(
            (near.height / ahead.height - 2.0).abs() < 0.05,
            "{} vs {}",
            near.height,
            ahead.height
        );
    }

    /// The target: once acquired, the target stays within +/-10 % of the
    /// image centre horizontally in at least 90 % of frames. The robot walks off the
    /// beach, the float switch flips, the MCU acks water mode, and it holds standoff.
    #[test]
    fn closed_loop_keeps_the_target_centred() {
        let scenario = Scenario::default();
        let report = run(&scenario);
        let fraction = report.centred_fraction();
        println!(
            "closed loop: centred in {:.1} % of frames after acquisition: {report:#?}",
            fraction * 100.0
        );
        assert!(
            fraction >= 0.90,
            "centred in {:.1} % of frames: {report:#?}",
            fraction * 100.0
        );
        assert!(report.acquired_at_frame == Some(0), "{report:#?}");
        assert!(
            report.entered_water_at_s.is_some(),
            "reached the water: {report:#?}"
        );
        assert_eq!(report.final_mode, Mode::Water, "{report:#?}");
        assert_eq!(
            report.mode_acks, 2,
            "land, then water, each acked once: {report:#?}"
        );
        assert!(
            report.frames_coasting >= 20,
            "the waves made it coast: {report:#?}"
        );
        assert!(
            (report.final_range_m - f64::from(scenario.control.standoff_m)).abs() < 1.0,
            "{report:#?}"
        );
        assert_eq!(report.mcu_bad_frames, 0);
    }

    #[test]
    fn closed_loop_is_deterministic() {
        let scenario = Scenario {
            duration: Duration::from_secs(10),
            ..Scenario::default()
        };
        assert_eq!(run(&scenario), run(&scenario));
    }
}
