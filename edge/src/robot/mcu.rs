//! The Pi <-> STM32 link codec (`docs/mcu-protocol.md`): COBS frames, header, CRC-16,
//! messages. No I/O: bytes in, frames out, and back.
//!
//! Decoding follows mini-redis' `frame.rs`: [`check`] finds whether a whole frame is in
//! the buffer ("incomplete, read more" is the ordinary [`Check::Incomplete`], not an
//! error), then [`parse`] decodes it. [`Decoder`] wraps both over a growing buffer,
//! counts every corrupted frame and skips to the next `0x00` delimiter. Nothing here
//! panics on any input: the proptests feed it arbitrary bytes.

use std::fmt;

/// Protocol version carried in every header. Bump on any change an old peer would misread.
pub const PROTOCOL_VERSION: u8 = 1;
/// Frame delimiter: COBS guarantees it never appears inside an encoded frame.
pub const DELIMITER: u8 = 0x00;
/// Header bytes before the payload: version, type, sequence (u16 LE), payload length.
pub const HEADER_LEN: usize = 5;
/// CRC bytes after the payload.
pub const CRC_LEN: usize = 2;
/// Largest payload any message may carry, in bytes.
pub const MAX_PAYLOAD: usize = 64;
/// Largest decoded frame (header + payload + CRC).
pub const MAX_RAW_FRAME: usize = HEADER_LEN + MAX_PAYLOAD + CRC_LEN;
/// Largest COBS-encoded frame without its delimiter (one overhead byte per 254).
pub const MAX_ENCODED_FRAME: usize = MAX_RAW_FRAME + MAX_RAW_FRAME.div_ceil(254);

// ---------------------------------------------------------------------------
// CRC-16/CCITT-FALSE

