//! Every wire message round-trips through two real Zenoh sessions on loopback.

use seatrack_common::keys::{RobotId, RobotKey, Topic};
use seatrack_common::session::{MAX_MESSAGE_SIZE_KEY, ZenohSettings};
use seatrack_common::wire::{
    self, Command, CommandAck, FrameMeta, JournalPage, JournalQuery, RobotStatus, TrackUpdate,
    WireMessage,
};
use seatrack_tests::{SessionPair, example, wait_until, within};
use zenoh::sample::SampleKind;

/// Waits until `publisher` sees a matching subscriber, so the first put is not lost.
async fn wait_for_match(publisher: &zenoh::pubsub::Publisher<'_>) {
    wait_until("a matching subscriber", async || {
        publisher
            .matching_status()
            .await
            .expect("matching status")
            .matching()
    })
    .await;
}

type FleetSubscriber =
    zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

/// Publishes `message` on `topic` of its robot from one session and decodes it from
/// the fleet-wide subscription on the other. The subscriber lives for the whole test:
/// a fresh one per message could race a dropped one's undeclaration, so that the new
/// publisher "matches" a subscriber that is already gone.
async fn round_trip<T: WireMessage + PartialEq + std::fmt::Debug>(
    pair: &SessionPair,
    fleet: &FleetSubscriber,
    robot_id: &RobotId,
    topic: Topic,
    message: T,
) {
    let key = robot_id.key(topic).to_string();
    let publisher = within(
        "declare publisher",
        pair.listener.declare_publisher(key.clone()),
    )
    .await
    .unwrap();
    wait_for_match(&publisher).await;
    within("put", publisher.put(wire::encode(&message)))
        .await
        .unwrap();
    let sample = within("the sample", fleet.recv_async()).await.unwrap();
    let parsed: RobotKey = sample.key_expr().as_str().parse().unwrap();
    assert_eq!(parsed, robot_id.key(topic));
    let decoded: T = wire::decode(&sample.payload().to_bytes()).unwrap();
    assert_eq!(decoded, message);
}

