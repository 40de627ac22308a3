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
    if w >= 5 && h >= 5 && pixels.len() >= w * h {
        // The 3 x 3 box sums, separably: across the row, then down the columns.
        let mut across = vec![0.0f32; w * h];
        for y in 0..h {
            let row = &pixels[y * w..(y + 1) * w];
            for x in 1..w - 1 {
                across[y * w + x] = row[x - 1].into() + row[x].into() + row[x + 1].into();
            }
        }
        let mut boxed = vec![0.0f32; w * h];
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let k = y * w + x;
                boxed[k] = across[k - w] + across[k] + across[k + w];
            }
        }
        // Sobel on the box sums, where all of its 3 x 3 lies inside the boxed region.
        let tile_of_x: Vec<usize> = (0..w).map(|x| (x * tc / w).min(tc - 1)).collect();
        for y in 2..h - 2 {
            let tile_row = (y * tr / h).min(tr - 1) * tc;
            let (up, mid, down) = (
                &boxed[(y - 1) * w..y * w],
                &boxed[y * w..(y + 1) * w],
                &boxed[(y + 1) * w..(y + 2) * w],
            );
            for x in 2..w - 2 {
                let gx = (up[x + 1] + 2.0 * mid[x + 1] + down[x + 1])
                    - (up[x - 1] + 2.0 * mid[x - 1] + down[x - 1]);
                let gy = (down[x - 1] + 2.0 * down[x] + down[x + 1])
                    - (up[x - 1] + 2.0 * up[x] + up[x + 1]);
                let t = tile_row + tile_of_x[x];
                gradient[t] += f64::from(gx * gx + gy * gy);
                intensity[t] += f64::from(mid[x]);
                count[t] += 1;
            }
        }
    }
    // The box sums are 9 times the local mean and Sobel reads 8 on a ramp of slope 1: the 9s
    // cancel in the ratio and the 8^2 is taken out, so a ramp of slope s on a mean m reads
    // (s / m)^2.
    let normalised = |g: f64, i: f64, n: u64| {
        if n == 0 || !(i > 0.0) {
            return 0.0;
        }
        let mean = i / n as f64;
        round4(g / n as f64 / (64.0 * mean * mean))
    };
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
