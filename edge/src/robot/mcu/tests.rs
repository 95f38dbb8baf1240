//! Tests of the MCU codec: the spec's test vectors (one table, one checker), the
//! decoder's recovery from corruption, and proptests on arbitrary bytes.

use proptest::prelude::*;

use super::*;

fn hex(s: &str) -> Vec<u8> {
    s.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).expect("hex byte in a test vector"))
        .collect()
}

fn telemetry_vector() -> Telemetry {
    Telemetry {
        uptime_ms: 123_456,
        battery_mv: 11_100,
        in_water: true,
        watchdog_stopped: true,
        stop_latched: false,
        mode_in_force: Mode::Idle,
        faults: Faults(Faults::JET_2),
        yaw_rate_dps: 0.0,
        forward_speed_mps: 0.0,
        watchdog_trips: 1,
        rx_errors: 2,
    }
}

/// The test vectors of `docs/mcu-protocol.md` section "Test vectors", byte for byte:
/// (name, seq, message, decoded frame, bytes on the wire). They were computed
/// independently (Python `binascii.crc_hqx` and a separate COBS encoder).
fn vectors() -> Vec<(&'static str, u16, Message, &'static str, &'static str)> {
    vec![
        (
            "heartbeat",
            0,
            Message::Heartbeat { uptime_ms: 1000 },
            "01 01 00 00 04 e8 03 00 00 fd 65",
            "03 01 01 01 04 04 e8 03 01 03 fd 65 00",
        ),
        (
            "drive",
            1,
            Message::Drive(Drive {
                yaw_rate: 0.5,
                forward_speed: -0.25,
                max_yaw_rate_dps: 90.0,
                max_speed_mps: 0.5,
            }),
            "01 02 01 00 10 00 00 00 3f 00 00 80 be 00 00 b4 42 00 00 00 3f 70 00",
            "04 01 02 01 02 10 01 01 02 3f 01 03 80 be 01 03 b4 42 01 01 03 3f 70 01 00",
        ),
        (
            "set_mode water",
            0x0102,
            Message::SetMode(Mode::Water),
            "01 03 02 01 01 02 49 6c",
            "09 01 03 02 01 01 02 49 6c 00",
        ),
        (
            "stop",
            3,
            Message::Stop,
            "01 04 03 00 00 fc 28",
            "04 01 04 03 01 03 fc 28 00",
        ),
        (
            "ack",
            7,
            Message::Ack {
                seq: 0x0102,
                message_type: MessageType::SetMode as u8,
            },
            "01 05 07 00 03 02 01 03 e5 31",
            "04 01 05 07 07 03 02 01 03 e5 31 00",
        ),
        (
            "nack",
            8,
            Message::Nack {
                seq: 5,
                message_type: MessageType::Drive as u8,
                reason: NackReason::OutOfRange,
            },
            "01 06 08 00 04 05 00 02 03 75 83",
            "04 01 06 08 03 04 05 05 02 03 75 83 00",
        ),
        (
            "telemetry",
            9,
            Message::Telemetry(telemetry_vector()),
            "01 07 09 00 18 40 e2 01 00 5c 2b 03 00 04 00 00 00 00 00 00 00 00 00 01 00 02 00 00 00 bd df",
            "04 01 07 09 05 18 40 e2 01 04 5c 2b 03 02 04 01 01 01 01 01 01 01 01 02 01 02 02 01 01 03 bd df 00",
        ),
    ]
}

#[test]
fn crc_check_value() {
    assert_eq!(crc16_ccitt_false(b"123456789"), 0x29B1);
    assert_eq!(crc16_ccitt_false(b""), 0xFFFF);
}

#[test]
fn spec_vectors() {
    for (name, seq, message, raw_hex, wire_hex) in vectors() {
        let mut raw = Vec::new();
        encode_raw(seq, &message, &mut raw);
        assert_eq!(raw, hex(raw_hex), "{name}: decoded frame bytes");
        let wire = encode_to_vec(seq, &message);
        assert_eq!(wire, hex(wire_hex), "{name}: wire bytes");
        assert_eq!(
            check(&wire),
            Check::Complete {
                encoded_len: wire.len() - 1
            },
            "{name}: check"
        );
        let frame = parse(&wire[..wire.len() - 1]).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(frame, Frame { seq, message }, "{name}: parse");
    }
}

