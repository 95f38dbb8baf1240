//! The shore's HTTP accept loop: hyper's HTTP/1 server, one task per connection,
//! with what `axum::serve` leaves out:
//!
//! - a **header-read timeout**: a client that does not send a whole request head
//!   within [`HEADER_READ_TIMEOUT`] is disconnected, so half-sent requests cannot
//!   hold connections (and their memory) for ever (slowloris); hyper starts it
//!   whenever it waits for a request head, so it is the idle timeout of a silent or
//!   kept-alive connection too;
//! - a **write timeout**: a write that makes no progress for [`WRITE_TIMEOUT`] (a
//!   client that stopped reading, or left the network without closing) ends the
//!   connection, upgraded ones (websockets) included, so it stops holding a
//!   connection place and its user's live limit until TCP gives up, 15 minutes or
//!   more; an MJPEG stream has no message boundaries for the websocket's own
//!   `SEND_TIMEOUT` to go by. A slow client that reads is not affected: the timer
//!   starts again with every byte written (`tokio-io-timeout`);
//! - `TCP_USER_TIMEOUT` on every connection: data the client has not acknowledged
//!   for [`TCP_USER_TIMEOUT`] (it left the network without closing: out of WiFi
//!   range, asleep) ends the connection at its next write, where TCP's own
//!   retransmissions would go on for 15 minutes and more and the write timeout
//!   would wait for the kernel's send buffer to fill first;
//! - `TCP_NODELAY` on every connection: a JPEG frame spans many TCP segments, and
//!   with Nagle on, its last partial segment waits for the client's delayed ACK
//!   (~40 ms on Linux), which was the whole of the frames' p99 tail in
//!   `seatrack bench latency`;
//! - the peer's address as axum's `ConnectInfo` (the login guard keys on it);
//! - a **connection limit**: at most [`ServeLimits::max_connections`] open at once
//!   (default [`MAX_CONNECTIONS`]); past it the loop stops accepting until one
//!   ends, and new clients wait in the kernel's backlog, so a flood of connections
//!   cannot run the shore out of file descriptors (its fleet log and Zenoh need
//!   some too);
//! - graceful shutdown: no new connections, open ones finish their request (at most
//!   [`DRAIN_TIMEOUT`]).
//!
//! Written here, not taken from a crate: axum 0.8's `serve` has no header-read
//! timeout, and hyper-util's `GracefulShutdown` needs its auto (HTTP/1 + HTTP/2)
//! server for upgradable connections, which would add HTTP/2 to the build.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::ConnectInfo;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio::sync::Semaphore;
use tokio_io_timeout::TimeoutStream;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tower::ServiceExt;
use tracing::{debug, warn};

/// Longest a client may take to send a request's head (request line and headers).
pub const HEADER_READ_TIMEOUT: Duration = Duration::from_secs(10);
/// Longest a client may take to send a request's whole body (`api`'s body
/// middleware: a body trickled a byte at a time would otherwise hold its
/// connection for ever, since the header-read timeout ends with the head).
pub const BODY_READ_TIMEOUT: Duration = Duration::from_secs(10);
/// Longest a write to a client may wait for the client to take any of it.
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(20);
/// Longest data written to a client may go unacknowledged before the kernel ends
/// the connection (`TCP_USER_TIMEOUT`, Linux).
pub const TCP_USER_TIMEOUT: Duration = Duration::from_secs(30);
/// An MJPEG stream whose robot sends no new frame for this long sends its latest
/// frame again (`api::robots::mjpeg`): HTTP has no ping, and a stream with nothing
/// to write would never start the write timeout, so a client gone from an idle
/// stream would hold its place until its session expired.
pub const STREAM_IDLE_REPEAT: Duration = Duration::from_secs(10);
/// Longest open connections get to finish after shutdown.
pub const DRAIN_TIMEOUT: Duration = Duration::from_secs(5);
/// Pause after a failed accept (e.g. out of file descriptors) before the next.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);
/// Default most connections open at once: under the 1024 file descriptors a
/// process gets by default, with room for the fleet log and Zenoh.
pub const MAX_CONNECTIONS: usize = 512;

