//! `seatrack eval detector`: AP@0.5 per class and their mean over a held-out seeded
//! synthetic set, precision and recall at the operating threshold, and per-image
//! latency split into pre-processing, inference and post-processing; with `--otb`,
//! the recall of the labelled target on real footage instead (`otb_eval`).
//!
//! Matching is VOC-style: detections sorted by confidence, each takes the unmatched
//! ground truth of its class with the highest IoU >= 0.5; AP is the area under the
//! monotone precision envelope (all points). A detection on a "difficult" target
//! (see `vision::dataset`) counts neither way.

use std::collections::BTreeMap;
use std::path::PathBuf;

use super::otb_eval::{self, OtbEvalError, RealEvalPlan, RealReport};
use super::{
    DEFAULT_CONFIDENCE_THRESHOLD, DetectError, Detection, Detector, DetectorConfig, NmsMode,
    Placement,
};
use crate::vision::dataset::{self, DatasetError, LabelledBox};

/// Default model on the synthetic set, relative to the working directory (the
/// repository root).
pub const DEFAULT_MODEL: &str = "models/seatrack-det.onnx";
/// Default model on real footage (`--otb`).
pub const DEFAULT_REAL_MODEL: &str = "models/yolox-nano.onnx";
/// Default number of held-out images.
pub const DEFAULT_EVAL_IMAGES: u64 = 500;
/// IoU a detection needs with a ground-truth box to count as found.
pub const MATCH_IOU: f32 = 0.5;
/// Confidence down to which detections are kept for the precision-recall curve.
pub const CURVE_MIN_CONFIDENCE: f32 = 0.01;

/// Arguments of `seatrack eval detector`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalDetectorArgs {
    /// Folder to write detector.json into
    #[arg(long, value_name = "OUTDIR")]
    pub out: PathBuf,
    /// ONNX model to evaluate (default: models/seatrack-det.onnx on the synthetic set,
    /// models/yolox-nano.onnx with --otb)
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Class-names file (default: the sidecar's, else <model>.names)
    #[arg(long)]
    pub classes: Option<PathBuf>,
    /// Real footage instead of the synthetic set: OTB-format sequence folders
    #[arg(long, value_name = "DIR", num_args = 1..)]
    pub otb: Vec<PathBuf>,
    /// With --otb: the class of every sequence's target (default: from --targets)
    #[arg(long, value_name = "NAME")]
    pub class: Option<String>,
    /// With --otb: the file naming each sequence's target class(es)
    #[arg(long, value_name = "FILE", default_value = otb_eval::DEFAULT_TARGETS)]
    pub targets: PathBuf,
    /// With --otb: score every Nth frame (frames 1, N+1, 2N+1, ...)
    #[arg(long, value_name = "N", default_value_t = otb_eval::DEFAULT_EVERY)]
    pub every: usize,
    /// Letterbox placement, overriding the model's sidecar (centre, top-left)
    #[arg(long, value_enum)]
    pub letterbox: Option<PlacementArg>,
    /// NMS across classes instead of per class
    #[arg(long)]
    pub nms_all_classes: bool,
    /// Number of held-out synthetic images
    #[arg(long, default_value_t = DEFAULT_EVAL_IMAGES)]
    pub count: u64,
    /// Seed of the held-out set (training uses other seeds)
    #[arg(long, default_value_t = dataset::DEFAULT_EVAL_SEED)]
    pub seed: u64,
    /// Operating confidence threshold for precision and recall
    #[arg(long, default_value_t = DEFAULT_CONFIDENCE_THRESHOLD)]
    pub confidence: f32,
}

/// `--letterbox` on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PlacementArg {
    Centre,
    TopLeft,
}

impl EvalDetectorArgs {
    fn model(&self) -> PathBuf {
        self.model.clone().unwrap_or_else(|| {
            PathBuf::from(if self.otb.is_empty() {
                DEFAULT_MODEL
            } else {
                DEFAULT_REAL_MODEL
            })
        })
    }

