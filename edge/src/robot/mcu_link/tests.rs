//! Tests of the Pi side of the link against the simulated MCU, on tokio's paused
//! clock: acks, nacks, heartbeats feeding the watchdog, reconnecting, stop on shutdown.

use std::sync::Arc;
use std::time::Duration;

use tokio::time::timeout;
use tokio_util::sync::CancellationToken;

use super::supervisor::went_backwards;
use super::task::count_frames;
use super::*;
use crate::robot::mcu::{Drive, Faults, Mode, NackReason};
use crate::robot::sim::{self, Fault, SimConfig, SimSnapshot};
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
        McuLinkConfig::default(),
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
    assert_eq!(refused, Err(McuLinkError::Nack(NackReason::Refused)));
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
        McuLinkConfig::default(),
        cancel.child_token(),
    );
    assert_eq!(
        timeout(LIMIT, link.set_mode(Mode::Land))
            .await
            .expect("answer"),
        Err(McuLinkError::NotConnected)
    );

    // A device that never answers: the link goes unresponsive within the silence
    // timeout, and the request waiting for an ack is answered so.
    let (connector, supply) = ChannelConnector::new("mute");
    let (pi_end, _mute_end) = channel_pair("mute");
    supply.send(Box::new(pi_end)).await.expect("supply");
    let config = McuLinkConfig::default();
    let (link, _task) = McuLink::spawn(Arc::new(connector), config.clone(), cancel.child_token());
    let mut status = link.status();
    timeout(LIMIT, status.wait_for(|s| s.connected))
        .await
        .expect("connects")
        .expect("running");
    let answer = timeout(LIMIT, link.stop()).await.expect("answer in time");
    assert_eq!(answer, Err(McuLinkError::Unresponsive));
    assert_eq!(status.borrow().health, Health::Unresponsive);
    // While it is, requests are refused at once.
    let answer = timeout(LIMIT, link.set_mode(Mode::Land))
        .await
        .expect("answer in time");
    assert_eq!(answer, Err(McuLinkError::Unresponsive));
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
        McuEvent::Received(Message::Ack {
            seq: 1,
            message_type: 4
        })
    );
    assert!(matches!(events[1], McuEvent::Bad(_)));
    assert_eq!(pi.decoder_stats().bad_frames, 1);

    // Every type the MCU sends is received as it is; a command echoed back is not.
    let messages = [
        Message::Heartbeat { uptime_ms: 7 },
        Message::Nack {
            seq: 2,
            message_type: 3,
            reason: NackReason::Refused,
        },
        Message::Stop,
        Message::SetMode(Mode::Water),
    ];
    let mut reply = Vec::new();
    for message in &messages {
        mcu::encode(10, message, &mut reply);
    }
    events.clear();
    pi.receive(&reply, &mut events);
    assert_eq!(
        events,
        [
            McuEvent::Received(messages[0]),
            McuEvent::Received(messages[1]),
            McuEvent::Unexpected(messages[2]),
            McuEvent::Unexpected(messages[3]),
        ]
    );
}

// ---------------------------------------------------------------------------
// Supervision: silence, reboot, refusal (paused clock, the simulator over a channel)

/// A link to a simulator that it can reopen as often as it likes.
struct Rig {
    sim: sim::SimHandle,
    link: McuLink,
    cancel: CancellationToken,
}

fn rig() -> Rig {
    let cancel = CancellationToken::new();
    let sim = sim::spawn(None, SimConfig::default(), cancel.child_token());
    let connector = sim::SimConnector::new(sim.probe());
    let (link, _task) = McuLink::spawn(
        Arc::new(connector),
        McuLinkConfig::default(),
        cancel.child_token(),
    );
    Rig { sim, link, cancel }
}

const AHEAD: Drive = Drive {
    yaw_rate: 0.1,
    forward_speed: 0.5,
    max_yaw_rate_dps: 60.0,
    max_speed_mps: 0.8,
};

/// One frame period of the camera, during which the vision thread makes one Drive.
const FRAME: Duration = Duration::from_millis(33);

impl Rig {
    /// Plays the camera (a Drive every 33 ms of virtual time) until the link's status
    /// satisfies `pred`; returns that status.
    async fn drive_until(
        &self,
        what: &str,
        pred: impl Fn(&McuLinkStatus) -> bool,
    ) -> McuLinkStatus {
        let mut status = self.link.status();
        let found = timeout(LIMIT, async {
            loop {
                self.link.drive(AHEAD);
                if let Ok(found) = timeout(FRAME, status.wait_for(|s| pred(s))).await {
                    return found.expect("link running").clone();
                }
            }
        })
        .await;
        found.unwrap_or_else(|_| panic!("timed out waiting for {what}"))
    }

    /// Plays the camera for `span` of virtual time.
    async fn drive_for(&self, span: Duration) -> McuLinkStatus {
        let until = Instant::now() + span;
        while Instant::now() < until {
            self.link.drive(AHEAD);
            tokio::time::sleep(FRAME).await; // one camera frame of virtual time
        }
        self.link.status().borrow().clone()
    }
}