/// CRC-16/CCITT-FALSE (a.k.a. CRC-16/IBM-3740): polynomial 0x1021, initial value
/// 0xFFFF, input and output not reflected, no final XOR. Check value over the ASCII
/// bytes `123456789` is `0x29B1`.
pub fn crc16_ccitt_false(bytes: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &byte in bytes {
        crc ^= u16::from(byte) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

// ---------------------------------------------------------------------------
// COBS

/// Appends the COBS encoding of `raw` to `out` (without the delimiter).
pub fn cobs_encode(raw: &[u8], out: &mut Vec<u8>) {
    let mut code_index = out.len();
    out.push(0); // placeholder for the first code byte
    let mut code: u8 = 1;
    for &byte in raw {
        if byte == 0 {
            out[code_index] = code;
            code_index = out.len();
            out.push(0);
            code = 1;
        } else {
            out.push(byte);
            code += 1;
            if code == 0xFF {
                out[code_index] = code;
                code_index = out.len();
                out.push(0);
                code = 1;
            }
        }
    }
    out[code_index] = code;
}

/// Decodes one COBS block (no delimiter inside) into `out`, which is cleared first.
pub fn cobs_decode(encoded: &[u8], out: &mut Vec<u8>) -> Result<(), FrameError> {
    out.clear();
    let mut i = 0;
    while i < encoded.len() {
        let code = encoded[i];
        if code == 0 {
            return Err(FrameError::Cobs);
        }
        let run_end = i + usize::from(code);
        if run_end > encoded.len() {
            return Err(FrameError::Cobs);
        }
        out.extend_from_slice(&encoded[i + 1..run_end]);
        i = run_end;
        // A code below 0xFF means a zero followed, unless this was the last block.
        if code < 0xFF && i < encoded.len() {
            out.push(0);
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// Messages

/// Message type codes (header byte 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum MessageType {
    Heartbeat = 0x01,
    Drive = 0x02,
    SetMode = 0x03,
    Stop = 0x04,
    Ack = 0x05,
    Nack = 0x06,
    Telemetry = 0x07,
}

impl MessageType {
    pub fn from_code(code: u8) -> Option<MessageType> {
        Some(match code {
            0x01 => MessageType::Heartbeat,
            0x02 => MessageType::Drive,
            0x03 => MessageType::SetMode,
            0x04 => MessageType::Stop,
            0x05 => MessageType::Ack,
            0x06 => MessageType::Nack,
            0x07 => MessageType::Telemetry,
            _ => return None,
        })
    }
}

/// How the robot moves (the `mode` byte of `SetMode` and `Telemetry`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Mode {
    /// All actuators off.
    Idle = 0,
    /// Walking gait (servos).
    Land = 1,
    /// Four water jets.
    Water = 2,
}

impl Mode {
    pub fn from_code(code: u8) -> Option<Mode> {
        match code {
            0 => Some(Mode::Idle),
            1 => Some(Mode::Land),
            2 => Some(Mode::Water),
            _ => None,
        }
    }
}

impl From<Mode> for seatrack_common::wire::DriveMode {
    fn from(mode: Mode) -> Self {
        match mode {
            Mode::Idle => seatrack_common::wire::DriveMode::Idle,
            Mode::Land => seatrack_common::wire::DriveMode::Land,
            Mode::Water => seatrack_common::wire::DriveMode::Water,
        }
    }
}

/// Why the MCU refused a frame (the `reason` byte of `Nack`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NackReason {
    /// 1: the message type is not known to this firmware.
    UnknownType,
    /// 2: the payload length does not match the message type.
    BadLength,
    /// 3: a field is out of its range or not finite.
    OutOfRange,
    /// 4: the header's version is not this firmware's.
    UnsupportedVersion,
    /// 5: the request cannot be carried out now (e.g. an actuator fault blocks the mode).
    Refused,
    /// Any other code, kept so a newer MCU's reasons are reported, not dropped.
    Other(u8),
}

impl NackReason {
    pub fn code(self) -> u8 {
        match self {
            NackReason::UnknownType => 1,
            NackReason::BadLength => 2,
            NackReason::OutOfRange => 3,
            NackReason::UnsupportedVersion => 4,
            NackReason::Refused => 5,
            NackReason::Other(code) => code,
        }
    }

    pub fn from_code(code: u8) -> NackReason {
        match code {
            1 => NackReason::UnknownType,
            2 => NackReason::BadLength,
            3 => NackReason::OutOfRange,
            4 => NackReason::UnsupportedVersion,
            5 => NackReason::Refused,
            other => NackReason::Other(other),
        }
    }
}

/// A drive command: normalised rates and the limits they are fractions of.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Drive {
    /// -1..1 of `max_yaw_rate_dps`; positive turns right (clockwise seen from above).
    pub yaw_rate: f32,
    /// -1..1 of `max_speed_mps`; positive ahead.
    pub forward_speed: f32,
    /// Yaw rate at |yaw_rate| = 1, degrees per second (> 0; the MCU caps it at the mode's own maximum).
    pub max_yaw_rate_dps: f32,
    /// Forward speed at |forward_speed| = 1, metres per second (> 0; capped likewise).
    pub max_speed_mps: f32,
}

impl Drive {
    /// No motion, with the given limits.
    pub fn still(max_yaw_rate_dps: f32, max_speed_mps: f32) -> Drive {
        Drive {
            yaw_rate: 0.0,
            forward_speed: 0.0,
            max_yaw_rate_dps,
            max_speed_mps,
        }
    }

    /// Whether every field is finite and inside its range (what the MCU checks).
    pub fn is_valid(&self) -> bool {
        let unit = |v: f32| v.is_finite() && (-1.0..=1.0).contains(&v);
        let limit = |v: f32| v.is_finite() && v > 0.0;
        unit(self.yaw_rate)
            && unit(self.forward_speed)
            && limit(self.max_yaw_rate_dps)
            && limit(self.max_speed_mps)
    }
}

/// Actuator faults the MCU reports, one bit each (`Telemetry.faults`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Faults(pub u16);

impl Faults {
    pub const SERVO: u16 = 1 << 0;
    pub const JET_1: u16 = 1 << 1;
    pub const JET_2: u16 = 1 << 2;
    pub const JET_3: u16 = 1 << 3;
    pub const JET_4: u16 = 1 << 4;
    pub const UNDERVOLTAGE: u16 = 1 << 5;
    pub const OVERCURRENT: u16 = 1 << 6;

    const NAMES: [&'static str; 7] = [
        "servo",
        "jet_1",
        "jet_2",
        "jet_3",
        "jet_4",
        "undervoltage",
        "overcurrent",
    ];

    /// The one bit `name` stands for ([`Faults::names`] spells them), `None` if unknown.
    pub fn from_name(name: &str) -> Option<Faults> {
        if let Some(at) = Self::NAMES.iter().position(|n| *n == name) {
            return Some(Faults(1 << at));
        }
        let bit: u32 = name.strip_prefix("bit")?.parse().ok()?;
        (bit < 16).then(|| Faults(1 << bit))
    }

    /// Names of the set bits (unknown bits as `bit<N>`), as `wire::McuStatus` reports them.
    pub fn names(self) -> Vec<String> {
        (0..16)
            .filter(|bit| self.0 & (1 << bit) != 0)
            .map(|bit| {
                Self::NAMES
                    .get(bit)
                    .map_or_else(|| format!("bit{bit}"), |n| (*n).to_string())
            })
            .collect()
    }
}

/// What the MCU reports at 10 Hz.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Telemetry {
    /// Milliseconds since the MCU booted (wraps after ~49 days).
    pub uptime_ms: u32,
    /// Battery voltage, millivolts.
    pub battery_mv: u16,
    /// Float switch: the hull is in water.
    pub in_water: bool,
    /// The watchdog stopped the actuators and no `SetMode` has been accepted since.
    pub watchdog_stopped: bool,
    /// A `Stop` is latched (cleared by the next accepted `SetMode`).
    pub stop_latched: bool,
    pub mode_in_force: Mode,
    pub faults: Faults,
    /// Yaw rate being applied, degrees per second (positive right).
    pub yaw_rate_dps: f32,
    /// Forward speed being applied, metres per second.
    pub forward_speed_mps: f32,
    /// Times the watchdog has fired since boot (wraps).
    pub watchdog_trips: u16,
    /// Frames the MCU discarded as corrupt since boot (wraps).
    pub rx_errors: u16,
}

