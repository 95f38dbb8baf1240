//! `seatrack demo`: a whole system in one process on loopback.
//!
//! Today (foundation) it opens a "robot" and a "shore" Zenoh session on loopback,
//! publishes one of each wire message from the robot side and prints what the shore
//! side decodes. It grows into the full demo (shore, dashboard and three simulated
//! robots) as the edge and shore land.

use std::time::Duration;

use anyhow::Context;
use seatrack_common::keys::{RobotId, RobotKey, Topic};
use seatrack_common::session::ZenohSettings;
use seatrack_common::wire::{self, Command, CommandAck, RobotStatus, TrackUpdate, WireMessage, examples};

/// Flags of `seatrack demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Loopback TCP port the demo's Zenoh peers meet on
    #[arg(long, default_value_t = 17447)]
    pub zenoh_port: u16,
}

pub async fn run(args: DemoArgs) -> anyhow::Result<()> {
    let endpoint = format!("tcp/127.0.0.1:{}", args.zenoh_port);
    let robot = zenoh::open(ZenohSettings::loopback(vec![endpoint.clone()], vec![]).to_config()?)
        .await
        .map_err(|e| anyhow::anyhow!("cannot open the robot's zenoh session on {endpoint}: {e}"))?;
    let shore = zenoh::open(ZenohSettings::loopback(vec![], vec![endpoint.clone()]).to_config()?)
        .await
        .map_err(|e| anyhow::anyhow!("cannot open the shore's zenoh session: {e}"))?;
    let fleet = shore
        .declare_subscriber(seatrack_common::keys::fleet())
        .await
        .map_err(|e| anyhow::anyhow!("cannot subscribe: {e}"))?;
    tracing::info!(%endpoint, "robot and shore sessions up on loopback");

    let robot_id = RobotId::new("sphere-01")?;
    let sent = [
        (Topic::Status, example::<RobotStatus>("RobotStatus")?),
        (Topic::Tracks, example::<TrackUpdate>("TrackUpdate")?),
        (Topic::Cmd, example::<Command>("Command:select_track")?),
        (Topic::Ack, example::<CommandAck>("CommandAck:accepted")?),
    ];
    let publisher = robot
        .declare_publisher(robot_id.key(Topic::Status).to_string())
        .await
        .map_err(|e| anyhow::anyhow!("cannot declare a publisher: {e}"))?;
    tokio::time::timeout(Duration::from_secs(5), async {
        while !publisher.matching_status().await.map(|s| s.matching()).unwrap_or(false) {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await
    .context("the shore session never matched the robot's publisher")?;

    for (topic, payload) in &sent {
        robot
            .put(robot_id.key(*topic).to_string(), payload.clone())
            .await
            .map_err(|e| anyhow::anyhow!("put failed: {e}"))?;
    }
    for _ in &sent {
        let sample = tokio::time::timeout(Duration::from_secs(5), fleet.recv_async())
            .await
            .context("no message reached the shore within 5 s")?
            .map_err(|e| anyhow::anyhow!("subscriber closed: {e}"))?;
        let key: RobotKey = sample.key_expr().as_str().parse()?;
        let bytes = sample.payload().to_bytes();
        let summary = describe(key.topic, &bytes);
        println!("shore <- {key}: {summary}");
    }
    println!("wire check passed: every message decoded on the shore side");
    Ok(())
}

fn example<T: WireMessage>(name: &str) -> anyhow::Result<Vec<u8>> {
    let json = examples::get(name).with_context(|| format!("docs/protocol.md has no {name} example"))?;
    let message: T = wire::decode(json.as_bytes())?;
    Ok(wire::encode(&message))
}

fn describe(topic: Topic, bytes: &[u8]) -> String {
    let result = match topic {
        Topic::Tracks => wire::decode::<TrackUpdate>(bytes)
            .map(|u| format!("frame {} with {} tracks, locked {:?}", u.frame_seq, u.tracks.len(), u.locked_track_id)),
        Topic::Status => wire::decode::<RobotStatus>(bytes)
            .map(|s| format!("mode {:?}, camera {:?}, mcu {:?}", s.mode, s.camera, s.mcu.link)),
        Topic::Cmd => wire::decode::<Command>(bytes).map(|c| format!("{:?} from {}", c.action, c.issued_by)),
        Topic::Ack => wire::decode::<CommandAck>(bytes).map(|a| format!("{} {:?}", a.command_id, a.outcome)),
        other => return format!("{} bytes on {}", bytes.len(), other.as_str()),
    };
    result.unwrap_or_else(|e| format!("refused: {e}"))
}
