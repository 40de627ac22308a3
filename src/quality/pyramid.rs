//! Gaussian and Laplacian image pyramids (Burt and Adelson 1983), the multi-scale blend of the
//! all-in-focus composite: each band of the frames is blended with its own smoothness of the
//! weights, so a seam between two frames' choices is sharp where the detail is fine and soft
//! where it is coarse, and no step of a mask rings into the image.
//!
//! The kernel is the binomial [1 4 6 4 1] / 16, separable, with the border clamped; a level is
//! half its parent's size, rounded up.

/// One level: `width x height` values, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Level {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Level {
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Level {
        debug_assert_eq!(data.len(), width * height);
        Level {
            width,
            height,
            data,
        }
    }

    fn zeros_like(&self) -> Level {
        Level::new(self.width, self.height, vec![0.0; self.data.len()])
    }
}

/// Levels a pyramid of a `width x height` image gets: halving until a side would fall under 8
/// pixels, at most `max`.
pub fn depth_for(width: usize, height: usize, max: usize) -> usize {
    let mut n = 1;
    let (mut w, mut h) = (width, height);
    while n < max && w.min(h) >= 16 {
        w = w.div_ceil(2);
        h = h.div_ceil(2);
        n += 1;
    }
    n
}

/// The binomial kernel's five taps, `(a + 4 b + 6 c + 4 d + e) / 16`, in one order everywhere
/// (so a fast interior and a clamped border give the same bits).
#[inline(always)]
fn taps5(a: f32, b: f32, c: f32, d: f32, e: f32) -> f32 {
    (a + 4.0 * b + 6.0 * c + 4.0 * d + e) / 16.0
}

/// [`expand`]'s sample on an even position, `(a + 6 b + c) / 8`.
#[inline(always)]
fn taps3(a: f32, b: f32, c: f32) -> f32 {
    (a + 6.0 * b + c) / 8.0
}

/// [`expand`]'s sample between two, `(a + b) / 2`.
#[inline(always)]
fn taps2(a: f32, b: f32) -> f32 {
    (a + b) / 2.0
}

/// One row of [`reduce`]: `src` blurred and every other sample kept, into `dst`
/// (`src.len().div_ceil(2)` long), through `even` and `odd` (the row's samples split by
/// parity, so that the interior's five taps are five contiguous runs, which vectorise). The
/// border clamps.
fn reduce_row(src: &[f32], dst: &mut [f32], even: &mut Vec<f32>, odd: &mut Vec<f32>) {
    let w = src.len();
    let at = |i: isize| src[i.clamp(0, w as isize - 1) as usize];
    let clamped = |x: usize| {
        let c = 2 * x as isize;
        taps5(at(c - 2), at(c - 1), at(c), at(c + 1), at(c + 2))
    };
    // Interior outputs: 2x - 2 >= 0 and 2x + 2 <= w - 1.
    let (first, last) = (1, (w.saturating_sub(3)) / 2);
    if w < 5 || first > last {
        for (x, d) in dst.iter_mut().enumerate() {
            *d = clamped(x);
        }
        return;
    }
    // Split by parity (an indexed loop over pairs, which vectorises; the odd last sample
    // read only by the clamped border).
    let pairs = w / 2;
    even.resize(w.div_ceil(2), 0.0);
    odd.resize(pairs, 0.0);
    for (i, pair) in src.chunks_exact(2).enumerate().take(pairs) {
        (even[i], odd[i]) = (pair[0], pair[1]);
    }
    if w % 2 == 1 {
        even[pairs] = src[w - 1];
    }
    dst[0] = clamped(0);
    // Output x reads 2x - 2 .. 2x + 2: even x - 1, odd x - 1, even x, odd x, even x + 1.
    let n = last - first + 1;
    let (e0, o0, e1, o1, e2) = (
        &even[..n],
        &odd[..n],
        &even[1..][..n],
        &odd[1..][..n],
        &even[2..][..n],
    );
    for (i, d) in dst[first..=last].iter_mut().enumerate() {
        *d = taps5(e0[i], o0[i], e1[i], o1[i], e2[i]);
    }
    for (x, d) in dst.iter_mut().enumerate().skip(last + 1) {
        *d = clamped(x);
    }
}

