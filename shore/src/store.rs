//! The fleet log: robots, missions, tracks, recorded frames, the command audit log,
//! events, users and sessions, in SQLite (embedded default) or PostgreSQL.
//!
//! Both backends go through sqlx's runtime `Any` driver with one set of migrations
//! (`shore/migrations`, SQL both dialects accept) and one set of queries written with
//! `$N` placeholders, which SQLite and PostgreSQL both read (the multi-row track
//! insert alone uses `?` on SQLite, see [`track_insert_sql`]). Rows are plain Rust
//! structs converted by hand; wire messages are stored as their wire JSON.
//!
//! **Invariant:** a track row is unique by (robot_id, seq); every insert path uses
//! `ON CONFLICT DO NOTHING`, so live ingest and backfill together store each journal
//! entry exactly once.

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use seatrack_common::keys::RobotId;
use seatrack_common::wire::{self, TrackUpdate};
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::{AnyPool, Row};

/// Migrations, embedded in the binary.
static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");

/// File name of the embedded SQLite fleet log inside the data directory.
pub const SQLITE_FILE: &str = "fleet.sqlite";

/// Rows per multi-row `INSERT` (9 parameters each, well under both backends' limits).
pub const TRACK_BATCH_ROWS: usize = 500;

/// Why the fleet log failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    #[error("cannot migrate the fleet log: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("database URL {url:?} is neither sqlite:... nor postgres://...")]
    UnsupportedUrl { url: String },
    #[error("cannot create data directory {path}: {source}")]
    DataDir {
        path: String,
        source: std::io::Error,
    },
    #[error("{field} = {value} does not fit the fleet log's 63-bit integers")]
    OutOfRange { field: &'static str, value: u64 },
    #[error("fleet log holds a malformed {what}: {detail}")]
    Corrupt { what: &'static str, detail: String },
}

/// Which database the fleet log is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

/// A sequence number or other unsigned value as the database's BIGINT.
pub fn to_db(field: &'static str, value: u64) -> Result<i64, StoreError> {
    i64::try_from(value).map_err(|_| StoreError::OutOfRange { field, value })
}

fn from_db(value: i64) -> u64 {
    // Values are only ever written through `to_db`, so they are never negative.
    u64::try_from(value).unwrap_or(0)
}

/// Where a track row came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrackSource {
    Live,
    Backfill,
}

impl TrackSource {
    fn as_str(self) -> &'static str {
        match self {
            TrackSource::Live => "live",
            TrackSource::Backfill => "backfill",
        }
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

/// A stored track row, read back.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredTrack {
    pub seq: u64,
    pub received_at_us: i64,
    pub source: String,
    pub update: TrackUpdate,
}

/// A time range in unix microseconds, both ends inclusive; `None` is open.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TimeRange {
    pub from_us: Option<i64>,
    pub to_us: Option<i64>,
}

impl TimeRange {
    fn bounds(&self) -> (i64, i64) {
        (
            self.from_us.unwrap_or(i64::MIN),
            self.to_us.unwrap_or(i64::MAX),
        )
    }
}

/// A robot's online period.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mission {
    pub mission_id: String,
    pub robot_id: String,
    pub started_at_us: i64,
    pub ended_at_us: Option<i64>,
}

/// A robot as the fleet log knows it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RobotRow {
    pub robot_id: String,
    pub first_seen_at_us: i64,
    pub last_seen_at_us: i64,
    pub journal_cursor: u64,
}

/// An entry of the command audit log.
#[derive(Debug, Clone, PartialEq)]
pub struct CommandRecord {
    pub command_id: String,
    pub robot_id: String,
    pub issued_by: String,
    pub issued_at_us: i64,
    pub action_type: String,
    /// The `CommandAction` wire JSON.
    pub action: String,
    /// `pending`, `accepted`, `rejected` or `timeout`.
    pub outcome: String,
    pub reason: Option<String>,
    pub detail: Option<String>,
    pub acked_at_us: Option<i64>,
    pub ack_seq: Option<i64>,
}

/// Something that happened in the fleet, for the events panel.
#[derive(Debug, Clone, PartialEq)]
pub struct EventRecord {
    pub event_id: String,
    pub robot_id: Option<String>,
    pub at_us: i64,
    pub kind: String,
    pub detail: String,
}

/// A recorded JPEG frame's index row.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    pub robot_id: String,
    pub captured_at_us: i64,
    pub frame_seq: i64,
    /// Relative to the frames directory.
    pub path: String,
    pub size_bytes: i64,
}

