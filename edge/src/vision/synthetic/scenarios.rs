//! The named benchmark scenarios: one per condition the CamShift+Kalman paper claims
//! to handle, each 300 frames (10 s at 30 fps) with exact ground truth and a
//! visibility flag per frame. This is the shipped tracking benchmark suite; its
//! definition lives here, in code, not in data files.
//!
//! In every scenario the tracked target is object 0 of the scene, initialised from
//! its ground-truth box in frame 0.

use super::{
    CameraPose, Lighting, ObjectClass, ObjectTruth, Path, RenderError, Scene, SceneObject, render,
    splitmix64,
};
use crate::vision::frame::Frame;

/// Frames in every shipped scenario.
pub const SCENARIO_FRAMES: u32 = 300;

/// How the camera moves over a scenario.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraPath {
    /// A camera that does not move.
    Fixed(CameraPose),
    /// The robot rocking on the waves: sinusoidal roll, pitch and yaw about `base`.
    Rocking {
        base: CameraPose,
        roll_deg: f32,
        pitch_deg: f32,
        yaw_deg: f32,
        period_s: f32,
    },
    /// Poses at key frames, interpolated linearly (the robot turning or moving).
    Keys(Vec<(u32, CameraPose)>),
}

impl CameraPath {
    /// The pose at a frame of a camera running at `fps`.
    pub fn at(&self, frame: u32, fps: f32) -> CameraPose {
        match self {
            CameraPath::Fixed(pose) => *pose,
            CameraPath::Rocking {
                base,
                roll_deg,
                pitch_deg,
                yaw_deg,
                period_s,
            } => {
                let w = std::f32::consts::TAU * frame as f32 / fps.max(1.0) / period_s.max(0.1);
                CameraPose {
                    roll_deg: base.roll_deg + roll_deg * w.sin(),
                    // incommensurate periods so the motion never repeats exactly
                    pitch_deg: base.pitch_deg + pitch_deg * (w * 1.37 + 0.6).sin(),
                    yaw_deg: base.yaw_deg + yaw_deg * (w * 0.71 + 1.9).sin(),
                    ..*base
                }
            }
            CameraPath::Keys(keys) => {
                let Some(&(first_frame, first)) = keys.first() else {
                    return CameraPose::default();
                };
                if frame <= first_frame {
                    return first;
                }
                for pair in keys.windows(2) {
                    let ((fa, a), (fb, b)) = (pair[0], pair[1]);
                    if frame <= fb {
                        let s = (frame - fa) as f32 / (fb - fa).max(1) as f32;
                        let lerp = |x: f32, y: f32| x + (y - x) * s;
                        return CameraPose {
                            x_m: lerp(a.x_m, b.x_m),
                            z_m: lerp(a.z_m, b.z_m),
                            height_m: lerp(a.height_m, b.height_m),
                            yaw_deg: lerp(a.yaw_deg, b.yaw_deg),
                            pitch_deg: lerp(a.pitch_deg, b.pitch_deg),
                            roll_deg: lerp(a.roll_deg, b.roll_deg),
                        };
                    }
                }
                keys[keys.len() - 1].1
            }
        }
    }
}

/// A named sequence: a scene, a camera path and a length. The target is object 0.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub name: &'static str,
    /// What the scenario tests, one line.
    pub description: &'static str,
    pub scene: Scene,
    pub camera: CameraPath,
    pub frames: u32,
}

/// Index of the tracked target in every scenario's scene.
pub const TARGET_INDEX: usize = 0;

impl Scenario {
    /// The camera pose at a frame.
    pub fn pose(&self, frame: u32) -> CameraPose {
        self.camera.at(frame, self.scene.camera.fps)
    }

    /// Renders one frame and the ground truth of every object.
    pub fn render(&self, frame: u32) -> Result<(Frame, Vec<ObjectTruth>), RenderError> {
        render(&self.scene, &self.pose(frame), frame)
    }

    /// The same scenario cut to its first `frames` frames (for quick tests).
    pub fn truncated(mut self, frames: u32) -> Self {
        self.frames = self.frames.min(frames);
        self
    }
}

/// The names of the shipped scenarios, in suite order.
pub const NAMES: [&str; 8] = [
    "fast_motion",
    "distractor_crossing",
    "occlusion",
    "scale_change",
    "rocking",
    "fog",
    "dusk",
    "leave_and_return",
];

