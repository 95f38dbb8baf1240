//! Faults of the whole system, each checked for loss and safety: the shore killed and
//! restarted mid-run, the edge restarted, the MCU link lost, and garbage on every
//! input (Zenoh keys, HTTP, websocket, JPEG; MCU bytes are the codec's unit tests).
//!
//! The fleet log is compared with the edge's own journal: after backfill it holds
//! every track sequence number the edge produced, each exactly once.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use seatrack::demo::{Demo, DemoOptions};

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::session::ZenohSettings;
use seatrack_common::time::now_us;
use seatrack_common::wire;
use seatrack_edge::robot::sim;
use seatrack_shore::store::Store;
use seatrack_tests::{
    ANY_PORT, open_listening, open_session, wait_until, wait_until_long, within, within_long,
};

use serde_json::json;

use crate::shore_support::TestShore;
use crate::shore_support::{SimRobot, jpeg, metric_value, track_update};
use crate::system_support::{
    Api, EdgeRun, Ws, assert_unique, edge_config, journal_track_seqs, journal_track_seqs_live,
    journal_tracks_since,
};

/// The newest track sequence number the shore's live state has of `robot_id`.
fn live_seq(shore: &TestShore, robot_id: &RobotId) -> Option<u64> {
    shore
        .running()
        .state
        .fleet
        .snapshot(robot_id)
        .and_then(|s| s.tracks.map(|t| t.seq))
}

