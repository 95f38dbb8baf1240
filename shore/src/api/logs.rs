//! The command audit log and the fleet's events.

use axum::extract::State;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::auth::AuthUser;
use super::error::{ApiError, ApiQuery, ErrorBody};
use super::robots::{checked_limit, parse_robot_id};
use super::state::AppState;
use crate::fleet::FleetEvent;
use crate::store::{CommandRecord, EventRecord, TimeRange};

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct LogQuery {
    /// Only this robot.
    pub robot_id: Option<String>,
    /// Earliest time, unix µs (inclusive).
    pub from_us: Option<i64>,
    /// Latest time, unix µs (inclusive).
    pub to_us: Option<i64>,
    /// At most this many, newest first (default 1000, at most 10000).
    pub limit: Option<u32>,
}

impl LogQuery {
    fn parts(&self) -> Result<(Option<seatrack_common::RobotId>, TimeRange, u32), ApiError> {
        let robot_id = self.robot_id.as_deref().map(parse_robot_id).transpose()?;
        let limit = checked_limit(self.limit)?;
        if let (Some(from), Some(to)) = (self.from_us, self.to_us)
            && from > to
        {
            return Err(ApiError::BadRequest(format!(
                "from_us ({from}) is after to_us ({to})"
            )));
        }
        Ok((
            robot_id,
            TimeRange {
                from_us: self.from_us,
                to_us: self.to_us,
            },
            limit,
        ))
    }
}

/// An audit-log entry: who sent what to which robot, when, and what it answered.
#[derive(Debug, Serialize, ToSchema)]
pub struct AuditEntry {
    pub command_id: String,
    pub robot_id: String,
    pub issued_by: String,
    pub issued_at_us: i64,
    /// `select_track`, `select_region`, `release`, `stop`, `resume`, `set_mode`, `set_stream`.
    pub action_type: String,
    /// The CommandAction as sent.
    #[schema(value_type = Object)]
    pub action: serde_json::Value,
    /// `pending`, `accepted`, `rejected` or `timeout`.
    pub outcome: String,
    pub reason: Option<String>,
    pub detail: Option<String>,
    pub acked_at_us: Option<i64>,
    pub ack_seq: Option<i64>,
}

impl From<CommandRecord> for AuditEntry {
    fn from(r: CommandRecord) -> Self {
        AuditEntry {
            action: serde_json::from_str(&r.action).unwrap_or(serde_json::Value::Null),
            command_id: r.command_id,
            robot_id: r.robot_id,
            issued_by: r.issued_by,
            issued_at_us: r.issued_at_us,
            action_type: r.action_type,
            outcome: r.answer.outcome.as_str().to_owned(),
            reason: r.answer.reason,
            detail: r.answer.detail,
            acked_at_us: r.answer.acked_at_us,
            ack_seq: r.answer.ack_seq,
        }
    }
}

/// The command audit log, newest first.
#[utoipa::path(get, path = "/api/v1/commands", tag = "commands", params(LogQuery),
    responses((status = 200, body = [AuditEntry]), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn audit_log(
    State(state): State<AppState>,
    AuthUser(_user): AuthUser,
    ApiQuery(query): ApiQuery<LogQuery>,
) -> Result<axum::Json<Vec<AuditEntry>>, ApiError> {
    let (robot_id, range, limit) = query.parts()?;
    let records = state
        .store
        .commands(robot_id.as_ref(), range, limit)
        .await?;
    Ok(axum::Json(
        records.into_iter().map(AuditEntry::from).collect(),
    ))
}

/// A fleet event.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct EventView {
    pub event_id: String,
    pub robot_id: Option<String>,
    pub at_us: i64,
    /// `robot_online`, `robot_offline`, `command`, `command_refused`, `journal_gap`,
    /// `seq_conflict`, `mcu_health`, `mcu_reboot`, `mcu_mode_refused` (docs/shore.md).
    pub kind: String,
    pub detail: String,
}

impl From<EventRecord> for EventView {
    fn from(r: EventRecord) -> Self {
        EventView {
            event_id: r.event_id,
            robot_id: r.robot_id,
            at_us: r.at_us,
            kind: r.kind,
            detail: r.detail,
        }
    }
}

impl From<&FleetEvent> for EventView {
    fn from(e: &FleetEvent) -> Self {
        EventView {
            event_id: e.event_id.clone(),
            robot_id: e.robot_id.as_ref().map(ToString::to_string),
            at_us: e.at_us,
            kind: e.kind.clone(),
            detail: e.detail.clone(),
        }
    }
}

/// Fleet events, newest first.
#[utoipa::path(get, path = "/api/v1/events", tag = "events", params(LogQuery),
    responses((status = 200, body = [EventView]), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn events(
    State(state): State<AppState>,
    AuthUser(_user): AuthUser,
    ApiQuery(query): ApiQuery<LogQuery>,
) -> Result<axum::Json<Vec<EventView>>, ApiError> {
    let (robot_id, range, limit) = query.parts()?;
    let records = state.store.events(robot_id.as_ref(), range, limit).await?;
    Ok(axum::Json(
        records.into_iter().map(EventView::from).collect(),
    ))
}
