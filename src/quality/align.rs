//! The model's registration checked on the pixels, and corrected where they disagree: a
//! rig whose axes home off their optical zero, or whose lens turns about a point that is not its
//! entrance pupil, has frames the model's homography (`quality::register`) misplaces by pixels;
//! so the frame, warped to the reference by it, is matched to the reference tile by tile, and
//! only when the tiles say it is off by more than [`CORRECT_ABOVE_PX`] is the homography
//! corrected by the affine map the tiles' offsets fit.
//!
//! The match: normalised cross-correlation of a tile of the reference against the warped
//! frame, both smoothed by a 3 x 3 box twice (pixel noise out, detail kept), over whole-pixel
//! offsets of up to [`SEARCH_PX`], the peak then located to a fraction of a pixel by a parabola
//! each way. Frames of a sweep differ in focus, and defocus blurs them; a symmetric blur moves
//! no correlation peak, but it lowers it and, blurred by more than the smoothing, flattens it
//! into a plateau as wide as the blur; so a tile whose peak falls under [`MIN_CORRELATION`] or
//! is flat ([`MIN_PEAK_DROP`]), sits on the search's edge, or has too little texture to say,
//! is not counted; with fewer than [`MIN_TILES`] the frame cannot be judged, and the model's
//! homography stands. An offset `d` at reference pixel `p` says the frame's content for `p` is where the
//! homography puts `p + d`: the corrected homography is `H (I + A)`, `d = A p` fitted over the
//! tiles by least squares (an affine map, six numbers: enough for the few tenths of a degree and
//! millimetres of a rig's errors over a frame).

use super::register::apply;
use nalgebra::{Matrix3, Vector2};
use serde::{Deserialize, Serialize};

/// A registration off by less than this (RMS over the tiles, px) is left as the model made it.
pub const CORRECT_ABOVE_PX: f64 = 0.25;
/// The largest offset searched each way (px).
pub const SEARCH_PX: i32 = 8;
/// A tile's correlation peak must reach this to be counted.
pub const MIN_CORRELATION: f64 = 0.8;
/// And fall by this share of itself (the sum of the two sides' drops) one pixel away each way.
/// Matched tiles of two frames in like focus drop by 0.13 to 0.22, a sharp tile against one
/// blurred by 11 px by 0.01 to 0.05 (tests/composite.rs).
pub const MIN_PEAK_DROP: f64 = 0.08;
/// Tiles per side of the grid (at most; tiles that do not fit are left out).
pub const TILES: usize = 7;
/// Fewest counted tiles that may correct a homography.
pub const MIN_TILES: usize = 8;

/// What the pixels said of one frame's registration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ImageCheck {
    /// RMS offset (px) between the reference and the frame warped by the model's homography,
    /// over the counted tiles: the model's registration error as the pixels measure it; none
    /// when no tile could say.
    pub measured_px: Option<f64>,
    /// Tiles counted (of `TILES` x `TILES`).
    pub tiles: usize,
    /// Whether the homography was corrected (measured over [`CORRECT_ABOVE_PX`], with enough
    /// tiles to fit).
    pub corrected: bool,
    /// After the correction, measured again the same way.
    pub after_px: Option<f64>,
}

/// A tile's offset: at reference pixel `at`, the frame's content is where the homography puts
/// `at + offset`.
#[derive(Debug, Clone, Copy)]
pub struct TileOffset {
    pub at: Vector2<f64>,
    pub offset: Vector2<f64>,
}

/// Checks `homography` (reference pixel to frame pixel) on the pixels of `reference` and
/// `frame` (both `width x height`, row-major) and corrects it when they say so: the homography
/// to use and what was measured. A frame the tiles cannot judge (too little texture, too
/// blurred) keeps the model's, with `tiles` saying why.
pub fn check_and_correct(
    reference: &[f32],
    frame: &[f32],
    width: usize,
    height: usize,
    homography: &Matrix3<f64>,
) -> (Matrix3<f64>, ImageCheck) {
    let reference = Smoothed::new(reference, width, height);
    let offsets = tile_offsets(&reference, frame, homography);
    let measured = rms(&offsets);
    let mut check = ImageCheck {
        measured_px: measured.is_finite().then(|| round3(measured)),
        tiles: offsets.len(),
        corrected: false,
        after_px: None,
    };
    if offsets.len() < MIN_TILES || !(measured > CORRECT_ABOVE_PX) {
        return (*homography, check);
    }
    let Some(correction) = fit_affine(&offsets, width, height) else {
        return (*homography, check);
    };
    let corrected = homography * correction;
    let after = tile_offsets(&reference, frame, &corrected);
    // A correction the pixels do not confirm (to at least half the error it corrects) is not
    // kept.
    if after.len() < MIN_TILES || !(rms(&after) < 0.5 * measured) {
        return (*homography, check);
    }
    check.corrected = true;
    check.after_px = Some(round3(rms(&after)));
    (corrected / corrected[(2, 2)], check)
}

