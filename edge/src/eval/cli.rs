//! `seatrack eval` (the tracker evaluation): parses nothing itself beyond its clap
//! arguments, runs the evaluation with a progress bar, writes the report, and prints
//! a summary at the end.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;
use indicatif::{ProgressBar, ProgressStyle};

use super::lock;
use super::report::{Report, rounded, write_json};
use super::run::{EvalSequence, TrackerSpec, evaluate};
use crate::vision::source::OtbSequence;
use crate::vision::synthetic::scenarios;
use crate::vision::tracking::TrackerKind;
use crate::vision::tracking::camshift_kalman::{Config, Parts};

/// Benchmark suites shipped in code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Suite {
    /// The synthetic maritime scenarios (`edge::vision::synthetic::scenarios`).
    Synthetic,
}

/// Arguments of the tracker evaluation.
#[derive(Debug, Clone, clap::Args)]
pub struct TrackerEvalArgs {
    /// Shipped suites to run (the synthetic suite when neither --suite nor --otb is given)
    #[arg(long, value_enum, value_delimiter = ',')]
    pub suite: Vec<Suite>,
    /// OTB-format sequence folders (img/0001.jpg..., groundtruth_rect.txt)
    #[arg(long, value_name = "DIR", num_args = 1..)]
    pub otb: Vec<PathBuf>,
    /// Trackers to compare: camshift, camshift-kalman, kcf, csrt, and lock (the robot's
    /// whole lock: detector, candidates, target lock)
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "camshift,camshift-kalman,kcf,csrt"
    )]
    pub trackers: Vec<EvalTracker>,
    /// The lock's detector model (default: the one the edge runs on that kind of
    /// source: the synthetic-sea model on synthetic scenes, the real-world one on video)
    #[arg(long, value_name = "PATH")]
    pub model: Option<PathBuf>,
    /// The lock runs the detector on every Nth frame, as the edge's `detect_every`.
    /// Several rates (`2,3,4,5,6,7,10`) run the lock once at each, as `lock@N`, and
    /// report their mean (`lock_rates.json`): how much a score owes to one rate
    #[arg(
        long,
        value_name = "N",
        value_delimiter = ',',
        default_values_t = [crate::config::DEFAULT_DETECT_EVERY]
    )]
    pub detect_every: Vec<u32>,
    /// Only these synthetic scenarios (default: all)
    #[arg(long, value_delimiter = ',', value_name = "NAME")]
    pub scenarios: Vec<String>,
    /// Cut every sequence to its first N frames (quick runs)
    #[arg(long, value_name = "N")]
    pub max_frames: Option<u32>,
    /// Also run the ablation of camshift-kalman's parts (writes ablation.md/.json)
    #[arg(long)]
    pub ablation: bool,
    /// Directory for summary.json, table.md and the plots (with both the synthetic
    /// suite and OTB folders: one report each, in OUTDIR/synthetic and OUTDIR/otb)
    #[arg(long, value_name = "OUTDIR")]
    pub out: PathBuf,
    /// Fail (exit non-zero) when any evaluated tracker's overall precision@20 on a
    /// set is below this (the CI floor)
    #[arg(long, value_name = "P")]
    pub min_precision: Option<f32>,
    /// Fail (exit non-zero) when any evaluated tracker's overall success AUC on a set
    /// is below this
    #[arg(long, value_name = "AUC")]
    pub min_auc: Option<f32>,
}

/// A tracker `seatrack eval` runs: a single-target tracker, or the robot's lock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EvalTracker {
    Single(TrackerKind),
    Lock,
}

impl std::str::FromStr for EvalTracker {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == lock::NAME {
            return Ok(EvalTracker::Lock);
        }
        s.parse().map(EvalTracker::Single).map_err(|_| {
            format!("unknown tracker {s:?}; known: camshift, camshift-kalman, kcf, csrt, lock")
        })
    }
}

