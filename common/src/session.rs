//! Zenoh session configuration: one set of flags and one TOML section for every binary.
//!
//! Precedence, lowest first: zenoh's defaults, zenoh's own JSON5 config file
//! (`--zenoh-config` or `zenoh.config_file`), the `[zenoh]` TOML section, the command
//! line. Facts that shaped this (zenoh 1.10): a peer listens on every interface and
//! scouts by multicast unless told otherwise, so tests always set `listen` and turn
//! scouting off.
//!
//! Security: a node is either *enrolled* (an identity directory from `seatrack fleet
//! enroll`: mutual TLS with the fleet's CA, the certificate's common name is the robot
//! id or [`SHORE_COMMON_NAME`]) or explicitly *insecure* (`--insecure`, plain TCP, no
//! authentication). [`ZenohSettings::security`] refuses a node that is neither, so the
//! binaries cannot start open by accident; in-process test fixtures
//! ([`ZenohSettings::loopback`]) say `insecure` themselves. The shore's access control
//! ([`AccessControl`]) is generated from the enrolled robots.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::keys::{self, RobotId, Topic};

/// The common name of the shore's certificate (never a robot id: `fleet enroll` refuses it).
pub const SHORE_COMMON_NAME: &str = "shore";
/// Files of an identity directory, as `seatrack fleet enroll` writes them.
pub const IDENTITY_CA_FILE: &str = "ca.crt";
pub const IDENTITY_CERTIFICATE_FILE: &str = "node.crt";
pub const IDENTITY_KEY_FILE: &str = "node.key";
/// In the shore's identity directory: the enrolled robot ids, one a line.
pub const ENROLLED_ROBOTS_FILE: &str = "robots.txt";

/// What kind of Zenoh node to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum ZenohMode {
    /// Talks to peers and routers directly (the default).
    Peer,
    /// Talks only through a router.
    Client,
    /// Routes for others (`seatrack router`).
    Router,
}

impl ZenohMode {
    fn as_str(self) -> &'static str {
        match self {
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
            ZenohMode::Router => "router",
        }
    }
}

/// The shared Zenoh flags, flattened into every subcommand that opens a session.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ZenohArgs {
    /// Zenoh endpoint to connect to, e.g. `tcp/192.0.2.10:7447` (repeatable)
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh endpoint to listen on, e.g. `tcp/0.0.0.0:7447` (repeatable)
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Do not discover peers by UDP multicast
    #[arg(long)]
    pub no_multicast_scouting: bool,
    /// Zenoh node mode
    #[arg(long = "zenoh-mode", value_enum, value_name = "MODE")]
    pub mode: Option<ZenohMode>,
    /// Zenoh's own JSON5 configuration file (TLS, access control, ...), applied first
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub config_file: Option<PathBuf>,
    /// This node's identity directory from `seatrack fleet enroll` (ca.crt, node.crt,
    /// node.key): mutual TLS on `tls/` endpoints
    #[arg(long, value_name = "DIR", conflicts_with = "insecure")]
    pub identity: Option<PathBuf>,
    /// Plain Zenoh without TLS, authentication or access control: anyone who reaches
    /// the port can command robots and speak for them
    #[arg(long)]
    pub insecure: bool,
}

/// The `[zenoh]` section of a seatrack TOML config file.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohSettings {
    pub mode: Option<ZenohMode>,
    #[serde(default)]
    pub connect: Vec<String>,
    #[serde(default)]
    pub listen: Vec<String>,
    /// Defaults to zenoh's own default (on).
    pub multicast_scouting: Option<bool>,
    /// Zenoh's own JSON5 config file, relative to the working directory.
    pub config_file: Option<PathBuf>,
    /// Links allowed per peer (`transport/unicast/max_links`): 2 lets frames and
    /// tracks travel on separate `?prio=` links, since one TCP link is FIFO.
    pub max_links: Option<u32>,
    /// Identity directory from `seatrack fleet enroll`, relative to the working directory.
    pub identity: Option<PathBuf>,
    /// Plain Zenoh, no TLS or access control (must be said; see the module docs).
    #[serde(default)]
    pub insecure: bool,
    /// The access control to enforce on this node (the shore's, from its enrolment).
    #[serde(skip)]
    pub access_control: Option<AccessControl>,
}

/// How a node is secured, as [`ZenohSettings::security`] decided.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Security {
    /// Mutual TLS with the identity in this directory.
    Enrolled(PathBuf),
    /// Plain Zenoh, explicitly asked for.
    Insecure,
}

/// The files of one node's identity directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IdentityFiles {
    pub ca_certificate: PathBuf,
    pub certificate: PathBuf,
    pub private_key: PathBuf,
}

