//! Precision and success plots like the OTB papers: one curve per tracker, the
//! legend giving precision@20 px or the success AUC. Written as SVG and as PNG (the
//! bitmap is encoded by OpenCV, so no image crate is needed).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use opencv::core::{CV_8UC3, Mat, Vector};
use opencv::imgcodecs;
use opencv::imgproc;
use opencv::prelude::*;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

use super::metrics::{PRECISION_AT_PX, PRECISION_THRESHOLDS, SUCCESS_THRESHOLDS, auc};

/// Fonts tried, in order, for the plots' text (Debian's `fonts-dejavu-core`).
pub const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

const WIDTH: u32 = 800;
const HEIGHT: u32 = 600;

/// Why a plot could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("no font for the plots: install fonts-dejavu-core (scripts/setup does); tried {}", FONT_PATHS.join(", "))]
    NoFont,
    #[error("drawing the plot failed: {0}")]
    Draw(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: OpenCV could not write the PNG: {reason}")]
    Png { path: PathBuf, reason: String },
}

fn ensure_font() -> Result<(), PlotError> {
    static FONT: OnceLock<bool> = OnceLock::new();
    let ok = *FONT.get_or_init(|| {
        for path in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(path) {
                // Registered once per process; plotters needs the bytes for ever.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    });
    if ok { Ok(()) } else { Err(PlotError::NoFont) }
}

/// One curve: a tracker's name and its values at each threshold.
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    pub label: String,
    pub values: Vec<f32>,
}

/// What is plotted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlotKind {
    /// Precision against the centre-error threshold, 0..50 px.
    Precision,
    /// Success against the IoU threshold, 0..1.
    Success,
}

const COLOURS: [RGBColor; 6] = [
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    kind: PlotKind,
    title: &str,
    curves: &[Curve],
) -> Result<(), String> {
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let (x_max, x_label, y_label) = match kind {
        PlotKind::Precision => (50.0f32, "location error threshold (px)", "precision"),
        PlotKind::Success => (1.0f32, "overlap (IoU) threshold", "success rate"),
    };
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(56)
        .build_cartesian_2d(0f32..x_max, 0f32..1.0f32)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| e.to_string())?;
    // Best first in the legend, as OTB orders it.
    let mut order: Vec<(f32, &Curve)> = curves
        .iter()
        .map(|c| {
            let score = match kind {
                PlotKind::Precision => c.values.get(PRECISION_AT_PX).copied().unwrap_or(0.0),
                PlotKind::Success => auc(&c.values),
            };
            (score, c)
        })
        .collect();
    order.sort_by(|a, b| b.0.total_cmp(&a.0));
    for (i, (score, curve)) in order.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let n = curve.values.len().max(2) - 1;
        let points: Vec<(f32, f32)> = curve
            .values
            .iter()
            .enumerate()
            .map(|(k, &v)| (k as f32 * x_max / n as f32, v))
            .collect();
        let label = match kind {
            PlotKind::Precision => format!("{} [{score:.3}]", curve.label),
            PlotKind::Success => format!("{} [{score:.3}]", curve.label),
        };
        chart
            .draw_series(LineSeries::new(points, colour.stroke_width(3)))
            .map_err(|e| e.to_string())?
            .label(label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], colour.stroke_width(3))
            });
    }
    let position = match kind {
        PlotKind::Precision => SeriesLabelPosition::LowerRight,
        PlotKind::Success => SeriesLabelPosition::LowerLeft,
    };
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 17))
        .draw()
        .map_err(|e| e.to_string())?;
    root.present().map_err(|e| e.to_string())?;
    Ok(())
}

/// Writes `<stem>.svg` and `<stem>.png` into `dir`; returns both paths.
pub fn write_plot(
    dir: &Path,
    stem: &str,
    kind: PlotKind,
    title: &str,
    curves: &[Curve],
) -> Result<[PathBuf; 2], PlotError> {
    ensure_font()?;
    let expected = match kind {
        PlotKind::Precision => PRECISION_THRESHOLDS,
        PlotKind::Success => SUCCESS_THRESHOLDS,
    };
    if let Some(bad) = curves.iter().find(|c| c.values.len() != expected) {
        return Err(PlotError::Draw(format!(
            "curve {} has {} points, expected {expected}",
            bad.label,
            bad.values.len()
        )));
    }
    let svg_path = dir.join(format!("{stem}.svg"));
    let mut svg = String::new();
    draw(
        SVGBackend::with_string(&mut svg, (WIDTH, HEIGHT)).into_drawing_area(),
        kind,
        title,
        curves,
    )
    .map_err(PlotError::Draw)?;
    std::fs::write(&svg_path, svg).map_err(|source| PlotError::Io {
        path: svg_path.clone(),
        source,
    })?;

    let png_path = dir.join(format!("{stem}.png"));
    let mut rgb = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    draw(
        BitMapBackend::with_buffer(&mut rgb, (WIDTH, HEIGHT)).into_drawing_area(),
        kind,
        title,
        curves,
    )
    .map_err(PlotError::Draw)?;
    let png_err = |reason: String| PlotError::Png {
        path: png_path.clone(),
        reason,
    };
    let write_png = || -> opencv::Result<bool> {
        let mut mat =
            Mat::new_rows_cols_with_default(HEIGHT as i32, WIDTH as i32, CV_8UC3, 0.0.into())?;
        mat.data_bytes_mut()?.copy_from_slice(&rgb);
        let mut bgr = Mat::default();
        imgproc::cvt_color(&mat, &mut bgr, imgproc::COLOR_RGB2BGR, 0)?;
        imgcodecs::imwrite(&png_path, &bgr, &Vector::new())
    };
    match write_png() {
        Ok(true) => {}
        Ok(false) => return Err(png_err("imwrite refused".into())),
        Err(e) => return Err(png_err(e.to_string())),
    }
    Ok([svg_path, png_path])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_svg_and_png() {
        let dir = std::env::temp_dir().join(format!("seatrack-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let curves = vec![
            Curve {
                label: "a".into(),
                values: (0..PRECISION_THRESHOLDS).map(|i| i as f32 / 50.0).collect(),
            },
            Curve {
                label: "b".into(),
                values: vec![0.5; PRECISION_THRESHOLDS],
            },
        ];
        let [svg, png] =
            write_plot(&dir, "precision", PlotKind::Precision, "test", &curves).unwrap();
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.contains("<svg") && text.contains("a [0.400]") && text.contains("b [0.500]"));
        let img = imgcodecs::imread(&png, imgcodecs::IMREAD_COLOR).unwrap();
        assert_eq!((img.cols(), img.rows()), (WIDTH as i32, HEIGHT as i32));
        let bad = vec![Curve {
            label: "short".into(),
            values: vec![0.0; 3],
        }];
        assert!(write_plot(&dir, "bad", PlotKind::Success, "t", &bad).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
