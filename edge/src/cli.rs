//! `seatrack edge`'s command line: the flags, and how they override the TOML config
//! (a flag given wins over the file; the file wins over the defaults). The layers are
//! merged as typed values: a flag's text is never written into TOML and parsed again,
//! so any value the shell can pass arrives as given.
//!
//! Not a layered-config crate (figment): there are two layers, one TOML file and one
//! clap struct whose flags are `Option`s of the config's own types, so the merge is
//! one assignment per flag. Figment would need every flag serialisable under its
//! dotted config path, and its extraction errors name the key but not the line and
//! column that `toml`'s own errors point at in the user's file.

use std::path::PathBuf;

use seatrack_common::args::number_in;
use seatrack_common::keys::RobotId;
use seatrack_common::session::ZenohArgs;

use crate::config::{ConfigError, EdgeConfig};

/// `seatrack edge --config FILE` or `seatrack edge --robot-id ID --source sim --mcu sim`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct EdgeArgs {
    /// The edge's TOML config (docs/edge.example.toml); flags below override it
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The robot's id on the wire
    #[arg(long, value_name = "ID")]
    pub robot_id: Option<String>,
    /// Frame source: sim, sim:NAME, a camera index, /dev/videoN, a file, a URL, gst:...
    #[arg(long, value_name = "SOURCE")]
    pub source: Option<String>,
    /// MCU transport: sim, serial:<device>[@baud], i2c:<bus>@<address>
    #[arg(long, value_name = "SPEC")]
    pub mcu: Option<String>,
    /// The detector's ONNX model for every source (default: chosen by the source,
    /// see [detector] in the config)
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Run the detector on every Nth frame (tracking runs on every frame)
    #[arg(long, value_name = "N")]
    pub detect_every: Option<u32>,
    /// Controller: yaw gain on the horizontal offset
    #[arg(long, value_name = "GAIN")]
    pub kp: Option<f32>,
    /// Controller: integral gain
    #[arg(long, value_name = "GAIN")]
    pub ki: Option<f32>,
    /// Controller: derivative gain
    #[arg(long, value_name = "GAIN")]
    pub kd: Option<f32>,
    /// Controller: distance to hold from the target, metres
    #[arg(long, value_name = "METRES")]
    pub standoff_m: Option<f32>,
    /// Controller: forward command per metre of range error
    #[arg(long, value_name = "GAIN")]
    pub range_kp: Option<f32>,
    /// JPEG stream: most frames per second (0 pauses it)
    #[arg(long, value_name = "FPS")]
    pub stream_max_fps: Option<f32>,
    /// JPEG stream: quality 1..100
    #[arg(long, value_name = "Q")]
    pub jpeg_quality: Option<u8>,
    /// JPEG stream: sent size / captured size, (0, 1]
    #[arg(long, value_name = "FRACTION")]
    pub stream_scale: Option<f32>,
    /// JPEG stream: byte-rate budget of the JPEG payloads, kbit/s (0: no budget)
    #[arg(long, value_name = "KBPS")]
    pub stream_max_kbps: Option<u32>,
    /// Where the journal lives
    #[arg(long, value_name = "DIR")]
    pub journal_dir: Option<PathBuf>,
    /// Journal: close a segment file past this size
    #[arg(long, value_name = "MIB")]
    pub journal_segment_mib: Option<u64>,
    /// Journal: drop the oldest segments past this total
    #[arg(long, value_name = "MIB")]
    pub journal_max_mib: Option<u64>,
    /// Journal: drop segments older than this
    #[arg(long, value_name = "HOURS")]
    pub journal_max_age_hours: Option<u64>,
    /// Stop the robot after this long without operator contact (off unless set)
    #[arg(long, value_name = "SECONDS")]
    pub stop_after_no_contact_s: Option<f32>,
    /// Measure the pipeline for SECONDS (synthetic source, one core, loopback
    /// subscriber) and print the report instead of running the service
    #[arg(long, value_name = "SECONDS", value_parser = number_in(1.0f32, 86_400.0))]
    pub bench: Option<f32>,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// Where the flags name no config file, they must name what a file would.
const COMMAND_LINE: &str = "<command line>";

