//! Generative refinement of depth from focus (seed 001, section 5): which depth, imaged through
//! the model, would have made the frames?
//!
//! Depth from focus ([`super::depth`]) fits a parabola to three samples of each pixel's focus
//! curve, which is not a parabola. Seed 001 asks the frames instead: a candidate depth `d` on
//! pixel `p`'s back-projected ray is a point `X(d)` ({C}), which frame `k` blurs into a spot of
//! diameter `b_k(X)` (`optics::blur`, the exact cone's ellipse, through the calibrated model
//! when one is applied); the all-in-focus composite blurred by that spot should give frame `k`
//! back about `p`. The candidate with the least squared error, summed over the frames about the
//! peak and a window of pixels, is the depth.
//!
//! Made cheap enough for a 1280 x 1024 sweep:
//! - a candidate is a stack position `s` (the depth where the ray meets the focus surface at
//!   `s`, [`FocusPlanes`]): [`CANDIDATES_PER_FRAME`] per frame interval, within
//!   [`SEARCH_FRAMES`] of the focus peak;
//! - `b_k` is computed on a grid of nodes [`NODE_SPACING_PX`] apart and interpolated between
//!   them (it turns slowly across the image);
//! - the composite's blurs are a ladder of Gaussians with the blur disc's second moment (a
//!   disc of diameter `b` has `sigma = b / 4` along each axis), interpolated between rungs;
//! - the frames enter one at a time, each pixel taking the [`FRAMES_ABOUT`] frames either side
//!   of its peak's frame (the same frames for all its candidates, so their errors compare);
//! - the window's sums run along the rows, then the columns, each pixel's candidates indexed
//!   by stack position so neighbours with other peaks add into the same candidates.
//!
//! The winner's two neighbours fit a parabola for the position between candidates. A winner
//! on the edge of the search keeps the peak's position: the error has no minimum inside it.

use super::composite::{
    band_slices, bands, load_frame, on_threads, FocusStack, FuseError, MAX_THREADS,
};
use super::depth::{DepthMap, FocusPlanes};
use super::stack::warp_rows;
use crate::optics::blur::blur_diameter_mm;
use crate::optics::{Imaging, Pose, RigOptics};
use nalgebra::{Matrix3, Vector2};

/// Candidate stack positions per frame interval.
pub const CANDIDATES_PER_FRAME: usize = 8;
/// Candidates span this many frames either side of the focus peak.
pub const SEARCH_FRAMES: usize = 1;
/// Frames either side of the peak's frame that each pixel's error sums over.
pub const FRAMES_ABOUT: usize = 2;
/// The error's window: `2 r + 1` pixels square.
pub const WINDOW_RADIUS: usize = 6;
/// The blur is computed this many pixels apart and interpolated between.
pub const NODE_SPACING_PX: usize = 32;
/// The ladder's rungs: blur diameters (px). A blur past the last takes the last.
pub const RUNGS_PX: [f32; 17] = [
    0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 16.0, 20.0, 24.0, 32.0,
];

/// Candidates either side of the peak's, and per pixel.
const REACH: usize = SEARCH_FRAMES * CANDIDATES_PER_FRAME;
const CANDIDATES: usize = 2 * REACH + 1;
/// Frames a candidate's blurs are kept for, either side of its nearest frame: a pixel's
/// frames lie within [`FRAMES_ABOUT`] of its peak's frame, its candidates within
/// [`SEARCH_FRAMES`] (and a rounding) of it.
const TABLE_REACH: usize = FRAMES_ABOUT + SEARCH_FRAMES + 1;
const TABLE_FRAMES: usize = 2 * TABLE_REACH + 1;
/// Blur lookups per pixel of the ladder: 1/16 px.
const LUT_STEPS_PER_PX: f32 = 16.0;

/// Each row's running sums (`w + 1` per row, f64), for [`disc`].
fn row_sums(image: &[f32], w: usize) -> Vec<f64> {
    let mut sums = Vec::with_capacity(image.len() + image.len() / w.max(1));
    for row in image.chunks(w) {
        let mut total = 0.0f64;
        sums.push(0.0);
        for &v in row {
            total += v as f64;
            sums.push(total);
        }
    }
    sums
}

