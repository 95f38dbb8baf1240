//! The shipped detector (models/seatrack-det.onnx): it loads from a clean clone after
//! scripts/setup, matches the reference output stored beside it to 1e-4, and finds the
//! targets of a seeded synthetic scene where the ground truth says they are.

use std::path::PathBuf;

use opencv::imgcodecs;
use seatrack_edge::vision::dataset;
use seatrack_edge::vision::detect::{Detector, DetectorConfig, Preprocessor};
use seatrack_edge::vision::synthetic::{self, CameraPose, ObjectClass, Path, Scene, SceneObject};

fn model_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/seatrack-det.onnx")
}

fn open() -> Detector {
    match Detector::open(&model_path(), DetectorConfig::default()) {
        Ok(d) => d,
        Err(e) => panic!("the shipped model must load: {e}"),
    }
}

#[test]
fn shipped_model_matches_its_reference_output() {
    let mut detector = open();
    assert_eq!(detector.class_names(), dataset::class_names().as_slice());
    let reference_path = model_path().with_extension("ref.json");
    let text = std::fs::read_to_string(&reference_path).expect("reference output beside the model");
    let reference: serde_json::Value = serde_json::from_str(&text).expect("reference is JSON");
    let shape: Vec<i64> = reference["output_shape"]
        .as_array()
        .expect("output_shape")
        .iter()
        .map(|v| v.as_i64().expect("integer dimension"))
        .collect();
    let expected: Vec<f32> = reference["output"]
        .as_array()
        .expect("output values")
        .iter()
        .map(|v| v.as_f64().expect("number") as f32)
        .collect();
    let png = model_path().with_file_name(reference["input_png"].as_str().expect("input_png"));
    let image = imgcodecs::imread(png.to_str().expect("utf-8 path"), imgcodecs::IMREAD_COLOR)
        .expect("read reference");
    let (w, h) = detector.input_size();
    let mut input = vec![0.0f32; 3 * (w * h) as usize];
    let geometry = Preprocessor::new()
        .prepare(&image, w, h, &mut input)
        .expect("reference image prepares");
    assert_eq!(
        (geometry.pad_x, geometry.pad_y, geometry.scale),
        (0, 0, 1.0),
        "reference PNG is at input size"
    );
    let (got_shape, got) = detector.run_raw(&input).expect("model runs");
    assert_eq!(got_shape, shape);
    assert_eq!(got.len(), expected.len());
    let worst = got
        .iter()
        .zip(&expected)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst <= 1e-4,
        "rust output differs from the stored onnx reference by {worst}"
    );
}

#[test]
fn shipped_model_finds_the_targets_of_a_seeded_scene() {
    // A clear day, the camera 1.2 m up: a life ring, a person and a buoy in front,
    // a boat further out, and a foam patch and a dark blob as distractors.
    let mut scene = Scene::new(2024);
    let at = |x_m: f32, z_m: f32| Path::fixed(x_m, z_m);
    scene.objects = vec![
        SceneObject::new(ObjectClass::LifeRing, at(-2.0, 9.0)),
        SceneObject::new(ObjectClass::Person, at(1.5, 11.0)),
        SceneObject::new(ObjectClass::Buoy, at(4.0, 14.0)),
        SceneObject::new(ObjectClass::Boat, at(-12.0, 40.0)),
        SceneObject::new(ObjectClass::Foam, at(0.0, 7.0)),
        SceneObject::new(ObjectClass::DarkBlob, at(-5.0, 16.0)),
    ];
    let (frame, truths) =
        synthetic::render(&scene, &CameraPose::default(), 10).expect("scene renders");
    let mut detector = open();
    let detections = detector.detect(&frame.color).expect("detect runs");
    let names = dataset::class_names();
    for truth in truths.iter().filter(|t| t.class.is_target()) {
        let gt = truth.bbox_in_image.expect("every target is in view");
        let best = detections
            .iter()
            .filter(|d| names[d.class_id] == truth.class.name())
            .map(|d| (d.bbox_in_image.iou(&gt), d.confidence))
            .fold((0.0f32, 0.0f32), |a, b| if b.0 > a.0 { b } else { a });
        assert!(
            best.0 >= 0.5 && best.1 >= 0.25,
            "{} at {gt:?} not found (best IoU {:.2}, confidence {:.2}); detections: {detections:?}",
            truth.class.name(),
            best.0,
            best.1
        );
    }
    // Nothing confident where there is no target (the distractors included).
    for d in detections.iter().filter(|d| d.confidence >= 0.5) {
        let on_target = truths.iter().filter(|t| t.class.is_target()).any(|t| {
            let gt = t.bbox_in_image.expect("in view");
            d.bbox_in_image.iou(&gt) >= 0.3
        });
        assert!(on_target, "confident false detection {d:?}");
    }
}
