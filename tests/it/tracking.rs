//! Tracking across crates: the synthetic suite exported as an OTB folder, read back
//! through the frame sources, evaluated through `seatrack eval`'s library, and the
//! clear errors for sources that cannot be read.

use std::path::{Path, PathBuf};
use std::time::Duration;

use seatrack_edge::eval::metrics::PRECISION_THRESHOLDS;
use seatrack_edge::eval::{EvalSequence, Report, TrackerSpec, evaluate};
use seatrack_edge::vision::source::otb::parse_ground_truth;
use seatrack_edge::vision::source::{
    OtbError, OtbSequence, SourceError, SourceSpec, export_scenario,
};
use seatrack_edge::vision::synthetic::scenarios;
use seatrack_edge::vision::tracking::TrackerKind;

struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("seatrack-it-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("create a temp dir");
        Self(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn export(dir: &Path, name: &str, frames: u32) {
    let s = scenarios::by_name(name).expect("shipped scenario");
    export_scenario(&s, dir, frames).expect("export the scenario as OTB");
}

#[test]
fn an_exported_scenario_evaluates_through_the_otb_reader() {
    let tmp = TempDir::new("otb-eval");
    let dir = tmp.0.join("fog");
    export(&dir, "fog", 40);
    let seq = OtbSequence::open(&dir).expect("a valid OTB folder");
    assert_eq!(seq.len(), 40);
    assert!(seq.has_depth());
    let frame = seq.frame(3).expect("frame 4");
    assert_eq!((frame.width(), frame.height()), (640, 480));
    assert!(frame.depth.is_some());
    // The file is 1-based (OTB); read back, the boxes are the rendered 0-based ones.
    let (_, truths) = scenarios::by_name("fog")
        .expect("shipped scenario")
        .render(3)
        .expect("render frame 3");
    let drawn = truths[scenarios::TARGET_INDEX]
        .bbox_in_image
        .expect("fog's target is in view");
    let read = seq.truth[3].expect("a box on frame 3");
    for (a, b) in [
        (read.x, drawn.x),
        (read.y, drawn.y),
        (read.width, drawn.width),
        (read.height, drawn.height),
    ] {
        assert!((a - b).abs() < 0.01, "read {read:?}, drawn {drawn:?}");
    }

    let initial_truth = seq.truth[0].expect("a box on the initial frame");
    let trackers = [
        TrackerSpec::of(TrackerKind::CamShiftKalman),
        TrackerSpec::of(TrackerKind::Kcf),
    ];
    let mut frames_seen = 0;
    let result = evaluate(&[EvalSequence::Otb(seq)], &trackers, |_| frames_seen += 1)
        .expect("evaluation runs");
    assert_eq!(frames_seen, 40, "one progress tick per frame");
    let report = Report::new(&result);
    let summary = report.summary_json();
    for tracker in ["camshift-kalman", "kcf"] {
        let overall = &summary["overall"][tracker];
        let p = overall["precision_20"]
            .as_f64()
            .expect("precision_20 is a number");
        assert!(
            p >= 0.9,
            "{tracker}: precision@20 {p} on 40 frames of fog read back from JPEG"
        );
        assert!(
            overall["success_auc"].as_f64().is_some() && overall["ms_per_frame"].as_f64().is_some()
        );
        assert_eq!(
            summary["sequences"]["fog"][tracker]["precision_20"],
            overall["precision_20"]
        );
    }
    assert_eq!(report.overall_precision[0].len(), PRECISION_THRESHOLDS);

    let out = tmp.0.join("report");
    let written = report.write(&out).expect("report written");
    for f in [
        "summary.json",
        "table.md",
        "precision.png",
        "precision.svg",
        "success.png",
        "success.svg",
    ] {
        assert!(
            written.contains(&out.join(f)) && out.join(f).is_file(),
            "{f} missing"
        );
    }
    // The results files: every frame's box, in the ground truth's own format, so the
    // reader reads them back; the initial frame's box is the one the tracker was given.
    for tracker in ["camshift-kalman", "kcf"] {
        let path = out.join("results/fog").join(format!("{tracker}.txt"));
        assert!(written.contains(&path), "{} not written", path.display());
        let text = std::fs::read_to_string(&path).expect("a results file");
        let boxes = parse_ground_truth(&path, &text).expect("results read as ground truth");
        assert_eq!(boxes.len(), 40, "{tracker}: one line per frame");
        let first = boxes[0].expect("a box on the initial frame");
        assert!(
            first.iou(&initial_truth) > 0.99,
            "{tracker}: {first:?} vs {initial_truth:?}"
        );
    }
}

#[test]
fn malformed_otb_folders_are_clear_errors() {
    let tmp = TempDir::new("otb-bad");
    let good = tmp.0.join("good");
    export(&good, "dusk", 3);

    let missing = tmp.0.join("missing");
    assert!(matches!(
        OtbSequence::open(&missing),
        Err(OtbError::NotADirectory { .. })
    ));

    let no_img = tmp.0.join("no_img");
    std::fs::create_dir_all(&no_img).unwrap();
    std::fs::copy(
        good.join("groundtruth_rect.txt"),
        no_img.join("groundtruth_rect.txt"),
    )
    .unwrap();
    assert!(matches!(
        OtbSequence::open(&no_img),
        Err(OtbError::NoImages { .. })
    ));

    let copy = |name: &str| {
        let dir = tmp.0.join(name);
        std::fs::create_dir_all(dir.join("img")).unwrap();
        for i in 1..=3 {
            let f = format!("{i:04}.jpg");
            std::fs::copy(good.join("img").join(&f), dir.join("img").join(&f)).unwrap();
        }
        dir
    };
    let no_gt = copy("no_gt");
    assert!(matches!(
        OtbSequence::open(&no_gt),
        Err(OtbError::NoGroundTruth { .. })
    ));

    let bad_line = copy("bad_line");
    std::fs::write(
        bad_line.join("groundtruth_rect.txt"),
        "1,2,3,4\n1,2,three,4\n1,2,3,4\n",
    )
    .unwrap();
    let err = OtbSequence::open(&bad_line).unwrap_err();
    assert!(matches!(err, OtbError::BadLine { line: 2, .. }), "{err}");

    let short = copy("short");
    std::fs::write(short.join("groundtruth_rect.txt"), "1 2 3 4\n1 2 3 4\n").unwrap();
    let err = OtbSequence::open(&short).unwrap_err();
    assert!(
        matches!(
            err,
            OtbError::CountMismatch {
                images: 3,
                boxes: 2,
                ..
            }
        ),
        "{err}"
    );

    let hidden = copy("hidden");
    std::fs::write(
        hidden.join("groundtruth_rect.txt"),
        "NaN,NaN,NaN,NaN\n1,2,3,4\n1,2,3,4\n",
    )
    .unwrap();
    assert!(matches!(
        OtbSequence::open(&hidden),
        Err(OtbError::NoInitialBox { .. })
    ));

    let broken = copy("broken");
    std::fs::copy(
        good.join("groundtruth_rect.txt"),
        broken.join("groundtruth_rect.txt"),
    )
    .unwrap();
    std::fs::write(broken.join("img").join("0002.jpg"), b"not a jpeg").unwrap();
    let seq = OtbSequence::open(&broken).expect("the listing is fine");
    assert!(seq.frame(0).is_ok());
    let err = seq.frame(1).unwrap_err();
    assert!(
        matches!(err, SourceError::Otb(OtbError::BadImage { .. })),
        "{err}"
    );
}

#[test]
fn unopenable_sources_are_clear_errors_not_hangs() {
    let tmp = TempDir::new("sources");
    let timeout = Duration::from_secs(5);
    let err = SourceSpec::parse("/no/such/clip.mp4")
        .open(timeout)
        .unwrap_err();
    assert!(matches!(err, SourceError::NotFound { .. }), "{err}");
    let err = SourceSpec::parse("/dev/video97").open(timeout).unwrap_err();
    assert!(matches!(err, SourceError::NotFound { .. }), "{err}");
    let err = SourceSpec::parse("depth:/dev/video98")
        .open(timeout)
        .unwrap_err();
    assert!(matches!(err, SourceError::NotFound { .. }), "{err}");

    let garbage = tmp.0.join("clip.mp4");
    std::fs::write(&garbage, vec![0x5au8; 4096]).unwrap();
    let err = SourceSpec::File(garbage).open(timeout).unwrap_err();
    assert!(matches!(err, SourceError::UnreadableVideo { .. }), "{err}");

    // A pipeline naming an element that does not exist: an error within the timeout.
    let err = SourceSpec::parse("nosuchgstelement ! appsink")
        .open(timeout)
        .unwrap_err();
    assert!(
        matches!(
            err,
            SourceError::CannotOpen { .. }
                | SourceError::OpenTimeout { .. }
                | SourceError::OpenCv(_)
        ),
        "{err}"
    );
    let err = SourceSpec::parse("sim:no_such_scenario")
        .open(timeout)
        .unwrap_err();
    assert!(matches!(err, SourceError::UnknownScenario(_)), "{err}");
}

/// The robot's lock as `seatrack eval --trackers lock` runs it, on a scenario read back
/// from an OTB folder with the synthetic-sea model: the operator's box picks the
/// detector's candidate under it and the lock follows the target; a box on empty sea
/// matches no candidate and becomes a region lock.
#[test]
fn the_lock_tracker_picks_the_candidate_under_the_operators_box_and_follows_it() {
    use seatrack_edge::config::DetectorSection;
    use seatrack_edge::eval::lock::{FirstLock, LockSettings, LockTracker};
    use seatrack_edge::vision::core::REGION_ID_BASE;
    use seatrack_edge::vision::geometry::BBox;
    use seatrack_edge::vision::tracking::Tracker;

    let tmp = TempDir::new("otb-lock");
    let dir = tmp.0.join("fast_motion");
    export(&dir, "fast_motion", 60);
    let seq = OtbSequence::open(&dir).expect("a valid OTB folder");
    // The synthetic-sea model: these are synthetic frames, though read from an OTB folder.
    let sea_model = seatrack_edge::config::default_model_path();
    let settings = LockSettings {
        detector: DetectorSection::default()
            .choice(Some(&sea_model), &SourceSpec::Otb(dir.clone())),
        detect_every: 5,
    };
    let mut lock = LockTracker::open(&settings).expect("the synthetic-sea model loads");
    let first = seq.frame(0).expect("frame 1");
    let truth = seq.truth[0].expect("the target is visible in frame 1");
    lock.init(&first, truth).expect("the lock starts");
    assert!(
        matches!(lock.first_lock(), Some(FirstLock::Candidate(_))),
        "{:?}",
        lock.first_lock()
    );
    let mut on_target = 0;
    for index in 1..seq.len() {
        let frame = seq.frame(index).expect("frame");
        let estimate = lock.update(&frame).expect("update");
        if let (Some(b), Some(t)) = (estimate.bbox_in_image, seq.truth[index]) {
            on_target += usize::from(b.center_distance(&t) <= 20.0);
        }
    }
    // Rendered frames give 0.99 over the whole 300-frame scenario; here 60 frames
    // re-read from JPEG, the lock's first tracker starting on a tentative candidate.
    assert!(
        on_target * 10 >= (seq.len() - 1) * 8,
        "within 20 px of the target in {on_target} of {} frames",
        seq.len() - 1
    );

    let mut region = LockTracker::open(&settings).expect("the model loads");
    let sea = BBox::new(20.0, 400.0, 40.0, 30.0);
    assert!(
        sea.iou(&truth) == 0.0,
        "the sea box is away from the target"
    );
    region.init(&first, sea).expect("a region lock starts");
    assert_eq!(region.first_lock(), Some(FirstLock::Region(REGION_ID_BASE)));
}

/// `seatrack eval`'s arguments, parsed as the CLI parses them.
#[derive(clap::Parser)]
pub(crate) struct EvalCli {
    #[command(flatten)]
    pub(crate) args: seatrack_edge::eval::TrackerEvalArgs,
}

/// `seatrack eval --trackers lock --detect-every 2,5` runs the whole lock once per
/// detector rate, as `lock@2` and `lock@5`, and writes their mean over the rates.
#[test]
fn the_lock_at_several_detector_rates_reports_each_and_their_mean() {
    use clap::Parser as _;

    let tmp = TempDir::new("lock-rates");
    let out = tmp.0.join("out");
    let cli = EvalCli::try_parse_from([
        "eval",
        "--suite",
        "synthetic",
        "--scenarios",
        "fast_motion",
        "--max-frames",
        "40",
        "--trackers",
        "lock",
        "--detect-every",
        "2,5",
        "--out",
        out.to_str().unwrap(),
    ])
    .expect("eval arguments");
    let reports = seatrack_edge::eval::cli::run(&cli.args).expect("the eval runs");
    assert_eq!(reports[0].trackers, ["lock@2", "lock@5"]);
    let read = |name: &str| -> serde_json::Value {
        let path = out.join(name);
        let text =
            std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        serde_json::from_str(&text).expect("JSON")
    };
    let summary = read("summary.json");
    let rates = read("lock_rates.json");
    assert_eq!(rates["detect_every"], serde_json::json!([2, 5]));
    let at = |label: &str| summary["overall"][label]["precision_20"].as_f64().unwrap();
    let mean = rates["mean_precision_20"].as_f64().unwrap();
    assert!(
        (mean - (at("lock@2") + at("lock@5")) / 2.0).abs() < 1e-3,
        "{rates} against {summary}"
    );
    // the lock follows the target at both rates on this scenario's first frames
    assert!(at("lock@2") > 0.5 && at("lock@5") > 0.5, "{summary}");
}
