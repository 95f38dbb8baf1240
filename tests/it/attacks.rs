//! Attacks on the secured demo (issue 16), as a peer on the same network would try
//! them, on loopback only: real Zenoh sessions against the demo's shore, which runs
//! mutual TLS with the fleet's certificates and the access control generated from its
//! enrolment. What the shore accepted is watched from its own session, so "refused"
//! means the shore never saw it.
//!
//! Each check ends on a positive control sent after the attack over the same link, so
//! the attack's absence is not a race: what arrives after it was processed after it.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use seatrack::demo::{Demo, DemoOptions};
use seatrack::fleet;
use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::session::ZenohSettings;
use seatrack_common::wire::{self, Command, CommandAck, RobotStatus, TrackUpdate, examples};
use seatrack_tests::{count_zenoh_tls_refusals, wait_until_long, within, within_long};
use zenoh::sample::Sample;

use crate::shore_support::metric_value;
use crate::system_support::Api;

/// The shore's `/metrics` series of what zenoh itself refused.
const TLS_REFUSED: &str = "seatrack_shore_zenoh_refused_total{reason=\"tls_handshake\"}";
const ACCESS_DENIED: &str = "seatrack_shore_zenoh_refused_total{reason=\"access_control\"}";

async fn metric(api: &Api, series: &str) -> u64 {
    let (status, text) = api.get("/metrics").await;
    assert_eq!(status, reqwest::StatusCode::OK);
    metric_value(text.as_str().expect("metrics are text"), series)
}

/// A key and a payload, as a subscriber got them.
type KeyedPayload = (String, Vec<u8>);

/// Everything a session's subscriber on `seatrack/**` got (here, mostly the shore's
/// own session): key and payload.
#[derive(Clone, Default)]
pub(crate) struct Seen(pub(crate) Arc<Mutex<Vec<KeyedPayload>>>);

impl Seen {
    /// A subscriber of `session` on everything, recording into a new `Seen`.
    pub(crate) async fn watch(session: &zenoh::Session) -> (Seen, zenoh::pubsub::Subscriber<()>) {
        let seen = Seen::default();
        let sink = seen.clone();
        let subscriber = within(
            "a subscriber on everything",
            session
                .declare_subscriber("seatrack/**")
                .callback(move |sample| sink.push(&sample)),
        )
        .await
        .unwrap();
        (seen, subscriber)
    }

    fn push(&self, sample: &Sample) {
        self.0.lock().unwrap().push((
            sample.key_expr().as_str().to_owned(),
            sample.payload().to_bytes().into_owned(),
        ));
    }

    pub(crate) fn contains_payload(&self, payload: &[u8]) -> bool {
        self.0.lock().unwrap().iter().any(|(_, p)| p == payload)
    }

    fn on_key(&self, key: &str) -> Vec<Vec<u8>> {
        self.0
            .lock()
            .unwrap()
            .iter()
            .filter(|(k, _)| k == key)
            .map(|(_, p)| p.clone())
            .collect()
    }

    async fn wait_for(&self, what: &str, found: impl Fn(&Seen) -> bool) {
        wait_until_long(what, async || found(self)).await;
    }
}

/// The forged messages an attacker sends "as" `victim`.
pub(crate) fn forgeries(victim: &RobotId) -> Vec<(Topic, Vec<u8>)> {
    let mut track: TrackUpdate = examples::decoded("TrackUpdate");
    track.robot_id = victim.clone();
    track.seq = 1_000_000_000;
    let mut status: RobotStatus = examples::decoded("RobotStatus");
    status.robot_id = victim.clone();
    status.seq = 1_000_000_001;
    let mut ack: CommandAck = examples::decoded("CommandAck:accepted");
    ack.robot_id = victim.clone();
    ack.command_id = "forged-ack".into();
    let mut stop: Command = examples::decoded("Command:stop");
    stop.robot_id = victim.clone();
    stop.command_id = "forged-stop".into();
    stop.issued_at_us = seatrack_common::time::now_us();
    vec![
        (Topic::Tracks, wire::encode(&track)),
        (Topic::Status, wire::encode(&status)),
        (Topic::Ack, wire::encode(&ack)),
        (Topic::Cmd, wire::encode(&stop)),
    ]
}

pub(crate) async fn put_all(
    session: &zenoh::Session,
    victim: &RobotId,
    forged: &[(Topic, Vec<u8>)],
) {
    for (topic, payload) in forged {
        within(
            "a forged put",
            session.put(victim.key(*topic).to_string(), payload.clone()),
        )
        .await
        .unwrap();
    }
}

