//! Structured logging to stderr, set up once at start-up.

use seatrack_common::session::{Security, ZenohSettings};
use tracing_subscriber::{EnvFilter, Layer};

/// Installs the global subscriber: `filter` if given, else `RUST_LOG`, else `info`.
pub fn init(filter: Option<&str>) -> anyhow::Result<()> {
    let filter = match filter {
        Some(filter) => EnvFilter::try_new(filter)?,
        None => {
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info,zenoh=warn"))
        }
    };
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let log = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_filter(filter);
    let subscriber = tracing_subscriber::registry().with(log);
    // The shore's `/metrics` counts zenoh's refused TLS handshakes from its events,
    // whatever the log filter says (the layer filters for itself).
    #[cfg(feature = "shore")]
    let subscriber = subscriber.with(seatrack_shore::zenoh_refusals::tls_refusal_layer());
    subscriber
        .try_init()
        .map_err(|e| anyhow::anyhow!("cannot install the log subscriber: {e}"))
}

/// Checks that `settings` say how the node is secured (an identity or `--insecure`)
/// and says which, loudly when insecure.
pub fn security(settings: &ZenohSettings) -> anyhow::Result<Security> {
    let security = settings.security()?;
    match &security {
        Security::Enrolled(dir) => {
            tracing::info!(identity = %dir.display(), "zenoh: mutual TLS with the fleet's certificates")
        }
        Security::Insecure => tracing::warn!(
            listen = ?settings.listen,
            connect = ?settings.connect,
            "zenoh is INSECURE (--insecure): no TLS, no authentication, no access control; \
             anyone who reaches these endpoints can command robots and speak for them"
        ),
    }
    Ok(security)
}