/// One row of [`expand`]'s first pass: `src` brought to `dst.len()` samples.
fn expand_row(src: &[f32], dst: &mut [f32]) {
    let w = src.len();
    let s = |k: usize| src[k.min(w - 1)];
    let clamped = |x: usize| {
        let k = x / 2;
        if x % 2 == 0 {
            taps3(s(k.saturating_sub(1)), s(k), s(k + 1))
        } else {
            taps2(s(k), s(k + 1))
        }
    };
    // Interior pairs (2k, 2k + 1) for 1 <= k and k + 1 <= w - 1, while both fit in `dst`.
    let pairs = (w.saturating_sub(1)).min(dst.len() / 2);
    if pairs <= 1 {
        for (x, d) in dst.iter_mut().enumerate() {
            *d = clamped(x);
        }
        return;
    }
    dst[0] = clamped(0);
    dst[1] = clamped(1);
    for (k, pair) in dst[2..2 * pairs].chunks_exact_mut(2).enumerate() {
        let t = &src[k..k + 3];
        pair[0] = taps3(t[0], t[1], t[2]);
        pair[1] = taps2(t[1], t[2]);
    }
    for (x, d) in dst.iter_mut().enumerate().skip(2 * pairs) {
        *d = clamped(x);
    }
}

/// Blur by the binomial kernel and keep every other sample each way.
pub fn reduce(l: &Level) -> Level {
    let (w, h) = (l.width, l.height);
    let (nw, nh) = (w.div_ceil(2), h.div_ceil(2));
    // Columns first (every other row, the five rows in step, which vectorises), then along
    // that row (every other column): the strided pass runs on half the rows.
    let at = |i: isize| i.clamp(0, h as isize - 1) as usize;
    let row = |i: isize| &l.data[at(i) * w..][..w];
    let (mut column, mut even, mut odd) = (vec![0.0f32; w], vec![], vec![]);
    let mut out = vec![0.0f32; nw * nh];
    for (y, dst) in out.chunks_exact_mut(nw).enumerate() {
        let c = 2 * y as isize;
        let (a, b, m, d, e) = (row(c - 2), row(c - 1), row(c), row(c + 1), row(c + 2));
        for (x, o) in column.iter_mut().enumerate() {
            *o = taps5(a[x], b[x], m[x], d[x], e[x]);
        }
        reduce_row(&column, dst, &mut even, &mut odd);
    }
    Level::new(nw, nh, out)
}

/// Per source sample of an axis of `n`, the outputs of [`reduce`] along that axis it reaches
/// and its weight there in sixteenths (the kernel's taps, the border's clamp folded in): at
/// most three (a sample is within two of at most three even positions), the rest weight 0.
fn reduce_reach(n: usize) -> Vec<[(usize, f32); 3]> {
    const TAPS: [f32; 5] = [1.0, 4.0, 6.0, 4.0, 1.0];
    let mut reach = vec![[(0, 0.0f32); 3]; n];
    for out in 0..n.div_ceil(2) {
        for (t, weight) in TAPS.iter().enumerate() {
            let src = (2 * out as isize + t as isize - 2).clamp(0, n as isize - 1) as usize;
            let slots = &mut reach[src];
            let slot = slots
                .iter()
                .position(|(o, w)| *o == out || *w == 0.0)
                .expect("at most three outputs per sample");
            slots[slot] = (out, slots[slot].1 + weight);
        }
    }
    reach
}

