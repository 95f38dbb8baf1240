//! The object detector: an ONNX model run with ONNX Runtime (`ort`, one intra-op
//! thread), fed a letterboxed frame in the format its sidecar declares, its output
//! decoded (seatrack's grid layout, a standard YOLOv5/YOLOv8 export told apart by the
//! output shape, or YOLOX's raw head, which only a sidecar can declare), its classes
//! mapped to seatrack's, and filtered by a confidence threshold and NMS, boxes in
//! image pixels.
//!
//! Frames in, detections out: no I/O beyond loading the model, its sidecar and its
//! class names.

pub mod classes;
pub mod decode;
pub mod eval;
pub mod letterbox;
pub mod nms;
pub mod otb_eval;
pub mod runtime;
pub mod sidecar;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use opencv::core::Mat;
use ort::session::Session;
use ort::value::TensorRef;

use crate::vision::geometry::BBox;

pub use classes::{ClassMapError, ClassMapping, OtherClasses};
pub use decode::{DeclaredLayoutMismatch, LayoutKind, LayoutMismatch, OutputLayout};
pub use letterbox::{InputFormat, Letterbox, Placement, PrepareError, Preprocessor, letterbox_bgr};
pub use nms::{NmsMode, nms, nms_class_aware};
pub use runtime::RuntimeError;
pub use sidecar::{Sidecar, SidecarError};

/// Default minimum score (objectness x class probability) a detection needs.
pub const DEFAULT_CONFIDENCE_THRESHOLD: f32 = 0.25;
/// Default IoU above which NMS suppresses the weaker of two same-class boxes.
pub const DEFAULT_IOU_THRESHOLD: f32 = 0.45;
/// Default largest number of detections returned per image.
pub const DEFAULT_MAX_DETECTIONS: usize = 100;
/// Input size assumed for a model whose input dimensions are dynamic (YOLO's 640).
pub const DEFAULT_DYNAMIC_INPUT: u32 = 640;
/// The largest input side seatrack feeds a model, static or set by a sidecar.
pub const MAX_INPUT_SIDE: u32 = 4096;

/// One detected object.
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    /// Index into the detector's class names.
    pub class_id: usize,
    /// 0..1: objectness x class probability (or the class score for YOLOv8).
    pub confidence: f32,
    /// Image pixels, origin top-left (input pixels inside the decoder).
    pub bbox_in_image: BBox,
}

/// How to run a model.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorConfig {
    pub confidence_threshold: f32,
    pub iou_threshold: f32,
    pub max_detections: usize,
    /// Class names, one per line; `None` reads `<model>.names` beside the model.
    pub class_names: Option<PathBuf>,
    /// Input width and height for a model with dynamic input dimensions (the
    /// sidecar's `input.size` wins).
    pub dynamic_input: (u32, u32),
    /// Where the image sits in the input; `None`: as the sidecar says (else centred).
    pub letterbox: Option<Placement>,
    /// Model class -> seatrack class; `None`: the sidecar's map (else the identity).
    pub class_map: Option<BTreeMap<String, String>>,
    /// Classes the map does not name; `None`: as the sidecar says (else kept).
    pub other_classes: Option<OtherClasses>,
    /// Whether boxes of different classes suppress each other.
    pub nms: NmsMode,
}

impl Default for DetectorConfig {
    fn default() -> DetectorConfig {
        DetectorConfig {
            confidence_threshold: DEFAULT_CONFIDENCE_THRESHOLD,
            iou_threshold: DEFAULT_IOU_THRESHOLD,
            max_detections: DEFAULT_MAX_DETECTIONS,
            class_names: None,
            dynamic_input: (DEFAULT_DYNAMIC_INPUT, DEFAULT_DYNAMIC_INPUT),
            letterbox: None,
            class_map: None,
            other_classes: None,
            nms: NmsMode::PerClass,
        }
    }
}

