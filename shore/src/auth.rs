//! Operator accounts and sessions: roles, argon2id password hashes, random session
//! tokens stored only as their SHA-256, and the per-user command rate limit.
//!
//! **Invariant:** a password or token is never logged or stored in the clear.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use argon2::Argon2;
use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use rand::RngCore;
use seatrack_common::time::now_us;
use sha2::{Digest, Sha256};
use tokio_util::sync::CancellationToken;

pub use crate::role::{Role, UnknownRole};
use crate::store::{Store, StoreError, UserRow};

/// How long a login lasts.
pub const DEFAULT_SESSION_TTL: Duration = Duration::from_secs(12 * 3600);
/// Shortest password accepted.
pub const MIN_PASSWORD_LEN: usize = 8;
/// Name of the browser's session cookie.
pub const SESSION_COOKIE: &str = "seatrack_session";

/// Why an account operation failed.
#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    #[error(transparent)]
    BadRole(#[from] UnknownRole),
    #[error("user name must be 1..64 ASCII letters, digits, '.', '-' or '_'")]
    BadUsername,
    #[error("password must be at least {MIN_PASSWORD_LEN} characters")]
    WeakPassword,
    #[error("user {0:?} already exists")]
    UserExists(String),
    #[error("no user {0:?}")]
    UnknownUser(String),
    #[error("password hashing failed: {0}")]
    Hash(String),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// A logged-in user.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct User {
    pub username: String,
    pub role: Role,
}

fn check_username(username: &str) -> Result<(), AuthError> {
    let valid = !username.is_empty()
        && username.len() <= 64
        && username
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_'));
    if valid {
        Ok(())
    } else {
        Err(AuthError::BadUsername)
    }
}

/// An argon2id PHC hash of `password` with a fresh random salt.
pub fn hash_password(password: &str) -> Result<String, AuthError> {
    let salt = SaltString::generate(&mut rand::rngs::OsRng);
    Argon2::default()
        .hash_password(password.as_bytes(), &salt)
        .map(|hash| hash.to_string())
        .map_err(|e| AuthError::Hash(e.to_string()))
}

/// Whether `password` matches `hash`; a malformed hash never matches.
pub fn verify_password(hash: &str, password: &str) -> bool {
    PasswordHash::new(hash).is_ok_and(|parsed| {
        Argon2::default()
            .verify_password(password.as_bytes(), &parsed)
            .is_ok()
    })
}

/// A new session token: 32 random bytes, hex.
pub fn new_token() -> String {
    let mut bytes = [0u8; 32];
    rand::rngs::OsRng.fill_bytes(&mut bytes);
    hex(&bytes)
}

