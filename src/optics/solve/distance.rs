//! The distance-only focus problem: the angles stand where they are and only the sensor
//! distance moves. Its own class, because the general least-squares solve cannot tell a real
//! conjugate from a virtual one: started with the sensor inside the focal length (where the
//! plane of sharp focus lies behind the lens) it walks to the wrong end of the travel.
//!
//! One free distance moves the plane of sharp focus along itself; it can put the plane on the
//! target only where the angles already give the plane its tilt. So:
//!
//! 1. **Closed form.** The lens and its angles fix where the target's centre `X` images
//!    (`Imaging::conjugate`, OPTICS.md Forward model 2), whatever the distance: the sensor
//!    plane `n_i . x = n_i(3) z'_o` (Eq. 3.15) passes through that image point `Y` at
//!    `z'_o = (n_i . Y) / n_i(3)`. When the image is real (`m_t < 0`) and that distance is in
//!    the travel, it focuses the centre exactly, and the whole target when the angles fit it (a
//!    frontal plane on an untilted rig is the everyday case).
//! 2. **Otherwise a bracketed search** over the whole travel for the distance whose plane of
//!    sharp focus lies nearest the target's patch (least squares of the patch's distances),
//!    among distances whose plane of sharp focus is real (in front of the lens): samples spaced
//!    evenly in the logarithm of the distance, the closed form's distance (clamped) among them,
//!    then a golden-section search between the neighbours of the best.

use super::{FocusProblem, Unreachable};
use crate::optics::imaging::Imaging;
use crate::optics::pose::{Axis, Limits, Pose};

/// Samples of the travel before the golden-section refinement.
const SAMPLES: usize = 96;
/// Golden-section steps: the bracket shrinks by 0.618 each, far below a nanometre.
const GOLDEN_STEPS: usize = 80;

/// The distance-only answer: the pose, the steps it took, and why the plane is not reached
/// when it is not (the caller measures the residual).
pub(super) struct DistanceAnswer {
    pub pose: Pose,
    pub iterations: usize,
    /// Why the plane cannot be reached; `None` when the closed form reached it.
    pub why_not: Option<Unreachable>,
}

/// The sensor distance that images the target's centre sharply, with the angles of `pose`:
/// `None` when its image is virtual (the centre is nearer than the front focal plane) or at
/// infinity.
pub fn centre_conjugate_distance(problem: &FocusProblem, pose: &Pose) -> Option<f64> {
    let im = Imaging::new_unchecked(&problem.lens, pose);
    let x = problem.target.center;
    if im.transverse_magnification(&x) >= 0.0 {
        return None;
    }
    let y = im.conjugate(&x)?;
    let n = im.sensor_normal();
    if n.z.abs() < 1e-12 {
        return None;
    }
    let d = n.dot(&y) / n.z;
    d.is_finite().then_some(d)
}

/// The squared distances of the target's patch from the plane of sharp focus at `d`, or
/// `None` where that plane is not real: the object conjugate of the sensor's pivot must lie in
/// front of the lens (a real, inverted image of it, `m_t < 0`).
fn cost(problem: &FocusProblem, d: f64) -> Option<f64> {
    let mut pose = problem.current;
    pose.sensor_distance_mm = d;
    let im = Imaging::new_unchecked(&problem.lens, &pose);
    let real = im
        .inverse_conjugate(&im.sensor_pivot())
        .is_some_and(|x| im.transverse_magnification(&x) < 0.0);
    let posf = im.plane_of_sharp_focus().filter(|_| real)?;
    let c: f64 = problem
        .target
        .reference_points()
        .iter()
        .map(|p| posf.signed_distance(p).powi(2))
        .sum();
    c.is_finite().then_some(c)
}

/// Solves the distance-only problem within `limits` (the effective limits: a sensor distance
/// bound is always there). Nothing depends on where the distance stands now.
pub(super) fn solve_distance(problem: &FocusProblem, limits: &Limits) -> DistanceAnswer {
    let (lo, hi) = limits
        .get(Axis::SensorDistance)
        .unwrap_or((0.1, crate::optics::wire::MAX_SENSOR_DISTANCE_MM));
    let with = |d: f64| {
        let mut pose = problem.current;
        pose.sensor_distance_mm = d;
        pose
    };
    let exact = centre_conjugate_distance(problem, &problem.current);
    let why_not = match exact {
        Some(d) if (lo..=hi).contains(&d) => {
            if cost(problem, d).is_some_and(|c| c.sqrt() <= super::REACHABLE_TOLERANCE_MM) {
                return DistanceAnswer {
                    pose: with(d),
                    iterations: 0,
                    why_not: None,
                };
            }
            Unreachable::Axes(
                "the sensor distance alone moves the plane of sharp focus along itself: its tilt \
                 is the angles', and they do not tilt it as the plane is (free a tilt or swing axis)"
                    .into(),
            )
        }
        Some(d) => Unreachable::Limit {
            axes: vec![Axis::SensorDistance],
            detail: format!(
                "the sensor distance that focuses the plane's centre is {d:.3} mm, outside the \
                 travel [{lo:.3}, {hi:.3}] mm"
            ),
        },
        None => Unreachable::Geometry(
            "the plane's centre is nearer than the lens's front focal plane: its image is \
             virtual at any sensor distance"
                .into(),
        ),
    };
    // The travel, sampled evenly in log distance, with the closed form's distance clamped
    // into it (where the best lies when the centre's image is just past a limit).
    let (llo, lhi) = (lo.max(1e-3).ln(), hi.max(lo.max(1e-3)).ln());
    let mut samples: Vec<f64> = (0..SAMPLES)
        .map(|k| {
            (llo + (lhi - llo) * k as f64 / (SAMPLES - 1) as f64)
                .exp()
                .clamp(lo, hi)
        })
        .collect();
    if let Some(d) = exact {
        samples.push(d.clamp(lo, hi));
    }
    samples.sort_by(f64::total_cmp);
    samples.dedup();
    let best = samples
        .iter()
        .enumerate()
        .filter_map(|(k, &d)| cost(problem, d).map(|c| (k, c)))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    let Some((k, best_cost)) = best else {
        // No distance in the travel has a real plane of sharp focus: the nearest end.
        let d = exact.map_or(lo, |d| d.clamp(lo, hi));
        return DistanceAnswer {
            pose: with(d),
            iterations: samples.len(),
            why_not: Some(why_not),
        };
    };
    let (a, b) = (
        samples[k.saturating_sub(1)],
        samples[(k + 1).min(samples.len() - 1)],
    );
    let (d, c) = golden(|d| cost(problem, d).unwrap_or(f64::INFINITY), a, b);
    DistanceAnswer {
        pose: with(if c <= best_cost { d } else { samples[k] }),
        iterations: samples.len() + GOLDEN_STEPS,
        why_not: Some(why_not),
    }
}

/// The minimum of `f` on `[a, b]` by golden-section search, and its value.
fn golden(f: impl Fn(f64) -> f64, mut a: f64, mut b: f64) -> (f64, f64) {
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let (mut c, mut e) = (b - g * (b - a), a + g * (b - a));
    let (mut fc, mut fe) = (f(c), f(e));
    for _ in 0..GOLDEN_STEPS {
        if fc < fe {
            b = e;
            e = c;
            fe = fc;
            c = b - g * (b - a);
            fc = f(c);
        } else {
            a = c;
            c = e;
            fc = fe;
            e = a + g * (b - a);
            fe = f(e);
        }
    }
    if fc < fe {
        (c, fc)
    } else {
        (e, fe)
    }
}
