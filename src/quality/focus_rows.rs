//! The per-pixel focus measure of a focus stack, computed row by row.
//!
//! Per-pixel focus is the energy of the Laplacian (Pertuz et al. 2013's LAPE; the
//! Laplacian-based measures are among the most accurate for shape from focus) of the frame
//! after a 3 x 3 box (pixel noise adds energy at every focus alike), summed over a window of
//! about [`WINDOW_SIGMA_PX`] (a 2 x 2 block and two passes of a box: the window in which one
//! pixel's curve is judged; wider is steadier on weak texture, narrower keeps depth edges).
//!
//! The measure is kept on a grid of [`FOCUS_STEP`] px, one sample per 2 x 2 block (the
//! block's mean energy, windowed). A window that wide passes almost nothing at the grid's
//! Nyquist frequency (the two boxes' response at a quarter cycle per pixel is under 1e-3), so
//! the samples lose nothing of the measure, and everything after the Laplacian (the window,
//! each pixel's focus curve over the frames, its peak's fit) is done a quarter as many times.
//!
//! Why row by row: the measure is three box filters and a Laplacian, each a pass over the
//! image. Run on whole images, every pass streams a band-sized image (megabytes) through
//! memory for every frame of the stack, and the passes are bound by that traffic, not by
//! their arithmetic. [`FocusRows`] takes the image's rows in order and gives the grid's rows
//! in order, [`FOCUS_SUPPORT_ROWS`] behind; each filter keeps only the rows its window spans
//! (some 20 rows of the image in all), which stay in the core's cache. The sums are the same
//! sums in the same order as a pass over the whole image would make (`focus_map` is this, fed
//! the whole image): the window's in f64 (energies span many decades across an image), the
//! 3 x 3 box's in f32 (nine samples of the image).

/// The focus grid's spacing (px): its sample `(X, Y)` is the block of pixels `2 X, 2 X + 1`
/// by `2 Y, 2 Y + 1` (the last block of an odd size one pixel wide or high).
pub const FOCUS_STEP: usize = 2;

/// The focus grid of a `w x h` image: `(w / 2, h / 2)`, rounded up.
pub fn focus_grid(w: usize, h: usize) -> (usize, usize) {
    (w.div_ceil(FOCUS_STEP), h.div_ceil(FOCUS_STEP))
}

/// The per-pixel measure's window, as the standard deviation (px) of the block and the two
/// box passes: 2 px (variance 1/4) and twice 14 px (16 each).
pub const WINDOW_SIGMA_PX: f32 = 5.7;
/// The box passes' half-width in grid samples: two boxes of 2r + 1 samples, 2 px each. Half
/// as wide (sigma 2.9 px) depth from focus on the built-in 1280 x 1024 sensor was 6.2 mm RMS
/// where at this width it is 1.3 mm (benches/composite.rs; the window must span the texture's
/// features), for 0.6 dB of the composite's PSNR.
const WINDOW_RADIUS: usize = 3;

/// Rows above and below a block that its focus value depends on (the 3 x 3 box, the
/// Laplacian, the two window passes of `2 r` rows each): a band of the image, starting on an
/// even row, extended by this many rows each way gives its blocks' values exactly, and
/// [`FocusRows`] gives a grid row once this many image rows after its block have arrived.
pub const FOCUS_SUPPORT_ROWS: usize = 2 + 2 * FOCUS_STEP * WINDOW_RADIUS;

/// Independent running sums [`box_row`] carries along a row's interior at once (one sum is a
/// chain of dependent f64 additions; four in step keep the adder busy). Written out four times
/// in its loop.
const ROW_CHAINS: usize = 4;