fn rms(offsets: &[TileOffset]) -> f64 {
    if offsets.is_empty() {
        return f64::NAN;
    }
    (offsets.iter().map(|t| t.offset.norm_squared()).sum::<f64>() / offsets.len() as f64).sqrt()
}

fn round3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

/// An image smoothed by a 3 x 3 box twice.
struct Smoothed {
    w: usize,
    h: usize,
    data: Vec<f32>,
}

impl Smoothed {
    fn new(pixels: &[f32], w: usize, h: usize) -> Smoothed {
        let mut data = pixels[..w * h].to_vec();
        for _ in 0..2 {
            data = box3(&data, w, h);
        }
        Smoothed { w, h, data }
    }
}

fn box3(src: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut across = src.to_vec();
    for y in 0..h {
        for x in 1..w.saturating_sub(1) {
            let k = y * w + x;
            across[k] = (src[k - 1] + src[k] + src[k + 1]) / 3.0;
        }
    }
    let mut out = across.clone();
    for y in 1..h.saturating_sub(1) {
        for x in 0..w {
            let k = y * w + x;
            out[k] = (across[k - w] + across[k] + across[k + w]) / 3.0;
        }
    }
    out
}

/// Bilinear sample of `img` at pixel coordinates `(u, v)` (centres at + 0.5), `None` off it.
fn sample(img: &[f32], w: usize, h: usize, u: f64, v: f64) -> Option<f32> {
    let (x, y) = (u - 0.5, v - 0.5);
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) {
        return None;
    }
    let (x0, y0) = ((x as usize).min(w - 2), (y as usize).min(h - 2));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let k = y0 * w + x0;
    let top = img[k] * (1.0 - fx) + img[k + 1] * fx;
    let bottom = img[k + w] * (1.0 - fx) + img[k + w + 1] * fx;
    Some(top * (1.0 - fy) + bottom * fy)
}

fn tile_offsets(reference: &Smoothed, frame: &[f32], homography: &Matrix3<f64>) -> Vec<TileOffset> {
    let (w, h) = (reference.w, reference.h);
    let side = (w.min(h) / (TILES + 1)).clamp(16, 96);
    let s = SEARCH_PX as usize;
    let reach = side + 2 * s;
    if w < reach + 8 || h < reach + 8 {
        return Vec::new();
    }
    // Tile origins spread evenly, a margin of the search's reach kept from the edges.
    let origins = |n: usize| -> Vec<usize> {
        let span = n - reach - 8;
        (0..TILES)
            .map(|k| 4 + s + span * k / (TILES - 1).max(1))
            .collect()
    };
    let mut out = Vec::new();
    for &y0 in &origins(h) {
        for &x0 in &origins(w) {
            // The frame warped to the reference over the tile and the search's margin, then
            // smoothed as the reference was.
            let mut patch = vec![0.0f32; reach * reach];
            let mut whole = true;
            'fill: for j in 0..reach {
                for i in 0..reach {
                    let p = Vector2::new((x0 - s + i) as f64 + 0.5, (y0 - s + j) as f64 + 0.5);
                    let Some(q) = apply(homography, &p) else {
                        whole = false;
                        break 'fill;
                    };
                    match sample(frame, w, h, q.x, q.y) {
                        Some(v) => patch[j * reach + i] = v,
                        None => {
                            whole = false;
                            break 'fill;
                        }
                    }
                }
            }
            if !whole {
                continue;
            }
            let patch = box3(&box3(&patch, reach, reach), reach, reach);
            if let Some(d) = match_tile(reference, x0, y0, side, &patch, reach, s) {
                out.push(TileOffset {
                    at: Vector2::new(x0 as f64 + side as f64 / 2.0, y0 as f64 + side as f64 / 2.0),
                    offset: d,
                });
            }
        }
    }
    out
}

