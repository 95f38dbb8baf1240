//! `seatrack eval detector --otb DIR...`: the detector on real footage. For each OTB
//! sequence whose labelled target is something the model has a class for, on every
//! Nth frame: is the labelled target found, a detection overlapping its box with
//! IoU >= 0.5? Counted twice: by a detection of the sequence's class(es), and by a
//! detection of any class (class-agnostic). Reported per sequence and pooled over
//! all sampled frames, at the operating threshold and over a sweep of thresholds,
//! with the detector's CPU time per frame on the calling thread (ONNX Runtime on
//! one intra-op thread runs on it).
//!
//! The class of each sequence's target comes from `--class NAME` (every sequence) or
//! a targets file (`models/otb-targets.toml` by default: sequence folder name ->
//! `classes = [...]`, or `skip = "why"` for a target no class means, such as a face).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::eval::{EvalError, MATCH_IOU, thread_cpu_ns};
use super::{DetectError, Detection, Detector, DetectorConfig};
use crate::vision::geometry::BBox;
use crate::vision::source::{OtbError, OtbSequence, SourceError};

/// Default sampling: every 10th frame (frames 1, 11, 21, ... of each sequence).
pub const DEFAULT_EVERY: usize = 10;
/// The repository's targets file for the OTB sequences in `../shared/otb`.
pub const DEFAULT_TARGETS: &str = "models/otb-targets.toml";
/// Thresholds the recall is also reported at.
pub const SWEEP: [f32; 8] = [0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5];
/// A looser overlap, reported beside the IoU >= 0.5 recall to tell a missed target
/// from a found one whose box is drawn differently from the label.
pub const LOOSE_IOU: f32 = 0.3;
/// Detections kept per frame (a sweep down to 0.05 keeps more than the edge does).
const EVAL_MAX_DETECTIONS: usize = 300;

/// Why the real-footage evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum OtbEvalError {
    #[error(transparent)]
    Detect(#[from] DetectError),
    #[error(transparent)]
    Otb(#[from] OtbError),
    #[error(transparent)]
    Source(#[from] SourceError),
    #[error("targets file {path} could not be read: {source}")]
    TargetsUnreadable {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("targets file {path}: {source}")]
    TargetsParse {
        path: PathBuf,
        source: Box<toml::de::Error>,
    },
    #[error(
        "targets file {path}: {sequence}: give either classes = [...] (not empty) or skip = \"why\""
    )]
    TargetsEntry { path: PathBuf, sequence: String },
    #[error(
        "sequence {sequence} is not in the targets file {path}; add it there or give --class NAME"
    )]
    NoTarget { sequence: String, path: PathBuf },
    #[error(
        "class {class:?} of sequence {sequence} is not one the detector reports; it reports {known}"
    )]
    UnknownClass {
        sequence: String,
        class: String,
        known: String,
    },
    #[error("--every must be at least 1")]
    Every,
    #[error("none of the sequences has a target to score (all skipped)")]
    NothingToScore,
}

impl From<OtbEvalError> for EvalError {
    fn from(e: OtbEvalError) -> EvalError {
        EvalError::Real(Box::new(e))
    }
}

/// What a sequence's labelled target is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// Found by a detection of one of these (reported) classes.
    Classes(Vec<String>),
    /// Not scored, and why.
    Skip(String),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetEntry {
    #[serde(default)]
    classes: Vec<String>,
    skip: Option<String>,
    /// Free text: how the target was labelled.
    #[allow(dead_code)]
    note: Option<String>,
}

/// Parses a targets file: `[NAME]` tables of `classes = [...]` or `skip = "why"`.
pub fn parse_targets(text: &str, path: &Path) -> Result<BTreeMap<String, Target>, OtbEvalError> {
    let entries: BTreeMap<String, TargetEntry> =
        toml::from_str(text).map_err(|source| OtbEvalError::TargetsParse {
            path: path.to_path_buf(),
            source: Box::new(source),
        })?;
    entries
        .into_iter()
        .map(|(sequence, e)| {
            let target = match (e.classes.is_empty(), e.skip) {
                (false, None) => Target::Classes(e.classes),
                (true, Some(why)) => Target::Skip(why),
                _ => {
                    return Err(OtbEvalError::TargetsEntry {
                        path: path.to_path_buf(),
                        sequence,
                    });
                }
            };
            Ok((sequence, target))
        })
        .collect()
}

