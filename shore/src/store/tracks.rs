//! Track rows: one `TrackUpdate` each, unique by (robot_id, seq), inserted in
//! multi-row statements.

use seatrack_common::keys::RobotId;
use seatrack_common::wire::{self, TrackUpdate};
use sqlx::Row;
use sqlx::any::AnyRow;

use super::db::{Backend, Store, StoreError, TimeRange, from_column, from_db, to_db};

/// Rows per multi-row `INSERT` (9 parameters each, well under both backends' limits).
pub const TRACK_BATCH_ROWS: usize = 500;

/// Where a track row came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrackSource {
    Live,
    Backfill,
}

impl TrackSource {
    pub const ALL: [TrackSource; 2] = [TrackSource::Live, TrackSource::Backfill];

    /// The `tracks.source` column's one spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            TrackSource::Live => "live",
            TrackSource::Backfill => "backfill",
        }
    }
}

impl std::str::FromStr for TrackSource {
    type Err = StoreError;
    fn from_str(name: &str) -> Result<Self, Self::Err> {
        from_column(&TrackSource::ALL, TrackSource::as_str, "track source", name)
    }
}

/// One `TrackUpdate` as a fleet-log row.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackRow {
    pub robot_id: String,
    pub seq: i64,
    pub frame_seq: i64,
    pub captured_at_us: i64,
    pub received_at_us: i64,
    pub locked_track_id: Option<i64>,
    pub track_count: i64,
    pub source: TrackSource,
    /// The update's wire JSON.
    pub body: String,
}

impl TrackRow {
    pub fn from_update(
        update: &TrackUpdate,
        received_at_us: i64,
        source: TrackSource,
    ) -> Result<Self, StoreError> {
        Ok(TrackRow {
            robot_id: update.robot_id.as_str().to_owned(),
            seq: to_db("seq", update.seq)?,
            frame_seq: to_db("frame_seq", update.frame_seq)?,
            captured_at_us: update.captured_at_us,
            received_at_us,
            locked_track_id: update.locked_track_id.map(i64::from),
            track_count: i64::try_from(update.tracks.len()).unwrap_or(i64::MAX),
            source,
            body: String::from_utf8_lossy(&wire::encode(update)).into_owned(),
        })
    }
}

/// A page of stored track rows.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackRows {
    pub rows: Vec<StoredTrack>,
    /// The page was cut by its limit or its size: ask again after its last `seq`.
    pub more: bool,
}

/// A stored track row, read back.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredTrack {
    pub seq: u64,
    pub received_at_us: i64,
    pub source: TrackSource,
    pub update: TrackUpdate,
}

impl Store {
    /// Inserts `rows` in multi-row statements inside one transaction, skipping rows
    /// whose (robot_id, seq) is already stored. Returns how many were new.
    pub async fn insert_tracks(&self, rows: &[TrackRow]) -> Result<u64, StoreError> {
        if rows.is_empty() {
            return Ok(0);
        }
        let mut tx = self.pool.begin().await?;
        let mut inserted = 0;
        for chunk in rows.chunks(TRACK_BATCH_ROWS) {
            let sql = track_insert_sql(chunk.len(), self.backend);
            let mut query = sqlx::query(&sql);
            for row in chunk {
                query = query
                    .bind(row.robot_id.as_str())
                    .bind(row.seq)
                    .bind(row.frame_seq)
                    .bind(row.captured_at_us)
                    .bind(row.received_at_us)
                    .bind(row.locked_track_id)
                    .bind(row.track_count)
                    .bind(row.source.as_str())
                    .bind(row.body.as_str());
            }
            inserted += query.execute(&mut *tx).await?.rows_affected();
        }
        tx.commit().await?;
        Ok(inserted)
    }

    /// Inserts `rows` one statement and one transaction each: the naive way, kept as
    /// the benchmark's baseline.
    pub async fn insert_tracks_row_by_row(&self, rows: &[TrackRow]) -> Result<u64, StoreError> {
        let sql = track_insert_sql(1, self.backend);
        let mut inserted = 0;
        for row in rows {
            inserted += sqlx::query(&sql)
                .bind(row.robot_id.as_str())
                .bind(row.seq)
                .bind(row.frame_seq)
                .bind(row.captured_at_us)
                .bind(row.received_at_us)
                .bind(row.locked_track_id)
                .bind(row.track_count)
                .bind(row.source.as_str())
                .bind(row.body.as_str())
                .execute(&self.pool)
                .await?
                .rows_affected();
        }
        Ok(inserted)
    }

