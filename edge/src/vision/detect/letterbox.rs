//! Letterbox resize and normalisation from a BGR `Mat` straight into the model's
//! NCHW float input: one resize into a reused buffer, then one pass that orders the
//! channels (RGB or BGR), scales them (0..1 or 0..255) and writes the three planes.
//! No per-frame allocation. What a model expects is its [`InputFormat`].

use opencv::core::{CV_8UC3, Mat, Size, Vec3b};
use opencv::imgproc;
use opencv::prelude::*;

use crate::vision::geometry::BBox;

/// Grey (114/255) fills the letterbox bars, as the YOLO exports expect.
pub const PAD_VALUE: f32 = 114.0 / 255.0;
/// The bars' grey as an 8-bit value.
pub const PAD_BYTE: u8 = 114;

/// The order of the colour planes a model reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ColourOrder {
    /// Red, green, blue (Ultralytics exports, seatrack-det).
    #[default]
    Rgb,
    /// Blue, green, red: OpenCV's own order (YOLOX).
    Bgr,
}

/// The range an 8-bit pixel value is scaled to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
pub enum PixelRange {
    /// value / 255.
    #[default]
    #[serde(rename = "0-1")]
    Unit,
    /// The value itself, no normalisation (YOLOX).
    #[serde(rename = "0-255")]
    Byte,
}

/// Where the resized image sits in the input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Placement {
    /// Centred, bars split between both sides (Ultralytics' letterbox).
    #[default]
    Centre,
    /// In the top-left corner, bars only right and below (YOLOX's `preproc`).
    TopLeft,
}

/// The resize filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Resize {
    /// `INTER_AREA`: averages when shrinking, which keeps small targets visible.
    #[default]
    Area,
    /// `INTER_LINEAR`: what YOLOX's `preproc` uses, so what it was evaluated with.
    Linear,
}

impl Resize {
    fn opencv(self) -> i32 {
        match self {
            Resize::Area => imgproc::INTER_AREA,
            Resize::Linear => imgproc::INTER_LINEAR,
        }
    }
}

/// What a model's input expects, besides its size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct InputFormat {
    pub colour_order: ColourOrder,
    pub pixel_range: PixelRange,
    pub placement: Placement,
    /// Grey level (0-255) of the bars.
    pub pad_value: u8,
    pub resize: Resize,
}

impl InputFormat {
    /// RGB, 0..1, centred, grey 114 bars, `INTER_AREA`: seatrack-det and the
    /// Ultralytics exports.
    pub const YOLO: InputFormat = InputFormat {
        colour_order: ColourOrder::Rgb,
        pixel_range: PixelRange::Unit,
        placement: Placement::Centre,
        pad_value: PAD_BYTE,
        resize: Resize::Area,
    };

    /// The value an 8-bit channel value becomes in the tensor.
    pub fn scale(&self) -> f32 {
        match self.pixel_range {
            PixelRange::Unit => 1.0 / 255.0,
            PixelRange::Byte => 1.0,
        }
    }

    /// The bars' value in the tensor.
    pub fn pad(&self) -> f32 {
        match self.pixel_range {
            PixelRange::Unit => f32::from(self.pad_value) / 255.0,
            PixelRange::Byte => f32::from(self.pad_value),
        }
    }
}

/// How an image was fitted into the model input: scaled by `scale` (aspect kept) and
/// placed with `pad_x`/`pad_y` pixels of bars before it, all in input pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Letterbox {
    pub image_w: u32,
    pub image_h: u32,
    pub input_w: u32,
    pub input_h: u32,
    pub scale: f32,
    pub resized_w: u32,
    pub resized_h: u32,
    pub pad_x: u32,
    pub pad_y: u32,
}

impl Letterbox {
    /// The centred fit of an `image_w` x `image_h` image into an `input_w` x `input_h` input.
    pub fn new(image_w: u32, image_h: u32, input_w: u32, input_h: u32) -> Letterbox {
        Letterbox::placed(image_w, image_h, input_w, input_h, Placement::Centre)
    }

    /// The fit of an `image_w` x `image_h` image into an `input_w` x `input_h` input,
    /// placed as `placement` says.
    pub fn placed(
        image_w: u32,
        image_h: u32,
        input_w: u32,
        input_h: u32,
        placement: Placement,
    ) -> Letterbox {
        let scale =
            (input_w as f32 / image_w.max(1) as f32).min(input_h as f32 / image_h.max(1) as f32);
        let resized_w = ((image_w as f32 * scale).round() as u32).clamp(1, input_w);
        let resized_h = ((image_h as f32 * scale).round() as u32).clamp(1, input_h);
        Letterbox {
            image_w,
            image_h,
            input_w,
            input_h,
            scale,
            resized_w,
            resized_h,
            pad_x: match placement {
                Placement::Centre => (input_w - resized_w) / 2,
                Placement::TopLeft => 0,
            },
            pad_y: match placement {
                Placement::Centre => (input_h - resized_h) / 2,
                Placement::TopLeft => 0,
            },
        }
    }

