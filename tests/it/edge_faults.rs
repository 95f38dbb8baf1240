//! The edge service under faults, on real Zenoh sessions with the in-process MCU
//! simulator: the MCU's cable pulled and plugged back, the camera gone and back, and
//! the operators going quiet (the `[safety]` no-contact stop). Each step waits for
//! the status the shore would see, under `within`.

use std::path::{Path, PathBuf};

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::wire::{
    self, AckOutcome, BoxNorm, CommandAck, CommandAction, DriveMode, LinkState, RejectReason,
    RobotStatus, SafetyStop, StreamChange,
};
use seatrack_edge::config::EdgeConfig;
use seatrack_edge::pipeline::{self, Observed};
use seatrack_edge::robot::mcu::Mode;
use seatrack_edge::robot::sim::SimProbe;
use seatrack_edge::vision::source::export_scenario;
use seatrack_edge::vision::synthetic::scenarios;
use seatrack_tests::{SessionPair, within};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
use zenoh::handlers::{FifoChannelHandler, RingChannel, RingChannelHandler};
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;

use crate::edge_service::{command, command_publisher, config};

/// The edge service running on a session, and what it lets a test watch.
pub(crate) struct Service {
    pub(crate) observed: Observed,
    shutdown: CancellationToken,
    handle: JoinHandle<Result<(), pipeline::PipelineError>>,
}

impl Service {
    /// Starts `pipeline::run_observed` on `session` and waits until it is up.
    pub(crate) async fn start(config: EdgeConfig, session: zenoh::Session) -> Service {
        let shutdown = CancellationToken::new();
        let (observed_tx, observed_rx) = tokio::sync::oneshot::channel();
        let handle = tokio::spawn(pipeline::run_observed(
            config,
            session,
            shutdown.clone(),
            move |observed| {
                let _ = observed_tx.send(observed);
            },
        ));
        let observed = match within("the service to come up", observed_rx).await {
            Ok(observed) => observed,
            // It ended before it was up: say why.
            Err(_) => panic!("the service did not start: {:?}", handle.await),
        };
        Service {
            observed,
            shutdown,
            handle,
        }
    }

    /// Shuts the service down; it must stop cleanly.
    pub(crate) async fn stop(self) {
        self.shutdown.cancel();
        within("the service to stop", self.handle)
            .await
            .unwrap()
            .unwrap();
    }
}

/// A running edge service and a shore-side view of it.
pub(crate) struct Running {
    pub(crate) robot_id: RobotId,
    pub(crate) pair: SessionPair,
    status: Subscriber<RingChannelHandler<Sample>>,
    acks: Subscriber<FifoChannelHandler<Sample>>,
    service: Service,
}

impl Running {
    pub(crate) async fn start(robot_id: &str, config: EdgeConfig) -> Running {
        let robot_id = RobotId::new(robot_id).unwrap();
        let pair = SessionPair::open().await;
        let status = within(
            "status",
            pair.connector
                .declare_subscriber(robot_id.key(Topic::Status).to_string())
                .with(RingChannel::new(16)),
        )
        .await
        .unwrap();
        let acks = within(
            "acks",
            pair.connector
                .declare_subscriber(robot_id.key(Topic::Ack).to_string()),
        )
        .await
        .unwrap();
        let service = Service::start(config, pair.listener.clone()).await;
        Running {
            robot_id,
            pair,
            status,
            acks,
            service,
        }
    }

    /// An edge whose camera is a folder of frames under `dir` (the fog scenario,
    /// exported), once it delivers; and the folder.
    async fn with_folder_camera(robot_id: &str, dir: &Path) -> (Running, PathBuf) {
        let camera = dir.join("camera");
        let scenario = scenarios::by_name("fog").unwrap();
        export_scenario(&scenario, &camera, 20).unwrap();
        let mut config = config(robot_id, &dir.join("journal"));
        config.source = format!("otb:{}", camera.display());
        let edge = Running::start(robot_id, config).await;
        edge.status_where("the camera connected", |s| {
            s.camera == LinkState::Connected && s.rates.capture_fps > 0.0
        })
        .await;
        (edge, camera)
    }