/// One row of a running box of half-width `r` (the border clamped), `src` into `dst`. The
/// running sums are f64: energies span many decades across an image, and an f32 sum carried
/// along a row would leave the large values' rounding in the small ones. The interior is cut
/// into [`ROW_CHAINS`] pieces, each starting from its own window's sum.
fn box_row(src: &[f32], dst: &mut [f32], r: usize) {
    let w = src.len();
    let inv = 1.0 / (2 * r + 1) as f64;
    let ri = r as isize;
    let at = |i: isize| src[i.clamp(0, w as isize - 1) as usize] as f64;
    let window = |x: usize| -> f64 { (-ri..=ri).map(|d| at(x as isize + d)).sum() };
    // The interior, x - r >= 0 and x + r + 1 <= w - 1, needs no clamping.
    let (lo, hi) = (r.min(w), w.saturating_sub(r + 1).max(r.min(w)));
    let mut sum = window(0);
    for (x, d) in dst.iter_mut().enumerate().take(lo) {
        *d = (sum * inv) as f32;
        sum += at(x as isize + ri + 1) - at(x as isize - ri);
    }
    let piece = (hi - lo) / ROW_CHAINS;
    let mut x = lo;
    if piece > 0 {
        let starts: [usize; ROW_CHAINS] = std::array::from_fn(|k| lo + k * piece);
        let mut sums = starts.map(window);
        // Each chain's outputs and the samples it adds and takes out, as slices of one length
        // (no bounds checks in the loop).
        let (out, add, sub) = (
            &mut dst[lo..lo + ROW_CHAINS * piece],
            |k: usize| &src[starts[k] + r + 1..][..piece],
            |k: usize| &src[starts[k] - r..][..piece],
        );
        let (o0, rest) = out.split_at_mut(piece);
        let (o1, rest) = rest.split_at_mut(piece);
        let (o2, o3) = rest.split_at_mut(piece);
        let (a0, a1, a2, a3) = (add(0), add(1), add(2), add(3));
        let (b0, b1, b2, b3) = (sub(0), sub(1), sub(2), sub(3));
        let [s0, s1, s2, s3] = &mut sums;
        for j in 0..piece {
            o0[j] = (*s0 * inv) as f32;
            o1[j] = (*s1 * inv) as f32;
            o2[j] = (*s2 * inv) as f32;
            o3[j] = (*s3 * inv) as f32;
            *s0 += a0[j] as f64 - b0[j] as f64;
            *s1 += a1[j] as f64 - b1[j] as f64;
            *s2 += a2[j] as f64 - b2[j] as f64;
            *s3 += a3[j] as f64 - b3[j] as f64;
        }
        // The last piece's sum has reached the window after it.
        x = lo + ROW_CHAINS * piece;
        sum = sums[ROW_CHAINS - 1];
    } else if lo < hi {
        sum = window(lo);
    }
    for x in x..hi {
        dst[x] = (sum * inv) as f32;
        sum += src[x + r + 1] as f64 - src[x - r] as f64;
    }
    if hi < w {
        sum = window(hi);
    }
    for (x, d) in dst.iter_mut().enumerate().skip(hi) {
        *d = (sum * inv) as f32;
        sum += at(x as isize + ri + 1) - at(x as isize - ri);
    }
}

/// A running box of half-width `r` over an image of `h` rows of `w`, the border clamped: along
/// each row as it is pushed ([`box_row`]), then down the columns as rows are popped. Output
/// row `y` is the mean of the row-boxed input rows `clamp(y - r ..= y + r)`, ready once input
/// row `min(y + r, h - 1)` is in. The columns' running f64 sums are kept for a whole row at
/// once (a walk down each column would stride the image); the rows the sums still have to
/// take out are kept in a ring of `2 r + 2`.
#[derive(Debug, Clone)]
struct ColumnBox {
    w: usize,
    h: usize,
    r: usize,
    ring: Vec<f32>,
    sums: Vec<f64>,
    /// Input rows pushed.
    pushed: usize,
    /// The next output row.
    next: usize,
}

impl ColumnBox {
    fn new(w: usize, h: usize, r: usize) -> ColumnBox {
        ColumnBox {
            w,
            h,
            r,
            ring: vec![0.0; (2 * r + 2) * w],
            sums: vec![0.0; w],
            pushed: 0,
            next: 0,
        }
    }

    fn slots(&self) -> usize {
        2 * self.r + 2
    }

    /// The next input row (`w` values); at most `h` rows, and each push followed by popping
    /// what it made ready (the ring holds only the rows the next output still needs).
    fn push(&mut self, src: &[f32]) {
        debug_assert!(self.pushed < self.h);
        let slot = self.pushed % self.slots();
        box_row(src, &mut self.ring[slot * self.w..][..self.w], self.r);
        self.pushed += 1;
    }

