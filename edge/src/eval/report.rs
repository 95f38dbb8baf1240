//! The evaluation's outputs: `summary.json` (the shape scripts rely on), a Markdown
//! table, and the precision and success plots, overall and per sequence.

use std::path::{Path, PathBuf};

use serde_json::{Map, Value, json};

use super::metrics::{Scores, TrackRecord, mean_curve, precision_curve, success_curve};
#[cfg(feature = "plots")]
use super::plot::{Curve, PlotError, PlotKind, write_plot};
use super::run::EvalResult;
use crate::vision::geometry::BBox;
use crate::vision::source::otb::format_results;

/// The error for an I/O failure on `path`, for `map_err`.
fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError {
    let path = path.to_path_buf();
    move |source| ReportError::Io { path, source }
}

/// `v` rounded to `digits` decimals, as the reports' JSON gives scores.
pub(super) fn rounded(v: f64, digits: i32) -> f64 {
    let f = 10f64.powi(digits);
    (v * f).round() / f
}

/// Writes `value` to `path` as pretty JSON with a final newline (every JSON file
/// of a report: `summary.json`, `ablation.json`, `lock_rates.json`).
pub(super) fn write_json(path: &Path, value: &Value) -> std::io::Result<()> {
    let text = serde_json::to_string_pretty(value).unwrap_or_default();
    std::fs::write(path, text + "\n")
}