impl EdgeArgs {
    /// The configuration these flags describe: the file (if any) with every given
    /// flag on top, checked again after the overrides.
    pub fn to_config(&self) -> Result<EdgeConfig, ConfigError> {
        let (mut config, origin) = match &self.config {
            Some(path) => (EdgeConfig::load(path)?, path.clone()),
            None => {
                let (Some(robot_id), Some(source), Some(mcu)) =
                    (&self.robot_id, &self.source, &self.mcu)
                else {
                    return Err(ConfigError::Invalid {
                        path: PathBuf::from(COMMAND_LINE),
                        message:
                            "seatrack edge needs --config FILE, or --robot-id, --source and --mcu"
                                .into(),
                    });
                };
                let robot_id = RobotId::new(robot_id).map_err(|e| ConfigError::Invalid {
                    path: PathBuf::from(COMMAND_LINE),
                    message: format!("--robot-id: {e}"),
                })?;
                (
                    EdgeConfig::new(robot_id, source.clone(), mcu.clone()),
                    PathBuf::from(COMMAND_LINE),
                )
            }
        };
        let invalid = |message: String| ConfigError::Invalid {
            path: origin.clone(),
            message,
        };
        if let Some(robot_id) = &self.robot_id {
            config.robot_id =
                RobotId::new(robot_id).map_err(|e| invalid(format!("--robot-id: {e}")))?;
        }
        fn set<T: Clone>(target: &mut T, flag: &Option<T>) {
            if let Some(value) = flag {
                *target = value.clone();
            }
        }
        set(&mut config.source, &self.source);
        set(&mut config.mcu, &self.mcu);
        if self.model.is_some() {
            config.model = self.model.clone();
        }
        set(&mut config.detect_every, &self.detect_every);
        set(&mut config.controller.kp, &self.kp);
        set(&mut config.controller.ki, &self.ki);
        set(&mut config.controller.kd, &self.kd);
        set(&mut config.controller.standoff_m, &self.standoff_m);
        set(&mut config.controller.range_kp, &self.range_kp);
        set(&mut config.stream.max_fps, &self.stream_max_fps);
        set(&mut config.stream.jpeg_quality, &self.jpeg_quality);
        set(&mut config.stream.scale, &self.stream_scale);
        set(&mut config.stream.max_kbps, &self.stream_max_kbps);
        set(&mut config.journal.dir, &self.journal_dir);
        set(&mut config.journal.segment_mib, &self.journal_segment_mib);
        set(&mut config.journal.max_mib, &self.journal_max_mib);
        set(
            &mut config.journal.max_age_hours,
            &self.journal_max_age_hours,
        );
        if self.stop_after_no_contact_s.is_some() {
            config.safety.stop_after_no_contact_s = self.stop_after_no_contact_s;
        }
        config.validate().map_err(invalid)?;
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        edge: EdgeArgs,
    }

    fn parse(args: &[&str]) -> Result<EdgeConfig, String> {
        let cli = Cli::try_parse_from(std::iter::once("edge").chain(args.iter().copied()))
            .map_err(|e| e.to_string())?;
        cli.edge.to_config().map_err(|e| e.to_string())
    }

    #[test]
    fn a_bench_time_outside_a_second_to_a_day_is_a_usage_error() {
        for seconds in ["inf", "1e30", "0.5", "NaN"] {
            let error = parse(&["--bench", seconds]).unwrap_err();
            assert!(
                error.contains("must be between 1 and 86400"),
                "{seconds}: {error}"
            );
        }
        let cli = Cli::try_parse_from(["edge", "--bench", "15"]).unwrap();
        assert_eq!(cli.edge.bench, Some(15.0));
    }

    #[test]
    fn flags_override_the_defaults() {
        let config = parse(&[
            "--robot-id",
            "r1",
            "--source",
            "sim:fog",
            "--mcu",
            "sim",
            "--detect-every",
            "3",
            "--kp",
            "3.5",
            "--ki",
            "0.5",
            "--kd",
            "0.1",
            "--standoff-m",
            "4",
            "--range-kp",
            "0.2",
            "--stream-max-fps",
            "5",
            "--jpeg-quality",
            "80",
            "--stream-scale",
            "0.25",
            "--stream-max-kbps",
            "700",
            "--journal-dir",
            "/tmp/j",
            "--journal-segment-mib",
            "2",
            "--journal-max-mib",
            "64",
            "--journal-max-age-hours",
            "24",
            "--stop-after-no-contact-s",
            "30",
        ])
        .unwrap();
        assert_eq!(config.robot_id.as_str(), "r1");
        assert_eq!(config.source, "sim:fog");
        assert_eq!(config.detect_every, 3);
        let control = config.controller.control_config();
        assert_eq!(
            (
                control.kp,
                control.ki,
                control.kd,
                control.standoff_m,
                control.range_kp
            ),
            (3.5, 0.5, 0.1, 4.0, 0.2)
        );
        let stream = config.stream.settings();
        assert_eq!(
            (
                stream.max_fps,
                stream.jpeg_quality,
                stream.scale,
                stream.max_kbps
            ),
            (5.0, 80, 0.25, 700)
        );
        assert_eq!(config.journal.dir, PathBuf::from("/tmp/j"));
        let caps = config.journal.caps();
        assert_eq!(
            (caps.segment_bytes, caps.max_bytes, caps.max_age.as_secs()),
            (2 << 20, 64 << 20, 24 * 3600)
        );
        assert_eq!(
            config.safety.stop_after_no_contact().map(|d| d.as_secs()),
            Some(30)
        );
    }

