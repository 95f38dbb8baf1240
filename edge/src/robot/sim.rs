//! The simulated MCU and robot: what the STM32 firmware does per `docs/mcu-protocol.md`
//! (watchdog stop, acks and nacks, telemetry at 10 Hz, the float switch) plus simple
//! kinematics for the land gait and the water jets, in a world with a shoreline.
//!
//! [`SimMcu`] is the pure core: bytes and virtual time in, reply bytes and a pose out;
//! the closed-loop scenario steps it directly. [`spawn`] runs it as a task over any
//! [`Transport`] (a pty for `seatrack mcu-sim --pty`, an in-process channel for tests)
//! on tokio's clock, so tests run it on the paused clock.
//!
//! World frame: x east, y north, metres; `heading_rad` clockwise from north (the sign
//! of a positive yaw rate). Water lies north of the shoreline (`y >= shoreline_y_m`).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::mcu::{
    self, Accept, Decoded, Decoder, Drive, Faults, Frame, Message, MessageType, Mode, NackReason,
    Telemetry,
};
use super::transport::{BoxFuture, Connector, Transport, TransportError, channel_pair};

/// Default watchdog: actuators stop after this long without a valid frame.
pub const DEFAULT_WATCHDOG: Duration = Duration::from_millis(500);
/// Telemetry period (10 Hz).
pub const TELEMETRY_PERIOD: Duration = Duration::from_millis(100);
/// Kinematics integration step.
pub const PHYSICS_STEP: Duration = Duration::from_millis(5);

/// What a mode can do at most.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModeLimits {
    pub max_yaw_rate_dps: f32,
    pub max_speed_mps: f32,
    /// First-order actuator lag, seconds (the gait and the jets do not respond at once).
    pub response_s: f32,
}

/// The robot's position and heading in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub x_m: f64,
    pub y_m: f64,
    /// Clockwise from north, radians.
    pub heading_rad: f64,
}

/// Simulator settings.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    pub watchdog: Duration,
    pub land: ModeLimits,
    pub water: ModeLimits,
    /// Water lies north of this line (y >= it).
    pub shoreline_y_m: f64,
    pub start: Pose,
    pub battery_mv: u16,
    /// Actuator faults present from the start.
    pub faults: Faults,
    /// Faults injected at set times (`seatrack mcu-sim --fault`), virtual time since start.
    pub schedule: Vec<ScheduledFault>,
}

/// A fault the simulator can be told to show, to exercise the Pi's supervision.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// The MCU sends nothing (no Telemetry, Acks or Heartbeats), as with a broken TX
    /// line, but still obeys what it receives.
    Silent,
    /// The MCU reboots: mode idle, uptime 0, no flags, counters zero, watchdog unarmed.
    Reboot,
    /// SetMode to this mode is answered Nack `refused`.
    Refuse(Mode),
    /// Telemetry reports these fault bits (a jet fault also refuses water, a servo
    /// fault land, as real faults do).
    Flag(Faults),
}

/// A [`Fault`] from `at` (virtual time since start), for `lasting` or for good.
/// A reboot happens once, at `at`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScheduledFault {
    pub fault: Fault,
    pub at: Duration,
    pub lasting: Option<Duration>,
}

impl ScheduledFault {
    fn active_at(&self, now: Duration) -> bool {
        now >= self.at && self.lasting.is_none_or(|d| now < self.at + d)
    }
}

/// Why a `--fault` argument was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "bad fault {spec:?}: {reason} (expected KIND[=ARG][@START][+DURATION], e.g. silent@5s+8s, reboot@20s, refuse=water@0s+3s, flag=jet_2@10s)"
)]
pub struct FaultSpecError {
    pub spec: String,
    pub reason: String,
}

fn parse_duration(text: &str) -> Option<Duration> {
    let (number, scale) = if let Some(ms) = text.strip_suffix("ms") {
        (ms, 1e-3)
    } else if let Some(s) = text.strip_suffix('s') {
        (s, 1.0)
    } else {
        (text, 1.0)
    };
    let value: f64 = number.parse().ok()?;
    (value.is_finite() && value >= 0.0 && value * scale < 1e9)
        .then(|| Duration::from_secs_f64(value * scale))
}

impl std::str::FromStr for ScheduledFault {
    type Err = FaultSpecError;