/// Every message of the protocol.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message {
    /// Both ways: the Pi sends one every 100 ms; the MCU answers each with its own.
    Heartbeat {
        uptime_ms: u32,
    },
    Drive(Drive),
    SetMode(Mode),
    Stop,
    Ack {
        seq: u16,
        message_type: u8,
    },
    Nack {
        seq: u16,
        message_type: u8,
        reason: NackReason,
    },
    Telemetry(Telemetry),
}

impl Message {
    pub fn message_type(&self) -> MessageType {
        match self {
            Message::Heartbeat { .. } => MessageType::Heartbeat,
            Message::Drive(_) => MessageType::Drive,
            Message::SetMode(_) => MessageType::SetMode,
            Message::Stop => MessageType::Stop,
            Message::Ack { .. } => MessageType::Ack,
            Message::Nack { .. } => MessageType::Nack,
            Message::Telemetry(_) => MessageType::Telemetry,
        }
    }
}

impl MessageType {
    /// Whether the Pi sends this type (the MCU sends the others, except Heartbeat,
    /// which both send). An MCU answers a Pi-bound type with Nack `unknown_type`.
    pub fn sent_by_pi(self) -> bool {
        matches!(
            self,
            MessageType::Heartbeat | MessageType::Drive | MessageType::SetMode | MessageType::Stop
        )
    }
}

/// Which message types a decoder takes as known (spec check 6).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Accept {
    /// Every type of the protocol (the Pi's decoder: it reports a command echoed back
    /// as unexpected rather than refusing it).
    #[default]
    All,
    /// Only the types the Pi sends (the MCU's decoder): Ack, Nack and Telemetry are
    /// `unknown_type`, before their length or fields are looked at.
    FromPi,
}

