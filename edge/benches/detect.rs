//! Detector hot paths, each against a baseline in the same run: letterboxing straight
//! into the NCHW tensor vs the usual OpenCV chain (resize, border, cvtColor,
//! convertTo, split, copy), the shipped model's inference vs an ONNX Runtime call on a
//! trivial model (the fixed cost of a run), decoding + NMS of the model's output, and
//! the whole `detect` of the real-footage model (YOLOX-Nano, 416x416) against the
//! synthetic-sea model's on the same frame.
//!
//!     cargo bench -p seatrack-edge --bench detect -- --warm-up-time 1 --measurement-time 3

use std::hint::black_box;
use std::path::PathBuf;

use criterion::{Criterion, criterion_group, criterion_main};
use opencv::core::{self, Mat, Scalar, Size, Vector};
use opencv::imgproc;
use opencv::prelude::*;
use seatrack_edge::vision::dataset;
use seatrack_edge::vision::detect::decode::{OutputLayout, decode};
use seatrack_edge::vision::detect::{Detector, DetectorConfig, Preprocessor, nms_class_aware};

fn repo(path: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(path)
}

/// The textbook preprocessing: every step its own Mat.
fn baseline_preprocess(image: &Mat, w: i32, h: i32, out: &mut Vec<f32>) {
    let scale = (w as f64 / image.cols() as f64).min(h as f64 / image.rows() as f64);
    let (rw, rh) = (
        (image.cols() as f64 * scale).round() as i32,
        (image.rows() as f64 * scale).round() as i32,
    );
    let mut resized = Mat::default();
    imgproc::resize(
        image,
        &mut resized,
        Size::new(rw, rh),
        0.0,
        0.0,
        imgproc::INTER_AREA,
    )
    .unwrap();
    let mut boxed = Mat::default();
    let (px, py) = ((w - rw) / 2, (h - rh) / 2);
    core::copy_make_border(
        &resized,
        &mut boxed,
        py,
        h - rh - py,
        px,
        w - rw - px,
        core::BORDER_CONSTANT,
        Scalar::all(114.0),
    )
    .unwrap();
    let mut rgb = Mat::default();
    imgproc::cvt_color_def(&boxed, &mut rgb, imgproc::COLOR_BGR2RGB).unwrap();
    let mut float = Mat::default();
    rgb.convert_to(&mut float, core::CV_32FC3, 1.0 / 255.0, 0.0)
        .unwrap();
    let mut planes = Vector::<Mat>::new();
    core::split(&float, &mut planes).unwrap();
    out.clear();
    for plane in planes.iter() {
        out.extend_from_slice(plane.data_typed::<f32>().unwrap());
    }
}

fn bench(c: &mut Criterion) {
    let image = dataset::sample(dataset::DEFAULT_EVAL_SEED, 0)
        .unwrap()
        .image;
    let mut detector =
        Detector::open(&repo("models/seatrack-det.onnx"), DetectorConfig::default()).unwrap();
    let (w, h) = detector.input_size();

    let mut group = c.benchmark_group("detect_preprocess_640x480");
    let mut pre = Preprocessor::new();
    let mut input = vec![0.0f32; 3 * (w * h) as usize];
    group.bench_function("letterbox_into_tensor", |b| {
        b.iter(|| pre.prepare(black_box(&image), w, h, &mut input).unwrap())
    });
    let mut out = Vec::new();
    group.bench_function("baseline_opencv_chain", |b| {
        b.iter(|| baseline_preprocess(black_box(&image), w as i32, h as i32, &mut out))
    });
    group.finish();

    let mut group = c.benchmark_group("detect_inference");
    group.bench_function("seatrack_det", |b| {
        b.iter(|| detector.run_raw(black_box(&input)).unwrap())
    });
    let mut trivial = Detector::open(
        &repo("models/testdata/yolov5_3class.onnx"),
        DetectorConfig::default(),
    )
    .unwrap();
    let tiny_input = vec![0.5f32; 3 * 32 * 32];
    group.bench_function("baseline_trivial_model", |b| {
        b.iter(|| trivial.run_raw(black_box(&tiny_input)).unwrap())
    });
    group.finish();

    let (shape, output) = detector.run_raw(&input).unwrap();
    let classes = detector.class_names().len();
    let layout = OutputLayout::from_shape(&shape, classes).unwrap();
    let mut group = c.benchmark_group("detect_postprocess");
    let mut decoded = Vec::new();
    group.bench_function("decode_threshold_nms", |b| {
        b.iter(|| {
            decode(
                layout,
                black_box(&output),
                classes,
                w as usize,
                h as usize,
                0.25,
                &mut decoded,
            );
            nms_class_aware(decoded.clone(), 0.45, 100)
        })
    });
    group.bench_function("full_detect", |b| {
        b.iter(|| detector.detect(black_box(&image)).unwrap())
    });
    group.finish();

    // The two shipped models on the same 640x480 frame: seatrack-det is the baseline.
    let mut yolox =
        Detector::open(&repo("models/yolox-nano.onnx"), DetectorConfig::default()).unwrap();
    let mut group = c.benchmark_group("detect_models_640x480");
    group.sample_size(30);
    group.bench_function("yolox_nano_full_detect", |b| {
        b.iter(|| yolox.detect(black_box(&image)).unwrap())
    });
    group.bench_function("baseline_seatrack_det_full_detect", |b| {
        b.iter(|| detector.detect(black_box(&image)).unwrap())
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
