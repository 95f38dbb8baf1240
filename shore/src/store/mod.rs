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
//!
//! One file per concern: `db` (opening, migrations, errors), `robots` (robots,
//! missions, the backfill cursor), `tracks`, `frames`, `audit` (the command audit
//! log), `events`, `users` (accounts and sessions), `retention`.

mod audit;
mod db;
mod events;
mod frames;
mod retention;
mod robots;
mod tracks;
mod users;

pub use audit::{CommandAnswer, CommandOutcome, CommandRecord};
pub use db::{Backend, SQLITE_FILE, Store, StoreError, TimeRange, to_db};
pub use events::EventRecord;
pub use frames::FrameRecord;
pub use retention::Purged;
pub use robots::{Mission, RobotRow};
pub use tracks::{StoredTrack, TRACK_BATCH_ROWS, TrackRow, TrackRows, TrackSource};
pub use users::MAX_SESSIONS_PER_USER;
pub use users::UserRow;
