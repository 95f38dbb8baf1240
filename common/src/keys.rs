//! Zenoh key expressions: the only place seatrack builds or parses a key.
//!
//! Every robot owns the subtree `seatrack/<robot_id>/...`:
//!
//! | key                           | what                                   |
//! |-------------------------------|----------------------------------------|
//! | `seatrack/<robot_id>/tracks`  | `TrackUpdate`, every frame             |
//! | `seatrack/<robot_id>/frame`   | JPEG frame, latest-only                |
//! | `seatrack/<robot_id>/status`  | `RobotStatus`, 1 Hz and on change      |
//! | `seatrack/<robot_id>/cmd`     | `Command`, shore to edge               |
//! | `seatrack/<robot_id>/ack`     | `CommandAck`, edge to shore            |
//! | `seatrack/<robot_id>/alive`   | liveliness token while the edge runs   |
//! | `seatrack/<robot_id>/journal` | queryable: journal entries `since=seq` |

use std::fmt;
use std::str::FromStr;

/// The first chunk of every seatrack key.
pub const PREFIX: &str = "seatrack";

/// Longest robot id accepted, in bytes.
pub const ROBOT_ID_MAX_LEN: usize = 64;

/// Why a robot id or a key was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    #[error("robot id is empty")]
    EmptyRobotId,
    #[error("robot id is {len} bytes long, at most {ROBOT_ID_MAX_LEN} are allowed")]
    RobotIdTooLong { len: usize },
    #[error(
        "robot id {robot_id:?} has {bad:?}: only ASCII letters, digits, '-' and '_' are allowed"
    )]
    RobotIdCharacter { robot_id: String, bad: char },
    #[error("key {key:?} is not of the form seatrack/<robot_id>/<topic>")]
    Shape { key: String },
    #[error("key {key:?} names unknown topic {topic:?}")]
    UnknownTopic { key: String, topic: String },
}

/// A robot's name on the wire and in the fleet log, e.g. `sphere-01`.
///
/// Restricted to `[A-Za-z0-9_-]{1,64}` so that it is always a single, literal
/// key-expression chunk (no `/`, `*`, `$`, `?` or `#`) and safe in file names.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct RobotId(String);

impl RobotId {
    pub fn new(robot_id: impl Into<String>) -> Result<Self, KeyError> {
        let robot_id = robot_id.into();
        if robot_id.is_empty() {
            return Err(KeyError::EmptyRobotId);
        }
        if robot_id.len() > ROBOT_ID_MAX_LEN {
            return Err(KeyError::RobotIdTooLong {
                len: robot_id.len(),
            });
        }
        if let Some(bad) = robot_id
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || *c == '-' || *c == '_'))
        {
            return Err(KeyError::RobotIdCharacter { robot_id, bad });
        }
        Ok(RobotId(robot_id))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The key of one of this robot's topics.
    pub fn key(&self, topic: Topic) -> RobotKey {
        RobotKey {
            robot_id: self.clone(),
            topic,
        }
    }
}

impl fmt::Display for RobotId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl FromStr for RobotId {
    type Err = KeyError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        RobotId::new(s)
    }
}

impl serde::Serialize for RobotId {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(&self.0)
    }
}

impl<'de> serde::Deserialize<'de> for RobotId {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let raw = String::deserialize(deserializer)?;
        RobotId::new(raw).map_err(serde::de::Error::custom)
    }
}

/// The last chunk of a robot key: what is published there.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    Tracks,
    Frame,
    Status,
    Cmd,
    Ack,
    Alive,
    Journal,
}

impl Topic {
    pub const ALL: [Topic; 7] = [
        Topic::Tracks,
        Topic::Frame,
        Topic::Status,
        Topic::Cmd,
        Topic::Ack,
        Topic::Alive,
        Topic::Journal,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Topic::Tracks => "tracks",
            Topic::Frame => "frame",
            Topic::Status => "status",
            Topic::Cmd => "cmd",
            Topic::Ack => "ack",
            Topic::Alive => "alive",
            Topic::Journal => "journal",
        }
    }

    fn from_chunk(chunk: &str) -> Option<Topic> {
        Topic::ALL.into_iter().find(|topic| topic.as_str() == chunk)
    }

    /// `seatrack/*/<topic>`: this topic of every robot, for fleet-wide subscribers.
    pub fn all_robots(self) -> String {
        format!("{PREFIX}/*/{}", self.as_str())
    }
}

/// `seatrack/**`: everything seatrack publishes.
pub fn fleet() -> String {
    format!("{PREFIX}/**")
}

/// A robot's key: `seatrack/<robot_id>/<topic>`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RobotKey {
    pub robot_id: RobotId,
    pub topic: Topic,
}

impl fmt::Display for RobotKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{PREFIX}/{}/{}", self.robot_id, self.topic.as_str())
    }
}

impl FromStr for RobotKey {
    type Err = KeyError;

    fn from_str(key: &str) -> Result<Self, Self::Err> {
        let shape = || KeyError::Shape {
            key: key.to_owned(),
        };
        let mut chunks = key.split('/');
        let (Some(PREFIX), Some(robot_id), Some(topic), None) =
            (chunks.next(), chunks.next(), chunks.next(), chunks.next())
        else {
            return Err(shape());
        };
        let robot_id = RobotId::new(robot_id)?;
        let topic = Topic::from_chunk(topic).ok_or_else(|| KeyError::UnknownTopic {
            key: key.to_owned(),
            topic: topic.to_owned(),
        })?;
        Ok(RobotKey { robot_id, topic })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip_for_every_topic() {
        let robot_id = RobotId::new("sphere-01").unwrap();
        for topic in Topic::ALL {
            let key = robot_id.key(topic).to_string();
            assert_eq!(key, format!("seatrack/sphere-01/{}", topic.as_str()));
            assert_eq!(key.parse::<RobotKey>().unwrap(), robot_id.key(topic));
        }
    }

    #[test]
    fn bad_robot_ids_are_refused() {
        let cases: [(&str, KeyError); 4] = [
            ("", KeyError::EmptyRobotId),
            (&"r".repeat(65), KeyError::RobotIdTooLong { len: 65 }),
            (
                "a/b",
                KeyError::RobotIdCharacter {
                    robot_id: "a/b".into(),
                    bad: '/',
                },
            ),
            (
                "fleet*",
                KeyError::RobotIdCharacter {
                    robot_id: "fleet*".into(),
                    bad: '*',
                },
            ),
        ];
        for (raw, expected) in cases {
            assert_eq!(RobotId::new(raw), Err(expected), "{raw:?}");
        }
        assert!(RobotId::new("Robot_7-b").is_ok());
    }

    #[test]
    fn bad_keys_are_refused() {
        let cases = [
            ("seatrack/r1", "not of the form"),
            ("seatrack/r1/tracks/extra", "not of the form"),
            ("other/r1/tracks", "not of the form"),
            ("seatrack/r1/video", "unknown topic"),
            ("seatrack/r$1/tracks", "only ASCII"),
        ];
        for (key, message) in cases {
            let error = key.parse::<RobotKey>().unwrap_err().to_string();
            assert!(error.contains(message), "{key:?}: {error}");
        }
    }

    #[test]
    fn fleet_wide_keys() {
        assert_eq!(Topic::Status.all_robots(), "seatrack/*/status");
        assert_eq!(fleet(), "seatrack/**");
    }
}
