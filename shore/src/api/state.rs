//! What every handler gets: [`AppState`], and the HTTP side's [`ApiOptions`].

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use tokio_util::sync::CancellationToken;

use crate::commands::Commands;
use crate::fleet::Fleet;
use crate::metrics::Metrics;
use crate::store::Store;

/// Options of the HTTP side.
#[derive(Debug, Clone)]
pub struct ApiOptions {
    /// The dashboard's static files; `None` serves none.
    pub web_dir: Option<PathBuf>,
    /// Origins allowed cross-origin requests; empty (the default) sends no CORS
    /// headers at all, so browsers refuse cross-origin use.
    pub cors_origins: Vec<String>,
    pub session_ttl: Duration,
    /// Mark the session cookie `Secure` (set when served behind TLS).
    pub secure_cookie: bool,
    /// The HTTP accept loop's bounds (header-read timeout, connections open).
    pub limits: crate::http::ServeLimits,
}

impl Default for ApiOptions {
    fn default() -> Self {
        ApiOptions {
            web_dir: None,
            cors_origins: Vec::new(),
            session_ttl: crate::auth::DEFAULT_SESSION_TTL,
            secure_cookie: false,
            limits: crate::http::ServeLimits::default(),
        }
    }
}

/// What every handler gets.
#[derive(Clone)]
pub struct AppState {
    /// The fleet log.
    pub store: Store,
    /// Live fleet state and broadcasts.
    pub fleet: Arc<Fleet>,
    pub metrics: Arc<Metrics>,
    /// Operator commands.
    pub commands: Arc<Commands>,
    /// Where recorded frames are (paths in the fleet log are relative to it).
    pub frames_dir: PathBuf,
    pub options: Arc<ApiOptions>,
    /// Cancelled at shutdown: ends websocket sessions and MJPEG streams.
    pub shutdown: CancellationToken,
    /// Open websockets by session: logout closes them.
    pub live_sessions: Arc<crate::auth::LiveSessions>,
    /// Login limits and the password-hashing pool.
    pub login_guard: Arc<crate::login_guard::LoginGuard>,
}
