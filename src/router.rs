//! `seatrack router`: a Zenoh router for fleets larger than one WiFi cell.
//!
//! It is zenoh's own router mode (the engine `zenohd` runs), configured through the
//! same flags and TOML section as every seatrack session. Robots and the shore connect
//! to routers as clients or peers; routers at the robot site and at the shore link to
//! each other. See `docs/deployment.md`.

use std::path::PathBuf;

use anyhow::Context;
use seatrack_common::session::{ZenohArgs, ZenohMode, ZenohSettings};
use serde::Deserialize;

/// Where a router listens unless told otherwise (plain with `--insecure`, mutual TLS
/// with `--identity`).
pub const DEFAULT_LISTEN: &str = "tcp/0.0.0.0:7447";
pub const DEFAULT_TLS_LISTEN: &str = "tls/0.0.0.0:7447";

/// Flags of `seatrack router`.
#[derive(Debug, Clone, clap::Args)]
pub struct RouterArgs {
    /// TOML file with a `[zenoh]` section (flags override it)
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RouterFile {
    #[serde(default)]
    zenoh: ZenohSettings,
}

/// The router's settings: the file's `[zenoh]` section, the flags on top, router mode,
/// and [`DEFAULT_LISTEN`] when nothing says where to listen.
pub fn settings(args: &RouterArgs) -> anyhow::Result<ZenohSettings> {
    let file = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            toml::from_str::<RouterFile>(&text).with_context(|| format!("{}", path.display()))?
        }
        None => RouterFile::default(),
    };
    let mut settings = file.zenoh.overridden_by(&args.zenoh);
    settings.mode = Some(ZenohMode::Router);
    if settings.listen.is_empty() {
        let listen = match settings.identity {
            Some(_) => DEFAULT_TLS_LISTEN,
            None => DEFAULT_LISTEN,
        };
        settings.listen = vec![listen.to_owned()];
    }
    Ok(settings)
}

/// Runs the router until `shutdown` resolves.
pub async fn run(
    args: RouterArgs,
    shutdown: impl std::future::Future<Output = ()>,
) -> anyhow::Result<()> {
    let settings = settings(&args)?;
    crate::logging::security(&settings)?;
    let session = zenoh::open(settings.to_config()?).await.map_err(|e| {
        anyhow::anyhow!(
            "cannot start the zenoh router on {:?}: {e}",
            settings.listen
        )
    })?;
    tracing::info!(listen = ?settings.listen, connect = ?settings.connect, zid = %session.zid(), "zenoh router up");
    shutdown.await;
    tracing::info!("zenoh router stopping");
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("router did not close cleanly: {e}"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_router_listens_by_default_and_takes_flags() {
        let args = RouterArgs {
            config: None,
            zenoh: ZenohArgs::default(),
        };
        let defaults = settings(&args).unwrap();
        assert_eq!(defaults.mode, Some(ZenohMode::Router));
        assert_eq!(defaults.listen, [DEFAULT_LISTEN]);

        let args = RouterArgs {
            config: None,
            zenoh: ZenohArgs {
                listen: vec!["tcp/127.0.0.1:7500".into()],
                connect: vec!["tcp/127.0.0.1:7501".into()],
                ..ZenohArgs::default()
            },
        };
        let flagged = settings(&args).unwrap();
        assert_eq!(flagged.listen, ["tcp/127.0.0.1:7500"]);
        assert_eq!(flagged.connect, ["tcp/127.0.0.1:7501"]);
    }

    #[test]
    fn a_bad_config_file_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("router.toml");
        std::fs::write(&path, "[zenoh]\nlisten = 7\n").unwrap();
        let args = RouterArgs {
            config: Some(path.clone()),
            zenoh: ZenohArgs::default(),
        };
        let error = format!("{:#}", settings(&args).unwrap_err());
        assert!(error.starts_with(&path.display().to_string()), "{error}");
        assert!(error.contains("invalid type"), "{error}");
    }
}
