//! Robots (first and last seen, the backfill's journal cursor) and missions (a
//! robot's online periods).

use seatrack_common::keys::RobotId;
use sqlx::Row;

use super::db::{Store, StoreError, from_db, to_db};

/// A robot's online period.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct Mission {
    pub mission_id: String,
    pub robot_id: String,
    pub started_at_us: i64,
    pub ended_at_us: Option<i64>,
}

/// A robot as the fleet log knows it.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct RobotRow {
    pub robot_id: String,
    pub first_seen_at_us: i64,
    pub last_seen_at_us: i64,
    #[sqlx(try_from = "i64")]
    pub journal_cursor: u64,
}

impl Store {
    /// Records that `robot_id` was seen at `at_us` (creating it on first sight).
    pub async fn touch_robot(&self, robot_id: &RobotId, at_us: i64) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO robots (robot_id, first_seen_at_us, last_seen_at_us, journal_cursor) VALUES ($1, $2, $2, 0) \
             ON CONFLICT (robot_id) DO UPDATE SET last_seen_at_us = \
             CASE WHEN robots.last_seen_at_us > excluded.last_seen_at_us THEN robots.last_seen_at_us ELSE excluded.last_seen_at_us END",
        )
        .bind(robot_id.as_str())
        .bind(at_us)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    pub async fn robots(&self) -> Result<Vec<RobotRow>, StoreError> {
        let rows = sqlx::query_as(
            "SELECT robot_id, first_seen_at_us, last_seen_at_us, journal_cursor FROM robots ORDER BY robot_id",
        )
        .fetch_all(&self.pool)
        .await?;
        Ok(rows)
    }

    /// The journal sequence number the next backfill of `robot_id` starts from.
    pub async fn journal_cursor(&self, robot_id: &RobotId) -> Result<u64, StoreError> {
        let row = sqlx::query("SELECT journal_cursor FROM robots WHERE robot_id = $1")
            .bind(robot_id.as_str())
            .fetch_optional(&self.pool)
            .await?;
        Ok(match row {
            Some(row) => from_db(row.try_get(0)?),
            None => 0,
        })
    }

    /// Moves the backfill cursor forward (never back).
    pub async fn advance_journal_cursor(
        &self,
        robot_id: &RobotId,
        cursor: u64,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE robots SET journal_cursor = $1 WHERE robot_id = $2 AND journal_cursor < $1",
        )
        .bind(to_db("journal_cursor", cursor)?)
        .bind(robot_id.as_str())
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Opens a mission for `robot_id` (the robot must have been touched).
    pub async fn start_mission(
        &self,
        robot_id: &RobotId,
        at_us: i64,
    ) -> Result<String, StoreError> {
        let mission_id = uuid::Uuid::new_v4().to_string();
        sqlx::query("INSERT INTO missions (mission_id, robot_id, started_at_us, ended_at_us) VALUES ($1, $2, $3, NULL)")
            .bind(&mission_id)
            .bind(robot_id.as_str())
            .bind(at_us)
            .execute(&self.pool)
            .await?;
        Ok(mission_id)
    }

    pub async fn end_mission(&self, mission_id: &str, at_us: i64) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE missions SET ended_at_us = $1 WHERE mission_id = $2 AND ended_at_us IS NULL",
        )
        .bind(at_us)
        .bind(mission_id)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Ends every mission still open (a previous shore run that stopped without
    /// seeing its robots leave), at the robot's last-seen time. Returns how many.
    pub async fn close_open_missions(&self) -> Result<u64, StoreError> {
        let done = sqlx::query(
            "UPDATE missions SET ended_at_us = (SELECT last_seen_at_us FROM robots WHERE robots.robot_id = missions.robot_id) \
             WHERE ended_at_us IS NULL",
        )
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected())
    }

    /// The robot's newest `limit` missions, oldest first.
    pub async fn missions(
        &self,
        robot_id: &RobotId,
        limit: u32,
    ) -> Result<Vec<Mission>, StoreError> {
        let rows = sqlx::query_as(
            "SELECT mission_id, robot_id, started_at_us, ended_at_us FROM \
             (SELECT mission_id, robot_id, started_at_us, ended_at_us FROM missions \
              WHERE robot_id = $1 ORDER BY started_at_us DESC LIMIT $2) AS newest \
             ORDER BY started_at_us",
        )
        .bind(robot_id.as_str())
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        Ok(rows)
    }
}