/// Payload length of each message type, bytes.
pub fn payload_len(message_type: MessageType) -> usize {
    match message_type {
        MessageType::Heartbeat => 4,
        MessageType::Drive => 16,
        MessageType::SetMode => 1,
        MessageType::Stop => 0,
        MessageType::Ack => 3,
        MessageType::Nack => 4,
        MessageType::Telemetry => 24,
    }
}

/// One decoded frame: the sender's sequence number and the message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    pub seq: u16,
    pub message: Message,
}

/// Why a frame was refused. Each is counted by [`Decoder`] and the frame skipped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("frame is not valid COBS")]
    Cobs,
    #[error("frame of {len} bytes is shorter than a header and CRC")]
    TooShort { len: usize },
    #[error("frame is longer than {MAX_ENCODED_FRAME} bytes")]
    TooLong,
    #[error("frame CRC is {found:#06x}, its bytes give {computed:#06x}")]
    Crc { found: u16, computed: u16 },
    #[error("header length {declared} does not match the {actual} payload bytes")]
    LengthMismatch { declared: usize, actual: usize },
    /// The frame is intact but speaks another protocol version; `seq` and type let the
    /// MCU `Nack` it.
    #[error("frame has protocol version {version}, this build speaks {PROTOCOL_VERSION}")]
    Version {
        version: u8,
        seq: u16,
        message_type: u8,
    },
    #[error("unknown message type {message_type:#04x}")]
    UnknownType { seq: u16, message_type: u8 },
    #[error("{message_type:?} payload is {actual} bytes, expected {expected}")]
    BadLength {
        seq: u16,
        message_type: MessageType,
        expected: usize,
        actual: usize,
    },
    #[error("{field} has an out-of-range value")]
    BadField {
        seq: u16,
        message_type: MessageType,
        field: &'static str,
    },
}

impl FrameError {
    /// Whether the frame is corrupt (checks 1-4 of the spec: COBS, too short or too
    /// long, CRC, length field): its `seq` cannot be trusted, it gets no answer, and
    /// only these count in the MCU's `Telemetry.rx_errors`.
    pub fn is_corrupt(&self) -> bool {
        matches!(
            self,
            FrameError::Cobs
                | FrameError::TooShort { .. }
                | FrameError::TooLong
                | FrameError::Crc { .. }
                | FrameError::LengthMismatch { .. }
        )
    }

    /// The Nack an MCU answers this error with, when the frame was intact enough to
    /// name a sequence number (CRC-valid). `None` for line noise, which gets no answer.
    pub fn nack(&self) -> Option<Message> {
        let (seq, message_type, reason) = match *self {
            FrameError::Version {
                seq, message_type, ..
            } => (seq, message_type, NackReason::UnsupportedVersion),
            FrameError::UnknownType { seq, message_type } => {
                (seq, message_type, NackReason::UnknownType)
            }
            FrameError::BadLength {
                seq, message_type, ..
            } => (seq, message_type as u8, NackReason::BadLength),
            FrameError::BadField {
                seq, message_type, ..
            } => (seq, message_type as u8, NackReason::OutOfRange),
            _ => return None,
        };
        Some(Message::Nack {
            seq,
            message_type,
            reason,
        })
    }
}

// ---------------------------------------------------------------------------
// Encoding