/// What the fleet log stores for a token.
pub fn token_hash(token: &str) -> String {
    hex(&Sha256::digest(token.as_bytes()))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// A random password for the first admin when none is given.
pub fn random_password() -> String {
    let mut bytes = [0u8; 12];
    rand::rngs::OsRng.fill_bytes(&mut bytes);
    hex(&bytes)
}

/// Creates an account (hashing off the async workers).
pub async fn add_user(
    store: &Store,
    username: &str,
    password: &str,
    role: Role,
) -> Result<User, AuthError> {
    let row = user_row(username, password, role).await?;
    if !store.create_user(&row).await? {
        return Err(AuthError::UserExists(username.to_owned()));
    }
    Ok(User {
        username: username.to_owned(),
        role,
    })
}

/// Creates an account, or gives an existing one this role and password (the demo's
/// users, reset at every start). Every session of the account ends: a new password
/// locks out whoever logged in with the old one.
pub async fn set_user(
    store: &Store,
    username: &str,
    password: &str,
    role: Role,
) -> Result<User, AuthError> {
    let row = user_row(username, password, role).await?;
    store.upsert_user(&row).await?;
    store.delete_user_sessions(username).await?;
    Ok(User {
        username: username.to_owned(),
        role,
    })
}

/// Gives the existing account `username` a new password, keeping its role. Every
/// session of the account ends in the fleet log (the caller closes its live
/// connections: [`LiveSessions::revoke_user`]).
pub async fn reset_password(
    store: &Store,
    username: &str,
    password: &str,
) -> Result<User, AuthError> {
    let Some(existing) = store.user(username).await? else {
        return Err(AuthError::UnknownUser(username.to_owned()));
    };
    set_user(store, username, password, existing.role).await
}

async fn user_row(username: &str, password: &str, role: Role) -> Result<UserRow, AuthError> {
    check_username(username)?;
    if password.chars().count() < MIN_PASSWORD_LEN {
        return Err(AuthError::WeakPassword);
    }
    let password = password.to_owned();
    let password_hash = tokio::task::spawn_blocking(move || hash_password(&password))
        .await
        .map_err(|e| AuthError::Hash(e.to_string()))??;
    Ok(UserRow {
        username: username.to_owned(),
        role,
        password_hash,
        created_at_us: now_us(),
    })
}

/// A successful login.
#[derive(Debug, Clone)]
pub struct Login {
    pub token: String,
    pub user: User,
    pub expires_at_us: i64,
}

/// What a login attempt found.
#[derive(Debug, Clone)]
pub enum LoginOutcome {
    LoggedIn(Login),
    /// The account exists; the password is not its.
    WrongPassword,
    /// No such account (the password was still checked against a dummy hash).
    UnknownUser,
}

/// Checks a user name and password; on success opens a session.
pub async fn login(
    store: &Store,
    username: &str,
    password: &str,
    ttl: Duration,
) -> Result<Option<Login>, AuthError> {
    Ok(match try_login(store, username, password, ttl).await? {
        LoginOutcome::LoggedIn(login) => Some(login),
        LoginOutcome::WrongPassword | LoginOutcome::UnknownUser => None,
    })
}

/// [`login`], telling a wrong password of an existing account from an unknown one
/// (for the login limits; the client is told neither).
pub async fn try_login(
    store: &Store,
    username: &str,
    password: &str,
    ttl: Duration,
) -> Result<LoginOutcome, AuthError> {
    let row = if check_username(username).is_ok() {
        store.user(username).await?
    } else {
        None
    };
    // Verify against something even for unknown users, so timing does not tell
    // which user names exist.
    let hash = row
        .as_ref()
        .map(|row| row.password_hash.clone())
        .unwrap_or_else(|| dummy_hash().to_owned());
    let password = password.to_owned();
    let matches = tokio::task::spawn_blocking(move || verify_password(&hash, &password))
        .await
        .map_err(|e| AuthError::Hash(e.to_string()))?;
    let row = match row {
        None => return Ok(LoginOutcome::UnknownUser),
        Some(_) if !matches => return Ok(LoginOutcome::WrongPassword),
        Some(row) => row,
    };
    let role = row.role;
    let token = new_token();
    let now = now_us();
    let expires_at_us = now.saturating_add(i64::try_from(ttl.as_micros()).unwrap_or(i64::MAX));
    store
        .create_session(&token_hash(&token), &row.username, now, expires_at_us)
        .await?;
    Ok(LoginOutcome::LoggedIn(Login {
        token,
        user: User {
            username: row.username,
            role,
        },
        expires_at_us,
    }))
}

/// The user a session token belongs to, if it is valid and unexpired.
pub async fn authenticate(store: &Store, token: &str) -> Result<Option<User>, AuthError> {
    let Some(row) = store.session_user(&token_hash(token), now_us()).await? else {
        return Ok(None);
    };
    Ok(Some(User {
        role: row.role,
        username: row.username,
    }))
}

/// When the session `token` expires (unix microseconds), if it exists.
pub async fn session_expires_at(store: &Store, token: &str) -> Result<Option<i64>, AuthError> {
    Ok(store.session_expires_at(&token_hash(token)).await?)
}

pub async fn logout(store: &Store, token: &str) -> Result<(), AuthError> {
    Ok(store.delete_session(&token_hash(token)).await?)
}

/// An argon2id hash of a random string nobody knows, made once.
fn dummy_hash() -> &'static str {
    static DUMMY: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    DUMMY.get_or_init(|| hash_password(&random_password()).unwrap_or_default())
}

/// The most live connections (websockets and MJPEG streams together) one user may
/// have open: the dashboard opens two sockets and a stream or two per tab.
pub const MAX_LIVE_PER_USER: usize = 32;

/// A user has [`MAX_LIVE_PER_USER`] live connections open already.
#[derive(Debug, thiserror::Error)]
#[error(
    "{username} has {MAX_LIVE_PER_USER} live connections (websockets and streams) open; close one first"
)]
pub struct LiveLimit {
    pub username: String,
}

/// Live connections (websockets and MJPEG streams) by the session they were opened
/// with, so ending a session closes them at once.
#[derive(Debug, Default)]
pub struct LiveSessions {
    next_id: std::sync::atomic::AtomicU64,
    open: Mutex<Vec<LiveEntry>>,
}