#[test]
fn check_says_incomplete_until_the_delimiter() {
    let wire = encode_to_vec(3, &Message::Stop);
    for cut in 0..wire.len() - 1 {
        assert_eq!(check(&wire[..cut]), Check::Incomplete);
    }
    let mut decoder = Decoder::new();
    decoder.push(&wire[..4]);
    assert_eq!(decoder.next_frame(), Decoded::Incomplete);
    decoder.push(&wire[4..]);
    assert_eq!(
        decoder.next_frame(),
        Decoded::Frame(Frame {
            seq: 3,
            message: Message::Stop
        })
    );
    assert_eq!(decoder.next_frame(), Decoded::Incomplete);
}

#[test]
fn corrupted_frames_are_counted_and_skipped_to_the_next_delimiter() {
    let good = encode_to_vec(1, &Message::Heartbeat { uptime_ms: 5 });
    let mut flipped = encode_to_vec(2, &Message::Stop);
    flipped[3] ^= 0x40; // a bit error inside the frame: CRC catches it
    let mut stream = vec![0x00, 0x00]; // bare delimiters are empty frames, not errors
    stream.extend_from_slice(&[0x17, 0x99, 0x00]); // line noise
    stream.extend_from_slice(&flipped);
    stream.extend_from_slice(&[0x55; MAX_ENCODED_FRAME + 40]); // an over-long run
    stream.push(0x00);
    stream.extend_from_slice(&good);
    let mut decoder = Decoder::new();
    // Byte by byte, as a UART interrupt would deliver them.
    let mut frames = Vec::new();
    let mut bad = Vec::new();
    for &byte in &stream {
        decoder.push(&[byte]);
        loop {
            match decoder.next_frame() {
                Decoded::Frame(f) => frames.push(f),
                Decoded::Bad(e) => bad.push(e),
                Decoded::Incomplete => break,
            }
        }
    }
    assert_eq!(
        frames,
        vec![Frame {
            seq: 1,
            message: Message::Heartbeat { uptime_ms: 5 }
        }]
    );
    assert_eq!(bad.len(), 2, "noise and the flipped frame: {bad:?}");
    assert!(matches!(bad[1], FrameError::Crc { .. }), "{bad:?}");
    let stats = decoder.stats();
    assert_eq!(stats.frames, 1);
    assert_eq!(stats.bad_frames, 3, "noise, flipped and over-long");
    assert_eq!(stats.corrupt_frames, 3, "all three are corrupt");
    assert_eq!(
        stats.bytes_skipped as usize,
        3 + flipped.len() + MAX_ENCODED_FRAME + 41
    );
    assert!(decoder.buffered() == 0);
}

/// Frames with a valid CRC but a wrong header or payload: each error, and the Nack
/// an MCU answers it with.
#[test]
fn intact_but_invalid_frames_get_the_right_error_and_nack() {
    let frame_of = |version: u8, type_code: u8, payload: &[u8]| {
        let mut raw = vec![version, type_code, 0x2A, 0x00, payload.len() as u8];
        raw.extend_from_slice(payload);
        let crc = crc16_ccitt_false(&raw);
        raw.extend_from_slice(&crc.to_le_bytes());
        let mut wire = Vec::new();
        cobs_encode(&raw, &mut wire);
        wire
    };
    let nan_drive: Vec<u8> = [f32::NAN, 0.0, 90.0, 0.5]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let fast_drive: Vec<u8> = [1.5f32, 0.0, 90.0, 0.5]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let cases: Vec<(&str, Vec<u8>, NackReason)> = vec![
        (
            "version 2",
            frame_of(2, 0x04, &[]),
            NackReason::UnsupportedVersion,
        ),
        ("type 0x7f", frame_of(1, 0x7F, &[]), NackReason::UnknownType),
        (
            "stop with a payload",
            frame_of(1, 0x04, &[1]),
            NackReason::BadLength,
        ),
        ("mode 9", frame_of(1, 0x03, &[9]), NackReason::OutOfRange),
        (
            "drive NaN",
            frame_of(1, 0x02, &nan_drive),
            NackReason::OutOfRange,
        ),
        (
            "drive 1.5",
            frame_of(1, 0x02, &fast_drive),
            NackReason::OutOfRange,
        ),
    ];
    for (name, wire, reason) in cases {
        let error = parse(&wire).expect_err(name);
        match error.nack() {
            Some(Message::Nack {
                seq: 0x2A,
                reason: got,
                ..
            }) => assert_eq!(got, reason, "{name}"),
            other => panic!("{name}: expected a nack, got {other:?} for {error}"),
        }
    }
    // Line noise names no sequence number: no nack.
    assert_eq!(parse(&[0x02, 0x11]).expect_err("short").nack(), None);
}

