//! A WiFi cut between a robot and the shore: the edge runs in a network namespace of
//! its own, joined to the shore by a veth pair this test creates; the link goes down
//! for 5 s and comes back. The edge must track on, the shore must mark the robot
//! offline within the liveliness lease, and after the return the fleet log must hold
//! every track the edge journaled, each once. And a dashboard viewer that leaves the
//! network the same way, from the shore's MJPEG stream (at the end).
//!
//! Why a child process: a socket belongs to the network namespace of the thread that
//! creates it, and zenoh opens its sockets on its own runtime threads. Those are
//! process-wide statics created lazily by whichever session starts first, which in a
//! test binary that runs tests in parallel is usually another test's, in the root
//! namespace; `setns(2)` on a test thread would then silently leave the edge's
//! sockets on the host. So the edge runs in a process started inside the namespace
//! (`ip netns exec`): this same test binary, told by an environment variable to run
//! this same test as the edge. It stops when its stdin closes, so it cannot outlive
//! the parent.
//!
//! Topology (`seatrack::netns`): the edge's end of the veth is in the namespace, the
//! shore's end in the test's own (root) namespace, one /30 of 10.213.0.0/16 on them.
//! The shore connects to the edge (as a station connects to its robots), so a cut
//! on the shore's end makes its reconnect attempts fail at once and the first retry
//! after the return succeeds. Both sides use a 2 s Zenoh lease.
//!
//! It needs root, so it is `#[ignore]`d and CI runs it with `--include-ignored`;
//! run without root it fails, so a skip is never a pass.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use seatrack::netns::{Netns, NetnsError};
use seatrack_common::keys::RobotId;
use seatrack_common::session::ZenohSettings;
use seatrack_common::time::now_us;
use seatrack_edge::pipeline;
use seatrack_shore::http::ServeLimits;
use seatrack_shore::store::{Store, TrackSource};
use seatrack_tests::{wait_until, wait_until_long, within};
use tokio_util::sync::CancellationToken;

use crate::shore_support::{TestShore, jpeg};
use crate::system_support::{
    assert_unique, edge_config, journal_track_seqs, journal_track_seqs_live,
};

/// Set in the child: `<robot_id>|<journal dir>|<listen endpoint>`.
const CHILD_ENV: &str = "SEATRACK_TEST_NETNS_EDGE";
const THIS_TEST: &str = "system_netns::a_wifi_cut_is_survived_and_backfilled";
/// Zenoh's link lease on both sides (the default is 10 s).
const LEASE_MS: u32 = 2_000;
const CUT: Duration = Duration::from_secs(5);
const EDGE_PORT: u16 = 7447;

fn zenoh_config(settings: ZenohSettings) -> zenoh::Config {
    let mut config = settings.to_config().expect("valid zenoh settings");
    config
        .insert_json5("transport/link/tx/lease", &LEASE_MS.to_string())
        .expect("a valid lease setting");
    config
}

/// The edge process; killed if the test fails, its log printed.
struct EdgeProcess {
    child: std::process::Child,
    log: PathBuf,
}

impl EdgeProcess {
    fn spawn(net: &Netns, spec: &str, log: &Path) -> EdgeProcess {
        let exe = std::env::current_exe().expect("the test binary's path");
        let log_file = std::fs::File::create(log).expect("create the edge's log");
        let child = net
            .command(exe)
            .args([
                THIS_TEST,
                "--exact",
                "--include-ignored",
                "--nocapture",
                "--test-threads=1",
            ])
            .env(CHILD_ENV, spec)
            .env("RUST_LOG", "info")
            .stdin(Stdio::piped())
            .stdout(log_file.try_clone().expect("log handle"))
            .stderr(log_file)
            .spawn()
            .expect("start the edge in its namespace");
        EdgeProcess {
            child,
            log: log.to_owned(),
        }
    }

    /// Closes its stdin (the edge shuts down cleanly) and waits for it to exit.
    async fn stop(mut self) -> std::process::ExitStatus {
        drop(self.child.stdin.take());
        wait_until_long("the edge process to exit", async || {
            self.child.try_wait().expect("wait for the edge")
        })
        .await
    }
}

impl Drop for EdgeProcess {
    fn drop(&mut self) {
        if std::thread::panicking() {
            let _ = self.child.kill();
            let _ = self.child.wait();
            let log = std::fs::read_to_string(&self.log).unwrap_or_default();
            eprintln!("--- the edge process's output ---\n{log}");
        }
    }
}

