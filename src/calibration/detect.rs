//! Chessboard inner corners in a frame, numbered as [`Board`] numbers them: `calib-targets`
//! (ChESS corners, then a labelled grid) does the finding, this module the numbering.
//!
//! The numbering: the detector labels a grid `(u, v)` with u to the right and v down in the
//! image, `(0, 0)` at the visual top-left. A board seen from its front appears in the image
//! turned, never mirrored (the lens inverts the image: a rotation by half a turn), so the
//! detector's labels are the board's `(column, row)` turned by a multiple of a quarter turn;
//! which one is fixed by the grid's extents (columns across or down) and, for the half-turn
//! twins, by the detector's top-left rule. A half-turn of the labels is a half-turn of the
//! board's pose about its normal: as good a pose, so a view alone never minds; views of one
//! placement must agree, and do, because small stage steps do not turn the image.
//!
//! Positions are converted to OPTICS.md's pixel convention (pixel centres at integer + 0.5):
//! the detector, and the refinement here, put centres on integers.

use super::Board;
use crate::optics::InvalidInput;
use calib_targets::chessboard::ChessboardParams;
use calib_targets::detect;

/// A board's corners by id, in pixels.
pub type Corners = Vec<Option<[f64; 2]>>;

/// Why a frame gave no numbered board.
#[derive(Debug, Clone, PartialEq)]
pub enum DetectError {
    /// No chessboard grid found.
    NotFound(String),
    /// A grid was found, but not the whole board: its corners cannot be numbered.
    Partial { found: [usize; 2], board: [u32; 2] },
}

impl std::fmt::Display for DetectError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DetectError::NotFound(why) => write!(f, "no chessboard found ({why})"),
            DetectError::Partial { found, board } => write!(
                f,
                "a {} x {} grid of corners found, not the board's {} x {}: a partial board \
                 cannot be numbered (move it wholly into view)",
                found[0], found[1], board[0], board[1]
            ),
        }
    }
}

/// Whether a board can be numbered from an image at all: with as many inner-corner columns as
/// rows, a quarter turn is a symmetry of the grid.
pub fn check_board(board: &Board) -> Result<(), InvalidInput> {
    if board.inner_corners[0] == board.inner_corners[1] {
        return Err(InvalidInput::new(
            "target.inner_corners",
            "a board with as many inner-corner columns as rows cannot be numbered from an \
             image (a quarter turn is a symmetry): use, say, 9 x 7",
        ));
    }
    Ok(())
}

/// The board's corners in `image` by id (a partial board is refused, so every entry is
/// `Some`).
///
/// Coarse to fine: the ChESS response looks at a ring of a few pixels, which a defocused
/// corner (a Scheimpflug frame is sharp along a line and blurred away from it) spreads past;
/// so the board is found on the frame shrunk 1, 2, 3 or 4 times, the first scale where the
/// whole grid is labelled, and each corner is then refined on the full frame by the gradient
/// saddle of the smoothed intensity (a blurred X-corner is a saddle: see `Gradients::refine`).
/// On the built-in rig's rendered views (8 bit, noisy, blurred across the frame) the corners
/// sit 0.15 px RMS from where the optics put them (tests/calibration_images.rs).
pub fn detect_board(
    image: &image::GrayImage,
    board: &Board,
) -> Result<Vec<Option<[f64; 2]>>, DetectError> {
    let mut last = DetectError::NotFound("empty frame".into());
    for scale in 1..=4u32 {
        let shrunk;
        let view = if scale == 1 {
            image
        } else {
            shrunk = image::imageops::resize(
                image,
                (image.width() / scale).max(1),
                (image.height() / scale).max(1),
                image::imageops::FilterType::Triangle,
            );
            &shrunk
        };
        match label(view, board) {
            Ok((corners, cell_px)) => {
                let s = scale as f64;
                let half = (0.3 * cell_px * s).clamp(3.0, 30.0);
                let gray = Gradients::new(image, (0.08 * cell_px * s).clamp(1.0, 8.0));
                return Ok(corners
                    .into_iter()
                    .map(|c| {
                        c.map(|[x, y]| {
                            // The detector's pixel centres are on integers, at every scale.
                            let full = [(x + 0.5) * s - 0.5, (y + 0.5) * s - 0.5];
                            let [u, v] = gray.refine(full, half).unwrap_or(full);
                            [u + 0.5, v + 0.5]
                        })
                    })
                    .collect());
            }
            Err(e) => last = e,
        }
    }
    Err(last)
}