    /// Moves the folder camera away to `to` and waits for the status saying so.
    async fn unplug(&self, camera: &Path, to: &Path) {
        std::fs::rename(camera, to).unwrap();
        self.status_where("a status showing the camera lost", |s| {
            s.camera == LinkState::Reconnecting
        })
        .await;
    }

    fn sim(&self) -> &SimProbe {
        self.service.observed.sim.as_ref().expect("mcu = sim")
    }

    /// Waits for a status that satisfies `condition`.
    pub(crate) async fn status_where(
        &self,
        what: &str,
        condition: impl Fn(&RobotStatus) -> bool,
    ) -> RobotStatus {
        within(what, async {
            loop {
                let sample = self.status.recv_async().await.unwrap();
                let status: RobotStatus = wire::decode(&sample.payload().to_bytes()).unwrap();
                if condition(&status) {
                    return status;
                }
            }
        })
        .await
    }

    /// Waits until the simulated MCU's state satisfies `condition`.
    async fn sim_where(
        &self,
        what: &str,
        condition: impl Fn(&seatrack_edge::robot::sim::SimSnapshot) -> bool,
    ) {
        let mut watch = self.sim().watch();
        within(what, watch.wait_for(|snapshot| condition(snapshot)))
            .await
            .expect("the simulator runs");
    }

    /// Publishes a command and waits for its ack.
    pub(crate) async fn command(&self, command_id: &str, action: CommandAction) -> CommandAck {
        let commands = command_publisher(&self.pair.connector, &self.robot_id).await;
        let command = command(&self.robot_id, command_id, action);
        commands.put(wire::encode(&command)).await.unwrap();
        within("the ack", async {
            loop {
                let ack: CommandAck =
                    wire::decode(&self.acks.recv_async().await.unwrap().payload().to_bytes())
                        .unwrap();
                if ack.command_id == command_id {
                    return ack;
                }
            }
        })
        .await
    }

    pub(crate) async fn stop(self) {
        self.service.stop().await;
    }
}

fn following(s: &RobotStatus) -> bool {
    s.controller.engaged
        && s.mcu.link == LinkState::Connected
        && s.mcu.mode_in_force == Some(DriveMode::Land)
}

#[tokio::test(flavor = "multi_thread")]
async fn a_lost_mcu_link_stops_driving_and_reconnecting_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let edge = Running::start("sphere-81", config("sphere-81", dir.path())).await;
    // The detector's candidate is auto-locked and followed on land.
    edge.status_where("the robot following its auto-locked target", following)
        .await;

    edge.sim().set_plugged(false).await;
    let lost = edge
        .status_where("a status showing the mcu link lost", |s| {
            s.mcu.link != LinkState::Connected
        })
        .await;
    assert!(
        !lost.controller.engaged,
        "no driving over a lost link: {:?}",
        lost.controller
    );
    assert_eq!(
        (lost.controller.yaw_rate, lost.controller.forward_speed),
        (0.0, 0.0)
    );
    // Without the Pi's frames the MCU's watchdog stops the actuators, as the firmware does.
    edge.sim_where("the mcu watchdog to stop the robot", |s| {
        s.telemetry.watchdog_stopped && s.telemetry.mode_in_force == Mode::Idle
    })
    .await;
    let drives_while_unplugged = edge.sim().snapshot().counters.drives;

    edge.sim().set_plugged(true).await;
    // The link reconnects, the edge asks for its mode again and drives resume.
    edge.sim_where("drives over the new link in the mode the edge wants", |s| {
        s.connected
            && s.counters.drives > drives_while_unplugged
            && s.telemetry.mode_in_force == Mode::Land
            && !s.telemetry.watchdog_stopped
    })
    .await;
    edge.status_where("the robot following again", following)
        .await;
    edge.stop().await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_vanished_camera_is_reported_and_reopened() {
    let dir = tempfile::tempdir().unwrap();
    let (edge, camera) = Running::with_folder_camera("sphere-82", dir.path()).await;
    let unplugged = dir.path().join("unplugged");

    // The camera goes away (its frames can no longer be read or reopened).
    edge.unplug(&camera, &unplugged).await;
    assert!(!Path::new(&camera).exists());

    // It comes back: the edge reopens it by itself.
    std::fs::rename(&unplugged, &camera).unwrap();
    edge.status_where("the camera reconnected and delivering", |s| {
        s.camera == LinkState::Connected && s.rates.capture_fps > 0.0
    })
    .await;
    edge.stop().await;
}

