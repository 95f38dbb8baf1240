//! Labelled detector data from the synthetic renderer: random seeded sea scenes with
//! targets (person, life ring, buoy, boat, debris) and distractors (foam, glare, wave
//! crests, dark blobs), written as letterboxed PNGs with YOLO-format labels for
//! `tools/train-detector`, and served in memory to `seatrack eval detector`.
//!
//! There is one renderer (`vision::synthetic`): the tracking suite, the training data
//! and the evaluation all draw through it. Scene `index` of a dataset with seed `seed`
//! is a pure function of the two, so a held-out set is just another seed.

use std::io::Write;
use std::path::{Path, PathBuf};

use opencv::core::{Mat, Vector};
use opencv::imgcodecs;

use super::detect::{Letterbox, PrepareError, letterbox_bgr};
use super::geometry::BBox;
use super::synthetic::{
    self, Camera, CameraPose, Lighting, ObjectClass, Path as ScenePath, RenderError, Scene,
    SceneObject, SeaState,
};

/// An object is labelled (and must be found) when at least this fraction of it is
/// seen; less visible targets are "difficult": unlabelled, and ignored by the
/// evaluation (finding one is neither a hit nor a false alarm).
pub const MIN_LABELLED_VISIBLE: f32 = 0.5;
/// ... and when its box is at least this many image pixels on its shorter side.
pub const MIN_LABELLED_SIDE_PX: f32 = 8.0;
/// Default model input size the datasets are letterboxed to (the 640x480 camera
/// halved: no bars, exact 2:1 area resampling).
pub const DEFAULT_INPUT_W: u32 = 320;
pub const DEFAULT_INPUT_H: u32 = 240;
/// Seed of the held-out evaluation set (training uses small seeds).
pub const DEFAULT_EVAL_SEED: u64 = 1_000_000;

/// The detector's classes, in class-index order: the renderer's target classes.
pub fn class_names() -> Vec<String> {
    ObjectClass::TARGETS
        .iter()
        .map(|c| c.name().to_owned())
        .collect()
}

/// One ground-truth target in a sample.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelledBox {
    /// Index into [`class_names`].
    pub class_id: usize,
    /// Image pixels of the rendered frame.
    pub bbox_in_image: BBox,
    /// Too occluded or too small to be required (see [`MIN_LABELLED_VISIBLE`]).
    pub difficult: bool,
}

/// One rendered image with its ground truth.
#[derive(Debug)]
pub struct Sample {
    /// The full BGR frame (640x480).
    pub image: Mat,
    pub objects: Vec<LabelledBox>,
}

/// Why a dataset could not be made.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("rendering failed: {0}")]
    Render(#[from] RenderError),
    #[error("letterboxing failed: {0}")]
    Letterbox(#[from] PrepareError),
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("writing {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("could not encode {0} as PNG")]
    Encode(PathBuf),
    #[error("input size {width}x{height} must be positive multiples of 8")]
    InputSize { width: u32, height: u32 },
}

/// SplitMix64 as a stream: small, seeded, and the same on every machine.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Rng {
        Rng(synthetic::splitmix64(seed))
    }
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        synthetic::splitmix64(self.0)
    }
    /// Uniform in [lo, hi).
    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        let unit = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * unit
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
}

/// Range of distances (metres) at which each target class is placed: near enough to
/// be at least about 10 pixels wide in the 640-pixel frame.
fn distance_range_m(class: ObjectClass) -> (f32, f32) {
    match class {
        ObjectClass::Person => (3.0, 22.0),
        ObjectClass::LifeRing => (3.0, 28.0),
        ObjectClass::Buoy => (3.0, 25.0),
        ObjectClass::Boat => (10.0, 70.0),
        ObjectClass::Debris => (3.0, 32.0),
        _ => (3.0, 40.0),
    }
}

