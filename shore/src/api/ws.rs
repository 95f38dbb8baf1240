//! The websocket `/api/v1/ws`: a client subscribes to robots and receives JSON
//! track, status and event messages and binary JPEG frames.
//!
//! The session logic ([`run_session`]) is written against `Stream`/`Sink` of plain
//! [`WsIn`]/[`WsOut`] values, so tests drive it with channels; [`websocket`] only
//! adapts axum's socket to it.
//!
//! Delivery promises:
//! - frames are latest-only per client and robot: a frame waiting to be sent is
//!   replaced by a newer one (counted in `websocket_frames_dropped`), so a slow
//!   client never builds a backlog and never slows the others;
//! - tracks, status and events are never dropped silently: a client that falls
//!   more than the live buffer behind gets `{"type":"lagged","missed":n}` followed
//!   by a fresh `snapshot` of its robots (and can page the gap from
//!   `/api/v1/robots/{robot_id}/tracks`).

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Weak};
use std::time::Duration;

use axum::extract::State;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::response::Response;
use bytes::Bytes;
use futures_util::{Sink, SinkExt, Stream, StreamExt};
use seatrack_common::keys::{KeyError, RobotId};
use seatrack_common::time::{now_us, seconds_between};
use serde::{Deserialize, Serialize};
use tokio::sync::broadcast::error::{RecvError, TryRecvError};
use tokio_util::sync::CancellationToken;

use super::auth::AuthUser;
use super::error::{ApiError, ErrorBody};
use super::logs::EventView;
use super::robots::RobotView;
use super::state::AppState;
use crate::auth::User;
use crate::fleet::{Fleet, Frame, Lagged, Live, LiveMessage};
use crate::metrics::Metrics;

/// Version of the websocket message set.
pub const WS_PROTOCOL: u32 = 1;
/// Largest message (and frame) a client may send; anything larger closes the socket.
pub const MAX_CLIENT_MESSAGE_BYTES: usize = 64 * 1024;
/// Most robot ids one connection may subscribe to by name (`"*"` is one).
pub const MAX_SUBSCRIPTIONS: usize = 256;

/// Longest a client may take to accept one message. A client that takes longer (a
/// laptop gone from the WiFi without closing, a browser that stopped reading) is
/// closed, so its connection stops counting against its user's live limit and the
/// shore's, instead of lasting until TCP gives up (15 minutes or more).
pub const SEND_TIMEOUT: Duration = Duration::from_secs(20);

/// The session's side of the socket: every message sent under [`SEND_TIMEOUT`].
struct Outgoing<O> {
    sink: O,
    timed_out: bool,
}

impl<O: Sink<WsOut> + Unpin> Outgoing<O> {
    /// Sends `message`; `false` when the socket is closed or the client took longer
    /// than [`SEND_TIMEOUT`] (then the session ends).
    async fn send(&mut self, message: WsOut) -> bool {
        match tokio::time::timeout(SEND_TIMEOUT, self.sink.send(message)).await {
            Ok(sent) => sent.is_ok(),
            Err(_) => {
                self.timed_out = true;
                false
            }
        }
    }
}

/// How often the session pings its client (a browser answers with a pong by
/// itself).
pub const PING_EVERY: Duration = Duration::from_secs(30);
/// A client heard nothing from (no pong, no message) for this long is closed: it
/// has gone without closing, and while nothing is written to it the write
/// timeouts cannot tell.
pub const SILENT_FOR: Duration = Duration::from_secs(75);

/// A message from the client, as the session sees it.
#[derive(Debug, Clone, PartialEq)]
pub enum WsIn {
    Text(String),
    Binary(Bytes),
    /// The answer to a [`WsOut::Ping`].
    Pong,
    Close,
}

/// A message to the client.
#[derive(Debug, Clone, PartialEq)]
pub enum WsOut {
    Text(String),
    Binary(Bytes),
    /// Asks for a pong ([`PING_EVERY`]).
    Ping,
}

/// What a client may send.
#[derive(Debug, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ClientMessage {
    /// Add robots (`"*"` for all, now and later); `frames` (default true) asks for JPEGs.
    Subscribe {
        robots: Vec<String>,
        #[serde(default = "yes")]
        frames: bool,
    },
    Unsubscribe {
        robots: Vec<String>,
    },
    Ping,
}

fn yes() -> bool {
    true
}

