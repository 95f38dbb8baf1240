//! Benchmark of the per-frame journal append (one `TrackUpdate` a frame).
//!
//! The baseline writes the same JSON bytes to a plain file with no framing, checksum
//! or bookkeeping, so the ratio is what the journal itself costs.

use std::io::Write;

use criterion::{Criterion, criterion_group, criterion_main};
use seatrack_common::wire::{self, JournalRecord, TrackUpdate, examples};
use seatrack_edge::link::journal::{Journal, JournalCaps};

fn track_update() -> TrackUpdate {
    wire::decode(
        examples::get("TrackUpdate")
            .expect("documented example")
            .as_bytes(),
    )
    .expect("valid example")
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

criterion_group!(benches, bench_journal);
criterion_main!(benches);
