//! The all-in-focus composite of a sweep, and the per-pixel focus peak depth from focus starts
//! from: the frames registered to a reference frame by the model (`register`), the focus
//! measured on a grid of 2 x 2 blocks (`focus_rows`: the measure's window is some 5 px wide, so
//! the grid loses nothing of it), the sharpest frame per block chosen and given to its four
//! pixels, and the frames blended over a Laplacian pyramid with those choices as weights
//! (`pyramid`).
//!
//! Halo control: each pixel takes its detail from one frame only (a hard mask, as enfuse's
//! `--hard-mask` focus stacking): a soft weight would mix the blurred fringe of a near edge into
//! the sharp far texture behind it, the halo of a focus stack. The pyramid blends the masks'
//! seams band by band, so a seam leaves no step in the low frequencies; and a lone block whose
//! choice disagrees with all its neighbours' (noise on a texture too weak to judge) takes the
//! choice most of its 3 x 3 neighbourhood made.
//!
//! Two passes over the frames. The registered frames are kept between them while they fit in
//! [`KEEP_BYTES`] (256 MiB: 41 frames of 1280 x 1024 take 215 MB); past that each is loaded again for
//! the second pass, and memory is a few images and one pyramid per thread whatever the number
//! of frames. Threads (up to [`MAX_THREADS`]): pass 1 cuts the image into one band of rows
//! per thread, and the peaks' fits and the despeckle run on the same bands; pass 2 builds that
//! many frames' pyramids at once and adds them with each thread taking a share of every
//! level's samples (so each sample's sums stay in sweep order, and the result is the same on
//! any number of threads).

use super::focus_rows::{focus_grid, FocusRows, FOCUS_STEP, FOCUS_SUPPORT_ROWS};
use super::pyramid::{depth_for, Level, MaskedBlend};
use super::stack::{warp, Peak, PeakTracker, WarpedRows, NO_FRAME};
use nalgebra::Matrix3;
use std::ops::Range;

/// Most pyramid levels (a 1280 x 1024 frame gets 7: its coarsest band 20 x 16).
pub const MAX_LEVELS: usize = 7;

/// Threads a fuse uses at most (one frame each at a time).
pub const MAX_THREADS: usize = 4;

/// The registered frames are kept between the two passes when they fit in this many bytes;
/// otherwise each winning frame is loaded and warped again for the blend.
pub const KEEP_BYTES: usize = 256 << 20;

/// `job` on each of `items` (with its frame `ks[i]`), the first on this thread and the others
/// on their own; the results in order.
pub(crate) fn on_threads<T: Send, R: Send>(
    items: Vec<T>,
    ks: &[usize],
    job: impl Fn(T, usize) -> R + Sync,
) -> Vec<R> {
    let mut items = items.into_iter().zip(ks.iter().copied());
    let Some((first, k0)) = items.next() else {
        return vec![];
    };
    let job = &job;
    std::thread::scope(|s| {
        let others: Vec<_> = items.map(|(t, k)| s.spawn(move || job(t, k))).collect();
        let mut out = vec![job(first, k0)];
        for h in others {
            match h.join() {
                Ok(r) => out.push(r),
                // A panic in the job is a bug here, not bad input: pass it on.
                Err(e) => std::panic::resume_unwind(e),
            }
        }
        out
    })
}

/// `height` rows cut into `parts` bands of equal height (the last takes what is left), none
/// empty.
pub(crate) fn bands(height: usize, parts: usize) -> Vec<std::ops::Range<usize>> {
    aligned_bands(height, parts, 1)
}

/// [`bands`], each starting on a multiple of `align` rows (pass 1's, on an even row: their
/// blocks of the focus grid must be the whole image's).
fn aligned_bands(height: usize, parts: usize, align: usize) -> Vec<Range<usize>> {
    let per = height
        .div_ceil(parts.max(1))
        .next_multiple_of(align)
        .max(align);
    (0..height)
        .step_by(per)
        .map(|y| y..(y + per).min(height))
        .collect()
}

