//! A queue bounded by count and by bytes, for what ingest hands from one task to
//! another. A count alone does not bound memory when the network chooses the size
//! of each item: 256 frames of the wire's largest are 2.3 GiB. Each queued item holds
//! its bytes of the queue's budget (a `tokio::sync::Semaphore` of bytes) until it is
//! dropped, so the budget covers an item from the moment it is queued until its
//! consumer is done with it, not only while it waits.
//!
//! A queue fed by the whole fleet can also bound each robot's share
//! ([`Sender::with_shares`]): one robot flooding it (a fault, or a stolen identity)
//! then fills its share and has the rest dropped, while the others' samples still
//! find room. A share is held as the budget is, until the item is dropped.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};

use seatrack_common::keys::RobotId;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};

/// Why an item was not queued.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NotQueued {
    /// The queue holds its count of items, or its bytes.
    Full,
    /// The item's robot holds its share of the queue's count or bytes.
    OverShare,
    /// The consumer is gone (shutting down).
    Closed,
}

/// An item as queued, holding its bytes of the budget until it is dropped.
#[derive(Debug)]
pub struct Queued<T> {
    pub item: T,
    held: Held,
}

impl<T> Queued<T> {
    /// The item, and its share of the budget to drop when done with it.
    pub fn into_parts(self) -> (T, Held) {
        (self.item, self.held)
    }
}

/// Bytes of a queue's budget (and of its robot's share), given back when dropped.
#[derive(Debug)]
pub struct Held {
    _permit: OwnedSemaphorePermit,
    _share: Option<ShareHeld>,
}

/// The sending side: never waits.
#[derive(Debug, Clone)]
pub struct Sender<T> {
    queue: mpsc::Sender<Queued<T>>,
    budget: Arc<Semaphore>,
    shares: Option<Arc<Shares>>,
}

/// What each robot may hold of a queue, and what each holds now (only robots that
/// hold something have an entry, so there are never more than the queue's count).
#[derive(Debug)]
struct Shares {
    count: usize,
    bytes: usize,
    held: Mutex<HashMap<Option<RobotId>, (usize, usize)>>,
}

impl Shares {
    fn held(&self) -> MutexGuard<'_, HashMap<Option<RobotId>, (usize, usize)>> {
        // Every change is one entry's two sums, made together: never half-done.
        self.held
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

/// One item's part of its robot's share, given back when dropped.
#[derive(Debug)]
struct ShareHeld {
    shares: Arc<Shares>,
    robot_id: Option<RobotId>,
    bytes: usize,
}

impl Drop for ShareHeld {
    fn drop(&mut self) {
        let mut held = self.shares.held();
        if let Some((count, bytes)) = held.get_mut(&self.robot_id) {
            *count -= 1;
            *bytes -= self.bytes;
            if *count == 0 {
                held.remove(&self.robot_id);
            }
        }
    }
}

/// A queue of at most `count` items and `bytes` bytes.
pub fn channel<T>(count: usize, bytes: usize) -> (Sender<T>, mpsc::Receiver<Queued<T>>) {
    let (queue, receiver) = mpsc::channel(count);
    let budget = Arc::new(Semaphore::new(bytes.min(Semaphore::MAX_PERMITS)));
    (
        Sender {
            queue,
            budget,
            shares: None,
        },
        receiver,
    )
}

impl<T> Sender<T> {
    /// The same queue, where each robot (and all items of no robot, together) may
    /// hold at most `count` items and `bytes` bytes at once ([`Sender::try_send_from`]).
    pub fn with_shares(self, count: usize, bytes: usize) -> Sender<T> {
        Sender {
            shares: Some(Arc::new(Shares {
                count,
                bytes,
                held: Mutex::new(HashMap::new()),
            })),
            ..self
        }
    }

    /// Queues `item`, which holds `bytes` of the budget until it is dropped.
    pub fn try_send(&self, item: T, bytes: usize) -> Result<(), NotQueued> {
        self.try_send_from(None, item, bytes)
    }

