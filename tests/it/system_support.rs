//! Fixtures for the whole-system tests: a real edge service (`edge::pipeline`) on its
//! own Zenoh session, the shore fixture's whole-system side (`TestShore` on the
//! test's data directory), and the checks they share
//! (the edge journal's track sequence numbers against the fleet log's).

use std::path::{Path, PathBuf};

use seatrack_common::keys::RobotId;
use seatrack_common::session::ZenohSettings;
use seatrack_common::wire::{
    self, JournalCount, JournalCountQuery, JournalPage, JournalQuery, JournalRecord, WireMessage,
};
use seatrack_edge::config::EdgeConfig;
use seatrack_edge::link::journal::{Journal, JournalCaps, SharedJournal};
use seatrack_edge::link::journal_server;
use seatrack_shore::store::Store;
use seatrack_tests::{open_session, wait_until, wait_until_long, within, within_long};
use tokio_util::sync::CancellationToken;

use crate::shore_support::TestShore;

/// The edge's configuration for a test: the synthetic sea, the shipped detector, the
/// in-process MCU simulator, the journal in `journal_dir`.
pub fn edge_config(robot_id: &RobotId, journal_dir: &Path) -> EdgeConfig {
    let text = format!(
        "robot_id = {:?}\nsource = \"sim:fog\"\ndetect_every = 2\nmcu = \"sim\"\n",
        robot_id.as_str()
    );
    let mut config =
        EdgeConfig::parse(&text, Path::new("system-test.toml")).expect("valid test edge config");
    config.model =
        Some(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/seatrack-det.onnx"));
    config.journal.dir = journal_dir.to_owned();
    config
}

/// The whole-system side of [`TestShore`]: a shore on the test's data directory,
/// waits on the fleet log, and the final comparison with the edge's journal.
impl TestShore {
    /// A shore on the SQLite fleet log in `data_dir`, connecting to the edge that
    /// listens at `endpoint` (a station connects to its robots).
    pub async fn connected_to(data_dir: &Path, endpoint: &str) -> TestShore {
        let store = within("open the fleet log", Store::open_sqlite_in(data_dir))
            .await
            .expect("sqlite fleet log");
        let session =
            open_session(ZenohSettings::loopback(vec![], vec![endpoint.to_owned()])).await;
        TestShore::start_on(store, data_dir, session, endpoint.to_owned(), None).await
    }

    /// Waits until the fleet log holds at least `count` track rows of `robot_id`;
    /// returns the stored sequence numbers.
    pub async fn wait_rows(&self, robot_id: &RobotId, count: usize) -> Vec<u64> {
        self.wait_seqs("track rows in the fleet log", robot_id, |seqs| {
            seqs.len() >= count
        })
        .await
    }

    /// Waits until the fleet log's track sequence numbers of `robot_id` satisfy
    /// `expected`; returns them.
    pub async fn wait_contains(
        &self,
        robot_id: &RobotId,
        expected: impl Fn(&[u64]) -> bool,
    ) -> Vec<u64> {
        self.wait_seqs("the fleet log to close the gap", robot_id, expected)
            .await
    }

    async fn wait_seqs(
        &self,
        what: &str,
        robot_id: &RobotId,
        done: impl Fn(&[u64]) -> bool,
    ) -> Vec<u64> {
        wait_until_long(what, async || {
            let seqs = self
                .store
                .track_seqs(robot_id)
                .await
                .expect("read the fleet log");
            done(&seqs).then_some(seqs)
        })
        .await
    }

    /// The end of a fault test: serves the stopped edge's journal at `journal_dir` on
    /// `session` (as the edge would), runs one final backfill, and waits until the
    /// fleet log holds exactly the journal's tracks `journal`, each once.
    pub async fn backfill_to_journal(
        &self,
        session: &zenoh::Session,
        robot_id: &RobotId,
        journal_dir: &Path,
        journal: &[u64],
    ) {
        let serving = serve_journal(session, robot_id, journal_dir).await;
        within("a final backfill", self.running().ingest.backfill(robot_id))
            .await
            .unwrap();
        serving.cancel();
        wait_log_equals_journal(&self.store, robot_id, journal).await;
    }
}

/// Every track update's sequence number in the journal at `dir` (the edge must have
/// stopped: opening a journal repairs its tail).
pub fn journal_track_seqs(dir: &Path, robot_id: &RobotId) -> Vec<u64> {
    let journal = Journal::open(dir, JournalCaps::default()).expect("open the edge journal");
    journal
        .entries_since(robot_id, 0)
        .map(|entry| entry.expect("journal page"))
        .filter(|e| matches!(e.record, JournalRecord::Track(_)))
        .map(|e| e.seq)
        .collect()
}

/// Serves the (stopped) edge's journal on `session` with the edge's own queryable,
/// as the edge does while it runs; cancel the token to stop.
async fn serve_journal(
    session: &zenoh::Session,
    robot_id: &RobotId,
    dir: &Path,
) -> CancellationToken {
    let journal = SharedJournal::new(
        Journal::open(dir, JournalCaps::default()).expect("open the edge journal"),
    );
    let stop = CancellationToken::new();
    let serving = tokio::spawn(journal_server::serve(
        session.clone(),
        robot_id.clone(),
        journal,
        stop.clone(),
    ));
    // The queryable is declared once the task has run; a query before it would find
    // nothing, so wait until it answers.
    let key = journal_key(robot_id);
    wait_until("the journal queryable", async || {
        assert!(!serving.is_finished(), "the journal server ended early");
        let replies = session
            .get((key.clone(), "since=1;limit=1"))
            .await
            .expect("journal query");
        replies.recv_async().await.is_ok()
    })
    .await;
    stop
}

/// One query to a running edge's journal queryable and its answer, decoded.
async fn ask_journal<T: WireMessage>(
    session: &zenoh::Session,
    robot_id: &RobotId,
    parameters: String,
) -> T {
    let replies = within(
        "a journal query",
        session.get((journal_key(robot_id), parameters)),
    )
    .await
    .expect("journal query");
    let reply = within("a journal reply", replies.recv_async())
        .await
        .expect("the edge answers");
    let sample = reply.result().expect("a journal answer, not an error");
    wire::decode(&sample.payload().to_bytes()).expect("a valid journal answer")
}

/// How many tracks a running edge's journal holds from `since` on (a count query,
/// as the shore's probe asks).
pub async fn journal_tracks_since(session: &zenoh::Session, robot_id: &RobotId, since: u64) -> u64 {
    let query = JournalCountQuery { since, until: None };
    let count: JournalCount = ask_journal(session, robot_id, query.to_parameters()).await;
    count.tracks
}

/// The track sequence numbers in a running edge's journal up to `upto`, read
/// through its journal queryable as the shore reads it.
pub async fn journal_track_seqs_live(
    session: &zenoh::Session,
    robot_id: &RobotId,
    upto: u64,
) -> Vec<u64> {
    let mut seqs = Vec::new();
    let mut since = 1;
    while since <= upto {
        let query = JournalQuery { since, limit: 500 };
        let page: JournalPage = ask_journal(session, robot_id, query.to_parameters()).await;
        seqs.extend(
            page.entries
                .iter()
                .filter(|e| e.seq <= upto && matches!(e.record, JournalRecord::Track(_)))
                .map(|e| e.seq),
        );
        match page.next_since {
            Some(next) => since = next,
            None => break,
        }
    }
    seqs
}

fn journal_key(robot_id: &RobotId) -> zenoh::key_expr::KeyExpr<'static> {
    zenoh::key_expr::KeyExpr::try_from(
        robot_id
            .key(seatrack_common::keys::Topic::Journal)
            .to_string(),
    )
    .expect("a valid key")
}

