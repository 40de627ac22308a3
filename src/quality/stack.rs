//! The per-pixel pieces of a focus stack: a frame warped into the reference frame's pixels, the
//! per-pixel focus measure, and the running peak of each pixel's focus curve over the frames.
//!
//! Per-pixel focus is the energy of the Laplacian (Pertuz et al. 2013's LAPE; the
//! Laplacian-based measures are among the most accurate for shape from focus) of the frame
//! after a 3 x 3 box (pixel noise adds energy at every focus alike), summed over a window of
//! about [`WINDOW_SIGMA_PX`] (two passes of a box: the window in which one pixel's curve is
//! judged; wider is steadier on weak texture, narrower keeps depth edges).

use nalgebra::{Matrix3, Vector3};
use std::ops::Range;

/// The per-pixel measure's window, as the standard deviation (px) of the two box passes.
pub const WINDOW_SIGMA_PX: f32 = 5.3;
/// The box passes' half-width: two boxes of 2r + 1 have the variance 2 r (r + 1) / 3. At 6
/// (sigma 5.3 px) depth from focus on the built-in 1280 x 1024 sensor is 1.3 mm RMS where at 3
/// it was 6.2 mm (benches/composite.rs; the window must span the texture's features), for 0.6
/// dB of the composite's PSNR.
const WINDOW_RADIUS: usize = 6;

/// Keys' cubic convolution weights (a = -1/2, Catmull-Rom) of the four samples about a point
/// at fraction `t` past the second: interpolating, exact on quadratics, and far less of a
/// low-pass than bilinear (at half a pixel bilinear keeps a quarter of the pixel noise's
/// variance in 2-D, cubic 0.41; the fine texture a composite is for fares alike).
fn cubic_weights(t: f32) -> [f32; 4] {
    let t2 = t * t;
    let t3 = t2 * t;
    [
        -0.5 * t3 + t2 - 0.5 * t,
        1.5 * t3 - 2.5 * t2 + 1.0,
        -1.5 * t3 + 2.0 * t2 + 0.5 * t,
        0.5 * t3 - 0.5 * t2,
    ]
}

/// `frame` (`width x height`) sampled at the pixels of the reference frame: pixel `p` of the
/// result is `frame` at `h p` (cubic convolution, [`cubic_weights`]; the border clamped). Also
/// returns, per pixel, whether `h p` fell inside the frame.
pub fn warp(frame: &[f32], width: usize, height: usize, h: &Matrix3<f64>) -> (Vec<f32>, Vec<bool>) {
    warp_rows(frame, width, height, h, 0..height)
}

/// [`warp`]'s rows `rows` only (`rows.len() x width`), each exactly as the whole warp has it.
pub fn warp_rows(
    frame: &[f32],
    width: usize,
    height: usize,
    h: &Matrix3<f64>,
    rows: Range<usize>,
) -> (Vec<f32>, Vec<bool>) {
    let n = rows.len() * width;
    let mut out = vec![0.0f32; n];
    let mut inside = vec![false; n];
    let identity = (h - Matrix3::identity()).abs().max() < 1e-12;
    if identity {
        out.copy_from_slice(&frame[rows.start * width..rows.end * width]);
        inside.fill(true);
        return (out, inside);
    }
    if let Some(axes) = axis_aligned(h, width, height) {
        return warp_separable(frame, width, height, axes, rows);
    }
    let (wf, hf) = (width as f64, height as f64);
    let clamp = |i: isize, n: usize| i.clamp(0, n as isize - 1) as usize;
    let first = rows.start;
    for y in rows {
        // Along a row the homogeneous point moves by h's first column per pixel.
        let mut q = h * Vector3::new(0.5, y as f64 + 0.5, 1.0);
        let dq = h.column(0).into_owned();
        for x in 0..width {
            let here = q;
            q += dq;
            if here.z.abs() <= 1e-12 {
                continue;
            }
            let (qx, qy) = (here.x / here.z, here.y / here.z);
            let i = (y - first) * width + x;
            inside[i] = qx >= 0.0 && qy >= 0.0 && qx <= wf && qy <= hf;
            let sx = (qx - 0.5).clamp(0.0, wf - 1.0);
            let sy = (qy - 0.5).clamp(0.0, hf - 1.0);
            let (x0, y0) = (sx.floor() as isize, sy.floor() as isize);
            let wx = cubic_weights((sx - x0 as f64) as f32);
            let wy = cubic_weights((sy - y0 as f64) as f32);
            let interior =
                x0 >= 1 && y0 >= 1 && x0 + 2 < width as isize && y0 + 2 < height as isize;
            let mut v = 0.0f32;
            if interior {
                // The 4 x 4 neighbourhood, no clamping: four slices of four.
                let (x0, y0) = (x0 as usize - 1, y0 as usize - 1);
                for (j, wyj) in wy.iter().enumerate() {
                    let row = &frame[(y0 + j) * width + x0..][..4];
                    v += wyj * (row[0] * wx[0] + row[1] * wx[1] + row[2] * wx[2] + row[3] * wx[3]);
                }
            } else {
                let columns = [-1, 0, 1, 2].map(|d| clamp(x0 + d, width));
                for (j, wyj) in wy.iter().enumerate() {
                    let row = &frame[clamp(y0 + j as isize - 1, height) * width..];
                    let r: f32 = columns.iter().zip(&wx).map(|(c, w)| row[*c] * w).sum();
                    v += wyj * r;
                }
            }
            out[i] = v;
        }
    }
    (out, inside)
}

