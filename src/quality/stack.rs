//! The per-pixel pieces of a focus stack besides the focus measure (`focus_rows`): a frame
//! warped into the reference frame's pixels, and the running peak of each pixel's focus curve
//! over the frames.

use nalgebra::{Matrix3, Vector3};
use std::ops::Range;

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
    let mut warped = WarpedRows::default();
    warped.warp(frame, width, height, h, rows);
    (warped.image, warped.inside)
}

/// Rows of a frame warped into the reference's pixels ([`warp_rows`]), in buffers kept from
/// call to call: a focus stack warps every frame a few rows at a time, and fresh buffers for
/// each would be the kernel's pages zeroed and faulted in again every time.
#[derive(Debug, Default)]
pub struct WarpedRows {
    /// The rows' samples, `rows.len() x width`.
    pub image: Vec<f32>,
    /// Per sample, whether its point of the frame fell inside the frame.
    pub inside: Vec<bool>,
    /// The separable path's row resampled down the columns.
    along: Vec<f32>,
    /// The separable path's last map's taps: a frame is warped a few rows at a time, by one
    /// map.
    taps: Option<SeparableTaps>,
}

impl WarpedRows {
    /// [`warp_rows`] into `self.image` and `self.inside`.
    pub fn warp(
        &mut self,
        frame: &[f32],
        width: usize,
        height: usize,
        h: &Matrix3<f64>,
        rows: Range<usize>,
    ) {
        let n = rows.len() * width;
        // Every path below writes every sample: sized, not cleared, from call to call.
        let (out, inside) = (&mut self.image, &mut self.inside);
        out.resize(n, 0.0);
        inside.resize(n, false);
        if n == 0 {
            return;
        }
        let identity = (h - Matrix3::identity()).abs().max() < 1e-12;
        if identity {
            out.copy_from_slice(&frame[rows.start * width..rows.end * width]);
            inside.fill(true);
            return;
        }
        if let Some(axes) = axis_aligned(h, width, height) {
            if width >= 4 && height >= 4 {
                return self.warp_separable(frame, width, height, axes, rows);
            }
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
                let i = (y - first) * width + x;
                if here.z.abs() <= 1e-12 {
                    (out[i], inside[i]) = (0.0, false);
                    continue;
                }
                let (qx, qy) = (here.x / here.z, here.y / here.z);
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
                        v += wyj
                            * (row[0] * wx[0] + row[1] * wx[1] + row[2] * wx[2] + row[3] * wx[3]);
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
    }

    /// [`WarpedRows::warp`] for an axis-aligned map `[a, c, e, f]` (frames of 4 x 4 or more, to
    /// fold four taps into): down the columns, then along the row, each output sample four
    /// taps.
    fn warp_separable(
        &mut self,
        frame: &[f32],
        width: usize,
        height: usize,
        map: [f64; 4],
        rows: Range<usize>,
    ) {
        let taps = match self.taps.take() {
            Some(t) if t.map == map && t.size == (width, height) => t,
            _ => {
                let [a, c, e, f] = map;
                SeparableTaps {
                    map,
                    size: (width, height),
                    x: AxisTaps::new(width, a, c),
                    y: AxisTaps::new(height, e, f),
                }
            }
        };
        let in_x = &taps.x.inside;
        let (ys, [wy0, wy1, wy2, wy3], in_y) = (&taps.y.first, &taps.y.by_tap, &taps.y.inside);
        // Per output row: its four source rows resampled down the column into one row (four
        // rows of the frame in step, which vectorises), then that row resampled along x.
        let column = &mut self.along;
        column.resize(width, 0.0);
        let (out, inside) = (&mut self.image, &mut self.inside);
        for (o, y) in rows.enumerate() {
            let w = [wy0[y], wy1[y], wy2[y], wy3[y]];
            let r = |t: usize| &frame[(ys[y] + t) * width..][..width];
            let (r0, r1, r2, r3) = (r(0), r(1), r(2), r(3));
            for x in 0..width {
                column[x] = r0[x] * w[0] + r1[x] * w[1] + r2[x] * w[2] + r3[x] * w[3];
            }
            taps.x.resample(column, &mut out[o * width..][..width]);
            let covered = &mut inside[o * width..][..width];
            if in_y[y] {
                covered.copy_from_slice(in_x);
            } else {
                covered.fill(false);
            }
        }
        self.taps = Some(taps);
    }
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

/// Cubic convolution along one axis of `n` samples, for output samples `0..n` at
/// `a (i + 0.5) + c`: per output sample the first of its four source samples and their
/// weights (by tap: `by_tap[t][i]` is tap `t`'s of output `i`), and whether the point falls
/// inside.
#[derive(Debug, Clone, PartialEq)]
struct AxisTaps {
    first: Vec<usize>,
    by_tap: [Vec<f32>; 4],
    inside: Vec<bool>,
    /// The outputs cut into runs whose first source sample steps by one with the output
    /// (`first[i] = first[start] + i - start`): over a run the four taps are four contiguous
    /// runs of the source, which vectorises. A scale near 1 (a focal sweep's) makes few runs.
    runs: Vec<Range<usize>>,
}

impl AxisTaps {
    fn new(n: usize, a: f64, c: f64) -> AxisTaps {
        let nf = n as f64;
        let mut first = Vec::with_capacity(n);
        let mut by_tap: [Vec<f32>; 4] = std::array::from_fn(|_| Vec::with_capacity(n));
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
            for (taps, wt) in by_tap.iter_mut().zip(w) {
                taps.push(wt);
            }
        }
        let mut runs: Vec<Range<usize>> = vec![];
        for i in 0..n {
            match runs.last_mut() {
                Some(run) if first[i] == first[run.start] + (i - run.start) => run.end = i + 1,
                _ => runs.push(i..i + 1),
            }
        }
        AxisTaps {
            first,
            by_tap,
            inside,
            runs,
        }
    }

    /// Resamples `src` (this axis's `n` samples) into `dst`: output `i` is the four taps
    /// from `first[i]` weighted by its taps' weights, summed in tap order, run by run.
    fn resample(&self, src: &[f32], dst: &mut [f32]) {
        let [w0, w1, w2, w3] = &self.by_tap;
        for run in &self.runs {
            let (n, s) = (run.len(), self.first[run.start]);
            let (s0, s1, s2, s3) = (
                &src[s..][..n],
                &src[s + 1..][..n],
                &src[s + 2..][..n],
                &src[s + 3..][..n],
            );
            let (t0, t1, t2, t3) = (
                &w0[run.clone()],
                &w1[run.clone()],
                &w2[run.clone()],
                &w3[run.clone()],
            );
            let d = &mut dst[run.clone()];
            for i in 0..n {
                d[i] = s0[i] * t0[i] + s1[i] * t1[i] + s2[i] * t2[i] + s3[i] * t3[i];
            }
        }
    }
}

/// The two axes' taps of an axis-aligned map `[a, c, e, f]` on a `width x height` frame.
#[derive(Debug, Clone)]
struct SeparableTaps {
    map: [f64; 4],
    size: (usize, usize),
    x: AxisTaps,
    y: AxisTaps,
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
        self.add_part(0, focus, inside);
        self.end_frame();
    }