fn put_f32(out: &mut Vec<u8>, v: f32) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn encode_payload(message: &Message, out: &mut Vec<u8>) {
    match *message {
        Message::Heartbeat { uptime_ms } => out.extend_from_slice(&uptime_ms.to_le_bytes()),
        Message::Drive(d) => {
            put_f32(out, d.yaw_rate);
            put_f32(out, d.forward_speed);
            put_f32(out, d.max_yaw_rate_dps);
            put_f32(out, d.max_speed_mps);
        }
        Message::SetMode(mode) => out.push(mode as u8),
        Message::Stop => {}
        Message::Ack { seq, message_type } => {
            out.extend_from_slice(&seq.to_le_bytes());
            out.push(message_type);
        }
        Message::Nack {
            seq,
            message_type,
            reason,
        } => {
            out.extend_from_slice(&seq.to_le_bytes());
            out.push(message_type);
            out.push(reason.code());
        }
        Message::Telemetry(t) => {
            out.extend_from_slice(&t.uptime_ms.to_le_bytes());
            out.extend_from_slice(&t.battery_mv.to_le_bytes());
            let flags = u8::from(t.in_water)
                | (u8::from(t.watchdog_stopped) << 1)
                | (u8::from(t.stop_latched) << 2);
            out.push(flags);
            out.push(t.mode_in_force as u8);
            out.extend_from_slice(&t.faults.0.to_le_bytes());
            put_f32(out, t.yaw_rate_dps);
            put_f32(out, t.forward_speed_mps);
            out.extend_from_slice(&t.watchdog_trips.to_le_bytes());
            out.extend_from_slice(&t.rx_errors.to_le_bytes());
            out.extend_from_slice(&[0, 0]); // reserved, zero
        }
    }
}

/// The decoded frame bytes (header, payload, CRC) of `message`, before COBS.
pub fn encode_raw(seq: u16, message: &Message, raw: &mut Vec<u8>) {
    raw.clear();
    raw.push(PROTOCOL_VERSION);
    raw.push(message.message_type() as u8);
    raw.extend_from_slice(&seq.to_le_bytes());
    raw.push(0); // length, patched below
    encode_payload(message, raw);
    raw[4] = (raw.len() - HEADER_LEN) as u8;
    let crc = crc16_ccitt_false(raw);
    raw.extend_from_slice(&crc.to_le_bytes());
}

/// Appends `message` as one wire frame (COBS bytes then the `0x00` delimiter) to `out`.
pub fn encode(seq: u16, message: &Message, out: &mut Vec<u8>) {
    let mut raw = Vec::with_capacity(MAX_RAW_FRAME);
    encode_raw(seq, message, &mut raw);
    cobs_encode(&raw, out);
    out.push(DELIMITER);
}

/// One wire frame of `message`, as a fresh vector.
pub fn encode_to_vec(seq: u16, message: &Message) -> Vec<u8> {
    let mut out = Vec::with_capacity(MAX_ENCODED_FRAME + 1);
    encode(seq, message, &mut out);
    out
}

// ---------------------------------------------------------------------------
// Decoding: check, then parse

/// What [`check`] found at the front of a buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Check {
    /// A delimiter ends a frame: `encoded_len` bytes of COBS, then the delimiter.
    /// `encoded_len` is 0 for a bare delimiter (an empty frame, ignored).
    Complete { encoded_len: usize },
    /// No delimiter yet: read more bytes.
    Incomplete,
}

/// Whether `buf` holds a whole frame, without decoding it.
pub fn check(buf: &[u8]) -> Check {
    match buf.iter().position(|&b| b == DELIMITER) {
        Some(encoded_len) => Check::Complete { encoded_len },
        None => Check::Incomplete,
    }
}

fn f32_at(p: &[u8], at: usize) -> f32 {
    f32::from_le_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]])
}

fn u16_at(p: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([p[at], p[at + 1]])
}

/// Decodes one COBS-encoded frame (the bytes [`check`] delimited, without the delimiter).
pub fn parse(encoded: &[u8]) -> Result<Frame, FrameError> {
    let mut raw = Vec::with_capacity(MAX_RAW_FRAME);
    parse_with(encoded, &mut raw)
}

/// [`parse`] reusing `scratch` for the decoded bytes (no allocation once warm).
pub fn parse_with(encoded: &[u8], scratch: &mut Vec<u8>) -> Result<Frame, FrameError> {
    parse_accepting(encoded, scratch, Accept::All)
}