/// The random scene, camera pose and frame index of sample `index` of the dataset
/// seeded `seed`.
pub fn random_scene(seed: u64, index: u64) -> (Scene, CameraPose, u32) {
    let mut rng = Rng::new(seed ^ synthetic::splitmix64(index.wrapping_add(0x5EA7_0000)));
    let mut scene = Scene::new(rng.next_u64());
    let weather = rng.range(0.0, 1.0);
    scene.lighting = if weather < 0.55 {
        Lighting::day()
    } else if weather < 0.78 {
        Lighting {
            fog_visibility_m: Some(rng.range(25.0, 70.0)),
            ..Lighting::fog()
        }
    } else {
        Lighting {
            brightness: rng.range(0.4, 0.7),
            ..Lighting::dusk()
        }
    };
    scene.lighting.sun_azimuth_deg += rng.range(-60.0, 60.0);
    scene.lighting.glare *= rng.range(0.3, 1.3);
    scene.sea = SeaState {
        roughness: rng.range(0.3, 1.6),
        wavelength_m: rng.range(2.0, 5.0),
        direction_deg: rng.range(0.0, 360.0),
    };
    scene.camera = Camera {
        noise_sigma: rng.range(1.5, 5.0),
        ..Camera::default()
    };
    let pose = CameraPose {
        height_m: rng.range(0.6, 2.0),
        yaw_deg: rng.range(-180.0, 180.0),
        pitch_deg: rng.range(-14.0, -4.0),
        roll_deg: rng.range(-8.0, 8.0),
        ..CameraPose::default()
    };
    let place = |rng: &mut Rng, class: ObjectClass, (near, far): (f32, f32)| {
        let distance = rng.range(near, far);
        let bearing = (pose.yaw_deg + rng.range(-30.0, 30.0)).to_radians();
        let size = class.nominal_size_m() * rng.range(0.8, 1.25);
        SceneObject::new(
            class,
            ScenePath::fixed(distance * bearing.sin(), distance * bearing.cos()),
        )
        .with_size(size)
        .with_bob(rng.range(0.0, 0.12))
    };
    let targets = 1 + rng.below(4);
    for _ in 0..targets {
        let class = ObjectClass::TARGETS[rng.below(ObjectClass::TARGETS.len())];
        let object = place(&mut rng, class, distance_range_m(class));
        scene.objects.push(object);
    }
    let distractors = rng.below(4);
    for _ in 0..distractors {
        let class = ObjectClass::DISTRACTORS[rng.below(ObjectClass::DISTRACTORS.len())];
        let object = place(&mut rng, class, distance_range_m(class));
        scene.objects.push(object);
    }
    let frame_index = rng.below(3000) as u32;
    (scene, pose, frame_index)
}

/// Renders sample `index` of the dataset seeded `seed`, with its ground truth.
pub fn sample(seed: u64, index: u64) -> Result<Sample, DatasetError> {
    let (scene, pose, frame_index) = random_scene(seed, index);
    let (frame, truths) = synthetic::render(&scene, &pose, frame_index)?;
    let objects = truths
        .iter()
        .filter(|t| t.class.is_target())
        .filter_map(|t| {
            let b = t.bbox_in_image?;
            let class_id = ObjectClass::TARGETS.iter().position(|&c| c == t.class)?;
            let difficult = t.visible_fraction < MIN_LABELLED_VISIBLE
                || b.width.min(b.height) < MIN_LABELLED_SIDE_PX;
            Some(LabelledBox {
                class_id,
                bbox_in_image: b,
                difficult,
            })
        })
        .collect();
    Ok(Sample {
        image: frame.color,
        objects,
    })
}

/// YOLO label lines (`class cx cy w h`, fractions of the letterboxed input) of the
/// labelled (not difficult) objects; difficult ones in a second list.
pub fn yolo_lines(objects: &[LabelledBox], geometry: &Letterbox) -> (String, String) {
    let (mut labels, mut difficult) = (String::new(), String::new());
    for o in objects {
        let b = geometry.to_input(&o.bbox_in_image);
        let (w, h) = (geometry.input_w as f32, geometry.input_h as f32);
        let line = format!(
            "{} {:.6} {:.6} {:.6} {:.6}\n",
            o.class_id,
            (b.x + b.width / 2.0) / w,
            (b.y + b.height / 2.0) / h,
            b.width / w,
            b.height / h
        );
        if o.difficult {
            difficult.push_str(&line)
        } else {
            labels.push_str(&line)
        }
    }
    (labels, difficult)
}