    #[test]
    fn flags_override_the_file() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/edge.example.toml");
        let config = parse(&["--config", path, "--jpeg-quality", "40", "--kp", "2"]).unwrap();
        assert_eq!(config.robot_id.as_str(), "sphere-01", "from the file");
        assert_eq!(config.stream.jpeg_quality, 40);
        assert_eq!(config.controller.kp, 2.0);
        assert_eq!(
            config.controller.ki,
            crate::config::ControllerSection::default().ki
        );
    }

    /// Flag values reach the config as the shell passed them, whatever TOML or Rust
    /// would make of their backslashes, quotes and control characters.
    #[test]
    fn flag_values_arrive_as_given() {
        let example = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/edge.example.toml");
        let values = [
            "a\x01b",
            "C:\\cams\\cam0",
            "\\\\server\\share\\",
            r#"gst:videotestsrc ! video/x-raw,format="BGR" ! appsink"#,
            r#"'single' "double" \" \\" end"#,
            "tab\there\nnewline\r",
            "\u{7f}\u{1b}[31mred\u{1b}[0m",
            "\u{feff}bom and ünïcødé ☃",
            "\"",
            "\\",
        ];
        for value in values {
            for file in [None, Some(example)] {
                let mut args = match file {
                    Some(path) => vec!["--config", path],
                    None => vec!["--robot-id", "r1"],
                };
                args.extend(["--source", value, "--mcu", value]);
                args.extend(["--model", value, "--journal-dir", value]);
                let config = parse(&args).unwrap_or_else(|e| panic!("{value:?}: {e}"));
                assert_eq!(config.source, value, "file {file:?}");
                assert_eq!(config.mcu, value, "file {file:?}");
                assert_eq!(config.model, Some(PathBuf::from(value)), "file {file:?}");
                assert_eq!(config.journal.dir, PathBuf::from(value), "file {file:?}");
            }
        }
        // A bad robot id is an error about the flag, not about a file.
        let error = parse(&["--robot-id", "r\x01", "--source", "sim", "--mcu", "sim"]).unwrap_err();
        assert!(error.starts_with("<command line>: --robot-id: "), "{error}");
    }

    #[test]
    fn bad_flags_are_clear_errors() {
        let error = parse(&["--source", "sim"]).unwrap_err();
        assert!(
            error.contains("needs --config FILE, or --robot-id, --source and --mcu"),
            "{error}"
        );
        let cases: [(&str, &str); 7] = [
            ("--stream-max-kbps=1000001", "stream.max_kbps = 1000001"),
            ("--jpeg-quality=0", "jpeg_quality = 0"),
            ("--stream-scale=1.5", "stream.scale = 1.5"),
            ("--kp=-1", "controller gains"),
            ("--detect-every=0", "detect_every must be at least 1"),
            ("--stop-after-no-contact-s=0", "stop_after_no_contact_s = 0"),
            ("--journal-max-mib=1", "journal.max_mib"),
        ];
        for (flag, expected) in cases {
            let error =
                parse(&["--robot-id", "r1", "--source", "sim", "--mcu", "sim", flag]).unwrap_err();
            assert!(error.starts_with("<command line>: "), "{error}");
            assert!(error.contains(expected), "expected {expected:?} in {error}");
        }
        let error = parse(&["--robot-id", "r/1", "--source", "sim", "--mcu", "sim"]).unwrap_err();
        assert!(error.contains("only ASCII letters"), "{error}");
    }
}
