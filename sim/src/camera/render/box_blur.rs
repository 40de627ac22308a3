//! The blur of the fast renderer: a box with the blur disc's second moment, per pixel and
//! continuous in its side, read from a summed-area table filled a row at a time.

use super::refill;

/// Fixed-point scale of the summed-area table: radiance (0..1) times 2^12, summed in u32 with
/// wrapping arithmetic. A box sum is exact whenever the true sum fits in 32 bits, which holds
/// for any box of up to 2^20 pixels (the side is capped at [`MAX_BOX_SIDE`]); the quantum,
/// 2.4e-4 of full scale, is a sixteenth of one 8-bit level and far below the shot noise of a
/// 16-bit frame. Half the memory of an f64 table, and integer additions.
const SAT_SCALE: f32 = 4096.0;
const MAX_BOX_SIDE: usize = 1023;

/// A summed-area table of an image, filled a row at a time.
pub(crate) struct SummedArea {
    width: usize,
    height: usize,
    rows_done: usize,
    /// (height + 1) x (width + 1), first row and column zero.
    pub(crate) sat: Vec<u32>,
}

impl SummedArea {
    /// An empty table in `buffer`'s allocation.
    pub(crate) fn reuse(width: usize, height: usize, mut buffer: Vec<u32>) -> SummedArea {
        refill(&mut buffer, (width + 1) * (height + 1), 0);
        SummedArea {
            width,
            height,
            rows_done: 0,
            sat: buffer,
        }
    }

    pub(crate) fn push_row(&mut self, src: &[f32]) {
        let stride = self.width + 1;
        let j = self.rows_done;
        let (above, below) = self.sat.split_at_mut((j + 1) * stride);
        let above = &above[j * stride..];
        let mut row = 0u32;
        for (i, v) in src.iter().enumerate() {
            // Through i32: the x86-64 baseline converts floats to signed integers in one step.
            row = row.wrapping_add((v.clamp(0.0, 1.0) * SAT_SCALE) as i32 as u32);
            below[i + 1] = above[i + 1].wrapping_add(row);
        }
        self.rows_done += 1;
    }

