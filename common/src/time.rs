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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn now_is_after_2024() {
        // 2024-01-01T00:00:00Z in unix microseconds.
        assert!(now_us() > 1_704_067_200_000_000);
    }
}
