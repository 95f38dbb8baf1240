//! Each tracker against a fixed accuracy floor on short synthetic scenarios, and the
//! errors for misuse.

use super::*;
use crate::vision::synthetic::scenarios::{self, TARGET_INDEX};

/// Runs a tracker over the first `frames` frames of a scenario; returns the fraction
/// of visible frames whose centre error is within 20 px.
pub(crate) fn precision_20(kind: TrackerKind, scenario: &str, frames: u32) -> f32 {
    precision_20_on(
        kind,
        &scenarios::by_name(scenario).unwrap().truncated(frames),
    )
}

fn precision_20_on(kind: TrackerKind, s: &scenarios::Scenario) -> f32 {
    let mut tracker = kind.create().unwrap();
    let (first, truths) = s.render(0).unwrap();
    tracker
        .init(&first, truths[TARGET_INDEX].bbox_in_image.unwrap())
        .unwrap();
    let (mut hits, mut scored) = (0, 0);
    for f in 1..s.frames {
        let (frame, truths) = s.render(f).unwrap();
        let estimate = tracker.update(&frame).unwrap();
        let truth = &truths[TARGET_INDEX];
        if !truth.visible {
            continue;
        }
        scored += 1;
        if let (Some(e), Some(t)) = (estimate.bbox_in_image, truth.bbox_in_image)
            && e.center_distance(&t) <= 20.0
        {
            hits += 1;
        }
    }
    hits as f32 / scored.max(1) as f32
}

#[test]
fn every_tracker_follows_a_drifting_ring() {
    for kind in [
        TrackerKind::CamShiftKalman,
        TrackerKind::Kcf,
        TrackerKind::Csrt,
    ] {
        let p = precision_20(kind, "distractor_crossing", 40);
        assert!(p >= 0.9, "{kind}: precision@20 {p} on the first 40 frames");
    }
}

/// Plain CamShift's hue histogram takes in the water and sky inside the box, so on
/// the suite its window grows over the sea at once (`docs/tracking.md`). On a
/// colourless (grey) sea only the target has hue, and there it works.
#[test]
fn plain_camshift_follows_a_ring_on_a_grey_sea() {
    use crate::vision::synthetic::{Lighting, ObjectClass, Path, Scene, SceneObject};
    let mut scene = Scene::new(9);
    scene.lighting = Lighting {
        glare: 0.0,
        water_bgr: [110.0, 110.0, 110.0],
        sky_horizon_bgr: [200.0, 200.0, 200.0],
        sky_zenith_bgr: [170.0, 170.0, 170.0],
        ..Lighting::day()
    };
    scene.objects.push(SceneObject::new(
        ObjectClass::LifeRing,
        Path::keys(&[(0, -2.0, 9.0), (60, 2.0, 10.0)]),
    ));
    let s = scenarios::Scenario {
        name: "grey_sea",
        description: "a life ring on a colourless sea",
        scene,
        camera: scenarios::CameraPath::Fixed(Default::default()),
        frames: 60,
    };
    let p = precision_20_on(TrackerKind::CamShift, &s);
    assert!(p >= 0.9, "camshift: precision@20 {p}");
}

#[test]
fn ours_holds_the_target_through_a_passing_boat() {
    // frames 0-260 include the full occlusion by the boat
    let ours = precision_20(TrackerKind::CamShiftKalman, "occlusion", 260);
    assert!(ours >= 0.9, "camshift-kalman precision@20 {ours}");
}

#[test]
fn ours_holds_the_target_through_fast_motion() {
    let ours = precision_20(TrackerKind::CamShiftKalman, "fast_motion", 90);
    assert!(ours >= 0.9, "camshift-kalman precision@20 {ours}");
}

