//! OTB-style scores: precision (fraction of frames whose centre error is within a
//! threshold, read at 20 px), success (fraction whose IoU exceeds a threshold, with
//! its area under the curve), mean centre error, frames lost and time per frame.
//!
//! Scoring rules (see `docs/tracking.md`): every frame is scored, the initial one
//! included (OTB one-pass evaluation); a frame where the target is not visible
//! is left out of precision and success, as the OTB toolkit leaves out frames
//! without a valid annotation; a frame where the tracker gives no box (lost, or an
//! OpenCV tracker's failure) counts as a miss: infinite centre error, IoU 0.

use crate::vision::geometry::BBox;

/// Precision thresholds: 0..=50 px in 1 px steps.
pub const PRECISION_THRESHOLDS: usize = 51;
/// Success thresholds: IoU 0..=1 in steps of 0.05 (21 points, as OTB).
pub const SUCCESS_THRESHOLDS: usize = 21;
/// The precision threshold the tables report, px.
pub const PRECISION_AT_PX: usize = 20;

/// Per-frame outcomes of one tracker on one sequence.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrackRecord {
    /// Centre errors of the scored frames (visible target), px; infinite for a miss.
    pub center_errors: Vec<f32>,
    /// IoU of the scored frames.
    pub ious: Vec<f32>,
    /// Frames (scored or not) where the tracker gave no box.
    pub frames_lost: u32,
    /// Time of each `update`, milliseconds.
    pub update_ms: Vec<f64>,
    /// The tracker's box on every frame, the initial one first (`None`: no box).
    pub boxes: Vec<Option<BBox>>,
}

impl TrackRecord {
    /// Scores one frame: `truth` is `None` when the target is not visible.
    pub fn add(&mut self, estimate: Option<BBox>, truth: Option<BBox>, update_ms: f64) {
        self.update_ms.push(update_ms);
        self.score(estimate, truth);
    }

    /// Scores the initial frame (OTB one-pass scores it too: the tracker's answer
    /// there is the box it was given, or none when it could not start); untimed.
    pub fn add_initial(&mut self, estimate: Option<BBox>, truth: Option<BBox>) {
        self.score(estimate, truth);
    }

    fn score(&mut self, estimate: Option<BBox>, truth: Option<BBox>) {
        self.boxes.push(estimate);
        if estimate.is_none() {
            self.frames_lost += 1;
        }
        let Some(t) = truth else { return };
        match estimate {
            Some(e) if e.is_valid() => {
                self.center_errors.push(e.center_distance(&t));
                self.ious.push(e.iou(&t));
            }
            _ => {
                self.center_errors.push(f32::INFINITY);
                self.ious.push(0.0);
            }
        }
    }

    /// Appends another record (for the overall row).
    pub fn extend(&mut self, other: &TrackRecord) {
        self.center_errors.extend_from_slice(&other.center_errors);
        self.ious.extend_from_slice(&other.ious);
        self.frames_lost += other.frames_lost;
        self.update_ms.extend_from_slice(&other.update_ms);
        self.boxes.extend_from_slice(&other.boxes);
    }
}

/// Precision at thresholds 0..=50 px.
pub fn precision_curve(errors: &[f32]) -> Vec<f32> {
    (0..PRECISION_THRESHOLDS)
        .map(|t| {
            if errors.is_empty() {
                return 0.0;
            }
            errors.iter().filter(|&&e| e <= t as f32).count() as f32 / errors.len() as f32
        })
        .collect()
}

/// Success at IoU thresholds 0, 0.05, ..., 1 (a frame succeeds when IoU > threshold).
pub fn success_curve(ious: &[f32]) -> Vec<f32> {
    (0..SUCCESS_THRESHOLDS)
        .map(|i| {
            let t = i as f32 / (SUCCESS_THRESHOLDS - 1) as f32;
            if ious.is_empty() {
                return 0.0;
            }
            ious.iter().filter(|&&o| o > t).count() as f32 / ious.len() as f32
        })
        .collect()
}

/// Area under the success curve: its mean over the thresholds, as OTB computes it.
pub fn auc(success: &[f32]) -> f32 {
    if success.is_empty() {
        return 0.0;
    }
    success.iter().sum::<f32>() / success.len() as f32
}

/// The median of a sample (0 for none).
/// The `q` quantile of `values` by nearest rank (0 when empty).
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize]
}

