//! MCU link supervision end to end over a real pseudo-terminal: the simulator on the
//! master end with injected faults (as `seatrack mcu-sim --pty --fault ...` runs it),
//! the edge's serial transport on the slave, and Drive frames counted on the pty
//! side. Silence, reboot and a refused mode, plus the simulator's three spec fixes
//! spoken as raw bytes over the pty, as the issue's independent peer did.

use std::sync::Arc;
use std::time::Duration;

use seatrack_edge::robot::CancellationToken;
use seatrack_edge::robot::mcu::{self, Decoded, Decoder, Drive, Message, Mode, NackReason};
use seatrack_edge::robot::mcu_link::{Health, McuLink, McuLinkError, McuLinkStatus, Wanted};
use seatrack_edge::robot::sim::{self, Fault, PtySim, SimConfig, SimSnapshot};
use seatrack_edge::robot::transport::{Connector, DEFAULT_BAUD, SerialConnector, Transport};
use seatrack_tests::within;
use tokio::sync::watch;
use tokio::task::JoinHandle;

const AHEAD: Drive = Drive {
    yaw_rate: 0.2,
    forward_speed: 0.5,
    max_yaw_rate_dps: 60.0,
    max_speed_mps: 0.8,
};

/// The simulator on a pty, the link on its slave, and a camera making a Drive every
/// 33 ms (as the vision thread does) until the rig is dropped.
struct Rig {
    pty: PtySim,
    link: McuLink,
    status: watch::Receiver<McuLinkStatus>,
    camera: JoinHandle<()>,
    cancel: CancellationToken,
}

impl Drop for Rig {
    fn drop(&mut self) {
        self.camera.abort();
        self.cancel.cancel();
    }
}

async fn rig() -> Rig {
    let cancel = CancellationToken::new();
    let pty = sim::spawn_on_pty(SimConfig::default(), cancel.child_token()).expect("open a pty");
    let connector = SerialConnector::new(&pty.device, DEFAULT_BAUD);
    let (link, _task) = McuLink::spawn(
        Arc::new(connector),
        Default::default(),
        cancel.child_token(),
    );
    let camera = {
        let link = link.clone();
        tokio::spawn(async move {
            let mut frames = tokio::time::interval(Duration::from_millis(33));
            loop {
                frames.tick().await;
                link.drive(AHEAD);
            }
        })
    };
    let status = link.status();
    let rig = Rig {
        pty,
        link,
        status,
        camera,
        cancel,
    };
    within("land mode over the pty", rig.link.set_mode(Mode::Land))
        .await
        .expect("land acked");
    rig.link_where("drives flowing", |s| s.drives_sent >= 5)
        .await;
    rig
}

impl Rig {
    async fn link_where(
        &self,
        what: &str,
        pred: impl FnMut(&McuLinkStatus) -> bool,
    ) -> McuLinkStatus {
        let mut status = self.status.clone();
        within(what, status.wait_for(pred))
            .await
            .expect("link running")
            .clone()
    }