impl TrackerEvalArgs {
    /// The lock's detector rates, checked: each at least 1, none twice.
    fn detect_rates(&self) -> anyhow::Result<&[u32]> {
        anyhow::ensure!(
            !self.detect_every.is_empty(),
            "--detect-every needs at least one rate"
        );
        for (i, n) in self.detect_every.iter().enumerate() {
            anyhow::ensure!(
                *n >= 1,
                "--detect-every {n}: the detector runs on every Nth frame, N at least 1"
            );
            anyhow::ensure!(
                !self.detect_every[..i].contains(n),
                "--detect-every lists {n} twice"
            );
        }
        Ok(&self.detect_every)
    }

    /// The lock's label at detector rate `rate`: `lock` when one rate runs (as the
    /// CI's floor reads it), `lock@N` when several do.
    fn lock_label(&self, rate: u32) -> String {
        if self.detect_every.len() == 1 {
            lock::NAME.to_string()
        } else {
            format!("{}@{rate}", lock::NAME)
        }
    }

    /// The trackers to run, in the order given; the lock once per detector rate.
    fn tracker_specs(&self) -> Vec<TrackerSpec> {
        self.trackers
            .iter()
            .flat_map(|tracker| match *tracker {
                EvalTracker::Single(kind) => vec![TrackerSpec::of(kind)],
                EvalTracker::Lock => self
                    .detect_every
                    .iter()
                    .map(|&detect_every| {
                        let model = self.model.clone();
                        TrackerSpec::lock(self.lock_label(detect_every), move |seq| {
                            lock::settings_for(seq, model.as_deref(), detect_every)
                        })
                    })
                    .collect(),
            })
            .collect()
    }

    /// The lock's overall scores at each of several detector rates in `report`, and
    /// their mean; `None` unless the lock ran at more than one rate.
    pub fn lock_rates(&self, report: &Report) -> Option<LockRates> {
        if self.detect_every.len() < 2 || !self.trackers.contains(&EvalTracker::Lock) {
            return None;
        }
        let mut rates = LockRates::default();
        for &rate in &self.detect_every {
            let label = self.lock_label(rate);
            let at = report.trackers.iter().position(|t| *t == label)?;
            let scores = report.overall.get(at)?;
            rates.rates.push(rate);
            rates.precision_20.push(scores.precision_20);
            rates.success_auc.push(scores.success_auc);
        }
        Some(rates)
    }

    fn sequences(&self) -> anyhow::Result<Vec<EvalSequence>> {
        let mut out = Vec::new();
        let synthetic = self.suite.contains(&Suite::Synthetic)
            || (self.suite.is_empty() && self.otb.is_empty());
        if synthetic {
            if self.scenarios.is_empty() {
                out.extend(scenarios::suite().into_iter().map(EvalSequence::Synthetic));
            } else {
                for name in &self.scenarios {
                    let s = scenarios::by_name(name).with_context(|| {
                        format!(
                            "unknown scenario {name:?}; known: {}",
                            scenarios::NAMES.join(", ")
                        )
                    })?;
                    out.push(EvalSequence::Synthetic(s));
                }
            }
        }
        for dir in &self.otb {
            // `--otb ../shared/otb/*` also names the folder's README: a plain file is
            // not a sequence, and is skipped with a word (a missing path still fails).
            if dir.is_file() {
                eprintln!("skipping {}: a file, not a sequence folder", dir.display());
                continue;
            }
            out.push(EvalSequence::Otb(OtbSequence::open(dir)?));
        }
        if let Some(n) = self.max_frames {
            out = out.into_iter().map(|s| s.truncated(n)).collect();
        }
        Ok(out)
    }
}

/// The lock's overall scores at several detector rates, pooled over a set's
/// sequences at each rate, and their mean over the rates.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LockRates {
    pub rates: Vec<u32>,
    pub precision_20: Vec<f32>,
    pub success_auc: Vec<f32>,
}

fn mean(values: &[f32]) -> f32 {
    values.iter().sum::<f32>() / values.len().max(1) as f32
}

impl LockRates {
    pub fn mean_precision_20(&self) -> f32 {
        mean(&self.precision_20)
    }

    pub fn mean_success_auc(&self) -> f32 {
        mean(&self.success_auc)
    }

