//! The command audit log: every command issued, its outcome and its ack.
//!
//! **Invariant:** a command is completed from its ack in one place,
//! [`Store::record_ack`] (through [`CommandAnswer::from_ack`]), whether the ack came
//! live to the waiting command, late, or from backfill.

use std::fmt;
use std::str::FromStr;

use seatrack_common::keys::RobotId;
use seatrack_common::wire::{AckOutcome, CommandAck};

use super::db::{Store, StoreError, TimeRange, from_column, to_db};

/// Where a command stands in the audit log; [`CommandOutcome::as_str`] is the one
/// spelling of the `commands.outcome` column, the API's and the metrics' label.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CommandOutcome {
    /// Published (or about to be), no answer yet.
    Pending,
    Accepted,
    Rejected,
    /// No ack within the timeout, or not published at all; a late ack still
    /// completes it.
    Timeout,
}

impl CommandOutcome {
    pub const ALL: [CommandOutcome; 4] = [
        CommandOutcome::Pending,
        CommandOutcome::Accepted,
        CommandOutcome::Rejected,
        CommandOutcome::Timeout,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            CommandOutcome::Pending => "pending",
            CommandOutcome::Accepted => "accepted",
            CommandOutcome::Rejected => "rejected",
            CommandOutcome::Timeout => "timeout",
        }
    }
}

impl fmt::Display for CommandOutcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for CommandOutcome {
    type Err = StoreError;
    fn from_str(name: &str) -> Result<Self, Self::Err> {
        from_column(
            &CommandOutcome::ALL,
            CommandOutcome::as_str,
            "command outcome",
            name,
        )
    }
}

/// For `sqlx::FromRow`: the `commands.outcome` column.
impl TryFrom<String> for CommandOutcome {
    type Error = StoreError;
    fn try_from(name: String) -> Result<Self, Self::Error> {
        name.parse()
    }
}

/// A command's answer as the audit log keeps it (the row's answer columns).
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct CommandAnswer {
    #[sqlx(try_from = "String")]
    pub outcome: CommandOutcome,
    /// When rejected: the `RejectReason`'s wire name.
    pub reason: Option<String>,
    /// When rejected: the robot's sentence; on a timeout: the shore's.
    pub detail: Option<String>,
    pub acked_at_us: Option<i64>,
    /// The ack's journal sequence number; `None` until acked, or when it does not fit
    /// the fleet log's 63-bit integers (the answer is kept all the same).
    pub ack_seq: Option<i64>,
}

impl CommandAnswer {
    /// A command just issued.
    pub fn pending() -> CommandAnswer {
        CommandAnswer {
            outcome: CommandOutcome::Pending,
            reason: None,
            detail: None,
            acked_at_us: None,
            ack_seq: None,
        }
    }

    /// A command that got no ack (or was never published): `detail` says which.
    pub fn timeout(detail: &str) -> CommandAnswer {
        CommandAnswer {
            outcome: CommandOutcome::Timeout,
            detail: Some(detail.to_owned()),
            ..CommandAnswer::pending()
        }
    }

    /// The answer an ack gives: the one conversion of an `AckOutcome` for the audit
    /// log, the API and the fleet events.
    pub fn from_ack(ack: &CommandAck) -> CommandAnswer {
        let (outcome, reason, detail) = match &ack.outcome {
            AckOutcome::Accepted => (CommandOutcome::Accepted, None, None),
            AckOutcome::Rejected { reason, detail } => (
                CommandOutcome::Rejected,
                serde_json::to_value(reason)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_owned)),
                Some(detail.clone()),
            ),
        };
        CommandAnswer {
            outcome,
            reason,
            detail,
            acked_at_us: Some(ack.acked_at_us),
            ack_seq: to_db("seq", ack.seq).ok(),
        }
    }
}

impl fmt::Display for CommandAnswer {
    /// `accepted`, `rejected (unknown_track: ...)`, `timeout`: for fleet events.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (&self.reason, &self.detail) {
            (Some(reason), Some(detail)) => write!(f, "{} ({reason}: {detail})", self.outcome),
            _ => write!(f, "{}", self.outcome),
        }
    }
}

/// An entry of the command audit log.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct CommandRecord {
    pub command_id: String,
    pub robot_id: String,
    pub issued_by: String,
    pub issued_at_us: i64,
    pub action_type: String,
    /// The `CommandAction` wire JSON.
    pub action: String,
    #[sqlx(flatten)]
    pub answer: CommandAnswer,
}