    /// Row-boxed input row `i`, clamped to the image.
    fn row(&self, i: isize) -> &[f32] {
        let i = i.clamp(0, self.h as isize - 1) as usize;
        debug_assert!(
            i < self.pushed && i + self.slots() >= self.pushed,
            "row {i} left"
        );
        &self.ring[(i % self.slots()) * self.w..][..self.w]
    }

    /// The next output row into `out` when its inputs are in: its index.
    fn pop(&mut self, out: &mut [f32]) -> Option<usize> {
        let (y, r) = (self.next, self.r as isize);
        if y >= self.h || self.pushed < (y + self.r).min(self.h - 1) + 1 {
            return None;
        }
        let mut sums = std::mem::take(&mut self.sums);
        if y == 0 {
            sums.fill(0.0);
            for d in -r..=r {
                for (s, v) in sums.iter_mut().zip(self.row(d)) {
                    *s += *v as f64;
                }
            }
        } else {
            // The step from row y - 1: in comes y + r, out goes y - 1 - r.
            let yi = y as isize;
            let (add, sub) = (self.row(yi + r), self.row(yi - 1 - r));
            for ((s, a), b) in sums.iter_mut().zip(add).zip(sub) {
                *s += *a as f64 - *b as f64;
            }
        }
        let inv = 1.0 / (2 * self.r + 1) as f64;
        for (o, s) in out.iter_mut().zip(&sums) {
            *o = (s * inv) as f32;
        }
        self.sums = sums;
        self.next += 1;
        Some(y)
    }
}

/// The 3 x 3 box (the border clamped) of an image of `h` rows of `w`, row by row: each row's
/// three-sample sums as it is pushed, output row `y` the sum of rows `y - 1 ..= y + 1` over 9,
/// ready once row `min(y + 1, h - 1)` is in. Plain f32 sums: nine samples of an image, not
/// energies spanning decades, and they vectorise.
#[derive(Debug, Clone)]
struct Box3 {
    w: usize,
    h: usize,
    /// The last three rows' sums along the row.
    ring: Vec<f32>,
    pushed: usize,
    next: usize,
}

impl Box3 {
    fn new(w: usize, h: usize) -> Box3 {
        Box3 {
            w,
            h,
            ring: vec![0.0; 3 * w],
            pushed: 0,
            next: 0,
        }
    }

    /// The next input row; each push followed by popping what it made ready.
    fn push(&mut self, src: &[f32]) {
        debug_assert!(self.pushed < self.h && src.len() == self.w);
        let w = self.w;
        let dst = &mut self.ring[(self.pushed % 3) * w..][..w];
        self.pushed += 1;
        if w < 2 {
            dst.copy_from_slice(&[3.0 * src[0]]);
            return;
        }
        dst[0] = src[0] + src[0] + src[1];
        dst[w - 1] = src[w - 2] + src[w - 1] + src[w - 1];
        let n = w - 2;
        let (left, centre, right, out) = (
            &src[..n],
            &src[1..][..n],
            &src[2..][..n],
            &mut dst[1..][..n],
        );
        for i in 0..n {
            out[i] = left[i] + centre[i] + right[i];
        }
    }

    /// The next output row into `out` when its inputs are in: its index.
    fn pop(&mut self, out: &mut [f32]) -> Option<usize> {
        let (y, h, w) = (self.next, self.h, self.w);
        if y >= h || self.pushed < (y + 1).min(h - 1) + 1 {
            return None;
        }
        let row = |i: usize| &self.ring[(i % 3) * w..][..w];
        let (up, mid, down) = (row(y.saturating_sub(1)), row(y), row((y + 1).min(h - 1)));
        for (o, ((u, m), d)) in out[..w].iter_mut().zip(up.iter().zip(mid).zip(down)) {
            *o = (u + m + d) * (1.0 / 9.0);
        }
        self.next += 1;
        Some(y)
    }
}