/// The offset of the best normalised cross-correlation of the reference's tile at `(x0, y0)`
/// (`side` square) within `patch` (the tile grown by `s` each way), to a fraction of a pixel;
/// `None` when the tile cannot say.
fn match_tile(
    reference: &Smoothed,
    x0: usize,
    y0: usize,
    side: usize,
    patch: &[f32],
    reach: usize,
    s: usize,
) -> Option<Vector2<f64>> {
    let w = reference.w;
    let n = (side * side) as f64;
    let tile: Vec<f32> = (0..side)
        .flat_map(|j| {
            reference.data[(y0 + j) * w + x0..(y0 + j) * w + x0 + side]
                .iter()
                .copied()
        })
        .collect();
    let mean = tile.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let centred: Vec<f32> = tile.iter().map(|&v| (f64::from(v) - mean) as f32).collect();
    let energy = centred
        .iter()
        .map(|&v| f64::from(v) * f64::from(v))
        .sum::<f64>();
    // Texture: a standard deviation of at least a thousandth of the mean level (and some).
    if !(energy / n > (1e-3 * mean.abs()).powi(2).max(1e-6)) {
        return None;
    }
    let span = 2 * s + 1;
    let mut score = vec![f64::NEG_INFINITY; span * span];
    for dy in 0..span {
        for dx in 0..span {
            let (mut sum, mut sum2, mut cross) = (0.0f64, 0.0f64, 0.0f64);
            for j in 0..side {
                let row = &patch[(dy + j) * reach + dx..(dy + j) * reach + dx + side];
                let t = &centred[j * side..(j + 1) * side];
                let (mut a, mut b, mut c) = (0.0f32, 0.0f32, 0.0f32);
                for (p, q) in row.iter().zip(t) {
                    a += p;
                    b += p * p;
                    c += p * q;
                }
                sum += f64::from(a);
                sum2 += f64::from(b);
                cross += f64::from(c);
            }
            let var = sum2 - sum * sum / n;
            if var > 0.0 {
                score[dy * span + dx] = cross / (var * energy).sqrt();
            }
        }
    }
    let (best, &peak) = score.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
    let (bx, by) = (best % span, best / span);
    if !(peak >= MIN_CORRELATION) || bx == 0 || by == 0 || bx == span - 1 || by == span - 1 {
        return None;
    }
    let vertex = |a: f64, c: f64| {
        let den = a - 2.0 * peak + c;
        if den < 0.0 {
            (0.5 * (a - c) / den).clamp(-0.5, 0.5)
        } else {
            0.0
        }
    };
    // A peak that is a plateau (a frame far out of focus against a sharp one: the
    // correlation is the blur's disc, flat across its width) says nothing of where it is.
    let drop = |a: f64, c: f64| (2.0 * peak - a - c) / peak;
    if drop(score[by * span + bx - 1], score[by * span + bx + 1]) < MIN_PEAK_DROP
        || drop(score[(by - 1) * span + bx], score[(by + 1) * span + bx]) < MIN_PEAK_DROP
    {
        return None;
    }
    let fx = vertex(score[by * span + bx - 1], score[by * span + bx + 1]);
    let fy = vertex(score[(by - 1) * span + bx], score[(by + 1) * span + bx]);
    Some(Vector2::new(
        bx as f64 + fx - s as f64,
        by as f64 + fy - s as f64,
    ))
}