/// How many journal replies `session` gets for a read of `victim`'s whole journal.
pub(crate) async fn journal_replies(session: &zenoh::Session, victim: &RobotId) -> usize {
    let replies = within(
        "a journal query",
        session
            .get(format!("{}?since=1;limit=100", victim.key(Topic::Journal)))
            .timeout(Duration::from_secs(2)),
    )
    .await
    .unwrap();
    let mut count = 0;
    while let Ok(reply) = within("a journal reply", replies.recv_async()).await {
        if reply.result().is_ok() {
            count += 1;
        }
    }
    count
}

async fn peers(session: &zenoh::Session) -> usize {
    within("the peer list", session.info().peers_zid())
        .await
        .count()
}

#[tokio::test(flavor = "multi_thread")]
async fn the_secured_demo_refuses_unauthenticated_peers_and_robots_speaking_for_others() {
    count_zenoh_tls_refusals();
    let dir = tempfile::tempdir().unwrap();
    // A second enrolled robot, the attacker with real credentials of its own.
    let fleet_dir = dir.path().join("fleet");
    fleet::init(&fleet_dir, &[]).unwrap();
    let rogue = RobotId::new("rogue-02").unwrap();
    let rogue_identity = fleet::enroll(&fleet_dir, &rogue, &[]).unwrap();
    // A certificate saying "sphere-01" from a CA the fleet does not trust.
    let foreign = dir.path().join("foreign");
    fleet::init(&foreign, &[]).unwrap();
    let victim = RobotId::new("sphere-01").unwrap();
    let impostor_identity = fleet::enroll(&foreign, &victim, &[]).unwrap();

    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let options = DemoOptions {
        robots: 1,
        record_frames_fps: 0.0,
        ..DemoOptions::new(dir.path())
    };
    let demo = within_long("the demo to start", Demo::start(options, listener))
        .await
        .unwrap();
    assert_eq!(demo.robots[0].id, victim);
    assert!(demo.zenoh_endpoint.starts_with("tls/127.0.0.1:"));
    let port = demo.zenoh_endpoint.rsplit(':').next().unwrap().to_owned();
    let api = Api::login(&demo.url, &demo.operator.username, &demo.operator.password).await;
    // (The TLS count is the process's, which other tests share: compared, not equal.)
    let tls_refused_before = metric(&api, TLS_REFUSED).await;
    let denied_before = metric(&api, ACCESS_DENIED).await;

    let seen = Seen::default();
    let watcher = seen.clone();
    let _watch = within(
        "the shore-side watch",
        demo.session
            .declare_subscriber("seatrack/**")
            .callback(move |sample| watcher.push(&sample)),
    )
    .await
    .unwrap();
    let forged = forgeries(&victim);

    // 1. No credentials: plain TCP to the shore's TLS port gets no link at all.
    let plain = within(
        "a plain session",
        zenoh::open(
            ZenohSettings::loopback(vec![], vec![format!("tcp/127.0.0.1:{port}")])
                .to_config()
                .unwrap(),
        ),
    )
    .await
    .unwrap();
    // 2. A certificate of another CA, claiming to be the victim.
    let impostor = within(
        "an impostor session",
        zenoh::open(
            ZenohSettings::enrolled(
                impostor_identity,
                vec![],
                vec![format!("tls/127.0.0.1:{port}")],
            )
            .to_config()
            .unwrap(),
        ),
    )
    .await
    .unwrap();
    for (who, session) in [("plain", &plain), ("impostor", &impostor)] {
        put_all(session, &victim, &forged).await;
        assert_eq!(
            journal_replies(session, &victim).await,
            0,
            "{who} read the journal"
        );
        assert_eq!(peers(session).await, 0, "{who} got a link to the shore");
    }
    // Both were refused in the TLS handshake, and the shore counts that.
    wait_until_long("the refused handshakes in /metrics", async || {
        metric(&api, TLS_REFUSED).await >= tls_refused_before + 2
    })
    .await;

    // 3. An enrolled robot speaking for another: its link is up, every forgery is
    //    refused by the shore's access control.
    let rogue_session = within(
        "the rogue robot's session",
        zenoh::open(
            ZenohSettings::enrolled(rogue_identity, vec![], vec![demo.zenoh_endpoint.clone()])
                .to_config()
                .unwrap(),
        ),
    )
    .await
    .unwrap();
    // Its own track first: the link is up and the shore's declarations have reached it.
    let own_track = |seq: u64| {
        let mut own: TrackUpdate = examples::decoded("TrackUpdate");
        own.robot_id = rogue.clone();
        own.seq = seq;
        wire::encode(&own)
    };
    let own_key = rogue.key(Topic::Tracks).to_string();
    let first = own_track(1);
    wait_until_long("the rogue's first own track at the shore", async || {
        if seen.on_key(&own_key).contains(&first) {
            return true;
        }
        within(
            "the rogue's own track",
            rogue_session.put(own_key.clone(), first.clone()),
        )
        .await
        .unwrap();
        false
    })
    .await;
    let overheard = Seen::default();
    let listening = overheard.clone();
    let _eavesdrop = within(
        "the rogue's subscriber on everything",
        rogue_session
            .declare_subscriber("seatrack/**")
            .callback(move |sample| listening.push(&sample)),
    )
    .await
    .unwrap();
    put_all(&rogue_session, &victim, &forged).await;
    assert_eq!(
        journal_replies(&rogue_session, &victim).await,
        0,
        "the rogue read another robot's journal"
    );
    // The positive control, on the same link after the forgeries: the rogue's own
    // track is accepted, so everything before it has been through the shore.
    let own = own_track(2);
    within(
        "the rogue's own track",
        rogue_session.put(own_key.clone(), own.clone()),
    )
    .await
    .unwrap();
    seen.wait_for("the rogue's own track at the shore", |seen| {
        seen.on_key(&own_key).contains(&own)
    })
    .await;
    for (topic, payload) in &forged {
        assert!(
            !seen.contains_payload(payload),
            "the shore took a forged {topic:?} for {victim}"
        );
    }
    // Each forged put was dropped by zenoh's access control on arrival, and counted
    // (the journal query never leaves the rogue: it is told of no journal to ask).
    wait_until_long("the access control's drops in /metrics", async || {
        metric(&api, ACCESS_DENIED).await >= denied_before + forged.len() as u64
    })
    .await;

    // 4. A real command: the victim obeys it (its first ack is this command's, so no
    //    forged command was obeyed before it), and the rogue overhears nothing of it.
    let (status, body) = api
        .command(&victim, serde_json::json!({"type": "resume"}))
        .await;
    assert_eq!(status, reqwest::StatusCode::OK, "{body}");
    let command_id = body["command_id"].as_str().unwrap().to_owned();
    let ack_key = victim.key(Topic::Ack).to_string();
    let acks: Vec<CommandAck> = seen
        .on_key(&ack_key)
        .iter()
        .map(|payload| wire::decode(payload).unwrap())
        .collect();
    assert_eq!(
        acks.first().map(|ack| ack.command_id.as_str()),
        Some(command_id.as_str())
    );
    let cmd_key = victim.key(Topic::Cmd).to_string();
    let victim_keys = format!("seatrack/{victim}/");
    // (Its own forgeries reach its own subscriber locally: not overheard.)
    let heard: Vec<String> = overheard
        .0
        .lock()
        .unwrap()
        .iter()
        .filter(|(key, payload)| {
            key.starts_with(&victim_keys) && !forged.iter().any(|(_, forged)| forged == payload)
        })
        .map(|(key, _)| key.clone())
        .collect();
    assert!(heard.is_empty(), "the rogue overheard {heard:?}");

    // 5. A replay of that command, even from the shore's own session: the robot
    //    refuses a command id it has seen.
    let sent = seen.on_key(&cmd_key);
    let original = sent
        .iter()
        .find(|payload| {
            wire::decode::<Command>(payload).is_ok_and(|command| command.command_id == command_id)
        })
        .expect("the shore's command on the robot's key")
        .clone();
    within("the replay", demo.session.put(cmd_key.clone(), original))
        .await
        .unwrap();
    seen.wait_for("the replay's ack", |seen| {
        seen.on_key(&ack_key)
            .iter()
            .filter_map(|payload| wire::decode::<CommandAck>(payload).ok())
            .filter(|ack| ack.command_id == command_id)
            .count()
            == 2
    })
    .await;
    let replay_ack = seen
        .on_key(&ack_key)
        .iter()
        .filter_map(|payload| wire::decode::<CommandAck>(payload).ok())
        .filter(|ack| ack.command_id == command_id)
        .nth(1)
        .unwrap();
    match replay_ack.outcome {
        wire::AckOutcome::Rejected { detail, .. } => {
            assert!(detail.contains("already seen"), "{detail}")
        }
        other => panic!("the replay was obeyed: {other:?}"),
    }
    // The audit log keeps the first answer: accepted.
    let (_, audit) = api.get("/api/v1/commands").await;
    let row = audit
        .as_array()
        .unwrap()
        .iter()
        .find(|row| row["command_id"] == command_id.as_str())
        .unwrap();
    assert_eq!(row["outcome"], "accepted", "{row}");

    for session in [plain, impostor, rogue_session] {
        let _ = session.close().await;
    }
    within_long("the demo to stop", demo.stop()).await.unwrap();
}
