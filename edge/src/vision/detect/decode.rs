//! Turning a detector's output tensor into boxes: seatrack's own grid layout, the
//! standard YOLOv5 and YOLOv8 ONNX layouts, told apart by the output's shape, and
//! YOLOX's raw grid output, which has YOLOv5's shape and so is only ever read when
//! the model's sidecar declares it (`layout = "yolox"`).
//!
//! Boxes come out in the model's input pixels (the letterboxed image); the caller
//! maps them back to the captured image.

use super::Detection;
use crate::vision::geometry::BBox;

/// How a model lays out its single output tensor. `C` is the number of classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputLayout {
    /// seatrack's grid detector: `[1, 5 + C, grid_h, grid_w]`, channels per cell:
    /// objectness (0..1), box centre offset in the cell (x, y, 0..1), box width and
    /// height as fractions of the input, then class probabilities (softmax).
    Grid { grid_w: usize, grid_h: usize },
    /// Ultralytics YOLOv5 export: `[1, N, 5 + C]`, rows of centre x, centre y, width,
    /// height (input pixels), objectness, then per-class scores; score = obj * class.
    YoloV5 { boxes: usize },
    /// Ultralytics YOLOv8/YOLO11 export: `[1, 4 + C, N]`, columns of centre x, centre y,
    /// width, height (input pixels), then per-class scores; no objectness.
    YoloV8 { boxes: usize },
    /// YOLOX's raw head: `[1, N, 5 + C]`, one row per anchor point of the stride 8,
    /// 16 and 32 grids in turn (each row-major), holding the centre's offset from the
    /// cell (x, y, in cells), log width and log height (in cells), objectness and the
    /// class scores (both already sigmoid); score = obj * class. Same shape as
    /// [`OutputLayout::YoloV5`]: declared, never guessed.
    Yolox { boxes: usize },
}

/// YOLOX's strides (P3-P5), in output order.
pub const YOLOX_STRIDES: [usize; 3] = [8, 16, 32];

/// The number of anchor points YOLOX has for an `input_w` x `input_h` input.
pub fn yolox_anchor_count(input_w: usize, input_h: usize) -> usize {
    YOLOX_STRIDES
        .iter()
        .map(|s| (input_w / s) * (input_h / s))
        .sum()
}

/// A layout as a model's sidecar names it (`layout = "..."`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LayoutKind {
    SeatrackGrid,
    Yolov5,
    Yolov8,
    Yolox,
}

impl LayoutKind {
    pub fn name(self) -> &'static str {
        match self {
            LayoutKind::SeatrackGrid => "seatrack-grid",
            LayoutKind::Yolov5 => "yolov5",
            LayoutKind::Yolov8 => "yolov8",
            LayoutKind::Yolox => "yolox",
        }
    }

    /// The shape this layout has for `classes` classes and an `input_w` x `input_h`
    /// input, in words (for errors).
    fn expected(self, classes: usize, input_w: usize, input_h: usize) -> String {
        match self {
            LayoutKind::SeatrackGrid => format!("[1, {}, H/8, W/8]", classes + 5),
            LayoutKind::Yolov5 => format!("[1, N, {}]", classes + 5),
            LayoutKind::Yolov8 => format!("[1, {}, N]", classes + 4),
            LayoutKind::Yolox => format!(
                "[1, {}, {}] (the 8/16/32 grids of a {input_w}x{input_h} input)",
                yolox_anchor_count(input_w, input_h),
                classes + 5
            ),
        }
    }
}

/// An output shape that does not fit the layout the model's sidecar declares.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "model output has shape {shape:?}, but its sidecar declares layout {layout:?}, which is {expected} for {classes} classes; \
     check the sidecar's layout and that the class-names file lists exactly the model's classes"
)]
pub struct DeclaredLayoutMismatch {
    pub layout: &'static str,
    pub shape: Vec<i64>,
    pub classes: usize,
    pub expected: String,
}