/// What the server sends as text.
#[derive(Debug, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage<'a> {
    Hello {
        protocol: u32,
        username: &'a str,
        role: &'a str,
    },
    Subscribed {
        robots: Vec<String>,
        all: bool,
        frames: bool,
    },
    /// The current state of the subscribed robots (after subscribing or a resync).
    Snapshot {
        robots: Vec<RobotView>,
    },
    Track {
        robot_id: &'a str,
        update: &'a seatrack_common::wire::TrackUpdate,
    },
    Status {
        robot_id: &'a str,
        status: &'a seatrack_common::wire::RobotStatus,
    },
    Event {
        event: EventView,
    },
    /// The client fell behind: `missed` track/status/event messages were not sent;
    /// a snapshot follows.
    Lagged {
        missed: u64,
    },
    /// `server_time_us` is the shore's clock when answering, so a client can
    /// estimate its offset from the shore (NTP-style, with the round trip).
    Pong {
        server_time_us: i64,
    },
    Error {
        message: String,
    },
}

impl ServerMessage<'_> {
    fn to_text(&self) -> String {
        // Every field is a string, number, bool or wire type: serialising cannot fail.
        serde_json::to_string(self).unwrap_or_default()
    }

    fn to_out(&self) -> WsOut {
        WsOut::Text(self.to_text())
    }
}

/// The binary frame message: a 4-byte big-endian length of a JSON header
/// (`robot_id`, `frame_seq`, `captured_at_us`, `width_px`, `height_px`,
/// `jpeg_quality`), the header, then the JPEG bytes.
pub fn encode_frame(frame: &Frame) -> Bytes {
    let header = serde_json::json!({
        "robot_id": frame.meta.robot_id.as_str(),
        "frame_seq": frame.meta.frame_seq,
        "captured_at_us": frame.meta.captured_at_us,
        "width_px": frame.meta.image.width_px,
        "height_px": frame.meta.image.height_px,
        "jpeg_quality": frame.meta.jpeg_quality,
    })
    .to_string();
    let mut out = Vec::with_capacity(4 + header.len() + frame.jpeg.len());
    out.extend_from_slice(&(header.len() as u32).to_be_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&frame.jpeg);
    Bytes::from(out)
}

/// Splits a binary frame message into its header JSON and JPEG.
pub fn decode_frame(message: &[u8]) -> Option<(serde_json::Value, &[u8])> {
    let length = u32::from_be_bytes(message.get(..4)?.try_into().ok()?) as usize;
    let header = message.get(4..4 + length)?;
    Some((
        serde_json::from_slice(header).ok()?,
        message.get(4 + length..)?,
    ))
}

#[derive(Default)]
struct Subscription {
    all: bool,
    robots: BTreeSet<RobotId>,
    frames: bool,
}

impl Subscription {
    fn wants(&self, robot_id: &RobotId) -> bool {
        self.all || self.robots.contains(robot_id)
    }
}

