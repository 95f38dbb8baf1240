//! `seatrack shore`: the command line of the shore station (start-up code: opens
//! the store, the Zenoh session and the listener from flags, then hands over to
//! [`crate::Shore`]).

use std::collections::BTreeSet;
use std::io::{IsTerminal, Read};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use seatrack_common::args::number_in;
use seatrack_common::keys::RobotId;
use seatrack_common::session::{AccessControl, Security, ZenohArgs, ZenohMode, ZenohSettings};
use tokio_util::sync::CancellationToken;

use crate::api::ApiOptions;
use crate::auth::{self, Role};
use crate::ingest::IngestOptions;
use crate::store::Store;
use crate::{Shore, ShoreOptions};

/// Flags of `seatrack shore`.
#[derive(Debug, Clone, clap::Args)]
pub struct ShoreArgs {
    #[command(subcommand)]
    pub command: Option<ShoreCommand>,
    #[command(flatten)]
    pub server: ServerArgs,
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum ShoreCommand {
    /// Manage operator accounts
    User {
        #[command(subcommand)]
        action: UserCommand,
    },
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum UserCommand {
    /// Create an account; the password comes from --password-file, else stdin, else a
    /// random one is printed once
    Add {
        username: String,
        /// viewer (sees everything), operator (also commands), admin (also manages accounts)
        #[arg(long, default_value = "operator")]
        role: String,
        #[arg(long, value_name = "FILE")]
        password_file: Option<PathBuf>,
    },
    /// Give an existing account a new password (from --password-file, else stdin, else
    /// a random one printed once), keeping its role; every session of it ends (for a
    /// running shore, `PUT /api/v1/users/NAME/password` also closes its websockets)
    Passwd {
        username: String,
        #[arg(long, value_name = "FILE")]
        password_file: Option<PathBuf>,
    },
    /// List accounts
    List,
}

/// Where the fleet log lives; shared by the server and `user` subcommands.
#[derive(Debug, Clone, clap::Args)]
pub struct StoreArgs {
    /// Directory of the embedded fleet log (SQLite) and recorded frames
    #[arg(
        long,
        global = true,
        value_name = "DIR",
        default_value = "seatrack-data"
    )]
    pub data_dir: PathBuf,
    /// Fleet-log database instead of the embedded SQLite, e.g. postgres://user:pass@host/db
    #[arg(long, global = true, value_name = "URL")]
    pub database: Option<String>,
}