    /// `KIND[=ARG][@START][+DURATION]`: `silent`, `reboot`, `refuse=idle|land|water`,
    /// `flag=NAME[,NAME...]` (fault names as Telemetry reports them: `servo`, `jet_1`..
    /// `jet_4`, `undervoltage`, `overcurrent`, `bit<N>`); times like `5s`, `1.5s`, `300ms`.
    fn from_str(spec: &str) -> Result<ScheduledFault, FaultSpecError> {
        let error = |reason: &str| FaultSpecError {
            spec: spec.to_owned(),
            reason: reason.to_owned(),
        };
        let (head, lasting) = match spec.split_once('+') {
            Some((head, d)) => (
                head,
                Some(parse_duration(d).ok_or_else(|| error("the duration is not a time"))?),
            ),
            None => (spec, None),
        };
        let (kind, at) = match head.split_once('@') {
            Some((kind, at)) => (
                kind,
                parse_duration(at).ok_or_else(|| error("the start is not a time"))?,
            ),
            None => (head, Duration::ZERO),
        };
        let (name, arg) = match kind.split_once('=') {
            Some((name, arg)) => (name, Some(arg)),
            None => (kind, None),
        };
        let fault = match (name, arg) {
            ("silent", None) => Fault::Silent,
            ("reboot", None) => {
                if lasting.is_some() {
                    return Err(error("a reboot has no duration"));
                }
                Fault::Reboot
            }
            ("refuse", Some(mode)) => Fault::Refuse(match mode {
                "idle" => Mode::Idle,
                "land" => Mode::Land,
                "water" => Mode::Water,
                _ => return Err(error("the mode is not idle, land or water")),
            }),
            ("flag", Some(names)) => {
                let mut bits = 0u16;
                for name in names.split(',') {
                    bits |= Faults::from_name(name)
                        .ok_or_else(|| error("unknown fault flag name"))?
                        .0;
                }
                Fault::Flag(Faults(bits))
            }
            ("silent" | "reboot", Some(_)) => return Err(error("this fault takes no argument")),
            ("refuse" | "flag", None) => return Err(error("this fault needs =ARG")),
            _ => return Err(error("unknown fault kind")),
        };
        Ok(ScheduledFault { fault, at, lasting })
    }
}

/// Faults in force now (from the schedule or set by hand).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Injected {
    silent: bool,
    /// Bit `mode as u8` set: SetMode to that mode is refused.
    refused: u8,
    flags: u16,
}

impl Injected {
    fn with(mut self, fault: Fault) -> Injected {
        match fault {
            Fault::Silent => self.silent = true,
            Fault::Reboot => {}
            Fault::Refuse(mode) => self.refused |= 1 << mode as u8,
            Fault::Flag(faults) => self.flags |= faults.0,
        }
        self
    }
}

/// Land: the walking gait turns quickly but is slow; water: the jets are faster
/// ahead but turn slowly and respond sluggishly.
pub const DEFAULT_LAND: ModeLimits = ModeLimits {
    max_yaw_rate_dps: 60.0,
    max_speed_mps: 0.3,
    response_s: 0.1,
};
pub const DEFAULT_WATER: ModeLimits = ModeLimits {
    max_yaw_rate_dps: 30.0,
    max_speed_mps: 0.8,
    response_s: 0.3,
};

impl Default for SimConfig {
    fn default() -> SimConfig {
        SimConfig {
            watchdog: DEFAULT_WATCHDOG,
            land: DEFAULT_LAND,
            water: DEFAULT_WATER,
            shoreline_y_m: 4.0,
            start: Pose {
                x_m: 0.0,
                y_m: 0.0,
                heading_rad: 0.0,
            },
            battery_mv: 11_800,
            faults: Faults::default(),
            schedule: Vec::new(),
        }
    }
}

/// Counters of what the simulated MCU received.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SimCounters {
    pub frames: u64,
    pub drives: u64,
    pub heartbeats: u64,
    pub acks_sent: u64,
    pub nacks_sent: u64,
    /// Frames refused: corrupt ones (Telemetry's `rx_errors`) and intact ones Nacked.
    pub bad_frames: u64,
    /// Drives received in mode idle (or while stopped), discarded by the spec.
    pub drives_discarded: u64,
    /// Reboots (injected) since the simulator started.
    pub reboots: u64,
}