/// An output shape that matches none of the supported layouts.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "model output has shape {shape:?}, which is none of the layouts seatrack reads for {classes} classes: \
     seatrack grid [1, {grid}, H, W], YOLOv5 [1, N, {grid}] or YOLOv8 [1, {v8}, N]; \
     check that the class-names file lists exactly the model's classes",
    grid = classes + 5,
    v8 = classes + 4
)]
pub struct LayoutMismatch {
    pub shape: Vec<i64>,
    pub classes: usize,
}

/// `value >= threshold`, false when either is NaN (a NaN score never passes).
fn passes(value: f32, threshold: f32) -> bool {
    matches!(
        value.partial_cmp(&threshold),
        Some(std::cmp::Ordering::Greater | std::cmp::Ordering::Equal)
    )
}

impl OutputLayout {
    /// Recognises the layout from a fully known output shape.
    pub fn from_shape(shape: &[i64], classes: usize) -> Result<OutputLayout, LayoutMismatch> {
        let mismatch = || LayoutMismatch {
            shape: shape.to_vec(),
            classes,
        };
        if classes == 0 || shape.iter().any(|&d| d <= 0) || shape.first() != Some(&1) {
            return Err(mismatch());
        }
        let dims: Vec<usize> = shape.iter().map(|&d| d as usize).collect();
        match *dims.as_slice() {
            [1, channels, grid_h, grid_w] if channels == classes + 5 => {
                Ok(OutputLayout::Grid { grid_w, grid_h })
            }
            [1, a, b] => {
                let v5 = b == classes + 5;
                let v8 = a == classes + 4;
                match (v5, v8) {
                    // Both fit only when N happens to equal the other dimension: the box
                    // count is the larger dimension in every real export.
                    (true, true) if b > a => Ok(OutputLayout::YoloV8 { boxes: b }),
                    (true, _) => Ok(OutputLayout::YoloV5 { boxes: a }),
                    (false, true) => Ok(OutputLayout::YoloV8 { boxes: b }),
                    (false, false) => Err(mismatch()),
                }
            }
            _ => Err(mismatch()),
        }
    }

    /// Reads a fully known output shape as the layout a sidecar declares, checking it fits.
    pub fn declared(
        kind: LayoutKind,
        shape: &[i64],
        classes: usize,
        input_w: usize,
        input_h: usize,
    ) -> Result<OutputLayout, DeclaredLayoutMismatch> {
        let mismatch = || DeclaredLayoutMismatch {
            layout: kind.name(),
            shape: shape.to_vec(),
            classes,
            expected: kind.expected(classes, input_w, input_h),
        };
        if classes == 0 || shape.iter().any(|&d| d <= 0) {
            return Err(mismatch());
        }
        let dims: Vec<usize> = shape.iter().map(|&d| d as usize).collect();
        match (kind, dims.as_slice()) {
            (LayoutKind::SeatrackGrid, &[1, channels, grid_h, grid_w])
                if channels == classes + 5 =>
            {
                Ok(OutputLayout::Grid { grid_w, grid_h })
            }
            (LayoutKind::Yolov5, &[1, boxes, row]) if row == classes + 5 => {
                Ok(OutputLayout::YoloV5 { boxes })
            }
            (LayoutKind::Yolov8, &[1, channels, boxes]) if channels == classes + 4 => {
                Ok(OutputLayout::YoloV8 { boxes })
            }
            (LayoutKind::Yolox, &[1, boxes, row])
                if row == classes + 5 && boxes == yolox_anchor_count(input_w, input_h) =>
            {
                Ok(OutputLayout::Yolox { boxes })
            }
            _ => Err(mismatch()),
        }
    }

    /// Number of `f32` values an output of this layout holds.
    pub fn len(&self, classes: usize) -> usize {
        match *self {
            OutputLayout::Grid { grid_w, grid_h } => (classes + 5) * grid_w * grid_h,
            OutputLayout::YoloV5 { boxes } | OutputLayout::Yolox { boxes } => boxes * (classes + 5),
            OutputLayout::YoloV8 { boxes } => boxes * (classes + 4),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            OutputLayout::Grid { .. } => "seatrack-grid",
            OutputLayout::YoloV5 { .. } => "yolov5",
            OutputLayout::YoloV8 { .. } => "yolov8",
            OutputLayout::Yolox { .. } => "yolox",
        }
    }
}

