//! The fleet topology beyond one WiFi cell: edges and the shore as clients of Zenoh
//! routers, one router and two linked ones (robot site and shore site).

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::session::ZenohSettings;
use seatrack_common::wire::{self, JournalPage, JournalQuery, TrackUpdate, examples};
use seatrack_edge::link::journal::{Journal, JournalCaps, SharedJournal};
use seatrack_edge::link::journal_server;
use seatrack_edge::link::publisher::EdgeLink;
use seatrack_tests::{ANY_PORT, open_listening, open_session, wait_until, within};
use tokio_util::sync::CancellationToken;
use zenoh::sample::SampleKind;

/// An edge (client of `edge_router`) streams tracks and serves its journal; the shore
/// (client of `shore_router`) receives them, sees its liveliness and backfills.
async fn edge_to_shore(edge_router: &str, shore_router: &str) {
    let robot_id = RobotId::new("sphere-31").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let journal = SharedJournal::new(Journal::open(dir.path(), JournalCaps::default()).unwrap());

    let shore = open_session(ZenohSettings::client(vec![shore_router.to_owned()])).await;
    let tracks = within(
        "subscribe",
        shore.declare_subscriber(Topic::Tracks.all_robots()),
    )
    .await
    .unwrap();
    let alive = within(
        "liveliness",
        shore
            .liveliness()
            .declare_subscriber(Topic::Alive.all_robots())
            .history(true),
    )
    .await
    .unwrap();

    let edge = open_session(ZenohSettings::client(vec![edge_router.to_owned()])).await;
    let link = EdgeLink::open(&edge, robot_id.clone(), journal.clone())
        .await
        .unwrap();
    let shutdown = CancellationToken::new();
    let server = tokio::spawn(journal_server::serve(
        edge.clone(),
        robot_id.clone(),
        journal,
        shutdown.clone(),
    ));
    assert_eq!(
        within("the robot's liveliness across routers", alive.recv_async())
            .await
            .unwrap()
            .kind(),
        SampleKind::Put
    );

    let probe = edge
        .declare_publisher(robot_id.key(Topic::Tracks).to_string())
        .await
        .unwrap();
    wait_until("the shore's subscription to reach the edge", async || {
        probe.matching_status().await.unwrap().matching()
    })
    .await;

    let mut update: TrackUpdate =
        wire::decode(examples::get("TrackUpdate").unwrap().as_bytes()).unwrap();
    update.robot_id = robot_id.clone();
    for frame_seq in 0..5 {
        update.frame_seq = frame_seq;
        link.send_tracks(update.clone()).unwrap();
    }
    for seq in 1..=5 {
        let sample = within("a track update across routers", tracks.recv_async())
            .await
            .unwrap();
        assert_eq!(
            wire::decode::<TrackUpdate>(&sample.payload().to_bytes())
                .unwrap()
                .seq,
            seq
        );
    }

    let selector = format!(
        "{}?{}",
        robot_id.key(Topic::Journal),
        JournalQuery {
            since: 3,
            limit: 100
        }
        .to_parameters()
    );
    let page = wait_until("a journal page across routers", async || {
        let replies = shore.get(selector.as_str()).await.unwrap();
        let reply = replies.recv_async().await.ok()?;
        Some(wire::decode::<JournalPage>(&reply.result().unwrap().payload().to_bytes()).unwrap())
    })
    .await;
    assert_eq!(
        page.entries.iter().map(|e| e.seq).collect::<Vec<_>>(),
        [3, 4, 5]
    );

    shutdown.cancel();
    within("journal server stops", server)
        .await
        .unwrap()
        .unwrap();
    within("close", link.close()).await.unwrap();
    assert_eq!(
        within("the robot leaves", alive.recv_async())
            .await
            .unwrap()
            .kind(),
        SampleKind::Delete
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn edge_and_shore_as_clients_of_one_router() {
    let (_router, router_endpoint) =
        open_listening(ZenohSettings::router(vec![ANY_PORT.to_owned()], vec![])).await;
    edge_to_shore(&router_endpoint, &router_endpoint).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn edge_and_shore_through_two_linked_routers() {
    let (_robot_router, robot_site) =
        open_listening(ZenohSettings::router(vec![ANY_PORT.to_owned()], vec![])).await;
    let (_shore_router, shore_site) = open_listening(ZenohSettings::router(
        vec![ANY_PORT.to_owned()],
        vec![robot_site.clone()],
    ))
    .await;
    edge_to_shore(&robot_site, &shore_site).await;
}
