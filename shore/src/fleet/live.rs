//! The live fan-out: every track update, status and event, in order, to every
//! websocket client, bounded by count and by bytes.
//!
//! It is a ring of the newest messages, shared by all clients: a client reads at
//! its own position, and one that has fallen behind the ring's start is told how
//! many it missed ([`Lagged`]) and jumps to the start. The ring holds at most
//! [`LIVE_CAPACITY`] messages and [`LIVE_BYTES`] of them ([`held_bytes`]), whatever
//! the clients do, and nothing while no client is subscribed.
//!
//! Why not `tokio::sync::broadcast`, which has the same shape: it bounds by count
//! only, and the count that covers a fleet at its normal sizes (a few KB an update)
//! is gigabytes at the wire's largest track update (1 MiB of JSON), held for as long
//! as one stalled client has not read them. No broadcast crate bounds by bytes.
//!
//! **Invariant:** nothing here does I/O; the lock is held only to push, pop or
//! clone an `Arc`.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use tokio::sync::watch;

use super::{Live, LiveMessage};

/// Most messages the live fan-out holds: about 3 s of 50 robots at 30 Hz.
pub const LIVE_CAPACITY: usize = 4096;
/// Most bytes the live fan-out holds ([`held_bytes`]): the count above at about
/// 8 KB a message, more than the edge's usual updates and statuses take.
pub const LIVE_BYTES: usize = 32 << 20;

/// Room for one track in its websocket encoding: every field at its longest
/// (numbers as serde_json writes the longest `f32`), without the class name.
const TRACK_JSON_BYTES: usize = 400;
/// Room for the rest of a message's encoding: the envelope, the robot id twice
/// (at most 64 bytes each) and the fixed fields.
const MESSAGE_JSON_BYTES: usize = 1024;
/// A string in JSON takes at most 6 bytes per byte (`\u001f`) and its quotes.
const JSON_STRING_FACTOR: usize = 6;

/// What holding `message` costs, in bytes, as an upper bound: the decoded message
/// and the text encoding a client makes of it once ([`Live::encoded_once`]).
/// Track updates, the bulk, by their parts; a test checks it against the real
/// encoding of the longest values.
pub fn held_bytes(message: &LiveMessage) -> usize {
    let string = |s: &str| size_of::<String>() + s.len() * (1 + JSON_STRING_FACTOR) + 2;
    let parts = match message {
        LiveMessage::Track(update) => {
            size_of::<seatrack_common::wire::TrackUpdate>()
                + update
                    .tracks
                    .iter()
                    .map(|track| {
                        size_of::<seatrack_common::wire::Track>()
                            + TRACK_JSON_BYTES
                            + string(&track.class)
                    })
                    .sum::<usize>()
        }
        LiveMessage::Status(status) => {
            // Statuses come a few times a second: counted exactly, their wire JSON.
            let mut json = Counter(0);
            // A wire type always serialises (see `wire::encode`); a failure would
            // only undercount this one message.
            let _ = serde_json::to_writer(&mut json, &**status);
            size_of::<seatrack_common::wire::RobotStatus>()
                + json.0
                + status
                    .mcu
                    .faults
                    .iter()
                    .map(|fault| string(fault))
                    .sum::<usize>()
        }
        LiveMessage::Event(event) => {
            size_of::<super::FleetEvent>()
                + string(&event.event_id)
                + string(&event.kind)
                + string(&event.detail)
        }
    };
    size_of::<Live>() + MESSAGE_JSON_BYTES + parts
}

/// An `io::Write` that only counts.
struct Counter(usize);