/// `image` blurred by a uniform disc of `diameter` px, the geometric blur of a defocused point,
/// area-weighted: each kernel row takes the disc's area within that one-pixel strip, spread as
/// an interval of that length centred on the column, and integrates the row over it (the image
/// constant across each pixel; `sums` its [`row_sums`]); the border clamped.
fn disc(image: &[f32], sums: &[f64], w: usize, h: usize, diameter: f32) -> Vec<f32> {
    let radius = diameter as f64 / 2.0;
    if radius <= 0.0 {
        return image.to_vec();
    }
    // The disc's area below height y: the integral of its chord 2 sqrt(R^2 - t^2).
    let below = |y: f64| {
        let y = y.clamp(-radius, radius);
        y * (radius * radius - y * y).max(0.0).sqrt() + radius * radius * (y / radius).asin()
    };
    let total = std::f64::consts::PI * radius * radius;
    let reach = (radius + 0.5).ceil() as isize;
    let strips: Vec<(isize, f64)> = (-reach..=reach)
        .map(|dy| (dy, (below(dy as f64 + 0.5) - below(dy as f64 - 0.5)) / 2.0))
        .filter(|&(_, half)| half > 0.0)
        .collect();
    // The row's integral from -0.5 to u (pixel j spans j - 0.5 to j + 0.5), the first and
    // last pixels extended past the border.
    let integral = |row: &[f32], s: &[f64], u: f64| -> f64 {
        let t = u + 0.5;
        if t <= 0.0 {
            t * row[0] as f64
        } else if t >= w as f64 {
            s[w] + (t - w as f64) * row[w - 1] as f64
        } else {
            let j = t as usize;
            s[j] + (t - j as f64) * row[j] as f64
        }
    };
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        let o = &mut out[y * w..(y + 1) * w];
        for &(dy, half) in &strips {
            let src = (y as isize + dy).clamp(0, h as isize - 1) as usize;
            let row = &image[src * w..(src + 1) * w];
            let s = &sums[src * (w + 1)..(src + 1) * (w + 1)];
            // Column x integrates from x + 0.5 - half to x + 0.5 + half past the row's start:
            // a whole offset and a fraction, the same for every column, so away from the
            // border the integral is two running sums and two samples.
            let (lo, hi) = (0.5 - half, 0.5 + half);
            let (j_lo, j_hi) = (lo.floor(), hi.floor());
            let (f_lo, f_hi) = (lo - j_lo, hi - j_hi);
            let first = ((-j_lo).max(0.0) as usize).min(w);
            let end = ((w as f64 - j_hi).max(0.0) as usize).clamp(first, w);
            for x in (0..first).chain(end..w) {
                let c = x as f64;
                o[x] += ((integral(row, s, c + half) - integral(row, s, c - half)) / total) as f32;
            }
            let (j_lo, j_hi) = (j_lo as isize, j_hi as isize);
            for (x, o) in o.iter_mut().enumerate().take(end).skip(first) {
                let (a, b) = ((x as isize + j_lo) as usize, (x as isize + j_hi) as usize);
                let upper = s[b] + f_hi * row[b] as f64;
                let lower = s[a] + f_lo * row[a] as f64;
                *o += ((upper - lower) / total) as f32;
            }
        }
    }
    out
}

/// The composite blurred to each rung of [`RUNGS_PX`], and where a blur falls between rungs.
struct Ladder {
    /// Per pixel, its value at every rung (one pixel's rungs side by side: a lookup reads one
    /// cache line).
    rungs: Vec<f32>,
    /// Per 1/16 px of blur: the rung below and the weight of the one above.
    lut: Vec<(usize, f32)>,
}