#[test]
fn misuse_is_an_error() {
    let s = scenarios::by_name("fog").unwrap();
    let (frame, _) = s.render(0).unwrap();
    for kind in TrackerKind::ALL {
        let mut t = kind.create().unwrap();
        assert!(
            matches!(t.update(&frame), Err(TrackError::NotInitialised)),
            "{kind}"
        );
        let outside = BBox::new(700.0, 10.0, 20.0, 20.0);
        assert!(
            matches!(t.init(&frame, outside), Err(TrackError::BadBox { .. })),
            "{kind}"
        );
    }
    // A grey box has no colour for the CamShift trackers.
    let grey = opencv::core::Mat::new_rows_cols_with_default(
        480,
        640,
        opencv::core::CV_8UC3,
        opencv::core::Scalar::all(128.0),
    )
    .unwrap();
    let grey = Frame::new(grey, None, 0, 0).unwrap();
    let b = BBox::new(10.0, 10.0, 40.0, 40.0);
    assert!(matches!(
        TrackerKind::CamShift.create().unwrap().init(&grey, b),
        Err(TrackError::NoColour)
    ));
    assert!(matches!(
        TrackerKind::CamShiftKalman.create().unwrap().init(&grey, b),
        Err(TrackError::NoColour)
    ));
    // A frame of another size after init.
    let mut t = TrackerKind::CamShiftKalman.create().unwrap();
    t.init(&frame, BBox::new(100.0, 200.0, 40.0, 30.0)).unwrap();
    let small =
        opencv::core::Mat::new_rows_cols_with_default(240, 320, opencv::core::CV_8UC3, 0.0.into())
            .unwrap();
    let small = Frame::new(small, None, 1, 1).unwrap();
    assert!(matches!(
        t.update(&small),
        Err(TrackError::FrameSize { .. })
    ));
}

#[test]
fn names_round_trip() {
    for kind in TrackerKind::ALL {
        assert_eq!(kind.name().parse::<TrackerKind>().unwrap(), kind);
    }
    assert!("meanshift".parse::<TrackerKind>().is_err());
}

/// A 320x240 `ground` crossed by slanting 2 px lines of `stripe` every `spacing` rows,
/// each dropping half its spacing across the image: texture for the trackers' gradients.
fn striped_ground(
    ground: opencv::core::Scalar,
    stripe: opencv::core::Scalar,
    spacing: i32,
) -> opencv::core::Mat {
    use opencv::core::{CV_8UC3, Mat, Point};
    use opencv::imgproc;
    let mut img = Mat::new_rows_cols_with_default(240, 320, CV_8UC3, ground).unwrap();
    for y in (0..240).step_by(spacing as usize) {
        imgproc::line(
            &mut img,
            Point::new(0, y),
            Point::new(319, y + spacing / 2),
            stripe,
            2,
            8,
            0,
        )
        .unwrap();
    }
    img
}

/// A light-grey box (a pale hull) on a blue, striped sea at `x`.
fn pale_hull_at(x: i32, seq: u64) -> Frame {
    use opencv::core::{Rect, Scalar};
    use opencv::imgproc;
    let mut img = striped_ground(
        Scalar::new(140.0, 90.0, 40.0, 0.0),
        Scalar::new(165.0, 115.0, 55.0, 0.0),
        6,
    );
    imgproc::rectangle(
        &mut img,
        Rect::new(x, 100, 40, 24),
        Scalar::new(205.0, 208.0, 210.0, 0.0),
        -1,
        8,
        0,
    )
    .unwrap();
    // a dark cabin: the hull has some structure
    imgproc::rectangle(
        &mut img,
        Rect::new(x + 10, 104, 12, 8),
        Scalar::new(60.0, 60.0, 62.0, 0.0),
        -1,
        8,
        0,
    )
    .unwrap();
    Frame::new(img, None, seq, seq * 33_333).unwrap()
}

#[test]
fn a_pale_target_is_modelled_without_hue_and_followed() {
    use super::camshift_kalman::{CamShiftKalman, Config, Parts};
    use super::histogram::ColourSpace;
    let start = BBox::new(100.0, 100.0, 40.0, 24.0);
    // Hue alone cannot start on it: the hull has no saturation to speak of.
    let mut hue_only = CamShiftKalman::new(Config {
        parts: Parts {
            feature_selection: false,
            correlation: false,
            ..Parts::default()
        },
        ..Config::default()
    });
    assert!(matches!(
        hue_only.init(&pale_hull_at(100, 0), start),
        Err(TrackError::NoColour)
    ));
    // Feature selection picks a space that tells the hull from the sea, and the
    // colour model alone (no correlation filter) follows it.
    let mut t = CamShiftKalman::new(Config {
        parts: Parts {
            correlation: false,
            ..Parts::default()
        },
        ..Config::default()
    });
    t.init(&pale_hull_at(100, 0), start).unwrap();
    let space = t.colour_space().unwrap();
    assert_ne!(space, ColourSpace::HueSat, "{space:?}");
    for i in 1..25 {
        let x = 100 + 4 * i;
        let e = t.update(&pale_hull_at(x, i as u64)).unwrap();
        let b = e.bbox_in_image.expect("a box while the hull is in view");
        let (cx, cy) = b.center();
        assert!(
            (cx - (x as f32 + 20.0)).abs() < 6.0 && (cy - 112.0).abs() < 6.0,
            "frame {i}: {b:?} for the hull at x={x}"
        );
    }
}

