//! Operator accounts and their sessions (tokens stored as hashes only).

use sqlx::Row;

use super::db::{Store, StoreError, from_db};
use crate::role::Role;

/// An operator account.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct UserRow {
    pub username: String,
    #[sqlx(try_from = "String")]
    pub role: Role,
    pub password_hash: String,
    pub created_at_us: i64,
}

/// Sessions one user may hold: at a login past it, the oldest ends.
pub const MAX_SESSIONS_PER_USER: u32 = 64;

impl Store {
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
        let row = sqlx::query_as(
            "SELECT username, role, password_hash, created_at_us FROM users WHERE username = $1",
        )
        .bind(username)
        .fetch_optional(&self.pool)
        .await?;
        Ok(row)
    }

    pub async fn users(&self) -> Result<Vec<UserRow>, StoreError> {
        let rows = sqlx::query_as(
            "SELECT username, role, password_hash, created_at_us FROM users ORDER BY username",
        )
        .fetch_all(&self.pool)
        .await?;
        Ok(rows)
    }

    pub async fn user_count(&self) -> Result<u64, StoreError> {
        let row = sqlx::query("SELECT COUNT(*) FROM users")
            .fetch_one(&self.pool)
            .await?;
        Ok(from_db(row.try_get(0)?))
    }

    /// Stores a new session of `username`, and ends the user's expired ones and
    /// those past the newest [`MAX_SESSIONS_PER_USER`]: every login makes a row, and
    /// only retention (30 days, or never) deleted them.
    pub async fn create_session(
        &self,
        token_hash: &str,
        username: &str,
        now_us: i64,
        expires_at_us: i64,
    ) -> Result<(), StoreError> {
        let mut transaction = self.pool.begin().await?;
        sqlx::query("INSERT INTO sessions (token_hash, username, created_at_us, expires_at_us) VALUES ($1, $2, $3, $4)")
            .bind(token_hash)
            .bind(username)
            .bind(now_us)
            .bind(expires_at_us)
            .execute(&mut *transaction)
            .await?;
        sqlx::query(
            "DELETE FROM sessions WHERE username = $1 AND token_hash <> $2 AND (expires_at_us <= $3 \
             OR token_hash NOT IN (SELECT token_hash FROM sessions WHERE username = $1 AND token_hash <> $2 \
             ORDER BY created_at_us DESC, token_hash LIMIT $4))",
        )
        .bind(username)
        .bind(token_hash)
        .bind(now_us)
        .bind(i64::from(MAX_SESSIONS_PER_USER - 1))
        .execute(&mut *transaction)
        .await?;
        transaction.commit().await?;
        Ok(())
    }

    /// The user owning an unexpired session.
    pub async fn session_user(
        &self,
        token_hash: &str,
        now_us: i64,
    ) -> Result<Option<UserRow>, StoreError> {
        let row = sqlx::query_as(
            "SELECT users.username, users.role, users.password_hash, users.created_at_us FROM sessions \
             JOIN users ON users.username = sessions.username WHERE sessions.token_hash = $1 AND sessions.expires_at_us > $2",
        )
        .bind(token_hash)
        .bind(now_us)
        .fetch_optional(&self.pool)
        .await?;
        Ok(row)
    }

    /// When the session `token_hash` expires (unix microseconds), if it exists.
    pub async fn session_expires_at(&self, token_hash: &str) -> Result<Option<i64>, StoreError> {
        let row: Option<(i64,)> =
            sqlx::query_as("SELECT expires_at_us FROM sessions WHERE token_hash = $1")
                .bind(token_hash)
                .fetch_optional(&self.pool)
                .await?;
        Ok(row.map(|(at,)| at))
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
}
