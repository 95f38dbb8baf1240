//! The web dashboard in a real browser: Debian's headless Chromium, driven by
//! `tests/web/dashboard.mjs` (playwright-core), against a real shore and simulated
//! robots running the real edge pipeline (`seatrack::demo`). The script works the
//! dashboard as an operator and as a viewer; every effect on a robot is checked here,
//! on the robot's own data: its track updates and status on Zenoh and its MCU
//! simulator.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use seatrack::demo::{Demo, DemoOptions};
use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::time::now_us;
use seatrack_common::wire::{self, Command, CommandAction, RobotStatus, TrackUpdate};
use seatrack_edge::robot::mcu::Faults;
use seatrack_edge::robot::sim::Fault;
use seatrack_shore::store::Store;
use seatrack_tests::within;
use serde_json::Value;
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use zenoh::handlers::{FifoChannelHandler, RingChannelHandler};
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;

/// The whole browser session (log in, lock, stop, viewer, replay) may take this long.
const SCRIPT_TIMEOUT: Duration = Duration::from_secs(300);

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the repo root")
        .to_path_buf()
}

/// Node, Chromium and the driver's node_modules, or a failure naming scripts/setup.
fn browser_tools() -> (PathBuf, PathBuf) {
    let node = PathBuf::from(std::env::var_os("NODE").unwrap_or_else(|| "node".into()));
    let version = std::process::Command::new(&node).arg("--version").output();
    assert!(
        version.as_ref().is_ok_and(|output| output.status.success()),
        "the dashboard's browser test needs Node.js ({} did not run: {version:?}); run scripts/setup",
        node.display()
    );
    let chromium =
        PathBuf::from(std::env::var_os("CHROMIUM").unwrap_or_else(|| "/usr/bin/chromium".into()));
    assert!(
        chromium.is_file(),
        "the dashboard's browser test needs Debian's chromium at {}; run scripts/setup",
        chromium.display()
    );
    let driver = repo_root().join("tests/web/node_modules/playwright-core/package.json");
    assert!(
        driver.is_file(),
        "the dashboard's browser test needs playwright-core in tests/web/node_modules; run scripts/setup"
    );
    (node, chromium)
}

fn decode<T: wire::WireMessage>(sample: &Sample) -> T {
    wire::decode(&sample.payload().to_bytes()).expect("the edge publishes valid wire messages")
}

/// Reads track updates until one satisfies `check` (the edge's own view of the lock).
async fn until_update(
    what: &str,
    tracks: &Subscriber<RingChannelHandler<Sample>>,
    check: impl Fn(&TrackUpdate) -> bool,
) -> TrackUpdate {
    within(what, async {
        loop {
            let update: TrackUpdate =
                decode(&tracks.recv_async().await.expect("tracks subscriber open"));
            if check(&update) {
                return update;
            }
        }
    })
    .await
}

async fn until_status(
    what: &str,
    status: &Subscriber<RingChannelHandler<Sample>>,
    check: impl Fn(&RobotStatus) -> bool,
) -> RobotStatus {
    within(what, async {
        loop {
            let status: RobotStatus =
                decode(&status.recv_async().await.expect("status subscriber open"));
            if check(&status) {
                return status;
            }
        }
    })
    .await
}

