//! What live ingest is known to have stored of each robot's journal, in memory only
//! (a new shore run starts with a full read): the highest seq of a track row the
//! writer stored and the seqs of acks received live. The count probe proves a
//! journal range stored against it.

use std::collections::{BTreeSet, HashMap};
use std::sync::{Mutex, MutexGuard};

use seatrack_common::keys::RobotId;

use crate::store::{TrackRow, to_db};

/// The most ack seqs kept per robot. A robot's acks are its own to send (an
/// enrolled robot's, too, and any number of them), and they are pruned only as
/// backfill moves the cursor: past this the lowest go. Fewer live acks than the
/// journal counts is a probe that fails and a full read, never a range skipped.
pub const MAX_LIVE_ACKS: usize = 4096;

/// Per robot, what live ingest stored.
#[derive(Debug, Default)]
pub struct LiveSeqs {
    by_robot: Mutex<HashMap<RobotId, RobotSeqs>>,
}

/// What live ingest stored of one robot's journal.
#[derive(Debug, Default)]
struct RobotSeqs {
    /// Highest seq of a live track row the writer stored.
    tracks_stored: Option<u64>,
    /// Seqs of acks received live, at or above the cursor (pruned as it advances).
    acks: BTreeSet<u64>,
}

impl RobotSeqs {
    /// `H`: the highest seq live ingest stored.
    fn high_water(&self) -> Option<u64> {
        self.tracks_stored.max(self.acks.last().copied())
    }
}

impl LiveSeqs {
    fn lock(&self) -> MutexGuard<'_, HashMap<RobotId, RobotSeqs>> {
        self.by_robot.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Raises each robot's high-water mark to the rows the writer just stored.
    pub fn note_stored(&self, rows: &[TrackRow]) {
        let mut highest: HashMap<&str, i64> = HashMap::new();
        for row in rows {
            let seq = highest.entry(row.robot_id.as_str()).or_insert(row.seq);
            *seq = (*seq).max(row.seq);
        }
        let mut live = self.lock();
        for (robot_id, seq) in highest {
            let (Ok(robot_id), Ok(seq)) = (RobotId::new(robot_id), u64::try_from(seq)) else {
                continue;
            };
            let stored = &mut live.entry(robot_id).or_default().tracks_stored;
            *stored = (*stored).max(Some(seq));
        }
    }

    /// An ack of `robot_id` received live. Only seqs the fleet log can hold count
    /// (the probe compares them with it).
    pub fn note_ack(&self, robot_id: &RobotId, seq: u64) {
        if to_db("seq", seq).is_ok() {
            let mut live = self.lock();
            let acks = &mut live.entry(robot_id.clone()).or_default().acks;
            acks.insert(seq);
            while acks.len() > MAX_LIVE_ACKS {
                acks.pop_first();
            }
        }
    }

    /// `H` of `robot_id`: the highest journal seq live ingest is known to have stored
    /// (a track row the writer wrote, or an ack received); `None` when none is known.
    pub fn high_water(&self, robot_id: &RobotId) -> Option<u64> {
        self.lock().get(robot_id).and_then(RobotSeqs::high_water)
    }

    /// The range `[cursor, H+1)` a probe would prove, and how many acks live ingest
    /// received in it; `None` when nothing above the cursor is known stored.
    pub fn probe_range(&self, robot_id: &RobotId, cursor: u64) -> Option<(u64, u64)> {
        let live = self.lock();
        let seqs = live.get(robot_id)?;
        let until = seqs.high_water()?.checked_add(1)?;
        // Past what the fleet log can index, nothing can be proven: read instead.
        (until > cursor && to_db("until", until).is_ok())
            .then(|| (until, seqs.acks.range(cursor..until).count() as u64))
    }

    /// Forgets the acks below `cursor` (the cursor passed them).
    pub fn prune_acks(&self, robot_id: &RobotId, cursor: u64) {
        if let Some(seqs) = self.lock().get_mut(robot_id) {
            seqs.acks = seqs.acks.split_off(&cursor);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_robot_cannot_grow_its_live_acks_past_the_cap() {
        let live = LiveSeqs::default();
        let robot = RobotId::new("r1").unwrap();
        for seq in 1..=(MAX_LIVE_ACKS as u64 + 100) {
            live.note_ack(&robot, seq);
        }
        let (until, acks) = live.probe_range(&robot, 1).unwrap();
        assert_eq!(until, MAX_LIVE_ACKS as u64 + 101);
        // The lowest 100 went: a probe of [1, until) now counts fewer acks than
        // the journal holds, so it fails and the range is read.
        assert_eq!(acks, MAX_LIVE_ACKS as u64);
        assert_eq!(
            live.probe_range(&robot, 101).unwrap(),
            (until, MAX_LIVE_ACKS as u64)
        );
    }
}
