//! A small shape-aware cue for `camshift-kalman`: a multi-channel discriminative
//! correlation filter (MOSSE/DSST's closed form, as Staple uses it) over
//! histogram-of-gradient cells and grey level of a window around the target.
//!
//! The window is the target box padded by [`CfConfig::padding`], resampled to a
//! fixed template of about [`CfConfig::template_px`] pixels, so the cost per frame
//! does not depend on the target's size. Per channel `l` the filter keeps, in the
//! Fourier domain, `A_l = conj(G) F_l` and `B = sum_k F_k conj(F_k)` (G the desired
//! Gaussian response, F the windowed features), learnt as running averages; a
//! search patch Z answers `y = IDFT(sum_l conj(A_l) Z_l / (B + lambda))`. The peak
//! of `y` is the target's translation; its peak-to-sidelobe ratio says how much to
//! trust it.

use opencv::core::{self, CV_32F, Mat, Point2f, Scalar, Size, Vector};
use opencv::imgproc;
use opencv::prelude::*;

use crate::vision::geometry::BBox;

/// Orientation bins of the gradient histogram (unsigned, 0..pi).
const ORIENTATIONS: usize = 9;
/// Channels: the orientation bins and the grey level.
const CHANNELS: usize = ORIENTATIONS + 1;

/// Parameters of the filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CfConfig {
    /// The window is the box grown by this factor per side (KCF's 1 + padding).
    pub padding: f32,
    /// The window is resampled to about this many pixels on the side of a square.
    pub template_px: f32,
    /// Pixels per feature cell.
    pub cell_px: i32,
    /// Gaussian response width, as a fraction of the target's size in cells.
    pub sigma_factor: f32,
    /// Regularisation of the filter's denominator.
    pub lambda: f64,
    /// Learning rate of the running averages on a confident frame.
    pub learning_rate: f64,
    /// In training, the window outside the target counts this much, a Gaussian
    /// over the target's box (sigma half its size) bringing the target back to
    /// full weight: the filter learns the target, not the static edges of the
    /// background around it (after CSRT's spatial reliability and SRDCF). 1 trains
    /// on the whole window alike. Detection always sees the whole window.
    pub surround_weight: f32,
}

impl Default for CfConfig {
    fn default() -> Self {
        Self {
            padding: 2.5,
            template_px: 96.0,
            cell_px: 4,
            sigma_factor: 0.1,
            lambda: 1e-3,
            learning_rate: 0.02,
            surround_weight: 0.5,
        }
    }
}

/// Where the filter found the target in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CfResult {
    /// Centre of the target, image pixels.
    pub center: (f32, f32),
    /// Peak-to-sidelobe ratio of the response (peak minus mean over standard
    /// deviation); above about 5 the peak is a clear one.
    pub psr: f32,
}

/// The trained filter.
#[derive(Debug)]
pub struct CorrelationFilter {
    config: CfConfig,
    /// Template size in pixels and in cells.
    template: Size,
    cells: Size,
    /// Window size (image pixels) per target size: the window is target * padding.
    window: Mat,
    /// The window the filter is trained through: [`CfConfig::surround_weight`].
    train_window: Mat,
    /// DFT of the desired response.
    g: Mat,
    numerators: Vec<Mat>,
    denominator: Mat,
}

