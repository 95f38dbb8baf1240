//! Fleet-log insert throughput on SQLite and on PostgreSQL: batched multi-row
//! transactions (what the shore's writer does) against the row-at-a-time baseline,
//! and PostgreSQL against SQLite, in the same run; and what telling a duplicate from
//! a conflict costs on a batch that is all stored already.
//!
//! PostgreSQL is the throwaway cluster of `seatrack_shore::testing` (Debian's
//! `postgres` on a free loopback port, fsync off; or the server named by
//! `SEATRACK_TEST_POSTGRES_URL`); without one the PostgreSQL half is skipped with
//! the fixture's message.
//!
//! `cargo bench -p seatrack-shore --bench store -- --warm-up-time 1 --measurement-time 3`

use std::sync::atomic::{AtomicU64, Ordering};

use criterion::{BatchSize, Criterion, Throughput};
use seatrack_common::keys::RobotId;
use seatrack_shore::store::{Store, TrackRow, TrackSource};
use seatrack_shore::testing;
use sqlx::Connection;

fn rows(next_seq: &AtomicU64, robots: &[RobotId], count: u64) -> Vec<TrackRow> {
    let start = next_seq.fetch_add(count, Ordering::Relaxed);
    (start..start + count)
        .map(|seq| {
            let robot_id = &robots[(seq % robots.len() as u64) as usize];
            TrackRow::from_update(
                &testing::track_update(robot_id, seq, &[0, 1, 2]),
                0,
                TrackSource::Live,
            )
            .expect("row")
        })
        .collect()
}

/// The fleet logs under test: SQLite in a temp dir, and PostgreSQL when there is one.
struct Backends {
    runtime: tokio::runtime::Runtime,
    _dir: tempfile::TempDir,
    sqlite: Store,
    postgres: Option<(Store, String)>,
}

impl Backends {
    fn open() -> Backends {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let sqlite = runtime.block_on(Store::open_sqlite_in(dir.path())).unwrap();
        let postgres = match testing::postgres_server() {
            Ok(_) => {
                let url = runtime.block_on(testing::fresh_postgres_database());
                let store = runtime.block_on(Store::open(&url)).unwrap();
                Some((store, url))
            }
            Err(message) => {
                println!("PostgreSQL skipped: {message}");
                None
            }
        };
        Backends {
            runtime,
            _dir: dir,
            sqlite,
            postgres,
        }
    }

    fn each(&self) -> Vec<(&'static str, &Store, Option<&str>)> {
        let mut all = vec![("sqlite", &self.sqlite, None)];
        if let Some((store, url)) = &self.postgres {
            all.push(("postgres", store, Some(url.as_str())));
        }
        all
    }
}

fn robots() -> Vec<RobotId> {
    (0..50)
        .map(|i| RobotId::new(format!("robot-{i:02}")).unwrap())
        .collect()
}

const BATCH: u64 = 2000;
const SINGLE: u64 = 100;

fn inserts(c: &mut Criterion, backends: &Backends) {
    let robots = robots();
    let next_seq = AtomicU64::new(1_000_000_000);
    for (name, store, _) in backends.each() {
        let mut group = c.benchmark_group(format!("fleet_log_{name}"));
        group.throughput(Throughput::Elements(BATCH));
        group.bench_function("batched_2000_rows", |b| {
            b.iter_batched(
                || rows(&next_seq, &robots, BATCH),
                |batch| {
                    backends
                        .runtime
                        .block_on(store.insert_tracks(&batch))
                        .unwrap()
                },
                BatchSize::LargeInput,
            )
        });
        group.throughput(Throughput::Elements(SINGLE));
        group.bench_function("row_at_a_time_baseline", |b| {
            b.iter_batched(
                || rows(&next_seq, &robots, SINGLE),
                |batch| {
                    backends
                        .runtime
                        .block_on(store.insert_tracks_row_by_row(&batch))
                        .unwrap()
                },
                BatchSize::LargeInput,
            )
        });
        group.finish();
    }
}

