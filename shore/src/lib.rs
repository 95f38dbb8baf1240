//! seatrack on shore: fleet ingest over Zenoh, live fleet state, the fleet log
//! (SQLite or PostgreSQL), operator commands, and the REST + websocket API that the
//! dashboard in `web/` uses.
//!
//! Data flows `ingest` (Zenoh in) -> `fleet` (live state) and `store` (fleet log) ->
//! `api` (REST, websocket, auth). [`Shore::start`] wires them on an open store and
//! Zenoh session; [`Shore::serve`] serves a bound listener until the shutdown token
//! is cancelled. `cli` is the `seatrack shore` command line.

pub mod api;
pub mod auth;
pub mod cli;
pub mod commands;
pub mod enrolment;
pub mod events;
pub mod fleet;
pub mod http;
pub mod ingest;
pub mod login_guard;
pub mod metrics;
pub mod role;
pub mod store;
#[cfg(any(test, feature = "testing"))]
pub mod testing;
pub mod zenoh_refusals;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use seatrack_common::time::now_us;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tracing::{info, warn};

use crate::api::{ApiOptions, AppState};
use crate::auth::{RateLimiter, Role};
use crate::commands::{Commands, DEFAULT_ACK_TIMEOUT};
use crate::events::Events;
use crate::fleet::Fleet;
use crate::ingest::{Ingest, IngestError, IngestOptions};
use crate::metrics::Metrics;
use crate::store::{Store, StoreError};

/// Default HTTP address: loopback only; put a TLS proxy in front for a real station.
pub const DEFAULT_HTTP: &str = "127.0.0.1:8080";
/// Default retention of the fleet log.
pub const DEFAULT_RETENTION: Duration = Duration::from_secs(30 * 24 * 3600);
/// How often retention runs.
pub const RETENTION_EVERY: Duration = Duration::from_secs(3600);
/// User name of the first admin.
pub const FIRST_ADMIN: &str = "admin";

/// Everything `seatrack shore` can be told, beyond the store and the session.
#[derive(Debug, Clone)]
pub struct ShoreOptions {
    pub ingest: IngestOptions,
    pub api: ApiOptions,
    pub ack_timeout: Duration,
    /// Commands per second per user, and the burst allowed.
    pub command_rate: f64,
    pub command_burst: u32,
    /// Fleet-log rows older than this are deleted; `None` keeps everything.
    pub retention: Option<Duration>,
    /// The session enforces zenoh's access control (and so has its admin space open):
    /// its drops are counted in `/metrics` ([`zenoh_refusals`]).
    pub zenoh_access_control: bool,
}

impl Default for ShoreOptions {
    fn default() -> Self {
        ShoreOptions {
            ingest: IngestOptions::default(),
            api: ApiOptions::default(),
            ack_timeout: DEFAULT_ACK_TIMEOUT,
            command_rate: 5.0,
            command_burst: 10,
            retention: Some(DEFAULT_RETENTION),
            zenoh_access_control: false,
        }
    }
}