/// The simulated MCU and robot; time is virtual, since the simulator started.
#[derive(Debug)]
pub struct SimMcu {
    config: SimConfig,
    decoder: Decoder,
    seq_out: u16,
    mode: Mode,
    drive: Drive,
    last_valid_at: Duration,
    watchdog_armed: bool,
    watchdog_stopped: bool,
    watchdog_fired_at: Option<Duration>,
    stop_latched: bool,
    watchdog_trips: u16,
    pose: Pose,
    yaw_rate_dps: f32,
    speed_mps: f32,
    now: Duration,
    /// Virtual time of the last boot: `uptime_ms` counts from here.
    booted_at: Duration,
    counters: SimCounters,
    faults: Faults,
    /// Faults set by hand ([`SimMcu::inject`]).
    manual: Injected,
    /// Faults in force: `manual` and the schedule's active ones.
    injected: Injected,
    /// Which scheduled faults were active at the last step.
    schedule_active: Vec<bool>,
}

impl SimMcu {
    pub fn new(config: SimConfig) -> SimMcu {
        SimMcu {
            decoder: Decoder::accepting(Accept::FromPi),
            seq_out: 0,
            mode: Mode::Idle,
            drive: Drive::still(config.land.max_yaw_rate_dps, config.land.max_speed_mps),
            last_valid_at: Duration::ZERO,
            watchdog_armed: false,
            watchdog_stopped: false,
            watchdog_fired_at: None,
            stop_latched: false,
            watchdog_trips: 0,
            pose: config.start,
            yaw_rate_dps: 0.0,
            speed_mps: 0.0,
            now: Duration::ZERO,
            booted_at: Duration::ZERO,
            counters: SimCounters::default(),
            faults: config.faults,
            manual: Injected::default(),
            injected: Injected::default(),
            schedule_active: vec![false; config.schedule.len()],
            config,
        }
    }

    /// Turns a fault on or off by hand (a reboot happens at once when turned on).
    pub fn inject(&mut self, fault: Fault, on: bool) {
        if fault == Fault::Reboot {
            if on {
                self.reboot();
            }
            return;
        }
        let mut manual = Injected::default();
        // Rebuild the manual set from what it holds, with `fault` switched.
        let held = [
            (self.manual.silent, Fault::Silent),
            (self.manual.refused & 1 != 0, Fault::Refuse(Mode::Idle)),
            (self.manual.refused & 2 != 0, Fault::Refuse(Mode::Land)),
            (self.manual.refused & 4 != 0, Fault::Refuse(Mode::Water)),
        ];
        for (present, f) in held {
            if present && f != fault {
                manual = manual.with(f);
            }
        }
        let flags = match fault {
            Fault::Flag(faults) if on => self.manual.flags | faults.0,
            Fault::Flag(faults) => self.manual.flags & !faults.0,
            _ => self.manual.flags,
        };
        manual.flags = flags;
        if on && !matches!(fault, Fault::Flag(_)) {
            manual = manual.with(fault);
        }
        self.manual = manual;
        self.refresh_injected();
    }

    fn refresh_injected(&mut self) {
        let mut injected = self.manual;
        for (scheduled, active) in self.config.schedule.iter().zip(&self.schedule_active) {
            if *active {
                injected = injected.with(scheduled.fault);
            }
        }
        if injected.silent != self.injected.silent {
            tracing::info!(silent = injected.silent, "mcu-sim fault: silence");
        }
        self.injected = injected;
    }

    /// Applies the schedule's faults that start or end by `self.now`.
    fn apply_schedule(&mut self) {
        let mut changed = false;
        for i in 0..self.config.schedule.len() {
            let scheduled = self.config.schedule[i];
            let active = scheduled.active_at(self.now);
            if active != self.schedule_active[i] {
                self.schedule_active[i] = active;
                changed = true;
                if active && scheduled.fault == Fault::Reboot {
                    self.reboot();
                }
            }
        }
        if changed {
            self.refresh_injected();
        }
    }

    /// What a power cycle of the MCU does: mode idle, actuators stopped, uptime from
    /// zero, no flags, watchdog unarmed, counters and sequence numbers from zero.
    pub fn reboot(&mut self) {
        tracing::info!(at_ms = self.now.as_millis() as u64, "mcu-sim rebooted");
        self.decoder = Decoder::accepting(Accept::FromPi);
        self.seq_out = 0;
        self.stop_actuators();
        self.watchdog_armed = false;
        self.watchdog_stopped = false;
        self.stop_latched = false;
        self.watchdog_trips = 0;
        self.booted_at = self.now;
        self.counters.reboots += 1;
    }

    pub fn pose(&self) -> Pose {
        self.pose
    }

