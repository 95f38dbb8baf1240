//! The edge's TOML configuration (`seatrack edge --config FILE`); the documented
//! example is `docs/edge.example.toml`, parsed by a test so the two cannot drift.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use seatrack_common::keys::RobotId;
use seatrack_common::session::ZenohSettings;
use seatrack_common::wire::{MAX_STREAM_KBPS, StreamSettings};
use serde::Deserialize;

use crate::link::journal::JournalCaps;
use crate::robot::control::ControlConfig;
use crate::vision::candidates;
use crate::vision::detect::{
    self, DetectError, Detector, DetectorConfig, NmsMode, OtherClasses, Placement,
};
use crate::vision::source::SourceSpec;

pub const DEFAULT_JOURNAL_DIR: &str = "/var/lib/seatrack/journal";
pub const DEFAULT_JOURNAL_SYNC_MS: u64 = 1000;
pub const DEFAULT_STREAM_MAX_FPS: f32 = 10.0;
pub const DEFAULT_STREAM_JPEG_QUALITY: u8 = 70;
pub const DEFAULT_STREAM_SCALE: f32 = 0.5;
/// No frame byte-rate budget unless configured (`stream.max_kbps`).
pub const DEFAULT_STREAM_MAX_KBPS: u32 = 0;
pub const DEFAULT_COMMAND_MAX_AGE_MS: u64 = 5000;
/// The model for the synthetic sea: trained on it (`[detector] sea_model`).
pub const DEFAULT_MODEL: &str = "models/seatrack-det.onnx";
/// The model for real footage: YOLOX-Nano, trained on COCO (`[detector] real_model`).
pub const DEFAULT_REAL_MODEL: &str = "models/yolox-nano.onnx";
pub const DEFAULT_DETECT_EVERY: u32 = 5;

/// `relative` (a shipped model) in the checkout the binary was built in, while it is
/// there (so the binary runs from any directory), else under the working directory.
pub fn shipped_model_path(relative: &str) -> PathBuf {
    let repo_model = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../")).join(relative);
    if repo_model.is_file() {
        repo_model
    } else {
        PathBuf::from(relative)
    }
}

/// The synthetic-sea model, [`DEFAULT_MODEL`], as [`shipped_model_path`] finds it.
pub fn default_model_path() -> PathBuf {
    shipped_model_path(DEFAULT_MODEL)
}

/// The real-footage model, [`DEFAULT_REAL_MODEL`], as [`shipped_model_path`] finds it.
pub fn default_real_model_path() -> PathBuf {
    shipped_model_path(DEFAULT_REAL_MODEL)
}

fn default_detect_every() -> u32 {
    DEFAULT_DETECT_EVERY
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Parse {
        path: PathBuf,
        source: Box<toml::de::Error>,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

/// The whole edge configuration.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EdgeConfig {
    /// The robot's id on the wire, `[A-Za-z0-9_-]{1,64}`.
    pub robot_id: RobotId,
    /// Frame source: `sim`, a camera index or `/dev/videoN`, a video file, a URL,
    /// `gst:<pipeline>`, or an OTB-format folder.
    pub source: String,
    /// MCU transport: `sim`, `serial:<device>[@baud]` or `i2c:<bus device>@<address>`.
    pub mcu: String,
    /// The detector's ONNX model for every source (class names beside it as
    /// `<model>.names`, its sidecar as `<model>.toml`); absent, the model is chosen by
    /// the source ([`EdgeConfig::detector_choice`]).
    #[serde(default)]
    pub model: Option<PathBuf>,
    /// Run the detector on every Nth frame (tracking runs on every frame).
    #[serde(default = "default_detect_every")]
    pub detect_every: u32,
    #[serde(default)]
    pub detector: DetectorSection,
    #[serde(default)]
    pub journal: JournalSection,
    #[serde(default)]
    pub stream: StreamSection,
    #[serde(default)]
    pub commands: CommandsSection,
    #[serde(default)]
    pub controller: ControllerSection,
    #[serde(default)]
    pub safety: SafetySection,
    #[serde(default)]
    pub zenoh: ZenohSettings,
    /// How a synthetic (or recorded) source is paced. Not in the file: only the benchmark
    /// (`seatrack edge --bench`) runs the synthetic sea unpaced.
    #[serde(skip)]
    pub synthetic_pacing: SyntheticPacing,
}

/// How fast a synthetic source delivers frames (recorded videos and OTB folders are
/// paced at their frame rate too unless unpaced).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SyntheticPacing {
    /// At the scenario camera's frame rate, like a real camera.
    #[default]
    CameraRate,
    /// As fast as the pipeline takes frames: the source renders the next frame as
    /// soon as the queue to the vision thread has room.
    Unpaced,
}

