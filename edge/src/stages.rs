//! Per-stage timing totals of a running pipeline (capture, detect, candidates, track,
//! control, JPEG, publish): lock-free counters the pipeline's threads add to and a reader
//! (the benchmark) snapshots and subtracts.
//!
//! Stages are timed in **CPU time of the thread** that runs them
//! (`CLOCK_THREAD_CPUTIME_ID`, [`CpuTimer`]), not wall clock: on one core the capture
//! and vision threads preempt each other, and wall clock would charge one stage for
//! the other's work. (The per-frame `StageTimings` on the wire stay wall clock: they
//! are what a frame waited.)

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};

/// A stage of the edge pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Reading (for `sim`: rendering) one frame.
    Capture,
    /// The detector, on its own thread, on the frames handed to it.
    Detect,
    /// Folding one detector run into the candidate tracker and checking the lock
    /// against it, on the vision thread.
    Candidates,
    /// The locked tracker's update.
    Track,
    /// The controller's step and handing its drive to the MCU link.
    Control,
    /// Scaling and JPEG-encoding a streamed frame.
    Jpeg,
    /// Journaling one track update and handing it to the tracks uplink (whose
    /// thread does the Zenoh put, not timed here).
    Publish,
}

impl Stage {
    pub const ALL: [Stage; 7] = [
        Stage::Capture,
        Stage::Detect,
        Stage::Candidates,
        Stage::Track,
        Stage::Control,
        Stage::Jpeg,
        Stage::Publish,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Capture => "capture",
            Stage::Detect => "detect",
            Stage::Candidates => "candidates",
            Stage::Track => "track",
            Stage::Control => "control",
            Stage::Jpeg => "jpeg",
            Stage::Publish => "publish",
        }
    }
}

/// Measures the calling thread's CPU time from `start` to `elapsed_us`.
#[derive(Debug, Clone, Copy)]
pub struct CpuTimer(u64);

fn thread_cpu_ns() -> u64 {
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid timespec to write into; the clock id is a constant Linux provides.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut now) };
    if rc != 0 {
        return 0;
    }
    (now.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(now.tv_nsec as u64)
}

impl CpuTimer {
    pub fn start() -> CpuTimer {
        CpuTimer(thread_cpu_ns())
    }

    /// CPU microseconds this thread spent since `start` (on the same thread).
    pub fn elapsed_us(&self) -> u32 {
        u32::try_from(thread_cpu_ns().saturating_sub(self.0) / 1000).unwrap_or(u32::MAX)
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
    counters: [Counter; Stage::ALL.len()],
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
pub struct StageTotals([(u64, u64); Stage::ALL.len()]);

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

    #[test]
    fn the_cpu_timer_counts_work_not_sleep() {
        let timer = CpuTimer::start();
        std::thread::sleep(std::time::Duration::from_millis(30));
        let slept = timer.elapsed_us();
        let timer = CpuTimer::start();
        let mut x = 0u64;
        let started = std::time::Instant::now();
        while started.elapsed() < std::time::Duration::from_millis(30) {
            x = std::hint::black_box(x.wrapping_add(1));
        }
        let busy = timer.elapsed_us();
        assert!(
            slept < busy,
            "sleeping {slept} us of cpu vs spinning {busy} us"
        );
    }
}