/// [`parse_with`], taking only the types `accept` names as known.
pub fn parse_accepting(
    encoded: &[u8],
    scratch: &mut Vec<u8>,
    accept: Accept,
) -> Result<Frame, FrameError> {
    if encoded.len() > MAX_ENCODED_FRAME {
        return Err(FrameError::TooLong);
    }
    cobs_decode(encoded, scratch)?;
    let raw = scratch.as_slice();
    if raw.len() < HEADER_LEN + CRC_LEN {
        return Err(FrameError::TooShort { len: raw.len() });
    }
    let (body, crc_bytes) = raw.split_at(raw.len() - CRC_LEN);
    let found = u16::from_le_bytes([crc_bytes[0], crc_bytes[1]]);
    let computed = crc16_ccitt_false(body);
    if found != computed {
        return Err(FrameError::Crc { found, computed });
    }
    let (version, type_code, seq, declared) =
        (body[0], body[1], u16_at(body, 2), usize::from(body[4]));
    let payload = &body[HEADER_LEN..];
    if declared != payload.len() {
        return Err(FrameError::LengthMismatch {
            declared,
            actual: payload.len(),
        });
    }
    if version != PROTOCOL_VERSION {
        return Err(FrameError::Version {
            version,
            seq,
            message_type: type_code,
        });
    }
    let message_type = MessageType::from_code(type_code)
        .filter(|t| accept == Accept::All || t.sent_by_pi())
        .ok_or(FrameError::UnknownType {
            seq,
            message_type: type_code,
        })?;
    let expected = payload_len(message_type);
    if payload.len() != expected {
        return Err(FrameError::BadLength {
            seq,
            message_type,
            expected,
            actual: payload.len(),
        });
    }
    let bad = |field| FrameError::BadField {
        seq,
        message_type,
        field,
    };
    let p = payload;
    let message = match message_type {
        MessageType::Heartbeat => Message::Heartbeat {
            uptime_ms: u32::from_le_bytes([p[0], p[1], p[2], p[3]]),
        },
        MessageType::Drive => {
            let drive = Drive {
                yaw_rate: f32_at(p, 0),
                forward_speed: f32_at(p, 4),
                max_yaw_rate_dps: f32_at(p, 8),
                max_speed_mps: f32_at(p, 12),
            };
            if !drive.is_valid() {
                return Err(bad("drive"));
            }
            Message::Drive(drive)
        }
        MessageType::SetMode => Message::SetMode(Mode::from_code(p[0]).ok_or(bad("mode"))?),
        MessageType::Stop => Message::Stop,
        MessageType::Ack => Message::Ack {
            seq: u16_at(p, 0),
            message_type: p[2],
        },
        MessageType::Nack => Message::Nack {
            seq: u16_at(p, 0),
            message_type: p[2],
            reason: NackReason::from_code(p[3]),
        },
        MessageType::Telemetry => {
            let flags = p[6];
            Message::Telemetry(Telemetry {
                uptime_ms: u32::from_le_bytes([p[0], p[1], p[2], p[3]]),
                battery_mv: u16_at(p, 4),
                in_water: flags & 1 != 0,
                watchdog_stopped: flags & 2 != 0,
                stop_latched: flags & 4 != 0,
                mode_in_force: Mode::from_code(p[7]).ok_or(bad("mode_in_force"))?,
                faults: Faults(u16_at(p, 8)),
                yaw_rate_dps: f32_at(p, 10),
                forward_speed_mps: f32_at(p, 14),
                watchdog_trips: u16_at(p, 18),
                rx_errors: u16_at(p, 20),
            })
        }
    };
    Ok(Frame { seq, message })
}

// ---------------------------------------------------------------------------
// Streaming decoder

/// Counters of what a [`Decoder`] has seen.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    pub frames: u64,
    /// Frames refused (bad COBS, CRC, length, version, type, field, or too long).
    pub bad_frames: u64,
    /// Of `bad_frames`, the corrupt ones ([`FrameError::is_corrupt`], and over-long
    /// runs): what an MCU reports as `rx_errors`. The rest were intact and Nacked.
    pub corrupt_frames: u64,
    /// Bytes thrown away with refused frames.
    pub bytes_skipped: u64,
}

