//! The grey image the detector searches, and its searches: ring means by bilinear samples,
//! the dark spots a pupil may be, the hill climb of the integro-differential operator over a
//! circle's centre and radius, and the circle fitted to the edge points along rays.

use super::{on_two_threads, Circle, COARSE_SIDE, MIN_INLIERS, RAYS};
use std::borrow::Cow;

/// Which boundary: both are darker inside than out; they differ in how much.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Edge {
    Pupil,
    Limbus,
}

impl Edge {
    /// A step from `inner` to `outer` mean scored: the pupil's by the step times its Michelson
    /// contrast (dark and contrasted wins over merely large), the limbus's by the step alone.
    fn score(self, inner: f64, outer: f64) -> f64 {
        let step = outer - inner;
        if !(step > 0.0) {
            return 0.0;
        }
        match self {
            Edge::Pupil => step * step / (outer + inner),
            Edge::Limbus => step,
        }
    }
}

/// The angles a circle is sampled at: all round, or the two lateral sectors (45 deg either
/// side of the horizontal) where no lid hides the limbus.
pub(super) enum Sectors {
    Whole,
    Lateral,
}

impl Sectors {
    /// The angle the sectors cover (radians).
    fn span(&self) -> f64 {
        match self {
            Sectors::Whole => std::f64::consts::TAU,
            Sectors::Lateral => std::f64::consts::PI,
        }
    }

    /// `n` unit directions (u right, v down) spread over the sectors.
    fn directions(&self, n: usize) -> Vec<[f64; 2]> {
        use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI, TAU};
        (0..n)
            .map(|k| {
                let t = (k as f64 + 0.5) / n as f64;
                let theta = match self {
                    Sectors::Whole => TAU * t,
                    // The right sector, then the left one.
                    Sectors::Lateral => {
                        let s = 2.0 * t;
                        if s < 1.0 {
                            -FRAC_PI_4 + FRAC_PI_2 * s
                        } else {
                            PI - FRAC_PI_4 + FRAC_PI_2 * (s - 1.0)
                        }
                    }
                };
                [theta.cos(), theta.sin()]
            })
            .collect()
    }
}

/// Radii searched (px of the image searched).
pub(super) struct Radii {
    pub(super) lo: f64,
    pub(super) hi: f64,
}

/// A fitted circle and how well its edge points sit on it.
pub(super) struct Fit {
    pub(super) center_px: [f64; 2],
    pub(super) diameter_px: f64,
    pub(super) residual_px: f64,
}

impl Fit {
    pub(super) fn circle(&self) -> Circle {
        let r2 = |x: f64| (x * 100.0).round() / 100.0;
        Circle {
            center_px: [r2(self.center_px[0]), r2(self.center_px[1])],
            diameter_px: r2(self.diameter_px),
        }
    }
}

/// A grey image, with bilinear samples at continuous pixel coordinates (pixel centres at
/// integer + 0.5): the frame itself, read in place in its own bit depth (a copy of it in f32
/// was a fifth of the detector's time), or an image the detector made, in f32.
pub(super) struct Gray<'a, P: Clone = f32> {
    pub(super) w: usize,
    pub(super) h: usize,
    data: Cow<'a, [P]>,
}

impl<'a, P: Copy + Into<f32> + Sync> Gray<'a, P> {
    pub(super) fn new(pixels: &'a [P], w: usize, h: usize) -> Option<Gray<'a, P>> {
        (w >= 16 && h >= 16 && pixels.len() >= w * h).then(|| Gray {
            w,
            h,
            data: Cow::Borrowed(&pixels[..w * h]),
        })
    }

    /// Sample `k` (row-major) as f32.
    #[inline(always)]
    fn value(&self, k: usize) -> f32 {
        self.data[k].into()
    }

    /// Box-averaged by the least power of two that brings the larger side to at most
    /// [`COARSE_SIDE`] (pixel noise averaged away with it); at full size, a 3 x 3 box.
    pub(super) fn reduced(&self) -> Gray<'static> {
        let mut f = 1;
        while self.w.max(self.h) / f > COARSE_SIDE {
            f *= 2;
        }
        if f == 1 {
            return self.boxed(1);
        }
        let (w, h) = (self.w / f, self.h / f);
        let mut data = vec![0.0f32; w * h];
        // The f rows of each output row added column by column (a loop that vectorises),
        // then each f columns of that: the same sums in another order, exact for 8- and
        // 16-bit frames either way (at most 2^20, in a float of 24 bits).
        let mut columns = vec![0.0f32; w * f];
        for (y, out) in data.chunks_exact_mut(w).enumerate() {
            columns.fill(0.0);
            for j in 0..f {
                let row = &self.data[(y * f + j) * self.w..][..w * f];
                for (c, &p) in columns.iter_mut().zip(row) {
                    *c += p.into();
                }
            }
            for (o, block) in out.iter_mut().zip(columns.chunks_exact(f)) {
                *o = block.iter().sum();
            }
        }
        let n = (f * f) as f32;
        data.iter_mut().for_each(|v| *v /= n);
        Gray {
            w,
            h,
            data: Cow::Owned(data),
        }
    }

