//! Fixtures for the shore tests: [`TestShore`], the one shore fixture (a shore on a
//! temp-dir SQLite, a fresh PostgreSQL database, or the fleet log of a whole-system
//! test), and a real Zenoh peer that plays a robot by the documented protocol
//! (liveliness token, tracks with journal sequence numbers, acks, and a journal
//! queryable answering `JournalPage`s from the edge's own journal and paging code).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use http_body_util::BodyExt;
use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::session::ZenohSettings;
use seatrack_common::time::now_us;
use seatrack_common::wire::{
    self, AckOutcome, Command, CommandAck, CommandAction, ImageSize, JournalPage, JournalQuery,
    JournalRecord, JournalRequest, RejectReason, TrackUpdate,
};
use seatrack_edge::link::journal::{self, JournalCaps, SharedJournal};
use seatrack_edge::link::journal_server;
use seatrack_shore::auth::{self, Role};
use seatrack_shore::ingest::IngestOptions;
use seatrack_shore::store::Store;
use seatrack_shore::{Shore, ShoreOptions};
use seatrack_tests::{
    ANY_PORT, SLOW_STEP, open_listening, open_session, wait_until, wait_until_for, within,
};
use serde_json::Value;
use tokio_util::sync::CancellationToken;
use tower::ServiceExt;

pub const PASSWORD: &str = "correct-horse-battery";

/// A running shore with three users (admin, operator `olga`, viewer `vic`).
pub struct TestShore {
    pub shore: Option<Shore>,
    pub app: axum::Router,
    pub session: zenoh::Session,
    /// The loopback endpoint that joins this shore to its robots: where it listens,
    /// or where it connects (to a listening edge).
    pub endpoint: String,
    /// The data directory (kept alive as long as the shore when the fixture owns it).
    data: DataDir,
    pub store: Store,
}

/// Where a [`TestShore`]'s fleet log and frames live: a temp dir of its own, or the
/// test's (a whole-system test keeps the edge's journal beside it, and restarts).
pub enum DataDir {
    Owned(tempfile::TempDir),
    At(PathBuf),
}

impl DataDir {
    pub fn path(&self) -> &Path {
        match self {
            DataDir::Owned(dir) => dir.path(),
            DataDir::At(path) => path,
        }
    }
}

impl From<tempfile::TempDir> for DataDir {
    fn from(dir: tempfile::TempDir) -> Self {
        DataDir::Owned(dir)
    }
}

impl From<&Path> for DataDir {
    fn from(path: &Path) -> Self {
        DataDir::At(path.to_owned())
    }
}

pub fn test_options(dir: &std::path::Path) -> ShoreOptions {
    ShoreOptions {
        ingest: IngestOptions {
            // Tests trigger backfill explicitly or through liveliness.
            backfill_interval: Duration::from_secs(3600),
            backfill_timeout: Duration::from_secs(5),
            frames_dir: dir.join("frames"),
            ..IngestOptions::default()
        },
        ack_timeout: Duration::from_secs(2),
        // The rate limit has its own test.
        command_burst: 1000,
        // Test tracks carry fixed 2025 capture times: retention would purge them.
        retention: None,
        ..ShoreOptions::default()
    }
}

impl TestShore {
    /// A shore listening for Zenoh on a fresh loopback port, fleet log in SQLite.
    pub async fn start() -> TestShore {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = within("open the fleet log", Store::open_sqlite_in(dir.path()))
            .await
            .expect("sqlite store");
        TestShore::start_with(store, dir, None).await
    }

    /// A shore as [`TestShore::start`], with [`test_options`] changed by `change`.
    pub async fn start_configured(change: impl FnOnce(&mut ShoreOptions)) -> TestShore {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = within("open the fleet log", Store::open_sqlite_in(dir.path()))
            .await
            .expect("sqlite store");
        let mut options = test_options(dir.path());
        change(&mut options);
        TestShore::start_with(store, dir, Some(options)).await
    }