/// The child's side: the edge service on a session listening in the namespace, until
/// stdin closes.
async fn run_edge(spec: &str) {
    let [robot_id, journal_dir, listen]: [&str; 3] = spec
        .split('|')
        .collect::<Vec<_>>()
        .try_into()
        .expect("robot|journal|endpoint");
    let robot_id = RobotId::new(robot_id).expect("robot id");
    let session = within(
        "the edge's session",
        zenoh::open(zenoh_config(ZenohSettings::loopback(
            vec![listen.into()],
            vec![],
        ))),
    )
    .await
    .expect("the edge's session opens in its namespace");
    let stop = CancellationToken::new();
    let on_eof = stop.clone();
    std::thread::spawn(move || {
        let mut buffer = [0u8; 64];
        while matches!(std::io::stdin().read(&mut buffer), Ok(n) if n > 0) {}
        on_eof.cancel();
    });
    let config = edge_config(&robot_id, Path::new(journal_dir));
    // The parent bounds the run; this bound only keeps an orphan from running forever.
    tokio::time::timeout(
        Duration::from_secs(600),
        pipeline::run(config, session.clone(), stop),
    )
    .await
    .expect("the parent stopped the edge in time")
    .expect("the edge runs and stops cleanly");
    let _ = within("the edge's session to close", session.close()).await;
}

#[tokio::test(flavor = "multi_thread")]
#[ignore = "needs root (a network namespace and a veth pair); CI runs it with --include-ignored"]
async fn a_wifi_cut_is_survived_and_backfilled() {
    if let Ok(spec) = std::env::var(CHILD_ENV) {
        return run_edge(&spec).await;
    }
    // Run, it must run: without root it fails rather than passing unseen.
    let net = match Netns::create() {
        Ok(net) => net,
        Err(NetnsError::Unavailable(reason)) => panic!(
            "{THIS_TEST}: {reason}; the WiFi-cut test needs to create network namespaces (run as root)"
        ),
        Err(error) => panic!("cannot set up the namespace: {error}"),
    };
    let dir = tempfile::tempdir().unwrap();
    let (journal_dir, data_dir) = (dir.path().join("journal"), dir.path().join("shore"));
    std::fs::create_dir_all(&data_dir).unwrap();
    let robot_id = RobotId::new("wifi-1").unwrap();
    let edge_endpoint = format!("tcp/{}:{EDGE_PORT}", net.ns_addr);
    let spec = format!("{robot_id}|{}|{edge_endpoint}", journal_dir.display());
    let edge = EdgeProcess::spawn(&net, &spec, &dir.path().join("edge.log"));

    let store = within("open the fleet log", Store::open_sqlite_in(&data_dir))
        .await
        .unwrap();
    let session = within(
        "the shore's session",
        zenoh::open(zenoh_config(ZenohSettings::loopback(
            vec![],
            vec![edge_endpoint.clone()],
        ))),
    )
    .await
    .unwrap();
    let mut shore =
        TestShore::start_on(store, data_dir.as_path(), session, edge_endpoint, None).await;
    shore.wait_online(&robot_id, true).await;
    let before = shore.wait_rows(&robot_id, 30).await;

    // The cut.
    let cut_at_us = now_us();
    let cut_at = Instant::now();
    net.set_host_link(false).expect("cut the link");
    wait_until(
        "the shore to mark the robot offline during the cut",
        async || {
            assert!(
                cut_at.elapsed() < CUT,
                "the shore still shows the robot online {CUT:?} into the cut (lease {LEASE_MS} ms)"
            );
            shore.is_online(&robot_id) == Some(false)
        },
    )
    .await;
    // The cut lasts CUT: the length of the outage under test, not a wait for an event.
    tokio::time::sleep(CUT.saturating_sub(cut_at.elapsed())).await;
    let up_at_us = now_us();
    net.set_host_link(true).expect("restore the link");

    // The return: online again, then a live update captured after it.
    shore.wait_online(&robot_id, true).await;
    let first_live = wait_until_long("a live update after the return", async || {
        let latest = shore
            .running()
            .state
            .fleet
            .snapshot(&robot_id)
            .and_then(|s| s.tracks);
        latest
            .filter(|u| u.captured_at_us > up_at_us)
            .map(|update| update.seq)
    })
    .await;
    let produced = journal_track_seqs_live(&shore.session, &robot_id, first_live).await;
    let stored = shore
        .wait_contains(&robot_id, |seqs| {
            produced.iter().all(|seq| seqs.binary_search(seq).is_ok())
        })
        .await;
    assert_unique(&stored);
    assert!(stored.len() > before.len());

    // The edge tracked on through the cut: updates captured while the link was down
    // are in the log, brought by backfill. A second is left off either end: an update
    // captured just before the return may be published (live) just after it.
    let range = seatrack_shore::store::TimeRange {
        from_us: Some(cut_at_us + 1_000_000),
        to_us: Some(up_at_us - 1_000_000),
    };
    let during = within(
        "tracks captured during the cut",
        shore.store.tracks(&robot_id, range, None, 10_000),
    )
    .await
    .unwrap();
    // About 3 s at 30 fps fall in that window; even a starved edge makes more than a
    // handful, each a later frame than the one before.
    assert!(
        during.len() >= 10,
        "only {} tracks captured during the cut reached the fleet log",
        during.len()
    );
    assert!(
        during
            .windows(2)
            .all(|w| w[0].update.frame_seq < w[1].update.frame_seq),
        "the edge tracked frame after frame through the cut"
    );
    assert!(
        during.iter().all(|row| row.source == TrackSource::Backfill),
        "updates captured during the cut can only come from the journal: {:?}",
        during
            .iter()
            .filter(|row| row.source != TrackSource::Backfill)
            .map(|row| (row.seq, row.update.captured_at_us - cut_at_us))
            .collect::<Vec<_>>()
    );

    // The end: the edge stops, its journal is read to the last entry.
    let status = edge.stop().await;
    assert!(status.success(), "the edge process failed: {status}");
    let journal = journal_track_seqs(&journal_dir, &robot_id);
    // Every journaled track stored once.
    shore
        .backfill_to_journal(&shore.session, &robot_id, &journal_dir, &journal)
        .await;
    let missions = shore.store.missions(&robot_id, 1000).await.unwrap();
    assert_eq!(
        missions.len(),
        2,
        "one mission before the cut, one after: {missions:?}"
    );
    shore.stop().await;
    drop(net);
}

