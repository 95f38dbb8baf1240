//! The Pi <-> STM32 link codec (`docs/mcu-protocol.md`): COBS frames, header, CRC-16,
//! messages. No I/O: bytes in, frames out, and back.
//!
//! Decoding follows mini-redis' `frame.rs`: [`check`] finds whether a whole frame is in
//! the buffer ("incomplete, read more" is the ordinary [`Check::Incomplete`], not an
//! error), then [`parse`] decodes it. [`Decoder`] wraps both over a growing buffer,
//! counts every corrupted frame and skips to the next `0x00` delimiter. Nothing here
//! panics on any input: the proptests feed it arbitrary bytes.

mod decoder;
mod encode;
mod framing;
mod parse;

pub use decoder::{Decoded, Decoder, DecoderStats};
pub use encode::{encode, encode_raw, encode_to_vec};
pub use framing::{cobs_decode, cobs_encode, crc16_ccitt_false};
pub use parse::{Check, check, parse, parse_accepting, parse_with};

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

    /// Whether the MCU sends this type (Heartbeat goes both ways); the Pi takes any
    /// other from an MCU as unexpected (a command echoed back).
    pub fn sent_by_mcu(self) -> bool {
        matches!(
            self,
            MessageType::Heartbeat | MessageType::Ack | MessageType::Nack | MessageType::Telemetry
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

#[cfg(test)]
mod tests;