impl IdentityFiles {
    /// The files of the identity directory `dir` (their paths only: nothing is read).
    pub fn in_dir(dir: &Path) -> IdentityFiles {
        IdentityFiles {
            ca_certificate: dir.join(IDENTITY_CA_FILE),
            certificate: dir.join(IDENTITY_CERTIFICATE_FILE),
            private_key: dir.join(IDENTITY_KEY_FILE),
        }
    }
}

/// Zenoh access control for the shore (or a router in front of it), from the fleet's
/// enrolment. Remote nodes are told apart by their certificate's common name; anything
/// not allowed below is denied, in both directions:
///
/// - robot `R` may put only `seatrack/R/{tracks,frame,status,ack}`, declare only its
///   liveliness token `seatrack/R/alive`, subscribe only to `seatrack/R/cmd`, declare
///   and answer only the queryable `seatrack/R/journal`;
/// - towards `R` go only puts on `seatrack/R/cmd`, queries of `seatrack/R/journal` and
///   this node's own declarations (its subscribers and liveliness subscriber);
/// - the shore's common name may do everything under `seatrack/**` (a router passes
///   the shore's commands and queries on).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AccessControl {
    pub robots: Vec<RobotId>,
}

/// What a robot publishes (everything else under its prefix is the shore's).
const ROBOT_PUTS: [Topic; 4] = [Topic::Tracks, Topic::Frame, Topic::Status, Topic::Ack];

impl AccessControl {
    /// The `access_control` section of zenoh's configuration.
    pub fn to_json(&self) -> serde_json::Value {
        use serde_json::json;
        let key = |robot_id: &RobotId, topic: Topic| robot_id.key(topic).to_string();
        let mut rules = vec![json!({
            "id": "shore", "permission": "allow", "flows": ["ingress", "egress"],
            "messages": ["put", "delete", "declare_subscriber", "query", "declare_queryable",
                         "reply", "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
            "key_exprs": [keys::fleet()],
        })];
        let mut subjects = vec![json!({"id": "shore", "cert_common_names": [SHORE_COMMON_NAME]})];
        let mut policies = vec![json!({"id": "shore", "rules": ["shore"], "subjects": ["shore"]})];
        for robot_id in &self.robots {
            let id = |what: &str| format!("{robot_id}/{what}");
            let puts: Vec<String> = ROBOT_PUTS.iter().map(|t| key(robot_id, *t)).collect();
            let robot_rules = [
                ("put", "ingress", vec!["put"], puts),
                (
                    "alive",
                    "ingress",
                    vec!["liveliness_token"],
                    vec![key(robot_id, Topic::Alive)],
                ),
                (
                    "cmd-subscriber",
                    "ingress",
                    vec!["declare_subscriber"],
                    vec![key(robot_id, Topic::Cmd)],
                ),
                (
                    "journal",
                    "ingress",
                    vec!["declare_queryable", "reply"],
                    vec![key(robot_id, Topic::Journal)],
                ),
                (
                    "cmd",
                    "egress",
                    vec!["put"],
                    vec![key(robot_id, Topic::Cmd)],
                ),
                (
                    "journal-query",
                    "egress",
                    vec!["query"],
                    vec![key(robot_id, Topic::Journal)],
                ),
                (
                    "declarations",
                    "egress",
                    vec![
                        "declare_subscriber",
                        "declare_liveliness_subscriber",
                        "liveliness_query",
                    ],
                    vec![keys::fleet()],
                ),
            ];
            let mut ids = Vec::new();
            for (what, flow, messages, key_exprs) in robot_rules {
                ids.push(id(what));
                rules.push(json!({
                    "id": id(what), "permission": "allow", "flows": [flow],
                    "messages": messages, "key_exprs": key_exprs,
                }));
            }
            subjects
                .push(json!({"id": robot_id.as_str(), "cert_common_names": [robot_id.as_str()]}));
            policies.push(
                json!({"id": robot_id.as_str(), "rules": ids, "subjects": [robot_id.as_str()]}),
            );
        }
        json!({
            "enabled": true,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        })
    }
}

/// Parses an enrolled-robots file ([`ENROLLED_ROBOTS_FILE`]): one robot id a line,
/// blank lines and `#` comments skipped, duplicates kept once.
pub fn parse_enrolled(text: &str) -> Result<Vec<RobotId>, crate::keys::KeyError> {
    let mut robots = Vec::new();
    for line in text.lines().map(str::trim) {
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let robot_id = RobotId::new(line)?;
        if !robots.contains(&robot_id) {
            robots.push(robot_id);
        }
    }
    Ok(robots)
}

/// Why a Zenoh configuration could not be built.
#[derive(Debug, thiserror::Error)]
pub enum SessionConfigError {
    #[error("cannot read zenoh config file {path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("invalid zenoh setting {key} = {value}: {message}")]
    Setting {
        key: &'static str,
        value: String,
        message: String,
    },
    #[error(
        "zenoh has no identity: pass --identity DIR (made by `seatrack fleet enroll`), or \
         --insecure to run plain zenoh that anyone on the network can command"
    )]
    NoIdentity,
    #[error("--identity and --insecure contradict each other: choose one")]
    IdentityAndInsecure,
    #[error("endpoint {endpoint} is not tls/: an enrolled node speaks only mutual TLS")]
    PlainEndpoint { endpoint: String },
    #[error("identity path {0} is not valid UTF-8")]
    IdentityPath(PathBuf),
}