/// A sequence or tracker name as a file name: anything but letters, digits, `-`
/// and `_` becomes `_` (an OTB folder's name is the user's).
fn file_name(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The scores of one evaluation, ready to write.
#[derive(Debug, Clone)]
pub struct Report {
    pub trackers: Vec<String>,
    /// Per sequence: its name and each tracker's scores.
    pub sequences: Vec<(String, Vec<Scores>)>,
    /// Each tracker over all sequences, pooled over every frame of them (a long
    /// sequence weighs by its length), the median time over all frames.
    pub overall: Vec<Scores>,
    /// Each tracker's (precision@20, success AUC) read from the per-sequence curves
    /// averaged over sequences (the OTB toolkit's overall plot, every sequence
    /// weighing the same).
    pub sequence_mean: Vec<(f32, f32)>,
    pub overall_precision: Vec<Vec<f32>>,
    pub overall_success: Vec<Vec<f32>>,
    /// Per sequence (in `sequences`' order), each tracker's box on every frame.
    pub boxes: Vec<Vec<Vec<Option<BBox>>>>,
    /// Read by the per-sequence plots only.
    #[cfg_attr(not(feature = "plots"), allow(dead_code))]
    per_sequence_curves: Vec<SequenceCurves>,
}

/// One sequence's (precision, success) curves, one curve per tracker.
type SequenceCurves = (Vec<Vec<f32>>, Vec<Vec<f32>>);

impl Report {
    pub fn new(result: &EvalResult) -> Self {
        let n = result.trackers.len();
        let mut sequences = Vec::new();
        let mut per_sequence_curves = Vec::new();
        let mut all = vec![TrackRecord::default(); n];
        let mut precision_curves: Vec<Vec<Vec<f32>>> = vec![Vec::new(); n];
        let mut success_curves: Vec<Vec<Vec<f32>>> = vec![Vec::new(); n];
        for seq in &result.sequences {
            let scores = seq.records.iter().map(Scores::of).collect();
            let p: Vec<Vec<f32>> = seq
                .records
                .iter()
                .map(|r| precision_curve(&r.center_errors))
                .collect();
            let s: Vec<Vec<f32>> = seq.records.iter().map(|r| success_curve(&r.ious)).collect();
            for k in 0..n {
                all[k].extend(&seq.records[k]);
                precision_curves[k].push(p[k].clone());
                success_curves[k].push(s[k].clone());
            }
            sequences.push((seq.name.clone(), scores));
            per_sequence_curves.push((p, s));
        }
        let sequence_mean = (0..n)
            .map(|k| {
                let p = mean_curve(&precision_curves[k]);
                let s = mean_curve(&success_curves[k]);
                (
                    p.get(super::metrics::PRECISION_AT_PX)
                        .copied()
                        .unwrap_or(0.0),
                    super::metrics::auc(&s),
                )
            })
            .collect();
        let overall_precision: Vec<Vec<f32>> = all
            .iter()
            .map(|r| precision_curve(&r.center_errors))
            .collect();
        let overall_success: Vec<Vec<f32>> = all.iter().map(|r| success_curve(&r.ious)).collect();
        let overall = all.iter().map(Scores::of).collect();
        Self {
            trackers: result.trackers.clone(),
            sequences,
            overall,
            sequence_mean,
            overall_precision,
            overall_success,
            per_sequence_curves,
            boxes: result
                .sequences
                .iter()
                .map(|seq| seq.records.iter().map(|r| r.boxes.clone()).collect())
                .collect(),
        }
    }

    fn scores_json(s: &Scores) -> Value {
        let mean = if s.mean_center_error.is_finite() {
            json!(rounded(f64::from(s.mean_center_error), 2))
        } else {
            Value::Null
        };
        json!({
            "precision_20": rounded(f64::from(s.precision_20), 4),
            "success_auc": rounded(f64::from(s.success_auc), 4),
            "ms_per_frame": rounded(s.ms_per_frame, 4),
            "mean_ms_per_frame": rounded(s.mean_ms_per_frame, 4),
            "p99_ms_per_frame": rounded(s.p99_ms_per_frame, 4),
            "mean_center_error": mean,
            "frames_lost": s.frames_lost,
            "frames_scored": s.frames_scored,
        })
    }

    /// `{"overall": {tracker: {...}}, "sequences": {sequence: {tracker: {...}}}}`.
    pub fn summary_json(&self) -> Value {
        let mut overall = Map::new();
        for ((t, s), (p, a)) in self
            .trackers
            .iter()
            .zip(&self.overall)
            .zip(&self.sequence_mean)
        {
            let mut v = Self::scores_json(s);
            v["sequence_mean_precision_20"] = json!(rounded(f64::from(*p), 4));
            v["sequence_mean_success_auc"] = json!(rounded(f64::from(*a), 4));
            overall.insert(t.clone(), v);
        }
        let mut sequences = Map::new();
        for (name, scores) in &self.sequences {
            let mut m = Map::new();
            for (t, s) in self.trackers.iter().zip(scores) {
                m.insert(t.clone(), Self::scores_json(s));
            }
            sequences.insert(name.clone(), Value::Object(m));
        }
        json!({ "overall": overall, "sequences": sequences })
    }

    /// The Markdown table: one row per sequence and tracker, then the overall rows.
    pub fn markdown(&self) -> String {
        let mut out = String::from(
            "| sequence | tracker | precision@20px | success AUC | mean centre error (px) | frames lost | median ms/frame |\n|---|---|---:|---:|---:|---:|---:|\n",
        );
        let row = |out: &mut String, seq: &str, tracker: &str, s: &Scores, bold: bool| {
            let b = if bold { "**" } else { "" };
            let mean = if s.mean_center_error.is_finite() {
                format!("{:.1}", s.mean_center_error)
            } else {
                "-".into()
            };
            out.push_str(&format!(
                "| {b}{seq}{b} | {b}{tracker}{b} | {b}{:.3}{b} | {b}{:.3}{b} | {mean} | {} | {:.3} |\n",
                s.precision_20, s.success_auc, s.frames_lost, s.ms_per_frame
            ));
        };
        for (name, scores) in &self.sequences {
            for (t, s) in self.trackers.iter().zip(scores) {
                row(&mut out, name, t, s, false);
            }
        }
        for (t, s) in self.trackers.iter().zip(&self.overall) {
            row(&mut out, "overall", t, s, true);
        }
        out
    }

    /// The overall rows only (for the README).
    pub fn markdown_overall(&self) -> String {
        let mut out = String::from(
            "| tracker | precision@20px | success AUC | mean centre error (px) | frames lost | median ms/frame |\n|---|---:|---:|---:|---:|---:|\n",
        );
        for (t, s) in self.trackers.iter().zip(&self.overall) {
            let mean = if s.mean_center_error.is_finite() {
                format!("{:.1}", s.mean_center_error)
            } else {
                "-".into()
            };
            out.push_str(&format!(
                "| {t} | {:.3} | {:.3} | {mean} | {} | {:.3} |\n",
                s.precision_20, s.success_auc, s.frames_lost, s.ms_per_frame
            ));
        }
        out
    }

    /// Writes `summary.json`, `table.md`, `precision.{png,svg}`, `success.{png,svg}`
    /// and per-sequence plots under `sequences/`; returns the files written.
    pub fn write(&self, out: &Path) -> Result<Vec<PathBuf>, ReportError> {
        std::fs::create_dir_all(out).map_err(io(out))?;
        let mut written = Vec::new();
        let summary = out.join("summary.json");
        write_json(&summary, &self.summary_json()).map_err(io(&summary))?;
        written.push(summary);
        let table = out.join("table.md");
        std::fs::write(&table, self.markdown()).map_err(io(&table))?;
        written.push(table);

        written.extend(self.write_results(out)?);
        written.extend(self.write_plots(out)?);
        Ok(written)
    }

    /// Every tracker's boxes on every frame, as the OTB toolkit's results files:
    /// `results/<sequence>/<tracker>.txt`, one `x,y,w,h` line per frame (1-based,
    /// `0,0,0,0` where it gave no box), readable by the ground-truth reader.
    fn write_results(&self, out: &Path) -> Result<Vec<PathBuf>, ReportError> {
        let mut written = Vec::new();
        for ((sequence, _), per_tracker) in self.sequences.iter().zip(&self.boxes) {
            let dir = out.join("results").join(file_name(sequence));
            std::fs::create_dir_all(&dir).map_err(io(&dir))?;
            for (tracker, boxes) in self.trackers.iter().zip(per_tracker) {
                let path = dir.join(format!("{}.txt", file_name(tracker)));
                std::fs::write(&path, format_results(boxes)).map_err(io(&path))?;
                written.push(path);
            }
        }
        Ok(written)
    }

    /// The precision and success plots, overall and per sequence (`plots` feature).
    #[cfg(feature = "plots")]
    fn write_plots(&self, out: &Path) -> Result<Vec<PathBuf>, ReportError> {
        let mut written = Vec::new();
        let curves = |values: &[Vec<f32>]| -> Vec<Curve> {
            self.trackers
                .iter()
                .zip(values)
                .map(|(t, v)| Curve {
                    label: t.clone(),
                    values: v.clone(),
                })
                .collect()
        };
        let n = self.sequences.len();
        written.extend(write_plot(
            out,
            "precision",
            PlotKind::Precision,
            &format!("Precision plots of OPE ({n} sequences)"),
            &curves(&self.overall_precision),
        )?);
        written.extend(write_plot(
            out,
            "success",
            PlotKind::Success,
            &format!("Success plots of OPE ({n} sequences)"),
            &curves(&self.overall_success),
        )?);
        let seq_dir = out.join("sequences");
        std::fs::create_dir_all(&seq_dir).map_err(io(&seq_dir))?;
        for ((name, _), (p, s)) in self.sequences.iter().zip(&self.per_sequence_curves) {
            let safe = file_name(name);
            written.extend(write_plot(
                &seq_dir,
                &format!("{safe}_precision"),
                PlotKind::Precision,
                &format!("Precision: {name}"),
                &curves(p),
            )?);
            written.extend(write_plot(
                &seq_dir,
                &format!("{safe}_success"),
                PlotKind::Success,
                &format!("Success: {name}"),
                &curves(s),
            )?);
        }
        Ok(written)
    }

    /// The robot's slim build has no plotting library: the numbers only.
    #[cfg(not(feature = "plots"))]
    fn write_plots(&self, _out: &Path) -> Result<Vec<PathBuf>, ReportError> {
        tracing::info!(
            "plots not written: this build has no `plots` feature (the robot's slim edge)"
        );
        Ok(Vec::new())
    }
}

/// Why the report could not be written.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    #[cfg(feature = "plots")]
    Plot(#[from] PlotError),
}