    fn detector_config(&self, confidence_threshold: f32) -> DetectorConfig {
        DetectorConfig {
            confidence_threshold,
            class_names: self.classes.clone(),
            letterbox: self.letterbox.map(|p| match p {
                PlacementArg::Centre => Placement::Centre,
                PlacementArg::TopLeft => Placement::TopLeft,
            }),
            nms: if self.nms_all_classes {
                NmsMode::AllClasses
            } else {
                NmsMode::PerClass
            },
            ..DetectorConfig::default()
        }
    }
}

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Real(Box<OtbEvalError>),
    #[error(transparent)]
    Detect(#[from] DetectError),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("writing {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "the model's classes {model:?} are not the synthetic set's {data:?}; evaluate it on its own data"
    )]
    Classes {
        model: Vec<String>,
        data: Vec<String>,
    },
}

/// Scores of one class.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassScore {
    pub ap50: f64,
    pub precision: f64,
    pub recall: f64,
    pub ground_truth: usize,
}

/// The evaluation's result.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorReport {
    pub map50: f64,
    pub per_class: BTreeMap<String, ClassScore>,
    /// At the operating threshold, over all classes.
    pub precision: f64,
    pub recall: f64,
    pub confidence: f32,
    pub images: u64,
    pub seed: u64,
    /// Medians over the images, milliseconds of wall-clock time (inflated when other
    /// processes compete for the cores).
    pub ms_per_image: f64,
    pub preprocess_ms: f64,
    pub inference_ms: f64,
    pub postprocess_ms: f64,
    /// Median CPU time of the calling thread per `detect` (pre + inference + post),
    /// milliseconds: the cost on one core whatever the machine's load
    /// (`CLOCK_THREAD_CPUTIME_ID`; `None` where it is unavailable).
    pub cpu_ms_per_image: Option<f64>,
    pub input: (u32, u32),
    pub model: PathBuf,
}

impl DetectorReport {
    /// The report as `detector.json`.
    pub fn to_json(&self) -> serde_json::Value {
        let per_class: serde_json::Map<String, serde_json::Value> = self
            .per_class
            .iter()
            .map(|(name, s)| {
                let v = serde_json::json!({
                    "ap50": round4(s.ap50), "precision": round4(s.precision),
                    "recall": round4(s.recall), "ground_truth": s.ground_truth,
                });
                (name.clone(), v)
            })
            .collect();
        serde_json::json!({
            "map50": round4(self.map50),
            "per_class": per_class,
            "precision": round4(self.precision),
            "recall": round4(self.recall),
            "confidence_threshold": self.confidence,
            "ms_per_image": round4(self.ms_per_image),
            "preprocess_ms": round4(self.preprocess_ms),
            "inference_ms": round4(self.inference_ms),
            "postprocess_ms": round4(self.postprocess_ms),
            "cpu_ms_per_image": self.cpu_ms_per_image.map(round4),
            "images": self.images,
            "seed": self.seed,
            "input": [self.input.0, self.input.1],
            "model": self.model.display().to_string(),
            "intra_op_threads": 1,
        })
    }
}

/// CPU time the calling thread has run, nanoseconds, for costs that do not depend
/// on how busy the machine is. ONNX Runtime with one intra-op thread runs the model
/// on the calling thread, so this covers inference too.
pub fn thread_cpu_ns() -> Option<u64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid, exclusive pointer.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return None;
    }
    Some(u64::try_from(ts.tv_sec).ok()? * 1_000_000_000 + u64::try_from(ts.tv_nsec).ok()?)
}

fn round4(v: f64) -> f64 {
    (v * 10_000.0).round() / 10_000.0
}

fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    let mid = values.len() / 2;
    if values.len() % 2 == 1 {
        values[mid]
    } else {
        (values[mid - 1] + values[mid]) / 2.0
    }
}

/// One detection after matching: its class, confidence and whether it found a target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scored {
    pub class_id: usize,
    pub confidence: f32,
    pub hit: bool,
}