/// The squared 4-neighbour Laplacian of row `mid` (its neighbours `up` and `down`, the border
/// clamped), into `dst`; rows of at least 2.
fn squared_laplacian_row(up: &[f32], mid: &[f32], down: &[f32], dst: &mut [f32]) {
    let w = mid.len();
    let lap = |u: f32, d: f32, left: f32, right: f32, centre: f32| {
        (u + d + left + right - 4.0 * centre).powi(2)
    };
    dst[0] = lap(up[0], down[0], mid[0], mid[1], mid[0]);
    dst[w - 1] = lap(up[w - 1], down[w - 1], mid[w - 2], mid[w - 1], mid[w - 1]);
    // The interior as slices of one length, so that the loop needs no bounds checks and
    // vectorises.
    let n = w - 2;
    let (u, d, out) = (&up[1..][..n], &down[1..][..n], &mut dst[1..][..n]);
    let (left, centre, right) = (&mid[..n], &mid[1..][..n], &mid[2..][..n]);
    for i in 0..n {
        out[i] = lap(u[i], d[i], left[i], right[i], centre[i]);
    }
}

/// The sum of each pair of samples of `lap` (the last alone when it is odd), into `pairs`.
fn pair_sums(lap: &[f32], pairs: &mut [f32]) {
    let whole = lap.len() / 2;
    for (p, two) in pairs.iter_mut().zip(lap.chunks_exact(2)) {
        *p = two[0] + two[1];
    }
    if let Some(last) = lap.get(2 * whole) {
        pairs[whole] = *last;
    }
}

/// The focus measure of a `w x h` image, row by row, on its focus grid (module doc): image
/// rows pushed in order, the grid's rows handed to a sink in order as they are ready. Reused
/// from frame to frame through [`FocusRows::restart`]. An image under 3 x 3 has the measure 0
/// everywhere.
#[derive(Debug, Clone)]
pub struct FocusRows {
    w: usize,
    h: usize,
    /// The 3 x 3 box.
    smooth: Box3,
    /// The last three rows of the box's output, for the Laplacian.
    smoothed: Vec<f32>,
    /// The box's output rows in `smoothed`, and the next Laplacian row.
    smoothed_rows: usize,
    next_laplacian: usize,
    /// The current block row's pair sums so far (the Laplacian's even row), and the
    /// reciprocal of each block's pixel count for a block row of two rows.
    block: Vec<f32>,
    per_block: Vec<f32>,
    /// The window's two boxes, on the grid.
    window: [ColumnBox; 2],
    row: Vec<f32>,
    grid_row: Vec<f32>,
    pushed: usize,
}

impl FocusRows {
    pub fn new(w: usize, h: usize) -> FocusRows {
        let (gw, gh) = focus_grid(w, h);
        FocusRows {
            w,
            h,
            smooth: Box3::new(w, h),
            smoothed: vec![0.0; 3 * w],
            smoothed_rows: 0,
            next_laplacian: 0,
            block: vec![0.0; gw],
            per_block: (0..gw)
                .map(|x| if 2 * x + 1 < w { 0.25 } else { 0.5 })
                .collect(),
            window: [
                ColumnBox::new(gw, gh, WINDOW_RADIUS),
                ColumnBox::new(gw, gh, WINDOW_RADIUS),
            ],
            row: vec![0.0; w],
            grid_row: vec![0.0; gw],
            pushed: 0,
        }
    }

    /// Ready for the next image of the same size.
    pub fn restart(&mut self) {
        (self.smooth.pushed, self.smooth.next) = (0, 0);
        for b in &mut self.window {
            (b.pushed, b.next) = (0, 0);
        }
        (self.smoothed_rows, self.next_laplacian, self.pushed) = (0, 0, 0);
    }

