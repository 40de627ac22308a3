//! How sharp a frame is, over the whole frame and on a grid of tiles: the focus measure every
//! sweep frame carries in its manifest record, and `GET /v1/camera/frame?quality=1` reports.
//!
//! The measure is Tenengrad (Krotkov 1987; among the most robust of the measures Pertuz et al.
//! 2013 compare): the mean squared Sobel gradient magnitude, taken after a 3 x 3 box filter
//! (pixel noise adds gradient energy at every focus alike, which flattens the curve toward its
//! tails), and divided by the squared mean intensity, so that exposure and gain cancel: a
//! dimensionless number, larger when sharper, comparable between the frames of one scene (not
//! between scenes: a busier texture has more gradient at any focus). Against the simulator's
//! true blur it falls monotonically as the blur grows, in the whole frame and tile by tile
//! (tests/frame_quality.rs).
//!
//! Tiles: the frame cut into [`TILE_COLUMNS`] x [`TILE_ROWS`] (tile `(c, r)` holds the pixel
//! columns `c w / C .. (c + 1) w / C` and rows likewise), row-major from the top-left; a
//! Scheimpflug frame is sharp along a line, and the tiles say where.

use serde::{Deserialize, Serialize};

pub const TILE_COLUMNS: u32 = 8;
pub const TILE_ROWS: u32 = 8;

/// A frame's focus measure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct FocusMeasure {
    /// The whole frame's normalised Tenengrad (dimensionless; larger is sharper).
    pub focus: f64,
    /// [columns, rows] of the tile grid.
    pub tiles: [u32; 2],
    /// Each tile's, row-major from the top-left tile.
    pub tile_focus: Vec<f64>,
}

impl FocusMeasure {
    /// Tile `(column, row)`'s measure, `None` outside the grid.
    pub fn tile(&self, column: u32, row: u32) -> Option<f64> {
        let [c, r] = self.tiles;
        (column < c && row < r).then(|| self.tile_focus[(row * c + column) as usize])
    }

    /// The tile that holds pixel `(u, v)` (pixel centres at integer + 0.5) of a `width x
    /// height` frame.
    pub fn tile_of(&self, width: u32, height: u32, u: f64, v: f64) -> Option<[u32; 2]> {
        let [c, r] = self.tiles;
        if !(u >= 0.0 && v >= 0.0 && u < width as f64 && v < height as f64) {
            return None;
        }
        let column = ((u * c as f64 / width as f64) as u32).min(c - 1);
        let row = ((v * r as f64 / height as f64) as u32).min(r - 1);
        Some([column, row])
    }
}

/// The measure of a `width x height` frame of `pixels` (row-major; any bit depth). A frame too
/// small for the filters (under 5 x 5) or black measures 0.
pub fn measure<P: Copy + Into<f32>>(pixels: &[P], width: u32, height: u32) -> FocusMeasure {
    let (w, h) = (width as usize, height as usize);
    let (tc, tr) = (TILE_COLUMNS as usize, TILE_ROWS as usize);
    let mut gradient = vec![0.0f64; tc * tr];
    let mut intensity = vec![0.0f64; tc * tr];
    let mut count = vec![0u64; tc * tr];
    let tile_of_x: Vec<usize> = (0..w).map(|x| (x * tc / w.max(1)).min(tc - 1)).collect();
    box_sobel(pixels, w, h, [0, 0, w, h], |y, xs, g2, mean| {
        let tile_row = (y * tr / h).min(tr - 1) * tc;
        for (k, x) in xs.enumerate() {
            let t = tile_row + tile_of_x[x];
            gradient[t] += f64::from(g2[k]);
            intensity[t] += f64::from(mean[k]);
            count[t] += 1;
        }
    });
    let total = normalised(
        gradient.iter().sum(),
        intensity.iter().sum(),
        count.iter().sum(),
    );
    FocusMeasure {
        focus: total,
        tiles: [TILE_COLUMNS, TILE_ROWS],
        tile_focus: (0..tc * tr)
            .map(|t| normalised(gradient[t], intensity[t], count[t]))
            .collect(),
    }
}

