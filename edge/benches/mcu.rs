//! The command path Pi -> MCU frame on the wire: one controller step on a locked
//! track plus encoding the `Drive` frame (COBS + CRC), against a baseline in the same
//! run (copying the 16 payload bytes into a frame buffer, i.e. the least any encoder
//! must do). Also the MCU side: decoding that frame from a byte stream.
//!
//! `cargo bench -p seatrack-edge --bench mcu -- --warm-up-time 1 --measurement-time 3`

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use seatrack_common::wire::{BoxNorm, TrackState};
use seatrack_edge::robot::control::{ControlConfig, ControlInput, Controller, TrackObservation};
use seatrack_edge::robot::mcu::{self, Decoded, Decoder, Drive, Message};

fn command_path(c: &mut Criterion) {
    let mut group = c.benchmark_group("mcu_command_path");
    let drive = Drive {
        yaw_rate: 0.25,
        forward_speed: 0.5,
        max_yaw_rate_dps: 30.0,
        max_speed_mps: 0.8,
    };

    group.bench_function("baseline_copy_payload", |b| {
        let mut out = Vec::with_capacity(64);
        b.iter(|| {
            out.clear();
            let d = black_box(drive);
            for v in [
                d.yaw_rate,
                d.forward_speed,
                d.max_yaw_rate_dps,
                d.max_speed_mps,
            ] {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.push(0);
            black_box(out.len())
        })
    });

    group.bench_function("encode_drive_frame", |b| {
        let mut out = Vec::with_capacity(64);
        let mut seq = 0u16;
        b.iter(|| {
            out.clear();
            seq = seq.wrapping_add(1);
            mcu::encode(seq, &Message::Drive(black_box(drive)), &mut out);
            black_box(out.len())
        })
    });

    group.bench_function("controller_step_and_encode", |b| {
        let mut controller = Controller::new(ControlConfig::default());
        let mut out = Vec::with_capacity(64);
        let mut frame = 0u64;
        let mut seq = 0u16;
        b.iter(|| {
            frame += 1;
            let x = 0.45 + 0.1 * ((frame % 100) as f32 / 100.0);
            let input = ControlInput {
                now: Duration::from_millis(frame * 33),
                track: Some(TrackObservation {
                    state: TrackState::Locked,
                    bbox_norm: BoxNorm {
                        x,
                        y: 0.45,
                        width: 0.05,
                        height: 0.06,
                    },
                    depth_m: None,
                }),
                stop: false,
                in_water: Some(true),
            };
            let output = controller.step(black_box(input));
            out.clear();
            seq = seq.wrapping_add(1);
            mcu::encode(seq, &Message::Drive(output.drive), &mut out);
            black_box(out.len())
        })
    });

    group.bench_function("mcu_decode_drive_frame", |b| {
        let wire = mcu::encode_to_vec(7, &Message::Drive(drive));
        let mut decoder = Decoder::new();
        b.iter(|| {
            decoder.push(black_box(&wire));
            match decoder.next_frame() {
                Decoded::Frame(frame) => black_box(frame.seq),
                other => panic!("bench frame failed to decode: {other:?}"),
            }
        })
    });
    group.finish();
}

criterion_group!(benches, command_path);
criterion_main!(benches);