/// `h` as `(x, y) -> (a x + c, e y + f)`, `[a, c, e, f]`, when that is it to 1e-3 px over the
/// frame: a focal sweep's map (a central projection between parallel sensor planes is a scale
/// about a point), which can be resampled one axis at a time.
fn axis_aligned(h: &Matrix3<f64>, width: usize, height: usize) -> Option<[f64; 4]> {
    let m = h / h[(2, 2)];
    let axes = [m[(0, 0)], m[(0, 2)], m[(1, 1)], m[(1, 2)]];
    let (w, ht) = (width as f64, height as f64);
    for (x, y) in [
        (0.0, 0.0),
        (w, 0.0),
        (0.0, ht),
        (w, ht),
        (w / 2.0, ht / 2.0),
    ] {
        let q = m * Vector3::new(x, y, 1.0);
        let (qx, qy) = (q.x / q.z, q.y / q.z);
        if !((qx - (axes[0] * x + axes[1])).abs() < 1e-3
            && (qy - (axes[2] * y + axes[3])).abs() < 1e-3)
        {
            return None;
        }
    }
    Some(axes)
}

/// Source indices (the first of four) and cubic weights along one axis of `n` samples, for
/// output samples `0..n` at `a (i + 0.5) + c`; and whether each falls inside.
fn axis_taps(n: usize, a: f64, c: f64) -> (Vec<usize>, Vec<[f32; 4]>, Vec<bool>) {
    let nf = n as f64;
    let mut first = Vec::with_capacity(n);
    let mut weights = Vec::with_capacity(n);
    let mut inside = Vec::with_capacity(n);
    for i in 0..n {
        let q = a * (i as f64 + 0.5) + c;
        inside.push((0.0..=nf).contains(&q));
        let s = (q - 0.5).clamp(0.0, nf - 1.0);
        let i0 = s.floor() as isize;
        let mut w = cubic_weights((s - i0 as f64) as f32);
        // Near the border, fold the taps that fall off onto the edge sample (the clamp).
        let mut start = i0 - 1;
        if start < 0 || start + 4 > n as isize {
            let lo = start.clamp(0, (n as isize - 4).max(0));
            let mut folded = [0.0f32; 4];
            for (t, wt) in w.iter().enumerate() {
                let src = (start + t as isize).clamp(0, n as isize - 1);
                let slot = ((src - lo) as usize).min(3);
                folded[slot] += wt;
            }
            w = folded;
            start = lo;
        }
        first.push(start as usize);
        weights.push(w);
    }
    (first, weights, inside)
}