/// The measure over the pixels of `window` (`[x0, y0, x1, y1)`, clipped to the frame) for
/// which `inside(x, y)` holds: the iris ring's sharpness (`quality::iris`), a calibration
/// board's. `None` when no pixel is left to measure or they are black. Not rounded: a focus
/// search fits a parabola through a few of them.
pub fn measure_region<P: Copy + Into<f32>>(
    pixels: &[P],
    width: u32,
    height: u32,
    window: [usize; 4],
    inside: impl Fn(usize, usize) -> bool,
) -> Option<f64> {
    let (mut g, mut i, mut n) = (0.0f64, 0.0f64, 0u64);
    box_sobel(
        pixels,
        width as usize,
        height as usize,
        window,
        |y, xs, g2, mean| {
            for (k, x) in xs.enumerate() {
                if inside(x, y) {
                    g += f64::from(g2[k]);
                    i += f64::from(mean[k]);
                    n += 1;
                }
            }
        },
    );
    (n > 0 && i > 0.0).then(|| g * n as f64 / (i * i))
}

/// The 3 x 3 box mean, then Sobel on it (the gradient of pixel noise averaged down before it
/// is squared): for each row `y` of `window` where the filters fit (two pixels in from the
/// frame's edges), `visit(y, xs, g2, mean)` with the columns `xs`, each one's squared Sobel
/// magnitude and its box mean. Sobel reads 8 s on a ramp of slope s; `g2` is divided by 64, so
/// that a ramp reads its slope squared.
fn box_sobel<P: Copy + Into<f32>>(
    pixels: &[P],
    w: usize,
    h: usize,
    window: [usize; 4],
    mut visit: impl FnMut(usize, std::ops::Range<usize>, &[f32], &[f32]),
) {
    if w < 5 || h < 5 || pixels.len() < w * h {
        return;
    }
    let (x0, y0) = (window[0].max(2), window[1].max(2));
    let (x1, y1) = (window[2].min(w - 2), window[3].min(h - 2));
    if x0 >= x1 || y0 >= y1 {
        return;
    }
    // The box means over the window grown by the Sobel's reach, separably: across the row,
    // then down the columns. Local column i is frame column x0 - 1 + i.
    let (bw, bh) = (x1 - x0 + 2, y1 - y0 + 2);
    let mut across = vec![0.0f32; bw * (bh + 2)];
    for j in 0..bh + 2 {
        let row = &pixels[(y0 - 2 + j) * w..(y0 - 1 + j) * w];
        let out = &mut across[j * bw..(j + 1) * bw];
        for (i, o) in out.iter_mut().enumerate() {
            let x = x0 - 1 + i;
            *o = row[x - 1].into() + row[x].into() + row[x + 1].into();
        }
    }
    let mut boxed = vec![0.0f32; bw * bh];
    for j in 0..bh {
        for i in 0..bw {
            boxed[j * bw + i] =
                (across[j * bw + i] + across[(j + 1) * bw + i] + across[(j + 2) * bw + i]) / 9.0;
        }
    }
    let n = x1 - x0;
    let (mut g2, mut mean) = (vec![0.0f32; n], vec![0.0f32; n]);
    for j in 1..bh - 1 {
        let (up, mid, down) = (
            &boxed[(j - 1) * bw..j * bw],
            &boxed[j * bw..(j + 1) * bw],
            &boxed[(j + 1) * bw..(j + 2) * bw],
        );
        for k in 0..n {
            let i = k + 1;
            let gx = (up[i + 1] + 2.0 * mid[i + 1] + down[i + 1])
                - (up[i - 1] + 2.0 * mid[i - 1] + down[i - 1]);
            let gy =
                (down[i - 1] + 2.0 * down[i] + down[i + 1]) - (up[i - 1] + 2.0 * up[i] + up[i + 1]);
            g2[k] = (gx * gx + gy * gy) / 64.0;
            mean[k] = mid[i];
        }
        visit(y0 - 1 + j, x0..x1, &g2, &mean);
    }
}

