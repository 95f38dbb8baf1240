//! Tests of the simulated MCU: the watchdog on tokio's paused clock, acks and nacks,
//! the float switch and both modes' kinematics.

use std::time::Duration;

use tokio::time::{Instant, timeout};
use tokio_util::sync::CancellationToken;

use super::*;
use crate::robot::mcu::{
    self, Decoded, Decoder, Drive, Faults, Frame, Message, MessageType, Mode, NackReason,
};
use crate::robot::transport::{StreamTransport, Transport, channel_pair};

const LIMIT: Duration = Duration::from_secs(10);

/// The Pi's end of a link to a simulator, speaking raw frames.
struct Pi {
    transport: StreamTransport<tokio::io::DuplexStream>,
    decoder: Decoder,
    seq: u16,
}

impl Pi {
    async fn send(&mut self, message: Message) -> u16 {
        let seq = self.seq;
        self.seq = self.seq.wrapping_add(1);
        let wire = mcu::encode_to_vec(seq, &message);
        timeout(LIMIT, self.transport.send(&wire))
            .await
            .expect("send in time")
            .expect("send");
        seq
    }

    /// The next frame from the simulator that `pick` accepts (others are skipped).
    async fn next_matching(&mut self, pick: impl Fn(&Frame) -> bool) -> Frame {
        let mut buf = [0u8; 256];
        timeout(LIMIT, async {
            loop {
                match self.decoder.next_frame() {
                    Decoded::Frame(frame) if pick(&frame) => return frame,
                    Decoded::Frame(_) => continue,
                    Decoded::Bad(error) => panic!("simulator sent a bad frame: {error}"),
                    Decoded::Incomplete => {
                        let n = self
                            .transport
                            .recv(&mut buf)
                            .await
                            .expect("recv from the simulator");
                        self.decoder.push(&buf[..n]);
                    }
                }
            }
        })
        .await
        .expect("a matching frame in time")
    }

    async fn reply_to(&mut self, seq: u16) -> Message {
        self.next_matching(|f| match f.message {
            Message::Ack { seq: s, .. } | Message::Nack { seq: s, .. } => s == seq,
            _ => false,
        })
        .await
        .message
    }
}

fn start(config: SimConfig) -> (Pi, SimHandle, CancellationToken) {
    let (pi, mcu_end) = channel_pair("sim-test");
    let cancel = CancellationToken::new();
    let sim = spawn(Some(Box::new(mcu_end)), config, cancel.clone());
    (
        Pi {
            transport: pi,
            decoder: Decoder::new(),
            seq: 0,
        },
        sim,
        cancel,
    )
}

fn forward(speed: f32) -> Message {
    Message::Drive(Drive {
        yaw_rate: 0.0,
        forward_speed: speed,
        max_yaw_rate_dps: 90.0,
        max_speed_mps: 1.0,
    })
}