#[test]
fn the_whole_tracker_stays_locked_on_the_pale_hull() {
    use super::camshift_kalman::CamShiftKalman;
    let mut t = CamShiftKalman::new(Default::default());
    t.init(&pale_hull_at(100, 0), BBox::new(100.0, 100.0, 40.0, 24.0))
        .unwrap();
    for i in 1..25 {
        let x = 100 + 4 * i;
        let e = t.update(&pale_hull_at(x, i as u64)).unwrap();
        assert_eq!(e.state, TrackerState::Locked, "frame {i}");
        let (cx, _) = e.bbox_in_image.unwrap().center();
        assert!((cx - (x as f32 + 20.0)).abs() < 6.0, "frame {i}: {cx}");
    }
}

/// A 30x40 red box with a white cross (the target, its left edge at `x`) in front of
/// a plain 60x80 red box (a look-alike, its left edge at `other`), on a dark,
/// striped ground.
fn crossed_target_beside_look_alike(x: i32, other: i32, seq: u64) -> Frame {
    use opencv::core::{Point, Rect, Scalar};
    use opencv::imgproc;
    let mut img = striped_ground(
        Scalar::new(90.0, 60.0, 30.0, 0.0),
        Scalar::new(110.0, 80.0, 45.0, 0.0),
        8,
    );
    let red = Scalar::new(40.0, 40.0, 200.0, 0.0);
    imgproc::rectangle(&mut img, Rect::new(other, 80, 60, 80), red, -1, 8, 0).unwrap();
    imgproc::rectangle(&mut img, Rect::new(x, 100, 30, 40), red, -1, 8, 0).unwrap();
    let white = Scalar::new(235.0, 235.0, 235.0, 0.0);
    imgproc::line(
        &mut img,
        Point::new(x + 15, 104),
        Point::new(x + 15, 135),
        white,
        3,
        8,
        0,
    )
    .unwrap();
    imgproc::line(
        &mut img,
        Point::new(x + 4, 114),
        Point::new(x + 25, 114),
        white,
        3,
        8,
        0,
    )
    .unwrap();
    Frame::new(img, None, seq, seq * 33_333).unwrap()
}

#[test]
fn a_clear_correlation_peak_holds_the_target_beside_a_look_alike() {
    use super::camshift_kalman::{CamShiftKalman, Config};
    use super::correlation::CfConfig;
    // The target moves right at 2 px a frame; the look-alike comes from the right at
    // 2 px a frame until it is 10 px behind the target, then moves with it: the
    // colour window merges the two, but only the target has the cross the
    // correlation filter learnt, and its peak stays clear (PSR 16-23 once merged).
    let at = |i: i32| {
        let x = 80 + 2 * i;
        (x, (x + 200 - 4 * i).max(x + 20))
    };
    let run = |config: Config| {
        let mut t = CamShiftKalman::new(config);
        let (x, other) = at(0);
        t.init(
            &crossed_target_beside_look_alike(x, other, 0),
            BBox::new(x as f32, 100.0, 30.0, 40.0),
        )
        .unwrap();
        (1..60)
            .map(|i| {
                let (x, other) = at(i);
                let e = t
                    .update(&crossed_target_beside_look_alike(x, other, i as u64))
                    .unwrap();
                let off = e
                    .bbox_in_image
                    .map_or(f32::INFINITY, |b| (b.center().0 - (x as f32 + 15.0)).abs());
                (i, e.state, off)
            })
            .collect::<Vec<_>>()
    };
    // The filter's peak stands when the colour window takes in the look-alike.
    for (i, state, off) in run(Config::default()) {
        assert!(
            state == TrackerState::Locked && off < 6.0,
            "frame {i}: {state:?}, {off:.1} px off the target"
        );
    }
    // Withdrawn whenever the window merges, it leaves the prediction to the colour
    // window. Its shape bound, the size held while a look-alike is near, and the
    // filter trained with its surround at half weight each keep the tracker on the
    // target here too, alone with the other two off (within 4 px); without all
    // three as well, it slides onto the look-alike. (The camera's motion is off
    // too: the ground's stripes say nothing about horizontal shifts, so what it
    // measures here is the two boxes moving, and its changes happen to hold the
    // target's velocity.)
    let never = Config {
        parts: super::camshift_kalman::Parts {
            camera_motion: false,
            ..Default::default()
        },
        cf_reacquire_psr: f32::INFINITY,
        max_aspect_change: f32::INFINITY,
        look_alike_size_scale: 1.0,
        cf: CfConfig {
            surround_weight: 1.0,
            ..CfConfig::default()
        },
        ..Config::default()
    };
    let worst = run(never)
        .into_iter()
        .map(|(_, _, off)| off)
        .fold(0.0f32, f32::max);
    assert!(worst > 20.0, "{worst:.1} px at worst");
}