impl Ladder {
    fn new(composite: &[f32], w: usize, h: usize) -> Ladder {
        let sums = row_sums(composite, w);
        let images = on_threads(RUNGS_PX.to_vec(), &[0; RUNGS_PX.len()], |b, _| {
            disc(composite, &sums, w, h, b)
        });
        let mut rungs = vec![0.0f32; w * h * RUNGS_PX.len()];
        for (l, image) in images.iter().enumerate() {
            for (i, v) in image.iter().enumerate() {
                rungs[i * RUNGS_PX.len() + l] = *v;
            }
        }
        let top = RUNGS_PX[RUNGS_PX.len() - 1];
        let lut = (0..=(top * LUT_STEPS_PER_PX) as usize)
            .map(|i| {
                let b = i as f32 / LUT_STEPS_PER_PX;
                let l = RUNGS_PX
                    .partition_point(|&r| r <= b)
                    .clamp(1, RUNGS_PX.len() - 1)
                    - 1;
                let t = ((b - RUNGS_PX[l]) / (RUNGS_PX[l + 1] - RUNGS_PX[l])).clamp(0.0, 1.0);
                (l, t)
            })
            .collect();
        Ladder { rungs, lut }
    }

    /// The composite at pixel `i` blurred by `b` px (not finite: the top rung).
    fn at(&self, i: usize, b: f32) -> f32 {
        let j = if b.is_finite() {
            ((b * LUT_STEPS_PER_PX).max(0.0) as usize).min(self.lut.len() - 1)
        } else {
            self.lut.len() - 1
        };
        let (l, t) = self.lut[j];
        let at = i * RUNGS_PX.len() + l;
        self.rungs[at] * (1.0 - t) + self.rungs[at + 1] * t
    }
}

/// The blurs `b_k` (px) on the node grid: per node, per candidate, per frame about the
/// candidate's nearest frame; `NaN` where no pixel near the node asked.
struct BlurTable {
    candidates: usize,
    blur_px: Vec<f32>,
}

impl BlurTable {
    fn index(&self, node: usize, m: usize, slot: usize) -> usize {
        (node * self.candidates + m) * TABLE_FRAMES + slot
    }
}

/// A pixel's first candidate (its peak's candidate less [`REACH`], possibly negative) and its
/// peak's frame, or `None` where depth from focus found no peak.
fn first_candidate(position: f32, frames: usize) -> Option<(isize, usize)> {
    position.is_finite().then(|| {
        let m = (position as f64 * CANDIDATES_PER_FRAME as f64).round() as isize;
        let k = (position.round().max(0.0) as usize).min(frames - 1);
        (m - REACH as isize, k)
    })
}

/// The candidate `m`'s nearest frame, a half rounding up (as `f64::round` has it for the
/// positions, none negative).
fn nearest_frame(m: usize) -> isize {
    ((m + CANDIDATES_PER_FRAME / 2) / CANDIDATES_PER_FRAME) as isize
}

/// Each band of `rows` with its slices of `a` and `b` (`per_a`, `per_b` values per row).
fn bands_of<'a, A, B>(
    rows: &[std::ops::Range<usize>],
    a: &'a mut [A],
    per_a: usize,
    b: &'a mut [B],
    per_b: usize,
) -> Vec<(std::ops::Range<usize>, &'a mut [A], &'a mut [B])> {
    rows.iter()
        .cloned()
        .zip(band_slices(a, rows, per_a))
        .zip(band_slices(b, rows, per_b))
        .map(|((r, a), b)| (r, a, b))
        .collect()
}

