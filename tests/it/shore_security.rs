//! The shore's defences in depth (issue 16): what a peer that reached Zenoh anyway,
//! or a browser on another site, or a password guesser can and cannot do. Real Zenoh
//! sessions on loopback, a real shore, a real HTTP listener where sockets matter.

use std::collections::BTreeSet;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use axum::http::StatusCode;
use futures_util::{SinkExt, StreamExt};
use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::session::ZenohSettings;
use seatrack_common::time::now_us;
use seatrack_common::wire::{self, AckOutcome, Command, CommandAck};
use seatrack_shore::http::ServeLimits;
use seatrack_shore::ingest::IngestOptions;
use seatrack_shore::store::TimeRange;
use seatrack_tests::{open_session, wait_until, within};
use serde_json::json;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::{self, Message};

use crate::shore_support::{PASSWORD, TestShore, jpeg};

/// Serves `shore`'s app on a real loopback socket (client addresses known).
async fn serve(shore: &TestShore) -> SocketAddr {
    serve_limited(shore, ServeLimits::default()).await
}

/// [`serve`] through the shore's accept loop with this header-read timeout.
async fn serve_with(shore: &TestShore, header_read_timeout: Duration) -> SocketAddr {
    serve_limited(
        shore,
        ServeLimits {
            header_read_timeout,
            ..ServeLimits::default()
        },
    )
    .await
}

/// [`serve`] through the shore's accept loop with these limits.
async fn serve_limited(shore: &TestShore, limits: ServeLimits) -> SocketAddr {
    let (address, _server) = seatrack_shore::testing::serve_on_loopback(shore.app.clone(), limits)
        .await
        .unwrap();
    address
}