impl std::io::Write for Counter {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        self.0 += bytes.len();
        Ok(bytes.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// A client missed this many messages: they left the ring before it read them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lagged(pub u64);

struct Ring {
    /// The sequence number of `messages[0]`.
    first_seq: u64,
    messages: VecDeque<(Arc<Live>, usize)>,
    bytes: usize,
}

impl Ring {
    fn end_seq(&self) -> u64 {
        self.first_seq + self.messages.len() as u64
    }

    fn pop_front(&mut self) {
        if let Some((_, bytes)) = self.messages.pop_front() {
            self.bytes -= bytes;
            self.first_seq += 1;
        }
    }
}

struct Shared {
    ring: Mutex<Ring>,
    /// The ring's end: receivers wait for it to change.
    end: watch::Sender<u64>,
    receivers: AtomicUsize,
}

impl Shared {
    fn ring(&self) -> MutexGuard<'_, Ring> {
        // Every change to the ring is a push or pop with its byte count beside it:
        // a panic elsewhere cannot leave it half-changed.
        self.ring
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

/// The sending side, held by the fleet.
pub struct LiveSender {
    shared: Arc<Shared>,
    capacity: usize,
    max_bytes: usize,
}

impl LiveSender {
    /// A fan-out of at most `capacity` messages and `max_bytes` ([`held_bytes`]).
    pub fn new(capacity: usize, max_bytes: usize) -> LiveSender {
        LiveSender {
            shared: Arc::new(Shared {
                ring: Mutex::new(Ring {
                    first_seq: 0,
                    messages: VecDeque::new(),
                    bytes: 0,
                }),
                end: watch::channel(0).0,
                receivers: AtomicUsize::new(0),
            }),
            capacity: capacity.max(1),
            max_bytes,
        }
    }

    /// Sends `message` to every subscribed client. With none, it is dropped, as is
    /// what the ring held. The oldest messages leave to make room; one message
    /// larger than the whole byte bound is held alone.
    pub fn send(&self, message: LiveMessage) {
        let mut ring = self.shared.ring();
        if self.shared.receivers.load(Ordering::Acquire) == 0 {
            while !ring.messages.is_empty() {
                ring.pop_front();
            }
            return;
        }
        let bytes = held_bytes(&message);
        while !ring.messages.is_empty()
            && (ring.messages.len() >= self.capacity || ring.bytes + bytes > self.max_bytes)
        {
            ring.pop_front();
        }
        ring.messages.push_back((Live::new(message), bytes));
        ring.bytes += bytes;
        let end = ring.end_seq();
        drop(ring);
        self.shared.end.send_replace(end);
    }

    /// A client that reads every message sent from now on.
    pub fn subscribe(&self) -> LiveReceiver {
        // Counted before the position is read: a message sent in between is held.
        self.shared.receivers.fetch_add(1, Ordering::AcqRel);
        let next_seq = self.shared.ring().end_seq();
        LiveReceiver {
            shared: self.shared.clone(),
            end: self.shared.end.subscribe(),
            next_seq,
        }
    }

    /// Messages and bytes ([`held_bytes`]) the ring holds now.
    pub fn held(&self) -> (usize, usize) {
        let ring = self.shared.ring();
        (ring.messages.len(), ring.bytes)
    }
}

/// One client's place in the fan-out.
pub struct LiveReceiver {
    shared: Arc<Shared>,
    end: watch::Receiver<u64>,
    next_seq: u64,
}

impl LiveReceiver {
    /// The next message, waiting for one; or how many this client missed, after
    /// which it reads on from the oldest message held. Cancel-safe: a `recv`
    /// dropped before it returns takes nothing.
    pub async fn recv(&mut self) -> Result<Arc<Live>, Lagged> {
        loop {
            // Marked seen before the ring is read, so a send after the read wakes
            // the wait below.
            self.end.borrow_and_update();
            if let Some(received) = self.try_recv() {
                return received;
            }
            // The sender is the fleet's, dropped only with it: then wait for ever,
            // as a client of a fleet that sends nothing does.
            if self.end.changed().await.is_err() {
                std::future::pending::<()>().await;
            }
        }
    }

    /// The next message if one is waiting, as [`LiveReceiver::recv`].
    pub fn try_recv(&mut self) -> Option<Result<Arc<Live>, Lagged>> {
        let ring = self.shared.ring();
        if self.next_seq < ring.first_seq {
            let missed = ring.first_seq - self.next_seq;
            self.next_seq = ring.first_seq;
            return Some(Err(Lagged(missed)));
        }
        let index = usize::try_from(self.next_seq - ring.first_seq).ok()?;
        let (live, _) = ring.messages.get(index)?;
        self.next_seq += 1;
        Some(Ok(live.clone()))
    }
}

impl Drop for LiveReceiver {
    fn drop(&mut self) {
        self.shared.receivers.fetch_sub(1, Ordering::AcqRel);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fleet::FleetEvent;

    fn event(detail_bytes: usize) -> LiveMessage {
        LiveMessage::Event(Arc::new(FleetEvent::new(
            None,
            0,
            "command",
            "x".repeat(detail_bytes),
        )))
    }

    fn detail_len(live: &Live) -> usize {
        match &live.message {
            LiveMessage::Event(event) => event.detail.len(),
            _ => unreachable!("only events are sent here"),
        }
    }

    #[test]
    fn a_reader_gets_every_message_in_order() {
        let sender = LiveSender::new(16, usize::MAX);
        let mut receiver = sender.subscribe();
        for n in 1..=10 {
            sender.send(event(n));
        }
        for n in 1..=10 {
            let live = receiver.try_recv().unwrap().unwrap();
            assert_eq!(detail_len(&live), n);
        }
        assert!(receiver.try_recv().is_none());
    }

    #[test]
    fn a_stalled_reader_holds_no_more_than_the_byte_bound_and_is_told_what_it_missed() {
        let one = held_bytes(&event(100_000));
        let max_bytes = one * 5 + one / 2;
        let sender = LiveSender::new(1000, max_bytes);
        let mut stalled = sender.subscribe();
        let total = 40u64;
        for _ in 0..total {
            sender.send(event(100_000));
            let (count, bytes) = sender.held();
            assert!(bytes <= max_bytes, "{bytes} > {max_bytes}");
            assert!(count <= 5);
        }
        assert_eq!(sender.held(), (5, one * 5));
        assert_eq!(stalled.try_recv().unwrap().unwrap_err(), Lagged(total - 5));
        let mut delivered = 0;
        while let Some(received) = stalled.try_recv() {
            received.expect("no further loss");
            delivered += 1;
        }
        assert_eq!(delivered, 5);
    }

    #[test]
    fn the_count_bounds_too_and_a_message_over_the_byte_bound_is_held_alone() {
        let sender = LiveSender::new(3, held_bytes(&event(10)) * 100);
        let _reader = sender.subscribe();
        for _ in 0..10 {
            sender.send(event(10));
        }
        assert_eq!(sender.held().0, 3);
        let huge = event(1 << 20);
        let huge_bytes = held_bytes(&huge);
        sender.send(huge);
        assert_eq!(sender.held(), (1, huge_bytes));
    }

    #[test]
    fn without_readers_nothing_is_held() {
        let sender = LiveSender::new(16, usize::MAX);
        let reader = sender.subscribe();
        sender.send(event(10));
        assert_eq!(sender.held().0, 1);
        drop(reader);
        sender.send(event(10));
        assert_eq!(sender.held(), (0, 0));
        // A new reader starts at the end: it sees what is sent after it came.
        let mut late = sender.subscribe();
        assert!(late.try_recv().is_none());
        sender.send(event(3));
        assert_eq!(detail_len(&late.try_recv().unwrap().unwrap()), 3);
    }

    #[tokio::test]
    async fn a_waiting_reader_wakes_on_send_and_a_dropped_wait_takes_nothing() {
        let sender = Arc::new(LiveSender::new(16, usize::MAX));
        let mut receiver = sender.subscribe();
        // A wait cancelled before anything came takes nothing.
        assert!(
            tokio::time::timeout(std::time::Duration::from_millis(20), receiver.recv())
                .await
                .is_err()
        );
        let sending = {
            let sender = sender.clone();
            tokio::spawn(async move {
                tokio::time::sleep(std::time::Duration::from_millis(20)).await;
                sender.send(event(7));
                sender.send(event(8));
            })
        };
        let first = tokio::time::timeout(std::time::Duration::from_secs(10), receiver.recv())
            .await
            .expect("woken by the send")
            .unwrap();
        assert_eq!(detail_len(&first), 7);
        sending.await.unwrap();
        assert_eq!(detail_len(&receiver.recv().await.unwrap()), 8);
    }
}
