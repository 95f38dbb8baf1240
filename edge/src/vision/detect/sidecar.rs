//! A model's sidecar, `<model>.toml` beside the ONNX file: what cannot be read from
//! the graph itself. Its output layout (YOLOX's raw head and YOLOv5's decoded rows
//! have the same shape, so it is declared, never guessed), what its input expects
//! (colour order, pixel range, letterbox placement, bar grey, resize filter), where
//! its class names are, and how its classes map to seatrack's.
//!
//! ```toml
//! layout = "yolox"            # seatrack-grid | yolov5 | yolov8 | yolox
//! classes = "yolox-nano.names" # beside this file; default <model>.names
//! other_classes = "keep"      # keep | drop: classes the map does not name
//!
//! [input]
//! size = [416, 416]           # [width, height]; must match a static model input
//! colour_order = "bgr"        # rgb (default) | bgr
//! pixel_range = "0-255"       # "0-1" (default) | "0-255"
//! letterbox = "top-left"      # centre (default) | top-left
//! pad_value = 114             # grey of the bars, 0-255
//! resize = "linear"           # area (default) | linear
//!
//! [class_map]                 # model class = seatrack class
//! person = "person"
//! boat = "boat"
//! ```
//!
//! Unknown keys are errors (`deny_unknown_fields`). A model without a sidecar is read
//! as before: layout from the output shape, [`InputFormat::YOLO`], classes as named.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::MAX_INPUT_SIDE;
use super::classes::OtherClasses;
use super::decode::LayoutKind;
use super::letterbox::{ColourOrder, InputFormat, PAD_BYTE, PixelRange, Placement, Resize};

/// Why a sidecar could not be used.
#[derive(Debug, thiserror::Error)]
pub enum SidecarError {
    #[error("model sidecar {path} could not be read: {source}")]
    Unreadable {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("model sidecar {path}: {source}")]
    Parse {
        path: PathBuf,
        source: Box<toml::de::Error>,
    },
    #[error(
        "model sidecar {path}: input size {width}x{height} must be positive multiples of 8 up to {MAX_INPUT_SIDE}"
    )]
    Size {
        path: PathBuf,
        width: u32,
        height: u32,
    },
}

/// The parsed sidecar.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sidecar {
    /// How the single output is laid out.
    pub layout: LayoutKind,
    /// The class-names file, relative to the sidecar's folder (default `<model>.names`).
    #[serde(default)]
    pub classes: Option<PathBuf>,
    /// Classes the map does not name; absent: kept.
    #[serde(default)]
    pub other_classes: Option<OtherClasses>,
    #[serde(default)]
    pub input: InputSection,
    /// Model class name -> seatrack class name; empty: every class as the model names it.
    #[serde(default)]
    pub class_map: BTreeMap<String, String>,
}

/// `[input]` of a sidecar; every key defaults to [`InputFormat::YOLO`]'s value.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InputSection {
    /// `[width, height]`: checked against a static input, used for a dynamic one.
    pub size: Option<[u32; 2]>,
    pub colour_order: ColourOrder,
    pub pixel_range: PixelRange,
    pub letterbox: Placement,
    pub pad_value: u8,
    pub resize: Resize,
}

impl Default for InputSection {
    fn default() -> Self {
        InputSection {
            size: None,
            colour_order: ColourOrder::Rgb,
            pixel_range: PixelRange::Unit,
            letterbox: Placement::Centre,
            pad_value: PAD_BYTE,
            resize: Resize::Area,
        }
    }
}

impl InputSection {
    pub fn format(&self) -> InputFormat {
        InputFormat {
            colour_order: self.colour_order,
            pixel_range: self.pixel_range,
            placement: self.letterbox,
            pad_value: self.pad_value,
            resize: self.resize,
        }
    }
}

/// The sidecar of `model`: `<model>.toml` beside it.
pub fn default_sidecar_path(model: &Path) -> PathBuf {
    model.with_extension("toml")
}