/// A value per block of the focus grid as a value per pixel of the `width x height` image:
/// each pixel its block's.
fn to_pixels<T: Copy>(grid: &[T], width: usize, height: usize) -> Vec<T> {
    let gw = focus_grid(width, height).0;
    let mut out = Vec::with_capacity(width * height);
    for y in 0..height {
        let row = &grid[(y / FOCUS_STEP) * gw..][..gw];
        out.extend((0..width).map(|x| row[x / FOCUS_STEP]));
    }
    out
}

/// `data`, `per_row` values per image row, cut into one slice per band of `bands` (in order,
/// covering the rows), to hand each band's thread its own rows.
pub(crate) fn band_slices<'a, T>(
    mut data: &'a mut [T],
    bands: &[std::ops::Range<usize>],
    per_row: usize,
) -> Vec<&'a mut [T]> {
    let mut out = Vec::with_capacity(bands.len());
    for band in bands {
        let (mine, rest) = std::mem::take(&mut data).split_at_mut(band.len() * per_row);
        out.push(mine);
        data = rest;
    }
    out
}

/// Frame `k` from `load`, checked to be `width x height`.
pub(crate) fn load_frame<E>(
    load: &mut impl FnMut(usize) -> Result<Vec<f32>, E>,
    k: usize,
    width: usize,
    height: usize,
) -> Result<Vec<f32>, FuseError<E>> {
    let pixels = load(k).map_err(FuseError::Load)?;
    if pixels.len() != width * height {
        return Err(FuseError::Size {
            index: k,
            got: (pixels.len(), 1),
            want: (width, height),
        });
    }
    Ok(pixels)
}

/// Most frames in a stack (frame indices are 16-bit, one value kept for "none").
pub const MAX_FRAMES: usize = NO_FRAME as usize;

/// A fused stack, in the reference frame's pixels.
#[derive(Debug, Clone)]
pub struct FocusStack {
    pub width: usize,
    pub height: usize,
    /// The composite, in the frames' units (clamped to the frames' range).
    pub composite: Vec<f32>,
    /// Per pixel, the stack position of the frame its detail came from ([`NO_FRAME`]: none
    /// covered it): its block's choice (module doc).
    pub index: Vec<u16>,
    /// Per pixel, the focus curve's fitted peak (`None` where no frame covered it): its
    /// block's.
    pub peaks: Vec<Option<Peak>>,
}

#[derive(Debug, thiserror::Error)]
pub enum FuseError<E> {
    #[error("frame {index} is {got:?} px, the stack {want:?} px")]
    Size {
        index: usize,
        got: (usize, usize),
        want: (usize, usize),
    },
    #[error("a stack holds 1 to {MAX_FRAMES} frames, not {0}")]
    Count(usize),
    #[error(transparent)]
    Load(E),
}

/// Replaces each index that none of its 8 neighbours shares with the most common among them,
/// the rows cut into `bands` (each band judged on the indices as they were: the result does
/// not depend on the cut).
fn despeckle(index: &mut [u16], w: usize, h: usize, bands: &[std::ops::Range<usize>]) {
    let source = index.to_vec();
    let source = &source;
    let parts: Vec<_> = bands
        .iter()
        .cloned()
        .zip(band_slices(index, bands, w))
        .collect();
    let starts: Vec<usize> = bands.iter().map(|b| b.start).collect();
    on_threads(parts, &starts, |(rows, out), _| {
        despeckle_rows(source, out, w, h, rows)
    });
}