    /// Adds part of the next frame's focus map, pixels `start..start + focus.len()`: a frame
    /// may come a few rows at a time, each pixel once, then [`PeakTracker::end_frame`].
    pub fn add_part(&mut self, start: usize, focus: &[f32], inside: &[bool]) {
        let k = self.frames as u16;
        let n = focus.len();
        let best = &mut self.best[start..start + n];
        let before = &mut self.before[start..start + n];
        let after = &mut self.after[start..start + n];
        let index = &mut self.index[start..start + n];
        let previous = &mut self.previous[start..start + n];
        let lowest = &mut self.lowest[start..start + n];
        for i in 0..n {
            let f = if inside[i] { focus[i] } else { f32::NAN };
            if f > best[i] {
                best[i] = f;
                before[i] = previous[i];
                after[i] = f32::NAN;
                index[i] = k;
            } else if index[i] != NO_FRAME && index[i] + 1 == k {
                after[i] = f;
            }
            previous[i] = f;
            if f < lowest[i] {
                lowest[i] = f;
            }
        }
    }

    /// The frame whose parts [`PeakTracker::add_part`] took is complete.
    pub fn end_frame(&mut self) {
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
    fn rows_warped_a_few_at_a_time_are_the_whole_warp() {
        // One WarpedRows reused across maps (the separable path's taps are kept per map) and
        // across chunks of rows, against each map's whole warp from fresh buffers.
        let (w, h) = (29, 21);
        let img: Vec<f32> = (0..w * h)
            .map(|i| ((i % w) as f32 * 0.8).sin() * 40.0 + ((i / w) as f32 * 0.3).cos() * 25.0)
            .collect();
        let maps = [
            Matrix3::new(1.02, 0.0, -0.5, 0.0, 1.02, -0.3, 0.0, 0.0, 1.0),
            Matrix3::new(0.97, 0.0, 0.6, 0.0, 0.97, 0.4, 0.0, 0.0, 1.0),
            Matrix3::new(1.0, 0.02, 0.5, -0.01, 0.99, 0.2, 1e-4, 2e-4, 1.0),
            Matrix3::identity(),
        ];
        let mut reused = WarpedRows::default();
        for m in &maps {
            let (whole, whole_in) = warp(&img, w, h, m);
            let (mut image, mut inside) = (vec![], vec![]);
            for start in (0..h).step_by(5) {
                reused.warp(&img, w, h, m, start..(start + 5).min(h));
                image.extend_from_slice(&reused.image);
                inside.extend_from_slice(&reused.inside);
            }
            assert_eq!(image, whole, "{m}");
            assert_eq!(inside, whole_in, "{m}");
        }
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
