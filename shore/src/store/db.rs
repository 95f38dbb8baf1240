//! The fleet log's connection: opening SQLite or PostgreSQL through sqlx's `Any`
//! driver, the migrations, the error type and the integer conversions every query
//! shares.

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use sqlx::any::AnyPoolOptions;
use sqlx::{AnyPool, Row};

/// Migrations, embedded in the binary.
static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");

/// File name of the embedded SQLite fleet log inside the data directory.
pub const SQLITE_FILE: &str = "fleet.sqlite";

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

/// An enum column read back: the one of `all` whose `as_str` spelling is `name`.
pub(super) fn from_column<T: Copy>(
    all: &[T],
    as_str: fn(T) -> &'static str,
    what: &'static str,
    name: &str,
) -> Result<T, StoreError> {
    all.iter()
        .copied()
        .find(|value| as_str(*value) == name)
        .ok_or_else(|| StoreError::Corrupt {
            what,
            detail: name.to_owned(),
        })
}

pub(super) fn from_db(value: i64) -> u64 {
    // Values are only ever written through `to_db`, so they are never negative.
    u64::try_from(value).unwrap_or(0)
}

/// A time range in unix microseconds, both ends inclusive; `None` is open.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TimeRange {
    pub from_us: Option<i64>,
    pub to_us: Option<i64>,
}

impl TimeRange {
    pub(super) fn bounds(&self) -> (i64, i64) {
        (
            self.from_us.unwrap_or(i64::MIN),
            self.to_us.unwrap_or(i64::MAX),
        )
    }
}

/// The fleet log. Cheap to clone (a pool handle).
#[derive(Debug, Clone)]
pub struct Store {
    pub(super) pool: AnyPool,
    pub(super) backend: Backend,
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

    /// The rows of a log (events, commands), newest first: the whole fleet's by
    /// `all` (`$1`, `$2` the range, `$3` the limit) or one robot's by `of_robot`
    /// (`$1` the robot, then the same). Two queries, not `($1 = '' OR robot_id =
    /// $1)`, which no index serves.
    pub(super) async fn log_rows<T>(
        &self,
        (all, of_robot): (&'static str, &'static str),
        robot_id: Option<&seatrack_common::keys::RobotId>,
        range: TimeRange,
        limit: u32,
    ) -> Result<Vec<T>, StoreError>
    where
        T: for<'r> sqlx::FromRow<'r, sqlx::any::AnyRow> + Send + Unpin,
    {
        let (from_us, to_us) = range.bounds();
        let query = match robot_id {
            Some(robot_id) => sqlx::query_as(of_robot).bind(robot_id.as_str()),
            None => sqlx::query_as(all),
        };
        Ok(query
            .bind(from_us)
            .bind(to_us)
            .bind(i64::from(limit))
            .fetch_all(&self.pool)
            .await?)
    }

    pub async fn close(&self) {
        self.pool.close().await;
    }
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
