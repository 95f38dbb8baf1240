//! A latest-only slot: a producer that never waits and a consumer that only ever sees
//! the newest value. Used for streamed frames, where a slow link must get fewer, fresh
//! frames rather than a growing queue, and for the frames handed to the detector
//! thread (`pipeline::detector`), where a busy detector gets the newest frame.

use std::sync::{Condvar, Mutex};
use std::time::Duration;

/// Holds at most one value; offering replaces (and counts) what was not taken yet.
#[derive(Debug, Default)]
pub struct LatestSlot<T> {
    state: Mutex<SlotState<T>>,
    ready: Condvar,
}

#[derive(Debug)]
struct SlotState<T> {
    value: Option<T>,
    replaced: u64,
    closed: bool,
}

impl<T> Default for SlotState<T> {
    fn default() -> Self {
        SlotState {
            value: None,
            replaced: 0,
            closed: false,
        }
    }
}

impl<T> LatestSlot<T> {
    pub fn new() -> Self {
        LatestSlot {
            state: Mutex::new(SlotState::default()),
            ready: Condvar::new(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, SlotState<T>> {
        self.state
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Puts `value` in the slot, replacing an untaken one. Never blocks on the consumer.
    pub fn offer(&self, value: T) {
        let mut state = self.lock();
        if state.value.replace(value).is_some() {
            state.replaced += 1;
        }
        drop(state);
        self.ready.notify_one();
    }

    /// Takes the newest value, waiting up to `timeout`; `None` on timeout or once closed.
    pub fn take(&self, timeout: Duration) -> Option<T> {
        let state = self.lock();
        let (mut state, _) = self
            .ready
            .wait_timeout_while(state, timeout, |s| s.value.is_none() && !s.closed)
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        state.value.take()
    }

    /// Values replaced before anyone took them.
    pub fn replaced(&self) -> u64 {
        self.lock().replaced
    }

    /// Wakes the consumer for good: `take` returns what is left, then `None`.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    pub fn is_closed(&self) -> bool {
        self.lock().closed
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;

    #[test]
    fn a_slow_consumer_sees_only_the_newest_value() {
        let slot = LatestSlot::new();
        for frame in 0..10 {
            slot.offer(frame);
        }
        assert_eq!(slot.take(Duration::ZERO), Some(9));
        assert_eq!(slot.replaced(), 9);
        assert_eq!(slot.take(Duration::ZERO), None);
    }

    #[test]
    fn take_wakes_on_offer_and_on_close() {
        let slot = Arc::new(LatestSlot::new());
        let consumer = {
            let slot = slot.clone();
            std::thread::spawn(move || {
                (
                    slot.take(Duration::from_secs(10)),
                    slot.take(Duration::from_secs(10)),
                )
            })
        };
        slot.offer("frame");
        // The consumer may or may not have taken "frame" before close; either way it
        // must return promptly, not after the 10 s timeout.
        while !consumer.is_finished() {
            slot.close();
            std::thread::yield_now();
        }
        let (first, second) = consumer.join().unwrap();
        assert_eq!(first, Some("frame"));
        assert_eq!(second, None);
    }
}
