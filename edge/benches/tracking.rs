//! One tracker `update` on a 640x480 synthetic frame, for every shipped tracker, and
//! the camera-motion estimate inside `camshift-kalman`'s, so their costs read as
//! ratios against plain CamShift from one run (`docs/benchmarks.md`, section
//! Tracking).

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};
use seatrack_edge::vision::frame::Frame;
use seatrack_edge::vision::synthetic::scenarios::{self, TARGET_INDEX};
use seatrack_edge::vision::tracking::TrackerKind;
use seatrack_edge::vision::tracking::camera_motion::{CameraMotion, MotionConfig};

/// Frames rendered once up front; each timed `update` takes the next one in order.
const FRAMES: u32 = 60;

fn bench_updates(c: &mut Criterion) {
    let scenario = scenarios::by_name("distractor_crossing").expect("shipped scenario");
    let mut frames: Vec<Frame> = Vec::new();
    let mut init_box = None;
    for f in 0..FRAMES {
        let (frame, truths) = scenario.render(f).expect("render");
        if f == 0 {
            init_box = truths[TARGET_INDEX].bbox_in_image;
        }
        frames.push(frame);
    }
    let init_box = init_box.expect("target visible in frame 0");
    let mut group = c.benchmark_group("tracker_update_640x480");
    for kind in TrackerKind::ALL {
        group.bench_function(kind.name(), |b| {
            b.iter_custom(|iters| {
                let mut tracker = kind.create().expect("tracker");
                tracker.init(&frames[0], init_box).expect("init");
                let mut next = 1;
                let mut total = Duration::ZERO;
                for _ in 0..iters {
                    if next == frames.len() {
                        // start over (not timed): the frames run out, the target does not
                        tracker.init(&frames[0], init_box).expect("init");
                        next = 1;
                    }
                    let start = Instant::now();
                    let estimate = tracker.update(&frames[next]).expect("update");
                    total += start.elapsed();
                    black_box(estimate);
                    next += 1;
                }
                total
            });
        });
    }
    // The camera-motion estimate alone, the part of `camshift-kalman`'s update
    // that sees the whole frame.
    group.bench_function("camera_motion (inside camshift-kalman)", |b| {
        b.iter_custom(|iters| {
            let mut motion = CameraMotion::new(MotionConfig::default());
            let mut total = Duration::ZERO;
            for i in 0..iters {
                let frame = &frames[i as usize % frames.len()];
                let start = Instant::now();
                let shift = motion.shift(&frame.color).expect("shift");
                total += start.elapsed();
                black_box(shift);
            }
            total
        });
    });
    group.finish();
}

criterion_group!(benches, bench_updates);
criterion_main!(benches);