/// The board's corners by id at one scale (the detector's coordinates: pixel centres on
/// integers), and the grid's cell size in pixels.
fn label(image: &image::GrayImage, board: &Board) -> Result<(Corners, f64), DetectError> {
    let config = detect::default_chess_config();
    let found = detect::detect_chessboard_best(image, &config, &ChessboardParams::sweep_default())
        .map_err(|e| DetectError::NotFound(e.to_string()))?;
    let (cols, rows) = (board.inner_corners[0] as i64, board.inner_corners[1] as i64);
    let max_u = found
        .corners
        .iter()
        .map(|c| c.grid.u as i64)
        .max()
        .unwrap_or(-1);
    let max_v = found
        .corners
        .iter()
        .map(|c| c.grid.v as i64)
        .max()
        .unwrap_or(-1);
    let extent = [(max_u + 1) as usize, (max_v + 1) as usize];
    let across = extent == [cols as usize, rows as usize];
    let down = extent == [rows as usize, cols as usize];
    if !(across || down) || found.corners.len() != board.corners() {
        return Err(DetectError::Partial {
            found: extent,
            board: board.inner_corners,
        });
    }
    let mut out = vec![None; board.corners()];
    for c in &found.corners {
        let (u, v) = (c.grid.u as i64, c.grid.v as i64);
        // Columns across: the labels are the board's own (or their half-turn twin, which the
        // top-left rule picked). Columns down: a quarter turn, c = v, r = rows - 1 - u.
        let (col, row) = if across { (u, v) } else { (v, rows - 1 - u) };
        let id = (row * cols + col) as usize;
        out[id] = Some([c.position.x as f64, c.position.y as f64]);
    }
    // The cell size from neighbouring corners along a row (the detector's own estimate is
    // optional).
    let cell = found.cell_size.map(|c| c as f64).unwrap_or_else(|| {
        let a = out[0].unwrap_or([0.0, 0.0]);
        let b = out[1].unwrap_or([1.0, 0.0]);
        (a[0] - b[0]).hypot(a[1] - b[1])
    });
    Ok((out, cell))
}

/// A frame smoothed for corner refinement.
struct Gradients {
    width: usize,
    height: usize,
    smooth: Vec<f32>,
}

impl Gradients {
    /// Gradients of the frame smoothed by a Gaussian of `sigma` px: smoothing by a symmetric
    /// kernel keeps a saddle where it is (it is one more symmetric blur), and the noise of a
    /// blurred corner's faint gradients would otherwise steer the estimate by pixels.
    fn new(image: &image::GrayImage, sigma: f64) -> Gradients {
        let (w, h) = (image.width() as usize, image.height() as usize);
        let r = (3.0 * sigma).ceil().max(1.0) as i64;
        let kernel: Vec<f32> = (-r..=r)
            .map(|k| (-(k * k) as f64 / (2.0 * sigma * sigma)).exp() as f32)
            .collect();
        let norm: f32 = kernel.iter().sum();
        let kernel: Vec<f32> = kernel.iter().map(|k| k / norm).collect();
        let clamp = |v: i64, n: usize| v.clamp(0, n as i64 - 1) as usize;
        let px = image.as_raw();
        let mut across = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                across[y * w + x] = kernel
                    .iter()
                    .enumerate()
                    .map(|(i, k)| k * px[y * w + clamp(x as i64 + i as i64 - r, w)] as f32)
                    .sum();
            }
        }
        let mut smooth = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                smooth[y * w + x] = kernel
                    .iter()
                    .enumerate()
                    .map(|(i, k)| k * across[clamp(y as i64 + i as i64 - r, h) * w + x])
                    .sum();
            }
        }
        Gradients {
            width: w,
            height: h,
            smooth,
        }
    }

    /// The saddle near `start` (pixel centres on integers): the stationary point of the
    /// quadratic `I ~ c0 + c1 x + c2 y + c3 x^2 + c4 xy + c5 y^2` fitted (Gaussian weights of
    /// `half / 2`) to the smoothed frame in a window of half-width `half`, recentred until it
    /// moves less than 0.005 px. A blurred X-corner is a saddle of the intensity, where the
    /// gradient vanishes; an estimator that asks every gradient to point across the line to the
    /// corner (Förstner's) holds only for a sharp corner. `None` if the window leaves the
    /// frame, the fit is no saddle, or it runs off.
    fn refine(&self, start: [f64; 2], half: f64) -> Option<[f64; 2]> {
        let mut q = start;
        let r = half.ceil() as i64;
        let sigma2 = (0.5 * half) * (0.5 * half);
        for _ in 0..20 {
            let (cx, cy) = (q[0].round() as i64, q[1].round() as i64);
            if cx - r < 0
                || cy - r < 0
                || cx + r >= self.width as i64
                || cy + r >= self.height as i64
            {
                return None;
            }
            let mut m = nalgebra::Matrix6::<f64>::zeros();
            let mut rhs = nalgebra::Vector6::<f64>::zeros();
            for y in cy - r..=cy + r {
                for x in cx - r..=cx + r {
                    let (dx, dy) = (x as f64 - q[0], y as f64 - q[1]);
                    let w = (-(dx * dx + dy * dy) / (2.0 * sigma2)).exp();
                    let basis = nalgebra::Vector6::new(1.0, dx, dy, dx * dx, dx * dy, dy * dy);
                    let value = self.smooth[y as usize * self.width + x as usize] as f64;
                    m += w * basis * basis.transpose();
                    rhs += w * value * basis;
                }
            }
            let c = m.cholesky()?.solve(&rhs);
            let (hxx, hxy, hyy) = (2.0 * c[3], c[4], 2.0 * c[5]);
            let det = hxx * hyy - hxy * hxy;
            if !(det < 0.0) {
                return None;
            }
            let step = [
                -(hyy * c[1] - hxy * c[2]) / det,
                -(hxx * c[2] - hxy * c[1]) / det,
            ];
            let moved = step[0].hypot(step[1]);
            if !(moved <= half) {
                return None;
            }
            q = [q[0] + step[0], q[1] + step[1]];
            if moved < 0.005 {
                break;
            }
        }
        ((q[0] - start[0]).hypot(q[1] - start[1]) <= half).then_some(q)
    }
}

