//! Fleet-log insert throughput on SQLite: batched multi-row transactions (what the
//! shore's writer does) against the row-at-a-time baseline, in the same run.
//!
//! `cargo bench -p seatrack-shore --bench store -- --warm-up-time 1 --measurement-time 3`

use std::sync::atomic::{AtomicU64, Ordering};

use criterion::{BatchSize, Criterion, Throughput, criterion_group};
use seatrack_common::keys::RobotId;
use seatrack_common::wire::{
    BoxPx, ImageSize, StageTimings, Track, TrackState, TrackUpdate, VelocityPx,
};
use seatrack_shore::store::{Store, TrackRow, TrackSource};

/// A realistic update: three candidates, one locked.
fn update(robot_id: &RobotId, seq: u64) -> TrackUpdate {
    let image = ImageSize {
        width_px: 640,
        height_px: 480,
    };
    let tracks = (0..3)
        .map(|i| {
            let bbox_in_image = BoxPx {
                x: 100.0 + i as f32 * 50.0,
                y: 200.0,
                width: 40.0,
                height: 30.0,
            };
            Track {
                track_id: i,
                class: "person".into(),
                confidence: 0.8,
                bbox_norm: bbox_in_image.to_norm(image),
                bbox_in_image,
                velocity: VelocityPx {
                    x_px_s: 3.0,
                    y_px_s: -1.0,
                },
                state: if i == 0 {
                    TrackState::Locked
                } else {
                    TrackState::Confirmed
                },
            }
        })
        .collect();
    TrackUpdate {
        robot_id: robot_id.clone(),
        seq,
        frame_seq: seq,
        captured_at_us: 1_765_536_000_000_000 + seq as i64 * 33_333,
        image,
        tracks,
        locked_track_id: Some(0),
        timings: StageTimings {
            capture_us: 800,
            detect_us: Some(4000),
            track_us: 600,
            capture_to_publish_us: 5500,
        },
    }
}

fn rows(next_seq: &AtomicU64, robots: &[RobotId], count: u64) -> Vec<TrackRow> {
    let start = next_seq.fetch_add(count, Ordering::Relaxed);
    (start..start + count)
        .map(|seq| {
            let robot_id = &robots[(seq % robots.len() as u64) as usize];
            TrackRow::from_update(&update(robot_id, seq), 0, TrackSource::Live).expect("row")
        })
        .collect()
}

fn inserts(c: &mut Criterion) {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let store = runtime.block_on(Store::open_sqlite_in(dir.path())).unwrap();
    let robots: Vec<RobotId> = (0..50)
        .map(|i| RobotId::new(format!("robot-{i:02}")).unwrap())
        .collect();
    let next_seq = AtomicU64::new(1);

    let mut group = c.benchmark_group("fleet_log_sqlite");
    const BATCH: u64 = 2000;
    group.throughput(Throughput::Elements(BATCH));
    group.bench_function("batched_2000_rows", |b| {
        b.iter_batched(
            || rows(&next_seq, &robots, BATCH),
            |batch| runtime.block_on(store.insert_tracks(&batch)).unwrap(),
            BatchSize::LargeInput,
        )
    });
    const SINGLE: u64 = 100;
    group.throughput(Throughput::Elements(SINGLE));
    group.bench_function("row_at_a_time_baseline", |b| {
        b.iter_batched(
            || rows(&next_seq, &robots, SINGLE),
            |batch| {
                runtime
                    .block_on(store.insert_tracks_row_by_row(&batch))
                    .unwrap()
            },
            BatchSize::LargeInput,
        )
    });
    group.finish();
}

/// This process's CPU time (user + system), seconds: unlike wall time it does not
/// count the time other processes on a shared machine take (SQLite runs on sqlx's
/// worker thread, inside this process).
fn process_cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit_once(')').map(|(_, rest)| rest).unwrap_or("");
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (ticks(11) + ticks(12)) / 100.0
}

/// Rows per wall second and per CPU second for both ways, one fixed run each.
fn cpu_report() {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let store = runtime.block_on(Store::open_sqlite_in(dir.path())).unwrap();
    let robots: Vec<RobotId> = (0..50)
        .map(|i| RobotId::new(format!("robot-{i:02}")).unwrap())
        .collect();
    let next_seq = AtomicU64::new(1);
    let measure = |name: &str, total: u64, chunk: u64, batched: bool| -> f64 {
        let batches: Vec<Vec<TrackRow>> = (0..total / chunk)
            .map(|_| rows(&next_seq, &robots, chunk))
            .collect();
        let (cpu, wall) = (process_cpu_seconds(), std::time::Instant::now());
        for batch in &batches {
            if batched {
                runtime.block_on(store.insert_tracks(batch)).unwrap();
            } else {
                runtime
                    .block_on(store.insert_tracks_row_by_row(batch))
                    .unwrap();
            }
        }
        let (cpu, wall) = (
            (process_cpu_seconds() - cpu).max(0.01),
            wall.elapsed().as_secs_f64(),
        );
        println!(
            "{name}: {total} rows, {:.0} rows/s wall, {:.0} rows per CPU-second",
            total as f64 / wall,
            total as f64 / cpu
        );
        total as f64 / cpu
    };
    let batched = measure("batched (2000-row transactions)", 60_000, 2000, true);
    let single = measure("row-at-a-time baseline", 6_000, 100, false);
    println!("ratio batched/baseline (CPU): x{:.1}", batched / single);
}

criterion_group!(benches, inserts);

fn main() {
    cpu_report();
    benches();
    criterion::Criterion::default()
        .configure_from_args()
        .final_summary();
}