/// A RESUME the MCU link cannot carry out (its cable pulled) is refused, and the
/// stop stays in force, on the edge and, once the link is back, on the MCU: before,
/// the refused resume had already lifted the operator's stop and left the link
/// wanting the moving mode, so the robot moved when the cable came back.
#[tokio::test(flavor = "multi_thread")]
async fn a_refused_resume_leaves_the_stop_in_force() {
    let dir = tempfile::tempdir().unwrap();
    let edge = Running::start("sphere-87", config("sphere-87", dir.path())).await;
    edge.status_where("the robot following its auto-locked target", following)
        .await;
    assert_eq!(
        edge.command("stop-1", CommandAction::Stop).await.outcome,
        AckOutcome::Accepted
    );
    edge.sim().set_plugged(false).await;
    edge.status_where("a status showing the mcu link lost", |s| {
        s.mcu.link != LinkState::Connected
    })
    .await;
    let resume = edge.command("resume-1", CommandAction::Resume).await;
    assert!(
        matches!(resume.outcome, AckOutcome::Rejected { .. }),
        "{:?}",
        resume.outcome
    );
    edge.status_where("the operator's stop still in force", |s| s.operator_stop)
        .await;

    edge.sim().set_plugged(true).await;
    edge.status_where("the link back and reconciled to what it wants", |s| {
        s.mcu.link == LinkState::Connected && s.mcu.reconciled == Some(true)
    })
    .await;
    let after = edge.sim().snapshot();
    assert!(
        after.telemetry.stop_latched || after.telemetry.mode_in_force == Mode::Idle,
        "the mcu took a moving mode after a refused resume: {:?}",
        after.telemetry
    );
    assert!(
        edge.status_where("a status after the reconnect", |_| true)
            .await
            .operator_stop
    );
    edge.stop().await;
}

/// A camera that stops sending frames stops the robot's motion: the controller is
/// stepped once a frame, and the MCU keeps the last drive while the link's
/// heartbeat feeds its watchdog, so before, a robot that was moving when its camera
/// went drove on blind (or spun searching) until it came back.
#[tokio::test(flavor = "multi_thread")]
async fn a_robot_whose_camera_stops_stops_moving() {
    let dir = tempfile::tempdir().unwrap();
    let (edge, camera) = Running::with_folder_camera("sphere-86", dir.path()).await;
    let moving = |s: &seatrack_edge::robot::sim::SimSnapshot| {
        s.drive.yaw_rate != 0.0 || s.drive.forward_speed != 0.0
    };
    edge.sim_where("the robot moving", moving).await;
    edge.unplug(&camera, &dir.path().join("unplugged")).await;
    edge.sim_where("the drive stopped without frames", |s| !moving(s))
        .await;
    edge.stop().await;
}

/// While the camera sends nothing, a region (which starts on the next frame) is
/// refused instead of waiting, and a STOP behind it still acts: the command loop
/// used to wait for the region's answer with no bound, and with no frame coming
/// no later command, STOP included, was ever handled.
#[tokio::test(flavor = "multi_thread")]
async fn while_the_camera_is_gone_a_region_is_refused_and_stop_still_acts() {
    let dir = tempfile::tempdir().unwrap();
    let (edge, camera) = Running::with_folder_camera("sphere-84", dir.path()).await;
    edge.unplug(&camera, &dir.path().join("unplugged")).await;

    let region = CommandAction::SelectRegion {
        bbox_norm: BoxNorm {
            x: 0.4,
            y: 0.4,
            width: 0.2,
            height: 0.2,
        },
    };
    let refused = edge.command("region-1", region).await;
    assert!(
        matches!(
            &refused.outcome,
            AckOutcome::Rejected {
                reason: RejectReason::Unavailable,
                ..
            }
        ),
        "{:?}",
        refused.outcome
    );
    assert_eq!(
        edge.command("stop-1", CommandAction::Stop).await.outcome,
        AckOutcome::Accepted
    );
    edge.sim_where("the mcu stopped", |s| s.telemetry.stop_latched)
        .await;
    edge.stop().await;
}