/// [`warp`] for an axis-aligned map `[a, c, e, f]`: along rows, then down columns, each output
/// sample four taps.
fn warp_separable(
    frame: &[f32],
    width: usize,
    height: usize,
    [a, c, e, f]: [f64; 4],
    rows: Range<usize>,
) -> (Vec<f32>, Vec<bool>) {
    if width < 4 || height < 4 {
        // Too small to fold four taps into: the general path.
        let mut m = Matrix3::identity();
        (m[(0, 0)], m[(0, 2)], m[(1, 1)], m[(1, 2)]) = (a, c, e, f);
        m[(2, 2)] = 1.0 + 1e-9;
        return warp_rows(frame, width, height, &m, rows);
    }
    let (xs, wx, in_x) = axis_taps(width, a, c);
    let (ys, wy, in_y) = axis_taps(height, e, f);
    // The source rows the output rows read, resampled along x.
    let (lo, hi) = rows.clone().fold((usize::MAX, 0), |(l, h), y| {
        (l.min(ys[y]), h.max(ys[y] + 4))
    });
    let mut along = vec![0.0f32; width * (hi - lo)];
    for y in lo..hi {
        let src = &frame[y * width..(y + 1) * width];
        let dst = &mut along[(y - lo) * width..(y - lo + 1) * width];
        for x in 0..width {
            let s = &src[xs[x]..xs[x] + 4];
            let w = &wx[x];
            dst[x] = s[0] * w[0] + s[1] * w[1] + s[2] * w[2] + s[3] * w[3];
        }
    }
    let n = rows.len() * width;
    let mut out = vec![0.0f32; n];
    let mut inside = vec![false; n];
    for (o, y) in rows.enumerate() {
        let w = wy[y];
        let r = |t: usize| &along[(ys[y] + t - lo) * width..(ys[y] + t - lo + 1) * width];
        let (r0, r1, r2, r3) = (r(0), r(1), r(2), r(3));
        let dst = &mut out[o * width..(o + 1) * width];
        for x in 0..width {
            dst[x] = r0[x] * w[0] + r1[x] * w[1] + r2[x] * w[2] + r3[x] * w[3];
        }
        for (v, ix) in inside[o * width..(o + 1) * width].iter_mut().zip(&in_x) {
            *v = *ix && in_y[y];
        }
    }
    (out, inside)
}

/// Independent running sums [`box_row`] carries along a row's interior at once (one sum is a
/// chain of dependent f64 additions; four in step keep the adder busy).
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
        for j in 0..piece {
            for k in 0..ROW_CHAINS {
                let x = starts[k] + j;
                dst[x] = (sums[k] * inv) as f32;
                sums[k] += src[x + r + 1] as f64 - src[x - r] as f64;
            }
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

/// A running box of half-width `r` along rows then columns (the border clamped), `src`
/// (`w x h`) into `dst`, through `tmp`; `sums` is the columns' running f64 sums, kept for a
/// whole row at once (a walk down each column would stride the image and miss the cache at
/// every step).
fn box_filter_into(
    src: &[f32],
    dst: &mut [f32],
    tmp: &mut [f32],
    sums: &mut Vec<f64>,
    (w, h): (usize, usize),
    r: usize,
) {
    for (s, d) in src.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
        box_row(s, d, r);
    }
    let inv = 1.0 / (2 * r + 1) as f64;
    let r = r as isize;
    let row = |i: isize| &tmp[i.clamp(0, h as isize - 1) as usize * w..][..w];
    sums.clear();
    sums.resize(w, 0.0);
    for d in -r..=r {
        for (s, v) in sums.iter_mut().zip(row(d)) {
            *s += *v as f64;
        }
    }
    for (y, out) in dst.chunks_exact_mut(w).enumerate() {
        for (o, s) in out.iter_mut().zip(sums.iter()) {
            *o = (s * inv) as f32;
        }
        let (add, sub) = (row(y as isize + r + 1), row(y as isize - r));
        for ((s, a), b) in sums.iter_mut().zip(add).zip(sub) {
            *s += *a as f64 - *b as f64;
        }
    }
}

/// The buffers a [`focus_map_into`] reuses from frame to frame (a band's, kept by the thread
/// that measures it: three images of the band and a row).
#[derive(Debug, Default)]
pub struct FocusScratch {
    out: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
    sums: Vec<f64>,
}

/// Rows above and below a pixel that its [`focus_map`] value depends on (the 3 x 3 box, the
/// Laplacian, the two window passes): a band of the image extended by this many rows each way
/// gives its rows' values exactly.
pub const FOCUS_SUPPORT_ROWS: usize = 2 + 2 * WINDOW_RADIUS;

/// The per-pixel focus measure of a `w x h` image: the squared 4-neighbour Laplacian of its
/// 3 x 3 box, averaged over the window (module doc).
pub fn focus_map(image: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut scratch = FocusScratch::default();
    focus_map_into(image, w, h, &mut scratch);
    scratch.out
}