/// Serves one websocket client until it closes, the sink fails, or `shutdown`.
pub async fn run_session<I, O>(
    fleet: Arc<Fleet>,
    metrics: Arc<Metrics>,
    user: User,
    mut incoming: I,
    outgoing: O,
    shutdown: CancellationToken,
) where
    I: Stream<Item = WsIn> + Unpin,
    O: Sink<WsOut> + Unpin,
{
    metrics.websocket_clients.inc();
    let mut outgoing = Outgoing {
        sink: outgoing,
        timed_out: false,
    };
    let mut live = fleet.subscribe_live();
    let mut frames = fleet.subscribe_frames();
    let mut subscription = Subscription::default();
    let mut pending_frames = PendingFrames::default();
    let role = user.role.to_string();
    let hello = ServerMessage::Hello {
        protocol: WS_PROTOCOL,
        username: &user.username,
        role: &role,
    };
    let mut open = outgoing.send(hello.to_out()).await;
    let mut heard_at = tokio::time::Instant::now();
    let mut ping = tokio::time::interval_at(heard_at + PING_EVERY, PING_EVERY);
    while open {
        // Biased, in this order: tracks and events before frames, so a 60 KB JPEG
        // never waits in front of a track update (frames are latest-only and can
        // afford to yield).
        tokio::select! {
            biased;
            _ = shutdown.cancelled() => break,
            message = incoming.next() => {
                let Some(message) = message else { break };
                heard_at = tokio::time::Instant::now();
                open = match message {
                    WsIn::Pong => true,
                    WsIn::Close => false,
                    WsIn::Binary(_) => {
                        metrics.count_websocket_malformed("binary");
                        send(&mut outgoing, &ServerMessage::Error { message: "binary messages are not accepted".into() }).await
                    }
                    WsIn::Text(text) => handle_client(&text, &fleet, &metrics, &mut subscription, &mut pending_frames, &mut outgoing).await,
                };
            }
            _ = ping.tick() => {
                if heard_at.elapsed() >= SILENT_FOR {
                    metrics.websocket_silent.inc();
                    tracing::warn!(username = %user.username, "websocket client silent for {} s; closed", SILENT_FOR.as_secs());
                    break;
                }
                open = outgoing.send(WsOut::Ping).await;
            }
            received = live.recv() => {
                open = match received {
                    Ok(message) => forward_live(&message, &subscription, &metrics, &mut outgoing).await,
                    Err(Lagged(missed)) => {
                        metrics.websocket_resyncs.inc();
                        tracing::warn!(username = %user.username, missed, "websocket client fell behind; resynchronising");
                        send(&mut outgoing, &ServerMessage::Lagged { missed }).await
                            && send_snapshot(&fleet, &subscription, &mut outgoing).await
                    }
                };
            }
            received = frames.recv() => {
                let mut received = Some(received);
                // Take every frame already waiting, so only the newest per robot is sent.
                while let Some(result) = received.take() {
                    match result {
                        Ok(robot_id) => {
                            if subscription.frames && subscription.wants(&robot_id)
                                && !pending_frames.wait_for(robot_id)
                            {
                                metrics.websocket_frames_dropped.inc();
                            }
                        }
                        Err(RecvError::Lagged(missed)) => {
                            metrics.websocket_frames_dropped.inc_by(missed);
                            if subscription.frames {
                                for robot_id in fleet.robot_ids() {
                                    if subscription.wants(&robot_id) {
                                        pending_frames.wait_for(robot_id);
                                    }
                                }
                            }
                        }
                        Err(RecvError::Closed) => open = false,
                    }
                    received = match frames.try_recv() {
                        Ok(frame) => Some(Ok(frame)),
                        Err(TryRecvError::Lagged(missed)) => Some(Err(RecvError::Lagged(missed))),
                        Err(TryRecvError::Empty | TryRecvError::Closed) => None,
                    };
                }
            }
            _ = std::future::ready(()), if !pending_frames.is_empty() => {
                if let Some(frame) = pending_frames.next(&fleet) {
                    open = outgoing.send(WsOut::Binary(frame.encoded_once(encode_frame))).await;
                    metrics.capture_to_websocket.observe(seconds_between(frame.meta.captured_at_us, now_us()));
                }
            }
        }
    }
    if outgoing.timed_out {
        // Not closed politely: the close would wait behind the message the client
        // is not taking. Dropping the socket ends the connection.
        metrics.websocket_send_timeouts.inc();
        tracing::warn!(username = %user.username, "websocket client took no message for {} s; closed", SEND_TIMEOUT.as_secs());
    } else {
        let _ = tokio::time::timeout(SEND_TIMEOUT, outgoing.sink.close()).await;
    }
    metrics.websocket_clients.dec();
}

/// The robots a client is to be sent a frame of: those whose latest frame changed
/// since it was last sent one of theirs. It holds ids, not frames: what is sent is
/// the robot's latest frame when its turn comes, read from the fleet, so a client
/// that falls behind pins no frame.
#[derive(Debug, Default)]
struct PendingFrames {
    waiting: BTreeSet<RobotId>,
    /// The frame last sent of each robot, so a robot marked waiting after a lapped
    /// notification is not sent the same frame again. A `Weak` keeps only its
    /// allocation's identity, not its JPEG.
    sent: BTreeMap<RobotId, Weak<Frame>>,
    /// Where the round-robin over waiting robots stands.
    last: Option<RobotId>,
}

impl PendingFrames {
    /// Marks the robot as having a new frame; `false` when it was already waiting
    /// (the frame it waited with is superseded).
    fn wait_for(&mut self, robot_id: RobotId) -> bool {
        self.waiting.insert(robot_id)
    }

    fn is_empty(&self) -> bool {
        self.waiting.is_empty()
    }

    fn clear(&mut self) {
        self.waiting.clear();
        self.sent.clear();
    }