#[tokio::test(start_paused = true)]
async fn watchdog_stops_the_robot_500_ms_after_the_last_valid_frame() {
    let (mut pi, sim, cancel) = start(SimConfig::default());
    let seq = pi.send(Message::SetMode(Mode::Land)).await;
    assert_eq!(
        pi.reply_to(seq).await,
        Message::Ack {
            seq,
            message_type: MessageType::SetMode as u8
        }
    );
    pi.send(forward(1.0)).await;
    let last_sent = Instant::now();
    // Line noise does not feed the watchdog.
    timeout(LIMIT, pi.transport.send(&[0x13, 0x37, 0x00]))
        .await
        .expect("in time")
        .expect("noise sent");

    let mut state = sim.watch();
    let moving = timeout(
        LIMIT,
        state.wait_for(|s| s.telemetry.forward_speed_mps > 0.1),
    )
    .await
    .expect("moves in time");
    assert!(
        moving.expect("sim running").watchdog_fired_at.is_none(),
        "watchdog fired while driving"
    );
    let stopped = timeout(LIMIT, state.wait_for(|s| s.watchdog_fired_at.is_some()))
        .await
        .expect("watchdog fires in time")
        .expect("sim running")
        .clone();

    let fired_at = stopped.watchdog_fired_at.expect("fired");
    let last_valid = stopped
        .last_valid_frame_at
        .expect("a valid frame was received");
    let silence = fired_at - last_valid;
    assert!(
        (Duration::from_millis(450)..=Duration::from_millis(550)).contains(&silence),
        "watchdog fired after {silence:?} of silence"
    );
    assert!(
        fired_at - last_sent <= Duration::from_millis(550),
        "{:?}",
        fired_at - last_sent
    );
    assert_eq!(stopped.telemetry.mode_in_force, Mode::Idle);
    assert_eq!(stopped.telemetry.forward_speed_mps, 0.0);
    assert_eq!(stopped.drive.forward_speed, 0.0);
    assert!(stopped.telemetry.watchdog_stopped);
    assert_eq!(stopped.telemetry.watchdog_trips, 1);
    assert_eq!(stopped.counters.bad_frames, 1);

    // The MCU reports it did.
    let report = pi
        .next_matching(|f| matches!(f.message, Message::Telemetry(t) if t.watchdog_stopped))
        .await;
    let Message::Telemetry(telemetry) = report.message else {
        unreachable!("matched telemetry")
    };
    assert_eq!(telemetry.mode_in_force, Mode::Idle);

    // A new SetMode is acked and clears the report.
    let seq = pi.send(Message::SetMode(Mode::Land)).await;
    assert!(matches!(pi.reply_to(seq).await, Message::Ack { .. }));
    let cleared = timeout(LIMIT, state.wait_for(|s| !s.telemetry.watchdog_stopped))
        .await
        .expect("cleared in time");
    assert_eq!(
        cleared.expect("sim running").telemetry.mode_in_force,
        Mode::Land
    );
    cancel.cancel();
}

#[tokio::test(start_paused = true)]
async fn heartbeats_keep_the_watchdog_from_firing() {
    let (mut pi, sim, cancel) = start(SimConfig::default());
    let seq = pi.send(Message::SetMode(Mode::Land)).await;
    pi.reply_to(seq).await;
    pi.send(forward(0.5)).await;
    let until = Instant::now() + Duration::from_secs(3);
    let mut beats = 0u32;
    while Instant::now() < until {
        tokio::time::sleep(Duration::from_millis(100)).await; // the Pi's 10 Hz heartbeat period (virtual time)
        pi.send(Message::Heartbeat { uptime_ms: beats }).await;
        pi.next_matching(|f| matches!(f.message, Message::Heartbeat { .. }))
            .await;
        beats += 1;
    }
    let snapshot = sim.snapshot();
    assert!(snapshot.watchdog_fired_at.is_none());
    assert!(snapshot.pose.y_m > 0.3, "moved north: {:?}", snapshot.pose);
    assert!(
        snapshot.counters.heartbeats >= 29,
        "{:?}",
        snapshot.counters
    );
    cancel.cancel();
}

#[tokio::test(start_paused = true)]
async fn mode_change_is_acked_and_refused_with_a_reason_when_a_fault_blocks_it() {
    let (mut pi, sim, cancel) = start(SimConfig::default());
    let seq = pi.send(Message::SetMode(Mode::Water)).await;
    assert_eq!(
        pi.reply_to(seq).await,
        Message::Ack {
            seq,
            message_type: MessageType::SetMode as u8
        }
    );
    let telemetry = pi
        .next_matching(|f| matches!(f.message, Message::Telemetry(_)))
        .await;
    assert!(matches!(telemetry.message, Message::Telemetry(t) if t.mode_in_force == Mode::Water));

    sim.set_faults(Faults(Faults::JET_3)).await;
    let seq = pi.send(Message::SetMode(Mode::Idle)).await;
    pi.reply_to(seq).await;
    let seq = pi.send(Message::SetMode(Mode::Water)).await;
    assert_eq!(
        pi.reply_to(seq).await,
        Message::Nack {
            seq,
            message_type: MessageType::SetMode as u8,
            reason: NackReason::Refused
        }
    );
    // A drive out of range is refused too, naming its sequence number.
    let bad = Drive {
        yaw_rate: 0.0,
        forward_speed: 0.0,
        max_yaw_rate_dps: -1.0,
        max_speed_mps: 1.0,
    };
    let mut raw = Vec::new();
    mcu::encode(pi.seq, &Message::Drive(bad), &mut raw);
    let seq = pi.seq;
    pi.seq += 1;
    timeout(LIMIT, pi.transport.send(&raw))
        .await
        .expect("in time")
        .expect("sent");
    assert!(matches!(
        pi.reply_to(seq).await,
        Message::Nack {
            reason: NackReason::OutOfRange,
            ..
        }
    ));
    cancel.cancel();
}

