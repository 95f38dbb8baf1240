//! The wire schema: every message seatrack puts on Zenoh, and how it is encoded.
//!
//! All messages but frames are JSON objects (any language can read them) with a
//! `"schema"` field that [`encode`] adds and [`decode`] checks before anything else:
//! an unknown version or a malformed payload is a [`WireError`], never a panic.
//! Frames carry the raw JPEG bytes as the Zenoh payload and their [`FrameMeta`] as
//! a JSON attachment: no base64.
//!
//! Units are in the field names (`_us`, `_px`, `_v`, `_fps`); boxes name their
//! coordinate space: `bbox_in_image` is pixels of the full captured image, origin
//! top-left, and `bbox_norm` is the same box as fractions (0..1) of its width and
//! height. `docs/protocol.md` documents every field; its examples are tests.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::keys::RobotId;

/// The version of this schema. Bump it on any change an old reader would misread.
pub const SCHEMA_VERSION: u16 = 1;

/// Largest JSON message accepted by [`decode`], in bytes.
pub const MAX_JSON_BYTES: usize = 1 << 20;

/// Largest JPEG accepted by [`check_jpeg`], in bytes.
pub const MAX_JPEG_BYTES: usize = 8 << 20;

/// Largest Zenoh message a seatrack session takes in, in bytes: the largest frame
/// (a JPEG and its JSON attachment) with room for its key and Zenoh's headers. Every
/// session's `transport/link/rx/max_message_size` is at most this
/// ([`crate::session::ZenohSettings::to_config`]): Zenoh's own default is 1 GiB, and
/// it reassembles a message in memory before a subscriber sees it, so a peer could
/// make a node hold 1 GiB per link and priority with one put.
pub const MAX_MESSAGE_BYTES: usize = MAX_JPEG_BYTES + MAX_JSON_BYTES + (64 << 10);

/// Why a payload was refused.
#[derive(Debug, thiserror::Error)]
pub enum WireError {
    #[error("{message} payload is {len} bytes, at most {max} are accepted")]
    TooLarge {
        message: &'static str,
        len: usize,
        max: usize,
    },
    #[error("{message} payload has no \"schema\" version field")]
    MissingVersion { message: &'static str },
    #[error(
        "{message} payload has schema version {found}, this build reads version {SCHEMA_VERSION}"
    )]
    UnsupportedVersion { message: &'static str, found: u64 },
    #[error("{message} payload is malformed: {source}")]
    Malformed {
        message: &'static str,
        source: serde_json::Error,
    },
    #[error("frame has no metadata attachment")]
    MissingAttachment,
    #[error("frame payload is not a whole JPEG: {reason}")]
    BadJpeg { reason: &'static str },
}

/// A message type that travels as JSON.
pub trait WireMessage: Serialize + DeserializeOwned {
    /// The name used in errors and in `docs/protocol.md`.
    const NAME: &'static str;
}

#[derive(Serialize)]
struct Versioned<'a, T> {
    schema: u16,
    #[serde(flatten)]
    body: &'a T,
}

#[derive(Deserialize)]
struct VersionProbe {
    schema: Option<serde_json::Value>,
}

/// How every [`encode`]d message begins.
const ENCODED_PREFIX: &[u8] = b"{\"schema\":1,";

/// Encodes a message as JSON with the current schema version.
pub fn encode<T: WireMessage>(message: &T) -> Vec<u8> {
    serde_json::to_vec(&Versioned {
        schema: SCHEMA_VERSION,
        body: message,
    })
    // Wire types are structs of numbers, strings and enums with string keys:
    // serde_json cannot fail on them.
    .expect("wire types always serialise")
}