    /// The float switch.
    pub fn in_water(&self) -> bool {
        self.pose.y_m >= self.config.shoreline_y_m
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    pub fn counters(&self) -> SimCounters {
        self.counters
    }

    /// The last drive command accepted (latest wins), zeroed by a stop or the watchdog.
    pub fn drive(&self) -> Drive {
        self.drive
    }

    /// When the watchdog last fired, virtual time.
    pub fn watchdog_fired_at(&self) -> Option<Duration> {
        self.watchdog_fired_at
    }

    /// When the last valid frame arrived, virtual time.
    pub fn last_valid_at(&self) -> Duration {
        self.last_valid_at
    }

    /// When the watchdog fires unless a valid frame arrives first (`None` before the
    /// first frame, or while it is already stopped).
    pub fn watchdog_deadline(&self) -> Option<Duration> {
        self.watchdog_armed
            .then(|| self.last_valid_at + self.config.watchdog)
    }

    pub fn set_faults(&mut self, faults: Faults) {
        self.faults = faults;
    }

    /// Faults as Telemetry reports them: the hardware's and the injected flags.
    pub fn faults(&self) -> Faults {
        Faults(self.faults.0 | self.injected.flags)
    }

    /// Whether the MCU is sending nothing (an injected silence).
    pub fn silent(&self) -> bool {
        self.injected.silent
    }

    /// The motion the actuators produce now (lagging the command), degrees per second
    /// and metres per second. Telemetry reports the command, not this.
    pub fn actual_motion(&self) -> (f32, f32) {
        (self.yaw_rate_dps, self.speed_mps)
    }

    pub fn set_pose(&mut self, pose: Pose) {
        self.pose = pose;
    }

    fn limits(&self) -> ModeLimits {
        match self.mode {
            Mode::Water => self.config.water,
            _ => self.config.land,
        }
    }

    fn send(&mut self, message: Message, out: &mut Vec<u8>) {
        if self.injected.silent {
            return;
        }
        mcu::encode(self.seq_out, &message, out);
        self.seq_out = self.seq_out.wrapping_add(1);
        match message {
            Message::Ack { .. } => self.counters.acks_sent += 1,
            Message::Nack { .. } => self.counters.nacks_sent += 1,
            _ => {}
        }
    }

    /// Feeds received bytes at virtual time `now`; replies are appended to `out`.
    pub fn receive(&mut self, bytes: &[u8], now: Duration, out: &mut Vec<u8>) {
        self.advance(now, out);
        self.decoder.push(bytes);
        loop {
            match self.decoder.next_frame() {
                Decoded::Incomplete => break,
                Decoded::Bad(error) => {
                    // Counted here; only corrupt ones count in Telemetry's rx_errors.
                    self.counters.bad_frames += 1;
                    tracing::debug!(%error, "mcu-sim refused a frame");
                    if let Some(nack) = error.nack() {
                        self.send(nack, out);
                    }
                }
                Decoded::Frame(frame) => self.handle(frame, out),
            }
        }
    }

    fn handle(&mut self, frame: Frame, out: &mut Vec<u8>) {
        self.counters.frames += 1;
        self.last_valid_at = self.now;
        self.watchdog_armed = true;
        let ack = Message::Ack {
            seq: frame.seq,
            message_type: frame.message.message_type() as u8,
        };
        match frame.message {
            Message::Heartbeat { .. } => {
                self.counters.heartbeats += 1;
                let uptime_ms = self.uptime_ms();
                self.send(Message::Heartbeat { uptime_ms }, out);
            }
            Message::Drive(drive) => {
                self.counters.drives += 1;
                // In idle (which a latched Stop and the watchdog imply) a Drive is
                // discarded: re-arming starts from a still robot, never from a Drive
                // sent before the stop.
                if self.mode == Mode::Idle {
                    self.counters.drives_discarded += 1;
                } else {
                    self.drive = drive;
                }
            }
            Message::SetMode(mode) => {
                let faults = self.faults().0;
                let blocked = self.injected.refused & (1 << mode as u8) != 0
                    || match mode {
                        Mode::Land => faults & Faults::SERVO != 0,
                        Mode::Water => {
                            faults & (Faults::JET_1 | Faults::JET_2 | Faults::JET_3 | Faults::JET_4)
                                != 0
                        }
                        Mode::Idle => false,
                    };
                if blocked {
                    let nack = Message::Nack {
                        seq: frame.seq,
                        message_type: MessageType::SetMode as u8,
                        reason: NackReason::Refused,
                    };
                    self.send(nack, out);
                } else {
                    if mode != self.mode {
                        tracing::info!(?mode, "mcu-sim mode changed");
                    }
                    self.mode = mode;
                    self.stop_latched = false;
                    self.watchdog_stopped = false;
                    self.send(ack, out);
                }
            }
            Message::Stop => {
                self.stop_actuators();
                self.stop_latched = true;
                self.send(ack, out);
            }
            // Messages only the MCU sends: the decoder (Accept::FromPi) refuses them
            // as unknown types before their length is checked, so none gets here.
            Message::Ack { .. } | Message::Nack { .. } | Message::Telemetry(_) => {
                let nack = Message::Nack {
                    seq: frame.seq,
                    message_type: frame.message.message_type() as u8,
                    reason: NackReason::UnknownType,
                };
                self.send(nack, out);
            }
        }
    }

    fn stop_actuators(&mut self) {
        self.drive = Drive::still(self.drive.max_yaw_rate_dps, self.drive.max_speed_mps);
        self.mode = Mode::Idle;
        self.yaw_rate_dps = 0.0;
        self.speed_mps = 0.0;
    }

    /// Runs the watchdog and the kinematics up to virtual time `now`. When the watchdog
    /// fires it stops at exactly its deadline and a telemetry frame reporting it is
    /// appended to `out`.
    pub fn advance(&mut self, now: Duration, out: &mut Vec<u8>) {
        self.apply_schedule();
        while self.now < now {
            let mut step_end = (self.now + PHYSICS_STEP).min(now);
            if let Some(deadline) = self.watchdog_deadline() {
                step_end = step_end.min(deadline.max(self.now));
            }
            let dt = (step_end - self.now).as_secs_f32();
            self.integrate(dt);
            self.now = step_end;
            self.apply_schedule();
            if self
                .watchdog_deadline()
                .is_some_and(|deadline| self.now >= deadline)
            {
                self.watchdog_armed = false;
                self.watchdog_stopped = true;
                self.watchdog_trips = self.watchdog_trips.wrapping_add(1);
                self.watchdog_fired_at = Some(self.now);
                self.stop_actuators();
                tracing::info!(
                    at_ms = self.now.as_millis() as u64,
                    "mcu-sim watchdog stopped the actuators"
                );
                let telemetry = self.telemetry();
                self.send(Message::Telemetry(telemetry), out);
            }
        }
    }

    fn integrate(&mut self, dt: f32) {
        if dt <= 0.0 {
            return;
        }
        let limits = self.limits();
        let (target_yaw, target_speed) = match self.mode {
            Mode::Idle => (0.0, 0.0),
            mode => {
                let max_yaw = self.drive.max_yaw_rate_dps.min(limits.max_yaw_rate_dps);
                let mut max_speed = self.drive.max_speed_mps.min(limits.max_speed_mps);
                // The gait barely moves a floating hull, and jets do nothing on land.
                if (mode == Mode::Water) != self.in_water() {
                    max_speed *= 0.1;
                }
                (
                    self.drive.yaw_rate * max_yaw,
                    self.drive.forward_speed * max_speed,
                )
            }
        };
        let alpha = (dt / limits.response_s.max(1e-3)).min(1.0);
        self.yaw_rate_dps += (target_yaw - self.yaw_rate_dps) * alpha;
        self.speed_mps += (target_speed - self.speed_mps) * alpha;
        let heading = self.pose.heading_rad + f64::from(self.yaw_rate_dps.to_radians() * dt);
        self.pose.heading_rad = heading.rem_euclid(std::f64::consts::TAU);
        let distance = f64::from(self.speed_mps * dt);
        self.pose.x_m += distance * heading.sin();
        self.pose.y_m += distance * heading.cos();
    }

    /// Milliseconds since the last boot (wraps, as the firmware's counter does).
    pub fn uptime_ms(&self) -> u32 {
        (self.now - self.booted_at).as_millis() as u32
    }

    /// The command the actuators are given now, per the spec: the stored Drive scaled
    /// by the lower of its limits and the mode's, zero in idle. Not measured motion.
    fn commanded(&self) -> (f32, f32) {
        if self.mode == Mode::Idle {
            return (0.0, 0.0);
        }
        let limits = self.limits();
        (
            self.drive.yaw_rate * self.drive.max_yaw_rate_dps.min(limits.max_yaw_rate_dps),
            self.drive.forward_speed * self.drive.max_speed_mps.min(limits.max_speed_mps),
        )
    }

    /// What the MCU reports now.
    pub fn telemetry(&self) -> Telemetry {
        let (yaw_rate_dps, forward_speed_mps) = self.commanded();
        Telemetry {
            uptime_ms: self.uptime_ms(),
            battery_mv: self.config.battery_mv,
            in_water: self.in_water(),
            watchdog_stopped: self.watchdog_stopped,
            stop_latched: self.stop_latched,
            mode_in_force: self.mode,
            faults: self.faults(),
            yaw_rate_dps,
            forward_speed_mps,
            watchdog_trips: self.watchdog_trips,
            // Corrupt frames only (checks 1-4); Nacked frames are not receive errors.
            rx_errors: self.decoder.stats().corrupt_frames as u16,
        }
    }

    /// Appends a telemetry frame to `out` (the 10 Hz report).
    pub fn send_telemetry(&mut self, out: &mut Vec<u8>) {
        let telemetry = self.telemetry();
        self.send(Message::Telemetry(telemetry), out);
    }
}

// ---------------------------------------------------------------------------
// The simulator as a task

/// What the simulator task shows the outside (tests, the synthetic camera).
#[derive(Debug, Clone, PartialEq)]
pub struct SimSnapshot {
    pub pose: Pose,
    pub telemetry: Telemetry,
    pub drive: Drive,
    pub counters: SimCounters,
    /// The motion the actuators produce (lagging the commanded rates Telemetry reports),
    /// degrees per second and metres per second.
    pub actual_yaw_rate_dps: f32,
    pub actual_speed_mps: f32,
    /// The MCU is sending nothing (an injected silence).
    pub silent: bool,
    /// When the watchdog last fired and when the last valid frame before it came, on tokio's clock.
    pub watchdog_fired_at: Option<Instant>,
    pub last_valid_frame_at: Option<Instant>,
    /// A transport is attached and open.
    pub connected: bool,
}

enum SimControl {
    Attach(Box<dyn Transport>),
    /// Drops the attached transport (the cable was pulled).
    Detach,
    SetFaults(Faults),
    SetPose(Pose),
    /// Answered once applied, so what the caller sends next meets the fault.
    Inject(Fault, bool, tokio::sync::oneshot::Sender<()>),
}

/// A view of a running simulator and its controls; cheap to clone, so a test or the
/// demo can watch (and fault) the simulated robot inside a running edge service.
#[derive(Clone)]
pub struct SimProbe {
    snapshot: watch::Receiver<SimSnapshot>,
    control: mpsc::Sender<SimControl>,
    /// The simulated cable to the Pi: while unplugged, nothing can attach.
    plugged: Arc<AtomicBool>,
}

impl SimProbe {
    /// The latest state, updated every physics step.
    pub fn snapshot(&self) -> SimSnapshot {
        self.snapshot.borrow().clone()
    }