/// A 24x40 red box with a white bar (the target, top-left at 140,60), a plain red
/// 24x40 box (a look-alike) below it whose top edge is at `other_top`, and a smaller
/// red box (another look-alike) up and to the left, on a dark striped ground.
fn target_among_look_alikes(other_top: i32, seq: u64) -> Frame {
    use opencv::core::{Point, Rect, Scalar};
    use opencv::imgproc;
    let mut img = striped_ground(
        Scalar::new(90.0, 60.0, 30.0, 0.0),
        Scalar::new(110.0, 80.0, 45.0, 0.0),
        8,
    );
    let red = Scalar::new(40.0, 40.0, 200.0, 0.0);
    imgproc::rectangle(&mut img, Rect::new(116, 36, 16, 24), red, -1, 8, 0).unwrap();
    imgproc::rectangle(&mut img, Rect::new(140, other_top, 24, 40), red, -1, 8, 0).unwrap();
    imgproc::rectangle(&mut img, Rect::new(140, 60, 24, 40), red, -1, 8, 0).unwrap();
    let white = Scalar::new(235.0, 235.0, 235.0, 0.0);
    imgproc::line(
        &mut img,
        Point::new(144, 72),
        Point::new(159, 72),
        white,
        3,
        8,
        0,
    )
    .unwrap();
    Frame::new(img, None, seq, seq * 33_333).unwrap()
}

#[test]
fn a_look_alike_touching_the_target_does_not_stretch_its_box() {
    use super::camshift_kalman::{CamShiftKalman, Config};
    // The target stands still; one look-alike comes up from below at 2 px a frame
    // until it touches the target's lower edge, and stays there, while another stands
    // up and to the left (team-mates in one colour). The colour window creeps down
    // onto the lower one, a few per cent a frame, under the growth bound. Returns the
    // largest height and the largest vertical offset of the target's centre.
    let other_top = |i: i32| (180 - 2 * i).max(100);
    let run = |config: Config| {
        let mut t = CamShiftKalman::new(config);
        t.init(
            &target_among_look_alikes(other_top(0), 0),
            BBox::new(140.0, 60.0, 24.0, 40.0),
        )
        .unwrap();
        let (mut height, mut off) = (0.0f32, 0.0f32);
        for i in 1..100 {
            let e = t
                .update(&target_among_look_alikes(other_top(i), i as u64))
                .unwrap();
            assert_eq!(e.state, TrackerState::Locked, "frame {i}");
            let b = e.bbox_in_image.unwrap();
            height = height.max(b.height);
            off = off.max((b.center().1 - 80.0).abs());
        }
        (height, off)
    };
    // The window's shape changes at most 1 % a frame, and its size counts for little
    // while a look-alike is near: the box stays within 22 % of the target's height.
    let (height, off) = run(Config::default());
    assert!(
        height < 1.22 * 40.0 && off < 4.0,
        "{height:.1} px tall, {off:.1} px off"
    );
    // Either rule alone lets it stretch farther; without both it takes in most of the
    // look-alike (about 74 px tall, 11 px off).
    for (name, config) in [
        (
            "no aspect bound",
            Config {
                max_aspect_change: f32::INFINITY,
                ..Config::default()
            },
        ),
        (
            "size measured as usual",
            Config {
                look_alike_size_scale: 1.0,
                ..Config::default()
            },
        ),
        (
            "neither",
            Config {
                max_aspect_change: f32::INFINITY,
                look_alike_size_scale: 1.0,
                ..Config::default()
            },
        ),
    ] {
        let (height, _) = run(config);
        assert!(height > 1.22 * 40.0, "{name}: {height:.1} px tall");
    }
}