#[tokio::test(start_paused = true)]
async fn stop_is_acked_latches_and_zeroes_the_drive() {
    let (mut pi, sim, cancel) = start(SimConfig::default());
    let seq = pi.send(Message::SetMode(Mode::Land)).await;
    pi.reply_to(seq).await;
    pi.send(forward(1.0)).await;
    let seq = pi.send(Message::Stop).await;
    assert_eq!(
        pi.reply_to(seq).await,
        Message::Ack {
            seq,
            message_type: MessageType::Stop as u8
        }
    );
    pi.send(forward(1.0)).await; // ignored until the next SetMode
    let telemetry = pi
        .next_matching(|f| matches!(f.message, Message::Telemetry(_)))
        .await;
    let Message::Telemetry(t) = telemetry.message else {
        unreachable!("matched telemetry")
    };
    assert!(t.stop_latched);
    assert_eq!(t.mode_in_force, Mode::Idle);
    assert_eq!(sim.snapshot().telemetry.forward_speed_mps, 0.0);
    cancel.cancel();
}

/// Drives the core straight north from land into water: the float switch flips at the
/// shoreline, and the jets go faster ahead but turn slower than the gait.
#[test]
fn float_switch_and_both_modes_kinematics() {
    let config = SimConfig::default();
    let mut sim = SimMcu::new(config.clone());
    let mut t = Duration::ZERO;
    let mut seq = 0u16;
    let mut feed = |sim: &mut SimMcu, message: Message, t: Duration| {
        let wire = mcu::encode_to_vec(seq, &message);
        seq = seq.wrapping_add(1);
        let mut out = Vec::new();
        sim.receive(&wire, t, &mut out);
    };
    // Heartbeats at 10 Hz for `span`, as the Pi sends them.
    let run_for = |sim: &mut SimMcu,
                   t: &mut Duration,
                   span: Duration,
                   feed: &mut dyn FnMut(&mut SimMcu, Message, Duration)| {
        let end = *t + span;
        while *t < end {
            *t += Duration::from_millis(100);
            feed(sim, Message::Heartbeat { uptime_ms: 0 }, *t);
        }
    };
    let drive = |yaw_rate: f32, forward_speed: f32| {
        Message::Drive(Drive {
            yaw_rate,
            forward_speed,
            max_yaw_rate_dps: 1000.0,
            max_speed_mps: 10.0,
        })
    };
    feed(&mut sim, Message::SetMode(Mode::Land), t);
    feed(&mut sim, drive(1.0, 0.0), t);
    run_for(&mut sim, &mut t, Duration::from_secs(2), &mut feed);
    let land_yaw = sim.telemetry().yaw_rate_dps;
    assert!(
        (land_yaw - config.land.max_yaw_rate_dps).abs() < 0.5,
        "land yaw {land_yaw}"
    );
    sim.set_pose(Pose {
        x_m: 0.0,
        y_m: 0.0,
        heading_rad: 0.0,
    });
    feed(&mut sim, drive(0.0, 1.0), t);
    assert!(!sim.in_water());
    let mut crossed = false;
    let mut land_speed = 0.0;
    while !crossed && t < Duration::from_secs(60) {
        land_speed = sim.telemetry().forward_speed_mps;
        run_for(&mut sim, &mut t, Duration::from_millis(100), &mut feed);
        crossed = sim.in_water();
    }
    assert!(crossed, "reached the water: {:?}", sim.pose());
    assert!(sim.telemetry().in_water);
    assert!(
        (land_speed - config.land.max_speed_mps).abs() < 0.01,
        "land speed {land_speed}"
    );
    feed(&mut sim, Message::SetMode(Mode::Water), t);
    run_for(&mut sim, &mut t, Duration::from_secs(3), &mut feed);
    let water_speed = sim.telemetry().forward_speed_mps;
    assert!(
        (water_speed - config.water.max_speed_mps).abs() < 0.02,
        "water speed {water_speed}"
    );
    feed(&mut sim, drive(-1.0, 0.0), t);
    run_for(&mut sim, &mut t, Duration::from_secs(3), &mut feed);
    let water_yaw = sim.telemetry().yaw_rate_dps;
    assert!(
        (water_yaw + config.water.max_yaw_rate_dps).abs() < 0.5,
        "water yaw {water_yaw}"
    );
    assert!(sim.pose().y_m > config.shoreline_y_m);
    // Time only: the watchdog stops everything 500 ms after the last frame.
    let mut out = Vec::new();
    sim.advance(t + Duration::from_secs(1), &mut out);
    assert_eq!(sim.watchdog_fired_at(), Some(t + DEFAULT_WATCHDOG));
    assert_eq!(sim.mode(), Mode::Idle);
    assert!(
        !out.is_empty(),
        "the watchdog stop is reported in telemetry"
    );
}