    pub async fn start_with(
        store: Store,
        dir: tempfile::TempDir,
        options: Option<ShoreOptions>,
    ) -> TestShore {
        let (session, endpoint) =
            open_listening(ZenohSettings::loopback(vec![ANY_PORT.to_owned()], vec![])).await;
        TestShore::start_on(store, dir, session, endpoint, options).await
    }

    /// A shore on `session` (joined to robots at `endpoint`), its data in `data`,
    /// with `options` (default: [`test_options`]).
    pub async fn start_on(
        store: Store,
        data: impl Into<DataDir>,
        session: zenoh::Session,
        endpoint: String,
        options: Option<ShoreOptions>,
    ) -> TestShore {
        let data = data.into();
        for (name, role) in [
            ("admin", Role::Admin),
            ("olga", Role::Operator),
            ("vic", Role::Viewer),
        ] {
            if within("user lookup", store.user(name))
                .await
                .unwrap()
                .is_none()
            {
                within("add user", auth::add_user(&store, name, PASSWORD, role))
                    .await
                    .expect("add user");
            }
        }
        let shutdown = CancellationToken::new();
        let options = options.unwrap_or_else(|| test_options(data.path()));
        let shore = within(
            "shore start",
            Shore::start(store.clone(), session.clone(), options, shutdown.clone()),
        )
        .await
        .expect("shore starts");
        let app = shore.app();
        TestShore {
            shore: Some(shore),
            app,
            session,
            endpoint,
            data,
            store,
        }
    }

    /// Where its fleet log and frames are.
    pub fn data_dir(&self) -> &Path {
        self.data.path()
    }

    /// The running shore (until [`TestShore::stop`] or [`TestShore::kill`]).
    pub fn running(&self) -> &Shore {
        self.shore.as_ref().expect("running shore")
    }

    /// A robot peer connected to this shore.
    pub async fn robot(&self, name: &str) -> SimRobot {
        SimRobot::connect(&self.endpoint, name).await
    }

    /// A peer joined to this shore with nothing declared: a robot that answers
    /// nothing until the test declares what it does.
    pub async fn bare_session(&self) -> zenoh::Session {
        within(
            "a robot session",
            open_session(ZenohSettings::loopback(vec![], vec![self.endpoint.clone()])),
        )
        .await
    }

    /// Declares `robot_id`'s liveliness token on `session` and waits until this
    /// shore sees the robot online; the token keeps it online.
    pub async fn go_online(
        &self,
        session: &zenoh::Session,
        robot_id: &RobotId,
    ) -> zenoh::liveliness::LivelinessToken {
        let token = within(
            "liveliness",
            session
                .liveliness()
                .declare_token(robot_id.key(Topic::Alive).to_string()),
        )
        .await
        .unwrap();
        self.wait_online(robot_id, true).await;
        token
    }

    pub async fn token(&self, username: &str) -> String {
        let (status, body) = self
            .call(
                "POST",
                "/api/v1/auth/login",
                None,
                Some(serde_json::json!({"username": username, "password": PASSWORD})),
            )
            .await;
        assert_eq!(status, StatusCode::OK, "{body}");
        body["token"].as_str().expect("token").to_owned()
    }

    /// One request through the router (no socket); the body parsed as JSON (or a string).
    pub async fn call(
        &self,
        method: &str,
        uri: &str,
        token: Option<&str>,
        json: Option<Value>,
    ) -> (StatusCode, Value) {
        let (status, _headers, bytes) = self
            .raw(
                method,
                uri,
                token,
                json.map(|v| v.to_string()),
                "application/json",
            )
            .await;
        let value = serde_json::from_slice(&bytes)
            .unwrap_or_else(|_| Value::String(String::from_utf8_lossy(&bytes).into_owned()));
        (status, value)
    }

    pub async fn raw(
        &self,
        method: &str,
        uri: &str,
        token: Option<&str>,
        body: Option<String>,
        content_type: &str,
    ) -> (StatusCode, axum::http::HeaderMap, bytes::Bytes) {
        let mut request = Request::builder().method(method).uri(uri);
        if let Some(token) = token {
            request = request.header(header::AUTHORIZATION, format!("Bearer {token}"));
        }
        if body.is_some() {
            request = request.header(header::CONTENT_TYPE, content_type);
        }
        let request = request
            .body(body.map(Body::from).unwrap_or_else(Body::empty))
            .expect("request");
        let response = within(uri, self.app.clone().oneshot(request))
            .await
            .expect("infallible router");
        let status = response.status();
        let headers = response.headers().clone();
        let bytes = within("response body", response.into_body().collect())
            .await
            .expect("body")
            .to_bytes();
        (status, headers, bytes)
    }

