//! Fleet events, for the events panel.

use seatrack_common::keys::RobotId;

use super::db::{Store, StoreError, TimeRange};

/// Something that happened in the fleet, for the events panel.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct EventRecord {
    pub event_id: String,
    pub robot_id: Option<String>,
    pub at_us: i64,
    pub kind: String,
    pub detail: String,
}

impl Store {
    pub async fn insert_event(&self, event: &EventRecord) -> Result<(), StoreError> {
        sqlx::query("INSERT INTO events (event_id, robot_id, at_us, kind, detail) VALUES ($1, $2, $3, $4, $5)")
            .bind(event.event_id.as_str())
            .bind(event.robot_id.clone())
            .bind(event.at_us)
            .bind(event.kind.as_str())
            .bind(event.detail.as_str())
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Events, newest first.
    pub async fn events(
        &self,
        robot_id: Option<&RobotId>,
        range: TimeRange,
        limit: u32,
    ) -> Result<Vec<EventRecord>, StoreError> {
        self.log_rows((EVENTS, EVENTS_OF_ROBOT), robot_id, range, limit)
            .await
    }
}

const EVENTS: &str = "SELECT event_id, robot_id, at_us, kind, detail FROM events \
     WHERE at_us >= $1 AND at_us <= $2 ORDER BY at_us DESC LIMIT $3";
/// By the index `events_by_robot` (migration 0003).
const EVENTS_OF_ROBOT: &str = "SELECT event_id, robot_id, at_us, kind, detail FROM events \
     WHERE robot_id = $1 AND at_us >= $2 AND at_us <= $3 ORDER BY at_us DESC LIMIT $4";

#[cfg(test)]
mod tests {
    use super::*;

    /// SQLite's plan for a query, one line per step.
    async fn plan(store: &Store, query: &str) -> String {
        let rows: Vec<(i64, i64, i64, String)> =
            sqlx::query_as(&format!("EXPLAIN QUERY PLAN {query}"))
                .fetch_all(&store.pool)
                .await
                .unwrap();
        rows.into_iter()
            .map(|(_, _, _, detail)| detail)
            .collect::<Vec<_>>()
            .join("; ")
    }

    /// Filtered by robot, the logs are read by their robot's index: a robot with no
    /// rows costs nothing, not a walk over every row of the table.
    #[tokio::test]
    async fn the_logs_of_one_robot_are_read_by_its_index() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open_sqlite_in(dir.path()).await.unwrap();
        let events = plan(&store, EVENTS_OF_ROBOT).await;
        assert!(events.contains("INDEX events_by_robot"), "{events}");
        let commands = plan(&store, super::super::audit::COMMANDS_OF_ROBOT).await;
        assert!(commands.contains("INDEX commands_by_robot"), "{commands}");
    }
}
