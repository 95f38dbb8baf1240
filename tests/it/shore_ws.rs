//! The websocket: session logic over channels (slow clients, latest-only frames,
//! resync), and a real tokio-tungstenite client through a real listener.

use std::sync::Arc;

use bytes::Bytes;
use futures_util::{SinkExt, StreamExt};
use seatrack_common::keys::RobotId;
use seatrack_common::wire::{FrameMeta, ImageSize};
use seatrack_shore::api::ws::{
    PING_EVERY, SEND_TIMEOUT, SILENT_FOR, WsIn, WsOut, decode_frame, run_session,
};
use seatrack_shore::auth::{Role, User};
use seatrack_shore::fleet::{Fleet, Frame, LIVE_CAPACITY};
use seatrack_shore::metrics::Metrics;
use seatrack_tests::{wait_until, within};
use serde_json::{Value, json};
use tokio::sync::mpsc;
use tokio_tungstenite::tungstenite;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_util::sync::CancellationToken;

use crate::shore_support::{TestShore, jpeg, track_update};

struct Client {
    to_session: mpsc::UnboundedSender<WsIn>,
    from_session: mpsc::Receiver<WsOut>,
    task: tokio::task::JoinHandle<()>,
}

/// A session over channels; `from_session` holds at most one message unread, so
/// a test that does not read is a slow client.
fn client(fleet: &Arc<Fleet>, metrics: &Arc<Metrics>) -> Client {
    let (to_session, incoming) = mpsc::unbounded_channel::<WsIn>();
    let (outgoing, from_session) = mpsc::channel::<WsOut>(1);
    let incoming = Box::pin(futures_util::stream::unfold(
        incoming,
        |mut incoming| async move { incoming.recv().await.map(|message| (message, incoming)) },
    ));
    let outgoing = Box::pin(futures_util::sink::unfold(
        outgoing,
        |outgoing, message: WsOut| async move { outgoing.send(message).await.map(|()| outgoing) },
    ));
    let user = User {
        username: "vic".into(),
        role: Role::Viewer,
    };
    let task = tokio::spawn(run_session(
        fleet.clone(),
        metrics.clone(),
        user,
        incoming,
        outgoing,
        CancellationToken::new(),
    ));
    Client {
        to_session,
        from_session,
        task,
    }
}

impl Client {
    async fn next(&mut self) -> WsOut {
        within("a websocket message", self.from_session.recv())
            .await
            .expect("session open")
    }

    async fn next_json(&mut self) -> Value {
        loop {
            if let WsOut::Text(text) = self.next().await {
                return serde_json::from_str(&text).unwrap();
            }
        }
    }

    fn send(&self, message: Value) {
        self.to_session
            .send(WsIn::Text(message.to_string()))
            .unwrap();
    }

    async fn subscribe(&mut self, robots: &[&str], frames: bool) {
        self.send(json!({"type": "subscribe", "robots": robots, "frames": frames}));
        loop {
            let message = self.next_json().await;
            if message["type"] == "snapshot" {
                return;
            }
        }
    }
}

/// A fresh fleet and a session on it, past its hello and subscribed to `robots`.
async fn subscribed(robots: &[&str], frames: bool) -> (Arc<Fleet>, Arc<Metrics>, Client) {
    let fleet = Arc::new(Fleet::new());
    let metrics = Arc::new(Metrics::new());
    let mut client = client(&fleet, &metrics);
    client.next_json().await;
    client.subscribe(robots, frames).await;
    (fleet, metrics, client)
}

fn frame(robot_id: &RobotId, frame_seq: u64) -> Arc<Frame> {
    let meta = FrameMeta {
        robot_id: robot_id.clone(),
        frame_seq,
        captured_at_us: 1_000 + frame_seq as i64,
        image: ImageSize {
            width_px: 320,
            height_px: 240,
        },
        jpeg_quality: 70,
    };
    Arc::new(Frame::new(meta, Bytes::from(jpeg(frame_seq as u8)), 0))
}