/// A hand-held camera's view of a textured quay (rectangles of many colours, none
/// red) with a red box with a white cross walking right at 1 px a frame: the
/// 320x240 view's top-left corner in the 800x500 world is at `view`. Returns the
/// frame and the target's box in it.
fn target_seen_by_shaking_camera(view: (i32, i32), seq: u64) -> (Frame, BBox) {
    use opencv::core::{CV_8UC3, Mat, Point, Rect, Scalar};
    use opencv::imgproc;
    use opencv::prelude::*;
    let mut world =
        Mat::new_rows_cols_with_default(500, 800, CV_8UC3, Scalar::new(70.0, 80.0, 75.0, 0.0))
            .unwrap();
    let mut seed = 11u32;
    for _ in 0..400 {
        seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        let (x, y) = ((seed >> 8) % 780, (seed >> 16) % 480);
        let (w, h) = (6 + (seed % 29) as i32, 6 + ((seed >> 3) % 23) as i32);
        let g = f64::from((seed >> 5) % 200) + 30.0;
        // greens, blues and greys: no red in the scene
        let colour = Scalar::new(g, 0.5 * g + 60.0, 0.4 * g, 0.0);
        imgproc::rectangle(
            &mut world,
            Rect::new(x as i32, y as i32, w, h),
            colour,
            -1,
            8,
            0,
        )
        .unwrap();
    }
    let target = Rect::new(200 + seq as i32, 230, 24, 36);
    imgproc::rectangle(
        &mut world,
        target,
        Scalar::new(40.0, 40.0, 200.0, 0.0),
        -1,
        8,
        0,
    )
    .unwrap();
    let white = Scalar::new(235.0, 235.0, 235.0, 0.0);
    let (cx, cy) = (target.x + 12, target.y + 18);
    imgproc::line(
        &mut world,
        Point::new(cx - 8, cy),
        Point::new(cx + 8, cy),
        white,
        3,
        8,
        0,
    )
    .unwrap();
    imgproc::line(
        &mut world,
        Point::new(cx, cy - 10),
        Point::new(cx, cy + 10),
        white,
        3,
        8,
        0,
    )
    .unwrap();
    let img = Mat::roi(&world, Rect::new(view.0, view.1, 320, 240))
        .unwrap()
        .try_clone()
        .unwrap();
    let b = BBox::new(
        (target.x - view.0) as f32,
        (target.y - view.1) as f32,
        24.0,
        36.0,
    );
    (Frame::new(img, None, seq, seq * 33_333).unwrap(), b)
}

#[test]
fn a_jerking_camera_does_not_shake_off_the_target() {
    use super::camshift_kalman::{CamShiftKalman, Config, Parts};
    // The camera pans right at half a pixel a frame, and every 6 frames its view
    // jumps 48 px right and 16 down, or back (OTB's Couple: up to 42 px): twice
    // the target's width, past the correlation filter's window.
    let view = |i: u64| {
        let jerk = if (i / 6) % 2 == 1 { 48 } else { 0 };
        (120 + jerk + i as i32 / 2, 120 + jerk / 3)
    };
    let run = |camera_motion: bool| {
        let mut t = CamShiftKalman::new(Config {
            parts: Parts {
                camera_motion,
                ..Parts::default()
            },
            ..Config::default()
        });
        let (f, b) = target_seen_by_shaking_camera(view(0), 0);
        t.init(&f, b).unwrap();
        let (mut worst, mut locked) = (0.0f32, 0);
        for i in 1..80 {
            let (f, b) = target_seen_by_shaking_camera(view(i), i);
            let e = t.update(&f).unwrap();
            locked += u32::from(e.state == TrackerState::Locked);
            worst = worst.max(
                e.bbox_in_image
                    .map_or(f32::INFINITY, |e| e.center_distance(&b)),
            );
        }
        (worst, locked)
    };
    // Each jerk changes the camera's velocity, and the prediction moves with it.
    let (worst, locked) = run(true);
    assert!(
        worst < 5.0 && locked == 79,
        "{worst:.1} px at worst, locked {locked} of 79"
    );
    // Without it the prediction stays behind at every jerk (about 65 px at worst).
    let (worst, _) = run(false);
    assert!(
        worst > 30.0,
        "without camera motion: {worst:.1} px at worst"
    );
}
