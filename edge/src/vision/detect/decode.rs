//! Turning a detector's output tensor into boxes: seatrack's own grid layout and the
//! standard YOLOv5 and YOLOv8 ONNX layouts, told apart by the output's shape.
//!
//! Boxes come out in the model's input pixels (the letterboxed image); the caller
//! maps them back to the captured image.

use seatrack_common::wire::BoxPx;

use super::Detection;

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

    /// Number of `f32` values an output of this layout holds.
    pub fn len(&self, classes: usize) -> usize {
        match *self {
            OutputLayout::Grid { grid_w, grid_h } => (classes + 5) * grid_w * grid_h,
            OutputLayout::YoloV5 { boxes } => boxes * (classes + 5),
            OutputLayout::YoloV8 { boxes } => boxes * (classes + 4),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            OutputLayout::Grid { .. } => "seatrack-grid",
            OutputLayout::YoloV5 { .. } => "yolov5",
            OutputLayout::YoloV8 { .. } => "yolov8",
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
                bbox_in_image: BoxPx {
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
                let objectness = row[4];
                if !passes(objectness, confidence_threshold) {
                    continue;
                }
                let (class_id, class_p) = best_class(row[5..].iter().copied());
                let confidence = objectness * class_p;
                if confidence >= confidence_threshold {
                    push(row[0], row[1], row[2], row[3], class_id, confidence);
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

    fn close(a: &BoxPx, b: [f32; 4]) -> bool {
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
    fn wrong_length_decodes_nothing() {
        let layout = OutputLayout::YoloV5 { boxes: 3 };
        let mut out = vec![];
        decode(layout, &[1.0; 5], CLASSES, 640, 640, 0.0, &mut out);
        assert!(out.is_empty());
    }
}
