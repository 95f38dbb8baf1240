//! Command intake: what arrives on `seatrack/<robot_id>/cmd`, decoded and checked
//! before the pipeline acts on it.
//!
//! Defence in depth behind the shore's access control: every string field is
//! bounded, a command id already seen (accepted or not) is refused as a replay (a
//! bounded set of recent ids, [`RECENT_IDS`]), and what a refused command leaves in
//! the journal is bounded too (its ack carries the reason).

use std::collections::{HashSet, VecDeque};
use std::time::Duration;

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::wire::{self, Command, CommandAction, RejectReason, Rejection, WireError};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;

use super::publisher::LinkError;

/// Commands issued longer ago than this (by the edge's clock) are refused as stale.
pub const DEFAULT_MAX_COMMAND_AGE: Duration = Duration::from_secs(5);

/// Clock skew tolerated for a command stamped in the future.
const MAX_FUTURE_SKEW: Duration = Duration::from_secs(5);

/// Longest `issued_by` accepted, in bytes (the shore's user names are shorter).
pub const MAX_ISSUED_BY_LEN: usize = 64;

/// Command ids remembered for replay detection. At the shore's default rate limit
/// (5 per second per user) this is minutes of commands, far longer than the
/// command age limit, so a replay inside the age window is always caught.
pub const RECENT_IDS: usize = 4096;

/// The most recent command ids, oldest forgotten first.
#[derive(Debug, Default)]
pub struct RecentIds {
    order: VecDeque<String>,
    seen: HashSet<String>,
}

impl RecentIds {
    /// Remembers `command_id`; `false` if it was already there (a replay).
    pub fn insert(&mut self, command_id: &str) -> bool {
        if self.seen.contains(command_id) {
            return false;
        }
        if self.order.len() == RECENT_IDS
            && let Some(oldest) = self.order.pop_front()
        {
            self.seen.remove(&oldest);
        }
        self.order.push_back(command_id.to_owned());
        self.seen.insert(command_id.to_owned());
        true
    }

    pub fn len(&self) -> usize {
        self.order.len()
    }

    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }
}

/// One thing that arrived on the command key.
#[derive(Debug)]
pub enum Intake {
    /// A well-formed, current command for this robot: act on it, then ack.
    Command(Command),
    /// A parsed command that must be refused (ack it rejected).
    Rejected {
        command: Command,
        rejection: Rejection,
    },
    /// A command whose id was already acted on: refused (ack it rejected), and no
    /// sign of an operator (a replay must not hold off the no-contact stop).
    Replayed {
        command: Command,
        rejection: Rejection,
    },
    /// Not a command at all: nothing to ack, only count it.
    Malformed(WireError),
}

/// Checks what the edge can check about `command` without its tracking state.
pub fn check(
    command: &Command,
    robot_id: &RobotId,
    now_us: i64,
    max_age: Duration,
) -> Result<(), Rejection> {
    command.validate()?;
    if command.issued_by.len() > MAX_ISSUED_BY_LEN {
        return Err(Rejection::new(
            RejectReason::InvalidArgument,
            format!(
                "issued_by is {} bytes, at most {MAX_ISSUED_BY_LEN} are allowed",
                command.issued_by.len()
            ),
        ));
    }
    if &command.robot_id != robot_id {
        return Err(Rejection::new(
            RejectReason::StaleCommand,
            format!("command is for {}, this is {robot_id}", command.robot_id),
        ));
    }
    // STOP acts whatever its age: stopping is always safe, and a robot whose clock
    // is off (at sea, with no time server) must still stop when told. A replayed
    // STOP is still refused by its id (`classify_once`).
    if matches!(command.action, CommandAction::Stop) {
        return Ok(());
    }
    let age_us = now_us.saturating_sub(command.issued_at_us);
    if age_us > i64::try_from(max_age.as_micros()).unwrap_or(i64::MAX) {
        return Err(Rejection::new(
            RejectReason::StaleCommand,
            format!(
                "issued {} ms ago, the limit is {} ms",
                age_us / 1000,
                max_age.as_millis()
            ),
        ));
    }
    if -age_us > i64::try_from(MAX_FUTURE_SKEW.as_micros()).unwrap_or(i64::MAX) {
        return Err(Rejection::new(
            RejectReason::StaleCommand,
            format!(
                "issued {} ms in the future: check the clocks",
                -age_us / 1000
            ),
        ));
    }
    Ok(())
}