    /// A box in input pixels mapped to image pixels, clipped to the image.
    pub fn to_image(&self, b: &BBox) -> BBox {
        let sx = self.resized_w as f32 / self.image_w.max(1) as f32;
        let sy = self.resized_h as f32 / self.image_h.max(1) as f32;
        let x0 = ((b.x - self.pad_x as f32) / sx).clamp(0.0, self.image_w as f32);
        let y0 = ((b.y - self.pad_y as f32) / sy).clamp(0.0, self.image_h as f32);
        let x1 = ((b.x + b.width - self.pad_x as f32) / sx).clamp(0.0, self.image_w as f32);
        let y1 = ((b.y + b.height - self.pad_y as f32) / sy).clamp(0.0, self.image_h as f32);
        BBox {
            x: x0,
            y: y0,
            width: x1 - x0,
            height: y1 - y0,
        }
    }

    /// A box in image pixels mapped to input pixels (for labels and tests).
    pub fn to_input(&self, b: &BBox) -> BBox {
        let sx = self.resized_w as f32 / self.image_w.max(1) as f32;
        let sy = self.resized_h as f32 / self.image_h.max(1) as f32;
        BBox {
            x: b.x * sx + self.pad_x as f32,
            y: b.y * sy + self.pad_y as f32,
            width: b.width * sx,
            height: b.height * sy,
        }
    }
}

/// Why an image could not be prepared for the model.
#[derive(Debug, thiserror::Error)]
pub enum PrepareError {
    #[error("image is empty")]
    Empty,
    #[error("image has OpenCV type {found}, the detector reads 8-bit BGR (CV_8UC3 = {CV_8UC3})")]
    WrongType { found: i32 },
    #[error("input buffer holds {found} values, the model needs {needed}")]
    BufferSize { found: usize, needed: usize },
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
}

/// The letterboxed BGR image itself (resized as [`Preprocessor::prepare`] does, bars
/// of grey 114): what a dataset stores, so training sees exactly what the detector is fed.
pub fn letterbox_bgr(
    image: &Mat,
    input_w: u32,
    input_h: u32,
) -> Result<(Mat, Letterbox), PrepareError> {
    if image.empty() || image.cols() <= 0 || image.rows() <= 0 {
        return Err(PrepareError::Empty);
    }
    if image.typ() != CV_8UC3 {
        return Err(PrepareError::WrongType { found: image.typ() });
    }
    let g = Letterbox::new(image.cols() as u32, image.rows() as u32, input_w, input_h);
    let mut resized = Mat::default();
    let source = if g.resized_w == g.image_w && g.resized_h == g.image_h {
        image.try_clone()?
    } else {
        imgproc::resize(
            image,
            &mut resized,
            Size::new(g.resized_w as i32, g.resized_h as i32),
            0.0,
            0.0,
            imgproc::INTER_AREA,
        )?;
        resized
    };
    let mut out = Mat::default();
    let (right, bottom) = (
        input_w - g.resized_w - g.pad_x,
        input_h - g.resized_h - g.pad_y,
    );
    opencv::core::copy_make_border(
        &source,
        &mut out,
        g.pad_y as i32,
        bottom as i32,
        g.pad_x as i32,
        right as i32,
        opencv::core::BORDER_CONSTANT,
        opencv::core::Scalar::all(114.0),
    )?;
    Ok((out, g))
}

/// Reusable letterboxing state: the resize buffer and the geometry last drawn, so the
/// bars are only painted when the image size changes.
#[derive(Default)]
pub struct Preprocessor {
    resized: Mat,
    last: Option<(Letterbox, InputFormat)>,
}

impl Preprocessor {
    pub fn new() -> Preprocessor {
        Preprocessor::default()
    }

    /// Letterboxes the BGR `image` into `input` (NCHW, RGB, 0..1, centred, `input_w`
    /// x `input_h`: [`InputFormat::YOLO`]), returning the geometry for mapping boxes back.
    pub fn prepare(
        &mut self,
        image: &Mat,
        input_w: u32,
        input_h: u32,
        input: &mut [f32],
    ) -> Result<Letterbox, PrepareError> {
        self.prepare_as(image, &InputFormat::YOLO, input_w, input_h, input)
    }