#[derive(Debug)]
struct LiveEntry {
    id: u64,
    token_hash: String,
    username: String,
    closed: CancellationToken,
}

/// A registered connection; dropping it unregisters.
#[derive(Debug)]
pub struct LiveSession {
    sessions: Arc<LiveSessions>,
    id: u64,
    /// Cancelled when the session ends (or the parent token is).
    pub closed: CancellationToken,
}

impl LiveSessions {
    /// Registers a connection of `token`'s session (of `username`), closed when that
    /// session ends (logout, a password reset, or its expiry at `expires_at_us`),
    /// as a child of `parent` (the shore's shutdown).
    pub fn register(
        self: &Arc<Self>,
        token: &str,
        username: &str,
        expires_at_us: i64,
        parent: &CancellationToken,
    ) -> Result<LiveSession, LiveLimit> {
        let mut open = self.lock();
        if open
            .iter()
            .filter(|entry| entry.username == username)
            .count()
            >= MAX_LIVE_PER_USER
        {
            return Err(LiveLimit {
                username: username.to_owned(),
            });
        }
        let closed = parent.child_token();
        // The session's expiry ends it too; the timer goes with the connection.
        // (At most a year: a timer that far out is as good as none.)
        let left_us = u64::try_from(expires_at_us.saturating_sub(now_us()))
            .unwrap_or(0)
            .min(365 * 86_400 * 1_000_000);
        let expiry = closed.clone();
        tokio::spawn(async move {
            tokio::select! {
                () = tokio::time::sleep(Duration::from_micros(left_us)) => expiry.cancel(),
                () = expiry.cancelled() => {}
            }
        });
        let id = self
            .next_id
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        open.push(LiveEntry {
            id,
            token_hash: token_hash(token),
            username: username.to_owned(),
            closed: closed.clone(),
        });
        Ok(LiveSession {
            sessions: self.clone(),
            id,
            closed,
        })
    }

    /// Closes the connections of the session `token`.
    pub fn revoke_token(&self, token: &str) {
        let hash = token_hash(token);
        self.revoke(|entry| entry.token_hash == hash);
    }

    /// Closes every connection of `username`.
    pub fn revoke_user(&self, username: &str) {
        self.revoke(|entry| entry.username == username);
    }