/// Classifies one command payload.
pub fn classify(payload: &[u8], robot_id: &RobotId, now_us: i64, max_age: Duration) -> Intake {
    match wire::decode::<Command>(payload) {
        Err(error) => Intake::Malformed(error),
        Ok(command) => match check(&command, robot_id, now_us, max_age) {
            Ok(()) => Intake::Command(command),
            Err(rejection) => rejected(command, rejection),
        },
    }
}

/// A refused command, cut to what the journal should keep of it: its action
/// (bounded by the wire checks), at most [`wire::MAX_COMMAND_ID_BYTES`] bytes of its id
/// and at most [`MAX_ISSUED_BY_LEN`] of `issued_by`, so refused payloads cannot
/// fill the journal and evict history (nor make one record larger than a page of
/// the journal's replies).
fn rejected(mut command: Command, rejection: Rejection) -> Intake {
    wire::cut(&mut command.command_id, wire::MAX_COMMAND_ID_BYTES);
    wire::cut(&mut command.issued_by, MAX_ISSUED_BY_LEN);
    Intake::Rejected { command, rejection }
}

/// [`classify`], then a replay check against `recent`: a command that passed every
/// other check is refused when its id was already acted on. (A refused command's id
/// is not remembered: refused again, it changes nothing.)
pub fn classify_once(
    payload: &[u8],
    robot_id: &RobotId,
    now_us: i64,
    max_age: Duration,
    recent: &mut RecentIds,
) -> Intake {
    match classify(payload, robot_id, now_us, max_age) {
        Intake::Command(command) if !recent.insert(&command.command_id) => Intake::Replayed {
            command,
            rejection: Rejection::new(
                RejectReason::InvalidArgument,
                "command id already seen: a replay",
            ),
        },
        other => other,
    }
}

/// The subscription on this robot's command key.
pub struct CommandIntake {
    subscriber: Subscriber<FifoChannelHandler<Sample>>,
    robot_id: RobotId,
    max_age: Duration,
    malformed: u64,
    recent: RecentIds,
    replays: u64,
}

impl CommandIntake {
    pub async fn open(
        session: &zenoh::Session,
        robot_id: RobotId,
        max_age: Duration,
    ) -> Result<CommandIntake, LinkError> {
        let key = robot_id.key(Topic::Cmd).to_string();
        let subscriber =
            session
                .declare_subscriber(key.clone())
                .await
                .map_err(|e| LinkError::Declare {
                    what: "the command subscriber",
                    key,
                    message: e.to_string(),
                })?;
        Ok(CommandIntake {
            subscriber,
            robot_id,
            max_age,
            malformed: 0,
            recent: RecentIds::default(),
            replays: 0,
        })
    }

    /// The next intake, or `None` once the session is closed.
    pub async fn next(&mut self) -> Option<Intake> {
        let sample = self.subscriber.recv_async().await.ok()?;
        let intake = classify_once(
            &sample.payload().to_bytes(),
            &self.robot_id,
            seatrack_common::time::now_us(),
            self.max_age,
            &mut self.recent,
        );
        match &intake {
            Intake::Malformed(error) => {
                self.malformed += 1;
                tracing::warn!(robot_id = %self.robot_id, malformed = self.malformed, %error, "malformed command dropped");
            }
            Intake::Replayed { command, .. } => {
                self.replays += 1;
                tracing::warn!(robot_id = %self.robot_id, command_id = %command.command_id, replays = self.replays, "replayed command refused");
            }
            _ => {}
        }
        Some(intake)
    }

    /// Payloads on the command key that were not commands.
    pub fn malformed(&self) -> u64 {
        self.malformed
    }

    /// Commands refused because their id was already seen.
    pub fn replays(&self) -> u64 {
        self.replays
    }
}

#[cfg(test)]
mod tests {
    use seatrack_common::wire::examples;

    use super::*;

    fn robot() -> RobotId {
        RobotId::new("sphere-01").unwrap()
    }

    fn stop_at(issued_at_us: i64) -> Vec<u8> {
        action_at(CommandAction::Stop, issued_at_us)
    }

    fn action_at(action: CommandAction, issued_at_us: i64) -> Vec<u8> {
        let mut command: Command =
            wire::decode(examples::get("Command:stop").unwrap().as_bytes()).unwrap();
        command.issued_at_us = issued_at_us;
        command.action = action;
        wire::encode(&command)
    }

