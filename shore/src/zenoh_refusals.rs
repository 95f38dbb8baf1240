//! What zenoh refuses before the shore's own checks see it, counted in `/metrics` as
//! `seatrack_shore_zenoh_refused_total{reason}` beside the shore's own refusals:
//!
//! - `tls_handshake`: a TLS connection refused at accept (a failed handshake: no
//!   certificate, one of another CA, not TLS at all; or a handshake timeout). Zenoh
//!   1.10 keeps no counter of these; it logs one `warn` event per refusal
//!   (zenoh-link-tls's accept loop: the handshake's error, then "Hint: increase the
//!   system open file limit.", which it also says of a failed `accept(2)`), and
//!   [`tls_refusal_layer`] counts those events. It counts for every session of the
//!   process: in `seatrack shore`, the shore's; in `seatrack demo`, the robots' too.
//! - `access_control`: a message a remote node sent that zenoh's access control
//!   dropped (ingress only: egress drops are the shore's own traffic not routed to a
//!   robot, which is the access control working, not an attack). Zenoh's `stats`
//!   feature counts them; [`access_control_drops`] reads its OpenMetrics text from the
//!   session's own admin space (enabled with the access control, see
//!   `seatrack_common::session`).
//!
//! `tests/it/attacks.rs` checks both counts move, so a zenoh upgrade that changes
//! either source fails a test instead of silently counting nothing.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use tokio_util::sync::CancellationToken;
use tracing::field::{Field, Visit};
use tracing::{Event, Level, Subscriber, debug};
use tracing_subscriber::Layer;
use tracing_subscriber::filter::Targets;
use tracing_subscriber::layer::Context;

use crate::metrics::Metrics;

/// How often [`watch`] reads the counts into the metrics.
pub const POLL_INTERVAL: Duration = Duration::from_secs(2);
/// How long one read of the admin space may take.
const ADMIN_QUERY_TIMEOUT: Duration = Duration::from_secs(1);

/// Where zenoh 1.10 reports a refused TLS connection, and how its message ends.
const TLS_TARGET: &str = "zenoh_link_tls::unicast";
const TLS_REFUSED: &str = "Hint: increase the system open file limit.";
/// The histogram of payloads dropped on receipt, and the access control's reason label.
const INGRESS_DROPPED: &str = "zenoh_rx_network_message_dropped_payload";
const ACCESS_CONTROL_LABEL: &str = "reason=\"access-control\"";

static TLS_HANDSHAKES_REFUSED: AtomicU64 = AtomicU64::new(0);

/// TLS handshakes zenoh refused in this process, since it started (0 unless
/// [`tls_refusal_layer`] is installed).
pub fn tls_handshakes_refused() -> u64 {
    TLS_HANDSHAKES_REFUSED.load(Ordering::Relaxed)
}

/// A tracing layer counting zenoh's refused TLS handshakes, whatever the log filter:
/// it has its own filter, enabling only zenoh-link-tls's `warn` and `error` events.
pub fn tls_refusal_layer<S>() -> impl Layer<S>
where
    S: Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
{
    TlsRefusals.with_filter(Targets::new().with_target(TLS_TARGET, Level::WARN))
}

struct TlsRefusals;

impl<S: Subscriber> Layer<S> for TlsRefusals {
    fn on_event(&self, event: &Event<'_>, _context: Context<'_, S>) {
        let mut refused = Refused(false);
        event.record(&mut refused);
        if refused.0 {
            TLS_HANDSHAKES_REFUSED.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Whether an event's message says a TLS connection was refused.
struct Refused(bool);

impl Visit for Refused {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}").ends_with(TLS_REFUSED);
        }
    }
}

/// Why the access control's drop count could not be read.
#[derive(Debug, thiserror::Error)]
pub enum AdminSpaceError {
    #[error("cannot query the admin space: {0}")]
    Query(String),
    #[error("no reply from the admin space (is it enabled?)")]
    NoReply,
    #[error("the admin space's metrics are not UTF-8")]
    NotText,
}