/// [`reduce`] of the mask that is 1 at the pixels `ones` (row-major indices into
/// `width x height`, each once) and 0 elsewhere, bit for bit, from those pixels alone. Every
/// value of `reduce` of a 0/1 mask is a multiple of 1/256 up to 1, which f32 holds exactly
/// whatever the order of the sums (and a weight of 0 adds nothing): so scattering each
/// pixel's weights gives the same bits as the dense passes, without a frame-sized mask per
/// frame or the passes over its zeros.
pub fn reduce_mask(ones: &[u32], width: usize, height: usize) -> Level {
    let (nw, nh) = (width.div_ceil(2), height.div_ceil(2));
    let (along, down) = (reduce_reach(width), reduce_reach(height));
    let mut out = vec![0.0f32; nw * nh];
    for &p in ones {
        let (x, y) = (p as usize % width, p as usize / width);
        let across = &along[x];
        for &(oy, wy) in &down[y] {
            let row = &mut out[oy * nw..][..nw];
            for &(ox, wx) in across {
                row[ox] += wy * wx / 256.0;
            }
        }
    }
    Level::new(nw, nh, out)
}

/// The inverse of [`reduce`]'s subsampling: back to `width x height` by the same kernel (on the
/// even samples 1 6 1 / 8, between them 1 1 / 2).
pub fn expand(l: &Level, width: usize, height: usize) -> Level {
    let (w, h) = (l.width, l.height);
    let mut rows = vec![0.0f32; width * h];
    for (src, dst) in l.data.chunks_exact(w).zip(rows.chunks_exact_mut(width)) {
        expand_row(src, dst);
    }
    let row = |r: usize| &rows[r.min(h - 1) * width..][..width];
    let mut out = vec![0.0f32; width * height];
    for (y, dst) in out.chunks_exact_mut(width).enumerate() {
        let k = y / 2;
        let (mid, hi) = (row(k), row(k + 1));
        if y % 2 == 0 {
            let lo = row(k.saturating_sub(1));
            for (((o, a), b), c) in dst.iter_mut().zip(lo).zip(mid).zip(hi) {
                *o = taps3(*a, *b, *c);
            }
        } else {
            for ((o, b), c) in dst.iter_mut().zip(mid).zip(hi) {
                *o = taps2(*b, *c);
            }
        }
    }
    Level::new(width, height, out)
}

/// [`expand`]'s sample at `(x, y)` alone, bit for bit: the row pass's taps on the two or three
/// source rows it reads, then the column pass's, in the same order.
pub fn expand_at(l: &Level, x: usize, y: usize) -> f32 {
    let (w, h) = (l.width, l.height);
    let row_sample = |r: usize| {
        let src = &l.data[r.min(h - 1) * w..][..w];
        let s = |k: usize| src[k.min(w - 1)];
        let k = x / 2;
        if x % 2 == 0 {
            taps3(s(k.saturating_sub(1)), s(k), s(k + 1))
        } else {
            taps2(s(k), s(k + 1))
        }
    };
    let k = y / 2;
    if y % 2 == 0 {
        taps3(
            row_sample(k.saturating_sub(1)),
            row_sample(k),
            row_sample(k + 1),
        )
    } else {
        taps2(row_sample(k), row_sample(k + 1))
    }
}

/// The Gaussian pyramid of `image`: `levels` levels, the first the image itself.
pub fn gaussian(image: Level, levels: usize) -> Vec<Level> {
    let mut out = vec![image];
    while out.len() < levels {
        let next = reduce(out.last().expect("one level"));
        out.push(next);
    }
    out
}

/// The Laplacian pyramid of `image`: each level its Gaussian level less the next one expanded;
/// the last the coarsest Gaussian level. [`collapse`] inverts it exactly.
pub fn laplacian(image: Level, levels: usize) -> Vec<Level> {
    let mut g = gaussian(image, levels);
    for i in 0..g.len() - 1 {
        let (w, h) = (g[i].width, g[i].height);
        let up = expand(&g[i + 1], w, h);
        for (v, u) in g[i].data.iter_mut().zip(&up.data) {
            *v -= u;
        }
    }
    g
}

/// The image a Laplacian pyramid holds.
pub fn collapse(mut levels: Vec<Level>) -> Level {
    let mut image = levels.pop().expect("a pyramid has a level");
    while let Some(mut band) = levels.pop() {
        let up = expand(&image, band.width, band.height);
        for (v, u) in band.data.iter_mut().zip(&up.data) {
            *v += u;
        }
        image = band;
    }
    image
}

