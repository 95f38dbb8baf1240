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
//! ([`ZenohSettings::loopback`]) say `insecure` themselves. The access control of the
//! shore and of every router ([`AccessControl`]) is generated from the enrolment.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::keys::{self, RobotId, Topic};
use crate::wire;

mod listening;
pub use listening::{ListenError, open_listening};

/// The common name of the shore's certificate (never a robot id: `fleet enroll` refuses it).
pub const SHORE_COMMON_NAME: &str = "shore";
/// Files of an identity directory, as `seatrack fleet enroll` writes them.
pub const IDENTITY_CA_FILE: &str = "ca.crt";
pub const IDENTITY_CERTIFICATE_FILE: &str = "node.crt";
pub const IDENTITY_KEY_FILE: &str = "node.key";
/// In the shore's and each router's identity directory: the enrolled robot ids, one a
/// line.
pub const ENROLLED_ROBOTS_FILE: &str = "robots.txt";
/// Beside it: the common names of the fleet's routers, one a line.
pub const ENROLLED_ROUTERS_FILE: &str = "routers.txt";

/// The Zenoh setting that caps a reassembled message ([`wire::MAX_MESSAGE_BYTES`]).
pub const MAX_MESSAGE_SIZE_KEY: &str = "transport/link/rx/max_message_size";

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
    /// The access control to enforce on this node (the shore's or a router's, from its
    /// enrolment).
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

/// Zenoh access control for the shore and for the fleet's routers, from the fleet's
/// enrolment (`robots.txt` and `routers.txt` in the node's identity directory, see
/// [`AccessControl::load`]). Zenoh enforces it on every link of the node, telling
/// remote nodes apart by their certificate's common name; anything not allowed below
/// is denied, in both directions (zenoh 1.10: a message's key must be *included* in a
/// rule's key expression, so a wildcard declaration needs a rule as wide as itself):
///
/// - robot `R` may put only `seatrack/R/{tracks,frame,status,ack}`, declare only its
///   liveliness token `seatrack/R/alive`, subscribe only to `seatrack/R/cmd`, declare
///   and answer only the queryable `seatrack/R/journal`; it may not query anything;
/// - towards `R` go only puts on `seatrack/R/cmd`, queries of `seatrack/R/journal`, and
///   subscriber and liveliness-subscriber declarations (the shore subscribes to
///   `seatrack/**`), except subscribers on a robot's `seatrack/*/cmd` (so a router
///   does not tell one robot that another is listening; its own never goes back to it);
/// - the shore's common name and every router of the fleet may do everything under
///   `seatrack/**`, both ways. A router carries every robot's traffic and the shore's
///   commands and queries, so it is trusted with all of it: a stolen router key speaks
///   for the whole fleet (revoke it, `seatrack fleet revoke`). A robot is never a
///   router: enrolment keeps the two sets of names apart.
///
/// On a router this is what keeps robots apart: robot `A`'s link carries nothing of
/// robot `B` in either direction, and only the shore (or another router, on its
/// behalf) commands robots and reads their journals.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct AccessControl {
    pub robots: Vec<RobotId>,
    /// The common names of the fleet's routers (checked like robot ids: they share
    /// the certificates' name space).
    pub routers: Vec<RobotId>,
}

/// What a robot publishes (everything else under its prefix is the shore's).
const ROBOT_PUTS: [Topic; 4] = [Topic::Tracks, Topic::Frame, Topic::Status, Topic::Ack];
/// Every message type zenoh's access control knows.
const ALL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
];
/// Ids of the rules and subjects every policy shares (robot ids cannot hold `@`, so
/// these cannot clash with a robot's own).
const FLEET_WIDE_RULE: &str = "@fleet-wide";
const ROUTERS_SUBJECT: &str = "@routers";
const NO_PEER_CMD_SUBSCRIBERS_RULE: &str = "@robots/no-other-cmd-subscribers";

/// Why an identity directory's enrolment could not be read.
#[derive(Debug, thiserror::Error)]
pub enum EnrolmentError {
    #[error(
        "{0} has no {ENROLLED_ROBOTS_FILE}: it is not the shore's identity (`seatrack fleet \
         init`) nor a router's (`seatrack fleet enroll-router`)"
    )]
    NotEnrolled(PathBuf),
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Parse {
        path: PathBuf,
        source: crate::keys::KeyError,
    },
}

impl AccessControl {
    /// The access control of the node whose identity directory is `dir`: the robots
    /// in `dir/robots.txt` (required) and the routers in `dir/routers.txt` (absent:
    /// none, as in a fleet made before routers were enrolled).
    pub fn load(dir: &Path) -> Result<AccessControl, EnrolmentError> {
        let read = |file: &str, required: bool| -> Result<Vec<RobotId>, EnrolmentError> {
            let path = dir.join(file);
            let text = match std::fs::read_to_string(&path) {
                Ok(text) => text,
                Err(error) if error.kind() == std::io::ErrorKind::NotFound => {
                    return match required {
                        true => Err(EnrolmentError::NotEnrolled(dir.to_owned())),
                        false => Ok(Vec::new()),
                    };
                }
                Err(source) => return Err(EnrolmentError::Read { path, source }),
            };
            parse_enrolled(&text).map_err(|source| EnrolmentError::Parse { path, source })
        };
        Ok(AccessControl {
            robots: read(ENROLLED_ROBOTS_FILE, true)?,
            routers: read(ENROLLED_ROUTERS_FILE, false)?,
        })
    }