    /// Per-pixel box filter with the blur disc's second moment (a disc of diameter d has
    /// variance d^2 / 16 along each axis, a box of side s has s^2 / 12: s = d sqrt(3) / 2; a box
    /// of the disc's area, side d sqrt(pi) / 2, measured 6 % too wide at 2 px), centred on the
    /// pixel centre and continuous in its side: with `r + 1/2 = n + phi` (n whole), the
    /// box covers 2n - 1 pixels fully and a fraction `phi` of the ring around them, so its
    /// integral is `(1-phi)^2 A + phi^2 B + phi (1-phi) (C + D)` over the four whole-pixel
    /// rectangles with sides 2n - 1 and 2n + 1 (A, B) and the two mixed ones (C, D): 16 reads of
    /// the table, sharing corners. A box whose side was rounded to an odd number of pixels made
    /// the blur a staircase in 2 px steps, 68 % too large at 2 px.
    pub(crate) fn box_blur_into(&self, img: &[f32], diameter_px: &[f32], out: &mut Vec<f32>) {
        let (w, h) = (self.width, self.height);
        let stride = w + 1;
        let sat = &self.sat;
        let half_side = (3f64.sqrt() / 4.0) as f32;
        let max_r = (MAX_BOX_SIDE / 2) as f32 - 1.0;
        // Every pixel is written once below (a copy first would be one more pass over the frame).
        out.resize(w * h, 0.0);
        // The table at (x, y), clamped to the image (a box past an edge is cut by it).
        let at = |x: isize, y: isize| -> u32 {
            let x = x.clamp(0, w as isize) as usize;
            let y = y.clamp(0, h as isize) as usize;
            sat[y * stride + x]
        };
        let rect = |x0: isize, x1: isize, y0: isize, y1: isize| -> (f32, f32) {
            let s = at(x1, y1)
                .wrapping_add(at(x0, y0))
                .wrapping_sub(at(x0, y1))
                .wrapping_sub(at(x1, y0));
            let cx = (x1.clamp(0, w as isize) - x0.clamp(0, w as isize)) as f32;
            let cy = (y1.clamp(0, h as isize) - y0.clamp(0, h as isize)) as f32;
            (s as f32, cx * cy)
        };
        // Bands of rows, one per thread: each output pixel reads the table alone.
        let rows_per_band = h.div_ceil(super::pass_threads(w * h)).max(1);
        let blur_pixel = |i: usize, j: usize, out: &mut f32| {
            let r = diameter_px[j * w + i] * half_side;
            // A box inside the pixel averages the pixel itself (and NaN is no blur).
            if r.is_nan() || r <= 0.5 {
                *out = img[j * w + i];
                return;
            }
            let t = r.min(max_r) + 0.5;
            let n = t.floor();
            let phi = t - n;
            let q = 1.0 - phi;
            let n = n as usize;
            // Inner: pixels i-n+1 ..= i+n-1, i.e. table columns i-n+1 .. i+n; outer: one more.
            if i >= n && j >= n && i + n < w && j + n < h {
                // Inside the image: the 4 x 4 table entries directly, the area known.
                // Each table row's four entries are read together; with x0 = i - n the
                // columns are x0, x0 + 1, x0 + 2n, x0 + 2n + 1.
                let x0 = i - n;
                let row = |y: usize| {
                    let r = &sat[y * stride + x0..y * stride + x0 + 2 * n + 2];
                    [r[0], r[1], r[2 * n], r[2 * n + 1]]
                };
                let (r0, r1, r2, r3) = (row(j - n), row(j + 1 - n), row(j + n), row(j + n + 1));
                let rect = |top: &[u32; 4], bottom: &[u32; 4], c0: usize, c1: usize| {
                    bottom[c1]
                        .wrapping_add(top[c0])
                        .wrapping_sub(top[c1])
                        .wrapping_sub(bottom[c0]) as f32
                };
                let sa = rect(&r1, &r2, 1, 2);
                let sb = rect(&r0, &r3, 0, 3);
                let sc = rect(&r1, &r2, 0, 3);
                let sd = rect(&r0, &r3, 1, 2);
                let sum = q * q * sa + phi * phi * sb + phi * q * (sc + sd);
                let side = 2.0 * t - 1.0;
                *out = sum / (SAT_SCALE * side * side);
                return;
            }
            let (ii, jj, n) = (i as isize, j as isize, n as isize);
            let (xi0, xi1, xo0, xo1) = (ii - n + 1, ii + n, ii - n, ii + n + 1);
            let (yi0, yi1, yo0, yo1) = (jj - n + 1, jj + n, jj - n, jj + n + 1);
            let (sa, aa) = rect(xi0, xi1, yi0, yi1);
            let (sb, ab) = rect(xo0, xo1, yo0, yo1);
            let (sc, ac) = rect(xo0, xo1, yi0, yi1);
            let (sd, ad) = rect(xi0, xi1, yo0, yo1);
            let sum = q * q * sa + phi * phi * sb + phi * q * (sc + sd);
            let area = q * q * aa + phi * phi * ab + phi * q * (ac + ad);
            *out = sum / (SAT_SCALE * area);
        };
        let band = |j0: usize, out: &mut [f32]| {
            for local in 0..out.len() / w.max(1) {
                let j = j0 + local;
                for i in 0..w {
                    blur_pixel(i, j, &mut out[local * w + i]);
                }
            }
        };
        let cut = (rows_per_band * w).max(1);
        if cut >= out.len() {
            band(0, out);
            return;
        }
        std::thread::scope(|threads| {
            for (b, chunk) in out.chunks_mut(cut).enumerate() {
                let band = &band;
                threads.spawn(move || band(b * rows_per_band, chunk));
            }
        });
    }
}
