//! OTB-format sequence folders: `img/0001.jpg...`, `groundtruth_rect.txt` with one
//! `x,y,w,h` per frame (comma-, tab- or space-separated, 1-based frames and pixels, top-left
//! corner in pixels) and optionally `depth/0001.png...` (16-bit millimetres).
//!
//! A line of `NaN`s or a box with zero width or height marks a frame where the target
//! is not visible (as UAV123 and LaSOT annotate absent targets).

use std::path::{Path, PathBuf};

use opencv::core::{CV_16UC1, Vector};
use opencv::imgcodecs;
use opencv::prelude::*;

use super::SourceError;
use crate::vision::frame::Frame;
use crate::vision::geometry::BBox;
use crate::vision::synthetic::scenarios::{Scenario, TARGET_INDEX};

/// Frame period assumed for OTB sequences (they carry no timestamps): 30 fps.
pub const OTB_FRAME_PERIOD_US: u64 = 33_333;

/// What is wrong with an OTB folder.
#[derive(Debug, thiserror::Error)]
pub enum OtbError {
    #[error("{dir}: not a directory")]
    NotADirectory { dir: PathBuf },
    #[error("{dir}: no img/ folder with .jpg or .png frames")]
    NoImages { dir: PathBuf },
    #[error("{dir}: no groundtruth_rect.txt")]
    NoGroundTruth { dir: PathBuf },
    #[error("{path}:{line}: expected four numbers x,y,w,h, got {text:?}")]
    BadLine {
        path: PathBuf,
        line: usize,
        text: String,
    },
    #[error("{dir}: groundtruth_rect.txt has {boxes} boxes but img/ has {images} frames")]
    CountMismatch {
        dir: PathBuf,
        images: usize,
        boxes: usize,
    },
    #[error("{dir}: the target is not visible in the first frame, so a tracker cannot start")]
    NoInitialBox { dir: PathBuf },
    #[error("{path}: cannot be read as an image")]
    BadImage { path: PathBuf },
    #[error(
        "{path}: depth images must be 16-bit single-channel PNGs the size of the colour frames"
    )]
    BadDepth { path: PathBuf },
    #[error("{dir}: depth/ has {depth} frames but img/ has {images}")]
    DepthCountMismatch {
        dir: PathBuf,
        images: usize,
        depth: usize,
    },
}

/// An opened OTB sequence: the list of frames and the ground truth.
#[derive(Debug, Clone)]
pub struct OtbSequence {
    pub name: String,
    pub dir: PathBuf,
    images: Vec<PathBuf>,
    depth: Option<Vec<PathBuf>>,
    /// One box per frame; `None` where the target is not visible.
    pub truth: Vec<Option<BBox>>,
}

fn image_files(dir: &Path, extensions: &[&str]) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| extensions.contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    files.sort();
    files
}

/// Parses `groundtruth_rect.txt`: four numbers per non-empty line. OTB's boxes are
/// 1-based (MATLAB: the top-left pixel is (1, 1)); the returned boxes are 0-based
/// image pixels like every other box in seatrack, so `x` and `y` lose one.
pub fn parse_ground_truth(path: &Path, text: &str) -> Result<Vec<Option<BBox>>, OtbError> {
    let mut boxes = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() {
            continue;
        }
        let bad = || OtbError::BadLine {
            path: path.to_path_buf(),
            line: i + 1,
            text: raw.chars().take(80).collect(),
        };
        let values: Vec<f32> = line
            .split(|c: char| c == ',' || c.is_whitespace())
            .filter(|t| !t.is_empty())
            .map(|t| t.parse::<f32>().map_err(|_| bad()))
            .collect::<Result<_, _>>()?;
        if values.len() != 4 {
            return Err(bad());
        }
        let b = BBox::new(values[0] - 1.0, values[1] - 1.0, values[2], values[3]);
        if values.iter().any(|v| v.is_nan()) || b.width <= 0.0 || b.height <= 0.0 {
            boxes.push(None);
        } else if !b.is_valid() {
            return Err(bad());
        } else {
            boxes.push(Some(b));
        }
    }
    Ok(boxes)
}