/// Decodes a hex-written frame (before COBS) the way a receiver does.
fn decode_raw(raw_hex: &str, accept: Accept) -> (Vec<Decoded>, DecoderStats) {
    let mut wire = Vec::new();
    cobs_encode(&hex(raw_hex), &mut wire);
    wire.push(DELIMITER);
    let mut decoder = Decoder::accepting(accept);
    decoder.push(&wire);
    let mut out = Vec::new();
    loop {
        match decoder.next_frame() {
            Decoded::Incomplete => break,
            other => out.push(other),
        }
    }
    (out, decoder.stats())
}

/// Spec, "Receiving a frame": `rx_errors` counts corrupt frames (checks 1-4) only; a
/// Nacked frame was intact. The Stop with a 1-byte payload is Nacked
/// `bad_length` and is not corrupt.
#[test]
fn spec_only_corrupt_frames_count_as_receive_errors() {
    let (decoded, stats) = decode_raw("01 04 08 01 01 01 55 53", Accept::FromPi);
    let [Decoded::Bad(error)] = decoded[..] else {
        panic!("{decoded:?}")
    };
    assert!(!error.is_corrupt(), "{error}");
    assert_eq!(
        error.nack(),
        Some(Message::Nack {
            seq: 0x0108,
            message_type: 0x04,
            reason: NackReason::BadLength
        })
    );
    assert_eq!((stats.bad_frames, stats.corrupt_frames), (1, 0));
    // The Nack's own bytes, as the issue quotes them (the MCU's seq 0x5e).
    let nack = error.nack().expect("a nack");
    let mut raw = Vec::new();
    encode_raw(0x5e, &nack, &mut raw);
    assert_eq!(raw, hex("01 06 5e 00 04 08 01 04 02 f6 7c"));
    // A flipped bit is corrupt and counted as such.
    let (decoded, stats) = decode_raw("01 04 08 01 01 01 55 54", Accept::FromPi);
    assert!(matches!(
        decoded[..],
        [Decoded::Bad(FrameError::Crc { .. })]
    ));
    assert_eq!((stats.bad_frames, stats.corrupt_frames), (1, 1));
}

/// Spec, check 6: an MCU takes Ack, Nack and Telemetry as unknown types, before their
/// length is checked (the Ack with 2 bytes gets reason 1, not 2).
#[test]
fn spec_mcu_only_types_are_unknown_to_the_mcu_before_their_length() {
    let ack_with_two_bytes = "01 05 06 01 02 01 02 8c cc";
    let (decoded, _) = decode_raw(ack_with_two_bytes, Accept::FromPi);
    let [Decoded::Bad(error)] = decoded[..] else {
        panic!("{decoded:?}")
    };
    assert_eq!(
        error.nack(),
        Some(Message::Nack {
            seq: 0x0106,
            message_type: 0x05,
            reason: NackReason::UnknownType
        })
    );
    // The Pi's decoder knows Acks: for it the length is what is wrong.
    let (decoded, _) = decode_raw(ack_with_two_bytes, Accept::All);
    assert!(
        matches!(decoded[..], [Decoded::Bad(FrameError::BadLength { .. })]),
        "{decoded:?}"
    );
    // A well-formed Telemetry sent to the MCU is unknown too.
    let mut raw = Vec::new();
    encode_raw(3, &Message::Telemetry(telemetry_vector()), &mut raw);
    let mut wire = Vec::new();
    cobs_encode(&raw, &mut wire);
    assert!(matches!(
        parse_accepting(&wire, &mut Vec::new(), Accept::FromPi),
        Err(FrameError::UnknownType {
            seq: 3,
            message_type: 0x07
        })
    ));
}

