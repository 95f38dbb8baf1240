//! The fleet's access control beyond the shore (issue 16): an enrolled `seatrack
//! router` enforces it for the robots connected to it, and a revoked robot's
//! certificate gets nothing through once the shore restarts with the updated lists.
//! Real Zenoh sessions on loopback mutual TLS, a real shore, identities from
//! `seatrack fleet`.
//!
//! As in `attacks.rs`, each negative check ends on a positive control sent after the
//! attack over the same link, so what arrives after it was processed after it.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use axum::http::StatusCode;
use seatrack::fleet;
use seatrack::router::RouterArgs;
use seatrack_common::keys::RobotId;
use seatrack_common::session::{ZenohArgs, ZenohMode, ZenohSettings};
use seatrack_shore::store::Store;
use seatrack_tests::{ANY_TLS_PORT, open_listening, open_session, wait_until, within};

use crate::attacks::{Seen, forgeries, journal_replies, put_all};
use crate::shore_support::{SimRobot, TestShore, test_options};

/// A fleet directory with the CA and the shore's identity.
fn new_fleet(dir: &Path) -> PathBuf {
    let fleet_dir = dir.join("fleet");
    fleet::init(&fleet_dir, &[]).unwrap();
    fleet_dir
}

/// An enrolled router on a loopback TLS port (linked to the routers at `connect`),
/// configured as `seatrack router --identity DIR` is; returns it and its endpoint.
async fn start_router(identity: PathBuf, connect: Vec<String>) -> (zenoh::Session, String) {
    let settings = seatrack::router::settings(&RouterArgs {
        config: None,
        zenoh: ZenohArgs {
            identity: Some(identity),
            listen: vec![ANY_TLS_PORT.to_owned()],
            connect,
            no_multicast_scouting: true,
            ..ZenohArgs::default()
        },
    })
    .unwrap();
    assert!(settings.access_control.is_some());
    open_listening(settings).await
}

/// The shore's Zenoh session as `seatrack shore --identity fleet/shore` opens it with
/// `zenoh` on top, and a shore on it that accepts what its enrolment says.
async fn start_shore(fleet_dir: &Path, data: &Path, zenoh: ZenohArgs) -> TestShore {
    let args = ZenohArgs {
        identity: Some(fleet_dir.join(fleet::SHORE_DIR)),
        no_multicast_scouting: true,
        ..zenoh
    };
    let (settings, enrolled) = seatrack_shore::cli::zenoh_settings(&args).unwrap();
    let listens = !settings.listen.is_empty();
    let (session, endpoint) = if listens {
        open_listening(settings).await
    } else {
        let endpoint = settings.connect[0].clone();
        (open_session(settings).await, endpoint)
    };
    let store = within("open the fleet log", Store::open_sqlite_in(data))
        .await
        .unwrap();
    let mut options = test_options(data);
    options.ingest.enrolled = enrolled;
    TestShore::start_on(store, data, session, endpoint, Some(options)).await
}

/// Settings of the robot whose identity is `identity`, a client of the router at
/// `endpoint`.
fn robot_client(identity: PathBuf, endpoint: &str) -> ZenohSettings {
    ZenohSettings {
        mode: Some(ZenohMode::Client),
        ..ZenohSettings::enrolled(identity, vec![], vec![endpoint.to_owned()])
    }
}

