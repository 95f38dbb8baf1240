//! Shared fixtures for seatrack's integration tests: loopback Zenoh sessions on
//! ports the OS picks, time limits and the one poll loop, so every test runs
//! isolated and cannot hang.

use std::future::IntoFuture;
use std::time::Duration;

use seatrack_common::session::ZenohSettings;

/// Installs, once for the test binary, the tracing layer that counts zenoh's refused
/// TLS handshakes for the shore's `/metrics` (`seatrack`'s logging installs it in the
/// binaries), and nothing else: tests log nothing.
pub fn count_zenoh_tls_refusals() {
    static INSTALLED: std::sync::Once = std::sync::Once::new();
    INSTALLED.call_once(|| {
        use tracing_subscriber::layer::SubscriberExt;
        let subscriber = tracing_subscriber::registry()
            .with(seatrack_shore::zenoh_refusals::tls_refusal_layer());
        tracing::subscriber::set_global_default(subscriber)
            .expect("no other global subscriber in the test binary");
    });
}

/// The wire protocol's named example of `T` (`seatrack_common::wire::examples`),
/// decoded as the shore and the edge decode it.
pub fn example<T: seatrack_common::wire::WireMessage>(name: &str) -> T {
    let json = seatrack_common::wire::examples::get(name)
        .unwrap_or_else(|| panic!("no wire example named {name}"));
    seatrack_common::wire::decode(json.as_bytes()).expect("the wire examples decode")
}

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

/// Starting an edge (detector load, first frames) or a reconnect can take longer than
/// one [`STEP_TIMEOUT`] on a loaded 2-core machine.
pub const SLOW_STEP: Duration = Duration::from_secs(60);

/// Like [`within`], with a longer limit for steps that span a restart or a reconnect.
pub async fn within_long<F: IntoFuture>(what: &str, future: F) -> F::Output {
    match tokio::time::timeout(SLOW_STEP, future.into_future()).await {
        Ok(value) => value,
        Err(_) => panic!("timed out after {SLOW_STEP:?} waiting for {what}"),
    }
}

/// [`wait_until`] with the [`SLOW_STEP`] limit.
pub async fn wait_until_long<R: Ready>(what: &str, condition: impl AsyncFnMut() -> R) -> R::Value {
    wait_until_for(SLOW_STEP, what, condition).await
}

/// How often [`wait_until`] checks its condition.
pub const POLL_EVERY: Duration = Duration::from_millis(20);

/// What a [`wait_until`] condition answers: `bool` (done or not), `Option<T>` (done
/// with the value) or `Result<T, E>` (done with the value, or not yet with what it
/// saw instead, shown if the wait times out).
pub trait Ready {
    type Value;
    type Pending: std::fmt::Debug;
    fn ready(self) -> Result<Self::Value, Self::Pending>;
}

impl Ready for bool {
    type Value = ();
    type Pending = ();
    fn ready(self) -> Result<(), ()> {
        if self { Ok(()) } else { Err(()) }
    }
}

impl<T> Ready for Option<T> {
    type Value = T;
    type Pending = ();
    fn ready(self) -> Result<T, ()> {
        self.ok_or(())
    }
}

impl<T, E: std::fmt::Debug> Ready for Result<T, E> {
    type Value = T;
    type Pending = E;
    fn ready(self) -> Result<T, E> {
        self
    }
}

/// Checks `condition` every [`POLL_EVERY`] until it is ready and returns its value,
/// failing the test with `what` after [`STEP_TIMEOUT`]: the one poll loop of the
/// tests.
pub async fn wait_until<R: Ready>(what: &str, condition: impl AsyncFnMut() -> R) -> R::Value {
    wait_until_for(STEP_TIMEOUT, what, condition).await
}

/// [`wait_until`] with another time limit (steps that span a restart).
pub async fn wait_until_for<R: Ready>(
    limit: Duration,
    what: &str,
    mut condition: impl AsyncFnMut() -> R,
) -> R::Value {
    let mut last = None;
    let poll = async {
        loop {
            match condition().await.ready() {
                Ok(value) => return value,
                Err(pending) => last = Some(pending),
            }
            tokio::time::sleep(POLL_EVERY).await;
        }
    };
    match tokio::time::timeout(limit, poll).await {
        Ok(value) => value,
        Err(_) if std::any::type_name::<R::Pending>() == "()" => {
            panic!("timed out after {limit:?} waiting for {what}")
        }
        Err(_) => panic!("timed out after {limit:?} waiting for {what}; last seen {last:?}"),
    }
}

/// A loopback endpoint on a port the OS picks when the session binds it.
pub const ANY_PORT: &str = "tcp/127.0.0.1:0";
/// [`ANY_PORT`] for an enrolled node (mutual TLS).
pub const ANY_TLS_PORT: &str = "tls/127.0.0.1:0";

/// Opens a session from `settings`, which listen on [`ANY_PORT`] (or
/// [`ANY_TLS_PORT`]), and returns it with the endpoint it listens on
/// (`seatrack_common::session::open_listening`: no port is reserved, let go and bound
/// again, so tests running in parallel cannot race for one).
pub async fn open_listening(settings: ZenohSettings) -> (zenoh::Session, String) {
    within(
        "a listening zenoh session to open",
        seatrack_common::session::open_listening(&settings),
    )
    .await
    .expect("a zenoh session listening on loopback")
}

/// Two Zenoh peers on loopback, the second connected to the first, no scouting.
pub struct SessionPair {
    pub listener: zenoh::Session,
    pub connector: zenoh::Session,
    pub endpoint: String,
}

impl SessionPair {
    pub async fn open() -> SessionPair {
        let (listener, endpoint) =
            open_listening(ZenohSettings::loopback(vec![ANY_PORT.to_owned()], vec![])).await;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(flavor = "multi_thread")]
    async fn a_session_on_any_port_reports_the_port_it_bound() {
        let pair = SessionPair::open().await;
        let port: u16 = pair
            .endpoint
            .strip_prefix("tcp/127.0.0.1:")
            .and_then(|port| port.parse().ok())
            .expect("a loopback endpoint with a port");
        assert_ne!(port, 0);
        // The connector reached the listener on it.
        let subscriber = within(
            "a subscriber",
            pair.listener.declare_subscriber("seatrack/test/any-port"),
        )
        .await
        .unwrap();
        let publisher = within(
            "a publisher",
            pair.connector.declare_publisher("seatrack/test/any-port"),
        )
        .await
        .unwrap();
        wait_until("the subscriber to match", async || {
            publisher.matching_status().await.unwrap().matching()
        })
        .await;
        within("a put", publisher.put("hello")).await.unwrap();
        let sample = within("the sample", subscriber.recv_async()).await.unwrap();
        assert_eq!(sample.payload().to_bytes().as_ref(), b"hello");
    }
}