/// The accept loop's bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServeLimits {
    /// A client that has not sent a whole request head by then is disconnected
    /// ([`HEADER_READ_TIMEOUT`]; shorter in tests).
    pub header_read_timeout: Duration,
    /// Connections open at once; past it, new ones wait to be accepted.
    pub max_connections: usize,
    /// A write the client takes nothing of for this long ends the connection
    /// ([`WRITE_TIMEOUT`]; shorter in tests).
    pub write_timeout: Duration,
    /// A request whose whole body has not arrived by then is answered 408
    /// ([`BODY_READ_TIMEOUT`]; applied by the app, which reads it from
    /// `ApiOptions::limits`).
    pub body_read_timeout: Duration,
    /// An idle MJPEG stream repeats its latest frame this often
    /// ([`STREAM_IDLE_REPEAT`]; applied by the app, from `ApiOptions::limits`).
    pub stream_idle_repeat: Duration,
    /// Written data unacknowledged this long ends the connection
    /// ([`TCP_USER_TIMEOUT`]; shorter in tests).
    pub tcp_user_timeout: Duration,
}

impl Default for ServeLimits {
    fn default() -> Self {
        ServeLimits {
            header_read_timeout: HEADER_READ_TIMEOUT,
            max_connections: MAX_CONNECTIONS,
            write_timeout: WRITE_TIMEOUT,
            body_read_timeout: BODY_READ_TIMEOUT,
            stream_idle_repeat: STREAM_IDLE_REPEAT,
            tcp_user_timeout: TCP_USER_TIMEOUT,
        }
    }
}

/// Serves `app` on `listener` until `shutdown` resolves, then lets open connections
/// finish (at most [`DRAIN_TIMEOUT`]).
pub async fn serve(
    listener: TcpListener,
    app: axum::Router,
    limits: ServeLimits,
    shutdown: impl Future<Output = ()>,
) -> std::io::Result<()> {
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout);
    let connections = TaskTracker::new();
    let draining = CancellationToken::new();
    let open = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    tokio::pin!(shutdown);
    loop {
        // A free place first: at the limit, the next client waits in the backlog.
        let place = tokio::select! {
            place = open.clone().acquire_owned() => match place {
                Ok(place) => place,
                Err(_) => break,
            },
            () = &mut shutdown => break,
        };
        let (tcp, peer) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                Err(error) => {
                    warn!(%error, "http: accept failed");
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        if let Err(error) = tcp.set_nodelay(true) {
            debug!(%error, "http: cannot set TCP_NODELAY on a connection");
        }
        #[cfg(target_os = "linux")]
        if let Err(error) =
            socket2::SockRef::from(&tcp).set_tcp_user_timeout(Some(limits.tcp_user_timeout))
        {
            debug!(%error, "http: cannot set TCP_USER_TIMEOUT on a connection");
        }
        let service = app
            .clone()
            .map_request(move |mut request: axum::http::Request<Incoming>| {
                request
                    .extensions_mut()
                    .insert(ConnectInfo::<SocketAddr>(peer));
                request
            });
        let mut tcp = TimeoutStream::new(tcp);
        tcp.set_write_timeout(Some(limits.write_timeout));
        let connection = http
            .serve_connection(
                TokioIo::new(Box::pin(tcp)),
                TowerToHyperService::new(service),
            )
            .with_upgrades();
        let draining = draining.clone();
        connections.spawn(async move {
            let _place = place;
            tokio::pin!(connection);
            let ended = tokio::select! {
                ended = connection.as_mut() => ended,
                () = draining.cancelled() => {
                    connection.as_mut().graceful_shutdown();
                    match tokio::time::timeout(DRAIN_TIMEOUT, connection).await {
                        Ok(ended) => ended,
                        Err(_) => return,
                    }
                }
            };
            if let Err(error) = ended {
                debug!(%error, %peer, "http: connection ended");
            }
        });
    }
    drop(listener);
    draining.cancel();
    connections.close();
    if tokio::time::timeout(DRAIN_TIMEOUT + Duration::from_secs(1), connections.wait())
        .await
        .is_err()
    {
        debug!("http: connections still open after the drain timeout");
    }
    Ok(())
}
