//! Frame sources behind one trait: cameras (index or `/dev/videoN`, V4L2), video
//! files, URLs and GStreamer pipelines (opened on a watchdog thread), OTB sequence
//! folders, a V4L2 depth device (Z16, raw), and the synthetic sea.
//!
//! This is the one module of `vision` that touches the outside world. A source that
//! cannot open is a clear [`SourceError`], never a hang (opening runs under a
//! timeout) and never a stream of black frames (an empty read is an error or the
//! end of the stream). A camera that disappears mid-run gives
//! [`SourceError::Disconnected`]; the caller decides whether to reopen.

pub mod otb;

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use opencv::core::{CV_8UC1, CV_8UC3, CV_8UC4, CV_16UC1, Mat};
use opencv::imgproc;
use opencv::prelude::*;
use opencv::videoio::{self, VideoCapture};

use super::frame::{Frame, FrameError};
use super::synthetic::scenarios::{self, Scenario};
use super::synthetic::{CameraPose, RenderError};
pub use otb::{OtbError, OtbSequence, OtbSource, export_scenario};

/// How long opening a capture may take before it is abandoned.
pub const DEFAULT_OPEN_TIMEOUT: Duration = Duration::from_secs(5);

/// Why a source could not open or read.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("{path}: no such file or device")]
    NotFound { path: PathBuf },
    #[error("cannot open {source_name}: {hint}")]
    CannotOpen {
        source_name: String,
        hint: &'static str,
    },
    #[error(
        "opening {source_name} did not finish within {timeout_ms} ms (a GStreamer element missing? see scripts/setup)"
    )]
    OpenTimeout {
        source_name: String,
        timeout_ms: u128,
    },
    #[error("{path}: not a readable video (no frame could be decoded)")]
    UnreadableVideo { path: PathBuf },
    #[error("{source_name} stopped delivering frames (unplugged?)")]
    Disconnected { source_name: String },
    #[error(
        "{source_name} delivered a {width}x{height} depth frame of {bytes} bytes, expected Z16 (2 bytes per pixel)"
    )]
    BadDepthFormat {
        source_name: String,
        width: i32,
        height: i32,
        bytes: usize,
    },
    #[error("unknown synthetic scenario {0:?}; known: {known}", known = scenarios::NAMES.join(", "))]
    UnknownScenario(String),
    #[error("end of stream")]
    EndOfStream,
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error(transparent)]
    Otb(#[from] OtbError),
    #[error(transparent)]
    Frame(#[from] FrameError),
    #[error(transparent)]
    Render(#[from] RenderError),
    #[error("opencv failed reading a frame: {0}")]
    OpenCv(#[from] opencv::Error),
}

/// Anything that yields frames.
pub trait FrameSource: Send + std::fmt::Debug {
    /// What the source is, for logs and errors.
    fn describe(&self) -> String;
    /// The next frame; `Ok(None)` at the end of a finite stream (file, folder).
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError>;
    /// The nominal time between frames of a recorded source (a file, a folder), which
    /// the edge paces it at as a camera would deliver it; `None` for a live source,
    /// which paces itself.
    fn frame_period(&self) -> Option<Duration> {
        None
    }
}

/// A source as the command line names it.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceSpec {
    /// A camera by index (V4L2).
    CameraIndex(i32),
    /// A V4L2 device node, `/dev/videoN`.
    Device(PathBuf),
    /// A V4L2 depth device delivering Z16, read raw (`depth:/dev/videoN`).
    DepthDevice(PathBuf),
    /// A video file.
    File(PathBuf),
    /// A network URL (`rtsp://`, `http://`, ...), through FFmpeg.
    Url(String),
    /// A GStreamer pipeline ending in `appsink` (`gst:...` or anything with `!`).
    Pipeline(String),
    /// An OTB sequence folder (`otb:DIR`, or a folder holding `groundtruth_rect.txt`).
    Otb(PathBuf),
    /// A synthetic scenario (`sim` for the first, `sim:NAME`).
    Synthetic(String),
}

impl SourceSpec {
    /// Reads a `--source` argument.
    pub fn parse(text: &str) -> SourceSpec {
        let t = text.trim();
        if t == "sim" {
            return SourceSpec::Synthetic(scenarios::NAMES[0].to_string());
        }
        if let Some(name) = t.strip_prefix("sim:") {
            return SourceSpec::Synthetic(name.to_string());
        }
        if let Some(dir) = t.strip_prefix("otb:") {
            return SourceSpec::Otb(PathBuf::from(dir));
        }
        if let Some(dev) = t.strip_prefix("depth:") {
            return SourceSpec::DepthDevice(PathBuf::from(dev));
        }
        if let Some(p) = t.strip_prefix("gst:") {
            return SourceSpec::Pipeline(p.to_string());
        }
        if t.contains('!') {
            return SourceSpec::Pipeline(t.to_string());
        }
        if let Ok(index) = t.parse::<i32>() {
            return SourceSpec::CameraIndex(index);
        }
        if t.contains("://") {
            return SourceSpec::Url(t.to_string());
        }
        if t.starts_with("/dev/video") {
            return SourceSpec::Device(PathBuf::from(t));
        }
        let path = PathBuf::from(t);
        if path.join("groundtruth_rect.txt").is_file() {
            return SourceSpec::Otb(path);
        }
        SourceSpec::File(path)
    }

    /// Opens the source, never blocking longer than `timeout`.
    pub fn open(&self, timeout: Duration) -> Result<Box<dyn FrameSource>, SourceError> {
        Ok(match self {
            SourceSpec::CameraIndex(i) => Box::new(CaptureSource::camera(*i, timeout)?),
            SourceSpec::Device(p) => Box::new(CaptureSource::device(p, timeout)?),
            SourceSpec::DepthDevice(p) => Box::new(DepthDevice::open(p, timeout)?),
            SourceSpec::File(p) => Box::new(CaptureSource::file(p, timeout)?),
            SourceSpec::Url(u) => Box::new(CaptureSource::url(u, timeout)?),
            SourceSpec::Pipeline(p) => Box::new(CaptureSource::pipeline(p, timeout)?),
            SourceSpec::Otb(d) => Box::new(OtbSource::open(d)?),
            SourceSpec::Synthetic(n) => Box::new(SyntheticSource::new(n)?),
        })
    }
}

/// Opens a `VideoCapture` on a watchdog thread: a GStreamer pipeline with a missing
/// plugin, or an unreachable URL, can block inside OpenCV forever. On timeout the
/// thread is abandoned (it holds nothing but the half-open capture).
fn open_with_watchdog(
    source_name: &str,
    timeout: Duration,
    open: impl FnOnce() -> opencv::Result<VideoCapture> + Send + 'static,
) -> Result<VideoCapture, SourceError> {
    let (tx, rx) = mpsc::channel();
    std::thread::Builder::new()
        .name("capture-open".into())
        .spawn(move || {
            let result = open().and_then(|cap| cap.is_opened().map(|ok| (cap, ok)));
            // The receiver may have given up already; nothing to do then.
            let _ = tx.send(result);
        })
        .map_err(|_| SourceError::CannotOpen {
            source_name: source_name.to_string(),
            hint: "no thread to open it on",
        })?;
    match rx.recv_timeout(timeout) {
        Ok(Ok((cap, true))) => Ok(cap),
        Ok(Ok((_, false))) => Err(SourceError::CannotOpen {
            source_name: source_name.to_string(),
            hint: "no OpenCV backend could open it",
        }),
        Ok(Err(e)) => Err(SourceError::OpenCv(e)),
        Err(_) => Err(SourceError::OpenTimeout {
            source_name: source_name.to_string(),
            timeout_ms: timeout.as_millis(),
        }),
    }
}

fn unix_now_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

/// Converts whatever a capture delivered into 8-bit BGR.
fn to_bgr(mat: Mat) -> Result<Mat, SourceError> {
    let code = match mat.typ() {
        t if t == CV_8UC3 => return Ok(mat),
        t if t == CV_8UC1 => imgproc::COLOR_GRAY2BGR,
        t if t == CV_8UC4 => imgproc::COLOR_BGRA2BGR,
        found => return Err(FrameError::ColorType { found }.into()),
    };
    let mut out = Mat::default();
    imgproc::cvt_color(&mat, &mut out, code, 0)?;
    Ok(out)
}

/// Whether frames carry wall-clock or stream timestamps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Clock {
    /// Live sources: unix time at capture.
    Wall,
    /// Files: the stream position.
    Stream,
}

/// A camera, video file, URL or GStreamer pipeline read through `cv::VideoCapture`.
pub struct CaptureSource {
    name: String,
    cap: VideoCapture,
    clock: Clock,
    next_seq: u64,
    /// A frame read while opening (to prove the source really delivers).
    pending: Option<Mat>,
    live: bool,
}

impl std::fmt::Debug for CaptureSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CaptureSource")
            .field("name", &self.name)
            .field("next_seq", &self.next_seq)
            .finish()
    }
}