/// Why a model could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum DetectError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error("model file {0} does not exist")]
    ModelMissing(PathBuf),
    #[error("model {path} could not be loaded by onnx runtime: {source}")]
    Session { path: PathBuf, source: ort::Error },
    #[error(
        "class-names file {path} could not be read: {source}; give one class name per line (--classes)"
    )]
    ClassNamesUnreadable {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("class-names file {0} lists no classes; give one class name per line")]
    ClassNamesEmpty(PathBuf),
    #[error(
        "model has {found} inputs and {outputs} outputs; seatrack reads models with one image input and one output"
    )]
    Arity { found: usize, outputs: usize },
    #[error(
        "model input has shape {shape:?} of {ty}; seatrack feeds one float32 image [1, 3, H, W] (letterboxed), H and W at most {MAX_INPUT_SIDE}"
    )]
    InputShape { shape: Vec<i64>, ty: String },
    #[error(
        "model input is {model_w}x{model_h} but its sidecar says input.size = [{sidecar_w}, {sidecar_h}]"
    )]
    SidecarSize {
        model_w: u32,
        model_h: u32,
        sidecar_w: u32,
        sidecar_h: u32,
    },
    #[error(transparent)]
    Sidecar(#[from] SidecarError),
    #[error(transparent)]
    ClassMap(#[from] ClassMapError),
    #[error(transparent)]
    OutputShape(#[from] LayoutMismatch),
    #[error(transparent)]
    DeclaredLayout(#[from] DeclaredLayoutMismatch),
    #[error("model output is not a float32 tensor: {0}")]
    OutputType(ort::Error),
    #[error("input buffer holds {found} values, the model takes {needed}")]
    InputSize { found: usize, needed: usize },
    #[error(transparent)]
    Prepare(#[from] PrepareError),
    #[error("onnx runtime failed running the model: {0}")]
    Run(ort::Error),
}

/// Time spent in each step of the last [`Detector::detect`], in microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DetectTimings {
    /// Letterbox resize and normalisation into the input tensor.
    pub preprocess_us: u32,
    /// ONNX Runtime's `run`.
    pub inference_us: u32,
    /// Decoding, thresholding, NMS and mapping back to image pixels.
    pub postprocess_us: u32,
}

/// Reads class names: one per line, blank lines and `#` comments skipped.
pub fn read_class_names(path: &Path) -> Result<Vec<String>, DetectError> {
    let text =
        std::fs::read_to_string(path).map_err(|source| DetectError::ClassNamesUnreadable {
            path: path.to_path_buf(),
            source,
        })?;
    let names: Vec<String> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(str::to_owned)
        .collect();
    if names.is_empty() {
        return Err(DetectError::ClassNamesEmpty(path.to_path_buf()));
    }
    Ok(names)
}

/// The default class-names file of a model: `<model>.names` beside it.
pub fn default_class_names_path(model: &Path) -> PathBuf {
    model.with_extension("names")
}

/// A loaded detector with its reusable buffers.
pub struct Detector {
    session: Session,
    model_path: PathBuf,
    /// The model's own classes (its names file).
    model_classes: Vec<String>,
    /// From the model's classes to the reported ones.
    mapping: ClassMapping,
    input_w: u32,
    input_h: u32,
    input: Vec<f32>,
    format: InputFormat,
    preprocessor: Preprocessor,
    config: DetectorConfig,
    decoded: Vec<Detection>,
    /// The layout the sidecar declares (`None`: read from the shape).
    declared_kind: Option<LayoutKind>,
    declared_layout: Option<OutputLayout>,
    timings: DetectTimings,
}

impl std::fmt::Debug for Detector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Detector")
            .field("model_path", &self.model_path)
            .field("classes", &self.mapping.names())
            .field("input", &(self.input_w, self.input_h))
            .field("format", &self.format)
            .field("layout", &self.declared_layout)
            .finish_non_exhaustive()
    }
}

impl Detector {
    /// Loads `model` (with its sidecar `<model>.toml` when there is one, and its
    /// class names) into an ONNX Runtime session on one intra-op thread, checking its
    /// input and output shapes and its class map.
    pub fn open(model: &Path, config: DetectorConfig) -> Result<Detector, DetectError> {
        if !model.is_file() {
            return Err(DetectError::ModelMissing(model.to_path_buf()));
        }
        let sidecar = Sidecar::beside(model)?;
        let names_path = config
            .class_names
            .clone()
            .or_else(|| sidecar.as_ref().and_then(|s| s.class_names_path(model)))
            .unwrap_or_else(|| default_class_names_path(model));
        let class_names = read_class_names(&names_path)?;
        let empty_map = BTreeMap::new();
        let class_map = config
            .class_map
            .as_ref()
            .or(sidecar.as_ref().map(|s| &s.class_map))
            .unwrap_or(&empty_map);
        let other = config
            .other_classes
            .or(sidecar.as_ref().and_then(|s| s.other_classes))
            .unwrap_or_default();
        let mapping = ClassMapping::new(&class_names, class_map, other)?;
        let mut format = sidecar
            .as_ref()
            .map(|s| s.input.format())
            .unwrap_or(InputFormat::YOLO);
        if let Some(placement) = config.letterbox {
            format.placement = placement;
        }
        let sidecar_size = sidecar.as_ref().and_then(|s| s.input.size);
        let declared_kind = sidecar.as_ref().map(|s| s.layout);
        let env = runtime::environment()?;
        let session_err = |source: ort::Error| DetectError::Session {
            path: model.to_path_buf(),
            source,
        };
        let session = Session::builder(&env)
            .map_err(session_err)?
            // One core for the detector: the tracker and the link need the other.
            .with_intra_threads(1)
            .map_err(|e| session_err(e.into()))?
            .with_inter_threads(1)
            .map_err(|e| session_err(e.into()))?
            .commit_from_file(model)
            .map_err(session_err)?;
        if session.inputs().len() != 1 || session.outputs().len() != 1 {
            return Err(DetectError::Arity {
                found: session.inputs().len(),
                outputs: session.outputs().len(),
            });
        }
        let input_type = session.inputs()[0].dtype();
        let shape: Vec<i64> = input_type
            .tensor_shape()
            .map(|s| s.to_vec())
            .unwrap_or_default();
        let is_f32 = input_type.tensor_type() == Some(ort::value::TensorElementType::Float32);
        let input_err = || DetectError::InputShape {
            shape: shape.clone(),
            ty: format!("{input_type:?}"),
        };
        if !is_f32 || shape.len() != 4 || !(shape[0] == 1 || shape[0] == -1) || shape[1] != 3 {
            return Err(input_err());
        }
        // A static side past MAX_INPUT_SIDE is a broken or hostile model file: the
        // input buffer alone would be gigabytes.
        let dim = |d: i64, dynamic: u32| {
            if d > 0 && d <= i64::from(MAX_INPUT_SIDE) {
                Ok(d as u32)
            } else if d == -1 {
                Ok(dynamic)
            } else {
                Err(input_err())
            }
        };
        let (dynamic_w, dynamic_h) = sidecar_size
            .map(|[w, h]| (w, h))
            .unwrap_or(config.dynamic_input);
        let input_h = dim(shape[2], dynamic_h)?;
        let input_w = dim(shape[3], dynamic_w)?;
        if let Some([sidecar_w, sidecar_h]) = sidecar_size
            && (sidecar_w, sidecar_h) != (input_w, input_h)
        {
            return Err(DetectError::SidecarSize {
                model_w: input_w,
                model_h: input_h,
                sidecar_w,
                sidecar_h,
            });
        }
        let out_shape: Vec<i64> = session.outputs()[0]
            .dtype()
            .tensor_shape()
            .map(|s| s.to_vec())
            .unwrap_or_default();
        // A fully static output shape is checked now; a dynamic one at the first run.
        let declared_layout = if !out_shape.is_empty() && out_shape.iter().all(|&d| d > 0) {
            Some(layout_of(
                declared_kind,
                &out_shape,
                class_names.len(),
                (input_w, input_h),
            )?)
        } else {
            None
        };
        tracing::info!(
            model = %model.display(),
            classes = class_names.len(),
            reported_classes = mapping.names().len(),
            input_w,
            input_h,
            layout = declared_layout.map(|l| l.name()).unwrap_or("dynamic"),
            declared = declared_kind.is_some(),
            "detector loaded"
        );
        Ok(Detector {
            session,
            model_path: model.to_path_buf(),
            model_classes: class_names,
            mapping,
            input_w,
            input_h,
            input: vec![format.pad(); 3 * input_w as usize * input_h as usize],
            format,
            preprocessor: Preprocessor::new(),
            config,
            decoded: Vec::new(),
            declared_kind,
            declared_layout,
            timings: DetectTimings::default(),
        })
    }

    /// The classes detections are reported in (after the class map), indexed by
    /// [`Detection::class_id`].
    pub fn class_names(&self) -> &[String] {
        self.mapping.names()
    }

    /// The model's own classes, as its class-names file lists them.
    pub fn model_class_names(&self) -> &[String] {
        &self.model_classes
    }

    /// The model file this detector runs.
    pub fn model_path(&self) -> &Path {
        &self.model_path
    }

    /// What the model's input expects.
    pub fn input_format(&self) -> InputFormat {
        self.format
    }

    /// The name of `class_id`, or `"unknown"` for an index the model should not produce.
    pub fn class_name(&self, class_id: usize) -> &str {
        self.mapping
            .names()
            .get(class_id)
            .map(String::as_str)
            .unwrap_or("unknown")
    }

    /// Model input width and height, in pixels.
    pub fn input_size(&self) -> (u32, u32) {
        (self.input_w, self.input_h)
    }

    /// The output layout read from the model's declared shape (None if dynamic).
    pub fn layout(&self) -> Option<OutputLayout> {
        self.declared_layout
    }

    pub fn config(&self) -> &DetectorConfig {
        &self.config
    }

    /// Sets the minimum confidence (for example to sweep it in an evaluation).
    pub fn set_confidence_threshold(&mut self, threshold: f32) {
        self.config.confidence_threshold = threshold;
    }

    /// Step timings of the last [`Detector::detect`].
    pub fn last_timings(&self) -> DetectTimings {
        self.timings
    }

    /// Detects objects in a BGR image; boxes in its pixels, most confident first.
    pub fn detect(&mut self, image: &Mat) -> Result<Vec<Detection>, DetectError> {
        let t0 = Instant::now();
        let geometry = self.preprocessor.prepare_as(
            image,
            &self.format,
            self.input_w,
            self.input_h,
            &mut self.input,
        )?;
        let t1 = Instant::now();
        let (input_w, input_h) = (self.input_w as usize, self.input_h as usize);
        let classes = self.model_classes.len();
        let threshold = self.config.confidence_threshold;
        let tensor = TensorRef::from_array_view(([1usize, 3, input_h, input_w], &self.input[..]))
            .map_err(DetectError::Run)?;
        let outputs = self
            .session
            .run(ort::inputs![tensor])
            .map_err(DetectError::Run)?;
        let t2 = Instant::now();
        let (shape, data) = outputs[0]
            .try_extract_tensor::<f32>()
            .map_err(DetectError::OutputType)?;
        let layout = layout_of(
            self.declared_kind,
            shape,
            classes,
            (self.input_w, self.input_h),
        )?;
        decode::decode(
            layout,
            data,
            classes,
            input_w,
            input_h,
            threshold,
            &mut self.decoded,
        );
        drop(outputs);
        let mut detections = std::mem::take(&mut self.decoded);
        let mapping = &self.mapping;
        detections.retain_mut(|d| match mapping.map(d.class_id) {
            Some(reported) => {
                d.class_id = reported;
                d.bbox_in_image = geometry.to_image(&d.bbox_in_image);
                d.bbox_in_image.width > 0.0 && d.bbox_in_image.height > 0.0
            }
            None => false,
        });
        let kept = nms(
            detections,
            self.config.nms,
            self.config.iou_threshold,
            self.config.max_detections,
        );
        let t3 = Instant::now();
        let us =
            |a: Instant, b: Instant| b.duration_since(a).as_micros().min(u32::MAX as u128) as u32;
        self.timings = DetectTimings {
            preprocess_us: us(t0, t1),
            inference_us: us(t1, t2),
            postprocess_us: us(t2, t3),
        };
        tracing::trace!(
            detections = kept.len(),
            inference_us = self.timings.inference_us,
            "detect"
        );
        Ok(kept)
    }

    /// Letterboxes `image` into a fresh input tensor as [`Detector::detect`] would (for
    /// checking the preprocessing against a reference).
    pub fn prepare_input(&self, image: &Mat) -> Result<(Vec<f32>, Letterbox), DetectError> {
        let mut input = vec![0.0; 3 * self.input_w as usize * self.input_h as usize];
        let geometry = Preprocessor::new().prepare_as(
            image,
            &self.format,
            self.input_w,
            self.input_h,
            &mut input,
        )?;
        Ok((input, geometry))
    }

    /// Runs the model on a ready input tensor (NCHW, `3 * H * W` values) and returns
    /// the raw output shape and values: for checking against a stored reference.
    pub fn run_raw(&mut self, input: &[f32]) -> Result<(Vec<i64>, Vec<f32>), DetectError> {
        let (input_w, input_h) = (self.input_w as usize, self.input_h as usize);
        let needed = 3 * input_w * input_h;
        if input.len() != needed {
            return Err(DetectError::InputSize {
                found: input.len(),
                needed,
            });
        }
        let tensor = TensorRef::from_array_view(([1usize, 3, input_h, input_w], input))
            .map_err(DetectError::Run)?;
        let outputs = self
            .session
            .run(ort::inputs![tensor])
            .map_err(DetectError::Run)?;
        let (shape, data) = outputs[0]
            .try_extract_tensor::<f32>()
            .map_err(DetectError::OutputType)?;
        Ok((shape.to_vec(), data.to_vec()))
    }
}

/// The output layout: the one the sidecar declares (checked against the shape), else
/// the one the shape says.
fn layout_of(
    declared: Option<LayoutKind>,
    shape: &[i64],
    classes: usize,
    (input_w, input_h): (u32, u32),
) -> Result<OutputLayout, DetectError> {
    Ok(match declared {
        Some(kind) => {
            OutputLayout::declared(kind, shape, classes, input_w as usize, input_h as usize)?
        }
        None => OutputLayout::from_shape(shape, classes)?,
    })
}