impl CorrelationFilter {
    /// Trains a filter on the target in `bbox` of a BGR image.
    pub fn new(config: CfConfig, bgr: &Mat, bbox: &BBox) -> opencv::Result<Self> {
        let pad_w = bbox.width * config.padding;
        let pad_h = bbox.height * config.padding;
        let scale = config.template_px / (pad_w * pad_h).sqrt().max(1.0);
        let cell = config.cell_px;
        let cells_w = ((pad_w * scale) as i32 / cell).max(4);
        let cells_h = ((pad_h * scale) as i32 / cell).max(4);
        let cells = Size::new(cells_w, cells_h);
        let template = Size::new(cells_w * cell, cells_h * cell);
        let mut window = Mat::default();
        imgproc::create_hanning_window(&mut window, cells, CV_32F)?;
        // Desired response: a Gaussian at the centre of the cell grid.
        let sigma = config.sigma_factor
            * (bbox.width * bbox.height).sqrt()
            * (template.width as f32 / pad_w)
            / cell as f32;
        let sigma = sigma.max(0.5);
        let mut y = Mat::new_rows_cols_with_default(cells_h, cells_w, CV_32F, Scalar::all(0.0))?;
        let (c_x, c_y) = (cells_w as f32 / 2.0, cells_h as f32 / 2.0);
        for r in 0..cells_h {
            let row = y.at_row_mut::<f32>(r)?;
            for (c, v) in row.iter_mut().enumerate() {
                let d2 = (c as f32 - c_x).powi(2) + (r as f32 - c_y).powi(2);
                *v = (-0.5 * d2 / (sigma * sigma)).exp();
            }
        }
        let mut g = Mat::default();
        core::dft(&y, &mut g, core::DFT_COMPLEX_OUTPUT, 0)?;
        // The training window: the target's box (in cells) at full weight, the
        // background around it at `surround_weight`.
        let mut train_window = window.clone();
        let w = config.surround_weight;
        let (half_w, half_h) = (
            cells_w as f32 / config.padding / 2.0,
            cells_h as f32 / config.padding / 2.0,
        );
        for r in 0..cells_h {
            let row = train_window.at_row_mut::<f32>(r)?;
            for (c, v) in row.iter_mut().enumerate() {
                let dx = (c as f32 - c_x) / half_w;
                let dy = (r as f32 - c_y) / half_h;
                *v *= w + (1.0 - w) * (-0.5 * (dx * dx + dy * dy)).exp();
            }
        }
        let mut filter = Self {
            config,
            template,
            cells,
            window,
            train_window,
            g,
            numerators: Vec::new(),
            denominator: Mat::default(),
        };
        let spectra = filter.spectra(bgr, bbox.center(), (pad_w, pad_h), &filter.train_window)?;
        let (num, den) = filter.train_terms(&spectra)?;
        filter.numerators = num;
        filter.denominator = den;
        Ok(filter)
    }

    /// The window (image pixels) for a target of `size`.
    fn window_size(&self, size: (f32, f32)) -> (f32, f32) {
        (
            (size.0 * self.config.padding).max(8.0),
            (size.1 * self.config.padding).max(8.0),
        )
    }

    /// The windowed feature channels' spectra of the window of `size` (image pixels)
    /// centred at `center`, through `window` (the detection or the training window).
    fn spectra(
        &self,
        bgr: &Mat,
        center: (f32, f32),
        size: (f32, f32),
        window: &Mat,
    ) -> opencv::Result<Vec<Mat>> {
        let features = features(bgr, center, size, self.template, self.config.cell_px)?;
        let mut out = Vec::with_capacity(features.len());
        for f in features {
            let mut windowed = Mat::default();
            core::multiply(&f, window, &mut windowed, 1.0, -1)?;
            let mut spectrum = Mat::default();
            core::dft(&windowed, &mut spectrum, core::DFT_COMPLEX_OUTPUT, 0)?;
            out.push(spectrum);
        }
        Ok(out)
    }

    fn train_terms(&self, spectra: &[Mat]) -> opencv::Result<(Vec<Mat>, Mat)> {
        let mut numerators = Vec::with_capacity(spectra.len());
        let mut energy = Mat::default();
        for (i, f) in spectra.iter().enumerate() {
            let mut a = Mat::default();
            core::mul_spectrums(f, &self.g, &mut a, 0, true)?;
            numerators.push(a);
            let mut e = Mat::default();
            core::mul_spectrums(f, f, &mut e, 0, true)?;
            if i == 0 {
                energy = e;
            } else {
                let mut sum = Mat::default();
                core::add(&energy, &e, &mut sum, &core::no_array(), -1)?;
                energy = sum;
            }
        }
        Ok((numerators, energy))
    }