/// Spec, "Empty frames": a bare delimiter is ignored; a block decoding to zero bytes
/// (`01 00`) is corrupt and counted.
#[test]
fn spec_empty_and_zero_length_frames() {
    let mut decoder = Decoder::accepting(Accept::FromPi);
    decoder.push(&[0x00, 0x00]);
    assert_eq!(decoder.next_frame(), Decoded::Incomplete);
    assert_eq!(decoder.stats(), DecoderStats::default());
    decoder.push(&[0x01, 0x00]);
    assert_eq!(
        decoder.next_frame(),
        Decoded::Bad(FrameError::TooShort { len: 0 })
    );
    assert_eq!(decoder.stats().corrupt_frames, 1);
}

/// Spec, "The CRC and a wrong length field": the CRC covers all decoded bytes but the
/// last two whatever `length` says, and is checked first; a right CRC with a wrong
/// length is corrupt by check 4.
#[test]
fn spec_the_crc_covers_the_bytes_present_not_the_length_field() {
    // Stop (no payload) claiming a 1-byte payload, CRC over the 5 bytes present.
    let mut raw = hex("01 04 09 00 01");
    let crc = crc16_ccitt_false(&raw);
    raw.extend_from_slice(&crc.to_le_bytes());
    let mut wire = Vec::new();
    cobs_encode(&raw, &mut wire);
    let error = parse(&wire).expect_err("length mismatch");
    assert_eq!(
        error,
        FrameError::LengthMismatch {
            declared: 1,
            actual: 0
        }
    );
    assert!(error.is_corrupt() && error.nack().is_none());
    // The same bytes with a CRC computed as if `length` were right (over 6 bytes,
    // reading past the header) fail the CRC check instead.
    let mut raw = hex("01 04 09 00 01");
    let crc = crc16_ccitt_false(&hex("01 04 09 00 01 00"));
    raw.extend_from_slice(&crc.to_le_bytes());
    let mut wire = Vec::new();
    cobs_encode(&raw, &mut wire);
    assert!(matches!(parse(&wire), Err(FrameError::Crc { .. })));
}

/// Spec, Telemetry `battery_mv`: any u16 is a report, refused by nobody; 0 means no
/// measurement.
#[test]
fn spec_battery_mv_takes_its_whole_range() {
    for battery_mv in [0, 9_000, 12_600, u16::MAX] {
        let telemetry = Telemetry {
            battery_mv,
            ..telemetry_vector()
        };
        let wire = encode_to_vec(1, &Message::Telemetry(telemetry));
        let frame = parse(&wire[..wire.len() - 1]).expect("any battery_mv decodes");
        assert_eq!(frame.message, Message::Telemetry(telemetry));
    }
}

#[test]
fn fault_names_round_trip() {
    for bit in 0..16 {
        let faults = Faults(1 << bit);
        let names = faults.names();
        assert_eq!(names.len(), 1);
        assert_eq!(Faults::from_name(&names[0]), Some(faults), "{names:?}");
    }
    for bad in ["", "jet_5", "bit16", "bitx", "Servo"] {
        assert_eq!(Faults::from_name(bad), None, "{bad}");
    }
}

fn arb_mode() -> impl Strategy<Value = Mode> {
    prop_oneof![Just(Mode::Idle), Just(Mode::Land), Just(Mode::Water)]
}

fn arb_message() -> impl Strategy<Value = Message> {
    let unit = -1.0f32..=1.0;
    let limit = 0.001f32..1000.0;
    prop_oneof![
        any::<u32>().prop_map(|uptime_ms| Message::Heartbeat { uptime_ms }),
        (unit.clone(), unit, limit.clone(), limit).prop_map(|(y, f, my, ms)| Message::Drive(
            Drive {
                yaw_rate: y,
                forward_speed: f,
                max_yaw_rate_dps: my,
                max_speed_mps: ms
            }
        )),
        arb_mode().prop_map(Message::SetMode),
        Just(Message::Stop),
        (any::<u16>(), any::<u8>())
            .prop_map(|(seq, message_type)| Message::Ack { seq, message_type }),
        (any::<u16>(), any::<u8>(), 1u8..=255).prop_map(|(seq, message_type, r)| Message::Nack {
            seq,
            message_type,
            reason: NackReason::from_code(r)
        }),
        (
            any::<(u32, u16, bool, bool, bool)>(),
            arb_mode(),
            any::<(u16, f32, f32, u16, u16)>()
        )
            .prop_map(
                |(
                    (uptime_ms, battery_mv, in_water, watchdog_stopped, stop_latched),
                    mode_in_force,
                    (faults, y, f, trips, rx),
                )| {
                    Message::Telemetry(Telemetry {
                        uptime_ms,
                        battery_mv,
                        in_water,
                        watchdog_stopped,
                        stop_latched,
                        mode_in_force,
                        faults: Faults(faults),
                        yaw_rate_dps: y,
                        forward_speed_mps: f,
                        watchdog_trips: trips,
                        rx_errors: rx,
                    })
                }
            ),
    ]
}

