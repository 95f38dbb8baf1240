//! Zenoh session configuration: one set of flags and one TOML section for every binary.
//!
//! Precedence, lowest first: zenoh's defaults, zenoh's own JSON5 config file
//! (`--zenoh-config` or `zenoh.config_file`), the `[zenoh]` TOML section, the command
//! line. Facts that shaped this (zenoh 1.10): a peer listens on every interface and
//! scouts by multicast unless told otherwise, so tests always set `listen` and turn
//! scouting off.

use std::path::PathBuf;

use serde::Deserialize;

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
        self
    }

    /// Settings for a test or in-process session on loopback: no scouting, only the
    /// given endpoints.
    pub fn loopback(listen: Vec<String>, connect: Vec<String>) -> Self {
        ZenohSettings {
            mode: Some(ZenohMode::Peer),
            connect,
            listen,
            multicast_scouting: Some(false),
            config_file: None,
            max_links: None,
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
