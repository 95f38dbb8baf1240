//! Benchmarks of the journal: the per-frame append (one `TrackUpdate` a frame), and
//! the shore's periodic count probe over 30 s of a 30 fps robot's entries.
//!
//! Append: the baseline writes the same JSON bytes to a plain file with no framing,
//! checksum or bookkeeping, so the ratio is what the journal itself costs.
//! Count: the baseline is reading the same range as pages (what the shore's
//! periodic backfill did before it probed), so the ratio is what the probe saves on
//! the edge's CPU, beside the link bytes it saves.

use std::io::Write;

use criterion::{Criterion, criterion_group, criterion_main};
use seatrack_common::keys::RobotId;
use seatrack_common::wire::{
    JournalCountQuery, JournalQuery, JournalRecord, TrackUpdate, examples,
};
use seatrack_edge::link::journal::{Journal, JournalCaps};

fn track_update() -> TrackUpdate {
    examples::decoded("TrackUpdate")
}

fn bench_journal(c: &mut Criterion) {
    let update = track_update();
    let dir = tempfile::tempdir().expect("temp dir");
    let mut group = c.benchmark_group("journal_append");

    let mut plain = std::fs::File::create(dir.path().join("plain.json")).expect("plain file");
    group.bench_function("plain_file_write_baseline", |b| {
        b.iter(|| {
            let bytes = serde_json::to_vec(&update).expect("serialise");
            plain.write_all(&bytes).expect("write");
        })
    });

    let mut journal =
        Journal::open(dir.path().join("journal"), JournalCaps::default()).expect("journal");
    group.bench_function("journal_append", |b| {
        b.iter(|| {
            let mut record = update.clone();
            record.seq = journal.next_seq();
            journal
                .append(0, JournalRecord::Track(record))
                .expect("append")
        })
    });
    group.finish();
}

/// 30 s of a robot at 30 fps.
const PROBED_ENTRIES: u64 = 900;

fn bench_count(c: &mut Criterion) {
    let update = track_update();
    let robot_id = RobotId::new(update.robot_id.as_str()).expect("robot id");
    let dir = tempfile::tempdir().expect("temp dir");
    let mut journal =
        Journal::open(dir.path().join("journal"), JournalCaps::default()).expect("journal");
    let since = journal.next_seq();
    for _ in 0..PROBED_ENTRIES {
        let mut record = update.clone();
        record.seq = journal.next_seq();
        journal
            .append(0, JournalRecord::Track(record))
            .expect("append");
    }
    let until = journal.next_seq();
    let mut group = c.benchmark_group("journal_probe_900_entries");
    group.bench_function("page_read_baseline", |b| {
        b.iter(|| {
            let mut next = Some(since);
            let mut read = 0;
            while let Some(from) = next {
                let page = journal
                    .page(
                        &robot_id,
                        JournalQuery {
                            since: from,
                            limit: 200,
                        },
                    )
                    .expect("page");
                read += page.entries.len();
                next = page.next_since;
            }
            assert_eq!(read as u64, PROBED_ENTRIES);
        })
    });
    group.bench_function("count", |b| {
        b.iter(|| {
            let count = journal
                .count(
                    &robot_id,
                    JournalCountQuery {
                        since,
                        until: Some(until),
                    },
                )
                .expect("count");
            assert_eq!(count.tracks, PROBED_ENTRIES);
        })
    });
    group.finish();
}

criterion_group!(benches, bench_journal, bench_count);
criterion_main!(benches);