    /// Connections open now.
    pub fn len(&self) -> usize {
        self.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn revoke(&self, matches: impl Fn(&LiveEntry) -> bool) {
        for entry in self.lock().iter().filter(|entry| matches(entry)) {
            entry.closed.cancel();
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<LiveEntry>> {
        self.open.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl Drop for LiveSession {
    fn drop(&mut self) {
        // Ends its expiry timer.
        self.closed.cancel();
        let id = self.id;
        self.sessions.lock().retain(|entry| entry.id != id);
    }
}

/// The longest wait a rate-limited client is told (`Retry-After`).
pub const MAX_COMMAND_WAIT: Duration = Duration::from_secs(3600);

/// Per-user token buckets for commands.
#[derive(Debug)]
pub struct RateLimiter {
    per_second: f64,
    burst: f64,
    buckets: Mutex<HashMap<String, (f64, Instant)>>,
}

impl RateLimiter {
    pub fn new(per_second: f64, burst: u32) -> RateLimiter {
        RateLimiter {
            per_second: per_second.max(0.0),
            burst: f64::from(burst.max(1)),
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// Takes one token for `username` at `now`; `Err(wait)` if none is left.
    pub fn check(&self, username: &str, now: Instant) -> Result<(), Duration> {
        let mut buckets = self.buckets.lock().unwrap_or_else(|p| p.into_inner());
        let (tokens, at) = buckets
            .entry(username.to_owned())
            .or_insert((self.burst, now));
        let elapsed = now.saturating_duration_since(*at).as_secs_f64();
        *tokens = (*tokens + elapsed * self.per_second).min(self.burst);
        *at = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            Ok(())
        } else {
            // A rate of 0 (or one so small the wait is past `Duration`) waits the
            // longest a client is ever told to.
            let wait = Duration::try_from_secs_f64((1.0 - *tokens) / self.per_second)
                .unwrap_or(MAX_COMMAND_WAIT);
            Err(wait.min(MAX_COMMAND_WAIT))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passwords_verify_only_against_their_hash() {
        let hash = hash_password("correct horse").unwrap();
        assert!(hash.starts_with("$argon2id$"), "{hash}");
        assert!(verify_password(&hash, "correct horse"));
        assert!(!verify_password(&hash, "wrong horse"));
        assert!(!verify_password("not a hash", "correct horse"));
        assert!(dummy_hash().starts_with("$argon2id$"));
    }

    #[test]
    fn tokens_are_random_and_hashed() {
        let (a, b) = (new_token(), new_token());
        assert_ne!(a, b);
        assert_eq!(a.len(), 64);
        assert_eq!(token_hash(&a).len(), 64);
        assert_ne!(token_hash(&a), a);
        assert_eq!(
            token_hash("abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn roles_order_permissions() {
        assert!(!Role::Viewer.can_command());
        assert!(Role::Operator.can_command() && Role::Admin.can_command());
        assert_eq!("operator".parse::<Role>().unwrap(), Role::Operator);
        assert!(
            "root"
                .parse::<Role>()
                .unwrap_err()
                .to_string()
                .contains("not one of")
        );
    }

    #[tokio::test]
    async fn ending_a_session_closes_its_connections_only() {
        let sessions = Arc::new(LiveSessions::default());
        let shutdown = CancellationToken::new();
        let a = sessions
            .register("token-a", "olga", i64::MAX, &shutdown)
            .unwrap();
        let b = sessions
            .register("token-b", "olga", i64::MAX, &shutdown)
            .unwrap();
        let c = sessions
            .register("token-c", "ivan", i64::MAX, &shutdown)
            .unwrap();
        sessions.revoke_token("token-a");
        assert!(a.closed.is_cancelled());
        assert!(!b.closed.is_cancelled() && !c.closed.is_cancelled());
        sessions.revoke_user("olga");
        assert!(b.closed.is_cancelled() && !c.closed.is_cancelled());
        drop((a, b));
        assert_eq!(sessions.len(), 1);
        shutdown.cancel();
        assert!(c.closed.is_cancelled());
    }

    #[tokio::test]
    async fn a_user_has_at_most_the_live_limit_open() {
        let sessions = Arc::new(LiveSessions::default());
        let shutdown = CancellationToken::new();
        let mut open: Vec<LiveSession> = (0..MAX_LIVE_PER_USER)
            .map(|_| sessions.register("t", "olga", i64::MAX, &shutdown).unwrap())
            .collect();
        let refused = sessions
            .register("t", "olga", i64::MAX, &shutdown)
            .unwrap_err();
        assert!(refused.to_string().contains("close one first"), "{refused}");
        let _other = sessions.register("u", "ivan", i64::MAX, &shutdown).unwrap();
        open.pop();
        let _again = sessions.register("t", "olga", i64::MAX, &shutdown).unwrap();
    }

    #[tokio::test]
    async fn a_session_s_expiry_closes_its_connections() {
        let sessions = Arc::new(LiveSessions::default());
        let shutdown = CancellationToken::new();
        let soon = sessions
            .register("token-a", "olga", now_us() + 50_000, &shutdown)
            .unwrap();
        let later = sessions
            .register("token-b", "olga", i64::MAX, &shutdown)
            .unwrap();
        tokio::time::timeout(Duration::from_secs(10), soon.closed.cancelled())
            .await
            .expect("closed at its session's expiry");
        assert!(!later.closed.is_cancelled());
        // One already expired is closed at once.
        let gone = sessions.register("token-c", "olga", 0, &shutdown).unwrap();
        tokio::time::timeout(Duration::from_secs(10), gone.closed.cancelled())
            .await
            .expect("closed at once");
    }

    #[test]
    fn rate_limit_refills_over_time() {
        let limiter = RateLimiter::new(2.0, 3);
        let start = Instant::now();
        for _ in 0..3 {
            assert!(limiter.check("alice", start).is_ok());
        }
        let wait = limiter.check("alice", start).unwrap_err();
        assert!(wait <= Duration::from_millis(500), "{wait:?}");
        assert!(limiter.check("bob", start).is_ok(), "buckets are per user");
        assert!(
            limiter
                .check("alice", start + Duration::from_millis(600))
                .is_ok()
        );
    }

    #[test]
    fn a_rate_too_small_for_a_duration_waits_the_longest() {
        for rate in [0.0, 1e-20, f64::MIN_POSITIVE, f64::NAN] {
            let limiter = RateLimiter::new(rate, 1);
            let start = Instant::now();
            assert!(limiter.check("alice", start).is_ok());
            assert_eq!(
                limiter.check("alice", start),
                Err(MAX_COMMAND_WAIT),
                "{rate}"
            );
        }
    }
}