/// [`despeckle`]'s rows `rows` of `source` into `out` (those rows only).
fn despeckle_rows(
    source: &[u16],
    out: &mut [u16],
    w: usize,
    h: usize,
    rows: std::ops::Range<usize>,
) {
    let first = rows.start;
    for y in rows.start.max(1)..rows.end.min(h.saturating_sub(1)) {
        for x in 1..w.saturating_sub(1) {
            let k = source[y * w + x];
            let mut neighbours = [0u16; 8];
            let mut n = 0;
            for dy in [-1isize, 0, 1] {
                for dx in [-1isize, 0, 1] {
                    if dx != 0 || dy != 0 {
                        let j = (y as isize + dy) as usize * w + (x as isize + dx) as usize;
                        neighbours[n] = source[j];
                        n += 1;
                    }
                }
            }
            if neighbours.contains(&k) {
                continue;
            }
            neighbours.sort_unstable();
            let (mut best, mut best_run, mut run) = (neighbours[0], 0, 0);
            for i in 0..8 {
                run = if i > 0 && neighbours[i] == neighbours[i - 1] {
                    run + 1
                } else {
                    1
                };
                if run > best_run && neighbours[i] != NO_FRAME {
                    best_run = run;
                    best = neighbours[i];
                }
            }
            if best_run > 0 {
                out[(y - first) * w + x] = best;
            }
        }
    }
}

/// `range` extended to the least and the greatest of `samples`: plain comparisons (no NaN rule
/// to keep, unlike f32::min), eight lanes at a time, which vectorise.
fn extend_range(range: &mut (f32, f32), samples: &[f32]) {
    const LANES: usize = 8;
    let (mut least, mut most) = ([range.0; LANES], [range.1; LANES]);
    let chunks = samples.chunks_exact(LANES);
    let tail = chunks.remainder();
    for chunk in chunks {
        for i in 0..LANES {
            least[i] = if chunk[i] < least[i] {
                chunk[i]
            } else {
                least[i]
            };
            most[i] = if chunk[i] > most[i] {
                chunk[i]
            } else {
                most[i]
            };
        }
    }
    for &v in tail {
        least[0] = if v < least[0] { v } else { least[0] };
        most[0] = if v > most[0] { v } else { most[0] };
    }
    *range = (
        least.into_iter().fold(range.0, f32::min),
        most.into_iter().fold(range.1, f32::max),
    );
}

/// Rows a band warps at a time in pass 1: few enough that they, the focus measure's rows and
/// the tracker's rows stay in a core's cache together.
const WARP_ROWS: usize = 16;

/// Rows of the inside ring of a [`BandPass`]: a block's focus comes out once the image row
/// [`FOCUS_SUPPORT_ROWS`] below it is in, and its two rows' coverage is needed then.
const INSIDE_RING: usize = FOCUS_SUPPORT_ROWS + 2;

/// One band's share of pass 1, kept by its thread from frame to frame: its rows' tracker (on
/// the focus grid) and the range of their samples, and the buffers it warps and measures in.
/// A frame goes through a few rows at a time: warped, measured ([`FocusRows`],
/// [`FOCUS_SUPPORT_ROWS`] behind) and added to the tracker while its rows are still in the
/// cache.
struct BandPass {
    /// The band's image rows; they start on an even row, so its blocks are the image's.
    rows: Range<usize>,
    /// `rows` and the rows the focus measure reaches beyond them.
    reach: Range<usize>,
    width: usize,
    height: usize,
    /// Each of the band's blocks' focus curve.
    tracker: PeakTracker,
    /// The least and the greatest of the band's warped samples.
    range: (f32, f32),
    warped: WarpedRows,
    focus: FocusRows,
    /// The warp's coverage of the band's last [`INSIDE_RING`] rows, row `y` at
    /// `y % INSIDE_RING`: what the tracker needs when a block's focus comes out.
    inside: Vec<bool>,
    /// A block row's coverage: every pixel of the block inside the frame.
    block_inside: Vec<bool>,
}

impl BandPass {
    fn new(rows: Range<usize>, width: usize, height: usize) -> BandPass {
        debug_assert!(rows.start % FOCUS_STEP == 0);
        let reach = rows.start.saturating_sub(FOCUS_SUPPORT_ROWS)
            ..(rows.end + FOCUS_SUPPORT_ROWS).min(height);
        let grid_width = focus_grid(width, height).0;
        BandPass {
            tracker: PeakTracker::new(grid_width, rows.len().div_ceil(FOCUS_STEP)),
            focus: FocusRows::new(width, reach.len()),
            rows,
            reach,
            width,
            height,
            range: (f32::INFINITY, f32::NEG_INFINITY),
            warped: WarpedRows::default(),
            inside: vec![false; INSIDE_RING * width],
            block_inside: vec![false; grid_width],
        }
    }