/// Where the mean errors `sums` (sum, count per candidate) are least, in candidates past the
/// first: the least candidate's with a parabola through it and its neighbours. `None` when
/// the least lies on the search's edge (or is unknown): the error has no minimum inside it.
fn minimum(sums: &[(f32, u32); CANDIDATES]) -> Option<f64> {
    let score = sums.map(|(s, c)| if c > 0 { s / c as f32 } else { f32::NAN });
    let best = (1..CANDIDATES - 1)
        .filter(|&j| score[j].is_finite())
        .min_by(|&a, &b| score[a].total_cmp(&score[b]))?;
    let (lo, mid, hi) = (score[best - 1], score[best], score[best + 1]);
    // Both neighbours known and no lower: a minimum inside the search.
    if !(lo.is_finite() && hi.is_finite() && lo >= mid && hi >= mid) {
        return None;
    }
    let curve = lo - 2.0 * mid + hi;
    let offset = if curve > 0.0 {
        (0.5 * (lo - hi) / curve).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    Some(best as f64 + offset as f64)
}

/// The depth of `stack` refined as the module says, starting from `depth` (`depth_map` of the
/// same stack): the frames (loaded by `load` in stack order, their own pixels) registered to
/// the reference by `homographies`, measured at `poses`, seen from `reference` through
/// `optics`. Where a pixel has no peak, or its error has no minimum inside the search, it
/// keeps `depth`'s figures. `Ok(None)` when the model refuses the reference pose.
pub fn refine_depth<E>(
    optics: &RigOptics,
    reference: &Pose,
    poses: &[Pose],
    homographies: &[Matrix3<f64>],
    stack: &FocusStack,
    depth: &DepthMap,
    mut load: impl FnMut(usize) -> Result<Vec<f32>, E>,
) -> Result<Option<DepthMap>, FuseError<E>> {
    let n = poses.len();
    if n == 0 || homographies.len() != n {
        return Err(FuseError::Count(homographies.len()));
    }
    let Some(rays) = optics.pixel_rays(reference) else {
        return Ok(None);
    };
    let (w, h) = (stack.width, stack.height);
    let planes = FocusPlanes::new(optics, poses);
    let imaging: Vec<Option<Imaging>> = poses.iter().map(|p| optics.imaging_at(p)).collect();
    let pitch_mm = optics.sensor.pixel_pitch_um * 1e-3;
    let candidates = (n - 1) * CANDIDATES_PER_FRAME + 1;
    let starts: Vec<Option<(isize, usize)>> = depth
        .position
        .iter()
        .map(|&p| first_candidate(p, n))
        .collect();

    // The candidates each node's neighbourhood asks for: the cells (between four nodes) its
    // pixels fall in, each node taking the union of the up to four cells about it.
    let g = NODE_SPACING_PX;
    let (nodes_x, nodes_y) = (w.div_ceil(g) + 1, h.div_ceil(g) + 1);
    let mut asked = vec![(isize::MAX, isize::MIN); nodes_x * nodes_y];
    for (i, start) in starts.iter().enumerate() {
        let Some((m, _)) = *start else { continue };
        let (cx, cy) = ((i % w) / g, (i / w) / g);
        for node in [
            cy * nodes_x + cx,
            cy * nodes_x + cx + 1,
            (cy + 1) * nodes_x + cx,
            (cy + 1) * nodes_x + cx + 1,
        ] {
            let a = &mut asked[node];
            *a = (a.0.min(m), a.1.max(m + 2 * REACH as isize));
        }
    }
    let mut table = BlurTable {
        candidates,
        blur_px: vec![f32::NAN; nodes_x * nodes_y * candidates * TABLE_FRAMES],
    };
    {
        let rows = bands(nodes_y, MAX_THREADS);
        let per_row = nodes_x * candidates * TABLE_FRAMES;
        let parts: Vec<_> = rows
            .iter()
            .cloned()
            .zip(band_slices(&mut table.blur_px, &rows, per_row))
            .collect();
        let firsts: Vec<usize> = rows.iter().map(|b| b.start).collect();
        let (asked, rays, planes, imaging) = (&asked, &rays, &planes, &imaging);
        on_threads(parts, &firsts, |(band, out), _| {
            for (row, ny) in band.clone().enumerate() {
                for nx in 0..nodes_x {
                    let node = ny * nodes_x + nx;
                    let (lo, hi) = asked[node];
                    if lo > hi {
                        continue;
                    }
                    let px = Vector2::new((nx * g) as f64, (ny * g) as f64);
                    let ray = rays.ray(&px);
                    let lo = lo.max(0) as usize;
                    let hi = (hi.max(0) as usize).min(candidates - 1);
                    for m in lo..=hi {
                        let s = m as f64 / CANDIDATES_PER_FRAME as f64;
                        let x = ray.and_then(|(o, d)| planes.point_at(&o, &d, s));
                        let base = ((row * nodes_x + nx) * candidates + m) * TABLE_FRAMES;
                        for slot in 0..TABLE_FRAMES {
                            let k = nearest_frame(m) + slot as isize - TABLE_REACH as isize;
                            let im = usize::try_from(k)
                                .ok()
                                .and_then(|k| imaging.get(k))
                                .and_then(Option::as_ref);
                            out[base + slot] = match (im, &x) {
                                (Some(im), Some(x)) => (blur_diameter_mm(im, x) / pitch_mm) as f32,
                                _ => f32::INFINITY,
                            };
                        }
                    }
                }
            }
        });
    }

    // Each pixel's squared error per candidate, summed over its frames, one frame at a time.
    let ladder = Ladder::new(&stack.composite, w, h);
    let mut error = vec![0.0f32; w * h * CANDIDATES];
    let mut terms = vec![0u8; w * h];
    let rows = bands(h, MAX_THREADS);
    // The frames some pixel sums over.
    let mut needed = vec![false; n];
    for &(_, kc) in starts.iter().flatten() {
        needed[kc.saturating_sub(FRAMES_ABOUT)..(kc + FRAMES_ABOUT + 1).min(n)].fill(true);
    }
    for (k, homography) in homographies.iter().enumerate() {
        if !needed[k] {
            continue;
        }
        let pixels = load_frame(&mut load, k, w, h)?;
        let parts = bands_of(&rows, &mut error, w * CANDIDATES, &mut terms, w);
        let firsts: Vec<usize> = rows.iter().map(|b| b.start).collect();
        let (pixels, starts, table, ladder) = (&pixels, &starts, &table, &ladder);
        on_threads(parts, &firsts, |(band, e, t), _| {
            // The band's rows of the frame in the reference's pixels, as the whole warp has them.
            let (frame, inside) = warp_rows(pixels, w, h, homography, band.clone());
            for y in band.clone() {
                let (cy, fy) = (y / g, ((y as f32 + 0.5) / g as f32).fract());
                for x in 0..w {
                    let i = y * w + x;
                    let Some((m_first, kc)) = starts[i] else {
                        continue;
                    };
                    let local = i - band.start * w;
                    if kc.abs_diff(k) > FRAMES_ABOUT || !inside[local] {
                        continue;
                    }
                    t[local] += 1;
                    let (cx, fx) = (x / g, ((x as f32 + 0.5) / g as f32).fract());
                    let n00 = cy * nodes_x + cx;
                    let corners = [
                        (n00, (1.0 - fx) * (1.0 - fy)),
                        (n00 + 1, fx * (1.0 - fy)),
                        (n00 + nodes_x, (1.0 - fx) * fy),
                        (n00 + nodes_x + 1, fx * fy),
                    ];
                    for j in 0..CANDIDATES {
                        let m = m_first + j as isize;
                        if m < 0 || m as usize >= candidates {
                            continue;
                        }
                        let m = m as usize;
                        let slot = (k as isize - nearest_frame(m) + TABLE_REACH as isize) as usize;
                        let b: f32 = corners
                            .iter()
                            .map(|&(node, wt)| wt * table.blur_px[table.index(node, m, slot)])
                            .sum();
                        let d = frame[local] - ladder.at(i, b);
                        e[local * CANDIDATES + j] += d * d;
                    }
                }
            }
        });
    }
    drop(ladder);

    // The error per frame, NaN where a candidate lies off the stack or the pixel had no frame.
    for (i, start) in starts.iter().enumerate() {
        let e = &mut error[i * CANDIDATES..(i + 1) * CANDIDATES];
        match start {
            Some((m_first, _)) if terms[i] > 0 => {
                for (j, v) in e.iter_mut().enumerate() {
                    let m = m_first + j as isize;
                    *v = if m < 0 || m as usize >= candidates {
                        f32::NAN
                    } else {
                        *v / terms[i] as f32
                    };
                }
            }
            _ => e.iter_mut().for_each(|v| *v = f32::NAN),
        }
    }
    // The window's sums, along the rows then the columns: a neighbour's candidate enters the
    // pixel's where both are the same stack position. `counts` says how many errors a sum
    // holds (none: NaN errors, 1 each).
    let first = |i: usize| starts[i].map(|(m, _)| m);
    let along =
        |sums: &[f32], counts: Option<&[u8]>, i: usize, q: usize, out: &mut [(f32, u32)]| {
            let (Some(mi), Some(mq)) = (first(i), first(q)) else {
                return;
            };
            let shift = mi - mq;
            for (j, o) in out.iter_mut().enumerate() {
                let jq = j as isize + shift;
                if !(0..CANDIDATES as isize).contains(&jq) {
                    continue;
                }
                let at = q * CANDIDATES + jq as usize;
                let c = counts.map_or(u32::from(!sums[at].is_nan()), |c| u32::from(c[at]));
                if c > 0 {
                    o.0 += sums[at];
                    o.1 += c;
                }
            }
        };
    let r = WINDOW_RADIUS;
    let mut across = vec![0.0f32; w * h * CANDIDATES];
    let mut across_counts = vec![0u8; w * h * CANDIDATES];
    {
        let parts = bands_of(
            &rows,
            &mut across,
            w * CANDIDATES,
            &mut across_counts,
            w * CANDIDATES,
        );
        let (error, along) = (&error, &along);
        let firsts: Vec<usize> = rows.iter().map(|b| b.start).collect();
        on_threads(parts, &firsts, |(band, out, counts), _| {
            for y in band.clone() {
                for x in 0..w {
                    let i = y * w + x;
                    let mut sums = [(0.0f32, 0u32); CANDIDATES];
                    for q in x.saturating_sub(r)..(x + r + 1).min(w) {
                        along(error, None, i, y * w + q, &mut sums);
                    }
                    let local = (i - band.start * w) * CANDIDATES;
                    for (j, (s, c)) in sums.iter().enumerate() {
                        out[local + j] = *s;
                        counts[local + j] = *c as u8;
                    }
                }
            }
        });
    }
    drop(error);
    let mut refined = depth.clone();
    {
        let parts = bands_of(&rows, &mut refined.depth_mm, w, &mut refined.position, w);
        let (across, across_counts, along, rays, planes) =
            (&across, &across_counts, &along, &rays, &planes);
        let firsts: Vec<usize> = rows.iter().map(|b| b.start).collect();
        on_threads(parts, &firsts, |(band, depth_mm, position), _| {
            for y in band.clone() {
                for x in 0..w {
                    let i = y * w + x;
                    let Some(m_first) = first(i) else { continue };
                    let mut sums = [(0.0f32, 0u32); CANDIDATES];
                    for q in y.saturating_sub(r)..(y + r + 1).min(h) {
                        along(across, Some(across_counts), i, q * w + x, &mut sums);
                    }
                    let Some(s) = minimum(&sums) else { continue };
                    let s = (m_first as f64 + s) / CANDIDATES_PER_FRAME as f64;
                    let Some((origin, direction)) =
                        rays.ray(&Vector2::new(x as f64 + 0.5, y as f64 + 0.5))
                    else {
                        continue;
                    };
                    if let Some(d) = planes.depth_at(&origin, &direction, s) {
                        let local = i - band.start * w;
                        depth_mm[local] = d as f32;
                        position[local] = s as f32;
                    }
                }
            }
        });
    }
    Ok(Some(refined))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ladder_is_the_composite_at_no_blur_and_between_rungs_in_between() {
        // A bright column: its peak falls as the blur grows, and a blur between two rungs
        // falls between theirs.
        let (w, h) = (81, 41);
        let mut image = vec![0.0f32; w * h];
        for y in 0..h {
            image[y * w + 40] = 1.0;
        }
        let ladder = Ladder::new(&image, w, h);
        let i = 20 * w + 40;
        assert_eq!(ladder.at(i, 0.0), 1.0);
        let peaks: Vec<f32> = RUNGS_PX.iter().map(|&b| ladder.at(i, b)).collect();
        assert!(peaks.windows(2).all(|p| p[1] <= p[0]), "{peaks:?}");
        let between = ladder.at(i, 7.0);
        assert!(between < ladder.at(i, 6.0) && between > ladder.at(i, 8.0));
        // Past the top, and not finite: the top rung.
        assert_eq!(ladder.at(i, 100.0), ladder.at(i, 32.0));
        assert_eq!(ladder.at(i, f32::INFINITY), ladder.at(i, 32.0));
    }

    #[test]
    fn the_minimum_is_the_parabola_s_vertex_inside_the_search_and_none_on_its_edge() {
        let at = |vertex: f64| {
            let mut sums = [(0.0f32, 0u32); CANDIDATES];
            for (j, s) in sums.iter_mut().enumerate() {
                // Means of 3 terms each.
                *s = (3.0 * (2.0 + (j as f64 - vertex).powi(2)) as f32, 3);
            }
            minimum(&sums)
        };
        for vertex in [1.0, 4.3, 7.5, 8.0, 12.7, 15.0] {
            let got = at(vertex).expect("a minimum inside");
            assert!((got - vertex).abs() < 1e-3, "{got} for {vertex}");
        }
        assert_eq!(at(0.2), None);
        assert_eq!(at(16.0), None);
        // An unknown candidate is no minimum, and a minimum needs both its neighbours known.
        let mut sums = [(1.0f32, 1u32); CANDIDATES];
        sums[2] = (0.0, 0);
        sums[6] = (0.5, 1);
        assert_eq!(minimum(&sums), Some(6.0));
        sums[7] = (0.0, 0);
        assert_eq!(minimum(&sums), None);
    }

    /// The disc against its definition: each output pixel the mean of the image over a disc of
    /// the diameter about it, integrated here by brute force on a fine grid (the image
    /// constant across each pixel).
    #[test]
    fn the_disc_is_the_mean_over_a_disc_of_its_diameter() {
        let (w, h) = (23, 19);
        let image: Vec<f32> = (0..w * h).map(|i| ((i * 7919) % 97) as f32).collect();
        let sums = row_sums(&image, w);
        for diameter in [0.7f32, 1.0, 2.5, 6.0, 11.0] {
            let fast = disc(&image, &sums, w, h, diameter);
            let r = diameter as f64 / 2.0;
            let fine = 40;
            for (x, y) in [(0, 0), (11, 9), (3, 17), (22, 5), (7, 7)] {
                let (mut sum, mut n) = (0.0, 0usize);
                let steps = (r * fine as f64).ceil() as isize;
                for iy in -steps..=steps {
                    for ix in -steps..=steps {
                        let (dx, dy) = (ix as f64 / fine as f64, iy as f64 / fine as f64);
                        if dx * dx + dy * dy > r * r {
                            continue;
                        }
                        let px = (x as f64 + dx + 0.5).floor().clamp(0.0, (w - 1) as f64);
                        let py = (y as f64 + dy + 0.5).floor().clamp(0.0, (h - 1) as f64);
                        sum += image[py as usize * w + px as usize] as f64;
                        n += 1;
                    }
                }
                let want = sum / n as f64;
                let got = fast[y * w + x] as f64;
                // The strips spread each row's share evenly across its chord's mean width:
                // exact for the rows' sums, a little off within them (at most 2.9 of this
                // image's 0 to 96, whose neighbouring pixels differ by some 30).
                assert!(
                    (got - want).abs() < 4.0,
                    "diameter {diameter}, ({x}, {y}): {got} against {want}"
                );
            }
        }
        // A flat image stays flat; the mean is kept.
        let flat = vec![3.5f32; w * h];
        assert!(disc(&flat, &row_sums(&flat, w), w, h, 5.0)
            .iter()
            .all(|v| (v - 3.5).abs() < 1e-4));
    }
}