    /// Looks for the target in a window around `center` for a target of `size`
    /// (both image pixels).
    pub fn detect(
        &self,
        bgr: &Mat,
        center: (f32, f32),
        size: (f32, f32),
    ) -> opencv::Result<CfResult> {
        let window = self.window_size(size);
        let spectra = self.spectra(bgr, center, window, &self.window)?;
        let mut sum = Mat::default();
        for (i, (z, a)) in spectra.iter().zip(&self.numerators).enumerate() {
            let mut p = Mat::default();
            core::mul_spectrums(z, a, &mut p, 0, true)?;
            if i == 0 {
                sum = p;
            } else {
                let mut s = Mat::default();
                core::add(&sum, &p, &mut s, &core::no_array(), -1)?;
                sum = s;
            }
        }
        // Divide by the (real) energy plus lambda, on both the real and the imaginary part.
        let mut parts = Vector::<Mat>::new();
        core::split(&self.denominator, &mut parts)?;
        let mut den = Mat::default();
        core::add(
            &parts.get(0)?,
            &Scalar::all(self.config.lambda),
            &mut den,
            &core::no_array(),
            -1,
        )?;
        let mut den2 = Mat::default();
        core::merge(&Vector::<Mat>::from_iter([den.clone(), den]), &mut den2)?;
        let mut quotient = Mat::default();
        core::divide2(&sum, &den2, &mut quotient, 1.0, -1)?;
        let mut response = Mat::default();
        core::dft(
            &quotient,
            &mut response,
            core::DFT_INVERSE | core::DFT_SCALE | core::DFT_REAL_OUTPUT,
            0,
        )?;
        let (peak, psr) = peak(&response)?;
        let px_per_cell_x = window.0 / self.cells.width as f32;
        let px_per_cell_y = window.1 / self.cells.height as f32;
        let dx = (peak.0 - self.cells.width as f32 / 2.0) * px_per_cell_x;
        let dy = (peak.1 - self.cells.height as f32 / 2.0) * px_per_cell_y;
        Ok(CfResult {
            center: (center.0 + dx, center.1 + dy),
            psr,
        })
    }

    /// Learns the target at `center` with `size` (image pixels) into the running
    /// averages at `rate` (0 keeps the model, 1 replaces it).
    pub fn learn(
        &mut self,
        bgr: &Mat,
        center: (f32, f32),
        size: (f32, f32),
        rate: f64,
    ) -> opencv::Result<()> {
        let window = self.window_size(size);
        let spectra = self.spectra(bgr, center, window, &self.train_window)?;
        let (num, den) = self.train_terms(&spectra)?;
        for (old, new) in self.numerators.iter_mut().zip(&num) {
            let mut mixed = Mat::default();
            core::add_weighted(&*old, 1.0 - rate, new, rate, 0.0, &mut mixed, -1)?;
            *old = mixed;
        }
        let mut mixed = Mat::default();
        core::add_weighted(
            &self.denominator,
            1.0 - rate,
            &den,
            rate,
            0.0,
            &mut mixed,
            -1,
        )?;
        self.denominator = mixed;
        Ok(())
    }

    pub fn config(&self) -> &CfConfig {
        &self.config
    }
}