    /// The band's rows of the focus grid.
    fn grid_rows(&self) -> Range<usize> {
        self.rows.start / FOCUS_STEP..self.rows.end.div_ceil(FOCUS_STEP)
    }

    /// The next frame (`pixels`, `width x height`, registered by `homography`); its warped rows
    /// of the band copied to `kept` when given.
    fn add_frame(
        &mut self,
        pixels: &[f32],
        homography: &Matrix3<f64>,
        mut kept: Option<&mut [f32]>,
    ) {
        let grid_rows = self.grid_rows();
        let Self {
            rows,
            reach,
            width,
            height,
            tracker,
            range,
            warped,
            focus,
            inside,
            block_inside,
        } = self;
        let (w, h) = (*width, *height);
        focus.restart();
        for start in reach.clone().step_by(WARP_ROWS) {
            let chunk = start..(start + WARP_ROWS).min(reach.end);
            warped.warp(pixels, w, h, homography, chunk.clone());
            for (j, y) in chunk.enumerate() {
                let image = &warped.image[j * w..][..w];
                if rows.contains(&y) {
                    extend_range(range, image);
                    inside[(y % INSIDE_RING) * w..][..w]
                        .copy_from_slice(&warped.inside[j * w..][..w]);
                    if let Some(kept) = kept.as_deref_mut() {
                        kept[(y - rows.start) * w..][..w].copy_from_slice(image);
                    }
                }
                focus.push(image, &mut |measured, map| {
                    let block_row = reach.start / FOCUS_STEP + measured;
                    if !grid_rows.contains(&block_row) {
                        return;
                    }
                    let top = FOCUS_STEP * block_row;
                    let slot = |y: usize| &inside[(y % INSIDE_RING) * w..][..w];
                    let (upper, lower) = (slot(top), slot((top + 1).min(h - 1)));
                    for (x, b) in block_inside.iter_mut().enumerate() {
                        let (left, right) = (2 * x, (2 * x + 1).min(w - 1));
                        *b = upper[left] && upper[right] && lower[left] && lower[right];
                    }
                    let first = (block_row - grid_rows.start) * map.len();
                    tracker.add_part(first, map, block_inside);
                });
            }
        }
        tracker.end_frame();
    }
}

/// Fuses the `homographies.len()` frames `load(k)` gives (`width x height`, row-major, any
/// linear unit), frame `k` registered to the reference by `homographies[k]` (reference pixel
/// to frame pixel, `register::Registration::matrix`).
pub fn fuse<E>(
    width: usize,
    height: usize,
    homographies: &[Matrix3<f64>],
    load: impl FnMut(usize) -> Result<Vec<f32>, E>,
) -> Result<FocusStack, FuseError<E>> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .clamp(1, MAX_THREADS);
    fuse_on(threads, width, height, homographies, load)
}