impl Sidecar {
    /// Parses sidecar text; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Sidecar, SidecarError> {
        let sidecar: Sidecar = toml::from_str(text).map_err(|source| SidecarError::Parse {
            path: path.to_path_buf(),
            source: Box::new(source),
        })?;
        if let Some([width, height]) = sidecar.input.size {
            let fits = |d: u32| d > 0 && d.is_multiple_of(8) && d <= MAX_INPUT_SIDE;
            if !fits(width) || !fits(height) {
                return Err(SidecarError::Size {
                    path: path.to_path_buf(),
                    width,
                    height,
                });
            }
        }
        Ok(sidecar)
    }

    /// Reads the sidecar beside `model`, if it has one.
    pub fn beside(model: &Path) -> Result<Option<Sidecar>, SidecarError> {
        let path = default_sidecar_path(model);
        if !path.is_file() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).map_err(|source| SidecarError::Unreadable {
            path: path.clone(),
            source,
        })?;
        Sidecar::parse(&text, &path).map(Some)
    }

    /// The class-names file it names, resolved against the model's folder.
    pub fn class_names_path(&self, model: &Path) -> Option<PathBuf> {
        let dir = model.parent().unwrap_or(Path::new("."));
        self.classes.as_ref().map(|c| dir.join(c))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHIPPED: &str = include_str!("../../../../models/yolox-nano.toml");

    #[test]
    fn the_shipped_yolox_sidecar_declares_everything() {
        let s = Sidecar::parse(SHIPPED, Path::new("models/yolox-nano.toml")).unwrap();
        assert_eq!(s.layout, LayoutKind::Yolox);
        assert_eq!(s.input.size, Some([416, 416]));
        assert_eq!(
            s.input.format(),
            InputFormat {
                colour_order: ColourOrder::Bgr,
                pixel_range: PixelRange::Byte,
                placement: Placement::TopLeft,
                pad_value: 114,
                resize: Resize::Linear,
            }
        );
        assert_eq!(s.other_classes, Some(OtherClasses::Keep));
        assert_eq!(
            s.class_map.get("person").map(String::as_str),
            Some("person")
        );
        assert_eq!(s.class_map.get("boat").map(String::as_str), Some("boat"));
        assert_eq!(
            s.class_names_path(Path::new("models/yolox-nano.onnx")),
            Some(PathBuf::from("models/yolox-nano.names"))
        );
    }

    #[test]
    fn a_minimal_sidecar_takes_the_yolo_defaults() {
        let s = Sidecar::parse("layout = \"yolov5\"\n", Path::new("m.toml")).unwrap();
        assert_eq!(s.layout, LayoutKind::Yolov5);
        assert_eq!(s.input.format(), InputFormat::YOLO);
        assert!(s.class_map.is_empty() && s.classes.is_none() && s.other_classes.is_none());
    }

    #[test]
    fn bad_sidecars_are_clear_errors() {
        let cases = [
            ("", "missing field `layout`"),
            ("layout = \"yolov9\"\n", "unknown variant `yolov9`"),
            (
                "layout = \"yolox\"\nstrides = [8]\n",
                "unknown field `strides`",
            ),
            (
                "layout = \"yolox\"\n[input]\ncolour_order = \"rgba\"\n",
                "unknown variant `rgba`",
            ),
            (
                "layout = \"yolox\"\n[input]\nletterbox = \"center\"\n",
                "unknown variant `center`",
            ),
            (
                "layout = \"yolox\"\n[input]\npixel_range = \"0-65535\"\n",
                "unknown variant `0-65535`",
            ),
            (
                "layout = \"yolox\"\n[input]\npad_value = 300\n",
                "pad_value",
            ),
            (
                "layout = \"yolox\"\n[input]\nsize = [416, 100]\n",
                "input size 416x100",
            ),
        ];
        for (text, expected) in cases {
            let err = Sidecar::parse(text, Path::new("bad.toml"))
                .unwrap_err()
                .to_string();
            assert!(err.starts_with("model sidecar bad.toml"), "{err}");
            assert!(err.contains(expected), "expected {expected:?} in {err}");
        }
    }
}