#[tokio::test(flavor = "multi_thread")]
async fn hello_subscribe_and_bad_messages() {
    let fleet = Arc::new(Fleet::new());
    let metrics = Arc::new(Metrics::new());
    let mut client = client(&fleet, &metrics);
    let hello = client.next_json().await;
    assert_eq!(
        (
            hello["type"].as_str(),
            hello["username"].as_str(),
            hello["role"].as_str()
        ),
        (Some("hello"), Some("vic"), Some("viewer"))
    );

    for bad in [
        "not json",
        r#"{"type":"teleport"}"#,
        r#"{"type":"subscribe","robots":["bad$"]}"#,
        // One bad id refuses the whole message: "*" is not applied either.
        r#"{"type":"subscribe","robots":["*","bad$"]}"#,
        r#"{"type":"unsubscribe","robots":["r1","bad$"]}"#,
    ] {
        client.to_session.send(WsIn::Text(bad.into())).unwrap();
        let reply = client.next_json().await;
        assert_eq!(reply["type"], "error", "{bad}");
    }
    client
        .to_session
        .send(WsIn::Binary(Bytes::from_static(b"x")))
        .unwrap();
    assert_eq!(client.next_json().await["type"], "error");
    // Each refusal counted by reason.
    let malformed = |reason: &str| {
        metrics
            .websocket_malformed
            .get_or_create(&vec![("reason", reason.to_owned())])
            .get()
    };
    assert_eq!(
        (
            malformed("json"),
            malformed("robot_id"),
            malformed("binary")
        ),
        (2, 3, 1)
    );
    let before_us = seatrack_common::time::now_us();
    client.send(json!({"type": "ping"}));
    let pong = client.next_json().await;
    assert_eq!(pong["type"], "pong");
    let server_time_us = pong["server_time_us"]
        .as_i64()
        .expect("pong carries server_time_us");
    assert!(
        (before_us..=seatrack_common::time::now_us()).contains(&server_time_us),
        "{pong}"
    );

    let r1 = RobotId::new("r1").unwrap();
    let r2 = RobotId::new("r2").unwrap();
    fleet.set_presence(&r1, true, 5);
    client.send(json!({"type": "subscribe", "robots": ["r1"]}));
    let subscribed = client.next_json().await;
    assert_eq!(
        (
            subscribed["type"].as_str(),
            subscribed["robots"][0].as_str()
        ),
        (Some("subscribed"), Some("r1"))
    );
    let snapshot = client.next_json().await;
    assert_eq!(snapshot["type"], "snapshot");
    assert_eq!(snapshot["robots"][0]["robot_id"], "r1");

    // Only subscribed robots' tracks arrive (the refused "*" above subscribed nothing).
    fleet.update_tracks(Arc::new(track_update(&r2, 1, &[1])), 0);
    fleet.update_tracks(Arc::new(track_update(&r1, 2, &[1])), 0);
    let track = client.next_json().await;
    assert_eq!(
        (
            track["type"].as_str(),
            track["robot_id"].as_str(),
            track["update"]["seq"].as_u64()
        ),
        (Some("track"), Some("r1"), Some(2))
    );

    assert_eq!(metrics.websocket_clients.get(), 1);
    client.to_session.send(WsIn::Close).unwrap();
    within("session end", client.task).await.unwrap();
    assert_eq!(metrics.websocket_clients.get(), 0);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_slow_client_gets_the_latest_frame_only() {
    let (fleet, metrics, mut client) = subscribed(&["*"], true).await;
    let robot_id = RobotId::new("r1").unwrap();
    // The client reads nothing while ten frames arrive.
    for frame_seq in 1..=10 {
        fleet.update_frame(frame(&robot_id, frame_seq));
    }
    let mut received = Vec::new();
    while received.last() != Some(&10) {
        if let WsOut::Binary(bytes) = client.next().await {
            let (header, jpeg_bytes) = decode_frame(&bytes).expect("a frame message");
            assert_eq!(header["robot_id"], "r1");
            let frame_seq = header["frame_seq"].as_u64().unwrap();
            assert_eq!(jpeg_bytes, jpeg(frame_seq as u8).as_slice());
            received.push(frame_seq);
        }
    }
    // At most one frame buffered and one in flight before the client read again.
    assert!(received.len() <= 3, "{received:?}");
    assert!(
        metrics.websocket_frames_dropped.get() >= 7,
        "{}",
        metrics.websocket_frames_dropped.get()
    );
}

/// A client that reads nothing pins no frame: the fleet holds each robot's latest,
/// and the session holds at most the one it is stuck sending. Frames used to be
/// fanned out through a broadcast of the frames themselves, whose ring kept the
/// last 256 alive for a client that had not read them (256 of the wire's largest
/// are 2 GiB).
#[tokio::test(flavor = "multi_thread")]
async fn a_stalled_client_pins_no_frame() {
    let (fleet, _metrics, mut client) = subscribed(&["*"], true).await;
    let robot_id = RobotId::new("r1").unwrap();
    let mut sent = Vec::new();
    for frame_seq in 1..=300 {
        let frame = frame(&robot_id, frame_seq);
        sent.push(Arc::downgrade(&frame));
        fleet.update_frame(frame);
        // Let the session take what it can, as it would between arrivals.
        tokio::task::yield_now().await;
    }
    let alive: Vec<u64> = sent
        .iter()
        .filter_map(|frame| frame.upgrade().map(|frame| frame.meta.frame_seq))
        .collect();
    assert!(alive.contains(&300), "the latest frame is held: {alive:?}");
    assert!(
        alive.len() <= 2,
        "frames held for a stalled client: {alive:?}"
    );
    // The client still gets the latest once it reads.
    let mut last = 0;
    while last != 300 {
        if let WsOut::Binary(bytes) = client.next().await {
            let (header, _) = decode_frame(&bytes).expect("a frame message");
            last = header["frame_seq"].as_u64().unwrap();
        }
    }
}

/// A robot's capture times reach the session as sent; at the extremes of `i64`
/// the session's latency metric once overflowed and, with overflow checks, ended
/// the viewer's session.
#[tokio::test(flavor = "multi_thread")]
async fn extreme_capture_times_reach_the_client() {
    let (fleet, metrics, mut client) = subscribed(&["*"], true).await;
    let robot_id = RobotId::new("r1").unwrap();
    for (seq, captured_at_us) in [(1, i64::MIN), (2, i64::MAX)] {
        let mut update = track_update(&robot_id, seq, &[1]);
        update.captured_at_us = captured_at_us;
        fleet.update_tracks(Arc::new(update), 0);
        let track = client.next_json().await;
        assert_eq!(track["update"]["captured_at_us"], captured_at_us, "{track}");
        let mut meta = frame(&robot_id, seq).meta.clone();
        meta.captured_at_us = captured_at_us;
        fleet.update_frame(Arc::new(Frame::new(meta, Bytes::from(jpeg(seq as u8)), 0)));
        loop {
            if let WsOut::Binary(bytes) = client.next().await {
                let (header, _) = decode_frame(&bytes).expect("a frame message");
                assert_eq!(header["captured_at_us"], captured_at_us, "{header}");
                break;
            }
        }
    }
    assert_eq!(metrics.websocket_clients.get(), 1);
}

/// A client that takes no message for `SEND_TIMEOUT` (a laptop gone from the WiFi
/// without closing) is closed, and counted; one that reads, however slowly, within
/// it is not. On tokio's paused clock: the runtime skips ahead while all wait.
#[tokio::test(start_paused = true)]
async fn a_client_that_takes_no_message_is_closed_after_the_send_timeout() {
    let (fleet, metrics, mut client) = subscribed(&["r1"], false).await;
    let robot_id = RobotId::new("r1").unwrap();
    for seq in 1..=4 {
        fleet.update_tracks(Arc::new(track_update(&robot_id, seq, &[])), 0);
    }
    // A slow reader: one message every three quarters of the timeout.
    for seq in 1..=3 {
        tokio::time::sleep(SEND_TIMEOUT * 3 / 4).await;
        let message = client.next_json().await;
        assert_eq!(message["update"]["seq"], seq);
    }
    assert!(!client.task.is_finished());
    assert_eq!(metrics.websocket_send_timeouts.get(), 0);

    // Then none: one more is buffered, the session waits to send the next.
    for seq in 5..=6 {
        fleet.update_tracks(Arc::new(track_update(&robot_id, seq, &[])), 0);
    }
    let started = tokio::time::Instant::now();
    tokio::time::timeout(SEND_TIMEOUT * 3, &mut client.task)
        .await
        .expect("the session ended")
        .unwrap();
    assert!(started.elapsed() >= SEND_TIMEOUT, "{:?}", started.elapsed());
    assert_eq!(metrics.websocket_send_timeouts.get(), 1);
    assert_eq!(metrics.websocket_clients.get(), 0);
}

/// The session pings its client every `PING_EVERY`; one that answers stays, one
/// that has sent nothing, not even a pong, for `SILENT_FOR` is closed and counted
/// (a laptop gone while nothing was written to it, which the write timeouts cannot
/// see). On tokio's paused clock.
#[tokio::test(start_paused = true)]
async fn a_client_that_answers_no_ping_is_closed() {
    let (_fleet, metrics, mut client) = subscribed(&["r1"], false).await;
    let next = async |client: &mut Client| {
        tokio::time::timeout(PING_EVERY * 2, client.from_session.recv())
            .await
            .expect("a message within two ping intervals")
    };
    for _ in 0..3 {
        assert_eq!(next(&mut client).await, Some(WsOut::Ping));
        client.to_session.send(WsIn::Pong).unwrap();
    }
    let last_pong = tokio::time::Instant::now();
    // Silent from now on: the pings are taken, not answered.
    while let Some(message) = next(&mut client).await {
        assert_eq!(message, WsOut::Ping);
    }
    tokio::time::timeout(PING_EVERY, &mut client.task)
        .await
        .expect("the session ended")
        .unwrap();
    let silent = last_pong.elapsed();
    assert!(
        silent >= SILENT_FOR && silent <= SILENT_FOR + PING_EVERY,
        "{silent:?}"
    );
    assert_eq!(metrics.websocket_silent.get(), 1);
    assert_eq!(metrics.websocket_send_timeouts.get(), 0);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_client_that_falls_behind_is_told_and_resynchronised() {
    let (fleet, metrics, mut client) = subscribed(&["r1"], false).await;
    let robot_id = RobotId::new("r1").unwrap();
    let total = (LIVE_CAPACITY * 2) as u64;
    for seq in 1..=total {
        fleet.update_tracks(Arc::new(track_update(&robot_id, seq, &[])), 0);
    }
    let (mut tracks, mut missed, mut snapshots) = (0u64, 0u64, 0);
    let mut last_seq = 0;
    while last_seq < total {
        let message = client.next_json().await;
        match message["type"].as_str().unwrap() {
            "track" => {
                let seq = message["update"]["seq"].as_u64().unwrap();
                assert!(seq > last_seq, "in order");
                last_seq = seq;
                tracks += 1;
            }
            "lagged" => {
                missed += message["missed"].as_u64().unwrap();
                let snapshot = client.next_json().await;
                assert_eq!(
                    snapshot["type"], "snapshot",
                    "a snapshot follows the notice"
                );
                snapshots += 1;
            }
            other => panic!("unexpected {other}"),
        }
    }
    assert!(snapshots >= 1 && missed > 0);
    assert_eq!(
        tracks + missed,
        total,
        "every update is either delivered or counted as missed"
    );
    assert_eq!(metrics.websocket_resyncs.get(), snapshots);
}

type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn next_json(socket: &mut Socket) -> Value {
    loop {
        if let tungstenite::Message::Text(text) =
            within("a message", socket.next()).await.unwrap().unwrap()
        {
            return serde_json::from_str(text.as_str()).unwrap();
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn a_real_client_sees_tracks_frames_and_events_from_zenoh() {
    let shore = TestShore::start().await;
    let token = shore.token("vic").await;
    let (address, server) = seatrack_shore::testing::serve_on_loopback(
        shore.app.clone(),
        seatrack_shore::http::ServeLimits::default(),
    )
    .await
    .unwrap();

    // Without a token the upgrade is refused.
    let refused = tokio_tungstenite::connect_async(format!("ws://{address}/api/v1/ws")).await;
    match refused {
        Err(tungstenite::Error::Http(response)) => assert_eq!(response.status(), 401),
        other => panic!("expected 401, got {other:?}"),
    }

    let mut request = format!("ws://{address}/api/v1/ws")
        .into_client_request()
        .unwrap();
    request
        .headers_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    let (mut socket, _) = within(
        "websocket connect",
        tokio_tungstenite::connect_async(request),
    )
    .await
    .unwrap();
    assert_eq!(next_json(&mut socket).await["type"], "hello");
    socket
        .send(tungstenite::Message::Text(
            json!({"type": "subscribe", "robots": ["sphere-07"]})
                .to_string()
                .into(),
        ))
        .await
        .unwrap();
    assert_eq!(next_json(&mut socket).await["type"], "subscribed");
    assert_eq!(next_json(&mut socket).await["type"], "snapshot");

    let mut robot = shore.robot("sphere-07").await;
    robot.ready(&shore).await;
    robot.track(1, true).await;
    robot.put_frame(9, jpeg(9)).await;
    let (mut track, mut frame, mut online_event) = (None, None, None);
    while track.is_none() || frame.is_none() || online_event.is_none() {
        match within("live message", socket.next())
            .await
            .unwrap()
            .unwrap()
        {
            tungstenite::Message::Text(text) => {
                let message: Value = serde_json::from_str(text.as_str()).unwrap();
                match message["type"].as_str() {
                    Some("track") => track = Some(message),
                    Some("event") if message["event"]["kind"] == "robot_online" => {
                        online_event = Some(message)
                    }
                    _ => {}
                }
            }
            tungstenite::Message::Binary(bytes) => {
                let (header, jpeg_bytes) = decode_frame(&bytes).unwrap();
                frame = Some((header, jpeg_bytes.to_vec()));
            }
            _ => {}
        }
    }
    let track = track.unwrap();
    assert_eq!(
        (
            track["robot_id"].as_str(),
            track["update"]["tracks"].as_array().map(Vec::len)
        ),
        (Some("sphere-07"), Some(2))
    );
    let (header, jpeg_bytes) = frame.unwrap();
    assert_eq!(
        (header["frame_seq"].as_u64(), jpeg_bytes),
        (Some(9), jpeg(9))
    );
    assert_eq!(online_event.unwrap()["event"]["robot_id"], "sphere-07");

    socket.close(None).await.unwrap();
    let metrics = shore.shore.as_ref().unwrap().state.metrics.clone();
    wait_until("client gone", async || metrics.websocket_clients.get() == 0).await;
    server.abort();
}
