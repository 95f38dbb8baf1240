//! A session that listens on a port zenoh picks: bind port 0, read the port back.
//!
//! Probing for a free port (bind, drop, let zenoh bind it again) races with anything
//! else binding meanwhile, parallel tests above all. Zenoh 1.10 binds port 0 itself on
//! `tcp/` and `tls/`, but only its admin space says which port it got
//! (`SessionInfo::locators` is behind zenoh's `unstable` feature), so
//! [`open_listening`] turns the admin space on, read-only. An enrolled node's access
//! control denies it to every remote; on an `--insecure` session any peer may read it,
//! like everything else there.

use std::time::Duration;

use super::{SessionConfigError, ZenohSettings};

/// How long reading the admin space back may take.
const ADMIN_SPACE_TIMEOUT: Duration = Duration::from_secs(10);

/// Why a listening session could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum ListenError {
    #[error(transparent)]
    Config(#[from] SessionConfigError),
    #[error("the session must listen on exactly one endpoint (scheme/host:port), not {0:?}")]
    Endpoints(Vec<String>),
    #[error("cannot open a zenoh session listening on {listen}: {message}")]
    Open { listen: String, message: String },
    #[error("the zenoh session does not report listening on {listen} in its admin space")]
    NotListening { listen: String },
}

/// Opens a session from `settings`, which listen on one endpoint (port 0: any free
/// port, bound by zenoh), and returns it with the endpoint it listens on.
pub async fn open_listening(
    settings: &ZenohSettings,
) -> Result<(zenoh::Session, String), ListenError> {
    let [listen] = settings.listen.as_slice() else {
        return Err(ListenError::Endpoints(settings.listen.clone()));
    };
    let mut config = settings.to_config()?;
    config
        .insert_json5("adminspace/enabled", "true")
        .map_err(|e| ListenError::Open {
            listen: listen.clone(),
            message: e.to_string(),
        })?;
    let session = zenoh::open(config).await.map_err(|e| ListenError::Open {
        listen: listen.clone(),
        message: e.to_string(),
    })?;
    match listening_endpoint(&session, listen).await {
        Some(endpoint) => Ok((session, endpoint)),
        None => {
            let _ = session.close().await;
            Err(ListenError::NotListening {
                listen: listen.clone(),
            })
        }
    }
}

/// The locator of `session` that `listen` (`scheme/host:port`, port 0 for any)
/// became, from its admin space (`@/<zid>/<mode>`: `{"locators": [...], ...}`).
async fn listening_endpoint(session: &zenoh::Session, listen: &str) -> Option<String> {
    let (prefix, port) = listen.split('?').next()?.rsplit_once(':')?;
    let prefix = format!("{prefix}:");
    let replies = session
        .get(format!("@/{}/*", session.zid()))
        .timeout(ADMIN_SPACE_TIMEOUT)
        .await
        .ok()?;
    while let Ok(reply) = replies.recv_async().await {
        let Ok(sample) = reply.result() else { continue };
        let Ok(json) = serde_json::from_slice::<serde_json::Value>(&sample.payload().to_bytes())
        else {
            continue;
        };
        let locators = json["locators"].as_array().into_iter().flatten();
        if let Some(endpoint) = locators
            .filter_map(serde_json::Value::as_str)
            // A locator may carry metadata after `?`; the endpoint is what precedes it.
            .map(|locator| locator.split('?').next().unwrap_or(locator))
            .find(|locator| {
                locator
                    .strip_prefix(&prefix)
                    .is_some_and(|bound| port == "0" || bound == port)
            })
        {
            return Some(endpoint.to_owned());
        }
    }
    None
}