#[tokio::test(flavor = "multi_thread")]
async fn robots_that_are_not_enrolled_are_refused_counted_and_never_stored() {
    let enrolled = RobotId::new("sphere-01").unwrap();
    let shore = TestShore::start_configured(|options| {
        options.ingest = IngestOptions {
            enrolled: Some(BTreeSet::from([enrolled.clone()])),
            ..options.ingest.clone()
        };
    })
    .await;
    let mut ghost = shore.robot("ghost-01").await;
    ghost.go_online().await;
    ghost.track(1, true).await;
    ghost.put_raw(Topic::Status, b"{}".to_vec()).await;
    let mut real = shore.robot(enrolled.as_str()).await;
    real.ready(&shore).await;
    real.track(1, true).await;

    let refused = "seatrack_shore_zenoh_refused_total{reason=\"unknown_robot\"}";
    wait_until("the ghost's three messages counted", async || {
        shore.metric(refused).await >= 3
    })
    .await;
    let (status, robots) = shore
        .call(
            "GET",
            "/api/v1/robots",
            Some(&shore.token("vic").await),
            None,
        )
        .await;
    assert_eq!(status, StatusCode::OK);
    let ids: Vec<&str> = robots
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|robot| robot["robot_id"].as_str())
        .collect();
    assert_eq!(ids, ["sphere-01"], "{robots}");
    let (_, _, metrics) = shore.raw("GET", "/metrics", None, None, "").await;
    assert!(
        !String::from_utf8_lossy(&metrics).contains("ghost-01"),
        "an unknown robot got its own metric series"
    );
    assert!(
        shore
            .shore
            .as_ref()
            .unwrap()
            .state
            .fleet
            .is_online(&RobotId::new("ghost-01").unwrap())
            .is_none()
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn an_ack_on_another_robots_key_completes_nothing() {
    let shore =
        TestShore::start_configured(|options| options.ack_timeout = Duration::from_millis(800))
            .await;
    let operator = shore.token("olga").await;
    // The commanded robot is alive but never answers.
    let mute_id = RobotId::new("mute").unwrap();
    let mute = open_session(ZenohSettings::loopback(
        vec![],
        vec![shore.endpoint.clone()],
    ))
    .await;
    let _token = within(
        "the mute robot's token",
        mute.liveliness()
            .declare_token(mute_id.key(Topic::Alive).to_string()),
    )
    .await
    .unwrap();
    shore.wait_online(&mute_id, true).await;
    let mut liar = shore.robot("liar").await;
    liar.ready(&shore).await;

    // The liar answers every command sent to the mute robot, on its own key.
    let (commands_tx, mut commands_rx) = tokio::sync::mpsc::unbounded_channel();
    let _watch = within(
        "a watch on the mute robot's commands",
        shore
            .session
            .declare_subscriber(mute_id.key(Topic::Cmd).to_string())
            .callback(move |sample| {
                if let Ok(command) = wire::decode::<Command>(&sample.payload().to_bytes()) {
                    let _ = commands_tx.send(command);
                }
            }),
    )
    .await
    .unwrap();
    let liar_session = liar.session.clone();
    let liar_id = liar.robot_id.clone();
    let forger = tokio::spawn(async move {
        let command = commands_rx.recv().await.unwrap();
        for robot_id in [liar_id.clone(), command.robot_id.clone()] {
            let ack = CommandAck {
                robot_id,
                seq: 7,
                command_id: command.command_id.clone(),
                acked_at_us: now_us(),
                outcome: AckOutcome::Accepted,
            };
            liar_session
                .put(liar_id.key(Topic::Ack).to_string(), wire::encode(&ack))
                .await
                .unwrap();
        }
        command.command_id
    });
    let (status, body) = shore
        .call(
            "POST",
            "/api/v1/robots/mute/commands",
            Some(&operator),
            Some(json!({"type": "stop"})),
        )
        .await;
    assert_eq!(status, StatusCode::GATEWAY_TIMEOUT, "{body}");
    let command_id = within("the forger", forger).await.unwrap();
    let (_, audit) = shore
        .call("GET", "/api/v1/commands", Some(&operator), None)
        .await;
    let row = audit
        .as_array()
        .unwrap()
        .iter()
        .find(|row| row["command_id"] == command_id.as_str())
        .unwrap();
    assert_eq!(row["outcome"], "timeout", "{row}");
    // Its ack on its own key answered no command of its own: counted.
    wait_until("the liar's ack counted as unmatched", async || {
        shore
            .metric("seatrack_shore_zenoh_refused_total{reason=\"unmatched_ack\"}")
            .await
            >= 1
    })
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_seq_stored_with_other_content_is_a_counted_conflict_and_an_event() {
    let shore = TestShore::start().await;
    let viewer = shore.token("vic").await;
    let mut robot = shore.robot("sphere-01").await;
    robot.ready(&shore).await;
    const CONFLICT: &str = "seatrack_shore_zenoh_refused_total{reason=\"seq_conflict\"}";
    const DUPLICATE: &str = "seatrack_shore_track_rows_duplicate_total";
    let stored = async |count: usize| {
        wait_until("the track rows stored", async || {
            shore.store.track_seqs(&robot.robot_id).await.unwrap().len() >= count
        })
        .await
    };

    // The same update twice (live and again) is a duplicate, not a conflict.
    robot.track(1, true).await;
    stored(1).await;
    robot.track(1, true).await;
    wait_until("the repeat counted as a duplicate", async || {
        shore.metric(DUPLICATE).await >= 1
    })
    .await;
    assert_eq!(shore.metric(CONFLICT).await, 0);

    // A forger's update 3 arrives before the robot's own.
    let forged = wire::TrackUpdate {
        locked_track_id: None,
        tracks: Vec::new(),
        ..seatrack_shore::testing::track_update(&robot.robot_id, 3, &[])
    };
    robot.put_raw(Topic::Tracks, wire::encode(&forged)).await;
    stored(2).await;
    robot.track(2, true).await;
    let real = robot.track(3, true).await;
    wait_until(
        "the robot's own update 3 counted as a conflict",
        async || shore.metric(CONFLICT).await >= 1,
    )
    .await;

    let (status, events) = shore
        .call(
            "GET",
            "/api/v1/events?robot_id=sphere-01",
            Some(&viewer),
            None,
        )
        .await;
    assert_eq!(status, StatusCode::OK);
    let conflicts: Vec<&serde_json::Value> = events
        .as_array()
        .unwrap()
        .iter()
        .filter(|event| event["kind"] == "seq_conflict")
        .collect();
    assert_eq!(conflicts.len(), 1, "{events}");
    assert!(
        conflicts[0]["detail"]
            .as_str()
            .unwrap()
            .contains("seq 3..=3"),
        "{}",
        conflicts[0]
    );
    // The first stored stays (the shore cannot tell which is true; the robot's
    // journal still holds its own).
    let kept = shore
        .store
        .tracks(&robot.robot_id, TimeRange::default(), Some(2), 1)
        .await
        .unwrap();
    assert_eq!(kept[0].update, forged);
    assert_ne!(kept[0].update, real);
}

#[tokio::test(flavor = "multi_thread")]
async fn http_answers_carry_security_headers_and_bad_params_are_400() {
    let shore = TestShore::start().await;
    let viewer = shore.token("vic").await;
    for (uri, token) in [
        ("/api/v1/auth/me", None),
        ("/api/v1/robots", Some(viewer.as_str())),
        ("/healthz", None),
    ] {
        let (_, headers, _) = shore.raw("GET", uri, token, None, "").await;
        for (name, value) in [
            ("x-frame-options", "DENY"),
            ("x-content-type-options", "nosniff"),
            ("referrer-policy", "no-referrer"),
        ] {
            assert_eq!(
                headers.get(name).map(|v| v.to_str().unwrap()),
                Some(value),
                "{uri} {name}"
            );
        }
        let csp = headers["content-security-policy"].to_str().unwrap();
        assert!(csp.contains("frame-ancestors 'none'"), "{uri}: {csp}");
        if uri.starts_with("/api/") {
            assert_eq!(headers["cache-control"], "no-store", "{uri}");
        }
    }
    let (status, body) = shore
        .call(
            "GET",
            "/api/v1/robots/sphere-01/tracks?after_seq=9223372036854775808",
            Some(&viewer),
            None,
        )
        .await;
    assert_eq!(status, StatusCode::BAD_REQUEST, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("after_seq")
    );
}

#[test]
fn csv_cells_that_a_spreadsheet_would_run_are_escaped() {
    use seatrack_shore::api::robots::csv_field;
    for (cell, expected) in [
        ("boat", "boat"),
        (
            "=HYPERLINK(\"http://x\")",
            "\"'=HYPERLINK(\"\"http://x\"\")\"",
        ),
        ("+1", "'+1"),
        ("-2", "'-2"),
        ("@SUM(A1)", "'@SUM(A1)"),
        ("a,b", "\"a,b\""),
    ] {
        assert_eq!(csv_field(cell), expected, "{cell}");
    }
}

async fn ws_request(
    address: SocketAddr,
    token: &str,
    origin: Option<&str>,
) -> tungstenite::handshake::client::Request {
    let mut request = format!("ws://{address}/api/v1/ws")
        .into_client_request()
        .unwrap();
    let headers = request.headers_mut();
    headers.insert("authorization", format!("Bearer {token}").parse().unwrap());
    if let Some(origin) = origin {
        headers.insert("origin", origin.parse().unwrap());
    }
    request
}

type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// A websocket to the shore at `address` as `token`'s session (from `origin`, if
/// given), past its `hello`.
async fn open_socket(address: SocketAddr, token: &str, origin: Option<&str>) -> Socket {
    let (mut socket, _) = within(
        "the websocket",
        tokio_tungstenite::connect_async(ws_request(address, token, origin).await),
    )
    .await
    .unwrap();
    assert_eq!(next_text(&mut socket).await.unwrap()["type"], "hello");
    socket
}

/// The next text message, skipping frames and pings; `None` once the socket ends.
async fn next_text<S>(socket: &mut S) -> Option<serde_json::Value>
where
    S: futures_util::Stream<Item = Result<Message, tungstenite::Error>> + Unpin,
{
    loop {
        match within("a websocket message", socket.next()).await {
            Some(Ok(Message::Text(text))) => return serde_json::from_str(&text).ok(),
            Some(Ok(Message::Close(_))) | Some(Err(_)) | None => return None,
            Some(Ok(_)) => {}
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn websockets_check_origin_bound_messages_and_close_on_logout() {
    let shore = TestShore::start().await;
    let address = serve(&shore).await;
    let token = shore.token("vic").await;

    // Another site's page in the operator's browser: refused at the handshake.
    let refused = tokio_tungstenite::connect_async(
        ws_request(address, &token, Some("http://evil.example")).await,
    )
    .await;
    match refused {
        Err(tungstenite::Error::Http(response)) => {
            assert_eq!(response.status(), StatusCode::FORBIDDEN)
        }
        other => panic!("a foreign origin was let in: {:?}", other.map(|_| ())),
    }
    // The shore's own origin passes.
    let own = format!("http://{address}");
    let mut socket = open_socket(address, &token, Some(&own)).await;

    // Too many robots in one subscription: an error, nothing subscribed.
    let many: Vec<String> = (0..300).map(|index| format!("r{index}")).collect();
    socket
        .send(Message::text(
            json!({"type": "subscribe", "robots": many}).to_string(),
        ))
        .await
        .unwrap();
    let answer = next_text(&mut socket).await.unwrap();
    assert_eq!(answer["type"], "error", "{answer}");
    assert!(
        answer["message"].as_str().unwrap().contains("at most"),
        "{answer}"
    );

    // Logout ends the session's socket.
    let (status, _) = shore
        .call("POST", "/api/v1/auth/logout", Some(&token), None)
        .await;
    assert_eq!(status, StatusCode::NO_CONTENT);
    assert!(
        next_text(&mut socket).await.is_none(),
        "the socket outlived its session"
    );

    // A message over 64 KiB closes the socket.
    let token = shore.token("vic").await;
    let mut socket = open_socket(address, &token, None).await;
    let _ = socket.send(Message::text("x".repeat(100 * 1024))).await;
    assert!(
        next_text(&mut socket).await.is_none(),
        "a 100 KiB message was taken"
    );
}

/// Reads a `Connection: close` request's answer on `tcp` to its end (`what`
/// names the wait) and checks its status line starts with `status`.
async fn answered_with(tcp: &mut tokio::net::TcpStream, status: &str, what: &str) {
    let mut answer = Vec::new();
    within(what, tokio::io::AsyncReadExt::read_to_end(tcp, &mut answer))
        .await
        .unwrap();
    assert!(
        String::from_utf8_lossy(&answer).starts_with(status),
        "{}",
        String::from_utf8_lossy(&answer)
    );
}

/// A whole `/healthz` request, on a connection that closes after its answer.
const HEALTHZ: &[u8] = b"GET /healthz HTTP/1.1\r\nHost: shore\r\nConnection: close\r\n\r\n";

/// A new connection to `address` on which `request` (raw HTTP) has been sent.
async fn sent(address: SocketAddr, request: &[u8]) -> tokio::net::TcpStream {
    use tokio::io::AsyncWriteExt;
    let mut tcp = tokio::net::TcpStream::connect(address).await.unwrap();
    tcp.write_all(request).await.unwrap();
    tcp
}

/// The shore served with one connection place and a write timeout of 500 ms: a
/// stalled stream holds the only place until its write times out.
async fn serve_one_stalled_write_at_a_time(shore: &TestShore) -> SocketAddr {
    serve_limited(
        shore,
        ServeLimits {
            max_connections: 1,
            write_timeout: Duration::from_millis(500),
            ..ServeLimits::default()
        },
    )
    .await
}

/// A whole JPEG of 1 MiB: a few fill the kernel's socket buffers.
fn large_jpeg() -> Vec<u8> {
    [
        &[0xFF, 0xD8, 0xFF, 0xE0][..],
        &vec![0u8; 1 << 20],
        &[0xFF, 0xD9],
    ]
    .concat()
}

/// An MJPEG stream of `robot` requested with `token`, nothing read yet.
async fn mjpeg_requested(address: SocketAddr, token: &str, robot: &str) -> tokio::net::TcpStream {
    sent(
        address,
        format!(
            "GET /api/v1/robots/{robot}/mjpeg HTTP/1.1\r\nHost: shore\r\nAuthorization: Bearer {token}\r\nConnection: close\r\n\r\n"
        )
        .as_bytes(),
    )
    .await
}

/// An MJPEG stream of `robot` opened with `token`, read up to its first frame.
async fn mjpeg_stream(address: SocketAddr, token: &str, robot: &str) -> tokio::net::TcpStream {
    use tokio::io::AsyncReadExt;
    let mut tcp = mjpeg_requested(address, token, robot).await;
    let mut read = Vec::new();
    let mut buffer = [0u8; 4096];
    while !String::from_utf8_lossy(&read).contains("Content-Type: image/jpeg") {
        let n = within("the stream's first frame", tcp.read(&mut buffer))
            .await
            .unwrap();
        assert!(n > 0, "closed: {}", String::from_utf8_lossy(&read));
        read.extend_from_slice(&buffer[..n]);
    }
    assert!(
        String::from_utf8_lossy(&read).starts_with("HTTP/1.1 200"),
        "{}",
        String::from_utf8_lossy(&read)
    );
    tcp
}

#[tokio::test(flavor = "multi_thread")]
async fn a_password_reset_ends_the_accounts_sessions_and_sockets() {
    let shore = TestShore::start().await;
    let address = serve(&shore).await;
    let admin = shore.token("admin").await;
    let viewer = shore.token("vic").await;
    let operator = shore.token("olga").await;
    // An MJPEG stream of the session, its first frame read (the robot online
    // before the socket opens, so the socket sees no event of it).
    let mut robot = shore.robot("cam-1").await;
    robot.ready(&shore).await;
    robot.put_frame(1, jpeg(1)).await;
    let mut stream = mjpeg_stream(address, &viewer, "cam-1").await;
    let mut socket = open_socket(address, &viewer, None).await;
    let reset = |who: &'static str, token: &str, password: &'static str| {
        let token = token.to_owned();
        let shore = &shore;
        async move {
            shore
                .call(
                    "PUT",
                    &format!("/api/v1/users/{who}/password"),
                    Some(&token),
                    Some(json!({"password": password})),
                )
                .await
                .0
        }
    };

    // Refused: not an admin, no such account, a weak password; nothing changed.
    assert_eq!(
        reset("vic", &operator, "a-new-password").await,
        StatusCode::FORBIDDEN
    );
    assert_eq!(
        reset("nobody", &admin, "a-new-password").await,
        StatusCode::NOT_FOUND
    );
    assert_eq!(reset("vic", &admin, "short").await, StatusCode::BAD_REQUEST);
    let (status, _) = shore
        .call("GET", "/api/v1/auth/me", Some(&viewer), None)
        .await;
    assert_eq!(status, StatusCode::OK);

    // The reset: the old session and its socket end, the old password is refused.
    assert_eq!(
        reset("vic", &admin, "a-new-password").await,
        StatusCode::NO_CONTENT
    );
    let (status, _) = shore
        .call("GET", "/api/v1/auth/me", Some(&viewer), None)
        .await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    assert!(
        next_text(&mut socket).await.is_none(),
        "the socket outlived the password"
    );
    // The stream ends too (before, it went on for as long as the robot sent).
    within(
        "the MJPEG stream to end",
        tokio::io::AsyncReadExt::read_to_end(&mut stream, &mut Vec::new()),
    )
    .await
    .unwrap();
    let login = async |password: &str| {
        shore
            .call(
                "POST",
                "/api/v1/auth/login",
                None,
                Some(json!({"username": "vic", "password": password})),
            )
            .await
    };
    assert_eq!(login(PASSWORD).await.0, StatusCode::UNAUTHORIZED);
    let (status, body) = login("a-new-password").await;
    assert_eq!(status, StatusCode::OK, "{body}");
    assert_eq!(body["role"], "viewer", "the role is kept");
    // Other accounts' sessions are untouched.
    let (status, _) = shore
        .call("GET", "/api/v1/auth/me", Some(&operator), None)
        .await;
    assert_eq!(status, StatusCode::OK);
}

#[tokio::test(flavor = "multi_thread")]
async fn password_guessing_is_refused_and_the_owner_still_logs_in() {
    let shore = TestShore::start().await;
    let address = serve(&shore).await;
    let url = format!("http://{address}/api/v1/auth/login");
    let attacker = reqwest::Client::new();
    let counted = concurrent_logins(&attacker, &url, 64, |index| format!("guess-{index}")).await;
    eprintln!("64 concurrent wrong logins: {counted:?}");
    assert_eq!(counted.get(&200), None);
    assert!(
        counted.get(&429).copied().unwrap_or(0) + counted.get(&503).copied().unwrap_or(0) > 0,
        "no guess was refused: {counted:?}"
    );
    // The guesser's address is now refused before any password check.
    let again = attacker
        .post(&url)
        .json(&json!({"username": "olga", "password": PASSWORD}))
        .send()
        .await
        .unwrap();
    assert_eq!(again.status(), StatusCode::TOO_MANY_REQUESTS);
    assert!(again.headers().contains_key("retry-after"));

    // The account's owner, from another loopback address, gets in.
    let started = Instant::now();
    assert_eq!(login_from_elsewhere(&url).await, StatusCode::OK);
    eprintln!("the owner logged in after {:?}", started.elapsed());
    assert!(
        shore
            .metric("seatrack_shore_logins_total{result=\"address\"}")
            .await
            > 0
    );
}

/// Right passwords cost a hash too: a burst of correct logins from one address (a
/// leaked password, a script gone wrong) is cut at the address's login burst before
/// any hashing, and an operator elsewhere still logs in.
#[tokio::test(flavor = "multi_thread")]
async fn a_burst_of_right_logins_from_one_address_is_cut_before_hashing() {
    use seatrack_shore::login_guard::ADDRESS_LOGINS_BURST;
    let shore = TestShore::start().await;
    let address = serve(&shore).await;
    let url = format!("http://{address}/api/v1/auth/login");
    let burst = 2 * ADDRESS_LOGINS_BURST;
    let counted =
        concurrent_logins(&reqwest::Client::new(), &url, burst, |_| PASSWORD.into()).await;
    eprintln!("{burst} concurrent right logins: {counted:?}");
    // At most the burst was let through to a password check (a refill of one or
    // two during the burst at most), and every other was refused before it.
    let refused = counted.get(&429).copied().unwrap_or(0);
    assert!(refused + 2 >= burst - ADDRESS_LOGINS_BURST, "{counted:?}");
    assert!(
        shore
            .metric("seatrack_shore_logins_total{result=\"address_rate\"}")
            .await
            >= u64::from(refused)
    );
    assert_eq!(login_from_elsewhere(&url).await, StatusCode::OK);
}

/// `count` logins as olga sent at once by `client` to `url`, the `index`th with
/// `password(index)`: how many were answered with each status.
async fn concurrent_logins(
    client: &reqwest::Client,
    url: &str,
    count: u32,
    password: impl Fn(u32) -> String,
) -> std::collections::BTreeMap<u16, u32> {
    let logins = (0..count).map(|index| {
        let request = client
            .post(url)
            .json(&json!({"username": "olga", "password": password(index)}));
        async move { request.send().await.map(|response| response.status()) }
    });
    let statuses = within("concurrent logins", futures_util::future::join_all(logins)).await;
    let mut counted = std::collections::BTreeMap::new();
    for status in statuses {
        *counted.entry(status.unwrap().as_u16()).or_default() += 1;
    }
    counted
}

/// olga's login with her password from another loopback address (127.0.0.2).
async fn login_from_elsewhere(url: &str) -> StatusCode {
    let client = reqwest::Client::builder()
        .local_address(Some("127.0.0.2".parse().unwrap()))
        .build()
        .unwrap();
    within(
        "the login from elsewhere",
        client
            .post(url)
            .json(&json!({"username": "olga", "password": PASSWORD}))
            .send(),
    )
    .await
    .unwrap()
    .status()
}

/// Slowloris: connections that send half a request head and stall are closed after
/// the header-read timeout, while a whole request on a new connection is answered.
/// The header-read timeout is the idle timeout too: hyper starts it whenever it
/// waits for a request head, so a connection that sends nothing, or goes quiet after
/// an answer on keep-alive, is closed after it.
#[tokio::test(flavor = "multi_thread")]
async fn idle_connections_are_closed_after_the_header_read_timeout() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let shore = TestShore::start().await;
    let address = serve_with(&shore, Duration::from_secs(1)).await;
    let mut silent = tokio::net::TcpStream::connect(address).await.unwrap();
    let mut kept_alive = tokio::net::TcpStream::connect(address).await.unwrap();
    kept_alive
        .write_all(b"GET /api/v1/robots HTTP/1.1\r\nHost: shore\r\n\r\n")
        .await
        .unwrap();
    let mut answered = Vec::new();
    let mut buffer = [0u8; 4096];
    while !String::from_utf8_lossy(&answered).contains("\r\n\r\n") {
        let n = within("the keep-alive answer", kept_alive.read(&mut buffer))
            .await
            .unwrap();
        assert!(n > 0, "closed before answering");
        answered.extend_from_slice(&buffer[..n]);
    }
    assert!(
        String::from_utf8_lossy(&answered).starts_with("HTTP/1.1 401"),
        "{}",
        String::from_utf8_lossy(&answered)
    );
    for (what, tcp) in [("silent", &mut silent), ("kept alive", &mut kept_alive)] {
        let mut rest = Vec::new();
        // Closed by the server (EOF or reset) within the step timeout, not kept open.
        let read = within(
            "the shore to close an idle connection",
            tcp.read_to_end(&mut rest),
        )
        .await;
        if let Ok(n) = read {
            assert!(
                !String::from_utf8_lossy(&rest[..n]).contains("HTTP/1.1 200"),
                "{what}: {}",
                String::from_utf8_lossy(&rest)
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn half_sent_requests_are_disconnected_after_the_header_read_timeout() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let shore = TestShore::start().await;
    let address = serve_with(&shore, Duration::from_secs(1)).await;
    let mut stalled = Vec::new();
    for _ in 0..20 {
        let mut tcp = tokio::net::TcpStream::connect(address).await.unwrap();
        tcp.write_all(b"GET /api/v1/robots HTTP/1.1\r\nHost: shore\r\nX-Slow: ")
            .await
            .unwrap();
        stalled.push(tcp);
    }
    for mut tcp in stalled {
        let mut rest = Vec::new();
        let read = within(
            "the shore to drop a half-sent request",
            tcp.read_to_end(&mut rest),
        )
        .await;
        // Closed (EOF, or reset by the server): never a response to a request that
        // was not sent.
        if let Ok(n) = read {
            assert!(
                !String::from_utf8_lossy(&rest[..n]).starts_with("HTTP/1.1 200"),
                "{}",
                String::from_utf8_lossy(&rest)
            );
        }
    }
    let mut tcp = sent(
        address,
        b"GET /api/v1/robots HTTP/1.1\r\nHost: shore\r\nConnection: close\r\n\r\n",
    )
    .await;
    answered_with(&mut tcp, "HTTP/1.1 401", "an answer to a whole request").await;
}

/// A flood of connections cannot run the shore out of file descriptors: past
/// `max_connections` the accept loop waits, and the next client is served once
/// an open connection ends.
#[tokio::test(flavor = "multi_thread")]
async fn connections_past_the_limit_wait_until_one_ends() {
    use tokio::io::AsyncReadExt;
    let shore = TestShore::start().await;
    let address = serve_limited(
        &shore,
        ServeLimits {
            max_connections: 2,
            ..ServeLimits::default()
        },
    )
    .await;
    // Two connections that send nothing (the header-read timeout, 10 s, would
    // close them later) hold both places.
    let first = tokio::net::TcpStream::connect(address).await.unwrap();
    let _second = tokio::net::TcpStream::connect(address).await.unwrap();
    let mut third = sent(address, HEALTHZ).await;
    let mut buffer = [0u8; 256];
    // Not served while both places are held: nothing to read for half a second.
    assert!(
        tokio::time::timeout(Duration::from_millis(500), third.read(&mut buffer))
            .await
            .is_err(),
        "the third connection was served past the limit"
    );
    drop(first);
    answered_with(&mut third, "HTTP/1.1 200", "the third connection's answer").await;
}

/// A client that stops reading an MJPEG stream is let go once the shore's write
/// has waited `write_timeout` for it: before, the stream held its connection
/// place (and its user's live limit) until TCP gave up. Here the stream holds the
/// only place, so a request on another connection is answered only once it is let
/// go.
#[tokio::test(flavor = "multi_thread")]
async fn a_client_that_stops_reading_a_stream_is_let_go_after_the_write_timeout() {
    let shore = TestShore::start().await;
    let address = serve_one_stalled_write_at_a_time(&shore).await;
    let mut robot = shore.robot("cam-4").await;
    robot.ready(&shore).await;
    robot.put_frame(1, jpeg(1)).await;
    let viewer = shore.token("vic").await;
    // Read up to its first frame, then never again.
    let _stream = mjpeg_stream(address, &viewer, "cam-4").await;
    let mut next = sent(address, HEALTHZ).await;
    // Frames of 1 MiB fill the kernel's buffers, and the shore's write waits.
    let large = large_jpeg();
    let feed = async {
        for frame_seq in 2..=200 {
            robot.put_frame(frame_seq, large.clone()).await;
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    };
    tokio::select! {
        () = answered_with(&mut next, "HTTP/1.1 200", "a request after the stalled stream") => {}
        () = feed => panic!("the stalled stream held the only place through 200 frames"),
    }
}

/// The same for a stream whose robot has gone quiet: it repeats its latest frame
/// every `stream_idle_repeat`, so the write timeout finds the client that stopped
/// reading. Before, an idle stream wrote nothing, started no write timeout, and
/// held its place (and its user's live limit) until the session expired.
#[tokio::test(flavor = "multi_thread")]
async fn an_idle_stream_to_a_client_that_stopped_reading_is_let_go() {
    let shore = TestShore::start_configured(|options| {
        options.api.limits.stream_idle_repeat = Duration::from_millis(20);
    })
    .await;
    let address = serve_one_stalled_write_at_a_time(&shore).await;
    let mut robot = shore.robot("cam-5").await;
    robot.ready(&shore).await;
    // One frame of 1 MiB, and then none: repeated, it fills the kernel's buffers.
    let large = large_jpeg();
    robot.put_frame(1, large).await;
    let viewer = shore.token("vic").await;
    let _stream = mjpeg_stream(address, &viewer, "cam-5").await;
    let mut next = sent(address, HEALTHZ).await;
    answered_with(
        &mut next,
        "HTTP/1.1 200",
        "a request after the idle, stalled stream",
    )
    .await;
}

/// A stream of a robot that has sent no frame yet still writes (empty lines of the
/// multipart preamble) while idle, so that a viewer gone from the network is found
/// by the write and TCP timeouts; before, it wrote nothing until the first frame,
/// and a stream opened to a silent robot lasted as long as its session.
#[tokio::test(flavor = "multi_thread")]
async fn a_stream_of_a_robot_without_frames_still_writes_while_idle() {
    use tokio::io::AsyncReadExt;
    let shore = TestShore::start_configured(|options| {
        options.api.limits.stream_idle_repeat = Duration::from_millis(20);
    })
    .await;
    let address = serve(&shore).await;
    let mut robot = shore.robot("cam-6").await;
    robot.ready(&shore).await;
    let viewer = shore.token("vic").await;
    let mut tcp = mjpeg_requested(address, &viewer, "cam-6").await;
    let mut read = Vec::new();
    let mut buffer = [0u8; 4096];
    // The head, then chunks of the body: chunked encoding, each an empty line.
    let body_at = |read: &[u8]| {
        read.windows(4)
            .position(|w| w == b"\r\n\r\n")
            .map(|at| at + 4)
    };
    while body_at(&read).is_none_or(|at| read.len() < at + 3 * b"2\r\n\r\n\r\n".len()) {
        let n = within("bytes of the idle stream", tcp.read(&mut buffer))
            .await
            .unwrap();
        assert!(n > 0, "closed: {}", String::from_utf8_lossy(&read));
        read.extend_from_slice(&buffer[..n]);
    }
    let text = String::from_utf8_lossy(&read);
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    assert!(!text.contains("image/jpeg\r\nContent-Length"), "{text}");
    // The robot's first frame then comes as the stream's first part.
    robot.put_frame(1, jpeg(1)).await;
    while !String::from_utf8_lossy(&read).contains("Content-Type: image/jpeg") {
        let n = within("the first frame", tcp.read(&mut buffer))
            .await
            .unwrap();
        assert!(n > 0, "closed");
        read.extend_from_slice(&buffer[..n]);
    }
}

/// A request whose body stops coming is answered 408 once the body-read timeout
/// has passed, and counted; before, a body trickled (or never finished) held its
/// connection for as long as the client liked, as a slow head did before the
/// header-read timeout. A whole body is read as before.
#[tokio::test(flavor = "multi_thread")]
async fn a_body_that_stops_coming_is_answered_408() {
    let shore = TestShore::start_configured(|options| {
        options.api.limits.body_read_timeout = Duration::from_millis(500);
    })
    .await;
    let address = serve(&shore).await;
    let login = |body: &str, length: usize| {
        format!(
            "POST /api/v1/auth/login HTTP/1.1\r\nHost: shore\r\nContent-Type: application/json\r\n\
             Content-Length: {length}\r\nConnection: close\r\n\r\n{body}"
        )
    };
    let whole = format!(r#"{{"username":"vic","password":"{PASSWORD}"}}"#);
    let mut stalled = sent(address, login(&whole[..10], whole.len()).as_bytes()).await;
    answered_with(
        &mut stalled,
        "HTTP/1.1 408",
        "the answer to a body that stopped",
    )
    .await;
    let series = r#"seatrack_shore_http_rejected_total{reason="request_timeout"}"#;
    assert_eq!(shore.metric(series).await, 1);

    let mut whole_body = sent(address, login(&whole, whole.len()).as_bytes()).await;
    answered_with(
        &mut whole_body,
        "HTTP/1.1 200",
        "the answer to a whole body",
    )
    .await;
}

/// A session's live connections end when it expires, as they do at logout:
/// before, a websocket or stream opened with it outlived it.
#[tokio::test(flavor = "multi_thread")]
async fn a_session_that_expires_closes_its_socket_and_stream() {
    let shore =
        TestShore::start_configured(|options| options.api.session_ttl = Duration::from_secs(2))
            .await;
    let address = serve(&shore).await;
    let mut robot = shore.robot("cam-2").await;
    robot.ready(&shore).await;
    robot.put_frame(1, jpeg(1)).await;
    let viewer = shore.token("vic").await;
    let mut stream = mjpeg_stream(address, &viewer, "cam-2").await;
    let mut socket = open_socket(address, &viewer, None).await;
    assert!(
        next_text(&mut socket).await.is_none(),
        "the socket outlived its session"
    );
    within(
        "the MJPEG stream to end",
        tokio::io::AsyncReadExt::read_to_end(&mut stream, &mut Vec::new()),
    )
    .await
    .unwrap();
}

/// One user cannot hold every connection the shore has: past
/// `MAX_LIVE_PER_USER` websockets and streams together, the next is refused
/// with 429 before the upgrade, and once one closes the next is let in.
#[tokio::test(flavor = "multi_thread")]
async fn a_user_past_the_live_limit_is_refused_until_one_closes() {
    let shore = TestShore::start().await;
    let address = serve(&shore).await;
    let viewer = shore.token("vic").await;
    let mut robot = shore.robot("cam-3").await;
    robot.ready(&shore).await;
    robot.put_frame(1, jpeg(1)).await;
    let limit = seatrack_shore::auth::MAX_LIVE_PER_USER;
    let stream = mjpeg_stream(address, &viewer, "cam-3").await;
    let mut sockets = Vec::new();
    for _ in 1..limit {
        sockets.push(open_socket(address, &viewer, None).await);
    }
    let refused = tokio_tungstenite::connect_async(ws_request(address, &viewer, None).await).await;
    match refused {
        Err(tungstenite::Error::Http(response)) => {
            assert_eq!(response.status(), StatusCode::TOO_MANY_REQUESTS)
        }
        other => panic!(
            "a socket past the limit was let in: {:?}",
            other.map(|_| ())
        ),
    }
    // Another user is not affected.
    let operator = shore.token("olga").await;
    let _theirs = open_socket(address, &operator, None).await;
    // The stream closes; its place is free again.
    drop(stream);
    let seen = shore.running().state.live_sessions.clone();
    wait_until("the stream's place to be free", async || {
        seen.len() == limit // vic's sockets and olga's one
    })
    .await;
    let _again = open_socket(address, &viewer, None).await;
}