/// The response's peak (cells, sub-cell by a parabola through its neighbours) and
/// its peak-to-sidelobe ratio.
fn peak(response: &Mat) -> opencv::Result<((f32, f32), f32)> {
    let mut max_val = 0.0;
    let mut loc = core::Point::default();
    core::min_max_loc(
        response,
        None,
        Some(&mut max_val),
        None,
        Some(&mut loc),
        &core::no_array(),
    )?;
    let (w, h) = (response.cols(), response.rows());
    let at = |x: i32, y: i32| -> opencv::Result<f32> {
        Ok(*response.at_2d::<f32>(y.rem_euclid(h), x.rem_euclid(w))?)
    };
    let sub = |l: f32, c: f32, r: f32| {
        let d = l - 2.0 * c + r;
        if d.abs() < 1e-9 {
            0.0
        } else {
            (0.5 * (l - r) / d).clamp(-0.5, 0.5)
        }
    };
    let c = at(loc.x, loc.y)?;
    let dx = sub(at(loc.x - 1, loc.y)?, c, at(loc.x + 1, loc.y)?);
    let dy = sub(at(loc.x, loc.y - 1)?, c, at(loc.x, loc.y + 1)?);
    // Sidelobe: everything but an 11 % square around the peak.
    let exclude = ((w.min(h) as f32) * 0.11).ceil() as i32;
    let (mut n, mut sum, mut sum2) = (0.0f64, 0.0f64, 0.0f64);
    for y in 0..h {
        let row = response.at_row::<f32>(y)?;
        let dy_wrap = (y - loc.y).abs().min(h - (y - loc.y).abs());
        for (x, &v) in row.iter().enumerate() {
            let dx_wrap = (x as i32 - loc.x).abs().min(w - (x as i32 - loc.x).abs());
            if dx_wrap <= exclude && dy_wrap <= exclude {
                continue;
            }
            n += 1.0;
            sum += f64::from(v);
            sum2 += f64::from(v) * f64::from(v);
        }
    }
    let psr = if n > 1.0 {
        let mean = sum / n;
        let std = (sum2 / n - mean * mean).max(1e-12).sqrt();
        ((max_val - mean) / std) as f32
    } else {
        0.0
    };
    Ok(((loc.x as f32 + dx, loc.y as f32 + dy), psr))
}