    /// The value of one series on `/metrics` (`name{labels}` exactly as exported),
    /// 0 when it is not there yet.
    pub async fn metric(&self, series: &str) -> u64 {
        let (status, _, bytes) = self.raw("GET", "/metrics", None, None, "").await;
        assert_eq!(status, StatusCode::OK);
        metric_value(&String::from_utf8_lossy(&bytes), series)
    }

    /// Waits until `check` holds on the live fleet state.
    pub async fn wait_for(&self, what: &str, check: impl Fn(&Shore) -> bool) {
        let shore = self.running();
        wait_until(what, async || check(shore)).await;
    }

    pub fn is_online(&self, robot_id: &RobotId) -> Option<bool> {
        self.running().state.fleet.is_online(robot_id)
    }

    /// Waits (up to [`SLOW_STEP`], a whole-system robot may be reconnecting) until
    /// the fleet state shows `robot_id` `online`.
    pub async fn wait_online(&self, robot_id: &RobotId, online: bool) {
        wait_until_for(SLOW_STEP, "the robot's presence on the shore", async || {
            self.is_online(robot_id) == Some(online)
        })
        .await;
    }

    /// Stops the shore and waits for its tasks (the writer flushes).
    pub async fn stop(&mut self) {
        if let Some(shore) = self.shore.take() {
            within("shore stop", shore.stop()).await;
        }
    }

    /// Stops the shore like a crash: the Zenoh session goes first, mid-stream
    /// (whatever was in flight is lost), then the tasks end. The fleet log is left
    /// as the run left it (and closed).
    pub async fn kill(mut self) {
        let _ = within("the shore's session to close", self.session.close()).await;
        self.stop().await;
    }
}

/// A robot by the protocol: a real Zenoh peer with liveliness, an ack responder and
/// a journal queryable over the edge's real journal (in a temp dir), answered by the
/// edge's own page function, so this fake and the robot cannot drift apart. Unlike
/// today's edge it answers pages only (as an older edge): count queries are refused,
/// or dropped unanswered with `ignore_count_queries`.
pub struct SimRobot {
    pub robot_id: RobotId,
    pub session: zenoh::Session,
    pub journal: SharedJournal,
    pub commands: Arc<Mutex<Vec<Command>>>,
    /// Set: count queries get no reply at all (the query is dropped unanswered, as
    /// by an edge too busy or a link too lossy to answer), rather than an error.
    pub ignore_count_queries: Arc<AtomicBool>,
    /// Set: pages are not cut at the edge's 768 KiB ([`journal::MAX_PAGE_BYTES`]) but
    /// only at `limit` entries, as an edge answered before pages were capped by size
    /// (so a page can be over the wire's 1 MiB cap, and the shore must ask for less).
    pub uncapped_pages: Arc<AtomicBool>,
    token: Option<zenoh::liveliness::LivelinessToken>,
    _queryable: zenoh::query::Queryable<()>,
    _responder: zenoh::pubsub::Subscriber<()>,
    _journal_dir: tempfile::TempDir,
}

/// The value of `series` (`name{labels}` exactly as exported) in a Prometheus text
/// exposition, 0 when absent.
pub fn metric_value(text: &str, series: &str) -> u64 {
    text.lines()
        .find_map(|line| {
            line.strip_prefix(series)?
                .strip_prefix(' ')?
                .trim()
                .parse::<f64>()
                .ok()
        })
        .map_or(0, |value| value as u64)
}

pub use seatrack_shore::testing::track_update;

impl SimRobot {
    pub async fn connect(endpoint: &str, name: &str) -> SimRobot {
        SimRobot::open(
            ZenohSettings::loopback(vec![], vec![endpoint.to_owned()]),
            name,
        )
        .await
    }