    /// The `access_control` section of zenoh's configuration.
    pub fn to_json(&self) -> serde_json::Value {
        use serde_json::json;
        let key = |robot_id: &RobotId, topic: Topic| robot_id.key(topic).to_string();
        let mut rules = vec![
            json!({
                "id": FLEET_WIDE_RULE, "permission": "allow", "flows": ["ingress", "egress"],
                "messages": ALL_MESSAGES, "key_exprs": [keys::fleet()],
            }),
            json!({
                "id": NO_PEER_CMD_SUBSCRIBERS_RULE, "permission": "deny", "flows": ["egress"],
                "messages": ["declare_subscriber"], "key_exprs": [Topic::Cmd.all_robots()],
            }),
        ];
        let mut subjects = vec![json!({"id": "shore", "cert_common_names": [SHORE_COMMON_NAME]})];
        let mut trusted = vec!["shore"];
        if !self.routers.is_empty() {
            let names: Vec<&str> = self.routers.iter().map(RobotId::as_str).collect();
            subjects.push(json!({"id": ROUTERS_SUBJECT, "cert_common_names": names}));
            trusted.push(ROUTERS_SUBJECT);
        }
        let mut policies = vec![json!({
            "id": "@trusted", "rules": [FLEET_WIDE_RULE], "subjects": trusted,
        })];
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
            ids.push(NO_PEER_CMD_SUBSCRIBERS_RULE.to_owned());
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
        let max_message = config
            .get_json(MAX_MESSAGE_SIZE_KEY)
            .ok()
            .and_then(|value| value.parse::<usize>().ok());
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
        // Lowered, never raised: a file may set a smaller cap.
        if max_message.is_none_or(|bytes| bytes > wire::MAX_MESSAGE_BYTES) {
            set(MAX_MESSAGE_SIZE_KEY, wire::MAX_MESSAGE_BYTES.to_string())?;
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
    fn every_session_caps_a_message_at_the_largest_frame() {
        let default = zenoh::Config::default();
        let zenoh_default: usize = default
            .get_json(MAX_MESSAGE_SIZE_KEY)
            .unwrap()
            .parse()
            .unwrap();
        assert!(
            zenoh_default > wire::MAX_MESSAGE_BYTES,
            "zenoh's default is {zenoh_default}"
        );
        let capped = |settings: &ZenohSettings| -> usize {
            settings
                .to_config()
                .unwrap()
                .get_json(MAX_MESSAGE_SIZE_KEY)
                .unwrap()
                .parse()
                .unwrap()
        };
        let loopback = ZenohSettings::loopback(vec![], vec![]);
        assert_eq!(capped(&loopback), wire::MAX_MESSAGE_BYTES);
        assert_eq!(
            capped(&ZenohSettings::client(vec![])),
            wire::MAX_MESSAGE_BYTES
        );

        // A file's larger cap is lowered; a smaller one is kept.
        let dir = tempfile::tempdir().unwrap();
        for (in_file, expected) in [(1usize << 31, wire::MAX_MESSAGE_BYTES), (4 << 20, 4 << 20)] {
            let path = dir.path().join("zenoh.json5");
            std::fs::write(
                &path,
                format!("{{ transport: {{ link: {{ rx: {{ max_message_size: {in_file} }} }} }} }}"),
            )
            .unwrap();
            let from_file = ZenohSettings {
                config_file: Some(path),
                ..loopback.clone()
            };
            assert_eq!(capped(&from_file), expected, "a file with {in_file}");
        }
    }

    #[test]
    fn access_control_trusts_the_shore_and_routers_and_confines_robots() {
        let robot = RobotId::new("sphere-01").unwrap();
        let router = RobotId::new("router-boat").unwrap();
        let json = AccessControl {
            robots: vec![robot.clone()],
            routers: vec![router.clone()],
        }
        .to_json();
        let subject = |id: &str| {
            json["subjects"]
                .as_array()
                .unwrap()
                .iter()
                .find(|subject| subject["id"] == id)
                .cloned()
        };
        assert_eq!(
            subject(ROUTERS_SUBJECT).unwrap()["cert_common_names"],
            serde_json::json!(["router-boat"])
        );
        assert_eq!(
            subject("sphere-01").unwrap()["cert_common_names"],
            serde_json::json!(["sphere-01"])
        );
        let policy = |id: &str| {
            json["policies"]
                .as_array()
                .unwrap()
                .iter()
                .find(|policy| policy["id"] == id)
                .cloned()
                .unwrap()
        };
        assert_eq!(
            policy("@trusted")["subjects"],
            serde_json::json!(["shore", ROUTERS_SUBJECT])
        );
        assert_eq!(
            policy("@trusted")["rules"],
            serde_json::json!([FLEET_WIDE_RULE])
        );
        let robot_rules = policy("sphere-01")["rules"].clone();
        assert!(
            robot_rules
                .as_array()
                .unwrap()
                .contains(&serde_json::json!(NO_PEER_CMD_SUBSCRIBERS_RULE)),
            "{robot_rules}"
        );
        assert_eq!(json["default_permission"], "deny");

        // No routers enrolled: no router subject (zenoh would match an empty list to
        // nothing anyway), only the shore is trusted.
        let shore_only = AccessControl {
            robots: vec![robot],
            routers: vec![],
        }
        .to_json();
        assert!(
            !shore_only["subjects"]
                .as_array()
                .unwrap()
                .iter()
                .any(|subject| subject["id"] == ROUTERS_SUBJECT)
        );
        assert_eq!(
            shore_only["policies"][0]["subjects"],
            serde_json::json!(["shore"])
        );
        // The whole section is accepted by zenoh's configuration.
        let settings = ZenohSettings {
            access_control: Some(AccessControl {
                robots: vec![RobotId::new("sphere-02").unwrap()],
                routers: vec![router],
            }),
            ..ZenohSettings::loopback(vec![], vec![])
        };
        let config = settings.to_config().unwrap();
        assert_eq!(
            config
                .get_json("access_control/default_permission")
                .unwrap(),
            r#""deny""#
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