/// Every shipped scenario, in [`NAMES`] order.
pub fn suite() -> Vec<Scenario> {
    NAMES.iter().filter_map(|n| by_name(n)).collect()
}

/// One shipped scenario by name.
pub fn by_name(name: &str) -> Option<Scenario> {
    let pose = CameraPose::default();
    let n = SCENARIO_FRAMES;
    let s = match name {
        "fast_motion" => {
            // A life ring thrown about at 15-20 px per frame with abrupt reversals.
            let mut scene = Scene::new(101);
            scene.objects.push(SceneObject::new(
                ObjectClass::LifeRing,
                Path::keys(&[
                    (0, -3.0, 10.0),
                    (22, 3.5, 10.5),
                    (40, -1.0, 9.0),
                    (62, 4.0, 11.0),
                    (85, -4.0, 10.0),
                    (110, 0.0, 8.5),
                    (128, 3.5, 10.0),
                    (150, -3.5, 11.0),
                    (175, 2.0, 9.5),
                    (195, -2.5, 9.0),
                    (220, 4.0, 10.5),
                    (245, -3.5, 10.0),
                    (270, 2.5, 9.0),
                    (300, -2.0, 10.0),
                ]),
            ));
            scatter(&mut scene, 6, 7.0, 30.0);
            Scenario {
                name: "fast_motion",
                description: "a life ring moving 15-20 px/frame with abrupt reversals",
                scene,
                camera: CameraPath::Fixed(pose),
                frames: n,
            }
        }
        "distractor_crossing" => {
            // A second, slightly nearer orange ring passes in front of the target twice.
            let mut scene = Scene::new(202);
            scene.objects.push(SceneObject::new(
                ObjectClass::LifeRing,
                Path::keys(&[(0, -2.5, 12.0), (150, 1.0, 12.5), (300, 2.5, 12.0)]),
            ));
            scene.objects.push(
                SceneObject::new(
                    ObjectClass::LifeRing,
                    Path::keys(&[
                        (0, 5.5, 11.0),
                        (130, -5.0, 11.0),
                        (160, -5.0, 11.5),
                        (300, 6.0, 11.0),
                    ]),
                )
                .with_size(0.7),
            );
            scatter(&mut scene, 5, 7.0, 30.0);
            Scenario {
                name: "distractor_crossing",
                description: "a similar-coloured ring crosses in front of the target twice",
                scene,
                camera: CameraPath::Fixed(pose),
                frames: n,
            }
        }
        "occlusion" => {
            // A person drifting; a wave crest hides their lower half, then a boat passes
            // in front and hides them completely for about a second.
            let mut scene = Scene::new(303);
            scene.objects.push(SceneObject::new(
                ObjectClass::Person,
                Path::keys(&[(0, -1.5, 12.0), (300, 1.5, 12.0)]),
            ));
            scene.objects.push(
                SceneObject::new(
                    ObjectClass::WaveCrest,
                    Path::keys(&[(0, -9.0, 9.0), (130, 6.0, 9.0)]),
                )
                .with_size(2.5)
                .with_bob(0.0),
            );
            scene.objects.push(
                SceneObject::new(
                    ObjectClass::Boat,
                    Path::keys(&[(0, -14.0, 8.0), (300, 10.0, 8.0)]),
                )
                .with_bob(0.02),
            );
            scatter(&mut scene, 5, 7.0, 30.0);
            Scenario {
                name: "occlusion",
                description: "partial occlusion by a wave crest, then full occlusion by a passing boat",
                scene,
                camera: CameraPath::Fixed(pose),
                frames: n,
            }
        }
        "scale_change" => {
            // A buoy approaches from 25 m to 4 m and recedes to 20 m (12 px to 75 px wide).
            let mut scene = Scene::new(404);
            scene.objects.push(SceneObject::new(
                ObjectClass::Buoy,
                Path::keys(&[(0, 1.5, 25.0), (150, 0.3, 4.0), (300, -1.5, 20.0)]),
            ));
            scatter(&mut scene, 6, 6.0, 30.0);
            Scenario {
                name: "scale_change",
                description: "a buoy approaches from 25 m to 4 m and recedes",
                scene,
                camera: CameraPath::Fixed(CameraPose {
                    pitch_deg: -11.0,
                    ..pose
                }),
                frames: n,
            }
        }
        "rocking" => {
            // The robot rolls, pitches and yaws on the swell; the scene swings around.
            let mut scene = Scene::new(505);
            scene.sea.roughness = 1.4;
            scene.objects.push(SceneObject::new(
                ObjectClass::LifeRing,
                Path::keys(&[(0, 1.0, 10.0), (300, -1.0, 11.0)]),
            ));
            scatter(&mut scene, 6, 6.0, 30.0);
            Scenario {
                name: "rocking",
                description: "camera roll 10 deg, pitch 5 deg, yaw 6 deg from the robot rocking",
                scene,
                camera: CameraPath::Rocking {
                    base: pose,
                    roll_deg: 10.0,
                    pitch_deg: 5.0,
                    yaw_deg: 6.0,
                    period_s: 2.4,
                },
                frames: n,
            }
        }
        "fog" => {
            let mut scene = Scene::new(606);
            scene.lighting = Lighting::fog();
            scene.objects.push(SceneObject::new(
                ObjectClass::LifeRing,
                Path::keys(&[
                    (0, -3.0, 14.0),
                    (100, 0.0, 12.0),
                    (200, 2.5, 15.0),
                    (300, -1.0, 13.0),
                ]),
            ));
            scatter(&mut scene, 6, 7.0, 30.0);
            Scenario {
                name: "fog",
                description: "low contrast: a life ring in fog at 12-15 m",
                scene,
                camera: CameraPath::Fixed(pose),
                frames: n,
            }
        }
        "dusk" => {
            let mut scene = Scene::new(707);
            scene.lighting = Lighting::dusk();
            scene.objects.push(SceneObject::new(
                ObjectClass::Person,
                Path::keys(&[
                    (0, 2.5, 9.0),
                    (120, -1.5, 10.0),
                    (220, 1.5, 8.0),
                    (300, -2.0, 9.0),
                ]),
            ));
            scatter(&mut scene, 6, 6.0, 30.0);
            Scenario {
                name: "dusk",
                description: "low contrast: a person in the water at dusk",
                scene,
                camera: CameraPath::Fixed(pose),
                frames: n,
            }
        }
        "leave_and_return" => {
            // The robot turns away (the ring leaves the image) and back.
            let mut scene = Scene::new(808);
            scene.objects.push(SceneObject::new(
                ObjectClass::LifeRing,
                Path::fixed(0.5, 11.0),
            ));
            scene
                .objects
                .push(SceneObject::new(ObjectClass::Buoy, Path::fixed(9.0, 16.0)));
            scatter(&mut scene, 8, 6.0, 30.0);
            let turned = CameraPose {
                yaw_deg: 50.0,
                ..pose
            };
            Scenario {
                name: "leave_and_return",
                description: "the robot turns 50 deg away (the target leaves the image for 2 s) and back",
                scene,
                camera: CameraPath::Keys(vec![
                    (0, pose),
                    (60, pose),
                    (110, turned),
                    (170, turned),
                    (220, pose),
                ]),
                frames: n,
            }
        }
        _ => return None,
    };
    Some(s)
}