/// Equality that treats NaN bit patterns as equal (telemetry floats are not range-checked).
fn same(a: &Message, b: &Message) -> bool {
    match (a, b) {
        (Message::Telemetry(x), Message::Telemetry(y)) => {
            x.yaw_rate_dps.to_bits() == y.yaw_rate_dps.to_bits()
                && x.forward_speed_mps.to_bits() == y.forward_speed_mps.to_bits()
                && Telemetry {
                    yaw_rate_dps: 0.0,
                    forward_speed_mps: 0.0,
                    ..*x
                } == Telemetry {
                    yaw_rate_dps: 0.0,
                    forward_speed_mps: 0.0,
                    ..*y
                }
        }
        _ => a == b,
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, rng_seed: proptest::test_runner::RngSeed::Fixed(5), ..ProptestConfig::default() })]

    #[test]
    fn cobs_round_trips_without_zeros(raw in proptest::collection::vec(any::<u8>(), 0..600)) {
        let mut encoded = Vec::new();
        cobs_encode(&raw, &mut encoded);
        prop_assert!(!encoded.contains(&0));
        let mut decoded = Vec::new();
        cobs_decode(&encoded, &mut decoded).unwrap();
        prop_assert_eq!(decoded, raw);
    }

    #[test]
    fn every_message_round_trips(seq in any::<u16>(), message in arb_message()) {
        let wire = encode_to_vec(seq, &message);
        prop_assert!(wire.len() <= MAX_ENCODED_FRAME + 1);
        prop_assert_eq!(wire.iter().position(|&b| b == 0), Some(wire.len() - 1));
        let frame = parse(&wire[..wire.len() - 1]).unwrap();
        prop_assert_eq!(frame.seq, seq);
        prop_assert!(same(&frame.message, &message), "{:?} != {:?}", frame.message, message);
    }

    /// The decoder on arbitrary bytes: never panics, accounts for every byte it takes
    /// in, and once drained never buffers more than one maximal frame.
    #[test]
    fn decoder_survives_arbitrary_bytes(chunks in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..300), 0..12)) {
        let mut decoder = Decoder::new();
        let mut pushed = 0usize;
        for chunk in &chunks {
            decoder.push(chunk);
            pushed += chunk.len();
            while !matches!(decoder.next_frame(), Decoded::Incomplete) {}
            prop_assert!(decoder.buffered() <= MAX_ENCODED_FRAME);
        }
        let stats = decoder.stats();
        prop_assert!(stats.bytes_skipped as usize + decoder.buffered() <= pushed);
    }

    /// A valid frame after arbitrary garbage and a delimiter is always recovered.
    #[test]
    fn decoder_resynchronises_after_garbage(garbage in proptest::collection::vec(any::<u8>(), 0..400), seq in any::<u16>(), message in arb_message()) {
        let mut decoder = Decoder::new();
        decoder.push(&garbage);
        decoder.push(&[DELIMITER]);
        decoder.push(&encode_to_vec(seq, &message));
        let mut last = None;
        loop {
            match decoder.next_frame() {
                Decoded::Frame(f) => last = Some(f),
                Decoded::Bad(_) => {}
                Decoded::Incomplete => break,
            }
        }
        let frame = last.expect("the valid frame is decoded");
        prop_assert_eq!(frame.seq, seq);
        prop_assert!(same(&frame.message, &message));
    }

    /// Any single flipped bit in a frame is caught (CRC-16 detects all 1-bit errors).
    #[test]
    fn a_flipped_bit_is_never_accepted(seq in any::<u16>(), message in arb_message(), at in any::<prop::sample::Index>(), bit in 0u8..8) {
        let wire = encode_to_vec(seq, &message);
        let encoded = &wire[..wire.len() - 1];
        let mut corrupted = encoded.to_vec();
        let i = at.index(corrupted.len());
        corrupted[i] ^= 1 << bit;
        if corrupted[i] != 0 {
            prop_assert!(parse(&corrupted).is_err());
        }
    }
}