    /// A robot peer with its own Zenoh settings.
    pub async fn open(settings: ZenohSettings, name: &str) -> SimRobot {
        SimRobot::on_session(open_session(settings).await, name).await
    }

    /// A robot peer that listens (the shore connects to it, so the shore can
    /// restart), and the endpoint it listens on.
    pub async fn listening(name: &str) -> (SimRobot, String) {
        let (session, endpoint) =
            open_listening(ZenohSettings::loopback(vec![ANY_PORT.to_owned()], vec![])).await;
        (SimRobot::on_session(session, name).await, endpoint)
    }

    async fn on_session(session: zenoh::Session, name: &str) -> SimRobot {
        let robot_id = RobotId::new(name).expect("robot id");
        let journal_dir = tempfile::tempdir().expect("a journal dir");
        let journal = SharedJournal::open(journal_dir.path(), JournalCaps::default())
            .expect("the robot's journal");
        let commands: Arc<Mutex<Vec<Command>>> = Arc::default();

        // Zenoh runs callbacks on its own threads: replies go to the test's runtime.
        let runtime = tokio::runtime::Handle::current();
        let served = journal.clone();
        let served_robot = robot_id.clone();
        let ignore_count_queries = Arc::new(AtomicBool::new(false));
        let ignore_counts = ignore_count_queries.clone();
        let uncapped_pages = Arc::new(AtomicBool::new(false));
        let uncapped = uncapped_pages.clone();
        let queryable = within(
            "journal queryable",
            session
                .declare_queryable(robot_id.key(Topic::Journal).to_string())
                .callback(move |query| {
                    if ignore_counts.load(Ordering::SeqCst)
                        && query.parameters().as_str().contains("count=")
                    {
                        return; // dropped: the querier gets the end of replies, none
                    }
                    // Pages only: `JournalQuery::parse` refuses a count query.
                    let parsed = JournalQuery::parse(query.parameters().as_str())
                        .map_err(|error| error.to_string());
                    let reply = parsed.and_then(|q| {
                        if uncapped.load(Ordering::SeqCst) {
                            uncapped_page(&served, &served_robot, q).map(|page| wire::encode(&page))
                        } else {
                            journal_server::answer(&served, &served_robot, JournalRequest::Page(q))
                        }
                        .map_err(|error| error.to_string())
                    });
                    let key = query.key_expr().clone();
                    runtime.spawn(async move {
                        let _ = match reply {
                            Ok(payload) => query.reply(key, payload).await,
                            Err(message) => query.reply_err(message).await,
                        };
                    });
                }),
        )
        .await
        .expect("queryable");

        let runtime = tokio::runtime::Handle::current();
        let ack_session = session.clone();
        let seen = commands.clone();
        let responder_robot = robot_id.clone();
        let ack_journal = journal.clone();
        let responder = within(
            "command responder",
            session
                .declare_subscriber(robot_id.key(Topic::Cmd).to_string())
                .callback(move |sample| {
                    let Ok(command) = wire::decode::<Command>(&sample.payload().to_bytes()) else {
                        return;
                    };
                    seen.lock().unwrap().push(command.clone());
                    let outcome = match &command.action {
                        CommandAction::SelectTrack { track_id } if *track_id >= 100 => {
                            AckOutcome::Rejected {
                                reason: RejectReason::UnknownTrack,
                                detail: format!("no track #{track_id} on {}", responder_robot),
                            }
                        }
                        _ => AckOutcome::Accepted,
                    };
                    // Acks are not journaled here: a seq far past the journal's.
                    let seq = ack_journal.next_seq() - 1 + 1_000_000;
                    let ack = CommandAck {
                        robot_id: responder_robot.clone(),
                        seq,
                        command_id: command.command_id.clone(),
                        acked_at_us: now_us(),
                        outcome,
                    };
                    let session = ack_session.clone();
                    let key = responder_robot.key(Topic::Ack).to_string();
                    runtime.spawn(async move {
                        let _ = session.put(key, wire::encode(&ack)).await;
                    });
                }),
        )
        .await
        .expect("responder");
        SimRobot {
            robot_id,
            session,
            journal,
            commands,
            ignore_count_queries,
            uncapped_pages,
            token: None,
            _queryable: queryable,
            _responder: responder,
            _journal_dir: journal_dir,
        }
    }