// ---------------------------------------------------------------------------
// The spec's settled details (docs/mcu-protocol.md), one test each

impl Pi {
    async fn send_raw(&mut self, raw_hex: &str) {
        let raw: Vec<u8> = raw_hex
            .split_whitespace()
            .map(|b| u8::from_str_radix(b, 16).expect("hex"))
            .collect();
        let mut wire = Vec::new();
        mcu::cobs_encode(&raw, &mut wire);
        wire.push(mcu::DELIMITER);
        timeout(LIMIT, self.transport.send(&wire))
            .await
            .expect("send in time")
            .expect("send");
    }

    async fn telemetry(&mut self) -> Telemetry {
        let frame = self
            .next_matching(|f| matches!(f.message, Message::Telemetry(_)))
            .await;
        let Message::Telemetry(t) = frame.message else {
            unreachable!("matched telemetry")
        };
        t
    }
}

#[tokio::test(start_paused = true)]
async fn spec_nacked_frames_are_not_receive_errors_and_mcu_types_are_unknown() {
    let (mut pi, _sim, cancel) = start(SimConfig::default());
    // The Stop with a 1-byte payload: Nacked bad_length, rx_errors unchanged.
    pi.send_raw("01 04 08 01 01 01 55 53").await;
    assert_eq!(
        pi.reply_to(0x0108).await,
        Message::Nack {
            seq: 0x0108,
            message_type: MessageType::Stop as u8,
            reason: NackReason::BadLength
        }
    );
    // The Ack with 2 bytes: a type only the MCU sends, so unknown_type.
    pi.send_raw("01 05 06 01 02 01 02 8c cc").await;
    assert_eq!(
        pi.reply_to(0x0106).await,
        Message::Nack {
            seq: 0x0106,
            message_type: MessageType::Ack as u8,
            reason: NackReason::UnknownType
        }
    );
    assert_eq!(
        pi.telemetry().await.rx_errors,
        0,
        "nacked frames are intact"
    );
    // Line noise is a receive error.
    timeout(LIMIT, pi.transport.send(&[0x13, 0x37, 0x00]))
        .await
        .expect("in time")
        .expect("noise sent");
    let rx_errors = loop {
        let t = pi.telemetry().await;
        if t.rx_errors > 0 {
            break t.rx_errors;
        }
    };
    assert_eq!(rx_errors, 1);
    cancel.cancel();
}