/// `[controller]`: the gains of the follow controller (`robot::control`); the rest of
/// its tuning keeps the defaults of [`ControlConfig`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerSection {
    /// Yaw per unit of horizontal offset (normalised image units -> normalised yaw).
    pub kp: f32,
    pub ki: f32,
    pub kd: f32,
    /// Distance to hold from the target, metres.
    pub standoff_m: f32,
    /// Forward command per metre of range error.
    pub range_kp: f32,
}

impl Default for ControllerSection {
    fn default() -> Self {
        let c = ControlConfig::default();
        ControllerSection {
            kp: c.kp,
            ki: c.ki,
            kd: c.kd,
            standoff_m: c.standoff_m,
            range_kp: c.range_kp,
        }
    }
}

impl ControllerSection {
    pub fn control_config(&self) -> ControlConfig {
        ControlConfig {
            kp: self.kp,
            ki: self.ki,
            kd: self.kd,
            standoff_m: self.standoff_m,
            range_kp: self.range_kp,
            ..ControlConfig::default()
        }
    }
}

/// `[detector]`: which model runs for which source, and how its output is filtered.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorSection {
    /// The model for the synthetic sea (`sim`, `sim:NAME`): its life rings, buoys and
    /// debris are not COCO classes.
    pub sea_model: PathBuf,
    /// The model for real footage: a camera, a device, a file, a URL, a GStreamer
    /// pipeline or an OTB folder.
    pub real_model: PathBuf,
    /// Minimum score (objectness x class) a detection needs to be reported. The
    /// default is the candidate tracker's low bound (0.1): detections below its
    /// `min_confidence` (0.25) only keep existing candidates matched, and never
    /// start one (`vision::candidates`).
    pub confidence_threshold: f32,
    /// IoU above which NMS suppresses the weaker of two boxes.
    pub iou_threshold: f32,
    /// Whether boxes of different classes suppress each other.
    pub nms: NmsMode,
    pub max_detections: usize,
    /// Classes the class map does not name: kept as `other:<name>` or dropped;
    /// absent: as the model's sidecar says (kept when it says nothing).
    pub other_classes: Option<OtherClasses>,
    /// Where the frame sits in the input; absent: as the model's sidecar says.
    pub letterbox: Option<Placement>,
    /// Model class -> seatrack class, replacing the sidecar's map; absent: the sidecar's.
    pub class_map: Option<BTreeMap<String, String>>,
}

impl Default for DetectorSection {
    fn default() -> Self {
        DetectorSection {
            sea_model: default_model_path(),
            real_model: default_real_model_path(),
            confidence_threshold: candidates::DEFAULT_LOW_CONFIDENCE,
            iou_threshold: detect::DEFAULT_IOU_THRESHOLD,
            nms: NmsMode::PerClass,
            max_detections: detect::DEFAULT_MAX_DETECTIONS,
            other_classes: None,
            letterbox: None,
            class_map: None,
        }
    }
}

impl DetectorSection {
    /// The model for `source` (`model` when one is configured for every source) with
    /// this section's settings, and why it was chosen.
    pub fn choice(&self, model: Option<&Path>, source: &SourceSpec) -> DetectorChoice {
        let config = self.detector_config();
        let (model, reason) = match (model, source) {
            (Some(model), _) => (model.to_path_buf(), ModelReason::Configured),
            (None, SourceSpec::Synthetic(_)) => {
                (self.sea_model.clone(), ModelReason::SyntheticSource)
            }
            (None, real) => (
                self.real_model.clone(),
                ModelReason::RealSource(match real {
                    SourceSpec::CameraIndex(_) | SourceSpec::Device(_) => "camera",
                    SourceSpec::DepthDevice(_) => "depth camera",
                    SourceSpec::File(_) => "video file",
                    SourceSpec::Url(_) => "url",
                    SourceSpec::Pipeline(_) => "gstreamer",
                    SourceSpec::Otb(_) => "otb folder",
                    SourceSpec::Synthetic(_) => "synthetic",
                }),
            ),
        };
        DetectorChoice {
            model,
            config,
            reason,
        }
    }