/// Messages remote nodes sent `session` that its access control dropped, since the
/// session opened.
pub async fn access_control_drops(session: &zenoh::Session) -> Result<u64, AdminSpaceError> {
    // Totals only (no per-transport series), including closed transports so the count
    // never goes down, as plain text.
    let selector = format!(
        "@/{}/*/metrics?per_transport=false;per_link=false;per_key=false;disconnected=true;\
         compression=false;descriptors=false",
        session.zid()
    );
    let replies = session
        .get(selector)
        .timeout(ADMIN_QUERY_TIMEOUT)
        .await
        .map_err(|error| AdminSpaceError::Query(error.to_string()))?;
    let reply = replies
        .recv_async()
        .await
        .map_err(|_| AdminSpaceError::NoReply)?;
    let sample = reply
        .result()
        .map_err(|error| AdminSpaceError::Query(format!("{:?}", error.payload())))?;
    let bytes = sample.payload().to_bytes();
    let text = std::str::from_utf8(&bytes).map_err(|_| AdminSpaceError::NotText)?;
    Ok(ingress_access_control_drops(text))
}

/// Sums the `_count` of every ingress-dropped histogram series with the access
/// control's reason in zenoh's OpenMetrics text.
fn ingress_access_control_drops(metrics: &str) -> u64 {
    metrics
        .lines()
        .filter_map(|line| {
            let (series, value) = line.rsplit_once(' ')?;
            let (name, labels) = series.split_once('{')?;
            let counted = name.starts_with(INGRESS_DROPPED)
                && name.ends_with("_count")
                && labels.contains(ACCESS_CONTROL_LABEL);
            counted.then(|| value.parse::<f64>().ok()).flatten()
        })
        .sum::<f64>() as u64
}

/// Copies both counts into `metrics` every [`POLL_INTERVAL`] until `stop`; reads the
/// admin space only when `access_control` (an insecure shore has none to read).
pub async fn watch(
    session: zenoh::Session,
    metrics: std::sync::Arc<Metrics>,
    access_control: bool,
    stop: CancellationToken,
) {
    let mut seen_tls = 0;
    let mut seen_dropped = 0;
    let mut ticks = tokio::time::interval(POLL_INTERVAL);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = stop.cancelled() => return,
            _ = ticks.tick() => {}
        }
        let tls = tls_handshakes_refused();
        metrics.count_zenoh_refused_by("tls_handshake", tls.saturating_sub(seen_tls));
        seen_tls = seen_tls.max(tls);
        if access_control {
            match access_control_drops(&session).await {
                Ok(dropped) => {
                    metrics.count_zenoh_refused_by(
                        "access_control",
                        dropped.saturating_sub(seen_dropped),
                    );
                    seen_dropped = seen_dropped.max(dropped);
                }
                Err(error) => debug!(%error, "access-control drops not read"),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_ingress_access_control_counts_are_summed() {
        let text = "\
zenoh_rx_network_message_dropped_payload_bytes_count{message=\"put\",priority=\"data\",protocol=\"tls\",reason=\"access-control\"} 3
zenoh_rx_network_message_dropped_payload_bytes_sum{message=\"put\",priority=\"data\",protocol=\"tls\",reason=\"access-control\"} 900
zenoh_rx_network_message_dropped_payload_bytes_bucket{message=\"put\",le=\"64\",reason=\"access-control\"} 2
zenoh_rx_network_message_dropped_payload_bytes_count{message=\"query\",priority=\"data\",protocol=\"tls\",reason=\"access-control\"} 2
zenoh_rx_network_message_dropped_payload_bytes_count{message=\"put\",priority=\"data\",protocol=\"tls\",reason=\"congestion\"} 7
zenoh_tx_network_message_dropped_payload_bytes_count{message=\"put\",priority=\"data\",protocol=\"tls\",reason=\"access-control\"} 11
zenoh_rx_network_message_count{message=\"put\"} 40
# EOF
";
        assert_eq!(ingress_access_control_drops(text), 5);
        assert_eq!(ingress_access_control_drops(""), 0);
        assert_eq!(ingress_access_control_drops("garbage {\n{ } x\n"), 0);
    }

    #[test]
    fn the_layer_counts_refused_handshakes_only() {
        use tracing_subscriber::layer::SubscriberExt;
        let subscriber = tracing_subscriber::registry().with(tls_refusal_layer());
        let before = tls_handshakes_refused();
        tracing::subscriber::with_default(subscriber, || {
            let refused = "invalid peer certificate: UnknownIssuer. \
                           Hint: increase the system open file limit.";
            tracing::warn!(target: "zenoh_link_tls::unicast", "{refused}");
            tracing::warn!(target: "zenoh_link_tls::unicast", "Error getting client cert common name: x");
            tracing::warn!(target: "zenoh_link_tcp::unicast", "{refused}");
            tracing::debug!(target: "zenoh_link_tls::unicast", "{refused}");
        });
        // Other tests of this binary do not open TLS sessions, so the count is ours.
        assert_eq!(tls_handshakes_refused() - before, 1);
    }
}