#[tokio::test(start_paused = true)]
async fn spec_boot_state_and_sequence_numbers() {
    let (mut pi, sim, cancel) = start(SimConfig::default());
    // The MCU's first frame: seq 0, mode idle, no flags, nothing counted.
    let first = pi.next_matching(|_| true).await;
    assert_eq!(first.seq, 0);
    let Message::Telemetry(t) = first.message else {
        panic!("the first frame is the first telemetry: {first:?}")
    };
    assert_eq!(t.mode_in_force, Mode::Idle);
    assert!(!t.in_water && !t.watchdog_stopped && !t.stop_latched);
    assert_eq!((t.watchdog_trips, t.rx_errors, t.uptime_ms), (0, 0, 0));
    // A second of no frames from the Pi (virtual time): the unarmed watchdog stays quiet.
    tokio::time::sleep(Duration::from_secs(1)).await;
    assert_eq!(
        sim.snapshot().watchdog_fired_at,
        None,
        "the watchdog is unarmed until a valid frame"
    );
    // A duplicate (the same frame twice, same seq) is handled again: two acks.
    let wire = mcu::encode_to_vec(40, &Message::SetMode(Mode::Land));
    for _ in 0..2 {
        timeout(LIMIT, pi.transport.send(&wire))
            .await
            .expect("in time")
            .expect("sent");
        assert_eq!(
            pi.reply_to(40).await,
            Message::Ack {
                seq: 40,
                message_type: MessageType::SetMode as u8
            }
        );
    }
    assert_eq!(sim.snapshot().counters.acks_sent, 2);
    cancel.cancel();
}

#[tokio::test(start_paused = true)]
async fn spec_a_drive_sent_during_a_latched_stop_never_takes_effect() {
    let (mut pi, sim, cancel) = start(SimConfig::default());
    let seq = pi.send(Message::SetMode(Mode::Land)).await;
    pi.reply_to(seq).await;
    pi.send(forward(1.0)).await;
    let seq = pi.send(Message::Stop).await;
    pi.reply_to(seq).await;
    pi.send(forward(1.0)).await; // during the latched stop: discarded
    let seq = pi.send(Message::SetMode(Mode::Land)).await; // re-arm
    assert!(matches!(pi.reply_to(seq).await, Message::Ack { .. }));
    let t = pi.telemetry().await;
    assert_eq!(t.mode_in_force, Mode::Land);
    assert!(!t.stop_latched);
    assert_eq!(t.forward_speed_mps, 0.0, "still until the next drive");
    let snapshot = sim.snapshot();
    assert_eq!(snapshot.drive.forward_speed, 0.0);
    assert_eq!(snapshot.counters.drives_discarded, 1);
    // The next drive moves it.
    pi.send(forward(0.5)).await;
    let t = loop {
        let t = pi.telemetry().await;
        if t.forward_speed_mps > 0.0 {
            break t;
        }
    };
    assert_eq!(
        t.forward_speed_mps,
        0.5 * SimConfig::default().land.max_speed_mps
    );
    cancel.cancel();
}

#[tokio::test(start_paused = true)]
async fn spec_the_watchdog_trips_again_after_a_new_silence_while_stopped() {
    let (mut pi, sim, cancel) = start(SimConfig::default());
    let seq = pi.send(Message::SetMode(Mode::Land)).await;
    pi.reply_to(seq).await;
    let mut state = sim.watch();
    timeout(LIMIT, state.wait_for(|s| s.telemetry.watchdog_trips == 1))
        .await
        .expect("first trip in time")
        .expect("sim running");
    // Heartbeats (no SetMode): still stopped, the watchdog armed again.
    for beat in 0..3 {
        pi.send(Message::Heartbeat { uptime_ms: beat }).await;
        pi.next_matching(|f| matches!(f.message, Message::Heartbeat { .. }))
            .await;
    }
    let retripped = timeout(LIMIT, state.wait_for(|s| s.telemetry.watchdog_trips == 2))
        .await
        .expect("second trip in time")
        .expect("sim running")
        .clone();
    assert!(retripped.telemetry.watchdog_stopped);
    assert_eq!(retripped.telemetry.mode_in_force, Mode::Idle);
    let report = pi
        .next_matching(|f| matches!(f.message, Message::Telemetry(t) if t.watchdog_trips == 2))
        .await;
    assert!(matches!(report.message, Message::Telemetry(t) if t.watchdog_stopped));
    cancel.cancel();
}

