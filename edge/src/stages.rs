//! Per-stage timing totals of a running pipeline (capture, detect, track, control,
//! JPEG, publish): lock-free counters the pipeline's threads add to and a reader
//! (the benchmark) snapshots and subtracts.

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};

/// A stage of the edge pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Reading (for `sim`: rendering) one frame.
    Capture,
    /// The detector plus the candidate tracker's update, on the frames it runs on.
    Detect,
    /// The locked tracker's update.
    Track,
    /// The controller's step and handing its drive to the MCU link.
    Control,
    /// Scaling and JPEG-encoding a streamed frame.
    Jpeg,
    /// Journaling and publishing one track update.
    Publish,
}

impl Stage {
    pub const ALL: [Stage; 6] = [
        Stage::Capture,
        Stage::Detect,
        Stage::Track,
        Stage::Control,
        Stage::Jpeg,
        Stage::Publish,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Capture => "capture",
            Stage::Detect => "detect",
            Stage::Track => "track",
            Stage::Control => "control",
            Stage::Jpeg => "jpeg",
            Stage::Publish => "publish",
        }
    }
}

#[derive(Debug, Default)]
struct Counter {
    count: AtomicU64,
    total_us: AtomicU64,
}

/// The running totals, shared by the pipeline's threads.
#[derive(Debug, Default)]
pub struct StageStats {
    counters: [Counter; 6],
}

impl StageStats {
    /// Adds one run of `stage` that took `us` microseconds.
    pub fn record(&self, stage: Stage, us: u32) {
        let counter = &self.counters[stage as usize];
        counter.count.fetch_add(1, Ordering::Relaxed);
        counter.total_us.fetch_add(u64::from(us), Ordering::Relaxed);
    }

    pub fn snapshot(&self) -> StageTotals {
        let mut totals = StageTotals::default();
        for (total, counter) in totals.0.iter_mut().zip(&self.counters) {
            *total = (
                counter.count.load(Ordering::Relaxed),
                counter.total_us.load(Ordering::Relaxed),
            );
        }
        totals
    }
}

/// Runs and total microseconds per stage, in [`Stage::ALL`] order.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StageTotals([(u64, u64); 6]);

impl StageTotals {
    /// What happened between `earlier` and `self`.
    pub fn since(&self, earlier: &StageTotals) -> StageTotals {
        let mut out = *self;
        for (o, e) in out.0.iter_mut().zip(&earlier.0) {
            *o = (o.0.saturating_sub(e.0), o.1.saturating_sub(e.1));
        }
        out
    }

    /// How often `stage` ran.
    pub fn runs(&self, stage: Stage) -> u64 {
        self.0[stage as usize].0
    }

    /// Mean milliseconds per run of `stage` (0 when it did not run).
    pub fn mean_ms(&self, stage: Stage) -> f64 {
        let (count, total_us) = self.0[stage as usize];
        if count == 0 {
            0.0
        } else {
            total_us as f64 / count as f64 / 1000.0
        }
    }

    /// Milliseconds of `stage` per `frames` frames (its cost spread over every frame).
    pub fn ms_per_frame(&self, stage: Stage, frames: u64) -> f64 {
        if frames == 0 {
            0.0
        } else {
            self.0[stage as usize].1 as f64 / frames as f64 / 1000.0
        }
    }
}

impl fmt::Display for StageTotals {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for stage in Stage::ALL {
            write!(
                f,
                "{} {:.3} ms x{}; ",
                stage.name(),
                self.mean_ms(stage),
                self.runs(stage)
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn totals_subtract_and_average() {
        let stats = StageStats::default();
        stats.record(Stage::Detect, 3000);
        let before = stats.snapshot();
        stats.record(Stage::Detect, 1000);
        stats.record(Stage::Detect, 2000);
        stats.record(Stage::Jpeg, 500);
        let window = stats.snapshot().since(&before);
        assert_eq!(window.runs(Stage::Detect), 2);
        assert_eq!(window.mean_ms(Stage::Detect), 1.5);
        assert_eq!(window.ms_per_frame(Stage::Jpeg, 10), 0.05);
        assert_eq!(window.mean_ms(Stage::Capture), 0.0);
    }
}