/// Decodes a JSON message, checking its size and schema version first.
pub fn decode<T: WireMessage>(bytes: &[u8]) -> Result<T, WireError> {
    let message = T::NAME;
    if bytes.len() > MAX_JSON_BYTES {
        return Err(WireError::TooLarge {
            message,
            len: bytes.len(),
            max: MAX_JSON_BYTES,
        });
    }
    // Fast path: what `encode` writes starts with the version, so the common case
    // parses once. Any other layout (other writers, other field order) is probed.
    if bytes.starts_with(ENCODED_PREFIX) {
        return serde_json::from_slice(bytes)
            .map_err(|source| WireError::Malformed { message, source });
    }
    let probe: VersionProbe =
        serde_json::from_slice(bytes).map_err(|source| WireError::Malformed { message, source })?;
    match probe.schema {
        None => return Err(WireError::MissingVersion { message }),
        Some(serde_json::Value::Number(n)) if n.as_u64() == Some(u64::from(SCHEMA_VERSION)) => {}
        Some(serde_json::Value::Number(n)) => {
            let found = n.as_u64().unwrap_or(u64::MAX);
            return Err(WireError::UnsupportedVersion { message, found });
        }
        Some(_) => return Err(WireError::MissingVersion { message }),
    }
    serde_json::from_slice(bytes).map_err(|source| WireError::Malformed { message, source })
}

/// Cuts `text` to at most `max` bytes, on a character boundary: how a string from
/// the network is kept to a bound where it is stored or passed on.
pub fn cut(text: &mut String, max: usize) {
    if text.len() > max {
        let mut end = max;
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        text.truncate(end);
    }
}

/// Deserializers that refuse what JSON can carry but a finite `f32` cannot hold:
/// serde reads `1e39` into an `f32` as infinity, and serde_json writes infinity back
/// as `null`, which no reader then parses. A message with one is malformed, refused
/// where it arrives, rather than stored and found unreadable later.
mod finite {
    use serde::{Deserialize, Deserializer, de::Error};

    pub fn f32<'de, D: Deserializer<'de>>(deserializer: D) -> Result<f32, D::Error> {
        let value = f32::deserialize(deserializer)?;
        if value.is_finite() {
            Ok(value)
        } else {
            Err(D::Error::custom(
                "a number outside the range of a 32-bit float",
            ))
        }
    }

    pub fn option_f32<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Option<f32>, D::Error> {
        match Option::<f32>::deserialize(deserializer)? {
            Some(value) if !value.is_finite() => Err(D::Error::custom(
                "a number outside the range of a 32-bit float",
            )),
            value => Ok(value),
        }
    }
}

// ---------------------------------------------------------------------------
// Geometry

/// Width and height of an image, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageSize {
    pub width_px: u32,
    pub height_px: u32,
}

/// An axis-aligned box in image pixels, origin top-left, `x`/`y` its top-left corner.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoxPx {
    #[serde(deserialize_with = "finite::f32")]
    pub x: f32,
    #[serde(deserialize_with = "finite::f32")]
    pub y: f32,
    #[serde(deserialize_with = "finite::f32")]
    pub width: f32,
    #[serde(deserialize_with = "finite::f32")]
    pub height: f32,
}

/// An axis-aligned box as fractions of the image's width and height (0..1), origin
/// top-left: the space MAVLink's camera track-rectangle command uses, and the one
/// the operator's clicks arrive in whatever the streamed frame's scale.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoxNorm {
    #[serde(deserialize_with = "finite::f32")]
    pub x: f32,
    #[serde(deserialize_with = "finite::f32")]
    pub y: f32,
    #[serde(deserialize_with = "finite::f32")]
    pub width: f32,
    #[serde(deserialize_with = "finite::f32")]
    pub height: f32,
}

impl BoxPx {
    pub fn center(&self) -> (f32, f32) {
        (self.x + self.width / 2.0, self.y + self.height / 2.0)
    }

    /// The same box as fractions of `image`.
    pub fn to_norm(&self, image: ImageSize) -> BoxNorm {
        let (w, h) = (image.width_px.max(1) as f32, image.height_px.max(1) as f32);
        BoxNorm {
            x: self.x / w,
            y: self.y / h,
            width: self.width / w,
            height: self.height / h,
        }
    }
}

