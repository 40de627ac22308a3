//! The all-in-focus composite of a sweep, and the per-pixel focus peak depth from focus starts
//! from: the frames registered to a reference frame by the model (`register`), each pixel's
//! focus measured (`stack::focus_map`), the sharpest frame per pixel chosen, and the frames
//! blended over a Laplacian pyramid with those choices as weights (`pyramid`).
//!
//! Halo control: each pixel takes its detail from one frame only (a hard mask, as enfuse's
//! `--hard-mask` focus stacking): a soft weight would mix the blurred fringe of a near edge into
//! the sharp far texture behind it, the halo of a focus stack. The pyramid blends the masks'
//! seams band by band, so a seam leaves no step in the low frequencies; and a lone pixel whose
//! choice disagrees with all its neighbours' (noise on a texture too weak to judge) takes the
//! choice most of its 3 x 3 neighbourhood made.
//!
//! Two passes over the frames, each frame loaded when needed and dropped after: memory is a few
//! images and one pyramid, whatever the number of frames.

use super::pyramid::{depth_for, Blend, Level};
use super::stack::{focus_map, warp, Peak, PeakTracker, NO_FRAME};
use nalgebra::Matrix3;

/// Most pyramid levels (a 1280 x 1024 frame gets 7: its coarsest band 20 x 16).
pub const MAX_LEVELS: usize = 7;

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
    /// covered it).
    pub index: Vec<u16>,
    /// Per pixel, the focus curve's fitted peak (`None` where no frame covered it).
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

/// Replaces each index that none of its 8 neighbours shares with the most common among them.
fn despeckle(index: &mut [u16], w: usize, h: usize) {
    let source = index.to_vec();
    for y in 1..h.saturating_sub(1) {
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
                index[y * w + x] = best;
            }
        }
    }
}

/// Fuses the `homographies.len()` frames `load(k)` gives (`width x height`, row-major, any
/// linear unit), frame `k` registered to the reference by `homographies[k]` (reference pixel
/// to frame pixel, `register::Registration::matrix`).
pub fn fuse<E>(
    width: usize,
    height: usize,
    homographies: &[Matrix3<f64>],
    mut load: impl FnMut(usize) -> Result<Vec<f32>, E>,
) -> Result<FocusStack, FuseError<E>> {
    let n = homographies.len();
    if n == 0 || n > MAX_FRAMES {
        return Err(FuseError::Count(n));
    }
    let mut frame = |k: usize| -> Result<(Vec<f32>, Vec<bool>), FuseError<E>> {
        let pixels = load(k).map_err(FuseError::Load)?;
        if pixels.len() != width * height {
            return Err(FuseError::Size {
                index: k,
                got: (pixels.len(), 1),
                want: (width, height),
            });
        }
        Ok(warp(&pixels, width, height, &homographies[k]))
    };
    // Pass 1: each pixel's focus curve, to its peak.
    let mut tracker = PeakTracker::new(width, height);
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for k in 0..n {
        let (image, inside) = frame(k)?;
        for v in &image {
            lo = lo.min(*v);
            hi = hi.max(*v);
        }
        tracker.add(&focus_map(&image, width, height), &inside);
    }
    let peaks: Vec<Option<Peak>> = (0..width * height).map(|i| tracker.peak(i)).collect();
    let mut index = tracker.index().to_vec();
    despeckle(&mut index, width, height);
    // Pass 2: every frame that won a pixel, blended by its mask.
    let mut won = vec![false; n];
    for &k in &index {
        if k != NO_FRAME {
            won[k as usize] = true;
        }
    }
    let mut blend = Blend::new(width, height, depth_for(width, height, MAX_LEVELS));
    for (k, _) in won.iter().enumerate().filter(|(_, w)| **w) {
        let (image, _) = frame(k)?;
        let mask = index
            .iter()
            .map(|&i| if i as usize == k { 1.0 } else { 0.0 })
            .collect();
        blend.add(
            Level::new(width, height, image),
            Level::new(width, height, mask),
        );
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
        assert!(matches!(
            fuse(w, h, &[], |_| Ok::<_, ()>(vec![])),
            Err(FuseError::Count(0))
        ));
    }
}