    /// A receiver to watch the state (e.g. the robot's pose for a camera).
    pub fn watch(&self) -> watch::Receiver<SimSnapshot> {
        self.snapshot.clone()
    }

    /// Plugs a new transport in (the Pi reconnected), replacing the old one.
    pub async fn attach(&self, transport: Box<dyn Transport>) {
        // A closed channel means the task ended (cancelled): nothing to attach to.
        let _ = self.control.send(SimControl::Attach(transport)).await;
    }

    pub async fn set_faults(&self, faults: Faults) {
        let _ = self.control.send(SimControl::SetFaults(faults)).await;
    }

    pub async fn set_pose(&self, pose: Pose) {
        let _ = self.control.send(SimControl::SetPose(pose)).await;
    }

    /// Turns an injected fault on or off ([`SimMcu::inject`]); `Fault::Reboot` with
    /// `true` reboots the MCU at once.
    pub async fn inject(&self, fault: Fault, on: bool) {
        let (applied, done) = tokio::sync::oneshot::channel();
        if self
            .control
            .send(SimControl::Inject(fault, on, applied))
            .await
            .is_ok()
        {
            // The simulator applies it between frames; an ended simulator drops it.
            let _ = done.await;
        }
    }

    /// Pulls the cable (`false`: the attached transport is dropped, so the Pi sees the
    /// device gone, and no transport attaches until it is plugged back) or plugs it in.
    pub async fn set_plugged(&self, plugged: bool) {
        self.plugged.store(plugged, Ordering::SeqCst);
        if !plugged {
            let _ = self.control.send(SimControl::Detach).await;
        }
    }