    /// The [`DetectorConfig`] this section describes.
    pub fn detector_config(&self) -> DetectorConfig {
        DetectorConfig {
            confidence_threshold: self.confidence_threshold,
            iou_threshold: self.iou_threshold,
            max_detections: self.max_detections,
            letterbox: self.letterbox,
            class_map: self.class_map.clone(),
            other_classes: self.other_classes,
            nms: self.nms,
            ..DetectorConfig::default()
        }
    }
}

/// Why a model was chosen for a source.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelReason {
    /// `model` in the file or `--model` on the command line.
    Configured,
    /// The synthetic sea: the model trained on it.
    SyntheticSource,
    /// Real footage of this kind (`camera`, `file`, `otb`, ...): the COCO model.
    RealSource(&'static str),
}

impl std::fmt::Display for ModelReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ModelReason::Configured => write!(f, "configured (model / --model)"),
            ModelReason::SyntheticSource => write!(
                f,
                "synthetic sea source: the model trained on it (life rings, buoys and debris are not coco classes)"
            ),
            ModelReason::RealSource(kind) => write!(
                f,
                "real {kind} source: the coco-trained model (detector.real_model)"
            ),
        }
    }
}

/// The model the edge runs for its source, how, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorChoice {
    pub model: PathBuf,
    pub config: DetectorConfig,
    pub reason: ModelReason,
}

impl DetectorChoice {
    /// Logs the choice (one info line: model, reason) and loads the model.
    pub fn open(self) -> Result<Detector, DetectError> {
        tracing::info!(
            model = %self.model.display(),
            reason = %self.reason,
            "detector model chosen"
        );
        Detector::open(&self.model, self.config)
    }
}

/// `[safety]`: what the robot does on its own when the operators go quiet.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetySection {
    /// Stop the robot after this many seconds without operator contact (a command
    /// the edge accepts: not stale, not replayed, not refused); it follows again at
    /// the next contact.
    /// Absent (the default): the robot keeps following whatever the shore does.
    pub stop_after_no_contact_s: Option<f32>,
}

impl SafetySection {
    pub fn stop_after_no_contact(&self) -> Option<Duration> {
        self.stop_after_no_contact_s.map(Duration::from_secs_f32)
    }
}

/// `[journal]`: where the journal lives and how much of it to keep.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JournalSection {
    pub dir: PathBuf,
    pub segment_mib: u64,
    pub max_mib: u64,
    pub max_age_hours: u64,
    /// How often written entries are forced to disk.
    pub sync_interval_ms: u64,
}

impl Default for JournalSection {
    fn default() -> Self {
        let caps = JournalCaps::default();
        JournalSection {
            dir: PathBuf::from(DEFAULT_JOURNAL_DIR),
            segment_mib: caps.segment_bytes >> 20,
            max_mib: caps.max_bytes >> 20,
            max_age_hours: caps.max_age.as_secs() / 3600,
            sync_interval_ms: DEFAULT_JOURNAL_SYNC_MS,
        }
    }
}

/// The largest journal size cap, MiB (1 PiB).
pub const MAX_JOURNAL_MIB: u64 = 1 << 30;
/// The largest journal age cap, hours (100 years).
pub const MAX_JOURNAL_AGE_HOURS: u64 = 100 * 366 * 24;

impl JournalSection {
    pub fn caps(&self) -> JournalCaps {
        JournalCaps {
            segment_bytes: self.segment_mib << 20,
            max_bytes: self.max_mib << 20,
            max_age: Duration::from_secs(self.max_age_hours * 3600),
        }
    }
}

/// `[stream]`: the JPEG stream's starting settings (operators may change them).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StreamSection {
    pub max_fps: f32,
    pub jpeg_quality: u8,
    pub scale: f32,
    /// Byte-rate budget of the JPEG payloads, kbit/s; 0 is no budget.
    pub max_kbps: u32,
}

