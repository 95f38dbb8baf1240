//! The robot's arm64 build (scripts/build-pi) run under qemu-aarch64 against a shore
//! on this (amd64) machine: its tracks and frames reach the shore over mutual TLS, an
//! operator's retarget and stop through the shore's REST API reach its MCU
//! simulator, and its tracker gives the amd64 build's numbers on a real sequence.
//!
//! Ignored by default: they need the arm64 build and qemu-user 10 (scripts/build-pi;
//! CI runs it first and runs them with `--include-ignored`, so a missing build fails).

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use clap::Parser;
use seatrack::demo::{Demo, DemoOptions};
use seatrack::fleet;
use seatrack_common::keys::RobotId;
use seatrack_common::wire::{McuHealth, TrackState};
use serde_json::json;

use crate::system_support::{Api, Live, Ws};
use crate::tracking::EvalCli;

/// The Raspberry Pi 4's processor. qemu's default (`max`) adds SVE and SME, which no
/// Pi has and ONNX Runtime has kernels for (docs/deployment-pi.md: one CI run of the
/// edge test died under `max` with a segmentation fault inside qemu).
const PI4_CPU: &str = "cortex-a72";

/// Emulation is 5-20x slower than this machine: start-up (model load, first frames)
/// and every step get this long.
const EMULATED_STEP: Duration = Duration::from_secs(180);

async fn emulated<F: IntoFuture>(what: &str, future: F) -> F::Output {
    match tokio::time::timeout(EMULATED_STEP, future.into_future()).await {
        Ok(value) => value,
        Err(_) => panic!("timed out after {EMULATED_STEP:?} waiting for {what}"),
    }
}

/// One emulated run at a time: two would starve each other on a 2-core machine.
static EMULATOR: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// A command's REST answer under emulation: `accepted`, or `timeout` when the robot's
/// ack came after the shore's ack timeout (3 s) because emulation is slow; what the
/// command did is checked afterwards from the robot's own reports.
fn delivered(body: &serde_json::Value) -> bool {
    matches!(body["outcome"].as_str(), Some("accepted" | "timeout"))
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .canonicalize()
        .expect("the repository root")
}

/// The arm64 build and what runs it: the binary, the Debian 12 arm64 sysroot its
/// libraries come from, ONNX Runtime for arm64.
struct Arm64 {
    /// qemu-user 10 (scripts/build-pi): Debian 12's 7.2 cannot run ONNX Runtime.
    qemu: PathBuf,
    binary: PathBuf,
    sysroot: PathBuf,
    ort: PathBuf,
}

impl Arm64 {
    fn find() -> Arm64 {
        let from_env = |name: &str, default: PathBuf| {
            std::env::var_os(name).map(PathBuf::from).unwrap_or(default)
        };
        let out = repo().join("target-pi/aarch64");
        let arm64 = Arm64 {
            qemu: from_env(
                "SEATRACK_PI_QEMU",
                PathBuf::from("/var/cache/seatrack-pi/qemu/usr/bin/qemu-aarch64"),
            ),
            binary: from_env("SEATRACK_PI_BINARY", out.join("seatrack")),
            sysroot: from_env(
                "SEATRACK_PI_SYSROOT",
                PathBuf::from("/var/cache/seatrack-pi/sysroot-arm64"),
            ),
            ort: from_env("SEATRACK_PI_ORT", out.join("libonnxruntime.so.1.31.1")),
        };
        for (what, path) in [
            ("qemu-user 10", &arm64.qemu),
            ("the arm64 seatrack", &arm64.binary),
            ("the arm64 sysroot", &arm64.sysroot),
            ("ONNX Runtime for arm64", &arm64.ort),
        ] {
            assert!(
                path.exists(),
                "{what} is missing at {}: run scripts/build-pi first",
                path.display()
            );
        }
        arm64
    }

    /// `seatrack ARGS` under qemu-aarch64, from the repository root (models/).
    fn command(&self, args: &[&str]) -> tokio::process::Command {
        let mut command = tokio::process::Command::new(&self.qemu);
        command
            .arg("-cpu")
            .arg(PI4_CPU)
            .arg("-L")
            .arg(&self.sysroot)
            .arg(&self.binary)
            .args(args)
            .current_dir(repo())
            .env("ORT_DYLIB_PATH", &self.ort)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .kill_on_drop(true);
        command
    }
}

