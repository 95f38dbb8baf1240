//! The detector end to end through ONNX Runtime: tiny models in each output layout
//! (models/testdata, made by tools/train-detector/make_test_models.py) give known
//! boxes in image pixels, and malformed models are refused with errors naming the fix.

use std::path::PathBuf;

use opencv::core::{CV_8UC3, Mat, Scalar};
use seatrack_edge::vision::detect::{DetectError, Detection, Detector, DetectorConfig};

fn testdata(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../models/testdata")
        .join(name)
}

fn grey_image(width: i32, height: i32) -> Mat {
    Mat::new_rows_cols_with_default(height, width, CV_8UC3, Scalar::all(80.0))
        .expect("allocate a test image")
}

fn summary(detector: &Detector, detections: &[Detection]) -> Vec<(String, f32, [f32; 4])> {
    detections
        .iter()
        .map(|d| {
            let b = d.bbox_in_image;
            let r = |v: f32| (v * 100.0).round() / 100.0;
            (
                detector.class_name(d.class_id).to_owned(),
                r(d.confidence),
                [r(b.x), r(b.y), r(b.width), r(b.height)],
            )
        })
        .collect()
}

#[test]
fn yolov5_layout_boxes_come_back_in_image_pixels_after_nms() {
    let mut detector = Detector::open(&testdata("yolov5_3class.onnx"), DetectorConfig::default())
        .expect("model loads");
    assert_eq!(detector.input_size(), (32, 32));
    // 64x64 image -> scale 0.5, no bars: input box (12, 6, 8, 4) doubles.
    let detections = detector.detect(&grey_image(64, 64)).expect("detect runs");
    assert_eq!(
        summary(&detector, &detections),
        vec![
            ("life_ring".to_owned(), 0.81, [24.0, 12.0, 16.0, 8.0]),
            ("person".to_owned(), 0.7, [26.0, 42.0, 12.0, 12.0]),
        ]
    );
}

#[test]
fn yolov8_layout_boxes_account_for_letterbox_bars() {
    let mut detector = Detector::open(&testdata("yolov8_3class.onnx"), DetectorConfig::default())
        .expect("model loads");
    // 128x64 image -> scale 0.25, resized 32x16, bars of 8 px above and below.
    let detections = detector.detect(&grey_image(128, 64)).expect("detect runs");
    assert_eq!(
        summary(&detector, &detections),
        vec![
            // input box (12, 6, 8, 4): y = (6 - 8) / 0.25 = -8, clipped to 0 -> height 8.
            ("life_ring".to_owned(), 0.9, [48.0, 0.0, 32.0, 8.0]),
            // input box (13, 21, 6, 6): y = (21 - 8) / 0.25 = 52, bottom clipped at 64.
            ("buoy".to_owned(), 0.6, [52.0, 52.0, 24.0, 12.0]),
        ]
    );
}

#[test]
fn confidence_threshold_is_applied() {
    let config = DetectorConfig {
        confidence_threshold: 0.75,
        ..DetectorConfig::default()
    };
    let mut detector =
        Detector::open(&testdata("yolov5_3class.onnx"), config).expect("model loads");
    let detections = detector.detect(&grey_image(32, 32)).expect("detect runs");
    assert_eq!(detections.len(), 1);
    assert_eq!(detector.class_name(detections[0].class_id), "life_ring");
}

#[test]
fn clear_errors_for_bad_models_and_inputs() {
    let open = |model: &str, names: Option<PathBuf>| {
        Detector::open(
            &testdata(model),
            DetectorConfig {
                class_names: names,
                ..DetectorConfig::default()
            },
        )
    };
    let err = open("wrong_output.onnx", None).unwrap_err();
    assert!(matches!(err, DetectError::OutputShape(_)), "{err}");
    assert!(
        err.to_string().contains("[1, 10]") && err.to_string().contains("YOLOv8"),
        "{err}"
    );

    let err = open("wrong_input.onnx", None).unwrap_err();
    assert!(matches!(err, DetectError::InputShape { .. }), "{err}");
    assert!(err.to_string().contains("[1, 3, H, W]"), "{err}");
    // A static width of 2^32 once became 0 (`as u32`) and panicked on the first frame.
    let err = open("huge_input.onnx", None).unwrap_err();
    assert!(matches!(err, DetectError::InputShape { .. }), "{err}");
    assert!(err.to_string().contains("at most 4096"), "{err}");

    let err = open("no_such_model.onnx", None).unwrap_err();
    assert!(matches!(err, DetectError::ModelMissing(_)), "{err}");

    // The right model with a names file of the wrong length: a shape error naming the file's role.
    let dir = std::env::temp_dir().join(format!("seatrack-detector-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let two = dir.join("two.names");
    std::fs::write(&two, "person\n# a comment\n\nbuoy\n").expect("write names");
    let err = open("yolov5_3class.onnx", Some(two)).unwrap_err();
    assert!(err.to_string().contains("class-names file"), "{err}");
    let empty = dir.join("empty.names");
    std::fs::write(&empty, "# nothing\n").expect("write names");
    assert!(matches!(
        open("yolov5_3class.onnx", Some(empty)).unwrap_err(),
        DetectError::ClassNamesEmpty(_)
    ));
    let err = open("yolov5_3class.onnx", Some(dir.join("absent.names"))).unwrap_err();
    assert!(
        matches!(err, DetectError::ClassNamesUnreadable { .. }),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();

    // A greyscale frame is refused, not misread.
    let mut detector = open("yolov5_3class.onnx", None).expect("model loads");
    let grey = Mat::new_rows_cols_with_default(32, 32, opencv::core::CV_8UC1, Scalar::all(0.0))
        .expect("mat");
    assert!(matches!(
        detector.detect(&grey),
        Err(DetectError::Prepare(_))
    ));
}