/// Matches one image's detections to its ground truth (VOC rules, difficult ignored).
pub fn match_image(detections: &[Detection], truth: &[LabelledBox], out: &mut Vec<Scored>) {
    let mut order: Vec<&Detection> = detections.iter().collect();
    order.sort_by(|a, b| b.confidence.total_cmp(&a.confidence));
    let mut taken = vec![false; truth.len()];
    for d in order {
        let mut best: Option<(usize, f32)> = None;
        for (j, t) in truth.iter().enumerate() {
            if t.class_id != d.class_id || t.difficult || taken[j] {
                continue;
            }
            let overlap = d.bbox_in_image.iou(&t.bbox_in_image);
            if overlap >= MATCH_IOU && best.is_none_or(|(_, o)| overlap > o) {
                best = Some((j, overlap));
            }
        }
        if let Some((j, _)) = best {
            taken[j] = true;
            out.push(Scored {
                class_id: d.class_id,
                confidence: d.confidence,
                hit: true,
            });
        } else if truth.iter().any(|t| {
            t.difficult
                && t.class_id == d.class_id
                && d.bbox_in_image.iou(&t.bbox_in_image) >= MATCH_IOU
        }) {
            // On a difficult target: neither a hit nor a false alarm.
        } else {
            out.push(Scored {
                class_id: d.class_id,
                confidence: d.confidence,
                hit: false,
            });
        }
    }
}

/// All-point interpolated average precision of one class's scored detections
/// against `ground_truth` targets (NaN when the class has no targets).
pub fn average_precision(scored: &[Scored], ground_truth: usize) -> f64 {
    if ground_truth == 0 {
        return f64::NAN;
    }
    let mut sorted: Vec<&Scored> = scored.iter().collect();
    sorted.sort_by(|a, b| b.confidence.total_cmp(&a.confidence));
    let (mut tp, mut fp) = (0usize, 0usize);
    let mut points: Vec<(f64, f64)> = Vec::with_capacity(sorted.len()); // (recall, precision)
    for s in sorted {
        if s.hit {
            tp += 1
        } else {
            fp += 1
        }
        points.push((
            tp as f64 / ground_truth as f64,
            tp as f64 / (tp + fp) as f64,
        ));
    }
    // Precision envelope from the right, then the area under the recall steps.
    let mut ap = 0.0;
    let mut best_precision = 0.0f64;
    let mut envelope = vec![0.0; points.len()];
    for i in (0..points.len()).rev() {
        best_precision = best_precision.max(points[i].1);
        envelope[i] = best_precision;
    }
    let mut previous_recall = 0.0;
    for (i, &(recall, _)) in points.iter().enumerate() {
        ap += (recall - previous_recall) * envelope[i];
        previous_recall = recall;
    }
    ap
}