/// A thread's share of one level in [`Blend::accumulate_batch`]: its samples of the sums and
/// of the weights, the level, and where the share starts in it.
type Share<'a> = (&'a mut [f32], &'a mut [f32], usize, usize);

/// A running sum of weighted Laplacian bands and of their weights, level by level: the blend
/// `sum_k G(w_k) L(f_k) / sum_k G(w_k)` built one frame at a time, so memory stays one
/// pyramid's whatever the number of frames.
#[derive(Debug, Clone)]
pub struct Blend {
    sum: Vec<Level>,
    weight: Vec<Level>,
}

impl Blend {
    pub fn new(width: usize, height: usize, levels: usize) -> Blend {
        let sum: Vec<Level> =
            gaussian(Level::new(width, height, vec![0.0; width * height]), levels)
                .iter()
                .map(Level::zeros_like)
                .collect();
        Blend {
            weight: sum.clone(),
            sum,
        }
    }

    /// Adds `image` with per-pixel weights `weight` (same size).
    pub fn add(&mut self, image: Level, weight: Level) {
        let pyramids = self.pyramids(image, weight);
        self.accumulate(pyramids);
    }

    /// The two pyramids [`Blend::add`] adds for `image` and `weight`: the costly half, which
    /// needs nothing of the running sums (so frames' pyramids can be built on several threads).
    pub fn pyramids(&self, image: Level, weight: Level) -> (Vec<Level>, Vec<Level>) {
        let n = self.sum.len();
        (laplacian(image, n), gaussian(weight, n))
    }

    /// Adds pyramids from [`Blend::pyramids`].
    pub fn accumulate(&mut self, pyramids: (Vec<Level>, Vec<Level>)) {
        self.accumulate_batch(std::slice::from_ref(&pyramids), 1);
    }

    /// Adds a batch of pyramids from [`Blend::pyramids`], in order, on up to `threads`
    /// threads: each takes a share of every level's samples and adds the whole batch there,
    /// so each sample's sums are in the batch's order whatever the number of threads (the
    /// result the same as [`Blend::accumulate`] one by one).
    pub fn accumulate_batch(&mut self, batch: &[(Vec<Level>, Vec<Level>)], threads: usize) {
        let threads = threads.max(1);
        // Per thread, its slice of every level: (sum, weight, level).
        let mut shares: Vec<Vec<Share>> = (0..threads).map(|_| vec![]).collect();
        for (level, (s, w)) in self.sum.iter_mut().zip(self.weight.iter_mut()).enumerate() {
            let per = s.data.len().div_ceil(threads).max(1);
            for (t, (sc, wc)) in s
                .data
                .chunks_mut(per)
                .zip(w.data.chunks_mut(per))
                .enumerate()
            {
                shares[t].push((sc, wc, level, t * per));
            }
        }
        let add = |share: Vec<Share>| {
            for (sc, wc, level, start) in share {
                for (bands, weights) in batch {
                    let b = &bands[level].data[start..start + sc.len()];
                    let w = &weights[level].data[start..start + sc.len()];
                    for (((sv, wv), bv), ww) in sc.iter_mut().zip(wc.iter_mut()).zip(b).zip(w) {
                        *sv += ww * bv;
                        *wv += ww;
                    }
                }
            }
        };
        let mut shares = shares.into_iter();
        let first = shares.next();
        let add = &add;
        std::thread::scope(|scope| {
            for share in shares {
                scope.spawn(move || add(share));
            }
            if let Some(share) = first {
                add(share);
            }
        });
    }

    /// The blended image (where no weight reached a band, that band adds nothing).
    pub fn finish(self) -> Level {
        let bands = self
            .sum
            .into_iter()
            .zip(self.weight)
            .map(|(mut s, w)| {
                for (v, wv) in s.data.iter_mut().zip(&w.data) {
                    *v = if *wv > 1e-12 { *v / wv } else { 0.0 };
                }
                s
            })
            .collect();
        collapse(bands)
    }
}

