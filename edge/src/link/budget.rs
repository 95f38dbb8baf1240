//! The frame byte-rate budget (`stream.max_kbps`): a token bucket over JPEG payload
//! bytes that decides whether an encoded frame may be streamed now.
//!
//! On a link slower than the frame stream, frames handed to Zenoh queue in the
//! link's bottleneck (the radio's or `tc`'s queue), and track updates wait behind
//! them whatever their priority. Keeping the frames' bytes under a budget below the
//! link's rate keeps that queue short, so tracks get through.
//!
//! The bucket fills at `max_kbps` (kbit/s = 125 bytes/s per unit) up to
//! [`BURST`] of budget and starts full. A frame of `n` bytes goes when the bucket
//! holds `n` (or, for a frame bigger than the whole burst, when it is full, leaving
//! it in debt), and takes `n` out. So over any window of `t` seconds the frames sent
//! total at most `max(burst, largest frame) + rate * t` bytes: the long-run rate is
//! exactly the budget. A frame that does not fit is skipped, never delayed.
//!
//! Why 0.5 s of burst: while frames are offered faster than the budget (the case
//! it is for) the bucket stays near empty and frames go one at a time as it refills,
//! so the burst only matters after a pause; there, half a second of budget is at
//! most half a second of link time in the bottleneck when the budget is below the
//! link's rate. A one-frame burst would be stricter but quantise: frames only go on
//! the stream's ticks, and without carry-over a budget between two frame rates
//! would get the lower one (700 kbit/s of 12.5 kB frames at 10 fps would get 5 fps).
//!
//! Pure logic: time is passed in.

use std::time::{Duration, Instant};

/// How much budget the bucket holds at most.
pub const BURST: Duration = Duration::from_millis(500);

/// A token bucket over frame bytes; `max_kbps == 0` is no budget.
#[derive(Debug, Clone)]
pub struct FrameBudget {
    max_kbps: u32,
    /// Bytes that may go now; negative after an oversized frame.
    tokens: f64,
    at: Instant,
}

impl FrameBudget {
    /// A full bucket of `max_kbps` at `now` (0: no budget).
    pub fn new(max_kbps: u32, now: Instant) -> FrameBudget {
        let mut budget = FrameBudget {
            max_kbps,
            tokens: 0.0,
            at: now,
        };
        budget.tokens = budget.burst_bytes();
        budget
    }

    pub fn max_kbps(&self) -> u32 {
        self.max_kbps
    }

    /// A new budget takes effect at once, with a full bucket.
    pub fn set_max_kbps(&mut self, max_kbps: u32, now: Instant) {
        if max_kbps != self.max_kbps {
            *self = FrameBudget::new(max_kbps, now);
        }
    }

    fn bytes_per_s(&self) -> f64 {
        f64::from(self.max_kbps) * 1000.0 / 8.0
    }

    fn burst_bytes(&self) -> f64 {
        self.bytes_per_s() * BURST.as_secs_f64()
    }

    fn refill(&mut self, now: Instant) {
        // A clock that went backwards adds nothing.
        let elapsed = now.saturating_duration_since(self.at).as_secs_f64();
        self.at = self.at.max(now);
        self.tokens = (self.tokens + elapsed * self.bytes_per_s()).min(self.burst_bytes());
    }