#[tokio::test(flavor = "multi_thread")]
#[ignore = "needs the arm64 build and qemu-user 10 of scripts/build-pi"]
async fn the_arm64_edge_under_emulation_reports_to_the_shore_and_obeys_it() {
    let arm64 = Arm64::find();
    let _one_at_a_time = EMULATOR.lock().await;
    let dir = tempfile::tempdir().unwrap();
    // The fleet, with the emulated robot enrolled beside the demo's own.
    let robot_id = RobotId::new("pi-emu-1").unwrap();
    let fleet_dir = dir.path().join("fleet");
    fleet::init(&fleet_dir, &[]).unwrap();
    let identity = fleet::enroll(&fleet_dir, &robot_id, &[]).unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let options = DemoOptions {
        robots: 1,
        record_frames_fps: 0.0,
        ..DemoOptions::new(dir.path())
    };
    let demo = emulated("the shore to start", Demo::start(options, listener))
        .await
        .expect("the demo starts");

    let journal = dir.path().join("pi-journal");
    let mut edge = arm64
        .command(&[
            "edge",
            "--robot-id",
            robot_id.as_str(),
            "--source",
            "sim",
            "--mcu",
            "sim",
            "--journal-dir",
            journal.to_str().unwrap(),
            "--identity",
            identity.to_str().unwrap(),
            "--connect",
            &demo.zenoh_endpoint,
            "--no-multicast-scouting",
        ])
        .stdout(Stdio::null())
        .spawn()
        .expect("qemu-aarch64 runs");

    let api = Api::login(&demo.url, &demo.operator.username, &demo.operator.password).await;
    let mut ws = Ws::connect(&api).await;
    ws.subscribe(&[robot_id.as_str()], true).await;

    // Tracks and a whole JPEG frame of the arm64 robot reach the shore.
    let (mut tracks, mut frame) = (0, false);
    emulated("the arm64 robot's tracks and a frame on the shore", async {
        while tracks < 10 || !frame {
            match ws.next().await {
                Live::Json(m) if m["type"] == "track" && m["robot_id"] == robot_id.as_str() => {
                    tracks += 1
                }
                Live::Frame { header, jpeg } if header["robot_id"] == robot_id.as_str() => {
                    frame = jpeg.starts_with(&[0xff, 0xd8]) && jpeg.ends_with(&[0xff, 0xd9]);
                }
                _ => {}
            }
        }
    })
    .await;

    // Retarget: the operator selects a confirmed candidate; the robot accepts it and
    // locks it, and its controller drives the MCU toward it.
    let (_, body) = api.command(&robot_id, json!({"type": "release"})).await;
    assert!(delivered(&body), "release: {body} ({})", running(&mut edge));
    let track_id = emulated("a candidate the arm64 robot accepts", async {
        loop {
            let update = ws.next_track(&robot_id).await;
            let Some(track) = update
                .tracks
                .iter()
                .find(|t| t.state == TrackState::Confirmed)
            else {
                continue;
            };
            let (status, body) = api
                .command(
                    &robot_id,
                    json!({"type": "select_track", "track_id": track.track_id}),
                )
                .await;
            assert_eq!(status, reqwest::StatusCode::OK, "{body}");
            if delivered(&body) {
                return track.track_id;
            }
            // It left the candidate list between the update and the command.
            assert_eq!(body["reason"], "unknown_track", "{body}");
        }
    })
    .await;
    emulated("the arm64 robot locked on the selected track", async {
        while ws.next_track(&robot_id).await.locked_track_id != Some(track_id) {}
    })
    .await;
    // Locked, but not necessarily on `track_id`: the lock takes another candidate's id
    // when the candidate tracker swaps ids between look-alikes (`Handoff::Adopted`,
    // edge::vision::target_lock), which emulation's slow detector makes likelier.
    let mut last: Option<seatrack_common::wire::RobotStatus> = None;
    let driving = tokio::time::timeout(EMULATED_STEP, async {
        loop {
            let m = ws.next_json_of("status").await;
            if m["robot_id"] != robot_id.as_str() {
                continue;
            }
            let status: seatrack_common::wire::RobotStatus =
                serde_json::from_value(m["status"].clone()).expect("a RobotStatus");
            if status.locked_track_id.is_some()
                && status.controller.engaged
                && status.mcu.health == Some(McuHealth::Connected)
                && status.mcu.reconciled == Some(true)
            {
                return;
            }
            last = Some(status);
        }
    })
    .await;
    assert!(
        driving.is_ok(),
        "timed out after {EMULATED_STEP:?} waiting for its MCU link healthy and its \
         controller driving; the last status: {last:?}"
    );

    // Stop: acked only once the MCU simulator has it, which then reports the latched
    // stop in its own telemetry.
    let (_, body) = api.command(&robot_id, json!({"type": "stop"})).await;
    assert!(delivered(&body), "stop: {body} ({})", running(&mut edge));
    emulated(
        "the arm64 MCU simulator to report the stop latched",
        async {
            loop {
                let m = ws.next_json_of("status").await;
                if m["robot_id"] == robot_id.as_str() && m["status"]["mcu"]["stop_latched"] == true
                {
                    return;
                }
            }
        },
    )
    .await;

    ws.close().await;
    edge.start_kill().expect("stop the emulated edge");
    let _ = emulated("the emulated edge to exit", edge.wait()).await;
    emulated("the demo to stop", demo.stop()).await.unwrap();
}