#[tokio::test(start_paused = true)]
async fn spec_telemetry_reports_the_commanded_rates_not_the_motion() {
    let (mut pi, sim, cancel) = start(SimConfig::default());
    let seq = pi.send(Message::SetMode(Mode::Land)).await;
    pi.reply_to(seq).await;
    pi.send(Message::Drive(Drive {
        yaw_rate: 0.5,
        forward_speed: 1.0,
        max_yaw_rate_dps: 90.0,
        max_speed_mps: 1.0,
    }))
    .await;
    let land = SimConfig::default().land;
    let t = loop {
        let t = pi.telemetry().await;
        if t.forward_speed_mps != 0.0 {
            break t;
        }
    };
    assert_eq!(t.yaw_rate_dps, 0.5 * land.max_yaw_rate_dps);
    assert_eq!(t.forward_speed_mps, land.max_speed_mps);
    let mut state = sim.watch();
    timeout(
        LIMIT,
        state.wait_for(|s| s.actual_speed_mps > 0.9 * land.max_speed_mps),
    )
    .await
    .expect("up to speed")
    .expect("sim running");
    // SetMode idle while moving: the command is zero at once; the robot slows down.
    let seq = pi.send(Message::SetMode(Mode::Idle)).await;
    pi.reply_to(seq).await;
    let t = pi.telemetry().await;
    assert_eq!(t.mode_in_force, Mode::Idle);
    assert_eq!((t.yaw_rate_dps, t.forward_speed_mps), (0.0, 0.0));
    let snapshot = sim.snapshot();
    assert!(
        snapshot.actual_speed_mps > 0.0,
        "the motion lags the command: {snapshot:?}"
    );
    cancel.cancel();
}

// ---------------------------------------------------------------------------
// Fault injection

#[tokio::test(start_paused = true)]
async fn injected_faults_silence_reboot_refusal_and_flags() {
    let (mut pi, sim, cancel) = start(SimConfig::default());
    let seq = pi.send(Message::SetMode(Mode::Land)).await;
    pi.reply_to(seq).await;
    pi.telemetry().await;

    // Silent: nothing at all comes, though heartbeats keep the MCU's watchdog fed.
    sim.inject(Fault::Silent, true).await;
    let mut state = sim.watch();
    timeout(LIMIT, state.wait_for(|s| s.silent))
        .await
        .expect("silent in time")
        .expect("sim running");
    let mut buf = [0u8; 256];
    let heard = async {
        let mut heard = 0usize;
        let until = Instant::now() + Duration::from_secs(1);
        while Instant::now() < until {
            pi.send(Message::Heartbeat { uptime_ms: 0 }).await;
            // Virtual time: 100 ms of nothing from the MCU, or bytes from it.
            if let Ok(Ok(n)) =
                timeout(Duration::from_millis(100), pi.transport.recv(&mut buf)).await
            {
                heard += n;
            }
        }
        heard
    }
    .await;
    assert_eq!(heard, 0, "a silent mcu sends nothing");
    assert!(sim.snapshot().silent);
    assert_eq!(
        sim.snapshot().telemetry.mode_in_force,
        Mode::Land,
        "it still obeys"
    );
    sim.inject(Fault::Silent, false).await;
    pi.telemetry().await;

    // Reboot: boot state, uptime and seq from zero (the MCU had been up for seconds).
    assert!(pi.telemetry().await.uptime_ms > 1000);
    sim.inject(Fault::Reboot, true).await;
    let after = pi
        .next_matching(|f| matches!(f.message, Message::Telemetry(t) if t.uptime_ms <= 100))
        .await;
    assert_eq!(after.seq, 0, "a rebooted mcu numbers its frames from 0");
    assert!(matches!(after.message, Message::Telemetry(t) if t.mode_in_force == Mode::Idle));
    assert_eq!(sim.snapshot().counters.reboots, 1);

    // Refuse a mode; report a fault flag (which refuses water too).
    sim.inject(Fault::Refuse(Mode::Land), true).await;
    let seq = pi.send(Message::SetMode(Mode::Land)).await;
    assert!(matches!(
        pi.reply_to(seq).await,
        Message::Nack {
            reason: NackReason::Refused,
            ..
        }
    ));
    sim.inject(Fault::Refuse(Mode::Land), false).await;
    let seq = pi.send(Message::SetMode(Mode::Land)).await;
    assert!(matches!(pi.reply_to(seq).await, Message::Ack { .. }));
    sim.inject(Fault::Flag(Faults(Faults::JET_2)), true).await;
    let t = loop {
        let t = pi.telemetry().await;
        if t.faults.0 != 0 {
            break t;
        }
    };
    assert_eq!(t.faults.names(), vec!["jet_2".to_owned()]);
    let seq = pi.send(Message::SetMode(Mode::Water)).await;
    assert!(matches!(
        pi.reply_to(seq).await,
        Message::Nack {
            reason: NackReason::Refused,
            ..
        }
    ));
    cancel.cancel();
}