impl Store {
    pub async fn insert_command(&self, record: &CommandRecord) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO commands (command_id, robot_id, issued_by, issued_at_us, action_type, action, outcome, reason, detail, acked_at_us, ack_seq) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)",
        )
        .bind(record.command_id.as_str())
        .bind(record.robot_id.as_str())
        .bind(record.issued_by.as_str())
        .bind(record.issued_at_us)
        .bind(record.action_type.as_str())
        .bind(record.action.as_str())
        .bind(record.answer.outcome.as_str())
        .bind(record.answer.reason.clone())
        .bind(record.answer.detail.clone())
        .bind(record.answer.acked_at_us)
        .bind(record.answer.ack_seq)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Records `answer` to `robot_id`'s command `command_id`; `false` when there is
    /// no such command of that robot still awaiting an ack (another robot's ack never
    /// completes it; an answered command keeps its first answer).
    pub async fn complete_command(
        &self,
        robot_id: &str,
        command_id: &str,
        answer: &CommandAnswer,
    ) -> Result<bool, StoreError> {
        let done = sqlx::query(
            "UPDATE commands SET outcome = $1, reason = $2, detail = $3, acked_at_us = $4, ack_seq = $5 \
             WHERE command_id = $6 AND robot_id = $7 AND outcome IN ($8, $9)",
        )
        .bind(answer.outcome.as_str())
        .bind(answer.reason.clone())
        .bind(answer.detail.clone())
        .bind(answer.acked_at_us)
        .bind(answer.ack_seq)
        .bind(command_id)
        .bind(robot_id)
        // The outcomes an ack may still complete.
        .bind(CommandOutcome::Pending.as_str())
        .bind(CommandOutcome::Timeout.as_str())
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() > 0)
    }

    /// Completes the command `ack` answers, of the robot that sent it: the one way
    /// an ack reaches the audit log (live, late, or from backfill).
    pub async fn record_ack(&self, ack: &CommandAck) -> Result<bool, StoreError> {
        self.complete_command(
            ack.robot_id.as_str(),
            &ack.command_id,
            &CommandAnswer::from_ack(ack),
        )
        .await
    }

    pub async fn commands(
        &self,
        robot_id: Option<&RobotId>,
        range: TimeRange,
        limit: u32,
    ) -> Result<Vec<CommandRecord>, StoreError> {
        self.log_rows((COMMANDS, COMMANDS_OF_ROBOT), robot_id, range, limit)
            .await
    }
}

const COMMANDS: &str = "SELECT command_id, robot_id, issued_by, issued_at_us, action_type, action, outcome, reason, detail, acked_at_us, ack_seq \
     FROM commands WHERE issued_at_us >= $1 AND issued_at_us <= $2 \
     ORDER BY issued_at_us DESC LIMIT $3";
/// By the index `commands_by_robot` (migration 0003).
pub(super) const COMMANDS_OF_ROBOT: &str = "SELECT command_id, robot_id, issued_by, issued_at_us, action_type, action, outcome, reason, detail, acked_at_us, ack_seq \
     FROM commands WHERE robot_id = $1 AND issued_at_us >= $2 AND issued_at_us <= $3 \
     ORDER BY issued_at_us DESC LIMIT $4";

#[cfg(test)]
mod tests {
    use seatrack_common::wire::RejectReason;

    use super::*;

    #[test]
    fn every_outcome_reads_back_from_its_name() {
        for outcome in CommandOutcome::ALL {
            assert_eq!(
                outcome.as_str().parse::<CommandOutcome>().ok(),
                Some(outcome)
            );
        }
        assert!("lost".parse::<CommandOutcome>().is_err());
    }

    #[test]
    fn an_ack_is_one_answer() {
        let ack = |seq, outcome| CommandAck {
            robot_id: RobotId::new("r1").unwrap(),
            seq,
            command_id: "c1".into(),
            acked_at_us: 7,
            outcome,
        };
        let accepted = CommandAnswer::from_ack(&ack(5, AckOutcome::Accepted));
        assert_eq!(
            (accepted.outcome, accepted.acked_at_us, accepted.ack_seq),
            (CommandOutcome::Accepted, Some(7), Some(5))
        );
        assert_eq!(accepted.to_string(), "accepted");
        let rejected = CommandAnswer::from_ack(&ack(
            u64::MAX,
            AckOutcome::Rejected {
                reason: RejectReason::UnknownTrack,
                detail: "no track 9".into(),
            },
        ));
        assert_eq!(rejected.reason.as_deref(), Some("unknown_track"));
        assert_eq!(rejected.ack_seq, None, "a seq beyond 63 bits is not kept");
        assert_eq!(rejected.to_string(), "rejected (unknown_track: no track 9)");
    }
}