/// One sequence's counts.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceScore {
    pub name: String,
    pub classes: Vec<String>,
    /// Sampled frames with a labelled box.
    pub frames: usize,
    /// At the operating threshold: found by a detection of the target's class(es).
    pub found: usize,
    /// At the operating threshold: found by a detection of any class.
    pub found_any_class: usize,
    /// At the operating threshold, any class, IoU >= [`LOOSE_IOU`].
    pub found_loose: usize,
    /// Per [`SWEEP`] threshold: (found, found by any class).
    pub sweep: Vec<(usize, usize)>,
}

/// The evaluation's result.
#[derive(Debug, Clone, PartialEq)]
pub struct RealReport {
    pub sequences: Vec<SequenceScore>,
    /// Sequences not scored, and why.
    pub skipped: Vec<(String, String)>,
    pub confidence: f32,
    pub every: usize,
    /// CPU time of `detect` on the calling thread per frame, ms: median and 90th percentile.
    pub cpu_ms_median: Option<f64>,
    pub cpu_ms_p90: Option<f64>,
    /// Wall clock per `detect` (pre + inference + post), ms, median.
    pub wall_ms_median: f64,
    pub model: PathBuf,
    pub input: (u32, u32),
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 { 0.0 } else { a as f64 / b as f64 }
}

impl RealReport {
    pub fn frames(&self) -> usize {
        self.sequences.iter().map(|s| s.frames).sum()
    }

    /// Pooled recall over every sampled frame: (by class, by any class, loose).
    pub fn pooled(&self) -> (f64, f64, f64) {
        let sum = |f: fn(&SequenceScore) -> usize| self.sequences.iter().map(f).sum::<usize>();
        let n = self.frames();
        (
            ratio(sum(|s| s.found), n),
            ratio(sum(|s| s.found_any_class), n),
            ratio(sum(|s| s.found_loose), n),
        )
    }

    pub fn to_json(&self) -> serde_json::Value {
        let r4 = |v: f64| (v * 10_000.0).round() / 10_000.0;
        let n = self.frames();
        let sweep: Vec<serde_json::Value> = SWEEP
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let found: usize = self.sequences.iter().map(|s| s.sweep[i].0).sum();
                let any: usize = self.sequences.iter().map(|s| s.sweep[i].1).sum();
                serde_json::json!({"threshold": t, "recall": r4(ratio(found, n)),
                    "recall_any_class": r4(ratio(any, n))})
            })
            .collect();
        let sequences: Vec<serde_json::Value> = self
            .sequences
            .iter()
            .map(|s| {
                serde_json::json!({
                    "name": s.name, "classes": s.classes, "frames": s.frames,
                    "found": s.found, "found_any_class": s.found_any_class,
                    "found_iou_0_3": s.found_loose,
                    "recall": r4(ratio(s.found, s.frames)),
                    "recall_any_class": r4(ratio(s.found_any_class, s.frames)),
                })
            })
            .collect();
        let (pooled, pooled_any, pooled_loose) = self.pooled();
        serde_json::json!({
            "model": self.model.display().to_string(),
            "input": [self.input.0, self.input.1],
            "confidence_threshold": self.confidence,
            "every": self.every,
            "match_iou": MATCH_IOU,
            "frames": n,
            "recall": r4(pooled),
            "recall_any_class": r4(pooled_any),
            "recall_any_class_iou_0_3": r4(pooled_loose),
            "sweep": sweep,
            "sequences": sequences,
            "skipped": self.skipped.iter().map(|(n, why)| serde_json::json!({"name": n, "why": why})).collect::<Vec<_>>(),
            "cpu_ms_per_frame_median": self.cpu_ms_median.map(r4),
            "cpu_ms_per_frame_p90": self.cpu_ms_p90.map(r4),
            "wall_ms_per_frame_median": r4(self.wall_ms_median),
            "intra_op_threads": 1,
        })
    }
}

/// Best IoU with `truth` among `detections` at or above `threshold`, over the
/// detections whose class passes `wanted`.
pub fn best_iou(
    detections: &[Detection],
    truth: &BBox,
    threshold: f32,
    wanted: impl Fn(usize) -> bool,
) -> f32 {
    detections
        .iter()
        .filter(|d| d.confidence >= threshold && wanted(d.class_id))
        .map(|d| d.bbox_in_image.iou(truth))
        .fold(0.0, f32::max)
}