impl Default for StreamSection {
    fn default() -> Self {
        StreamSection {
            max_fps: DEFAULT_STREAM_MAX_FPS,
            jpeg_quality: DEFAULT_STREAM_JPEG_QUALITY,
            scale: DEFAULT_STREAM_SCALE,
            max_kbps: DEFAULT_STREAM_MAX_KBPS,
        }
    }
}

impl StreamSection {
    pub fn settings(&self) -> StreamSettings {
        StreamSettings {
            max_fps: self.max_fps,
            jpeg_quality: self.jpeg_quality,
            scale: self.scale,
            max_kbps: self.max_kbps,
        }
    }
}

/// `[commands]`: how operator commands are accepted.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CommandsSection {
    /// Commands issued longer ago than this are refused as stale (all but STOP,
    /// which acts whatever its age).
    pub max_age_ms: u64,
}

impl Default for CommandsSection {
    fn default() -> Self {
        CommandsSection {
            max_age_ms: DEFAULT_COMMAND_MAX_AGE_MS,
        }
    }
}

impl EdgeConfig {
    /// A config with the three settings that have no default and the defaults for all
    /// the rest, as a file holding only those three lines parses to (a test holds the
    /// two equal).
    pub fn new(robot_id: RobotId, source: String, mcu: String) -> EdgeConfig {
        EdgeConfig {
            robot_id,
            source,
            mcu,
            model: None,
            detect_every: default_detect_every(),
            detector: DetectorSection::default(),
            journal: JournalSection::default(),
            stream: StreamSection::default(),
            commands: CommandsSection::default(),
            controller: ControllerSection::default(),
            safety: SafetySection::default(),
            zenoh: ZenohSettings::default(),
            synthetic_pacing: SyntheticPacing::default(),
        }
    }

    /// The detector for `source`: the configured `model` if any, else the synthetic-sea
    /// model for a synthetic source and the COCO model for real footage.
    pub fn detector_choice(&self, source: &SourceSpec) -> DetectorChoice {
        self.detector.choice(self.model.as_deref(), source)
    }