    /// Letterboxes the BGR `image` into `input` (NCHW, `input_w` x `input_h`) in the
    /// model's `format`, returning the geometry for mapping boxes back.
    pub fn prepare_as(
        &mut self,
        image: &Mat,
        format: &InputFormat,
        input_w: u32,
        input_h: u32,
        input: &mut [f32],
    ) -> Result<Letterbox, PrepareError> {
        let needed = 3 * input_w as usize * input_h as usize;
        if input.len() != needed {
            return Err(PrepareError::BufferSize {
                found: input.len(),
                needed,
            });
        }
        if image.empty() || image.cols() <= 0 || image.rows() <= 0 {
            return Err(PrepareError::Empty);
        }
        if image.typ() != CV_8UC3 {
            return Err(PrepareError::WrongType { found: image.typ() });
        }
        let geometry = Letterbox::placed(
            image.cols() as u32,
            image.rows() as u32,
            input_w,
            input_h,
            format.placement,
        );
        if self.last != Some((geometry, *format)) {
            input.fill(format.pad());
            self.last = Some((geometry, *format));
        }
        let source: &Mat =
            if geometry.resized_w == geometry.image_w && geometry.resized_h == geometry.image_h {
                image
            } else {
                imgproc::resize(
                    image,
                    &mut self.resized,
                    Size::new(geometry.resized_w as i32, geometry.resized_h as i32),
                    0.0,
                    0.0,
                    format.resize.opencv(),
                )?;
                &self.resized
            };
        let plane = input_w as usize * input_h as usize;
        let (first, rest) = input.split_at_mut(plane);
        let (g_plane, last) = rest.split_at_mut(plane);
        let (r_plane, b_plane) = match format.colour_order {
            ColourOrder::Rgb => (first, last),
            ColourOrder::Bgr => (last, first),
        };
        let scale = format.scale();
        for y in 0..geometry.resized_h as usize {
            let row: &[Vec3b] = source.at_row::<Vec3b>(y as i32)?;
            let start = (y + geometry.pad_y as usize) * input_w as usize + geometry.pad_x as usize;
            let end = start + geometry.resized_w as usize;
            let (r, g, b) = (
                &mut r_plane[start..end],
                &mut g_plane[start..end],
                &mut b_plane[start..end],
            );
            for (i, px) in row.iter().take(geometry.resized_w as usize).enumerate() {
                b[i] = px[0] as f32 * scale;
                g[i] = px[1] as f32 * scale;
                r[i] = px[2] as f32 * scale;
            }
        }
        Ok(geometry)
    }
}

#[cfg(test)]
mod tests {
    use opencv::core::{CV_8UC1, Scalar};

    use super::*;

    #[test]
    fn geometry_of_a_wide_image() {
        let g = Letterbox::new(640, 480, 160, 160);
        assert_eq!(
            (g.resized_w, g.resized_h, g.pad_x, g.pad_y),
            (160, 120, 0, 20)
        );
        let b = BBox {
            x: 100.0,
            y: 200.0,
            width: 40.0,
            height: 20.0,
        };
        let back = g.to_image(&g.to_input(&b));
        assert!((back.x - b.x).abs() < 1e-3 && (back.y - b.y).abs() < 1e-3);
        assert!((back.width - b.width).abs() < 1e-3 && (back.height - b.height).abs() < 1e-3);
        // A box hanging over the bars is clipped to the image.
        let clipped = g.to_image(&BBox {
            x: -10.0,
            y: 0.0,
            width: 20.0,
            height: 30.0,
        });
        assert_eq!((clipped.x, clipped.y), (0.0, 0.0));
        assert!((clipped.width - 40.0).abs() < 1e-3 && (clipped.height - 40.0).abs() < 1e-3);
    }

    #[test]
    fn fills_planes_in_rgb_with_grey_bars() {
        // A 4x2 image, left half pure blue (BGR 255,0,0), right half red.
        let mut image = Mat::new_rows_cols_with_default(2, 4, CV_8UC3, Scalar::all(0.0)).unwrap();
        for y in 0..2 {
            for x in 0..4 {
                let px = image.at_2d_mut::<Vec3b>(y, x).unwrap();
                *px = if x < 2 {
                    Vec3b::from([255, 0, 0])
                } else {
                    Vec3b::from([0, 0, 255])
                };
            }
        }
        let (w, h) = (4u32, 4u32);
        let mut input = vec![0.0; 3 * 16];
        let g = Preprocessor::new()
            .prepare(&image, w, h, &mut input)
            .unwrap();
        assert_eq!((g.pad_x, g.pad_y, g.resized_w, g.resized_h), (0, 1, 4, 2));
        let at = |c: usize, y: usize, x: usize| input[c * 16 + y * 4 + x];
        assert_eq!(at(0, 0, 0), PAD_VALUE); // bar row
        assert_eq!(at(2, 1, 0), 1.0); // blue plane, left pixel
        assert_eq!(at(0, 1, 0), 0.0);
        assert_eq!(at(0, 2, 3), 1.0); // red plane, right pixel
        assert_eq!(at(1, 2, 3), 0.0);
        assert_eq!(at(1, 3, 2), PAD_VALUE); // bar row below
    }