/// [`focus_map`] into `scratch`'s buffers, which are reused; the map is the slice returned.
pub fn focus_map_into<'s>(
    image: &[f32],
    w: usize,
    h: usize,
    scratch: &'s mut FocusScratch,
) -> &'s [f32] {
    let n = w * h;
    let FocusScratch { out, a, b, sums } = scratch;
    // Every sample of the three is written below: resized, not cleared, from frame to frame.
    for v in [&mut *out, &mut *a, &mut *b] {
        v.resize(n, 0.0);
    }
    if w < 3 || h < 3 {
        out.fill(0.0);
        return out;
    }
    // a: the 3 x 3 box (through out).
    box_filter_into(image, a, out, sums, (w, h), 1);
    // b: the squared Laplacian of a.
    for y in 0..h {
        let (up, mid, down) = (
            &a[y.saturating_sub(1) * w..][..w],
            &a[y * w..][..w],
            &a[(y + 1).min(h - 1) * w..][..w],
        );
        let dst = &mut b[y * w..][..w];
        let lap = |x: usize, left: usize, right: usize| {
            up[x] + down[x] + mid[left] + mid[right] - 4.0 * mid[x]
        };
        dst[0] = lap(0, 0, 1).powi(2);
        dst[w - 1] = lap(w - 1, w - 2, w - 1).powi(2);
        for (x, d) in dst.iter_mut().enumerate().take(w - 1).skip(1) {
            *d = lap(x, x - 1, x + 1).powi(2);
        }
    }
    // The window: two boxes, b -> out (through a), out -> b (through a); the map in out.
    box_filter_into(b, out, a, sums, (w, h), WINDOW_RADIUS);
    std::mem::swap(out, b);
    box_filter_into(b, out, a, sums, (w, h), WINDOW_RADIUS);
    out
}

/// Each pixel's focus curve over the frames seen so far, reduced to its peak: the sharpest
/// frame and the measure there and at the frames before and after it in sweep order (what a
/// three-point fit of the peak needs), kept as frames arrive so the stack is never held whole.
#[derive(Debug, Clone)]
pub struct PeakTracker {
    width: usize,
    height: usize,
    frames: usize,
    best: Vec<f32>,
    before: Vec<f32>,
    after: Vec<f32>,
    index: Vec<u16>,
    previous: Vec<f32>,
    lowest: Vec<f32>,
}

/// A peak this many decades over the curve's lowest point has confidence 1.
pub const CONFIDENT_DECADES: f32 = 2.0;

/// Where no frame covered a pixel.
pub const NO_FRAME: u16 = u16::MAX;

/// A pixel's fitted peak.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Peak {
    /// The sharpest frame's position in the stack.
    pub frame: u16,
    /// The fitted peak, in frames (`frame` plus an offset within half a frame).
    pub position: f32,
    /// How far the curve's peak stands over its lowest point (the most defocused frame's
    /// measure), in decades over [`CONFIDENT_DECADES`], capped at 1: 0 for a flat curve.
    /// Textured scene points swept through focus reach 1; pixel noise alone (a blank surface),
    /// whose windowed energy varies by tens of percent from frame to frame, about a third
    /// (tests/composite.rs).
    pub confidence: f32,
}

impl PeakTracker {
    pub fn new(width: usize, height: usize) -> PeakTracker {
        let n = width * height;
        PeakTracker {
            width,
            height,
            frames: 0,
            best: vec![f32::NEG_INFINITY; n],
            before: vec![f32::NAN; n],
            after: vec![f32::NAN; n],
            index: vec![NO_FRAME; n],
            previous: vec![f32::NAN; n],
            lowest: vec![f32::INFINITY; n],
        }
    }

