//! The shipped real-footage detector (models/yolox-nano.onnx, YOLOX-Nano on COCO):
//! its sidecar is read, `ort` reproduces the onnxruntime reference output stored
//! beside it, seatrack's YOLOX decoding and NMS give the reference's detections, its
//! top-left letterbox gives YOLOX's own `preproc`, and the edge picks it for real
//! sources. The reference was made once by tools/yolox-reference/make_reference.py.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use opencv::imgcodecs;
use opencv::prelude::*;
use seatrack_edge::config::{EdgeConfig, ModelReason};
use seatrack_edge::vision::detect::letterbox::{ColourOrder, PixelRange, Resize};
use seatrack_edge::vision::detect::{
    Detection, Detector, DetectorConfig, InputFormat, OutputLayout, Placement,
};
use seatrack_edge::vision::source::SourceSpec;
use sha2::Digest;

fn model_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/yolox-nano.onnx")
}

fn beside(name: &str) -> PathBuf {
    model_path().with_file_name(name)
}

fn reference() -> serde_json::Value {
    let text = std::fs::read_to_string(beside("yolox-nano.ref.json")).expect("reference json");
    serde_json::from_str(&text).expect("reference is json")
}

fn read_png(path: &Path) -> Mat {
    let image = imgcodecs::imread(path.to_str().expect("utf-8 path"), imgcodecs::IMREAD_COLOR)
        .expect("read png");
    assert!(!image.empty(), "{} decodes", path.display());
    image
}

fn open(config: DetectorConfig) -> Detector {
    match Detector::open(&model_path(), config) {
        Ok(d) => d,
        Err(e) => panic!("the shipped yolox model must load: {e}"),
    }
}

/// The model's own COCO names (an empty class map is the identity), at the
/// reference's threshold.
fn open_as_reference() -> Detector {
    open(DetectorConfig {
        confidence_threshold: reference()["score_threshold"].as_f64().expect("threshold") as f32,
        class_map: Some(BTreeMap::new()),
        ..DetectorConfig::default()
    })
}

/// (class name, score, [x, y, w, h]) of each reference detection, in `space`.
fn expected(space: &str) -> Vec<(String, f32, [f32; 4])> {
    reference()["detections"]
        .as_array()
        .expect("detections")
        .iter()
        .map(|d| {
            let b: Vec<f32> = d[space]
                .as_array()
                .expect("box")
                .iter()
                .map(|v| v.as_f64().expect("number") as f32)
                .collect();
            (
                d["class"].as_str().expect("class").to_owned(),
                d["score"].as_f64().expect("score") as f32,
                [b[0], b[1], b[2], b[3]],
            )
        })
        .collect()
}

fn compare(
    detector: &Detector,
    got: &[Detection],
    want: &[(String, f32, [f32; 4])],
    box_tolerance_px: f32,
    score_tolerance: f32,
) {
    let got: Vec<(String, f32, [f32; 4])> = got
        .iter()
        .map(|d| {
            let b = d.bbox_in_image;
            (
                detector.class_name(d.class_id).to_owned(),
                d.confidence,
                [b.x, b.y, b.width, b.height],
            )
        })
        .collect();
    assert_eq!(
        got.iter().map(|g| &g.0).collect::<Vec<_>>(),
        want.iter().map(|w| &w.0).collect::<Vec<_>>(),
        "classes in confidence order; got {got:?}"
    );
    for (g, w) in got.iter().zip(want) {
        assert!(
            (g.1 - w.1).abs() <= score_tolerance,
            "{} score {} vs reference {}",
            g.0,
            g.1,
            w.1
        );
        let worst =
            g.2.iter()
                .zip(w.2)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
        assert!(
            worst <= box_tolerance_px,
            "{} box {:?} vs reference {:?} ({worst} px)",
            g.0,
            g.2,
            w.2
        );
    }
}

#[test]
fn the_sidecar_declares_yolox_and_its_input() {
    let detector = open(DetectorConfig::default());
    assert_eq!(detector.input_size(), (416, 416));
    assert_eq!(detector.layout(), Some(OutputLayout::Yolox { boxes: 3549 }));
    assert_eq!(
        detector.input_format(),
        InputFormat {
            colour_order: ColourOrder::Bgr,
            pixel_range: PixelRange::Byte,
            placement: Placement::TopLeft,
            pad_value: 114,
            resize: Resize::Linear,
        }
    );
    // COCO mapped: person and boat are seatrack's, the other 78 kept as other:<name>.
    let names = detector.class_names();
    assert_eq!(names.len(), 80);
    assert_eq!(detector.model_class_names().len(), 80);
    assert_eq!(names[0], "person");
    assert_eq!(names[8], "boat");
    assert_eq!(names[3], "other:motorcycle");
    assert_eq!(names.iter().filter(|n| !n.starts_with("other:")).count(), 2);
}

