//! Single-target trackers behind one trait: frames in, estimates out, no I/O.
//!
//! - [`camshift::PlainCamShift`] (`camshift`): the paper's baseline, a hue histogram,
//!   back-projection over the whole frame and `cv::CamShift` from the last window;
//! - [`camshift_kalman::CamShiftKalman`] (`camshift-kalman`): ours, CamShift seeded by a
//!   Kalman prediction with a background-weighted hue-saturation model, bounded
//!   growth, occlusion detection, coasting, re-acquisition and loss (see
//!   `docs/tracking.md`);
//! - [`reference::OpenCvTracker`] (`kcf`, `csrt`): OpenCV contrib's KCF and CSRT,
//!   the references we compare against.
//!
//! A tracker's state is a [`TrackerState`]: `Locked` while the target is measured,
//! `Coasting` while it is predicted only, `Lost` once the tracker has given up; it
//! becomes the wire's `TrackState` only when a message is built.

pub mod camera_motion;
pub mod camshift;
pub mod camshift_kalman;
pub mod correlation;
pub mod histogram;
pub mod reference;

use std::fmt;
use std::str::FromStr;

use seatrack_common::wire::TrackState;

use super::frame::Frame;
use super::geometry::BBox;

/// Where a single-target tracker is with its target.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrackerState {
    /// Measured this frame.
    Locked,
    /// Not measured this frame (occluded or missed); the box is the prediction.
    Coasting,
    /// Given up; no box.
    Lost,
}

impl From<TrackerState> for TrackState {
    fn from(state: TrackerState) -> TrackState {
        match state {
            TrackerState::Locked => TrackState::Locked,
            TrackerState::Coasting => TrackState::Coasting,
            TrackerState::Lost => TrackState::Lost,
        }
    }
}

/// What a tracker says about one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Where the target is (measured when `Locked`, predicted when `Coasting`);
    /// `None` when the tracker has no estimate (`Lost`).
    pub bbox_in_image: Option<BBox>,
    pub state: TrackerState,
    /// 0..1: how much the tracker trusts this estimate.
    pub confidence: f32,
}

impl Estimate {
    pub fn lost() -> Self {
        Self {
            bbox_in_image: None,
            state: TrackerState::Lost,
            confidence: 0.0,
        }
    }
}

/// Why a tracker refused a call.
#[derive(Debug, thiserror::Error)]
pub enum TrackError {
    #[error("tracker used before init")]
    NotInitialised,
    #[error("initial box {bbox:?} is empty or outside the {width}x{height} image")]
    BadBox { bbox: BBox, width: i32, height: i32 },
    #[error("frame is {width}x{height}, the tracker was initialised on {init_width}x{init_height}")]
    FrameSize {
        width: i32,
        height: i32,
        init_width: i32,
        init_height: i32,
    },
    #[error("initial box holds no usable colour (all pixels too dark or too grey)")]
    NoColour,
    #[error("opencv failed in the tracker: {0}")]
    OpenCv(#[from] opencv::Error),
    /// The detector of a tracker built on one (`seatrack eval --trackers lock`).
    #[error("the detector failed: {0}")]
    Detector(Box<crate::vision::detect::DetectError>),
}

/// A single-target tracker.
pub trait Tracker {
    /// The tracker's name as the eval CLI spells it.
    fn name(&self) -> &'static str;
    /// Starts tracking the target inside `bbox` (image pixels) of `frame`.
    fn init(&mut self, frame: &Frame, bbox: BBox) -> Result<(), TrackError>;
    /// Follows the target into the next frame.
    fn update(&mut self, frame: &Frame) -> Result<Estimate, TrackError>;
}

/// The trackers seatrack ships, by CLI name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TrackerKind {
    CamShift,
    CamShiftKalman,
    Kcf,
    Csrt,
}

impl TrackerKind {
    pub const ALL: [TrackerKind; 4] = [
        TrackerKind::CamShift,
        TrackerKind::CamShiftKalman,
        TrackerKind::Kcf,
        TrackerKind::Csrt,
    ];

    /// The tracker's name as the eval CLI spells it (and every tracker's
    /// [`Tracker::name`]): the one place it is spelled.
    pub fn name(self) -> &'static str {
        match self {
            TrackerKind::CamShift => "camshift",
            TrackerKind::CamShiftKalman => "camshift-kalman",
            TrackerKind::Kcf => "kcf",
            TrackerKind::Csrt => "csrt",
        }
    }

    /// A fresh tracker of this kind with default parameters.
    pub fn create(self) -> Result<Box<dyn Tracker + Send>, TrackError> {
        Ok(match self {
            TrackerKind::CamShift => Box::new(camshift::PlainCamShift::new()),
            TrackerKind::CamShiftKalman => {
                Box::new(camshift_kalman::CamShiftKalman::new(Default::default()))
            }
            TrackerKind::Kcf => Box::new(reference::OpenCvTracker::kcf()?),
            TrackerKind::Csrt => Box::new(reference::OpenCvTracker::csrt()?),
        })
    }
}

impl fmt::Display for TrackerKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown tracker name.
#[derive(Debug, thiserror::Error)]
#[error("unknown tracker {name:?}; known: {known}", name = .0, known = TrackerKind::ALL.map(TrackerKind::name).join(", "))]
pub struct UnknownTracker(pub String);

impl FromStr for TrackerKind {
    type Err = UnknownTracker;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        TrackerKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| UnknownTracker(s.to_string()))
    }
}

/// Checks an initial box against the frame and returns it as an integer rectangle.
pub(crate) fn init_rect(frame: &Frame, bbox: BBox) -> Result<opencv::core::Rect, TrackError> {
    let bad = || TrackError::BadBox {
        bbox,
        width: frame.width(),
        height: frame.height(),
    };
    let rect = bbox
        .to_rect_clipped(frame.width(), frame.height())
        .ok_or_else(bad)?;
    if rect.width < 2 || rect.height < 2 {
        return Err(bad());
    }
    Ok(rect)
}

#[cfg(test)]
mod tests;