/// Why the shore could not start.
#[derive(Debug, thiserror::Error)]
pub enum ShoreError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("cannot start ingest: {0}")]
    Ingest(#[from] IngestError),
    #[error("cannot create the first admin: {0}")]
    Auth(#[from] auth::AuthError),
    #[error("cannot read {path}: {source}")]
    ReadFile {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// A running shore: ingest started, ready to serve HTTP.
pub struct Shore {
    /// What the API serves from.
    pub state: AppState,
    /// Ingest, for running a backfill on request (tests, tools).
    pub ingest: Arc<Ingest>,
    tracker: TaskTracker,
    shutdown: CancellationToken,
}

impl Shore {
    /// Starts ingest on `session` into `store`. Tasks stop when `shutdown` is cancelled.
    pub async fn start(
        store: Store,
        session: zenoh::Session,
        options: ShoreOptions,
        shutdown: CancellationToken,
    ) -> Result<Shore, ShoreError> {
        let fleet = Arc::new(Fleet::new());
        let metrics = Arc::new(Metrics::new());
        let events = Events::new(store.clone(), fleet.clone());
        let commands = Arc::new(Commands::new(
            session.clone(),
            store.clone(),
            fleet.clone(),
            metrics.clone(),
            events.clone(),
            options.ack_timeout,
            RateLimiter::new(options.command_rate, options.command_burst),
        ));
        let frames_dir = options.ingest.frames_dir.clone();
        let tracker = TaskTracker::new();
        tracker.spawn(zenoh_refusals::watch(
            session.clone(),
            metrics.clone(),
            options.zenoh_access_control,
            shutdown.child_token(),
        ));
        let ingest = Ingest::new(
            session,
            store.clone(),
            fleet.clone(),
            metrics.clone(),
            commands.clone(),
            events,
            options.ingest.clone(),
        );
        ingest.start(&tracker, shutdown.child_token()).await?;
        if let Some(retention) = options.retention {
            let store = store.clone();
            let frames_dir = frames_dir.clone();
            let stop = shutdown.child_token();
            tracker.spawn(async move { retention_loop(store, frames_dir, retention, stop).await });
        }
        let state = AppState {
            store,
            fleet,
            metrics,
            commands,
            frames_dir,
            options: Arc::new(options.api),
            shutdown: shutdown.clone(),
            live_sessions: Arc::default(),
            login_guard: Arc::default(),
        };
        Ok(Shore {
            state,
            ingest,
            tracker,
            shutdown,
        })
    }

    /// The HTTP application.
    pub fn app(&self) -> axum::Router {
        api::app(self.state.clone())
    }

    /// Serves HTTP on `listener` until shutdown, then waits for ingest to flush.
    pub async fn serve(self, listener: TcpListener) -> std::io::Result<()> {
        let app = self.app();
        let shutdown = self.shutdown.clone();
        http::serve(listener, app, self.state.options.limits, async move {
            shutdown.cancelled_owned().await
        })
        .await?;
        self.stop().await;
        Ok(())
    }

    /// Waits for every task after shutdown (the fleet-log writer drains its queue).
    pub async fn stop(self) {
        self.shutdown.cancel();
        self.tracker.close();
        self.tracker.wait().await;
        self.state.store.close().await;
        info!("shore stopped");
    }
}

/// Creates the first admin if there are no users: with the password in
/// `password_file`, or a random one returned so the caller can print it once.
pub async fn ensure_first_admin(
    store: &Store,
    password_file: Option<&std::path::Path>,
) -> Result<Option<String>, ShoreError> {
    if store.user_count().await? > 0 {
        return Ok(None);
    }
    let (password, generated) = match password_file {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|source| ShoreError::ReadFile {
                path: path.to_owned(),
                source,
            })?;
            (text.trim_end_matches(['\n', '\r']).to_owned(), false)
        }
        None => (auth::random_password(), true),
    };
    auth::add_user(store, FIRST_ADMIN, &password, Role::Admin).await?;
    info!(username = FIRST_ADMIN, "first admin created");
    Ok(generated.then_some(password))
}

async fn retention_loop(
    store: Store,
    frames_dir: PathBuf,
    retention: Duration,
    shutdown: CancellationToken,
) {
    let mut every = tokio::time::interval(RETENTION_EVERY);
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => return,
            _ = every.tick() => {}
        }
        let cutoff =
            now_us().saturating_sub(i64::try_from(retention.as_micros()).unwrap_or(i64::MAX));
        match store.purge_before(cutoff).await {
            Ok((purged, frames)) => {
                for frame in frames {
                    let _ = tokio::fs::remove_file(frames_dir.join(&frame.path)).await;
                }
                if purged != store::Purged::default() {
                    info!(
                        tracks = purged.tracks,
                        events = purged.events,
                        commands = purged.commands,
                        frames = purged.frames,
                        "retention purged old rows"
                    );
                }
            }
            Err(error) => warn!(%error, "retention failed; retried in an hour"),
        }
    }
}