#[tokio::test(flavor = "multi_thread")]
async fn the_dashboard_locks_stops_and_replays_real_robots_in_chromium() {
    let (node, chromium) = browser_tools();
    let data = tempfile::tempdir().unwrap();
    // A robot the fleet log knows from an earlier mission, offline now: the fleet view
    // keeps it listed, greyed.
    let offline_robot = RobotId::new("sphere-99").unwrap();
    let store = within("the fleet log to open", Store::open_sqlite_in(data.path()))
        .await
        .unwrap();
    within(
        "an earlier robot to be recorded",
        store.touch_robot(&offline_robot, now_us() - 3_600_000_000),
    )
    .await
    .unwrap();
    within("the fleet log to close", store.close()).await;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let options = DemoOptions {
        robots: 2,
        data_dir: data.path().to_owned(),
        zenoh_port: 0,
        record_frames_fps: 5.0,
        insecure: false,
    };
    let demo = within("the demo system to start", Demo::start(options, listener))
        .await
        .expect("demo starts");
    let robot = &demo.robots[0];
    let robot_id: RobotId = robot.id.clone();

    // The robot's side, seen on the shore's own Zenoh session.
    let session = &demo.session;
    let tracks = within(
        "tracks subscriber",
        session
            .declare_subscriber(robot_id.key(Topic::Tracks).to_string())
            .with(zenoh::handlers::RingChannel::new(64)),
    )
    .await
    .unwrap();
    let status = within(
        "status subscriber",
        session
            .declare_subscriber(robot_id.key(Topic::Status).to_string())
            .with(zenoh::handlers::RingChannel::new(16)),
    )
    .await
    .unwrap();
    let commands: Subscriber<FifoChannelHandler<Sample>> = within(
        "command subscriber",
        session.declare_subscriber(robot_id.key(Topic::Cmd).to_string()),
    )
    .await
    .unwrap();

    let screenshot = tempfile::Builder::new()
        .suffix(".png")
        .tempfile()
        .unwrap()
        .into_temp_path();
    let mut child = tokio::process::Command::new(&node)
        .arg(repo_root().join("tests/web/dashboard.mjs"))
        .current_dir(repo_root().join("tests/web"))
        .env("SEATRACK_URL", &demo.url)
        .env("SEATRACK_ROBOT", robot_id.as_str())
        .env("SEATRACK_OFFLINE_ROBOT", offline_robot.as_str())
        .env("SEATRACK_OPERATOR_USER", &demo.operator.username)
        .env("SEATRACK_OPERATOR_PASSWORD", &demo.operator.password)
        .env("SEATRACK_VIEWER_USER", &demo.viewer.username)
        .env("SEATRACK_VIEWER_PASSWORD", &demo.viewer.password)
        .env("SEATRACK_SCREENSHOT", &*screenshot)
        .env("CHROMIUM", &chromium)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .kill_on_drop(true)
        .spawn()
        .expect("node starts the browser test driver");
    let mut to_script = child.stdin.take().unwrap();
    let mut from_script = BufReader::new(child.stdout.take().unwrap()).lines();

    let mut steps: Vec<Value> = Vec::new();
    let mut clicked: Option<u32> = None;
    let session_result = tokio::time::timeout(SCRIPT_TIMEOUT, async {
        while let Some(line) = from_script
            .next_line()
            .await
            .expect("read the driver's output")
        {
            eprintln!("dashboard.mjs: {line}");
            let step: Value = serde_json::from_str(&line)
                .unwrap_or_else(|e| panic!("driver printed a non-JSON line ({e}): {line}"));
            let name = step["step"].as_str().unwrap_or_default().to_owned();
            let confirmed = match name.as_str() {
                "clicked" => {
                    let track_id = step["track_id"]
                        .as_u64()
                        .and_then(|id| u32::try_from(id).ok())
                        .expect("clicked names a track_id");
                    until_update("the edge to lock the clicked candidate", &tracks, |u| {
                        u.locked_track_id == Some(track_id)
                    })
                    .await;
                    clicked = Some(track_id);
                    true
                }
                "region_locked" => {
                    // A new lock, on no candidate: the edge reports it with class "region".
                    let candidate =
                        clicked.expect("the driver clicks a candidate before dragging a region");
                    let update =
                        until_update("the edge to lock the dragged region", &tracks, |u| {
                            u.locked_track_id.is_some_and(|id| id != candidate)
                                && u.tracks.iter().any(|t| {
                                    Some(t.track_id) == u.locked_track_id && t.class == "region"
                                })
                        })
                        .await;
                    eprintln!("edge locked region #{:?}", update.locked_track_id);
                    true
                }
                "fault_jets" => {
                    robot.sim.set_faults(Faults(Faults::JET_1)).await;
                    let mut sim = robot.sim.watch();
                    within(
                        "the MCU simulator to report the jet fault",
                        sim.wait_for(|sim| sim.telemetry.faults.0 & Faults::JET_1 != 0),
                    )
                    .await
                    .expect("the MCU simulator runs");
                    true
                }
                "rejection_shown" => {
                    robot.sim.set_faults(Faults(0)).await;
                    let mut sim = robot.sim.watch();
                    within(
                        "the MCU simulator to clear the fault",
                        sim.wait_for(|sim| sim.telemetry.faults.0 == 0),
                    )
                    .await
                    .expect("the MCU simulator runs");
                    true
                }
                "mcu_silent" => {
                    robot.sim.inject(Fault::Silent, true).await;
                    let mut sim = robot.sim.watch();
                    within(
                        "the MCU simulator to fall silent",
                        sim.wait_for(|sim| sim.silent),
                    )
                    .await
                    .expect("the MCU simulator runs");
                    until_status("a status showing the MCU unresponsive", &status, |s| {
                        s.mcu.health == Some(wire::McuHealth::Unresponsive)
                    })
                    .await;
                    true
                }
                "mcu_answering" => {
                    robot.sim.inject(Fault::Silent, false).await;
                    until_status("a status showing the MCU connected again", &status, |s| {
                        s.mcu.health == Some(wire::McuHealth::Connected)
                    })
                    .await;
                    true
                }
                "stream_low" => {
                    until_status(
                        "a status with the Low stream preset (5 fps, quality 40)",
                        &status,
                        |s| s.stream.max_fps == 5.0 && s.stream.jpeg_quality == 40,
                    )
                    .await;
                    true
                }
                "stream_budget" => {
                    until_status(
                        "a status with the dashboard's 300 kbit/s frame budget",
                        &status,
                        |s| s.stream.max_kbps == 300,
                    )
                    .await;
                    true
                }
                "stopped" => {
                    until_status(
                        "a status with the operator stop and the controller disengaged",
                        &status,
                        |s| s.operator_stop && !s.controller.engaged,
                    )
                    .await;
                    // The MCU simulator latched the Stop and drives nothing.
                    let mut sim = robot.sim.watch();
                    within(
                        "the MCU simulator to latch the stop and drive nothing",
                        sim.wait_for(|sim| {
                            sim.telemetry.stop_latched
                                && sim.drive.yaw_rate == 0.0
                                && sim.drive.forward_speed == 0.0
                        }),
                    )
                    .await
                    .expect("the MCU simulator runs");
                    true
                }
                "released" => {
                    until_update("the edge to drop the lock", &tracks, |u| {
                        u.locked_track_id.is_none()
                    })
                    .await;
                    true
                }
                "viewer_start" => {
                    // Forget the operator's commands: from here the first one must be the resume.
                    while commands.try_recv().ok().flatten().is_some() {}
                    true
                }
                "viewer_done" => true,
                "resumed" => {
                    // Nothing the viewer did was published: the first command on the wire
                    // since the viewer started is the operator's resume.
                    let first: Command = decode(
                        &within("the resume on the wire", commands.recv_async())
                            .await
                            .unwrap(),
                    );
                    assert_eq!(
                        (&first.action, first.issued_by.as_str()),
                        (&CommandAction::Resume, demo.operator.username.as_str()),
                        "a command was published while only the viewer acted: {first:?}"
                    );
                    until_status("a status without the operator stop", &status, |s| {
                        !s.operator_stop
                    })
                    .await;
                    true
                }
                "failed" => panic!(
                    "the browser test failed: {}",
                    step["message"].as_str().unwrap_or_default()
                ),
                "page_error" => panic!(
                    "the dashboard threw: {}",
                    step["message"].as_str().unwrap_or_default()
                ),
                _ => false,
            };
            if confirmed {
                to_script
                    .write_all(b"ok\n")
                    .await
                    .expect("answer the driver");
                to_script.flush().await.expect("answer the driver");
            }
            steps.push(step);
        }
        within("the driver to exit", child.wait())
            .await
            .expect("wait for node")
    })
    .await;
    let exit = session_result.unwrap_or_else(|_| {
        panic!("the browser session took longer than {SCRIPT_TIMEOUT:?}; steps: {steps:?}")
    });
    assert!(
        exit.success(),
        "the browser test driver failed ({exit}); steps: {steps:?}"
    );

    let names: Vec<&str> = steps.iter().filter_map(|s| s["step"].as_str()).collect();
    for expected in [
        "logged_in",
        "fleet",
        "frames",
        "released",
        "release_shown",
        "clicked",
        "click_highlighted",
        "screenshot",
        "region_locked",
        "highlight_moved",
        "fault_jets",
        "mcu_mismatch_shown",
        "rejection_shown",
        "mcu_silent",
        "mcu_silence_shown",
        "mcu_answering",
        "stream_low",
        "stream_budget",
        "stopped",
        "stop_shown",
        "viewer_start",
        "viewer_done",
        "resumed",
        "audit_shown",
        "scrubbed",
        "replayed",
        "only_shore_requests",
        "done",
    ] {
        assert!(
            names.contains(&expected),
            "the driver never reported {expected}: {names:?}"
        );
    }
    let fleet = steps.iter().find(|s| s["step"] == "fleet").unwrap();
    assert_eq!(
        fleet["rows"], 3,
        "both demo robots and the offline one are listed: {fleet}"
    );
    let viewer = steps.iter().find(|s| s["step"] == "viewer_done").unwrap();
    assert_eq!(viewer["refused_status"], 403);

    let png = std::fs::read(&screenshot).expect("the driver wrote the screenshot");
    assert!(
        png.starts_with(b"\x89PNG\r\n\x1a\n"),
        "the screenshot is a PNG"
    );
    if std::env::var_os("SEATRACK_UPDATE_SCREENSHOT").is_some() {
        std::fs::write(repo_root().join("docs/img/dashboard.png"), &png)
            .expect("update docs/img/dashboard.png");
    }
    within("the demo to stop", demo.stop())
        .await
        .expect("the demo stops cleanly");
}