    /// Queues `item` of `robot_id`, which holds `bytes` of the budget, and of its
    /// robot's share if the queue has shares, until it is dropped.
    pub fn try_send_from(
        &self,
        robot_id: Option<&RobotId>,
        item: T,
        bytes: usize,
    ) -> Result<(), NotQueued> {
        // The share first: a robot over it takes none of the budget.
        let share = match &self.shares {
            None => None,
            Some(shares) => {
                let mut held = shares.held();
                let (count, held_bytes) = held.get(&robot_id.cloned()).copied().unwrap_or((0, 0));
                if count >= shares.count || held_bytes.saturating_add(bytes) > shares.bytes {
                    return Err(NotQueued::OverShare);
                }
                held.insert(robot_id.cloned(), (count + 1, held_bytes + bytes));
                Some(ShareHeld {
                    shares: shares.clone(),
                    robot_id: robot_id.cloned(),
                    bytes,
                })
            }
        };
        // An item larger than the whole budget never fits.
        let budget_bytes = u32::try_from(bytes).map_err(|_| NotQueued::Full)?;
        // The budget is never closed: an error is no permits left. A refused item's
        // share is given back as `share` drops.
        let permit = (self.budget.clone())
            .try_acquire_many_owned(budget_bytes)
            .map_err(|_| NotQueued::Full)?;
        let held = Held {
            _permit: permit,
            _share: share,
        };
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
    fn a_robot_over_its_share_is_refused_while_the_others_find_room() {
        let (sender, mut receiver) = channel::<u8>(10, 1000);
        let sender = sender.with_shares(3, 500);
        let (a, b) = (RobotId::new("a").unwrap(), RobotId::new("b").unwrap());
        for n in 0..3 {
            assert_eq!(sender.try_send_from(Some(&a), n, 10), Ok(()));
        }
        assert_eq!(
            sender.try_send_from(Some(&a), 3, 10),
            Err(NotQueued::OverShare),
            "a's fourth item"
        );
        assert_eq!(sender.try_send_from(Some(&b), 4, 400), Ok(()), "b has room");
        assert_eq!(
            sender.try_send_from(Some(&b), 5, 101),
            Err(NotQueued::OverShare),
            "b's bytes: 501"
        );
        // Items of no robot share one share of their own.
        assert_eq!(sender.try_send_from(None, 6, 10), Ok(()));
        // Refusals took none of the budget.
        assert_eq!(sender.available_bytes(), 1000 - 30 - 400 - 10);

        // Given back when the consumer is done with an item, not when it receives it.
        let first = receiver.try_recv().unwrap();
        assert_eq!(
            sender.try_send_from(Some(&a), 7, 10),
            Err(NotQueued::OverShare)
        );
        drop(first.into_parts());
        assert_eq!(sender.try_send_from(Some(&a), 7, 10), Ok(()));
        // The queue's own bounds still hold: 5 items wait, 5 more fill it.
        for n in 0..5 {
            let robot_id = RobotId::new(format!("c{n}")).unwrap();
            assert_eq!(sender.try_send_from(Some(&robot_id), 8, 1), Ok(()));
        }
        let other = RobotId::new("d").unwrap();
        assert_eq!(
            sender.try_send_from(Some(&other), 9, 1),
            Err(NotQueued::Full)
        );
        // Entries go with the last item of their robot.
        while receiver.try_recv().is_ok() {}
        let shares = sender.shares.as_ref().unwrap();
        assert!(shares.held().is_empty(), "{:?}", shares.held());
    }

    #[test]
    fn an_item_larger_than_the_budget_never_fits() {
        let (sender, _receiver) = channel::<u8>(4, 100);
        assert_eq!(sender.try_send(1, 101), Err(NotQueued::Full));
        assert_eq!(sender.try_send(1, usize::MAX), Err(NotQueued::Full));
        assert_eq!(sender.available_bytes(), 100);
    }
}