/// The affine map `p -> p + A p + b` (as a homography) that the tiles' offsets fit by least
/// squares, with offsets more than 3 times the median residual (and 0.3 px) from it dropped
/// once; coordinates about the frame's centre for conditioning.
fn fit_affine(offsets: &[TileOffset], width: usize, height: usize) -> Option<Matrix3<f64>> {
    let c = Vector2::new(width as f64 / 2.0, height as f64 / 2.0);
    let solve = |set: &[&TileOffset]| -> Option<[f64; 6]> {
        if set.len() < 3 {
            return None;
        }
        let mut a = nalgebra::Matrix3::<f64>::zeros();
        let mut bx = nalgebra::Vector3::<f64>::zeros();
        let mut by = nalgebra::Vector3::<f64>::zeros();
        for t in set {
            let p = t.at - c;
            let row = nalgebra::Vector3::new(p.x, p.y, 1.0);
            a += row * row.transpose();
            bx += row * t.offset.x;
            by += row * t.offset.y;
        }
        let lu = a.lu();
        let x = lu.solve(&bx)?;
        let y = lu.solve(&by)?;
        Some([x[0], x[1], x[2], y[0], y[1], y[2]])
    };
    let residual = |m: &[f64; 6], t: &TileOffset| {
        let p = t.at - c;
        let d = Vector2::new(
            m[0] * p.x + m[1] * p.y + m[2],
            m[3] * p.x + m[4] * p.y + m[5],
        );
        (d - t.offset).norm()
    };
    let all: Vec<&TileOffset> = offsets.iter().collect();
    let first = solve(&all)?;
    let mut errors: Vec<f64> = offsets.iter().map(|t| residual(&first, t)).collect();
    errors.sort_by(f64::total_cmp);
    let limit = (3.0 * errors[errors.len() / 2]).max(0.3);
    let kept: Vec<&TileOffset> = offsets
        .iter()
        .filter(|t| residual(&first, t) <= limit)
        .collect();
    let m = if kept.len() >= MIN_TILES {
        solve(&kept)?
    } else {
        first
    };
    // p + A (p - c) + b, in homogeneous pixel coordinates.
    let (a, b) = (
        Matrix3::new(m[0], m[1], 0.0, m[3], m[4], 0.0, 0.0, 0.0, 0.0),
        Vector2::new(m[2], m[5]),
    );
    let mut t = Matrix3::identity() + a;
    let shift = b - Vector2::new(m[0] * c.x + m[1] * c.y, m[3] * c.x + m[4] * c.y);
    t[(0, 2)] += shift.x;
    t[(1, 2)] += shift.y;
    Some(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth random texture (sums of a few sinusoids at random phases).
    fn texture(w: usize, h: usize, shift: [f64; 2], scale: f64) -> Vec<f32> {
        let waves = [
            (0.21, 0.07, 0.3),
            (-0.05, 0.17, 1.1),
            (0.13, -0.19, 2.0),
            (0.31, 0.23, 0.7),
            (-0.27, 0.11, 2.9),
        ];
        (0..w * h)
            .map(|k| {
                let (u, v) = ((k % w) as f64 + 0.5, (k / w) as f64 + 0.5);
                let (x, y) = (3.0 * (u - shift[0]) * scale, 3.0 * (v - shift[1]) * scale);
                let s: f64 = waves
                    .iter()
                    .map(|(a, b, p)| (a * x + b * y + p).sin())
                    .sum();
                (1000.0 + 150.0 * s) as f32
            })
            .collect()
    }

    /// A frame that is the reference moved by 1.7 px right and 0.6 down, and scaled by 0.4 %:
    /// the identity homography is measured off by about that and corrected to a small fraction
    /// of it; the true homography is measured right and left alone.
    #[test]
    fn an_offset_frame_is_measured_and_corrected() {
        let (w, h) = (320, 256);
        let reference = texture(w, h, [0.0, 0.0], 1.0);
        let frame = texture(w, h, [1.7, 0.6], 1.0 / 1.004);
        let (corrected, check) = check_and_correct(&reference, &frame, w, h, &Matrix3::identity());
        assert!(check.tiles >= 40, "{check:?}");
        let measured = check.measured_px.unwrap();
        assert!(measured > 1.7 && measured < 3.2, "{check:?}");
        assert!(
            check.corrected && check.after_px.unwrap() < 0.05,
            "{check:?}"
        );
        // The frame's content for reference pixel p is at p scaled about the origin and moved.
        for p in [[40.0, 30.0], [280.0, 220.0], [160.0, 128.0]] {
            let q = apply(&corrected, &Vector2::new(p[0], p[1])).unwrap();
            let want = Vector2::new(p[0] * 1.004 + 1.7, p[1] * 1.004 + 0.6);
            assert!((q - want).norm() < 0.05, "{p:?}: {q} vs {want}");
        }
        let truth = Matrix3::new(1.004, 0.0, 1.7, 0.0, 1.004, 0.6, 0.0, 0.0, 1.0);
        let (kept, check) = check_and_correct(&reference, &frame, w, h, &truth);
        assert!(
            !check.corrected && check.measured_px.unwrap() < 0.05,
            "{check:?}"
        );
        assert_eq!(kept, truth);
    }

    #[test]
    fn a_blank_frame_cannot_be_judged() {
        let (w, h) = (320, 256);
        let blank = vec![500.0f32; w * h];
        let (kept, check) = check_and_correct(&blank, &blank, w, h, &Matrix3::identity());
        assert_eq!((check.tiles, check.corrected), (0, false));
        assert_eq!(kept, Matrix3::identity());
    }
}