/// Runs the evaluation: renders the held-out set, detects, scores.
pub fn evaluate(
    args: &EvalDetectorArgs,
    mut progress: impl FnMut(u64),
) -> Result<DetectorReport, EvalError> {
    let config = DetectorConfig {
        max_detections: 300,
        ..args.detector_config(CURVE_MIN_CONFIDENCE)
    };
    let model = args.model();
    let mut detector = Detector::open(&model, config)?;
    let names = detector.class_names().to_vec();
    let data_names = dataset::class_names();
    if names != data_names {
        return Err(EvalError::Classes {
            model: names,
            data: data_names,
        });
    }
    let mut scored = Vec::new();
    let mut ground_truth = vec![0usize; names.len()];
    let (mut pre, mut inf, mut post, mut total) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut cpu = Vec::new();
    for index in 0..args.count {
        let sample = dataset::sample(args.seed, index)?;
        let cpu_before = thread_cpu_ns();
        let detections = detector.detect(&sample.image)?;
        if let (Some(a), Some(b)) = (cpu_before, thread_cpu_ns()) {
            cpu.push(b.saturating_sub(a) as f64 / 1e6);
        }
        let t = detector.last_timings();
        let ms = |us: u32| f64::from(us) / 1000.0;
        pre.push(ms(t.preprocess_us));
        inf.push(ms(t.inference_us));
        post.push(ms(t.postprocess_us));
        total.push(ms(t.preprocess_us) + ms(t.inference_us) + ms(t.postprocess_us));
        for o in sample.objects.iter().filter(|o| !o.difficult) {
            ground_truth[o.class_id] += 1;
        }
        match_image(&detections, &sample.objects, &mut scored);
        progress(index + 1);
    }
    let mut per_class = BTreeMap::new();
    let mut aps = Vec::new();
    let (mut hits_all, mut kept_all) = (0usize, 0usize);
    for (class_id, name) in names.iter().enumerate() {
        let mine: Vec<Scored> = scored
            .iter()
            .copied()
            .filter(|s| s.class_id == class_id)
            .collect();
        let ap50 = average_precision(&mine, ground_truth[class_id]);
        let kept: Vec<&Scored> = mine
            .iter()
            .filter(|s| s.confidence >= args.confidence)
            .collect();
        let hits = kept.iter().filter(|s| s.hit).count();
        hits_all += hits;
        kept_all += kept.len();
        let precision = if kept.is_empty() {
            1.0
        } else {
            hits as f64 / kept.len() as f64
        };
        let recall = if ground_truth[class_id] == 0 {
            f64::NAN
        } else {
            hits as f64 / ground_truth[class_id] as f64
        };
        if !ap50.is_nan() {
            aps.push(ap50);
        }
        per_class.insert(
            name.clone(),
            ClassScore {
                ap50,
                precision,
                recall,
                ground_truth: ground_truth[class_id],
            },
        );
    }
    let all_truth: usize = ground_truth.iter().sum();
    Ok(DetectorReport {
        map50: if aps.is_empty() {
            0.0
        } else {
            aps.iter().sum::<f64>() / aps.len() as f64
        },
        per_class,
        precision: if kept_all == 0 {
            1.0
        } else {
            hits_all as f64 / kept_all as f64
        },
        recall: if all_truth == 0 {
            0.0
        } else {
            hits_all as f64 / all_truth as f64
        },
        confidence: args.confidence,
        images: args.count,
        seed: args.seed,
        ms_per_image: median(&mut total),
        preprocess_ms: median(&mut pre),
        inference_ms: median(&mut inf),
        postprocess_ms: median(&mut post),
        cpu_ms_per_image: if cpu.is_empty() {
            None
        } else {
            Some(median(&mut cpu))
        },
        input: detector.input_size(),
        model,
    })
}

/// What `seatrack eval detector` measured.
#[derive(Debug, Clone, PartialEq)]
pub enum EvalReport {
    Synthetic(DetectorReport),
    Real(RealReport),
}

/// `seatrack eval detector`: the synthetic set, or with `--otb` real footage.
pub fn run(args: &EvalDetectorArgs) -> Result<EvalReport, EvalError> {
    if args.otb.is_empty() {
        run_synthetic(args).map(EvalReport::Synthetic)
    } else {
        run_real(args).map(EvalReport::Real)
    }
}

/// `seatrack eval detector --otb DIR...`: recall of the labelled targets with a
/// progress bar, `OUTDIR/detector-real.json` and a table.
pub fn run_real(args: &EvalDetectorArgs) -> Result<RealReport, EvalError> {
    let plan = RealEvalPlan {
        model: args.model(),
        config: args.detector_config(args.confidence),
        sequences: args.otb.clone(),
        class: args.class.clone(),
        targets_file: args.targets.clone(),
        every: args.every,
        confidence: args.confidence,
    };
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{bar:40}] {pos}/{len} frames, {per_sec}, eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_prefix("detecting");
    let report = otb_eval::evaluate_real(&plan, |done, total| {
        bar.set_length(total);
        bar.set_position(done);
    })?;
    bar.finish_and_clear();
    std::fs::create_dir_all(&args.out).map_err(|source| EvalError::Io {
        path: args.out.clone(),
        source,
    })?;
    let path = args.out.join("detector-real.json");
    let text = serde_json::to_string_pretty(&report.to_json()).unwrap_or_default() + "\n";
    std::fs::write(&path, text).map_err(|source| EvalError::Io {
        path: path.clone(),
        source,
    })?;
    otb_eval::print_report(&report);
    println!("wrote {}", path.display());
    Ok(report)
}