/// A viewer inside the namespace: connects to the shore's stream, says `streaming`
/// once its first frame has come, then reads on for ever.
const STREAM_VIEWER: &str = r#"
import socket, sys
host, port, token, robot = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
s = socket.create_connection((host, port), timeout=10)
s.sendall(f"GET /api/v1/robots/{robot}/mjpeg HTTP/1.1\r\nHost: shore\r\nAuthorization: Bearer {token}\r\n\r\n".encode())
seen = b""
while b"image/jpeg" not in seen:
    data = s.recv(65536)
    if not data:
        sys.exit("closed before the first frame: " + seen.decode(errors="replace"))
    seen += data
print("streaming", flush=True)
s.settimeout(None)
while s.recv(65536):
    pass
"#;

/// A viewer that leaves the network without closing (its link cut: no reset, no
/// more ACKs) from an idle stream is let go within the shore's TCP user timeout:
/// the stream repeats its latest frame, the kernel gives up on the unacknowledged
/// data, and the next write ends the connection. Before, the repeats went into the
/// kernel's send buffer until it filled, and only then did the write timeout start.
#[tokio::test(flavor = "multi_thread")]
#[ignore = "needs root (a network namespace and a veth pair); CI runs it with --include-ignored"]
async fn a_viewer_gone_from_the_network_is_let_go_within_the_tcp_user_timeout() {
    const USER_TIMEOUT: Duration = Duration::from_secs(1);
    let net = match Netns::create() {
        Ok(net) => net,
        Err(NetnsError::Unavailable(reason)) => panic!(
            "{reason}; the gone-viewer test needs to create network namespaces (run as root)"
        ),
        Err(error) => panic!("cannot set up the namespace: {error}"),
    };
    let shore = TestShore::start_configured(|options| {
        options.api.limits.stream_idle_repeat = Duration::from_millis(100);
    })
    .await;
    let listener = tokio::net::TcpListener::bind((net.host_addr.as_str(), 0))
        .await
        .unwrap();
    let port = listener.local_addr().unwrap().port();
    let _server = tokio::spawn(seatrack_shore::http::serve(
        listener,
        shore.app.clone(),
        ServeLimits {
            tcp_user_timeout: USER_TIMEOUT,
            ..ServeLimits::default()
        },
        std::future::pending(),
    ));
    let mut robot = shore.robot("cam-6").await;
    robot.ready(&shore).await;
    robot.put_frame(1, jpeg(1)).await;
    let viewer_token = shore.token("vic").await;
    let mut viewer = KilledOnDrop(
        net.command("python3")
            .args(["-c", STREAM_VIEWER, &net.host_addr, &port.to_string()])
            .args([viewer_token.as_str(), "cam-6"])
            .stdout(Stdio::piped())
            .spawn()
            .expect("python3 runs in the namespace"),
    );
    let mut stdout = viewer.0.stdout.take().unwrap();
    let said = within(
        "the viewer's first frame",
        tokio::task::spawn_blocking(move || {
            let mut line = [0u8; 10];
            stdout.read_exact(&mut line).map(|()| line)
        }),
    )
    .await
    .unwrap();
    assert_eq!(&said.expect("the viewer says it streams"), b"streaming\n");
    let live = shore.running().state.live_sessions.clone();
    assert_eq!(live.len(), 1, "the stream is the one live connection");

    net.set_host_link(false).expect("cut the viewer's link");
    let cut_at = Instant::now();
    wait_until("the gone viewer's stream to end", async || live.is_empty()).await;
    // The write timeout (20 s) has not come into it.
    assert!(
        cut_at.elapsed() < USER_TIMEOUT * 5,
        "{:?} after the cut",
        cut_at.elapsed()
    );
}

/// A child process killed (and reaped) when the test ends, however it ends.
struct KilledOnDrop(std::process::Child);

impl Drop for KilledOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}