fn percentile(values: &mut [f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    let rank = ((values.len() - 1) as f64 * q).round() as usize;
    values[rank]
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct RealEvalPlan {
    pub model: PathBuf,
    pub config: DetectorConfig,
    pub sequences: Vec<PathBuf>,
    /// `Some`: every sequence's target is of this class.
    pub class: Option<String>,
    pub targets_file: PathBuf,
    pub every: usize,
    pub confidence: f32,
}

/// Runs the evaluation; `progress(done, total)` after every sampled frame.
pub fn evaluate_real(
    plan: &RealEvalPlan,
    mut progress: impl FnMut(u64, u64),
) -> Result<RealReport, OtbEvalError> {
    if plan.every == 0 {
        return Err(OtbEvalError::Every);
    }
    let targets = match &plan.class {
        Some(_) => BTreeMap::new(),
        None => {
            let text = std::fs::read_to_string(&plan.targets_file).map_err(|source| {
                OtbEvalError::TargetsUnreadable {
                    path: plan.targets_file.clone(),
                    source,
                }
            })?;
            parse_targets(&text, &plan.targets_file)?
        }
    };
    let config = DetectorConfig {
        confidence_threshold: SWEEP[0].min(plan.confidence),
        max_detections: EVAL_MAX_DETECTIONS,
        ..plan.config.clone()
    };
    let mut detector = Detector::open(&plan.model, config)?;
    let names = detector.class_names().to_vec();
    let mut work: Vec<(OtbSequence, Vec<String>, Vec<usize>)> = Vec::new();
    let mut skipped = Vec::new();
    for dir in &plan.sequences {
        let sequence = OtbSequence::open(dir)?;
        let target = match &plan.class {
            Some(class) => Target::Classes(vec![class.clone()]),
            None => targets
                .get(&sequence.name)
                .cloned()
                .ok_or_else(|| OtbEvalError::NoTarget {
                    sequence: sequence.name.clone(),
                    path: plan.targets_file.clone(),
                })?,
        };
        match target {
            Target::Skip(why) => skipped.push((sequence.name.clone(), why)),
            Target::Classes(classes) => {
                let ids = classes
                    .iter()
                    .map(|c| {
                        names.iter().position(|n| n == c).ok_or_else(|| {
                            OtbEvalError::UnknownClass {
                                sequence: sequence.name.clone(),
                                class: c.clone(),
                                known: names.join(", "),
                            }
                        })
                    })
                    .collect::<Result<Vec<usize>, _>>()?;
                work.push((sequence, classes, ids));
            }
        }
    }
    if work.is_empty() {
        return Err(OtbEvalError::NothingToScore);
    }
    let total: u64 = work
        .iter()
        .map(|(s, _, _)| s.len().div_ceil(plan.every) as u64)
        .sum();
    let mut done = 0;
    let (mut cpu, mut wall) = (Vec::new(), Vec::new());
    let mut scores = Vec::new();
    for (sequence, classes, ids) in &work {
        let mut score = SequenceScore {
            name: sequence.name.clone(),
            classes: classes.clone(),
            frames: 0,
            found: 0,
            found_any_class: 0,
            found_loose: 0,
            sweep: vec![(0, 0); SWEEP.len()],
        };
        for index in (0..sequence.len()).step_by(plan.every) {
            done += 1;
            // (The reader has already made OTB's 1-based boxes 0-based, as detections are.)
            let Some(truth) = sequence.truth[index] else {
                progress(done, total);
                continue;
            };
            let frame = sequence.frame(index)?;
            let before = thread_cpu_ns();
            let detections = detector.detect(&frame.color)?;
            if let (Some(a), Some(b)) = (before, thread_cpu_ns()) {
                cpu.push(b.saturating_sub(a) as f64 / 1e6);
            }
            let t = detector.last_timings();
            wall.push(f64::from(t.preprocess_us + t.inference_us + t.postprocess_us) / 1000.0);
            let of_class = |c: usize| ids.contains(&c);
            let found = |threshold: f32, any: bool| {
                best_iou(&detections, &truth, threshold, |c| any || of_class(c)) >= MATCH_IOU
            };
            score.frames += 1;
            score.found += usize::from(found(plan.confidence, false));
            score.found_any_class += usize::from(found(plan.confidence, true));
            score.found_loose +=
                usize::from(best_iou(&detections, &truth, plan.confidence, |_| true) >= LOOSE_IOU);
            for (i, &t) in SWEEP.iter().enumerate() {
                score.sweep[i].0 += usize::from(found(t, false));
                score.sweep[i].1 += usize::from(found(t, true));
            }
            progress(done, total);
        }
        scores.push(score);
    }
    Ok(RealReport {
        sequences: scores,
        skipped,
        confidence: plan.confidence,
        every: plan.every,
        cpu_ms_median: (!cpu.is_empty()).then(|| percentile(&mut cpu, 0.5)),
        cpu_ms_p90: (!cpu.is_empty()).then(|| percentile(&mut cpu, 0.9)),
        wall_ms_median: percentile(&mut wall, 0.5),
        model: plan.model.clone(),
        input: detector.input_size(),
    })
}

/// Prints the report as a table.
pub fn print_report(report: &RealReport) {
    println!(
        "| sequence | target classes | frames | recall (class) | recall (any class) | any class, IoU >= {LOOSE_IOU} |"
    );
    println!("|---|---|---:|---:|---:|---:|");
    for s in &report.sequences {
        println!(
            "| {} | {} | {} | {:.3} ({}) | {:.3} ({}) | {:.3} ({}) |",
            s.name,
            s.classes.join(", "),
            s.frames,
            ratio(s.found, s.frames),
            s.found,
            ratio(s.found_any_class, s.frames),
            s.found_any_class,
            ratio(s.found_loose, s.frames),
            s.found_loose
        );
    }
    let (pooled, any, loose) = report.pooled();
    println!(
        "| **pooled** | | {} | **{pooled:.3}** | {any:.3} | {loose:.3} |",
        report.frames()
    );
    for (name, why) in &report.skipped {
        println!("skipped {name}: {why}");
    }
    let n = report.frames();
    let sweep: Vec<String> = SWEEP
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let f: usize = report.sequences.iter().map(|s| s.sweep[i].0).sum();
            let a: usize = report.sequences.iter().map(|s| s.sweep[i].1).sum();
            format!("{t}: {:.3}/{:.3}", ratio(f, n), ratio(a, n))
        })
        .collect();
    println!(
        "pooled recall (class/any class) by threshold: {}",
        sweep.join(", ")
    );
    if let (Some(median), Some(p90)) = (report.cpu_ms_median, report.cpu_ms_p90) {
        println!(
            "detector CPU time per frame on the calling thread: median {median:.2} ms, p90 {p90:.2} ms (wall clock median {:.2} ms)",
            report.wall_ms_median
        );
    }
    println!(
        "{} sampled frames (every {}th, from the first), input {}x{}, IoU >= {MATCH_IOU}, operating threshold {}, model {}",
        n,
        report.every,
        report.input.0,
        report.input.1,
        report.confidence,
        report.model.display()
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHIPPED: &str = include_str!("../../../../models/otb-targets.toml");

    #[test]
    fn the_shipped_targets_file_names_the_six_sequences() {
        let t = parse_targets(SHIPPED, Path::new("models/otb-targets.toml")).unwrap();
        let person = Target::Classes(vec!["person".into()]);
        for name in ["Basketball", "Couple", "Human3"] {
            assert_eq!(t.get(name), Some(&person), "{name}");
        }
        assert_eq!(
            t.get("MotorRolling"),
            Some(&Target::Classes(vec![
                "person".into(),
                "other:motorcycle".into()
            ]))
        );
        for name in ["Surfer", "Girl"] {
            assert!(matches!(t.get(name), Some(Target::Skip(_))), "{name}");
        }
    }

    #[test]
    fn bad_targets_files_are_clear_errors() {
        let cases = [
            ("[A]\n", "give either classes"),
            ("[A]\nclasses = []\n", "give either classes"),
            (
                "[A]\nclasses = [\"person\"]\nskip = \"x\"\n",
                "give either classes",
            ),
            ("[A]\nclass = \"person\"\n", "unknown field `class`"),
        ];
        for (text, expected) in cases {
            let err = parse_targets(text, Path::new("t.toml"))
                .unwrap_err()
                .to_string();
            assert!(err.contains(expected), "expected {expected:?} in {err}");
        }
    }

    #[test]
    fn a_target_is_found_by_the_best_overlap_of_a_wanted_class() {
        let det = |class_id, confidence, x: f32| Detection {
            class_id,
            confidence,
            bbox_in_image: BBox::new(x, 0.0, 10.0, 10.0),
        };
        let truth = BBox::new(0.0, 0.0, 10.0, 10.0);
        let detections = [det(0, 0.9, 5.0), det(1, 0.3, 0.0), det(0, 0.2, 1.0)];
        // Class 0 at >= 0.25: only the shifted box (IoU 1/3).
        assert!((best_iou(&detections, &truth, 0.25, |c| c == 0) - 1.0 / 3.0).abs() < 1e-6);
        // Any class: the exact class-1 box.
        assert_eq!(best_iou(&detections, &truth, 0.25, |_| true), 1.0);
        // Lower threshold: the class-0 box at 0.2 overlaps 9/11.
        assert!((best_iou(&detections, &truth, 0.1, |c| c == 0) - 9.0 / 11.0).abs() < 1e-6);
        assert_eq!(best_iou(&[], &truth, 0.0, |_| true), 0.0);
    }

    /// The shipped YOLOX on the real sequences of `../shared/otb` (every 10th frame),
    /// as `seatrack eval detector --otb` runs it: the four whole-person sequences are
    /// scored, the two face/head ones skipped, and the person is found far more often
    /// than the synthetic-sea model finds it (never). Prints the table.
    #[test]
    #[ignore = "needs ../shared/otb (the real OTB sequences, kept out of the repository)"]
    fn yolox_finds_the_people_of_the_shared_otb_sequences() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        // `../shared` beside the clone (CI, the main checkout); a worktree further down
        // finds it beside an ancestor.
        let otb = root
            .canonicalize()
            .expect("repository root")
            .ancestors()
            .skip(1)
            .map(|a| a.join("shared/otb"))
            .find(|p| p.is_dir())
            .expect("../shared/otb beside the repository");
        let sequences: Vec<PathBuf> = [
            "Basketball",
            "Couple",
            "Human3",
            "MotorRolling",
            "Surfer",
            "Girl",
        ]
        .iter()
        .map(|n| otb.join(n))
        .collect();
        assert!(
            sequences.iter().all(|s| s.is_dir()),
            "{} holds the six sequences",
            otb.display()
        );
        let plan = RealEvalPlan {
            model: root.join(super::super::eval::DEFAULT_REAL_MODEL),
            config: DetectorConfig::default(),
            sequences,
            class: None,
            targets_file: root.join(DEFAULT_TARGETS),
            every: DEFAULT_EVERY,
            confidence: super::super::DEFAULT_CONFIDENCE_THRESHOLD,
        };
        let report = evaluate_real(&plan, |_, _| ()).expect("evaluation runs");
        print_report(&report);
        assert_eq!(report.sequences.len(), 4);
        assert_eq!(report.skipped.len(), 2);
        assert!(report.frames() >= 100, "{} sampled frames", report.frames());
        let (recall, any_class, loose) = report.pooled();
        assert!(any_class >= recall);
        // Measured 0.395 / 0.798 (2026-12-16). Found at IoU >= 0.3 in most frames:
        // the person is seen; what IoU >= 0.5 misses is mostly box convention
        // (Basketball's fixed torso-only box against a head-to-feet person box).
        assert!(loose >= 0.7, "any class at IoU >= 0.3: {loose}");
        assert!(recall >= 0.35, "recall at IoU >= 0.5: {recall}");

        // The synthetic-sea model on the same frames, in the same run (its own
        // `person` class for every sequence): the baseline of the cost, and of why it
        // does not run on real footage.
        let sea = RealEvalPlan {
            model: root.join(super::super::eval::DEFAULT_MODEL),
            class: Some("person".into()),
            // The four scored above (a class for all would score the faces too).
            sequences: plan.sequences[..4].to_vec(),
            ..plan
        };
        let sea_report = evaluate_real(&sea, |_, _| ()).expect("evaluation runs");
        print_report(&sea_report);
        let (sea_recall, sea_any, _) = sea_report.pooled();
        assert!(
            sea_any < any_class / 4.0,
            "seatrack-det {sea_recall}/{sea_any} against yolox {recall}/{any_class}"
        );
    }
}