#[test]
fn shipped_model_is_the_file_its_card_names() {
    let bytes = std::fs::read(model_path()).expect("model file");
    let digest = sha2::Sha256::digest(&bytes);
    let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
    let card = std::fs::read_to_string(beside("yolox-nano.md")).expect("model card");
    assert!(card.contains(&hex), "model card does not name sha256 {hex}");
    let licence = std::fs::read_to_string(beside("yolox-nano.LICENSE")).expect("licence");
    assert!(licence.contains("Apache License") && licence.contains("Version 2.0"));
}

#[test]
fn shipped_yolox_matches_its_reference_output() {
    let reference = reference();
    let mut detector = open_as_reference();
    let image = read_png(&beside(reference["input_png"].as_str().expect("input_png")));
    let (input, geometry) = detector.prepare_input(&image).expect("reference prepares");
    assert_eq!(
        (geometry.pad_x, geometry.pad_y, geometry.scale),
        (0, 0, 1.0),
        "the reference PNG is at input size"
    );
    // BGR bytes as they are: the first value is the blue of pixel (0, 0).
    let px = image.at_2d::<opencv::core::Vec3b>(0, 0).expect("pixel");
    assert_eq!(input[0], f32::from(px[0]));
    let (shape, got) = detector.run_raw(&input).expect("model runs");
    let want_shape: Vec<i64> = reference["output_shape"]
        .as_array()
        .expect("shape")
        .iter()
        .map(|v| v.as_i64().expect("dimension"))
        .collect();
    assert_eq!(shape, want_shape);
    let raw = std::fs::read(beside(
        reference["output_file"].as_str().expect("output_file"),
    ))
    .expect("reference output");
    let want: Vec<f32> = raw
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    assert_eq!(got.len(), want.len());
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst <= 1e-3,
        "rust output differs from the stored onnxruntime reference by {worst}"
    );
}

#[test]
fn yolox_decoding_and_nms_give_the_reference_detections() {
    let mut detector = open_as_reference();
    let image = read_png(&beside("yolox-nano.ref.png"));
    let detections = detector.detect(&image).expect("detect runs");
    compare(
        &detector,
        &detections,
        &expected("box_in_input"),
        0.01,
        1e-4,
    );
}

#[test]
fn top_left_letterbox_is_yoloxs_preproc() {
    // The 512x384 scene: resized by 0.8125 to 416x312, bars only below.
    let mut detector = open_as_reference();
    let source = read_png(&beside("yolox-nano.ref.source.png"));
    let (input, geometry) = detector.prepare_input(&source).expect("prepares");
    assert_eq!(
        (
            geometry.resized_w,
            geometry.resized_h,
            geometry.pad_x,
            geometry.pad_y
        ),
        (416, 312, 0, 0)
    );
    let boxed = read_png(&beside("yolox-nano.ref.png"));
    let (reference_input, _) = detector.prepare_input(&boxed).expect("prepares");
    let diffs: Vec<f32> = input
        .iter()
        .zip(&reference_input)
        .map(|(a, b)| (a - b).abs())
        .collect();
    let worst = diffs.iter().copied().fold(0.0f32, f32::max);
    let mean = diffs.iter().sum::<f32>() / diffs.len() as f32;
    // OpenCV's INTER_LINEAR in two builds (Rust's system OpenCV, the Python wheel)
    // may round a pixel differently; anything more is a different resize.
    assert!(
        worst <= 2.0 && mean <= 0.05,
        "letterbox differs from YOLOX's preproc: worst {worst}, mean {mean} grey levels"
    );
    let detections = detector.detect(&source).expect("detect runs");
    compare(
        &detector,
        &detections,
        &expected("box_in_source"),
        1.0,
        0.01,
    );
}

#[test]
fn a_real_source_opens_yolox_and_the_synthetic_sea_keeps_its_model() {
    let config = EdgeConfig::parse(
        "robot_id = \"r1\"\nsource = \"sim\"\nmcu = \"sim\"\n",
        Path::new("test.toml"),
    )
    .expect("config");
    let real = config
        .detector_choice(&SourceSpec::parse("harbour.mp4"))
        .open()
        .expect("yolox opens");
    assert_eq!(real.layout(), Some(OutputLayout::Yolox { boxes: 3549 }));
    assert!(real.model_path().ends_with("models/yolox-nano.onnx"));
    let choice = config.detector_choice(&SourceSpec::parse("sim:fog"));
    assert_eq!(choice.reason, ModelReason::SyntheticSource);
    let sea = choice.open().expect("seatrack-det opens");
    assert!(sea.model_path().ends_with("models/seatrack-det.onnx"));
    assert_eq!(
        sea.class_names(),
        ["person", "life_ring", "buoy", "boat", "debris"]
    );
}