#[tokio::test(start_paused = true)]
async fn a_silent_mcu_is_unresponsive_within_the_timeout_and_gets_no_drive() {
    let rig = rig();
    timeout(LIMIT, rig.link.set_mode(Mode::Land))
        .await
        .expect("ack in time")
        .expect("land");
    rig.drive_until("drives flowing", |s| s.drives_sent >= 5)
        .await;

    rig.sim.inject(Fault::Silent, true).await;
    let noticed = rig
        .drive_until("unresponsive", |s| s.health == Health::Unresponsive)
        .await;
    let silence = Instant::now() - noticed.last_valid_at.expect("heard before");
    assert!(
        silence >= DEFAULT_SILENCE_TIMEOUT && silence <= Duration::from_millis(500),
        "unresponsive after {silence:?} of silence"
    );
    assert!(!noticed.drive_allowed);
    assert_eq!(
        noticed.to_wire().health,
        Some(seatrack_common::wire::McuHealth::Unresponsive)
    );
    let sent = noticed.drives_sent;

    // Three seconds of the camera asking to drive: nothing goes out, the device is reopened.
    let later = rig.drive_for(Duration::from_secs(3)).await;
    assert_eq!(later.health, Health::Unresponsive);
    assert_eq!(later.drives_sent, sent, "no drive while unresponsive");
    assert!(later.drives_refused >= 80, "{later:?}");
    assert!(later.reopens >= 1, "{later:?}");
    let mcu = rig.sim.snapshot();
    assert_eq!(
        mcu.counters.drives, sent,
        "the mcu received every drive sent, none after"
    );
    assert!(
        mcu.telemetry.stop_latched && mcu.telemetry.mode_in_force == Mode::Idle,
        "the link stopped the mcu it could not hear: {:?}",
        mcu.telemetry
    );

    // It answers again: re-armed (the latched stop released), then drives again.
    rig.sim.inject(Fault::Silent, false).await;
    let back = rig
        .drive_until("driving again", |s| {
            s.health == Health::Connected && s.reconciled && s.drives_sent > sent
        })
        .await;
    assert!(back.drive_allowed);
    let mcu = rig.sim.snapshot();
    assert_eq!(mcu.telemetry.mode_in_force, Mode::Land);
    assert!(!mcu.telemetry.stop_latched);
    rig.cancel.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_rebooted_mcu_is_re_armed_within_a_second_and_driven_only_after_the_ack() {
    let rig = rig();
    timeout(LIMIT, rig.link.set_mode(Mode::Land))
        .await
        .expect("ack in time")
        .expect("land");
    rig.drive_until("drives flowing", |s| s.drives_sent >= 5)
        .await;
    let before = rig.sim.snapshot().counters;

    rig.sim.inject(Fault::Reboot, true).await;
    let rebooted_at = Instant::now();
    let back = rig
        .drive_until("the wanted mode back after the reboot", |s| {
            s.reboots == 1 && s.reconciled && s.health == Health::Connected
        })
        .await;
    let took = Instant::now() - rebooted_at;
    // Its first Telemetry comes within 100 ms of the reboot; 1 s is the target from it.
    assert!(
        took <= Duration::from_millis(1100),
        "back in land after {took:?}"
    );
    let mcu = rig.sim.snapshot();
    assert_eq!(mcu.telemetry.mode_in_force, Mode::Land);
    assert_eq!(mcu.counters.reboots, 1);
    // Only drives already on their way when it rebooted reached the idle mcu (its
    // first telemetry is at most 100 ms = 4 camera frames after the reboot).
    let discarded = mcu.counters.drives_discarded - before.drives_discarded;
    assert!(
        discarded <= 4,
        "{discarded} drives reached the rebooted mcu"
    );

    // From the Ack on, drives flow and the mcu takes every one.
    let later = rig
        .drive_until("more drives", |s| s.drives_sent >= back.drives_sent + 10)
        .await;
    let mcu = rig.sim.snapshot();
    assert_eq!(
        mcu.counters.drives_discarded - before.drives_discarded,
        discarded,
        "no drive reached an idle mcu after the ack"
    );
    assert!(mcu.telemetry.forward_speed_mps > 0.0);
    assert_eq!(later.to_wire().reboots, 1);
    rig.cancel.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_refused_mode_is_retried_with_back_off_and_nothing_drives_meanwhile() {
    let rig = rig();
    timeout(LIMIT, rig.link.set_mode(Mode::Land))
        .await
        .expect("ack in time")
        .expect("land");
    rig.drive_until("drives flowing", |s| s.drives_sent >= 5)
        .await;
    rig.sim.inject(Fault::Refuse(Mode::Water), true).await;
    let answer = timeout(LIMIT, rig.link.set_mode(Mode::Water))
        .await
        .expect("answer in time");
    assert_eq!(answer, Err(McuLinkError::Nack(NackReason::Refused)));
    let sent = rig.link.status().borrow().drives_sent;

    // Ten seconds of refusals: retried forever with back-off (250 ms doubling to 2 s:
    // about 8 attempts, not the ~1000 a retry per frame would make), each counted.
    let later = rig.drive_for(Duration::from_secs(10)).await;
    assert!(
        (5..=9).contains(&later.mode_failures),
        "{} failed attempts in 10 s",
        later.mode_failures
    );
    assert_eq!(
        later.last_mode_error,
        Some(McuLinkError::Nack(NackReason::Refused))
    );
    assert_eq!(later.wanted, Wanted::Mode(Mode::Water));
    assert!(!later.reconciled);
    assert_eq!(
        later.drives_sent, sent,
        "no drive while the mcu is in land and the edge wants water"
    );
    let wire = later.to_wire();
    assert_eq!(
        wire.mode_wanted,
        Some(seatrack_common::wire::DriveMode::Water)
    );
    assert_eq!(wire.reconciled, Some(false));
    assert_eq!(wire.mode_failures, later.mode_failures);
    assert!(
        wire.last_mode_error
            .as_deref()
            .is_some_and(|e| e.contains("refused")),
        "{wire:?}"
    );
    let mcu = rig.sim.snapshot();
    assert_eq!(mcu.counters.drives, sent);
    assert_eq!(mcu.telemetry.mode_in_force, Mode::Land);

    // The fault clears: the next attempt (at most 2 s away) takes, and drives resume.
    rig.sim.inject(Fault::Refuse(Mode::Water), false).await;
    let back = rig
        .drive_until("water in force", |s| s.reconciled && s.drives_sent > sent)
        .await;
    assert_eq!(back.last_mode_error, None);
    assert_eq!(rig.sim.snapshot().telemetry.mode_in_force, Mode::Water);
    rig.cancel.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_stop_wins_over_a_mode_attempt_and_a_latched_stop_is_shown() {
    let rig = rig();
    timeout(LIMIT, rig.link.set_mode(Mode::Land))
        .await
        .expect("ack in time")
        .expect("land");
    rig.sim.inject(Fault::Refuse(Mode::Water), true).await;
    rig.link.want_mode(Mode::Water); // refused, retried in the background
    timeout(LIMIT, rig.link.stop())
        .await
        .expect("ack in time")
        .expect("stop acked");
    let status = rig
        .drive_until("the stop shown", |s| {
            s.telemetry.is_some_and(|t| t.stop_latched)
        })
        .await;
    assert_eq!(status.wanted, Wanted::Stopped);
    assert!(status.reconciled && !status.drive_allowed);
    let wire = status.to_wire();
    assert_eq!((wire.stop_latched, wire.mode_wanted), (Some(true), None));
    // No SetMode releases the stop on its own: it stays latched.
    let later = rig.drive_for(Duration::from_secs(2)).await;
    assert!(later.telemetry.is_some_and(|t| t.stop_latched));
    assert_eq!(later.drives_sent, status.drives_sent);
    rig.cancel.cancel();
}

/// The supervision alone: an MCU that talks but never acks gets each attempt sent
/// three times, 150 ms apart, then a failure and back-off.
#[test]
fn supervisor_resends_fails_and_backs_off_without_an_ack() {
    let config = McuLinkConfig::default();
    let t0 = Instant::now();
    let mut supervisor = Supervisor::new(config.clone(), t0);
    let mut pi = PiEndpoint::new();
    let mut out = Vec::new();
    supervisor.on_connect(t0, &mut pi, &mut out);
    let mut sends = Vec::new();
    let mut uptime_ms = 1000;
    let mut t = t0;
    while t < t0 + Duration::from_millis(1500) {
        // The MCU is alive (heartbeats) but ignores SetMode.
        supervisor.on_event(&McuEvent::Received(Message::Heartbeat { uptime_ms }), t);
        out.clear();
        assert_eq!(supervisor.poll(t, &mut pi, &mut out), Flow::Continue);
        if count_frames(&out) > 0 {
            sends.push(t - t0);
        }
        t += Duration::from_millis(10);
        uptime_ms += 10;
    }
    let ms = |v: u64| Duration::from_millis(v);
    // Attempt 1: 0, 150, 300; fails at 450; back-off 250 ms; attempt 2: 700, 850, 1000;
    // fails at 1150; back-off 500 ms: attempt 3 at 1650.
    assert_eq!(
        sends,
        vec![ms(0), ms(150), ms(300), ms(700), ms(850), ms(1000)]
    );
    assert_eq!(supervisor.mode_failures, 2);
    assert_eq!(
        supervisor.last_mode_error,
        Some(McuLinkError::NoAck { attempts: 3 })
    );
    assert_eq!(supervisor.health(), Health::Connected);
    assert!(!supervisor.drive_allowed());
}

#[test]
fn uptime_going_backwards_is_a_reboot_but_a_wrap_is_not() {
    assert!(went_backwards(5_000, 0));
    assert!(went_backwards(u32::MAX - 1, u32::MAX - 2));
    assert!(!went_backwards(0, 5_000));
    assert!(!went_backwards(5_000, 5_000));
    assert!(!went_backwards(u32::MAX - 10, 3), "a wrap");
    assert!(
        went_backwards(u32::MAX - 10, 120_000),
        "too far past the wrap"
    );
}