    /// Declares the liveliness token: the shore sees the robot online.
    pub async fn go_online(&mut self) {
        let token = within(
            "liveliness",
            self.session
                .liveliness()
                .declare_token(self.robot_id.key(Topic::Alive).to_string()),
        )
        .await
        .expect("token");
        self.token = Some(token);
    }

    /// Goes online and waits until `shore` sees it (its declarations, sent before
    /// the token, have then reached the shore too).
    pub async fn ready(&mut self, shore: &TestShore) {
        self.go_online().await;
        shore.wait_online(&self.robot_id, true).await;
    }

    pub async fn go_offline(&mut self) {
        if let Some(token) = self.token.take() {
            within("undeclare", token.undeclare())
                .await
                .expect("undeclare");
        }
    }

    /// Journals track update `seq` (the journal's next seq; one it already holds is
    /// only published again) and, if `publish`, puts it live.
    pub async fn track(&self, seq: u64, publish: bool) -> TrackUpdate {
        self.track_with(seq, &[1, 2], publish).await
    }

    pub async fn track_with(&self, seq: u64, track_ids: &[u32], publish: bool) -> TrackUpdate {
        let update = track_update(&self.robot_id, seq, track_ids);
        let next_seq = self.journal.next_seq();
        assert!(
            seq <= next_seq,
            "{} journals contiguously: track {seq} after {}",
            self.robot_id,
            next_seq - 1
        );
        if seq == next_seq {
            self.journal
                .append(now_us(), JournalRecord::Track(update.clone()))
                .expect("journal append");
        }
        if publish {
            within(
                "put track",
                self.session.put(
                    self.robot_id.key(Topic::Tracks).to_string(),
                    wire::encode(&update),
                ),
            )
            .await
            .expect("put");
        }
        update
    }

    pub async fn put_raw(&self, topic: Topic, payload: Vec<u8>) {
        within(
            "put raw",
            self.session
                .put(self.robot_id.key(topic).to_string(), payload),
        )
        .await
        .expect("put");
    }

    pub async fn put_frame(&self, frame_seq: u64, jpeg: Vec<u8>) {
        self.put_frame_at(frame_seq, now_us(), jpeg).await;
    }

    /// A frame whose metadata says it was captured at `captured_at_us`.
    pub async fn put_frame_at(&self, frame_seq: u64, captured_at_us: i64, jpeg: Vec<u8>) {
        let meta = wire::FrameMeta {
            robot_id: self.robot_id.clone(),
            frame_seq,
            captured_at_us,
            image: ImageSize {
                width_px: 320,
                height_px: 240,
            },
            jpeg_quality: 70,
        };
        within(
            "put frame",
            self.session
                .put(self.robot_id.key(Topic::Frame).to_string(), jpeg)
                .attachment(wire::encode(&meta)),
        )
        .await
        .expect("put frame");
    }
}

/// The edge's own pages of `query`, joined up to `query.limit` entries: a page as an
/// edge answered before pages were capped by size.
fn uncapped_page(
    journal: &SharedJournal,
    robot_id: &RobotId,
    query: JournalQuery,
) -> Result<JournalPage, journal::JournalError> {
    let mut page = journal.page(robot_id, query)?;
    while let Some(since) = page.next_since
        && page.entries.len() < query.limit as usize
    {
        let limit = query.limit - page.entries.len() as u32;
        let rest = journal.page(robot_id, JournalQuery { since, limit })?;
        page.entries.extend(rest.entries);
        page.next_since = rest.next_since;
    }
    Ok(page)
}

/// A tiny but whole JPEG (start and end markers around some bytes).
pub fn jpeg(marker: u8) -> Vec<u8> {
    let mut bytes = vec![0xFF, 0xD8, 0xFF, 0xE0, marker, marker, marker];
    bytes.extend_from_slice(&[0xFF, 0xD9]);
    bytes
}