/// Waits until the fleet log of `robot_id` holds exactly `journal` (rows still in the
/// shore's writer batch land within its flush interval); fails on a row the journal
/// lacks at once, and with the difference if a journaled one never arrives.
async fn wait_log_equals_journal(store: &Store, robot_id: &RobotId, journal: &[u64]) {
    wait_until("the fleet log to hold the journal's tracks", async || {
        let stored = store
            .track_seqs(robot_id)
            .await
            .expect("read the fleet log");
        assert_unique(&stored);
        let extra: Vec<u64> = stored
            .iter()
            .copied()
            .filter(|seq| journal.binary_search(seq).is_err())
            .collect();
        assert!(
            extra.is_empty(),
            "rows no journal entry accounts for: {extra:?}"
        );
        if stored == journal {
            return Ok(());
        }
        let missing: Vec<u64> = journal
            .iter()
            .copied()
            .filter(|seq| stored.binary_search(seq).is_err())
            .collect();
        Err(format!("the fleet log lacks journaled tracks {missing:?}"))
    })
    .await
}

/// `seqs` is strictly increasing (no sequence number stored twice).
pub fn assert_unique(seqs: &[u64]) {
    assert!(
        seqs.windows(2).all(|w| w[0] < w[1]),
        "a sequence number is stored twice or out of order: {seqs:?}"
    );
}

/// The shore's REST API over a real socket, logged in as one user.
pub struct Api {
    pub base: String,
    client: reqwest::Client,
    pub token: String,
}