/// Feature channels (cells of `cell` pixels) of the window of `size` image pixels
/// at `center`, resampled to `template` pixels: a 9-bin histogram of unsigned
/// gradient orientation per cell, normalised by the gradient energy around it, and
/// the cell's mean grey level minus one half. Outside the image the border repeats.
pub fn features(
    bgr: &Mat,
    center: (f32, f32),
    size: (f32, f32),
    template: Size,
    cell: i32,
) -> opencv::Result<Vec<Mat>> {
    let patch_size = Size::new(
        (size.0.round() as i32).max(2),
        (size.1.round() as i32).max(2),
    );
    let mut patch = Mat::default();
    imgproc::get_rect_sub_pix(
        bgr,
        patch_size,
        Point2f::new(center.0, center.1),
        &mut patch,
        -1,
    )?;
    let mut grey = Mat::default();
    imgproc::cvt_color(&patch, &mut grey, imgproc::COLOR_BGR2GRAY, 0)?;
    let mut resized = Mat::default();
    imgproc::resize(
        &grey,
        &mut resized,
        template,
        0.0,
        0.0,
        imgproc::INTER_LINEAR,
    )?;
    let mut grey_f = Mat::default();
    resized.convert_to(&mut grey_f, CV_32F, 1.0 / 255.0, 0.0)?;
    let (mut gx, mut gy) = (Mat::default(), Mat::default());
    imgproc::sobel(
        &grey_f,
        &mut gx,
        CV_32F,
        1,
        0,
        1,
        1.0,
        0.0,
        core::BORDER_REPLICATE,
    )?;
    imgproc::sobel(
        &grey_f,
        &mut gy,
        CV_32F,
        0,
        1,
        1,
        1.0,
        0.0,
        core::BORDER_REPLICATE,
    )?;
    let (mut mag, mut ang) = (Mat::default(), Mat::default());
    core::cart_to_polar(&gx, &gy, &mut mag, &mut ang, false)?;

    let (cw, ch) = (
        (template.width / cell) as usize,
        (template.height / cell) as usize,
    );
    let mut hist = vec![0.0f32; cw * ch * ORIENTATIONS];
    let mut level = vec![0.0f32; cw * ch];
    let bin_width = std::f32::consts::PI / ORIENTATIONS as f32;
    let cell = cell as usize;
    // Row by row, and within a row cell by cell, so each cell's sums add up in the
    // same order as pixel by pixel, without a division per pixel.
    for y in 0..(ch * cell) {
        let m = mag.at_row::<f32>(y as i32)?;
        let a = ang.at_row::<f32>(y as i32)?;
        let g = grey_f.at_row::<f32>(y as i32)?;
        let row = (y / cell) * cw;
        for cx in 0..cw {
            let idx = row + cx;
            let span = cx * cell..(cx + 1) * cell;
            let cell_hist = &mut hist[idx * ORIENTATIONS..(idx + 1) * ORIENTATIONS];
            for ((&m, &a), &g) in m[span.clone()].iter().zip(&a[span.clone()]).zip(&g[span]) {
                level[idx] += g;
                let mut t = a / bin_width;
                // unsigned orientation: fold 0..2pi onto 0..pi
                if t >= ORIENTATIONS as f32 {
                    t -= ORIENTATIONS as f32;
                }
                // t >= 0 (cartToPolar's angles are 0..2pi): truncation is floor.
                let b0 = (t as usize).min(ORIENTATIONS - 1);
                let frac = t - b0 as f32;
                let b1 = (b0 + 1) % ORIENTATIONS;
                cell_hist[b0] += m * (1.0 - frac);
                cell_hist[b1] += m * frac;
            }
        }
    }
    // Normalise each cell by the gradient energy of its 3x3 neighbourhood (HOG's
    // block normalisation, simplified), clipped as HOG clips.
    let energy: Vec<f32> = (0..cw * ch)
        .map(|i| {
            hist[i * ORIENTATIONS..(i + 1) * ORIENTATIONS]
                .iter()
                .map(|v| v * v)
                .sum()
        })
        .collect();
    let px_per_cell = (cell * cell) as f32;
    let mut planes = vec![vec![0.0f32; cw * ch]; CHANNELS];
    for cy in 0..ch {
        for cx in 0..cw {
            let mut e = 0.0;
            let mut n = 0.0;
            for ny in cy.saturating_sub(1)..(cy + 2).min(ch) {
                for nx in cx.saturating_sub(1)..(cx + 2).min(cw) {
                    e += energy[ny * cw + nx];
                    n += 1.0;
                }
            }
            let norm = (e / n).sqrt() + 1e-3;
            let idx = cy * cw + cx;
            for (b, plane) in planes[..ORIENTATIONS].iter_mut().enumerate() {
                plane[idx] = (hist[idx * ORIENTATIONS + b] / norm).min(0.4);
            }
            planes[ORIENTATIONS][idx] = level[idx] / px_per_cell - 0.5;
        }
    }
    planes
        .iter()
        .map(|plane| Mat::new_rows_cols_with_data(ch as i32, cw as i32, plane)?.try_clone())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{CV_8UC3, Rect};

    /// A textured scene: a few rectangles and a disc on a gradient, deterministic.
    fn scene(offset: (i32, i32)) -> Mat {
        let mut img = Mat::new_rows_cols_with_default(
            200,
            240,
            CV_8UC3,
            Scalar::new(90.0, 100.0, 110.0, 0.0),
        )
        .unwrap();
        for y in 0..200 {
            for (x, px) in img
                .at_row_mut::<core::Vec3b>(y)
                .unwrap()
                .iter_mut()
                .enumerate()
            {
                let v = (60 + (x as i32 / 3 + y) % 40) as u8;
                *px = core::Vec3b::from([v, v, v]);
            }
        }
        let (ox, oy) = offset;
        let target = [
            (Rect::new(100 + ox, 80 + oy, 30, 12), 230.0),
            (Rect::new(110 + ox, 92 + oy, 10, 24), 20.0),
            (Rect::new(96 + ox, 104 + oy, 12, 8), 180.0),
        ];
        for (r, v) in target {
            imgproc::rectangle(&mut img, r, Scalar::all(v), -1, 8, 0).unwrap();
        }
        imgproc::circle(
            &mut img,
            core::Point::new(40, 40),
            15,
            Scalar::all(200.0),
            -1,
            8,
            0,
        )
        .unwrap();
        img
    }

    #[test]
    fn the_peak_follows_a_shifted_patch() {
        let first = scene((0, 0));
        let bbox = BBox::new(94.0, 78.0, 40.0, 40.0);
        let cf = CorrelationFilter::new(CfConfig::default(), &first, &bbox).unwrap();
        // Unmoved: the peak is at the centre, and clear.
        let still = cf.detect(&first, bbox.center(), (40.0, 40.0)).unwrap();
        assert!((still.center.0 - 114.0).abs() < 1.5, "{still:?}");
        assert!((still.center.1 - 98.0).abs() < 1.5, "{still:?}");
        assert!(still.psr > 8.0, "{still:?}");
        // The target moved by (+9, -6): searched from the old centre, found at the new.
        let moved = scene((9, -6));
        let found = cf.detect(&moved, bbox.center(), (40.0, 40.0)).unwrap();
        assert!((found.center.0 - 123.0).abs() < 2.0, "{found:?}");
        assert!((found.center.1 - 92.0).abs() < 2.0, "{found:?}");
        assert!(found.psr > 5.0, "{found:?}");
        // Nothing like the target (a flat image): no clear peak.
        let flat = Mat::new_rows_cols_with_default(200, 240, CV_8UC3, Scalar::all(128.0)).unwrap();
        let none = cf.detect(&flat, bbox.center(), (40.0, 40.0)).unwrap();
        assert!(none.psr < found.psr / 2.0, "{none:?} vs {found:?}");
    }

    /// A 16x16 target (a dark square with a bright bar) at (60,52) and, beside it
    /// inside the filter's window, a bright post and a kerb line: either can be left
    /// out.
    fn target_and_kerb(target: bool, kerb: bool) -> Mat {
        let mut img =
            Mat::new_rows_cols_with_default(120, 200, CV_8UC3, Scalar::all(90.0)).unwrap();
        let kerb_parts = [
            (Rect::new(44, 36, 4, 50), 230.0),
            (Rect::new(30, 74, 70, 3), 230.0),
        ];
        let target_parts = [
            (Rect::new(60, 52, 16, 16), 40.0),
            (Rect::new(63, 57, 10, 5), 150.0),
        ];
        let parts = kerb_parts
            .iter()
            .filter(|_| kerb)
            .chain(target_parts.iter().filter(|_| target));
        for (r, v) in parts {
            imgproc::rectangle(&mut img, *r, Scalar::all(*v), -1, 8, 0).unwrap();
        }
        img
    }

    #[test]
    fn a_small_target_is_learnt_before_the_background_edges() {
        let bbox = BBox::new(60.0, 52.0, 16.0, 16.0);
        let psr = |surround_weight: f32, target: bool, kerb: bool| {
            let config = CfConfig {
                surround_weight,
                ..CfConfig::default()
            };
            let cf = CorrelationFilter::new(config, &target_and_kerb(true, true), &bbox).unwrap();
            cf.detect(&target_and_kerb(target, kerb), bbox.center(), (16.0, 16.0))
                .unwrap()
                .psr
        };
        // Trained on the target beside the kerb, the filter answers the target alone
        // more clearly, and the kerb alone less, when the background counted half in
        // training (PSR 118 and 4.7) than when it counted fully (82 and 5.8).
        let weighted = CfConfig::default().surround_weight;
        assert!(weighted < 1.0);
        let (target_weighted, target_plain) = (psr(weighted, true, false), psr(1.0, true, false));
        let (kerb_weighted, kerb_plain) = (psr(weighted, false, true), psr(1.0, false, true));
        assert!(
            target_weighted > 1.2 * target_plain,
            "target alone: PSR {target_weighted:.1} against {target_plain:.1}"
        );
        assert!(
            kerb_weighted < kerb_plain,
            "kerb alone: PSR {kerb_weighted:.1} against {kerb_plain:.1}"
        );
    }

    #[test]
    fn features_have_the_template_shape() {
        let img = scene((0, 0));
        let f = features(&img, (10.0, 10.0), (60.0, 40.0), Size::new(48, 32), 4).unwrap();
        assert_eq!(f.len(), CHANNELS);
        for c in &f {
            assert_eq!((c.cols(), c.rows()), (12, 8));
        }
    }
}