/// An OTB results file, the inverse of [`parse_ground_truth`]: one line per frame,
/// `x,y,w,h` 1-based, and `0,0,0,0` (no width, which the parser reads as no box)
/// for a frame without one.
pub fn format_results(boxes: &[Option<BBox>]) -> String {
    boxes
        .iter()
        .map(|bbox| match bbox.filter(|b| b.is_valid()) {
            Some(b) => format!(
                "{:.2},{:.2},{:.2},{:.2}\n",
                b.x + 1.0,
                b.y + 1.0,
                b.width,
                b.height
            ),
            None => "0,0,0,0\n".to_owned(),
        })
        .collect()
}

impl OtbSequence {
    /// Opens and checks a sequence folder (images are read lazily, frame by frame).
    pub fn open(dir: &Path) -> Result<Self, OtbError> {
        if !dir.is_dir() {
            return Err(OtbError::NotADirectory {
                dir: dir.to_path_buf(),
            });
        }
        let images = image_files(&dir.join("img"), &["jpg", "jpeg", "png"]);
        if images.is_empty() {
            return Err(OtbError::NoImages {
                dir: dir.to_path_buf(),
            });
        }
        let gt_path = dir.join("groundtruth_rect.txt");
        let text = std::fs::read_to_string(&gt_path).map_err(|_| OtbError::NoGroundTruth {
            dir: dir.to_path_buf(),
        })?;
        let truth = parse_ground_truth(&gt_path, &text)?;
        if truth.len() != images.len() {
            return Err(OtbError::CountMismatch {
                dir: dir.to_path_buf(),
                images: images.len(),
                boxes: truth.len(),
            });
        }
        if truth[0].is_none() {
            return Err(OtbError::NoInitialBox {
                dir: dir.to_path_buf(),
            });
        }
        let depth_dir = dir.join("depth");
        let depth = if depth_dir.is_dir() {
            let files = image_files(&depth_dir, &["png"]);
            if files.len() != images.len() {
                return Err(OtbError::DepthCountMismatch {
                    dir: dir.to_path_buf(),
                    images: images.len(),
                    depth: files.len(),
                });
            }
            Some(files)
        } else {
            None
        };
        let name = dir.file_name().map_or_else(
            || dir.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        Ok(Self {
            name,
            dir: dir.to_path_buf(),
            images,
            depth,
            truth,
        })
    }

    pub fn len(&self) -> usize {
        self.images.len()
    }

    /// Keeps only the first `frames` frames.
    pub fn truncate(&mut self, frames: usize) {
        self.images.truncate(frames);
        self.truth.truncate(frames);
        if let Some(d) = &mut self.depth {
            d.truncate(frames);
        }
    }

    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }

    pub fn has_depth(&self) -> bool {
        self.depth.is_some()
    }

    /// Reads frame `index` (0-based) with its depth image, if the folder has one.
    pub fn frame(&self, index: usize) -> Result<Frame, SourceError> {
        let path = self.images.get(index).ok_or(SourceError::EndOfStream)?;
        let color = imgcodecs::imread(path, imgcodecs::IMREAD_COLOR)?;
        if color.empty() {
            return Err(OtbError::BadImage { path: path.clone() }.into());
        }
        let depth = match &self.depth {
            Some(files) => {
                let p = &files[index];
                let d = imgcodecs::imread(p, imgcodecs::IMREAD_ANYDEPTH)?;
                if d.empty() || d.typ() != CV_16UC1 || d.size()? != color.size()? {
                    return Err(OtbError::BadDepth { path: p.clone() }.into());
                }
                Some(d)
            }
            None => None,
        };
        let seq = index as u64;
        Ok(Frame::new(color, depth, seq, seq * OTB_FRAME_PERIOD_US)?)
    }
}