/// Mean squared gradient over the squared mean intensity: exposure and gain cancel, so a ramp
/// of slope s on a mean m reads (s / m)^2.
fn normalised(g: f64, i: f64, n: u64) -> f64 {
    if n == 0 || !(i > 0.0) {
        return 0.0;
    }
    let mean = i / n as f64;
    round4(g / n as f64 / (mean * mean))
}

/// Four significant digits: what a focus curve needs, and a manifest of 2000 frames of 64
/// tiles stays small.
fn round4(x: f64) -> f64 {
    if x == 0.0 || !x.is_finite() {
        return 0.0;
    }
    let scale = 10f64.powi(3 - x.abs().log10().floor() as i32);
    (x * scale).round() / scale
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ramp of slope `s` (per pixel) on a mean of `m` measures `(s / m)^2` wherever the
    /// filters see it (the ramp centred on the pixels they see): the normalisation's promise.
    #[test]
    fn a_ramp_measures_its_slope_over_its_mean_squared() {
        let (w, h) = (64u32, 48u32);
        let pixels: Vec<f32> = (0..w * h)
            .map(|k| 100.0 + 0.5 * ((k % w) as f32 - 31.5))
            .collect();
        let m = measure(&pixels, w, h);
        let want = (0.5f64 / 100.0).powi(2);
        assert!((m.focus / want - 1.0).abs() < 1e-3, "{} vs {want}", m.focus);
        for t in &m.tile_focus {
            assert!(t > &0.0);
        }
    }

    /// Blurring a texture lowers its measure, a brighter exposure of it does not change it, and
    /// a tile holds what its part of the frame holds.
    #[test]
    fn blur_lowers_it_gain_does_not_and_tiles_are_where_they_say() {
        let (w, h) = (160u32, 120u32);
        let mut state = 12345u64;
        let noise: Vec<f32> = (0..w * h)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((state >> 40) & 0xff) as f32
            })
            .collect();
        let blur = |src: &[f32], passes: usize| {
            let mut a = src.to_vec();
            for _ in 0..passes {
                let b = a.clone();
                for y in 1..h as usize - 1 {
                    for x in 1..w as usize - 1 {
                        let k = y * w as usize + x;
                        a[k] = (b[k - 1]
                            + b[k + 1]
                            + b[k - w as usize]
                            + b[k + w as usize]
                            + 4.0 * b[k])
                            / 8.0;
                    }
                }
            }
            a
        };
        let sharp = measure(&noise, w, h).focus;
        let soft = measure(&blur(&noise, 2), w, h).focus;
        let softer = measure(&blur(&noise, 8), w, h).focus;
        assert!(sharp > soft && soft > softer, "{sharp} {soft} {softer}");
        let bright: Vec<f32> = noise.iter().map(|v| 3.0 * v).collect();
        assert!((measure(&bright, w, h).focus / sharp - 1.0).abs() < 1e-3);
        // Sharp on the left half only: the left tiles read more than the right ones.
        let soft_all = blur(&noise, 8);
        let half: Vec<f32> = (0..(w * h) as usize)
            .map(|k| {
                if (k % w as usize) < w as usize / 2 {
                    noise[k]
                } else {
                    soft_all[k]
                }
            })
            .collect();
        let m = measure(&half, w, h);
        for r in 0..TILE_ROWS {
            assert!(m.tile(0, r).unwrap() > 3.0 * m.tile(TILE_COLUMNS - 1, r).unwrap());
        }
        assert_eq!(m.tile_of(w, h, 0.5, 0.5), Some([0, 0]));
        assert_eq!(m.tile_of(w, h, 159.5, 119.5), Some([7, 7]));
        assert_eq!(m.tile_of(w, h, 160.0, 1.0), None);
        assert_eq!(m.tile(8, 0), None);
    }

    #[test]
    fn a_tiny_or_black_frame_measures_zero() {
        assert_eq!(measure(&[7u8; 16], 4, 4).focus, 0.0);
        assert_eq!(measure(&[0u16; 100], 10, 10).focus, 0.0);
    }
}