impl Api {
    /// Logs in on the shore at `base` (`http://127.0.0.1:PORT/`).
    pub async fn login(base: &str, username: &str, password: &str) -> Api {
        let client = reqwest::Client::new();
        let base = base.trim_end_matches('/').to_owned();
        let response = within(
            "login",
            client
                .post(format!("{base}/api/v1/auth/login"))
                .json(&serde_json::json!({"username": username, "password": password}))
                .send(),
        )
        .await
        .expect("the shore answers");
        assert_eq!(
            response.status(),
            reqwest::StatusCode::OK,
            "login as {username}"
        );
        let body: serde_json::Value = within("the login body", response.json())
            .await
            .expect("json");
        let token = body["token"].as_str().expect("a session token").to_owned();
        Api {
            base,
            client,
            token,
        }
    }

    /// A request with `body` (raw text sent as JSON) to `path`; the status and the
    /// body parsed as JSON (or as a string if it is not JSON).
    pub async fn send(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<String>,
    ) -> (reqwest::StatusCode, serde_json::Value) {
        let mut request = self
            .client
            .request(method, format!("{}{path}", self.base))
            .bearer_auth(&self.token);
        if let Some(body) = body {
            request = request
                .header(reqwest::header::CONTENT_TYPE, "application/json")
                .body(body);
        }
        let response = within(path, request.send())
            .await
            .expect("the shore answers");
        let status = response.status();
        let bytes = within("a response body", response.bytes())
            .await
            .expect("a body");
        let value = serde_json::from_slice(&bytes).unwrap_or_else(|_| {
            serde_json::Value::String(String::from_utf8_lossy(&bytes).into_owned())
        });
        (status, value)
    }

    /// The same login on a new connection pool.
    pub fn fresh(&self) -> Api {
        Api {
            base: self.base.clone(),
            client: reqwest::Client::new(),
            token: self.token.clone(),
        }
    }

    pub async fn get(&self, path: &str) -> (reqwest::StatusCode, serde_json::Value) {
        self.send(reqwest::Method::GET, path, None).await
    }

    /// Sends a command (a `CommandAction` as JSON) and returns the shore's answer.
    pub async fn command(
        &self,
        robot_id: &RobotId,
        action: serde_json::Value,
    ) -> (reqwest::StatusCode, serde_json::Value) {
        self.send(
            reqwest::Method::POST,
            &format!("/api/v1/robots/{robot_id}/commands"),
            Some(action.to_string()),
        )
        .await
    }

    /// A command the robot must accept.
    pub async fn accepted(&self, robot_id: &RobotId, action: serde_json::Value) {
        let (status, body) = self.command(robot_id, action.clone()).await;
        assert_eq!(status, reqwest::StatusCode::OK, "{action} -> {body}");
        assert_eq!(body["outcome"], "accepted", "{action} -> {body}");
    }
}

type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// What the websocket delivers.
#[derive(Debug)]
pub enum Live {
    Json(serde_json::Value),
    Frame {
        header: serde_json::Value,
        jpeg: Vec<u8>,
    },
}

/// A real websocket client of `/api/v1/ws`.
pub struct Ws {
    socket: Socket,
}

impl Ws {
    pub async fn connect(api: &Api) -> Ws {
        use tokio_tungstenite::tungstenite::client::IntoClientRequest;
        let url = format!("{}/api/v1/ws", api.base.replacen("http://", "ws://", 1));
        let mut request = url.into_client_request().expect("a websocket request");
        request.headers_mut().insert(
            "authorization",
            format!("Bearer {}", api.token)
                .parse()
                .expect("a header value"),
        );
        let (socket, _) = within(
            "the websocket to connect",
            tokio_tungstenite::connect_async(request),
        )
        .await
        .expect("upgrade");
        let mut ws = Ws { socket };
        match ws.next().await {
            Live::Json(hello) => assert_eq!(hello["type"], "hello", "{hello}"),
            other => panic!("expected hello, got {other:?}"),
        }
        ws
    }

    pub async fn send(&mut self, text: String) {
        use futures_util::SinkExt;
        within(
            "a websocket send",
            self.socket
                .send(tokio_tungstenite::tungstenite::Message::Text(text.into())),
        )
        .await
        .expect("the websocket is open");
    }