impl CaptureSource {
    fn finish(
        name: String,
        mut cap: VideoCapture,
        clock: Clock,
        live: bool,
    ) -> Result<Self, SourceError> {
        let mut first = Mat::default();
        let got = cap.read(&mut first)?;
        if !got || first.empty() {
            return Err(match clock {
                Clock::Stream => SourceError::UnreadableVideo {
                    path: PathBuf::from(&name),
                },
                Clock::Wall => SourceError::CannotOpen {
                    source_name: name,
                    hint: "it opened but delivered no frame",
                },
            });
        }
        Ok(Self {
            name,
            cap,
            clock,
            next_seq: 0,
            pending: Some(first),
            live,
        })
    }

    /// A camera by V4L2 index.
    pub fn camera(index: i32, timeout: Duration) -> Result<Self, SourceError> {
        let name = format!("camera {index}");
        let cap = open_with_watchdog(&name, timeout, move || {
            VideoCapture::new(index, videoio::CAP_V4L2)
        })?;
        Self::finish(name, cap, Clock::Wall, true)
    }

    /// A V4L2 device node such as `/dev/video0`.
    pub fn device(path: &Path, timeout: Duration) -> Result<Self, SourceError> {
        if !path.exists() {
            return Err(SourceError::NotFound {
                path: path.to_path_buf(),
            });
        }
        let name = path.display().to_string();
        let p = name.clone();
        let cap = open_with_watchdog(&name, timeout, move || {
            VideoCapture::from_file(&p, videoio::CAP_V4L2)
        })?;
        Self::finish(name, cap, Clock::Wall, true)
    }