/// `seatrack dataset`: writes a labelled synthetic dataset for the detector.
#[derive(Debug, Clone, clap::Args)]
pub struct DatasetArgs {
    /// Folder to write (images/, labels/, difficult/, classes.names, dataset.json)
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Number of images
    #[arg(long, default_value_t = 1000)]
    pub count: u64,
    /// Dataset seed: the same seed gives the same images, another seed a disjoint set
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Width of the model input the images are letterboxed to (multiple of 8)
    #[arg(long, default_value_t = DEFAULT_INPUT_W)]
    pub width: u32,
    /// Height of the model input (multiple of 8)
    #[arg(long, default_value_t = DEFAULT_INPUT_H)]
    pub height: u32,
}

/// What [`write_dataset`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSummary {
    pub images: u64,
    pub labelled: u64,
    pub difficult: u64,
    pub per_class: Vec<u64>,
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    let io = |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = std::fs::File::create(path).map_err(io)?;
    file.write_all(bytes).map_err(io)
}

/// Writes the dataset; `progress` is called after each image with the count done.
pub fn write_dataset(
    args: &DatasetArgs,
    mut progress: impl FnMut(u64),
) -> Result<DatasetSummary, DatasetError> {
    if args.width == 0
        || args.height == 0
        || !args.width.is_multiple_of(8)
        || !args.height.is_multiple_of(8)
    {
        return Err(DatasetError::InputSize {
            width: args.width,
            height: args.height,
        });
    }
    for sub in ["images", "labels", "difficult"] {
        let dir = args.out.join(sub);
        std::fs::create_dir_all(&dir).map_err(|source| DatasetError::Io {
            path: dir.clone(),
            source,
        })?;
    }
    let names = class_names();
    let mut summary = DatasetSummary {
        images: 0,
        labelled: 0,
        difficult: 0,
        per_class: vec![0; names.len()],
    };
    let png_params: Vector<i32> = Vector::from_slice(&[imgcodecs::IMWRITE_PNG_COMPRESSION, 1]);
    for index in 0..args.count {
        let s = sample(args.seed, index)?;
        let (boxed, geometry) = letterbox_bgr(&s.image, args.width, args.height)?;
        let stem = format!("{index:06}");
        let image_path = args.out.join("images").join(format!("{stem}.png"));
        let mut png = Vector::<u8>::new();
        if !imgcodecs::imencode(".png", &boxed, &mut png, &png_params)? {
            return Err(DatasetError::Encode(image_path));
        }
        write_file(&image_path, png.as_slice())?;
        let (labels, difficult) = yolo_lines(&s.objects, &geometry);
        write_file(
            &args.out.join("labels").join(format!("{stem}.txt")),
            labels.as_bytes(),
        )?;
        write_file(
            &args.out.join("difficult").join(format!("{stem}.txt")),
            difficult.as_bytes(),
        )?;
        for o in &s.objects {
            if o.difficult {
                summary.difficult += 1;
            } else {
                summary.labelled += 1;
                summary.per_class[o.class_id] += 1;
            }
        }
        summary.images += 1;
        progress(summary.images);
    }
    write_file(
        &args.out.join("classes.names"),
        (names.join("\n") + "\n").as_bytes(),
    )?;
    let meta = serde_json::json!({
        "source": "seatrack synthetic renderer (edge::vision::synthetic) via `seatrack dataset`",
        "seed": args.seed,
        "count": args.count,
        "input_width": args.width,
        "input_height": args.height,
        "camera": [synthetic::DEFAULT_WIDTH, synthetic::DEFAULT_HEIGHT],
        "classes": names,
        "label_format": "labels/NNNNNN.txt: class cx cy w h, fractions of the letterboxed image; \
                         difficult/: the same for targets under the visibility or size bar",
        "min_labelled_visible": MIN_LABELLED_VISIBLE,
        "min_labelled_side_px": MIN_LABELLED_SIDE_PX,
        "labelled": summary.labelled,
        "difficult": summary.difficult,
    });
    let text = serde_json::to_string_pretty(&meta).unwrap_or_default();
    write_file(&args.out.join("dataset.json"), text.as_bytes())?;
    Ok(summary)
}