/// A 16-bit frame as 8 bits for the detector, scaled so that its brightest pixel is 255.
pub fn to_gray8(image: &image::ImageBuffer<image::Luma<u16>, Vec<u16>>) -> image::GrayImage {
    let top = image.pixels().map(|p| p.0[0]).max().unwrap_or(0).max(1) as f64;
    image::GrayImage::from_fn(image.width(), image.height(), |x, y| {
        image::Luma([(image.get_pixel(x, y).0[0] as f64 * 255.0 / top).round() as u8])
    })
}

/// The corners renumbered by a half turn of the board (`id -> N - 1 - id`) when they run the
/// other way from `reference`'s (a view of the same placement): the detector numbers from the
/// visual top-left, which can fall on either end of a board turned near a diagonal, and the
/// views of one placement must agree. Between such views the image turns by a few degrees, so
/// the direction from the first corner to the last tells the two numberings apart.
pub fn align_to(
    reference: &[Option<[f64; 2]>],
    corners: Vec<Option<[f64; 2]>>,
) -> Vec<Option<[f64; 2]>> {
    let span = |c: &[Option<[f64; 2]>]| match (
        c.first().copied().flatten(),
        c.last().copied().flatten(),
    ) {
        (Some(a), Some(b)) => Some([b[0] - a[0], b[1] - a[1]]),
        _ => None,
    };
    match (span(reference), span(&corners)) {
        (Some(r), Some(c)) if r[0] * c[0] + r[1] * c[1] < 0.0 => {
            corners.into_iter().rev().collect()
        }
        _ => corners,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A blurred X-corner at a known sub-pixel point: the refinement finds it.
    #[test]
    fn refinement_finds_a_blurred_saddle() {
        let (x0, y0) = (40.3, 37.7);
        let (s, c) = 0.3f64.sin_cos();
        let img = image::GrayImage::from_fn(80, 80, |x, y| {
            // Area-sampled quadrants, then a soft edge of a few pixels.
            let (dx, dy) = (x as f64 - x0, y as f64 - y0);
            let (u, v) = (c * dx + s * dy, -s * dx + c * dy);
            let e = |t: f64| 0.5 * (1.0 + (t / 3.0).tanh());
            let p = e(u) * e(v) + (1.0 - e(u)) * (1.0 - e(v));
            image::Luma([(40.0 + 160.0 * p).round() as u8])
        });
        let g = Gradients::new(&img, 1.0);
        let q = g.refine([38.0, 39.0], 12.0).unwrap();
        // (The 8-bit rounding breaks the corner's point symmetry by a little.)
        assert!((q[0] - x0).hypot(q[1] - y0) < 0.08, "{q:?}");
    }
}