/// Adds `count` seeded distractors (foam, glare, dark blobs; some drifting) between
/// `near_m` and `far_m`, spread across the view.
fn scatter(scene: &mut Scene, count: usize, near_m: f32, far_m: f32) {
    let mut state = scene.seed;
    let mut next = || {
        state = splitmix64(state);
        (state >> 40) as f32 / (1u64 << 24) as f32
    };
    for i in 0..count {
        let class = [ObjectClass::Foam, ObjectClass::Glare, ObjectClass::DarkBlob][i % 3];
        let z = near_m + (far_m - near_m) * next();
        let x = (next() - 0.5) * z * 1.3;
        let drift = (next() - 0.5) * 3.0;
        let size = class.nominal_size_m() * (0.6 + 0.8 * next());
        scene.objects.push(
            SceneObject::new(
                class,
                Path::keys(&[(0, x, z), (SCENARIO_FRAMES, x + drift, z)]),
            )
            .with_size(size)
            .with_bob(0.0),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::Vec3b;
    use opencv::prelude::*;

    #[test]
    fn the_suite_has_every_named_condition_at_full_length() {
        let suite = suite();
        assert_eq!(suite.len(), NAMES.len());
        for s in &suite {
            assert!(s.frames >= 300, "{}", s.name);
            assert!(
                s.scene.objects[TARGET_INDEX].class.is_target(),
                "{}",
                s.name
            );
        }
        assert!(by_name("no_such_scenario").is_none());
    }

    /// Renders a frame with and without the target; every changed pixel must lie in
    /// the target's box (2 px of anti-aliasing), and the box must be drawn into.
    fn check_target_drawn_in_box(s: &Scenario, frame: u32) -> (bool, f32) {
        let (with, truths) = s.render(frame).unwrap();
        let truth = &truths[TARGET_INDEX];
        let mut without = s.clone();
        without.scene.objects[TARGET_INDEX].size_m = 0.0;
        let (bare, _) = without.render(frame).unwrap();
        let mut changed_in = 0;
        for y in 0..with.height() {
            for x in 0..with.width() {
                let a = with.color.at_2d::<Vec3b>(y, x).unwrap();
                let b = bare.color.at_2d::<Vec3b>(y, x).unwrap();
                if (0..3).any(|k| a[k].abs_diff(b[k]) > 25) {
                    let b = truth
                        .bbox_in_image
                        .unwrap_or_else(|| panic!("{} frame {frame}: drawn, no box", s.name));
                    let (fx, fy) = (x as f32 + 0.5, y as f32 + 0.5);
                    assert!(
                        fx >= b.x - 2.0
                            && fx <= b.x + b.width + 2.0
                            && fy >= b.y - 2.0
                            && fy <= b.y + b.height + 2.0,
                        "{} frame {frame}: target pixel ({x},{y}) outside {b:?}",
                        s.name
                    );
                    changed_in += 1;
                }
            }
        }
        if truth.visible {
            assert!(
                changed_in > 20,
                "{} frame {frame}: visible target drew {changed_in} px",
                s.name
            );
        }
        (truth.visible, truth.visible_fraction)
    }

    #[test]
    fn every_scenario_draws_its_target_where_the_box_says() {
        for s in suite() {
            let (visible, _) = check_target_drawn_in_box(&s, 0);
            assert!(
                visible,
                "{}: target must be visible in frame 0 to initialise",
                s.name
            );
            for frame in [77, 151, 299] {
                check_target_drawn_in_box(&s, frame);
            }
        }
    }

    #[test]
    fn visibility_flags_follow_the_script() {
        let flags = |name: &str, frames: &[u32]| -> Vec<bool> {
            let s = by_name(name).unwrap();
            frames
                .iter()
                .map(|&f| s.render(f).unwrap().1[TARGET_INDEX].visible)
                .collect()
        };
        // The boat hides the person completely mid-sequence.
        let occ = by_name("occlusion").unwrap();
        let hidden = (150..260)
            .step_by(5)
            .filter(|&f| !occ.render(f).unwrap().1[TARGET_INDEX].visible)
            .count();
        assert!(
            hidden >= 4,
            "occlusion: only {hidden} sampled frames hidden"
        );
        // Turned away: out of the image, then back.
        assert_eq!(
            flags("leave_and_return", &[30, 140, 260]),
            vec![true, false, true]
        );
        let (_, truths) = by_name("leave_and_return").unwrap().render(140).unwrap();
        assert_eq!(truths[TARGET_INDEX].bbox_in_image, None);
    }

    #[test]
    fn camera_paths_interpolate() {
        let a = CameraPose::default();
        let b = CameraPose { yaw_deg: 40.0, ..a };
        let path = CameraPath::Keys(vec![(10, a), (20, b)]);
        assert_eq!(path.at(0, 30.0), a);
        assert!((path.at(15, 30.0).yaw_deg - 20.0).abs() < 1e-5);
        assert_eq!(path.at(99, 30.0), b);
        let rocking = CameraPath::Rocking {
            base: a,
            roll_deg: 10.0,
            pitch_deg: 0.0,
            yaw_deg: 0.0,
            period_s: 2.0,
        };
        assert!(
            (rocking.at(15, 30.0).roll_deg - 10.0).abs() < 1e-3,
            "quarter period is the peak"
        );
    }
}