#[tokio::test(flavor = "multi_thread")]
async fn json_messages_round_trip_over_zenoh() {
    let pair = SessionPair::open().await;
    let fleet = within(
        "subscribe",
        pair.connector
            .declare_subscriber(seatrack_common::keys::fleet()),
    )
    .await
    .unwrap();
    let robot_id = RobotId::new("sphere-01").unwrap();
    round_trip(
        &pair,
        &fleet,
        &robot_id,
        Topic::Tracks,
        example::<TrackUpdate>("TrackUpdate"),
    )
    .await;
    round_trip(
        &pair,
        &fleet,
        &robot_id,
        Topic::Status,
        example::<RobotStatus>("RobotStatus"),
    )
    .await;
    for action in [
        "select_track",
        "select_region",
        "release",
        "stop",
        "resume",
        "set_mode",
        "set_stream",
    ] {
        round_trip(
            &pair,
            &fleet,
            &robot_id,
            Topic::Cmd,
            example::<Command>(&format!("Command:{action}")),
        )
        .await;
    }
    round_trip(
        &pair,
        &fleet,
        &robot_id,
        Topic::Ack,
        example::<CommandAck>("CommandAck:accepted"),
    )
    .await;
    round_trip(
        &pair,
        &fleet,
        &robot_id,
        Topic::Ack,
        example::<CommandAck>("CommandAck:rejected"),
    )
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn frames_travel_as_raw_jpeg_with_a_json_attachment() {
    let pair = SessionPair::open().await;
    let robot_id = RobotId::new("sphere-02").unwrap();
    let subscriber = within(
        "subscribe",
        pair.connector.declare_subscriber(Topic::Frame.all_robots()),
    )
    .await
    .unwrap();
    let publisher = within(
        "publisher",
        pair.listener
            .declare_publisher(robot_id.key(Topic::Frame).to_string()),
    )
    .await
    .unwrap();
    wait_for_match(&publisher).await;

    let meta: FrameMeta = example("FrameMeta");
    let jpeg: Vec<u8> = [&[0xFF, 0xD8][..], &[7u8; 5000][..], &[0xFF, 0xD9][..]].concat();
    within(
        "put frame",
        publisher.put(jpeg.clone()).attachment(wire::encode(&meta)),
    )
    .await
    .unwrap();

    let sample = within("the frame", subscriber.recv_async()).await.unwrap();
    let payload = sample.payload().to_bytes();
    assert_eq!(
        &payload[..],
        &jpeg[..],
        "the payload is the JPEG itself, byte for byte"
    );
    let attachment = sample.attachment().map(|a| a.to_bytes());
    let decoded = wire::decode_frame(&payload, attachment.as_deref()).unwrap();
    assert_eq!(decoded, meta);
}

#[tokio::test(flavor = "multi_thread")]
async fn journal_pages_answer_queries() {
    let pair = SessionPair::open().await;
    let robot_id = RobotId::new("sphere-03").unwrap();
    let key = robot_id.key(Topic::Journal).to_string();
    let queryable = within("queryable", pair.listener.declare_queryable(key.clone()))
        .await
        .unwrap();
    let page: JournalPage = example("JournalPage");

    let answer = page.clone();
    let server = tokio::spawn(async move {
        let query = queryable.recv_async().await.unwrap();
        let asked = JournalQuery::parse(query.parameters().as_str()).unwrap();
        assert_eq!(
            asked,
            JournalQuery {
                since: 88241,
                limit: 500
            }
        );
        query
            .reply(query.key_expr().clone(), wire::encode(&answer))
            .await
            .unwrap();
    });

    let selector = format!(
        "{key}?{}",
        JournalQuery {
            since: 88241,
            limit: 500
        }
        .to_parameters()
    );
    // The queryable is declared before the get, but its declaration may still be
    // travelling to the other peer: ask until it answers.
    let reply_page = wait_until("a journal reply", async || {
        let replies = pair.connector.get(selector.as_str()).await.unwrap();
        let reply = replies.recv_async().await.ok()?;
        let sample = reply.result().expect("journal replies ok");
        Some(wire::decode::<JournalPage>(&sample.payload().to_bytes()).unwrap())
    })
    .await;
    assert_eq!(reply_page, page);
    within("the queryable task", server).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn liveliness_tokens_mark_a_robot_alive_and_gone() {
    let pair = SessionPair::open().await;
    let robot_id = RobotId::new("sphere-04").unwrap();
    let alive = within(
        "liveliness subscriber",
        pair.connector
            .liveliness()
            .declare_subscriber(Topic::Alive.all_robots())
            .history(true),
    )
    .await
    .unwrap();
    let token = within(
        "token",
        pair.listener
            .liveliness()
            .declare_token(robot_id.key(Topic::Alive).to_string()),
    )
    .await
    .unwrap();

    let appeared = within("robot appears", alive.recv_async()).await.unwrap();
    assert_eq!(appeared.kind(), SampleKind::Put);
    assert_eq!(
        appeared
            .key_expr()
            .as_str()
            .parse::<RobotKey>()
            .unwrap()
            .robot_id,
        robot_id
    );

    within("undeclare", token.undeclare()).await.unwrap();
    let gone = within("robot leaves", alive.recv_async()).await.unwrap();
    assert_eq!(gone.kind(), SampleKind::Delete);
}

/// A peer with Zenoh's default configuration (a 1 GiB message cap) puts a message
/// larger than any frame: the receiving session, capped at
/// `wire::MAX_MESSAGE_BYTES`, drops it in Zenoh's reassembly and keeps the link, so
/// the small message after it arrives first; the largest frame the wire allows (a
/// JPEG of `MAX_JPEG_BYTES` with an attachment of `MAX_JSON_BYTES`) still arrives.
#[tokio::test(flavor = "multi_thread")]
async fn a_message_larger_than_any_frame_is_dropped_and_the_link_carries_on() {
    let (receiver, endpoint) = seatrack_tests::open_listening(ZenohSettings::loopback(
        vec![seatrack_tests::ANY_PORT.to_owned()],
        vec![],
    ))
    .await;
    let mut config = ZenohSettings::loopback(vec![], vec![endpoint])
        .to_config()
        .unwrap();
    config
        .insert_json5(MAX_MESSAGE_SIZE_KEY, &(1usize << 30).to_string())
        .unwrap();
    let peer = within("the peer's session", zenoh::open(config))
        .await
        .unwrap();
    let robot_id = RobotId::new("sphere-04").unwrap();
    let subscriber = within(
        "subscribe",
        receiver.declare_subscriber(Topic::Frame.all_robots()),
    )
    .await
    .unwrap();
    let publisher = within(
        "publisher",
        peer.declare_publisher(robot_id.key(Topic::Frame).to_string()),
    )
    .await
    .unwrap();
    wait_for_match(&publisher).await;

    let too_large = vec![1u8; wire::MAX_MESSAGE_BYTES + (1 << 20)];
    let small = vec![2u8; 1000];
    let largest_frame = vec![3u8; wire::MAX_JPEG_BYTES];
    let largest_attachment = vec![b' '; wire::MAX_JSON_BYTES];
    within("put too large", publisher.put(too_large))
        .await
        .unwrap();
    within("put small", publisher.put(small.clone()))
        .await
        .unwrap();
    within(
        "put the largest frame",
        publisher
            .put(largest_frame.clone())
            .attachment(largest_attachment.clone()),
    )
    .await
    .unwrap();

    let first = within("the first sample", subscriber.recv_async())
        .await
        .unwrap();
    assert_eq!(
        first.payload().len(),
        small.len(),
        "the message larger than any frame was delivered"
    );
    let second = within("the largest frame", subscriber.recv_async())
        .await
        .unwrap();
    assert_eq!(second.payload().to_bytes().as_ref(), &largest_frame[..]);
    assert_eq!(
        second.attachment().map(|a| a.len()),
        Some(largest_attachment.len())
    );
}
