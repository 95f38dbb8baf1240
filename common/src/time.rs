//! Wall-clock timestamps as they travel on the wire: unix time in microseconds.

use std::time::{SystemTime, UNIX_EPOCH};

/// Now, as unix microseconds (the unit of every `*_at_us` field on the wire).
///
/// A clock set before 1970 reads as 0 rather than failing: timestamps are for
/// latency display and ordering, never for safety decisions.
pub fn now_us() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|elapsed| i64::try_from(elapsed.as_micros()).unwrap_or(i64::MAX))
        .unwrap_or(0)
}

/// Seconds from `then_us` to `now_us` (both unix microseconds), 0 when `then_us`
/// is later. Timestamps from the network are any `i64` a peer chose: the
/// difference saturates instead of overflowing.
pub fn seconds_between(then_us: i64, now_us: i64) -> f64 {
    now_us.saturating_sub(then_us).max(0) as f64 / 1e6
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seconds_between_saturates_on_any_timestamps() {
        assert_eq!(seconds_between(1_000_000, 3_500_000), 2.5);
        assert_eq!(seconds_between(3_500_000, 1_000_000), 0.0);
        assert_eq!(seconds_between(i64::MIN, i64::MAX), i64::MAX as f64 / 1e6);
        assert_eq!(seconds_between(i64::MAX, i64::MIN), 0.0);
    }

    #[test]
    fn now_is_after_2024() {
        // 2024-01-01T00:00:00Z in unix microseconds.
        assert!(now_us() > 1_704_067_200_000_000);
    }
}
