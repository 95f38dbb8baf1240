//! The shore's REST API through `tower::ServiceExt::oneshot` (no socket): every
//! route, auth failures and bad input, with a real Zenoh robot peer behind it.

use std::collections::BTreeSet;
use std::time::Duration;

use axum::http::{StatusCode, header};
use http_body_util::BodyExt;
use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::wire::{self, Command, CommandAction};
use seatrack_shore::ShoreOptions;
use seatrack_shore::store::Store;
use seatrack_tests::{wait_until, within};
use serde_json::{Value, json};
use tower::ServiceExt;

use crate::shore_support::{PASSWORD, TestShore, jpeg, test_options};

const LOGIN: &str = "/api/v1/auth/login";
const LOGOUT: &str = "/api/v1/auth/logout";
const ME: &str = "/api/v1/auth/me";
const USERS: &str = "/api/v1/users";
const COMMANDS: &str = "/api/v1/robots/sphere-01/commands";

/// What a request carries.
enum Body {
    Empty,
    Json(Value),
    /// Bytes as given, with their content type.
    Raw(String, &'static str),
}

/// One request and the status it must get. A refusal (4xx, 5xx) must also carry
/// the JSON error body with the status's code: every error leaves through
/// `ApiError`.
struct Case<'a> {
    method: &'static str,
    uri: String,
    token: Option<&'a str>,
    body: Body,
    status: StatusCode,
}

fn get<'a>(uri: impl Into<String>, token: Option<&'a str>) -> Case<'a> {
    Case {
        method: "GET",
        uri: uri.into(),
        token,
        body: Body::Empty,
        status: StatusCode::OK,
    }
}

fn post<'a>(uri: impl Into<String>, token: Option<&'a str>, json: Value) -> Case<'a> {
    Case {
        method: "POST",
        body: Body::Json(json),
        ..get(uri, token)
    }
}

fn post_raw<'a>(
    uri: impl Into<String>,
    token: Option<&'a str>,
    bytes: impl Into<String>,
    content_type: &'static str,
) -> Case<'a> {
    Case {
        method: "POST",
        body: Body::Raw(bytes.into(), content_type),
        ..get(uri, token)
    }
}

impl Case<'_> {
    fn is(self, status: StatusCode) -> Self {
        Case { status, ..self }
    }
}

/// The error code `ApiError` sends with `status`.
fn error_code(status: StatusCode) -> &'static str {
    match status {
        StatusCode::BAD_REQUEST => "bad_request",
        StatusCode::UNAUTHORIZED => "unauthorized",
        StatusCode::FORBIDDEN => "forbidden",
        StatusCode::NOT_FOUND => "not_found",
        StatusCode::CONFLICT => "conflict",
        StatusCode::PAYLOAD_TOO_LARGE => "payload_too_large",
        StatusCode::UNSUPPORTED_MEDIA_TYPE => "unsupported_media_type",
        StatusCode::TOO_MANY_REQUESTS => "too_many_requests",
        StatusCode::GATEWAY_TIMEOUT => "ack_timeout",
        StatusCode::SERVICE_UNAVAILABLE => "unavailable",
        other => panic!("no error code for {other}"),
    }
}

/// What came back.
struct Answer {
    headers: axum::http::HeaderMap,
    bytes: bytes::Bytes,
    /// The body as JSON, or as a JSON string when it is not JSON.
    body: Value,
}

/// Sends `cases` in order, checks each status (and a refusal's error code), and
/// returns the answers.
async fn check(shore: &TestShore, cases: Vec<Case<'_>>) -> Vec<Answer> {
    let mut answers = Vec::new();
    for case in cases {
        let (body, content_type) = match case.body {
            Body::Empty => (None, ""),
            Body::Json(json) => (Some(json.to_string()), "application/json"),
            Body::Raw(bytes, content_type) => (Some(bytes), content_type),
        };
        let what = format!("{} {}", case.method, case.uri);
        let (status, headers, bytes) = shore
            .raw(case.method, &case.uri, case.token, body, content_type)
            .await;
        let body = serde_json::from_slice(&bytes)
            .unwrap_or_else(|_| Value::String(String::from_utf8_lossy(&bytes).into_owned()));
        assert_eq!(status, case.status, "{what}: {body}");
        if status.is_client_error() || status.is_server_error() {
            assert_eq!(
                body["error"]["code"],
                error_code(status),
                "{what}: the error body"
            );
        }
        answers.push(Answer {
            headers,
            bytes,
            body,
        });
    }
    answers
}

/// [`check`] of one case, its body.
async fn check_one(shore: &TestShore, case: Case<'_>) -> Value {
    check(shore, vec![case]).await.remove(0).body
}

