//! Benchmark of the per-frame wire work: encoding and decoding a `TrackUpdate`.
//!
//! The baseline is plain serde_json on the same message, so the ratio shows what the
//! schema-version envelope and check cost on top of JSON itself.

use criterion::{Criterion, criterion_group, criterion_main};
use seatrack_common::wire::{self, TrackUpdate, examples};
use std::hint::black_box;

fn track_update() -> TrackUpdate {
    examples::decoded("TrackUpdate")
}

fn bench_wire(c: &mut Criterion) {
    let update = track_update();
    let bytes = wire::encode(&update);
    let mut group = c.benchmark_group("track_update");
    group.bench_function("encode/serde_json_baseline", |b| {
        b.iter(|| serde_json::to_vec(black_box(&update)))
    });
    group.bench_function("encode/wire", |b| {
        b.iter(|| wire::encode(black_box(&update)))
    });
    group.bench_function("decode/serde_json_baseline", |b| {
        b.iter(|| serde_json::from_slice::<TrackUpdate>(black_box(&bytes)))
    });
    group.bench_function("decode/wire", |b| {
        b.iter(|| wire::decode::<TrackUpdate>(black_box(&bytes)))
    });
    group.finish();
}

criterion_group!(benches, bench_wire);
criterion_main!(benches);