/// `seatrack dataset` with a progress bar and a summary line.
pub fn run(args: &DatasetArgs) -> Result<DatasetSummary, DatasetError> {
    let bar = indicatif::ProgressBar::new(args.count);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{bar:40}] {pos}/{len} images, {per_sec}, eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_prefix("rendering");
    let summary = write_dataset(args, |done| bar.set_position(done))?;
    bar.finish_and_clear();
    let names = class_names();
    let per_class: Vec<String> = names
        .iter()
        .zip(&summary.per_class)
        .map(|(n, c)| format!("{n} {c}"))
        .collect();
    println!(
        "wrote {} images to {} ({}x{}, seed {}): {} labelled targets ({}), {} difficult",
        summary.images,
        args.out.display(),
        args.width,
        args.height,
        args.seed,
        summary.labelled,
        per_class.join(", "),
        summary.difficult
    );
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use opencv::prelude::*;

    use super::*;

    #[test]
    fn samples_are_deterministic_and_seeds_differ() {
        let a = sample(7, 3).unwrap();
        let b = sample(7, 3).unwrap();
        assert_eq!(a.objects, b.objects);
        let diff = opencv::core::norm2(
            &a.image,
            &b.image,
            opencv::core::NORM_L1,
            &opencv::core::no_array(),
        )
        .unwrap();
        assert_eq!(diff, 0.0);
        let other = random_scene(8, 3);
        assert_ne!(random_scene(7, 3).0, other.0);
    }

    #[test]
    fn every_sample_has_targets_and_labels_lie_inside_the_input() {
        let mut labelled = 0;
        for index in 0..12 {
            let s = sample(1, index).unwrap();
            assert_eq!((s.image.cols(), s.image.rows()), (640, 480));
            let g = Letterbox::new(640, 480, 320, 240);
            let (labels, _) = yolo_lines(&s.objects, &g);
            for line in labels.lines() {
                let v: Vec<f32> = line.split(' ').map(|x| x.parse().unwrap()).collect();
                assert!(
                    v[0] < 5.0 && v[1..].iter().all(|x| (0.0..=1.0).contains(x)),
                    "{line}"
                );
                labelled += 1;
            }
        }
        assert!(
            labelled >= 12,
            "only {labelled} labelled targets in 12 images"
        );
    }

    #[test]
    fn writes_a_yolo_dataset() {
        let out =
            std::env::temp_dir().join(format!("seatrack-dataset-test-{}", std::process::id()));
        let args = DatasetArgs {
            out: out.clone(),
            count: 3,
            seed: 5,
            width: 160,
            height: 120,
        };
        let summary = write_dataset(&args, |_| {}).unwrap();
        assert_eq!(summary.images, 3);
        let image = imgcodecs::imread(
            out.join("images/000002.png").to_str().unwrap(),
            imgcodecs::IMREAD_COLOR,
        )
        .unwrap();
        assert_eq!((image.cols(), image.rows()), (160, 120));
        let labels = std::fs::read_to_string(out.join("labels/000000.txt")).unwrap();
        let meta = std::fs::read_to_string(out.join("dataset.json")).unwrap();
        assert!(meta.contains("\"life_ring\""));
        assert!(labels.lines().count() as u64 <= summary.labelled);
        std::fs::remove_dir_all(&out).ok();
        let bad = DatasetArgs { width: 100, ..args };
        assert!(matches!(
            write_dataset(&bad, |_| {}),
            Err(DatasetError::InputSize { .. })
        ));
    }
}
