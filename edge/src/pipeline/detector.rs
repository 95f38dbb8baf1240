//! The detector thread: runs the detector on the frames the vision thread hands it,
//! at its own rate, so no frame's track update waits for a detector run.
//!
//! The vision thread offers every `detect_every`-th frame into a latest-only slot
//! ([`LatestSlot`], one pending job): if the detector is still busy when the next one
//! comes, the older pending frame is replaced (counted), never queued. The frame is
//! shared, not copied: the vision thread owns each captured frame in an `Arc` and
//! hands the detector a clone of that `Arc`. Each run comes back as a [`Detected`]
//! (the frame's `frame_seq` and `captured_at_us` with its detections) over a channel
//! the vision thread drains between frames, never waiting on it.
//!
//! Boxes in a [`Detected`] are in the image pixels of the frame they were detected
//! in, which by the time the vision thread applies them is usually one frame older
//! than the frame it is tracking.

use std::sync::Arc;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use crate::link::latest::LatestSlot;
use crate::stages::{CpuTimer, Stage, StageStats};
use crate::vision::detect::{DetectError, Detection, Detector};
use crate::vision::frame::Frame;

/// How long the detector thread waits for a job before checking the slot is open.
const IDLE_WAIT: Duration = Duration::from_millis(100);

/// A frame for the detector.
pub(super) struct DetectJob {
    pub frame: Arc<Frame>,
    pub captured_at_us: i64,
}

/// One detector run, for the frame it names.
pub(super) struct Detected {
    pub frame_seq: u64,
    pub captured_at_us: i64,
    pub detections: Result<Vec<Detection>, DetectError>,
    /// Wall-clock microseconds the run took (preemption included).
    pub wall_us: u32,
}

/// The detector thread's body: runs until `jobs` is closed or the vision thread
/// stops listening.
pub(super) fn run(
    mut detector: Detector,
    jobs: &LatestSlot<DetectJob>,
    done: mpsc::Sender<Detected>,
    stages: &StageStats,
) {
    loop {
        let Some(job) = jobs.take(IDLE_WAIT) else {
            if jobs.is_closed() {
                return;
            }
            continue;
        };
        let started = Instant::now();
        let cpu = CpuTimer::start();
        let detections = detector.detect(&job.frame.color);
        stages.record(Stage::Detect, cpu.elapsed_us());
        let detected = Detected {
            frame_seq: job.frame.frame_seq,
            captured_at_us: job.captured_at_us,
            detections,
            wall_us: super::elapsed_us(started),
        };
        // Release the frame before handing the result over.
        drop(job);
        if done.send(detected).is_err() {
            return;
        }
    }
}