    /// `lock_rates.json`: the rates, the scores at each, and the mean.
    pub fn to_json(&self) -> serde_json::Value {
        let round = |v: f32| rounded(f64::from(v), 4);
        serde_json::json!({
            "detect_every": self.rates,
            "precision_20": self.precision_20.iter().copied().map(round).collect::<Vec<_>>(),
            "success_auc": self.success_auc.iter().copied().map(round).collect::<Vec<_>>(),
            "mean_precision_20": round(self.mean_precision_20()),
            "mean_success_auc": round(self.mean_success_auc()),
        })
    }

    /// One line for the summary: the mean and the rate the lock did worst at.
    pub fn summary(&self) -> String {
        let worst = self
            .rates
            .iter()
            .zip(&self.precision_20)
            .min_by(|a, b| a.1.total_cmp(b.1));
        let rates: Vec<String> = self.rates.iter().map(u32::to_string).collect();
        let mut line = format!(
            "lock at {} detector rates (--detect-every {}): mean precision@20 {:.3}, success AUC {:.3}",
            self.rates.len(),
            rates.join(","),
            self.mean_precision_20(),
            self.mean_success_auc()
        );
        if let Some((rate, p)) = worst {
            line.push_str(&format!("; lowest {p:.3}, at --detect-every {rate}"));
        }
        line
    }
}

/// The ablation's variants: everything on, then each part off in turn.
pub fn ablation_variants() -> Vec<TrackerSpec> {
    let all = Parts::default();
    let variants: [(&str, Parts); 12] = [
        ("camshift-kalman (all parts)", all),
        (
            "- kalman seed",
            Parts {
                kalman_seed: false,
                ..all
            },
        ),
        (
            "- background weighting",
            Parts {
                background_weighting: false,
                ..all
            },
        ),
        (
            "- growth bound",
            Parts {
                growth_bound: false,
                ..all
            },
        ),
        (
            "- occlusion + coasting",
            Parts {
                occlusion: false,
                ..all
            },
        ),
        (
            "- re-acquisition",
            Parts {
                reacquisition: false,
                ..all
            },
        ),
        (
            "- depth",
            Parts {
                depth: false,
                ..all
            },
        ),
        (
            "- region search",
            Parts {
                region_search: false,
                ..all
            },
        ),
        (
            "- correlation filter",
            Parts {
                correlation: false,
                ..all
            },
        ),
        (
            "- feature selection",
            Parts {
                feature_selection: false,
                ..all
            },
        ),
        (
            "- confident updates",
            Parts {
                confident_updates: false,
                ..all
            },
        ),
        (
            "- camera motion",
            Parts {
                camera_motion: false,
                ..all
            },
        ),
    ];
    variants
        .into_iter()
        .map(|(label, parts)| {
            TrackerSpec::camshift_kalman(
                label,
                Config {
                    parts,
                    ..Config::default()
                },
            )
        })
        .collect()
}

fn progress(total: u64) -> ProgressBar {
    let bar = ProgressBar::new(total);
    if let Ok(style) = ProgressStyle::with_template(
        "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames  {msg}",
    ) {
        bar.set_style(style);
    }
    bar
}