async fn stored_seqs(shore: &TestShore, robot_id: &RobotId) -> Vec<u64> {
    within("the stored track seqs", shore.store.track_seqs(robot_id))
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread")]
async fn an_enrolled_router_carries_the_fleet_and_keeps_robots_apart() {
    let dir = tempfile::tempdir().unwrap();
    let fleet_dir = new_fleet(dir.path());
    let victim = RobotId::new("sphere-51").unwrap();
    let rogue = RobotId::new("rogue-52").unwrap();
    let victim_identity = fleet::enroll(&fleet_dir, &victim, &[]).unwrap();
    let rogue_identity = fleet::enroll(&fleet_dir, &rogue, &[]).unwrap();
    let router_name = RobotId::new("router-boat").unwrap();
    let router_identity = fleet::enroll_router(&fleet_dir, &router_name, &[]).unwrap();

    let (_router, router_endpoint) = start_router(router_identity, vec![]).await;
    assert!(router_endpoint.starts_with("tls/127.0.0.1:"));
    let data = dir.path().join("shore");
    std::fs::create_dir_all(&data).unwrap();
    let shore = start_shore(
        &fleet_dir,
        &data,
        ZenohArgs {
            mode: Some(ZenohMode::Client),
            connect: vec![router_endpoint.clone()],
            ..ZenohArgs::default()
        },
    )
    .await;
    let (at_shore, _watch) = Seen::watch(&shore.session).await;

    // 1. Through the router, enrolled: the robot comes online, its tracks are stored,
    //    the shore reads its journal and a REST command reaches it.
    let mut robot =
        SimRobot::open(robot_client(victim_identity, &router_endpoint), "sphere-51").await;
    robot.ready(&shore).await;
    robot.track(1, true).await;
    wait_until("the robot's track stored through the router", async || {
        stored_seqs(&shore, &victim).await == [1]
    })
    .await;
    assert_eq!(
        journal_replies(&shore.session, &victim).await,
        1,
        "the shore reads the robot's journal through the router"
    );
    let olga = shore.token("olga").await;
    let commands = format!("/api/v1/robots/{victim}/commands");
    let (status, body) = shore
        .call(
            "POST",
            &commands,
            Some(&olga),
            Some(serde_json::json!({"type": "stop"})),
        )
        .await;
    assert_eq!(status, StatusCode::OK, "{body}");
    assert_eq!(body["outcome"], "accepted", "{body}");

    // 2. An enrolled robot speaking for another, through the same router.
    let mut attacker =
        SimRobot::open(robot_client(rogue_identity, &router_endpoint), "rogue-52").await;
    attacker.ready(&shore).await;
    let (overheard, _eavesdrop) = Seen::watch(&attacker.session).await;
    let forged = forgeries(&victim);
    put_all(&attacker.session, &victim, &forged).await;
    assert_eq!(
        journal_replies(&attacker.session, &victim).await,
        0,
        "the rogue read another robot's journal through the router"
    );
    // The positive control, on the same link after the forgeries: the rogue's own
    // track is stored, so everything it sent before has been through the router.
    attacker.track(1, true).await;
    wait_until("the rogue's own track stored", async || {
        stored_seqs(&shore, &rogue).await == [1]
    })
    .await;
    for (topic, payload) in &forged {
        assert!(
            !at_shore.contains_payload(payload),
            "the router passed a forged {topic:?} for {victim} to the shore"
        );
    }
    assert_eq!(stored_seqs(&shore, &victim).await, [1]);

    // 3. A second real command and a new track of the victim: the command reaches it
    //    after any forged one would have (same router link), and the rogue, whose
    //    subscriber was declared before its positive control, overhears none of it.
    let (status, body) = shore
        .call(
            "POST",
            &commands,
            Some(&olga),
            Some(serde_json::json!({"type": "resume"})),
        )
        .await;
    assert_eq!(status, StatusCode::OK, "{body}");
    assert_eq!(body["outcome"], "accepted", "{body}");
    robot.track(2, true).await;
    wait_until("the victim's second track stored", async || {
        stored_seqs(&shore, &victim).await == [1, 2]
    })
    .await;
    let obeyed: Vec<String> = robot
        .commands
        .lock()
        .unwrap()
        .iter()
        .map(|command| command.command_id.clone())
        .collect();
    assert_eq!(obeyed.len(), 2, "the victim got {obeyed:?}");
    assert!(!obeyed.iter().any(|id| id == "forged-stop"), "{obeyed:?}");
    // (Its own forgeries reach its own subscriber locally: not overheard.)
    let heard: Vec<String> = overheard
        .0
        .lock()
        .unwrap()
        .iter()
        .filter(|(key, payload)| {
            key.starts_with(&format!("seatrack/{victim}/"))
                && !forged.iter().any(|(_, forged)| forged == payload)
        })
        .map(|(key, _)| key.clone())
        .collect();
    assert!(heard.is_empty(), "the rogue overheard {heard:?}");

    // 4. No credentials: plain TCP to the router's TLS port gets no link at all,
    //    while the enrolled robots' sessions do have theirs.
    let port = router_endpoint.rsplit(':').next().unwrap();
    let plain = open_session(ZenohSettings::loopback(
        vec![],
        vec![format!("tcp/127.0.0.1:{port}")],
    ))
    .await;
    let routers = |session: &zenoh::Session| {
        let session = session.clone();
        async move {
            within("the router list", session.info().routers_zid())
                .await
                .count()
        }
    };
    assert_eq!(routers(&attacker.session).await, 1, "the control's link");
    assert_eq!(routers(&plain).await, 0, "a plain client got a link");
    assert_eq!(
        within("the peer list", plain.info().peers_zid())
            .await
            .count(),
        0
    );

    let _ = within("close", plain.close()).await;
    robot.go_offline().await;
    attacker.go_offline().await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_revoked_robot_gets_nothing_through_once_the_shore_restarts() {
    let dir = tempfile::tempdir().unwrap();
    let fleet_dir = new_fleet(dir.path());
    let stolen = RobotId::new("sphere-61").unwrap();
    let kept = RobotId::new("sphere-62").unwrap();
    let stolen_identity = fleet::enroll(&fleet_dir, &stolen, &[]).unwrap();
    let kept_identity = fleet::enroll(&fleet_dir, &kept, &[]).unwrap();
    // The thief's copy of the robot's identity, key and all.
    let thief_copy = dir.path().join("stolen");
    std::fs::create_dir_all(&thief_copy).unwrap();
    for entry in std::fs::read_dir(&stolen_identity).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, thief_copy.join(path.file_name().unwrap())).unwrap();
    }
    let listen = || ZenohArgs {
        listen: vec![ANY_TLS_PORT.to_owned()],
        ..ZenohArgs::default()
    };
    let data = dir.path().join("shore");
    std::fs::create_dir_all(&data).unwrap();

    // Before revocation the certificate is admitted (the attack's path works).
    let mut shore = start_shore(&fleet_dir, &data, listen()).await;
    let mut thief = SimRobot::open(
        ZenohSettings::enrolled(thief_copy.clone(), vec![], vec![shore.endpoint.clone()]),
        stolen.as_str(),
    )
    .await;
    thief.ready(&shore).await;
    thief.track(1, true).await;
    wait_until("the robot's track before revocation", async || {
        stored_seqs(&shore, &stolen).await == [1]
    })
    .await;
    thief.go_offline().await;
    drop(thief);

    let revoked = fleet::revoke(&fleet_dir, &stolen).unwrap();
    assert!(revoked.deleted_key.is_some());
    assert!(!stolen_identity.join("node.key").exists());
    assert_eq!(
        fleet::enrolled(&fleet_dir.join(fleet::SHORE_DIR)).unwrap(),
        std::slice::from_ref(&kept)
    );
    shore.stop().await;
    let _ = within("the old shore's session", shore.session.close()).await;
    shore.store.close().await;
    drop(shore);

    // The shore restarts with the updated list: the stolen certificate still makes a
    // TLS link (it is the fleet CA's), and zenoh's access control lets nothing of it
    // through; the other robot works as before.
    let shore = start_shore(&fleet_dir, &data, listen()).await;
    let mut thief = SimRobot::open(
        ZenohSettings::enrolled(thief_copy, vec![], vec![shore.endpoint.clone()]),
        stolen.as_str(),
    )
    .await;
    thief.go_online().await;
    // (A new SimRobot journals from seq 1: 1 is already stored, 2-4 would be new.)
    for seq in 1..=4 {
        thief.track(seq, true).await;
    }
    let mut robot = SimRobot::open(
        ZenohSettings::enrolled(kept_identity, vec![], vec![shore.endpoint.clone()]),
        kept.as_str(),
    )
    .await;
    robot.ready(&shore).await;
    robot.track(1, true).await;
    wait_until("the other robot's track", async || {
        stored_seqs(&shore, &kept).await == [1]
    })
    .await;
    // Another round from the thief after the other robot's first track, then a
    // second track of the other robot: still nothing of the thief.
    thief.track(5, true).await;
    robot.track(2, true).await;
    wait_until("the other robot's second track", async || {
        stored_seqs(&shore, &kept).await == [1, 2]
    })
    .await;
    assert_eq!(
        stored_seqs(&shore, &stolen).await,
        [1],
        "the revoked robot's tracks were stored"
    );
    assert_ne!(
        shore.is_online(&stolen),
        Some(true),
        "the revoked robot is online"
    );
    assert_eq!(
        journal_replies(&thief.session, &kept).await,
        0,
        "the revoked robot read a journal"
    );
    let enrolled: BTreeSet<RobotId> = [kept.clone()].into();
    assert_eq!(
        fleet::enrolled(&fleet_dir.join(fleet::SHORE_DIR))
            .unwrap()
            .into_iter()
            .collect::<BTreeSet<_>>(),
        enrolled
    );
    // And the name cannot be enrolled again.
    assert!(matches!(
        fleet::enroll(&fleet_dir, &stolen, &[]),
        Err(fleet::FleetError::Revoked(_))
    ));
    thief.go_offline().await;
    robot.go_offline().await;
}