    pub fn plugged(&self) -> bool {
        self.plugged.load(Ordering::SeqCst)
    }
}

/// The in-process simulator as a device the Pi can open again and again: each
/// `connect` plugs a fresh channel pair into the simulator, and fails while the cable
/// is pulled ([`SimProbe::set_plugged`]), as opening an unplugged serial port does.
pub struct SimConnector {
    probe: SimProbe,
}

impl SimConnector {
    pub fn new(probe: SimProbe) -> SimConnector {
        SimConnector { probe }
    }
}

impl Connector for SimConnector {
    fn connect(&self) -> BoxFuture<'_, Result<Box<dyn Transport>, TransportError>> {
        Box::pin(async move {
            if !self.probe.plugged() {
                return Err(TransportError::Open {
                    device: self.device(),
                    source: std::io::Error::new(
                        std::io::ErrorKind::NotFound,
                        "the simulated mcu is unplugged",
                    ),
                });
            }
            let (pi_end, mcu_end) = channel_pair("sim");
            self.probe.attach(Box::new(mcu_end)).await;
            Ok(Box::new(pi_end) as Box<dyn Transport>)
        })
    }

    fn device(&self) -> String {
        "channel:sim".to_owned()
    }
}

/// A running simulator: its probe (through `Deref`) and its task.
pub struct SimHandle {
    probe: SimProbe,
    task: JoinHandle<()>,
}