    #[test]
    fn yolox_format_is_bgr_bytes_placed_top_left() {
        // A 4x2 image, left half blue (BGR 255,0,0), right half red, into 4x4: YOLOX's
        // top-left placement puts both bar rows below it.
        let mut image = Mat::new_rows_cols_with_default(2, 4, CV_8UC3, Scalar::all(0.0)).unwrap();
        for y in 0..2 {
            for x in 0..4 {
                *image.at_2d_mut::<Vec3b>(y, x).unwrap() = if x < 2 {
                    Vec3b::from([255, 0, 0])
                } else {
                    Vec3b::from([0, 0, 255])
                };
            }
        }
        let format = InputFormat {
            colour_order: ColourOrder::Bgr,
            pixel_range: PixelRange::Byte,
            placement: Placement::TopLeft,
            pad_value: 114,
            resize: Resize::Linear,
        };
        let mut input = vec![0.0; 3 * 16];
        let g = Preprocessor::new()
            .prepare_as(&image, &format, 4, 4, &mut input)
            .unwrap();
        assert_eq!((g.pad_x, g.pad_y, g.resized_w, g.resized_h), (0, 0, 4, 2));
        let at = |c: usize, y: usize, x: usize| input[c * 16 + y * 4 + x];
        assert_eq!(at(0, 0, 0), 255.0, "plane 0 is blue");
        assert_eq!(at(2, 0, 0), 0.0);
        assert_eq!(at(2, 1, 3), 255.0, "plane 2 is red");
        assert_eq!(at(0, 1, 3), 0.0);
        for c in 0..3 {
            assert_eq!(at(c, 2, 0), 114.0, "bars below, unscaled grey");
            assert_eq!(at(c, 3, 3), 114.0);
        }
        // Boxes map back without a vertical offset.
        let b = g.to_image(&BBox {
            x: 1.0,
            y: 0.5,
            width: 2.0,
            height: 1.0,
        });
        assert_eq!((b.x, b.y, b.width, b.height), (1.0, 0.5, 2.0, 1.0));
        let wide = Letterbox::placed(640, 480, 416, 416, Placement::TopLeft);
        assert_eq!(
            (wide.resized_w, wide.resized_h, wide.pad_x, wide.pad_y),
            (416, 312, 0, 0)
        );
    }

    #[test]
    fn letterboxed_image_is_what_the_model_is_fed() {
        let mut image = Mat::new_rows_cols_with_default(30, 40, CV_8UC3, Scalar::all(0.0)).unwrap();
        for y in 0..30 {
            for x in 0..40 {
                *image.at_2d_mut::<Vec3b>(y, x).unwrap() =
                    Vec3b::from([(x * 6) as u8, (y * 8) as u8, 77]);
            }
        }
        let (boxed, g) = letterbox_bgr(&image, 20, 20).unwrap();
        assert_eq!((boxed.cols(), boxed.rows(), g.pad_y), (20, 20, 2));
        let mut direct = vec![0.0; 3 * 400];
        Preprocessor::new()
            .prepare(&image, 20, 20, &mut direct)
            .unwrap();
        let mut from_boxed = vec![0.0; 3 * 400];
        Preprocessor::new()
            .prepare(&boxed, 20, 20, &mut from_boxed)
            .unwrap();
        let worst = direct
            .iter()
            .zip(&from_boxed)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst < 1e-6,
            "letterboxed image differs from the model input by {worst}"
        );
    }

    #[test]
    fn refuses_bad_images() {
        let mut input = vec![0.0; 3 * 16];
        let mut pre = Preprocessor::new();
        assert!(matches!(
            pre.prepare(&Mat::default(), 4, 4, &mut input),
            Err(PrepareError::Empty)
        ));
        let grey = Mat::new_rows_cols_with_default(4, 4, CV_8UC1, Scalar::all(0.0)).unwrap();
        let err = pre.prepare(&grey, 4, 4, &mut input).unwrap_err();
        assert!(matches!(err, PrepareError::WrongType { .. }), "{err}");
        let ok = Mat::new_rows_cols_with_default(4, 4, CV_8UC3, Scalar::all(0.0)).unwrap();
        assert!(matches!(
            pre.prepare(&ok, 8, 8, &mut input),
            Err(PrepareError::BufferSize { .. })
        ));
    }
}
