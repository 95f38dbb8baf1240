//! A queue bounded by count and by bytes, for what ingest hands from one task to
//! another. A count alone does not bound memory when the network chooses the size
//! of each item: 256 frames of the wire's largest are 2.3 GiB. Each queued item holds
//! its bytes of the queue's budget (a `tokio::sync::Semaphore` of bytes) until it is
//! dropped, so the budget covers an item from the moment it is queued until its
//! consumer is done with it, not only while it waits.

use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};

/// Why an item was not queued.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NotQueued {
    /// The queue holds its count of items, or its bytes.
    Full,
    /// The consumer is gone (shutting down).
    Closed,
}

/// An item as queued, holding its bytes of the budget until it is dropped.
#[derive(Debug)]
pub struct Queued<T> {
    pub item: T,
    held: OwnedSemaphorePermit,
}

impl<T> Queued<T> {
    /// The item, and its share of the budget to drop when done with it.
    pub fn into_parts(self) -> (T, Held) {
        (self.item, Held { _permit: self.held })
    }
}

/// Bytes of a queue's budget, given back when dropped.
#[derive(Debug)]
pub struct Held {
    _permit: OwnedSemaphorePermit,
}

/// The sending side: never waits.
#[derive(Debug, Clone)]
pub struct Sender<T> {
    queue: mpsc::Sender<Queued<T>>,
    budget: Arc<Semaphore>,
}

/// A queue of at most `count` items and `bytes` bytes.
pub fn channel<T>(count: usize, bytes: usize) -> (Sender<T>, mpsc::Receiver<Queued<T>>) {
    let (queue, receiver) = mpsc::channel(count);
    let budget = Arc::new(Semaphore::new(bytes.min(Semaphore::MAX_PERMITS)));
    (Sender { queue, budget }, receiver)
}

impl<T> Sender<T> {
    /// Queues `item`, which holds `bytes` of the budget until it is dropped.
    pub fn try_send(&self, item: T, bytes: usize) -> Result<(), NotQueued> {
        // An item larger than the whole budget never fits.
        let bytes = u32::try_from(bytes).map_err(|_| NotQueued::Full)?;
        // The budget is never closed: an error is no permits left.
        let held = (self.budget.clone())
            .try_acquire_many_owned(bytes)
            .map_err(|_| NotQueued::Full)?;
        self.queue
            .try_send(Queued { item, held })
            .map_err(|error| match error {
                mpsc::error::TrySendError::Full(_) => NotQueued::Full,
                mpsc::error::TrySendError::Closed(_) => NotQueued::Closed,
            })
    }

    /// Bytes of the budget not held by a queued item.
    #[cfg(test)]
    pub fn available_bytes(&self) -> usize {
        self.budget.available_permits()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bytes_bound_the_queue_until_an_item_is_dropped() {
        let (sender, mut receiver) = channel::<&str>(10, 100);
        assert_eq!(sender.try_send("a", 60), Ok(()));
        assert_eq!(sender.try_send("b", 50), Err(NotQueued::Full), "110 bytes");
        assert_eq!(sender.try_send("c", 40), Ok(()), "exactly 100");
        assert_eq!(sender.available_bytes(), 0);
        assert_eq!(
            sender.try_send("d", 0),
            Ok(()),
            "nothing is bytes-free of count"
        );

        // Received is not given back: the consumer still holds it.
        let first = receiver.try_recv().unwrap();
        assert_eq!(first.item, "a");
        assert_eq!(sender.try_send("e", 10), Err(NotQueued::Full));
        let (item, held) = first.into_parts();
        assert_eq!(item, "a");
        assert_eq!(sender.try_send("e", 10), Err(NotQueued::Full));
        drop(held);
        assert_eq!(sender.available_bytes(), 60);
        assert_eq!(sender.try_send("e", 60), Ok(()));
    }

    #[test]
    fn the_count_bounds_it_too_and_a_closed_queue_says_so() {
        let (sender, receiver) = channel::<u8>(2, 1 << 20);
        assert_eq!(sender.try_send(1, 1), Ok(()));
        assert_eq!(sender.try_send(2, 1), Ok(()));
        assert_eq!(sender.try_send(3, 1), Err(NotQueued::Full));
        // The refused item's bytes are not kept.
        assert_eq!(sender.available_bytes(), (1 << 20) - 2);
        drop(receiver);
        assert_eq!(sender.try_send(4, 1), Err(NotQueued::Closed));
        // Dropping the receiver drops what it held.
        assert_eq!(sender.available_bytes(), 1 << 20);
    }

    #[test]
    fn an_item_larger_than_the_budget_never_fits() {
        let (sender, _receiver) = channel::<u8>(4, 100);
        assert_eq!(sender.try_send(1, 101), Err(NotQueued::Full));
        assert_eq!(sender.try_send(1, usize::MAX), Err(NotQueued::Full));
        assert_eq!(sender.available_bytes(), 100);
    }
}
