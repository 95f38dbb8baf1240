//! The latest value per key, taken all at once: how the liveliness subscription's
//! callback hands presence changes to its task without ever waiting. Zenoh runs the
//! callback on its receive threads, which every link of the process shares; its
//! default FIFO handler blocks them when full, so a robot whose token came and went
//! faster than the task wrote missions stalled every robot's link. Here a change
//! replaces the one its key has not had handled yet (a token that flapped ten times
//! is handled once, in the state it ended in), and at most `max_keys` keys wait.

use std::collections::BTreeMap;
use std::sync::Mutex;

use tokio::sync::Notify;

pub struct LatestByKey<V> {
    waiting: Mutex<BTreeMap<String, V>>,
    ready: Notify,
    max_keys: usize,
}

impl<V> LatestByKey<V> {
    pub fn new(max_keys: usize) -> LatestByKey<V> {
        LatestByKey {
            waiting: Mutex::new(BTreeMap::new()),
            ready: Notify::new(),
            max_keys,
        }
    }

    /// Keeps `value` as `key`'s latest, replacing one not taken yet; `false` (and
    /// `value` dropped) when `key` is not waiting and `max_keys` already are.
    /// Never waits.
    pub fn offer(&self, key: String, value: V) -> bool {
        {
            let mut waiting = self.waiting.lock().unwrap_or_else(|p| p.into_inner());
            if waiting.len() >= self.max_keys && !waiting.contains_key(&key) {
                return false;
            }
            waiting.insert(key, value);
        }
        // A permit is kept if the taker is not waiting yet: no change is missed.
        self.ready.notify_one();
        true
    }

    /// Every key's latest value, in key order, once there is at least one.
    pub async fn take(&self) -> Vec<V> {
        loop {
            let taken =
                std::mem::take(&mut *self.waiting.lock().unwrap_or_else(|p| p.into_inner()));
            if !taken.is_empty() {
                return taken.into_values().collect();
            }
            self.ready.notified().await;
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::time::Duration;

    use super::*;

    #[tokio::test]
    async fn a_key_changed_many_times_is_taken_once_in_its_last_state() {
        let latest = LatestByKey::new(8);
        for state in ["online", "offline", "online", "offline"] {
            assert!(latest.offer("r1".to_owned(), ("r1", state)));
        }
        assert!(latest.offer("r2".to_owned(), ("r2", "online")));
        assert_eq!(latest.take().await, [("r1", "offline"), ("r2", "online")]);
        // Taken: nothing waits until the next change.
        assert!(
            tokio::time::timeout(Duration::from_millis(50), latest.take())
                .await
                .is_err()
        );
        assert!(latest.offer("r1".to_owned(), ("r1", "online")));
        assert_eq!(latest.take().await, [("r1", "online")]);
    }

    #[tokio::test]
    async fn a_change_offered_while_the_taker_waits_wakes_it() {
        let latest = Arc::new(LatestByKey::new(8));
        let taker = tokio::spawn({
            let latest = latest.clone();
            async move { latest.take().await }
        });
        tokio::task::yield_now().await;
        assert!(latest.offer("r1".to_owned(), 1));
        let taken = tokio::time::timeout(Duration::from_secs(10), taker)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(taken, [1]);
    }

    #[tokio::test]
    async fn past_max_keys_a_new_key_is_refused_and_waiting_ones_still_change() {
        let latest = LatestByKey::new(2);
        assert!(latest.offer("a".to_owned(), 1));
        assert!(latest.offer("b".to_owned(), 1));
        assert!(!latest.offer("c".to_owned(), 1), "a third key");
        assert!(latest.offer("a".to_owned(), 2), "a waiting key changes");
        assert_eq!(latest.take().await, [2, 1]);
        assert!(latest.offer("c".to_owned(), 1), "room again");
    }
}