impl BoxNorm {
    /// The same box in pixels of `image`.
    pub fn to_px(&self, image: ImageSize) -> BoxPx {
        let (w, h) = (image.width_px as f32, image.height_px as f32);
        BoxPx {
            x: self.x * w,
            y: self.y * h,
            width: self.width * w,
            height: self.height * h,
        }
    }

    /// Whether the box has a positive, finite size and lies inside the image.
    pub fn is_within_image(&self) -> bool {
        let values = [self.x, self.y, self.width, self.height];
        values.iter().all(|v| v.is_finite())
            && self.x >= 0.0
            && self.y >= 0.0
            && self.width > 0.0
            && self.height > 0.0
            && self.x + self.width <= 1.0 + 1e-6
            && self.y + self.height <= 1.0 + 1e-6
    }
}

/// Image-plane velocity of a box centre, in pixels per second.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VelocityPx {
    #[serde(deserialize_with = "finite::f32")]
    pub x_px_s: f32,
    #[serde(deserialize_with = "finite::f32")]
    pub y_px_s: f32,
}

// ---------------------------------------------------------------------------
// Tracks

/// Where a track is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackState {
    /// Seen in too few frames to be trusted; not offered to the operator for locking.
    Tentative,
    /// Seen often enough to be a real candidate.
    Confirmed,
    /// The target being followed: the CamShift+Kalman tracker owns it.
    Locked,
    /// Not measured this frame (occluded or missed); its box is the prediction.
    Coasting,
    /// Gone for longer than the configured time; reported once, then dropped.
    Lost,
}

/// One candidate (or the locked target) in one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Track {
    /// Stable per robot while the track lives; never reused within an edge run.
    pub track_id: u32,
    /// Class name from the detector (`person`, `life_ring`, `buoy`, `boat`,
    /// `debris`, ...), or `region` for an operator-drawn region.
    pub class: String,
    /// 0..1: detector confidence, or tracker confidence for the locked track.
    #[serde(deserialize_with = "finite::f32")]
    pub confidence: f32,
    pub bbox_in_image: BoxPx,
    pub bbox_norm: BoxNorm,
    pub velocity: VelocityPx,
    pub state: TrackState,
}

/// How long each edge stage took for this frame, in microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct StageTimings {
    /// Time to read and convert the frame from the source.
    pub capture_us: u32,
    /// Detector time, when the detector ran on this frame.
    pub detect_us: Option<u32>,
    /// Candidate association plus the locked tracker's update.
    pub track_us: u32,
    /// From the capture timestamp to the moment this message was handed to the edge's
    /// tracks uplink (the thread that puts it to Zenoh).
    pub capture_to_publish_us: u32,
}

/// Every candidate track of one frame: published on `seatrack/<robot_id>/tracks`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackUpdate {
    pub robot_id: RobotId,
    /// Journal sequence number: unique and increasing per robot across restarts.
    pub seq: u64,
    /// Frame counter of this edge run, from 0.
    pub frame_seq: u64,
    /// When the frame was captured, unix microseconds (the edge's clock).
    pub captured_at_us: i64,
    /// Size of the captured image the pixel boxes refer to.
    pub image: ImageSize,
    pub tracks: Vec<Track>,
    /// The `track_id` of the locked target, if any.
    pub locked_track_id: Option<u32>,
    pub timings: StageTimings,
}

impl WireMessage for TrackUpdate {
    const NAME: &'static str = "TrackUpdate";
}

// ---------------------------------------------------------------------------
// Frames