/// A batch whose rows are all stored already (backfill re-reading what live ingest
/// stored): the insert alone, against what `TrackLog` does with it (the insert, then
/// the comparison with the stored rows that tells a duplicate from a conflict).
fn overlap(c: &mut Criterion, backends: &Backends) {
    let robots = robots();
    let next_seq = AtomicU64::new(2_000_000_000);
    for (name, store, _) in backends.each() {
        let stored = rows(&next_seq, &robots, BATCH);
        backends
            .runtime
            .block_on(store.insert_tracks(&stored))
            .unwrap();
        let mut group = c.benchmark_group(format!("fleet_log_{name}_overlap"));
        group.throughput(Throughput::Elements(BATCH));
        group.bench_function("insert_only_baseline", |b| {
            b.iter(|| {
                backends
                    .runtime
                    .block_on(store.insert_tracks(&stored))
                    .unwrap()
            })
        });
        group.bench_function("insert_and_conflict_check", |b| {
            b.iter(|| {
                backends.runtime.block_on(async {
                    let inserted = store.insert_tracks(&stored).await.unwrap();
                    let conflicts = store.conflicting_tracks(&stored).await.unwrap();
                    (inserted, conflicts.len())
                })
            })
        });
        group.finish();
    }
}

/// CPU seconds so far of the PostgreSQL backends serving the bench's database (the
/// server's other processes, such as the WAL writer, are not counted).
async fn postgres_backends_cpu_seconds(url: &str) -> f64 {
    let mut conn = sqlx::AnyConnection::connect(url).await.unwrap();
    let pids: Vec<(String,)> = sqlx::query_as(
        "SELECT CAST(pid AS TEXT) FROM pg_stat_activity WHERE datname = current_database() AND pid <> pg_backend_pid()",
    )
    .fetch_all(&mut conn)
    .await
    .unwrap();
    let _ = conn.close().await;
    pids.iter()
        .map(|(pid,)| testing::process_cpu_seconds(pid))
        .sum()
}

/// Rows per wall second and per CPU-second (this process: SQLite runs inside it;
/// plus, for PostgreSQL, its backends' CPU) for both ways and both databases, one
/// fixed run each.
fn cpu_report(backends: &Backends) {
    let robots = robots();
    let next_seq = AtomicU64::new(1);
    let mut batched_wall = Vec::new();
    for (name, store, url) in backends.each() {
        let server_cpu = || match url {
            Some(url) => backends
                .runtime
                .block_on(postgres_backends_cpu_seconds(url)),
            None => 0.0,
        };
        let measure = |way: &str, total: u64, chunk: u64, batched: bool| -> (f64, f64) {
            let batches: Vec<Vec<TrackRow>> = (0..total / chunk)
                .map(|_| rows(&next_seq, &robots, chunk))
                .collect();
            // Warm the pool's connections (and so their backends) first.
            backends
                .runtime
                .block_on(store.insert_tracks(&rows(&next_seq, &robots, 10)))
                .unwrap();
            let (cpu, server, wall) = (cpu_seconds(), server_cpu(), std::time::Instant::now());
            for batch in &batches {
                if batched {
                    backends
                        .runtime
                        .block_on(store.insert_tracks(batch))
                        .unwrap();
                } else {
                    backends
                        .runtime
                        .block_on(store.insert_tracks_row_by_row(batch))
                        .unwrap();
                }
            }
            let wall = wall.elapsed().as_secs_f64();
            let (cpu, server) = (cpu_seconds() - cpu, server_cpu() - server);
            let per_cpu = total as f64 / (cpu + server).max(0.01);
            println!(
                "{name} {way}: {total} rows, {:.0} rows/s wall, {:.0} rows per CPU-second (bench process {cpu:.2} s{})",
                total as f64 / wall,
                per_cpu,
                if url.is_some() {
                    format!(" + PostgreSQL backends {server:.2} s")
                } else {
                    String::new()
                },
            );
            (total as f64 / wall, per_cpu)
        };
        let (batched, batched_cpu) = measure("batched (2000-row transactions)", 60_000, 2000, true);
        let (_, single_cpu) = measure("row-at-a-time baseline", 6_000, 100, false);
        println!(
            "{name} ratio batched/baseline (CPU): x{:.1}",
            batched_cpu / single_cpu
        );
        batched_wall.push((name, batched, batched_cpu));
    }
    if let [(_, sqlite, sqlite_cpu), (_, postgres, postgres_cpu)] = batched_wall[..] {
        println!(
            "ratio postgres/sqlite, batched: x{:.2} rows/s wall, x{:.2} rows per CPU-second",
            postgres / sqlite,
            postgres_cpu / sqlite_cpu
        );
    }
}

/// This process's CPU time (user + system), seconds: unlike wall time it does not
/// count the time other processes on a shared machine take (SQLite runs on sqlx's
/// worker thread, inside this process).
fn cpu_seconds() -> f64 {
    testing::process_cpu_seconds("self")
}

fn main() {
    let backends = Backends::open();
    cpu_report(&backends);
    let mut criterion = Criterion::default().configure_from_args();
    inserts(&mut criterion, &backends);
    overlap(&mut criterion, &backends);
    criterion.final_summary();
}
