//! One captured frame: BGR colour, an optional aligned depth image, and when it was taken.

use opencv::core::{CV_8UC3, CV_16UC1, Mat};
use opencv::prelude::*;

/// Why a frame could not be built from the given images.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    #[error("colour image must be 8-bit BGR (CV_8UC3), got OpenCV type {found}")]
    ColorType { found: i32 },
    #[error("depth image must be 16-bit millimetres (CV_16UC1), got OpenCV type {found}")]
    DepthType { found: i32 },
    #[error(
        "depth image is {depth_width}x{depth_height}, colour is {width}x{height}: they must be aligned"
    )]
    DepthSize {
        width: i32,
        height: i32,
        depth_width: i32,
        depth_height: i32,
    },
    #[error("colour image is empty")]
    Empty,
}

/// A frame as every stage of the edge sees it.
///
/// `color` is 8-bit BGR (`CV_8UC3`). `depth`, when the source has one, is aligned
/// pixel for pixel with `color` and holds the distance along the optical axis in
/// millimetres (`CV_16UC1`), 0 where the sensor has no reading (sky, glare).
#[derive(Debug)]
pub struct Frame {
    pub color: Mat,
    pub depth: Option<Mat>,
    /// Index of the frame in its source, from 0, increasing by one per frame read.
    pub frame_seq: u64,
    /// When the frame was captured, microseconds (unix time for live sources,
    /// time since the first frame for files and synthetic scenes).
    pub captured_at_us: u64,
}

impl Frame {
    /// Builds a frame, checking the image types and that depth is aligned with colour.
    pub fn new(
        color: Mat,
        depth: Option<Mat>,
        frame_seq: u64,
        captured_at_us: u64,
    ) -> Result<Self, FrameError> {
        if color.empty() {
            return Err(FrameError::Empty);
        }
        if color.typ() != CV_8UC3 {
            return Err(FrameError::ColorType { found: color.typ() });
        }
        if let Some(d) = &depth {
            if d.typ() != CV_16UC1 {
                return Err(FrameError::DepthType { found: d.typ() });
            }
            if d.cols() != color.cols() || d.rows() != color.rows() {
                return Err(FrameError::DepthSize {
                    width: color.cols(),
                    height: color.rows(),
                    depth_width: d.cols(),
                    depth_height: d.rows(),
                });
            }
        }
        Ok(Self {
            color,
            depth,
            frame_seq,
            captured_at_us,
        })
    }

    pub fn width(&self) -> i32 {
        self.color.cols()
    }

    pub fn height(&self) -> i32 {
        self.color.rows()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{CV_8UC1, Scalar};

    #[test]
    fn checks_types_and_alignment() {
        let color = Mat::new_rows_cols_with_default(4, 6, CV_8UC3, Scalar::all(0.0)).unwrap();
        let depth = Mat::new_rows_cols_with_default(4, 6, CV_16UC1, Scalar::all(0.0)).unwrap();
        let frame = Frame::new(color.clone(), Some(depth), 3, 99).unwrap();
        assert_eq!((frame.width(), frame.height(), frame.frame_seq), (6, 4, 3));

        let gray = Mat::new_rows_cols_with_default(4, 6, CV_8UC1, Scalar::all(0.0)).unwrap();
        assert!(matches!(
            Frame::new(gray, None, 0, 0),
            Err(FrameError::ColorType { .. })
        ));
        let small = Mat::new_rows_cols_with_default(2, 6, CV_16UC1, Scalar::all(0.0)).unwrap();
        assert!(matches!(
            Frame::new(color, Some(small), 0, 0),
            Err(FrameError::DepthSize { .. })
        ));
        assert!(matches!(
            Frame::new(Mat::default(), None, 0, 0),
            Err(FrameError::Empty)
        ));
    }
}
