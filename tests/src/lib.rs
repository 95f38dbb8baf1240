//! Shared fixtures for seatrack's integration tests: loopback Zenoh sessions, free
//! ports and time limits, so every test runs isolated and cannot hang.

use std::future::IntoFuture;
use std::net::TcpListener;
use std::time::Duration;

use seatrack_common::session::ZenohSettings;

/// The longest any single await in a test may take.
pub const STEP_TIMEOUT: Duration = Duration::from_secs(10);

/// Awaits `future` (or a zenoh builder), failing the test with `what` if it takes
/// longer than [`STEP_TIMEOUT`].
pub async fn within<F: IntoFuture>(what: &str, future: F) -> F::Output {
    match tokio::time::timeout(STEP_TIMEOUT, future.into_future()).await {
        Ok(value) => value,
        Err(_) => panic!("timed out after {STEP_TIMEOUT:?} waiting for {what}"),
    }
}

/// A loopback TCP port nobody listens on right now.
pub fn free_port() -> u16 {
    let listener = TcpListener::bind("127.0.0.1:0").expect("bind an ephemeral loopback port");
    listener
        .local_addr()
        .expect("local address of a bound socket")
        .port()
}

/// Two Zenoh peers on loopback, the second connected to the first, no scouting.
pub struct SessionPair {
    pub listener: zenoh::Session,
    pub connector: zenoh::Session,
    pub endpoint: String,
}

impl SessionPair {
    pub async fn open() -> SessionPair {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let listener = open_session(ZenohSettings::loopback(vec![endpoint.clone()], vec![])).await;
        let connector = open_session(ZenohSettings::loopback(vec![], vec![endpoint.clone()])).await;
        SessionPair {
            listener,
            connector,
            endpoint,
        }
    }
}

/// Opens a Zenoh session from `settings`, under the step timeout.
pub async fn open_session(settings: ZenohSettings) -> zenoh::Session {
    let config = settings.to_config().expect("valid loopback zenoh settings");
    within("a zenoh session to open", zenoh::open(config))
        .await
        .expect("zenoh session opens on loopback")
}