    /// A video file (any container FFmpeg decodes).
    pub fn file(path: &Path, timeout: Duration) -> Result<Self, SourceError> {
        if !path.is_file() {
            return Err(SourceError::NotFound {
                path: path.to_path_buf(),
            });
        }
        let name = path.display().to_string();
        let p = name.clone();
        let cap = open_with_watchdog(&name, timeout, move || {
            VideoCapture::from_file(&p, videoio::CAP_ANY)
        })
        .map_err(|e| match e {
            SourceError::CannotOpen { .. } => SourceError::UnreadableVideo {
                path: path.to_path_buf(),
            },
            other => other,
        })?;
        Self::finish(name, cap, Clock::Stream, false)
    }

    /// A network stream (`rtsp://`, `http://`, `udp://`, ...).
    pub fn url(url: &str, timeout: Duration) -> Result<Self, SourceError> {
        let name = url.to_string();
        let u = name.clone();
        let cap = open_with_watchdog(&name, timeout, move || {
            VideoCapture::from_file(&u, videoio::CAP_FFMPEG)
        })?;
        Self::finish(name, cap, Clock::Wall, true)
    }

    /// A GStreamer pipeline ending in `appsink`.
    pub fn pipeline(pipeline: &str, timeout: Duration) -> Result<Self, SourceError> {
        let name = format!("GStreamer pipeline {pipeline:?}");
        let p = pipeline.to_string();
        let cap = open_with_watchdog(&name, timeout, move || {
            VideoCapture::from_file(&p, videoio::CAP_GSTREAMER)
        })?;
        Self::finish(name, cap, Clock::Wall, true)
    }
}

impl FrameSource for CaptureSource {
    fn describe(&self) -> String {
        self.name.clone()
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        let mat = match self.pending.take() {
            Some(m) => m,
            None => {
                let mut m = Mat::default();
                let got = self.cap.read(&mut m)?;
                if !got || m.empty() {
                    if self.live {
                        return Err(SourceError::Disconnected {
                            source_name: self.name.clone(),
                        });
                    }
                    return Ok(None);
                }
                m
            }
        };
        let captured_at_us = match self.clock {
            Clock::Wall => unix_now_us(),
            Clock::Stream => (self.cap.get(videoio::CAP_PROP_POS_MSEC)?.max(0.0) * 1000.0) as u64,
        };
        let frame = Frame::new(to_bgr(mat)?, None, self.next_seq, captured_at_us)?;
        self.next_seq += 1;
        Ok(Some(frame))
    }