#[tokio::test(flavor = "multi_thread")]
async fn a_killed_shore_restarts_and_backfills_every_track_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let (journal_dir, data_dir) = (dir.path().join("journal"), dir.path().join("shore"));
    std::fs::create_dir_all(&data_dir).unwrap();
    let robot_id = RobotId::new("restart-shore-1").unwrap();

    // The edge listens; each shore run connects to it, as a station does.
    let (edge_session, edge_endpoint) =
        open_listening(ZenohSettings::loopback(vec![ANY_PORT.to_owned()], vec![])).await;
    let first = TestShore::connected_to(&data_dir, &edge_endpoint).await;
    let edge = EdgeRun::start(edge_config(&robot_id, &journal_dir), edge_session.clone()).await;
    first.wait_online(&robot_id, true).await;
    let before_kill = first.wait_rows(&robot_id, 30).await;

    // The shore dies mid-run; the edge carries on journaling for a while.
    first.kill().await;
    let store = within("reopen the fleet log", Store::open_sqlite_in(&data_dir))
        .await
        .unwrap();
    let stored_at_kill = store.track_seqs(&robot_id).await.unwrap();
    assert!(stored_at_kill.len() >= before_kill.len());
    store.close().await;
    let last_at_kill = *stored_at_kill.last().unwrap();
    wait_until_long(
        "the edge to journal on while the shore is down",
        async || journal_tracks_since(&edge_session, &robot_id, last_at_kill + 1).await > 10,
    )
    .await;

    let mut second = TestShore::connected_to(&data_dir, &edge_endpoint).await;
    second.wait_online(&robot_id, true).await;
    // The first update the restarted shore gets live: everything before it must come
    // from the journal, the outage included.
    let first_live = wait_until_long("a live update on the restarted shore", async || {
        live_seq(&second, &robot_id)
    })
    .await;
    let produced = journal_track_seqs_live(&edge_session, &robot_id, first_live).await;
    assert!(
        produced.iter().filter(|&&seq| seq > last_at_kill).count() > 10,
        "the edge tracked on while the shore was down: {produced:?}"
    );
    let stored = second
        .wait_contains(&robot_id, |seqs| {
            produced.iter().all(|seq| seqs.binary_search(seq).is_ok())
        })
        .await;
    assert_unique(&stored);

    // Stop the edge; its journal, still served, is read to the end.
    edge.stop().await;
    let journal = journal_track_seqs(&journal_dir, &robot_id);
    // The fleet log holds every track the edge journaled, each once.
    second
        .backfill_to_journal(&edge_session, &robot_id, &journal_dir, &journal)
        .await;

    let missions = second.store.missions(&robot_id, 1000).await.unwrap();
    assert_eq!(missions.len(), 2, "one mission per shore run: {missions:?}");
    assert!(
        missions[0].ended_at_us.is_some(),
        "the restart closed the killed run's mission"
    );
    second.stop().await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_restarted_edge_is_the_same_robot_on_a_new_mission_without_duplicates() {
    let dir = tempfile::tempdir().unwrap();
    let (journal_dir, data_dir) = (dir.path().join("journal"), dir.path().join("shore"));
    std::fs::create_dir_all(&data_dir).unwrap();
    let robot_id = RobotId::new("restart-edge-1").unwrap();
    let (shore_session, shore_endpoint) =
        open_listening(ZenohSettings::loopback(vec![ANY_PORT.to_owned()], vec![])).await;
    let store = within("open the fleet log", Store::open_sqlite_in(&data_dir))
        .await
        .unwrap();
    let mut shore = TestShore::start_on(
        store,
        data_dir.as_path(),
        shore_session,
        shore_endpoint.clone(),
        None,
    )
    .await;
    let edge_settings = || ZenohSettings::loopback(vec![], vec![shore_endpoint.clone()]);

    // First run.
    let session = open_session(edge_settings()).await;
    let run = EdgeRun::start(edge_config(&robot_id, &journal_dir), session.clone()).await;
    shore.wait_online(&robot_id, true).await;
    shore.wait_rows(&robot_id, 20).await;
    run.stop().await;
    within("the first run's session to close", session.close())
        .await
        .unwrap();
    shore.wait_online(&robot_id, false).await;
    let first_run = journal_track_seqs(&journal_dir, &robot_id);

    // Second run on the same journal: sequence numbers carry on.
    let session = open_session(edge_settings()).await;
    let run = EdgeRun::start(edge_config(&robot_id, &journal_dir), session.clone()).await;
    shore.wait_online(&robot_id, true).await;
    let last_first = *first_run.last().unwrap();
    shore
        .wait_contains(&robot_id, |seqs| {
            seqs.iter().filter(|&&seq| seq > last_first).count() >= 20
        })
        .await;
    run.stop().await;
    let journal = journal_track_seqs(&journal_dir, &robot_id);
    assert_eq!(
        &journal[..first_run.len()],
        &first_run[..],
        "the restart kept the first run's journal"
    );
    assert!(journal.len() > first_run.len());

    // Whatever the second run's last moments did not deliver live comes from its journal.
    // Every track of both runs stored once.
    shore
        .backfill_to_journal(&session, &robot_id, &journal_dir, &journal)
        .await;

    let robots = shore.store.robots().await.unwrap();
    assert_eq!(
        robots
            .iter()
            .map(|r| r.robot_id.as_str())
            .collect::<Vec<_>>(),
        [robot_id.as_str()],
        "one robot, not two"
    );
    let missions = shore.store.missions(&robot_id, 1000).await.unwrap();
    assert_eq!(
        missions.len(),
        2,
        "a new mission for the second run: {missions:?}"
    );
    assert!(
        missions[0].ended_at_us.is_some(),
        "the first run's mission ended when it went offline"
    );
    within("the edge session to close", session.close())
        .await
        .unwrap();
    shore.stop().await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_lost_mcu_link_stops_the_robot_within_the_watchdog_time() {
    let dir = tempfile::tempdir().unwrap();
    let robot_id = RobotId::new("mcu-loss-1").unwrap();
    let session = open_session(ZenohSettings::loopback(vec![], vec![])).await;
    let edge = EdgeRun::start(
        edge_config(&robot_id, &dir.path().join("journal")),
        session.clone(),
    )
    .await;

    // The robot follows a target on its own: the MCU is being driven.
    wait_until_long("the MCU being driven", async || {
        let snapshot = edge.sim.snapshot();
        snapshot.connected && snapshot.counters.drives > 10 && snapshot.drive.yaw_rate != 0.0
    })
    .await;
    assert!(edge.sim.snapshot().watchdog_fired_at.is_none());

    // The cable is pulled: the Pi's transport is gone and cannot reopen.
    edge.sim.set_plugged(false).await;
    let stopped = wait_until("the watchdog to stop the actuators", async || {
        let snapshot = edge.sim.snapshot();
        snapshot.watchdog_fired_at.is_some().then_some(snapshot)
    })
    .await;
    let (fired, last_valid) = (
        stopped.watchdog_fired_at.unwrap(),
        stopped.last_valid_frame_at.unwrap(),
    );
    assert!(
        fired.duration_since(last_valid) <= sim::DEFAULT_WATCHDOG,
        "fired {:?} after the last valid frame",
        fired - last_valid
    );
    assert_eq!(
        (stopped.drive.yaw_rate, stopped.drive.forward_speed),
        (0.0, 0.0),
        "the drive is zeroed"
    );
    assert!(stopped.telemetry.watchdog_stopped);
    // And it stays stopped while the link is gone: watched for one more watchdog
    // period (the property holds over a span of time, so this one waits for time).
    tokio::time::sleep(sim::DEFAULT_WATCHDOG).await;
    let later = edge.sim.snapshot();
    assert_eq!(
        (later.drive.yaw_rate, later.drive.forward_speed),
        (0.0, 0.0)
    );

    // (Corrupt bytes on the wire are the codec's and the simulator's unit tests:
    // edge/src/robot/sim/tests.rs, edge/src/robot/mcu_link/tests.rs, the proptests.)
    edge.sim.set_plugged(true).await;
    edge.stop().await;
    within("the session to close", session.close())
        .await
        .unwrap();
}

/// One piece of garbage put on a robot's Zenoh key, and the refusal counter it must
/// raise on the shore (`None`: not the shore's to count).
struct ZenohCase {
    what: &'static str,
    topic: Topic,
    payload: Vec<u8>,
    attachment: Option<Vec<u8>>,
}

fn zenoh_cases(robot_id: &RobotId) -> Vec<ZenohCase> {
    let oversized_json = || {
        let mut payload = wire::encode(&track_update(robot_id, 999, &[1]));
        payload.resize(wire::MAX_JSON_BYTES + 1, b' ');
        payload
    };
    let meta = wire::encode(&wire::FrameMeta {
        robot_id: robot_id.clone(),
        frame_seq: 1,
        captured_at_us: now_us(),
        image: wire::ImageSize {
            width_px: 320,
            height_px: 240,
        },
        jpeg_quality: 70,
    });
    let mut oversized_jpeg = jpeg(1);
    oversized_jpeg.splice(2..2, std::iter::repeat_n(0u8, wire::MAX_JPEG_BYTES));
    let case = |what, topic, payload: &[u8]| ZenohCase {
        what,
        topic,
        payload: payload.to_vec(),
        attachment: None,
    };
    vec![
        case("tracks: not JSON", Topic::Tracks, b"\xff\xfe not json"),
        case(
            "tracks: a future schema",
            Topic::Tracks,
            br#"{"schema": 99}"#,
        ),
        ZenohCase {
            what: "tracks: oversized",
            topic: Topic::Tracks,
            payload: oversized_json(),
            attachment: None,
        },
        case(
            "tracks: another robot's update",
            Topic::Tracks,
            &wire::encode(&track_update(
                &RobotId::new("someone-else").unwrap(),
                1,
                &[1],
            )),
        ),
        case("status: empty object", Topic::Status, b"{}"),
        ZenohCase {
            what: "status: oversized",
            topic: Topic::Status,
            payload: oversized_json(),
            attachment: None,
        },
        case("frame: no metadata attachment", Topic::Frame, &jpeg(2)),
        ZenohCase {
            what: "frame: truncated JPEG",
            topic: Topic::Frame,
            payload: jpeg(3)[..4].to_vec(),
            attachment: Some(meta.clone()),
        },
        ZenohCase {
            what: "frame: oversized JPEG",
            topic: Topic::Frame,
            payload: oversized_jpeg,
            attachment: Some(meta.clone()),
        },
        ZenohCase {
            what: "frame: garbage metadata",
            topic: Topic::Frame,
            payload: jpeg(4),
            attachment: Some(b"{not json".to_vec()),
        },
        case("ack: not JSON", Topic::Ack, b"ack?"),
        ZenohCase {
            what: "ack: oversized",
            topic: Topic::Ack,
            payload: oversized_json(),
            attachment: None,
        },
    ]
}

async fn put(session: &zenoh::Session, key: String, payload: Vec<u8>, attachment: Option<Vec<u8>>) {
    let put = session.put(key, payload);
    let put = match attachment {
        Some(attachment) => put.attachment(attachment),
        None => put,
    };
    within("a put", put).await.expect("put");
}

/// The shore's refusal counters of `robot_id`, through REST.
/// `seatrack_shore_http_rejected_total` for `bad_request` and `payload_too_large`, and
/// the websocket's malformed messages of every reason.
async fn refusals(api: &Api) -> [u64; 3] {
    let (_, metrics) = api.get("/metrics").await;
    let metrics = metrics.as_str().expect("metrics are text");
    let websocket: u64 = ["json", "robot_id", "binary"]
        .iter()
        .map(|reason| {
            metric_value(
                metrics,
                &format!("seatrack_shore_websocket_malformed_total{{reason=\"{reason}\"}}"),
            )
        })
        .sum();
    [
        metric_value(
            metrics,
            r#"seatrack_shore_http_rejected_total{reason="bad_request"}"#,
        ),
        metric_value(
            metrics,
            r#"seatrack_shore_http_rejected_total{reason="payload_too_large"}"#,
        ),
        websocket,
    ]
}

async fn malformed(api: &Api, robot_id: &RobotId) -> BTreeMap<String, u64> {
    let (status, body) = api.get(&format!("/api/v1/robots/{robot_id}")).await;
    assert_eq!(status, reqwest::StatusCode::OK, "{body}");
    serde_json::from_value(body["malformed"].clone()).expect("a malformed map")
}

/// Waits until the shore's refusal counters of `robot_id` are `expected`; on a
/// timeout, names the case and what was counted instead.
async fn wait_malformed(
    api: &Api,
    robot_id: &RobotId,
    expected: &BTreeMap<String, u64>,
    case: &str,
) {
    wait_until(
        &format!("after {case}, the counts {expected:?}"),
        async || {
            let counted = malformed(api, robot_id).await;
            if counted == *expected {
                Ok(())
            } else {
                Err(counted)
            }
        },
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn garbage_on_every_input_is_refused_and_counted_and_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    // Insecure on purpose: plain sessions of the test's own play the noisy robots
    // (what the enrolled fleet refuses is tests/it/attacks.rs).
    let options = DemoOptions {
        robots: 1,
        record_frames_fps: 0.0,
        insecure: true,
        ..DemoOptions::new(dir.path())
    };
    let demo = within_long("the demo to start", Demo::start(options, listener))
        .await
        .unwrap();
    let edge = demo.robots[0].id.clone();
    let api = Api::login(&demo.url, &demo.operator.username, &demo.operator.password).await;

    // A second robot by the protocol, on the same fleet, that also puts garbage.
    let mut noisy = SimRobot::connect(&demo.zenoh_endpoint, "noisy-2").await;
    noisy.go_online().await;
    wait_until_long("the noisy robot online", async || {
        api.get(&format!("/api/v1/robots/{}", noisy.robot_id))
            .await
            .1["online"]
            == true
    })
    .await;

    // Zenoh: each piece of garbage followed by a valid update, which must be kept.
    let cases = zenoh_cases(&noisy.robot_id);
    let mut expected = BTreeMap::<String, u64>::new();
    for (index, case) in cases.into_iter().enumerate() {
        put(
            &noisy.session,
            noisy.robot_id.key(case.topic).to_string(),
            case.payload,
            case.attachment,
        )
        .await;
        *expected.entry(case.topic.as_str().to_owned()).or_default() += 1;
        noisy.track(index as u64 + 1, true).await;
        wait_malformed(&api, &noisy.robot_id, &expected, case.what).await;
        eprintln!("refused and counted: {}", case.what);
    }
    let valid = expected.values().sum::<u64>();
    // A key of no topic, and one naming no valid robot.
    put(
        &noisy.session,
        "seatrack/noisy-2/video".into(),
        b"x".to_vec(),
        None,
    )
    .await;
    expected.insert("unknown".into(), 1);
    put(
        &noisy.session,
        "seatrack/bad.robot/tracks".into(),
        b"x".to_vec(),
        None,
    )
    .await;
    noisy.track(valid + 1, true).await;
    wait_malformed(
        &api,
        &noisy.robot_id,
        &expected,
        "keys of no topic and no robot",
    )
    .await;

    // Journal replies: a robot whose journal answers garbage, then another robot's
    // page, then a page whose entry's sequence number is past the fleet log's 63 bits
    // (once an overflow in the cursor arithmetic that ended the backfill task).
    let liar = within(
        "a session",
        open_session(ZenohSettings::loopback(
            vec![],
            vec![demo.zenoh_endpoint.clone()],
        )),
    )
    .await;
    let liar_id = RobotId::new("liar-3").unwrap();
    let replies = Arc::new(Mutex::new(vec![
        b"{\"schema\":1, \"robot_id\": 5}".to_vec(),
        wire::encode(&wire::JournalPage {
            robot_id: RobotId::new("someone-else").unwrap(),
            first_available_seq: 1,
            dropped: 0,
            next_since: None,
            entries: vec![],
        }),
        wire::encode(&wire::JournalPage {
            robot_id: liar_id.clone(),
            first_available_seq: 1,
            dropped: 0,
            next_since: None,
            entries: vec![wire::JournalEntry {
                seq: u64::MAX,
                recorded_at_us: now_us(),
                record: wire::JournalRecord::Track(track_update(&liar_id, 1, &[])),
            }],
        }),
    ]));
    let runtime = tokio::runtime::Handle::current();
    let answers = replies.clone();
    let _queryable = within(
        "the liar's journal",
        liar.declare_queryable(liar_id.key(Topic::Journal).to_string())
            .callback(move |query| {
                let payload = answers.lock().unwrap().first().cloned().unwrap_or_default();
                runtime.spawn(async move {
                    let _ = query.reply(query.key_expr().clone(), payload).await;
                });
            }),
    )
    .await
    .unwrap();
    let mut liar_expected = BTreeMap::new();
    for count in 1..=3u64 {
        // Each appearance makes the shore backfill, and so read one bad reply.
        let token = within(
            "the liar's token",
            liar.liveliness()
                .declare_token(liar_id.key(Topic::Alive).to_string()),
        )
        .await
        .unwrap();
        liar_expected.insert("journal".to_owned(), count);
        wait_until_long("the bad journal reply counted", async || {
            api.get(&format!("/api/v1/robots/{liar_id}")).await.1["malformed"]
                == json!(liar_expected)
        })
        .await;
        within("the token to go", token.undeclare()).await.unwrap();
        replies.lock().unwrap().remove(0);
    }

    // Commands: garbage on the real edge's command key is dropped by the edge; it
    // still answers the next real command.
    for garbage in [
        b"not json".to_vec(),
        br#"{"schema":1}"#.to_vec(),
        vec![b'{'; wire::MAX_JSON_BYTES + 1],
    ] {
        put(
            &noisy.session,
            edge.key(Topic::Cmd).to_string(),
            garbage,
            None,
        )
        .await;
    }
    api.accepted(
        &edge,
        json!({"type": "set_stream", "change": {"max_fps": 5.0}}),
    )
    .await;

    // HTTP: each bad body is refused with a JSON error (and counted), and the next
    // good one is served.
    let refused_before = refusals(&api).await;
    let commands = format!("/api/v1/robots/{edge}/commands");
    let big = format!("{{\"type\":\"stop\",\"pad\":\"{}\"}}", "x".repeat(3 << 20));
    let http_cases: [(&str, &str, String, u16, &str); 5] = [
        (
            "not JSON",
            commands.as_str(),
            "{not json".into(),
            400,
            "bad_request",
        ),
        (
            "an unknown action",
            commands.as_str(),
            r#"{"type":"teleport"}"#.into(),
            400,
            "bad_request",
        ),
        (
            "a region outside the image",
            commands.as_str(),
            r#"{"type":"select_region","bbox_norm":{"x":0.5,"y":0.5,"width":5,"height":1}}"#.into(),
            400,
            "bad_request",
        ),
        (
            "an oversized body",
            commands.as_str(),
            big,
            413,
            "payload_too_large",
        ),
        (
            "a login of the wrong shape",
            "/api/v1/auth/login",
            r#"{"username":1}"#.into(),
            400,
            "bad_request",
        ),
    ];
    for (what, path, body, status, code) in http_cases {
        // Each on a connection of its own: the shore answers an oversized body and
        // closes that connection, which a pooled client could try to reuse.
        let (got, reply) = api
            .fresh()
            .send(reqwest::Method::POST, path, Some(body))
            .await;
        assert_eq!(
            (got.as_u16(), reply["error"]["code"].as_str()),
            (status, Some(code)),
            "{what}: {reply}"
        );
    }
    api.accepted(
        &edge,
        json!({"type": "set_stream", "change": {"max_fps": 10.0}}),
    )
    .await;
    let refused = refusals(&api).await;
    let counted = |i: usize| refused[i] - refused_before[i];
    assert_eq!(
        [counted(0), counted(1), counted(2)],
        [4, 1, 0],
        "http_rejected_total{{bad_request, payload_too_large}} moved by the bad bodies, \
         websocket_malformed_total not yet"
    );

    // Websocket: a message over the 64 KiB cap closes its connection (counted)...
    let mut oversized = Ws::connect(&api).await;
    oversized.send_refused("x".repeat(1 << 20)).await;
    oversized.expect_closed().await;
    // ...and each other bad message gets an error reply on a connection that stays open.
    let mut ws = Ws::connect(&api).await;
    for bad in [
        "not json".to_owned(),
        r#"{"type":"teleport"}"#.to_owned(),
        r#"{"type":"subscribe","robots":["bad$"]}"#.to_owned(),
    ] {
        ws.send(bad).await;
        assert_eq!(ws.next_json_of("error").await["type"], "error");
    }
    ws.send_binary(b"\x00\x01garbage".to_vec()).await;
    ws.next_json_of("error").await;
    ws.send(json!({"type": "ping"}).to_string()).await;
    ws.next_json_of("pong").await;
    ws.subscribe(&[edge.as_str()], false).await;
    ws.next_track(&edge).await;
    ws.close().await;

    // /metrics shows the same counts.
    let (_, metrics) = api.get("/metrics").await;
    let metrics = metrics.as_str().expect("metrics are text");
    for (series, count) in [
        (
            r#"seatrack_shore_websocket_malformed_total{reason="json"}"#,
            2,
        ),
        (
            r#"seatrack_shore_websocket_malformed_total{reason="too_large"}"#,
            1,
        ),
        (
            r#"seatrack_shore_websocket_malformed_total{reason="robot_id"}"#,
            1,
        ),
        (
            r#"seatrack_shore_websocket_malformed_total{reason="binary"}"#,
            1,
        ),
    ] {
        assert_eq!(metric_value(metrics, series), count, "{series}");
    }
    for (topic, count) in &expected {
        let line = format!(
            "seatrack_shore_malformed_payloads_total{{robot_id=\"noisy-2\",topic=\"{topic}\"}} {count}"
        );
        assert!(metrics.contains(&line), "{line} in\n{metrics}");
    }
    assert!(
        metrics
            .contains(r#"seatrack_shore_malformed_payloads_total{robot_id="?",topic="unknown"} 1"#),
        "{metrics}"
    );
    assert!(
        metrics.contains(
            r#"seatrack_shore_malformed_payloads_total{robot_id="liar-3",topic="journal"} 3"#
        ),
        "{metrics}"
    );

    // Nothing valid was lost: every interleaved update of the noisy robot is stored,
    // and the real edge's log has no gap.
    // The fleet log's writer batches, so the last update may still be on its way.
    let stored = async || -> Vec<u64> {
        let (_, log) = api
            .get(&format!(
                "/api/v1/robots/{}/tracks?limit=1000",
                noisy.robot_id
            ))
            .await;
        log["updates"]
            .as_array()
            .unwrap()
            .iter()
            .map(|u| u["seq"].as_u64().unwrap())
            .collect()
    };
    let want: Vec<u64> = (1..=valid + 1).collect();
    wait_until("every valid update of the noisy robot stored", async || {
        stored().await.len() >= want.len()
    })
    .await;
    assert_eq!(stored().await, want);
    let edge_journal = dir.path().join("journal").join(edge.as_str());
    within_long("the demo to stop", demo.stop())
        .await
        .expect("nothing failed under garbage");
    let journal = journal_track_seqs(&edge_journal, &edge);
    let store = within("reopen the fleet log", Store::open_sqlite_in(dir.path()))
        .await
        .unwrap();
    let stored = store.track_seqs(&edge).await.unwrap();
    assert!(!stored.is_empty());
    let last = *stored.last().unwrap();
    let journaled: Vec<u64> = journal.into_iter().filter(|&seq| seq <= last).collect();
    assert_eq!(
        stored, journaled,
        "the edge's log has every journaled update up to the last stored, once each"
    );
}