    fn retain(&mut self, mut keep: impl FnMut(&RobotId) -> bool) {
        self.waiting.retain(&mut keep);
        self.sent.retain(|robot_id, _| keep(robot_id));
    }

    /// The next waiting robot's latest frame, round-robin over the waiting robots,
    /// skipping any whose latest frame this client has been sent already.
    fn next(&mut self, fleet: &Fleet) -> Option<Arc<Frame>> {
        use std::ops::Bound::{Excluded, Unbounded};
        loop {
            let robot_id = self
                .last
                .as_ref()
                .and_then(|last| {
                    self.waiting
                        .range::<RobotId, _>((Excluded(last), Unbounded))
                        .next()
                })
                .or_else(|| self.waiting.first())
                .cloned()?;
            self.waiting.remove(&robot_id);
            self.last = Some(robot_id.clone());
            let Some(frame) = fleet.latest_frame(&robot_id) else {
                continue;
            };
            let sent = self
                .sent
                .get(&robot_id)
                .is_some_and(|sent| std::ptr::eq(sent.as_ptr(), Arc::as_ptr(&frame)));
            if !sent {
                self.sent.insert(robot_id, Arc::downgrade(&frame));
                return Some(frame);
            }
        }
    }
}

async fn send<O: Sink<WsOut> + Unpin>(
    outgoing: &mut Outgoing<O>,
    message: &ServerMessage<'_>,
) -> bool {
    outgoing.send(message.to_out()).await
}

async fn send_snapshot<O: Sink<WsOut> + Unpin>(
    fleet: &Fleet,
    subscription: &Subscription,
    outgoing: &mut Outgoing<O>,
) -> bool {
    let robots = fleet
        .snapshots()
        .iter()
        .filter(|snapshot| subscription.wants(&snapshot.robot_id))
        .map(RobotView::from_snapshot)
        .collect();
    send(outgoing, &ServerMessage::Snapshot { robots }).await
}

/// The websocket text of a live message (what every client is sent of it).
fn live_text(message: &LiveMessage) -> String {
    match message {
        LiveMessage::Track(update) => ServerMessage::Track {
            robot_id: update.robot_id.as_str(),
            update,
        }
        .to_text(),
        LiveMessage::Status(status) => ServerMessage::Status {
            robot_id: status.robot_id.as_str(),
            status,
        }
        .to_text(),
        LiveMessage::Event(event) => ServerMessage::Event {
            event: EventView::from(&**event),
        }
        .to_text(),
    }
}

async fn forward_live<O: Sink<WsOut> + Unpin>(
    live: &Live,
    subscription: &Subscription,
    metrics: &Metrics,
    outgoing: &mut Outgoing<O>,
) -> bool {
    let wanted = match &live.message {
        LiveMessage::Track(update) => subscription.wants(&update.robot_id),
        LiveMessage::Status(status) => subscription.wants(&status.robot_id),
        // Events go to every client: the events panel shows the whole fleet.
        LiveMessage::Event(_) => true,
    };
    if !wanted {
        return true;
    }
    // Encoded by the first client to get here, shared by the others.
    let text = live.encoded_once(live_text);
    let sent = outgoing.send(WsOut::Text(text)).await;
    if let LiveMessage::Track(update) = &live.message {
        metrics
            .capture_to_websocket
            .observe(seconds_between(update.captured_at_us, now_us()));
    }
    sent
}