/// One frame's share of a [`MaskedBlend`], from [`MaskedBlend::pyramids`]: its finest band's
/// values at the pixels it won (`won`), and its pyramids from the second level on.
#[derive(Debug, Clone)]
pub struct MaskedPyramids<'w> {
    won: &'w [u32],
    fine: Vec<f32>,
    coarse: Option<(Vec<Level>, Vec<Level>)>,
}

/// [`Blend`] for hard masks that split the pixels between the frames (each pixel's detail from
/// one frame, the composite's index map), with the same result bit for bit and a quarter of
/// the work at full size.
///
/// At the finest level a hard mask's Gaussian level is the mask itself, so the blended band at
/// a pixel is its own frame's band there, `f_k - expand(G_1 f_k)` (weight exactly 1, the other
/// frames' exactly 0): it is evaluated at the pixels frame `k` won and nowhere else
/// ([`expand_at`]). The levels below it are a [`Blend`] of half the size, fed each frame's
/// pyramids from `G_1 f_k` and `G_1 m_k` on (a Gaussian pyramid of `G_1` is the original's
/// from its second level). What is left at full size per frame is the two reduces.
#[derive(Debug, Clone)]
pub struct MaskedBlend {
    width: usize,
    height: usize,
    /// The finest band, each pixel written by the frame that won it (0 where none did).
    fine: Vec<f32>,
    /// Levels 1 on (`None` for a one-level pyramid, which is the image itself).
    coarse: Option<Blend>,
}

impl MaskedBlend {
    pub fn new(width: usize, height: usize, levels: usize) -> MaskedBlend {
        let coarse =
            (levels > 1).then(|| Blend::new(width.div_ceil(2), height.div_ceil(2), levels - 1));
        MaskedBlend {
            width,
            height,
            fine: vec![0.0; width * height],
            coarse,
        }
    }