fn run_one(
    sequences: &[EvalSequence],
    trackers: &[TrackerSpec],
    what: &str,
) -> anyhow::Result<Report> {
    let total: u64 = sequences.iter().map(|s| u64::from(s.len())).sum();
    let bar = progress(total);
    bar.set_message(what.to_string());
    let result = evaluate(sequences, trackers, |name| {
        bar.set_message(format!("{what}: {name}"));
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    Ok(Report::new(&result))
}

/// The sets an evaluation reports apart: the synthetic suite and real (OTB) footage.
fn sets(sequences: Vec<EvalSequence>) -> Vec<(&'static str, Vec<EvalSequence>)> {
    let (synthetic, otb): (Vec<_>, Vec<_>) = sequences
        .into_iter()
        .partition(|s| matches!(s, EvalSequence::Synthetic(_)));
    [("synthetic", synthetic), ("otb", otb)]
        .into_iter()
        .filter(|(_, s)| !s.is_empty())
        .collect()
}

/// The trackers (and sets) whose overall scores are under the floors, as lines.
fn under_floor(args: &TrackerEvalArgs, set: &str, report: &Report) -> Vec<String> {
    let mut failures = Vec::new();
    for (t, s) in report.trackers.iter().zip(&report.overall) {
        if let Some(p) = args.min_precision
            && s.precision_20 < p
        {
            failures.push(format!(
                "{set}: {t} precision@20 {:.3} is below the floor {p:.3}",
                s.precision_20
            ));
        }
        if let Some(a) = args.min_auc
            && s.success_auc < a
        {
            failures.push(format!(
                "{set}: {t} success AUC {:.3} is below the floor {a:.3}",
                s.success_auc
            ));
        }
    }
    failures
}

/// Runs `seatrack eval` and returns the reports it wrote, one per set (the
/// synthetic suite, OTB folders). Fails after writing them when a floor
/// (`--min-precision`, `--min-auc`) is not met.
pub fn run(args: &TrackerEvalArgs) -> anyhow::Result<Vec<Report>> {
    let started = Instant::now();
    args.detect_rates()?;
    let sequences = args.sequences()?;
    anyhow::ensure!(!sequences.is_empty(), "no sequences to evaluate");
    anyhow::ensure!(!args.trackers.is_empty(), "no trackers to evaluate");
    let sets = sets(sequences);
    let split = sets.len() > 1;
    let mut reports = Vec::new();
    let mut failures = Vec::new();
    for (set, sequences) in &sets {
        let out = if split {
            args.out.join(set)
        } else {
            args.out.clone()
        };
        let trackers = args.tracker_specs();
        let report = run_one(sequences, &trackers, set)?;
        let written = report
            .write(&out)
            .with_context(|| format!("writing the report into {}", out.display()))?;
        if args.ablation {
            let ablation = run_one(sequences, &ablation_variants(), &format!("{set} ablation"))?;
            let md = out.join("ablation.md");
            std::fs::write(&md, ablation.markdown_overall())
                .with_context(|| md.display().to_string())?;
            let json = out.join("ablation.json");
            write_json(&json, &ablation.summary_json())
                .with_context(|| json.display().to_string())?;
            println!(
                "ablation of camshift-kalman ({set}):\n\n{}",
                ablation.markdown_overall()
            );
        }
        println!("{set}:\n\n{}", report.markdown());
        let mut wrote = written.len();
        if let Some(rates) = args.lock_rates(&report) {
            let json = out.join("lock_rates.json");
            write_json(&json, &rates.to_json()).with_context(|| json.display().to_string())?;
            wrote += 1;
            println!("{set}: {}", rates.summary());
        }
        println!(
            "{set}: evaluated {} trackers on {} sequences; wrote {} files into {}",
            trackers.len(),
            sequences.len(),
            wrote,
            out.display()
        );
        failures.extend(under_floor(args, set, &report));
        reports.push(report);
    }
    println!("done in {:.1} s", started.elapsed().as_secs_f64());
    anyhow::ensure!(failures.is_empty(), "{}", failures.join("; "));
    Ok(reports)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::metrics::TrackRecord;
    use crate::eval::run::{EvalResult, SequenceResult};
    use crate::vision::geometry::BBox;

    fn args(min_precision: Option<f32>, min_auc: Option<f32>) -> TrackerEvalArgs {
        TrackerEvalArgs {
            suite: Vec::new(),
            otb: Vec::new(),
            trackers: vec![EvalTracker::Single(TrackerKind::CamShiftKalman)],
            model: None,
            detect_every: vec![crate::config::DEFAULT_DETECT_EVERY],
            scenarios: Vec::new(),
            max_frames: None,
            ablation: false,
            out: PathBuf::from("unused"),
            min_precision,
            min_auc,
        }
    }

    #[test]
    fn floors_name_what_is_under_them() {
        // one frame on the target, one 30 px off: precision@20 0.5
        let t = BBox::new(0.0, 0.0, 10.0, 10.0);
        let mut r = TrackRecord::default();
        r.add(Some(t), Some(t), 1.0);
        r.add(Some(BBox::new(30.0, 0.0, 10.0, 10.0)), Some(t), 1.0);
        let report = Report::new(&EvalResult {
            trackers: vec!["camshift-kalman".into()],
            sequences: vec![SequenceResult {
                name: "s".into(),
                records: vec![r],
            }],
        });
        assert!(under_floor(&args(None, None), "otb", &report).is_empty());
        assert!(under_floor(&args(Some(0.5), Some(0.4)), "otb", &report).is_empty());
        let failures = under_floor(&args(Some(0.6), Some(0.6)), "otb", &report);
        assert_eq!(failures.len(), 2, "{failures:?}");
        assert!(
            failures[0]
                .starts_with("otb: camshift-kalman precision@20 0.500 is below the floor 0.600"),
            "{failures:?}"
        );
    }

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: TrackerEvalArgs,
    }

    fn parse(extra: &[&str]) -> TrackerEvalArgs {
        use clap::Parser as _;
        let mut argv = vec![
            "eval",
            "--out",
            "unused",
            "--trackers",
            "camshift-kalman,lock",
        ];
        argv.extend_from_slice(extra);
        Cli::try_parse_from(argv).expect("eval arguments").args
    }

    #[test]
    fn the_lock_runs_once_per_detector_rate_and_keeps_its_name_at_one() {
        let one = parse(&[]);
        assert_eq!(one.detect_every, vec![crate::config::DEFAULT_DETECT_EVERY]);
        let labels = |a: &TrackerEvalArgs| {
            a.tracker_specs()
                .into_iter()
                .map(|t| t.label)
                .collect::<Vec<_>>()
        };
        assert_eq!(labels(&one), ["camshift-kalman", "lock"]);
        let several = parse(&["--detect-every", "2,5,10"]);
        assert_eq!(several.detect_rates().unwrap(), [2, 5, 10]);
        assert_eq!(
            labels(&several),
            ["camshift-kalman", "lock@2", "lock@5", "lock@10"]
        );
    }

    #[test]
    fn a_rate_of_zero_or_a_repeated_rate_is_refused_by_name() {
        let zero = parse(&["--detect-every", "5,0"]);
        let err = zero.detect_rates().unwrap_err().to_string();
        assert!(err.contains("--detect-every 0"), "{err}");
        let twice = parse(&["--detect-every", "5,3,5"]);
        let err = twice.detect_rates().unwrap_err().to_string();
        assert_eq!(err, "--detect-every lists 5 twice");
        // the error comes before any sequence is read
        let err = run(&twice).unwrap_err().to_string();
        assert_eq!(err, "--detect-every lists 5 twice");
        use clap::Parser as _;
        let err = Cli::try_parse_from(["eval", "--out", "o", "--detect-every", "5,x"])
            .err()
            .expect("not a number");
        assert!(err.to_string().contains("--detect-every"), "{err}");
    }

    #[test]
    fn the_mean_over_rates_is_of_each_rates_pooled_scores() {
        // lock@2 on the target on both frames, lock@5 on one of two: 1.0 and 0.5
        let t = BBox::new(0.0, 0.0, 10.0, 10.0);
        let off = BBox::new(30.0, 0.0, 10.0, 10.0);
        let (mut on, mut half, mut single) = (
            TrackRecord::default(),
            TrackRecord::default(),
            TrackRecord::default(),
        );
        for r in [&mut on, &mut half, &mut single] {
            r.add(Some(t), Some(t), 1.0);
        }
        on.add(Some(t), Some(t), 1.0);
        half.add(Some(off), Some(t), 1.0);
        single.add(Some(t), Some(t), 1.0);
        let report = Report::new(&EvalResult {
            trackers: vec!["camshift-kalman".into(), "lock@2".into(), "lock@5".into()],
            sequences: vec![SequenceResult {
                name: "s".into(),
                records: vec![single, on, half],
            }],
        });
        let args = parse(&["--detect-every", "2,5"]);
        let rates = args.lock_rates(&report).expect("two rates");
        assert_eq!(rates.rates, [2, 5]);
        assert_eq!(rates.precision_20, [1.0, 0.5]);
        assert!((rates.mean_precision_20() - 0.75).abs() < 1e-6, "{rates:?}");
        let line = rates.summary();
        assert!(line.contains("mean precision@20 0.750"), "{line}");
        assert!(
            line.ends_with("lowest 0.500, at --detect-every 5"),
            "{line}"
        );
        assert_eq!(rates.to_json()["detect_every"], serde_json::json!([2, 5]));
        // one rate: no mean to report
        assert!(parse(&[]).lock_rates(&report).is_none());
    }
}