#[test]
fn a_fault_schedule_applies_in_virtual_time() {
    let config = SimConfig {
        schedule: vec![
            "silent@1s+2s".parse().expect("silent"),
            "reboot@4s".parse().expect("reboot"),
        ],
        ..SimConfig::default()
    };
    let mut sim = SimMcu::new(config);
    let mut out = Vec::new();
    sim.advance(Duration::from_millis(999), &mut out);
    assert!(!sim.silent());
    sim.advance(Duration::from_millis(1000), &mut out);
    assert!(sim.silent());
    out.clear();
    sim.send_telemetry(&mut out);
    assert!(out.is_empty(), "nothing sent while silent");
    sim.advance(Duration::from_secs(3), &mut out);
    assert!(!sim.silent());
    sim.advance(Duration::from_millis(4500), &mut out);
    assert_eq!(sim.counters().reboots, 1);
    assert_eq!(sim.uptime_ms(), 500);
}

#[test]
fn fault_specs_parse_or_say_why_not() {
    let cases: Vec<(&str, Option<ScheduledFault>)> = vec![
        (
            "silent@5s+8s",
            Some(ScheduledFault {
                fault: Fault::Silent,
                at: Duration::from_secs(5),
                lasting: Some(Duration::from_secs(8)),
            }),
        ),
        (
            "reboot@1.5s",
            Some(ScheduledFault {
                fault: Fault::Reboot,
                at: Duration::from_millis(1500),
                lasting: None,
            }),
        ),
        (
            "refuse=water+300ms",
            Some(ScheduledFault {
                fault: Fault::Refuse(Mode::Water),
                at: Duration::ZERO,
                lasting: Some(Duration::from_millis(300)),
            }),
        ),
        (
            "flag=jet_2,undervoltage@10",
            Some(ScheduledFault {
                fault: Fault::Flag(Faults(Faults::JET_2 | Faults::UNDERVOLTAGE)),
                at: Duration::from_secs(10),
                lasting: None,
            }),
        ),
        ("", None),
        ("hang", None),
        ("silent=1", None),
        ("refuse", None),
        ("refuse=air", None),
        ("flag=jet_9", None),
        ("reboot@2s+1s", None),
        ("silent@-1s", None),
        ("silent@soon", None),
        ("silent@1e99s", None),
    ];
    for (spec, expected) in cases {
        let parsed = spec.parse::<ScheduledFault>();
        match expected {
            Some(fault) => assert_eq!(parsed, Ok(fault), "{spec}"),
            None => {
                let error = parsed.expect_err(spec);
                let message = error.to_string();
                assert!(
                    message.starts_with("bad fault") && message.contains("expected KIND"),
                    "{spec}: {message}"
                );
            }
        }
    }
}