/// An operator account.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UserRow {
    pub username: String,
    pub role: String,
    pub password_hash: String,
    pub created_at_us: i64,
}

/// How many rows retention removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Purged {
    pub tracks: u64,
    pub events: u64,
    pub commands: u64,
    pub missions: u64,
    pub frames: u64,
}

/// The fleet log. Cheap to clone (a pool handle).
#[derive(Debug, Clone)]
pub struct Store {
    pool: AnyPool,
    backend: Backend,
}

impl Store {
    /// Opens (creating if needed) the embedded SQLite fleet log in `data_dir`.
    pub async fn open_sqlite_in(data_dir: &Path) -> Result<Store, StoreError> {
        std::fs::create_dir_all(data_dir).map_err(|source| StoreError::DataDir {
            path: data_dir.display().to_string(),
            source,
        })?;
        let path = data_dir.join(SQLITE_FILE);
        Store::open(&format!("sqlite://{}?mode=rwc", path.display())).await
    }

    /// Opens the fleet log at `url` (`sqlite://PATH?mode=rwc` or `postgres://...`) and
    /// applies any pending migrations.
    pub async fn open(url: &str) -> Result<Store, StoreError> {
        sqlx::any::install_default_drivers();
        let backend: Backend = url.parse()?;
        let options = AnyPoolOptions::new().acquire_timeout(Duration::from_secs(10));
        let options = match backend {
            // One writer at a time in SQLite anyway; WAL lets readers run beside it.
            Backend::Sqlite => options.max_connections(4).after_connect(|conn, _meta| {
                Box::pin(async move {
                    for pragma in [
                        "PRAGMA journal_mode = WAL",
                        "PRAGMA synchronous = NORMAL",
                        "PRAGMA busy_timeout = 5000",
                        "PRAGMA foreign_keys = ON",
                    ] {
                        sqlx::query(pragma).execute(&mut *conn).await?;
                    }
                    Ok(())
                })
            }),
            Backend::Postgres => options.max_connections(8),
        };
        let pool = options.connect(url).await?;
        MIGRATOR.run(&pool).await?;
        Ok(Store { pool, backend })
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// SQLite's journal mode (`wal` for the fleet log), or `None` on PostgreSQL.
    pub async fn sqlite_journal_mode(&self) -> Result<Option<String>, StoreError> {
        if self.backend != Backend::Sqlite {
            return Ok(None);
        }
        let row = sqlx::query("PRAGMA journal_mode")
            .fetch_one(&self.pool)
            .await?;
        Ok(Some(row.try_get::<String, _>(0)?))
    }

    pub async fn close(&self) {
        self.pool.close().await;
    }

    // -- robots and missions ------------------------------------------------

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
        let rows = sqlx::query(
            "SELECT robot_id, first_seen_at_us, last_seen_at_us, journal_cursor FROM robots ORDER BY robot_id",
        )
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                Ok(RobotRow {
                    robot_id: row.try_get(0)?,
                    first_seen_at_us: row.try_get(1)?,
                    last_seen_at_us: row.try_get(2)?,
                    journal_cursor: from_db(row.try_get(3)?),
                })
            })
            .collect()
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

    pub async fn missions(&self, robot_id: &RobotId) -> Result<Vec<Mission>, StoreError> {
        let rows = sqlx::query(
            "SELECT mission_id, robot_id, started_at_us, ended_at_us FROM missions WHERE robot_id = $1 ORDER BY started_at_us",
        )
        .bind(robot_id.as_str())
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                Ok(Mission {
                    mission_id: row.try_get(0)?,
                    robot_id: row.try_get(1)?,
                    started_at_us: row.try_get(2)?,
                    ended_at_us: row.try_get(3)?,
                })
            })
            .collect()
    }

    // -- tracks ---------------------------------------------------------------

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

    /// Track rows of `robot_id` captured within `range`, oldest first, at most
    /// `limit`, starting after sequence number `after_seq` (for paging).
    pub async fn tracks(
        &self,
        robot_id: &RobotId,
        range: TimeRange,
        after_seq: Option<u64>,
        limit: u32,
    ) -> Result<Vec<StoredTrack>, StoreError> {
        let (from_us, to_us) = range.bounds();
        let after = match after_seq {
            Some(seq) => to_db("after_seq", seq)?,
            None => -1,
        };
        let rows = sqlx::query(
            "SELECT seq, received_at_us, source, body FROM tracks \
             WHERE robot_id = $1 AND captured_at_us >= $2 AND captured_at_us <= $3 AND seq > $4 \
             ORDER BY seq LIMIT $5",
        )
        .bind(robot_id.as_str())
        .bind(from_us)
        .bind(to_us)
        .bind(after)
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(stored_track).collect()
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

    // -- frames -----------------------------------------------------------------

    pub async fn insert_frame(&self, frame: &FrameRecord) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO frames (robot_id, captured_at_us, frame_seq, path, size_bytes) VALUES ($1, $2, $3, $4, $5) \
             ON CONFLICT (robot_id, captured_at_us, frame_seq) DO NOTHING",
        )
        .bind(frame.robot_id.as_str())
        .bind(frame.captured_at_us)
        .bind(frame.frame_seq)
        .bind(frame.path.as_str())
        .bind(frame.size_bytes)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    pub async fn frames(
        &self,
        robot_id: &RobotId,
        range: TimeRange,
        limit: u32,
    ) -> Result<Vec<FrameRecord>, StoreError> {
        let (from_us, to_us) = range.bounds();
        let rows = sqlx::query(
            "SELECT robot_id, captured_at_us, frame_seq, path, size_bytes FROM frames \
             WHERE robot_id = $1 AND captured_at_us >= $2 AND captured_at_us <= $3 ORDER BY captured_at_us LIMIT $4",
        )
        .bind(robot_id.as_str())
        .bind(from_us)
        .bind(to_us)
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(frame_record).collect()
    }

    /// Total bytes of recorded frames.
    pub async fn frames_bytes(&self) -> Result<u64, StoreError> {
        // SUM over BIGINT is NUMERIC in PostgreSQL, which `Any` cannot decode: sum here.
        let rows = sqlx::query("SELECT size_bytes FROM frames")
            .fetch_all(&self.pool)
            .await?;
        let mut total = 0u64;
        for row in &rows {
            total += from_db(row.try_get(0)?);
        }
        Ok(total)
    }

    /// The `count` oldest recorded frames (to enforce the recording cap).
    pub async fn oldest_frames(&self, count: u32) -> Result<Vec<FrameRecord>, StoreError> {
        let rows = sqlx::query(
            "SELECT robot_id, captured_at_us, frame_seq, path, size_bytes FROM frames ORDER BY captured_at_us LIMIT $1",
        )
        .bind(i64::from(count))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(frame_record).collect()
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

    // -- commands (audit) -------------------------------------------------------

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
        .bind(record.outcome.as_str())
        .bind(record.reason.clone())
        .bind(record.detail.clone())
        .bind(record.acked_at_us)
        .bind(record.ack_seq)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Records a command's outcome; a `pending` or `timeout` entry may still get its
    /// ack (late, or from backfill), an answered one keeps its first answer.
    /// Records the answer to `robot_id`'s command `command_id`; `false` when there is
    /// no such command of that robot still waiting (another robot's ack never
    /// completes it).
    // The row's key (robot, command) and its five answer columns, as the SQL has them.
    #[allow(clippy::too_many_arguments)]
    pub async fn complete_command(
        &self,
        robot_id: &str,
        command_id: &str,
        outcome: &str,
        reason: Option<&str>,
        detail: Option<&str>,
        acked_at_us: Option<i64>,
        ack_seq: Option<i64>,
    ) -> Result<bool, StoreError> {
        let done = sqlx::query(
            "UPDATE commands SET outcome = $1, reason = $2, detail = $3, acked_at_us = $4, ack_seq = $5 \
             WHERE command_id = $6 AND robot_id = $7 AND outcome IN ('pending', 'timeout')",
        )
        .bind(outcome)
        .bind(reason.map(str::to_owned))
        .bind(detail.map(str::to_owned))
        .bind(acked_at_us)
        .bind(ack_seq)
        .bind(command_id)
        .bind(robot_id)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() > 0)
    }

    pub async fn commands(
        &self,
        robot_id: Option<&RobotId>,
        range: TimeRange,
        limit: u32,
    ) -> Result<Vec<CommandRecord>, StoreError> {
        let (from_us, to_us) = range.bounds();
        let rows = sqlx::query(
            "SELECT command_id, robot_id, issued_by, issued_at_us, action_type, action, outcome, reason, detail, acked_at_us, ack_seq \
             FROM commands WHERE ($1 = '' OR robot_id = $1) AND issued_at_us >= $2 AND issued_at_us <= $3 \
             ORDER BY issued_at_us DESC LIMIT $4",
        )
        .bind(robot_id.map(RobotId::as_str).unwrap_or(""))
        .bind(from_us)
        .bind(to_us)
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                Ok(CommandRecord {
                    command_id: row.try_get(0)?,
                    robot_id: row.try_get(1)?,
                    issued_by: row.try_get(2)?,
                    issued_at_us: row.try_get(3)?,
                    action_type: row.try_get(4)?,
                    action: row.try_get(5)?,
                    outcome: row.try_get(6)?,
                    reason: row.try_get(7)?,
                    detail: row.try_get(8)?,
                    acked_at_us: row.try_get(9)?,
                    ack_seq: row.try_get(10)?,
                })
            })
            .collect()
    }

    // -- events -------------------------------------------------------------------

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
        let (from_us, to_us) = range.bounds();
        let rows = sqlx::query(
            "SELECT event_id, robot_id, at_us, kind, detail FROM events \
             WHERE ($1 = '' OR robot_id = $1) AND at_us >= $2 AND at_us <= $3 ORDER BY at_us DESC LIMIT $4",
        )
        .bind(robot_id.map(RobotId::as_str).unwrap_or(""))
        .bind(from_us)
        .bind(to_us)
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                Ok(EventRecord {
                    event_id: row.try_get(0)?,
                    robot_id: row.try_get(1)?,
                    at_us: row.try_get(2)?,
                    kind: row.try_get(3)?,
                    detail: row.try_get(4)?,
                })
            })
            .collect()
    }

    // -- users and sessions -------------------------------------------------------

    /// Creates a user; `false` if the name is taken.
    pub async fn create_user(&self, user: &UserRow) -> Result<bool, StoreError> {
        Ok(self.insert_user(user, "DO NOTHING").await? == 1)
    }

    /// Creates a user or replaces an existing one's role and password hash.
    pub async fn upsert_user(&self, user: &UserRow) -> Result<(), StoreError> {
        self.insert_user(
            user,
            "DO UPDATE SET role = excluded.role, password_hash = excluded.password_hash",
        )
        .await?;
        Ok(())
    }

    async fn insert_user(&self, user: &UserRow, on_conflict: &str) -> Result<u64, StoreError> {
        let sql = format!(
            "INSERT INTO users (username, role, password_hash, created_at_us) VALUES ($1, $2, $3, $4) \
             ON CONFLICT (username) {on_conflict}"
        );
        let done = sqlx::query(&sql)
            .bind(user.username.as_str())
            .bind(user.role.as_str())
            .bind(user.password_hash.as_str())
            .bind(user.created_at_us)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected())
    }

    pub async fn user(&self, username: &str) -> Result<Option<UserRow>, StoreError> {
        let row = sqlx::query(
            "SELECT username, role, password_hash, created_at_us FROM users WHERE username = $1",
        )
        .bind(username)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(user_row).transpose()
    }

    pub async fn users(&self) -> Result<Vec<UserRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT username, role, password_hash, created_at_us FROM users ORDER BY username",
        )
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(user_row).collect()
    }

    pub async fn user_count(&self) -> Result<u64, StoreError> {
        let row = sqlx::query("SELECT COUNT(*) FROM users")
            .fetch_one(&self.pool)
            .await?;
        Ok(from_db(row.try_get(0)?))
    }

    pub async fn create_session(
        &self,
        token_hash: &str,
        username: &str,
        now_us: i64,
        expires_at_us: i64,
    ) -> Result<(), StoreError> {
        sqlx::query("INSERT INTO sessions (token_hash, username, created_at_us, expires_at_us) VALUES ($1, $2, $3, $4)")
            .bind(token_hash)
            .bind(username)
            .bind(now_us)
            .bind(expires_at_us)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// The user owning an unexpired session.
    pub async fn session_user(
        &self,
        token_hash: &str,
        now_us: i64,
    ) -> Result<Option<UserRow>, StoreError> {
        let row = sqlx::query(
            "SELECT users.username, users.role, users.password_hash, users.created_at_us FROM sessions \
             JOIN users ON users.username = sessions.username WHERE sessions.token_hash = $1 AND sessions.expires_at_us > $2",
        )
        .bind(token_hash)
        .bind(now_us)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(user_row).transpose()
    }

    /// Ends every session of `username` (its password changed); how many there were.
    pub async fn delete_user_sessions(&self, username: &str) -> Result<u64, StoreError> {
        let done = sqlx::query("DELETE FROM sessions WHERE username = $1")
            .bind(username)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected())
    }

    pub async fn delete_session(&self, token_hash: &str) -> Result<(), StoreError> {
        sqlx::query("DELETE FROM sessions WHERE token_hash = $1")
            .bind(token_hash)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    // -- retention ------------------------------------------------------------------

    /// Deletes everything recorded before `before_us` (frames: only their index rows;
    /// the caller removes the files it gets back). Users are kept.
    pub async fn purge_before(
        &self,
        before_us: i64,
    ) -> Result<(Purged, Vec<FrameRecord>), StoreError> {
        let old_frames = sqlx::query(
            "SELECT robot_id, captured_at_us, frame_seq, path, size_bytes FROM frames WHERE captured_at_us < $1",
        )
        .bind(before_us)
        .fetch_all(&self.pool)
        .await?;
        let old_frames = old_frames
            .iter()
            .map(frame_record)
            .collect::<Result<Vec<_>, _>>()?;
        let mut purged = Purged::default();
        let mut tx = self.pool.begin().await?;
        purged.tracks = sqlx::query("DELETE FROM tracks WHERE captured_at_us < $1")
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
        purged.frames = sqlx::query("DELETE FROM frames WHERE captured_at_us < $1")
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
    for row in 0..rows {
        if row > 0 {
            sql.push(',');
        }
        sql.push('(');
        for column in 0..COLUMNS {
            if column > 0 {
                sql.push(',');
            }
            match backend {
                Backend::Sqlite => sql.push('?'),
                Backend::Postgres => {
                    sql.push('$');
                    sql.push_str(&(row * COLUMNS + column + 1).to_string());
                }
            }
        }
        sql.push(')');
    }
    sql.push_str(" ON CONFLICT (robot_id, seq) DO NOTHING");
    sql
}

fn stored_track(row: &AnyRow) -> Result<StoredTrack, StoreError> {
    let body: String = row.try_get(3)?;
    let update = wire::decode::<TrackUpdate>(body.as_bytes()).map_err(|e| StoreError::Corrupt {
        what: "track row",
        detail: e.to_string(),
    })?;
    Ok(StoredTrack {
        seq: from_db(row.try_get(0)?),
        received_at_us: row.try_get(1)?,
        source: row.try_get(2)?,
        update,
    })
}

fn frame_record(row: &AnyRow) -> Result<FrameRecord, StoreError> {
    Ok(FrameRecord {
        robot_id: row.try_get(0)?,
        captured_at_us: row.try_get(1)?,
        frame_seq: row.try_get(2)?,
        path: row.try_get(3)?,
        size_bytes: row.try_get(4)?,
    })
}

fn user_row(row: &AnyRow) -> Result<UserRow, StoreError> {
    Ok(UserRow {
        username: row.try_get(0)?,
        role: row.try_get(1)?,
        password_hash: row.try_get(2)?,
        created_at_us: row.try_get(3)?,
    })
}

impl FromStr for Backend {
    type Err = StoreError;
    fn from_str(url: &str) -> Result<Self, Self::Err> {
        if url.starts_with("sqlite:") {
            Ok(Backend::Sqlite)
        } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Ok(Backend::Postgres)
        } else {
            Err(StoreError::UnsupportedUrl {
                url: url.to_owned(),
            })
        }
    }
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
        let sql = track_insert_sql(2, Backend::Sqlite);
        assert!(
            sql.contains("VALUES (?,?,?,?,?,?,?,?,?),(?,?,?,?,?,?,?,?,?) ON CONFLICT"),
            "{sql}"
        );
    }

    #[test]
    fn urls_pick_the_backend() {
        assert_eq!(
            "sqlite:///tmp/x.sqlite".parse::<Backend>().unwrap(),
            Backend::Sqlite
        );
        assert_eq!(
            "postgres://u@127.0.0.1/db".parse::<Backend>().unwrap(),
            Backend::Postgres
        );
        let error = "mysql://x".parse::<Backend>().unwrap_err().to_string();
        assert!(error.contains("neither sqlite"), "{error}");
    }

    #[test]
    fn sequence_numbers_beyond_63_bits_are_refused() {
        assert_eq!(to_db("seq", 5).unwrap(), 5);
        assert!(matches!(
            to_db("seq", u64::MAX),
            Err(StoreError::OutOfRange { field: "seq", .. })
        ));
    }
}