    /// The image's next row (`w` values; at most `h` rows). `sink(Y, grid_row)` gets every
    /// row of the focus grid this one made ready (`focus_grid(w, h).0` values): all the rest
    /// after the image's last row.
    pub fn push(&mut self, image_row: &[f32], sink: &mut impl FnMut(usize, &[f32])) {
        debug_assert!(image_row.len() == self.w && self.pushed < self.h);
        self.pushed += 1;
        let (w, h) = (self.w, self.h);
        if w < 3 || h < 3 {
            if self.pushed == h {
                self.grid_row.fill(0.0);
                (0..focus_grid(w, h).1).for_each(|y| sink(y, &self.grid_row));
            }
            return;
        }
        let Self {
            smooth,
            smoothed,
            smoothed_rows,
            next_laplacian,
            block,
            per_block,
            window: [first, second],
            row,
            grid_row,
            ..
        } = self;
        smooth.push(image_row);
        loop {
            // The box's next row, if ready, into its slot of the three.
            let slot = *smoothed_rows % 3;
            if smooth.pop(&mut smoothed[slot * w..][..w]).is_none() {
                break;
            }
            *smoothed_rows += 1;
            // Every Laplacian row whose rows below are in (clamped at the bottom).
            while *next_laplacian < h && (*next_laplacian + 1).min(h - 1) < *smoothed_rows {
                let y = *next_laplacian;
                let at = |i: usize| &smoothed[(i % 3) * w..][..w];
                squared_laplacian_row(at(y.saturating_sub(1)), at(y), at((y + 1).min(h - 1)), row);
                *next_laplacian += 1;
                // Into the block row: an even row's pair sums wait for the odd row's.
                if y % 2 == 0 {
                    pair_sums(row, block);
                    if y + 1 < h {
                        continue;
                    }
                    // The last row of an odd height: a block row of one row.
                    for (g, (b, p)) in grid_row.iter_mut().zip(block.iter().zip(per_block.iter())) {
                        *g = b * (2.0 * p);
                    }
                } else {
                    pair_sums(row, grid_row);
                    for (g, (b, p)) in grid_row.iter_mut().zip(block.iter().zip(per_block.iter())) {
                        *g = (*b + *g) * p;
                    }
                }
                first.push(grid_row);
                while first.pop(grid_row).is_some() {
                    second.push(grid_row);
                    while let Some(y) = second.pop(grid_row) {
                        sink(y, grid_row);
                    }
                }
            }
        }
    }
}