    fn frame_period(&self) -> Option<Duration> {
        if self.live {
            return None;
        }
        // A file that declares no rate plays at 30 fps.
        let fps = self
            .cap
            .get(videoio::CAP_PROP_FPS)
            .ok()
            .filter(|fps| fps.is_finite() && (1.0..=240.0).contains(fps))
            .unwrap_or(30.0);
        Some(Duration::from_secs_f64(1.0 / fps))
    }
}

/// A V4L2 depth device (RGB-D cameras expose depth over UVC as `Z16`), read raw:
/// Debian's OpenCV has no OpenNI2/RealSense backend. Frames carry the depth image
/// (`CV_16UC1`, millimetres) and, as colour, its false-colour rendering.
pub struct DepthDevice {
    name: String,
    cap: VideoCapture,
    width: i32,
    height: i32,
    next_seq: u64,
}

impl std::fmt::Debug for DepthDevice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DepthDevice")
            .field("name", &self.name)
            .finish()
    }
}

impl DepthDevice {
    pub fn open(path: &Path, timeout: Duration) -> Result<Self, SourceError> {
        if !path.exists() {
            return Err(SourceError::NotFound {
                path: path.to_path_buf(),
            });
        }
        let name = path.display().to_string();
        let p = name.clone();
        let cap = open_with_watchdog(&name, timeout, move || {
            let mut cap = VideoCapture::from_file(&p, videoio::CAP_V4L2)?;
            cap.set(
                videoio::CAP_PROP_FOURCC,
                f64::from(videoio::VideoWriter::fourcc('Z', '1', '6', ' ')?),
            )?;
            cap.set(videoio::CAP_PROP_CONVERT_RGB, 0.0)?;
            Ok(cap)
        })?;
        let width = cap.get(videoio::CAP_PROP_FRAME_WIDTH)? as i32;
        let height = cap.get(videoio::CAP_PROP_FRAME_HEIGHT)? as i32;
        Ok(Self {
            name,
            cap,
            width,
            height,
            next_seq: 0,
        })
    }

    /// Reads one raw Z16 frame as `CV_16UC1` millimetres.
    pub fn read_depth(&mut self) -> Result<Mat, SourceError> {
        let mut raw = Mat::default();
        if !self.cap.read(&mut raw)? || raw.empty() {
            return Err(SourceError::Disconnected {
                source_name: self.name.clone(),
            });
        }
        let bytes = raw.data_bytes()?;
        let expected = (self.width.max(0) as usize) * (self.height.max(0) as usize) * 2;
        if raw.typ() == CV_16UC1 && raw.cols() == self.width && raw.rows() == self.height {
            return Ok(raw);
        }
        if bytes.len() != expected || expected == 0 {
            return Err(SourceError::BadDepthFormat {
                source_name: self.name.clone(),
                width: self.width,
                height: self.height,
                bytes: bytes.len(),
            });
        }
        let mut depth =
            Mat::new_rows_cols_with_default(self.height, self.width, CV_16UC1, 0.0.into())?;
        let out = depth.data_bytes_mut()?;
        out.copy_from_slice(bytes);
        Ok(depth)
    }
}

impl FrameSource for DepthDevice {
    fn describe(&self) -> String {
        format!("depth device {}", self.name)
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        let depth = self.read_depth()?;
        let mut scaled = Mat::default();
        depth.convert_to(&mut scaled, CV_8UC1, 255.0 / 10_000.0, 0.0)?;
        let mut color = Mat::default();
        imgproc::apply_color_map(&scaled, &mut color, imgproc::COLORMAP_JET)?;
        let frame = Frame::new(color, Some(depth), self.next_seq, unix_now_us())?;
        self.next_seq += 1;
        Ok(Some(frame))
    }
}

/// The synthetic sea as a live source: renders a scenario frame by frame, looping,
/// from the scenario's own camera path or from a pose the caller sets each frame (a
/// simulated robot turning).
#[derive(Debug)]
pub struct SyntheticSource {
    pub scenario: Scenario,
    next: u32,
    pose: Option<CameraPose>,
}

impl SyntheticSource {
    pub fn new(name: &str) -> Result<Self, SourceError> {
        let scenario = scenarios::by_name(name)
            .ok_or_else(|| SourceError::UnknownScenario(name.to_string()))?;
        Ok(Self {
            scenario,
            next: 0,
            pose: None,
        })
    }

