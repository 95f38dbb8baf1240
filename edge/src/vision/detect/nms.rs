//! Box overlap and non-maximum suppression (per class, or across classes) over
//! detections in one image.

use seatrack_common::wire::BoxPx;
use serde::Deserialize;

use super::Detection;

/// Which boxes may suppress each other.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NmsMode {
    /// Only boxes of the same class (a person on a boat keeps both boxes).
    #[default]
    PerClass,
    /// Any two boxes (one box per object, whatever the classes say).
    AllClasses,
}

/// [`nms_class_aware`], or its class-agnostic form for [`NmsMode::AllClasses`].
pub fn nms(
    detections: Vec<Detection>,
    mode: NmsMode,
    iou_threshold: f32,
    max_kept: usize,
) -> Vec<Detection> {
    suppress(
        detections,
        mode == NmsMode::PerClass,
        iou_threshold,
        max_kept,
    )
}

/// Intersection over union of two boxes; 0 when either has no area.
pub fn iou(a: &BoxPx, b: &BoxPx) -> f32 {
    let x0 = a.x.max(b.x);
    let y0 = a.y.max(b.y);
    let x1 = (a.x + a.width).min(b.x + b.width);
    let y1 = (a.y + a.height).min(b.y + b.height);
    let inter = (x1 - x0).max(0.0) * (y1 - y0).max(0.0);
    let union = a.width.max(0.0) * a.height.max(0.0) + b.width.max(0.0) * b.height.max(0.0) - inter;
    if union > 0.0 && inter.is_finite() {
        inter / union
    } else {
        0.0
    }
}

/// Keeps, per class, the most confident of every group of boxes overlapping by more
/// than `iou_threshold`; boxes of different classes never suppress each other.
/// Returns the kept detections sorted by confidence, highest first, at most `max_kept`.
pub fn nms_class_aware(
    detections: Vec<Detection>,
    iou_threshold: f32,
    max_kept: usize,
) -> Vec<Detection> {
    suppress(detections, true, iou_threshold, max_kept)
}

fn suppress(
    mut detections: Vec<Detection>,
    per_class: bool,
    iou_threshold: f32,
    max_kept: usize,
) -> Vec<Detection> {
    // NaN confidences are refused by the decoder; total_cmp keeps this panic-free anyway.
    detections.sort_by(|a, b| b.confidence.total_cmp(&a.confidence));
    let mut kept: Vec<Detection> = Vec::with_capacity(detections.len().min(max_kept));
    for candidate in detections {
        if kept.len() >= max_kept {
            break;
        }
        let suppressed = kept.iter().any(|k| {
            (!per_class || k.class_id == candidate.class_id)
                && iou(&k.bbox_in_image, &candidate.bbox_in_image) > iou_threshold
        });
        if !suppressed {
            kept.push(candidate);
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(class_id: usize, confidence: f32, x: f32, y: f32, size: f32) -> Detection {
        Detection {
            class_id,
            confidence,
            bbox_in_image: BoxPx {
                x,
                y,
                width: size,
                height: size,
            },
        }
    }

    #[test]
    fn iou_of_known_boxes() {
        let a = BoxPx {
            x: 0.0,
            y: 0.0,
            width: 10.0,
            height: 10.0,
        };
        let b = BoxPx {
            x: 5.0,
            y: 0.0,
            width: 10.0,
            height: 10.0,
        };
        assert!((iou(&a, &b) - 50.0 / 150.0).abs() < 1e-6);
        assert_eq!(iou(&a, &a), 1.0);
        let far = BoxPx {
            x: 100.0,
            y: 100.0,
            width: 1.0,
            height: 1.0,
        };
        assert_eq!(iou(&a, &far), 0.0);
        let empty = BoxPx {
            x: 0.0,
            y: 0.0,
            width: 0.0,
            height: 0.0,
        };
        assert_eq!(iou(&empty, &empty), 0.0);
    }

    #[test]
    fn suppresses_overlaps_within_a_class_only() {
        let detections = vec![
            det(0, 0.6, 1.0, 1.0, 10.0), // overlaps the 0.9 person: suppressed
            det(0, 0.9, 0.0, 0.0, 10.0),
            det(1, 0.8, 0.0, 0.0, 10.0), // same place, other class: kept
            det(0, 0.5, 50.0, 50.0, 10.0), // elsewhere: kept
        ];
        let kept = nms_class_aware(detections, 0.5, 100);
        let summary: Vec<(usize, f32)> = kept.iter().map(|d| (d.class_id, d.confidence)).collect();
        assert_eq!(summary, vec![(0, 0.9), (1, 0.8), (0, 0.5)]);
    }

    #[test]
    fn across_classes_the_stronger_box_wins() {
        let detections = vec![
            det(0, 0.9, 0.0, 0.0, 10.0),
            det(1, 0.8, 0.0, 0.0, 10.0), // same place, other class: suppressed
            det(1, 0.5, 50.0, 50.0, 10.0), // elsewhere: kept
        ];
        let kept = nms(detections.clone(), NmsMode::AllClasses, 0.5, 100);
        let summary: Vec<(usize, f32)> = kept.iter().map(|d| (d.class_id, d.confidence)).collect();
        assert_eq!(summary, vec![(0, 0.9), (1, 0.5)]);
        assert_eq!(nms(detections, NmsMode::PerClass, 0.5, 100).len(), 3);
    }

    #[test]
    fn keeps_at_most_max_kept() {
        let detections = (0..10)
            .map(|i| det(0, i as f32 / 10.0, i as f32 * 20.0, 0.0, 10.0))
            .collect();
        let kept = nms_class_aware(detections, 0.5, 3);
        assert_eq!(kept.len(), 3);
        assert_eq!(kept[0].confidence, 0.9);
    }
}
