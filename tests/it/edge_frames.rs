//! Frames must not hold up tracks: the edge and the shore on two loopback links split
//! by priority (`max_links = 2`, `?prio=1-5` and `?prio=6-7`, as
//! `docs/edge.example.toml` configures), a flood of 4 MiB frames into a shore that
//! has stopped reading them (its frame link backs up), and a burst of track updates
//! that must all arrive, in order, while it does; frames are dropped, not queued.
//! How long tracks take under this load is measured by `seatrack edge --bench`, not
//! asserted here.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::session::ZenohSettings;
use seatrack_common::wire::{self, FrameMeta, TrackUpdate};
use seatrack_edge::link::journal::{Journal, JournalCaps, SharedJournal};
use seatrack_edge::link::publisher::{EdgeLink, OutgoingFrame, UPLINK_QUEUE};
use seatrack_tests::{ANY_PORT, example, open_listening, open_session, wait_until, within};
use zenoh::handlers::FifoChannel;

/// Fewer than the tracks uplink's queue holds, so none may be dropped.
const BURST: u64 = 200;
const _: () = assert!((BURST as usize) < UPLINK_QUEUE);
const FRAME_BYTES: usize = 4 << 20;

#[tokio::test(flavor = "multi_thread")]
async fn tracks_are_not_held_up_by_a_backed_up_frame_link() {
    let dir = tempfile::tempdir().unwrap();
    let robot_id = RobotId::new("sphere-71").unwrap();
    let two_links = |settings: ZenohSettings| ZenohSettings {
        max_links: Some(2),
        ..settings
    };
    let (shore, endpoint) = open_listening(two_links(ZenohSettings::loopback(
        vec![ANY_PORT.to_owned()],
        vec![],
    )))
    .await;
    let edge = open_session(ZenohSettings::loopback_split_by_priority(&endpoint)).await;

    // The shore: tracks read promptly; frames into a one-slot FIFO nobody reads until
    // the burst is over, so the frame link's receiver blocks and the link backs up.
    let tracks = within(
        "tracks",
        shore
            .declare_subscriber(robot_id.key(Topic::Tracks).to_string())
            .with(FifoChannel::new(1024)),
    )
    .await
    .unwrap();
    let frames = within(
        "frames",
        shore
            .declare_subscriber(robot_id.key(Topic::Frame).to_string())
            .with(FifoChannel::new(1)),
    )
    .await
    .unwrap();
    let journal = SharedJournal::new(Journal::open(dir.path(), JournalCaps::default()).unwrap());
    let link = Arc::new(
        EdgeLink::open(&edge, robot_id.clone(), journal)
            .await
            .unwrap(),
    );
    for (topic, what) in [
        (Topic::Tracks, "the tracks subscriber"),
        (Topic::Frame, "the frames subscriber"),
    ] {
        let probe = edge
            .declare_publisher(robot_id.key(topic).to_string())
            .await
            .unwrap();
        wait_until(what, async || {
            probe.matching_status().await.unwrap().matching()
        })
        .await;
    }

    // The flood: a new 4 MiB frame offered as fast as the thread can.
    let flooding = Arc::new(AtomicBool::new(true));
    let offered = Arc::new(AtomicU64::new(0));
    let flood = {
        let (link, flooding, offered) = (link.clone(), flooding.clone(), offered.clone());
        let mut meta: FrameMeta = example("FrameMeta");
        meta.robot_id = robot_id.clone();
        std::thread::spawn(move || {
            let mut jpeg = vec![0x55u8; FRAME_BYTES];
            jpeg[..2].copy_from_slice(&[0xFF, 0xD8]);
            jpeg[FRAME_BYTES - 2..].copy_from_slice(&[0xFF, 0xD9]);
            while flooding.load(Ordering::SeqCst) {
                meta.frame_seq = offered.fetch_add(1, Ordering::SeqCst);
                link.offer_frame(OutgoingFrame {
                    meta: meta.clone(),
                    jpeg: jpeg.clone(),
                });
                std::thread::yield_now();
            }
        })
    };
    // The flood is under way once the frame thread has put a few frames.
    wait_until("the frame flood to start", async || {
        link.counters().frames_sent.load(Ordering::SeqCst) >= 4
    })
    .await;

    // The burst of tracks, every one journaled and published with Block.
    let mut update: TrackUpdate = example("TrackUpdate");
    update.robot_id = robot_id.clone();
    let mut first_seq = None;
    for frame_seq in 0..BURST {
        update.frame_seq = frame_seq;
        let seq = link.send_tracks(update.clone()).unwrap();
        first_seq.get_or_insert(seq);
    }
    let first_seq = first_seq.unwrap();
    for frame_seq in 0..BURST {
        let sample = within("a track update", tracks.recv_async()).await.unwrap();
        let received: TrackUpdate = wire::decode(&sample.payload().to_bytes()).unwrap();
        assert_eq!(
            (received.frame_seq, received.seq),
            (frame_seq, first_seq + frame_seq),
            "in order, none lost"
        );
    }
    // Every track got through while the shore was still not reading frames.
    assert!(frames.len() <= 1, "the frame FIFO was not drained");
    assert_eq!(link.counters().uplink_dropped.load(Ordering::SeqCst), 0);

    flooding.store(false, Ordering::SeqCst);
    flood.join().unwrap();
    let offered = offered.load(Ordering::SeqCst);
    let skipped = link.frames_skipped();
    assert!(
        skipped > 0,
        "the latest-only slot replaced frames the link could not take ({offered} offered)"
    );

    // Frames flow again once the shore reads them, and most offered frames never
    // crossed the link: they were dropped, not queued behind the tracks.
    let mut received = 0u64;
    let mut last_frame_seq = 0;
    while let Ok(Ok(sample)) =
        tokio::time::timeout(Duration::from_millis(500), frames.recv_async()).await
    {
        let meta = wire::decode_frame(
            &sample.payload().to_bytes(),
            sample.attachment().map(|a| a.to_bytes()).as_deref(),
        )
        .unwrap();
        assert!(
            meta.frame_seq >= last_frame_seq,
            "frames arrive oldest first"
        );
        last_frame_seq = meta.frame_seq;
        received += 1;
    }
    assert!(received >= 1, "frames resume once the shore reads them");
    assert!(
        received < offered / 2,
        "{received} of {offered} offered frames crossed the link: they were queued, not dropped"
    );

    let link = Arc::try_unwrap(link)
        .ok()
        .expect("the flood thread has ended");
    within("close", link.close()).await.unwrap();
}