    /// The (robot_id, seq) of each of `rows` that is stored with another body: a
    /// track update that reused a sequence number the fleet log already holds under
    /// different content (a forger's, or a robot's whose journal started again). The
    /// stored row is kept; this only finds them. The database compares the bodies
    /// (the rows go to it as for an insert; only the conflicts come back).
    pub async fn conflicting_tracks(
        &self,
        rows: &[TrackRow],
    ) -> Result<Vec<(String, i64)>, StoreError> {
        let mut conflicts = Vec::new();
        for chunk in rows.chunks(TRACK_BATCH_ROWS) {
            let sql = track_conflict_sql(chunk.len(), self.backend);
            let mut query = sqlx::query(&sql);
            for row in chunk {
                query = query
                    .bind(row.robot_id.as_str())
                    .bind(row.seq)
                    .bind(row.body.as_str());
            }
            for found in query.fetch_all(&self.pool).await? {
                conflicts.push((found.try_get(0)?, found.try_get(1)?));
            }
        }
        Ok(conflicts)
    }

    /// Track rows of `robot_id` captured within `range`, oldest first, at most
    /// `limit`, starting after sequence number `after_seq` (for paging).
    pub async fn tracks(
        &self,
        robot_id: &RobotId,
        range: TimeRange,
        after_seq: Option<u64>,
        limit: u32,
    ) -> Result<Vec<StoredTrack>, StoreError> {
        Ok(self
            .track_page(robot_id, range, after_seq, limit, usize::MAX)
            .await?
            .rows)
    }

    /// [`Store::tracks`], ending the page early once its rows' stored JSON reaches
    /// `max_bytes` (it always holds one row, if any is left): a robot's updates
    /// may be up to the wire's 1 MiB each, and a page of 10 000 of them would be
    /// read, decoded and answered in memory at once.
    pub async fn track_page(
        &self,
        robot_id: &RobotId,
        range: TimeRange,
        after_seq: Option<u64>,
        limit: u32,
        max_bytes: usize,
    ) -> Result<TrackRows, StoreError> {
        use futures_util::TryStreamExt;
        let (from_us, to_us) = range.bounds();
        let after = match after_seq {
            Some(seq) => to_db("after_seq", seq)?,
            None => -1,
        };
        let query = sqlx::query(
            "SELECT seq, received_at_us, source, body FROM tracks \
             WHERE robot_id = $1 AND captured_at_us >= $2 AND captured_at_us <= $3 AND seq > $4 \
             ORDER BY seq LIMIT $5",
        )
        .bind(robot_id.as_str())
        .bind(from_us)
        .bind(to_us)
        .bind(after)
        .bind(i64::from(limit));
        let mut found = query.fetch(&self.pool);
        let mut page = TrackRows {
            rows: Vec::new(),
            more: false,
        };
        let mut bytes = 0usize;
        while let Some(row) = found.try_next().await? {
            let (track, body_bytes) = stored_track(&row)?;
            page.rows.push(track);
            bytes = bytes.saturating_add(body_bytes);
            if bytes >= max_bytes {
                // Cut by size: more may follow (a cut at the last row costs the
                // client one empty page).
                page.more = true;
                return Ok(page);
            }
        }
        page.more = page.rows.len() as u64 == u64::from(limit);
        Ok(page)
    }

    /// Every stored sequence number of `robot_id`, ascending (for completeness checks).
    pub async fn track_seqs(&self, robot_id: &RobotId) -> Result<Vec<u64>, StoreError> {
        let rows = sqlx::query("SELECT seq FROM tracks WHERE robot_id = $1 ORDER BY seq")
            .bind(robot_id.as_str())
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|row| Ok(from_db(row.try_get(0)?)))
            .collect()
    }

    /// How many track rows of `robot_id` have `since <= seq < until` (backfill proves
    /// a journal range stored by comparing this with the edge's count).
    pub async fn track_count_in(
        &self,
        robot_id: &RobotId,
        since: u64,
        until: u64,
    ) -> Result<u64, StoreError> {
        let row = sqlx::query(
            "SELECT COUNT(*) FROM tracks WHERE robot_id = $1 AND seq >= $2 AND seq < $3",
        )
        .bind(robot_id.as_str())
        .bind(to_db("since", since)?)
        .bind(to_db("until", until)?)
        .fetch_one(&self.pool)
        .await?;
        Ok(from_db(row.try_get(0)?))
    }

    pub async fn track_count(&self) -> Result<u64, StoreError> {
        let row = sqlx::query("SELECT COUNT(*) FROM tracks")
            .fetch_one(&self.pool)
            .await?;
        Ok(from_db(row.try_get(0)?))
    }
}