/// A streamed frame's metadata: the JSON attachment beside the JPEG payload on
/// `seatrack/<robot_id>/frame`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameMeta {
    pub robot_id: RobotId,
    /// The `frame_seq` of the `TrackUpdate` for the same frame.
    pub frame_seq: u64,
    pub captured_at_us: i64,
    /// Size of the JPEG as sent (after stream scaling); draw boxes with `bbox_norm`.
    pub image: ImageSize,
    /// JPEG quality it was encoded at, 1..100.
    pub jpeg_quality: u8,
}

impl WireMessage for FrameMeta {
    const NAME: &'static str = "FrameMeta";
}

/// Checks that `jpeg` is one whole JPEG image: the start-of-image marker first, the
/// end-of-image marker last, and no larger than [`MAX_JPEG_BYTES`].
pub fn check_jpeg(jpeg: &[u8]) -> Result<(), WireError> {
    if jpeg.len() > MAX_JPEG_BYTES {
        return Err(WireError::TooLarge {
            message: "JPEG",
            len: jpeg.len(),
            max: MAX_JPEG_BYTES,
        });
    }
    if !jpeg.starts_with(&[0xFF, 0xD8]) {
        return Err(WireError::BadJpeg {
            reason: "no start-of-image marker",
        });
    }
    if !jpeg.ends_with(&[0xFF, 0xD9]) {
        return Err(WireError::BadJpeg {
            reason: "truncated: no end-of-image marker",
        });
    }
    Ok(())
}

/// Decodes a frame from its Zenoh payload and attachment.
pub fn decode_frame(jpeg: &[u8], attachment: Option<&[u8]>) -> Result<FrameMeta, WireError> {
    let meta = decode::<FrameMeta>(attachment.ok_or(WireError::MissingAttachment)?)?;
    check_jpeg(jpeg)?;
    Ok(meta)
}

// ---------------------------------------------------------------------------
// Status

/// How the robot moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DriveMode {
    /// Actuators off.
    Idle,
    /// Walking gait (servos).
    Land,
    /// Four water jets.
    Water,
}

/// State of a link the edge depends on (the camera, the MCU).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LinkState {
    Connected,
    /// Lost and being retried.
    Reconnecting,
    /// Not configured, or given up on.
    Disconnected,
}

/// Battery as reported by the MCU.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Battery {
    #[serde(deserialize_with = "finite::f32")]
    pub voltage_v: f32,
    /// 0..100 estimated from voltage, if the pack is known.
    #[serde(default, deserialize_with = "finite::option_f32")]
    pub percent: Option<f32>,
}

/// Rates of the edge's stages over the last second, frames per second.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StageRates {
    #[serde(deserialize_with = "finite::f32")]
    pub capture_fps: f32,
    #[serde(deserialize_with = "finite::f32")]
    pub detect_fps: f32,
    #[serde(deserialize_with = "finite::f32")]
    pub track_fps: f32,
    /// JPEG frames sent to the shore.
    #[serde(deserialize_with = "finite::f32")]
    pub stream_fps: f32,
}

/// The MCU link as one state, as the edge's supervision sees it
/// (`docs/mcu-protocol.md`, "Link health on the Pi").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum McuHealth {
    /// Valid frames arrive from the MCU.
    Connected,
    /// The device is open and the MCU not heard yet (at most the silence timeout).
    Connecting,
    /// No valid frame from the MCU for the silence timeout (300 ms): the edge sends
    /// no motion and keeps trying to restore contact.
    Unresponsive,
    /// The MCU restarted (its uptime went backwards); no motion until the wanted
    /// mode is back in force.
    Rebooted,
    /// No device open.
    Disconnected,
}

impl McuHealth {
    /// The state's name as the wire spells it (`snake_case`), for events and metrics.
    pub fn name(self) -> &'static str {
        match self {
            McuHealth::Connected => "connected",
            McuHealth::Connecting => "connecting",
            McuHealth::Unresponsive => "unresponsive",
            McuHealth::Rebooted => "rebooted",
            McuHealth::Disconnected => "disconnected",
        }
    }
}