/// Decodes `output` (laid out as `layout`) into detections scoring at least
/// `confidence_threshold`, boxes in input pixels of an `input_w` x `input_h` input.
/// Cells or rows with non-finite values are skipped. `output` must hold exactly
/// `layout.len(classes)` values (checked by the caller against the shape).
pub fn decode(
    layout: OutputLayout,
    output: &[f32],
    classes: usize,
    input_w: usize,
    input_h: usize,
    confidence_threshold: f32,
    out: &mut Vec<Detection>,
) {
    out.clear();
    if output.len() != layout.len(classes) {
        return;
    }
    let (in_w, in_h) = (input_w as f32, input_h as f32);
    let mut push = |cx: f32, cy: f32, w: f32, h: f32, class_id: usize, confidence: f32| {
        let values = [cx, cy, w, h, confidence];
        if values.iter().all(|v| v.is_finite()) && w > 0.0 && h > 0.0 {
            out.push(Detection {
                class_id,
                confidence: confidence.min(1.0),
                bbox_in_image: BBox {
                    x: cx - w / 2.0,
                    y: cy - h / 2.0,
                    width: w,
                    height: h,
                },
            });
        }
    };
    match layout {
        OutputLayout::Grid { grid_w, grid_h } => {
            let plane = grid_w * grid_h;
            for gy in 0..grid_h {
                for gx in 0..grid_w {
                    let at = |channel: usize| output[channel * plane + gy * grid_w + gx];
                    let objectness = at(0);
                    // Cheap reject before the class loop: the score cannot exceed objectness.
                    if !passes(objectness, confidence_threshold) {
                        continue;
                    }
                    let (class_id, class_p) = best_class((0..classes).map(|c| at(5 + c)));
                    let confidence = objectness * class_p;
                    if confidence >= confidence_threshold {
                        let cx = (gx as f32 + at(1)) / grid_w as f32 * in_w;
                        let cy = (gy as f32 + at(2)) / grid_h as f32 * in_h;
                        push(cx, cy, at(3) * in_w, at(4) * in_h, class_id, confidence);
                    }
                }
            }
        }
        OutputLayout::YoloV5 { boxes } => {
            let stride = classes + 5;
            for row in output.chunks_exact(stride).take(boxes) {
                if let Some((class_id, confidence)) = row_score(row, confidence_threshold) {
                    push(row[0], row[1], row[2], row[3], class_id, confidence);
                }
            }
        }
        OutputLayout::Yolox { boxes } => {
            if boxes != yolox_anchor_count(input_w, input_h) {
                return;
            }
            let stride_row = classes + 5;
            let mut rows = output.chunks_exact(stride_row);
            for stride in YOLOX_STRIDES {
                let (grid_w, grid_h) = (input_w / stride, input_h / stride);
                let s = stride as f32;
                for gy in 0..grid_h {
                    for gx in 0..grid_w {
                        let Some(row) = rows.next() else { return };
                        if let Some((class_id, confidence)) = row_score(row, confidence_threshold) {
                            let cx = (row[0] + gx as f32) * s;
                            let cy = (row[1] + gy as f32) * s;
                            let (w, h) = (row[2].exp() * s, row[3].exp() * s);
                            push(cx, cy, w, h, class_id, confidence);
                        }
                    }
                }
            }
        }
        OutputLayout::YoloV8 { boxes } => {
            let at = |channel: usize, i: usize| output[channel * boxes + i];
            for i in 0..boxes {
                let (class_id, confidence) = best_class((0..classes).map(|c| at(4 + c, i)));
                if confidence >= confidence_threshold {
                    push(at(0, i), at(1, i), at(2, i), at(3, i), class_id, confidence);
                }
            }
        }
    }
}