    /// Sends a message the server is expected to refuse by closing the connection:
    /// the close may arrive while the message is still being written, so a broken
    /// pipe or a reset is as good as a completed send (what follows checks the close).
    pub async fn send_refused(&mut self, text: String) {
        use futures_util::SinkExt;
        use tokio_tungstenite::tungstenite::Error;
        let sent = within(
            "a websocket send",
            self.socket
                .send(tokio_tungstenite::tungstenite::Message::Text(text.into())),
        )
        .await;
        match sent {
            Ok(()) | Err(Error::ConnectionClosed | Error::AlreadyClosed) => {}
            Err(Error::Io(error))
                if matches!(
                    error.kind(),
                    std::io::ErrorKind::BrokenPipe | std::io::ErrorKind::ConnectionReset
                ) => {}
            Err(error) => panic!("the websocket send failed otherwise: {error}"),
        }
    }

    pub async fn send_binary(&mut self, bytes: Vec<u8>) {
        use futures_util::SinkExt;
        within(
            "a websocket send",
            self.socket
                .send(tokio_tungstenite::tungstenite::Message::Binary(
                    bytes.into(),
                )),
        )
        .await
        .expect("the websocket is open");
    }

    /// Subscribes to `robots` and waits for the snapshot that answers it.
    pub async fn subscribe(&mut self, robots: &[&str], frames: bool) {
        self.send(
            serde_json::json!({"type": "subscribe", "robots": robots, "frames": frames})
                .to_string(),
        )
        .await;
        self.next_json_of("snapshot").await;
    }

    /// The next text or binary message.
    pub async fn next(&mut self) -> Live {
        use futures_util::StreamExt;
        use tokio_tungstenite::tungstenite::Message;
        loop {
            let message = within("a websocket message", self.socket.next())
                .await
                .expect("the websocket is open")
                .expect("a message");
            match message {
                Message::Text(text) => {
                    return Live::Json(
                        serde_json::from_str(text.as_str()).expect("JSON text messages"),
                    );
                }
                Message::Binary(bytes) => {
                    let (header, jpeg) = seatrack_shore::api::ws::decode_frame(&bytes)
                        .expect("a well-formed frame message");
                    return Live::Frame {
                        header,
                        jpeg: jpeg.to_vec(),
                    };
                }
                _ => {}
            }
        }
    }

    /// The next JSON message of type `kind`, skipping others.
    pub async fn next_json_of(&mut self, kind: &str) -> serde_json::Value {
        loop {
            if let Live::Json(value) = self.next().await
                && value["type"] == kind
            {
                return value;
            }
        }
    }

    /// The next track update of `robot_id`, decoded.
    pub async fn next_track(&mut self, robot_id: &RobotId) -> seatrack_common::wire::TrackUpdate {
        loop {
            let message = self.next_json_of("track").await;
            if message["robot_id"] == robot_id.as_str() {
                return serde_json::from_value(message["update"].clone()).expect("a TrackUpdate");
            }
        }
    }

    pub async fn close(mut self) {
        let _ = within("the websocket to close", self.socket.close(None)).await;
    }

    /// Waits until the server ends the connection (text, frames and pings before that
    /// are skipped); panics if it stays open past the step timeout.
    pub async fn expect_closed(mut self) {
        use futures_util::StreamExt;
        use tokio_tungstenite::tungstenite::Message;
        loop {
            match within("the server to close the websocket", self.socket.next()).await {
                None | Some(Err(_)) | Some(Ok(Message::Close(_))) => return,
                Some(Ok(_)) => {}
            }
        }
    }
}

/// An edge service running in this process.
pub struct EdgeRun {
    pub stop: CancellationToken,
    task: tokio::task::JoinHandle<Result<(), seatrack_edge::pipeline::PipelineError>>,
    /// The MCU simulator, watched from outside.
    pub sim: seatrack_edge::robot::sim::SimProbe,
}

impl EdgeRun {
    /// Starts the edge on `session` and waits until it is up (or fails with its error).
    pub async fn start(config: EdgeConfig, session: zenoh::Session) -> EdgeRun {
        let stop = CancellationToken::new();
        let (observed_tx, observed_rx) = tokio::sync::oneshot::channel();
        let mut task = tokio::spawn(seatrack_edge::pipeline::run_observed(
            config,
            session,
            stop.clone(),
            move |observed| {
                let _ = observed_tx.send(observed);
            },
        ));
        let observed = within_long("the edge to start", async {
            tokio::select! {
                observed = observed_rx => observed.ok(),
                ended = &mut task => panic!("the edge ended at start: {ended:?}"),
            }
        })
        .await
        .expect("the edge reports what it runs");
        let sim = observed.sim.expect("the edge runs the MCU simulator");
        EdgeRun { stop, task, sim }
    }

    /// Stops the edge (MCU stopped, journal flushed) and checks it ended cleanly.
    pub async fn stop(self) {
        self.stop.cancel();
        within_long("the edge to stop", self.task)
            .await
            .expect("the edge task")
            .expect("the edge stops cleanly");
    }
}
