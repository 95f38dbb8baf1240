//! Runs trackers over sequences in lockstep: each frame is loaded (or rendered) once
//! and handed to every tracker, whose `update` alone is timed.

use std::time::Instant;

use super::lock::{LockSettings, LockTracker};
use super::metrics::TrackRecord;
use crate::vision::frame::Frame;
use crate::vision::geometry::BBox;
use crate::vision::source::{OtbSequence, SourceError};
use crate::vision::synthetic::RenderError;
use crate::vision::synthetic::scenarios::{Scenario, TARGET_INDEX};
use crate::vision::tracking::camshift_kalman::{self, CamShiftKalman};
use crate::vision::tracking::{TrackError, Tracker, TrackerKind};

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("sequence {sequence}: {source}")]
    Source {
        sequence: String,
        source: SourceError,
    },
    #[error("sequence {sequence}: {source}")]
    Render {
        sequence: String,
        source: RenderError,
    },
    #[error(
        "sequence {sequence}: the target is not visible in frame 0, nothing to initialise from"
    )]
    NoInitialBox { sequence: String },
    #[error("creating tracker {tracker}: {source}")]
    Tracker { tracker: String, source: TrackError },
}

/// A sequence with ground truth: a synthetic scenario or an OTB folder.
#[derive(Debug, Clone)]
pub enum EvalSequence {
    Synthetic(Scenario),
    Otb(OtbSequence),
}

impl EvalSequence {
    pub fn name(&self) -> String {
        match self {
            EvalSequence::Synthetic(s) => s.name.to_string(),
            EvalSequence::Otb(o) => o.name.clone(),
        }
    }

    pub fn len(&self) -> u32 {
        match self {
            EvalSequence::Synthetic(s) => s.frames,
            EvalSequence::Otb(o) => o.len() as u32,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The sequence cut to its first `frames` frames.
    pub fn truncated(self, frames: u32) -> Self {
        match self {
            EvalSequence::Synthetic(s) => EvalSequence::Synthetic(s.truncated(frames)),
            EvalSequence::Otb(mut o) => {
                o.truncate(frames as usize);
                EvalSequence::Otb(o)
            }
        }
    }

    /// Frame `index` and the target's box, `None` where it is not visible.
    pub fn load(&self, index: u32) -> Result<(Frame, Option<BBox>), EvalError> {
        match self {
            EvalSequence::Synthetic(s) => {
                let (frame, truths) = s.render(index).map_err(|source| EvalError::Render {
                    sequence: self.name(),
                    source,
                })?;
                let t = &truths[TARGET_INDEX];
                Ok((frame, if t.visible { t.bbox_in_image } else { None }))
            }
            EvalSequence::Otb(o) => {
                let frame = o
                    .frame(index as usize)
                    .map_err(|source| EvalError::Source {
                        sequence: self.name(),
                        source,
                    })?;
                Ok((frame, o.truth.get(index as usize).copied().flatten()))
            }
        }
    }
}

/// Makes a fresh tracker for a sequence (the lock chooses its detector by the kind of
/// sequence; the single-target trackers ignore it).
type Factory = Box<dyn Fn(&EvalSequence) -> Result<Box<dyn Tracker + Send>, TrackError>>;

/// A tracker to evaluate: its label in the tables and how to make a fresh one.
pub struct TrackerSpec {
    pub label: String,
    pub make: Factory,
}

impl std::fmt::Debug for TrackerSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrackerSpec")
            .field("label", &self.label)
            .finish()
    }
}

impl TrackerSpec {
    /// One of the shipped trackers.
    pub fn of(kind: TrackerKind) -> Self {
        Self {
            label: kind.name().to_string(),
            make: Box::new(move |_| kind.create()),
        }
    }

    /// The robot's whole lock, labelled `label` (`lock`, or `lock@N` at one of several
    /// detector rates), its detector chosen per sequence.
    pub fn lock(label: String, choose: impl Fn(&EvalSequence) -> LockSettings + 'static) -> Self {
        Self {
            label,
            make: Box::new(move |seq| {
                Ok(Box::new(LockTracker::open(&choose(seq))?) as Box<dyn Tracker + Send>)
            }),
        }
    }

    /// `camshift-kalman` with a custom configuration (the ablation's variants).
    pub fn camshift_kalman(label: &str, config: camshift_kalman::Config) -> Self {
        Self {
            label: label.to_string(),
            make: Box::new(move |_| {
                Ok(Box::new(CamShiftKalman::new(config)) as Box<dyn Tracker + Send>)
            }),
        }
    }
}

/// The records of every tracker on one sequence, in tracker order.
#[derive(Debug, Clone)]
pub struct SequenceResult {
    pub name: String,
    pub records: Vec<TrackRecord>,
}

/// Everything an evaluation measured.
#[derive(Debug, Clone)]
pub struct EvalResult {
    pub trackers: Vec<String>,
    pub sequences: Vec<SequenceResult>,
}

/// Runs every tracker over every sequence. `on_frame` is called once per frame
/// (for a progress bar) with the sequence's name.
pub fn evaluate(
    sequences: &[EvalSequence],
    trackers: &[TrackerSpec],
    mut on_frame: impl FnMut(&str),
) -> Result<EvalResult, EvalError> {
    let mut results = Vec::new();
    for seq in sequences {
        let name = seq.name();
        let (first, truth) = seq.load(0)?;
        let init_box = truth.ok_or_else(|| EvalError::NoInitialBox {
            sequence: name.clone(),
        })?;
        let mut running: Vec<Option<Box<dyn Tracker + Send>>> = Vec::new();
        for spec in trackers {
            let mut t = (spec.make)(seq).map_err(|source| EvalError::Tracker {
                tracker: spec.label.clone(),
                source,
            })?;
            match t.init(&first, init_box) {
                Ok(()) => running.push(Some(t)),
                Err(error) => {
                    // The tracker cannot start here: every frame is a miss for it.
                    tracing::warn!(tracker = %spec.label, sequence = %name, %error, "tracker failed to initialise");
                    running.push(None);
                }
            }
        }
        let mut records = vec![TrackRecord::default(); trackers.len()];
        for (record, t) in records.iter_mut().zip(&running) {
            record.add_initial(t.is_some().then_some(init_box), truth);
        }
        on_frame(&name);
        for index in 1..seq.len() {
            let (frame, truth) = seq.load(index)?;
            // Rotate who goes first: the first tracker to touch a fresh frame pays
            // for bringing it into the cache.
            let n = running.len();
            for j in 0..n {
                let k = (j + index as usize) % n;
                let Some(t) = &mut running[k] else {
                    records[k].add(None, truth, 0.0);
                    continue;
                };
                let start = Instant::now();
                let result = t.update(&frame);
                let ms = start.elapsed().as_secs_f64() * 1e3;
                let estimate = match result {
                    Ok(e) => e.bbox_in_image,
                    Err(error) => {
                        tracing::warn!(tracker = %trackers[k].label, sequence = %name, frame_seq = index, %error, "update failed");
                        None
                    }
                };
                records[k].add(estimate, truth, ms);
            }
            on_frame(&name);
        }
        results.push(SequenceResult { name, records });
    }
    Ok(EvalResult {
        trackers: trackers.iter().map(|t| t.label.clone()).collect(),
        sequences: results,
    })
}