impl std::ops::Deref for SimHandle {
    type Target = SimProbe;
    fn deref(&self) -> &SimProbe {
        &self.probe
    }
}

impl SimHandle {
    /// A clone of the probe, to hand out.
    pub fn probe(&self) -> SimProbe {
        self.probe.clone()
    }

    /// Waits for the task to end (after its cancellation token fired).
    pub async fn join(self) {
        let _ = self.task.await;
    }
}

/// Runs the simulator over `transport` until `cancel` fires. Telemetry goes out every
/// 100 ms while a transport is attached; physics and the watchdog run regardless
/// (the MCU keeps running when the Pi goes away).
pub fn spawn(
    transport: Option<Box<dyn Transport>>,
    config: SimConfig,
    cancel: CancellationToken,
) -> SimHandle {
    let started = Instant::now();
    let core = SimMcu::new(config);
    let initial = snapshot_of(&core, started, transport.is_some());
    let (snapshot_tx, snapshot_rx) = watch::channel(initial);
    let (control_tx, control_rx) = mpsc::channel(8);
    let plugged = Arc::new(AtomicBool::new(true));
    let task = tokio::spawn(run(
        core,
        transport,
        started,
        snapshot_tx,
        control_rx,
        plugged.clone(),
        cancel,
    ));
    SimHandle {
        probe: SimProbe {
            snapshot: snapshot_rx,
            control: control_tx,
            plugged,
        },
        task,
    }
}

fn snapshot_of(core: &SimMcu, started: Instant, connected: bool) -> SimSnapshot {
    let (actual_yaw_rate_dps, actual_speed_mps) = core.actual_motion();
    SimSnapshot {
        pose: core.pose(),
        telemetry: core.telemetry(),
        drive: core.drive(),
        counters: core.counters(),
        actual_yaw_rate_dps,
        actual_speed_mps,
        silent: core.silent(),
        watchdog_fired_at: core.watchdog_fired_at().map(|at| started + at),
        last_valid_frame_at: (core.counters().frames > 0).then(|| started + core.last_valid_at()),
        connected,
    }
}

async fn recv_or_pending(
    transport: &mut Option<Box<dyn Transport>>,
    buf: &mut [u8],
) -> Result<usize, super::transport::TransportError> {
    match transport {
        Some(t) => t.recv(buf).await,
        None => std::future::pending().await,
    }
}