    /// Frame `image`'s share, for the pixels `won` (row-major indices, each pixel won by one
    /// frame of the blend at most): the costly half, which needs nothing of the running sums.
    pub fn pyramids<'w>(&self, image: Level, won: &'w [u32]) -> MaskedPyramids<'w> {
        let w = self.width;
        let Some(coarse) = &self.coarse else {
            // One level: the band is the image.
            let fine = won.iter().map(|&p| image.data[p as usize]).collect();
            return MaskedPyramids {
                won,
                fine,
                coarse: None,
            };
        };
        let g1 = reduce(&image);
        let fine = won
            .iter()
            .map(|&p| {
                let p = p as usize;
                image.data[p] - expand_at(&g1, p % w, p / w)
            })
            .collect();
        let m1 = reduce_mask(won, self.width, self.height);
        MaskedPyramids {
            won,
            fine,
            coarse: Some(coarse.pyramids(g1, m1)),
        }
    }

    /// Adds a batch of shares from [`MaskedBlend::pyramids`], in order (the sums as
    /// [`Blend::accumulate_batch`] keeps them).
    pub fn accumulate_batch(&mut self, batch: Vec<MaskedPyramids>, threads: usize) {
        let mut pyramids = Vec::with_capacity(batch.len());
        for share in batch {
            for (&p, &v) in share.won.iter().zip(&share.fine) {
                self.fine[p as usize] = v;
            }
            pyramids.extend(share.coarse);
        }
        if let Some(coarse) = &mut self.coarse {
            coarse.accumulate_batch(&pyramids, threads);
        }
    }

    /// The blended image.
    pub fn finish(self) -> Level {
        let mut band = Level::new(self.width, self.height, self.fine);
        if let Some(coarse) = self.coarse {
            let up = expand(&coarse.finish(), band.width, band.height);
            for (v, u) in band.data.iter_mut().zip(&up.data) {
                *v += u;
            }
        }
        band
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: usize, h: usize) -> Level {
        Level::new(
            w,
            h,
            (0..w * h)
                .map(|i| ((i % w) as f32 * 0.37 + (i / w) as f32 * 1.3).sin() * 100.0)
                .collect(),
        )
    }

    // The straightforward kernels, every sample clamped, that the fast ones must match bit
    // for bit.
    /// Blur by the binomial kernel and keep every other sample each way.
    fn reduce_reference(l: &Level) -> Level {
        let (w, h) = (l.width, l.height);
        let (nw, nh) = (w.div_ceil(2), h.div_ceil(2));
        let at = |i: isize, n: usize| i.clamp(0, n as isize - 1) as usize;
        // Columns first (every other row), then rows (every other column).
        let mut columns = vec![0.0f32; w * nh];
        for y in 0..nh {
            let c = 2 * y as isize;
            let r = |d: isize| &l.data[at(c + d, h) * w..at(c + d, h) * w + w];
            let (a, b, m, d, e) = (r(-2), r(-1), r(0), r(1), r(2));
            for x in 0..w {
                columns[y * w + x] = (a[x] + 4.0 * b[x] + 6.0 * m[x] + 4.0 * d[x] + e[x]) / 16.0;
            }
        }
        let mut out = vec![0.0f32; nw * nh];
        for y in 0..nh {
            let src = &columns[y * w..(y + 1) * w];
            for x in 0..nw {
                let c = 2 * x as isize;
                out[y * nw + x] = (src[at(c - 2, w)]
                    + 4.0 * src[at(c - 1, w)]
                    + 6.0 * src[at(c, w)]
                    + 4.0 * src[at(c + 1, w)]
                    + src[at(c + 2, w)])
                    / 16.0;
            }
        }
        Level::new(nw, nh, out)
    }

    fn expand_reference(l: &Level, width: usize, height: usize) -> Level {
        let (w, h) = (l.width, l.height);
        let at = |i: usize, n: usize| i.min(n - 1);
        let up = |src: &dyn Fn(usize) -> f32, x: usize, n: usize| -> f32 {
            let k = x / 2;
            if x % 2 == 0 {
                (src(k.saturating_sub(1)) + 6.0 * src(k) + src(at(k + 1, n))) / 8.0
            } else {
                (src(k) + src(at(k + 1, n))) / 2.0
            }
        };
        let mut rows = vec![0.0f32; width * h];
        for y in 0..h {
            let src = &l.data[y * w..(y + 1) * w];
            for x in 0..width {
                rows[y * width + x] = up(&|k| src[k.min(w - 1)], x, w);
            }
        }
        let mut out = vec![0.0f32; width * height];
        for y in 0..height {
            let k = y / 2;
            let (lo, mid, hi) = (k.saturating_sub(1), k.min(h - 1), at(k + 1, h));
            for x in 0..width {
                let v = |r: usize| rows[r * width + x];
                out[y * width + x] = if y % 2 == 0 {
                    (v(lo) + 6.0 * v(mid) + v(hi)) / 8.0
                } else {
                    (v(mid) + v(hi)) / 2.0
                };
            }
        }
        Level::new(width, height, out)
    }

    #[test]
    fn the_fast_kernels_are_the_clamped_ones_bit_for_bit() {
        for (w, h) in [
            (1, 1),
            (2, 3),
            (4, 4),
            (5, 2),
            (6, 7),
            (7, 5),
            (37, 23),
            (64, 33),
        ] {
            let img = ramp(w, h);
            assert_eq!(reduce(&img), reduce_reference(&img), "reduce {w} x {h}");
            for (ow, oh) in [(2 * w, 2 * h), (2 * w - 1, 2 * h - 1), (2 * w - 1, 2 * h)] {
                assert_eq!(
                    expand(&img, ow, oh),
                    expand_reference(&img, ow, oh),
                    "expand {w} x {h} to {ow} x {oh}"
                );
            }
        }
    }

    #[test]
    fn a_masks_reduce_from_its_ones_is_the_dense_one_bit_for_bit() {
        for (w, h) in [(1, 1), (2, 3), (5, 4), (9, 7), (16, 11)] {
            // Scattered ones, the borders' included.
            let ones: Vec<u32> = (0..(w * h) as u32)
                .filter(|i| (i * 7 + i / 3) % 5 < 2)
                .collect();
            let mut dense = vec![0.0f32; w * h];
            for &p in &ones {
                dense[p as usize] = 1.0;
            }
            assert_eq!(
                reduce_mask(&ones, w, h),
                reduce(&Level::new(w, h, dense)),
                "{w} x {h}"
            );
        }
    }

    #[test]
    fn collapse_inverts_the_laplacian_pyramid_on_odd_sizes() {
        let img = ramp(37, 23);
        let n = depth_for(37, 23, 6);
        assert_eq!(n, 2, "37 x 23 halves once before a side falls under 8");
        let back = collapse(laplacian(img.clone(), 4));
        for (a, b) in img.data.iter().zip(&back.data) {
            assert!((a - b).abs() < 1e-3, "{a} vs {b}");
        }
    }

    #[test]
    fn expand_at_is_expands_sample() {
        for (w, h) in [(1, 1), (2, 3), (5, 2), (37, 23)] {
            let img = ramp(w, h);
            for (ow, oh) in [(2 * w, 2 * h), (2 * w - 1, 2 * h - 1)] {
                let full = expand(&img, ow, oh);
                for y in 0..oh {
                    for x in 0..ow {
                        assert_eq!(expand_at(&img, x, y), full.data[y * ow + x], "{x} {y}");
                    }
                }
            }
        }
    }

    #[test]
    fn a_masked_blend_is_the_blend_of_its_hard_masks_bit_for_bit() {
        // Three frames splitting an odd-sized image in blobs and speckles, a few pixels won by
        // none; at every depth, down to one level.
        let (w, h) = (45, 31);
        let owner = |i: usize| -> Option<usize> {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            match i % 97 {
                0 => None,
                13 => Some(2),
                _ if (x - 12.0).hypot(y - 10.0) < 9.0 => Some(0),
                _ if x + 0.5 * y > 30.0 => Some(1),
                _ => Some(2),
            }
        };
        let frames: Vec<Level> = (0..3)
            .map(|k| {
                let mut l = ramp(w, h);
                for (i, v) in l.data.iter_mut().enumerate() {
                    *v = *v * (1.0 + 0.3 * k as f32) + ((i * (k + 3)) % 11) as f32;
                }
                l
            })
            .collect();
        for levels in [1, 2, depth_for(w, h, 7)] {
            let mut plain = Blend::new(w, h, levels);
            let mut masked = MaskedBlend::new(w, h, levels);
            for (k, f) in frames.iter().enumerate() {
                let mask = (0..w * h)
                    .map(|i| if owner(i) == Some(k) { 1.0 } else { 0.0 })
                    .collect();
                plain.add(f.clone(), Level::new(w, h, mask));
                let won: Vec<u32> = (0..w * h)
                    .filter(|&i| owner(i) == Some(k))
                    .map(|i| i as u32)
                    .collect();
                let share = masked.pyramids(f.clone(), &won);
                masked.accumulate_batch(vec![share], 2);
            }
            assert_eq!(masked.finish(), plain.finish(), "{levels} levels");
        }
    }

    #[test]
    fn a_blend_of_two_halves_keeps_each_side_away_from_the_seam() {
        let (w, h) = (64, 32);
        let a = Level::new(w, h, vec![10.0; w * h]);
        let b = ramp(w, h);
        let left: Vec<f32> = (0..w * h)
            .map(|i| if i % w < w / 2 { 1.0 } else { 0.0 })
            .collect();
        let right = left.iter().map(|v| 1.0 - v).collect();
        let mut blend = Blend::new(w, h, depth_for(w, h, 6));
        blend.add(a, Level::new(w, h, left));
        blend.add(b.clone(), Level::new(w, h, right));
        let out = blend.finish();
        for y in 0..h {
            assert!((out.data[y * w + 2] - 10.0).abs() < 0.5);
            // Far from the seam on the right the finest bands are the ramp's own.
            let (o, r) = (out.data[y * w + w - 3], b.data[y * w + w - 3]);
            assert!((o - r).abs() < 15.0, "{o} vs {r}");
        }
    }
}
