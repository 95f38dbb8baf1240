//! The whole edge service (`edge::pipeline`) on real Zenoh sessions: synthetic camera,
//! the shipped detector, the in-process MCU simulator; a shore-side subscriber sees
//! tracks, frames, status and liveliness, and commands get their acks.

use std::path::PathBuf;

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::time::now_us;
use seatrack_common::wire::{
    self, AckOutcome, Command, CommandAck, CommandAction, RejectReason, RobotStatus, TrackState,
    TrackUpdate, examples,
};
use seatrack_common::wire::{BoxNorm, DriveMode, JournalRecord, LinkState};
use seatrack_edge::config::EdgeConfig;
use seatrack_edge::link::journal::{Journal, JournalCaps};
use seatrack_edge::pipeline;
use seatrack_tests::{SessionPair, wait_until, within};
use tokio_util::sync::CancellationToken;
use zenoh::handlers::RingChannel;
use zenoh::pubsub::Publisher;
use zenoh::sample::SampleKind;

pub(crate) fn config(robot_id: &str, journal: &std::path::Path) -> EdgeConfig {
    let text =
        format!("robot_id = {robot_id:?}\nsource = \"sim:fog\"\ndetect_every = 2\nmcu = \"sim\"\n");
    let mut config = EdgeConfig::parse(&text, std::path::Path::new("test.toml")).unwrap();
    config.model =
        Some(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/seatrack-det.onnx"));
    config.journal.dir = journal.to_owned();
    config
}

pub(crate) fn command(robot_id: &RobotId, command_id: &str, action: CommandAction) -> Command {
    let mut command: Command =
        wire::decode(examples::get("Command:stop").unwrap().as_bytes()).unwrap();
    command.robot_id = robot_id.clone();
    command.command_id = command_id.to_owned();
    command.issued_at_us = now_us();
    command.action = action;
    command
}

/// A publisher on `robot_id`'s command key, once the edge's command subscriber has
/// reached `session`.
pub(crate) async fn command_publisher(
    session: &zenoh::Session,
    robot_id: &RobotId,
) -> Publisher<'static> {
    let commands = within(
        "commands",
        session.declare_publisher(robot_id.key(Topic::Cmd).to_string()),
    )
    .await
    .unwrap();
    wait_until("the edge's command subscriber", async || {
        commands.matching_status().await.unwrap().matching()
    })
    .await;
    commands
}