    /// Takes `bytes` for a frame sent at `now` if the budget has room for it; `false`
    /// (and nothing taken) if the frame must be skipped.
    pub fn try_take(&mut self, bytes: usize, now: Instant) -> bool {
        if self.max_kbps == 0 {
            return true;
        }
        self.refill(now);
        let bytes = bytes as f64;
        if self.tokens >= bytes.min(self.burst_bytes()) {
            self.tokens -= bytes;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Offers `bytes`-sized frames every `every` for `frames` ticks from `start`;
    /// returns the bytes sent and how many frames went.
    fn offer(
        budget: &mut FrameBudget,
        start: Instant,
        every: Duration,
        frames: u32,
        bytes: usize,
    ) -> (usize, u32) {
        let mut sent = (0, 0);
        for tick in 0..frames {
            if budget.try_take(bytes, start + every * tick) {
                sent.0 += bytes;
                sent.1 += 1;
            }
        }
        sent
    }

    #[test]
    fn no_budget_sends_everything() {
        let start = Instant::now();
        let mut budget = FrameBudget::new(0, start);
        assert_eq!(
            offer(
                &mut budget,
                start,
                Duration::from_millis(1),
                1000,
                1_000_000
            ),
            (1_000_000_000, 1000)
        );
    }

    #[test]
    fn the_long_run_rate_is_the_budget() {
        // 700 kbit/s = 87 500 B/s; 12 500 B frames offered at 10 fps (1 Mbit/s).
        let start = Instant::now();
        let mut budget = FrameBudget::new(700, start);
        let (bytes, frames) = offer(&mut budget, start, Duration::from_millis(100), 600, 12_500);
        // 60 s: at most the burst plus 60 s of budget, and no more than a frame short
        // of it (the carry-over gives 7 fps, not the 5 fps a one-frame bucket would).
        let ceiling = 87_500 / 2 + 60 * 87_500;
        assert!(
            bytes <= ceiling,
            "{bytes} bytes sent, budget allows {ceiling}"
        );
        assert!(
            bytes + 12_500 >= 60 * 87_500,
            "{bytes} bytes: the budget was not used"
        );
        assert!((420..=424).contains(&frames), "{frames} frames in 60 s");
    }

    #[test]
    fn every_window_stays_within_burst_plus_rate() {
        // Frames of uneven sizes at 30 fps against a 200 kbit/s (25 000 B/s) budget,
        // one of them bigger than the 12 500 B burst.
        let start = Instant::now();
        let mut budget = FrameBudget::new(200, start);
        let sizes = [3_000, 9_000, 5_000, 14_000, 1_000];
        let every = Duration::from_micros(33_333);
        let sent: Vec<(u32, usize)> = (0..900u32)
            .filter_map(|tick| {
                let bytes = sizes[tick as usize % sizes.len()];
                budget
                    .try_take(bytes, start + every * tick)
                    .then_some((tick, bytes))
            })
            .collect();
        for window_ticks in [1u32, 10, 30, 300] {
            for first in 0..900 - window_ticks {
                let bytes: usize = sent
                    .iter()
                    .filter(|(tick, _)| (first..first + window_ticks).contains(tick))
                    .map(|(_, bytes)| bytes)
                    .sum();
                let seconds = f64::from(window_ticks) * every.as_secs_f64();
                // max(burst, largest frame) + rate * window.
                let ceiling = 14_000.0 + 25_000.0 * seconds;
                assert!(
                    bytes as f64 <= ceiling,
                    "{bytes} bytes in {window_ticks} ticks from {first}"
                );
            }
        }
    }

    #[test]
    fn a_frame_bigger_than_the_burst_goes_from_a_full_bucket_and_leaves_a_debt() {
        // 80 kbit/s = 10 000 B/s, burst 5 000 B; 20 000 B frames.
        let start = Instant::now();
        let mut budget = FrameBudget::new(80, start);
        assert!(budget.try_take(20_000, start));
        // In debt by 15 000 B: full again after 2 s, not before.
        assert!(!budget.try_take(20_000, start + Duration::from_millis(1_990)));
        assert!(budget.try_take(20_000, start + Duration::from_millis(2_010)));
    }

    #[test]
    fn a_new_budget_starts_full_and_the_clock_going_back_adds_nothing() {
        let start = Instant::now();
        let mut budget = FrameBudget::new(80, start + Duration::from_secs(1));
        assert!(budget.try_take(5_000, start + Duration::from_secs(1)));
        assert!(
            !budget.try_take(1, start),
            "an earlier instant refilled the bucket"
        );
        budget.set_max_kbps(160, start + Duration::from_secs(1));
        assert_eq!(budget.max_kbps(), 160);
        assert!(
            budget.try_take(10_000, start + Duration::from_secs(1)),
            "a new budget starts full"
        );
        assert!(!budget.try_take(1, start + Duration::from_secs(1)));
    }
}