    /// Renders the following frames from `pose` instead of the scenario's path.
    pub fn set_pose(&mut self, pose: CameraPose) {
        self.pose = Some(pose);
    }
}

impl FrameSource for SyntheticSource {
    fn describe(&self) -> String {
        format!("synthetic scenario {}", self.scenario.name)
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        let index = self.next;
        let scene_frame = index % self.scenario.frames.max(1);
        let pose = self.pose.unwrap_or_else(|| self.scenario.pose(scene_frame));
        let (mut frame, _) = super::synthetic::render(&self.scenario.scene, &pose, scene_frame)?;
        frame.frame_seq = u64::from(index);
        frame.captured_at_us =
            u64::from(index) * 1_000_000 / self.scenario.scene.camera.fps.max(1.0) as u64;
        self.next += 1;
        Ok(Some(frame))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_from_the_command_line() {
        assert_eq!(SourceSpec::parse("0"), SourceSpec::CameraIndex(0));
        assert_eq!(
            SourceSpec::parse("/dev/video2"),
            SourceSpec::Device("/dev/video2".into())
        );
        assert_eq!(
            SourceSpec::parse("depth:/dev/video4"),
            SourceSpec::DepthDevice("/dev/video4".into())
        );
        assert_eq!(
            SourceSpec::parse("rtsp://cam/1"),
            SourceSpec::Url("rtsp://cam/1".into())
        );
        assert_eq!(
            SourceSpec::parse("videotestsrc ! appsink"),
            SourceSpec::Pipeline("videotestsrc ! appsink".into())
        );
        assert_eq!(
            SourceSpec::parse("sim"),
            SourceSpec::Synthetic("fast_motion".into())
        );
        assert_eq!(
            SourceSpec::parse("sim:fog"),
            SourceSpec::Synthetic("fog".into())
        );
        assert_eq!(
            SourceSpec::parse("otb:/data/Boat"),
            SourceSpec::Otb("/data/Boat".into())
        );
        assert_eq!(
            SourceSpec::parse("clip.mp4"),
            SourceSpec::File("clip.mp4".into())
        );
    }

    #[test]
    fn a_written_video_reads_back_and_garbage_is_refused() {
        let dir = std::env::temp_dir().join(format!("seatrack-video-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("clip.avi");
        let mut source = SyntheticSource::new("fog").unwrap();
        let fourcc = videoio::VideoWriter::fourcc('M', 'J', 'P', 'G').unwrap();
        let mut writer =
            videoio::VideoWriter::new_def(&path, fourcc, 30.0, opencv::core::Size::new(640, 480))
                .unwrap();
        assert!(writer.is_opened().unwrap());
        for _ in 0..5 {
            let f = source.next_frame().unwrap().unwrap();
            writer.write(&f.color).unwrap();
        }
        writer.release().unwrap();
        let mut video = SourceSpec::File(path.clone())
            .open(DEFAULT_OPEN_TIMEOUT)
            .unwrap();
        let mut count = 0;
        while let Some(frame) = video.next_frame().unwrap() {
            assert_eq!(
                (frame.width(), frame.height(), frame.frame_seq),
                (640, 480, count)
            );
            count += 1;
        }
        assert_eq!(count, 5);

        let garbage = dir.join("garbage.mp4");
        std::fs::write(&garbage, b"this is not a video at all, just some bytes").unwrap();
        let err = SourceSpec::File(garbage)
            .open(DEFAULT_OPEN_TIMEOUT)
            .unwrap_err();
        assert!(matches!(err, SourceError::UnreadableVideo { .. }), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn synthetic_source_renders_and_obeys_a_pose() {
        let mut s = SyntheticSource::new("leave_and_return").unwrap();
        let a = s.next_frame().unwrap().unwrap();
        assert_eq!((a.width(), a.height(), a.frame_seq), (640, 480, 0));
        assert!(a.depth.is_some());
        s.set_pose(CameraPose {
            yaw_deg: 30.0,
            ..CameraPose::default()
        });
        let b = s.next_frame().unwrap().unwrap();
        assert_eq!(b.frame_seq, 1);
        assert!(matches!(
            SyntheticSource::new("nope"),
            Err(SourceError::UnknownScenario(_))
        ));
    }
}