impl ZenohSettings {
    /// These settings with the command line's on top: flags replace a list when given.
    pub fn overridden_by(mut self, args: &ZenohArgs) -> Self {
        if !args.connect.is_empty() {
            self.connect = args.connect.clone();
        }
        if !args.listen.is_empty() {
            self.listen = args.listen.clone();
        }
        if args.no_multicast_scouting {
            self.multicast_scouting = Some(false);
        }
        if args.mode.is_some() {
            self.mode = args.mode;
        }
        if args.config_file.is_some() {
            self.config_file = args.config_file.clone();
        }
        if args.identity.is_some() {
            self.identity = args.identity.clone();
            self.insecure = false;
        }
        if args.insecure {
            self.insecure = true;
            self.identity = None;
        }
        self
    }

    /// How this node is secured; an error when it is neither enrolled nor explicitly
    /// insecure. The binaries call it before opening a session.
    pub fn security(&self) -> Result<Security, SessionConfigError> {
        match (&self.identity, self.insecure) {
            (Some(_), true) => Err(SessionConfigError::IdentityAndInsecure),
            (Some(dir), false) => Ok(Security::Enrolled(dir.clone())),
            (None, true) => Ok(Security::Insecure),
            (None, false) => Err(SessionConfigError::NoIdentity),
        }
    }

    /// Loopback settings of an enrolled node: mutual TLS with the identity in `dir`,
    /// listening on and connecting to `tls/` endpoints only.
    pub fn enrolled(dir: impl Into<PathBuf>, listen: Vec<String>, connect: Vec<String>) -> Self {
        ZenohSettings {
            identity: Some(dir.into()),
            insecure: false,
            ..ZenohSettings::loopback(listen, connect)
        }
    }

    /// Settings for a test or in-process session on loopback: no scouting, only the
    /// given endpoints, plain Zenoh (`insecure`: see [`ZenohSettings::enrolled`]).
    pub fn loopback(listen: Vec<String>, connect: Vec<String>) -> Self {
        ZenohSettings {
            mode: Some(ZenohMode::Peer),
            connect,
            listen,
            multicast_scouting: Some(false),
            config_file: None,
            max_links: None,
            identity: None,
            // In-process and test sessions on loopback, said explicitly.
            insecure: true,
            access_control: None,
        }
    }

    /// Loopback settings connecting to `endpoint` over two links split by priority
    /// (`?prio=1-5` for commands, acks, tracks and status; `?prio=6-7` for frames;
    /// `max_links = 2`), the split `docs/edge.example.toml` documents, so frames on a
    /// congested link do not queue in front of tracks.
    pub fn loopback_split_by_priority(endpoint: &str) -> Self {
        ZenohSettings {
            max_links: Some(2),
            ..ZenohSettings::loopback(
                vec![],
                vec![
                    format!("{endpoint}?prio=1-5"),
                    format!("{endpoint}?prio=6-7"),
                ],
            )
        }
    }

    /// Settings for a Zenoh router (zenoh's own router mode, the engine of `zenohd`)
    /// on the given endpoints, without multicast scouting.
    pub fn router(listen: Vec<String>, connect: Vec<String>) -> Self {
        ZenohSettings {
            mode: Some(ZenohMode::Router),
            ..ZenohSettings::loopback(listen, connect)
        }
    }

    /// Settings for a client that reaches the fleet only through `routers`.
    pub fn client(routers: Vec<String>) -> Self {
        ZenohSettings {
            mode: Some(ZenohMode::Client),
            ..ZenohSettings::loopback(vec![], routers)
        }
    }

