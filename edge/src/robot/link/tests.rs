//! Tests of the Pi side of the link against the simulated MCU, on tokio's paused
//! clock: acks, nacks, heartbeats feeding the watchdog, reconnecting, stop on shutdown.

use std::sync::Arc;
use std::time::Duration;

use tokio::time::timeout;
use tokio_util::sync::CancellationToken;

use super::*;
use crate::robot::mcu::{Drive, Faults, Mode, NackReason};
use crate::robot::sim::{self, SimConfig, SimSnapshot};
use crate::robot::transport::{ChannelConnector, channel_pair};

const LIMIT: Duration = Duration::from_secs(10);

async fn wait_sim(
    sim: &sim::SimHandle,
    what: &str,
    pred: impl FnMut(&SimSnapshot) -> bool,
) -> SimSnapshot {
    let mut watch = sim.watch();
    timeout(LIMIT, watch.wait_for(pred))
        .await
        .unwrap_or_else(|_| panic!("timed out waiting for {what}"))
        .expect("simulator running")
        .clone()
}

#[tokio::test(start_paused = true)]
async fn link_drives_the_simulator_reconnects_and_stops_on_shutdown() {
    let cancel = CancellationToken::new();
    let (connector, supply) = ChannelConnector::new("link-test");
    let (pi_end, mcu_end) = channel_pair("first");
    supply
        .send(Box::new(pi_end))
        .await
        .expect("supply a transport");
    let sim = sim::spawn(
        Some(Box::new(mcu_end)),
        SimConfig::default(),
        cancel.child_token(),
    );
    let link_cancel = cancel.child_token();
    let (link, task) = McuLink::spawn(
        Arc::new(connector),
        LinkConfig::default(),
        link_cancel.clone(),
    );

    timeout(LIMIT, link.set_mode(Mode::Land))
        .await
        .expect("ack in time")
        .expect("mode acked");
    link.drive(Drive {
        yaw_rate: 0.0,
        forward_speed: 1.0,
        max_yaw_rate_dps: 60.0,
        max_speed_mps: 0.3,
    });
    let moving = wait_sim(&sim, "the robot to move", |s| {
        s.telemetry.forward_speed_mps > 0.2
    })
    .await;
    assert_eq!(moving.telemetry.mode_in_force, Mode::Land);

    // Heartbeats alone keep the watchdog from firing for 3 s of no other traffic.
    tokio::time::sleep(Duration::from_secs(3)).await; // virtual time: the paused clock advances at once
    let alive = sim.snapshot();
    assert!(
        alive.watchdog_fired_at.is_none(),
        "watchdog fired with heartbeats flowing"
    );
    assert!(alive.counters.heartbeats >= 29, "{:?}", alive.counters);
    let mut status = link.status();
    let heard = timeout(LIMIT, status.wait_for(|s| s.telemetry.is_some()))
        .await
        .expect("telemetry in time");
    assert_eq!(
        heard
            .expect("link running")
            .telemetry
            .map(|t| t.mode_in_force),
        Some(Mode::Land)
    );

    // A fault makes the MCU refuse water mode, with the reason.
    sim.set_faults(Faults(Faults::JET_1)).await;
    let refused = timeout(LIMIT, link.set_mode(Mode::Water))
        .await
        .expect("answer in time");
    assert_eq!(refused, Err(LinkError::Nack(NackReason::Refused)));
    sim.set_faults(Faults::default()).await;

    // The device goes away (the MCU end is replaced) and comes back.
    let (pi_end, mcu_end) = channel_pair("second");
    sim.attach(Box::new(mcu_end)).await; // drops the first transport: the link sees it closed
    supply
        .send(Box::new(pi_end))
        .await
        .expect("supply a second transport");
    // (A watch guard must not live across an await: the link's writer would block on it.)
    let reconnected = timeout(LIMIT, status.wait_for(|s| s.connected && s.reconnects == 1))
        .await
        .expect("reconnect in time")
        .is_ok();
    assert!(reconnected);
    timeout(LIMIT, link.set_mode(Mode::Water))
        .await
        .expect("ack in time")
        .expect("mode acked after reconnect");
    wait_sim(&sim, "water mode", |s| {
        s.telemetry.mode_in_force == Mode::Water
    })
    .await;

    // Shutdown sends Stop before letting go.
    link_cancel.cancel();
    timeout(LIMIT, task)
        .await
        .expect("link ends in time")
        .expect("link task");
    let stopped = wait_sim(&sim, "the stop", |s| s.telemetry.stop_latched).await;
    assert_eq!(stopped.telemetry.mode_in_force, Mode::Idle);
    assert!(
        stopped.watchdog_fired_at.is_none(),
        "stopped by the Stop, not by the watchdog"
    );
    cancel.cancel();
}

#[tokio::test(start_paused = true)]
async fn requests_fail_clearly_without_a_device_and_without_an_ack() {
    let cancel = CancellationToken::new();
    // No transport ever supplied: requests get NotConnected.
    let (connector, _supply) = ChannelConnector::new("never");
    let (link, _task) = McuLink::spawn(
        Arc::new(connector),
        LinkConfig::default(),
        cancel.child_token(),
    );
    assert_eq!(
        timeout(LIMIT, link.set_mode(Mode::Land))
            .await
            .expect("answer"),
        Err(LinkError::NotConnected)
    );

    // A device that never answers: the request is resent, then fails.
    let (connector, supply) = ChannelConnector::new("mute");
    let (pi_end, _mute_end) = channel_pair("mute");
    supply.send(Box::new(pi_end)).await.expect("supply");
    let config = LinkConfig::default();
    let (link, _task) = McuLink::spawn(Arc::new(connector), config.clone(), cancel.child_token());
    let mut status = link.status();
    timeout(LIMIT, status.wait_for(|s| s.connected))
        .await
        .expect("connects")
        .expect("running");
    let answer = timeout(LIMIT, link.stop()).await.expect("answer in time");
    assert_eq!(
        answer,
        Err(LinkError::NoAck {
            attempts: config.attempts
        })
    );
    cancel.cancel();
}

#[test]
fn pi_endpoint_numbers_frames_and_decodes_replies() {
    let mut pi = PiEndpoint::new();
    let mut out = Vec::new();
    assert_eq!(pi.encode(&Message::Stop, &mut out), 0);
    assert_eq!(pi.encode(&Message::Stop, &mut out), 1);
    assert_eq!(count_frames(&out), 2);
    let mut reply = vec![0x00];
    mcu::encode(
        9,
        &Message::Ack {
            seq: 1,
            message_type: 4,
        },
        &mut reply,
    );
    reply.extend_from_slice(&[0x42, 0x00]);
    let mut events = Vec::new();
    pi.receive(&reply, &mut events);
    assert_eq!(events.len(), 2, "{events:?}");
    assert_eq!(
        events[0],
        McuEvent::Ack {
            seq: 1,
            message_type: 4
        }
    );
    assert!(matches!(events[1], McuEvent::Bad(_)));
    assert_eq!(pi.decoder_stats().bad_frames, 1);
}