/// The MCU link and what the MCU last said.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct McuStatus {
    pub link: LinkState,
    /// Mode the MCU reports in force.
    pub mode_in_force: Option<DriveMode>,
    /// The float switch: `true` when the hull is in water.
    pub in_water: Option<bool>,
    /// Actuator faults the MCU reports, by name.
    pub faults: Vec<String>,
    /// The link's health. Absent in older messages (read as `None`: unknown).
    #[serde(default)]
    pub health: Option<McuHealth>,
    /// The mode the edge wants in force; `None` when it wants the MCU stopped (or in
    /// older messages).
    #[serde(default)]
    pub mode_wanted: Option<DriveMode>,
    /// The MCU is known to be in the wanted state (mode, no stop latched); `None` in
    /// older messages.
    #[serde(default)]
    pub reconciled: Option<bool>,
    /// The MCU reports a latched Stop (released only by an accepted SetMode).
    #[serde(default)]
    pub stop_latched: Option<bool>,
    /// The MCU reports its watchdog stopped the actuators.
    #[serde(default)]
    pub watchdog_stopped: Option<bool>,
    /// Failed attempts to put the MCU in the wanted state, since the edge started.
    #[serde(default)]
    pub mode_failures: u64,
    /// Why the last attempt failed, until one succeeds.
    #[serde(default)]
    pub last_mode_error: Option<String>,
    /// Times the MCU was seen to restart, since the edge started.
    #[serde(default)]
    pub reboots: u64,
}

/// What the controller last asked the MCU for.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ControllerOutput {
    /// -1..1 of the mode's maximum yaw rate; positive turns right (clockwise from above).
    #[serde(deserialize_with = "finite::f32")]
    pub yaw_rate: f32,
    /// -1..1 of the mode's maximum forward speed.
    #[serde(deserialize_with = "finite::f32")]
    pub forward_speed: f32,
    /// Whether the controller is driving (a target is locked and nothing stops it).
    pub engaged: bool,
}

/// JPEG stream settings in force on the edge.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StreamSettings {
    /// Most frames per second sent; 0 pauses the stream.
    #[serde(deserialize_with = "finite::f32")]
    pub max_fps: f32,
    /// JPEG quality, 1..100.
    pub jpeg_quality: u8,
    /// Scale of the sent image relative to the captured one, (0, 1].
    #[serde(deserialize_with = "finite::f32")]
    pub scale: f32,
    /// Byte-rate budget of the JPEG payloads, kbit/s (1000 bit/s); 0 is no budget.
    /// A frame that does not fit is skipped. Absent in older messages (read as 0).
    #[serde(default)]
    pub max_kbps: u32,
}

/// The robot's state: published on `seatrack/<robot_id>/status` at 1 Hz and on change.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotStatus {
    pub robot_id: RobotId,
    /// Journal sequence number (shared with tracks and acks).
    pub seq: u64,
    pub sent_at_us: i64,
    pub mode: DriveMode,
    pub battery: Option<Battery>,
    pub rates: StageRates,
    pub camera: LinkState,
    pub mcu: McuStatus,
    pub controller: ControllerOutput,
    pub locked_track_id: Option<u32>,
    pub stream: StreamSettings,
    /// An operator `stop` is in force until `resume`.
    pub operator_stop: bool,
    /// A stop the edge made on its own, in force until the next operator contact;
    /// `None` when there is none. Absent in older messages (read as `None`).
    #[serde(default)]
    pub safety_stop: Option<SafetyStop>,
    /// Stream frames skipped because they did not fit `stream.max_kbps`, since the
    /// edge started. Absent in older messages (read as 0).
    #[serde(default)]
    pub frames_over_budget: u64,
}

/// Why the edge stopped the robot on its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SafetyStop {
    /// No operator contact (a command for this robot) for longer than the edge's
    /// `safety.stop_after_no_contact_s`.
    NoOperatorContact,
}

impl WireMessage for RobotStatus {
    const NAME: &'static str = "RobotStatus";
}