    /// The mean over a (2 r + 1)^2 box about each pixel (the box clipped at the edges).
    fn boxed(&self, r: usize) -> Gray<'static> {
        let (w, h) = (self.w, self.h);
        let mut across = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let (a, b) = (x.saturating_sub(r), (x + r).min(w - 1));
                across[y * w + x] = self.data[y * w + a..=y * w + b]
                    .iter()
                    .map(|&p| p.into())
                    .sum::<f32>()
                    / (b - a + 1) as f32;
            }
        }
        let mut data = vec![0.0f32; w * h];
        for y in 0..h {
            let (a, b) = (y.saturating_sub(r), (y + r).min(h - 1));
            for x in 0..w {
                data[y * w + x] =
                    (a..=b).map(|j| across[j * w + x]).sum::<f32>() / (b - a + 1) as f32;
            }
        }
        Gray {
            w,
            h,
            data: Cow::Owned(data),
        }
    }

    /// Bilinear sample at `(u, v)`, `None` off the image.
    #[inline]
    fn at(&self, u: f64, v: f64) -> Option<f64> {
        let (x, y) = (u - 0.5, v - 0.5);
        if !(x >= 0.0 && y >= 0.0 && x <= (self.w - 1) as f64 && y <= (self.h - 1) as f64) {
            return None;
        }
        let (x0, y0) = ((x as usize).min(self.w - 2), (y as usize).min(self.h - 2));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let k = y0 * self.w + x0;
        let d = |k: usize| f64::from(self.value(k));
        let top = d(k) * (1.0 - fx) + d(k + 1) * fx;
        let bottom = d(k + self.w) * (1.0 - fx) + d(k + self.w + 1) * fx;
        Some(top * (1.0 - fy) + bottom * fy)
    }

    /// The mean along the circle of radius `r` about `c` over `sectors`, `None` when less than
    /// half of it lies in the image.
    pub(super) fn ring_mean(&self, c: [f64; 2], r: f64, sectors: &Sectors) -> Option<f64> {
        let n = ((std::f64::consts::TAU * r) as usize).clamp(16, 128);
        self.ring_mean_with(c, r, &sectors.directions(n))
    }

    fn ring_mean_with(&self, c: [f64; 2], r: f64, dirs: &[[f64; 2]]) -> Option<f64> {
        let (mut sum, mut n) = (0.0, 0usize);
        for d in dirs {
            if let Some(v) = self.at(c[0] + r * d[0], c[1] + r * d[1]) {
                sum += v;
                n += 1;
            }
        }
        (2 * n >= dirs.len()).then(|| sum / n as f64)
    }

    /// Up to `n` candidate pupil centres, darkest first: the centroids of the dark regions
    /// (the 5 x 5 mean under a quarter of the way from its lowest to its median, each region
    /// at least a disc of 2 px radius), then the darkest local minima of the 5 x 5 mean (a
    /// pupil whose dark region runs into other dark things), all at least 8 px apart.
    pub(super) fn dark_spots(&self, n: usize) -> Vec<[f64; 2]> {
        let b = self.boxed(2);
        let (w, h) = (self.w, self.h);
        let mut sorted = b.data.to_vec();
        let mid = sorted.len() / 2;
        let median = *sorted.select_nth_unstable_by(mid, f32::total_cmp).1;
        let lowest = b.data.iter().copied().fold(f32::INFINITY, f32::min);
        let threshold = lowest + 0.25 * (median - lowest);
        let mut label = vec![false; w * h];
        let mut regions: Vec<(f64, [f64; 2])> = Vec::new();
        let mut stack = Vec::new();
        for start in 0..w * h {
            if label[start] || b.data[start] > threshold {
                continue;
            }
            label[start] = true;
            stack.push(start);
            let (mut count, mut sum, mut su, mut sv) = (0usize, 0.0f64, 0.0f64, 0.0f64);
            while let Some(k) = stack.pop() {
                let (x, y) = (k % w, k / w);
                count += 1;
                sum += f64::from(b.data[k]);
                su += x as f64 + 0.5;
                sv += y as f64 + 0.5;
                let mut visit = |j: usize| {
                    if !label[j] && b.data[j] <= threshold {
                        label[j] = true;
                        stack.push(j);
                    }
                };
                if x > 0 {
                    visit(k - 1);
                }
                if x + 1 < w {
                    visit(k + 1);
                }
                if y > 0 {
                    visit(k - w);
                }
                if y + 1 < h {
                    visit(k + w);
                }
            }
            if count >= 12 {
                let c = count as f64;
                regions.push((sum / c, [su / c, sv / c]));
            }
        }
        regions.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut minima: Vec<(f32, [f64; 2])> = Vec::new();
        for y in (2..h.saturating_sub(2)).step_by(2) {
            for x in (2..w.saturating_sub(2)).step_by(2) {
                let v = b.data[y * w + x];
                let lowest =
                    (y - 2..=y + 2).all(|j| (x - 2..=x + 2).all(|i| b.data[j * w + i] >= v));
                if lowest {
                    minima.push((v, [x as f64 + 0.5, y as f64 + 0.5]));
                }
            }
        }
        minima.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut spots: Vec<[f64; 2]> = Vec::new();
        let regions = regions.into_iter().map(|r| r.1).take(n - n / 3);
        for p in regions.chain(minima.into_iter().map(|m| m.1)) {
            if spots
                .iter()
                .all(|s| (s[0] - p[0]).hypot(s[1] - p[1]) >= 8.0)
            {
                spots.push(p);
                if spots.len() == n {
                    break;
                }
            }
        }
        spots
    }

    /// The best circle about `c`: its radius (1 px steps over `radii`) and score, the step of
    /// the ring mean from 1-2 px inside to 1-2 px outside scored by `edge`.
    fn best_radius(
        &self,
        c: [f64; 2],
        radii: &Radii,
        edge: Edge,
        dirs: &[[f64; 2]],
    ) -> Option<(f64, f64)> {
        let (lo, hi) = (radii.lo.max(2.0), radii.hi);
        if !(hi > lo) {
            return None;
        }
        let first = lo - 2.0;
        let count = (hi - lo).ceil() as usize + 5;
        let means: Vec<Option<f64>> = (0..count)
            .map(|k| self.ring_mean_with(c, first + k as f64, dirs))
            .collect();
        let mut best: Option<(f64, f64)> = None;
        for k in 2..count - 2 {
            let (Some(a), Some(b), Some(d), Some(e)) =
                (means[k - 2], means[k - 1], means[k + 1], means[k + 2])
            else {
                continue;
            };
            let s = edge.score(0.5 * (a + b), 0.5 * (d + e));
            if best.is_none_or(|(_, bs)| s > bs) {
                best = Some((first + k as f64, s));
            }
        }
        best.filter(|b| b.1 > 0.0)
    }

    /// A hill climb of the best circle's score over its centre, from `start`, to the best of
    /// its eight neighbours in steps of 4, 2 then 1 px; with `leash`, the centre stays within that of `start`. The centre, radius and
    /// score reached.
    pub(super) fn climb(
        &self,
        start: [f64; 2],
        radii: &Radii,
        edge: Edge,
        sectors: &Sectors,
        leash: Option<f64>,
    ) -> Option<([f64; 2], f64, f64)> {
        let dirs = sectors.directions(48);
        // Each centre's best circle, once: a climb's next neighbours are mostly the last
        // one's, and the finer steps revisit the coarser steps' centres.
        let mut seen: std::collections::HashMap<(i64, i64), Option<(f64, f64)>> =
            std::collections::HashMap::new();
        let mut best_at = |p: [f64; 2]| {
            let key = ((p[0] * 4.0).round() as i64, (p[1] * 4.0).round() as i64);
            *seen
                .entry(key)
                .or_insert_with(|| self.best_radius(p, radii, edge, &dirs))
        };
        let mut c = start;
        let (mut r, mut score) = best_at(c).unwrap_or((0.0, 0.0));
        for step in [4.0, 2.0, 1.0] {
            for _ in 0..64 {
                let mut moved = false;
                for (du, dv) in [
                    (-1.0, 0.0),
                    (1.0, 0.0),
                    (0.0, -1.0),
                    (0.0, 1.0),
                    (-1.0, -1.0),
                    (1.0, -1.0),
                    (-1.0, 1.0),
                    (1.0, 1.0),
                ] {
                    let p = [c[0] + du * step, c[1] + dv * step];
                    if leash.is_some_and(|l| (p[0] - start[0]).hypot(p[1] - start[1]) > l) {
                        continue;
                    }
                    if let Some((pr, ps)) = best_at(p) {
                        if ps > score {
                            (c, r, score, moved) = (p, pr, ps, true);
                        }
                    }
                }
                if !moved {
                    break;
                }
            }
        }
        (score > 0.0).then_some((c, r, score))
    }

    /// The circle fitted to the boundary near the circle `(c, r)`: along each of [`RAYS`] rays
    /// of `sectors` from `c`, the steepest rise of the profile between 0.7 and 1.3 r (a central
    /// difference over 2 px, located to a fraction of a pixel by a parabola); a circle through
    /// them by least squares, points over 2.5 sigma (at least 1 px) from it dropped and the fit
    /// repeated, then the rays cast again from the new centre. `None` unless [`MIN_INLIERS`] of
    /// the rays have their edge point within 1.5 % of the radius (at least 1.5 px, and a tenth
    /// of the edge's median width where it is blurred) of it.
    pub(super) fn fit(&self, c: [f64; 2], r: f64, sectors: &Sectors) -> Option<Fit> {
        let rays = sectors.directions(RAYS);
        let spacing = sectors.span() / RAYS as f64;
        let (mut c, mut r) = (c, r);
        let mut fit = None;
        for _pass in 0..2 {
            let (lo, hi) = (0.7 * r, 1.3 * r + 3.0);
            let step = 0.5;
            let n = ((hi - lo) / step) as usize + 1;
            // Each ray's edge: its point, its strength (the steepest rise) and its width.
            let edge_on = |d: &[f64; 2]| -> Option<([f64; 2], f64, f64)> {
                // Each ray's profile is the mean over a wedge as wide as the rays' spacing:
                // the iris's fibres run radially, and the wedge averages them out of the
                // limbus's edge.
                let wedge: Vec<[f64; 2]> = (-2..=2)
                    .map(|j| {
                        let (sn, cs) = (f64::from(j) * spacing / 5.0).sin_cos();
                        [d[0] * cs - d[1] * sn, d[0] * sn + d[1] * cs]
                    })
                    .collect();
                let profile: Vec<Option<f64>> = (0..n)
                    .map(|k| {
                        let t = lo + k as f64 * step;
                        let mut sum = 0.0;
                        for e in &wedge {
                            sum += self.at(c[0] + t * e[0], c[1] + t * e[1])?;
                        }
                        Some(sum / wedge.len() as f64)
                    })
                    .collect();
                // Derivative over +-1 px (2 samples each side).
                let mut best: Option<(usize, f64)> = None;
                let deriv = |k: usize| match (profile[k - 2], profile[k + 2]) {
                    (Some(a), Some(b)) => Some(b - a),
                    _ => None,
                };
                for k in 2..n.saturating_sub(2) {
                    if let Some(g) = deriv(k) {
                        if best.is_none_or(|(_, bg)| g > bg) {
                            best = Some((k, g));
                        }
                    }
                }
                let (k, g) = best.filter(|b| b.1 > 0.0)?;
                // Located at the centroid of the rise over its half-maximum width: to a
                // fraction of a pixel when sharp, and not at the mercy of one noisy sample
                // when blurred.
                let half = |j: &usize| deriv(*j).is_none_or(|v| v < 0.5 * g);
                let left = (2..k).rev().find(half).unwrap_or(1);
                let right = (k + 1..n.saturating_sub(2)).find(half).unwrap_or(n - 2);
                let (mut sw, mut st) = (0.0, 0.0);
                for j in left + 1..right {
                    if let Some(v) = deriv(j) {
                        sw += v;
                        st += v * j as f64;
                    }
                }
                let t = lo + (st / sw) * step;
                // The edge's width: where the rise falls to half its steepest either side.
                Some((
                    [c[0] + t * d[0], c[1] + t * d[1]],
                    g,
                    (right - left) as f64 * step,
                ))
            };
            // The rays on two threads, their order kept (the fit is the one thread's).
            let edges = on_two_threads(&rays, |half| half.iter().map(edge_on).collect());
            let mut points = Vec::with_capacity(rays.len());
            let mut strengths = Vec::with_capacity(rays.len());
            let mut widths = Vec::with_capacity(rays.len());
            for (p, g, w) in edges.into_iter().flatten() {
                points.push(p);
                strengths.push(g);
                widths.push(w);
            }
            // Weak edges (under a third of the median's) are lashes, glints or nothing.
            let mut sorted = strengths.clone();
            sorted.sort_by(f64::total_cmp);
            let median = *sorted.get(sorted.len() / 2)?;
            let strong: Vec<[f64; 2]> = points
                .iter()
                .zip(&strengths)
                .filter(|(_, &g)| g >= median / 3.0)
                .map(|(p, _)| *p)
                .collect();
            let mut kept = strong.clone();
            let mut circle = fit_circle(&kept)?;
            for _ in 0..3 {
                let dist = |p: &[f64; 2]| {
                    ((p[0] - circle.0[0]).hypot(p[1] - circle.0[1]) - circle.1).abs()
                };
                let rms =
                    (kept.iter().map(|p| dist(p).powi(2)).sum::<f64>() / kept.len() as f64).sqrt();
                let limit = (2.5 * rms).max(1.0);
                kept = strong
                    .iter()
                    .filter(|p| dist(p) <= limit)
                    .copied()
                    .collect();
                circle = fit_circle(&kept)?;
            }
            let dist = |p: &[f64; 2]| (p[0] - circle.0[0]).hypot(p[1] - circle.0[1]) - circle.1;
            // The test of a circle: its rays' edge points on it to within a fixed tolerance
            // (the rejection above adapts to the spread, so it would keep a square's).
            // A blurred edge is found less precisely: a tenth of its width is allowed.
            widths.sort_by(f64::total_cmp);
            let width = widths.get(widths.len() / 2).copied().unwrap_or(0.0);
            let tolerance = (0.015 * circle.1).max(1.5).max(0.1 * width);
            let on = kept.iter().filter(|p| dist(p).abs() <= tolerance).count();
            if (on as f64) < MIN_INLIERS * rays.len() as f64 {
                return None;
            }
            let residual =
                (kept.iter().map(|p| dist(p).powi(2)).sum::<f64>() / kept.len() as f64).sqrt();
            (c, r) = circle;
            fit = Some(Fit {
                center_px: c,
                diameter_px: 2.0 * r,
                residual_px: residual,
            });
        }
        fit
    }
}

/// The least-squares circle through `points` (Kasa's algebraic fit: u^2 + v^2 + D u + E v + F
/// = 0 linear in D, E, F), about their centroid for conditioning: centre and radius.
pub(super) fn fit_circle(points: &[[f64; 2]]) -> Option<([f64; 2], f64)> {
    if points.len() < 5 {
        return None;
    }
    let n = points.len() as f64;
    let mu = points
        .iter()
        .fold([0.0, 0.0], |a, p| [a[0] + p[0] / n, a[1] + p[1] / n]);
    let mut a = nalgebra::Matrix3::<f64>::zeros();
    let mut b = nalgebra::Vector3::<f64>::zeros();
    for p in points {
        let (x, y) = (p[0] - mu[0], p[1] - mu[1]);
        let row = nalgebra::Vector3::new(x, y, 1.0);
        a += row * row.transpose();
        b -= row * (x * x + y * y);
    }
    let s = a.lu().solve(&b)?;
    let (cx, cy) = (-0.5 * s[0], -0.5 * s[1]);
    let r2 = cx * cx + cy * cy - s[2];
    (r2 > 0.0).then(|| ([mu[0] + cx, mu[1] + cy], r2.sqrt()))
}