#[tokio::test(flavor = "multi_thread")]
async fn health_metrics_and_unknown_routes() {
    let shore = TestShore::start().await;
    let answers = check(
        &shore,
        vec![
            get("/healthz", None),
            get("/metrics", None),
            get("/api/v1/nope", None).is(StatusCode::NOT_FOUND),
            // No web dir configured: other paths are JSON 404s too.
            get("/index.html", None).is(StatusCode::NOT_FOUND),
        ],
    )
    .await;
    let (health, metrics) = (&answers[0].body, &answers[1]);
    assert_eq!(
        (health["status"].as_str(), health["database"].as_str()),
        (Some("ok"), Some("sqlite"))
    );
    assert!(
        metrics.headers[header::CONTENT_TYPE]
            .to_str()
            .unwrap()
            .starts_with("application/openmetrics-text")
    );
    let text = String::from_utf8(metrics.bytes.to_vec()).unwrap();
    assert!(text.contains("seatrack_shore_websocket_clients"), "{text}");
    // Both counted as refused (the fallbacks go through the same error type).
    assert_eq!(
        shore
            .metric(r#"seatrack_shore_http_rejected_total{reason="not_found"}"#)
            .await,
        2
    );
}

/// Every route the router serves, as OpenAPI paths with methods.
const ROUTES: &[(&str, &str)] = &[
    ("get", "/healthz"),
    ("get", "/metrics"),
    ("get", "/api/v1/openapi.json"),
    ("post", "/api/v1/auth/login"),
    ("post", "/api/v1/auth/logout"),
    ("get", "/api/v1/auth/me"),
    ("get", "/api/v1/users"),
    ("post", "/api/v1/users"),
    ("put", "/api/v1/users/{username}/password"),
    ("get", "/api/v1/robots"),
    ("get", "/api/v1/robots/{robot_id}"),
    ("get", "/api/v1/robots/{robot_id}/missions"),
    ("get", "/api/v1/robots/{robot_id}/tracks"),
    ("get", "/api/v1/robots/{robot_id}/tracks/export"),
    ("get", "/api/v1/robots/{robot_id}/frame"),
    ("get", "/api/v1/robots/{robot_id}/mjpeg"),
    ("get", "/api/v1/robots/{robot_id}/frames"),
    ("get", "/api/v1/robots/{robot_id}/frames/{captured_at_us}"),
    ("post", "/api/v1/robots/{robot_id}/commands"),
    ("get", "/api/v1/commands"),
    ("get", "/api/v1/events"),
    ("get", "/api/v1/ws"),
];

fn check_refs(value: &Value, document: &Value) {
    match value {
        Value::Object(map) => {
            if let Some(Value::String(reference)) = map.get("$ref") {
                let name = reference
                    .strip_prefix("#/components/schemas/")
                    .expect("local schema ref");
                assert!(
                    document["components"]["schemas"].get(name).is_some(),
                    "dangling $ref {reference}"
                );
            }
            map.values().for_each(|v| check_refs(v, document));
        }
        Value::Array(items) => items.iter().for_each(|v| check_refs(v, document)),
        _ => {}
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn openapi_document_lists_every_route_and_resolves() {
    let shore = TestShore::start().await;
    let document = check_one(&shore, get("/api/v1/openapi.json", None)).await;
    assert!(
        document["openapi"].as_str().unwrap().starts_with("3."),
        "{document}"
    );
    assert_eq!(document["info"]["title"], "seatrack shore API");
    let mut documented = BTreeSet::new();
    for (path, item) in document["paths"].as_object().unwrap() {
        for method in item.as_object().unwrap().keys() {
            let operation = &item[method];
            assert!(
                operation["responses"]
                    .as_object()
                    .is_some_and(|r| !r.is_empty()),
                "{method} {path} has responses"
            );
            documented.insert((method.clone(), path.clone()));
        }
    }
    let expected: BTreeSet<(String, String)> = ROUTES
        .iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    assert_eq!(
        documented, expected,
        "the OpenAPI document and the route table differ"
    );
    check_refs(&document, &document);
    // Protected operations name their security schemes.
    assert!(document["components"]["securitySchemes"]["bearer"].is_object());
    assert!(document["paths"]["/api/v1/robots"]["get"]["security"].is_array());
}

#[tokio::test(flavor = "multi_thread")]
async fn login_sessions_cookies_and_auth_failures() {
    let shore = TestShore::start().await;
    // Bad credentials and bad bodies.
    let oversized = format!(
        r#"{{"username":"olga","password":"{}"}}"#,
        "x".repeat(3 << 20)
    );
    let answers = check(
        &shore,
        vec![
            post(
                LOGIN,
                None,
                json!({"username": "olga", "password": "wrong-password"}),
            )
            .is(StatusCode::UNAUTHORIZED),
            post(
                LOGIN,
                None,
                json!({"username": "nobody", "password": PASSWORD}),
            )
            .is(StatusCode::UNAUTHORIZED),
            post_raw(LOGIN, None, "{not json", "application/json").is(StatusCode::BAD_REQUEST),
            post(LOGIN, None, json!({"username": "olga"})).is(StatusCode::BAD_REQUEST),
            // Unknown fields are refused.
            post(
                LOGIN,
                None,
                json!({"username": "olga", "password": PASSWORD, "x": 1}),
            )
            .is(StatusCode::BAD_REQUEST),
            post_raw(LOGIN, None, "{}", "text/plain").is(StatusCode::UNSUPPORTED_MEDIA_TYPE),
            post_raw(LOGIN, None, oversized, "application/json").is(StatusCode::PAYLOAD_TOO_LARGE),
        ],
    )
    .await;
    let missing_password = &answers[3].body;
    assert!(
        missing_password["error"]["message"]
            .as_str()
            .unwrap()
            .contains("password"),
        "{missing_password}"
    );
    // Each refusal is counted by its code; the good login after them is not.
    shore.token("olga").await;
    for (reason, count) in [
        ("unauthorized", 2),
        ("bad_request", 3),
        ("unsupported_media_type", 1),
        ("payload_too_large", 1),
    ] {
        assert_eq!(
            shore
                .metric(&format!(
                    "seatrack_shore_http_rejected_total{{reason=\"{reason}\"}}"
                ))
                .await,
            count,
            "{reason}"
        );
    }

    // Without or with a bogus token.
    check(
        &shore,
        vec![
            get(ME, None).is(StatusCode::UNAUTHORIZED),
            get(ME, Some("deadbeef")).is(StatusCode::UNAUTHORIZED),
        ],
    )
    .await;

    // A bearer token.
    let token = shore.token("olga").await;
    let me = check_one(&shore, get(ME, Some(&token))).await;
    assert_eq!(
        (
            me["username"].as_str(),
            me["role"].as_str(),
            me["can_command"].as_bool()
        ),
        (Some("olga"), Some("operator"), Some(true))
    );

    // The browser's cookie.
    let request = axum::http::Request::post("/api/v1/auth/login")
        .header(header::CONTENT_TYPE, "application/json")
        .body(axum::body::Body::from(
            json!({"username": "vic", "password": PASSWORD}).to_string(),
        ))
        .unwrap();
    let response = shore.app.clone().oneshot(request).await.unwrap();
    let cookie = response.headers()[header::SET_COOKIE]
        .to_str()
        .unwrap()
        .to_owned();
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"),
        "{cookie}"
    );
    let pair = cookie.split(';').next().unwrap().to_owned();
    let request = axum::http::Request::get("/api/v1/auth/me")
        .header(header::COOKIE, pair)
        .body(axum::body::Body::empty())
        .unwrap();
    let response = shore.app.clone().oneshot(request).await.unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    let body = response.into_body().collect().await.unwrap().to_bytes();
    assert_eq!(
        serde_json::from_slice::<Value>(&body).unwrap()["role"],
        "viewer"
    );

    // Logout ends the session.
    let logout = |token| Case {
        method: "POST",
        ..get(LOGOUT, token)
    };
    check(
        &shore,
        vec![
            logout(Some(&token)).is(StatusCode::NO_CONTENT),
            get(ME, Some(&token)).is(StatusCode::UNAUTHORIZED),
            logout(None).is(StatusCode::UNAUTHORIZED),
        ],
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn only_admins_manage_accounts() {
    let shore = TestShore::start().await;
    let admin = shore.token("admin").await;
    let operator = shore.token("olga").await;
    let new_user = json!({"username": "nina", "password": "long-enough-pw", "role": "viewer"});
    let mut cases = vec![
        get(USERS, Some(&admin)),
        get(USERS, Some(&operator)).is(StatusCode::FORBIDDEN),
        get(USERS, None).is(StatusCode::UNAUTHORIZED),
        post(USERS, Some(&operator), new_user.clone()).is(StatusCode::FORBIDDEN),
        post(USERS, Some(&admin), new_user.clone()).is(StatusCode::CREATED),
        post(USERS, Some(&admin), new_user).is(StatusCode::CONFLICT),
    ];
    for bad in [
        json!({"username": "x", "password": "short", "role": "viewer"}),
        json!({"username": "x", "password": "long-enough-pw", "role": "root"}),
        json!({"username": "bad name", "password": "long-enough-pw", "role": "viewer"}),
        json!({"username": "x", "role": "viewer"}),
    ] {
        cases.push(post(USERS, Some(&admin), bad).is(StatusCode::BAD_REQUEST));
    }
    let answers = check(&shore, cases).await;
    let names: Vec<&str> = answers[0]
        .body
        .as_array()
        .unwrap()
        .iter()
        .map(|u| u["username"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["admin", "olga", "vic"]);
    let created = &answers[4].body;
    assert_eq!(
        (created["role"].as_str(), created["can_command"].as_bool()),
        (Some("viewer"), Some(false))
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn robots_tracks_exports_and_frames() {
    let shore = TestShore::start().await;
    let token = shore.token("vic").await;
    let robots = check_one(&shore, get("/api/v1/robots", Some(&token))).await;
    assert_eq!(robots.as_array().map(Vec::len), Some(0));

    let mut robot = shore.robot("sphere-01").await;
    robot.ready(&shore).await;
    let robot_id = robot.robot_id.clone();
    for seq in 1..=5 {
        robot.track(seq, true).await;
    }
    let id = robot_id.clone();
    shore
        .wait_for("five track updates", move |s| {
            s.state
                .fleet
                .snapshot(&id)
                .and_then(|r| r.tracks)
                .is_some_and(|t| t.seq == 5)
        })
        .await;
    let store = shore.store.clone();
    let id = robot_id.clone();
    wait_until("rows written", async || {
        store.track_seqs(&id).await.unwrap().len() >= 5
    })
    .await;

    let answers = check(
        &shore,
        vec![
            get("/api/v1/robots", Some(&token)),
            get("/api/v1/robots/sphere-01", Some(&token)),
            get("/api/v1/robots/ghost", Some(&token)).is(StatusCode::NOT_FOUND),
            get("/api/v1/robots/bad$id", Some(&token)).is(StatusCode::BAD_REQUEST),
            get("/api/v1/robots", None).is(StatusCode::UNAUTHORIZED),
            get("/api/v1/robots/sphere-01/missions", Some(&token)),
            get("/api/v1/robots/sphere-01/missions?limit=1", Some(&token)),
            get("/api/v1/robots/sphere-01/missions?limit=0", Some(&token))
                .is(StatusCode::BAD_REQUEST),
        ],
    )
    .await;
    let robots = &answers[0].body;
    assert_eq!(robots[0]["robot_id"], "sphere-01");
    assert_eq!(robots[0]["online"], true);
    assert_eq!(robots[0]["tracks"]["seq"], 5);
    assert!(answers[1].body["mission_id"].is_string());
    let missions = &answers[5].body;
    assert_eq!(missions.as_array().map(Vec::len), Some(1));
    assert!(missions[0]["ended_at_us"].is_null());
    assert_eq!(answers[6].body, answers[5].body);

    // History by time range, paged.
    let from = crate::shore_support::track_update(&robot_id, 2, &[]).captured_at_us;
    let answers = check(
        &shore,
        vec![
            get(
                format!("/api/v1/robots/sphere-01/tracks?from_us={from}&limit=2"),
                Some(&token),
            ),
            get("/api/v1/robots/sphere-01/tracks?after_seq=3", Some(&token)),
        ],
    )
    .await;
    let (page, rest) = (&answers[0].body, &answers[1].body);
    let seqs: Vec<u64> = page["updates"]
        .as_array()
        .unwrap()
        .iter()
        .map(|u| u["seq"].as_u64().unwrap())
        .collect();
    assert_eq!(seqs, [2, 3]);
    assert_eq!(page["next_after_seq"], 3);
    assert_eq!(rest["updates"].as_array().unwrap().len(), 2);
    assert!(rest["next_after_seq"].is_null());
    const BAD_REQUESTS: &str = r#"seatrack_shore_http_rejected_total{reason="bad_request"}"#;
    let refused_before = shore.metric(BAD_REQUESTS).await;
    let bad_queries = [
        "limit=0",
        "limit=100000",
        "from_us=10&to_us=5",
        "from_us=abc",
        "colour=red",
    ];
    let cases = bad_queries
        .iter()
        .map(|bad| {
            get(
                format!("/api/v1/robots/sphere-01/tracks?{bad}"),
                Some(&token),
            )
            .is(StatusCode::BAD_REQUEST)
        })
        .collect();
    check(&shore, cases).await;
    assert_eq!(
        shore.metric(BAD_REQUESTS).await - refused_before,
        5,
        "each bad query string is counted once"
    );

    // Exports.
    let export = |format: &str| {
        get(
            format!("/api/v1/robots/sphere-01/tracks/export{format}"),
            Some(&token),
        )
    };
    let answers = check(
        &shore,
        vec![
            export("?format=csv"),
            export("?format=jsonl"),
            export("?format=xml").is(StatusCode::BAD_REQUEST),
            export("").is(StatusCode::BAD_REQUEST),
        ],
    )
    .await;
    let (csv, jsonl) = (&answers[0], &answers[1]);
    assert!(
        csv.headers[header::CONTENT_TYPE]
            .to_str()
            .unwrap()
            .starts_with("text/csv")
    );
    let csv_text = String::from_utf8(csv.bytes.to_vec()).unwrap();
    let lines: Vec<&str> = csv_text.lines().collect();
    assert_eq!(lines[0], seatrack_shore::api::robots::CSV_HEADER.trim_end());
    assert_eq!(lines.len(), 1 + 5 * 2, "a line per track (two per update)");
    assert!(lines[1].starts_with("sphere-01,1,1,"), "{}", lines[1]);
    assert_eq!(lines[1].split(',').count(), lines[0].split(',').count());
    let updates: Vec<wire::TrackUpdate> = String::from_utf8(jsonl.bytes.to_vec())
        .unwrap()
        .lines()
        .map(|l| wire::decode(l.as_bytes()).unwrap())
        .collect();
    assert_eq!(
        updates.iter().map(|u| u.seq).collect::<Vec<_>>(),
        [1, 2, 3, 4, 5]
    );

    // Frames: none yet, then the latest as image/jpeg.
    check_one(
        &shore,
        get("/api/v1/robots/sphere-01/frame", Some(&token)).is(StatusCode::NOT_FOUND),
    )
    .await;
    robot.put_frame(7, jpeg(7)).await;
    let id = robot_id.clone();
    shore
        .wait_for("a frame", move |s| {
            s.state.fleet.latest_frame(&id).is_some()
        })
        .await;
    let frame = check(
        &shore,
        vec![get("/api/v1/robots/sphere-01/frame", Some(&token))],
    )
    .await
    .remove(0);
    assert_eq!(frame.headers[header::CONTENT_TYPE], "image/jpeg");
    assert_eq!(frame.headers["x-frame-seq"], "7");
    assert_eq!(frame.bytes.to_vec(), jpeg(7));

    // MJPEG: the first part carries the latest frame.
    let request = axum::http::Request::get("/api/v1/robots/sphere-01/mjpeg")
        .header(header::AUTHORIZATION, format!("Bearer {token}"))
        .body(axum::body::Body::empty())
        .unwrap();
    let response = within("mjpeg", shore.app.clone().oneshot(request))
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    assert!(
        response.headers()[header::CONTENT_TYPE]
            .to_str()
            .unwrap()
            .starts_with("multipart/x-mixed-replace; boundary=")
    );
    let mut body = response.into_body();
    let part = within("first mjpeg part", body.frame())
        .await
        .unwrap()
        .unwrap()
        .into_data()
        .unwrap();
    let needle = jpeg(7);
    assert!(
        part.windows(needle.len()).any(|w| w == needle.as_slice()),
        "the part holds the JPEG"
    );
    assert!(part.starts_with(b"--seatrackframe\r\nContent-Type: image/jpeg\r\n"));
    let answers = check(
        &shore,
        vec![
            get("/api/v1/robots/ghost/mjpeg", Some(&token)).is(StatusCode::NOT_FOUND),
            // Recording is off by default: no recorded frames.
            get("/api/v1/robots/sphere-01/frames", Some(&token)),
            get("/api/v1/robots/sphere-01/frames/123", Some(&token)).is(StatusCode::NOT_FOUND),
            get("/api/v1/robots/sphere-01/frames/notanumber", Some(&token))
                .is(StatusCode::BAD_REQUEST),
        ],
    )
    .await;
    assert_eq!(answers[1].body.as_array().map(Vec::len), Some(0));
}

#[tokio::test(flavor = "multi_thread")]
async fn recorded_frames_are_capped_and_replayable() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open_sqlite_in(dir.path()).await.unwrap();
    let mut options = test_options(dir.path());
    options.ingest.record_frames_every = Some(Duration::from_micros(1));
    options.ingest.record_frames_max_bytes = 2 * jpeg(0).len() as u64;
    let shore = TestShore::start_with(store, dir, Some(options)).await;
    let token = shore.token("vic").await;
    let mut robot = shore.robot("rec-1").await;
    robot.ready(&shore).await;
    for frame_seq in 1..=4u8 {
        robot.put_frame(u64::from(frame_seq), jpeg(frame_seq)).await;
        let id = robot.robot_id.clone();
        shore
            .wait_for("the frame", move |s| {
                s.state
                    .fleet
                    .latest_frame(&id)
                    .is_some_and(|f| f.meta.frame_seq == u64::from(frame_seq))
            })
            .await;
    }
    let store = shore.store.clone();
    let id = robot.robot_id.clone();
    // Caught up: the last frame recorded and the cap enforced after it (the
    // recorder deletes the oldest once the newest is indexed).
    wait_until("recording catches up", async || {
        let frames = store.frames(&id, Default::default(), 10).await.unwrap();
        frames.last().is_some_and(|f| f.frame_seq == 4) && frames.len() <= 2
    })
    .await;
    let frames = check_one(&shore, get("/api/v1/robots/rec-1/frames", Some(&token))).await;
    let frames = frames.as_array().unwrap();
    assert_eq!(frames.len(), 2, "the cap keeps the newest two: {frames:?}");
    assert_eq!(frames[1]["frame_seq"], 4);
    let url = frames[1]["url"].as_str().unwrap();
    let recorded = check(&shore, vec![get(url, Some(&token))]).await.remove(0);
    assert_eq!(recorded.headers[header::CONTENT_TYPE], "image/jpeg");
    assert_eq!(recorded.bytes.to_vec(), jpeg(4));
}

/// The recording cap counts what is stored: a robot repeating one frame's metadata
/// (its file is kept, the repeats add nothing), and frames retention deleted behind
/// the recorder's back, never make it delete another robot's frames under the cap.
#[tokio::test(flavor = "multi_thread")]
async fn the_recording_cap_counts_only_what_is_stored() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open_sqlite_in(dir.path()).await.unwrap();
    let mut options = test_options(dir.path());
    options.ingest.record_frames_every = Some(Duration::from_micros(1));
    let unit = jpeg(0).len() as u64;
    options.ingest.record_frames_max_bytes = 3 * unit;
    let shore = TestShore::start_with(store, dir, Some(options)).await;
    let store = shore.store.clone();
    let mut witness = shore.robot("rec-a").await;
    witness.ready(&shore).await;
    let mut repeater = shore.robot("rec-b").await;
    repeater.ready(&shore).await;
    let recorded = async |robot: &RobotId| {
        let frames = store.frames(robot, Default::default(), 100).await.unwrap();
        frames.iter().map(|f| f.frame_seq).collect::<Vec<_>>()
    };
    // Frames are recorded in the order they arrive, one task: once a later frame
    // of the robot is recorded, everything it sent before has been handled.
    let put_and_wait = async |robot: &crate::shore_support::SimRobot,
                              frame_seq: u64,
                              captured_at_us: i64,
                              marker: u8| {
        robot
            .put_frame_at(frame_seq, captured_at_us, jpeg(marker))
            .await;
        let id = robot.robot_id.clone();
        wait_until("the frame recorded", async || {
            recorded(&id).await.contains(&(frame_seq as i64))
        })
        .await;
    };

    // 1. Retention deletes frames without telling the recorder.
    for frame_seq in 1..=3 {
        put_and_wait(&witness, frame_seq, 1_000 + frame_seq as i64, 1).await;
    }
    let (_, purged) = store
        .purge_before(seatrack_common::time::now_us() + 1)
        .await
        .unwrap();
    assert_eq!(purged.len(), 3);
    put_and_wait(&witness, 4, 2_000, 4).await;

    // 2. One frame's metadata sent over and over, then a new frame.
    for marker in 5..=9 {
        repeater.put_frame_at(1, 3_000, jpeg(marker)).await;
    }
    put_and_wait(&repeater, 2, 3_001, 10).await;

    // 3 units stored (witness 4, repeater 1 and 2): at the cap, not over it.
    assert_eq!(recorded(&witness.robot_id).await, vec![4]);
    assert_eq!(recorded(&repeater.robot_id).await, vec![1, 2]);
    assert_eq!(store.frames_bytes().await.unwrap(), 3 * unit);
    // The first of the repeated frames is the one kept.
    let first = store
        .frames(&repeater.robot_id, Default::default(), 1)
        .await
        .unwrap()
        .remove(0);
    let file = std::fs::read(shore.running().state.frames_dir.join(&first.path)).unwrap();
    assert_eq!(file, jpeg(5));
}

type Wiretap =
    zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;
const PROBE_KEY: &str = "seatrack/probe/cmd";

/// Waits until `wiretap`'s subscription has reached the shore: probes from the
/// shore's session arrive.
async fn wait_for_wiretap(shore: &TestShore, wiretap: &Wiretap) {
    wait_until("the wiretap subscription", async || {
        shore.session.put(PROBE_KEY, "probe").await.unwrap();
        matches!(
            tokio::time::timeout(Duration::from_millis(50), wiretap.recv_async()).await,
            Ok(Ok(_))
        )
    })
    .await;
}

/// The next command any peer published (probes skipped), under the step timeout.
async fn next_command(wiretap: &Wiretap) -> Command {
    loop {
        let sample = within("a command on the wire", wiretap.recv_async())
            .await
            .unwrap();
        if sample.key_expr().as_str() != PROBE_KEY {
            return wire::decode(&sample.payload().to_bytes()).unwrap();
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn commands_reach_the_robot_and_are_audited() {
    let shore = TestShore::start().await;
    let operator = shore.token("olga").await;
    let viewer = shore.token("vic").await;
    let mut robot = shore.robot("sphere-01").await;
    robot.ready(&shore).await;
    // A real Zenoh subscriber watching every robot's command key.
    let wiretap = robot
        .session
        .declare_subscriber(Topic::Cmd.all_robots())
        .await
        .unwrap();
    wait_for_wiretap(&shore, &wiretap).await;

    // A viewer cannot command: 403, and nothing reaches the wire. The operator's
    // command after it is the first thing the wiretap sees.
    let answers = check(
        &shore,
        vec![
            post(COMMANDS, Some(&viewer), json!({"type": "stop"})).is(StatusCode::FORBIDDEN),
            post(
                COMMANDS,
                Some(&viewer),
                json!({"type": "select_track", "track_id": 1}),
            )
            .is(StatusCode::FORBIDDEN),
            post(
                COMMANDS,
                Some(&operator),
                json!({"type": "select_track", "track_id": 3}),
            ),
        ],
    )
    .await;
    let result = &answers[2].body;
    assert_eq!(result["outcome"], "accepted");
    let first = next_command(&wiretap).await;
    assert_eq!(
        (first.issued_by.as_str(), &first.action),
        ("olga", &CommandAction::SelectTrack { track_id: 3 })
    );
    assert_eq!(first.command_id, result["command_id"].as_str().unwrap());

    // Every action kind, accepted; a rejected ack is still an answer (200).
    let actions = [
        json!({"type": "select_region", "bbox_norm": {"x": 0.25, "y": 0.25, "width": 0.25, "height": 0.25}}),
        json!({"type": "release"}),
        json!({"type": "stop"}),
        json!({"type": "resume"}),
        json!({"type": "set_mode", "mode": "water"}),
        json!({"type": "set_stream", "change": {"max_fps": 5.0, "jpeg_quality": 60, "scale": null}}),
    ];
    for action in actions {
        let result = check_one(&shore, post(COMMANDS, Some(&operator), action.clone())).await;
        assert_eq!(result["outcome"].as_str(), Some("accepted"), "{action}");
        let sent = next_command(&wiretap).await;
        assert_eq!(serde_json::to_value(&sent.action).unwrap(), action);
    }
    let result = check_one(
        &shore,
        post(
            COMMANDS,
            Some(&operator),
            json!({"type": "select_track", "track_id": 100}),
        ),
    )
    .await;
    assert_eq!(
        (result["outcome"].as_str(), result["reason"].as_str()),
        (Some("rejected"), Some("unknown_track"))
    );
    next_command(&wiretap).await;

    // Bad input: 400 before anything is sent.
    let mut cases: Vec<Case> = [
        json!({"type": "select_region", "bbox_norm": {"x": 0.9, "y": 0.9, "width": 0.5, "height": 0.5}}),
        json!({"type": "set_stream", "change": {"max_fps": 500.0, "jpeg_quality": null, "scale": null}}),
        json!({"type": "fly"}),
        json!({"track_id": 3}),
    ]
    .into_iter()
    .map(|bad| post(COMMANDS, Some(&operator), bad).is(StatusCode::BAD_REQUEST))
    .collect();
    cases.extend([
        post_raw(COMMANDS, Some(&operator), "{\"type\":", "application/json")
            .is(StatusCode::BAD_REQUEST),
        post(
            "/api/v1/robots/ghost/commands",
            Some(&operator),
            json!({"type": "stop"}),
        )
        .is(StatusCode::NOT_FOUND),
        post(COMMANDS, None, json!({"type": "stop"})).is(StatusCode::UNAUTHORIZED),
    ]);
    check(&shore, cases).await;
    // The next thing on the wire is this sentinel: none of the refused commands went out.
    check_one(
        &shore,
        post(COMMANDS, Some(&operator), json!({"type": "release"})),
    )
    .await;
    assert_eq!(next_command(&wiretap).await.action, CommandAction::Release);
    let seen = robot
        .commands
        .lock()
        .unwrap()
        .iter()
        .map(|c| c.issued_by.clone())
        .collect::<Vec<_>>();
    assert_eq!(
        seen,
        vec!["olga".to_owned(); 9],
        "the robot got exactly the operator's nine commands"
    );

    // The audit log: who, when, what, and the ack; events: the commands, the
    // viewer's refusals, the robot coming online.
    let answers = check(
        &shore,
        vec![
            get("/api/v1/commands?robot_id=sphere-01", Some(&viewer)),
            get("/api/v1/commands?limit=0", Some(&viewer)).is(StatusCode::BAD_REQUEST),
            get("/api/v1/events?robot_id=sphere-01", Some(&viewer)),
            get("/api/v1/events?robot_id=bad$", Some(&viewer)).is(StatusCode::BAD_REQUEST),
        ],
    )
    .await;
    let audit = answers[0].body.as_array().unwrap();
    assert_eq!(audit.len(), 9);
    assert!(
        audit
            .iter()
            .all(|entry| entry["issued_by"] == "olga" && entry["acked_at_us"].is_i64())
    );
    let rejected = audit
        .iter()
        .find(|entry| entry["outcome"] == "rejected")
        .unwrap();
    assert_eq!(
        (
            rejected["reason"].as_str(),
            rejected["action"]["track_id"].as_u64()
        ),
        (Some("unknown_track"), Some(100))
    );
    let kinds: BTreeSet<&str> = answers[2]
        .body
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["kind"].as_str().unwrap())
        .collect();
    assert_eq!(
        kinds,
        BTreeSet::from(["command", "command_refused", "robot_online"])
    );

    // Offline robots: 409, nothing sent.
    robot.go_offline().await;
    shore.wait_online(&robot.robot_id, false).await;
    check_one(
        &shore,
        post(COMMANDS, Some(&operator), json!({"type": "stop"})).is(StatusCode::CONFLICT),
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn unanswered_commands_time_out_and_commands_are_rate_limited() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open_sqlite_in(dir.path()).await.unwrap();
    let options = ShoreOptions {
        ack_timeout: Duration::from_millis(300),
        command_rate: 0.001,
        command_burst: 2,
        ..test_options(dir.path())
    };
    let shore = TestShore::start_with(store, dir, Some(options)).await;
    let operator = shore.token("olga").await;
    // A robot with a liveliness token but nothing answering commands.
    let silent = seatrack_tests::open_session(seatrack_common::session::ZenohSettings::loopback(
        vec![],
        vec![shore.endpoint.clone()],
    ))
    .await;
    let robot_id = RobotId::new("mute").unwrap();
    let _token = shore.go_online(&silent, &robot_id).await;

    const MUTE: &str = "/api/v1/robots/mute/commands";
    let stop = || json!({"type": "stop"});
    check_one(
        &shore,
        post(MUTE, Some(&operator), stop()).is(StatusCode::GATEWAY_TIMEOUT),
    )
    .await;
    let audit = check_one(&shore, get("/api/v1/commands", Some(&operator))).await;
    assert_eq!(audit[0]["outcome"], "timeout");

    let admin = shore.token("admin").await;
    let answers = check(
        &shore,
        vec![
            post(MUTE, Some(&operator), stop()).is(StatusCode::GATEWAY_TIMEOUT),
            post(MUTE, Some(&operator), stop()).is(StatusCode::TOO_MANY_REQUESTS),
            // Buckets are per user.
            post(MUTE, Some(&admin), stop()).is(StatusCode::GATEWAY_TIMEOUT),
        ],
    )
    .await;
    assert!(answers[1].headers.contains_key(header::RETRY_AFTER));
}

/// A viewer's commands are refused, and count against its rate like anyone's:
/// before, the refusals were never limited, and each stored a fleet event and sent
/// it to every viewer. One naming a robot the fleet does not know stores none.
#[tokio::test(flavor = "multi_thread")]
async fn a_viewers_refused_commands_are_rate_limited_too() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open_sqlite_in(dir.path()).await.unwrap();
    let options = ShoreOptions {
        command_rate: 0.001,
        command_burst: 3,
        ..test_options(dir.path())
    };
    let shore = TestShore::start_with(store, dir, Some(options)).await;
    let viewer = shore.token("vic").await;
    let robot = shore.bare_session().await;
    let robot_id = RobotId::new("watched").unwrap();
    let _token = shore.go_online(&robot, &robot_id).await;
    let stop = || json!({"type": "stop"});
    check(
        &shore,
        vec![
            post("/api/v1/robots/watched/commands", Some(&viewer), stop())
                .is(StatusCode::FORBIDDEN),
            post("/api/v1/robots/nobody-1/commands", Some(&viewer), stop())
                .is(StatusCode::FORBIDDEN),
            post("/api/v1/robots/watched/commands", Some(&viewer), stop())
                .is(StatusCode::FORBIDDEN),
            post("/api/v1/robots/watched/commands", Some(&viewer), stop())
                .is(StatusCode::TOO_MANY_REQUESTS),
            post("/api/v1/robots/nobody-2/commands", Some(&viewer), stop())
                .is(StatusCode::TOO_MANY_REQUESTS),
        ],
    )
    .await;
    let events = check_one(&shore, get("/api/v1/events", Some(&viewer))).await;
    let robots: Vec<&str> = events
        .as_array()
        .unwrap()
        .iter()
        .filter(|event| event["kind"] == "command_refused")
        .map(|event| event["robot_id"].as_str().unwrap())
        .collect();
    assert_eq!(robots, ["watched", "watched"]);
}

#[tokio::test(flavor = "multi_thread")]
async fn static_files_cors_and_the_websocket_route() {
    let dir = tempfile::tempdir().unwrap();
    let web = dir.path().join("web");
    std::fs::create_dir_all(&web).unwrap();
    std::fs::write(web.join("index.html"), "<h1>seatrack</h1>").unwrap();
    let store = Store::open_sqlite_in(dir.path()).await.unwrap();
    let mut options = test_options(dir.path());
    options.api.web_dir = Some(web);
    let shore = TestShore::start_with(store, dir, Some(options)).await;
    let answers = check(
        &shore,
        vec![
            get("/", None),
            // API paths never fall through to the static files.
            get("/api/v2/robots", None).is(StatusCode::NOT_FOUND),
        ],
    )
    .await;
    let index = &answers[0];
    assert!(
        index.headers[header::CONTENT_TYPE]
            .to_str()
            .unwrap()
            .starts_with("text/html")
    );
    assert_eq!(&index.bytes[..], b"<h1>seatrack</h1>");

    // CORS is off: no allow-origin header for a cross-origin request.
    let request = axum::http::Request::get("/healthz")
        .header(header::ORIGIN, "https://evil.example")
        .body(axum::body::Body::empty())
        .unwrap();
    let response = shore.app.clone().oneshot(request).await.unwrap();
    assert!(
        !response
            .headers()
            .contains_key(header::ACCESS_CONTROL_ALLOW_ORIGIN)
    );

    // The websocket route needs a login before the upgrade; a logged-in request that
    // is not an upgrade gets the JSON error, counted.
    let token = shore.token("vic").await;
    let answers = check(
        &shore,
        vec![
            get("/api/v1/ws", None).is(StatusCode::UNAUTHORIZED),
            get("/api/v1/ws", Some(&token)).is(StatusCode::BAD_REQUEST),
        ],
    )
    .await;
    let body = &answers[1].body;
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("Connection"),
        "{body}"
    );
    assert_eq!(
        shore
            .metric(r#"seatrack_shore_http_rejected_total{reason="bad_request"}"#)
            .await,
        1
    );
}

/// A command whose request goes away while it waits for the robot's ack (the
/// HTTP client disconnected) leaves nothing waiting: before, with no ack ever
/// coming, its entry stayed in the pending map for good.
#[tokio::test(flavor = "multi_thread")]
async fn a_command_dropped_while_it_waits_leaves_nothing_waiting() {
    let mut options = test_options(tempfile::tempdir().unwrap().path());
    // Long enough that only the drop can end the wait.
    options.ack_timeout = Duration::from_secs(60);
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open_sqlite_in(dir.path()).await.unwrap();
    let shore = TestShore::start_with(store, dir, Some(options)).await;
    // Online, but nothing answers its command key.
    let session = shore.bare_session().await;
    let robot_id = RobotId::new("mute-1").unwrap();
    let _token = shore.go_online(&session, &robot_id).await;
    let commands = shore.running().state.commands.clone();
    let operator = seatrack_shore::auth::User {
        username: "olga".into(),
        role: seatrack_shore::auth::Role::Operator,
    };
    let waiting = {
        let (commands, robot_id) = (commands.clone(), robot_id.clone());
        tokio::spawn(async move {
            commands
                .issue(&operator, &robot_id, CommandAction::Stop)
                .await
        })
    };
    let seen = commands.clone();
    wait_until("the command to wait for its ack", async || {
        seen.awaiting() == 1
    })
    .await;
    waiting.abort();
    assert!(waiting.await.unwrap_err().is_cancelled());
    assert_eq!(commands.awaiting(), 0);
}