// ---------------------------------------------------------------------------
// Commands

/// Mode an operator may ask for; `auto` follows the float switch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModeRequest {
    Auto,
    Idle,
    Land,
    Water,
}

/// The largest frame byte-rate budget a `set_stream` may ask for, kbit/s (1 Gbit/s).
pub const MAX_STREAM_KBPS: u32 = 1_000_000;

/// A change to the stream settings; absent fields keep their value.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StreamChange {
    pub max_fps: Option<f32>,
    pub jpeg_quality: Option<u8>,
    pub scale: Option<f32>,
    /// Absent is `None` (keep), like the other fields; `None` is left out when
    /// encoding, so a change without a budget is the same JSON as before the field.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_kbps: Option<u32>,
}

/// What the operator wants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum CommandAction {
    /// Lock the candidate with this id.
    SelectTrack {
        track_id: u32,
    },
    /// Start tracking whatever is in this region.
    SelectRegion {
        bbox_norm: BoxNorm,
    },
    /// Drop the lock; the robot holds still.
    Release,
    /// Stop all actuators now, until `resume`.
    Stop,
    /// Lift an operator stop.
    Resume,
    SetMode {
        mode: ModeRequest,
    },
    SetStream {
        change: StreamChange,
    },
}

/// An operator command: published by the shore on `seatrack/<robot_id>/cmd`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Command {
    pub robot_id: RobotId,
    /// Chosen by the issuer, unique per command (a UUID is a good choice); 1..64 bytes.
    pub command_id: String,
    /// The operator's user name.
    pub issued_by: String,
    pub issued_at_us: i64,
    pub action: CommandAction,
}

impl WireMessage for Command {
    const NAME: &'static str = "Command";
}

/// Longest `command_id` a command may carry, in bytes.
pub const MAX_COMMAND_ID_BYTES: usize = 64;

/// Why the edge refused a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RejectReason {
    /// `select_track` named a track the edge does not have.
    UnknownTrack,
    /// `select_region` box is empty, not finite, or outside 0..1.
    RegionOutOfBounds,
    /// Issued too long ago, or for another robot.
    StaleCommand,
    /// A field is out of its range.
    InvalidArgument,
    /// The robot cannot do it now (e.g. an operator stop is in force).
    Unavailable,
}

/// A refused command: why (the code clients act on) and a detail for people; what
/// [`AckOutcome::Rejected`] carries on the wire. Displays as its detail.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{detail}")]
pub struct Rejection {
    pub reason: RejectReason,
    pub detail: String,
}

impl Rejection {
    pub fn new(reason: RejectReason, detail: impl Into<String>) -> Rejection {
        Rejection {
            reason,
            detail: detail.into(),
        }
    }
}

impl From<Rejection> for AckOutcome {
    fn from(rejection: Rejection) -> AckOutcome {
        AckOutcome::Rejected {
            reason: rejection.reason,
            detail: rejection.detail,
        }
    }
}

impl Command {
    /// Checks the command's own fields (what the edge can check without its state).
    pub fn validate(&self) -> Result<(), Rejection> {
        if self.command_id.is_empty() || self.command_id.len() > MAX_COMMAND_ID_BYTES {
            return Err(Rejection::new(
                RejectReason::InvalidArgument,
                "command_id must be 1..64 bytes",
            ));
        }
        match &self.action {
            CommandAction::SelectRegion { bbox_norm } if !bbox_norm.is_within_image() => {
                Err(Rejection::new(
                    RejectReason::RegionOutOfBounds,
                    "region must have a positive size and lie within 0..1",
                ))
            }
            CommandAction::SetStream { change } => change.validate(),
            _ => Ok(()),
        }
    }
}