/// A `[x, y, w, h, objectness, classes...]` row's best class and score (objectness x
/// class score) when it reaches `threshold`; rows whose objectness alone falls short
/// are rejected before the class loop.
fn row_score(row: &[f32], threshold: f32) -> Option<(usize, f32)> {
    let objectness = row[4];
    if !passes(objectness, threshold) {
        return None;
    }
    let (class_id, class_p) = best_class(row[5..].iter().copied());
    let confidence = objectness * class_p;
    (confidence >= threshold).then_some((class_id, confidence))
}

/// The index and value of the largest finite score (0, NaN-free 0.0 when none is finite).
fn best_class(scores: impl Iterator<Item = f32>) -> (usize, f32) {
    let mut best = (0, f32::NEG_INFINITY);
    for (i, s) in scores.enumerate() {
        if s > best.1 {
            best = (i, s);
        }
    }
    if best.1.is_finite() {
        best
    } else {
        (best.0, 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CLASSES: usize = 3;

    fn close(a: &BBox, b: [f32; 4]) -> bool {
        [a.x, a.y, a.width, a.height]
            .iter()
            .zip(b)
            .all(|(x, y)| (x - y).abs() < 1e-4)
    }

    #[test]
    fn recognises_each_layout_from_its_shape() {
        let cases: &[(&[i64], Result<OutputLayout, ()>)] = &[
            (
                &[1, 8, 20, 20],
                Ok(OutputLayout::Grid {
                    grid_w: 20,
                    grid_h: 20,
                }),
            ),
            (
                &[1, 8, 15, 20],
                Ok(OutputLayout::Grid {
                    grid_w: 20,
                    grid_h: 15,
                }),
            ),
            (&[1, 25200, 8], Ok(OutputLayout::YoloV5 { boxes: 25200 })),
            (&[1, 7, 8400], Ok(OutputLayout::YoloV8 { boxes: 8400 })),
            // N equal to 4 + C and the last dim 5 + C: the larger dimension is the box count.
            (&[1, 7, 8], Ok(OutputLayout::YoloV8 { boxes: 8 })),
            (&[1, 9, 20, 20], Err(())), // wrong channel count for 3 classes
            (&[1, 100, 85], Err(())),   // an 80-class COCO model with a 3-line names file
            (&[2, 25200, 8], Err(())),  // batch of two
            (&[1, -1, 8], Err(())),     // dynamic dimension: decided at run time
            (&[8400], Err(())),
            (&[1, 8, 20, 20, 1], Err(())),
        ];
        for (shape, expected) in cases {
            let got = OutputLayout::from_shape(shape, CLASSES).map_err(|_| ());
            assert_eq!(&got, expected, "shape {shape:?}");
        }
    }

    #[test]
    fn mismatch_error_names_the_layouts_and_the_fix() {
        let err = OutputLayout::from_shape(&[1, 100, 85], CLASSES)
            .unwrap_err()
            .to_string();
        assert!(err.contains("[1, 100, 85]"), "{err}");
        assert!(
            err.contains("YOLOv5 [1, N, 8]") && err.contains("YOLOv8 [1, 7, N]"),
            "{err}"
        );
        assert!(err.contains("class-names file"), "{err}");
    }

    #[test]
    fn decodes_grid_cells() {
        // 2x2 grid over a 64x32 input; one confident cell at (gx 1, gy 0), class 2.
        let (gw, gh) = (2, 2);
        let mut t = vec![0.0f32; (CLASSES + 5) * gw * gh];
        let set = |t: &mut Vec<f32>, c: usize, gy: usize, gx: usize, v: f32| {
            t[c * gw * gh + gy * gw + gx] = v
        };
        for (c, v) in [
            (0, 0.9),
            (1, 0.5),
            (2, 0.25),
            (3, 0.25),
            (4, 0.5),
            (5, 0.1),
            (6, 0.1),
            (7, 0.8),
        ] {
            set(&mut t, c, 0, 1, v);
        }
        // A second cell below the threshold after multiplying by its class probability.
        for (c, v) in [(0, 0.5), (3, 0.1), (4, 0.1), (5, 0.5)] {
            set(&mut t, c, 1, 0, v);
        }
        let layout = OutputLayout::from_shape(&[1, 8, 2, 2], CLASSES).unwrap();
        let mut out = Vec::new();
        decode(layout, &t, CLASSES, 64, 32, 0.3, &mut out);
        assert_eq!(out.len(), 1, "{out:?}");
        let d = &out[0];
        assert_eq!(d.class_id, 2);
        assert!((d.confidence - 0.72).abs() < 1e-6);
        // centre x = (1 + 0.5) / 2 * 64 = 48, y = (0 + 0.25) / 2 * 32 = 4; size 16 x 16.
        assert!(
            close(&d.bbox_in_image, [40.0, -4.0, 16.0, 16.0]),
            "{:?}",
            d.bbox_in_image
        );
    }

    #[test]
    fn decodes_yolov5_rows() {
        let rows = [
            [100.0, 50.0, 20.0, 10.0, 0.9, 0.1, 0.8, 0.1], // class 1, 0.72
            [10.0, 10.0, 4.0, 4.0, 0.2, 1.0, 0.0, 0.0],    // objectness too low
            [30.0, 30.0, 8.0, 8.0, f32::NAN, 1.0, 0.0, 0.0],
        ];
        let t: Vec<f32> = rows.iter().flatten().copied().collect();
        let layout = OutputLayout::from_shape(&[1, 3, 8], CLASSES).unwrap();
        assert_eq!(layout, OutputLayout::YoloV5 { boxes: 3 });
        let mut out = Vec::new();
        decode(layout, &t, CLASSES, 640, 640, 0.25, &mut out);
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!(out[0].class_id, 1);
        assert!((out[0].confidence - 0.72).abs() < 1e-6);
        assert!(close(&out[0].bbox_in_image, [90.0, 45.0, 20.0, 10.0]));
    }

    #[test]
    fn decodes_yolov8_columns() {
        // 4 boxes, channel-major: [cx; 4], [cy; 4], [w; 4], [h; 4], then 3 class rows.
        let n = 4;
        let mut t = vec![0.0f32; (CLASSES + 4) * n];
        let mut set = |c: usize, i: usize, v: f32| t[c * n + i] = v;
        for (c, v) in [
            (0, 200.0),
            (1, 100.0),
            (2, 40.0),
            (3, 20.0),
            (4, 0.05),
            (5, 0.05),
            (6, 0.95),
        ] {
            set(c, 2, v);
        }
        for (c, v) in [(0, 10.0), (1, 10.0), (2, 5.0), (3, 5.0), (4, 0.1)] {
            set(c, 0, v);
        }
        let layout = OutputLayout::from_shape(&[1, 7, 4], CLASSES).unwrap();
        let mut out = Vec::new();
        decode(layout, &t, CLASSES, 640, 640, 0.25, &mut out);
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!(out[0].class_id, 2);
        assert!((out[0].confidence - 0.95).abs() < 1e-6);
        assert!(close(&out[0].bbox_in_image, [180.0, 90.0, 40.0, 20.0]));
    }

    #[test]
    fn decodes_yolox_grids_of_each_stride() {
        // A 32x16 input: stride 8 is a 4x2 grid, 16 a 2x1, 32 none (0 rows): 10 rows.
        let (w, h) = (32, 16);
        assert_eq!(yolox_anchor_count(w, h), 8 + 2);
        let mut t = vec![0.0f32; 10 * (CLASSES + 5)];
        let mut row = |i: usize, v: [f32; 8]| {
            t[i * (CLASSES + 5)..(i + 1) * (CLASSES + 5)].copy_from_slice(&v)
        };
        // Stride 8, cell (gx 2, gy 1) = row 1 * 4 + 2: offset (0.5, 0.25), size e^0 = 1
        // cell by e^ln2 = 2 cells; objectness 0.9, class 1 at 0.8 -> 0.72.
        row(6, [0.5, 0.25, 0.0, 2f32.ln(), 0.9, 0.1, 0.8, 0.1]);
        // Stride 16, cell (gx 1, gy 0) = row 8 + 1: centre (1.0 + 1) * 16 = 32... a box
        // of e^1 cells; class 2.
        row(9, [1.0, 0.5, 1.0, 0.0, 0.6, 0.0, 0.0, 1.0]);
        // Objectness too low, a NaN row and an overflowing size: all skipped.
        row(0, [0.5, 0.5, 0.0, 0.0, 0.2, 1.0, 0.0, 0.0]);
        row(1, [f32::NAN, 0.5, 0.0, 0.0, 0.9, 1.0, 0.0, 0.0]);
        row(2, [0.5, 0.5, 200.0, 0.0, 0.9, 1.0, 0.0, 0.0]);
        let layout = OutputLayout::declared(LayoutKind::Yolox, &[1, 10, 8], CLASSES, w, h).unwrap();
        assert_eq!(layout, OutputLayout::Yolox { boxes: 10 });
        let mut out = Vec::new();
        decode(layout, &t, CLASSES, w, h, 0.25, &mut out);
        assert_eq!(out.len(), 2, "{out:?}");
        assert_eq!(out[0].class_id, 1);
        assert!((out[0].confidence - 0.72).abs() < 1e-6);
        // cx = (0.5 + 2) * 8 = 20, cy = (0.25 + 1) * 8 = 10, w = 8, h = 16.
        assert!(
            close(&out[0].bbox_in_image, [16.0, 2.0, 8.0, 16.0]),
            "{:?}",
            out[0].bbox_in_image
        );
        assert_eq!(out[1].class_id, 2);
        // cx = (1 + 1) * 16 = 32, cy = (0.5 + 0) * 16 = 8, w = e * 16, h = 16.
        let e16 = std::f32::consts::E * 16.0;
        assert!(
            close(&out[1].bbox_in_image, [32.0 - e16 / 2.0, 0.0, e16, 16.0]),
            "{:?}",
            out[1].bbox_in_image
        );
    }

    #[test]
    fn a_declared_layout_must_fit_the_shape() {
        let ok = |kind, shape: &[i64]| OutputLayout::declared(kind, shape, CLASSES, 416, 416);
        assert_eq!(
            ok(LayoutKind::Yolox, &[1, 3549, 8]),
            Ok(OutputLayout::Yolox { boxes: 3549 })
        );
        // The same shape declared as YOLOv5 is read as YOLOv5: the sidecar decides.
        assert_eq!(
            ok(LayoutKind::Yolov5, &[1, 3549, 8]),
            Ok(OutputLayout::YoloV5 { boxes: 3549 })
        );
        assert_eq!(
            ok(LayoutKind::Yolov8, &[1, 7, 3549]),
            Ok(OutputLayout::YoloV8 { boxes: 3549 })
        );
        assert_eq!(
            ok(LayoutKind::SeatrackGrid, &[1, 8, 30, 40]),
            Ok(OutputLayout::Grid {
                grid_w: 40,
                grid_h: 30
            })
        );
        // A YOLOX output for another input size, a YOLOv8 shape declared as YOLOX,
        // the wrong class count: refused, naming what was expected.
        let err = ok(LayoutKind::Yolox, &[1, 8400, 8]).unwrap_err();
        assert!(
            err.to_string().contains("[1, 3549, 8]") && err.to_string().contains("\"yolox\""),
            "{err}"
        );
        assert!(ok(LayoutKind::Yolox, &[1, 7, 3549]).is_err());
        assert!(ok(LayoutKind::Yolov5, &[1, 3549, 85]).is_err());
    }

    #[test]
    fn wrong_length_decodes_nothing() {
        let layout = OutputLayout::YoloV5 { boxes: 3 };
        let mut out = vec![];
        decode(layout, &[1.0; 5], CLASSES, 640, 640, 0.0, &mut out);
        assert!(out.is_empty());
    }
}
