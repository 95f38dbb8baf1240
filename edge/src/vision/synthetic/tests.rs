//! Tests of the renderer: objects are drawn exactly where their ground truth says,
//! occlusion and leaving the image are counted, the pose moves the scene, and the
//! same inputs give the same bytes.

use super::*;
use opencv::core::{Mat, Vec3b};

fn quiet_scene() -> Scene {
    let mut scene = Scene::new(7);
    scene.camera.noise_sigma = 0.0;
    scene
}

/// Pixels that differ by more than `threshold` (any channel) between two images.
fn changed_pixels(a: &Mat, b: &Mat, threshold: u8) -> Vec<(i32, i32)> {
    let mut out = Vec::new();
    for y in 0..a.rows() {
        for x in 0..a.cols() {
            let pa = a.at_2d::<Vec3b>(y, x).unwrap();
            let pb = b.at_2d::<Vec3b>(y, x).unwrap();
            if (0..3).any(|k| pa[k].abs_diff(pb[k]) > threshold) {
                out.push((x, y));
            }
        }
    }
    out
}

fn inside(b: &BBox, x: i32, y: i32, margin: f32) -> bool {
    let (x, y) = (x as f32 + 0.5, y as f32 + 0.5);
    x >= b.x - margin
        && x <= b.x + b.width + margin
        && y >= b.y - margin
        && y <= b.y + b.height + margin
}

