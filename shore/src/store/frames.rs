//! The index of recorded JPEG frames (the files live in the frames directory).

use seatrack_common::keys::RobotId;
use sqlx::Row;

use super::db::{Store, StoreError, TimeRange, from_db};

/// A recorded JPEG frame's index row.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct FrameRecord {
    pub robot_id: String,
    pub captured_at_us: i64,
    pub frame_seq: i64,
    /// Relative to the frames directory.
    pub path: String,
    pub size_bytes: i64,
    /// When the shore received it (its clock): what retention and the recording
    /// cap go by.
    pub received_at_us: i64,
}

impl Store {
    /// Indexes a recorded frame; false (and nothing changed) when the robot already
    /// has a frame of that capture time and `frame_seq`: the first one stays.
    pub async fn insert_frame(&self, frame: &FrameRecord) -> Result<bool, StoreError> {
        let inserted = sqlx::query(
            "INSERT INTO frames (robot_id, captured_at_us, frame_seq, path, size_bytes, received_at_us) \
             VALUES ($1, $2, $3, $4, $5, $6) \
             ON CONFLICT (robot_id, captured_at_us, frame_seq) DO NOTHING",
        )
        .bind(frame.robot_id.as_str())
        .bind(frame.captured_at_us)
        .bind(frame.frame_seq)
        .bind(frame.path.as_str())
        .bind(frame.size_bytes)
        .bind(frame.received_at_us)
        .execute(&self.pool)
        .await?
        .rows_affected();
        Ok(inserted == 1)
    }

    pub async fn frames(
        &self,
        robot_id: &RobotId,
        range: TimeRange,
        limit: u32,
    ) -> Result<Vec<FrameRecord>, StoreError> {
        let (from_us, to_us) = range.bounds();
        let rows = sqlx::query_as(
            "SELECT robot_id, captured_at_us, frame_seq, path, size_bytes, received_at_us FROM frames \
             WHERE robot_id = $1 AND captured_at_us >= $2 AND captured_at_us <= $3 ORDER BY captured_at_us LIMIT $4",
        )
        .bind(robot_id.as_str())
        .bind(from_us)
        .bind(to_us)
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        Ok(rows)
    }

    /// Total bytes of recorded frames.
    pub async fn frames_bytes(&self) -> Result<u64, StoreError> {
        // SUM over BIGINT is NUMERIC in PostgreSQL, which `Any` cannot decode: cast
        // back (a sum past i64 would be 8 EiB of frames).
        let row = sqlx::query("SELECT CAST(COALESCE(SUM(size_bytes), 0) AS BIGINT) FROM frames")
            .fetch_one(&self.pool)
            .await?;
        Ok(from_db(row.try_get(0)?))
    }

    /// The `count` oldest recorded frames (to enforce the recording cap).
    pub async fn oldest_frames(&self, count: u32) -> Result<Vec<FrameRecord>, StoreError> {
        let rows = sqlx::query_as(
            "SELECT robot_id, captured_at_us, frame_seq, path, size_bytes, received_at_us FROM frames ORDER BY received_at_us LIMIT $1",
        )
        .bind(i64::from(count))
        .fetch_all(&self.pool)
        .await?;
        Ok(rows)
    }

    pub async fn delete_frame(&self, frame: &FrameRecord) -> Result<(), StoreError> {
        sqlx::query(
            "DELETE FROM frames WHERE robot_id = $1 AND captured_at_us = $2 AND frame_seq = $3",
        )
        .bind(frame.robot_id.as_str())
        .bind(frame.captured_at_us)
        .bind(frame.frame_seq)
        .execute(&self.pool)
        .await?;
        Ok(())
    }
}