/// Writes the first `frames` frames of a synthetic scenario as an OTB folder
/// (`img/%04d.jpg`, `depth/%04d.png`, `groundtruth_rect.txt` with `NaN,NaN,NaN,NaN`
/// where the target is not visible), so other toolkits can run the suite.
pub fn export_scenario(scenario: &Scenario, dir: &Path, frames: u32) -> Result<(), SourceError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |e: std::io::Error| SourceError::Io {
            path,
            reason: e.to_string(),
        }
    };
    let img = dir.join("img");
    let depth = dir.join("depth");
    std::fs::create_dir_all(&img).map_err(io(&img))?;
    std::fs::create_dir_all(&depth).map_err(io(&depth))?;
    let mut truth = String::new();
    for f in 0..frames.min(scenario.frames) {
        let (frame, truths) = scenario.render(f)?;
        let name = format!("{:04}", f + 1);
        let jpg = img.join(format!("{name}.jpg"));
        if !imgcodecs::imwrite(
            &jpg,
            &frame.color,
            &Vector::from_slice(&[imgcodecs::IMWRITE_JPEG_QUALITY, 95]),
        )? {
            return Err(SourceError::Io {
                path: jpg,
                reason: "imwrite refused".into(),
            });
        }
        if let Some(d) = &frame.depth {
            let png = depth.join(format!("{name}.png"));
            if !imgcodecs::imwrite(&png, d, &Vector::new())? {
                return Err(SourceError::Io {
                    path: png,
                    reason: "imwrite refused".into(),
                });
            }
        }
        let t = &truths[TARGET_INDEX];
        match (t.visible, t.bbox_in_image) {
            // OTB boxes are 1-based
            (true, Some(b)) => truth.push_str(&format!(
                "{:.2},{:.2},{:.2},{:.2}\n",
                b.x + 1.0,
                b.y + 1.0,
                b.width,
                b.height
            )),
            _ => truth.push_str("NaN,NaN,NaN,NaN\n"),
        }
    }
    let gt = dir.join("groundtruth_rect.txt");
    std::fs::write(&gt, truth).map_err(io(&gt))?;
    Ok(())
}

/// Frames of an OTB folder, in order, as a [`super::FrameSource`].
#[derive(Debug)]
pub struct OtbSource {
    pub sequence: OtbSequence,
    next: usize,
}

impl OtbSource {
    pub fn open(dir: &Path) -> Result<Self, SourceError> {
        Ok(Self {
            sequence: OtbSequence::open(dir)?,
            next: 0,
        })
    }
}

impl super::FrameSource for OtbSource {
    fn describe(&self) -> String {
        format!("OTB sequence {}", self.sequence.dir.display())
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        if self.next >= self.sequence.len() {
            return Ok(None);
        }
        let frame = self.sequence.frame(self.next)?;
        self.next += 1;
        Ok(Some(frame))
    }

    fn frame_period(&self) -> Option<std::time::Duration> {
        Some(std::time::Duration::from_micros(OTB_FRAME_PERIOD_US))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ground_truth_in_every_separator() {
        let p = Path::new("gt.txt");
        let boxes = parse_ground_truth(
            p,
            "1,2,3,4\n5\t6\t7\t8\n 9 10  11 12 \n\nNaN,NaN,NaN,NaN\n0,0,0,0\n",
        )
        .unwrap();
        assert_eq!(boxes.len(), 5);
        // 1-based in the file, 0-based in seatrack
        assert_eq!(boxes[0], Some(BBox::new(0.0, 1.0, 3.0, 4.0)));
        assert_eq!(boxes[1], Some(BBox::new(4.0, 5.0, 7.0, 8.0)));
        assert_eq!(boxes[2], Some(BBox::new(8.0, 9.0, 11.0, 12.0)));
        assert_eq!(boxes[3], None);
        assert_eq!(boxes[4], None);
    }

    #[test]
    fn results_lines_read_back_as_the_boxes_written() {
        let boxes = [
            Some(BBox::new(0.0, 0.0, 3.0, 4.0)),
            None,
            Some(BBox::new(10.25, 20.5, 30.75, 40.0)),
            Some(BBox::new(5.0, 5.0, 0.0, 4.0)),
        ];
        let text = format_results(&boxes);
        assert!(text.starts_with("1.00,1.00,3.00,4.00\n0,0,0,0\n"), "{text}");
        let read = parse_ground_truth(Path::new("results.txt"), &text).unwrap();
        // the empty box is written as none and read back as none
        assert_eq!(read, vec![boxes[0], None, boxes[2], None]);
    }

    #[test]
    fn malformed_ground_truth_names_the_line() {
        let p = Path::new("gt.txt");
        for text in [
            "1,2,3\n",
            "1,2,3,4\na,b,c,d\n",
            "1,2,3,4,5\n",
            "1,2,inf,4\n",
        ] {
            let err = parse_ground_truth(p, text).unwrap_err();
            assert!(matches!(err, OtbError::BadLine { .. }), "{text:?}: {err}");
        }
        let err = parse_ground_truth(p, "1,2,3,4\nx\n").unwrap_err();
        assert!(err.to_string().starts_with("gt.txt:2:"), "{err}");
    }
}