/// `seatrack eval detector` on the synthetic set: evaluates with a progress bar,
/// writes `OUTDIR/detector.json` and prints a table.
pub fn run_synthetic(args: &EvalDetectorArgs) -> Result<DetectorReport, EvalError> {
    let bar = indicatif::ProgressBar::new(args.count);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{bar:40}] {pos}/{len} images, {per_sec}, eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_prefix("evaluating");
    let report = evaluate(args, |done| bar.set_position(done))?;
    bar.finish_and_clear();
    std::fs::create_dir_all(&args.out).map_err(|source| EvalError::Io {
        path: args.out.clone(),
        source,
    })?;
    let path = args.out.join("detector.json");
    let text = serde_json::to_string_pretty(&report.to_json()).unwrap_or_default() + "\n";
    std::fs::write(&path, text).map_err(|source| EvalError::Io {
        path: path.clone(),
        source,
    })?;
    println!("| class | AP@0.5 | precision | recall | targets |");
    println!("|---|---|---|---|---|");
    for (name, s) in &report.per_class {
        println!(
            "| {name} | {:.3} | {:.3} | {:.3} | {} |",
            s.ap50, s.precision, s.recall, s.ground_truth
        );
    }
    println!(
        "| **all** | **{:.3}** (mAP) | {:.3} | {:.3} | |",
        report.map50, report.precision, report.recall
    );
    if let Some(cpu) = report.cpu_ms_per_image {
        println!("median CPU time per image on the calling thread: {cpu:.2} ms");
    }
    println!(
        "{} held-out images (seed {}), input {}x{}, threshold {}: median {:.2} ms/image = pre {:.2} + inference {:.2} + post {:.2} (wall clock, one thread); wrote {}",
        report.images,
        report.seed,
        report.input.0,
        report.input.1,
        report.confidence,
        report.ms_per_image,
        report.preprocess_ms,
        report.inference_ms,
        report.postprocess_ms,
        path.display()
    );
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::geometry::BBox;

    fn b(x: f32) -> BBox {
        BBox::new(x, 0.0, 10.0, 10.0)
    }

    #[test]
    #[cfg(target_os = "linux")]
    fn thread_cpu_time_advances_with_work() {
        let before = thread_cpu_ns().expect("linux has CLOCK_THREAD_CPUTIME_ID");
        let mut x = 0u64;
        for i in 0..5_000_000u64 {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(i);
        }
        std::hint::black_box(x);
        assert!(thread_cpu_ns().expect("readable twice") > before);
    }

    #[test]
    fn ap_of_hand_ranked_detections() {
        // Ranked hit, miss, hit against 2 targets: P/R points (1, .5) (.5, .5) (.67, 1).
        // Envelope: 1 up to recall .5, then .67 up to 1 -> AP = .5 + .5 * 2/3.
        let s = |confidence, hit| Scored {
            class_id: 0,
            confidence,
            hit,
        };
        let ap = average_precision(&[s(0.9, true), s(0.8, false), s(0.7, true)], 2);
        assert!((ap - (0.5 + 0.5 * 2.0 / 3.0)).abs() < 1e-9, "{ap}");
        assert_eq!(average_precision(&[s(0.9, true)], 1), 1.0);
        assert_eq!(average_precision(&[], 3), 0.0);
        assert!(average_precision(&[], 0).is_nan());
    }

    #[test]
    fn matching_takes_each_target_once_and_ignores_difficult() {
        let truth = vec![
            LabelledBox {
                class_id: 0,
                bbox_in_image: b(0.0),
                difficult: false,
            },
            LabelledBox {
                class_id: 0,
                bbox_in_image: b(100.0),
                difficult: true,
            },
        ];
        let d = |x: f32, confidence: f32, class_id: usize| Detection {
            class_id,
            confidence,
            bbox_in_image: b(x),
        };
        let mut out = Vec::new();
        match_image(
            &[
                d(1.0, 0.6, 0),
                d(0.0, 0.9, 0),
                d(100.0, 0.8, 0),
                d(0.0, 0.7, 1),
            ],
            &truth,
            &mut out,
        );
        let summary: Vec<(f32, bool)> = out.iter().map(|s| (s.confidence, s.hit)).collect();
        // 0.9 takes the target, 0.6 is a duplicate (miss), the difficult one is skipped,
        // the class-1 box on a class-0 target is a miss.
        assert_eq!(summary, vec![(0.9, true), (0.7, false), (0.6, false)]);
    }
}