#[tokio::test(flavor = "multi_thread")]
async fn enrolled_routers_at_the_robot_site_and_the_shore_site_carry_the_fleet() {
    let dir = tempfile::tempdir().unwrap();
    let fleet_dir = new_fleet(dir.path());
    let robot_id = RobotId::new("sphere-71").unwrap();
    let identity = fleet::enroll(&fleet_dir, &robot_id, &[]).unwrap();
    let boat =
        fleet::enroll_router(&fleet_dir, &RobotId::new("router-boat").unwrap(), &[]).unwrap();
    let station =
        fleet::enroll_router(&fleet_dir, &RobotId::new("router-station").unwrap(), &[]).unwrap();
    let (_boat, robot_site) = start_router(boat, vec![]).await;
    let (_station, shore_site) = start_router(station, vec![robot_site.clone()]).await;
    let data = dir.path().join("shore");
    std::fs::create_dir_all(&data).unwrap();
    let shore = start_shore(
        &fleet_dir,
        &data,
        ZenohArgs {
            mode: Some(ZenohMode::Client),
            connect: vec![shore_site],
            ..ZenohArgs::default()
        },
    )
    .await;
    let mut robot = SimRobot::open(robot_client(identity, &robot_site), "sphere-71").await;
    robot.ready(&shore).await;
    robot.track(1, true).await;
    wait_until("the track stored across two routers", async || {
        stored_seqs(&shore, &robot_id).await == [1]
    })
    .await;
    let olga = shore.token("olga").await;
    let (status, body) = shore
        .call(
            "POST",
            &format!("/api/v1/robots/{robot_id}/commands"),
            Some(&olga),
            Some(serde_json::json!({"type": "stop"})),
        )
        .await;
    assert_eq!(status, StatusCode::OK, "{body}");
    assert_eq!(body["outcome"], "accepted", "{body}");
    assert_eq!(journal_replies(&shore.session, &robot_id).await, 1);
    robot.go_offline().await;
}