    #[test]
    fn intake_classification() {
        let now = 1_765_536_004_000_000;
        let age = DEFAULT_MAX_COMMAND_AGE;
        assert!(matches!(
            classify(&stop_at(now - 100_000), &robot(), now, age),
            Intake::Command(_)
        ));
        // A STOP acts whatever its age or the clocks (another robot's is still
        // refused, below).
        for issued_at_us in [now - 6_000_000, now + 60_000_000, 0, i64::MAX] {
            assert!(
                matches!(
                    classify(&stop_at(issued_at_us), &robot(), now, age),
                    Intake::Command(_)
                ),
                "{issued_at_us}"
            );
        }
        let cases: [(Vec<u8>, RobotId, Option<RejectReason>); 4] = [
            (
                action_at(CommandAction::Resume, now - 6_000_000),
                robot(),
                Some(RejectReason::StaleCommand),
            ),
            (
                action_at(CommandAction::Release, now + 60_000_000),
                robot(),
                Some(RejectReason::StaleCommand),
            ),
            (
                stop_at(now),
                RobotId::new("other").unwrap(),
                Some(RejectReason::StaleCommand),
            ),
            (b"{\"schema\":1}".to_vec(), robot(), None),
        ];
        for (payload, robot_id, expected) in cases {
            match (classify(&payload, &robot_id, now, age), expected) {
                (Intake::Rejected { rejection, .. }, Some(expected)) => {
                    assert_eq!(rejection.reason, expected)
                }
                (Intake::Malformed(_), None) => {}
                (other, expected) => panic!("expected {expected:?}, got {other:?}"),
            }
        }
    }

    #[test]
    fn a_replayed_command_is_refused_and_a_long_issued_by_is_cut() {
        let now = 1_765_536_004_000_000;
        let age = DEFAULT_MAX_COMMAND_AGE;
        let mut recent = RecentIds::default();
        let stop = stop_at(now - 100_000);
        assert!(matches!(
            classify_once(&stop, &robot(), now, age, &mut recent),
            Intake::Command(_)
        ));
        match classify_once(&stop, &robot(), now, age, &mut recent) {
            Intake::Replayed { rejection, .. } => {
                assert_eq!(rejection.reason, RejectReason::InvalidArgument);
                assert!(rejection.detail.contains("already seen"), "{rejection}");
            }
            other => panic!("a replay was not refused: {other:?}"),
        }

        let mut long: Command = wire::decode(&stop).unwrap();
        long.command_id = "long-one".into();
        long.issued_by = "é".repeat(450_000);
        match classify_once(&wire::encode(&long), &robot(), now, age, &mut recent) {
            Intake::Rejected { command, rejection } => {
                assert_eq!(rejection.reason, RejectReason::InvalidArgument);
                assert!(command.issued_by.len() <= MAX_ISSUED_BY_LEN);
            }
            other => panic!("a 900 KB issued_by was not refused: {other:?}"),
        }
    }

    #[test]
    fn a_long_command_id_is_refused_and_cut() {
        let now = 1_765_536_004_000_000;
        let mut long: Command = wire::decode(&stop_at(now - 100_000)).unwrap();
        long.command_id = "é".repeat(450_000);
        match classify(&wire::encode(&long), &robot(), now, DEFAULT_MAX_COMMAND_AGE) {
            Intake::Rejected { command, rejection } => {
                assert_eq!(rejection.reason, RejectReason::InvalidArgument);
                assert!(
                    !command.command_id.is_empty()
                        && command.command_id.len() <= wire::MAX_COMMAND_ID_BYTES,
                    "{} bytes kept",
                    command.command_id.len()
                );
                assert!(wire::encode(&command).len() < 1024);
            }
            other => panic!("a 900 KB command_id was not refused: {other:?}"),
        }
    }

    #[test]
    fn recent_ids_are_bounded() {
        let mut recent = RecentIds::default();
        for index in 0..RECENT_IDS + 10 {
            assert!(recent.insert(&format!("id-{index}")));
        }
        assert_eq!(recent.len(), RECENT_IDS);
        // The oldest were forgotten, the newest are still refused.
        assert!(recent.insert("id-0"));
        assert!(!recent.insert(&format!("id-{}", RECENT_IDS + 9)));
    }
}
