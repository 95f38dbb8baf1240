//! Retention: deleting what is older than the fleet log keeps.

use super::db::{Store, StoreError};
use super::frames::FrameRecord;

/// How many rows retention removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Purged {
    pub tracks: u64,
    pub events: u64,
    pub commands: u64,
    pub missions: u64,
    pub frames: u64,
}

impl Store {
    /// Deletes everything recorded before `before_us` (frames: only their index rows;
    /// the caller removes the files it gets back). Users are kept. Everything goes
    /// by the shore's clock: tracks and frames by when they were received, never by
    /// the capture time a robot's clock gave them.
    pub async fn purge_before(
        &self,
        before_us: i64,
    ) -> Result<(Purged, Vec<FrameRecord>), StoreError> {
        let old_frames: Vec<FrameRecord> = sqlx::query_as(
            "SELECT robot_id, captured_at_us, frame_seq, path, size_bytes, received_at_us FROM frames \
             WHERE received_at_us < $1",
        )
        .bind(before_us)
        .fetch_all(&self.pool)
        .await?;
        let mut purged = Purged::default();
        let mut tx = self.pool.begin().await?;
        purged.tracks = sqlx::query("DELETE FROM tracks WHERE received_at_us < $1")
            .bind(before_us)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        purged.events = sqlx::query("DELETE FROM events WHERE at_us < $1")
            .bind(before_us)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        purged.commands = sqlx::query("DELETE FROM commands WHERE issued_at_us < $1")
            .bind(before_us)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        purged.missions =
            sqlx::query("DELETE FROM missions WHERE ended_at_us IS NOT NULL AND ended_at_us < $1")
                .bind(before_us)
                .execute(&mut *tx)
                .await?
                .rows_affected();
        purged.frames = sqlx::query("DELETE FROM frames WHERE received_at_us < $1")
            .bind(before_us)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        sqlx::query("DELETE FROM sessions WHERE expires_at_us < $1")
            .bind(before_us)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok((purged, old_frames))
    }
}