pub fn median(values: &[f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// The numbers of one table cell: one tracker on one sequence, or overall.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scores {
    pub precision_20: f32,
    pub success_auc: f32,
    /// Mean centre error over the scored frames the tracker gave a box for, px.
    pub mean_center_error: f32,
    pub frames_lost: u32,
    /// Median time of one `update`, ms.
    pub ms_per_frame: f64,
    /// Mean time of one `update`, ms: for the lock, which runs its detector on every
    /// Nth frame, the cost at the detector's real rate (the median skips it).
    pub mean_ms_per_frame: f64,
    /// The 99th percentile of one `update`, ms (nearest rank): the tracker's tail,
    /// which sets the pipeline's p99 latency.
    pub p99_ms_per_frame: f64,
    pub frames_scored: usize,
}

impl Scores {
    pub fn of(record: &TrackRecord) -> Self {
        let precision = precision_curve(&record.center_errors);
        let finite: Vec<f32> = record
            .center_errors
            .iter()
            .copied()
            .filter(|e| e.is_finite())
            .collect();
        Self {
            precision_20: precision[PRECISION_AT_PX],
            success_auc: auc(&success_curve(&record.ious)),
            mean_center_error: if finite.is_empty() {
                f32::NAN
            } else {
                finite.iter().sum::<f32>() / finite.len() as f32
            },
            frames_lost: record.frames_lost,
            ms_per_frame: median(&record.update_ms),
            mean_ms_per_frame: if record.update_ms.is_empty() {
                0.0
            } else {
                record.update_ms.iter().sum::<f64>() / record.update_ms.len() as f64
            },
            p99_ms_per_frame: quantile(&record.update_ms, 0.99),
            frames_scored: record.center_errors.len(),
        }
    }
}

/// Averages per-sequence curves (OTB's overall plots weight every sequence equally).
pub fn mean_curve(curves: &[Vec<f32>]) -> Vec<f32> {
    let Some(first) = curves.first() else {
        return Vec::new();
    };
    (0..first.len())
        .map(|i| curves.iter().map(|c| c[i]).sum::<f32>() / curves.len() as f32)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scores_by_hand() {
        let mut r = TrackRecord::default();
        let t = BBox::new(0.0, 0.0, 10.0, 10.0);
        r.add(Some(t), Some(t), 1.0); // error 0, IoU 1
        r.add(Some(BBox::new(30.0, 0.0, 10.0, 10.0)), Some(t), 2.0); // error 30, IoU 0
        r.add(None, Some(t), 3.0); // a miss
        r.add(None, None, 4.0); // invisible: not scored, but lost
        r.add(Some(BBox::new(5.0, 0.0, 10.0, 10.0)), Some(t), 5.0); // error 5, IoU 1/3
        let s = Scores::of(&r);
        assert_eq!(s.frames_scored, 4);
        assert_eq!(s.frames_lost, 2);
        assert!((s.precision_20 - 0.5).abs() < 1e-6);
        assert!((s.mean_center_error - 35.0 / 3.0).abs() < 1e-4);
        assert_eq!(s.ms_per_frame, 3.0);
        assert_eq!(s.mean_ms_per_frame, 3.0);
        assert_eq!(s.p99_ms_per_frame, 5.0);
        assert_eq!(quantile(&[5.0, 1.0, 9.0, 3.0], 0.99), 9.0);
        assert_eq!(quantile(&[5.0, 1.0, 9.0, 3.0], 0.0), 1.0);
        assert_eq!(quantile(&[], 0.5), 0.0);
        let success = success_curve(&r.ious);
        // IoU > 0 at threshold 0: frames 1 and 4 (the far box has IoU exactly 0)
        assert_eq!(success[0], 0.5);
        assert_eq!(success[SUCCESS_THRESHOLDS - 1], 0.0);
        // thresholds 0.05..0.30 (6 of them) keep 2 frames, 0.35..0.95 (13) keep 1
        let expected = (0.5 + 6.0 * 0.5 + 13.0 * 0.25) / 21.0;
        assert!((auc(&success) - expected).abs() < 1e-6, "{success:?}");
    }

    #[test]
    fn medians_and_mean_curves() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median(&[]), 0.0);
        assert_eq!(
            mean_curve(&[vec![0.0, 1.0], vec![1.0, 1.0]]),
            vec![0.5, 1.0]
        );
    }
}