impl StoreArgs {
    pub async fn open(&self) -> anyhow::Result<Store> {
        let store = match &self.database {
            Some(url) => Store::open(url)
                .await
                .with_context(|| "cannot open the fleet log given by --database")?,
            None => Store::open_sqlite_in(&self.data_dir)
                .await
                .with_context(|| {
                    format!("cannot open the fleet log in {}", self.data_dir.display())
                })?,
        };
        Ok(store)
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct ServerArgs {
    /// HTTP address to serve the API and dashboard on
    #[arg(long, value_name = "ADDR", default_value = crate::DEFAULT_HTTP)]
    pub http: SocketAddr,
    #[command(flatten)]
    pub store: StoreArgs,
    /// The dashboard's static files (default: the repository's web/ folder)
    #[arg(long, value_name = "DIR")]
    pub web_dir: Option<PathBuf>,
    /// Password of the first admin (user `admin`), created when there are no users;
    /// without it a random one is printed once
    #[arg(long, value_name = "FILE")]
    pub admin_password_file: Option<PathBuf>,
    /// Delete fleet-log rows older than this many days (0 keeps everything)
    #[arg(long, value_name = "DAYS", default_value_t = 30)]
    pub retention_days: u32,
    /// Record this many JPEG frames per second per robot to disk for replay (0: off)
    #[arg(long, value_name = "FPS", default_value_t = 0.0, value_parser = number_in(0.0, 1000.0))]
    pub record_frames_fps: f64,
    /// Cap on recorded frames on disk, in MiB; the oldest are deleted first
    #[arg(long, value_name = "MIB", default_value_t = 1024)]
    pub record_frames_max_mib: u64,
    /// How long a command waits for the robot's ack, in milliseconds
    #[arg(long, value_name = "MS", default_value_t = 3000)]
    pub ack_timeout_ms: u64,
    /// Commands per second allowed per user (burst: --command-burst)
    #[arg(long, value_name = "N", default_value_t = 5.0, value_parser = number_in(0.001, 1000.0))]
    pub command_rate: f64,
    #[arg(long, value_name = "N", default_value_t = 10)]
    pub command_burst: u32,
    /// Allow cross-origin requests from this origin (repeatable; default: none)
    #[arg(long, value_name = "ORIGIN")]
    pub cors_origin: Vec<String>,
    /// Mark the session cookie Secure (when served over HTTPS)
    #[arg(long)]
    pub secure_cookie: bool,
    /// HTTP connections open at once (websockets and streams included); past it
    /// new clients wait to be accepted
    #[arg(long, value_name = "N", default_value_t = crate::http::MAX_CONNECTIONS, value_parser = number_in(1usize, 65_536))]
    pub http_max_connections: usize,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

impl ServerArgs {
    /// The shore options these flags describe.
    pub fn options(&self) -> ShoreOptions {
        let web_dir = Some(self.web_dir.clone().unwrap_or_else(default_web_dir));
        ShoreOptions {
            ingest: IngestOptions {
                record_frames_every: IngestOptions::record_every(self.record_frames_fps),
                record_frames_max_bytes: self.record_frames_max_mib.saturating_mul(1 << 20),
                frames_dir: self.store.data_dir.join("frames"),
                ..IngestOptions::default()
            },
            api: ApiOptions {
                web_dir,
                cors_origins: self.cors_origin.clone(),
                secure_cookie: self.secure_cookie,
                limits: crate::http::ServeLimits {
                    max_connections: self.http_max_connections,
                    ..crate::http::ServeLimits::default()
                },
                ..ApiOptions::default()
            },
            ack_timeout: Duration::from_millis(self.ack_timeout_ms),
            command_rate: self.command_rate,
            command_burst: self.command_burst,
            retention: (self.retention_days > 0)
                .then(|| Duration::from_secs(u64::from(self.retention_days) * 86_400)),
            // Set from the zenoh settings, once they are known (`serve`).
            zenoh_access_control: false,
        }
    }
}

/// The dashboard's files when `--web-dir` is not given: the repository's `web/` when
/// the binary runs from its checkout, else `web/` under the working directory.
pub fn default_web_dir() -> PathBuf {
    let repo_web = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../web"));
    if repo_web.is_dir() {
        repo_web
    } else {
        PathBuf::from("web")
    }
}

/// Where an enrolled shore listens unless told otherwise: mutual TLS on every
/// interface (only the fleet's certificates get a link).
pub const DEFAULT_TLS_LISTEN: &str = "tls/0.0.0.0:7447";
/// Where an insecure shore listens unless told otherwise: loopback only.
pub const DEFAULT_INSECURE_LISTEN: &str = "tcp/127.0.0.1:7447";

/// The shore's Zenoh settings from its flags, and the robots it accepts: enrolled
/// (`--identity DIR`: mutual TLS, access control generated from `DIR/robots.txt` and
/// `DIR/routers.txt`), or
/// `--insecure` (plain, loopback unless `--listen`, every robot id accepted, warned
/// loudly). Neither is an error.
pub fn zenoh_settings(
    args: &ZenohArgs,
) -> anyhow::Result<(ZenohSettings, Option<BTreeSet<RobotId>>)> {
    let mut settings = ZenohSettings::default().overridden_by(args);
    match settings.security()? {
        Security::Enrolled(dir) => {
            let access_control = AccessControl::load(&dir)?;
            // A client (of a router) listens nowhere.
            if settings.listen.is_empty() && settings.mode != Some(ZenohMode::Client) {
                settings.listen = vec![DEFAULT_TLS_LISTEN.to_owned()];
            }
            tracing::info!(identity = %dir.display(), robots = access_control.robots.len(), routers = access_control.routers.len(), listen = ?settings.listen, "zenoh: mutual TLS, access control for the enrolled robots and routers");
            let robots = access_control.robots.iter().cloned().collect();
            settings.access_control = Some(access_control);
            Ok((settings, Some(robots)))
        }
        Security::Insecure => {
            if settings.listen.is_empty() {
                settings.listen = vec![DEFAULT_INSECURE_LISTEN.to_owned()];
            }
            tracing::warn!(listen = ?settings.listen, "zenoh is INSECURE (--insecure): no TLS, no authentication, no access control; anyone who reaches these endpoints can command every robot and speak for it");
            Ok((settings, None))
        }
    }
}

/// Runs `seatrack shore ...`.
pub async fn main(args: ShoreArgs) -> anyhow::Result<()> {
    match args.command {
        Some(ShoreCommand::User { action }) => user_command(&args.server.store, action).await,
        None => serve(args.server).await,
    }
}

/// A password from `file`, else from stdin when it is not a terminal, else a random
/// one (`true`: generated, to be shown once).
fn read_password(file: Option<&std::path::Path>) -> anyhow::Result<(String, bool)> {
    match file {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            Ok((text.trim_end_matches(['\n', '\r']).to_owned(), false))
        }
        None if !std::io::stdin().is_terminal() => {
            let mut text = String::new();
            std::io::stdin()
                .read_to_string(&mut text)
                .context("cannot read the password from stdin")?;
            Ok((text.trim_end_matches(['\n', '\r']).to_owned(), false))
        }
        None => Ok((auth::random_password(), true)),
    }
}

async fn user_command(store_args: &StoreArgs, action: UserCommand) -> anyhow::Result<()> {
    let store = store_args.open().await?;
    match action {
        UserCommand::Add {
            username,
            role,
            password_file,
        } => {
            let role: Role = role.parse()?;
            let (password, generated) = read_password(password_file.as_deref())?;
            let user = auth::add_user(&store, &username, &password, role).await?;
            println!("created {} ({})", user.username, user.role);
            if generated {
                println!("password (shown once): {password}");
            }
        }
        UserCommand::Passwd {
            username,
            password_file,
        } => {
            let (password, generated) = read_password(password_file.as_deref())?;
            let user = auth::reset_password(&store, &username, &password).await?;
            println!(
                "new password for {} ({}); its sessions ended",
                user.username, user.role
            );
            if generated {
                println!("password (shown once): {password}");
            }
        }
        UserCommand::List => {
            for user in store.users().await? {
                println!("{}\t{}", user.username, user.role);
            }
        }
    }
    store.close().await;
    Ok(())
}

async fn serve(args: ServerArgs) -> anyhow::Result<()> {
    crate::login_guard::return_large_allocations();
    let store = args.store.open().await?;
    if let Some(password) =
        crate::ensure_first_admin(&store, args.admin_password_file.as_deref()).await?
    {
        eprintln!(
            "first admin created: user `{}`, password `{password}` (shown once; add users with `seatrack shore user add`)",
            crate::FIRST_ADMIN
        );
    }
    let (settings, enrolled) = zenoh_settings(&args.zenoh)?;
    let config = settings.to_config()?;
    let mut options = args.options();
    options.zenoh_access_control = settings.access_control.is_some();
    options.ingest.enrolled = enrolled;
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("cannot open the zenoh session: {e}"))?;
    let listener = tokio::net::TcpListener::bind(args.http)
        .await
        .with_context(|| format!("cannot listen on {}", args.http))?;
    let shutdown = CancellationToken::new();
    let shore = Shore::start(store, session.clone(), options, shutdown.clone()).await?;
    let stop = shutdown.clone();
    // Ctrl-C, or SIGTERM from systemd (`systemctl stop`, the package's unit): either
    // way the fleet-log writer drains its queue before the process exits.
    let mut terminate = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .context("cannot watch for SIGTERM")?;
    tokio::spawn(async move {
        tokio::select! {
            _ = tokio::signal::ctrl_c() => tracing::info!("interrupted; shutting down"),
            _ = terminate.recv() => tracing::info!("terminated (SIGTERM); shutting down"),
        }
        stop.cancel();
    });
    tracing::info!(http = %args.http, "shore serving: http://{}/", args.http);
    shore.serve(listener).await?;
    let _ = session.close().await;
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        shore: ShoreArgs,
    }