    /// Builds the zenoh configuration these settings describe.
    pub fn to_config(&self) -> Result<zenoh::Config, SessionConfigError> {
        let mut config = match &self.config_file {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| SessionConfigError::File {
                path: path.clone(),
                message: e.to_string(),
            })?,
            None => zenoh::Config::default(),
        };
        let mut set = |key: &'static str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|e| SessionConfigError::Setting {
                    key,
                    value,
                    message: e.to_string(),
                })
        };
        if let Some(mode) = self.mode {
            set("mode", json_string(mode.as_str()))?;
        }
        if !self.connect.is_empty() {
            set("connect/endpoints", json_list(&self.connect))?;
        }
        if !self.listen.is_empty() {
            set("listen/endpoints", json_list(&self.listen))?;
        }
        if let Some(enabled) = self.multicast_scouting {
            set("scouting/multicast/enabled", enabled.to_string())?;
        }
        if let Some(max_links) = self.max_links {
            set("transport/unicast/max_links", max_links.to_string())?;
        }
        if let Some(dir) = &self.identity {
            if let Some(endpoint) = self
                .connect
                .iter()
                .chain(&self.listen)
                .find(|endpoint| !endpoint.starts_with("tls/"))
            {
                return Err(SessionConfigError::PlainEndpoint {
                    endpoint: endpoint.clone(),
                });
            }
            let files = IdentityFiles::in_dir(dir);
            let path = |path: &Path| {
                path.to_str()
                    .map(json_string)
                    .ok_or_else(|| SessionConfigError::IdentityPath(path.to_owned()))
            };
            set(
                "transport/link/tls/root_ca_certificate",
                path(&files.ca_certificate)?,
            )?;
            set(
                "transport/link/tls/listen_certificate",
                path(&files.certificate)?,
            )?;
            set(
                "transport/link/tls/listen_private_key",
                path(&files.private_key)?,
            )?;
            set(
                "transport/link/tls/connect_certificate",
                path(&files.certificate)?,
            )?;
            set(
                "transport/link/tls/connect_private_key",
                path(&files.private_key)?,
            )?;
            set("transport/link/tls/enable_mtls", "true".into())?;
            set("transport/link/tls/verify_name_on_connect", "true".into())?;
            // A peer listens on every interface unless told otherwise: an enrolled
            // node listens only where it is told to.
            if self.listen.is_empty() && self.mode != Some(ZenohMode::Client) {
                set("listen/endpoints", "[]".into())?;
            }
        }
        if let Some(access_control) = &self.access_control {
            set("access_control", access_control.to_json().to_string())?;
            // Read-only, for the drops zenoh's `stats` count (the shore's
            // `zenoh_refusals`); the access control above denies it to every remote.
            set("adminspace/enabled", "true".into())?;
        }
        Ok(config)
    }
}

fn json_string(value: &str) -> String {
    serde_json::Value::from(value).to_string()
}

fn json_list(values: &[String]) -> String {
    serde_json::Value::from(values.to_vec()).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_override_the_file_section() {
        let settings: ZenohSettings = toml::from_str(
            r#"
            mode = "client"
            connect = ["tcp/127.0.0.1:7447"]
            multicast_scouting = true
            "#,
        )
        .unwrap();
        let args = ZenohArgs {
            listen: vec!["tcp/127.0.0.1:7450".into()],
            no_multicast_scouting: true,
            ..ZenohArgs::default()
        };
        let merged = settings.overridden_by(&args);
        assert_eq!(merged.mode, Some(ZenohMode::Client));
        assert_eq!(merged.connect, ["tcp/127.0.0.1:7447"]);
        assert_eq!(merged.listen, ["tcp/127.0.0.1:7450"]);
        assert_eq!(merged.multicast_scouting, Some(false));
    }

    #[test]
    fn settings_reach_the_zenoh_config() {
        let settings = ZenohSettings::loopback(vec!["tcp/127.0.0.1:7451".into()], vec![]);
        let config = settings.to_config().unwrap();
        let listen = config.get_json("listen/endpoints").unwrap();
        assert!(listen.contains("tcp/127.0.0.1:7451"), "{listen}");
        assert_eq!(
            config.get_json("scouting/multicast/enabled").unwrap(),
            "false"
        );
        assert_eq!(config.get_json("mode").unwrap(), r#""peer""#);
        let two_links = ZenohSettings {
            max_links: Some(2),
            ..settings
        }
        .to_config()
        .unwrap();
        assert_eq!(
            two_links.get_json("transport/unicast/max_links").unwrap(),
            "2"
        );
    }

    #[test]
    fn bad_settings_are_clear_errors() {
        let settings = ZenohSettings {
            listen: vec!["nonsense".into()],
            ..ZenohSettings::default()
        };
        let error = settings.to_config().unwrap_err().to_string();
        assert!(
            error.starts_with("invalid zenoh setting listen/endpoints"),
            "{error}"
        );

        let settings = ZenohSettings {
            config_file: Some("/nonexistent/zenoh.json5".into()),
            ..ZenohSettings::default()
        };
        let error = settings.to_config().unwrap_err().to_string();
        assert!(
            error.starts_with("cannot read zenoh config file /nonexistent/zenoh.json5"),
            "{error}"
        );

        let unknown = toml::from_str::<ZenohSettings>("multicast = false");
        assert!(
            unknown
                .unwrap_err()
                .to_string()
                .contains("unknown field `multicast`")
        );
    }
}