impl StreamChange {
    fn validate(&self) -> Result<(), Rejection> {
        let invalid = |detail: &str| Err(Rejection::new(RejectReason::InvalidArgument, detail));
        if let Some(fps) = self.max_fps
            && !(fps.is_finite() && (0.0..=60.0).contains(&fps))
        {
            return invalid("max_fps must be within 0..60");
        }
        if let Some(quality) = self.jpeg_quality
            && !(1..=100).contains(&quality)
        {
            return invalid("jpeg_quality must be within 1..100");
        }
        if let Some(scale) = self.scale
            && !(scale.is_finite() && scale > 0.0 && scale <= 1.0)
        {
            return invalid("scale must be within (0, 1]");
        }
        if let Some(kbps) = self.max_kbps
            && kbps > MAX_STREAM_KBPS
        {
            return invalid("max_kbps must be within 0..1000000 (0: no budget)");
        }
        Ok(())
    }
}

/// The edge's answer to a command, accepted or not.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum AckOutcome {
    Accepted,
    Rejected {
        reason: RejectReason,
        detail: String,
    },
}

/// Published by the edge on `seatrack/<robot_id>/ack` for every command it receives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CommandAck {
    pub robot_id: RobotId,
    /// Journal sequence number.
    pub seq: u64,
    pub command_id: String,
    pub acked_at_us: i64,
    pub outcome: AckOutcome,
}

impl WireMessage for CommandAck {
    const NAME: &'static str = "CommandAck";
}

// ---------------------------------------------------------------------------
// Journal

/// What one journal entry holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", content = "body", rename_all = "snake_case")]
pub enum JournalRecord {
    Track(TrackUpdate),
    Status(RobotStatus),
    Command(Command),
    Ack(CommandAck),
}

/// One entry of the edge's journal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JournalEntry {
    /// Unique, increasing per robot; equals the `seq` of the record where it has one.
    pub seq: u64,
    pub recorded_at_us: i64,
    pub record: JournalRecord,
}

/// The reply to a journal query on `seatrack/<robot_id>/journal?since=<seq>;limit=<n>`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JournalPage {
    pub robot_id: RobotId,
    /// Entries with `seq >= since`, in order, at most `limit`.
    pub entries: Vec<JournalEntry>,
    /// Oldest sequence number still held; older ones were dropped by the caps.
    pub first_available_seq: u64,
    /// Entries dropped by the caps since the journal was created.
    pub dropped: u64,
    /// Where the next query should start if this page was cut by `limit`.
    pub next_since: Option<u64>,
}

impl WireMessage for JournalPage {
    const NAME: &'static str = "JournalPage";
}

/// The reply to a count query on
/// `seatrack/<robot_id>/journal?since=<seq>;until=<seq>;count=1`: how many track and
/// ack entries the journal holds in `[since, until)`, without the entries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JournalCount {
    pub robot_id: RobotId,
    /// The range counted: `since` inclusive, `until` exclusive (the journal's next
    /// sequence number when the query named none).
    pub since: u64,
    pub until: u64,
    /// `Track` entries held in the range.
    pub tracks: u64,
    /// `Ack` entries held in the range.
    pub acks: u64,
    /// Oldest sequence number still held; a range starting below it lost entries.
    pub first_available_seq: u64,
    /// Entries dropped by the caps since the journal was created.
    pub dropped: u64,
}

impl WireMessage for JournalCount {
    const NAME: &'static str = "JournalCount";
}

/// The parameters of a journal page query.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JournalQuery {
    pub since: u64,
    pub limit: u32,
}

/// The parameters of a journal count query (`count=1`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JournalCountQuery {
    pub since: u64,
    /// Exclusive; `None`: to the journal's end.
    pub until: Option<u64>,
}

/// What a journal query asks for: a page of entries or a count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JournalRequest {
    Page(JournalQuery),
    Count(JournalCountQuery),
}