/// What [`Decoder::next_frame`] produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decoded {
    Frame(Frame),
    /// A frame was refused (and counted); the decoder has already skipped past it.
    Bad(FrameError),
    /// No whole frame buffered: push more bytes.
    Incomplete,
}

/// A byte-stream decoder: push bytes as they arrive, take frames out.
#[derive(Default)]
pub struct Decoder {
    buf: Vec<u8>,
    scratch: Vec<u8>,
    /// Inside an over-long run: drop bytes until the next delimiter.
    discarding: bool,
    /// Bytes at the end of `buf` after its last delimiter.
    tail_len: usize,
    stats: DecoderStats,
    accept: Accept,
}

impl fmt::Debug for Decoder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Decoder")
            .field("buffered", &self.buf.len())
            .field("discarding", &self.discarding)
            .field("stats", &self.stats)
            .finish()
    }
}

impl Decoder {
    pub fn new() -> Decoder {
        Decoder::default()
    }

    /// A decoder that takes only the types `accept` names as known (the MCU's:
    /// [`Accept::FromPi`]).
    pub fn accepting(accept: Accept) -> Decoder {
        Decoder {
            accept,
            ..Decoder::default()
        }
    }

    /// Appends received bytes. The buffer never holds more than one maximal frame:
    /// an over-long run without a delimiter is counted and dropped as it arrives.
    pub fn push(&mut self, bytes: &[u8]) {
        let mut rest = bytes;
        while !rest.is_empty() {
            if self.discarding {
                match rest.iter().position(|&b| b == DELIMITER) {
                    Some(at) => {
                        self.stats.bytes_skipped += at as u64 + 1;
                        self.discarding = false;
                        rest = &rest[at + 1..];
                    }
                    None => {
                        self.stats.bytes_skipped += rest.len() as u64;
                        return;
                    }
                }
                continue;
            }
            // Take up to the next delimiter (inclusive), or everything.
            let take = rest
                .iter()
                .position(|&b| b == DELIMITER)
                .map_or(rest.len(), |at| at + 1);
            let (chunk, after) = rest.split_at(take);
            self.buf.extend_from_slice(chunk);
            rest = after;
            if chunk.last() == Some(&DELIMITER) {
                self.tail_len = 0;
            } else {
                self.tail_len += chunk.len();
                if self.tail_len > MAX_ENCODED_FRAME {
                    // No frame is this long: drop the run up to the next delimiter.
                    self.stats.bad_frames += 1;
                    self.stats.corrupt_frames += 1;
                    self.stats.bytes_skipped += self.tail_len as u64;
                    self.buf.truncate(self.buf.len() - self.tail_len);
                    self.tail_len = 0;
                    self.discarding = true;
                }
            }
        }
    }

    /// The next frame in the buffer, a refused one, or [`Decoded::Incomplete`].
    pub fn next_frame(&mut self) -> Decoded {
        loop {
            let encoded_len = match check(&self.buf) {
                Check::Incomplete => return Decoded::Incomplete,
                Check::Complete { encoded_len } => encoded_len,
            };
            if encoded_len == 0 {
                // Bare delimiter: an empty frame, sent to flush the line. Not an error.
                self.buf.drain(..1);
                continue;
            }
            let result = parse_accepting(&self.buf[..encoded_len], &mut self.scratch, self.accept);
            self.buf.drain(..=encoded_len);
            return match result {
                Ok(frame) => {
                    self.stats.frames += 1;
                    Decoded::Frame(frame)
                }
                Err(error) => {
                    self.stats.bad_frames += 1;
                    self.stats.corrupt_frames += u64::from(error.is_corrupt());
                    self.stats.bytes_skipped += encoded_len as u64 + 1;
                    Decoded::Bad(error)
                }
            };
        }
    }

    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Bytes buffered waiting for a delimiter.
    pub fn buffered(&self) -> usize {
        self.buf.len()
    }
}

#[cfg(test)]
mod tests;