async fn handle_client<O: Sink<WsOut> + Unpin>(
    text: &str,
    fleet: &Fleet,
    metrics: &Metrics,
    subscription: &mut Subscription,
    pending_frames: &mut PendingFrames,
    outgoing: &mut Outgoing<O>,
) -> bool {
    let message = match serde_json::from_str::<ClientMessage>(text) {
        Ok(message) => message,
        Err(error) => {
            metrics.count_websocket_malformed("json");
            return send(
                outgoing,
                &ServerMessage::Error {
                    message: format!("bad message: {error}"),
                },
            )
            .await;
        }
    };
    match message {
        ClientMessage::Ping => {
            send(
                outgoing,
                &ServerMessage::Pong {
                    server_time_us: now_us(),
                },
            )
            .await
        }
        ClientMessage::Subscribe { robots, frames } => {
            let (all, ids) = match parse_robots(robots) {
                Ok(parsed) => parsed,
                Err(error) => return refuse_robot_id(metrics, &error, outgoing).await,
            };
            let mut robots = subscription.robots.clone();
            robots.extend(ids);
            if robots.len() > MAX_SUBSCRIPTIONS {
                metrics.count_websocket_malformed("subscriptions");
                return send(
                    outgoing,
                    &ServerMessage::Error {
                        message: format!(
                            "at most {MAX_SUBSCRIPTIONS} robots per connection (\"*\" subscribes to all)"
                        ),
                    },
                )
                .await;
            }
            subscription.all |= all;
            subscription.robots = robots;
            subscription.frames = frames;
            if !frames {
                pending_frames.clear();
            }
            send_subscribed(subscription, outgoing).await
                && send_snapshot(fleet, subscription, outgoing).await
        }
        ClientMessage::Unsubscribe { robots } => {
            let (all, ids) = match parse_robots(robots) {
                Ok(parsed) => parsed,
                Err(error) => return refuse_robot_id(metrics, &error, outgoing).await,
            };
            if all {
                subscription.all = false;
                subscription.robots.clear();
            }
            for robot_id in &ids {
                subscription.robots.remove(robot_id);
            }
            pending_frames.retain(|robot_id| subscription.wants(robot_id));
            send_subscribed(subscription, outgoing).await
        }
    }
}

/// A subscribe/unsubscribe list: `"*"` (every robot) and robot ids. One bad id
/// refuses the whole message, so nothing of it is applied.
fn parse_robots(robots: Vec<String>) -> Result<(bool, Vec<RobotId>), KeyError> {
    let mut all = false;
    let mut ids = Vec::new();
    for raw in robots {
        if raw == "*" {
            all = true;
        } else {
            ids.push(RobotId::new(raw)?);
        }
    }
    Ok((all, ids))
}

/// Counts a message naming an invalid robot id and tells the client why.
async fn refuse_robot_id<O: Sink<WsOut> + Unpin>(
    metrics: &Metrics,
    error: &KeyError,
    outgoing: &mut Outgoing<O>,
) -> bool {
    metrics.count_websocket_malformed("robot_id");
    send(
        outgoing,
        &ServerMessage::Error {
            message: error.to_string(),
        },
    )
    .await
}

/// A browser's websocket carries the page's `Origin`: it must be this shore's own
/// (the `Host` it was asked by) or one of `--cors-origin`, so another site open in the
/// operator's browser cannot ride the session cookie (cross-site websocket
/// hijacking). Clients that send no `Origin` (not browsers) pass.
pub fn check_origin(headers: &axum::http::HeaderMap, allowed: &[String]) -> Result<(), ApiError> {
    let Some(origin) = headers.get(axum::http::header::ORIGIN) else {
        return Ok(());
    };
    let origin = origin.to_str().unwrap_or_default();
    let host = headers
        .get(axum::http::header::HOST)
        .and_then(|host| host.to_str().ok())
        .unwrap_or_default();
    let own = !host.is_empty()
        && (origin == format!("http://{host}") || origin == format!("https://{host}"));
    if own || allowed.iter().any(|allowed| allowed == origin) {
        Ok(())
    } else {
        Err(ApiError::Forbidden(format!(
            "websocket origin {origin:?} is not this shore's"
        )))
    }
}

/// Tells the client what it is now subscribed to.
async fn send_subscribed<O: Sink<WsOut> + Unpin>(
    subscription: &Subscription,
    outgoing: &mut Outgoing<O>,
) -> bool {
    let robots = subscription
        .robots
        .iter()
        .map(ToString::to_string)
        .collect();
    send(
        outgoing,
        &ServerMessage::Subscribed {
            robots,
            all: subscription.all,
            frames: subscription.frames,
        },
    )
    .await
}