/// The multi-row insert. SQLite gets anonymous `?` placeholders here: sqlx looks up
/// every parameter's name (`sqlite3_bind_parameter_name`, a linear scan), which made
/// named `$N` placeholders quadratic in the parameters of one statement (36% of the
/// CPU at 4500 parameters, measured with perf). PostgreSQL needs `$N`.
fn track_insert_sql(rows: usize, backend: Backend) -> String {
    const COLUMNS: usize = 9;
    let mut sql = String::with_capacity(160 + rows * 48);
    sql.push_str(
        "INSERT INTO tracks (robot_id, seq, frame_seq, captured_at_us, received_at_us, locked_track_id, track_count, source, body) VALUES ",
    );
    push_placeholders(&mut sql, rows, COLUMNS, backend);
    sql.push_str(" ON CONFLICT (robot_id, seq) DO NOTHING");
    sql
}

/// `(p,p,..),(p,p,..)`: `rows` tuples of `columns` placeholders.
fn push_placeholders(sql: &mut String, rows: usize, columns: usize, backend: Backend) {
    for row in 0..rows {
        if row > 0 {
            sql.push(',');
        }
        sql.push('(');
        for column in 0..columns {
            if column > 0 {
                sql.push(',');
            }
            match backend {
                Backend::Sqlite => sql.push('?'),
                Backend::Postgres => {
                    sql.push('$');
                    sql.push_str(&(row * columns + column + 1).to_string());
                }
            }
        }
        sql.push(')');
    }
}

/// The conflict check: the candidate rows as a `VALUES` list joined to the stored
/// ones, returning those whose body differs (placeholders as in
/// [`track_insert_sql`]).
fn track_conflict_sql(rows: usize, backend: Backend) -> String {
    const COLUMNS: usize = 3;
    let mut sql = String::with_capacity(200 + rows * 16);
    sql.push_str("WITH candidate (robot_id, seq, body) AS (VALUES ");
    push_placeholders(&mut sql, rows, COLUMNS, backend);
    // A correlated subquery, not a join: both databases then look each candidate up
    // by the primary key. PostgreSQL planned the join as a hash join over a sequential
    // scan of the whole table (78 ms for 500 candidates against 68 k rows).
    sql.push_str(
        ") SELECT candidate.robot_id, candidate.seq FROM candidate WHERE \
         (SELECT tracks.body FROM tracks \
          WHERE tracks.robot_id = candidate.robot_id AND tracks.seq = candidate.seq) \
         <> candidate.body",
    );
    sql
}

/// A stored track row and the bytes of its stored JSON.
fn stored_track(row: &AnyRow) -> Result<(StoredTrack, usize), StoreError> {
    let body: String = row.try_get(3)?;
    let update = wire::decode::<TrackUpdate>(body.as_bytes()).map_err(|e| StoreError::Corrupt {
        what: "track row",
        detail: e.to_string(),
    })?;
    let track = StoredTrack {
        seq: from_db(row.try_get(0)?),
        received_at_us: row.try_get(1)?,
        source: row.try_get::<String, _>(2)?.parse()?,
        update,
    };
    Ok((track, body.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn insert_sql_numbers_every_placeholder() {
        let sql = track_insert_sql(2, Backend::Postgres);
        assert!(
            sql.contains("($1,$2,$3,$4,$5,$6,$7,$8,$9),($10,$11,$12,$13,$14,$15,$16,$17,$18)"),
            "{sql}"
        );
        assert!(sql.ends_with("ON CONFLICT (robot_id, seq) DO NOTHING"));
        let sql = track_conflict_sql(2, Backend::Postgres);
        assert!(
            sql.starts_with(
                "WITH candidate (robot_id, seq, body) AS (VALUES ($1,$2,$3),($4,$5,$6)) SELECT"
            ),
            "{sql}"
        );
        let sql = track_insert_sql(2, Backend::Sqlite);
        assert!(
            sql.contains("VALUES (?,?,?,?,?,?,?,?,?),(?,?,?,?,?,?,?,?,?) ON CONFLICT"),
            "{sql}"
        );
    }
}
