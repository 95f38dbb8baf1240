//! Non-maximum suppression (per class, or across classes) over detections in one
//! image; overlap is [`crate::vision::geometry::BBox::iou`].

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
                && k.bbox_in_image.iou(&candidate.bbox_in_image) > iou_threshold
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
    use crate::vision::geometry::BBox;

    fn det(class_id: usize, confidence: f32, x: f32, y: f32, size: f32) -> Detection {
        Detection {
            class_id,
            confidence,
            bbox_in_image: BBox::new(x, y, size, size),
        }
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