async fn run(
    mut core: SimMcu,
    mut transport: Option<Box<dyn Transport>>,
    started: Instant,
    snapshot_tx: watch::Sender<SimSnapshot>,
    mut control: mpsc::Receiver<SimControl>,
    plugged: Arc<AtomicBool>,
    cancel: CancellationToken,
) {
    let mut physics = tokio::time::interval(PHYSICS_STEP * 2);
    physics.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut telemetry = tokio::time::interval(TELEMETRY_PERIOD);
    telemetry.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut buf = [0u8; 256];
    let mut out = Vec::with_capacity(256);
    let mut control_open = true;
    loop {
        let watchdog = core.watchdog_deadline().map(|d| started + d);
        tokio::select! {
            () = cancel.cancelled() => break,
            received = recv_or_pending(&mut transport, &mut buf) => match received {
                Ok(n) => core.receive(&buf[..n], started.elapsed(), &mut out),
                Err(error) => {
                    tracing::info!(%error, "mcu-sim lost its transport");
                    transport = None;
                }
            },
            () = async { match watchdog { Some(at) => tokio::time::sleep_until(at).await, None => std::future::pending().await } } => {
                core.advance(started.elapsed(), &mut out);
            }
            _ = physics.tick() => core.advance(started.elapsed(), &mut out),
            _ = telemetry.tick(), if transport.is_some() => {
                core.advance(started.elapsed(), &mut out);
                core.send_telemetry(&mut out);
            }
            command = control.recv(), if control_open => match command {
                Some(SimControl::Attach(t)) => {
                    if plugged.load(Ordering::SeqCst) {
                        tracing::info!(device = t.device(), "mcu-sim transport attached");
                        transport = Some(t);
                    }
                }
                Some(SimControl::Detach) => {
                    if transport.take().is_some() {
                        tracing::info!("mcu-sim cable pulled");
                    }
                }
                Some(SimControl::SetFaults(faults)) => core.set_faults(faults),
                Some(SimControl::SetPose(pose)) => core.set_pose(pose),
                Some(SimControl::Inject(fault, on, applied)) => {
                    core.advance(started.elapsed(), &mut out);
                    core.inject(fault, on);
                    let _ = applied.send(());
                }
                None => control_open = false,
            },
        }
        if !out.is_empty() {
            if let Some(t) = transport.as_mut()
                && let Err(error) = t.send(&out).await
            {
                tracing::info!(%error, "mcu-sim lost its transport");
                transport = None;
            }
            out.clear();
        }
        snapshot_tx.send_replace(snapshot_of(&core, started, transport.is_some()));
    }
}

// ---------------------------------------------------------------------------
// On a pseudo-terminal (`seatrack mcu-sim --pty`)

/// A simulator serving a pty: point the edge's serial transport at `device`.
pub struct PtySim {
    pub device: std::path::PathBuf,
    pub handle: SimHandle,
    /// The slave end stays open so the pty lives while clients come and go.
    _slave: tokio_serial::SerialStream,
}

/// Opens a pty pair and runs the simulator on its master end.
pub fn spawn_on_pty(
    config: SimConfig,
    cancel: CancellationToken,
) -> Result<PtySim, super::transport::TransportError> {
    use tokio_serial::SerialPort;
    let open_error = |e: tokio_serial::Error| super::transport::TransportError::Open {
        device: "pty".into(),
        source: e.into(),
    };
    let (master, slave) = tokio_serial::SerialStream::pair().map_err(open_error)?;
    let device = slave.name().map(std::path::PathBuf::from).ok_or_else(|| {
        super::transport::TransportError::Open {
            device: "pty".into(),
            source: std::io::Error::other("the pty slave has no name"),
        }
    })?;
    let transport =
        super::transport::StreamTransport::new(master, format!("pty-master:{}", device.display()));
    let handle = spawn(Some(Box::new(transport)), config, cancel);
    Ok(PtySim {
        device,
        handle,
        _slave: slave,
    })
}

/// Serves the simulator on a pty until `cancel` fires: calls `ready` with the device
/// path, logs every change of mode, float switch and watchdog at info, and returns
/// the final state for a summary.
pub async fn serve_pty(
    config: SimConfig,
    cancel: CancellationToken,
    ready: impl FnOnce(&std::path::Path),
) -> Result<SimSnapshot, super::transport::TransportError> {
    let pty = spawn_on_pty(config, cancel.clone())?;
    ready(&pty.device);
    let mut watch = pty.handle.watch();
    let mut last = watch.borrow().clone();
    loop {
        tokio::select! {
            () = cancel.cancelled() => break,
            changed = watch.changed() => {
                if changed.is_err() {
                    break;
                }
                let now = watch.borrow_and_update().clone();
                let (a, b) = (&last.telemetry, &now.telemetry);
                if a.mode_in_force != b.mode_in_force || a.in_water != b.in_water || a.watchdog_stopped != b.watchdog_stopped || a.stop_latched != b.stop_latched || a.faults != b.faults || last.silent != now.silent || last.counters.reboots != now.counters.reboots {
                    tracing::info!(
                        mode = ?b.mode_in_force,
                        faults = ?b.faults.names(),
                        silent = now.silent,
                        reboots = now.counters.reboots,
                        in_water = b.in_water,
                        watchdog_stopped = b.watchdog_stopped,
                        stop_latched = b.stop_latched,
                        x_m = now.pose.x_m,
                        y_m = now.pose.y_m,
                        heading_deg = now.pose.heading_rad.to_degrees(),
                        "mcu-sim state changed"
                    );
                }
                last = now;
            }
        }
    }
    let last = pty.handle.snapshot();
    pty.handle.join().await;
    Ok(last)
}

#[cfg(test)]
mod tests;