    /// Reads and checks a config file.
    pub fn load(path: &Path) -> Result<EdgeConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        EdgeConfig::parse(&text, path)
    }

    /// Parses and checks config text; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<EdgeConfig, ConfigError> {
        let config: EdgeConfig = toml::from_str(text).map_err(|source| ConfigError::Parse {
            path: path.to_owned(),
            source: Box::new(source),
        })?;
        config.validate().map_err(|message| ConfigError::Invalid {
            path: path.to_owned(),
            message,
        })?;
        Ok(config)
    }

    /// Checks the ranges the types cannot express (also after command-line overrides).
    pub fn validate(&self) -> Result<(), String> {
        let config = self;
        let invalid = |message: String| Err(message);
        let stream = config.stream;
        if !(stream.max_fps.is_finite() && (0.0..=60.0).contains(&stream.max_fps)) {
            return invalid(format!(
                "stream.max_fps = {} must be within 0..60",
                stream.max_fps
            ));
        }
        if !(1..=100).contains(&stream.jpeg_quality) {
            return invalid(format!(
                "stream.jpeg_quality = {} must be within 1..100",
                stream.jpeg_quality
            ));
        }
        if !(stream.scale.is_finite() && stream.scale > 0.0 && stream.scale <= 1.0) {
            return invalid(format!(
                "stream.scale = {} must be within (0, 1]",
                stream.scale
            ));
        }
        if stream.max_kbps > MAX_STREAM_KBPS {
            return invalid(format!(
                "stream.max_kbps = {} must be within 0..{MAX_STREAM_KBPS} (0: no budget)",
                stream.max_kbps
            ));
        }
        if config.detect_every == 0 {
            return invalid("detect_every must be at least 1".into());
        }
        let d = &config.detector;
        if !(d.confidence_threshold.is_finite() && (0.0..=1.0).contains(&d.confidence_threshold)) {
            return invalid(format!(
                "detector.confidence_threshold = {} must be within 0..1",
                d.confidence_threshold
            ));
        }
        if !(d.iou_threshold.is_finite() && d.iou_threshold > 0.0 && d.iou_threshold <= 1.0) {
            return invalid(format!(
                "detector.iou_threshold = {} must be within (0, 1]",
                d.iou_threshold
            ));
        }
        if d.max_detections == 0 {
            return invalid("detector.max_detections must be at least 1".into());
        }
        if config.journal.segment_mib == 0 || config.journal.max_mib < config.journal.segment_mib {
            return invalid(
                "journal.max_mib must be at least journal.segment_mib, which must be at least 1"
                    .into(),
            );
        }
        // Past these the caps' byte and second counts would overflow.
        if config.journal.max_mib > MAX_JOURNAL_MIB {
            return invalid(format!(
                "journal.max_mib = {} must be at most {MAX_JOURNAL_MIB} (1 PiB)",
                config.journal.max_mib
            ));
        }
        if !(1..=MAX_JOURNAL_AGE_HOURS).contains(&config.journal.max_age_hours) {
            return invalid(format!(
                "journal.max_age_hours = {} must be 1 to {MAX_JOURNAL_AGE_HOURS} (100 years)",
                config.journal.max_age_hours
            ));
        }
        let c = config.controller;
        if ![c.kp, c.ki, c.kd, c.range_kp]
            .iter()
            .all(|g| g.is_finite() && *g >= 0.0)
        {
            return invalid(
                "controller gains (kp, ki, kd, range_kp) must be finite and not negative".into(),
            );
        }
        if !(c.standoff_m.is_finite() && c.standoff_m > 0.0) {
            return invalid(format!(
                "controller.standoff_m = {} must be above 0",
                c.standoff_m
            ));
        }
        if let Some(s) = config.safety.stop_after_no_contact_s
            && !(s.is_finite() && s > 0.0 && s <= 86_400.0)
        {
            return invalid(format!(
                "safety.stop_after_no_contact_s = {s} must be within (0, 86400]"
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EXAMPLE: &str = include_str!("../../docs/edge.example.toml");

    /// `EdgeConfig::new` (the command line without a file) and a file of the same
    /// three lines give the same config: one set of defaults.
    #[test]
    fn new_has_the_defaults_a_minimal_file_has() {
        let text = "robot_id = \"r1\"\nsource = \"sim\"\nmcu = \"sim\"\n";
        let parsed = EdgeConfig::parse(text, Path::new("minimal.toml")).unwrap();
        let built = EdgeConfig::new(RobotId::new("r1").unwrap(), "sim".into(), "sim".into());
        assert_eq!(built, parsed);
        built.validate().unwrap();
    }

    /// The seatrack-edge package's /etc/seatrack/edge.toml: a real camera and MCU, the
    /// installed models, the packaged journal directory, mutual TLS.
    #[test]
    fn the_packaged_config_parses_with_installed_paths() {
        let text = include_str!("../../packaging/edge/edge.toml");
        let config = EdgeConfig::parse(text, Path::new("/etc/seatrack/edge.toml")).unwrap();
        assert_eq!(config.source, "/dev/video0");
        assert!(
            config.mcu.starts_with("serial:/dev/ttyACM0"),
            "{}",
            config.mcu
        );
        let d = &config.detector;
        for model in [&d.sea_model, &d.real_model] {
            assert!(model.starts_with("/usr/share/seatrack/models"), "{model:?}");
            let name = model.file_name().unwrap().to_str().unwrap();
            assert!(
                Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("../models")
                    .join(name)
                    .exists(),
                "the package ships models/{name}"
            );
        }
        assert_eq!(
            config.journal.dir,
            PathBuf::from("/var/lib/seatrack/journal")
        );
        assert_eq!(
            config.zenoh.identity,
            Some(PathBuf::from("/etc/seatrack/identity"))
        );
    }

    #[test]
    fn the_documented_example_parses() {
        let config = EdgeConfig::parse(EXAMPLE, Path::new("docs/edge.example.toml")).unwrap();
        assert_eq!(config.robot_id.as_str(), "sphere-01");
        assert_eq!(config.source, "sim");
        assert_eq!(config.journal.caps().segment_bytes, 4 << 20);
        assert_eq!(config.stream.settings().jpeg_quality, 70);
        assert_eq!(
            config.zenoh.connect,
            [
                "tls/192.0.2.10:7447?prio=1-5",
                "tls/192.0.2.10:7447?prio=6-7"
            ]
        );
        assert_eq!(
            config.controller,
            ControllerSection::default(),
            "the example shows the default gains"
        );
        assert_eq!(
            config.safety.stop_after_no_contact(),
            Some(Duration::from_secs(120))
        );
        assert_eq!(config.model, None, "the example lets the source choose");
        let d = &config.detector;
        assert_eq!(d.sea_model, PathBuf::from(DEFAULT_MODEL));
        assert_eq!(d.real_model, PathBuf::from(DEFAULT_REAL_MODEL));
        assert_eq!(
            (
                d.confidence_threshold,
                d.iou_threshold,
                d.nms,
                d.max_detections
            ),
            (
                candidates::DEFAULT_LOW_CONFIDENCE,
                detect::DEFAULT_IOU_THRESHOLD,
                NmsMode::PerClass,
                detect::DEFAULT_MAX_DETECTIONS
            ),
            "the example shows the default filtering"
        );
        assert_eq!(d.other_classes, Some(OtherClasses::Keep));
        assert_eq!(d.letterbox, None);
        assert_eq!(d.class_map, None);
    }

    #[test]
    fn journal_caps_past_what_their_arithmetic_holds_are_refused() {
        let base = "robot_id = \"r1\"\nsource = \"sim\"\nmcu = \"sim\"\n[journal]\n";
        for (section, field) in [
            (
                "max_age_hours = 18446744073709551615",
                "journal.max_age_hours",
            ),
            ("max_age_hours = 878401", "journal.max_age_hours"),
            ("max_mib = 18446744073709551615", "journal.max_mib"),
        ] {
            let error = EdgeConfig::parse(&format!("{base}{section}\n"), Path::new("e.toml"))
                .unwrap_err()
                .to_string();
            assert!(
                error.contains(field) && error.contains("must be"),
                "{error}"
            );
        }
        let config = EdgeConfig::parse(
            &format!(
                "{base}max_age_hours = {MAX_JOURNAL_AGE_HOURS}\nmax_mib = {MAX_JOURNAL_MIB}\n"
            ),
            Path::new("e.toml"),
        )
        .unwrap();
        assert_eq!(config.journal.caps().max_bytes, 1 << 50);
    }

    #[test]
    fn the_model_follows_the_source_unless_configured() {
        let config = EdgeConfig::parse(
            "robot_id = \"r1\"\nsource = \"sim\"\nmcu = \"sim\"\n",
            Path::new("min.toml"),
        )
        .unwrap();
        let sea = default_model_path();
        let real = default_real_model_path();
        let cases = [
            ("sim", &sea, ModelReason::SyntheticSource),
            ("sim:fog", &sea, ModelReason::SyntheticSource),
            ("0", &real, ModelReason::RealSource("camera")),
            ("/dev/video2", &real, ModelReason::RealSource("camera")),
            (
                "depth:/dev/video4",
                &real,
                ModelReason::RealSource("depth camera"),
            ),
            ("harbour.mp4", &real, ModelReason::RealSource("video file")),
            (
                "rtsp://127.0.0.1/cam",
                &real,
                ModelReason::RealSource("url"),
            ),
            (
                "gst:videotestsrc ! appsink",
                &real,
                ModelReason::RealSource("gstreamer"),
            ),
            (
                "otb:/data/Human3",
                &real,
                ModelReason::RealSource("otb folder"),
            ),
        ];
        for (source, model, reason) in cases {
            let choice = config.detector_choice(&SourceSpec::parse(source));
            assert_eq!((&choice.model, choice.reason), (model, reason), "{source}");
            assert_eq!(choice.config, config.detector.detector_config());
        }
        assert!(real.ends_with(DEFAULT_REAL_MODEL) && sea.ends_with(DEFAULT_MODEL));
        assert!(
            ModelReason::SyntheticSource
                .to_string()
                .contains("synthetic sea")
                && ModelReason::RealSource("camera")
                    .to_string()
                    .contains("real camera source")
        );

        // `model` (or --model) wins for every source.
        let mut configured = config.clone();
        configured.model = Some(PathBuf::from("my.onnx"));
        for source in ["sim", "0", "clip.mp4"] {
            let choice = configured.detector_choice(&SourceSpec::parse(source));
            assert_eq!(
                (choice.model, choice.reason),
                (PathBuf::from("my.onnx"), ModelReason::Configured)
            );
        }
    }

    #[test]
    fn the_detector_section_overrides_the_sidecar() {
        let config = EdgeConfig::parse(
            "robot_id = \"r1\"\nsource = \"0\"\nmcu = \"sim\"\n[detector]\n\
             real_model = \"m/real.onnx\"\nconfidence_threshold = 0.1\nnms = \"all-classes\"\n\
             other_classes = \"drop\"\nletterbox = \"centre\"\n\
             class_map = { person = \"person\", surfboard = \"debris\" }\n",
            Path::new("d.toml"),
        )
        .unwrap();
        let choice = config.detector_choice(&SourceSpec::parse("0"));
        assert_eq!(choice.model, PathBuf::from("m/real.onnx"));
        let c = choice.config;
        assert_eq!(c.confidence_threshold, 0.1);
        assert_eq!(c.nms, NmsMode::AllClasses);
        assert_eq!(c.other_classes, Some(OtherClasses::Drop));
        assert_eq!(c.letterbox, Some(Placement::Centre));
        let map = c.class_map.expect("a class map");
        assert_eq!(map.get("surfboard").map(String::as_str), Some("debris"));
    }

    #[test]
    fn a_minimal_file_takes_the_defaults() {
        let config = EdgeConfig::parse(
            "robot_id = \"r1\"\nsource = \"sim\"\nmcu = \"sim\"\n",
            Path::new("min.toml"),
        )
        .unwrap();
        assert_eq!(config.journal, JournalSection::default());
        assert_eq!(config.stream, StreamSection::default());
        assert_eq!(config.commands.max_age_ms, DEFAULT_COMMAND_MAX_AGE_MS);
        assert_eq!(config.controller.control_config(), ControlConfig::default());
        assert_eq!(
            config.safety.stop_after_no_contact(),
            None,
            "the no-contact stop is off by default"
        );
    }

    #[test]
    fn bad_files_are_clear_errors() {
        let cases = [
            (
                "robot_id = \"r/1\"\nsource = \"sim\"\nmcu = \"sim\"\n",
                "only ASCII letters",
            ),
            (
                "robot_id = \"r1\"\nsource = \"sim\"\n",
                "missing field `mcu`",
            ),
            (
                "robot_id = \"r1\"\nsource = \"sim\"\nmcu = \"sim\"\ncamera = 1\n",
                "unknown field `camera`",
            ),
            (
                "robot_id = \"r1\"\nsource = \"sim\"\nmcu = \"sim\"\n[stream]\njpeg_quality = 0\n",
                "jpeg_quality = 0",
            ),
            (
                "robot_id = \"r1\"\nsource = \"sim\"\nmcu = \"sim\"\n[stream]\nscale = 2.0\n",
                "stream.scale = 2",
            ),
            (
                "robot_id = \"r1\"\nsource = \"sim\"\nmcu = \"sim\"\n[journal]\nmax_mib = 1\nsegment_mib = 4\n",
                "journal.max_mib",
            ),
            (
                "robot_id = \"r1\"\nsource = \"sim\"\nmcu = \"sim\"\n[detector]\nconfidence_threshold = 1.5\n",
                "detector.confidence_threshold = 1.5",
            ),
            (
                "robot_id = \"r1\"\nsource = \"sim\"\nmcu = \"sim\"\n[detector]\niou_threshold = 0\n",
                "detector.iou_threshold = 0",
            ),
            (
                "robot_id = \"r1\"\nsource = \"sim\"\nmcu = \"sim\"\n[detector]\nnms = \"none\"\n",
                "unknown variant `none`",
            ),
            (
                "robot_id = \"r1\"\nsource = \"sim\"\nmcu = \"sim\"\n[detector]\nmodel = \"x.onnx\"\n",
                "unknown field `model`",
            ),
        ];
        for (text, expected) in cases {
            let error = EdgeConfig::parse(text, Path::new("bad.toml"))
                .unwrap_err()
                .to_string();
            assert!(error.starts_with("bad.toml: "), "{error}");
            assert!(error.contains(expected), "expected {expected:?} in {error}");
        }
        let missing = EdgeConfig::load(Path::new("/nonexistent/edge.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            missing.starts_with("cannot read /nonexistent/edge.toml"),
            "{missing}"
        );
    }
}