    async fn mcu_where(&self, what: &str, pred: impl FnMut(&SimSnapshot) -> bool) -> SimSnapshot {
        let mut watch = self.pty.handle.watch();
        within(what, watch.wait_for(pred))
            .await
            .expect("simulator running")
            .clone()
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn silence_over_a_pty_is_unresponsive_and_no_drive_is_sent_while_it_lasts() {
    let rig = rig().await;
    rig.pty.handle.inject(Fault::Silent, true).await;
    let noticed = rig
        .link_where("unresponsive", |s| s.health == Health::Unresponsive)
        .await;
    let sent = noticed.drives_sent;
    // Past a reopen of the device (2 s of silence), the camera still asking to drive.
    let reopened = rig
        .link_where("the device reopened", |s| s.reopens >= 1 && s.connected)
        .await;
    assert_eq!(reopened.health, Health::Unresponsive);
    assert_eq!(reopened.drives_sent, sent, "the link sent no drive");
    assert!(reopened.drives_refused > noticed.drives_refused);
    // Counted on the pty side: the mcu got exactly the drives sent before the silence
    // was noticed, and the Stop the link sent when it was.
    let mcu = rig
        .mcu_where("the stop the link sent", |s| s.telemetry.stop_latched)
        .await;
    assert_eq!(mcu.counters.drives, sent);
    assert_eq!(mcu.telemetry.mode_in_force, Mode::Idle);

    rig.pty.handle.inject(Fault::Silent, false).await;
    let back = rig
        .link_where("driving again", |s| {
            s.health == Health::Connected && s.reconciled && s.drives_sent > sent
        })
        .await;
    let mcu = rig
        .mcu_where("drives arriving again", |s| s.counters.drives > sent)
        .await;
    assert_eq!(mcu.telemetry.mode_in_force, Mode::Land);
    assert!(!mcu.telemetry.stop_latched);
    assert!(back.drive_allowed);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_reboot_over_a_pty_is_seen_re_armed_and_driven_only_after_the_ack() {
    let rig = rig().await;
    rig.pty.handle.inject(Fault::Reboot, true).await;
    let back = rig
        .link_where("land again after the reboot", |s| {
            s.reboots == 1 && s.reconciled && s.health == Health::Connected
        })
        .await;
    let mcu = rig
        .mcu_where("land in force", |s| s.telemetry.mode_in_force == Mode::Land)
        .await;
    assert_eq!(mcu.counters.reboots, 1);
    let discarded = mcu.counters.drives_discarded;
    // From the Ack on the mcu takes every drive: none more reaches it in idle.
    let later = rig
        .mcu_where("twenty more drives", |s| {
            s.counters.drives >= mcu.counters.drives + 20
        })
        .await;
    assert_eq!(later.counters.drives_discarded, discarded);
    assert!(later.telemetry.forward_speed_mps > 0.0);
    assert_eq!(back.to_wire().reboots, 1);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_refused_mode_over_a_pty_is_retried_shown_and_never_driven_in_another_mode() {
    let rig = rig().await;
    rig.pty
        .handle
        .inject(Fault::Refuse(Mode::Water), true)
        .await;
    let answer = within("the refusal", rig.link.set_mode(Mode::Water)).await;
    assert_eq!(answer, Err(McuLinkError::Nack(NackReason::Refused)));
    let sent = rig.status.borrow().drives_sent;
    let retried = rig
        .link_where("three failed attempts", |s| s.mode_failures >= 3)
        .await;
    assert_eq!(retried.wanted, Wanted::Mode(Mode::Water));
    assert_eq!(retried.drives_sent, sent, "no drive while land is in force");
    let wire = retried.to_wire();
    assert_eq!(wire.reconciled, Some(false));
    assert!(wire.last_mode_error.is_some_and(|e| e.contains("refused")));
    let mcu = rig.pty.handle.snapshot();
    assert_eq!(mcu.counters.drives, sent);
    assert_eq!(mcu.telemetry.mode_in_force, Mode::Land);

    rig.pty
        .handle
        .inject(Fault::Refuse(Mode::Water), false)
        .await;
    rig.link_where("water in force and driving", |s| {
        s.reconciled && s.drives_sent > sent
    })
    .await;
    rig.mcu_where("drives in water", |s| {
        s.telemetry.mode_in_force == Mode::Water && s.counters.drives > sent
    })
    .await;
}

// ---------------------------------------------------------------------------
// The simulator's spec fixes, as raw bytes over the pty

struct RawPi {
    transport: Box<dyn Transport>,
    decoder: Decoder,
}

impl RawPi {
    async fn send_hex(&mut self, raw_hex: &str) {
        let raw: Vec<u8> = raw_hex
            .split_whitespace()
            .map(|b| u8::from_str_radix(b, 16).expect("hex"))
            .collect();
        let mut wire = vec![mcu::DELIMITER];
        mcu::cobs_encode(&raw, &mut wire);
        wire.push(mcu::DELIMITER);
        within("a write to the pty", self.transport.send(&wire))
            .await
            .expect("written");
    }

    async fn send(&mut self, seq: u16, message: Message) {
        let wire = mcu::encode_to_vec(seq, &message);
        within("a write to the pty", self.transport.send(&wire))
            .await
            .expect("written");
    }

    async fn next(&mut self, pick: impl Fn(&Message) -> bool) -> Message {
        let mut buf = [0u8; 256];
        within("a frame from the mcu", async {
            loop {
                match self.decoder.next_frame() {
                    Decoded::Frame(frame) if pick(&frame.message) => return frame.message,
                    Decoded::Frame(_) | Decoded::Bad(_) => {}
                    Decoded::Incomplete => {
                        let n = self.transport.recv(&mut buf).await.expect("read the pty");
                        self.decoder.push(&buf[..n]);
                    }
                }
            }
        })
        .await
    }

    async fn telemetry(&mut self, pick: impl Fn(&mcu::Telemetry) -> bool) -> mcu::Telemetry {
        match self
            .next(|m| matches!(m, Message::Telemetry(t) if pick(t)))
            .await
        {
            Message::Telemetry(t) => t,
            _ => unreachable!("picked telemetry"),
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn the_simulator_follows_the_spec_where_the_issue_found_it_did_not() {
    let cancel = CancellationToken::new();
    let pty = sim::spawn_on_pty(SimConfig::default(), cancel.child_token()).expect("open a pty");
    let connector = SerialConnector::new(&pty.device, DEFAULT_BAUD);
    let transport = within("open the pty slave", connector.connect())
        .await
        .expect("opened");
    let mut pi = RawPi {
        transport,
        decoder: Decoder::new(),
    };

    // 1. A Nacked frame is not a receive error: Stop with a 1-byte payload.
    pi.send_hex("01 04 08 01 01 01 55 53").await;
    let nack = pi.next(|m| matches!(m, Message::Nack { .. })).await;
    assert_eq!(
        nack,
        Message::Nack {
            seq: 0x0108,
            message_type: 0x04,
            reason: NackReason::BadLength
        }
    );
    // 2. An MCU-only type is an unknown type before its length: Ack with 2 bytes.
    pi.send_hex("01 05 06 01 02 01 02 8c cc").await;
    let nack = pi.next(|m| matches!(m, Message::Nack { .. })).await;
    assert_eq!(
        nack,
        Message::Nack {
            seq: 0x0106,
            message_type: 0x05,
            reason: NackReason::UnknownType
        }
    );
    let t = pi.telemetry(|_| true).await;
    assert_eq!(
        t.rx_errors, 0,
        "nacked frames are not counted as receive errors"
    );

    // 3. Telemetry reports the commanded rates: zero at once after SetMode idle.
    pi.send(1, Message::SetMode(Mode::Land)).await;
    pi.send(2, Message::Drive(AHEAD)).await;
    pi.telemetry(|t| t.yaw_rate_dps > 0.0).await;
    let mut state = pty.handle.watch();
    within(
        "the robot turning",
        state.wait_for(|s| s.actual_yaw_rate_dps > 5.0),
    )
    .await
    .expect("simulator running");
    pi.send(3, Message::SetMode(Mode::Idle)).await;
    pi.next(|m| matches!(m, Message::Ack { seq: 3, .. })).await;
    let t = pi.telemetry(|_| true).await;
    assert_eq!(t.mode_in_force, Mode::Idle);
    assert_eq!((t.yaw_rate_dps, t.forward_speed_mps), (0.0, 0.0));
    assert!(
        pty.handle.snapshot().actual_yaw_rate_dps > 0.0,
        "the robot itself is still slowing down"
    );
    cancel.cancel();
}

/// Fills the pty's buffer towards the MCU through a non-blocking open of `device`,
/// as a hung MCU's unread input fills it; the file is kept open by the caller.
fn fill_towards_the_mcu(device: &std::path::Path) -> std::fs::File {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY)
        .open(device)
        .expect("open the pty's device a second time");
    let mut written = 0usize;
    loop {
        match file.write(&[0u8; 4096]) {
            Ok(n) => written += n,
            Err(error) if error.kind() == std::io::ErrorKind::WouldBlock => break,
            Err(error) => panic!("filling the pty: {error}"),
        }
        assert!(written < 64 << 20, "the pty took 64 MiB and is not full");
    }
    file
}

/// An MCU that stops reading (hung firmware whose USB stack still runs: the device
/// stays open and takes no more bytes) blocks the link's next write. The write is
/// bounded by `reopen_after`: the device is reopened and a request is answered
/// (refused, the MCU being unresponsive). Before, the link task waited in that
/// write for good: no request answered (a Stop from the operator hung the edge's
/// command loop), no silence noticed, no reopen.
#[tokio::test(flavor = "multi_thread")]
async fn an_mcu_that_stops_reading_is_reopened_and_a_request_still_answered() {
    use tokio_serial::SerialPort;
    let cancel = CancellationToken::new();
    // The MCU's end of the pty, never read.
    let (_mcu_end, link_end) = tokio_serial::SerialStream::pair().expect("open a pty");
    let device = std::path::PathBuf::from(link_end.name().expect("the pty's device"));
    let (link, _task) = McuLink::spawn(
        Arc::new(SerialConnector::new(&device, DEFAULT_BAUD)),
        Default::default(),
        cancel.child_token(),
    );
    let mut status = link.status();
    within("the link to open the pty", status.wait_for(|s| s.connected))
        .await
        .expect("link running");
    let _filled = fill_towards_the_mcu(&device);
    // A heartbeat (10 Hz) is now waiting to be written.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let answered = within("the stop to be answered", link.stop()).await;
    assert!(
        matches!(answered, Err(McuLinkError::Unresponsive)),
        "{answered:?}"
    );
    let reopened = within("the device reopened", status.wait_for(|s| s.reopens >= 1))
        .await
        .expect("link running")
        .clone();
    // Never heard: connecting or unresponsive, as the reopen and the silence go.
    assert!(
        matches!(reopened.health, Health::Connecting | Health::Unresponsive),
        "{:?}",
        reopened.health
    );
    cancel.cancel();
}