#[tokio::test(flavor = "multi_thread")]
async fn without_operator_contact_the_robot_stops_until_the_next_command() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = config("sphere-83", dir.path());
    config.safety.stop_after_no_contact_s = Some(3.0);
    let edge = Running::start("sphere-83", config).await;

    // Nobody has sent a command since the start: after 3 s the edge stops the robot.
    let stopped = edge
        .status_where("the no-contact stop", |s| s.safety_stop.is_some())
        .await;
    assert_eq!(stopped.safety_stop, Some(SafetyStop::NoOperatorContact));
    assert!(!stopped.controller.engaged && !stopped.operator_stop);
    edge.sim_where("the mcu stopped", |s| {
        s.telemetry.stop_latched && s.telemetry.mode_in_force == Mode::Idle
    })
    .await;

    // A refused command (a stream scale out of range, which no shore sends) is no
    // contact: the stop stays. Before, it ended the stop and restored the mode.
    let refused = edge
        .command(
            "bad-1",
            CommandAction::SetStream {
                change: StreamChange {
                    max_fps: None,
                    jpeg_quality: None,
                    scale: Some(2.0),
                    max_kbps: None,
                },
            },
        )
        .await;
    assert!(
        matches!(
            refused.outcome,
            AckOutcome::Rejected {
                reason: RejectReason::InvalidArgument,
                ..
            }
        ),
        "{:?}",
        refused.outcome
    );
    let after = edge
        .status_where("a status after the refusal", |s| {
            s.sent_at_us > refused.acked_at_us
        })
        .await;
    assert_eq!(after.safety_stop, Some(SafetyStop::NoOperatorContact));
    assert!(!after.controller.engaged);

    // An accepted command is contact: the stop ends and the robot follows again.
    let change = StreamChange {
        max_fps: None,
        jpeg_quality: None,
        scale: None,
        max_kbps: None,
    };
    assert_eq!(
        edge.command("hello-1", CommandAction::SetStream { change })
            .await
            .outcome,
        AckOutcome::Accepted
    );
    let resumed = edge
        .status_where("the robot following after the contact", |s| {
            s.safety_stop.is_none() && following(s)
        })
        .await;
    assert!(!resumed.operator_stop);
    edge.sim_where("the mcu driving again", |s| {
        !s.telemetry.stop_latched && s.telemetry.mode_in_force == Mode::Land
    })
    .await;

    // Quiet again: stopped again.
    edge.status_where("the no-contact stop again", |s| {
        s.safety_stop == Some(SafetyStop::NoOperatorContact) && !s.controller.engaged
    })
    .await;
    edge.stop().await;
}

/// A command on this robot's key that names another robot is refused as stale,
/// and the ack is this robot's own: before, it carried the other robot's id, which
/// the shore refuses on this robot's key (so nobody was answered, and this robot
/// was counted for it).
#[tokio::test(flavor = "multi_thread")]
async fn a_command_for_another_robot_is_refused_in_this_robots_name() {
    let dir = tempfile::tempdir().unwrap();
    let edge = Running::start("sphere-84", config("sphere-84", dir.path())).await;
    let commands = command_publisher(&edge.pair.connector, &edge.robot_id).await;
    let other = RobotId::new("sphere-85").unwrap();
    let foreign = command(&other, "foreign-1", CommandAction::Stop);
    commands.put(wire::encode(&foreign)).await.unwrap();
    let ack = within("the ack", async {
        loop {
            let ack: CommandAck =
                wire::decode(&edge.acks.recv_async().await.unwrap().payload().to_bytes()).unwrap();
            if ack.command_id == "foreign-1" {
                return ack;
            }
        }
    })
    .await;
    assert_eq!(ack.robot_id, edge.robot_id);
    assert!(
        matches!(
            ack.outcome,
            AckOutcome::Rejected {
                reason: RejectReason::StaleCommand,
                ..
            }
        ),
        "{:?}",
        ack.outcome
    );
    edge.stop().await;
}