/// [`fuse`] on `threads` threads (the result does not depend on how many).
fn fuse_on<E>(
    threads: usize,
    width: usize,
    height: usize,
    homographies: &[Matrix3<f64>],
    mut load: impl FnMut(usize) -> Result<Vec<f32>, E>,
) -> Result<FocusStack, FuseError<E>> {
    let n = homographies.len();
    if n == 0 || n > MAX_FRAMES {
        return Err(FuseError::Count(n));
    }
    let mut frame = |k: usize| load_frame(&mut load, k, width, height);
    let keep = n * width * height * std::mem::size_of::<f32>() <= KEEP_BYTES;
    let mut kept: Vec<Option<Vec<f32>>> = vec![None; n];
    // Pass 1: each pixel's focus curve, to its peak. The image is cut into one horizontal
    // band per thread, each with its own tracker, fed every frame in sweep order (a band
    // warps and measures its rows and the rows its filters reach: exactly what the whole
    // image would give); the next frame is loaded while the bands work on this one.
    let bands = aligned_bands(height, threads, FOCUS_STEP);
    let mut passes: Vec<BandPass> = bands
        .iter()
        .map(|b| BandPass::new(b.clone(), width, height))
        .collect();
    // The next frame and the buffer its warp is kept in (when kept) are made while the bands
    // work on this one.
    let kept_buffer = || keep.then(|| vec![0.0f32; width * height]);
    let (mut next, mut next_warped) = (Some(frame(0)?), kept_buffer());
    for k in 0..n {
        let pixels = next.take().expect("loaded ahead");
        let mut warped = next_warped.take();
        let homography = &homographies[k];
        let loaded = std::thread::scope(|s| {
            let mut rows_of: Vec<Option<&mut [f32]>> = match &mut warped {
                Some(w) => w.chunks_mut(width * bands[0].len()).map(Some).collect(),
                None => bands.iter().map(|_| None).collect(),
            };
            let pixels = &pixels;
            for (pass, rows) in passes.iter_mut().zip(rows_of.drain(..)) {
                s.spawn(move || pass.add_frame(pixels, homography, rows));
            }
            let loaded = (k + 1 < n).then(|| frame(k + 1)).transpose();
            next_warped = if k + 1 < n { kept_buffer() } else { None };
            loaded
        })?;
        next = loaded;
        kept[k] = warped;
    }
    let ranges: Vec<(f32, f32)> = passes.iter().map(|p| p.range).collect();
    let grid_bands: Vec<Range<usize>> = passes.iter().map(BandPass::grid_rows).collect();
    let trackers: Vec<PeakTracker> = passes.into_iter().map(|p| p.tracker).collect();
    let (lo, hi) = ranges
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), r| {
            (l.min(r.0), h.max(r.1))
        });
    // Each band's peaks on a thread of its own, then the choices despeckled alike, on the
    // focus grid; then each pixel takes its block's.
    let (gw, gh) = focus_grid(width, height);
    let starts: Vec<usize> = grid_bands.iter().map(|b| b.start).collect();
    let mut grid_peaks: Vec<Option<Peak>> = vec![None; gw * gh];
    let parts: Vec<_> = trackers
        .iter()
        .zip(band_slices(&mut grid_peaks, &grid_bands, gw))
        .collect();
    on_threads(parts, &starts, |(t, out), _| {
        for (i, p) in out.iter_mut().enumerate() {
            *p = t.peak(i);
        }
    });
    let mut grid_index: Vec<u16> = trackers
        .iter()
        .flat_map(|t| t.index().iter().copied())
        .collect();
    despeckle(&mut grid_index, gw, gh, &grid_bands);
    let index = to_pixels(&grid_index, width, height);
    let peaks = to_pixels(&grid_peaks, width, height);
    // Pass 2: every frame that won a pixel, blended by its mask (the pyramids a batch at a
    // time, one per thread; the sums in sweep order). A mask is the list of pixels its frame
    // won: the finest band is evaluated there alone (`MaskedBlend`).
    let mut won: Vec<Vec<u32>> = vec![vec![]; n];
    for (p, &k) in index.iter().enumerate() {
        if k != NO_FRAME {
            won[k as usize].push(p as u32);
        }
    }
    let winners: Vec<usize> = (0..n).filter(|&k| !won[k].is_empty()).collect();
    let mut blend = MaskedBlend::new(width, height, depth_for(width, height, MAX_LEVELS));
    for batch in winners.chunks(threads) {
        let images = batch
            .iter()
            .map(|&k| match kept[k].take() {
                Some(image) => Ok(image),
                None => frame(k).map(|p| warp(&p, width, height, &homographies[k]).0),
            })
            .collect::<Result<Vec<_>, _>>()?;
        let (won, blend_ref) = (&won, &blend);
        let pyramids = on_threads(images, batch, |image, k| {
            blend_ref.pyramids(Level::new(width, height, image), &won[k])
        });
        blend.accumulate_batch(pyramids, threads);
    }
    let mut composite = blend.finish().data;
    for v in &mut composite {
        *v = v.clamp(lo, hi);
    }
    Ok(FocusStack {
        width,
        height,
        composite,
        index,
        peaks,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_block_half_outside_a_frame_is_not_that_frames() {
        // Frame 1 is far sharper, but shifted by 3.5 px each way: its pixel centre reaches
        // past the frame from column 61 and row 29 on, halfway through the blocks of columns
        // 60-61 and rows 28-29. Those blocks (and all beyond) are frame 0's.
        let (w, h) = (64, 32);
        let texture = |amplitude: f32| -> Vec<f32> {
            (0..w * h)
                .map(|i| 50.0 + amplitude * (((i % w) * 7 + (i / w) * 13) % 5) as f32)
                .collect()
        };
        let frames = [texture(1.0), texture(20.0)];
        let maps = [
            Matrix3::identity(),
            Matrix3::new(1.0, 0.0, 3.5, 0.0, 1.0, 3.5, 0.0, 0.0, 1.0),
        ];
        let out = fuse(w, h, &maps, |k| Ok::<_, ()>(frames[k].clone())).unwrap();
        let at = |x: usize, y: usize| out.index[y * w + x];
        for y in [4, 10, 20, 26, 27] {
            assert_eq!((at(58, y), at(59, y)), (1, 1), "row {y}");
            assert_eq!((at(60, y), at(61, y)), (0, 0), "row {y}");
        }
        for x in [4, 20, 40, 59] {
            assert_eq!((at(x, 26), at(x, 27)), (1, 1), "column {x}");
            assert_eq!((at(x, 28), at(x, 29)), (0, 0), "column {x}");
        }
    }

    #[test]
    fn each_half_comes_from_the_frame_sharp_there() {
        // Two frames of a striped image: one sharp on the left and flat grey on the right, the
        // other the reverse. The composite is the stripes everywhere.
        let (w, h) = (64, 32);
        let stripes = |x: usize| if (x / 2) % 2 == 0 { 100.0 } else { 0.0 };
        let frame = |sharp_left: bool| -> Vec<f32> {
            (0..w * h)
                .map(|i| {
                    let x = i % w;
                    if (x < w / 2) == sharp_left {
                        stripes(x)
                    } else {
                        50.0
                    }
                })
                .collect()
        };
        let frames = [frame(true), frame(false)];
        let id = [Matrix3::identity(); 2];
        let out = fuse(w, h, &id, |k| Ok::<_, ()>(frames[k].clone())).unwrap();
        let row = 16 * w;
        assert_eq!(out.index[row + 4], 0);
        assert_eq!(out.index[row + w - 5], 1);
        for x in [4, 5, 6, 7, w - 8, w - 7, w - 6, w - 5] {
            assert!(
                (out.composite[row + x] - stripes(x)).abs() < 12.0,
                "x {x}: {}",
                out.composite[row + x]
            );
        }
        // Bands and batches change nothing: one thread and three give the same stack, with
        // frames registered by a scale (the separable warp) and by a projective map.
        let textured: Vec<Vec<f32>> = (0..3)
            .map(|k| {
                (0..w * h)
                    .map(|i| {
                        ((i % w) as f32 * (0.9 + 0.2 * k as f32)).sin() * 40.0 + (i / w) as f32
                    })
                    .collect()
            })
            .collect();
        let maps = [
            Matrix3::identity(),
            Matrix3::new(1.01, 0.0, -0.3, 0.0, 1.01, -0.2, 0.0, 0.0, 1.0),
            Matrix3::new(1.0, 0.02, 0.5, -0.01, 0.99, 0.2, 1e-4, 2e-4, 1.0),
        ];
        let one = fuse_on(1, w, h, &maps, |k| Ok::<_, ()>(textured[k].clone())).unwrap();
        let three = fuse_on(3, w, h, &maps, |k| Ok::<_, ()>(textured[k].clone())).unwrap();
        assert_eq!(one.composite, three.composite);
        assert_eq!(one.index, three.index);
        assert_eq!(one.peaks, three.peaks);
        assert!(matches!(
            fuse(w, h, &[], |_| Ok::<_, ()>(vec![])),
            Err(FuseError::Count(0))
        ));
    }
}