/// Whether the emulated edge still runs, for a failure's message: a robot that died
/// (a crash under emulation) reads as an ack timeout otherwise.
fn running(edge: &mut tokio::process::Child) -> String {
    match edge.try_wait() {
        Ok(None) => "the emulated edge is running".to_owned(),
        Ok(Some(status)) => format!("the emulated edge exited: {status}"),
        Err(e) => format!("the emulated edge's state is unknown: {e}"),
    }
}

/// `seatrack eval`'s summary.json.
fn scores(summary: &Path) -> serde_json::Value {
    let text =
        std::fs::read_to_string(summary).unwrap_or_else(|e| panic!("{}: {e}", summary.display()));
    serde_json::from_str(&text).expect("summary.json is JSON")
}

/// camshift is integer arithmetic end to end and must score identically on every
/// sequence. camshift-kalman's correlation filter goes through OpenCV's float SIMD
/// kernels (DFT, sub-pixel sampling), which round differently on NEON and SSE; a
/// chaotic sequence amplifies that (MotorRolling's AUC moved 0.05 when measured), so
/// its pooled scores over the six are what must agree, within rounding.
#[tokio::test(flavor = "multi_thread")]
#[ignore = "needs the arm64 build and qemu-user 10 of scripts/build-pi, and ../shared/otb"]
async fn the_arm64_tracker_scores_what_the_amd64_one_does_on_real_sequences() {
    let arm64 = Arm64::find();
    let _one_at_a_time = EMULATOR.lock().await;
    let otb = repo().join("../shared/otb");
    let mut sequences: Vec<PathBuf> = std::fs::read_dir(&otb)
        .unwrap_or_else(|e| panic!("{} (see docs/tracking.md): {e}", otb.display()))
        .map(|entry| entry.unwrap().path())
        .filter(|path| path.join("groundtruth_rect.txt").exists())
        .collect();
    sequences.sort();
    assert!(
        !sequences.is_empty(),
        "no OTB sequences in {}",
        otb.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let (amd64_out, arm64_out) = (dir.path().join("amd64"), dir.path().join("arm64"));
    let args = |out: &Path| {
        let mut args = vec!["eval".to_owned(), "--otb".to_owned()];
        args.extend(sequences.iter().map(|s| s.display().to_string()));
        args.extend(["--trackers", "camshift,camshift-kalman", "--out"].map(str::to_owned));
        args.push(out.display().to_string());
        args
    };

    let status = emulated(
        "the arm64 eval",
        arm64
            .command(
                &args(&arm64_out)
                    .iter()
                    .map(String::as_str)
                    .collect::<Vec<_>>(),
            )
            .stdout(Stdio::null())
            .status(),
    )
    .await
    .expect("qemu-aarch64 runs");
    assert!(status.success(), "the arm64 eval failed: {status}");

    let cli = EvalCli::try_parse_from(args(&amd64_out)).expect("eval arguments");
    tokio::task::spawn_blocking(move || seatrack_edge::eval::cli::run(&cli.args))
        .await
        .unwrap()
        .expect("the amd64 eval");

    let (amd64, arm64) = (
        scores(&amd64_out.join("summary.json")),
        scores(&arm64_out.join("summary.json")),
    );
    let keys = ["precision_20", "success_auc", "frames_lost"];
    let sequence_scores = amd64["sequences"]
        .as_object()
        .expect("sequences in summary.json");
    assert_eq!(sequence_scores.len(), sequences.len(), "{amd64}");
    for (sequence, trackers) in sequence_scores {
        for key in keys {
            assert_eq!(
                trackers["camshift"][key], arm64["sequences"][sequence]["camshift"][key],
                "camshift {key} on {sequence}: amd64 vs arm64"
            );
        }
    }
    // camshift-kalman's correlation filter goes through OpenCV's float SIMD kernels,
    // which round differently on NEON and SSE, and a sequence where the tracker is
    // near a decision flips with that: on 2026-12-24 Couple scored 0.643 on amd64 and
    // 0.507 on arm64 (19 of its 140 frames), 0.785 against 0.775 pooled. A broken
    // arm64 build (a colour conversion or a kernel gone wrong) moves far more.
    for (tracker, within) in [("camshift", 0.005), ("camshift-kalman", 0.02)] {
        for key in keys {
            let (x, y) = (
                amd64["overall"][tracker][key].as_f64().unwrap(),
                arm64["overall"][tracker][key].as_f64().unwrap(),
            );
            assert!(
                (x - y).abs() <= within,
                "{tracker} pooled {key}: amd64 {x} vs arm64 {y} (within rounding: {within})"
            );
        }
    }
}