    #[test]
    fn no_arguments_mean_the_embedded_defaults() {
        let cli = Cli::try_parse_from(["shore"]).unwrap();
        assert!(cli.shore.command.is_none());
        let server = cli.shore.server;
        assert_eq!(
            server.http,
            crate::DEFAULT_HTTP.parse::<SocketAddr>().unwrap()
        );
        assert_eq!(server.store.data_dir, PathBuf::from("seatrack-data"));
        assert_eq!(server.store.database, None);
        let options = server.options();
        assert_eq!(options.ingest.record_frames_every, None);
        assert_eq!(
            options.ingest.frames_dir,
            PathBuf::from("seatrack-data/frames")
        );
        assert!(
            options.api.cors_origins.is_empty(),
            "CORS is off by default"
        );
        assert_eq!(options.retention, Some(crate::DEFAULT_RETENTION));
    }

    #[test]
    fn flags_and_the_user_subcommand_parse() {
        let cli = Cli::try_parse_from([
            "shore",
            "--http",
            "0.0.0.0:9000",
            "--database",
            "postgres://u@h/db",
            "--record-frames-fps",
            "2",
            "--retention-days",
            "0",
            "--connect",
            "tcp/127.0.0.1:7447",
            "--cors-origin",
            "https://ops.example",
        ])
        .unwrap();
        let options = cli.shore.server.options();
        assert_eq!(
            options.ingest.record_frames_every,
            Some(Duration::from_millis(500))
        );
        assert_eq!(options.retention, None);
        assert_eq!(cli.shore.server.zenoh.connect, ["tcp/127.0.0.1:7447"]);
        assert_eq!(options.api.cors_origins, ["https://ops.example"]);

        let cli = Cli::try_parse_from([
            "shore",
            "user",
            "add",
            "bob",
            "--role",
            "viewer",
            "--data-dir",
            "/tmp/x",
        ])
        .unwrap();
        match cli.shore.command {
            Some(ShoreCommand::User {
                action:
                    UserCommand::Add {
                        username,
                        role,
                        password_file,
                    },
            }) => {
                assert_eq!(
                    (username.as_str(), role.as_str(), password_file),
                    ("bob", "viewer", None)
                );
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(cli.shore.server.store.data_dir, PathBuf::from("/tmp/x"));
        assert!(Cli::try_parse_from(["shore", "--http", "not-an-address"]).is_err());
        // Rates that would become no `Duration` are usage errors naming the range.
        for (flag, value) in [
            ("--command-rate", "1e-20"),
            ("--command-rate", "inf"),
            ("--record-frames-fps", "NaN"),
            ("--record-frames-fps", "5000"),
        ] {
            let error = Cli::try_parse_from(["shore", flag, value]).unwrap_err();
            assert!(
                error.to_string().contains("must be between"),
                "{flag} {value}: {error}"
            );
        }
    }

    #[tokio::test]
    async fn user_passwd_gives_an_account_a_new_password_and_keeps_its_role() {
        let dir = tempfile::tempdir().unwrap();
        let data_dir = dir.path().join("data");
        let data_dir = data_dir.to_str().unwrap();
        let password_file = dir.path().join("pw");
        let run = async |words: &[&str]| {
            let mut argv = vec!["shore", "user"];
            argv.extend_from_slice(words);
            argv.extend_from_slice(&["--data-dir", data_dir]);
            main(Cli::try_parse_from(argv).unwrap().shore).await
        };
        let file = password_file.to_str().unwrap();
        std::fs::write(&password_file, "first-password\n").unwrap();
        run(&["add", "bob", "--role", "viewer", "--password-file", file])
            .await
            .unwrap();
        std::fs::write(&password_file, "second-password\n").unwrap();
        run(&["passwd", "bob", "--password-file", file])
            .await
            .unwrap();
        let error = run(&["passwd", "nobody", "--password-file", file])
            .await
            .unwrap_err();
        assert_eq!(error.to_string(), "no user \"nobody\"");

        let store = Store::open_sqlite_in(std::path::Path::new(data_dir))
            .await
            .unwrap();
        let ttl = Duration::from_secs(60);
        assert!(
            auth::login(&store, "bob", "first-password", ttl)
                .await
                .unwrap()
                .is_none()
        );
        let login = auth::login(&store, "bob", "second-password", ttl)
            .await
            .unwrap()
            .expect("the new password logs in");
        assert_eq!(login.user.role, Role::Viewer);
        store.close().await;
    }
}