impl JournalRequest {
    /// Parses Zenoh selector parameters: `since=42;limit=500` asks for a page,
    /// `since=42;until=90;count=1` for a count (`&` also separates).
    pub fn parse(parameters: &str) -> Result<Self, JournalQueryError> {
        let mut since = 0;
        let mut limit = None;
        let mut until = None;
        let mut count = false;
        let number = |name: &'static str, value: &str| {
            value
                .parse::<u64>()
                .map_err(|_| JournalQueryError::NotANumber {
                    name,
                    value: value.to_owned(),
                })
        };
        for pair in parameters.split([';', '&']).filter(|pair| !pair.is_empty()) {
            let (name, value) = pair.split_once('=').unwrap_or((pair, ""));
            match name {
                "since" => since = number("since", value)?,
                "limit" => {
                    let parsed = u32::try_from(number("limit", value)?).unwrap_or(u32::MAX);
                    if parsed == 0 || parsed > JournalQuery::MAX_LIMIT {
                        return Err(JournalQueryError::LimitOutOfRange);
                    }
                    limit = Some(parsed);
                }
                "until" => until = Some(number("until", value)?),
                "count" => {
                    if value != "1" {
                        return Err(JournalQueryError::CountMode(value.to_owned()));
                    }
                    count = true;
                }
                other => return Err(JournalQueryError::UnknownParameter(other.to_owned())),
            }
        }
        if count {
            if limit.is_some() {
                return Err(JournalQueryError::LimitOnCount);
            }
            if let Some(until) = until
                && until <= since
            {
                return Err(JournalQueryError::EmptyRange { since, until });
            }
            return Ok(JournalRequest::Count(JournalCountQuery { since, until }));
        }
        if until.is_some() {
            return Err(JournalQueryError::UntilWithoutCount);
        }
        Ok(JournalRequest::Page(JournalQuery {
            since,
            limit: limit.unwrap_or(JournalQuery::DEFAULT_LIMIT),
        }))
    }
}

/// What a journal query's numeric parameter `name` counts: `limit` entries, the
/// others sequence numbers.
fn number_kind(name: &str) -> &'static str {
    if name == "limit" {
        "count"
    } else {
        "sequence number"
    }
}

/// Why a journal query's selector parameters were refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum JournalQueryError {
    #[error("{name}={value:?} is not a {}", number_kind(.name))]
    NotANumber { name: &'static str, value: String },
    #[error("limit must be within 1..{}", JournalQuery::MAX_LIMIT)]
    LimitOutOfRange,
    #[error("count={0:?}: the only count mode is count=1")]
    CountMode(String),
    #[error("unknown journal query parameter {0:?}")]
    UnknownParameter(String),
    #[error("limit does not apply to a count query (count=1)")]
    LimitOnCount,
    #[error("until={until} must be greater than since={since}")]
    EmptyRange { since: u64, until: u64 },
    #[error("until is only accepted with count=1")]
    UntilWithoutCount,
    #[error("count=1 asks for a JournalCount, not a page")]
    CountNotPage,
}

impl JournalQuery {
    pub const DEFAULT_LIMIT: u32 = 1000;
    pub const MAX_LIMIT: u32 = 10_000;

    /// Parses the parameters of a page query such as `since=42;limit=500` (see
    /// [`JournalRequest::parse`]); a count query is refused.
    pub fn parse(parameters: &str) -> Result<Self, JournalQueryError> {
        match JournalRequest::parse(parameters)? {
            JournalRequest::Page(query) => Ok(query),
            JournalRequest::Count(_) => Err(JournalQueryError::CountNotPage),
        }
    }

    /// The selector parameters for this query.
    pub fn to_parameters(&self) -> String {
        format!("since={};limit={}", self.since, self.limit)
    }
}

impl JournalCountQuery {
    /// The selector parameters for this query.
    pub fn to_parameters(&self) -> String {
        match self.until {
            Some(until) => format!("since={};until={until};count=1", self.since),
            None => format!("since={};count=1", self.since),
        }
    }
}

pub mod examples;

#[cfg(test)]
mod tests;
