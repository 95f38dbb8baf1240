//! How ingest behaves: `[ingest]`-like settings the shore's command line fills in.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::time::Duration;

use seatrack_common::keys::RobotId;

/// How ingest behaves.
#[derive(Debug, Clone)]
pub struct IngestOptions {
    /// Re-read online robots' journals this often (catches short gaps without a
    /// liveliness change).
    pub backfill_interval: Duration,
    /// Journal entries per query (the edge caps it at 10 000).
    pub backfill_page: u32,
    /// How long to wait for a journal reply.
    pub backfill_timeout: Duration,
    /// Record one frame per robot at most this often; `None`: no recording.
    pub record_frames_every: Option<Duration>,
    /// Cap on recorded frames on disk; the oldest go first.
    pub record_frames_max_bytes: u64,
    /// Where recorded frames are written.
    pub frames_dir: PathBuf,
    /// The robots this shore accepts (its enrolment); messages and liveliness tokens
    /// of any other robot are refused, counted (`zenoh_refused{reason="unknown_robot"}`)
    /// and never stored. `None` (an insecure shore) accepts every robot id.
    pub enrolled: Option<BTreeSet<RobotId>>,
}

impl Default for IngestOptions {
    fn default() -> Self {
        IngestOptions {
            backfill_interval: Duration::from_secs(30),
            // About 1.2 KB per track entry: 200 keeps a page well under the 1 MiB
            // JSON cap (and a too-large page is retried with fewer entries).
            backfill_page: 200,
            backfill_timeout: Duration::from_secs(5),
            record_frames_every: None,
            record_frames_max_bytes: 1 << 30,
            frames_dir: PathBuf::from("frames"),
            enrolled: None,
        }
    }
}

impl IngestOptions {
    /// `record_frames_every` for recording `fps` frames per second: `None` (off) at
    /// 0 or below, and a rate too small for a `Duration` waits the longest one (the
    /// first frame is recorded, then none).
    pub fn record_every(fps: f64) -> Option<Duration> {
        (fps > 0.0).then(|| Duration::try_from_secs_f64(1.0 / fps).unwrap_or(Duration::MAX))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn record_every_is_off_at_zero_and_never_panics() {
        assert_eq!(IngestOptions::record_every(0.0), None);
        assert_eq!(IngestOptions::record_every(-1.0), None);
        assert_eq!(IngestOptions::record_every(f64::NAN), None);
        assert_eq!(
            IngestOptions::record_every(4.0),
            Some(Duration::from_millis(250))
        );
        assert_eq!(IngestOptions::record_every(1e-300), Some(Duration::MAX));
        assert_eq!(
            IngestOptions::record_every(f64::INFINITY),
            Some(Duration::ZERO)
        );
    }
}
