//! An independent Python client (eclipse-zenoh from PyPI, written from
//! docs/protocol.md alone) reads a real edge link's tracks, frames, status and journal
//! and sends it a command: the wire format is language-neutral and documented truly.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use seatrack_common::keys::RobotId;
use seatrack_common::session::ZenohSettings;
use seatrack_common::time::now_us;
use seatrack_common::wire::{
    AckOutcome, CommandAck, CommandAction, FrameMeta, RejectReason, RobotStatus, TrackUpdate,
};
use seatrack_edge::link::commands::{CommandIntake, DEFAULT_MAX_COMMAND_AGE, Intake};
use seatrack_edge::link::journal::{Journal, JournalCaps, SharedJournal};
use seatrack_edge::link::journal_server;
use seatrack_edge::link::publisher::{EdgeLink, OutgoingFrame};
use seatrack_tests::{ANY_PORT, example, open_listening, within};
use tokio_util::sync::CancellationToken;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the repo root")
        .to_path_buf()
}

#[tokio::test(flavor = "multi_thread")]
async fn the_python_client_reads_everything_and_commands_the_edge() {
    let python = repo_root().join(".deps/pyclient/bin/python");
    assert!(
        python.exists(),
        "{} is missing: run scripts/setup",
        python.display()
    );
    let robot_id = RobotId::new("sphere-41").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let journal = SharedJournal::new(Journal::open(dir.path(), JournalCaps::default()).unwrap());
    let (edge, endpoint) =
        open_listening(ZenohSettings::loopback(vec![ANY_PORT.to_owned()], vec![])).await;
    let link = Arc::new(
        EdgeLink::open(&edge, robot_id.clone(), journal.clone())
            .await
            .unwrap(),
    );
    let mut intake = CommandIntake::open(&edge, robot_id.clone(), DEFAULT_MAX_COMMAND_AGE)
        .await
        .unwrap();
    let shutdown = CancellationToken::new();
    let server = tokio::spawn(journal_server::serve(
        edge.clone(),
        robot_id.clone(),
        journal,
        shutdown.clone(),
    ));

    // The robot: tracks and frames at ~30 Hz, status at 5 Hz, until the test ends.
    let mut update: TrackUpdate = example("TrackUpdate");
    update.robot_id = robot_id.clone();
    let track_ids: Vec<u32> = update.tracks.iter().map(|t| t.track_id).collect();
    let mut status: RobotStatus = example("RobotStatus");
    status.robot_id = robot_id.clone();
    let mut meta: FrameMeta = example("FrameMeta");
    meta.robot_id = robot_id.clone();
    let robot = {
        let link = link.clone();
        let shutdown = shutdown.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(33));
            for frame_seq in 0u64.. {
                tokio::select! { _ = shutdown.cancelled() => break, _ = tick.tick() => {} }
                update.frame_seq = frame_seq;
                update.captured_at_us = now_us();
                link.send_tracks(update.clone()).unwrap();
                meta.frame_seq = frame_seq;
                link.offer_frame(OutgoingFrame {
                    meta: meta.clone(),
                    jpeg: vec![0xFF, 0xD8, 0, 0xFF, 0xD9],
                });
                if frame_seq % 6 == 0 {
                    status.sent_at_us = now_us();
                    link.send_status(status.clone()).unwrap();
                }
            }
        })
    };
    // Commands: select_track of a known track is accepted, anything else rejected.
    let commands = {
        let link = link.clone();
        let shutdown = shutdown.clone();
        tokio::spawn(async move {
            let mut seen = Vec::new();
            loop {
                let intake = tokio::select! { _ = shutdown.cancelled() => break, intake = intake.next() => intake };
                let Some(Intake::Command(command)) = intake else {
                    continue;
                };
                link.record_command(&command).unwrap();
                let outcome = match command.action {
                    CommandAction::SelectTrack { track_id } if track_ids.contains(&track_id) => {
                        AckOutcome::Accepted
                    }
                    _ => AckOutcome::Rejected {
                        reason: RejectReason::UnknownTrack,
                        detail: "no such track".into(),
                    },
                };
                let ack = CommandAck {
                    robot_id: command.robot_id.clone(),
                    seq: 0,
                    command_id: command.command_id.clone(),
                    acked_at_us: now_us(),
                    outcome,
                };
                link.send_ack(ack).unwrap();
                seen.push(command);
            }
            seen
        })
    };

    let script = repo_root().join("tools/client/seatrack_client.py");
    let output = within(
        "the python client",
        tokio::task::spawn_blocking(move || {
            std::process::Command::new(python)
                .arg(script)
                .args([
                    "--connect",
                    &endpoint,
                    "--robot",
                    "sphere-41",
                    "--timeout",
                    "8",
                    "selftest",
                ])
                .output()
                .expect("run the python client")
        }),
    )
    .await
    .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.success(),
        "python client failed: {stderr}\n{stdout}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    assert_eq!(summary["robot_id"], "sphere-41");
    assert_eq!(summary["tracks"], 2);
    assert_eq!(summary["frame_bytes"], 5);
    assert_eq!(summary["status_mode"], "water");
    assert_eq!(summary["ack"], "accepted");
    assert_eq!(
        summary["journal_kinds"],
        serde_json::json!(["ack", "command", "status", "track"])
    );

    shutdown.cancel();
    within("robot loop", robot).await.unwrap();
    let received = within("command loop", commands).await.unwrap();
    assert_eq!(
        received.len(),
        1,
        "the edge got exactly the python client's command"
    );
    assert_eq!(received[0].issued_by, "python-client");
    within("journal server", server).await.unwrap().unwrap();
}
