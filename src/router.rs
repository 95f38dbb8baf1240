//! `seatrack router`: a Zenoh router for fleets larger than one WiFi cell.
//!
//! It is zenoh's own router mode (the engine `zenohd` runs), configured through the
//! same flags and TOML section as every seatrack session. Robots and the shore connect
//! to routers as clients or peers; routers at the robot site and at the shore link to
//! each other. See `docs/deployment.md`.
//!
//! Enrolled (`--identity DIR` from `seatrack fleet enroll-router`), a router speaks
//! mutual TLS and enforces the fleet's access control itself, generated from the
//! `robots.txt` and `routers.txt` in its identity directory
//! (`seatrack_common::session::AccessControl`): a robot connected to it speaks only
//! for itself and hears only its own commands and journal queries, whatever reaches
//! the shore.

use std::path::PathBuf;

use anyhow::Context;
use seatrack_common::session::{AccessControl, Security, ZenohArgs, ZenohMode, ZenohSettings};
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
/// [`DEFAULT_TLS_LISTEN`] (enrolled) or [`DEFAULT_LISTEN`] (insecure) when nothing says
/// where to listen, and, enrolled, the access control from its identity directory (an
/// error when that directory holds no enrolment, e.g. a robot's identity).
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
    if let Ok(Security::Enrolled(dir)) = settings.security() {
        let access_control = AccessControl::load(&dir).with_context(|| {
            format!(
                "{} is not a router's identity (make one with `seatrack fleet enroll-router NAME --dir FLEET`)",
                dir.display()
            )
        })?;
        tracing::info!(identity = %dir.display(), robots = access_control.robots.len(), routers = access_control.routers.len(), "zenoh router: access control for the enrolled robots and routers");
        settings.access_control = Some(access_control);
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
    fn an_enrolled_router_enforces_the_access_control_of_its_identity() {
        let dir = tempfile::tempdir().unwrap();
        let identity = dir.path().join("router");
        std::fs::create_dir_all(&identity).unwrap();
        std::fs::write(
            identity.join(seatrack_common::session::ENROLLED_ROBOTS_FILE),
            "sphere-01\n",
        )
        .unwrap();
        let args = RouterArgs {
            config: None,
            zenoh: ZenohArgs {
                identity: Some(identity.clone()),
                ..ZenohArgs::default()
            },
        };
        let enrolled = settings(&args).unwrap();
        assert_eq!(enrolled.listen, [DEFAULT_TLS_LISTEN]);
        let access_control = enrolled.access_control.unwrap();
        assert_eq!(access_control.robots[0].as_str(), "sphere-01");
        assert!(access_control.routers.is_empty());

        // A robot's identity (no lists) is refused, saying how to make a router's.
        let robot = dir.path().join("robot");
        std::fs::create_dir_all(&robot).unwrap();
        let args = RouterArgs {
            config: None,
            zenoh: ZenohArgs {
                identity: Some(robot),
                ..ZenohArgs::default()
            },
        };
        let error = format!("{:#}", settings(&args).unwrap_err());
        assert!(error.contains("fleet enroll-router"), "{error}");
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
