//! Where a board's centre is sharpest along a focal sweep: the `in_focus` view a calibration
//! needs to pin the lens-to-sensor distance (corners alone give a long lens's to about 0.1 mm;
//! see `model::defocus_in`). Pure: frames' pixels and positions in, a position out.
//!
//! The focus measure is Tenengrad's: the mean squared Sobel gradient over a window about the
//! board's centre, after a 3 x 3 box filter (a camera's pixel noise adds a floor to a gradient
//! measure and the filter lowers it ninefold, while a chessboard's edges, blurred over several
//! pixels by the time they matter, pass). A defocused edge's gradient falls as the blur spot
//! grows, so the measure peaks where the spot is smallest; near the peak its logarithm is
//! close to a parabola (a Gaussian spot's energy), which [`peak`] fits.

use super::Board;
use thiserror::Error;

/// A focus measure at one position of the swept axis.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, schemars::JsonSchema)]
pub struct Sample {
    /// The axis position (mm or degrees, as the stage reports).
    pub position: f64,
    /// Tenengrad over the window (grey levels squared).
    pub sharpness: f64,
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum PeakError {
    #[error("fewer than 3 samples")]
    TooFew,
    #[error("the sharpest sample is at an end of the range ({0}, mm or degrees): the peak lies beyond it")]
    AtEnd(f64),
    #[error("no peak: the focus measure is flat over the range (no texture in the window?)")]
    Flat,
}

/// The window about the board's centre: its image there, and half a side of about one square
/// (the X-corners at the centre are the texture), from a view's corners.
pub fn window(board: &Board, corners: &[Option<[f64; 2]>]) -> Option<([f64; 2], u32)> {
    // The inner corners nearest the board's centre (one, two or four of them).
    let distance = |id: usize| {
        let [x, y, _] = board.corner(id);
        x.hypot(y)
    };
    let nearest = (0..board.corners())
        .map(distance)
        .fold(f64::INFINITY, f64::min);
    let central: Vec<[f64; 2]> = (0..board.corners())
        .filter(|&id| distance(id) <= nearest + 1e-9)
        .filter_map(|id| corners.get(id).copied().flatten())
        .collect();
    if central.is_empty() {
        return None;
    }
    let n = central.len() as f64;
    let center = [
        central.iter().map(|c| c[0]).sum::<f64>() / n,
        central.iter().map(|c| c[1]).sum::<f64>() / n,
    ];
    // One square: the median spacing of neighbouring corners along the rows.
    let cols = board.inner_corners[0] as usize;
    let mut spacing: Vec<f64> = corners
        .chunks(cols)
        .flat_map(|row| row.windows(2))
        .filter_map(|w| Some((w[0]?, w[1]?)))
        .map(|(a, b)| (a[0] - b[0]).hypot(a[1] - b[1]))
        .collect();
    spacing.sort_by(f64::total_cmp);
    let square = spacing.get(spacing.len() / 2).copied()?;
    Some((center, (square.round() as u32).clamp(6, 64)))
}

/// The focus measure (`quality::focus`: normalised Tenengrad of the 3 x 3 box-filtered image)
/// over the window `center +- half` (clipped to the frame), or `None` when the window leaves
/// nothing of it.
pub fn sharpness(image: &image::GrayImage, center: [f64; 2], half: u32) -> Option<f64> {
    let (cx, cy) = (center[0].floor(), center[1].floor());
    let half = f64::from(half);
    let clip = |a: f64| a.max(0.0) as usize;
    let window = [
        clip(cx - half),
        clip(cy - half),
        clip(cx + half + 1.0),
        clip(cy + half + 1.0),
    ];
    crate::quality::focus::measure_region(
        image.as_raw(),
        image.width(),
        image.height(),
        window,
        |_, _| true,
    )
}

/// The position of the sharpest focus: a parabola fitted by least squares to the logarithm of
/// the measure at the sharpest sample and the samples beside it (two each side where there are,
/// all at least half the peak's), its vertex. The samples must be in order of position.
pub fn peak(samples: &[Sample]) -> Result<f64, PeakError> {
    if samples.len() < 3 {
        return Err(PeakError::TooFew);
    }
    let (k, best) = samples
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.sharpness.total_cmp(&b.1.sharpness))
        .ok_or(PeakError::TooFew)?;
    let low = samples
        .iter()
        .map(|s| s.sharpness)
        .fold(f64::INFINITY, f64::min);
    if !(best.sharpness > 0.0) || best.sharpness <= low * 1.05 {
        return Err(PeakError::Flat);
    }
    if k == 0 || k == samples.len() - 1 {
        return Err(PeakError::AtEnd(best.position));
    }
    let from = k.saturating_sub(2);
    let to = (k + 2).min(samples.len() - 1);
    let near: Vec<(f64, f64)> = (from..=to)
        .filter(|&i| i.abs_diff(k) <= 1 || samples[i].sharpness >= 0.5 * best.sharpness)
        .map(|i| {
            let s = samples[i];
            (
                s.position - best.position,
                s.sharpness.max(f64::MIN_POSITIVE).ln(),
            )
        })
        .collect();
    // Least squares y = a + b x + c x^2 (normal equations, 3 x 3).
    let mut m = nalgebra::Matrix3::<f64>::zeros();
    let mut r = nalgebra::Vector3::<f64>::zeros();
    for &(x, y) in &near {
        let v = nalgebra::Vector3::new(1.0, x, x * x);
        m += v * v.transpose();
        r += v * y;
    }
    let c = m.lu().solve(&r).ok_or(PeakError::Flat)?;
    if c[2] >= 0.0 {
        return Err(PeakError::Flat);
    }
    let vertex = -c[1] / (2.0 * c[2]);
    // Never past the neighbours of the sharpest sample: beyond them the fit is a guess.
    let lo = samples[k - 1].position - best.position;
    let hi = samples[k + 1].position - best.position;
    Ok(best.position + vertex.clamp(lo.min(hi), lo.max(hi)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples(f: impl Fn(f64) -> f64, from: f64, step: f64, n: usize) -> Vec<Sample> {
        (0..n)
            .map(|i| {
                let position = from + step * i as f64;
                Sample {
                    position,
                    sharpness: f(position),
                }
            })
            .collect()
    }

    #[test]
    fn the_peak_of_a_gaussian_measure_is_found_between_samples() {
        // A Gaussian's logarithm is a parabola: the fit is exact wherever the peak lies.
        for true_peak in [160.013, 160.0, 159.97] {
            let s = samples(
                |x| 5.0 * (-((x - true_peak) / 0.04).powi(2)).exp(),
                159.9,
                0.02,
                11,
            );
            let p = peak(&s).unwrap();
            assert!((p - true_peak).abs() < 1e-9, "{p} against {true_peak}");
        }
        // Off the Gaussian (a Lorentzian), to a fraction of a step.
        let s = samples(
            |x| 1.0 / (1.0 + ((x - 160.013) / 0.04).powi(2)),
            159.9,
            0.02,
            11,
        );
        let p = peak(&s).unwrap();
        assert!((p - 160.013).abs() < 0.004, "{p}");
    }

    #[test]
    fn a_peak_at_the_end_or_no_peak_is_refused() {
        let rising = samples(|x| x, 0.0, 1.0, 5);
        assert_eq!(peak(&rising), Err(PeakError::AtEnd(4.0)));
        let flat = samples(|_| 2.0, 0.0, 1.0, 5);
        assert_eq!(peak(&flat), Err(PeakError::Flat));
        assert_eq!(peak(&rising[..2]), Err(PeakError::TooFew));
    }

    #[test]
    fn sharpness_falls_as_an_edge_blurs() {
        // A vertical edge blurred by a box of width b: steeper (sharper) for smaller b.
        let edge = |b: f64| {
            image::GrayImage::from_fn(64, 64, |x, _| {
                let t = ((f64::from(x) + 0.5 - 32.0) / b + 0.5).clamp(0.0, 1.0);
                image::Luma([(40.0 + 160.0 * t).round() as u8])
            })
        };
        let m: Vec<f64> = [1.0, 3.0, 6.0, 12.0]
            .iter()
            .map(|&b| sharpness(&edge(b), [32.0, 32.0], 10).unwrap())
            .collect();
        assert!(m.windows(2).all(|w| w[0] > w[1]), "{m:?}");
        // A window off the frame leaves nothing to measure.
        assert!(sharpness(&edge(1.0), [200.0, 200.0], 10).is_none());
    }

    #[test]
    fn the_window_is_the_board_centre_one_square_across() {
        let board = Board {
            inner_corners: [3, 3],
            square_mm: 1.0,
        };
        let corners: Vec<Option<[f64; 2]>> = (0..9)
            .map(|id| {
                Some([
                    100.0 + 20.0 * (id % 3) as f64,
                    50.0 + 20.0 * (id / 3) as f64,
                ])
            })
            .collect();
        assert_eq!(window(&board, &corners), Some(([120.0, 70.0], 20)));
        // An even board: the four central corners' mean.
        let even = Board {
            inner_corners: [4, 2],
            square_mm: 1.0,
        };
        let corners: Vec<Option<[f64; 2]>> = (0..8)
            .map(|id| Some([10.0 * (id % 4) as f64, 10.0 * (id / 4) as f64]))
            .collect();
        assert_eq!(window(&even, &corners), Some(([15.0, 5.0], 10)));
    }
}