#[tokio::test(flavor = "multi_thread")]
async fn the_edge_service_publishes_and_obeys_the_operator() {
    let dir = tempfile::tempdir().unwrap();
    let robot_id = RobotId::new("sphere-61").unwrap();
    let pair = SessionPair::open().await;
    let shore = &pair.connector;
    let alive = within(
        "liveliness",
        shore
            .liveliness()
            .declare_subscriber(robot_id.key(Topic::Alive).to_string())
            .history(true),
    )
    .await
    .unwrap();
    let tracks = within(
        "tracks",
        shore
            .declare_subscriber(robot_id.key(Topic::Tracks).to_string())
            .with(RingChannel::new(64)),
    )
    .await
    .unwrap();
    let frames = within(
        "frames",
        shore
            .declare_subscriber(robot_id.key(Topic::Frame).to_string())
            .with(RingChannel::new(4)),
    )
    .await
    .unwrap();
    let status = within(
        "status",
        shore
            .declare_subscriber(robot_id.key(Topic::Status).to_string())
            .with(RingChannel::new(16)),
    )
    .await
    .unwrap();
    let acks = within(
        "acks",
        shore.declare_subscriber(robot_id.key(Topic::Ack).to_string()),
    )
    .await
    .unwrap();
    let shutdown = CancellationToken::new();
    let service = tokio::spawn(pipeline::run(
        config(robot_id.as_str(), dir.path()),
        pair.listener.clone(),
        shutdown.clone(),
    ));
    assert_eq!(
        within("the robot's liveliness", alive.recv_async())
            .await
            .unwrap()
            .kind(),
        SampleKind::Put
    );

    // Tracks: wait for a confirmed candidate from the detector.
    let (candidate, candidate_box) = within("a confirmed candidate", async {
        loop {
            let sample = tracks.recv_async().await.unwrap();
            let update: TrackUpdate = wire::decode(&sample.payload().to_bytes()).unwrap();
            assert_eq!(update.robot_id, robot_id);
            if let Some(track) = update
                .tracks
                .iter()
                .find(|t| matches!(t.state, TrackState::Confirmed | TrackState::Locked))
            {
                return (track.track_id, track.bbox_norm);
            }
        }
    })
    .await;
    let frame = within("a frame", frames.recv_async()).await.unwrap();
    let meta = wire::decode_frame(
        &frame.payload().to_bytes(),
        frame.attachment().map(|a| a.to_bytes()).as_deref(),
    )
    .unwrap();
    assert_eq!(meta.robot_id, robot_id);
    assert_eq!(meta.image.width_px, 320, "default stream scale 0.5 of 640");
    let first_status: RobotStatus = wire::decode(
        &within("a status", status.recv_async())
            .await
            .unwrap()
            .payload()
            .to_bytes(),
    )
    .unwrap();
    assert!(!first_status.operator_stop);

    // Commands: once the edge's command subscriber is matched.
    let commands = command_publisher(shore, &robot_id).await;
    let send_and_ack = async |cmd: Command| -> CommandAck {
        commands.put(wire::encode(&cmd)).await.unwrap();
        within("the ack", async {
            loop {
                let ack: CommandAck =
                    wire::decode(&acks.recv_async().await.unwrap().payload().to_bytes()).unwrap();
                if ack.command_id == cmd.command_id {
                    return ack;
                }
            }
        })
        .await
    };

    // Release first (the edge may have auto-locked the candidate), so the selection is seen to act.
    let ack = send_and_ack(command(&robot_id, "release-1", CommandAction::Release)).await;
    assert_eq!(ack.outcome, AckOutcome::Accepted);
    within("updates with nothing locked", async {
        loop {
            let update: TrackUpdate =
                wire::decode(&tracks.recv_async().await.unwrap().payload().to_bytes()).unwrap();
            if update.locked_track_id.is_none()
                && update.tracks.iter().any(|t| t.track_id == candidate)
            {
                return;
            }
        }
    })
    .await;

    let ack = send_and_ack(command(
        &robot_id,
        "select-1",
        CommandAction::SelectTrack {
            track_id: candidate,
        },
    ))
    .await;
    assert_eq!(ack.outcome, AckOutcome::Accepted);
    within("updates locked on the selected track", async {
        loop {
            let update: TrackUpdate =
                wire::decode(&tracks.recv_async().await.unwrap().payload().to_bytes()).unwrap();
            if update.locked_track_id == Some(candidate) {
                return;
            }
        }
    })
    .await;

    let ack = send_and_ack(command(
        &robot_id,
        "select-unknown",
        CommandAction::SelectTrack { track_id: 999_999 },
    ))
    .await;
    assert!(
        matches!(
            ack.outcome,
            AckOutcome::Rejected {
                reason: RejectReason::UnknownTrack,
                ..
            }
        ),
        "{:?}",
        ack.outcome
    );

    // A region (here the candidate's box) starts the tracker there under a region id.
    let ack = send_and_ack(command(
        &robot_id,
        "region-1",
        CommandAction::SelectRegion {
            bbox_norm: candidate_box,
        },
    ))
    .await;
    assert_eq!(ack.outcome, AckOutcome::Accepted);
    within("updates locked on the region", async {
        loop {
            let update: TrackUpdate =
                wire::decode(&tracks.recv_async().await.unwrap().payload().to_bytes()).unwrap();
            if let Some(id) = update.locked_track_id.filter(|&id| id != candidate) {
                let locked = update
                    .tracks
                    .iter()
                    .find(|t| t.track_id == id)
                    .expect("the locked region is among the tracks");
                assert_eq!(locked.class, "region");
                return;
            }
        }
    })
    .await;
    let outside = BoxNorm {
        x: 0.9,
        y: 0.9,
        width: 0.5,
        height: 0.5,
    };
    let ack = send_and_ack(command(
        &robot_id,
        "region-outside",
        CommandAction::SelectRegion { bbox_norm: outside },
    ))
    .await;
    assert!(
        matches!(
            ack.outcome,
            AckOutcome::Rejected {
                reason: RejectReason::RegionOutOfBounds,
                ..
            }
        ),
        "{:?}",
        ack.outcome
    );

    // Following the region: the controller is engaged and the MCU took the mode it asked for.
    within("a status showing the robot following", async {
        loop {
            let s: RobotStatus =
                wire::decode(&status.recv_async().await.unwrap().payload().to_bytes()).unwrap();
            if s.controller.engaged
                && s.mcu.mode_in_force == Some(DriveMode::Land)
                && s.mcu.link == LinkState::Connected
            {
                return;
            }
        }
    })
    .await;

    let ack = send_and_ack(command(&robot_id, "stop-1", CommandAction::Stop)).await;
    assert_eq!(ack.outcome, AckOutcome::Accepted);
    within("a status showing the stop", async {
        loop {
            let s: RobotStatus =
                wire::decode(&status.recv_async().await.unwrap().payload().to_bytes()).unwrap();
            if s.operator_stop && !s.controller.engaged {
                return;
            }
        }
    })
    .await;

    shutdown.cancel();
    within("the service to stop", service)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        within("the robot leaves", alive.recv_async())
            .await
            .unwrap()
            .kind(),
        SampleKind::Delete
    );

    // The journal (flushed on shutdown) holds every command once and its ack once.
    let journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
    let (mut commands_seen, mut acks_seen) = (Vec::new(), Vec::new());
    for entry in journal.entries_since(&robot_id, 0) {
        match entry.unwrap().record {
            JournalRecord::Command(c) => commands_seen.push(c.command_id),
            JournalRecord::Ack(a) => acks_seen.push(a.command_id),
            _ => {}
        }
    }
    let expected = [
        "release-1",
        "select-1",
        "select-unknown",
        "region-1",
        "region-outside",
        "stop-1",
    ];
    assert_eq!(commands_seen, expected);
    assert_eq!(acks_seen, expected);
}
