//! Command intake: what arrives on `seatrack/<robot_id>/cmd`, decoded and checked
//! before the pipeline acts on it.

use std::time::Duration;

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::wire::{self, Command, RejectReason, WireError};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;

use super::publisher::LinkError;

/// Commands issued longer ago than this (by the edge's clock) are refused as stale.
pub const DEFAULT_MAX_COMMAND_AGE: Duration = Duration::from_secs(5);

/// Clock skew tolerated for a command stamped in the future.
const MAX_FUTURE_SKEW: Duration = Duration::from_secs(5);

/// One thing that arrived on the command key.
#[derive(Debug)]
pub enum Intake {
    /// A well-formed, current command for this robot: act on it, then ack.
    Command(Command),
    /// A parsed command that must be refused (ack it rejected).
    Rejected {
        command: Command,
        reason: RejectReason,
        detail: String,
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
) -> Result<(), (RejectReason, String)> {
    command.validate()?;
    if &command.robot_id != robot_id {
        return Err((
            RejectReason::StaleCommand,
            format!("command is for {}, this is {robot_id}", command.robot_id),
        ));
    }
    let age_us = now_us.saturating_sub(command.issued_at_us);
    if age_us > i64::try_from(max_age.as_micros()).unwrap_or(i64::MAX) {
        return Err((
            RejectReason::StaleCommand,
            format!(
                "issued {} ms ago, the limit is {} ms",
                age_us / 1000,
                max_age.as_millis()
            ),
        ));
    }
    if -age_us > i64::try_from(MAX_FUTURE_SKEW.as_micros()).unwrap_or(i64::MAX) {
        return Err((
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
            Err((reason, detail)) => Intake::Rejected {
                command,
                reason,
                detail,
            },
        },
    }
}

/// The subscription on this robot's command key.
pub struct CommandIntake {
    subscriber: Subscriber<FifoChannelHandler<Sample>>,
    robot_id: RobotId,
    max_age: Duration,
    malformed: u64,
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
        })
    }

    /// The next intake, or `None` once the session is closed.
    pub async fn next(&mut self) -> Option<Intake> {
        let sample = self.subscriber.recv_async().await.ok()?;
        let intake = classify(
            &sample.payload().to_bytes(),
            &self.robot_id,
            seatrack_common::time::now_us(),
            self.max_age,
        );
        if let Intake::Malformed(error) = &intake {
            self.malformed += 1;
            tracing::warn!(robot_id = %self.robot_id, malformed = self.malformed, %error, "malformed command dropped");
        }
        Some(intake)
    }

    /// Payloads on the command key that were not commands.
    pub fn malformed(&self) -> u64 {
        self.malformed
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
        let mut command: Command =
            wire::decode(examples::get("Command:stop").unwrap().as_bytes()).unwrap();
        command.issued_at_us = issued_at_us;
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
        let cases: [(Vec<u8>, RobotId, Option<RejectReason>); 4] = [
            (
                stop_at(now - 6_000_000),
                robot(),
                Some(RejectReason::StaleCommand),
            ),
            (
                stop_at(now + 60_000_000),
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
                (Intake::Rejected { reason, .. }, Some(expected)) => assert_eq!(reason, expected),
                (Intake::Malformed(_), None) => {}
                (other, expected) => panic!("expected {expected:?}, got {other:?}"),
            }
        }
    }
}