    /// Pixels tracked.
    pub fn len(&self) -> usize {
        self.width * self.height
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Frames added so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Adds the next frame's focus map (`inside`: where the frame covers the pixel).
    pub fn add(&mut self, focus: &[f32], inside: &[bool]) {
        let k = self.frames as u16;
        for i in 0..focus.len() {
            let f = if inside[i] { focus[i] } else { f32::NAN };
            if f > self.best[i] {
                self.best[i] = f;
                self.before[i] = self.previous[i];
                self.after[i] = f32::NAN;
                self.index[i] = k;
            } else if self.index[i] != NO_FRAME && self.index[i] + 1 == k {
                self.after[i] = f;
            }
            self.previous[i] = f;
            if f < self.lowest[i] {
                self.lowest[i] = f;
            }
        }
        self.frames += 1;
    }

    /// The sharpest frame per pixel ([`NO_FRAME`] where none covered it).
    pub fn index(&self) -> &[u16] {
        &self.index
    }

    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Pixel `i`'s peak: a Gaussian through the three measures about the sharpest (a parabola
    /// through their logarithms), its vertex clamped to half a frame either way; at an end of
    /// the stack, or with a neighbour missing, the sharpest frame itself and no confidence.
    pub fn peak(&self, i: usize) -> Option<Peak> {
        let k = self.index[i];
        if k == NO_FRAME {
            return None;
        }
        let (b, l, r) = (self.best[i], self.before[i], self.after[i]);
        if !(l.is_finite() && r.is_finite() && b > 0.0) {
            return Some(Peak {
                frame: k,
                position: k as f32,
                confidence: 0.0,
            });
        }
        let confidence =
            ((b / self.lowest[i].max(b * 1e-6)).log10() / CONFIDENT_DECADES).clamp(0.0, 1.0);
        // The logarithms relative to the peak's, ln(l / b) and ln(r / b): two logarithms, and
        // the parabola's second difference and slope are their sum and difference.
        let floor = b * 1e-6;
        let (ll, lr) = ((l.max(floor) / b).ln(), (r.max(floor) / b).ln());
        let curvature = ll + lr;
        let offset = if curvature < 0.0 {
            (0.5 * (ll - lr) / curvature).clamp(-0.5, 0.5)
        } else {
            0.0
        };
        Some(Peak {
            frame: k,
            position: k as f32 + offset,
            confidence,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tracker_finds_a_gaussian_curves_vertex() {
        // One pixel, a focus curve exp(-(k - 3.3)^2 / 2) over 8 frames.
        let mut t = PeakTracker::new(1, 1);
        for k in 0..8 {
            let f = (-(k as f32 - 3.3).powi(2) / 2.0).exp();
            t.add(&[f], &[true]);
        }
        let p = t.peak(0).unwrap();
        assert_eq!(p.frame, 3);
        assert!((p.position - 3.3).abs() < 1e-4, "{p:?}");
        assert!(p.confidence > 0.3);
        // Flat: no confidence.
        let mut flat = PeakTracker::new(1, 1);
        for _ in 0..5 {
            flat.add(&[1.0], &[true]);
        }
        assert_eq!(flat.peak(0).unwrap().confidence, 0.0);
    }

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
        let i = 10 * w + 20;
        assert!(sharp[i] > 4.0 * soft[i], "{} vs {}", sharp[i], soft[i]);
    }

    #[test]
    fn the_separable_warp_is_the_general_one() {
        let (w, h) = (37, 23);
        let img: Vec<f32> = (0..w * h)
            .map(|i| ((i % w) as f32 * 0.7).sin() * 50.0 + ((i / w) as f32 * 0.45).cos() * 30.0)
            .collect();
        let scale = Matrix3::new(1.013, 0.0, -0.4, 0.0, 1.013, 0.3, 0.0, 0.0, 1.0);
        assert!(axis_aligned(&scale, w, h).is_some());
        let (fast, fast_in) = warp(&img, w, h, &scale);
        // The same map with a projective term too small to matter, so the general path runs.
        let mut general = scale;
        general[(2, 0)] = 1e-5;
        assert!(axis_aligned(&general, w, h).is_none());
        let (slow, slow_in) = warp(&img, w, h, &general);
        let worst = fast
            .iter()
            .zip(&slow)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 0.5, "{worst}");
        assert_eq!(
            fast_in.iter().filter(|v| **v).count(),
            slow_in.iter().filter(|v| **v).count()
        );
    }

    #[test]
    fn a_warp_by_a_shift_moves_the_pixels() {
        let (w, h) = (6, 4);
        let img: Vec<f32> = (0..w * h).map(|i| (i % w) as f32).collect();
        let shift = Matrix3::new(1.0, 0.0, 2.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let (out, inside) = warp(&img, w, h, &shift);
        assert_eq!(out[1], 3.0);
        assert!(inside[3] && !inside[5]);
    }
}