/// The focus measure of a `w x h` image, whole, on its focus grid (module doc).
pub fn focus_map(image: &[f32], w: usize, h: usize) -> Vec<f32> {
    let (gw, gh) = focus_grid(w, h);
    let mut out = vec![0.0f32; gw * gh];
    let mut rows = FocusRows::new(w, h);
    for row in image.chunks_exact(w.max(1)).take(h) {
        rows.push(row, &mut |y, map| out[y * gw..][..gw].copy_from_slice(map));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_running_box_is_the_clamped_window_mean() {
        // Every length about the pieces' cuts, for the radii the focus map uses.
        for r in [1usize, 6] {
            for w in [1usize, 2, 5, 13, 14, 15, 16, 17, 30, 31, 57, 64, 101] {
                let src: Vec<f32> = (0..w)
                    .map(|i| ((i * 7919) % 101) as f32 * 10f32.powi((i % 5) as i32))
                    .collect();
                let mut dst = vec![f32::NAN; w];
                box_row(&src, &mut dst, r);
                for (x, got) in dst.iter().enumerate() {
                    let want: f64 = (x as isize - r as isize..=x as isize + r as isize)
                        .map(|i| src[i.clamp(0, w as isize - 1) as usize] as f64)
                        .sum::<f64>()
                        / (2 * r + 1) as f64;
                    let got = *got as f64;
                    assert!(
                        (got - want).abs() <= 1e-6 * want.abs().max(1.0),
                        "r {r} w {w} x {x}: {got} vs {want}"
                    );
                }
            }
        }
    }

    /// The clamped 2-D box of half-width `r`, summed directly per pixel.
    fn direct_box(src: &[f64], w: usize, h: usize, r: usize) -> Vec<f64> {
        let ri = r as isize;
        let at = |x: isize, y: isize| {
            src[y.clamp(0, h as isize - 1) as usize * w + x.clamp(0, w as isize - 1) as usize]
        };
        let n = ((2 * r + 1) * (2 * r + 1)) as f64;
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as isize, (i / w) as isize);
                let mut s = 0.0;
                for dy in -ri..=ri {
                    for dx in -ri..=ri {
                        s += at(x + dx, y + dy);
                    }
                }
                s / n
            })
            .collect()
    }

    #[test]
    fn the_row_by_row_map_is_the_measure_summed_directly() {
        // Sizes about the rings' lengths and the support, heights below and above it; the
        // measure computed again the slow way, in f64, filter by filter over the whole image.
        for (w, h) in [
            (3, 3),
            (4, 5),
            (17, 13),
            (9, 14),
            (23, 15),
            (31, 40),
            (12, 61),
        ] {
            let img: Vec<f32> = (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as f32, (i / w) as f32);
                    100.0 + 60.0 * (0.9 * x + 0.4 * y * y / 7.0).sin() + ((i * 7919) % 13) as f32
                })
                .collect();
            let wide: Vec<f64> = img.iter().map(|v| *v as f64).collect();
            let a = direct_box(&wide, w, h, 1);
            let at = |x: isize, y: isize| {
                a[y.clamp(0, h as isize - 1) as usize * w + x.clamp(0, w as isize - 1) as usize]
            };
            let lap: Vec<f64> = (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as isize, (i / w) as isize);
                    let l =
                        at(x - 1, y) + at(x + 1, y) + at(x, y - 1) + at(x, y + 1) - 4.0 * at(x, y);
                    l * l
                })
                .collect();
            // Each block's mean, on the grid.
            let (gw, gh) = focus_grid(w, h);
            let blocks: Vec<f64> = (0..gw * gh)
                .map(|i| {
                    let (bx, by) = (i % gw, i / gw);
                    let (xs, ys) = (2 * bx..(2 * bx + 2).min(w), 2 * by..(2 * by + 2).min(h));
                    let n = (xs.len() * ys.len()) as f64;
                    let lap = &lap;
                    ys.flat_map(|y| xs.clone().map(move |x| lap[y * w + x]))
                        .sum::<f64>()
                        / n
                })
                .collect();
            let want = direct_box(
                &direct_box(&blocks, gw, gh, WINDOW_RADIUS),
                gw,
                gh,
                WINDOW_RADIUS,
            );
            let got = focus_map(&img, w, h);
            assert_eq!(got.len(), gw * gh);
            let scale = want.iter().fold(0.0f64, |m, v| m.max(*v));
            assert!(scale > 1.0, "{w} x {h}: a textured image");
            for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (*g as f64 - e).abs() <= 1e-4 * scale,
                    "{w} x {h}, pixel {i}: {g} vs {e}"
                );
            }
        }
        // Under 3 x 3: zero.
        assert_eq!(focus_map(&[1.0, 5.0, 2.0, 7.0], 2, 2), vec![0.0; 1]);
    }

    #[test]
    fn restarted_rows_give_the_same_map() {
        let (w, h) = (19, 33);
        let (gw, gh) = focus_grid(w, h);
        let img: Vec<f32> = (0..w * h).map(|i| ((i * 31) % 17) as f32).collect();
        let once = focus_map(&img, w, h);
        let mut rows = FocusRows::new(w, h);
        let mut other = vec![0.0f32; gw * gh];
        // Half an image of something else, then the restart, then the image.
        for row in img.chunks_exact(w).rev().take(h / 2) {
            rows.push(row, &mut |_, _| {});
        }
        rows.restart();
        let mut order = vec![];
        for row in img.chunks_exact(w) {
            rows.push(row, &mut |y, map| {
                order.push(y);
                other[y * gw..][..gw].copy_from_slice(map)
            });
        }
        assert_eq!(order, (0..gh).collect::<Vec<_>>());
        assert_eq!(once, other);
    }

    #[test]
    fn the_focus_map_is_larger_on_a_sharper_edge() {
        let (w, h) = (40, 20);
        let edge = |blur: f32| -> Vec<f32> {
            (0..w * h)
                .map(|i| 1.0 / (1.0 + (-((i % w) as f32 - 20.0) / blur).exp()))
                .collect()
        };
        let sharp = focus_map(&edge(0.5), w, h);
        let soft = focus_map(&edge(3.0), w, h);
        // The block of pixels (20, 10).
        let i = 5 * focus_grid(w, h).0 + 10;
        assert!(sharp[i] > 4.0 * soft[i], "{} vs {}", sharp[i], soft[i]);
    }
}