/// The live websocket (see docs/shore.md for the messages). Authenticated by the
/// session cookie or a bearer token on the upgrade request.
#[utoipa::path(get, path = "/api/v1/ws", tag = "live",
    responses((status = 101, description = "switching to the websocket protocol"),
        (status = 400, description = "not a websocket upgrade request", body = ErrorBody),
        (status = 401, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn websocket(
    State(state): State<AppState>,
    AuthUser(user): AuthUser,
    headers: axum::http::HeaderMap,
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    // A request that is not an upgrade leaves through the one error type too.
    let upgrade = upgrade.map_err(|rejection| ApiError::BadRequest(rejection.body_text()))?;
    check_origin(&headers, &state.options.cors_origins)?;
    // Past the user's live limit the socket is refused before the upgrade.
    let live = super::auth::live_connection(&state, &user, &headers).await?;
    let upgrade = upgrade
        .max_message_size(MAX_CLIENT_MESSAGE_BYTES)
        .max_frame_size(MAX_CLIENT_MESSAGE_BYTES);
    Ok(upgrade.on_upgrade(move |socket: WebSocket| async move {
        let (sink, stream) = socket.split();
        let metrics = state.metrics.clone();
        let incoming = stream.filter_map(move |message| {
            std::future::ready(match message {
                Ok(Message::Text(text)) => Some(WsIn::Text(text.as_str().to_owned())),
                Ok(Message::Binary(bytes)) => Some(WsIn::Binary(bytes)),
                Err(error) => {
                    // tungstenite's capacity error: over MAX_CLIENT_MESSAGE_BYTES.
                    if error.to_string().contains("too long") {
                        metrics.count_websocket_malformed("too_large");
                    }
                    Some(WsIn::Close)
                }
                Ok(Message::Close(_)) => Some(WsIn::Close),
                Ok(Message::Pong(_)) => Some(WsIn::Pong),
                // Answered by axum's socket itself.
                Ok(Message::Ping(_)) => None,
            })
        });
        let outgoing = sink.with(|message: WsOut| {
            std::future::ready(Ok::<_, axum::Error>(match message {
                WsOut::Text(text) => Message::Text(text.into()),
                WsOut::Binary(bytes) => Message::Binary(bytes),
                WsOut::Ping => Message::Ping(Bytes::new()),
            }))
        });
        run_session(
            state.fleet.clone(),
            state.metrics.clone(),
            user,
            Box::pin(incoming),
            Box::pin(outgoing),
            live.closed.clone(),
        )
        .await;
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fleet::live::held_bytes;
    use crate::fleet::{FleetEvent, LiveMessage};
    use seatrack_common::wire::{Track, TrackState, TrackUpdate};

    /// The longest text serde_json writes for an `f32`.
    const LONGEST_F32: f32 = -1.1754944e-38;

    /// What holding the message costs at least: its decoded parts and the text a
    /// client encodes of it.
    fn at_least(message: &LiveMessage, text: &str) -> usize {
        let decoded = match message {
            LiveMessage::Track(update) => {
                size_of::<TrackUpdate>()
                    + update
                        .tracks
                        .iter()
                        .map(|track| size_of::<Track>() + track.class.len())
                        .sum::<usize>()
            }
            LiveMessage::Status(_) => 0,
            LiveMessage::Event(event) => {
                size_of::<FleetEvent>() + event.detail.len() + event.kind.len()
            }
        };
        decoded + text.len()
    }

    #[test]
    fn what_the_live_fan_out_counts_covers_the_longest_encoding() {
        let robot_id = RobotId::new("r".repeat(64)).unwrap();
        let mut update = crate::testing::track_update(&robot_id, u64::MAX, &[u32::MAX; 50]);
        update.frame_seq = u64::MAX;
        update.captured_at_us = i64::MIN;
        update.image.width_px = u32::MAX;
        update.locked_track_id = Some(u32::MAX);
        update.timings.detect_us = Some(u32::MAX);
        for (n, track) in update.tracks.iter_mut().enumerate() {
            // Control characters, escaped as `\u00XX`: the longest JSON per byte.
            track.class = "\u{1f}".repeat(n);
            track.confidence = LONGEST_F32;
            for value in [
                &mut track.bbox_in_image.x,
                &mut track.bbox_in_image.y,
                &mut track.bbox_in_image.width,
                &mut track.bbox_in_image.height,
                &mut track.bbox_norm.x,
                &mut track.bbox_norm.y,
                &mut track.bbox_norm.width,
                &mut track.bbox_norm.height,
                &mut track.velocity.x_px_s,
                &mut track.velocity.y_px_s,
            ] {
                *value = LONGEST_F32;
            }
            track.state = TrackState::Tentative;
        }
        let event = FleetEvent::new(
            Some(robot_id),
            i64::MIN,
            "mcu_mode_refused",
            "\u{1}".repeat(300),
        );
        for message in [
            LiveMessage::Track(Arc::new(update)),
            LiveMessage::Event(Arc::new(event)),
        ] {
            let text = live_text(&message);
            assert!(
                held_bytes(&message) >= at_least(&message, &text),
                "{} < {} for {text}",
                held_bytes(&message),
                at_least(&message, &text)
            );
        }
    }
}