#[test]
fn every_class_is_drawn_inside_its_box_and_fills_it() {
    let empty = quiet_scene();
    let pose = CameraPose::default();
    // Anti-aliased edges spread up to 2-2.5 px around the exact silhouette.
    let (background, _) = render(&empty, &pose, 10).unwrap();
    for class in ObjectClass::TARGETS
        .iter()
        .chain(ObjectClass::DISTRACTORS.iter())
    {
        let mut scene = quiet_scene();
        let z = if *class == ObjectClass::Boat {
            30.0
        } else {
            10.0
        };
        scene
            .objects
            .push(SceneObject::new(*class, Path::fixed(0.5, z)).with_bob(0.0));
        let (frame, truths) = render(&scene, &pose, 10).unwrap();
        let truth = &truths[0];
        let bbox = truth
            .bbox_in_image
            .unwrap_or_else(|| panic!("{class:?} has no box"));
        assert!(
            truth.visible && truth.visible_fraction > 0.99,
            "{class:?}: {truth:?}"
        );
        assert!(
            (truth.distance_m - z).abs() < 0.2,
            "{class:?} distance {}",
            truth.distance_m
        );
        let changed = changed_pixels(&background.color, &frame.color, 25);
        assert!(!changed.is_empty(), "{class:?} is not drawn");
        let outside = changed
            .iter()
            .filter(|&&(x, y)| !inside(&bbox, x, y, 2.0))
            .count();
        let far: Vec<_> = changed
            .iter()
            .filter(|&&(x, y)| !inside(&bbox, x, y, 2.0))
            .collect();
        assert_eq!(
            outside, 0,
            "{class:?}: {outside} changed pixels outside {bbox:?}: {far:?}"
        );
        // The box is tight: changed pixels reach each of its four edges.
        let (mut x0, mut y0, mut x1, mut y1) = (i32::MAX, i32::MAX, i32::MIN, i32::MIN);
        for &(x, y) in &changed {
            (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
        }
        let tight = BBox::new(
            x0 as f32,
            y0 as f32,
            (x1 - x0 + 1) as f32,
            (y1 - y0 + 1) as f32,
        );
        let edges = [
            (tight.x, bbox.x),
            (tight.y, bbox.y),
            (tight.x + tight.width, bbox.x + bbox.width),
            (tight.y + tight.height, bbox.y + bbox.height),
        ];
        assert!(
            edges.iter().all(|(d, t)| (d - t).abs() <= 2.5),
            "{class:?}: drawn {tight:?} vs truth {bbox:?}"
        );
    }
}

#[test]
fn depth_holds_the_object_distance_in_millimetres() {
    let mut scene = quiet_scene();
    scene
        .objects
        .push(SceneObject::new(ObjectClass::Buoy, Path::fixed(0.0, 8.0)).with_bob(0.0));
    let (frame, truths) = render(&scene, &CameraPose::default(), 0).unwrap();
    let bbox = truths[0].bbox_in_image.unwrap();
    let (cx, cy) = bbox.center();
    let depth = frame.depth.as_ref().unwrap();
    let mm = *depth.at_2d::<u16>(cy as i32, cx as i32).unwrap();
    assert!(
        (f32::from(mm) / 1000.0 - truths[0].distance_m).abs() < 0.01,
        "depth {mm} mm"
    );
    // Sky has no reading; the sea below the object is farther than nothing.
    assert_eq!(*depth.at_2d::<u16>(2, 2).unwrap(), 0);
    let sea = *depth.at_2d::<u16>(470, 320).unwrap();
    assert!(
        sea > 1000 && sea < 8000,
        "sea depth at the bottom row {sea}"
    );
}

#[test]
fn nearer_objects_occlude_and_leaving_the_image_is_counted() {
    let mut scene = quiet_scene();
    scene
        .objects
        .push(SceneObject::new(ObjectClass::Buoy, Path::fixed(0.0, 25.0)).with_bob(0.0));
    scene
        .objects
        .push(SceneObject::new(ObjectClass::Boat, Path::fixed(0.0, 15.0)).with_bob(0.0));
    scene.objects.push(SceneObject::new(
        ObjectClass::LifeRing,
        Path::fixed(40.0, 10.0),
    ));
    scene.objects.push(SceneObject::new(
        ObjectClass::Person,
        Path::fixed(0.0, -5.0),
    ));
    let (_, truths) = render(&scene, &CameraPose::default(), 0).unwrap();
    assert!(
        truths[0].visible_fraction < 0.05 && !truths[0].visible,
        "buoy behind the boat: {:?}",
        truths[0]
    );
    assert!(
        truths[0].bbox_in_image.is_some(),
        "an occluded object keeps its box"
    );
    assert!(truths[1].visible_fraction > 0.99);
    assert_eq!(
        truths[2].bbox_in_image, None,
        "far to the right is outside the image"
    );
    assert!(!truths[2].visible);
    assert_eq!(truths[3].bbox_in_image, None, "behind the camera");
}

#[test]
fn turning_and_rolling_the_camera_moves_the_scene() {
    let mut scene = quiet_scene();
    scene
        .objects
        .push(SceneObject::new(ObjectClass::LifeRing, Path::fixed(0.0, 12.0)).with_bob(0.0));
    let pose = CameraPose::default();
    let (_, ahead) = render(&scene, &pose, 0).unwrap();
    let (_, turned) = render(
        &scene,
        &CameraPose {
            yaw_deg: 5.0,
            ..pose
        },
        0,
    )
    .unwrap();
    let (ax, _) = ahead[0].bbox_in_image.unwrap().center();
    let (tx, _) = turned[0].bbox_in_image.unwrap().center();
    let expected = -DEFAULT_FOCAL_PX * 5f32.to_radians().tan();
    assert!(
        ((tx - ax) - expected).abs() < 2.0,
        "turning right by 5 deg moved the ring by {} px",
        tx - ax
    );

    // Moving the robot 1 m east moves the ring left by about f * 1 / 12 px.
    let (_, moved) = render(&scene, &CameraPose { x_m: 1.0, ..pose }, 0).unwrap();
    let (mx, _) = moved[0].bbox_in_image.unwrap().center();
    assert!(
        ((mx - ax) + DEFAULT_FOCAL_PX / 12.0).abs() < 3.0,
        "moving east moved it by {}",
        mx - ax
    );

    // Pitching up moves everything down.
    let (_, pitched) = render(
        &scene,
        &CameraPose {
            pitch_deg: pose.pitch_deg + 3.0,
            ..pose
        },
        0,
    )
    .unwrap();
    assert!(
        pitched[0].bbox_in_image.unwrap().center().1
            > ahead[0].bbox_in_image.unwrap().center().1 + 20.0
    );
}

#[test]
fn rendering_is_deterministic_and_seeded() {
    let mut scene = Scene::new(42);
    scene.lighting = Lighting::dusk();
    scene.objects.push(SceneObject::new(
        ObjectClass::Person,
        Path::keys(&[(0, -2.0, 10.0), (30, 2.0, 12.0)]),
    ));
    let pose = CameraPose {
        roll_deg: 4.0,
        ..CameraPose::default()
    };
    let (a, ta) = render(&scene, &pose, 17).unwrap();
    let (b, tb) = render(&scene, &pose, 17).unwrap();
    assert_eq!(a.color.data_bytes().unwrap(), b.color.data_bytes().unwrap());
    assert_eq!(ta, tb);
    assert_eq!((a.frame_seq, a.captured_at_us), (17, 566_666));
    scene.seed = 43;
    let (c, _) = render(&scene, &pose, 17).unwrap();
    assert_ne!(a.color.data_bytes().unwrap(), c.color.data_bytes().unwrap());
}

#[test]
fn paths_interpolate_and_hold() {
    let path = Path::keys(&[(10, 0.0, 10.0), (0, 4.0, 0.0)]);
    assert_eq!(path.at(0.0), (4.0, 0.0));
    assert_eq!(path.at(5.0), (2.0, 5.0));
    assert_eq!(path.at(99.0), (0.0, 10.0));
}

#[test]
fn a_bad_camera_is_an_error() {
    let mut scene = Scene::new(1);
    scene.camera.width = 0;
    assert!(matches!(
        render(&scene, &CameraPose::default(), 0),
        Err(RenderError::BadCamera { .. })
    ));
}
